"""What a real ground station sees when it connects to a live `just hil --rtf 1`: the QGroundControl 4 / Mission Planner
connection sequence answered by both components, and gimbal protocol v2 discovery and control down to the gimbal.

The run is the real simulator, controller and MAVLink recorder processes, relayed to this test's ground station
(tests/gcs_station.py). Each step is what those ground stations send, in their order; every answer is checked.
"""

from __future__ import annotations

import itertools
import math

import pytest

from kurl_msgs.config import GimbalConfig, UavConfig
from kurl_msgs.mavlink import (
    CONTROLLER_NAMES,
    MAVLINK_MSG_ID_PROTOCOL_VERSION,
    char_field,
    decode_param_value,
    encode_param_value,
    euler_deg_to_quaternion,
    mavlink,
    quaternion_to_euler_deg,
)
from tests.gcs_station import LiveRun

ACCEPTED, DENIED, UNSUPPORTED = mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_DENIED, mavlink.MAV_RESULT_UNSUPPORTED
TEMPORARILY_REJECTED = mavlink.MAV_RESULT_TEMPORARILY_REJECTED
AUTOPILOT, CAMERA = 1, 100


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    # a committed policy, named: the run's default is the committed learned policy, this test follows the protocol
    run = LiveRun(tmp_path_factory.mktemp("live"), extra=("--controller", "kurl"))
    try:
        run.wait_ready()
        yield run.station
    finally:
        run.stop()


def _ok(answer, what: str):
    ack, reply = answer
    assert ack is not None, f"{what}: no COMMAND_ACK"
    assert ack.result == ACCEPTED, f"{what}: {ack.result}"
    return reply


def _refused(answer, result: int, what: str) -> None:
    ack, _ = answer
    assert ack is not None, f"{what}: no COMMAND_ACK"
    assert ack.result == result, f"{what}: {ack.result}, expected {result}"


def _gaps_ms(station, kind: str, count: int) -> list[int]:
    """The simulation-time gaps between the next `count` + 1 messages of `kind` from the autopilot (the first one
    after a rate change may come at once: it is skipped)."""
    station.drain()
    times = []
    for _ in range(count + 2):
        msg = station.wait_for(lambda m: m.get_type() == kind and m.get_srcComponent() == AUTOPILOT, 10.0)
        assert msg is not None, f"no {kind}"
        times.append(msg.time_boot_ms)
    return [b - a for a, b in itertools.pairwise(times[1:])]


def test_connection_sequence_of_qgroundcontrol_and_mission_planner(live):
    station = live
    # 1. AUTOPILOT_VERSION by MAV_CMD_REQUEST_MESSAGE (QGroundControl) and the older command (Mission Planner)
    version = _ok(station.command(AUTOPILOT, mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
                                  then="AUTOPILOT_VERSION"), "REQUEST_MESSAGE AUTOPILOT_VERSION")  # fmt: skip
    assert version is not None, "AUTOPILOT_VERSION after the ACK"
    caps = version.capabilities
    assert caps & mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2 and caps & mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    assert caps & mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    assert not caps & (
        mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    )
    assert not caps & (mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE | mavlink.MAV_PROTOCOL_CAPABILITY_FTP)
    assert version.flight_sw_version >> 8 == 0x000100  # 0.1.0 of this build
    legacy = _ok(station.command(AUTOPILOT, mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1,
                                 then="AUTOPILOT_VERSION"), "REQUEST_AUTOPILOT_CAPABILITIES")  # fmt: skip
    assert legacy is not None and legacy.capabilities == caps
    # 2. PROTOCOL_VERSION (QGroundControl asks non-ArduPilot autopilots)
    protocol = _ok(station.command(AUTOPILOT, mavlink.MAV_CMD_REQUEST_MESSAGE, MAVLINK_MSG_ID_PROTOCOL_VERSION,
                                   then="PROTOCOL_VERSION"), "REQUEST_MESSAGE PROTOCOL_VERSION")  # fmt: skip
    assert protocol is not None and (protocol.version, protocol.min_version, protocol.max_version) == (200, 200, 200)
    # 3. every parameter of every component, asked of component 0 as QGroundControl does
    params = station.parameters()
    assert set(params) == {AUTOPILOT, CAMERA}, params
    autopilot = params[AUTOPILOT]
    uav = UavConfig()
    assert {name: v[0] for name, v in autopilot.items()} == pytest.approx({
        "ORBIT_RADIUS_M": uav.standoff_radius_m, "ORBIT_ALT_AGL_M": uav.altitude_agl_m,
        "AIRSPEED_MPS": uav.airspeed_mps, "BANK_LIMIT_DEG": uav.max_bank_deg,
    })  # fmt: skip
    assert sorted(v[2] for v in autopilot.values()) == [0, 1, 2, 3] and {v[3] for v in autopilot.values()} == {4}
    assert {v[1] for v in autopilot.values()} == {mavlink.MAV_PARAM_TYPE_REAL32}
    controller = params[CAMERA]["KURL_CTRL"]
    assert controller[1] == mavlink.MAV_PARAM_TYPE_INT8 and controller[2:] == (0, 1)
    assert CONTROLLER_NAMES[int(controller[0])] == "onnx"  # the run's policy, read byte-wise
    # 4. one parameter read by name and by index; a set is echoed with the value now held, a bad one refused
    station.send(mavlink.MAVLink_param_request_read_message(1, AUTOPILOT, b"BANK_LIMIT_DEG", -1), 1, AUTOPILOT)
    read = station.wait_for(lambda m: m.get_type() == "PARAM_VALUE" and char_field(m.param_id) == "BANK_LIMIT_DEG")
    assert read is not None and read.param_value == 25.0
    station.send(mavlink.MAVLink_param_request_read_message(1, AUTOPILOT, b"", 2), 1, AUTOPILOT)
    read = station.wait_for(lambda m: m.get_type() == "PARAM_VALUE" and m.get_srcComponent() == AUTOPILOT)
    assert read is not None and read.param_index == 2
    echo = station.set_parameter(AUTOPILOT, "BANK_LIMIT_DEG", 30.0, mavlink.MAV_PARAM_TYPE_REAL32)
    assert echo is not None and echo.param_value == 30.0
    echo = station.set_parameter(AUTOPILOT, "BANK_LIMIT_DEG", 80.0, mavlink.MAV_PARAM_TYPE_REAL32)
    assert echo is not None and echo.param_value == 30.0  # out of its limits: refused, the held value echoed
    # the controller choice, byte-wise as declared: to the Kalman filter and back to the policy the run started with
    int8 = mavlink.MAV_PARAM_TYPE_INT8
    # the controller the run started with, announced at start: which policy the onnx controller flies
    start = station.wait_for(lambda m: m.get_type() == "STATUSTEXT" and char_field(m.text).startswith("controller"))
    assert start is not None and char_field(start.text) == "controller onnx: kurl-paper-v1 (kurl_policy.onnx)"
    for index, event in ((1, "controller kalman"), (2, "controller onnx: kurl-paper-v1 (kurl_policy.onnx)")):
        echo = station.set_parameter(CAMERA, "KURL_CTRL", encode_param_value(index, int8), int8)
        assert echo is not None and decode_param_value(echo.param_value, echo.param_type) == index
        text = station.wait_for(lambda m: m.get_type() == "STATUSTEXT" and char_field(m.text).startswith("controller"))
        assert text is not None and char_field(text.text) == event
    # 5. the mission protocol: no mission on board, an upload refused
    station.send(mavlink.MAVLink_mission_request_list_message(1, AUTOPILOT, mavlink.MAV_MISSION_TYPE_MISSION), 1, 1)
    count = station.wait_for(lambda m: m.get_type() == "MISSION_COUNT")
    assert count is not None and count.count == 0 and (count.target_system, count.target_component) == (255, 190)
    station.send(mavlink.MAVLink_mission_count_message(1, AUTOPILOT, 3, mavlink.MAV_MISSION_TYPE_MISSION), 1, 1)
    refusal = station.wait_for(lambda m: m.get_type() == "MISSION_ACK")
    assert refusal is not None and refusal.type == mavlink.MAV_MISSION_UNSUPPORTED
    # 6. HOME_POSITION on request (the simulator's home: its origin on the ground), as COMMAND_INT too
    for use_int in (False, True):
        home = _ok(station.command(AUTOPILOT, mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_HOME_POSITION,
                                   then="HOME_POSITION", use_int=use_int), "REQUEST_MESSAGE HOME_POSITION")  # fmt: skip
        assert home is not None and (home.latitude, home.longitude, home.altitude) == (
            360_000_000,
            -1_150_000_000,
            700_000,
        )
    # 7. message rates: GLOBAL_POSITION_INT every 500 ms of simulation time, reported, stopped, back to 10 Hz
    position = mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
    _ok(station.command(AUTOPILOT, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, position, 500_000), "SET_MESSAGE_INTERVAL")
    assert _gaps_ms(station, "GLOBAL_POSITION_INT", 3) == [500, 500, 500]
    interval = _ok(station.command(AUTOPILOT, mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, position, then="MESSAGE_INTERVAL"),
                   "GET_MESSAGE_INTERVAL")  # fmt: skip
    assert interval is not None and (interval.message_id, interval.interval_us) == (position, 500_000)
    _ok(station.command(AUTOPILOT, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, position, -1), "stop GLOBAL_POSITION_INT")
    interval = _ok(station.command(AUTOPILOT, mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_MESSAGE_INTERVAL,
                                   position, then="MESSAGE_INTERVAL"), "REQUEST_MESSAGE MESSAGE_INTERVAL")  # fmt: skip
    assert interval is not None and interval.interval_us == -1
    _ok(station.command(AUTOPILOT, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, position, 0), "default GLOBAL_POSITION_INT")
    assert _gaps_ms(station, "GLOBAL_POSITION_INT", 3) == [100, 100, 100]
    _refused(station.command(AUTOPILOT, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_CAMERA_SETTINGS,
                             0), DENIED, "a message the autopilot does not send")  # fmt: skip
    # 8. a battery a ground station shows as one
    status = station.wait_for(lambda m: m.get_type() == "SYS_STATUS")
    battery = station.wait_for(lambda m: m.get_type() == "BATTERY_STATUS")
    assert status is not None and 14_000 < status.voltage_battery < 16_800 and 0 < status.battery_remaining <= 100
    assert battery is not None and battery.battery_function == mavlink.MAV_BATTERY_FUNCTION_AVIONICS
    # 9. commands that do not apply are answered UNSUPPORTED, by each component; a missing message is DENIED
    for component in (AUTOPILOT, CAMERA):
        _refused(station.command(component, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1), UNSUPPORTED, "arm")
    _refused(station.command(AUTOPILOT, mavlink.MAV_CMD_REQUEST_MESSAGE,
                             mavlink.MAVLINK_MSG_ID_GIMBAL_MANAGER_INFORMATION), DENIED, "the autopilot has no gimbal")  # fmt: skip
    # 10. the camera: its description, settings, capture status and storage (it has none), by both request forms
    info = _ok(station.command(CAMERA, mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_CAMERA_INFORMATION,
                               then="CAMERA_INFORMATION"), "CAMERA_INFORMATION")  # fmt: skip
    assert info is not None and (info.resolution_h, info.resolution_v, info.gimbal_device_id) == (1024, 768, 1)
    for command, kind in (
        (mavlink.MAV_CMD_REQUEST_CAMERA_SETTINGS, "CAMERA_SETTINGS"),
        (mavlink.MAV_CMD_REQUEST_STORAGE_INFORMATION, "STORAGE_INFORMATION"),
        (mavlink.MAV_CMD_REQUEST_CAMERA_CAPTURE_STATUS, "CAMERA_CAPTURE_STATUS"),
    ):
        assert _ok(station.command(CAMERA, command, 1, then=kind), kind) is not None, kind
    storage = _ok(station.command(CAMERA, mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_STORAGE_INFORMATION,
                                  0, then="STORAGE_INFORMATION"), "STORAGE_INFORMATION")  # fmt: skip
    assert storage.storage_count == 0 and storage.status == mavlink.STORAGE_STATUS_NOT_SUPPORTED
    capture = _ok(station.command(CAMERA, mavlink.MAV_CMD_REQUEST_MESSAGE,
                                  mavlink.MAVLINK_MSG_ID_CAMERA_CAPTURE_STATUS, then="CAMERA_CAPTURE_STATUS"),
                  "CAMERA_CAPTURE_STATUS")  # fmt: skip
    assert (capture.image_status, capture.video_status, capture.image_count) == (0, 0, 0)
    # 11. a command the state does not allow is refused, not accepted and ignored: zoom while the tracker owns it
    _refused(station.command(CAMERA, mavlink.MAV_CMD_SET_CAMERA_ZOOM, mavlink.ZOOM_TYPE_RANGE, 80.0),
             TEMPORARILY_REJECTED, "zoom while tracking")  # fmt: skip


def _gimbal_angles(station) -> tuple[float, float, float]:
    attitude = station.wait_for(lambda m: m.get_type() == "GIMBAL_DEVICE_ATTITUDE_STATUS")
    assert attitude is not None and attitude.gimbal_device_id == 1
    return quaternion_to_euler_deg(attitude.q)  # roll, pitch, yaw


def _controller_shown(station, primary: tuple[int, int]) -> bool:
    """A GIMBAL_MANAGER_STATUS (sent at once when control changes) shows `primary` in control."""
    status = station.wait_for(
        lambda m: m.get_type() == "GIMBAL_MANAGER_STATUS"
        and (m.primary_control_sysid, m.primary_control_compid) == primary, 5.0
    )  # fmt: skip
    return status is not None


def test_gimbal_protocol_v2_discovery_and_set_attitude_reaching_the_gimbal(live):
    station = live
    limits = GimbalConfig()
    # discovery as QGroundControl's gimbal controller does it: manager information from each component that beats...
    _refused(station.command(AUTOPILOT, mavlink.MAV_CMD_REQUEST_MESSAGE,
                             mavlink.MAVLINK_MSG_ID_GIMBAL_MANAGER_INFORMATION), DENIED, "no manager on 1:1")  # fmt: skip
    manager = _ok(station.command(CAMERA, mavlink.MAV_CMD_REQUEST_MESSAGE,
                                  mavlink.MAVLINK_MSG_ID_GIMBAL_MANAGER_INFORMATION, then="GIMBAL_MANAGER_INFORMATION"),
                  "GIMBAL_MANAGER_INFORMATION")  # fmt: skip
    assert manager is not None and manager.gimbal_device_id == 1
    for flag in ("HAS_PITCH_AXIS", "HAS_YAW_AXIS", "HAS_ROLL_AXIS", "HAS_YAW_LOCK", "SUPPORTS_INFINITE_YAW"):
        assert manager.cap_flags & getattr(mavlink, f"GIMBAL_MANAGER_CAP_FLAGS_{flag}"), flag
    assert [math.degrees(v) for v in (manager.pitch_min, manager.pitch_max)] == pytest.approx(limits.pitch_limits_deg)
    assert [math.degrees(v) for v in (manager.roll_min, manager.roll_max)] == pytest.approx(limits.roll_limits_deg)
    # ... then the status and the attitude at their default rates
    _ok(station.command(CAMERA, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_GIMBAL_MANAGER_STATUS, 0),
        "GIMBAL_MANAGER_STATUS rate")  # fmt: skip
    status = station.wait_for(lambda m: m.get_type() == "GIMBAL_MANAGER_STATUS")
    assert status is not None and status.gimbal_device_id == 1 and status.flags & mavlink.GIMBAL_MANAGER_FLAGS_YAW_LOCK
    assert (status.primary_control_sysid, status.primary_control_compid) == (0, 0)  # nobody in control yet
    _ok(station.command(CAMERA, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                        mavlink.MAVLINK_MSG_ID_GIMBAL_DEVICE_ATTITUDE_STATUS, 0), "attitude rate")  # fmt: skip
    device = _ok(station.command(CAMERA, mavlink.MAV_CMD_REQUEST_MESSAGE,
                                 mavlink.MAVLINK_MSG_ID_GIMBAL_DEVICE_INFORMATION, then="GIMBAL_DEVICE_INFORMATION"),
                 "GIMBAL_DEVICE_INFORMATION")  # fmt: skip
    assert device is not None and device.gimbal_device_id == 1 and device.cap_flags == manager.cap_flags & 0xFFFF
    assert [math.degrees(v) for v in (device.yaw_min, device.yaw_max)] == pytest.approx(limits.yaw_limits_deg)
    # take primary control, as QGroundControl does before it points the gimbal; the status shows it
    _ok(station.command(CAMERA, mavlink.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE, 255, 190, -1, -1, math.nan, math.nan, 1),
        "take control")  # fmt: skip
    assert _controller_shown(station, (255, 190)), "GIMBAL_MANAGER_STATUS with this ground station in control"
    # pointing while the tracker owns the gimbal is refused; after stop tracking it reaches the gimbal
    pitch, yaw = -35.0, 120.0
    flags = mavlink.GIMBAL_MANAGER_FLAGS_YAW_LOCK | mavlink.GIMBAL_MANAGER_FLAGS_YAW_IN_EARTH_FRAME
    set_attitude = mavlink.MAVLink_gimbal_manager_set_attitude_message(
        1, CAMERA, flags, 1, euler_deg_to_quaternion(0.0, pitch, yaw), math.nan, math.nan, math.nan
    )

    def point() -> int:
        station.send(set_attitude, 1, CAMERA)
        ack = station.wait_for(lambda m: m.get_type() == "COMMAND_ACK"
                               and m.command == mavlink.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW)  # fmt: skip
        assert ack is not None, "SET_ATTITUDE acknowledged as the pointing command"
        return ack.result

    assert point() == TEMPORARILY_REJECTED
    _ok(station.command(CAMERA, mavlink.MAV_CMD_CAMERA_STOP_TRACKING), "stop tracking")
    assert point() == ACCEPTED
    station.drain()
    reached = None
    for _ in range(200):  # the gimbal slews at its rate limits: up to ~3 s of attitude reports at 10 Hz
        roll_now, pitch_now, yaw_now = _gimbal_angles(station)
        if abs(pitch_now - pitch) < 0.5 and abs((yaw_now - yaw + 180.0) % 360.0 - 180.0) < 0.5:
            reached = (roll_now, pitch_now, yaw_now)
            break
    assert reached is not None, "the gimbal never reached the attitude set"
    # rates are not offered: refused, not ignored; releasing control leaves nobody in control
    _refused(station.command(CAMERA, mavlink.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW, math.nan, math.nan, 0.0, 10.0,
                             flags, 0, 1), DENIED, "yaw rate")  # fmt: skip
    _ok(station.command(CAMERA, mavlink.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE, -3, -3, -1, -1, math.nan, math.nan, 1),
        "release control")  # fmt: skip
    assert _controller_shown(station, (0, 0)), "GIMBAL_MANAGER_STATUS with nobody in control"
    # now the operator has the gimbal, so the zoom is the operator's too
    _ok(station.command(CAMERA, mavlink.MAV_CMD_SET_CAMERA_ZOOM, mavlink.ZOOM_TYPE_RANGE, 0.0), "zoom out")
