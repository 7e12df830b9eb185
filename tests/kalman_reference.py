"""The oracle for tests/test_kalman_equivalence.py: the Kalman controller as it was before it was rewritten on
Python floats (firmware_sim/controllers/kalman.py at 7930dd7, numpy on batches of one), verbatim, with the
firmware_sim.controllers.base helpers it called copied in so that later changes there cannot move the oracle.

Only tests import it; nothing on board does.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from firmware_sim.controllers.base import Decision, WithoutFallback
from kurl_msgs.config import KurlConfig
from kurl_msgs.geometry import (
    camera_position,
    camera_to_world,
    euler_to_matrix,
    focal_px,
    ground_intersection,
    hfov_deg,
    look_angles,
    look_direction,
    pixel_ray,
    world_to_camera,
    wrap_deg,
)
from kurl_msgs.wire import CameraState, ControllerId, TrackingState, UavState

# -- firmware_sim.controllers.base helpers the class used, verbatim --


def centre_location_error(camera_state: CameraState) -> float | None:
    """CLE in pixels, or None when the tracker has no target this frame."""
    if not camera_state.target_valid:
        return None
    return float(np.hypot(camera_state.target_x_px, camera_state.target_y_px))


def camera_rotation(gimbal_state: np.ndarray) -> np.ndarray:
    """Camera → level-frame rotation [3, 3] for a gimbal state [4]."""
    g = np.asarray(gimbal_state, dtype=np.float64)
    return camera_to_world(g[None, 0], g[None, 1], g[None, 2])[0]


def line_of_sight(camera_state: CameraState, cfg: KurlConfig) -> np.ndarray:
    """Unit level-frame direction [3] (NED) from the camera to the target the tracker reports."""
    gimbal = camera_state.gimbal
    rotation = camera_rotation(gimbal)[None]
    return pixel_ray(camera_state.target_offset_px[None], gimbal[None, 3], rotation, cfg.camera)[0]


def pointing_error_deg(camera_state: CameraState, cfg: KurlConfig) -> np.ndarray:
    """(pitch, yaw) [2] the gimbal must turn, in degrees, to put the reported target on the optical axis.

    Exact through the camera model rather than pixels × a gain, so the loop gain does not change with zoom or
    with the roll of the image.
    """
    pitch, yaw = look_angles(line_of_sight(camera_state, cfg)[None])
    return np.array([pitch[0] - camera_state.pitch_deg, wrap_deg(yaw[0] - camera_state.yaw_deg)])


# -- firmware_sim/controllers/kalman.py, verbatim --


@dataclass(frozen=True)
class KalmanTuning:
    """Noise models and loop gains of the Kalman controller."""

    # Target manoeuvres: a 6°/s turn at 12 m/s is 1.3 m/s²; the s-curve peaks near 2.3 m/s².
    accel_sigma_mps2: float = 1.5
    init_velocity_sigma_mps: float = 12.0  # a new track's speed is unknown, up to ~20 m/s
    # Image-space fallback: the line of sight's angular acceleration (target manoeuvres over ~1.5 km, and the
    # orbit's geometry changing slowly).
    los_accel_sigma_deg_s2: float = 0.3
    # The manoeuvre the zoom schedule allows for while coasting: a sustained acceleration since the last report
    # (in the image-space mode over the configured slant range).
    manoeuvre_accel_mps2: float = 1.5
    init_los_rate_sigma_deg_s: float = 3.0
    pixel_sigma_px: float = 1.0  # the tracker's centroid noise
    pointing_sigma_deg: float = 0.05  # gimbal encoders and the navigation solution's attitude
    agl_sigma_m: float = 1.0  # height above the ground under the UAV (the target is assumed on that plane)
    gate_chi2: float = 16.0  # reject a report whose innovation is this unlikely (2 dof: p ≈ 3e-4) ...
    max_rejections: int = 3  # ... unless this many in a row: then the target did move, start a new track
    max_coast_s: float = 10.0  # drop the track after this long without a report
    kp: float = 1.0  # per period on the filtered angular error
    ki: float = 0.1
    integral_zone_fov: float = 0.1  # integrate only within this fraction of the field of view of the target
    integral_limit_deg: float = 1.0
    zoom_sigma_k: float = 3.0  # keep offset + k·σ of the predicted target ...
    zoom_fill: float = 0.6  # ... within this fraction of the half-image, on both axes


def lag_compensated_lead_s(period_s: float, time_constant_s: float) -> float:
    """How far ahead to aim so that a first-order gimbal tracks a steadily turning line of sight.

    With the setpoint held for a period T and the gimbal closing 1 − a of the gap per period (a = e^(−T/τ)),
    aiming at the line of sight T/(1 − a) ahead puts the gimbal on it at every control instant.
    """
    if time_constant_s <= 0:
        return period_s
    return period_s / (1.0 - math.exp(-period_s / time_constant_s))


class ConstantVelocityFilter:
    """Kalman filter on a 2-D position and its velocity, x = [p0, p1, v0, v1], white-noise acceleration.

    `wrap_axis` names a position coordinate that is an angle in degrees (yaw): its innovations and its state
    wrap to [-180, 180).
    """

    def __init__(self, accel_sigma: float, wrap_axis: int | None = None) -> None:
        self.accel_sigma = accel_sigma
        self.wrap_axis = wrap_axis
        self.x = np.zeros(4)
        self.P = np.eye(4)
        self.initialised = False
        self.rejections = 0  # consecutive gated-out reports

    def initialise(self, position: np.ndarray, position_cov: np.ndarray, velocity_sigma: float) -> None:
        self.x = np.concatenate([np.asarray(position, dtype=np.float64), np.zeros(2)])
        self.P = np.zeros((4, 4))
        self.P[:2, :2] = position_cov
        self.P[2:, 2:] = np.eye(2) * velocity_sigma**2
        self.initialised = True
        self.rejections = 0

    def clear(self) -> None:
        self.initialised = False
        self.rejections = 0

    def predicted(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """(x, P) dt seconds ahead, without changing the filter."""
        F = np.eye(4)
        F[0, 2] = F[1, 3] = dt
        # Piecewise-constant white acceleration: per axis q·[[dt⁴/4, dt³/2], [dt³/2, dt²]].
        q = self.accel_sigma**2
        Q = np.zeros((4, 4))
        Q[:2, :2] = np.eye(2) * q * dt**4 / 4.0
        Q[:2, 2:] = Q[2:, :2] = np.eye(2) * q * dt**3 / 2.0
        Q[2:, 2:] = np.eye(2) * q * dt**2
        x = F @ self.x
        if self.wrap_axis is not None:
            x[self.wrap_axis] = wrap_deg(x[self.wrap_axis])
        return x, F @ self.P @ F.T + Q

    def predict(self, dt: float) -> None:
        if self.initialised and dt > 0:
            self.x, self.P = self.predicted(dt)

    def update(
        self, z: np.ndarray, R: np.ndarray, velocity_sigma: float, gate_chi2: float, max_rejections: int
    ) -> bool:
        """Fuse a position measurement z [2] with covariance R; start the track if there is none.

        Returns False when the report was gated out as an outlier.
        """
        if not self.initialised:
            self.initialise(z, R, velocity_sigma)
            return True
        innovation = np.asarray(z, dtype=np.float64) - self.x[:2]
        if self.wrap_axis is not None:
            innovation[self.wrap_axis] = wrap_deg(innovation[self.wrap_axis])
        S = self.P[:2, :2] + R
        nis = float(innovation @ np.linalg.solve(S, innovation))
        if nis > gate_chi2:
            self.rejections += 1
            if self.rejections >= max_rejections:
                self.initialise(z, R, velocity_sigma)
                return True
            return False
        self.rejections = 0
        K = self.P[:, :2] @ np.linalg.inv(S)
        self.x = self.x + K @ innovation
        if self.wrap_axis is not None:
            self.x[self.wrap_axis] = wrap_deg(self.x[self.wrap_axis])
        # Joseph form: stays symmetric and positive definite in float64 over long tracks.
        IKH = np.eye(4)
        IKH[:, :2] -= K
        self.P = IKH @ self.P @ IKH.T + K @ R @ K.T
        return True


@dataclass(frozen=True)
class Aim:
    """What a filter says about the line of sight, for one command."""

    now_deg: np.ndarray  # (pitch, yaw) to the target now
    lead_deg: np.ndarray  # (pitch, yaw) to the target at the lead time
    position: np.ndarray  # the filter's position at the lead time [2] (north/east m, or pitch/yaw deg)
    position_cov: np.ndarray  # its covariance [2, 2]
    to_world: Callable[[np.ndarray], np.ndarray]  # filter positions [N, 2] -> world points [N, 3]
    camera_pos: np.ndarray  # the camera at the lead time [3]
    diff_step: float  # step of the image Jacobian's differences, in the filter's units
    manoeuvre_accel: float  # the target's sustained acceleration to allow for, in the filter's units per s²


def _uav_pose(uav_state: UavState, cfg: KurlConfig) -> tuple[np.ndarray, np.ndarray, float]:
    """(camera position [3] NED, UAV velocity [3] NED, ground plane z) from the navigation solution."""
    body_to_world = euler_to_matrix(
        np.array([uav_state.roll_rad]), np.array([uav_state.pitch_rad]), np.array([uav_state.yaw_rad])
    )
    uav_pos = np.array([[uav_state.north_m, uav_state.east_m, uav_state.down_m]])
    cam_pos = camera_position(uav_pos, body_to_world, cfg.camera)[0]
    velocity = np.array([uav_state.vn_mps, uav_state.ve_mps, uav_state.vd_mps])
    # The target is taken to be on the ground directly under the UAV (flat terrain): z_ground = down + AGL.
    return cam_pos, velocity, uav_state.down_m + uav_state.alt_agl_m


def image_tangents(points_world: np.ndarray, camera_pos: np.ndarray, cam_to_world: np.ndarray) -> np.ndarray:
    """Image-plane tangents [N, 2] (x/z, y/z in the camera frame; pixels = tangent × focal length) of world
    points [N, 3] seen by one camera."""
    n = points_world.shape[0]
    cam = world_to_camera(points_world, np.broadcast_to(camera_pos, (n, 3)), np.broadcast_to(cam_to_world, (n, 3, 3)))
    depth = np.maximum(cam[:, 2], 1e-9)
    return cam[:, :2] / depth[:, None]


def image_jacobian(
    to_world: Callable[[np.ndarray], np.ndarray],
    position: np.ndarray,
    step: float,
    camera_pos: np.ndarray,
    cam_to_world: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Where a filter position appears in the image, and how it moves there.

    `to_world` maps filter positions [N, 2] to world points [N, 3]; the Jacobian to image tangents comes from
    central differences of size `step`. Returns (tangent [2], jacobian [2, 2]: tangent per filter unit).
    """
    probes = np.asarray(position, dtype=np.float64) + np.array([[0, 0], [step, 0], [-step, 0], [0, step], [0, -step]])
    t = image_tangents(to_world(probes), camera_pos, cam_to_world)
    return t[0], np.stack([(t[1] - t[2]) / (2 * step), (t[3] - t[4]) / (2 * step)], axis=1)


def fitting_zoom(bound_tangent: np.ndarray, fill: float, cfg: KurlConfig) -> float:
    """The largest zoom at which image tangents `bound_tangent` [2] (x, y) stay within `fill` of the
    half-image. The focal length is linear in zoom, so this is one division per axis."""
    cam = cfg.camera
    focal_per_zoom = float(focal_px(np.array(1.0), cam))
    half = np.array([cam.image_width_px, cam.image_height_px]) / 2.0
    with np.errstate(divide="ignore"):
        zooms = fill * half / (focal_per_zoom * np.maximum(bound_tangent, 1e-12))
    return float(np.min(zooms))


class KalmanController(WithoutFallback):
    """Kalman-predictive PI pointing with zoom scheduling (the strong classical baseline)."""

    controller_id = ControllerId.KALMAN
    name = "kalman"

    def __init__(self, cfg: KurlConfig, tuning: KalmanTuning | None = None) -> None:
        self.cfg = cfg
        self.tuning = tuning or KalmanTuning()
        self.ground = ConstantVelocityFilter(self.tuning.accel_sigma_mps2)  # north, east in metres
        self.los = ConstantVelocityFilter(self.tuning.los_accel_sigma_deg_s2, wrap_axis=1)  # pitch, yaw in degrees
        # Aim ahead by the period and the pitch/yaw lag of the gimbal's datasheet (the slower of the two).
        self.lead_s = lag_compensated_lead_s(cfg.time.control_period_s, max(cfg.gimbal.time_constant_s[:2]))
        self.mode = "none"  # "ground" | "image" | "none": what the last command pointed with
        self.los_rate_deg_s = np.zeros(2)  # (pitch, yaw) rate of the predicted line of sight
        self.coast_s = 0.0  # time since the last accepted report
        self.rejected = 0  # reports gated out as outliers, in total
        self._last_time_us: int | None = None
        self._hold = np.array([0.0, 0.0, 0.0, cfg.camera.zoom_start])
        self._integral = np.zeros(2)
        self._zoom_cmd = cfg.camera.zoom_start

    # -- Controller interface -------------------------------------------------------------------------------

    @property
    def estimator(self) -> KalmanController:
        return self

    def reset(self, camera_state: CameraState, uav_state: UavState | None) -> None:
        self.ground.clear()
        self.los.clear()
        self.mode = "none"
        self.los_rate_deg_s = np.zeros(2)
        self.coast_s = 0.0
        self._last_time_us = None
        self.reset_pointing(camera_state)

    def step(self, camera_state: CameraState, uav_state: UavState | None) -> Decision:
        self.observe(camera_state, uav_state)
        return self.command(camera_state, uav_state)

    # -- the two halves of a step (the ONNX controller runs `observe` every step, `command` on fallback) -----

    def reset_pointing(self, camera_state: CameraState) -> None:
        """Restart the loop's own state (integrator, held setpoint, zoom slew) from the measured gimbal."""
        gimbal = camera_state.gimbal
        self._hold = np.array([gimbal[0], wrap_deg(gimbal[1]), 0.0, gimbal[3]])
        self._integral = np.zeros(2)
        self._zoom_cmd = float(self._hold[3])

    def observe(self, camera_state: CameraState, uav_state: UavState | None) -> None:
        """Predict both filters to this frame and fuse the tracker's report, if any."""
        t = self.tuning
        dt = 0.0 if self._last_time_us is None else max(camera_state.sim_time_us - self._last_time_us, 0) * 1e-6
        self._last_time_us = camera_state.sim_time_us
        self.ground.predict(dt)
        self.los.predict(dt)
        self.coast_s += dt
        if camera_state.target_valid:
            accepted = self._fuse_line_of_sight(camera_state)
            if uav_state is not None:
                accepted = self._fuse_ground(camera_state, uav_state) and accepted
            if accepted:
                self.coast_s = 0.0
            else:
                self.rejected += 1
        if self.coast_s > t.max_coast_s:
            self.ground.clear()
            self.los.clear()

    def command(self, camera_state: CameraState, uav_state: UavState | None) -> Decision:
        """The setpoint from the current estimate (call after `observe` for the same frame)."""
        t = self.tuning
        gimbal = camera_state.gimbal
        tracking = TrackingState.TRACKING if camera_state.target_valid else TrackingState.COASTING
        cle = centre_location_error(camera_state)
        aim = self._aim(uav_state)
        if aim is None:
            # No track: hold where we look and widen the view to search, as far as the tracker can still see.
            self.mode = "none"
            self._hold[3] = self._slew_zoom(self.cfg.camera.search_zoom, gimbal[3])
            return Decision(self._hold.copy(), tracking, cle)
        error = np.array([aim.now_deg[0] - gimbal[0], wrap_deg(aim.now_deg[1] - gimbal[1])])
        if camera_state.target_valid and t.ki > 0:
            # The integral acts on the error the camera actually sees, not the filtered one: a constant-velocity
            # filter lags a turning target, and only the measurement shows that bias. It integrates only close to
            # the target (conditional integration), so an acquisition does not wind it up.
            seen = pointing_error_deg(camera_state, self.cfg)
            near = np.abs(seen) < t.integral_zone_fov * float(hfov_deg(np.array(gimbal[3]), self.cfg.camera))
            bound = t.integral_limit_deg / t.ki
            self._integral = np.clip(self._integral + np.where(near, seen, 0.0), -bound, bound)
        feed_forward = np.array([aim.lead_deg[0] - aim.now_deg[0], wrap_deg(aim.lead_deg[1] - aim.now_deg[1])])
        self.los_rate_deg_s = feed_forward / self.lead_s
        pitch_yaw = gimbal[:2] + t.kp * error + t.ki * self._integral + feed_forward
        # yaw as the short bearing: the zoom schedule below works out the camera's rotation from it
        setpoint = np.array([pitch_yaw[0], wrap_deg(pitch_yaw[1]), 0.0, gimbal[3]])
        setpoint[3] = self._slew_zoom(self._zoom_goal(camera_state, setpoint, aim), gimbal[3])
        self._hold = setpoint
        return Decision(setpoint.copy(), tracking, cle)

    # -- estimation -----------------------------------------------------------------------------------------

    def _sigma_px(self, zoom: float) -> float:
        """The report's 1σ in pixels: the tracker's noise and the pointing knowledge at this zoom."""
        f = float(focal_px(np.array(zoom), self.cfg.camera))
        return math.hypot(self.tuning.pixel_sigma_px, math.radians(self.tuning.pointing_sigma_deg) * f)

    def _fuse_line_of_sight(self, camera_state: CameraState) -> bool:
        t = self.tuning
        pitch, yaw = look_angles(line_of_sight(camera_state, self.cfg)[None])
        focal = float(focal_px(np.array(camera_state.zoom), self.cfg.camera))
        sigma_deg = math.degrees(self._sigma_px(camera_state.zoom) / focal)
        # A yaw step of δ turns the line of sight by δ·cos(pitch): yaw is less certain looking steeply down.
        sigma_yaw = sigma_deg / max(math.cos(math.radians(float(pitch[0]))), 0.05)
        R = np.diag([sigma_deg**2, sigma_yaw**2])
        z = np.array([pitch[0], yaw[0]])
        return self.los.update(z, R, t.init_los_rate_sigma_deg_s, t.gate_chi2, t.max_rejections)

    def _fuse_ground(self, camera_state: CameraState, uav_state: UavState) -> bool:
        """Intersect the report's pixel ray with the ground; its covariance from the pixel and height noise."""
        t = self.tuning
        cam_pos, _, ground_z = _uav_pose(uav_state, self.cfg)
        gimbal = camera_state.gimbal
        delta = 1.0  # px, for the Jacobian by differences: the ray is smooth at this scale
        offsets = camera_state.target_offset_px[None] + np.array([[0.0, 0.0], [delta, 0.0], [0.0, delta]])
        rotation = np.broadcast_to(camera_rotation(gimbal), (3, 3, 3))
        rays = pixel_ray(offsets, np.full(3, gimbal[3]), rotation, self.cfg.camera)
        points, valid = ground_intersection(np.broadcast_to(cam_pos, (3, 3)), rays, ground_z)
        if not valid.all():
            return True  # the ray misses the ground (looking at or above the horizon): no ground fix, not an outlier
        ne = points[:, :2]
        J = np.stack([(ne[1] - ne[0]) / delta, (ne[2] - ne[0]) / delta], axis=1)
        # A ground higher by dz moves the fix along the ray by dz / ray_z.
        height = rays[0, :2] / rays[0, 2]
        R = self._sigma_px(gimbal[3]) ** 2 * (J @ J.T) + t.agl_sigma_m**2 * np.outer(height, height)
        return self.ground.update(ne[0], R, t.init_velocity_sigma_mps, t.gate_chi2, t.max_rejections)

    # -- pointing and zoom ----------------------------------------------------------------------------------

    def _aim(self, uav_state: UavState | None) -> Aim | None:
        """The line of sight from the best filter available: ground (with a UAV state), else image; None: no track."""
        lead = self.lead_s
        if uav_state is not None and self.ground.initialised:
            self.mode = "ground"
            cam_pos, uav_velocity, ground_z = _uav_pose(uav_state, self.cfg)
            x_lead, cov_lead = self.ground.predicted(lead)
            cam_lead = cam_pos + uav_velocity * lead
            targets = np.array([[*self.ground.x[:2], ground_z], [*x_lead[:2], ground_z]])
            pitch, yaw = look_angles(targets - np.stack([cam_pos, cam_lead]))

            def to_ground(ne: np.ndarray) -> np.ndarray:
                return np.column_stack([ne, np.full(len(ne), ground_z)])

            return Aim(
                now_deg=np.array([pitch[0], yaw[0]]),
                lead_deg=np.array([pitch[1], yaw[1]]),
                position=x_lead[:2],
                position_cov=cov_lead[:2, :2],
                to_world=to_ground,
                camera_pos=cam_lead,
                diff_step=0.5,  # m
                manoeuvre_accel=self.tuning.manoeuvre_accel_mps2,
            )
        if self.los.initialised:
            self.mode = "image"
            x_lead, cov_lead = self.los.predicted(lead)
            # Unit directions from the camera, put at the origin: only directions matter for the image.
            return Aim(
                now_deg=self.los.x[:2].copy(),
                lead_deg=x_lead[:2],
                position=x_lead[:2],
                position_cov=cov_lead[:2, :2],
                to_world=lambda angles: look_direction(angles[:, 0], angles[:, 1]),
                camera_pos=np.zeros(3),
                diff_step=0.01,  # deg
                manoeuvre_accel=math.degrees(self.tuning.manoeuvre_accel_mps2 / self.cfg.uav.slant_range_m),
            )
        return None

    def _zoom_goal(self, camera_state: CameraState, setpoint: np.ndarray, aim: Aim) -> float:
        """The zoom that keeps the target's offset + k·σ inside `zoom_fill` of the half-image."""
        t = self.tuning
        cam = self.cfg.camera
        # Where the predicted target will appear once the gimbal is at the new setpoint, how uncertain it is (the
        # filter's σ and the camera's own jitter), and how far a manoeuvre since the last report can have taken it:
        # the filter's white acceleration averages out over steps, a real turn does not, and that dominates long
        # coasts (a 6°/s turn at 12 m/s drifts 60 m from a constant-velocity prediction in 10 s).
        rotation = camera_rotation(setpoint)
        predicted, J = image_jacobian(aim.to_world, aim.position, aim.diff_step, aim.camera_pos, rotation)
        sigma = np.sqrt(np.maximum(np.diag(J @ aim.position_cov @ J.T), 0.0))
        sigma = np.hypot(sigma, math.radians(t.pointing_sigma_deg))
        reach = 0.5 * aim.manoeuvre_accel * (self.coast_s + self.lead_s) ** 2 * np.linalg.norm(J, axis=1)
        offset = np.abs(predicted)
        if camera_state.target_valid:
            # What the camera sees now also bounds how far off the target can be (a manoeuvre the filter lags).
            seen = np.abs(camera_state.target_offset_px) / float(focal_px(np.array(camera_state.zoom), cam))
            offset = np.maximum(offset, seen)
            ceiling = cam.zoom_max
        else:
            ceiling = camera_state.zoom  # coasting never zooms in
        return min(fitting_zoom(offset + t.zoom_sigma_k * sigma + reach, t.zoom_fill, self.cfg), ceiling)

    def _slew_zoom(self, goal: float, measured_zoom: float) -> float:
        """Move the zoom command towards `goal` no faster than the lens can follow in one period."""
        cam = self.cfg.camera
        step = self.cfg.gimbal.zoom_rate_limit_per_s * self.cfg.time.control_period_s
        # Keep the command within one period's travel of the lens, so a lens that lags is not run away from.
        base = min(max(self._zoom_cmd, measured_zoom - step), measured_zoom + step)
        # never wider than the tracker can see at: a wider view would only lose the target in the clutter
        self._zoom_cmd = float(np.clip(np.clip(goal, base - step, base + step), cam.search_zoom, cam.zoom_max))
        return self._zoom_cmd
