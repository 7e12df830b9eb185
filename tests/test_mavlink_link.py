"""The vehicle's MAVLink components (autopilot, camera) against the ground station's link: telemetry, commands,
routing, signing, malformed input; and the shared kurl_msgs.mavlink. Everything on 127.0.0.1 with OS-chosen ports."""

from __future__ import annotations

import math
import os
import socket
import struct
import subprocess
import sys
import threading
import time
from collections import Counter

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_sim.gimbal_manager import GimbalControl
from firmware_sim.mavlink_camera import CameraComponent, OperatorCommand
from ground_station import commands
from ground_station.link import GroundLink, Packet
from ground_station.telemetry import TelemetryState
from kurl_msgs.mavlink import (
    CONTROLLER_ALIASES,
    CONTROLLER_NAMES,
    CONTROLLER_PARAM,
    PARAM_INTEGER_RANGES,
    SIGNING_EPOCH_S,
    SIGNING_KEY_ENV,
    TRACKING_STATES,
    DatagramParser,
    Periodic,
    VehicleEndpoint,
    char_field,
    controller_label,
    controller_param_value,
    decode_param_value,
    encode_param_value,
    enum_name,
    euler_deg_to_quaternion,
    mavlink,
    parse_signing_key,
    percent_to_zoom,
    quaternion_to_euler_deg,
    signing_key_from,
    signing_timestamp,
    tracking_state,
    tracking_status_flags,
    zoom_to_percent,
)
from kurl_msgs.mavlink_services import MessageSchedule
from sim_bridge.mavlink_autopilot import AutopilotLink, body_rates
from tests.mavproxy_helper import AIRSPEED_MPS, ORBIT_RADIUS_M, REPO, camera_sample, drive_vehicle, fake_uav

KEY = bytes(range(32))
OTHER_KEY = bytes(range(1, 33))


@pytest.fixture
def ground():
    link = GroundLink("udpin:127.0.0.1:0")
    yield link
    link.close()


def url_of(link: GroundLink) -> str:
    return f"udpout:127.0.0.1:{link.local_address[1]}"


def collect(link: GroundLink, quiet_s: float = 0.15, limit_s: float = 3.0) -> list[Packet]:
    """Everything that arrives until the link has been quiet for `quiet_s`."""
    packets: list[Packet] = []
    deadline = time.monotonic() + limit_s
    while time.monotonic() < deadline:
        got = link.receive(quiet_s)
        if not got:
            break
        packets.extend(got)
    return packets


def of_type(packets: list[Packet], kind: str) -> list:
    return [p.msg for p in packets if p.msg.get_type() == kind]


def of_kind(messages: list, kind: str) -> list:
    return [m for m in messages if m.get_type() == kind]


def announce(camera: CameraComponent, sim_time_us: int = 0, tracking: str = "idle") -> None:
    """One control step of camera telemetry (its heartbeat teaches the ground station the camera's address); while
    tracking the tracker is in charge (mode "track"), else the operator holds the gimbal."""
    camera.update(
        sim_time_us, pitch_deg=-12.0, yaw_deg=40.0, roll_deg=0.0, zoom=50.0, tracking=tracking, target_x_norm=0.5,
        target_y_norm=0.5, recognition_prob=0.2, cle_px=3.0, loop_time_us=150.0, controller="pid",
        gimbal_mode="track" if tracking in ("tracking", "coasting") else "hold",
    )  # fmt: skip


class CameraLoop:
    """Drives a CameraComponent from a thread the way the onboard control loop would (update, then poll)."""

    def __init__(self, camera: CameraComponent, tracking: str = "idle") -> None:
        self.camera, self.tracking = camera, tracking
        self.commands: list[OperatorCommand] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        step = 0
        while not self._stop.is_set():
            announce(self.camera, step * 100_000, self.tracking)
            self.commands.extend(self.camera.poll())
            step += 1
            time.sleep(0.01)

    def __enter__(self) -> CameraLoop:
        self._thread.start()
        return self

    def __exit__(self, *_exc: object) -> None:
        self._stop.set()
        self._thread.join(5.0)


# ---- rate limiting on simulation time ---------------------------------------------------------------------------
def test_periodic_is_due_once_per_period_of_sim_time():
    ticks = Periodic(100_000)
    assert ticks.due(0)
    assert not ticks.due(50_000)
    assert ticks.due(99_999)  # a rounding shortfall of a microsecond does not skip a slot
    assert not ticks.due(150_000)
    assert ticks.due(200_000)
    assert ticks.due(0)  # time went back: a new episode restarts the schedule
    assert ticks.due(10_000_000) and not ticks.due(10_050_000)  # after a gap: restart, no burst
    one_hz = Periodic(1_000_000)
    assert sum(one_hz.due(k * 100_000) for k in range(100)) == 10  # 10 s of 0.1 s steps
    fast = Periodic(100_000)
    assert sum(fast.due(k * 25_000) for k in range(400)) == 100  # a caller at 40 Hz still gets 10 Hz


# ---- the shared module: kurl_msgs.mavlink --------------------------------------------------------------------------
def test_only_kurl_msgs_mavlink_needs_pymavlink_and_the_simulator_needs_no_onboard_code():
    probe = (
        "import sys, os\n"
        "import kurl_msgs, kurl_msgs.bus, kurl_msgs.config, kurl_msgs.geometry, kurl_msgs.keys, kurl_msgs.layout\n"
        "import kurl_msgs.wire\n"
        "assert 'pymavlink' not in sys.modules and 'MAVLINK20' not in os.environ\n"
        "import sim_bridge.mavlink_autopilot\n"
        "assert os.environ['MAVLINK20'] == '1'\n"
        "print(sorted({m.split('.')[0] for m in sys.modules} & {'firmware_sim', 'ground_station'}))\n"
        "import ground_station.__main__\n"
        "assert 'pymavlink.mavutil' not in sys.modules  # loaded by the first connection, not by an import\n"
        "from kurl_msgs.mavlink import mavlink, mavutil\n"
        "mavutil.set_dialect('common')\n"
        "assert mavutil.mavlink is mavlink and mavlink.WIRE_PROTOCOL_VERSION == '2.0'\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "MAVLINK20"}
    result = subprocess.run(
        [sys.executable, "-c", probe], cwd=REPO, env=env, capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "[]"


def test_signing_key_from_option_then_environment():
    hex_key = KEY.hex()
    assert parse_signing_key(f" {hex_key.upper()}\n") == KEY
    assert signing_key_from(hex_key, {}) == KEY
    assert signing_key_from(None, {SIGNING_KEY_ENV: OTHER_KEY.hex()}) == OTHER_KEY
    assert signing_key_from(hex_key, {SIGNING_KEY_ENV: OTHER_KEY.hex()}) == KEY  # the option wins
    assert signing_key_from(None, {}) is None and signing_key_from("", {SIGNING_KEY_ENV: hex_key}) is None
    with pytest.raises(ValueError, match="not hex"):
        parse_signing_key("zz" * 32)
    with pytest.raises(ValueError, match="32 bytes"):
        signing_key_from(None, {SIGNING_KEY_ENV: "abcd"})
    # 10 µs units of wall-clock time since 2015-01-01; a clock before that epoch does not go negative
    assert signing_timestamp(SIGNING_EPOCH_S + 1.5) == 150_000 and signing_timestamp(0.0) == 0
    assert abs(signing_timestamp() - (time.time() - SIGNING_EPOCH_S) * 1e5) < 1e5


def test_datagram_parser_counts_truncated_and_damaged_packets_and_recovers():
    sender = mavlink.MAVLink(None, 1, 100)
    first = bytes(mavlink.MAVLink_heartbeat_message(30, 8, 0, 0, 4, 3).pack(sender))
    second = bytes(mavlink.MAVLink_named_value_float_message(700, b"p", 0.5).pack(sender))
    parser = DatagramParser()
    good, bad = parser.parse(first + second)  # two packets in one datagram
    assert [m.get_type() for m in good] == ["HEARTBEAT", "NAMED_VALUE_FLOAT"] and bad == []
    good, bad = parser.parse(first[:-3])  # cut short: one bad packet, nothing decoded
    assert good == [] and [b.reason for b in bad] == ["truncated packet"]
    good, bad = parser.parse(second)  # the leftover did not glue onto the next datagram
    assert [m.get_type() for m in good] == ["NAMED_VALUE_FLOAT"] and bad == []
    corrupted = bytearray(first)
    corrupted[-1] ^= 0xFF
    good, bad = parser.parse(bytes(corrupted) + second)  # bad CRC: counted, the next packet still decodes
    assert [m.get_type() for m in good] == ["NAMED_VALUE_FLOAT"] and len(bad) == 1


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=300))
def test_datagram_parser_never_raises_and_leaves_nothing_behind(noise):
    parser = DatagramParser()
    good, bad = parser.parse(noise)
    assert all(m.get_type() != "BAD_DATA" for m in good) and all(b.get_type() == "BAD_DATA" for b in bad)
    packet = bytes(mavlink.MAVLink_heartbeat_message(30, 8, 0, 0, 4, 3).pack(mavlink.MAVLink(None, 1, 100)))
    assert [m.get_type() for m in parser.parse(packet)[0]] == ["HEARTBEAT"]


def test_vehicle_endpoint_sends_a_step_as_one_datagram():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as ground_socket:
        ground_socket.bind(("127.0.0.1", 0))
        ground_socket.settimeout(2.0)
        endpoint = VehicleEndpoint(f"udpout:127.0.0.1:{ground_socket.getsockname()[1]}", 1, 100, signing_key=KEY)
        endpoint.mav.heartbeat_send(30, 8, 0, 0, 4)
        endpoint.mav.named_value_float_send(0, b"p", 0.25)
        endpoint.flush()
        endpoint.flush()  # nothing pending: nothing sent
        datagram, source = ground_socket.recvfrom(65535)
        ground_socket.settimeout(0.1)
        with pytest.raises(TimeoutError):
            ground_socket.recvfrom(65535)
        ground_socket.sendto(b"request", source)
        time.sleep(0.05)
        inbound = list(endpoint.datagrams())
        sent_from = endpoint.local_address
        endpoint.close()
    assert source[1] == sent_from[1] and endpoint.signed and inbound == [b"request"]
    good, bad = DatagramParser().parse(datagram)
    assert [m.get_type() for m in good] == ["HEARTBEAT", "NAMED_VALUE_FLOAT"] and bad == []
    assert all(m.get_msgbuf()[2] & mavlink.MAVLINK_IFLAG_SIGNED for m in good)  # incompat_flags: signed


def test_quaternion_to_euler_agrees_with_pymavlink_and_survives_what_a_peer_sends():
    from pymavlink.quaternion import QuaternionBase

    # hand-computed: a 90° yaw is (cos 45°, 0, 0, sin 45°); straight down is pitch −90° (the gimbal-lock case: all yaw)
    half = math.sqrt(0.5)
    assert quaternion_to_euler_deg([half, 0.0, 0.0, half]) == pytest.approx((0.0, 0.0, 90.0))
    assert quaternion_to_euler_deg([half, 0.0, -half, 0.0]) == pytest.approx((0.0, -90.0, 0.0), abs=1e-6)
    for roll, pitch, yaw in ((2.0, -35.0, 120.0), (-170.0, 80.0, -95.0), (30.0, -89.9, 45.0), (10.0, 89.99, 40.0)):
        q = euler_deg_to_quaternion(roll, pitch, yaw)
        expected = [math.degrees(v) for v in QuaternionBase(q).euler]
        assert quaternion_to_euler_deg(q) == pytest.approx(expected, abs=1e-6)
    # at ±90° only yaw ∓ roll is defined; pymavlink's yaw straight down is rounding noise (its terms cancel)
    assert quaternion_to_euler_deg(euler_deg_to_quaternion(10.0, 90.0, 40.0)) == pytest.approx(
        (0.0, 90.0, 30.0), abs=1e-4
    )
    for roll, yaw in ((0.0, 170.0), (10.0, 40.0), (-30.0, -100.0)):
        got = quaternion_to_euler_deg(euler_deg_to_quaternion(roll, -90.0, yaw))
        assert got == pytest.approx((0.0, -90.0, yaw + roll), abs=1e-4)
    # a quaternion a peer rounded or scaled is the same rotation; one that is not a rotation is NaNs, not an exception
    assert quaternion_to_euler_deg([2.0 * v for v in euler_deg_to_quaternion(2.0, -35.0, 120.0)]) == pytest.approx(
        (2.0, -35.0, 120.0)
    )
    for garbage in ([math.nan] * 4, [0.0] * 4, [math.inf, 0.0, 0.0, 0.0]):
        assert all(math.isnan(v) for v in quaternion_to_euler_deg(garbage))
    # the ground station's telemetry: an unset attitude is unknown, and the next good one is read
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=mavlink.MAV_COMP_ID_GIMBAL)
    state = TelemetryState(system_id=1)
    for q, pitch in (([math.nan] * 4, None), (euler_deg_to_quaternion(0.0, -40.0, 10.0), -40.0)):
        msg = mavlink.MAVLink_gimbal_device_attitude_status_message(1, 0, 0, mavlink.GIMBAL_DEVICE_FLAGS_YAW_IN_EARTH_FRAME,
                                                                    q, 0, 0, 0, 0, 0)  # fmt: skip
        state.apply(mav.parse_char(msg.pack(mav)), 1.0)
        assert state.gimbal_pitch_deg == (None if pitch is None else pytest.approx(pitch, abs=1e-4))


def test_encodings_round_trip():
    for state in TRACKING_STATES:
        assert tracking_state(tracking_status_flags(state)) == state
    for name in (*CONTROLLER_NAMES, "KURL", "Kalman"):
        assert controller_label(controller_param_value(name)) == CONTROLLER_ALIASES.get(name.lower(), name.lower())
    assert controller_param_value("mpc") == -1.0 and controller_label(-1.0) == "unknown (-1)"
    assert controller_label(math.nan) == "unknown (nan)"  # garbage from a peer, not an exception
    assert percent_to_zoom(zoom_to_percent(123.0, (10.0, 400.0)), (10.0, 400.0)) == pytest.approx(123.0)
    assert zoom_to_percent(1000.0, (10.0, 400.0)) == 100.0 and zoom_to_percent(1.0, (10.0, 400.0)) == 0.0
    q = euler_deg_to_quaternion(2.0, -35.0, 120.0)
    assert quaternion_to_euler_deg(q) == pytest.approx((2.0, -35.0, 120.0))
    assert sum(v * v for v in q) == pytest.approx(1.0)
    assert char_field(b"KURL_CTRL\x00\x00\x00") == "KURL_CTRL" == char_field("KURL_CTRL")
    assert enum_name("MAV_RESULT", mavlink.MAV_RESULT_DENIED) == "DENIED" and enum_name("MAV_TYPE", 30) == "CAMERA"
    assert enum_name("MAV_RESULT", mavlink.MAV_RESULT_ENUM_END) == str(mavlink.MAV_RESULT_ENUM_END)


# ---- autopilot telemetry ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("dt_s", [0.1, 0.05])
def test_autopilot_sends_a_real_autopilots_stream_on_sim_time(ground, dt_s):
    autopilot = AutopilotLink(url_of(ground))
    steps = round(10.0 / dt_s)
    for k in range(steps):  # 10 s of simulation, in a few milliseconds of wall time
        autopilot.update(round(k * dt_s * 1e6), fake_uav(k * dt_s))
    packets = collect(ground)
    autopilot.close()
    counts = Counter(p.msg.get_type() for p in packets)
    assert counts == {
        "HEARTBEAT": 10, "SYS_STATUS": 10, "BATTERY_STATUS": 10, "HOME_POSITION": 1, "GLOBAL_POSITION_INT": 100,
        "ATTITUDE": 100, "VFR_HUD": 100,
    }  # fmt: skip
    assert {(p.msg.get_srcSystem(), p.msg.get_srcComponent()) for p in packets} == {(1, 1)}
    heartbeat = of_type(packets, "HEARTBEAT")[0]
    assert heartbeat.type == mavlink.MAV_TYPE_FIXED_WING and heartbeat.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    position = of_type(packets, "GLOBAL_POSITION_INT")[-1]
    t_last = position.time_boot_ms / 1000.0
    assert t_last == pytest.approx(9.9, abs=dt_s)  # time fields are simulation time
    uav = fake_uav(t_last)
    assert position.lat == round(uav.lat_deg * 1e7) and position.lon == round(uav.lon_deg * 1e7)
    assert position.relative_alt == 300_000 and position.alt == round(uav.alt_msl_m * 1000)
    assert position.hdg == round(uav.heading_deg * 100) % 36000
    assert math.hypot(position.vx, position.vy) == pytest.approx(AIRSPEED_MPS * 100, abs=2)
    hud = of_type(packets, "VFR_HUD")[-1]
    assert (
        hud.airspeed == pytest.approx(45.0) and hud.throttle == 62 and hud.groundspeed == pytest.approx(45.0, rel=1e-3)
    )
    attitude = of_type(packets, "ATTITUDE")[-1]
    # a steady coordinated turn: body rates q = ω sin φ, r = ω cos φ from the Euler-rate kinematics
    omega, roll = AIRSPEED_MPS / ORBIT_RADIUS_M, uav.roll_rad
    assert attitude.rollspeed == pytest.approx(0.0, abs=1e-3)
    assert attitude.yawspeed == pytest.approx(omega * math.cos(roll), rel=1e-2)
    assert attitude.pitchspeed == pytest.approx(omega * math.sin(roll), rel=1e-2)
    state = TelemetryState()
    for p in packets:
        state.apply(p.msg, p.wall_us / 1e6)
    assert state.components[(1, 1)].lost == 0 and state.components[(1, 1)].received == 331
    # the payload battery: a 4S pack a ground station shows as such, draining at the payload's load
    status, battery = of_type(packets, "SYS_STATUS")[-1], of_type(packets, "BATTERY_STATUS")[-1]
    assert status.onboard_control_sensors_present & mavlink.MAV_SYS_STATUS_SENSOR_BATTERY
    assert 14_000 < status.voltage_battery < 16_800 and status.current_battery == 320
    assert 0 < status.battery_remaining <= 100 and battery.battery_remaining == status.battery_remaining
    assert battery.voltages[:4] == [round(status.voltage_battery / 4)] * 4 and battery.voltages[4] == 0xFFFF
    assert battery.current_consumed == round(3.2 * 9.0 / 3.6)  # mAh by the last report, 9 s after the first step
    home = of_type(packets, "HOME_POSITION")[0]
    assert (home.latitude, home.longitude, home.altitude) == (360_000_000, -1_150_000_000, 700_000)


def test_body_rates_kinematics():
    assert body_rates((0.0, 0.0, 0.0), (0.1, 0.2, 0.3)) == pytest.approx((0.1, 0.2, 0.3))
    p, q, r = body_rates((0.0, math.radians(90.0), 0.0), (0.0, 0.0, 1.0))
    assert (p, q, r) == pytest.approx((-1.0, 0.0, 0.0), abs=1e-12)  # at 90° pitch yawing is rolling


# ---- camera telemetry ----------------------------------------------------------------------------------------------
def test_camera_reports_gimbal_tracking_zoom_and_values(ground):
    camera = CameraComponent(url_of(ground))
    autopilot = AutopilotLink(url_of(ground))
    drive_vehicle(autopilot, camera, 50, coasting=range(20, 30))
    for tracking in ("failsafe", "idle"):
        camera.update(
            5_000_000 if tracking == "failsafe" else 5_100_000, pitch_deg=-5.0, yaw_deg=170.0, roll_deg=1.0,
            zoom=10.0, tracking=tracking, target_x_norm=None, target_y_norm=None, recognition_prob=None,
            cle_px=None, loop_time_us=90.0, controller="kalman",
        )  # fmt: skip
    packets = [p for p in collect(ground) if p.msg.get_srcComponent() == 100]
    camera.close()
    autopilot.close()
    counts = Counter(p.msg.get_type() for p in packets)
    assert counts["HEARTBEAT"] == 6 and counts["GIMBAL_DEVICE_ATTITUDE_STATUS"] == 52
    assert counts["CAMERA_TRACKING_IMAGE_STATUS"] == 52 and counts["NAMED_VALUE_FLOAT"] == 3 * 52
    flags = [m.tracking_status for m in of_type(packets, "CAMERA_TRACKING_IMAGE_STATUS")]
    active, coasting = mavlink.CAMERA_TRACKING_STATUS_FLAGS_ACTIVE, mavlink.CAMERA_TRACKING_STATUS_FLAGS_COASTING
    assert flags[:20] == [active] * 20 and flags[20:30] == [active | coasting] * 10 and flags[30:50] == [active] * 20
    assert (
        flags[50] & mavlink.CAMERA_TRACKING_STATUS_FLAGS_ERROR
        and flags[51] == mavlink.CAMERA_TRACKING_STATUS_FLAGS_IDLE
    )
    # gimbal attitude: the quaternion decodes to the angles reported
    gimbal = of_type(packets, "GIMBAL_DEVICE_ATTITUDE_STATUS")
    sample = camera_sample(7, 0.7)
    roll, pitch, yaw = quaternion_to_euler_deg(gimbal[7].q)
    assert (pitch, yaw, roll) == pytest.approx((sample.pitch_deg, sample.yaw_deg, 0.0), abs=1e-6)
    assert gimbal[7].time_boot_ms == 700 and gimbal[7].flags & mavlink.GIMBAL_DEVICE_FLAGS_YAW_IN_EARTH_FRAME
    # named values: p, CLE, loop time; unknown while coasting (NaN)
    values = of_type(packets, "NAMED_VALUE_FLOAT")
    by_name = {name: [m.value for m in values if m.name == name] for name in ("p", "cle_px", "loop_us")}
    assert by_name["cle_px"][16] == 16.0 and math.isnan(by_name["cle_px"][25]) and math.isnan(by_name["p"][25])
    assert by_name["p"][10] == pytest.approx(0.11) and by_name["loop_us"][0] == 180.0
    # zoom as percent of the range, sent when it moves
    settings = of_type(packets, "CAMERA_SETTINGS")
    assert settings[1].zoomLevel == pytest.approx(zoom_to_percent(50.5, (10.0, 400.0)), abs=1e-4)
    assert settings[-1].zoomLevel == 0.0
    # the active controller, as the KURL_CTRL parameter, when it changes
    params = [(m.param_id, decode_param_value(m.param_value, m.param_type)) for m in of_type(packets, "PARAM_VALUE")]
    assert params == [(CONTROLLER_PARAM, 2.0), (CONTROLLER_PARAM, 1.0)]  # integers travel byte-wise
    assert of_type(packets, "PARAM_VALUE")[0].param_value == encode_param_value(2, mavlink.MAV_PARAM_TYPE_INT8)


def test_long_statustext_is_chunked_and_reassembled(ground):
    camera = CameraComponent(url_of(ground))
    text = "failsafe entered: no camera state for 0.5 s, pointing at the Kalman prediction and zooming out"
    camera.statustext("controller switched to kalman")
    camera.statustext(text, severity=mavlink.MAV_SEVERITY_WARNING)
    packets = collect(ground)
    camera.close()
    assert len(of_type(packets, "STATUSTEXT")) == 3
    state = TelemetryState()
    for p in packets:
        state.apply(p.msg, p.wall_us / 1e6)
    assert [(sev, t) for _, sev, t in state.statustexts] == [(6, "controller switched to kalman"), (4, text)]


# ---- routing -----------------------------------------------------------------------------------------------------
def test_ground_station_routes_each_command_to_the_component_it_targets(ground):
    autopilot, camera = AutopilotLink(url_of(ground)), CameraComponent(url_of(ground))
    drive_vehicle(autopilot, camera, 3)
    collect(ground)
    assert set(ground.routes) == {(1, 1), (1, 100)}
    assert ground.routes[(1, 1)] != ground.routes[(1, 100)]  # two sockets, two addresses
    stop = commands.stop_tracking().build(0)
    ground.send(stop, 1, 100)
    time.sleep(0.05)
    polled = drive_vehicle(autopilot, camera, 1, start_step=3)
    assert polled == [OperatorCommand("stop_tracking", {})]
    ground.send(stop, 1, 1)  # the camera's command on the autopilot's address: neither acts on it
    time.sleep(0.05)
    assert drive_vehicle(autopilot, camera, 1, start_step=4) == []
    assert autopilot.commands_accepted == autopilot.commands_refused == 0
    acks = of_type(collect(ground), "COMMAND_ACK")
    assert [(a.get_srcComponent(), a.command, a.result, a.target_system, a.target_component) for a in acks] == [
        (100, mavlink.MAV_CMD_CAMERA_STOP_TRACKING, mavlink.MAV_RESULT_ACCEPTED, 255, 190)
    ]
    autopilot.close()
    camera.close()


def test_relay_out_link_routes_a_second_ground_station_to_the_vehicle():
    second = GroundLink("udpin:127.0.0.1:0")
    first = GroundLink("udpin:127.0.0.1:0", outs=[f"udpout:127.0.0.1:{second.local_address[1]}"])
    camera = CameraComponent(url_of(first))
    relaying = threading.Event()
    relaying.set()

    def relay() -> None:
        while relaying.is_set():
            first.receive(0.02)

    with CameraLoop(camera) as loop:
        relay_thread = threading.Thread(target=relay, daemon=True)
        relay_thread.start()
        outcome = commands.run_command(second, commands.set_zoom(25.0), timeout_s=3.0)
        time.sleep(0.05)
        relaying.clear()
        relay_thread.join(2.0)
    camera.close()
    first.close()
    second.close()
    assert outcome.ok, outcome.message
    assert loop.commands == [OperatorCommand("set_zoom", {"zoom_percent": 25.0, "zoom": pytest.approx(107.5)})]
    assert first.relayed >= 1


# ---- every command, with its acknowledgement -----------------------------------------------------------------------
@pytest.mark.parametrize(
    ("request_", "expected"),
    [
        (commands.track_point(0.25, 0.75), OperatorCommand("track_point", {"x": 0.25, "y": 0.75, "radius": 0.0})),
        (commands.stop_tracking(), OperatorCommand("stop_tracking", {})),
        (commands.set_zoom(40.0), OperatorCommand("set_zoom", {"zoom_percent": 40.0, "zoom": 166.0})),
        (
            commands.point_gimbal(-10.0, 30.0),
            OperatorCommand("set_pitch_yaw", {"pitch_deg": -10.0, "yaw_deg": 30.0, "frame": "earth"}),
        ),
        (commands.select_controller("kalman"), OperatorCommand("select_controller", {"controller": "kalman"})),
        (commands.select_controller("KURL"), OperatorCommand("select_controller", {"controller": "onnx"})),
        (commands.request_camera_information(), None),
    ],
    ids=["track", "stop", "zoom", "point", "controller", "controller_alias", "camera_information"],
)
def test_command_round_trip_with_ack(ground, request_, expected):
    camera = CameraComponent(url_of(ground))
    received: list[Packet] = []
    with CameraLoop(camera) as loop:
        outcome = commands.run_command(ground, request_, timeout_s=3.0, on_packet=lambda m, t: received.append(m))
        deadline = time.monotonic() + 2.0  # a requested message follows its acknowledgement
        while expected is None and time.monotonic() < deadline and not of_kind(received, "CAMERA_INFORMATION"):
            received += [p.msg for p in ground.receive(0.05)]
    camera.close()
    assert outcome.ok, outcome.message
    assert outcome.attempts == 1
    if expected is None:
        info = of_kind(received, "CAMERA_INFORMATION")
        assert info and (info[0].resolution_h, info[0].resolution_v) == (1024, 768)
        assert info[0].flags & mavlink.CAMERA_CAP_FLAGS_HAS_TRACKING_POINT
        assert loop.commands == []
    else:
        assert len(loop.commands) == 1 and loop.commands[0].kind == expected.kind
        for key, value in expected.values.items():
            got = loop.commands[0].values[key]
            assert got == (pytest.approx(value, abs=1e-5) if isinstance(value, float) else value), key
    assert camera.commands_accepted == 1 and camera.commands_refused == 0 and camera.rejected_unsigned == 0


@pytest.mark.parametrize(
    ("request_", "tracking", "result"),
    [
        (commands.point_gimbal(-10.0, 30.0), "tracking", mavlink.MAV_RESULT_TEMPORARILY_REJECTED),
        (commands.set_zoom(150.0), "idle", mavlink.MAV_RESULT_DENIED),
        (commands.track_point(1.5, 0.5), "idle", mavlink.MAV_RESULT_DENIED),
        (commands._command_long(1, 100, mavlink.MAV_CMD_DO_SET_SERVO, 1, 1500), "idle", mavlink.MAV_RESULT_UNSUPPORTED),
    ],
    ids=["point_while_tracking", "zoom_out_of_range", "track_outside_image", "unsupported"],
)
def test_refused_commands_are_acknowledged_with_the_reason(ground, request_, tracking, result):
    camera = CameraComponent(url_of(ground))
    with CameraLoop(camera, tracking=tracking) as loop:
        outcome = commands.run_command(ground, request_, timeout_s=3.0)
    camera.close()
    assert not outcome.ok and outcome.reply is not None and outcome.reply.result == result
    assert loop.commands == [] and camera.commands_refused == 1


def test_refused_controller_choice_echoes_the_current_value(ground):
    camera = CameraComponent(url_of(ground))
    bad = commands.select_controller("pid")
    bad = commands.OperatorRequest(
        "PARAM_SET KURL_CTRL=7",
        lambda _c: mavlink.MAVLink_param_set_message(
            1, 100, CONTROLLER_PARAM.encode(), 7.0, mavlink.MAV_PARAM_TYPE_INT8
        ),
        bad.answer,
        lambda msg: msg.param_value == 7.0,
        bad.describe_answer,
    )
    with CameraLoop(camera) as loop:
        outcome = commands.run_command(ground, bad, timeout_s=3.0)
    camera.close()
    assert not outcome.ok and outcome.reply.param_value == 0.0 and "pid" in outcome.message
    assert loop.commands == []


def test_timeout_gives_a_clear_error_when_no_vehicle_answers(ground):
    started = time.monotonic()
    outcome = commands.run_command(ground, commands.stop_tracking(), timeout_s=0.4)
    assert not outcome.ok and outcome.reply is None and time.monotonic() - started < 1.0
    assert "timeout" in outcome.message and "1:100 not heard" in outcome.message


# ---- signing ------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("camera_key", "gs_key", "accepted", "wrong_signature"),
    [
        (KEY, KEY, True, False),
        (KEY, None, False, False),
        (KEY, OTHER_KEY, False, True),
        (None, KEY, True, False),  # signing off on the vehicle: signed commands are simply accepted
        (None, None, True, False),
    ],
    ids=["signed", "unsigned_refused", "wrong_key_refused", "vehicle_signing_off", "all_off"],
)
def test_signing(camera_key, gs_key, accepted, wrong_signature):
    link = GroundLink("udpin:127.0.0.1:0", signing_key=gs_key)
    camera = CameraComponent(url_of(link), signing_key=camera_key)
    with CameraLoop(camera) as loop:
        # several attempts (a retry every 0.5 s) reach the camera before the 1.2 s timeout
        seen: list[bytes] = []
        outcome = commands.run_command(
            link,
            commands.set_zoom(60.0),
            timeout_s=1.2,
            retry_s=0.5,
            on_packet=lambda m, t: seen.append(m.get_msgbuf()),
        )
    seen += [p.raw for p in collect(link)]
    link.close()
    camera.close()
    assert outcome.ok is accepted, outcome.message
    refused = 0 if accepted else outcome.attempts  # every attempt refused and counted
    assert outcome.attempts >= 1 and camera.rejected_unsigned == refused
    assert camera.rejected_bad_signature == (refused if wrong_signature else 0)
    assert [c.kind for c in loop.commands] == (["set_zoom"] if accepted else [])
    if not accepted:
        assert "signing key" in outcome.message
    # a vehicle with a key signs its telemetry too (incompat_flags bit 0)
    signed = {bool(raw[2] & mavlink.MAVLINK_IFLAG_SIGNED) for raw in seen}
    assert signed == {camera_key is not None}


def test_a_replayed_signed_command_is_refused():
    signed_link = GroundLink("udpin:127.0.0.1:0", signing_key=KEY)
    camera = CameraComponent(url_of(signed_link), signing_key=KEY)
    announce(camera)
    collect(signed_link)
    sniffer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sniffer.bind(("127.0.0.1", 0))
    camera_address = signed_link.routes[(1, 100)]
    signed_link.routes[(1, 100)] = sniffer.getsockname()  # capture the signed packet on its way
    signed_link.send(commands.stop_tracking().build(0), 1, 100)
    captured, _ = sniffer.recvfrom(512)
    for _ in range(2):  # the genuine packet, then the same bytes again
        sniffer.sendto(captured, camera_address)
    time.sleep(0.05)
    polled = camera.poll()
    sniffer.close()
    signed_link.close()
    camera.close()
    assert polled == [OperatorCommand("stop_tracking", {})]
    assert camera.rejected_unsigned == 1 and camera.rejected_bad_signature == 1


# ---- malformed input -------------------------------------------------------------------------------------------------
def test_camera_counts_malformed_packets_and_keeps_working(ground):
    import random

    camera = CameraComponent(url_of(ground))
    announce(camera)
    collect(ground)
    rng = random.Random(4)
    good = bytes(commands.stop_tracking().build(0).pack(mavlink.MAVLink(None, 255, 190)))
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as attacker:
        address = ground.routes[(1, 100)]
        for _ in range(200):
            attacker.sendto(bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300))), address)
        attacker.sendto(good[: len(good) // 2], address)  # cut short: must not swallow the next datagram
        attacker.sendto(good, address)
        corrupted = bytearray(good)
        corrupted[-1] ^= 0xFF  # bad CRC
        attacker.sendto(bytes(corrupted), address)
        time.sleep(0.1)
    polled = camera.poll()
    camera.close()
    assert polled == [OperatorCommand("stop_tracking", {})]
    assert camera.malformed >= 2


# ---- parameters, message rates, gimbal control ------------------------------------------------------------------------
@pytest.mark.parametrize("param_type", sorted(PARAM_INTEGER_RANGES))
def test_integer_parameters_travel_byte_wise_and_a_cast_value_is_read_as_meant(param_type):
    low, high = PARAM_INTEGER_RANGES[param_type]
    for value in (low, -1 if low < 0 else 0, 0, 1, 2, high):
        raw = encode_param_value(value, param_type)
        assert decode_param_value(raw, param_type) == value
        width = 1 if high <= 0xFF else 2 if high <= 0xFFFF else 4
        data = struct.pack("<f", raw)  # the value's own bytes first, the rest zero
        assert data[:width] == struct.pack("<q", value)[:width] and not any(data[width:])
    with pytest.raises(ValueError):
        encode_param_value(high + 1, param_type)
    with pytest.raises(ValueError):
        encode_param_value(0.5, param_type)
    if high <= 0xFFFF:  # 8 and 16 bits: a C-cast number has bytes a byte-wise one never has
        assert decode_param_value(float(min(high, 100)), param_type) == min(high, 100)
        assert math.isnan(decode_param_value(0.5, param_type)) and math.isnan(decode_param_value(math.inf, param_type))
    assert encode_param_value(2.5, mavlink.MAV_PARAM_TYPE_REAL32) == 2.5


def test_message_schedule_follows_set_message_interval():
    schedule = MessageSchedule({33: 100_000, 242: None}, step_us=100_000)
    due = [t for t in range(0, 2_000_000, 100_000) if schedule.due(33, t)]
    assert len(due) == 20 and not any(schedule.due(242, t) for t in range(0, 500_000, 100_000))
    assert schedule.set_interval(33, 500_000) and schedule.interval_us(33) == 500_000
    assert [t for t in range(2_000_000, 4_000_000, 100_000) if schedule.due(33, t)] == [2_000_000, 2_500_000, 3_000_000,
                                                                                       3_500_000]  # fmt: skip
    assert schedule.set_interval(33, 20_000) and schedule.interval_us(33) == 100_000  # at most once per step
    assert schedule.set_interval(33, -1) and schedule.interval_us(33) == -1 and not schedule.due(33, 5_000_000)
    assert schedule.set_interval(33, 0) and schedule.interval_us(33) == 100_000
    assert schedule.set_interval(242, 1_000_000) and schedule.due(242, 0)
    for bad in (-5.0, math.nan, math.inf):
        assert not schedule.set_interval(33, bad) and schedule.interval_us(33) == 100_000
    assert not schedule.set_interval(30, 0) and schedule.interval_us(30) == 0  # not streamed here: "not available"


def test_gimbal_control_is_taken_released_and_guards_pointing():
    control = GimbalControl()
    qgc, other = (255, 190), (254, 190)
    assert control.may_point(qgc) and control.may_point(other)  # nobody in control: anyone
    assert control.configure((255, 190, -1, -1), qgc) and control.primary == qgc and control.secondary == (0, 0)
    assert control.may_point(qgc) and not control.may_point(other)
    assert control.configure((-1, -1, -2, -2), other) and control.secondary == other and control.may_point(other)
    assert control.configure((-3, -3, -1, -1), other) and control.primary == qgc  # only the holder releases
    assert control.configure((-3, -3, -3, -3), qgc) and control.primary == (0, 0) and control.secondary == other
    for bad in ((300, 1, -1, -1), (math.nan, 1, -1, -1), (1.5, 1, -1, -1), (-3, 5, -1, -1)):
        assert not control.configure(bad, qgc) and control.primary == (0, 0)


def test_other_ground_station_in_control_is_refused_and_set_attitude_carries_roll_and_frame(ground):
    camera = CameraComponent(url_of(ground))
    announce(camera)  # the camera's first datagram gives its socket the port the other station sends to
    other = GroundLink(f"udpout:127.0.0.1:{camera.local_address[1]}", system_id=254)

    def set_attitude(link: GroundLink, roll: float, pitch: float, yaw: float, flags: int) -> None:
        q = euler_deg_to_quaternion(roll, pitch, yaw)
        link.send(mavlink.MAVLink_gimbal_manager_set_attitude_message(1, 100, flags, 1, q, *[math.nan] * 3), 1, 100)

    with CameraLoop(camera) as loop:
        take = commands._command_long(1, 100, mavlink.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE, -2, -2, -1, -1, 0, 0, 1)
        other.send(take.build(0), 1, 100)  # the other station (254) takes primary control
        assert commands.run_command(ground, commands.point_gimbal(-10.0, 30.0), timeout_s=3.0).reply.result == (
            mavlink.MAV_RESULT_DENIED
        )
        set_attitude(other, 5.0, -20.0, 15.0, mavlink.GIMBAL_MANAGER_FLAGS_YAW_IN_VEHICLE_FRAME)
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline and not loop.commands:
            time.sleep(0.01)
    camera.close()
    other.close()
    assert camera.control.primary == (254, 190)
    assert [c.kind for c in loop.commands] == ["set_pitch_yaw"]
    values = loop.commands[0].values
    assert values["frame"] == "vehicle"
    assert (values["roll_deg"], values["pitch_deg"], values["yaw_deg"]) == pytest.approx((5.0, -20.0, 15.0), abs=1e-4)


@pytest.mark.parametrize(
    ("raw", "param_type"),
    [(encode_param_value(1, mavlink.MAV_PARAM_TYPE_INT8), mavlink.MAV_PARAM_TYPE_INT8),
     (1.0, mavlink.MAV_PARAM_TYPE_REAL32), (1.0, mavlink.MAV_PARAM_TYPE_INT8)],
    ids=["byte_wise", "sent_as_real32", "c_cast"],
)  # fmt: skip
def test_controller_choice_is_set_whatever_the_ground_stations_integer_convention(ground, raw, param_type):
    camera = CameraComponent(url_of(ground))
    request = commands.select_controller("kalman")
    request = commands.OperatorRequest(
        "PARAM_SET KURL_CTRL=1",
        lambda _c: mavlink.MAVLink_param_set_message(1, 100, CONTROLLER_PARAM.encode(), raw, param_type),
        request.answer, request.accepted, request.describe_answer,
    )  # fmt: skip
    with CameraLoop(camera) as loop:
        outcome = commands.run_command(ground, request, timeout_s=3.0)
    camera.close()
    assert outcome.ok, outcome.message
    assert loop.commands == [OperatorCommand("select_controller", {"controller": "kalman"})]


def test_a_signing_autopilot_takes_parameter_changes_only_signed(ground):
    signed = GroundLink("udpin:127.0.0.1:0", signing_key=KEY)
    autopilot, camera = AutopilotLink(url_of(ground), signing_key=KEY), CameraComponent(url_of(ground))
    drive_vehicle(autopilot, camera, 1)  # its heartbeat teaches the ground station its address
    camera.close()
    collect(ground)
    address = ground.routes[(1, 1)]
    for link in (ground, signed):
        link.routes[(1, 1)] = address
        link.send(mavlink.MAVLink_param_set_message(1, 1, b"AIRSPEED_MPS", 50.0, mavlink.MAV_PARAM_TYPE_REAL32), 1, 1)
        time.sleep(0.05)
        autopilot.poll()
        if link is ground:
            assert autopilot.parameters.value("AIRSPEED_MPS") == 45.0 and autopilot.rejected_unsigned == 1
    assert autopilot.parameters.value("AIRSPEED_MPS") == 50.0 and autopilot.commands_accepted == 1
    autopilot.close()
    signed.close()


def test_the_simulator_refuses_a_malformed_signing_key_clearly():
    result = subprocess.run([sys.executable, "-m", "sim_bridge", "--steps", "1"], cwd=REPO, capture_output=True,
                            text=True, timeout=120, env={**os.environ, SIGNING_KEY_ENV: "abcd"})  # fmt: skip
    assert result.returncode == 2 and "32 bytes" in result.stderr


def test_a_controller_this_vehicle_cannot_run_is_refused_up_front(ground):
    camera = CameraComponent(url_of(ground), controllers=("pid", "kalman"))  # started without a policy model
    with CameraLoop(camera) as loop:
        refused = commands.run_command(ground, commands.select_controller("onnx"), timeout_s=3.0)
        accepted = commands.run_command(ground, commands.select_controller("kalman"), timeout_s=3.0)
    camera.close()
    assert not refused.ok and "pid" in refused.message  # the echo: the controller still held
    assert accepted.ok and loop.commands == [OperatorCommand("select_controller", {"controller": "kalman"})]
