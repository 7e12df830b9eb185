"""The onboard controller as a node: watchdog and failsafe (in-process with a synthetic clock, and through the
process with its detection latency), malformed Zenoh payloads, the policy's NaN fallback, MAVLink signing, all
against the real simulator's physics."""

from __future__ import annotations

import math
import os
import struct
import threading
import time

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")

from benchmarks.faults import BusSimulator, failsafe_detection_latency, firmware_counters, processes, start_firmware
from firmware_sim.controllers import make_controller
from firmware_sim.failsafe import dead_reckoned
from firmware_sim.onboard import OnboardController
from firmware_sim.watchdog import Watchdog
from ground_station import commands
from ground_station.link import GroundLink, mavlink
from ground_station.telemetry import TelemetryState
from kurl_msgs.config import load_config
from kurl_msgs.wire import HEADER, CameraState, GimbalMode, TrackingState
from sim_bridge.hil import free_port
from tests.mavproxy_helper import free_udp_port
from tests.onnx_fixtures import build_gru_policy

KEY = bytes(range(32))
OTHER_KEY = bytes(range(1, 33))


@pytest.fixture(scope="module")
def cfg():
    return load_config()


@pytest.fixture(scope="module")
def simulator(cfg, tmp_path_factory):
    from sim_bridge.simulator import Simulator

    sim = Simulator(cfg, output_dir=tmp_path_factory.mktemp("jsbsim"))
    sim.reset(seed=3)
    sim.recognize()  # the one-time initialisation, once for the module
    return sim


def fly(sim, onboard: OnboardController, steps: int, t: float, period: float = 0.1) -> float:
    """Close the loop in-process for `steps` periods from clock time `t`; returns the clock after them."""
    for _ in range(steps):
        onboard.on_uav_state(sim.uav_state().encode())
        cmd = onboard.on_camera_state(sim.camera_state().encode(), now=t)
        assert cmd is not None and cmd.mode == GimbalMode.TRACK
        sim.step([cmd.pitch_deg, cmd.yaw_deg, cmd.roll_deg, cmd.zoom])
        t += period
    return t


def outage(sim, onboard: OnboardController, t_last: float, seconds: float, period: float = 0.1) -> list:
    """The simulator keeps flying while the controller hears nothing; whatever it commands is applied."""
    applied, setpoint = [], sim.truth.gimbal_state.copy()
    for j in range(1, round(seconds / period) + 1):
        cmd = onboard.poll_watchdog(t_last + j * period)
        if cmd is not None:
            applied.append(cmd)
            setpoint = np.array([cmd.pitch_deg, cmd.yaw_deg, cmd.roll_deg, cmd.zoom])
        sim.step(setpoint)
    return applied


# ---- in-process, on a synthetic clock ------------------------------------------------------------------------------
def test_watchdog_is_armed_by_the_first_state_and_trips_at_its_timeout():
    dog = Watchdog(0.3)
    assert not dog.expired(100.0) and dog.remaining_s(100.0) is None
    dog.feed(10.0)
    assert not dog.expired(10.299) and dog.expired(10.3)
    assert dog.remaining_s(10.1) == pytest.approx(0.2) and dog.silence_s(10.5) == pytest.approx(0.5)
    for bad in (0.0, -1.0, math.nan, math.inf):
        with pytest.raises(ValueError):
            Watchdog(bad)


def test_failsafe_points_at_the_prediction_zooms_out_and_resumes(cfg, simulator):
    sim = simulator
    sim.reset(seed=3)
    # time_scale 0.8: a period is 0.125 s of wall clock, so every clock value below is exact in binary
    onboard = OnboardController(cfg, make_controller("kalman", cfg), time_scale=0.8)
    period = 0.125
    assert onboard.watchdog.timeout_s == 3 * period  # three control periods
    t_last = fly(sim, onboard, 80, t=0.0, period=period) - period
    assert sim.truth.in_image and onboard.tracking == TrackingState.TRACKING
    assert onboard.poll_watchdog(t_last + 3 * period - 0.001) is None and not onboard.in_failsafe
    applied = outage(sim, onboard, t_last, 40 * period, period)  # 4 s of simulated flight
    assert onboard.in_failsafe and onboard.counters.watchdog_trips == 1
    assert onboard.status().tracking == TrackingState.FAILSAFE and onboard.status().watchdog_trips == 1
    # the first failsafe command leaves at the timeout, then one per control period
    assert len(applied) == 38 and all(c.mode == GimbalMode.FAILSAFE for c in applied)
    assert all(c.zoom == cfg.camera.search_zoom for c in applied)
    assert [c.sim_time_us - onboard.last_camera.sim_time_us for c in applied][:3] == [300_000, 400_000, 500_000]
    level, text = onboard.events[0]
    assert level == "warning" and text.startswith("failsafe: no camera state for 0.375 s (watchdog 0.375 s)")
    # after 4 s without a single report the prediction still has the target near the optical axis, while the
    # orbit turns the line of sight ~1.7°/s (a held gimbal would be ~7° off and, zoomed in, long out of the image)
    assert sim.truth.in_image and sim.truth.pointing_error_deg < 1.0
    onboard.on_uav_state(sim.uav_state().encode())
    back = t_last + 40.5 * period
    cmd = onboard.on_camera_state(sim.camera_state().encode(), now=back)
    assert cmd.mode == GimbalMode.TRACK and not onboard.in_failsafe
    assert onboard.status().tracking != TrackingState.FAILSAFE
    outage_s = back - (t_last + 3 * period)
    assert onboard.events[-1] == ("notice", f"camera states back after {outage_s:.2f} s in failsafe: control resumed")
    assert onboard.counters.watchdog_trips == 1


def test_an_episode_end_disarms_the_watchdog_until_the_next_episode(cfg, simulator):
    # between episodes and after a run's last one the simulator is silent by design: no failsafe, no trip; the next
    # episode's first state re-arms the watchdog, and a stream that stops mid-episode still trips it
    sim = simulator
    sim.reset(seed=5)
    onboard = OnboardController(cfg, make_controller("kalman", cfg), time_scale=1.0)
    t = fly(sim, onboard, 10, t=0.0)
    onboard.on_uav_state(sim.uav_state().encode())
    cmd = onboard.on_camera_state(sim.camera_state(last_step=True).encode(), now=t)
    assert cmd is not None and cmd.mode == GimbalMode.TRACK
    assert all(onboard.poll_watchdog(t + s) is None for s in (0.31, 1.0, 60.0))
    assert not onboard.in_failsafe and onboard.counters.watchdog_trips == 0 and onboard.wait_s(t + 60.0) > 0
    sim.reset(seed=6, episode=1)
    t = fly(sim, onboard, 3, t=t + 60.0) - 0.1
    assert onboard.poll_watchdog(t + 0.29) is None
    assert onboard.poll_watchdog(t + 0.31).mode == GimbalMode.FAILSAFE and onboard.counters.watchdog_trips == 1


def test_without_an_estimate_the_failsafe_holds_the_bearing_and_zooms_out(cfg, simulator):
    sim = simulator
    sim.reset(seed=4)
    onboard = OnboardController(cfg, make_controller("pid", cfg), time_scale=1.0)
    t_last = fly(sim, onboard, 20, t=0.0) - 0.1
    held = onboard.last_setpoint.copy()
    cmd = onboard.poll_watchdog(t_last + 0.31)
    assert cmd.mode == GimbalMode.FAILSAFE
    assert (cmd.pitch_deg, cmd.yaw_deg, cmd.zoom) == pytest.approx((held[0], held[1], cfg.camera.search_zoom))


def test_the_failsafe_dead_reckons_the_uav(simulator):
    uav = simulator.uav_state()
    later = dead_reckoned(uav, 2.0)
    assert later.north_m == pytest.approx(uav.north_m + 2 * uav.vn_mps)
    assert later.east_m == pytest.approx(uav.east_m + 2 * uav.ve_mps)
    assert later.sim_time_us == uav.sim_time_us + 2_000_000 and later.yaw_rad == uav.yaw_rad


# ---- through the process ---------------------------------------------------------------------------------------------
def test_failsafe_detection_latency_through_the_process():
    result = failsafe_detection_latency(trials=3, rtf=1.0, steps_between=5)
    print(f"\nfailsafe detection latency (watchdog 300 ms): {[round(x * 1e3, 1) for x in result['latencies_s']]} ms")
    # never early (the send time is read after put() returns, when the state may already be in: 2 ms of slack); on
    # time up to the scheduler: a few milliseconds on an idle machine, tens on a loaded shared one
    latencies = sorted(result["latencies_s"])
    assert latencies[0] >= 0.298 and latencies[1] < 0.34 and latencies[-1] < 0.6, result
    assert result["watchdog_trips"] == [1, 2, 3] and result["resumed"] == 3
    assert result["failsafe_commands"] >= 3 * 3 and result["failsafe_zoom_max"] == load_config().camera.search_zoom


def _mavlink_ground(port: int) -> GroundLink:
    return GroundLink(f"udpin:127.0.0.1:{port}")


def _collect(link: GroundLink, state: TelemetryState, seconds: float) -> list:
    packets = []
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        for p in link.receive(0.05):
            state.apply(p.msg, p.wall_us / 1e6)
            packets.append(p)
    return packets


def _texts(packets) -> list[tuple[int, str]]:
    return [(p.msg.severity, p.msg.text) for p in packets if p.msg.get_type() == "STATUSTEXT"]


def test_garbage_is_counted_never_answered_and_failsafe_shows_on_mavlink(tmp_path):
    """One controller process: malformed and stale camera/UAV payloads between good ones, then an outage."""
    endpoint, gcs_port = f"tcp/127.0.0.1:{free_port()}", free_udp_port()
    rtf = 2.0
    period = 0.1 / rtf
    good = CameraState(0, 0).encode()
    nan_state, far_zoom = bytearray(good), bytearray(good)
    struct.pack_into("<f", nan_state, HEADER.size, math.nan)  # pitch_deg
    struct.pack_into("<f", far_zoom, HEADER.size + 12, 5000.0)  # zoom, outside 1..1000
    garbage = [
        b"", b"\x01", bytes(200), good[:-1], good + b"\x00", bytes([9]) + good[1:], bytes([1, 3]) + good[2:],
        bytes(nan_state), bytes(far_zoom),
    ]  # fmt: skip
    with processes() as children, _mavlink_ground(gcs_port) as ground:
        bus = BusSimulator(endpoint)
        try:
            children.append(start_firmware(endpoint, tmp_path / "fw.log", "--rtf", str(rtf), "--mavlink-out",
                                           f"udpout:127.0.0.1:{gcs_port}"))  # fmt: skip
            bus.wait_for_controller()
            for _ in range(3):
                assert bus.step(1.0) is not None
            sent = 0
            for payload in garbage:
                bus.put_raw("camera", payload)
                bus.put_raw("uav", payload)
                sent += 2
                assert bus.step(1.0) is not None  # the good state after it is answered
            for _ in range(2):
                bus.put_raw("camera", bus.last_camera_payload)  # a step already answered, again: stale
                sent += 1
            assert bus.step(1.0) is not None
            status = bus.wait_status(lambda s: s.rx_rejected >= sent, 2.0)
            assert status is not None and status[1].rx_rejected == sent
            assert [c for c in bus.drain_other_commands() if c.mode != GimbalMode.FAILSAFE] == []
            state = TelemetryState()

            def fly_and_listen(steps: int) -> list:
                packets = []
                for _ in range(steps):
                    assert bus.step(1.0) is not None
                    packets += _collect(ground, state, period)
                return packets

            assert fly_and_listen(4) and state.tracking in ("TRACKING", "COASTING")
            # outage: the states stop; MAVLink shows the failsafe within the watchdog (150 ms at rtf 2)
            bus.drain_other_commands()
            stopped_at = time.monotonic()
            during = _collect(ground, state, 0.6)
            assert state.tracking == "FAILSAFE"
            warnings = [t for s, t in _texts(during) if s == mavlink.MAV_SEVERITY_WARNING]
            assert any(t.startswith("failsafe: no camera state for 0.15") for t in warnings), _texts(during)
            heartbeat_states = {p.msg.system_status for p in during if p.msg.get_type() == "HEARTBEAT"}
            assert heartbeat_states <= {mavlink.MAV_STATE_CRITICAL}
            failsafe = [c for c in bus.drain_other_commands() if c.mode == GimbalMode.FAILSAFE]
            assert len(failsafe) >= (time.monotonic() - stopped_at - 0.15) / period - 2
            after = fly_and_listen(5)
            assert state.tracking in ("TRACKING", "COASTING")
            assert any(t.startswith("camera states back after") for _, t in _texts(after)), _texts(after)
        finally:
            bus.close()
    counters = firmware_counters((tmp_path / "fw.log").read_text())
    assert counters["rx_rejected"] == sent and counters["watchdog_trips"] >= 1 and counters["controller_faults"] == 0


def test_policy_nan_falls_back_to_kalman_through_the_process(tmp_path, cfg):
    hold = np.zeros((4, 5))
    hold[:, 2] = 50.0  # the policy always holds: the target stays in view but for the loss window
    model = build_gru_policy(tmp_path / "nan_when_lost.onnx", cfg, nan_output="when_lost", logit_bias=hold).path
    endpoint, gcs_port = f"tcp/127.0.0.1:{free_port()}", free_udp_port()
    loss_cfg = cfg.with_overrides(loss={"start_step": 6, "steps": 8})
    statuses = []
    with processes() as children, _mavlink_ground(gcs_port) as ground:
        bus = BusSimulator(endpoint, loss_cfg, seed=5)
        try:
            children.append(start_firmware(endpoint, tmp_path / "fw.log", "--model", str(model), "--mavlink-out",
                                           f"udpout:127.0.0.1:{gcs_port}", controller="onnx"))  # fmt: skip
            bus.wait_for_controller()
            for _ in range(20):
                assert bus.step(2.0) is not None  # finite commands, decoded and range-checked by the wire format
                hit = bus.wait_status(lambda s, k=bus.sim.truth.step - 1: s.step_id == k, 1.0)
                statuses.append(hit[1])
            state = TelemetryState()  # reassembles chunked STATUSTEXT
            _collect(ground, state, 0.3)
        finally:
            bus.close()
    active = [s.fallback_active for s in statuses]
    lost = [loss_cfg.loss.lost(s.step_id) for s in statuses]
    assert active == [int(x) for x in lost]  # the policy's NaN while the target is lost, and only then
    assert statuses[-1].fallbacks == loss_cfg.loss.steps
    texts = [text for _, _, text in state.statustexts]
    assert "policy fallback to kalman: non-finite policy output" in texts and "policy back in control" in texts


def test_only_signed_commands_move_the_real_firmware(tmp_path):
    endpoint, gcs_port = f"tcp/127.0.0.1:{free_port()}", free_udp_port()
    modes: list[int] = []
    done = threading.Event()
    with processes() as children, GroundLink(f"udpin:127.0.0.1:{gcs_port}", signing_key=KEY) as ground:
        bus = BusSimulator(endpoint)

        def control_loop() -> None:  # the simulator side, at the real-time rate of rtf 2
            while not done.is_set():
                cmd = bus.step(1.0)
                if cmd is not None:
                    modes.append(cmd.mode)
                time.sleep(0.05)

        loop = threading.Thread(target=control_loop, daemon=True)
        try:
            children.append(start_firmware(endpoint, tmp_path / "fw.log", "--rtf", "2", "--signing-key", KEY.hex(),
                                           "--mavlink-out", f"udpout:127.0.0.1:{gcs_port}"))  # fmt: skip
            bus.wait_for_controller()
            loop.start()
            state = TelemetryState()
            _collect(ground, state, 0.5)
            camera_port = ground.route(1, 100)[0][1]

            def attempt(key: bytes | None) -> list:
                with GroundLink(f"udpout:127.0.0.1:{camera_port}", signing_key=key) as sender:
                    sender.send(commands.stop_tracking().build(0), 1, 100)
                got = _collect(ground, state, 0.5)
                return [p.msg for p in got if p.msg.get_type() == "COMMAND_ACK"]

            assert attempt(None) == [] and attempt(OTHER_KEY) == []
            refused_modes = set(modes)
            acks = attempt(KEY)
            deadline = time.monotonic() + 10.0  # until the simulator side has a command of the new mode
            while not (modes and modes[-1] == GimbalMode.HOLD) and time.monotonic() < deadline:
                time.sleep(0.01)
        finally:
            done.set()
            loop.join(5)
            bus.close()
    assert refused_modes == {GimbalMode.TRACK}  # unsigned and wrongly signed: nothing changed
    assert [(a.command, a.result) for a in acks] == [
        (mavlink.MAV_CMD_CAMERA_STOP_TRACKING, mavlink.MAV_RESULT_ACCEPTED)
    ]
    assert modes[-1] == GimbalMode.HOLD
