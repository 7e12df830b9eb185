"""The onboard controller on MAVLink: the gimbal/camera component (system 1, component 100).

Dialect `common` (MAVLink 2); every message used here is standard. One component carries both the camera and its
gimbal, and is gimbal manager and gimbal device in one (gimbal protocol v2): the gimbal is gimbal device 1 of
component 100, with no separate component 154.

Telemetry, rate-limited by simulation time (the run may go 100x faster than real time), each rate changeable with
MAV_CMD_SET_MESSAGE_INTERVAL:
  HEARTBEAT (MAV_TYPE_CAMERA) 1 Hz; GIMBAL_DEVICE_ATTITUDE_STATUS, CAMERA_TRACKING_IMAGE_STATUS and
  NAMED_VALUE_FLOAT "p", "cle_px", "loop_us" 10 Hz; CAMERA_SETTINGS 1 Hz and whenever the zoom moves;
  GIMBAL_MANAGER_STATUS 1 Hz and whenever control changes; PARAM_VALUE KURL_CTRL when the active controller changes;
  STATUSTEXT on events.
Commands (`poll`), each answered with COMMAND_ACK: MAV_CMD_CAMERA_TRACK_POINT, MAV_CMD_CAMERA_STOP_TRACKING,
  MAV_CMD_SET_CAMERA_ZOOM (ZOOM_TYPE_RANGE; refused while the tracker owns the zoom), MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW,
  MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE (primary/secondary control), MAV_CMD_REQUEST_MESSAGE for CAMERA_INFORMATION,
  CAMERA_SETTINGS, CAMERA_CAPTURE_STATUS, STORAGE_INFORMATION (a camera without storage), GIMBAL_MANAGER_INFORMATION,
  GIMBAL_DEVICE_INFORMATION and the streamed messages (and the older per-message request commands), the message
  interval commands; the GIMBAL_MANAGER_SET_PITCHYAW and GIMBAL_MANAGER_SET_ATTITUDE messages, acknowledged as
  MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW; the controller choice through the parameter protocol: PARAM_SET of KURL_CTRL
  (0 pid, 1 kalman, 2 onnx), answered with PARAM_VALUE (the protocol's acknowledgement).
Signing: with a key, outgoing messages are signed and command-carrying messages must carry a valid signature; the
  others are dropped and counted in `rejected_unsigned`. See docs/mavlink.md.
What the autopilot and the ground station share with this component (ids, signing, the UDP endpoint, datagram
parsing, the services every component answers, zoom, parameter and controller encodings) is in kurl_msgs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from firmware_sim.gimbal_manager import MANAGER_FLAGS, GimbalControl, GimbalLimits
from kurl_msgs.mavlink import (
    CAMERA_COMPONENT_ID,
    CONTROLLER_NAMES,
    CONTROLLER_PARAM,
    CONTROLLER_PARAM_TYPE,
    STATUSTEXT_LEN,
    TRACKING_STATES,
    VEHICLE_SYSTEM_ID,
    Periodic,
    controller_param_value,
    euler_deg_to_quaternion,
    mavlink,
    percent_to_zoom,
    quaternion_to_euler_deg,
    tracking_status_flags,
    yaw_frame,
    zoom_to_percent,
)
from kurl_msgs.mavlink_services import Answer, MessageSchedule, ParameterSpec, ParameterTable, VehicleComponent, whole

GIMBAL_DEVICE_ID = 1  # the gimbal built into this component (1..6 per the gimbal protocol)
HEARTBEAT_PERIOD_US = 1_000_000
STATUS_PERIOD_US = 100_000
SETTINGS_PERIOD_US = 1_000_000
MANAGER_STATUS_PERIOD_US = 1_000_000
ZOOM_CHANGE_PERCENT = 0.1  # CAMERA_SETTINGS goes out early when the zoom moved at least this much
GIMBAL_MODES = ("track", "hold", "manual", "failsafe")  # the onboard controller's GimbalMode, by name
POINTING = mavlink.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW  # the command every manual pointing is acknowledged as
VENDOR, MODEL = b"KURL", b"SIL gimbal camera"


@dataclass(frozen=True)
class OperatorCommand:
    """A command from the ground station, already validated and acknowledged.

    kind and values:
      "track_point"       {"x": 0..1, "y": 0..1, "radius": 0..1} normalised image coordinates
      "stop_tracking"     {}
      "set_zoom"          {"zoom_percent": 0..100, "zoom": absolute zoom in the camera's range}
      "set_pitch_yaw"     {"pitch_deg", "yaw_deg", "frame": "earth" | "vehicle"} (yaw frame as the operator sent it),
                          and "roll_deg" when the operator gave a full attitude (GIMBAL_MANAGER_SET_ATTITUDE)
      "select_controller" {"controller": one of CONTROLLER_NAMES}
    """

    kind: str
    values: dict[str, float | str]


def _nan_if_none(value: float | None) -> float:
    return math.nan if value is None else float(value)


def _name(text: bytes) -> bytes:
    return text.ljust(32, b"\0")


def _turning(rate: float) -> bool:
    """A gimbal manager rate parameter that asks for motion (NaN and 0 ask for none)."""
    return math.isfinite(rate) and rate != 0.0


class CameraComponent(VehicleComponent):
    """The gimbal/camera component of the onboard controller; call `update` once per control step and `poll` for commands."""

    LEGACY_REQUESTS = {
        mavlink.MAV_CMD_REQUEST_CAMERA_INFORMATION: mavlink.MAVLINK_MSG_ID_CAMERA_INFORMATION,
        mavlink.MAV_CMD_REQUEST_CAMERA_SETTINGS: mavlink.MAVLINK_MSG_ID_CAMERA_SETTINGS,
        mavlink.MAV_CMD_REQUEST_STORAGE_INFORMATION: mavlink.MAVLINK_MSG_ID_STORAGE_INFORMATION,
        mavlink.MAV_CMD_REQUEST_CAMERA_CAPTURE_STATUS: mavlink.MAVLINK_MSG_ID_CAMERA_CAPTURE_STATUS,
    }

    def __init__(
        self,
        url: str = "udpout:127.0.0.1:14550",
        system_id: int = VEHICLE_SYSTEM_ID,
        signing_key: bytes | None = None,
        zoom_range: tuple[float, float] = (10.0, 400.0),
        image_size: tuple[int, int] = (1024, 768),
        gimbal_limits: GimbalLimits | None = None,
        controllers: tuple[str, ...] = CONTROLLER_NAMES,
    ) -> None:
        if not zoom_range[0] < zoom_range[1]:
            raise ValueError(f"zoom_range must be increasing, got {zoom_range}")
        schedule = MessageSchedule({
            mavlink.MAVLINK_MSG_ID_GIMBAL_DEVICE_ATTITUDE_STATUS: STATUS_PERIOD_US,
            mavlink.MAVLINK_MSG_ID_CAMERA_TRACKING_IMAGE_STATUS: STATUS_PERIOD_US,
            mavlink.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT: STATUS_PERIOD_US,
            mavlink.MAVLINK_MSG_ID_CAMERA_SETTINGS: SETTINGS_PERIOD_US,
            mavlink.MAVLINK_MSG_ID_GIMBAL_MANAGER_STATUS: MANAGER_STATUS_PERIOD_US,
            mavlink.MAVLINK_MSG_ID_CAMERA_CAPTURE_STATUS: None,
        })  # fmt: skip
        controller_choice = ParameterSpec(
            CONTROLLER_PARAM, CONTROLLER_PARAM_TYPE, 0, 0, len(CONTROLLER_NAMES) - 1, "active controller"
        )
        super().__init__(
            url, system_id, CAMERA_COMPONENT_ID, signing_key, ParameterTable([controller_choice]), schedule
        )
        self.zoom_range = zoom_range
        self.image_size = image_size
        self.gimbal_limits = gimbal_limits or GimbalLimits()
        self.controllers = controllers  # what KURL_CTRL may choose on this vehicle (the policy only with a model)
        self.control = GimbalControl()
        self._heartbeat = Periodic(HEARTBEAT_PERIOD_US)
        self._statustext_id = 0
        # last reported state, for answers between updates and for rates
        self._gimbal_deg: tuple[float, float, float] | None = None  # (pitch, yaw, roll)
        self._gimbal_time_us: int | None = None
        self._gimbal_rates = [math.nan] * 3
        self._zoom_percent_sent: float | None = None
        self._zoom_percent = zoom_to_percent(50.0, zoom_range)
        self._tracking = "idle"
        self._target: tuple[float | None, float | None] = (None, None)
        self._gimbal_mode = "track"
        self._controller_sent: str | None = None
        self._controller = CONTROLLER_NAMES[0]
        self.requestable = {
            mavlink.MAVLINK_MSG_ID_HEARTBEAT: lambda _p: self._send_heartbeat,
            mavlink.MAVLINK_MSG_ID_CAMERA_INFORMATION: lambda _p: self._send_camera_information,
            mavlink.MAVLINK_MSG_ID_CAMERA_SETTINGS: lambda _p: self._send_camera_settings,
            mavlink.MAVLINK_MSG_ID_CAMERA_CAPTURE_STATUS: lambda _p: self._send_capture_status,
            mavlink.MAVLINK_MSG_ID_STORAGE_INFORMATION: lambda _p: self._send_storage_information,
            mavlink.MAVLINK_MSG_ID_GIMBAL_MANAGER_INFORMATION: lambda _p: self._send_manager_information,
            mavlink.MAVLINK_MSG_ID_GIMBAL_DEVICE_INFORMATION: lambda _p: self._send_device_information,
            mavlink.MAVLINK_MSG_ID_GIMBAL_MANAGER_STATUS: lambda _p: self._send_manager_status,
            mavlink.MAVLINK_MSG_ID_CAMERA_TRACKING_IMAGE_STATUS: lambda _p: self._send_tracking_status,
            mavlink.MAVLINK_MSG_ID_GIMBAL_DEVICE_ATTITUDE_STATUS: (
                lambda _p: self._send_gimbal_attitude if self._gimbal_deg is not None else None
            ),
        }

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
        gimbal_mode: str = "track",
    ) -> None:
        """Send what is due at this simulation time; values that are None go out as NaN ("unknown").

        `gimbal_mode` is the onboard controller's operating mode ("track": the tracker owns pointing and zoom)."""
        if tracking not in TRACKING_STATES:
            raise ValueError(f"tracking must be one of {TRACKING_STATES}, got {tracking!r}")
        if gimbal_mode not in GIMBAL_MODES:
            raise ValueError(f"gimbal_mode must be one of {GIMBAL_MODES}, got {gimbal_mode!r}")
        self.time_boot_ms = (sim_time_us // 1000) % 2**32
        self._tracking, self._gimbal_mode = tracking, gimbal_mode
        self._target = (target_x_norm, target_y_norm)
        self._controller = controller
        self._zoom_percent = zoom_to_percent(zoom, self.zoom_range)
        self._update_gimbal(sim_time_us, pitch_deg, yaw_deg, roll_deg)
        due = self.schedule.due
        if self._heartbeat.due(sim_time_us):
            self._send_heartbeat()
        if due(mavlink.MAVLINK_MSG_ID_GIMBAL_DEVICE_ATTITUDE_STATUS, sim_time_us):
            self._send_gimbal_attitude()
        if due(mavlink.MAVLINK_MSG_ID_CAMERA_TRACKING_IMAGE_STATUS, sim_time_us):
            self._send_tracking_status()
        if due(mavlink.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT, sim_time_us):
            for name, value in (("p", recognition_prob), ("cle_px", cle_px), ("loop_us", loop_time_us)):
                self._mav.named_value_float_send(self.time_boot_ms, name.encode(), _nan_if_none(value))
        zoom_moved = (
            self._zoom_percent_sent is None or abs(self._zoom_percent - self._zoom_percent_sent) >= ZOOM_CHANGE_PERCENT
        )
        if due(mavlink.MAVLINK_MSG_ID_CAMERA_SETTINGS, sim_time_us) or zoom_moved:
            self._send_camera_settings()
        if due(mavlink.MAVLINK_MSG_ID_GIMBAL_MANAGER_STATUS, sim_time_us):
            self._send_manager_status()
        if due(mavlink.MAVLINK_MSG_ID_CAMERA_CAPTURE_STATUS, sim_time_us):
            self._send_capture_status()
        if controller != self._controller_sent:
            self._send_controller_param()
        self.flush()

    def _send_heartbeat(self) -> None:
        self._mav.heartbeat_send(
            mavlink.MAV_TYPE_CAMERA, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
            mavlink.MAV_STATE_CRITICAL if self._tracking == "failsafe" else mavlink.MAV_STATE_ACTIVE,
        )  # fmt: skip

    def _update_gimbal(self, sim_time_us: int, pitch_deg: float, yaw_deg: float, roll_deg: float) -> None:
        self._gimbal_rates = [math.nan] * 3  # unknown on the first sample
        if self._gimbal_deg is not None and self._gimbal_time_us is not None and sim_time_us > self._gimbal_time_us:
            dt = (sim_time_us - self._gimbal_time_us) / 1e6
            d_pitch, d_yaw, d_roll = (
                math.radians((new - old + 180.0) % 360.0 - 180.0)
                for new, old in zip((pitch_deg, yaw_deg, roll_deg), self._gimbal_deg)
            )
            self._gimbal_rates = [d_roll / dt, d_pitch / dt, d_yaw / dt]  # earth-frame x, y, z rates
        self._gimbal_deg = (pitch_deg, yaw_deg, roll_deg)
        self._gimbal_time_us = sim_time_us

    def _send_gimbal_attitude(self) -> None:
        pitch_deg, yaw_deg, roll_deg = self._gimbal_deg
        # Earth-stabilised: all three axes locked to the horizon, yaw from north.
        flags = (
            mavlink.GIMBAL_DEVICE_FLAGS_ROLL_LOCK | mavlink.GIMBAL_DEVICE_FLAGS_PITCH_LOCK
            | mavlink.GIMBAL_DEVICE_FLAGS_YAW_LOCK | mavlink.GIMBAL_DEVICE_FLAGS_YAW_IN_EARTH_FRAME
        )  # fmt: skip
        self._mav.gimbal_device_attitude_status_send(
            0, 0, self.time_boot_ms, flags, euler_deg_to_quaternion(roll_deg, pitch_deg, yaw_deg),
            *self._gimbal_rates, 0, math.nan, math.nan, GIMBAL_DEVICE_ID,
        )  # fmt: skip

    def _send_tracking_status(self) -> None:
        tracking_on = self._tracking != "idle"
        x, y = self._target
        self._mav.camera_tracking_image_status_send(
            tracking_status_flags(self._tracking),
            mavlink.CAMERA_TRACKING_MODE_POINT if tracking_on else mavlink.CAMERA_TRACKING_MODE_NONE,
            mavlink.CAMERA_TRACKING_TARGET_DATA_IN_STATUS if tracking_on else 0,
            _nan_if_none(x), _nan_if_none(y), math.nan, math.nan, math.nan, math.nan, math.nan,
        )  # fmt: skip

    def _send_camera_settings(self) -> None:
        self._mav.camera_settings_send(self.time_boot_ms, mavlink.CAMERA_MODE_VIDEO, self._zoom_percent, math.nan)
        self._zoom_percent_sent = self._zoom_percent

    def _send_controller_param(self) -> None:
        self.parameters.report(CONTROLLER_PARAM, controller_param_value(self._controller))
        self.send_parameter(CONTROLLER_PARAM)
        self._controller_sent = self._controller

    def _send_camera_information(self) -> None:
        flags = mavlink.CAMERA_CAP_FLAGS_HAS_BASIC_ZOOM | mavlink.CAMERA_CAP_FLAGS_HAS_TRACKING_POINT
        width, height = self.image_size
        self._mav.camera_information_send(
            self.time_boot_ms, list(_name(VENDOR)), list(_name(MODEL)), 0,
            # the simulated optics have no physical focal length or sensor size: NaN is the standard "unknown"
            math.nan, math.nan, math.nan, width, height, 0, flags, 0, b"", GIMBAL_DEVICE_ID,
        )  # fmt: skip

    def _send_capture_status(self) -> None:
        # a tracking camera that records nothing: no image or video capture, no storage to fill
        self._mav.camera_capture_status_send(self.time_boot_ms, 0, 0, 0.0, 0, 0.0, 0)

    def _send_storage_information(self) -> None:
        # no storage: none counted, and no capacity to report (STORAGE_STATUS_NOT_SUPPORTED makes clients ignore it)
        self._mav.storage_information_send(
            self.time_boot_ms, 0, 0, mavlink.STORAGE_STATUS_NOT_SUPPORTED, 0.0, 0.0, 0.0, 0.0, 0.0
        )

    def _send_manager_information(self) -> None:
        self._mav.gimbal_manager_information_send(
            self.time_boot_ms, self.gimbal_limits.capabilities, GIMBAL_DEVICE_ID, *self.gimbal_limits.radians()
        )

    def _send_device_information(self) -> None:
        self._mav.gimbal_device_information_send(
            self.time_boot_ms, _name(VENDOR), _name(b"SIL 3-axis gimbal"), _name(b""), 0, 0, 0,
            self.gimbal_limits.capabilities & 0xFFFF, 0, *self.gimbal_limits.radians(), GIMBAL_DEVICE_ID,
        )  # fmt: skip

    def _send_manager_status(self) -> None:
        self._mav.gimbal_manager_status_send(
            self.time_boot_ms, MANAGER_FLAGS, GIMBAL_DEVICE_ID, *self.control.primary, *self.control.secondary
        )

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
        self.flush()

    # ---- commands --------------------------------------------------------------------------------------------
    def _message(self, msg: mavlink.MAVLink_message) -> OperatorCommand | None:
        """The gimbal manager's setpoint messages: acknowledged as the pointing command, so the operator knows."""
        kind = msg.get_type()
        if kind not in ("GIMBAL_MANAGER_SET_PITCHYAW", "GIMBAL_MANAGER_SET_ATTITUDE") or not self.addressed(msg)[0]:
            return None
        if msg.gimbal_device_id not in (0, GIMBAL_DEVICE_ID):
            return None  # another manager's gimbal device
        source = (msg.get_srcSystem(), msg.get_srcComponent())
        frame = yaw_frame(msg.flags)
        if kind == "GIMBAL_MANAGER_SET_PITCHYAW":
            rates = (msg.pitch_rate, msg.yaw_rate)
            answer = self._point(math.degrees(msg.pitch), math.degrees(msg.yaw), None, frame, rates, source)
        else:
            answer = self._point_attitude(msg, frame, source)
        self.ack(POINTING, answer.result, source)
        return answer.effect

    def _point_attitude(self, msg: mavlink.MAVLink_message, frame: str, source: tuple[int, int]) -> Answer:
        rates = (msg.angular_velocity_x, msg.angular_velocity_y, msg.angular_velocity_z)
        q = [float(v) for v in msg.q]
        if any(math.isnan(v) for v in q):
            return self._point(math.nan, math.nan, None, frame, rates, source)  # no attitude: rates only
        norm = math.sqrt(sum(v * v for v in q))
        if not (math.isfinite(norm) and norm > 1e-6):
            return Answer(mavlink.MAV_RESULT_DENIED)
        roll, pitch, yaw = quaternion_to_euler_deg([v / norm for v in q])
        return self._point(pitch, yaw, roll, frame, rates, source)

    def _command(
        self, command: int, params: tuple[float, ...], explicit: bool, source: tuple[int, int]
    ) -> Answer | None:
        p1, p2, p3, p4, p5, _, p7 = params
        if command == mavlink.MAV_CMD_CAMERA_TRACK_POINT:
            radius = 0.0 if math.isnan(p3) else p3
            if not all(0.0 <= v <= 1.0 for v in (p1, p2, radius)):  # NaN fails every comparison: refused too
                return Answer(mavlink.MAV_RESULT_DENIED)
            return Answer(
                mavlink.MAV_RESULT_ACCEPTED, effect=OperatorCommand("track_point", {"x": p1, "y": p2, "radius": radius})
            )
        if command == mavlink.MAV_CMD_CAMERA_STOP_TRACKING:
            return Answer(mavlink.MAV_RESULT_ACCEPTED, effect=OperatorCommand("stop_tracking", {}))
        if command == mavlink.MAV_CMD_SET_CAMERA_ZOOM:
            return self._zoom(whole(p1), p2)
        if command == mavlink.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW:
            if whole(p7) not in (0, GIMBAL_DEVICE_ID):
                return Answer(mavlink.MAV_RESULT_DENIED)  # another gimbal device of this component: there is none
            return self._point(p1, p2, None, yaw_frame(whole(p5, 0)), (p3, p4), source)
        if command == mavlink.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE:
            if whole(p7) not in (0, GIMBAL_DEVICE_ID) or not self.control.configure(params, source):
                return Answer(mavlink.MAV_RESULT_DENIED)
            return Answer(mavlink.MAV_RESULT_ACCEPTED, self._send_manager_status)  # who is in control now
        return None

    def _zoom(self, zoom_type: int, percent: float) -> Answer:
        if zoom_type != mavlink.ZOOM_TYPE_RANGE:
            return Answer(mavlink.MAV_RESULT_UNSUPPORTED)  # step/continuous/focal length/FOV zoom are not offered
        if not 0.0 <= percent <= 100.0:
            return Answer(mavlink.MAV_RESULT_DENIED)
        if self._gimbal_mode == "track":
            return Answer(mavlink.MAV_RESULT_TEMPORARILY_REJECTED)  # the tracker owns the zoom: stop tracking first
        zoom = percent_to_zoom(percent, self.zoom_range)
        return Answer(
            mavlink.MAV_RESULT_ACCEPTED, effect=OperatorCommand("set_zoom", {"zoom_percent": percent, "zoom": zoom})
        )

    def _point(
        self, pitch_deg: float, yaw_deg: float, roll_deg: float | None, frame: str, rates: tuple[float, ...],
        source: tuple[int, int],
    ) -> Answer:  # fmt: skip
        """Manual pointing; NaN keeps an axis where it is. Refused while tracking (the tracker owns the gimbal) and
        to anyone but the controlling ground station; angular rates are not offered."""
        if any(_turning(r) for r in rates):
            return Answer(mavlink.MAV_RESULT_DENIED)  # rate control: this gimbal manager takes angles only
        if not self.control.may_point(source):
            return Answer(mavlink.MAV_RESULT_DENIED)  # another ground station is in control of the gimbal
        if self._tracking in ("tracking", "coasting"):
            return Answer(mavlink.MAV_RESULT_TEMPORARILY_REJECTED)
        current_pitch, current_yaw, current_roll = self._gimbal_deg or (0.0, 0.0, 0.0)
        pitch = current_pitch if math.isnan(pitch_deg) else pitch_deg
        yaw = current_yaw if math.isnan(yaw_deg) else yaw_deg
        if math.isnan(yaw_deg):
            frame = "earth"  # the kept yaw is the reported one, which is earth-frame
        values = {"pitch_deg": pitch, "yaw_deg": yaw, "frame": frame}
        if roll_deg is not None:
            values["roll_deg"] = current_roll if math.isnan(roll_deg) else roll_deg
        if not all(math.isfinite(v) for v in (pitch, yaw, values.get("roll_deg", 0.0))):
            return Answer(mavlink.MAV_RESULT_DENIED)
        return Answer(mavlink.MAV_RESULT_ACCEPTED, effect=OperatorCommand("set_pitch_yaw", values))

    def _parameter_allowed(self, name: str, value: float) -> bool:
        return CONTROLLER_NAMES[int(value)] in self.controllers if 0 <= value < len(CONTROLLER_NAMES) else False

    def _parameter_changed(self, name: str, value: float) -> OperatorCommand:
        """PARAM_SET KURL_CTRL (checked against 0..2): the echo (PARAM_VALUE) carries the new value."""
        self._controller = self._controller_sent = CONTROLLER_NAMES[int(value)]
        return OperatorCommand("select_controller", {"controller": self._controller})
