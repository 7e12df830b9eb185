"""`just fingerprint` (benchmarks.fingerprint): the same code gives the same hashes, here and in a worktree of the same
revision, and a change of behaviour changes them."""

from __future__ import annotations

import json
import os
import platform
import shutil
import subprocess
import sys

import pytest

from benchmarks import fingerprint
from firmware_sim.onboard import OnboardController
from kurl_msgs.paths import REPO_ROOT
from kurl_msgs.provenance import KERNEL_SETTINGS, simd_levels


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
    assert {"numpy", "opencv"} <= set(levels) <= {"numpy", "opencv", "torch"} and "unknown" not in levels.values()
    code = "from kurl_msgs.provenance import simd_levels; print(simd_levels()['opencv'])"
    env = {**os.environ, "OPENCV_CPU_DISABLE": "AVX2,AVX_VNNI,AVX512-SKX,AVX512-CLX"}
    off = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert "AVX2" not in off.stdout.split() and "SSE2" in off.stdout.split()


@pytest.mark.skipif(shutil.which("just") is None, reason="needs just (pip install rust-just)")
def test_just_runs_numpy_and_pytorch_on_their_avx2_kernels():
    """The justfile holds numpy to its AVX2 kernels, and PyTorch too where the CPU has AVX-512 (their AVX-512 kernels
    round otherwise: docs/reproducibility.md): a process started as its recipes start one, from an environment without
    either setting, runs neither library's AVX-512 kernels."""

    def evaluate(name: str) -> str:
        return subprocess.run(["just", "--justfile", str(REPO_ROOT / "justfile"), "--evaluate", name], cwd=REPO_ROOT,
                              env=clean, capture_output=True, text=True, check=True).stdout  # fmt: skip

    clean = {k: v for k, v in os.environ.items() if k not in KERNEL_SETTINGS}
    env = {**clean, "NPY_DISABLE_CPU_FEATURES": evaluate("NPY_DISABLE_CPU_FEATURES")}
    for assignment in evaluate("python_torch").split()[:-1]:  # "ATEN_CPU_CAPABILITY=avx2 .venv/bin/python" or none
        key, value = assignment.split("=", 1)
        env[key] = value
    code = "import json, torch; from kurl_msgs.provenance import simd_levels; print(json.dumps(simd_levels()))"
    # on x86 the names must be numpy's own: it warns of (and ignores) a name it does not dispatch
    strict = ["-W", "error::ImportWarning"] if platform.machine() in ("x86_64", "AMD64") else []
    ran = subprocess.run([sys.executable, *strict, "-c", code], cwd=REPO_ROOT, env=env, capture_output=True,
                         text=True, check=True)  # fmt: skip
    levels = json.loads(ran.stdout)
    assert not {"X86_V4", "AVX512_ICL", "AVX512_SPR"} & set(levels["numpy"].split())
    if "X86_V3" in simd_levels()["numpy"].split():  # the AVX2 kernels themselves stay
        assert "X86_V3" in levels["numpy"].split()
    assert "AVX512" not in levels["torch"]
