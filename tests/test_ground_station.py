"""The ground station: dashboard text from a state, tlog record/replay, SIGTERM safety, summary plots, the CLI."""

from __future__ import annotations

import json
import os
import random
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from firmware_sim.mavlink_camera import CameraComponent
from ground_station.__main__ import main as gs_main
from ground_station.dashboard import dashboard_text
from ground_station.link import GroundLink
from ground_station.summary import estimate_target_track, extract_series, summarize, with_gaps
from ground_station.telemetry import TelemetryState, alerts
from ground_station.tlog import STAMP, TlogWriter, parse_tlog, read_tlog
from kurl_msgs.config import load_config
from kurl_msgs.mavlink import mavlink, mavutil
from sim_bridge.mavlink_autopilot import AutopilotLink
from tests.mavproxy_helper import REPO, drive_vehicle, fake_uav, free_udp_port, target_position

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


# ---- helpers -----------------------------------------------------------------------------------------------------
def packed(system: int, component: int, *messages: mavlink.MAVLink_message, skip_seq: int = 0) -> list:
    """Messages as a component would send them (header, sequence numbers), decoded as the ground station sees them."""
    sender, parser = mavlink.MAVLink(None, system, component), mavlink.MAVLink(None)
    decoded = []
    for msg in messages:
        sender.seq = (sender.seq + skip_seq) % 256
        buf = msg.pack(sender)
        sender.seq = (sender.seq + 1) % 256
        decoded.append(parser.decode(bytearray(buf)))
    return decoded


def record_link(steps: int, coasting: range = range(0), path: Path | None = None, episodes: int = 1):
    """Fly `steps` control steps per episode through the two link classes into a GroundLink; (packets, tlog path)."""
    link = GroundLink("udpin:127.0.0.1:0")
    url = f"udpout:127.0.0.1:{link.local_address[1]}"
    autopilot, camera = AutopilotLink(url), CameraComponent(url)
    writer = TlogWriter(path) if path is not None else None
    packets = []
    for _ in range(episodes):  # each episode restarts simulation time at 0, as `just hil` does
        for chunk in range(0, steps, 10):
            drive_vehicle(autopilot, camera, min(10, steps - chunk), start_step=chunk, coasting=coasting)
            got = link.receive(0.005)
            packets.extend(got)
            if writer is not None:
                writer.write((p.wall_us, p.raw) for p in got)
    time.sleep(0.05)
    while got := link.receive(0.05):
        packets.extend(got)
        if writer is not None:
            writer.write((p.wall_us, p.raw) for p in got)
    if writer is not None:
        writer.close()
    for closable in (autopilot, camera, link):
        closable.close()
    return packets


def gs_cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "ground_station", *args]


def wait_for(predicate, timeout_s: float, poll=None) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        if poll is not None:
            poll()
        else:
            time.sleep(0.02)
    return predicate()


def records_in(path: Path) -> int:
    return len(read_tlog(path).records) if path.exists() else 0


class Flight:
    """Both vehicle components sending fake flight to `url`, `steps` control steps per `fly` (commands not read)."""

    def __init__(self, url: str) -> None:
        self.autopilot, self.camera = AutopilotLink(url), CameraComponent(url)
        self.step = 0  # the next step to fly

    def fly(self, steps: int = 1, pace_s: float = 0.01) -> None:
        drive_vehicle(self.autopilot, self.camera, steps, start_step=self.step, poll=False)
        self.step += steps
        time.sleep(pace_s)

    def close(self) -> None:
        self.autopilot.close()
        self.camera.close()


# ---- dashboard -----------------------------------------------------------------------------------------------------
def demo_state() -> TelemetryState:
    state = TelemetryState()
    autopilot = packed(
        1, 1,
        mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_FIXED_WING, 0, 0, 0, mavlink.MAV_STATE_ACTIVE, 3),
        mavlink.MAVLink_global_position_int_message(12_300, 473_977_420, 85_455_940, 788_000, 300_400, 4500, 0, 0, 9000),
        mavlink.MAVLink_attitude_message(12_300, 0.137, 0.03, 1.57, 0.0, 0.0, 0.03),
        mavlink.MAVLink_vfr_hud_message(45.2, 44.8, 90, 62, 788.0, -0.4),
    )  # fmt: skip
    q = [0.9537169507482269, 0.0, -0.3007057995042731, 0.0]  # pitch -35°, yaw 0, roll 0
    camera = packed(
        1, 100,
        mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_CAMERA, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 4, 3),
        mavlink.MAVLink_gimbal_device_attitude_status_message(
            0, 0, 12_300, mavlink.GIMBAL_DEVICE_FLAGS_YAW_IN_EARTH_FRAME, q, 0, 0, 0, 0, float("nan"), float("nan"), 1),
        mavlink.MAVLink_camera_settings_message(12_300, 1, 12.5, float("nan")),
        mavlink.MAVLink_camera_tracking_image_status_message(
            mavlink.CAMERA_TRACKING_STATUS_FLAGS_ACTIVE | mavlink.CAMERA_TRACKING_STATUS_FLAGS_COASTING, 1, 4,
            0.515, 0.49, float("nan"), *[float("nan")] * 4),
        mavlink.MAVLink_named_value_float_message(12_300, b"p", 0.187),
        mavlink.MAVLink_named_value_float_message(12_300, b"cle_px", 23.4),
        mavlink.MAVLink_named_value_float_message(12_300, b"loop_us", 212.0),
        mavlink.MAVLink_param_value_message(b"KURL_CTRL", 1.0, mavlink.MAV_PARAM_TYPE_INT8, 1, 0),
        mavlink.MAVLink_statustext_message(4, b"target lost: coasting on Kalman prediction", 0, 0),
        skip_seq=1,  # every other sequence number missing: 50 % packet loss on the camera link
    )  # fmt: skip
    for msg in autopilot:
        state.apply(msg, 1000.0)
    for msg in camera:
        state.apply(msg, 1000.5)
    return state


def test_dashboard_text_shows_the_vehicle_camera_links_and_alerts():
    state = demo_state()
    text = dashboard_text(state, now_s=1001.0, width=120)
    for expected in (
        "47.397742, 8.545594",  # position
        "788.0 m",  # alt MSL
        "300.4 m",  # alt AGL
        "45.2 m/s",  # airspeed
        "-35.00°",  # gimbal pitch from the quaternion
        "12.5 % of range",  # zoom
        "0.515, 0.490",  # tracked point
        "0.187",  # p
        "23.4 px",  # CLE
        "212 µs",  # loop time
        "kalman",  # controller from KURL_CTRL
        "COASTING",
        "TARGET LOST",
        "1:1 autopilot",
        "1:100 camera",
        "[WARN] target lost: coasting on Kalman prediction",
        "sim time 12.3 s",
    ):
        assert expected in text, expected
    links = {line.split()[0]: line.split() for line in text.splitlines() if line.strip().startswith("1:")}
    assert links["1:1"][3:5] == ["1.0", "s"]  # heartbeat age at now = 1001.0
    assert links["1:100"][5:9] == ["9", "8", "47.1", "%"]  # 9 received, 8 lost by sequence numbers
    assert "LINK LOST" not in text


def test_dashboard_alerts_on_link_loss_and_failsafe():
    state = demo_state()
    later = dashboard_text(state, now_s=1006.5, width=120)
    assert "LINK LOST 1:1 autopilot: no heartbeat for 6.5 s" in later
    assert "LINK LOST 1:100 camera: no heartbeat for 6.0 s" in later
    failsafe = packed(1, 100, mavlink.MAVLink_camera_tracking_image_status_message(
        mavlink.CAMERA_TRACKING_STATUS_FLAGS_ERROR, 0, 0, *[float("nan")] * 7))  # fmt: skip
    state.apply(failsafe[0], 1001.0)
    assert alerts(state, 1001.0) == ["FAILSAFE: controller has no camera data, pointing at the prediction"]
    assert alerts(TelemetryState(), 0.0) == ["NO VEHICLE: nothing received yet"]
    # a heartbeat after a long silence counts one link loss
    state.apply(packed(1, 1, mavlink.MAVLink_heartbeat_message(1, 0, 0, 0, 4, 3))[0], 1010.0)
    assert state.components[(1, 1)].link_losses == 1


# ---- tlog: record, replay, damage --------------------------------------------------------------------------------
def test_record_replay_round_trip_is_identical(tmp_path):
    path = tmp_path / "run.tlog"
    packets = record_link(60, coasting=range(20, 30), path=path)
    contents = read_tlog(path)
    assert contents.bad_records == 0 and contents.truncated_bytes == 0
    assert [(r.stamp_us, r.raw) for r in contents.records] == [(p.wall_us, p.raw) for p in packets]
    live, replayed = TelemetryState(), TelemetryState()
    for p in packets:
        live.apply(p.msg, p.wall_us / 1e6)
    for r in contents.records:
        replayed.apply(r.msg, r.stamp_us / 1e6)
    now = contents.records[-1].stamp_us / 1e6
    assert dashboard_text(replayed, now) == dashboard_text(live, now)
    # pymavlink's own tlog reader agrees
    log = mavutil.mavlink_connection(str(path), dialect="common")
    types = []
    while (msg := log.recv_match()) is not None:
        types.append(msg.get_type())
    log.close()
    assert types == [r.msg.get_type() for r in contents.records]
    # and the CLI replays it through the dashboard, as fast as possible
    result = subprocess.run(
        gs_cli("replay", str(path), "--speed", "0"), cwd=REPO, capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 0, result.stderr
    assert f"replayed {len(packets)} records" in result.stderr and "1:100 camera" in result.stdout


def test_truncated_and_corrupt_tlogs_are_read_up_to_the_damage(tmp_path):
    path = tmp_path / "run.tlog"
    record_link(20, path=path)
    data = path.read_bytes()
    whole = parse_tlog(data)
    cut = parse_tlog(data[:-7])  # the recorder died in the middle of its last record
    assert len(cut.records) == len(whole.records) - 1 and cut.truncated_bytes > 0
    second = STAMP.size + len(whole.records[0].raw)
    corrupt = bytearray(data)
    corrupt[second + STAMP.size] = 0x42  # the second record's packet marker destroyed
    damaged = parse_tlog(bytes(corrupt))
    assert damaged.bad_records >= 1
    assert [r.raw for r in damaged.records][1:] == [r.raw for r in whole.records][2:]  # resynchronised after it
    assert parse_tlog(b"").records == [] and parse_tlog(b"\x00" * 5).truncated_bytes == 5
    (tmp_path / "cut.tlog").write_bytes(data[: len(data) // 2 + 3])
    metrics, plots = summarize(tmp_path / "cut.tlog", tmp_path / "cut")
    assert metrics["truncated_bytes"] > 0 and plots
    result = subprocess.run(gs_cli("replay", str(tmp_path / "cut.tlog"), "--speed", "0"), cwd=REPO,
                            capture_output=True, text=True, timeout=60)  # fmt: skip
    assert result.returncode == 0 and "truncated" in result.stderr


def test_replay_and_summary_refuse_what_is_not_a_tlog_clearly_and_write_nothing(tmp_path, capsys):
    text = tmp_path / "notes.txt"
    text.write_text("not a tlog\n" * 50)
    tlog = tmp_path / "run.tlog"
    record_link(5, path=tlog)
    missing = str(tmp_path / "missing.tlog")
    cases = [
        (["replay", missing], "cannot read"),
        (["summary", missing], "cannot read"),
        (["summary", str(text)], "no MAVLink records"),
        (["replay", str(text), "--speed", "0"], "no MAVLink records"),
        (["summary", str(tlog), "--system", "7"], "no messages from system 7 (it holds system 1)"),
    ]
    for argv, reason in cases:
        assert gs_main(argv) == 1, argv
        assert reason in capsys.readouterr().err, argv
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt", "run.tlog"]  # no summary folder for either


@pytest.mark.parametrize("argv, reason", [
    (["monitor", "--listen", "garbage"], "--listen: expected udpin:HOST:PORT or udpout:HOST:PORT"),
    (["record", "x.tlog", "--forward", "udpout:host"], "--out/--forward: expected udpin:HOST:PORT"),
    (["monitor", "--link-timeout", "-1"], "--link-timeout: must be a finite number of seconds > 0"),
    (["cmd", "zoom", "50", "--timeout", "nan"], "--timeout: must be a finite number of seconds > 0"),
    (["cmd", "zoom", "50", "--target", "udp:1"], "--target: expected udpin:HOST:PORT"),
    (["summary", "x.tlog", "--system", "0"], "--system: must be in 1..254"),
])  # fmt: skip
def test_the_command_line_refuses_bad_addresses_and_numbers_before_it_opens_anything(argv, reason, capsys):
    with pytest.raises(SystemExit) as exit_info:
        gs_main(argv)
    assert exit_info.value.code == 64 and reason in capsys.readouterr().err  # 2 is `cmd`'s timeout


@pytest.mark.parametrize("stop_signal", [signal.SIGTERM, signal.SIGKILL], ids=["sigterm", "sigkill"])
def test_recorder_loses_nothing_it_received_when_stopped(tmp_path, stop_signal):
    port, path = free_udp_port(), tmp_path / "rec.tlog"
    recorder = subprocess.Popen(gs_cli("record", str(path), "--listen", f"udpin:127.0.0.1:{port}"), cwd=REPO,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip
    flight = Flight(f"udpout:127.0.0.1:{port}")
    try:
        assert wait_for(lambda: records_in(path) > 0, 20.0, poll=flight.fly), "recorder did not start"
        flight.fly(100, pace_s=0.0)
        last_step = flight.step - 1
        # everything sent is in the file before the signal: flushed per datagram, readable while recording
        assert wait_for(lambda: _holds_step(path, last_step), 10.0)
        before = read_tlog(path)
        recorder.send_signal(stop_signal)
        _, stderr = recorder.communicate(timeout=10)
    finally:
        if recorder.poll() is None:
            recorder.kill()
        flight.close()
    after = read_tlog(path)
    assert [r.raw for r in after.records] == [r.raw for r in before.records]
    assert after.truncated_bytes == 0 and after.bad_records == 0
    state = TelemetryState()
    for r in after.records:
        state.apply(r.msg, r.stamp_us / 1e6)
    assert all(link.lost == 0 for link in state.components.values())  # nothing missing in between
    assert state.message_counts["GLOBAL_POSITION_INT"] >= 100
    # ... up to the very last step sent before the signal
    last_times = {r.msg.get_srcComponent(): r.msg.time_boot_ms for r in after.records if hasattr(r.msg, "time_boot_ms")}
    assert last_times == {1: last_step * 100, 100: last_step * 100}
    if stop_signal == signal.SIGTERM:
        assert recorder.returncode == 0 and f"recorded {len(after.records)} messages" in stderr


def _holds_step(path: Path, step: int) -> bool:
    """The recording has both components' datagrams of control step `step` (the recorder writes whole datagrams)."""
    stamped = {(r.msg.get_srcComponent(), r.msg.time_boot_ms) for r in read_tlog(path).records
               if hasattr(r.msg, "time_boot_ms")}  # fmt: skip
    return {(1, step * 100), (100, step * 100)} <= stamped


def test_random_bytes_on_the_ground_station_port_do_not_crash_it(tmp_path):
    link = GroundLink("udpin:127.0.0.1:0")
    rng = random.Random(7)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as noise:
        for _ in range(300):
            noise.sendto(bytes(rng.randrange(256) for _ in range(rng.randrange(1, 400))), link.local_address)
        noise.sendto(b"\xfd\xff" + bytes(20), link.local_address)  # a header promising more than arrives
        time.sleep(0.05)
        garbage = link.receive(0.1)
        camera = CameraComponent(f"udpout:127.0.0.1:{link.local_address[1]}")
        camera.statustext("still here")
        time.sleep(0.05)
        valid = link.receive(0.2)
    camera.close()
    link.close()
    assert link.malformed >= 300
    assert all(p.msg.get_type() != "BAD_DATA" for p in garbage)
    assert [p.msg.text for p in valid if p.msg.get_type() == "STATUSTEXT"] == ["still here"]


# ---- summary -----------------------------------------------------------------------------------------------------
def test_summary_of_a_recorded_flight_writes_metrics_and_plots(tmp_path, capsys):
    path = tmp_path / "flight.tlog"
    record_link(300, coasting=range(100, 120), path=path)
    assert gs_main(["summary", str(path), "--out", str(tmp_path / "out")]) == 0
    printed = capsys.readouterr().out
    assert "CLE median / p90" in printed and "wrote" in printed
    plots = sorted((tmp_path / "out").glob("*.png"))
    assert [p.name for p in plots] == ["cle.png", "ground_track.png", "zoom_p.png"]
    for plot in plots:
        data = plot.read_bytes()
        assert data.startswith(PNG_MAGIC) and len(data) > 20_000
    metrics = json.loads((tmp_path / "out" / "gs_summary.json").read_text())
    # the statistics of exactly the values the camera sent (CLE = step % 17 while tracking, p = 0.1 + step/1000)
    sent_cle = np.array([k % 17 for k in range(300) if k not in range(100, 120)], dtype=float)
    assert metrics["cle_px_median"] == pytest.approx(np.median(sent_cle))
    assert metrics["cle_px_p90"] == pytest.approx(np.percentile(sent_cle, 90))
    sent_p = np.array([0.1 + 0.001 * k for k in range(300) if k not in range(100, 120)])
    assert metrics["p_mean"] == pytest.approx(sent_p.mean(), abs=1e-6)
    assert metrics["time_coasting_s"] == pytest.approx(2.0, abs=1e-6)
    assert metrics["duration_sim_s"] == pytest.approx(29.9, abs=1e-6) and metrics["episodes"] == 1
    assert metrics["messages"]["GLOBAL_POSITION_INT"] == 300 and metrics["link_losses"] == 0
    assert all(info["lost"] == 0 for info in metrics["components"].values())


def test_plots_break_a_line_only_where_its_stream_went_silent():
    periodic = [(0.1 * k, 1.0) for k in range(10)] + [(2.0, 1.0), (2.1, 1.0)]
    t, _ = with_gaps(periodic)  # 10 Hz: the 1.1 s without a sample is a gap
    assert np.isnan(t).sum() == 1 and np.isnan(t[10]) and t[11] == 2.0
    # CAMERA_SETTINGS: at every zoom move and once a second while the zoom holds; a hold is not a gap, a silence is
    on_change = [(0.0, 10.0), (0.1, 20.0), (0.2, 30.0), (1.2, 30.0), (2.2, 30.0), (5.0, 40.0)]
    t, v = with_gaps(on_change, longest_s=1.5)
    assert np.isnan(t).sum() == 1 and np.isnan(t[5]) and list(v[:5]) == [10.0, 20.0, 30.0, 30.0, 30.0]


def test_target_track_from_telemetry_lands_on_the_true_target(tmp_path):
    path = tmp_path / "flight.tlog"
    record_link(100, path=path)
    cfg = load_config()
    series = extract_series(read_tlog(path))
    track = estimate_target_track(series, cfg.camera, (cfg.camera.zoom_min, cfg.camera.zoom_max))
    assert len(track) == 100
    # in local east/north from the UAV's first fix: the true target starts 1.5 km south of it
    start = fake_uav(0.0)
    for t_s, east, north in track[::25]:
        truth = target_position(t_s) - np.array(start.pos_ned)
        # metre-level: GLOBAL_POSITION_INT is degE7 / mm, the gimbal quaternion float32
        assert (north, east) == pytest.approx((truth[0], truth[1]), abs=2.0)


def test_summary_lays_episodes_end_to_end(tmp_path):
    path = tmp_path / "two.tlog"
    record_link(50, path=path, episodes=2)
    metrics, _ = summarize(path, tmp_path / "out")
    assert metrics["episodes"] == 2 and metrics["duration_sim_s"] == pytest.approx(9.9, abs=1e-6)


# ---- CLI: cmd and monitor ------------------------------------------------------------------------------------------
def test_cli_cmd_waits_for_the_ack_and_times_out_clearly():
    port = free_udp_port()
    cmd = subprocess.Popen(gs_cli("cmd", "zoom", "40", "--target", f"udpin:127.0.0.1:{port}", "--timeout", "20"),
                           cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip
    camera = CameraComponent(f"udpout:127.0.0.1:{port}")
    autopilot = AutopilotLink(f"udpout:127.0.0.1:{port}")
    polled = []
    step = 0
    try:
        while cmd.poll() is None and step < 2000:
            polled += drive_vehicle(autopilot, camera, 1, start_step=step, gimbal_mode="hold")  # operator's zoom
            step += 1
            time.sleep(0.01)
        stdout, stderr = cmd.communicate(timeout=10)
    finally:
        if cmd.poll() is None:
            cmd.kill()
        camera.close()
        autopilot.close()
    assert cmd.returncode == 0, stderr
    assert "MAV_CMD_SET_CAMERA_ZOOM: ACCEPTED" in stdout
    assert [c.kind for c in polled] == ["set_zoom"] and polled[0].values["zoom_percent"] == 40.0
    silent = subprocess.run(gs_cli("cmd", "stop", "--target", f"udpin:127.0.0.1:{free_udp_port()}", "--timeout", "0.3"),
                            cwd=REPO, capture_output=True, text=True, timeout=60)  # fmt: skip
    assert silent.returncode == 2 and "error: timeout: component 1:100 not heard" in silent.stderr
    bad_key = subprocess.run(gs_cli("cmd", "stop", "--signing-key", "abcd"), cwd=REPO, capture_output=True, text=True,
                             timeout=60)  # fmt: skip
    assert bad_key.returncode == 64 and "32 bytes" in bad_key.stderr


def test_cli_monitor_shows_the_dashboard_and_records(tmp_path):
    port, path = free_udp_port(), tmp_path / "mon.tlog"
    monitor = subprocess.Popen(
        gs_cli("monitor", "--listen", f"udpin:127.0.0.1:{port}", "--record", str(path)), cwd=REPO,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env={**os.environ, "COLUMNS": "120"},
    )  # fmt: skip
    flight = Flight(f"udpout:127.0.0.1:{port}")
    try:
        assert wait_for(lambda: records_in(path) > 50, 20.0, poll=flight.fly)
        monitor.send_signal(signal.SIGTERM)
        stdout, stderr = monitor.communicate(timeout=10)
    finally:
        if monitor.poll() is None:
            monitor.kill()
        flight.close()
    assert monitor.returncode == 0, stderr
    assert "1:100 camera" in stdout and "TRACKING" in stdout and "Vehicle 1:1" in stdout
    assert f"recorded {records_in(path)} messages to {path}" in stdout
