"""The counts that tell a run's story: `just hil` puts the controller's fallback steps, watchdog trips and controller
faults in summary.json, from the controller itself (its --counters-out, written as it stops, and its stop line)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys

import numpy as np

from kurl_msgs.config import load_config
from tests.mavproxy_helper import REPO
from tests.onnx_fixtures import build_gru_policy

LOSS_START, LOSS_STEPS = 15, 12


def test_hil_summary_and_stop_line_count_fallback_steps_watchdog_trips_and_faults(tmp_path):
    out = tmp_path / "run"
    hold = np.zeros((4, 5))
    hold[:, 2] = 50.0  # a policy that holds the gimbal, and answers NaN while the target is lost
    model = build_gru_policy(tmp_path / "nan_when_lost.onnx", load_config(), nan_output="when_lost", logit_bias=hold)
    # the signal-loss protocol: for LOSS_STEPS steps the policy's output is refused and its Kalman fallback commands
    hil = subprocess.run(
        [sys.executable, "-m", "sim_bridge.hil", "--controller", "onnx", "--model", str(model.path), "--steps", "50",
         "--loss-start", str(LOSS_START), "--loss-steps", str(LOSS_STEPS), "--out", str(out), "--gcs", "none"],
        cwd=REPO, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert hil.returncode == 0, hil.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert (summary["fallback_steps"], summary["watchdog_trips"], summary["controller_faults"]) == (LOSS_STEPS, 0, 0)
    assert json.loads((out / "controller_counters.json").read_text()) == {
        "commands": 50, "rx_rejected": 0, "watchdog_trips": 0, "controller_faults": 0, "fallback_steps": LOSS_STEPS,
    }  # fmt: skip
    assert f"50 commands, 0 rejected, 0 watchdog trips, 0 controller faults, {LOSS_STEPS} fallback steps" in hil.stderr
    assert f"fallback steps / watchdog trips / faults  {LOSS_STEPS} / 0 / 0" in hil.stdout


def test_a_paced_run_ends_its_episodes_without_tripping_the_watchdog(tmp_path):
    # at 3x real time the watchdog is 100 ms: the reset between two episodes and the end of the run are longer, and
    # used to trip it (a FAILSAFE on the ground station at every run's end; without the episode-end disarm this run
    # trips once); the episode's last state now says so. 3x, not faster: a shorter watchdog would read a loaded
    # machine's scheduling stalls as lost links
    out = tmp_path / "run"
    hil = subprocess.run(
        [sys.executable, "-m", "sim_bridge.hil", "--controller", "kalman", "--steps", "30", "--episodes", "2",
         "--rtf", "3", "--out", str(out), "--gcs", "none"],
        cwd=REPO, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert hil.returncode == 0, hil.stderr
    assert json.loads((out / "controller_counters.json").read_text())["watchdog_trips"] == 0, hil.stderr
    assert "failsafe" not in hil.stderr and "60 commands, 0 rejected, 0 watchdog trips" in hil.stderr


def test_hil_refuses_a_bad_configuration_before_it_starts_anything(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('[camera]\nzoom_max = "big"\n')
    for config, reason in ((bad, "[camera] zoom_max: expected a finite number, got 'big'"),
                           (tmp_path / "missing.toml", "configuration file not found")):  # fmt: skip
        hil = subprocess.run([sys.executable, "-m", "sim_bridge.hil", "--config", str(config), "--out",
                              str(tmp_path / "run")], cwd=REPO, capture_output=True, text=True, timeout=60)  # fmt: skip
        assert hil.returncode == 2 and reason in hil.stderr and "firmware" not in hil.stderr, hil.stderr
    assert not (tmp_path / "run").exists()


def test_hil_stops_on_sigint_even_when_started_with_sigint_ignored(tmp_path):
    # a non-interactive shell starts background jobs with SIGINT ignored, and Python then never raises
    # KeyboardInterrupt: hil must still stop on Ctrl-C / kill -INT, its children with it
    hil = subprocess.Popen(
        [sys.executable, "-m", "sim_bridge.hil", "--controller", "kalman", "--episodes", "50", "--out", str(tmp_path),
         "--no-tlog", "--gcs", "none"],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN),
    )  # fmt: skip
    try:
        lines = []
        for line in hil.stdout:  # in its episodes' loop once the first episode's line is out
            lines.append(line)
            if line.startswith("episode   0"):
                break
        assert hil.poll() is None, "".join(lines)
        hil.send_signal(signal.SIGINT)
        output, _ = hil.communicate(timeout=60)
    finally:
        if hil.poll() is None:  # it hung: its process group, children included
            os.killpg(hil.pid, signal.SIGKILL)
            hil.wait()
    assert hil.returncode == 130, output
    assert "hil: interrupted, stopping" in output and "firmware: stopped" in output
