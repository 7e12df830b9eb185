"""The paper's PID baseline: PID on the image error, incremental pitch/yaw commands, zoom fixed at 50x.

The error is the pixel offset turned into the angles the gimbal must move (through the camera model), and
the command is an increment on the measured angles, as the paper's baselines output "incremental adjustments
of the three-axis angles". The gimbal holding its position is then the loop's integrator: the proportional
term alone settles a stationary target with no error, and the small integral term takes out the lag behind
a line of sight that keeps turning (the orbit turns it about 1.75°/s).

It has no memory of the target: while the tracker reports nothing it holds its last setpoint. That is the
point of the baseline.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from firmware_sim.controllers.base import (
    Decision,
    WithoutFallback,
    centre_location_error,
    integrated,
    pointing_error_deg,
)
from kurl_msgs.config import KurlConfig
from kurl_msgs.wire import CameraState, ControllerId, TrackingState, UavState


@dataclass(frozen=True)
class PidGains:
    """Gains per control period, on the angular error in degrees.

    Tuned on a first-order gimbal (time constant 0.06 s, period 0.1 s: 81 % of a step closes per period).
    kp 0.9 alone settles a step to 1 % in three periods without overshoot but trails the orbit's turning line
    of sight (0.175° per period) by 0.23°, 12 px at 50x. The integral removes that lag in about three
    seconds; it only integrates within `integral_zone_deg` of the target (conditional integration), so a large
    step does not wind it up: the worst overshoot of any step is under 2 px at 50x (0.03°).
    The derivative is off: on a plant this well damped it would only pass tracker noise through.
    """

    kp: float = 0.9
    ki: float = 0.1
    kd: float = 0.0
    integral_zone_deg: float = 0.4  # about 20 px at 50x; must exceed the P-only ramp lag to remove it
    integral_limit_deg: float = 2.0  # anti-windup bound on the integral's contribution


class PidController(WithoutFallback):
    """PID pointing at the tracker's target, roll held at 0, zoom held at the start zoom (50x)."""

    controller_id = ControllerId.PID
    name = "pid"
    estimator = None  # no memory of the target: the failsafe holds the bearing

    def __init__(self, cfg: KurlConfig, gains: PidGains | None = None, zoom: float | None = None) -> None:
        self.cfg = cfg
        self.gains = gains or PidGains()
        self.zoom = cfg.camera.zoom_start if zoom is None else float(zoom)
        # (pitch, yaw) pairs and the setpoint as Python floats: on one camera numpy's cost per call would be many
        # times the arithmetic
        self._setpoint = (0.0, 0.0, 0.0, self.zoom)
        self._integral = (0.0, 0.0)
        self._prev_error: tuple[float, float] | None = None

    def reset(self, camera_state: CameraState, uav_state: UavState | None) -> None:
        self._setpoint = (camera_state.pitch_deg, camera_state.yaw_deg, 0.0, self.zoom)
        self._integral = (0.0, 0.0)
        self._prev_error = None

    def step(self, camera_state: CameraState, uav_state: UavState | None) -> Decision:
        c = camera_state
        if not c.target_valid:
            # No memory: hold. The derivative restarts on re-acquisition instead of kicking on a stale error.
            self._prev_error = None
            return Decision(np.array(self._setpoint), TrackingState.COASTING, None)
        g = self.gains
        error = pointing_error_deg(c, self.cfg)
        if g.ki > 0:
            bound = g.integral_limit_deg / g.ki
            self._integral = tuple(integrated(i, e, g.integral_zone_deg, bound) for i, e in zip(self._integral, error))
        derivative = (0.0, 0.0) if self._prev_error is None else (error[0] - self._prev_error[0],
                                                                  error[1] - self._prev_error[1])  # fmt: skip
        self._prev_error = error
        pitch, yaw = (g.kp * e + g.ki * i + g.kd * d for e, i, d in zip(error, self._integral, derivative))
        self._setpoint = (c.pitch_deg + pitch, c.yaw_deg + yaw, 0.0, self.zoom)
        return Decision(np.array(self._setpoint), TrackingState.TRACKING, centre_location_error(c))
