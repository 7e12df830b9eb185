"""The onboard controller on MAVLink: the gimbal/camera component (system 1, component 100).

Dialect `common` (MAVLink 2); every message used here is standard. One component carries both the
camera and its gimbal, so the gimbal is gimbal device 1 of component 100 (no separate component 154):
that is the case the gimbal protocol foresees for a gimbal manager and device in one component.

Telemetry, rate-limited by simulation time (the run may go 100x faster than real time):
  HEARTBEAT (MAV_TYPE_CAMERA) 1 Hz; GIMBAL_DEVICE_ATTITUDE_STATUS, CAMERA_TRACKING_IMAGE_STATUS and
  NAMED_VALUE_FLOAT "p", "cle_px", "loop_us" 10 Hz; CAMERA_SETTINGS 1 Hz and whenever the zoom moves;
  PARAM_VALUE KURL_CTRL when the active controller changes; STATUSTEXT on events.
Commands (`poll`): COMMAND_LONG / COMMAND_INT with MAV_CMD_CAMERA_TRACK_POINT, MAV_CMD_CAMERA_STOP_TRACKING,
  MAV_CMD_SET_CAMERA_ZOOM (ZOOM_TYPE_RANGE), MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW, MAV_CMD_REQUEST_MESSAGE
  (CAMERA_INFORMATION, CAMERA_SETTINGS) and the deprecated MAV_CMD_REQUEST_CAMERA_INFORMATION, each answered with
  COMMAND_ACK; the GIMBAL_MANAGER_SET_PITCHYAW message, acknowledged as MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW;
  the controller choice through the parameter protocol: PARAM_SET of KURL_CTRL (0 pid, 1 kalman, 2 onnx),
  answered with PARAM_VALUE (the protocol's acknowledgement).
Signing: with a key, outgoing messages are signed and command-carrying messages must carry a valid
  signature; the others are dropped and counted in `rejected_unsigned`. See docs/mavlink.md.
What the autopilot and the ground station share with this component (ids, signing, the UDP endpoint, datagram
parsing, zoom and controller encodings) is in kurl_msgs.mavlink.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from kurl_msgs.mavlink import (
    CAMERA_COMPONENT_ID,
    CONTROLLER_NAMES,
    CONTROLLER_PARAM,
    STATUSTEXT_LEN,
    TRACKING_STATES,
    VEHICLE_SYSTEM_ID,
    DatagramParser,
    Periodic,
    VehicleEndpoint,
    char_field,
    controller_param_value,
    euler_deg_to_quaternion,
    mavlink,
    percent_to_zoom,
    tracking_status_flags,
    zoom_to_percent,
)

# Re-exported for firmware_sim/__main__.py, which imports it from here (its owner moves it to kurl_msgs.mavlink).
from kurl_msgs.mavlink import parse_signing_key as parse_signing_key

GIMBAL_DEVICE_ID = 1  # the gimbal built into this component (1..6 per the gimbal protocol)
HEARTBEAT_PERIOD_US = 1_000_000
STATUS_PERIOD_US = 100_000
SETTINGS_PERIOD_US = 1_000_000
ZOOM_CHANGE_PERCENT = 0.1  # CAMERA_SETTINGS goes out early when the zoom moved at least this much


@dataclass(frozen=True)
class OperatorCommand:
    """A command from the ground station, already validated and acknowledged.

    kind and values:
      "track_point"       {"x": 0..1, "y": 0..1, "radius": 0..1} normalised image coordinates
      "stop_tracking"     {}
      "set_zoom"          {"zoom_percent": 0..100, "zoom": absolute zoom in the camera's range}
      "set_pitch_yaw"     {"pitch_deg", "yaw_deg", "frame": "earth" | "vehicle"} (yaw frame as the operator sent it)
      "select_controller" {"controller": one of CONTROLLER_NAMES}
    """

    kind: str
    values: dict[str, float | str]


def _nan_if_none(value: float | None) -> float:
    return math.nan if value is None else float(value)


def _whole(value: float, invalid: int = -1) -> int:
    """A float parameter that carries an integer (an enum, flags, an id); `invalid` for NaN or ±inf, which int() would
    raise on: a peer's packet must never raise out of `poll`."""
    return int(value) if math.isfinite(value) else invalid


class CameraComponent:
    """The gimbal/camera component of the onboard controller; call `update` once per control step and `poll` for commands."""

    def __init__(
        self,
        url: str = "udpout:127.0.0.1:14550",
        system_id: int = VEHICLE_SYSTEM_ID,
        signing_key: bytes | None = None,
        zoom_range: tuple[float, float] = (10.0, 400.0),
        image_size: tuple[int, int] = (1024, 768),
    ) -> None:
        if not zoom_range[0] < zoom_range[1]:
            raise ValueError(f"zoom_range must be increasing, got {zoom_range}")
        self.system_id = system_id
        self.zoom_range = zoom_range
        self.image_size = image_size
        self._endpoint = VehicleEndpoint(url, system_id, CAMERA_COMPONENT_ID, signing_key)
        self._mav = self._endpoint.mav
        self.signed = self._endpoint.signed
        self._parser = DatagramParser(self._mav.signing)  # checks signatures with the sender's key and streams
        self._heartbeat = Periodic(HEARTBEAT_PERIOD_US)
        self._status = Periodic(STATUS_PERIOD_US)
        self._settings = Periodic(SETTINGS_PERIOD_US)
        self._statustext_id = 0
        # last reported state, for answers between updates and for rates
        self._time_boot_ms = 0
        self._gimbal_deg: tuple[float, float, float] | None = None  # (pitch, yaw, roll)
        self._gimbal_time_us: int | None = None
        self._zoom_percent_sent: float | None = None
        self._zoom_percent = zoom_to_percent(50.0, zoom_range)
        self._tracking = "idle"
        self._controller_sent: str | None = None
        self._controller = CONTROLLER_NAMES[0]
        # counters (public: the controller reports them)
        self.rejected_unsigned = 0  # commands refused for want of a valid signature (unsigned or wrong)
        self.rejected_bad_signature = 0  # the part of rejected_unsigned that carried a wrong signature
        self.malformed = 0
        self.commands_accepted = 0
        self.commands_refused = 0  # valid commands answered with something other than MAV_RESULT_ACCEPTED

    @property
    def local_address(self) -> tuple[str, int]:
        """The (host, port) this component sends from: where a ground station's replies arrive."""
        return self._endpoint.local_address

    # ---- telemetry -------------------------------------------------------------------------------------------
    def update(
        self,
        sim_time_us: int,
        *,
        pitch_deg: float,
        yaw_deg: float,
        roll_deg: float,
        zoom: float,
        tracking: str,
        target_x_norm: float | None,
        target_y_norm: float | None,
        recognition_prob: float | None,
        cle_px: float | None,
        loop_time_us: float,
        controller: str,
    ) -> None:
        """Send what is due at this simulation time; values that are None go out as NaN ("unknown")."""
        if tracking not in TRACKING_STATES:
            raise ValueError(f"tracking must be one of {TRACKING_STATES}, got {tracking!r}")
        self._time_boot_ms = (sim_time_us // 1000) % 2**32
        self._tracking = tracking
        self._controller = controller
        self._zoom_percent = zoom_to_percent(zoom, self.zoom_range)
        mav = self._mav
        if self._heartbeat.due(sim_time_us):
            mav.heartbeat_send(
                mavlink.MAV_TYPE_CAMERA, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                mavlink.MAV_STATE_CRITICAL if tracking == "failsafe" else mavlink.MAV_STATE_ACTIVE,
            )  # fmt: skip
        if self._status.due(sim_time_us):
            self._send_gimbal_attitude(sim_time_us, pitch_deg, yaw_deg, roll_deg)
            self._send_tracking_status(tracking, target_x_norm, target_y_norm)
            for name, value in (("p", recognition_prob), ("cle_px", cle_px), ("loop_us", loop_time_us)):
                mav.named_value_float_send(self._time_boot_ms, name.encode(), _nan_if_none(value))
        zoom_moved = (
            self._zoom_percent_sent is None or abs(self._zoom_percent - self._zoom_percent_sent) >= ZOOM_CHANGE_PERCENT
        )
        if self._settings.due(sim_time_us) or zoom_moved:
            self._send_camera_settings()
        if controller != self._controller_sent:
            self._send_controller_param()
        self._endpoint.flush()

    def _send_gimbal_attitude(self, sim_time_us: int, pitch_deg: float, yaw_deg: float, roll_deg: float) -> None:
        rates = [math.nan] * 3  # unknown on the first sample
        if self._gimbal_deg is not None and self._gimbal_time_us is not None and sim_time_us > self._gimbal_time_us:
            dt = (sim_time_us - self._gimbal_time_us) / 1e6
            d_pitch, d_yaw, d_roll = (
                math.radians((new - old + 180.0) % 360.0 - 180.0)
                for new, old in zip((pitch_deg, yaw_deg, roll_deg), self._gimbal_deg)
            )
            rates = [d_roll / dt, d_pitch / dt, d_yaw / dt]  # earth-frame x, y, z rates
        self._gimbal_deg = (pitch_deg, yaw_deg, roll_deg)
        self._gimbal_time_us = sim_time_us
        # Earth-stabilised: all three axes locked to the horizon, yaw from north.
        flags = (
            mavlink.GIMBAL_DEVICE_FLAGS_ROLL_LOCK | mavlink.GIMBAL_DEVICE_FLAGS_PITCH_LOCK
            | mavlink.GIMBAL_DEVICE_FLAGS_YAW_LOCK | mavlink.GIMBAL_DEVICE_FLAGS_YAW_IN_EARTH_FRAME
        )  # fmt: skip
        self._mav.gimbal_device_attitude_status_send(
            0, 0, self._time_boot_ms, flags, euler_deg_to_quaternion(roll_deg, pitch_deg, yaw_deg),
            *rates, 0, math.nan, math.nan, GIMBAL_DEVICE_ID,
        )  # fmt: skip

    def _send_tracking_status(self, tracking: str, x: float | None, y: float | None) -> None:
        tracking_on = tracking != "idle"
        self._mav.camera_tracking_image_status_send(
            tracking_status_flags(tracking),
            mavlink.CAMERA_TRACKING_MODE_POINT if tracking_on else mavlink.CAMERA_TRACKING_MODE_NONE,
            mavlink.CAMERA_TRACKING_TARGET_DATA_IN_STATUS if tracking_on else 0,
            _nan_if_none(x), _nan_if_none(y), math.nan, math.nan, math.nan, math.nan, math.nan,
        )  # fmt: skip

    def _send_camera_settings(self) -> None:
        self._mav.camera_settings_send(self._time_boot_ms, mavlink.CAMERA_MODE_VIDEO, self._zoom_percent, math.nan)
        self._zoom_percent_sent = self._zoom_percent

    def _send_controller_param(self) -> None:
        self._mav.param_value_send(
            CONTROLLER_PARAM.encode(), controller_param_value(self._controller), mavlink.MAV_PARAM_TYPE_INT8, 1, 0
        )
        self._controller_sent = self._controller

    def _send_camera_information(self) -> None:
        flags = mavlink.CAMERA_CAP_FLAGS_HAS_BASIC_ZOOM | mavlink.CAMERA_CAP_FLAGS_HAS_TRACKING_POINT
        width, height = self.image_size
        self._mav.camera_information_send(
            self._time_boot_ms, list(b"KURL".ljust(32, b"\0")), list(b"SIL gimbal camera".ljust(32, b"\0")), 0,
            # the simulated optics have no physical focal length or sensor size: NaN is the standard "unknown"
            math.nan, math.nan, math.nan, width, height, 0, flags, 0, b"", GIMBAL_DEVICE_ID,
        )  # fmt: skip

    def statustext(self, text: str, severity: int = mavlink.MAV_SEVERITY_INFO) -> None:
        """An event for the operator; texts over 50 bytes go out in chunks (STATUSTEXT id/chunk_seq)."""
        data = text.encode("utf-8")
        if len(data) <= STATUSTEXT_LEN:
            self._mav.statustext_send(severity, data, 0, 0)
        else:
            self._statustext_id = self._statustext_id % 0xFFFF + 1
            # a final empty chunk terminates a text whose length is a multiple of 50
            for seq, start in enumerate(range(0, len(data) + 1, STATUSTEXT_LEN)):
                self._mav.statustext_send(severity, data[start : start + STATUSTEXT_LEN], self._statustext_id, seq)
        self._endpoint.flush()

    # ---- commands --------------------------------------------------------------------------------------------
    def poll(self) -> list[OperatorCommand]:
        """Operator commands received since the last call (non-blocking); each one has been acknowledged."""
        commands: list[OperatorCommand] = []
        for datagram in self._endpoint.datagrams():
            good, bad = self._parser.parse(datagram)
            for packet in bad:
                self._count_bad(packet)
            for msg in good:
                command = self._handle(msg)
                if command is not None:
                    commands.append(command)
        self._endpoint.flush()
        return commands

    def _count_bad(self, packet: mavlink.MAVLink_bad_data) -> None:
        if packet.reason == "Invalid signature":
            self.rejected_unsigned += 1
            # incompat_flags bit 0 says the packet carried a signature (which did not verify)
            if len(packet.data) > 2 and packet.data[2] & mavlink.MAVLINK_IFLAG_SIGNED:
                self.rejected_bad_signature += 1
        else:
            self.malformed += 1

    def _addressed_to_me(self, msg: mavlink.MAVLink_message) -> tuple[bool, bool]:
        """(for this component, explicitly rather than by broadcast)."""
        system, component = msg.target_system, msg.target_component
        explicit = system == self.system_id and component == CAMERA_COMPONENT_ID
        broadcast = system in (0, self.system_id) and component == 0
        return explicit or broadcast, explicit

    def _handle(self, msg: mavlink.MAVLink_message) -> OperatorCommand | None:
        kind = msg.get_type()
        if kind in ("COMMAND_LONG", "COMMAND_INT"):
            for_me, explicit = self._addressed_to_me(msg)
            if not for_me:
                return None
            # COMMAND_INT carries params 5-7 as x, y, z
            params = (msg.param1, msg.param2, msg.param3, msg.param4, *(
                (msg.param5, msg.param6, msg.param7) if kind == "COMMAND_LONG" else (msg.x, msg.y, msg.z)
            ))  # fmt: skip
            return self._command(msg.command, params, explicit, msg.get_srcSystem(), msg.get_srcComponent())
        if kind == "GIMBAL_MANAGER_SET_PITCHYAW":
            if not self._addressed_to_me(msg)[0] or msg.gimbal_device_id not in (0, GIMBAL_DEVICE_ID):
                return None
            yaw_frame = "earth" if msg.flags & mavlink.GIMBAL_MANAGER_FLAGS_YAW_LOCK else "vehicle"
            return self._point(
                math.degrees(msg.pitch), math.degrees(msg.yaw), yaw_frame, msg.get_srcSystem(), msg.get_srcComponent()
            )
        if kind == "PARAM_SET":
            if self._addressed_to_me(msg)[0] and char_field(msg.param_id) == CONTROLLER_PARAM:
                return self._set_controller(msg.param_value)
            return None
        if kind in ("PARAM_REQUEST_READ", "PARAM_REQUEST_LIST"):
            _, explicit = self._addressed_to_me(msg)
            wanted = (
                kind == "PARAM_REQUEST_LIST" or char_field(msg.param_id) == CONTROLLER_PARAM or msg.param_index == 0
            )
            if explicit and wanted:
                self._send_controller_param()
        return None

    def _ack(self, command: int, result: int, system: int, component: int) -> None:
        self._mav.command_ack_send(command, result, 0, 0, system, component)
        if result == mavlink.MAV_RESULT_ACCEPTED:
            self.commands_accepted += 1
        else:
            self.commands_refused += 1

    def _command(
        self, command: int, params: tuple[float, ...], explicit: bool, system: int, component: int
    ) -> OperatorCommand | None:
        p1, p2, p3, _, p5, _, p7 = params
        result, operator_command = mavlink.MAV_RESULT_ACCEPTED, None
        if command == mavlink.MAV_CMD_CAMERA_TRACK_POINT:
            radius = 0.0 if math.isnan(p3) else p3
            if all(0.0 <= v <= 1.0 for v in (p1, p2, radius)):  # NaN fails every comparison: refused too
                operator_command = OperatorCommand("track_point", {"x": p1, "y": p2, "radius": radius})
            else:
                result = mavlink.MAV_RESULT_DENIED
        elif command == mavlink.MAV_CMD_CAMERA_STOP_TRACKING:
            operator_command = OperatorCommand("stop_tracking", {})
        elif command == mavlink.MAV_CMD_SET_CAMERA_ZOOM:
            if _whole(p1) != mavlink.ZOOM_TYPE_RANGE:
                result = mavlink.MAV_RESULT_UNSUPPORTED  # step/continuous/focal length/FOV zoom are not offered
            elif 0.0 <= p2 <= 100.0:
                zoom = percent_to_zoom(p2, self.zoom_range)
                operator_command = OperatorCommand("set_zoom", {"zoom_percent": p2, "zoom": zoom})
            else:
                result = mavlink.MAV_RESULT_DENIED
        elif command == mavlink.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW:
            if _whole(p7) not in (0, GIMBAL_DEVICE_ID):
                result = mavlink.MAV_RESULT_DENIED  # another gimbal device of this component: there is none
            else:
                frame = "earth" if _whole(p5, 0) & mavlink.GIMBAL_MANAGER_FLAGS_YAW_LOCK else "vehicle"
                return self._point(p1, p2, frame, system, component)
        elif command in (mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAV_CMD_REQUEST_CAMERA_INFORMATION):
            wanted = (
                mavlink.MAVLINK_MSG_ID_CAMERA_INFORMATION if command != mavlink.MAV_CMD_REQUEST_MESSAGE else _whole(p1)
            )
            if wanted == mavlink.MAVLINK_MSG_ID_CAMERA_INFORMATION:
                self._send_camera_information()
            elif wanted == mavlink.MAVLINK_MSG_ID_CAMERA_SETTINGS:
                self._send_camera_settings()
            elif explicit:
                result = mavlink.MAV_RESULT_UNSUPPORTED
            else:
                return None  # a broadcast request for a message some other component may own
        elif explicit:
            result = mavlink.MAV_RESULT_UNSUPPORTED
        else:
            return None  # a broadcast command for someone else: stay quiet
        self._ack(command, result, system, component)
        return operator_command

    def _point(
        self, pitch_deg: float, yaw_deg: float, frame: str, system: int, component: int
    ) -> OperatorCommand | None:
        """Manual pointing; NaN keeps an axis where it is. Refused while tracking: the tracker owns the gimbal."""
        command = mavlink.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW
        if self._tracking in ("tracking", "coasting"):
            self._ack(command, mavlink.MAV_RESULT_TEMPORARILY_REJECTED, system, component)
            return None
        current_pitch, current_yaw, _ = self._gimbal_deg or (0.0, 0.0, 0.0)
        pitch = current_pitch if math.isnan(pitch_deg) else pitch_deg
        yaw = current_yaw if math.isnan(yaw_deg) else yaw_deg
        if math.isnan(yaw_deg):
            frame = "earth"  # the kept yaw is the reported one, which is earth-frame
        if not (math.isfinite(pitch) and math.isfinite(yaw)):
            self._ack(command, mavlink.MAV_RESULT_DENIED, system, component)
            return None
        self._ack(command, mavlink.MAV_RESULT_ACCEPTED, system, component)
        return OperatorCommand("set_pitch_yaw", {"pitch_deg": pitch, "yaw_deg": yaw, "frame": frame})

    def _set_controller(self, value: float) -> OperatorCommand | None:
        """PARAM_SET KURL_CTRL: the echo (PARAM_VALUE) carries the new value, or the old one when refused."""
        index = round(value) if math.isfinite(value) else -1
        if 0 <= index < len(CONTROLLER_NAMES) and index == value:
            self._controller = CONTROLLER_NAMES[index]
            self._send_controller_param()
            self.commands_accepted += 1
            return OperatorCommand("select_controller", {"controller": self._controller})
        self._send_controller_param()
        self.commands_refused += 1
        return None

    def close(self) -> None:
        self._endpoint.close()
