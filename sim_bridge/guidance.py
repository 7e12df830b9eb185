"""Standoff tracking of a moving ground target by a fixed-wing UAV.

Lyapunov guidance vector field (Frew, Lawrence and Morris, "Coordinated standoff tracking of moving
targets using Lyapunov guidance vector fields", JGCD 2008): from the UAV's position relative to the
target, a velocity field of constant magnitude whose only limit cycle is the circle of radius r_d,

    f(x, y) = −(v/d)·[ x·(d² − r²)/(d² + r²) + s·y·2dr/(d² + r²),
                       y·(d² − r²)/(d² + r²) − s·x·2dr/(d² + r²) ],   d = |(x, y)|,

with (x, y) = (north, east) and s = +1 for a clockwise orbit seen from above (−1 anticlockwise). Far from
the target it points straight in, on the circle it is tangent, inside it spirals out. The target's own
velocity is added so that the field holds *relative* to the moving target, the course of that ground
velocity is the command, and a coordinated-turn law turns the course error into a bank angle.

Everything is vectorised with the batch axis first (the world model flies thousands of UAVs at once) and
works on ground course, not heading, so wind is rejected by feedback. `KinematicUav` is the point-mass
aircraft of the world model; `sim_bridge.flight.JsbsimUav` flies JSBSim with the same functions.
"""

from __future__ import annotations

import math

import numpy as np

from kurl_msgs.config import KurlConfig

GRAVITY_MPS2 = 9.80665
_MIN_DISTANCE_M = 1e-3  # the field is singular at the target itself
_TWO_PI = 2.0 * np.pi


def wrap_rad(angle_rad: np.ndarray) -> np.ndarray:
    """Wrap angles to [−π, π) (floor-based: numpy's float modulo is ~8× slower at N = 4096)."""
    a = np.asarray(angle_rad, dtype=np.float64)
    return a - _TWO_PI * np.floor((a + np.pi) * (1.0 / _TWO_PI))


def _unit_field(
    x: np.ndarray, y: np.ndarray, radius_m: float | np.ndarray, clockwise: bool
) -> tuple[np.ndarray, np.ndarray]:
    """Unit field (north, east components) at relative position (x, y); column arrays keep it fast at large N.

    Written as f̂ = a·(x, y) + b·(y, −x) with a = −(d² − r²)/(d·(d² + r²)) and b = ∓2r/(d² + r²), which is
    the module formula with the common factors folded (fewer passes over the batch).
    """
    d2 = x * x + y * y
    inv = 1.0 / (d2 + radius_m * radius_m)
    a = (radius_m * radius_m - d2) * inv / np.maximum(np.sqrt(d2), _MIN_DISTANCE_M)
    b = (-2.0 * radius_m if clockwise else 2.0 * radius_m) * inv
    return a * x + b * y, a * y - b * x


def _course(
    x: np.ndarray,
    y: np.ndarray,
    vtx: np.ndarray,
    vty: np.ndarray,
    radius_m: float | np.ndarray,
    speed: np.ndarray,
    clockwise: bool,
    excess_speed2: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Desired ground velocity (north, east) with target-velocity compensation; see `standoff_velocity`.

    excess_speed2 = V² − |v_t|² may be passed in when the caller evaluates the field twice.
    """
    fx, fy = _unit_field(x, y, radius_m, clockwise)
    if excess_speed2 is None:
        excess_speed2 = speed * speed - (vtx * vtx + vty * vty)
    along = vtx * fx + vty * fy
    k = np.sqrt(np.maximum(along * along + excess_speed2, 0.0)) - along
    return vtx + k * fx, vty + k * fy


def standoff_field(
    rel_pos_ne: np.ndarray, radius_m: float | np.ndarray, speed_mps: float, clockwise: bool = False
) -> np.ndarray:
    """The Lyapunov guidance vector field [N, 2] (north, east) at positions [N, 2] relative to the target; |f| = speed."""
    rel = np.asarray(rel_pos_ne, dtype=np.float64)
    fx, fy = _unit_field(rel[..., 0], rel[..., 1], radius_m, clockwise)
    return np.stack([speed_mps * fx, speed_mps * fy], axis=-1)


def standoff_velocity(
    rel_pos_ne: np.ndarray,
    target_vel_ne: np.ndarray,
    radius_m: float | np.ndarray,
    speed_mps: np.ndarray,
    clockwise: bool = False,
) -> np.ndarray:
    """Desired ground velocity [N, 2]: target velocity + the field direction, scaled so that |v| = speed_mps.

    The UAV cannot change speed to follow the field, so the share of the field is chosen to make the
    commanded ground speed equal the UAV's: |v_t + k·f̂| = V gives k = −v_t·f̂ + sqrt((v_t·f̂)² − |v_t|² + V²).
    A target faster than the UAV (no real root) gets k = −v_t·f̂, the best the UAV can do.
    """
    rel = np.asarray(rel_pos_ne, dtype=np.float64)
    vt = np.asarray(target_vel_ne, dtype=np.float64)
    vx, vy = _course(rel[..., 0], rel[..., 1], vt[..., 0], vt[..., 1], radius_m, np.asarray(speed_mps), clockwise)
    return np.stack([vx, vy], axis=-1)


def standoff_course(
    rel_pos_ne: np.ndarray,
    target_vel_ne: np.ndarray,
    radius_m: float | np.ndarray,
    speed_mps: np.ndarray,
    clockwise: bool = False,
) -> np.ndarray:
    """Desired ground course [N] rad (from north towards east) to converge on and hold the standoff circle."""
    velocity = standoff_velocity(rel_pos_ne, target_vel_ne, radius_m, speed_mps, clockwise)
    return np.arctan2(velocity[..., 1], velocity[..., 0])


def standoff_guidance(
    rel_pos_ne: np.ndarray,
    rel_vel_ne: np.ndarray,
    target_vel_ne: np.ndarray,
    radius_m: float | np.ndarray,
    speed_mps: np.ndarray,
    clockwise: bool = False,
    horizon_s: float = 0.25,
) -> tuple[np.ndarray, np.ndarray]:
    """Desired ground course [N] rad and its rate [N] rad/s as the UAV moves through the field.

    The rate is a directional difference of the course along the relative velocity over `horizon_s`
    (the target velocity held): on the circle it is the orbit's own turn rate ±V/r (to ~0.4 % at 0.25 s:
    the chord leaves the circle by V²h²/2r), which the bank law would otherwise have to build up as a
    steady course error.
    """
    rel = np.asarray(rel_pos_ne, dtype=np.float64)
    rv = np.asarray(rel_vel_ne, dtype=np.float64)
    vt = np.asarray(target_vel_ne, dtype=np.float64)
    return _guidance(
        rel[..., 0], rel[..., 1], rv[..., 0], rv[..., 1], vt[..., 0], vt[..., 1],
        radius_m, np.asarray(speed_mps), clockwise, horizon_s,
    )  # fmt: skip


def _guidance(
    x: np.ndarray,
    y: np.ndarray,
    rvx: np.ndarray,
    rvy: np.ndarray,
    vtx: np.ndarray,
    vty: np.ndarray,
    radius_m: float | np.ndarray,
    speed: np.ndarray,
    clockwise: bool,
    horizon_s: float,
) -> tuple[np.ndarray, np.ndarray]:
    """`standoff_guidance` on column arrays: [N, 2] slices cost ~10× more per element in numpy."""
    excess = speed * speed - (vtx * vtx + vty * vty)
    now_x, now_y = _course(x, y, vtx, vty, radius_m, speed, clockwise, excess)
    ahead_x, ahead_y = _course(x + horizon_s * rvx, y + horizon_s * rvy, vtx, vty, radius_m, speed, clockwise, excess)
    course = np.arctan2(now_y, now_x)
    # the signed angle between the two commanded velocities, without a second arctan2 and a wrap
    turn = np.arctan2(now_x * ahead_y - now_y * ahead_x, now_x * ahead_x + now_y * ahead_y)
    return course, turn * (1.0 / horizon_s)


def course_rate_feedforward(
    rel_pos_ne: np.ndarray,
    rel_vel_ne: np.ndarray,
    target_vel_ne: np.ndarray,
    radius_m: float | np.ndarray,
    speed_mps: np.ndarray,
    clockwise: bool = False,
    horizon_s: float = 0.25,
) -> np.ndarray:
    """The desired course's rate [N] rad/s alone; see `standoff_guidance`."""
    return standoff_guidance(rel_pos_ne, rel_vel_ne, target_vel_ne, radius_m, speed_mps, clockwise, horizon_s)[1]


def bank_command(
    course_rad: np.ndarray,
    desired_course_rad: np.ndarray,
    ground_speed_mps: np.ndarray,
    course_rate_ff_rad_s: np.ndarray,
    max_bank_rad: float,
    gain: float,
) -> np.ndarray:
    """Coordinated-turn bank [N] rad (positive = right wing down) for a course rate gain·error + feed-forward.

    tan φ = V·χ̇/g; the limit keeps the aircraft within its bank envelope, so a large course error
    is flown out as a limited-bank turn rather than a spiral.
    """
    error = wrap_rad(np.asarray(desired_course_rad) - np.asarray(course_rad))
    course_rate = gain * error + np.asarray(course_rate_ff_rad_s)
    bank = np.arctan(np.asarray(ground_speed_mps) * course_rate / GRAVITY_MPS2)
    return np.clip(bank, -max_bank_rad, max_bank_rad)


def bank_command_scalar(
    course_rad: float,
    desired_course_rad: float,
    ground_speed_mps: float,
    course_rate_ff_rad_s: float,
    max_bank_rad: float,
    gain: float,
) -> float:
    """`bank_command` for one aircraft on Python floats: the 120 Hz loop of `JsbsimUav` would spend ten
    times the arithmetic on numpy's per-call overhead."""
    error = (desired_course_rad - course_rad + math.pi) % (2.0 * math.pi) - math.pi
    course_rate = gain * error + course_rate_ff_rad_s
    bank = math.atan(ground_speed_mps * course_rate / GRAVITY_MPS2)
    return min(max(bank, -max_bank_rad), max_bank_rad)


def orbit_bank_rad(speed_mps: np.ndarray, radius_m: np.ndarray, clockwise: bool = False) -> np.ndarray:
    """Steady bank of a coordinated turn on a circle (still air): tan φ = V²/(g·r); right turn (clockwise) > 0."""
    bank = np.arctan(np.square(speed_mps) / (GRAVITY_MPS2 * np.asarray(radius_m)))
    return bank if clockwise else -bank


def orbit_start(
    target_pos: np.ndarray, bearing_rad: np.ndarray, radius_m: float | np.ndarray, clockwise: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """A point on the standoff circle [N, 2] (north, east) at a bearing from the target, and the tangent heading [N].

    radius_m: one radius or one per UAV [N].
    """
    b = np.asarray(bearing_rad, dtype=np.float64)
    centre = np.asarray(target_pos, dtype=np.float64)[..., :2]
    pos = centre + np.asarray(radius_m, dtype=np.float64)[..., None] * np.stack([np.cos(b), np.sin(b)], axis=-1)
    heading = wrap_rad(b + (0.5 * np.pi if clockwise else -0.5 * np.pi))
    return pos, heading


class KinematicUav:
    """N point-mass fixed-wings at constant airspeed and altitude flying the standoff vector field.

    The interior function of the world model: bank follows the guidance command with a first-order lag
    (a roll loop's response), turn rate is the coordinated g·tan φ / V, and the heading is integrated with
    the mean turn rate of the step. An optional constant wind [2] or [N, 2] (north, east, m/s) drifts the
    ground track; the guidance works on ground course, as the JSBSim aircraft's does.

    `airspeed_mps` and `radius_m` are per-UAV arrays [N] (from the config; a world model may randomise them).
    """

    def __init__(
        self,
        n: int,
        cfg: KurlConfig,
        rng: np.random.Generator,
        *,
        clockwise: bool = False,
        roll_time_constant_s: float = 0.6,
        course_gain: float = 0.3,
        pitch_trim_deg: float = 2.0,
        wind_ne_mps: np.ndarray | None = None,
    ) -> None:
        self.n = n
        self.rng = rng
        self.clockwise = clockwise
        self.airspeed_mps = np.full(n, cfg.uav.airspeed_mps)
        self.altitude_m = cfg.uav.altitude_agl_m
        self.radius_m = np.full(n, cfg.uav.standoff_radius_m)
        self.max_bank_rad = math.radians(cfg.uav.max_bank_deg)
        self.roll_time_constant_s = roll_time_constant_s
        self.course_gain = course_gain
        wind = np.broadcast_to(np.zeros(2) if wind_ne_mps is None else np.asarray(wind_ne_mps, np.float64), (n, 2))
        self.wind_north_mps = np.ascontiguousarray(wind[:, 0])
        self.wind_east_mps = np.ascontiguousarray(wind[:, 1])
        self.pos = np.zeros((n, 3))
        self.pos[:, 2] = -self.altitude_m
        self.vel = np.zeros((n, 3))
        self.roll_rad = np.zeros(n)
        self.pitch_rad = np.full(n, math.radians(pitch_trim_deg))  # level flight at the wing's trim incidence
        self.yaw_rad = np.zeros(n)

    def reset(self, target_pos: np.ndarray, mask: np.ndarray | None = None) -> None:
        """Start on the standoff circle around each target at a random bearing, tangent heading, in the orbit's bank."""
        idx = np.arange(self.n) if mask is None else np.flatnonzero(mask)
        # draw for every UAV so that which ones reset never shifts the random stream of the others
        bearing = self.rng.uniform(-np.pi, np.pi, self.n)[idx]
        pos_ne, heading = orbit_start(np.asarray(target_pos)[idx], bearing, self.radius_m[idx], self.clockwise)
        self.pos[idx, :2] = pos_ne
        self.pos[idx, 2] = -self.altitude_m
        self.yaw_rad[idx] = heading
        self.roll_rad[idx] = orbit_bank_rad(self.airspeed_mps[idx], self.radius_m[idx], self.clockwise)
        self._update_velocity(idx)

    def _update_velocity(self, idx: np.ndarray | slice = slice(None)) -> None:
        # float32 cos/sin: numpy's float64 ones are scalar loops, ~6× slower at N = 4096; the direction is good
        # to ~1e-7 rad (micrometres of track over an episode) and the heading itself stays float64
        psi = self.yaw_rad[idx].astype(np.float32)
        speed = self.airspeed_mps[idx]
        self.vel[idx, 0] = speed * np.cos(psi) + self.wind_north_mps[idx]
        self.vel[idx, 1] = speed * np.sin(psi) + self.wind_east_mps[idx]

    def step(self, target_pos: np.ndarray, target_vel: np.ndarray, dt: float) -> None:
        """Advance dt seconds: guidance → bank command → roll lag → coordinated turn → position."""
        tp = np.asarray(target_pos, dtype=np.float64)
        tv = np.asarray(target_vel, dtype=np.float64)
        vn, ve = self.vel[:, 0].copy(), self.vel[:, 1].copy()
        vtx, vty = tv[:, 0], tv[:, 1]
        ground_speed = np.sqrt(vn * vn + ve * ve)
        course = np.arctan2(ve, vn)
        desired, ff = _guidance(
            self.pos[:, 0] - tp[:, 0], self.pos[:, 1] - tp[:, 1], vn - vtx, ve - vty, vtx, vty,
            self.radius_m, ground_speed, self.clockwise, 0.25,
        )  # fmt: skip
        bank_cmd = bank_command(course, desired, ground_speed, ff, self.max_bank_rad, self.course_gain)
        # exact first-order lag over the step, and the turn rate at the step's mean bank
        roll_new = bank_cmd + (self.roll_rad - bank_cmd) * np.exp(-dt / self.roll_time_constant_s)
        turn_rate = (GRAVITY_MPS2 / self.airspeed_mps) * np.tan(0.5 * (self.roll_rad + roll_new))
        self.roll_rad = roll_new
        self.yaw_rad = wrap_rad(self.yaw_rad + turn_rate * dt)
        self._update_velocity()
        # trapezoidal position update: second-order accurate for the slow turns of an orbit
        self.pos[:, 0] += (0.5 * dt) * (vn + self.vel[:, 0])
        self.pos[:, 1] += (0.5 * dt) * (ve + self.vel[:, 1])
