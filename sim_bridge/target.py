"""Ground vehicles: N cars on the flat ground plane (NED, down = 0), vectorised with the batch axis first.

Each car is a unicycle with a speed and a turn rate. The motion mode gives a nominal turn-rate command:

* `rectilinear`: none (constant heading);
* `s_curve`: the derivative of a sinusoidal heading, A·ω·cos(ω·t + φ) with a random phase φ;
* `random`: an Ornstein–Uhlenbeck turn rate of stationary 1-sigma `random_turn_rate_deg_s` and correlation
  time `VehicleLimits.random_turn_correlation_s` (smooth turns of random size and direction).

The `vehicle` disturbance adds, as the paper describes, turns in arbitrary directions (Poisson events, each a
new heading change uniform in ±180°, flown out at the turn limit) and random speed changes (Poisson events,
each a new target speed uniform in `disturbed_speed_range_mps`, reached within the acceleration limits).

What keeps it physical (`VehicleLimits`): the turn rate is limited by the yaw rate a driver can produce, the
lateral acceleration of a car that does not skid (ω ≤ a_lat/v) and full steering lock (ω ≤ v/R_min, so a car
at rest does not turn); the steering responds with a first-order lag; speed changes within the acceleration
and braking limits.

Cost matters: the world model steps 4096 cars per policy step. Every update is a handful of column
operations, the OU and event noise are uniform draws (numpy's Gaussian sampler is ~5× slower per sample; a
uniform innovation scaled to unit variance gives the same second-order statistics, and the OU sum over its
correlation time is Gaussian in all but the far tails), and both Poisson event streams share one uniform.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from kurl_msgs.config import TargetConfig

_TWO_PI = 2.0 * math.pi
_SQRT12 = math.sqrt(12.0)  # uniform(−½, ½)·√12 has unit variance


@dataclass(frozen=True)
class VehicleLimits:
    """What a road vehicle can do, and the time scales of its random manoeuvres."""

    max_turn_rate_deg_s: float = 25.0
    max_lateral_accel_mps2: float = 4.0  # ~0.4 g: brisk, no skidding
    min_turn_radius_m: float = 6.0  # full steering lock
    max_accel_mps2: float = 2.5
    max_decel_mps2: float = 3.0
    steering_time_constant_s: float = 0.4
    random_turn_correlation_s: float = 4.0
    turn_event_interval_s: float = 8.0  # mean time between disturbance turns
    speed_event_interval_s: float = 5.0  # mean time between disturbance speed changes
    turn_settle_s: float = 1.0  # a disturbance turn's last part decays with this time constant
    speed_settle_s: float = 2.0  # likewise for speed changes


def _wrap(angle: np.ndarray) -> np.ndarray:
    return angle - _TWO_PI * np.floor((angle + math.pi) * (1.0 / _TWO_PI))


class GroundVehicles:
    """N ground vehicles on the ground plane (NED, down = 0).

    Deterministic given the rng: every reset and step draws the same amount of noise whatever the mask,
    so which cars reset never shifts another car's random stream. `step(dt, noise)` takes the uniforms
    explicitly (rows × N, see `noise_rows`), which makes a batch comparable car by car with single runs.
    """

    def __init__(
        self, n: int, cfg: TargetConfig, rng: np.random.Generator, limits: VehicleLimits | None = None
    ) -> None:
        self.n = n
        self.cfg = cfg
        self.rng = rng
        self.limits = limits or VehicleLimits()
        self.motion = cfg.motion
        self.disturbed = cfg.vehicle_disturbed
        self.pos = np.zeros((n, 3))
        self.vel = np.zeros((n, 3))
        self.heading_rad = np.zeros(n)
        self.speed_mps = np.full(n, cfg.speed_mps)
        self.turn_rate_rad_s = np.zeros(n)
        # motion and disturbance states
        self.s_curve_cos = np.ones(n)  # the s-curve phase as a unit phasor (cos, sin)
        self.s_curve_sin = np.zeros(n)
        self.random_turn_cmd_rad_s = np.zeros(n)
        self.pending_turn_rad = np.zeros(n)
        self.speed_target_mps = np.full(n, cfg.speed_mps)
        self._nominal_turn_limit = float(self.turn_rate_limit(cfg.speed_mps))
        self.reset()

    # -- parameters ---------------------------------------------------------------------------------

    @property
    def noise_rows(self) -> int:
        """Rows of uniforms one step consumes: one for the random motion, one for the disturbance events."""
        return int(self.motion == "random") + int(self.disturbed)

    @property
    def _s_curve_omega(self) -> float:
        return _TWO_PI / self.cfg.s_curve_period_s

    def turn_rate_limit(self, speed_mps: np.ndarray | float) -> np.ndarray | float:
        """Largest turn rate rad/s at a speed: yaw-rate, lateral-acceleration and steering-lock limits."""
        lim = self.limits
        max_rate = math.radians(lim.max_turn_rate_deg_s)
        # min(ω_max, a/v) = a / max(v, a/ω_max): one operation fewer on N cars, and no division by zero
        lateral = lim.max_lateral_accel_mps2 / np.maximum(speed_mps, lim.max_lateral_accel_mps2 / max_rate)
        return np.minimum(lateral, np.asarray(speed_mps) * (1.0 / lim.min_turn_radius_m))

    # -- reset and step -----------------------------------------------------------------------------

    def reset(self, mask: np.ndarray | None = None) -> None:
        """Random heading, position at the origin, speed cfg.speed_mps; motion states from their stationary laws."""
        idx = slice(None) if mask is None else np.flatnonzero(mask)
        n, cfg = self.n, self.cfg
        draws = self.rng.random((3, n))  # heading, s-curve phase, OU start (same draws whatever the mask)
        heading = (draws[0] * 2.0 - 1.0) * math.pi
        phase = draws[1] * _TWO_PI
        ou_start = (draws[2] - 0.5) * (_SQRT12 * math.radians(cfg.random_turn_rate_deg_s))
        self.pos[idx] = 0.0
        self.heading_rad[idx] = heading[idx]
        self.speed_mps[idx] = cfg.speed_mps
        self.speed_target_mps[idx] = cfg.speed_mps
        self.pending_turn_rad[idx] = 0.0
        self.s_curve_cos[idx] = np.cos(phase[idx])
        self.s_curve_sin[idx] = np.sin(phase[idx])
        self.random_turn_cmd_rad_s[idx] = ou_start[idx]
        # start in the motion's own turn, not with a steering transient
        if self.motion == "s_curve":
            amplitude = math.radians(cfg.s_curve_amplitude_deg) * self._s_curve_omega
            self.turn_rate_rad_s[idx] = amplitude * self.s_curve_cos[idx]
        elif self.motion == "random":
            self.turn_rate_rad_s[idx] = ou_start[idx]
        else:
            self.turn_rate_rad_s[idx] = 0.0
        h = self.heading_rad[idx]
        self.vel[idx, 0] = cfg.speed_mps * np.cos(h)
        self.vel[idx, 1] = cfg.speed_mps * np.sin(h)
        self.vel[idx, 2] = 0.0

    def step(self, dt: float, noise: np.ndarray | None = None) -> None:
        """Advance dt seconds. `noise`: uniforms [noise_rows, N] in [0, 1); drawn from the rng when None."""
        if noise is None and self.noise_rows:
            noise = self.rng.random((self.noise_rows, self.n))
        lim, cfg = self.limits, self.cfg
        row = 0

        # nominal turn-rate command of the motion mode
        if self.motion == "s_curve":
            # the phase as a unit phasor turned by a fixed rotation: 6 multiply-adds instead of a float64 cos
            c, s = math.cos(self._s_curve_omega * dt), math.sin(self._s_curve_omega * dt)
            cos_p, sin_p = self.s_curve_cos, self.s_curve_sin
            self.s_curve_cos, self.s_curve_sin = cos_p * c - sin_p * s, sin_p * c + cos_p * s
            cmd = (math.radians(cfg.s_curve_amplitude_deg) * self._s_curve_omega) * self.s_curve_cos
        elif self.motion == "random":
            # exact discretisation of the OU process: the stationary variance does not depend on dt
            decay = math.exp(-dt / lim.random_turn_correlation_s)
            gain = math.radians(cfg.random_turn_rate_deg_s) * math.sqrt(1.0 - decay * decay) * _SQRT12
            self.random_turn_cmd_rad_s *= decay
            self.random_turn_cmd_rad_s += gain * noise[row] - 0.5 * gain
            cmd = self.random_turn_cmd_rad_s
            row += 1
        else:
            cmd = 0.0

        if self.disturbed:
            self._disturb_speed(noise[row], dt)
            limit = self.turn_rate_limit(self.speed_mps)
            cmd = cmd + self._disturb_turn(dt, limit)
        else:
            limit = self._nominal_turn_limit  # one scalar: the speed never changes
            if self.motion == "rectilinear":
                self.pos += self.vel * dt
                return

        cmd = np.minimum(np.maximum(cmd, -limit), limit)
        old_rate = self.turn_rate_rad_s
        lag = math.exp(-dt / lim.steering_time_constant_s)
        self.turn_rate_rad_s = old_rate * lag + cmd * (1.0 - lag)
        if self.disturbed:  # the tyres' limit holds for the turn already under way when the car speeds up
            self.turn_rate_rad_s = np.minimum(np.maximum(self.turn_rate_rad_s, -limit), limit)
        self.heading_rad = _wrap(self.heading_rad + (0.5 * dt) * (old_rate + self.turn_rate_rad_s))
        # trapezoidal position update (exact for constant acceleration along a straight line), in two halves
        self.pos += (0.5 * dt) * self.vel
        # float32 cos/sin: numpy's float64 ones are scalar loops, ~6× slower at N = 4096; the direction is good
        # to ~1e-7 rad, i.e. micrometres over an episode, and the heading itself stays float64
        h32 = self.heading_rad.astype(np.float32)
        speed = self.speed_mps if self.disturbed else cfg.speed_mps
        self.vel[:, 0] = speed * np.cos(h32)
        self.vel[:, 1] = speed * np.sin(h32)
        self.pos += (0.5 * dt) * self.vel

    def _disturb_speed(self, uniform: np.ndarray, dt: float) -> None:
        """Disturbance events, then the speed change within the acceleration limits.

        One uniform per car serves both Poisson streams: u < p_turn is a turn event, p_turn ≤ u < p_turn +
        p_speed a speed event, and the position of u inside its interval, itself uniform, gives the event's
        value (two events in one step, probability ~p_turn·p_speed, are merged into one).
        """
        lim, cfg = self.limits, self.cfg
        p_turn = 1.0 - math.exp(-dt / lim.turn_event_interval_s)
        p_speed = min(1.0 - math.exp(-dt / lim.speed_event_interval_s), 1.0 - p_turn)
        # events are rare: find the candidates with one pass over N, then split and fill the few hits
        hits = np.flatnonzero(uniform < p_turn + p_speed)
        if hits.size:
            u = uniform[hits]
            turns, speeds = u < p_turn, u >= p_turn
            self.pending_turn_rad[hits[turns]] = (u[turns] * (2.0 / p_turn) - 1.0) * math.pi
            lo, hi = cfg.disturbed_speed_range_mps
            self.speed_target_mps[hits[speeds]] = lo + (u[speeds] - p_turn) * ((hi - lo) / p_speed)
        accel = (self.speed_target_mps - self.speed_mps) * (1.0 / lim.speed_settle_s)
        accel = np.minimum(np.maximum(accel, -lim.max_decel_mps2), lim.max_accel_mps2)
        self.speed_mps = np.maximum(self.speed_mps + accel * dt, 0.0)

    def _disturb_turn(self, dt: float, limit: np.ndarray) -> np.ndarray:
        """The pending disturbance turn's rate command [N] rad/s: at the turn limit, then settling exponentially."""
        turn_cmd = np.minimum(np.maximum(self.pending_turn_rad * (1.0 / self.limits.turn_settle_s), -limit), limit)
        self.pending_turn_rad -= turn_cmd * dt
        return turn_cmd

    # -- views --------------------------------------------------------------------------------------

    def subset(self, idx: np.ndarray | slice) -> GroundVehicles:
        """A new batch holding copies of some cars' states (same config, limits and rng)."""
        sub = GroundVehicles.__new__(GroundVehicles)
        sub.__dict__.update(self.__dict__)
        for name, value in self.__dict__.items():
            if isinstance(value, np.ndarray):
                setattr(sub, name, value[idx].copy())
        sub.n = sub.pos.shape[0]
        return sub
