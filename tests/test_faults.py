"""Fault injection with real processes in real-time mode: kill -9 the controller, kill -9 the simulator, a lossy and
slow link between them (sim_bridge.relay), kill -9 the MAVLink recorder mid-flight."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")

from benchmarks.faults import format_table, lossy_link_run, lossy_link_table, processes, start_firmware
from ground_station.link import GroundLink
from ground_station.telemetry import TelemetryState
from ground_station.tlog import parse_tlog
from kurl_msgs import keys
from kurl_msgs.bus import Inbox, zenoh_config
from kurl_msgs.wire import CameraState, GimbalCmd, GimbalMode
from sim_bridge.hil import free_port
from sim_bridge.realtime import RealtimeChoice, choose_realtime_command
from sim_bridge.relay import LossyLink
from tests.mavproxy_helper import free_udp_port

PY = sys.executable
REPO = Path(__file__).resolve().parents[1]
MAX_RECORD = 8 + 280  # tlog stamp + the longest signed MAVLink 2 packet


def sim_cmd(endpoint: str, out: Path, steps: int, rtf: float | None, *extra: str) -> list[str]:
    """The simulator's command: real time at `rtf`, or lockstep (it waits for each command) with rtf None."""
    pacing = [] if rtf is None else ["--realtime", "--rtf", str(rtf)]
    return [PY, "-m", "sim_bridge", *pacing, "--steps", str(steps), "--seed", "11", "--endpoint", endpoint,
            "--out", str(out), "--mavlink-out", "none", *extra]  # fmt: skip


class StepWatcher:
    """Follows the simulator's progress on the bus as a third peer (camera states' step ids)."""

    def __init__(self, endpoint: str) -> None:
        import zenoh

        self.inbox = Inbox()
        self.session = zenoh.open(zenoh_config(endpoint, listen=False))
        self._sub = self.session.declare_subscriber(keys.camera_state("uav1"), self.inbox)
        self.step = -1

    def wait_step(self, step: int, timeout_s: float) -> float:
        """Block until a camera state of at least `step` went by; returns when it arrived."""
        deadline = time.monotonic() + timeout_s
        while self.step < step:
            payload = self.inbox.get(max(deadline - time.monotonic(), 0.0))
            if payload is None:
                raise TimeoutError(f"the simulator did not reach step {step} (at {self.step})")
            self.step = max(self.step, CameraState.decode(payload).step_id)
        return time.monotonic()

    def close(self) -> None:
        self.session.close()


def read_rows(out: Path) -> list[dict[str, str]]:
    with open(out / "episodes.csv") as f:
        return list(csv.DictReader(f))


# ---- the relay's link model -------------------------------------------------------------------------------------------
def test_lossy_link_drops_at_its_rate_delays_and_keeps_order():
    link = LossyLink(drop=0.2, delay_s=0.05, seed=3)
    kept = [i for i in range(10_000) if link.offer(i * 0.001, i)]
    assert abs(len(kept) / 10_000 - 0.8) < 0.02
    assert link.due(kept[0] * 0.001 + 0.0499) == [] or kept[0] > 0
    out = link.due(10.0 + 0.05)
    assert out == kept  # every message kept, in the order offered
    link = LossyLink(drop=0.0, delay_s=0.02)
    link.offer(1.0, "a")
    assert link.due(1.019) == [] and link.due(1.02) == ["a"] and link.next_due() is None
    for bad in ((-0.1, 0.0), (1.5, 0.0), (0.1, -1.0), (0.1, float("nan"))):
        with pytest.raises(ValueError):
            LossyLink(*bad)


# ---- kill -9 the controller: the simulator keeps flying, a new controller takes over ---------------------------------
def test_controller_killed_and_restarted_mid_run(tmp_path):
    rtf, steps = 4.0, 300
    endpoint, out = f"tcp/127.0.0.1:{free_port()}", tmp_path / "run"
    with processes() as children:
        fw = start_firmware(endpoint, tmp_path / "fw1.log", "--rtf", str(rtf), "--mavlink-out", "none")
        children.append(fw)
        sim = subprocess.Popen(sim_cmd(endpoint, out, steps, rtf), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                               text=True, cwd=REPO)  # fmt: skip
        children.append(sim)
        watcher = StepWatcher(endpoint)
        try:
            watcher.wait_step(60, 60.0)
            fw.send_signal(signal.SIGKILL)
            fw.wait()
            killed_at = watcher.step
            watcher.wait_step(killed_at + 12, 10.0)  # the simulator flies on without a controller
            children.append(start_firmware(endpoint, tmp_path / "fw2.log", "--rtf", str(rtf), "--mavlink-out", "none"))
            _, err = sim.communicate(timeout=60)
        finally:
            watcher.close()
    assert sim.returncode == 0, err
    assert "controller gone at episode 0" in err
    summary = json.loads((out / "summary.json").read_text())
    rows = read_rows(out)
    missed = np.array([int(r["cmd_missed"]) for r in rows])
    assert len(rows) == steps and summary["controller_lost"] == 1
    # the outage: every step from the kill until the new controller answers. Real time on a shared machine may also
    # miss a step before the kill (a stalled process misses its 25 ms deadline): counted like the outage, not failed
    outage = np.flatnonzero(missed[killed_at - 2 :])
    assert 12 <= len(outage) < steps / 2
    assert summary["commands_missed"] == int(missed.sum())
    # the new controller found the target again (it searches zoomed out) and tracks it to the end
    tail = rows[-40:]
    assert all(int(r["cmd_missed"]) == 0 and int(r["in_image"]) == 1 for r in tail)
    assert np.median([float(r["cle_px"]) for r in tail]) < 30.0


# ---- kill -9 the simulator: the controller goes to failsafe, a new simulator brings it back -------------------------
def test_simulator_killed_controller_failsafes_then_resumes_with_a_new_one(tmp_path):
    rtf = 4.0
    endpoint, gcs_port = f"tcp/127.0.0.1:{free_port()}", free_udp_port()
    state = TelemetryState()

    def listen_until(ground: GroundLink, condition, timeout_s: float) -> float:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for p in ground.receive(0.05):
                state.apply(p.msg, p.wall_us / 1e6)
            if condition():
                return time.monotonic()
        raise TimeoutError(f"telemetry: tracking {state.tracking}, texts {list(state.statustexts)}")

    texts = lambda: [t for _, _, t in state.statustexts]  # noqa: E731
    with processes() as children, GroundLink(f"udpin:127.0.0.1:{gcs_port}") as ground:
        children.append(start_firmware(endpoint, tmp_path / "fw.log", "--rtf", str(rtf), "--mavlink-out",
                                       f"udpout:127.0.0.1:{gcs_port}"))  # fmt: skip
        first = subprocess.Popen(sim_cmd(endpoint, tmp_path / "first", 2000, rtf), cwd=REPO,
                                 stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
        children.append(first)
        listen_until(ground, lambda: state.tracking == "TRACKING", 60.0)
        tracking_since = time.monotonic()
        listen_until(ground, lambda: time.monotonic() > tracking_since + 0.5, 5.0)  # fly a while
        first.send_signal(signal.SIGKILL)
        first.wait()
        killed = time.monotonic()
        tripped = listen_until(ground, lambda: state.tracking == "FAILSAFE", 5.0)
        listen_until(ground, lambda: any(t.startswith("failsafe: no camera state for") for t in texts()), 1.0)
        # the new simulator flies lockstep: whether control resumes is the question here, not whether a loaded machine
        # keeps 4x real time's 25 ms a command (a deadline: `just bench` and the soak measure those, tests do not)
        second = subprocess.run(sim_cmd(endpoint, tmp_path / "second", 60, None), cwd=REPO, capture_output=True,
                                text=True, timeout=120)  # fmt: skip
        listen_until(ground, lambda: any(t.startswith("camera states back after") for t in texts()), 5.0)
    assert tripped - killed < 1.0  # 75 ms of watchdog at rtf 4, plus telemetry on sim time
    assert second.returncode == 0, second.stderr
    summary = json.loads((tmp_path / "second" / "summary.json").read_text())
    assert summary["commands_missed"] <= 3 and summary["lost_frames_percent"] < 5.0
    log = (tmp_path / "fw.log").read_text()
    assert log.count("failsafe: no camera state") >= 1 and "control resumed" in log


# ---- real-time command choice --------------------------------------------------------------------------------------
def test_realtime_choice_prefers_the_steps_own_command_then_the_newest_late_or_failsafe_one():
    def cmd(step: int, mode: int = GimbalMode.TRACK, episode: int = 2) -> GimbalCmd:
        return GimbalCmd(step, 0, episode=episode, mode=mode, pitch_deg=float(step))

    own, late, older, failsafe = cmd(10), cmd(9), cmd(8), cmd(7, GimbalMode.FAILSAFE)
    assert choose_realtime_command([late, own, failsafe], 2, 10, 8) == RealtimeChoice(own, "on_time", 2)
    assert choose_realtime_command([older, late], 2, 10, 7) == RealtimeChoice(late, "late", 1)
    assert choose_realtime_command([late, failsafe], 2, 10, 7) == RealtimeChoice(failsafe, "failsafe", 1)
    # a failsafe command answers no step: accepted whatever its step and episode; nothing else from the past is
    assert choose_realtime_command([cmd(3, GimbalMode.FAILSAFE, episode=0)], 2, 10, 9).kind == "failsafe"
    assert choose_realtime_command([late, cmd(9, episode=1), cmd(11)], 2, 10, 9) == RealtimeChoice(None, "none", 3)
    assert choose_realtime_command([], 2, 10, None) == RealtimeChoice(None, "none", 0)
    # a failsafe command never passes for the step's own answer, even with its step id
    assert choose_realtime_command([cmd(10, GimbalMode.FAILSAFE)], 2, 10, 9).kind == "failsafe"


# ---- a one-way outage: the controller hears nothing, the simulator still hears the controller ----------------------
def test_one_way_outage_the_simulator_flies_the_failsafe_commands(tmp_path):
    rtf, steps, dark_s = 2.0, 120, 1.5  # the outage: 1.5 s of wall clock = 30 control periods at rtf 2
    row = lossy_link_run(tmp_path / "blackout", drop=0.0, delay_ms=0.0, steps=steps, rtf=rtf, blackout=(1.0, dark_s))
    rows = read_rows(tmp_path / "blackout")
    modes = np.array([int(r["cmd_mode"]) for r in rows])
    # the steps flown on failsafe commands, in clusters (on a busy machine a period may see none, and hold): the
    # largest is the outage less the watchdog's 3 periods
    failsafe = np.flatnonzero(modes == GimbalMode.FAILSAFE)
    clusters = np.split(failsafe, np.flatnonzero(np.diff(failsafe) > 3) + 1)
    block = max(clusters, key=len)
    window = np.arange(block[0], block[-1] + 1)
    periods = round(dark_s * rtf / 0.1)
    assert row["relay_blacked_out"] > 0 and row["watchdog_trips"] >= 1
    assert periods - 8 <= len(window) <= periods + 2 and len(block) >= 0.6 * len(window)
    assert GimbalMode.TRACK not in modes[window]  # the controller, hearing nothing, never sent a tracking command
    outage = [rows[k] for k in window]
    assert all(int(r["in_image"]) for r in outage)  # pointing at the prediction, zoomed out: the target stays in view
    assert float(outage[-1]["zoom"]) < float(outage[0]["zoom"])
    tail = rows[-25:]  # after it, the controller is back in charge and tracking
    assert all(int(r["cmd_mode"]) == GimbalMode.TRACK and int(r["in_image"]) for r in tail)


# ---- a lossy, slow link ----------------------------------------------------------------------------------------------
def test_relay_between_the_processes_drops_delays_and_the_loop_rides_it_out(tmp_path):
    # at 1x real time (100 ms a period): at 2x a machine with two other busy processes missed 67 of 80 commands
    row = lossy_link_run(tmp_path / "lossy", drop=0.2, delay_ms=20.0, steps=80, rtf=1.0)
    assert 0.12 < row["relay_dropped"] / row["relay_received"] < 0.28
    # a state or its command lost is a step without its own command: 1 - 0.8² = 36 % of them, and a few more whose
    # round trip (2 x 20 ms + the decision) does not fit the 100 ms period on a loaded machine
    assert 0.2 * row["steps"] < row["commands_missed"] < 0.7 * row["steps"]
    assert row["lost_frames_percent"] < 10.0


@pytest.mark.slow
def test_lossy_link_table(capsys):
    rows = lossy_link_table(steps=200, rtf=1.0)
    with capsys.disabled():
        print("\n" + format_table(rows))
    by = {(r["drop_percent"], r["delay_ms"]): r for r in rows}
    steps = by[(0.0, 0.0)]["steps"]
    assert by[(0.0, 0.0)]["commands_missed"] <= 0.02 * steps
    for delay in (0.0, 20.0):  # the round trip fits the 100 ms period: only losses cost steps
        assert (
            by[(20.0, delay)]["commands_missed"]
            > by[(5.0, delay)]["commands_missed"]
            > by[(0.0, delay)]["commands_missed"]
        )
    # 2 x 50 ms cannot fit a 100 ms period: every command is a step late, and applied as such unless lost
    assert all(by[(drop, 50.0)]["commands_missed"] >= 0.95 * steps for drop in (0.0, 5.0, 20.0))
    assert by[(20.0, 50.0)]["commands_late"] < by[(0.0, 50.0)]["commands_late"]
    assert all(r["lost_frames_percent"] < 50.0 for r in rows)


# ---- kill -9 the recorder mid-flight ---------------------------------------------------------------------------------
def test_recorder_killed_mid_flight_leaves_a_tlog_that_replays_and_summarises(tmp_path):
    endpoint, port = f"tcp/127.0.0.1:{free_port()}", free_udp_port()
    tlog = tmp_path / "flight.tlog"
    with processes() as children:
        recorder = subprocess.Popen([PY, "-m", "ground_station", "record", str(tlog), "--listen",
                                     f"udpin:127.0.0.1:{port}", "--quiet"], cwd=REPO)  # fmt: skip
        children.append(recorder)
        mavlink_out = f"udpout:127.0.0.1:{port}"
        children.append(start_firmware(endpoint, tmp_path / "fw.log", "--mavlink-out", mavlink_out))
        sim = subprocess.Popen(
            [PY, "-m", "sim_bridge", "--steps", "200", "--rtf", "20", "--endpoint", endpoint, "--out",
             str(tmp_path / "run"), "--mavlink-out", mavlink_out], cwd=REPO, stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        children.append(sim)
        deadline = time.monotonic() + 60
        while (not tlog.exists() or tlog.stat().st_size < 20_000) and time.monotonic() < deadline:
            time.sleep(0.02)
        recorder.send_signal(signal.SIGKILL)
        recorder.wait()
        _, err = sim.communicate(timeout=60)
    assert sim.returncode == 0, err  # the vehicle does not care that its ground station died
    contents = parse_tlog(tlog.read_bytes())
    assert len(contents.records) > 100 and contents.bad_records == 0
    assert contents.truncated_bytes < MAX_RECORD  # at most the record in flight
    summary = subprocess.run([PY, "-m", "ground_station", "summary", str(tlog), "--out", str(tmp_path / "gs")],
                             cwd=REPO, capture_output=True, text=True, timeout=120)  # fmt: skip
    assert summary.returncode == 0, summary.stderr
    metrics = json.loads((tmp_path / "gs" / "gs_summary.json").read_text())
    assert metrics["duration_sim_s"] > 1.0
    replay = subprocess.run([PY, "-m", "ground_station", "replay", str(tlog), "--speed", "0"], cwd=REPO,
                            capture_output=True, text=True, timeout=120)  # fmt: skip
    assert replay.returncode == 0 and f"replayed {len(contents.records)} records" in replay.stderr
