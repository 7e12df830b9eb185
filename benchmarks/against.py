"""`just bench --against REV`: lockstep over Zenoh at another revision and at this tree, run by run in turn.

The machines are shared and noisy: the same step has measured 40 % slower within hours, so a speed change is only
measured against a baseline flown in the same minutes. The other revision is checked out in a temporary git worktree
and flown with this checkout's .venv (`python -m` from the worktree imports the worktree's packages first, and its
processes start their children from their own tree); its committed models fly with it.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
from pathlib import Path
from statistics import median

from benchmarks.table import Row
from kurl_msgs.paths import REPO_ROOT

PY = sys.executable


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


def lockstep_rtf(tree: Path, controller: str, episodes: int, steps: int | None = None) -> float:
    """`sim_seconds / loop_wall_seconds` of one lockstep `python -m sim_bridge.hil` run from `tree`."""
    with tempfile.TemporaryDirectory() as out:
        cmd = [PY, "-m", "sim_bridge.hil", "--controller", controller, "--episodes", str(episodes), "--out", out,
               "--no-tlog", "--quiet", "--mavlink-out", "none"]  # fmt: skip
        if steps is not None:
            cmd += ["--steps", str(steps)]
        subprocess.run(cmd, cwd=tree, check=True, capture_output=True, text=True, timeout=600)
        summary = json.loads((Path(out) / "summary.json").read_text())
    return summary["sim_seconds"] / summary["loop_wall_seconds"]


def bench_against(revision: str, controllers: tuple[str, ...] = ("kalman", "kurl_plus"), episodes: int = 3,
                  repeats: int = 5, steps: int | None = None) -> list[Row]:
    """Per controller, the medians of `repeats` lockstep runs at `revision` and at this tree, the two alternating, and
    their ratio (this tree's real-time factor over the revision's)."""
    revision = resolve_revision(revision)
    with tempfile.TemporaryDirectory(prefix="kurl-against-") as tmp:
        base = Path(tmp) / "tree"
        added = subprocess.run(["git", "-C", str(REPO_ROOT), "worktree", "add", "--detach", str(base), revision],
                               capture_output=True, text=True)  # fmt: skip
        if added.returncode != 0:
            raise RevisionError(f"cannot check out {revision!r}: {added.stderr.strip() or added.stdout.strip()}")
        try:
            rtf: dict[tuple[str, str], list[float]] = {}
            for _ in range(repeats):
                for controller in controllers:
                    for side, tree in (("base", base), ("here", REPO_ROOT)):
                        rtf.setdefault((controller, side), []).append(lockstep_rtf(tree, controller, episodes, steps))
        finally:
            subprocess.run(["git", "-C", str(REPO_ROOT), "worktree", "remove", "--force", str(base)],
                           capture_output=True)  # fmt: skip
    rows = []
    for controller in controllers:
        before, after = median(rtf[(controller, "base")]), median(rtf[(controller, "here")])
        rows.append(Row(f"against {revision}", f"lockstep real-time factor ({controller}), this tree / {revision}",
                        after / before, "x", "",
                        f"medians {after:.1f}x here / {before:.1f}x at {revision}: {repeats} runs each, in turn, of "
                        f"{episodes} x {steps or 400} steps"))
    return rows
