"""`just fingerprint` (benchmarks.fingerprint): the same code gives the same hashes, here and in a worktree of the same
revision, and a change of behaviour changes them."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from benchmarks import fingerprint
from firmware_sim.onboard import OnboardController
from kurl_msgs.paths import REPO_ROOT
from kurl_msgs.provenance import simd_levels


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


def test_the_machine_record_names_the_simd_levels_numpy_and_opencv_run_on():
    """What decides whether two machines' hashes can agree; a level switched off is not listed."""
    levels = simd_levels()
    assert set(levels) == {"numpy", "opencv"} and "unknown" not in levels.values()
    code = "from kurl_msgs.provenance import simd_levels; print(simd_levels()['opencv'])"
    env = {**os.environ, "OPENCV_CPU_DISABLE": "AVX2,AVX_VNNI,AVX512_SKX,AVX512_CLX"}
    off = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert "AVX2" not in off.stdout.split() and "SSE2" in off.stdout.split()
