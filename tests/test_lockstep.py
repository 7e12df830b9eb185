"""The simulator and the controller as separate processes over Zenoh: lockstep determinism and peer errors."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from sim_bridge.hil import free_port

PY = sys.executable
STEPS = 60


def _run_pair(tmp: Path, name: str, sim_extra: list[str] = (), fw_extra: list[str] = (), controller: str = "kalman"):
    out = tmp / name
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    fw = subprocess.Popen(
        [
            PY,
            "-m",
            "firmware_sim",
            "--controller",
            controller,
            "--endpoint",
            endpoint,
            "--mavlink-out",
            "none",
            *fw_extra,
        ]
    )
    try:
        sim = subprocess.run(
            [
                PY,
                "-m",
                "sim_bridge",
                "--episodes",
                "2",
                "--steps",
                str(STEPS),
                "--motion",
                "random",
                "--seed",
                "7",
                "--disturbance",
                "both",
                "--endpoint",
                endpoint,
                "--out",
                str(out),
                "--mavlink-out",
                "none",
                *sim_extra,
            ],
            capture_output=True,
            text=True,
            timeout=120,
        )
    finally:
        fw.terminate()
        fw.wait(10)
    assert sim.returncode == 0, sim.stderr
    with open(out / "episodes.csv") as f:
        rows = list(csv.reader(f))
    return rows, json.loads((out / "summary.json").read_text())


def test_same_seed_same_trajectory_full_speed_paced_and_slow_controller(tmp_path):
    full, summary = _run_pair(tmp_path, "full")
    paced, _ = _run_pair(tmp_path, "paced", sim_extra=["--rtf", "40"])
    slow, slow_summary = _run_pair(tmp_path, "slow", fw_extra=["--inject-delay-ms", "4"])
    assert len(full) == 1 + 2 * STEPS
    assert full == paced  # bit-identical: every column as written
    assert full == slow
    assert summary["episodes"] == 2 and summary["steps"] == 2 * STEPS
    assert summary["commands_missed"] == 0
    # the time spent waiting for commands is part of the episodes' time, and a controller 4 ms slower per step
    # (longer than the simulator's work that overlaps the decision) makes the simulator wait longer
    for s in (summary, slow_summary):
        assert 0.0 <= s["command_wait_seconds"] <= s["loop_wall_seconds"]
    assert slow_summary["command_wait_seconds"] > summary["command_wait_seconds"]


def test_missing_controller_is_a_clear_error(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    sim = subprocess.run(
        [
            PY,
            "-m",
            "sim_bridge",
            "--steps",
            "10",
            "--endpoint",
            endpoint,
            "--peer-timeout",
            "1.5",
            "--mavlink-out",
            "none",
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert sim.returncode == 3
    assert "no controller on kurl/uav1/fw/alive" in sim.stderr


@pytest.mark.timeout(120)
def test_controller_dying_mid_run_is_a_clear_error(tmp_path):
    from ground_station.link import GroundLink

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with GroundLink("udpin:127.0.0.1:0") as ground:  # the controller's camera component speaks once commands flow
        fw = subprocess.Popen(
            [
                PY,
                "-m",
                "firmware_sim",
                "--controller",
                "kalman",
                "--endpoint",
                endpoint,
                "--mavlink-out",
                f"udpout:127.0.0.1:{ground.local_address[1]}",
                "--inject-delay-ms",
                "20",
            ]
        )
        sim = subprocess.Popen(
            [
                PY,
                "-m",
                "sim_bridge",
                "--steps",
                "400",
                "--endpoint",
                endpoint,
                "--lockstep-timeout",
                "2",
                "--peer-timeout",
                "90",
                "--mavlink-out",
                "none",
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        import time

        # kill it mid-run, not before the pair is in lockstep (a cold start can take longer than any fixed wait)
        deadline = time.monotonic() + 90.0
        while not any(p.msg.get_type() == "HEARTBEAT" for p in ground.receive(0.5)):
            assert sim.poll() is None and time.monotonic() < deadline, "the pair never got into lockstep"
    fw.kill()
    fw.wait()
    _, err = sim.communicate(timeout=60)
    assert sim.returncode == 3
    assert "no gimbal command" in err and "liveliness token is gone" in err


def test_a_simulator_run_leaves_nothing_behind_unless_asked_for_jsbsim_files(tmp_path):
    # The bound flies without the bus: a simulator run alone, its flight on a child process as in every run.
    scratch, jsb = tmp_path / "tmp", tmp_path / "jsbsim"
    scratch.mkdir()
    env = {**os.environ, "TMPDIR": str(scratch)}
    base = [sys.executable, "-m", "sim_bridge", "--bound", "--episodes", "2", "--steps", "5", "--mavlink-out", "none"]
    subprocess.run([*base, "--out", str(tmp_path / "a")], check=True, env=env, timeout=120, capture_output=True)
    assert list(scratch.iterdir()) == []
    subprocess.run([*base, "--out", str(tmp_path / "b"), "--jsbsim-output", str(jsb)], check=True, env=env,
                   timeout=120, capture_output=True)  # fmt: skip
    assert list(scratch.iterdir()) == []
    # one per reset: the warm-up frame's before step 0, then one per episode
    assert sorted(p.name for p in jsb.iterdir()) == [f"JSBout172B_{i:04d}.csv" for i in range(3)]
    assert (tmp_path / "a" / "episodes.csv").read_bytes() == (tmp_path / "b" / "episodes.csv").read_bytes()
