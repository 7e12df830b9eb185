"""Operator commands: build the MAVLink message, send it to the camera component, wait for its acknowledgement.

  track [X Y]         MAV_CMD_CAMERA_TRACK_POINT (normalised image point, default the centre) -> COMMAND_ACK
  stop                MAV_CMD_CAMERA_STOP_TRACKING -> COMMAND_ACK
  zoom PERCENT        MAV_CMD_SET_CAMERA_ZOOM, ZOOM_TYPE_RANGE (0-100 % of the zoom range) -> COMMAND_ACK
  point PITCH YAW     GIMBAL_MANAGER_SET_PITCHYAW, earth-frame yaw (YAW_LOCK), degrees -> COMMAND_ACK of
                      MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW (the camera acknowledges the message form too)
  controller NAME     PARAM_SET KURL_CTRL (pid 0, kalman 1, onnx 2; kurl = onnx) -> PARAM_VALUE KURL_CTRL echoing
                      the value
Commands are re-sent every `retry_s` until acknowledged or `timeout_s` passes (COMMAND_LONG with an increasing
`confirmation`, as the command protocol asks).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

from ground_station.link import GroundLink, NoRouteError
from kurl_msgs.mavlink import (
    CAMERA_COMPONENT_ID,
    CONTROLLER_NAMES,
    CONTROLLER_PARAM,
    CONTROLLER_PARAM_TYPE,
    VEHICLE_SYSTEM_ID,
    char_field,
    controller_label,
    controller_param_value,
    decode_param_value,
    encode_param_value,
    enum_name,
    mavlink,
)


@dataclass(frozen=True)
class OperatorRequest:
    """A command ready to send: `build(confirmation)` gives the message, `answer(msg)` recognises the reply."""

    description: str
    build: Callable[[int], mavlink.MAVLink_message]
    answer: Callable[[mavlink.MAVLink_message], bool]
    accepted: Callable[[mavlink.MAVLink_message], bool]
    describe_answer: Callable[[mavlink.MAVLink_message], str]


@dataclass(frozen=True)
class CommandOutcome:
    ok: bool
    message: str
    reply: mavlink.MAVLink_message | None = None
    attempts: int = 0


def _acknowledged(description: str, command: int, build: Callable[[int], mavlink.MAVLink_message]) -> OperatorRequest:
    """A request the camera answers with COMMAND_ACK of `command`."""
    return OperatorRequest(
        description=description,
        build=build,
        answer=lambda msg: msg.get_type() == "COMMAND_ACK" and msg.command == command,
        accepted=lambda msg: msg.result == mavlink.MAV_RESULT_ACCEPTED,
        describe_answer=lambda msg: f"{description}: {enum_name('MAV_RESULT', msg.result)}",
    )


def _command_long(system: int, component: int, command: int, *params: float) -> OperatorRequest:
    padded = (*params, *([0.0] * (7 - len(params))))
    return _acknowledged(
        mavlink.enums["MAV_CMD"][command].name,
        command,
        lambda confirmation: mavlink.MAVLink_command_long_message(
            system, component, command, min(confirmation, 255), *padded
        ),
    )


def track_point(
    x: float = 0.5, y: float = 0.5, radius: float = 0.0, system: int = VEHICLE_SYSTEM_ID
) -> OperatorRequest:
    return _command_long(system, CAMERA_COMPONENT_ID, mavlink.MAV_CMD_CAMERA_TRACK_POINT, x, y, radius)


def stop_tracking(system: int = VEHICLE_SYSTEM_ID) -> OperatorRequest:
    return _command_long(system, CAMERA_COMPONENT_ID, mavlink.MAV_CMD_CAMERA_STOP_TRACKING)


def set_zoom(percent: float, system: int = VEHICLE_SYSTEM_ID) -> OperatorRequest:
    return _command_long(system, CAMERA_COMPONENT_ID, mavlink.MAV_CMD_SET_CAMERA_ZOOM, mavlink.ZOOM_TYPE_RANGE, percent)


def request_camera_information(system: int = VEHICLE_SYSTEM_ID) -> OperatorRequest:
    return _command_long(
        system,
        CAMERA_COMPONENT_ID,
        mavlink.MAV_CMD_REQUEST_MESSAGE,
        float(mavlink.MAVLINK_MSG_ID_CAMERA_INFORMATION),
    )


def point_gimbal(pitch_deg: float, yaw_deg: float, system: int = VEHICLE_SYSTEM_ID) -> OperatorRequest:
    """Manual pointing, yaw as a bearing from north (the gimbal is earth-stabilised)."""
    # the message form: the camera acknowledges it as the command, so the operator knows it arrived
    return _acknowledged(
        "GIMBAL_MANAGER_SET_PITCHYAW",
        mavlink.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW,
        lambda _confirmation: mavlink.MAVLink_gimbal_manager_set_pitchyaw_message(
            system,
            CAMERA_COMPONENT_ID,
            mavlink.GIMBAL_MANAGER_FLAGS_YAW_LOCK | mavlink.GIMBAL_MANAGER_FLAGS_YAW_IN_EARTH_FRAME,
            0,
            math.radians(pitch_deg),
            math.radians(yaw_deg),
            math.nan,
            math.nan,
        ),
    )


def select_controller(name: str, system: int = VEHICLE_SYSTEM_ID) -> OperatorRequest:
    """PARAM_SET KURL_CTRL; the camera echoes the parameter: the new value if accepted, the old one if not."""
    value = controller_param_value(name)
    if value < 0:
        raise ValueError(f"unknown controller {name!r}; choose one of {', '.join(CONTROLLER_NAMES)}")

    def is_echo(msg: mavlink.MAVLink_message) -> bool:
        return msg.get_type() == "PARAM_VALUE" and char_field(msg.param_id) == CONTROLLER_PARAM

    def held(msg: mavlink.MAVLink_message) -> float:
        return decode_param_value(msg.param_value, msg.param_type)  # integers travel byte-wise

    def describe(msg: mavlink.MAVLink_message) -> str:
        return f"{CONTROLLER_PARAM} = {held(msg):g} ({controller_label(held(msg))})"

    return OperatorRequest(
        description=f"PARAM_SET {CONTROLLER_PARAM}={value:g} ({controller_label(value)})",
        build=lambda _confirmation: mavlink.MAVLink_param_set_message(
            system,
            CAMERA_COMPONENT_ID,
            CONTROLLER_PARAM.encode(),
            encode_param_value(value, CONTROLLER_PARAM_TYPE),
            CONTROLLER_PARAM_TYPE,
        ),
        answer=is_echo,
        accepted=lambda msg: held(msg) == value,
        describe_answer=describe,
    )


def run_command(
    link: GroundLink,
    request: OperatorRequest,
    system: int = VEHICLE_SYSTEM_ID,
    component: int = CAMERA_COMPONENT_ID,
    timeout_s: float = 3.0,
    retry_s: float = 1.0,
    on_packet: Callable[[mavlink.MAVLink_message, float], None] | None = None,
) -> CommandOutcome:
    """Send `request` to system:component and wait for its answer; never raises for a silent vehicle.

    Without a route yet (nothing heard from the component), waits for it to speak first: a listening
    ground station learns the component's address from its heartbeat.
    """
    deadline = time.monotonic() + timeout_s
    attempts, next_send = 0, time.monotonic()
    while (now := time.monotonic()) < deadline:
        if now >= next_send:
            try:
                link.send(request.build(attempts), system, component)
                attempts += 1
                next_send = now + retry_s
            except NoRouteError:
                next_send = now + 0.05  # keep listening for the component's first packet
        answer = None
        for packet in link.receive(min(0.05, max(0.0, deadline - time.monotonic()))):
            if on_packet is not None:
                on_packet(packet.msg, packet.wall_us / 1e6)  # all of them: a requested message follows its ACK
            msg = packet.msg
            from_target = (msg.get_srcSystem(), msg.get_srcComponent()) == (system, component)
            # before the first send, a matching message is someone else's answer (or a spontaneous PARAM_VALUE)
            if answer is None and attempts and from_target and request.answer(msg):
                answer = msg
        if answer is not None:
            return CommandOutcome(request.accepted(answer), request.describe_answer(answer), answer, attempts)
    if attempts == 0:
        heard = ", ".join(f"{s}:{c}" for s, c in sorted(link.routes)) or "nothing"
        return CommandOutcome(
            False, f"timeout: component {system}:{component} not heard within {timeout_s:g} s (heard: {heard})"
        )
    return CommandOutcome(
        False,
        f"timeout: no answer to {request.description} from {system}:{component} within {timeout_s:g} s "
        f"after {attempts} attempt(s) (vehicle down, or signing key missing or wrong?)",
        attempts=attempts,
    )
