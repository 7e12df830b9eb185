"""The simulator on MAVLink, speaking as the UAV's autopilot (system 1, component 1).

Dialect `common`, MAVLink 2. Rates like a real autopilot's telemetry stream, by simulation time (the run may go
100x faster than real time; the time fields are simulation time too), each changeable with
MAV_CMD_SET_MESSAGE_INTERVAL:
  HEARTBEAT (MAV_TYPE_FIXED_WING, auto mode, armed) 1 Hz; SYS_STATUS and BATTERY_STATUS (the payload battery) 1 Hz;
  GLOBAL_POSITION_INT, ATTITUDE and VFR_HUD 10 Hz; HOME_POSITION once at start, whenever it changes, and on request.
What a ground station asks when it connects is answered (kurl_msgs.mavlink_services): every command addressed here
gets a COMMAND_ACK; MAV_CMD_REQUEST_MESSAGE (and the older MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
MAV_CMD_REQUEST_PROTOCOL_VERSION, MAV_CMD_GET_HOME_POSITION) for AUTOPILOT_VERSION, PROTOCOL_VERSION, HOME_POSITION and
the streamed messages; the parameter protocol for the flight targets (sim_bridge.autopilot_parameters), which retune
the aircraft; the mission protocol as a vehicle without a mission (MISSION_COUNT 0; uploads refused).
The MAVLink plumbing (UDP endpoint, signing, sim-time rate limiter, one datagram per step) is kurl_msgs.mavlink.
"""

from __future__ import annotations

import importlib.metadata
import math
from typing import TYPE_CHECKING

from kurl_msgs.mavlink import (
    AUTOPILOT_COMPONENT_ID,
    VEHICLE_SYSTEM_ID,
    MAVLink_protocol_version_message,
    Periodic,
    mavlink,
)
from kurl_msgs.mavlink_services import MessageSchedule, ParameterTable, VehicleComponent
from sim_bridge import autopilot_parameters
from sim_bridge.flight import HOME_GROUND_MSL_M, HOME_LAT_DEG, HOME_LON_DEG
from sim_bridge.payload_battery import CELLS, PayloadBattery

if TYPE_CHECKING:
    from kurl_msgs.config import KurlConfig
    from sim_bridge.autopilot_parameters import FlightTargets
    from sim_bridge.flight import UavKinematics

HEARTBEAT_PERIOD_US = 1_000_000
SYS_STATUS_PERIOD_US = 1_000_000
POSITION_PERIOD_US = 100_000

# What a small fixed-wing autopilot flying an orbit has on board and in use, its payload battery included.
SENSORS = (
    mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | mavlink.MAV_SYS_STATUS_SENSOR_DIFFERENTIAL_PRESSURE
    | mavlink.MAV_SYS_STATUS_SENSOR_GPS | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION | mavlink.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | mavlink.MAV_SYS_STATUS_SENSOR_BATTERY
)  # fmt: skip
# Health bit 0 means "error"; an absent sensor has none, and ground stations (MAVProxy's fence module) read a
# cleared bit of an absent subsystem as a fault, so every bit is set.
HEALTH_ALL_OK = 0xFFFFFFFF
BASE_MODE = (
    mavlink.MAV_MODE_FLAG_SAFETY_ARMED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
    | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED | mavlink.MAV_MODE_FLAG_AUTO_ENABLED
)  # fmt: skip
# What this autopilot does, as AUTOPILOT_VERSION says it: MAVLink 2, COMMAND_INT, integer parameters encoded byte-wise
# (kurl_msgs.mavlink.encode_param_value). No mission items, fence, rally points, FTP or offboard setpoints.
CAPABILITIES = (
    mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
)  # fmt: skip
MAVLINK_VERSION = 200  # PROTOCOL_VERSION: MAVLink 2 only (version, min and max)
UINT16_UNKNOWN = 0xFFFF
INT16_UNKNOWN = 0x7FFF
_CHARGE_STATES = {"ok": mavlink.MAV_BATTERY_CHARGE_STATE_OK, "low": mavlink.MAV_BATTERY_CHARGE_STATE_LOW,
                  "critical": mavlink.MAV_BATTERY_CHARGE_STATE_CRITICAL}  # fmt: skip


def software_version() -> int:
    """AUTOPILOT_VERSION.flight_sw_version of this build: major, minor, patch, FIRMWARE_VERSION_TYPE (byte by byte)."""
    try:
        parts = [int(p) for p in importlib.metadata.version("kurl").split(".")[:3]]
    except (importlib.metadata.PackageNotFoundError, ValueError):
        return 0  # "unknown"
    major, minor, patch = (parts + [0, 0, 0])[:3]
    return (major & 0xFF) << 24 | (minor & 0xFF) << 16 | (patch & 0xFF) << 8 | mavlink.FIRMWARE_VERSION_TYPE_DEV


def body_rates(
    euler_rad: tuple[float, float, float], euler_rate: tuple[float, float, float]
) -> tuple[float, float, float]:
    """Body rates (p, q, r) from ZYX Euler angles and their time derivatives (the kinematic equations)."""
    roll, pitch, _ = euler_rad
    roll_dot, pitch_dot, yaw_dot = euler_rate
    p = roll_dot - yaw_dot * math.sin(pitch)
    q = pitch_dot * math.cos(roll) + yaw_dot * math.sin(roll) * math.cos(pitch)
    r = -pitch_dot * math.sin(roll) + yaw_dot * math.cos(roll) * math.cos(pitch)
    return p, q, r


def _wrap_pi(angle: float) -> float:
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def _int16(value: float) -> int:
    return max(-32768, min(32767, round(value)))


class AutopilotLink(VehicleComponent):
    """The autopilot component; call `update` once per control step with the UAV's kinematics (it also answers what
    arrived). With `aircraft`, its parameters are that aircraft's flight targets and setting one retunes it."""

    LEGACY_REQUESTS = {
        mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
        mavlink.MAV_CMD_REQUEST_PROTOCOL_VERSION: MAVLink_protocol_version_message.id,
        mavlink.MAV_CMD_GET_HOME_POSITION: mavlink.MAVLINK_MSG_ID_HOME_POSITION,
    }

    def __init__(
        self, url: str = "udpout:127.0.0.1:14550", system_id: int = VEHICLE_SYSTEM_ID, signing_key: bytes | None = None,
        aircraft: FlightTargets | None = None,
        home: tuple[float, float, float] = (HOME_LAT_DEG, HOME_LON_DEG, HOME_GROUND_MSL_M),
    ) -> None:  # fmt: skip
        schedule = MessageSchedule({
            mavlink.MAVLINK_MSG_ID_SYS_STATUS: SYS_STATUS_PERIOD_US,
            mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: SYS_STATUS_PERIOD_US,
            mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: POSITION_PERIOD_US,
            mavlink.MAVLINK_MSG_ID_ATTITUDE: POSITION_PERIOD_US,
            mavlink.MAVLINK_MSG_ID_VFR_HUD: POSITION_PERIOD_US,
            mavlink.MAVLINK_MSG_ID_HOME_POSITION: None,
        })  # fmt: skip
        parameters = ParameterTable(autopilot_parameters.parameter_specs(aircraft))
        super().__init__(url, system_id, AUTOPILOT_COMPONENT_ID, signing_key, parameters, schedule)
        self.aircraft = aircraft
        self.home = home  # latitude, longitude (deg), altitude MSL (m) of the home point: the simulator's origin
        self._home_sent: tuple[float, float, float] | None = None
        self.battery = PayloadBattery()
        self._heartbeat = Periodic(HEARTBEAT_PERIOD_US)
        self._uav: UavKinematics | None = None
        self._sim_time_us = 0
        self._last_attitude: tuple[int, tuple[float, float, float]] | None = None
        self._rates = (0.0, 0.0, 0.0)
        self.missions_refused = 0  # mission uploads refused (this vehicle flies no missions)
        with_uav = self._with_uav
        self.requestable = {
            mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION: lambda _p: self._send_autopilot_version,
            MAVLink_protocol_version_message.id: lambda _p: self._send_protocol_version,
            mavlink.MAVLINK_MSG_ID_HOME_POSITION: lambda _p: self._send_home_position,
            mavlink.MAVLINK_MSG_ID_HEARTBEAT: lambda _p: self._send_heartbeat,
            mavlink.MAVLINK_MSG_ID_SYS_STATUS: lambda _p: self._send_sys_status,
            mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: lambda _p: self._send_battery_status,
            mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: with_uav(self._send_position),
            mavlink.MAVLINK_MSG_ID_ATTITUDE: with_uav(self._send_attitude),
            mavlink.MAVLINK_MSG_ID_VFR_HUD: with_uav(self._send_vfr_hud),
        }

    def _with_uav(self, send):
        """A request for a message of the UAV's state: it can be answered once a state has come."""
        return lambda _params: (lambda: send(self._uav)) if self._uav is not None else None

    # ---- telemetry ---------------------------------------------------------------------------------------------------
    def update(self, sim_time_us: int, uav: UavKinematics) -> None:
        """Send what is due at this simulation time, then answer what arrived."""
        self._sim_time_us = sim_time_us
        self.time_boot_ms = (sim_time_us // 1000) % 2**32
        self._uav = uav
        self.battery.update(sim_time_us)
        self._update_rates(sim_time_us, uav)
        due = self.schedule.due
        if self._heartbeat.due(sim_time_us):
            self._send_heartbeat()
        if self._home_sent != self.home or due(mavlink.MAVLINK_MSG_ID_HOME_POSITION, sim_time_us):
            self._send_home_position()
        if due(mavlink.MAVLINK_MSG_ID_SYS_STATUS, sim_time_us):
            self._send_sys_status()
        if due(mavlink.MAVLINK_MSG_ID_BATTERY_STATUS, sim_time_us):
            self._send_battery_status()
        for msg_id, send in (
            (mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, self._send_position),
            (mavlink.MAVLINK_MSG_ID_ATTITUDE, self._send_attitude),
            (mavlink.MAVLINK_MSG_ID_VFR_HUD, self._send_vfr_hud),
        ):
            if due(msg_id, sim_time_us):
                send(uav)
        self.flush()
        self.poll()

    def _send_heartbeat(self) -> None:
        self._mav.heartbeat_send(
            mavlink.MAV_TYPE_FIXED_WING, mavlink.MAV_AUTOPILOT_GENERIC, BASE_MODE, 0, mavlink.MAV_STATE_ACTIVE
        )

    def _send_sys_status(self) -> None:
        b = self.battery
        self._mav.sys_status_send(
            SENSORS, SENSORS, HEALTH_ALL_OK, 0, round(b.voltage_v * 1000.0), round(b.current_a * 100.0),
            round(100.0 * b.remaining), 0, 0, 0, 0, 0, 0,
        )  # fmt: skip

    def _send_battery_status(self) -> None:
        b = self.battery
        cells = [round(b.cell_voltage_v * 1000.0)] * CELLS + [UINT16_UNKNOWN] * (10 - CELLS)
        self._mav.battery_status_send(
            0, mavlink.MAV_BATTERY_FUNCTION_AVIONICS, mavlink.MAV_BATTERY_TYPE_LIPO, INT16_UNKNOWN, cells,
            round(b.current_a * 100.0), round(b.consumed_mah), -1, round(100.0 * b.remaining),
            round(b.time_remaining_s), _CHARGE_STATES[b.charge_state],
        )  # fmt: skip

    def _send_home_position(self) -> None:
        lat, lon, alt_m = self.home
        # the home point is the origin of the simulator's local frame, on its flat ground
        self._mav.home_position_send(
            round(lat * 1e7), round(lon * 1e7), round(alt_m * 1000.0), 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0],
            0.0, 0.0, 0.0, self._sim_time_us,
        )  # fmt: skip
        self._home_sent = self.home

    def _send_autopilot_version(self) -> None:
        # no hardware, so no board version, vendor, product or unique id (0: not provided)
        self._mav.autopilot_version_send(CAPABILITIES, software_version(), 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 0)

    def _send_protocol_version(self) -> None:
        # the hashes of the definitions and library in use are not known to this build: zero, "not provided"
        self._mav.send(MAVLink_protocol_version_message(MAVLINK_VERSION, MAVLINK_VERSION, MAVLINK_VERSION))

    def _send_position(self, uav: UavKinematics) -> None:
        vel_n, vel_e, vel_d = (float(v) for v in uav.vel_ned)
        # relative_alt is "above home"; over the simulator's flat ground that is the height above ground
        self._mav.global_position_int_send(
            self.time_boot_ms, round(float(uav.lat_deg) * 1e7), round(float(uav.lon_deg) * 1e7),
            round(float(uav.alt_msl_m) * 1000.0), round(float(uav.alt_agl_m) * 1000.0),
            _int16(vel_n * 100.0), _int16(vel_e * 100.0), _int16(vel_d * 100.0),
            round(float(uav.heading_deg) * 100.0) % 36000,
        )  # fmt: skip

    def _update_rates(self, sim_time_us: int, uav: UavKinematics) -> None:
        euler = (float(uav.roll_rad), float(uav.pitch_rad), float(uav.yaw_rad))
        if self._last_attitude is not None and sim_time_us > self._last_attitude[0]:
            last_time_us, last_euler = self._last_attitude
            dt = (sim_time_us - last_time_us) / 1e6
            roll_dot, pitch_dot, yaw_dot = (_wrap_pi(new - old) / dt for new, old in zip(euler, last_euler))
            self._rates = body_rates(euler, (roll_dot, pitch_dot, yaw_dot))
        else:
            self._rates = (0.0, 0.0, 0.0)
        self._last_attitude = (sim_time_us, euler)

    def _send_attitude(self, uav: UavKinematics) -> None:
        euler = (float(uav.roll_rad), float(uav.pitch_rad), float(uav.yaw_rad))
        self._mav.attitude_send(self.time_boot_ms, euler[0], euler[1], _wrap_pi(euler[2]), *self._rates)

    def _send_vfr_hud(self, uav: UavKinematics) -> None:
        vel_n, vel_e, _ = (float(v) for v in uav.vel_ned)
        self._mav.vfr_hud_send(
            float(uav.airspeed_mps), math.hypot(vel_n, vel_e), round(float(uav.heading_deg)) % 360,
            max(0, min(100, round(100.0 * float(uav.throttle)))), float(uav.alt_msl_m), float(uav.climb_mps),
        )  # fmt: skip

    # ---- what a ground station sends ---------------------------------------------------------------------------------
    def _parameter_changed(self, name: str, value: float) -> None:
        if self.aircraft is not None:
            autopilot_parameters.apply(self.aircraft, name, value)

    def _message(self, msg: mavlink.MAVLink_message) -> None:
        kind = msg.get_type()
        if kind not in ("MISSION_REQUEST_LIST", "MISSION_COUNT", "MISSION_CLEAR_ALL") or not self.addressed(msg)[1]:
            return
        source = (msg.get_srcSystem(), msg.get_srcComponent())
        mission_type = getattr(msg, "mission_type", mavlink.MAV_MISSION_TYPE_MISSION)
        if kind == "MISSION_REQUEST_LIST":
            self._mav.mission_count_send(*source, 0, mission_type)  # nothing on board: the orbit is flown by guidance
        elif kind == "MISSION_COUNT":
            self.missions_refused += 1
            self._mav.mission_ack_send(*source, mavlink.MAV_MISSION_UNSUPPORTED, mission_type)
        else:
            self._mav.mission_ack_send(*source, mavlink.MAV_MISSION_ACCEPTED, mission_type)  # nothing to clear


def autopilot_link(cfg: KurlConfig, aircraft: FlightTargets) -> AutopilotLink | None:
    """The autopilot on cfg.network.mavlink_out (None: 'none' or unset); its parameters retune `aircraft`. Signed with
    $KURL_MAVLINK_KEY when it is set."""
    url = cfg.network.mavlink_out
    if not url or url == "none":
        return None
    from kurl_msgs.mavlink import signing_key_from

    return AutopilotLink(url, cfg.network.mavlink_system_id, signing_key=signing_key_from(None), aircraft=aircraft)
