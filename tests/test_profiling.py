"""`just hil --profile`: the simulator and the controller each write a cProfile of their run (kurl_msgs.profiling),
and it changes nothing they fly."""

from __future__ import annotations

import pstats
import subprocess
import sys

import pytest

from kurl_msgs.profiling import profiled


def test_the_statistics_are_written_even_when_the_run_fails(tmp_path):
    def fails() -> None:
        raise RuntimeError("boom")

    with pytest.raises(RuntimeError, match="boom"):
        profiled(tmp_path / "deep" / "run.prof", fails)
    assert "fails" in {name for _, _, name in pstats.Stats(str(tmp_path / "deep" / "run.prof")).stats}
    assert profiled(None, lambda x: x + 1, 1) == 2  # no path: the plain call


def test_a_profiled_hil_run_writes_both_processes_profiles_and_flies_the_same_episode(tmp_path):
    def hil(out: str, *extra: str) -> None:
        argv = [sys.executable, "-m", "sim_bridge.hil", "--controller", "kalman", "--episodes", "1", "--steps", "40",
                "--quiet", "--no-tlog", "--gcs", "none", "--out", str(tmp_path / out), *extra]  # fmt: skip
        done = subprocess.run(argv, capture_output=True, text=True, timeout=120)
        assert done.returncode == 0, done.stdout + done.stderr

    hil("plain")
    hil("profiled", "--profile")
    functions = {
        process: {name for _, _, name in pstats.Stats(str(tmp_path / "profiled" / f"{process}.prof")).stats}
        for process in ("simulator", "controller")
    }
    assert {"fly_episode", "step", "prefetch"} <= functions["simulator"]
    assert {"on_camera_state", "on_uav_state"} <= functions["controller"]
    assert not list((tmp_path / "plain").glob("*.prof"))
    episodes = [(tmp_path / out / "episodes.csv").read_bytes() for out in ("plain", "profiled")]
    assert episodes[0] == episodes[1]
