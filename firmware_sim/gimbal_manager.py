"""The gimbal manager's state (gimbal protocol v2): who is in control, and what the gimbal can do and reach.

The camera component (firmware_sim.mavlink_camera) is gimbal manager and gimbal device in one, its gimbal being
device 1. A ground station takes primary control with MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE and sees who holds it in
GIMBAL_MANAGER_STATUS; while someone is in control, pointing commands from anyone else are refused. The limits and
capabilities come from the configuration's gimbal, so GIMBAL_MANAGER_INFORMATION and GIMBAL_DEVICE_INFORMATION say
what the simulated gimbal really does: three axes, all earth-stabilised (locked to the horizon, yaw from north),
continuous pan.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from kurl_msgs.config import GimbalConfig
from kurl_msgs.mavlink import mavlink

# MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE's special values for a system or component id
LEAVE_UNCHANGED, SENDER_TAKES_CONTROL, RELEASE_CONTROL = -1, -2, -3
NOBODY = (0, 0)
# The manager's and the device's capability flags share their bit values (the standard keeps them aligned).
CAPABILITIES = (
    mavlink.GIMBAL_MANAGER_CAP_FLAGS_HAS_ROLL_AXIS | mavlink.GIMBAL_MANAGER_CAP_FLAGS_HAS_ROLL_LOCK
    | mavlink.GIMBAL_MANAGER_CAP_FLAGS_HAS_PITCH_AXIS | mavlink.GIMBAL_MANAGER_CAP_FLAGS_HAS_PITCH_LOCK
    | mavlink.GIMBAL_MANAGER_CAP_FLAGS_HAS_YAW_AXIS | mavlink.GIMBAL_MANAGER_CAP_FLAGS_HAS_YAW_LOCK
    | mavlink.GIMBAL_MANAGER_CAP_FLAGS_SUPPORTS_YAW_IN_EARTH_FRAME
)  # fmt: skip
# roll, pitch and yaw locked to the horizon and north: the gimbal's state, as GIMBAL_MANAGER_STATUS reports it
MANAGER_FLAGS = (
    mavlink.GIMBAL_MANAGER_FLAGS_ROLL_LOCK | mavlink.GIMBAL_MANAGER_FLAGS_PITCH_LOCK
    | mavlink.GIMBAL_MANAGER_FLAGS_YAW_LOCK | mavlink.GIMBAL_MANAGER_FLAGS_YAW_IN_EARTH_FRAME
)  # fmt: skip


@dataclass(frozen=True)
class GimbalLimits:
    """The gimbal's reach in degrees (earth frame), as the configuration's [gimbal] section gives it."""

    roll_deg: tuple[float, float] = (-40.0, 40.0)
    pitch_deg: tuple[float, float] = (-110.0, 30.0)
    yaw_deg: tuple[float, float] = (-180.0, 180.0)

    @classmethod
    def from_config(cls, gimbal: GimbalConfig) -> GimbalLimits:
        return cls(tuple(gimbal.roll_limits_deg), tuple(gimbal.pitch_limits_deg), tuple(gimbal.yaw_limits_deg))

    @property
    def continuous_yaw(self) -> bool:
        return self.yaw_deg[1] - self.yaw_deg[0] >= 360.0

    @property
    def capabilities(self) -> int:
        return CAPABILITIES | (mavlink.GIMBAL_MANAGER_CAP_FLAGS_SUPPORTS_INFINITE_YAW if self.continuous_yaw else 0)

    def radians(self) -> tuple[float, float, float, float, float, float]:
        """(roll_min, roll_max, pitch_min, pitch_max, yaw_min, yaw_max) in radians, as the information messages want
        them; an unlimited yaw is ±π (NaN would say "unknown")."""
        return tuple(math.radians(v) for v in (*self.roll_deg, *self.pitch_deg, *self.yaw_deg))


def _configured(value: float, current: int, sender: int) -> int | None:
    """The id one CONFIGURE parameter asks for; None when it is not a valid id or special value."""
    if not math.isfinite(value) or value != int(value):
        return None
    value = int(value)
    if value == LEAVE_UNCHANGED:
        return current
    if value == SENDER_TAKES_CONTROL:
        return sender
    return value if 0 <= value <= 255 else None


class GimbalControl:
    """Primary and secondary control of the gimbal, as (system id, component id); (0, 0) is nobody."""

    def __init__(self) -> None:
        self.primary = NOBODY
        self.secondary = NOBODY

    def configure(self, params: tuple[float, ...], sender: tuple[int, int]) -> bool:
        """MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE params 1-4 (primary system, component, secondary system, component)
        from `sender`; False, and nothing changed, for values the command does not define."""
        chosen = []
        for current, value in ((self.primary, params[0:2]), (self.secondary, params[2:4])):
            if all(v == RELEASE_CONTROL for v in value):
                chosen.append(NOBODY if current == sender else current)  # only the holder can release
                continue
            ids = tuple(_configured(v, c, s) for v, c, s in zip(value, current, sender))
            if None in ids:
                return False
            chosen.append(ids)
        self.primary, self.secondary = chosen
        return True

    def may_point(self, sender: tuple[int, int]) -> bool:
        """Nobody in control: anyone may point the gimbal; else only the primary or secondary controller."""
        return self.primary == NOBODY or sender in (self.primary, self.secondary)
