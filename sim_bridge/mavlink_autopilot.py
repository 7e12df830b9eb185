"""The simulator on MAVLink, speaking as the UAV's autopilot (system 1, component 1).

Dialect `common`, MAVLink 2. Rates like a real autopilot's telemetry stream, by simulation time (the run may go
100x faster than real time; the time fields are simulation time too):
  HEARTBEAT (MAV_TYPE_FIXED_WING, auto mode, armed) and SYS_STATUS at 1 Hz;
  GLOBAL_POSITION_INT, ATTITUDE and VFR_HUD at 10 Hz.
The autopilot takes no commands here: what arrives on its socket is read and dropped so it cannot pile up.
The MAVLink plumbing (UDP endpoint, signing, sim-time rate limiter, one datagram per step) is kurl_msgs.mavlink,
shared with the onboard controller's camera component and the ground station.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from kurl_msgs.mavlink import AUTOPILOT_COMPONENT_ID, VEHICLE_SYSTEM_ID, Periodic, VehicleEndpoint, mavlink

if TYPE_CHECKING:
    from sim_bridge.flight import UavKinematics

HEARTBEAT_PERIOD_US = 1_000_000
SYS_STATUS_PERIOD_US = 1_000_000
POSITION_PERIOD_US = 100_000

# What a small fixed-wing autopilot flying an orbit has on board and in use.
SENSORS = (
    mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | mavlink.MAV_SYS_STATUS_SENSOR_DIFFERENTIAL_PRESSURE
    | mavlink.MAV_SYS_STATUS_SENSOR_GPS | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION | mavlink.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
)  # fmt: skip
# Health bit 0 means "error"; an absent sensor has none, and ground stations (MAVProxy's fence module) read a
# cleared bit of an absent subsystem as a fault, so every bit is set.
HEALTH_ALL_OK = 0xFFFFFFFF
BASE_MODE = (
    mavlink.MAV_MODE_FLAG_SAFETY_ARMED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
    | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED | mavlink.MAV_MODE_FLAG_AUTO_ENABLED
)  # fmt: skip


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


class AutopilotLink:
    """The autopilot's telemetry; call `update` once per control step with the UAV's kinematics."""

    def __init__(
        self, url: str = "udpout:127.0.0.1:14550", system_id: int = VEHICLE_SYSTEM_ID, signing_key: bytes | None = None
    ) -> None:
        self._endpoint = VehicleEndpoint(url, system_id, AUTOPILOT_COMPONENT_ID, signing_key)
        self._mav = self._endpoint.mav
        self._heartbeat = Periodic(HEARTBEAT_PERIOD_US)
        self._sys_status = Periodic(SYS_STATUS_PERIOD_US)
        self._position = Periodic(POSITION_PERIOD_US)
        self._last_attitude: tuple[int, tuple[float, float, float]] | None = None
        self.dropped_inbound = 0  # datagrams received and ignored (a ground station's requests)

    @property
    def local_address(self) -> tuple[str, int]:
        """The (host, port) this component sends from: where a ground station's replies arrive."""
        return self._endpoint.local_address

    def update(self, sim_time_us: int, uav: UavKinematics) -> None:
        """Send what is due at this simulation time."""
        mav = self._mav
        time_boot_ms = (sim_time_us // 1000) % 2**32
        if self._heartbeat.due(sim_time_us):
            mav.heartbeat_send(
                mavlink.MAV_TYPE_FIXED_WING, mavlink.MAV_AUTOPILOT_GENERIC, BASE_MODE, 0, mavlink.MAV_STATE_ACTIVE
            )
        if self._sys_status.due(sim_time_us):
            # voltage UINT16_MAX, current -1, remaining -1: the simulated aircraft has no battery model
            mav.sys_status_send(SENSORS, SENSORS, HEALTH_ALL_OK, 0, 0xFFFF, -1, -1, 0, 0, 0, 0, 0, 0)
        if self._position.due(sim_time_us):
            self._send_position(time_boot_ms, uav)
            self._send_attitude(sim_time_us, time_boot_ms, uav)
            vel_n, vel_e, _ = (float(v) for v in uav.vel_ned)
            mav.vfr_hud_send(
                float(uav.airspeed_mps), math.hypot(vel_n, vel_e), round(float(uav.heading_deg)) % 360,
                max(0, min(100, round(100.0 * float(uav.throttle)))), float(uav.alt_msl_m), float(uav.climb_mps),
            )  # fmt: skip
        self._endpoint.flush()
        # nothing is accepted here: what a ground station sends (requests) is dropped so it cannot pile up
        self.dropped_inbound += sum(1 for _ in self._endpoint.datagrams())

    def _send_position(self, time_boot_ms: int, uav: UavKinematics) -> None:
        vel_n, vel_e, vel_d = (float(v) for v in uav.vel_ned)
        # relative_alt is "above home"; over the simulator's flat ground that is the height above ground
        self._mav.global_position_int_send(
            time_boot_ms, round(float(uav.lat_deg) * 1e7), round(float(uav.lon_deg) * 1e7),
            round(float(uav.alt_msl_m) * 1000.0), round(float(uav.alt_agl_m) * 1000.0),
            _int16(vel_n * 100.0), _int16(vel_e * 100.0), _int16(vel_d * 100.0),
            round(float(uav.heading_deg) * 100.0) % 36000,
        )  # fmt: skip

    def _send_attitude(self, sim_time_us: int, time_boot_ms: int, uav: UavKinematics) -> None:
        euler = (float(uav.roll_rad), float(uav.pitch_rad), float(uav.yaw_rad))
        rates = (0.0, 0.0, 0.0)
        if self._last_attitude is not None and sim_time_us > self._last_attitude[0]:
            last_time_us, last_euler = self._last_attitude
            dt = (sim_time_us - last_time_us) / 1e6
            roll_dot, pitch_dot, yaw_dot = (_wrap_pi(new - old) / dt for new, old in zip(euler, last_euler))
            rates = body_rates(euler, (roll_dot, pitch_dot, yaw_dot))
        self._last_attitude = (sim_time_us, euler)
        self._mav.attitude_send(time_boot_ms, euler[0], euler[1], _wrap_pi(euler[2]), *rates)

    def close(self) -> None:
        self._endpoint.close()
