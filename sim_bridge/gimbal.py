"""The PTZ gimbal plant and the camera's vibration, vectorised with the batch axis first.

`GimbalPlant` is what the training side's correction model learns, so it has the dynamics of a real
servo gimbal rather than those of an ideal integrator. Each axis is a digital servo running at the physics
rate that tracks its setpoint as a first-order lag (time constant τ) whose speed is capped by a slew-rate
limit R: per servo tick h,

    x ← x + clip((1 − e^(−h/τ))·(x_sp − x), −R·h, R·h).

Far from the setpoint the axis slews at R, close to it the error decays exponentially. Angles are in the
earth-stabilised level frame (degrees); pitch and roll stop at their mechanical limits, yaw pans
continuously and takes the short way round across ±180°.

Zoom: a motorised zoom lens moves its focal length by a ratio per unit time, not by a fixed number of
"x" per second, so the zoom axis runs the same servo on ln z. `zoom_rate_limit_per_s` is quoted at the
reference zoom (`camera.zoom_ref`): 150 /s at 50x is 3 /s in ln z, i.e. 30 /s at 10x and 1200 /s at 400x.
Zoom's time constant applies to ln z too. (`log_zoom=False` gives a linear zoom axis instead.)

The setpoint is held over one call (a command arrives once per control period). For speed the `substeps`
servo ticks of one call are evaluated in closed form: the error shrinks by R·h per
tick while it is larger than R·h/(1 − e^(−h/τ)), then by the factor e^(−h/τ) per tick, so the count of
slewing ticks and the final error follow directly (one pass over the batch instead of `substeps`; the test
suite checks it against the tick-by-tick loop).
"""

from __future__ import annotations

import math

import numpy as np

from kurl_msgs.config import CameraConfig, GimbalConfig
from kurl_msgs.layout import yaw_pans_continuously

PITCH, YAW, ROLL, ZOOM = range(4)


def servo_ticks(
    error: np.ndarray, decay: np.ndarray, max_step: np.ndarray, ticks: int
) -> tuple[np.ndarray, np.ndarray]:
    """`ticks` servo updates e ← e − clip((1 − decay)·e, ±max_step) in closed form.

    error [N, A] (setpoint − state); decay = e^(−h/τ) and max_step = R·h, each [A] or [N, A].
    Returns (error after the ticks, the last tick's move), both [N, A]: the state moved by the move, the
    error shrank by it.
    """
    return _servo_ticks(error, _ServoConstants(np.asarray(decay, float), np.asarray(max_step, float)), ticks)


class _ServoConstants:
    """What `servo_ticks` derives from decay and max_step, precomputed (and, for a plant, broadcast to
    [N, A] once: numpy broadcasts a length-4 row across a large batch several times slower than it
    combines two arrays of the same shape)."""

    def __init__(self, decay: np.ndarray, max_step: np.ndarray) -> None:
        gain = 1.0 - decay
        self.max_step = max_step
        self.inv_max_step = 1.0 / max_step
        self.inv_gain = 1.0 / gain  # threshold / max_step: above threshold = max_step/gain the rate limit acts
        self.log_decay = np.log(decay)
        self.last_ratio = gain / decay


def _servo_ticks(error: np.ndarray, k: _ServoConstants, ticks: int) -> tuple[np.ndarray, np.ndarray]:
    magnitude = np.abs(error)
    # ticks spent slewing: those that start with |e| above the threshold, |e| dropping by max_step each
    slewing = np.minimum(np.maximum(np.ceil(magnitude * k.inv_max_step - k.inv_gain), 0.0), ticks)
    final = (magnitude - slewing * k.max_step) * np.exp((ticks - slewing) * k.log_decay)
    # the last tick slewed if every tick did; otherwise it was an exponential one: move = gain·e_before
    last = np.where(slewing >= ticks, k.max_step, final * k.last_ratio)
    return np.copysign(final, error), np.copysign(last, error)


class GimbalPlant:
    """N PTZ gimbals: pitch, yaw, roll (deg, earth-stabilised level frame) and zoom.

    Setpoint tracking with a first-order lag (time_constant_s), slew-rate limits (rate_limit_deg_s,
    zoom_rate_limit_per_s) and angle limits (pitch/roll clamp; yaw wraps and goes the short way round).
    """

    def __init__(self, n: int, gimbal: GimbalConfig, cam: CameraConfig, *, log_zoom: bool = True) -> None:
        self.n = n
        self.gimbal = gimbal
        self.cam = cam
        self.log_zoom = log_zoom
        self.time_constant_s = np.asarray(gimbal.time_constant_s, dtype=np.float64)
        zoom_rate = gimbal.zoom_rate_limit_per_s / cam.zoom_ref if log_zoom else gimbal.zoom_rate_limit_per_s
        # rate limits in servo coordinates: deg/s for the angles, ln z (or z) per second for the zoom
        self.servo_rate_limit = np.array([*gimbal.rate_limit_deg_s, zoom_rate], dtype=np.float64)
        yaw_lo, yaw_hi = gimbal.yaw_limits_deg
        self.continuous_yaw = yaw_pans_continuously(gimbal)
        # limits in servo coordinates as [N, 4] arrays (one clip per step; yaw's are open when it pans freely)
        lo = [
            gimbal.pitch_limits_deg[0],
            -math.inf if self.continuous_yaw else yaw_lo,
            gimbal.roll_limits_deg[0],
            math.log(cam.zoom_min) if log_zoom else cam.zoom_min,
        ]
        hi = [gimbal.pitch_limits_deg[1], math.inf if self.continuous_yaw else yaw_hi, gimbal.roll_limits_deg[1],
              math.log(cam.zoom_max) if log_zoom else cam.zoom_max]  # fmt: skip
        self._servo_lo = np.broadcast_to(np.array(lo), (n, 4)).copy()
        self._servo_hi = np.broadcast_to(np.array(hi), (n, 4)).copy()
        self._servo_cache_tick = math.nan
        self._servo = np.zeros((n, 4))  # the state in servo coordinates (ln z), kept so a step needs no log
        self._state = np.zeros((n, 4))
        self.rate = np.zeros((n, 4))
        self.reset(np.tile([0.0, 0.0, 0.0, cam.zoom_start], (n, 1)))

    @property
    def state(self) -> np.ndarray:
        """[N, 4] pitch_deg, yaw_deg, roll_deg, zoom (set it with `reset`)."""
        return self._state

    def _servo_constants(self, tick: float) -> _ServoConstants:
        """The servo's per-axis constants for one tick length, broadcast to [N, 4] (cached)."""
        if self._servo_cache_tick != tick:
            shape = (self.n, 4)
            decay = np.broadcast_to(np.exp(-tick / self.time_constant_s), shape).copy()
            max_step = np.broadcast_to(self.servo_rate_limit * tick, shape).copy()
            self._servo_cache = _ServoConstants(decay, max_step)
            self._servo_cache_tick = tick
        return self._servo_cache

    def clamp(self, setpoint: np.ndarray) -> np.ndarray:
        """Setpoints [N, 4] within the mechanical and optical limits (yaw wrapped when it pans continuously)."""
        g, cam = self.gimbal, self.cam
        out = np.array(setpoint, dtype=np.float64)
        out[:, PITCH] = np.clip(out[:, PITCH], *g.pitch_limits_deg)
        out[:, ROLL] = np.clip(out[:, ROLL], *g.roll_limits_deg)
        out[:, YAW] = _wrap_deg(out[:, YAW]) if self.continuous_yaw else np.clip(out[:, YAW], *g.yaw_limits_deg)
        out[:, ZOOM] = np.clip(out[:, ZOOM], cam.zoom_min, cam.zoom_max)
        return out

    def reset(self, state: np.ndarray, mask: np.ndarray | None = None) -> None:
        """Set the state [N, 4] (clamped to the limits) of the masked gimbals, at rest."""
        idx = slice(None) if mask is None else np.flatnonzero(mask)
        clamped = self.clamp(state)[idx]
        self._state[idx] = clamped
        self._servo[idx] = clamped
        if self.log_zoom:
            self._servo[idx, ZOOM] = np.log(clamped[..., ZOOM])
        self.rate[idx] = 0.0

    def step(self, setpoint: np.ndarray, dt: float, substeps: int) -> np.ndarray:
        """Track the setpoints [N, 4] for dt seconds as `substeps` servo ticks of dt/substeps; returns the state."""
        tick = dt / substeps
        current = self._servo
        target = np.array(setpoint, dtype=np.float64)
        if self.log_zoom:
            target[:, ZOOM] = np.log(np.maximum(target[:, ZOOM], self.cam.zoom_min))
        target = np.clip(target, self._servo_lo, self._servo_hi)
        if self.continuous_yaw:
            # the short way: aim at the copy of the setpoint nearest the current yaw
            target[:, YAW] = current[:, YAW] + _wrap_deg(target[:, YAW] - current[:, YAW])
        error, last_move = _servo_ticks(target - current, self._servo_constants(tick), substeps)
        servo = target - error
        if self.continuous_yaw:
            servo[:, YAW] = _wrap_deg(servo[:, YAW])
        state = servo.copy()
        rate = last_move * (1.0 / tick)
        if self.log_zoom:
            state[:, ZOOM] = np.exp(servo[:, ZOOM])
            # the last tick's mean zoom rate: z_end·(1 − e^(−Δln z))/h
            rate[:, ZOOM] = state[:, ZOOM] * -np.expm1(-last_move[:, ZOOM]) * (1.0 / tick)
        self._servo, self._state, self.rate = servo, state, rate
        return state


def _wrap_deg(angle_deg: np.ndarray) -> np.ndarray:
    """Wrap to [−180, 180) (floor-based: numpy's float modulo is several times slower on large batches)."""
    return angle_deg - 360.0 * np.floor((angle_deg + 180.0) * (1.0 / 360.0))


class CameraVibration:
    """The `uav` disturbance: small random pitch/roll jitter of the line of sight that the gimbal's encoders
    do not report.

    Each axis is a first-order Gauss–Markov (Ornstein–Uhlenbeck) process: 1-sigma `gimbal.vibration_deg`,
    corner frequency `gimbal.vibration_bandwidth_hz` (correlation time 1/(2π·f)), sampled exactly at any
    step. Yaw is not excited (the airframe's vibration modes are in pitch and roll). Disabled, it returns
    zeros and draws nothing.
    """

    def __init__(self, n: int, gimbal: GimbalConfig, rng: np.random.Generator, enabled: bool) -> None:
        self.n = n
        self.rng = rng
        self.enabled = enabled
        self.sigma_deg = gimbal.vibration_deg
        self.correlation_s = 1.0 / (2.0 * math.pi * gimbal.vibration_bandwidth_hz)
        self.offset_deg = np.zeros((n, 3))
        self.reset()

    def reset(self, mask: np.ndarray | None = None) -> None:
        """Start the masked cameras from the stationary distribution (no warm-up transient)."""
        if not self.enabled:
            return
        idx = slice(None) if mask is None else np.flatnonzero(mask)
        draws = self.rng.standard_normal((self.n, 2)) * self.sigma_deg  # drawn for all: the mask shifts no stream
        self.offset_deg[idx, PITCH] = draws[idx, 0]
        self.offset_deg[idx, ROLL] = draws[idx, 1]

    def step(self, dt: float) -> np.ndarray:
        """Advance dt seconds; returns offsets [N, 3] (pitch, yaw, roll) in degrees to add to the pointing."""
        if not self.enabled:
            return np.zeros((self.n, 3))
        decay = math.exp(-dt / self.correlation_s)
        innovation = self.rng.standard_normal((self.n, 2)) * (self.sigma_deg * math.sqrt(1.0 - decay * decay))
        offset = np.zeros((self.n, 3))  # a new array: what the caller holds does not change under it
        offset[:, PITCH] = decay * self.offset_deg[:, PITCH] + innovation[:, 0]
        offset[:, ROLL] = decay * self.offset_deg[:, ROLL] + innovation[:, 1]
        self.offset_deg = offset
        return offset
