"""`just fingerprint` (benchmarks.fingerprint): the same code gives the same hashes, here and in a worktree of the same
revision, and a change of behaviour changes them."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from benchmarks import fingerprint
from firmware_sim.onboard import OnboardController
from kurl_msgs.paths import REPO_ROOT


def _uncommitted() -> str:
    return subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=REPO_ROOT, capture_output=True,
                          text=True).stdout.strip()  # fmt: skip


def test_a_quick_fingerprint_is_the_same_in_a_worktree_of_head(tmp_path):
    if _uncommitted():
        pytest.skip("the working tree has uncommitted changes: HEAD's worktree need not fly the same")
    out = tmp_path / "fingerprint.json"
    argv = [sys.executable, "-m", "benchmarks.fingerprint", "--quick", "--parts", "replay,world_model", "--against",
            "HEAD", "--out", str(out)]  # fmt: skip
    done = subprocess.run(argv, cwd=REPO_ROOT, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout + done.stderr
    result = json.loads(out.read_text())
    here = result["here"]
    assert set(here["replay"]) == {
        f"{c}{g}" for c in fingerprint.REPLAY_CONTROLLERS for g in ("", " with a UAV-state gap")
    }
    assert set(here["world_model"]) == set(fingerprint.WORLD_MODEL_LAYOUTS)
    assert all(len(h) == 16 and int(h, 16) >= 0 for items in here.values() for h in items.values())
    assert next(iter(result["against"].values())) == here
    assert "DIFFERENT" not in done.stdout and "same" in done.stdout


def test_the_replay_hash_is_the_same_twice_and_changes_with_a_decision(monkeypatch):
    before = fingerprint.replay_fingerprint(quick=True)
    assert fingerprint.replay_fingerprint(quick=True) == before
    original = OnboardController.safe_setpoint

    def nudged(self, setpoint):
        out = original(self, setpoint)
        out[3] += 1e-9  # a billionth of a zoom step on every command
        return out

    monkeypatch.setattr(OnboardController, "safe_setpoint", nudged)
    after = fingerprint.replay_fingerprint(quick=True)
    assert all(after[name] != before[name] for name in before)
