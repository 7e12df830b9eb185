"""`just bench --against REV`: lockstep over Zenoh at another revision and at this tree, run by run in turn.

The machines are shared and noisy: the same step has measured 40 % slower within hours, so a speed change is only
measured against a baseline flown in the same minutes. The other revision is checked out in a temporary git worktree
and flown with this checkout's .venv (`python -m` from the worktree imports the worktree's packages first, and its
processes start their children from their own tree); its committed models fly with it.
"""

from __future__ import annotations

import contextlib
import subprocess
import tempfile
from collections.abc import Iterator
from pathlib import Path

from benchmarks.runtime import lockstep_summary, real_time_factor
from benchmarks.table import Row, median
from kurl_msgs.paths import REPO_ROOT


class RevisionError(RuntimeError):
    """The revision to compare with cannot be checked out (not a git checkout, or not a revision)."""


def resolve_revision(revision: str) -> str:
    """The short commit id of `revision` in this checkout (RevisionError if there is none)."""
    try:
        found = subprocess.run(["git", "-C", str(REPO_ROOT), "rev-parse", "--short", "--verify",
                                f"{revision}^{{commit}}"], capture_output=True, text=True)  # fmt: skip
    except FileNotFoundError as exc:
        raise RevisionError(f"{revision!r} cannot be checked out without git ({exc})") from exc
    if found.returncode != 0:
        raise RevisionError(f"{revision!r} is not a revision of {REPO_ROOT} ({found.stderr.strip()})")
    return found.stdout.strip()


@contextlib.contextmanager
def revision_worktree(revision: str) -> Iterator[Path]:
    """`revision` checked out in a temporary git worktree of this checkout (removed afterwards)."""
    with tempfile.TemporaryDirectory(prefix="kurl-against-") as tmp:
        tree = Path(tmp) / "tree"
        added = subprocess.run(["git", "-C", str(REPO_ROOT), "worktree", "add", "--detach", str(tree), revision],
                               capture_output=True, text=True)  # fmt: skip
        if added.returncode != 0:
            raise RevisionError(f"cannot check out {revision!r}: {added.stderr.strip() or added.stdout.strip()}")
        try:
            yield tree
        finally:
            subprocess.run(["git", "-C", str(REPO_ROOT), "worktree", "remove", "--force", str(tree)],
                           capture_output=True)  # fmt: skip


def bench_against(
    revision: str,
    controllers: tuple[str, ...] = ("kalman", "kurl_plus"),
    episodes: int = 3,
    repeats: int = 5,
    steps: int | None = None,
) -> list[Row]:
    """Per controller, the medians of `repeats` lockstep runs at `revision` and at this tree, the two alternating, and
    their ratio (this tree's real-time factor over the revision's)."""
    revision = resolve_revision(revision)
    rtf: dict[tuple[str, str], list[float]] = {}
    with revision_worktree(revision) as base:
        for _ in range(repeats):
            for controller in controllers:
                for side, tree in (("base", base), ("here", REPO_ROOT)):
                    summary = lockstep_summary(controller, episodes, tree=tree, steps=steps)
                    rtf.setdefault((controller, side), []).append(real_time_factor(summary))
    rows = []
    for controller in controllers:
        before, after = median(rtf[(controller, "base")]), median(rtf[(controller, "here")])
        rows.append(
            Row(
                f"against {revision}",
                f"lockstep real-time factor ({controller}), this tree / {revision}",
                after / before,
                "x",
                "",
                f"medians {after:.1f}x here / {before:.1f}x at {revision}: {repeats} runs each, in turn, of "
                f"{episodes} x {steps or 400} steps",
            )
        )
    return rows
