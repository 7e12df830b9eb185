"""The strong classical baseline: a constant-velocity Kalman filter on the target, PI pointing with
line-of-sight-rate feed-forward, and zoom scheduling that keeps the prediction's uncertainty in view.

Estimation. With the UAV's navigation solution, each tracker report becomes a ground position: the pixel's
ray (gimbal angles, zoom) from the camera's position, intersected with the ground plane under the UAV. A
constant-velocity filter on the target's north/east position (white-noise acceleration) smooths it and
predicts it through signal losses, while the UAV's own motion, which dominates the line of sight's turn
(~1.75°/s on the orbit), is known exactly from the autopilot. Without a UAV state the controller degrades to
a constant-velocity filter on the line of sight's pitch/yaw: it still carries the turn rate through a loss,
but not its changes. Both filters run whenever they can, so losing the UAV state mid-flight costs nothing; the
ground filter's first fix after such a gap is weighed against its prediction widened by a sustained manoeuvre over
the gap (`KalmanTuning.ground_gap_allowance`), so that a target that turned meanwhile is not gated out.

Pointing. The setpoint aims at where the target will be when the camera reports next: the filtered line of
sight now, plus its rate × a lead that also covers the gimbal's lag (see `lag_compensated_lead_s`). A PI loop
on the remaining angular error takes out what the model misses (plant mismatch, biases).

Zoom. The controller zooms to the largest zoom at which the target's offset plus k·σ of its predicted
position fits in a fraction of the half-image on both axes: zoom in while tracking with a small error, zoom
out while coasting as the uncertainty grows, never faster than the lens moves in one period.

It reads nothing but camera_state and uav_state (and the configuration: camera, gimbal datasheet, period).

Cost. Everything here is 2- and 4-element algebra on one camera, written out on Python floats (closed-form 2×2
inverses, the 4×4 covariance as its 10 distinct entries, the camera model of firmware_sim.controllers.camera_geometry):
numpy would spend far more on its per-call overhead than on the arithmetic. A step whose command aims with the ground
filter leaves the line-of-sight filter's correction, which that command does not read, until the command is out
(`observe(..., defer=True)`, `after_command`). policy_export.kalman_batch is the same controller over a batch of
environments.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from types import ModuleType
from typing import NamedTuple

import numpy as np

from firmware_sim.controllers import camera_geometry as sg
from firmware_sim.controllers.base import (
    Decision,
    WithoutFallback,
    centre_location_error,
    integrated,
    tracking_state,
)
from firmware_sim.controllers.constant_velocity import ConstantVelocityFilter, Cov2, Num, manoeuvre_allowance
from kurl_msgs.config import KurlConfig
from kurl_msgs.geometry import wrap_180
from kurl_msgs.layout import Setpoint
from kurl_msgs.wire import CameraState, ControllerId, UavState

GROUND_DIFF_STEP_M = 0.5  # step of the image Jacobian's central differences on the ground filter
LOS_DIFF_STEP_DEG = 0.01  # ... and on the line-of-sight filter
RAY_DIFF_STEP_PX = 1.0  # step of the ground fix's Jacobian by differences: the ray is smooth at this scale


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
    # When the ground filter had to go without fixes while the target was reported (no UAV state, or a ray above the
    # horizon), its next fix is weighed against the prediction widened by that manoeuvre over the blind time: its
    # white acceleration alone would gate out the fix after a few seconds of a turn. False: gate against the bare
    # prediction (the behaviour before this allowance).
    ground_gap_allowance: bool = True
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


class LoopConstants(NamedTuple):
    """What the controller derives from its configuration once (camera constants formed as kurl_msgs.geometry forms
    them: the focal length is linear in zoom)."""

    lead_s: float  # aim this far ahead (lag_compensated_lead_s)
    half_w: float  # half the image, px
    half_h: float
    tan_ref: float  # focal length px = half_w · zoom / tan_ref
    focal_per_zoom: float
    pointing_sigma_rad: float
    los_manoeuvre: float  # the manoeuvre the zoom schedule allows for, in the line-of-sight filter's deg/s²
    zoom_step: float  # the lens's travel in one period


def loop_constants(cfg: KurlConfig, t: KalmanTuning) -> LoopConstants:
    cam = cfg.camera
    half_w = cam.image_width_px / 2.0
    tan_ref = float(np.tan(np.radians(cam.half_fov_ref_deg)) * cam.zoom_ref)
    return LoopConstants(
        # Aim ahead by the period and the pitch/yaw lag of the gimbal's datasheet (the slower of the two).
        lead_s=lag_compensated_lead_s(cfg.time.control_period_s, max(cfg.gimbal.time_constant_s[:2])),
        half_w=half_w, half_h=cam.image_height_px / 2.0, tan_ref=tan_ref, focal_per_zoom=half_w * 1.0 / tan_ref,
        pointing_sigma_rad=math.radians(t.pointing_sigma_deg),
        los_manoeuvre=math.degrees(t.manoeuvre_accel_mps2 / cfg.uav.slant_range_m),
        zoom_step=cfg.gimbal.zoom_rate_limit_per_s * cfg.time.control_period_s,
    )  # fmt: skip


class Aim(NamedTuple):
    """What a filter says about the line of sight, for one command (angles in degrees)."""

    now_deg: tuple[float, float]  # (pitch, yaw) to the target now
    lead_deg: tuple[float, float]  # (pitch, yaw) to the target at the lead time
    position: tuple[float, float]  # the filter's position at the lead time (north/east m, or pitch/yaw deg)
    position_cov: Cov2  # its covariance
    camera_pos: sg.Vec3 | None  # ground filter: the camera at the lead time; None: line-of-sight filter
    ground_z: float  # ground filter: the plane the target is on
    manoeuvre_accel: float  # the target's sustained acceleration to allow for, in the filter's units per s²


class FrameView(NamedTuple):
    """What the controller works out of a camera state with a target."""

    axes: sg.Axes  # the camera's right, down and optical axes
    focal_px: float
    ray: sg.Vec3  # unit direction of the reported target's pixel
    seen_deg: tuple[float, float]  # (pitch, yaw) of the line of sight to the reported target


class UavPose(NamedTuple):
    """What the controller takes from the navigation solution (NED)."""

    camera_pos: sg.Vec3
    velocity: sg.Vec3
    ground_z: float  # the target is taken to be on the ground directly under the UAV (flat terrain)


def uav_pose(uav_state: UavState, cfg: KurlConfig) -> UavPose:
    u = uav_state
    cam_pos = sg.camera_position(
        (u.north_m, u.east_m, u.down_m), (u.roll_rad, u.pitch_rad, u.yaw_rad), cfg.camera.mount_offset_body_m
    )
    return UavPose(cam_pos, (u.vn_mps, u.ve_mps, u.vd_mps), u.down_m + u.alt_agl_m)


Jacobian = tuple[Num, Num, Num, Num, Num, Num]  # (tx, ty, j00, j01, j10, j11), see central_differences


Tangent = tuple[Num, Num]  # image-plane tangents (x/z, y/z)


def central_differences(
    centre: Tangent, a_plus: Tangent, a_minus: Tangent, b_plus: Tangent, b_minus: Tangent, step: float
) -> Jacobian:
    """Where a filter position appears in the image, and how it moves there: from the image tangents of the position
    and of it moved by ±step along each of its coordinates (a, b). Returns the tangent and its Jacobian by central
    differences (row: image axis, column: filter coordinate)."""
    (tx, ty), (ax, ay), (bx, by), (cx, cy), (dx, dy) = centre, a_plus, a_minus, b_plus, b_minus
    h = 2 * step
    return tx, ty, (ax - bx) / h, (cx - dx) / h, (ay - by) / h, (cy - dy) / h


def ground_jacobian(
    position: tuple[Num, Num], camera_pos: sg.Vec3, ground_z: Num, axes: sg.Axes, xp: ModuleType = math
) -> Jacobian:
    """central_differences of a ground filter's position (north/east m on the plane z = ground_z).

    A ground point's camera coordinates are affine in it: a probe's are the centre's plus its step times the
    camera axes' north or east components.
    """
    right, down, axis = axes
    dx, dy, dz = position[0] - camera_pos[0], position[1] - camera_pos[1], ground_z - camera_pos[2]
    x, y, z = (right[0] * dx + right[1] * dy + right[2] * dz, down[0] * dx + down[1] * dy + down[2] * dz,
               axis[0] * dx + axis[1] * dy + axis[2] * dz)  # fmt: skip

    def probe(d: float, c: int) -> Tangent:  # moved by d metres along north (c = 0) or east (c = 1)
        return sg.tangent_of(x + d * right[c], y + d * down[c], z + d * axis[c], xp)

    step = GROUND_DIFF_STEP_M
    return central_differences(sg.tangent_of(x, y, z, xp), probe(step, 0), probe(-step, 0), probe(step, 1),
                               probe(-step, 1), step)  # fmt: skip


def sight_jacobian(position: tuple[Num, Num], axes: sg.Axes, xp: ModuleType = math) -> Jacobian:
    """central_differences of a line-of-sight filter's position (pitch/yaw deg of a direction from the camera)."""
    a, b = position

    def tangent(da: float, db: float) -> Tangent:  # of the position moved by (da, db)
        return sg.image_tangent(*sg.look_direction(a + da, b + db, xp), axes, xp)

    step = LOS_DIFF_STEP_DEG
    return central_differences(tangent(0.0, 0.0), tangent(step, 0.0), tangent(-step, 0.0), tangent(0.0, step),
                               tangent(0.0, -step), step)  # fmt: skip


class KalmanController(WithoutFallback):
    """Kalman-predictive PI pointing with zoom scheduling (the strong classical baseline)."""

    controller_id = ControllerId.KALMAN
    name = "kalman"

    def __init__(self, cfg: KurlConfig, tuning: KalmanTuning | None = None) -> None:
        self.cfg = cfg
        self.tuning = tuning or KalmanTuning()
        t, cam = self.tuning, cfg.camera
        self.ground = ConstantVelocityFilter(t.accel_sigma_mps2)  # north, east in metres
        self.los = ConstantVelocityFilter(t.los_accel_sigma_deg_s2, wrap_axis=1)  # pitch, yaw in degrees
        self._k = loop_constants(cfg, t)
        self.lead_s = self._k.lead_s
        self.mode = "none"  # "ground" | "image" | "none": what the last command pointed with
        self._los_rate = (0.0, 0.0)
        self.coast_s = 0.0  # time since the last accepted report
        self._ground_blind_s = 0.0  # time since the ground filter last fused a fix
        self._ground_missed = False  # the target was reported since then, but gave no ground fix
        self.rejected = 0  # reports gated out as outliers, in total
        self._last_time_us: int | None = None
        self._hold = (0.0, 0.0, 0.0, cam.zoom_start)
        self._integral = (0.0, 0.0)
        self._zoom_cmd = cam.zoom_start
        # observe and command both need these of a frame and of a navigation solution: worked out once for each
        # (the messages are immutable, so the same object is the same frame)
        self._view_of: CameraState | None = None
        self._view: FrameView | None = None
        self._pose_of: UavState | None = None
        self._pose: UavPose | None = None

    @property
    def los_rate_deg_s(self) -> np.ndarray:
        """(pitch, yaw) rate [2] of the predicted line of sight, deg/s."""
        return np.array(self._los_rate)

    # -- Controller interface -------------------------------------------------------------------------------

    @property
    def estimator(self) -> KalmanController:
        return self

    def reset(self, camera_state: CameraState, uav_state: UavState | None) -> None:
        self.ground.clear()
        self.los.clear()
        self.mode = "none"
        self._los_rate = (0.0, 0.0)
        self.coast_s = 0.0
        self._ground_blind_s, self._ground_missed = 0.0, False
        self._last_time_us = None
        self.reset_pointing(camera_state)

    def step(self, camera_state: CameraState, uav_state: UavState | None) -> Decision:
        self.observe(camera_state, uav_state, defer=True)
        return self.command(camera_state, uav_state)

    def after_command(self) -> None:
        """Once the command is out: the line-of-sight filter's correction that `observe(..., defer=True)` left (the
        filter also applies it itself whenever it is read first)."""
        self.los.settle()

    # -- the two halves of a step (the ONNX controller runs `observe` every step, `command` on fallback) -----

    def reset_pointing(self, camera_state: CameraState) -> None:
        """Restart the loop's own state (integrator, held setpoint, zoom slew) from the measured gimbal."""
        c = camera_state
        self._hold = (c.pitch_deg, wrap_180(c.yaw_deg), 0.0, c.zoom)
        self._integral = (0.0, 0.0)
        self._zoom_cmd = c.zoom

    def observe(self, camera_state: CameraState, uav_state: UavState | None, *, defer: bool = False) -> None:
        """Predict both filters to this frame and fuse the tracker's report, if any.

        `defer`: when the ground filter will aim this frame's command, the line-of-sight filter only gates the report,
        and its correction waits for `after_command` (the same numbers, after the command has gone out).
        """
        t = self.tuning
        now_us = camera_state.sim_time_us
        dt = 0.0 if self._last_time_us is None else max(now_us - self._last_time_us, 0) * 1e-6
        self._last_time_us = now_us
        self.ground.predict(dt)
        self.los.predict(dt)
        self.coast_s += dt
        self._ground_blind_s += dt
        if camera_state.target_valid:
            view = self._frame_view(camera_state)
            sigma_px = self._sigma_px(view.focal_px)
            accepted = True
            if uav_state is not None:
                accepted = self._fuse_ground(camera_state, view, uav_state, sigma_px)
            else:
                self._ground_missed = True
            # with a ground track, this frame's command aims with it and does not read the line-of-sight filter
            defer_los = defer and uav_state is not None and self.ground.initialised
            accepted = self._fuse_line_of_sight(view, sigma_px, defer_los) and accepted
            if accepted:
                self.coast_s = 0.0
            else:
                self.rejected += 1
        if self.coast_s > t.max_coast_s:
            self.ground.clear()
            self.los.clear()

    def command(self, camera_state: CameraState, uav_state: UavState | None) -> Decision:
        """The setpoint from the current estimate (call after `observe` for the same frame)."""
        setpoint = self.command_setpoint(camera_state, uav_state)
        return Decision(np.array(setpoint), tracking_state(camera_state), centre_location_error(camera_state))

    def command_setpoint(self, camera_state: CameraState, uav_state: UavState | None) -> Setpoint:
        """`command`'s setpoint as Python floats, without the Decision around it (what kurl_plus's prior reads)."""
        t = self.tuning
        c = camera_state
        aim = self._aim(uav_state)
        if aim is None:
            # No track: hold where we look and widen the view to search, as far as the tracker can still see.
            self.mode = "none"
            h = self._hold
            self._hold = (h[0], h[1], h[2], self._slew_zoom(self.cfg.camera.search_zoom, c.zoom))
            return self._hold
        (now_pitch, now_yaw), (lead_pitch, lead_yaw) = aim.now_deg, aim.lead_deg
        error = (now_pitch - c.pitch_deg, wrap_180(now_yaw - c.yaw_deg))
        if t.ki > 0 and c.target_valid:
            self._integrate(c)
        feed_forward = (lead_pitch - now_pitch, wrap_180(lead_yaw - now_yaw))
        self._los_rate = (feed_forward[0] / self.lead_s, feed_forward[1] / self.lead_s)
        i0, i1 = self._integral
        pitch = c.pitch_deg + t.kp * error[0] + t.ki * i0 + feed_forward[0]
        # yaw as the short bearing: the zoom schedule below works out the camera's rotation from it
        yaw = wrap_180(c.yaw_deg + t.kp * error[1] + t.ki * i1 + feed_forward[1])
        zoom = self._slew_zoom(self._zoom_goal(c, pitch, yaw, aim), c.zoom)
        self._hold = (pitch, yaw, 0.0, zoom)
        return self._hold

    # -- estimation -----------------------------------------------------------------------------------------

    def _focal_px(self, zoom: float) -> float:
        return self._k.half_w * zoom / self._k.tan_ref

    def _sigma_px(self, focal_px: float) -> float:
        """The report's 1σ in pixels: the tracker's noise and the pointing knowledge at this focal length."""
        return math.hypot(self.tuning.pixel_sigma_px, self._k.pointing_sigma_rad * focal_px)

    def _frame_view(self, c: CameraState) -> FrameView:
        if self._view_of is not c:
            axes = sg.camera_axes(c.pitch_deg, c.yaw_deg, c.roll_deg)
            focal = self._focal_px(c.zoom)
            ray = sg.pixel_ray(c.target_x_px, c.target_y_px, focal, axes)
            self._view_of, self._view = c, FrameView(axes, focal, ray, sg.look_angles(*ray))
        return self._view

    def _uav_pose(self, uav_state: UavState) -> UavPose:
        if self._pose_of is not uav_state:
            self._pose_of, self._pose = uav_state, uav_pose(uav_state, self.cfg)
        return self._pose

    def _fuse_line_of_sight(self, view: FrameView, sigma_px: float, defer: bool) -> bool:
        t = self.tuning
        seen = view.seen_deg
        sigma_deg = math.degrees(sigma_px / view.focal_px)
        # A yaw step of δ turns the line of sight by δ·cos(pitch): yaw is less certain looking steeply down.
        sigma_yaw = sigma_deg / max(math.cos(math.radians(seen[0])), 0.05)
        R = (sigma_deg**2, 0.0, sigma_yaw**2)
        return self.los.update(seen, R, t.init_los_rate_sigma_deg_s, t.gate_chi2, t.max_rejections, defer)

    def _fuse_ground(self, camera_state: CameraState, view: FrameView, uav_state: UavState, sigma_px: float) -> bool:
        """Intersect the report's pixel ray with the ground; its covariance from the pixel and height noise."""
        t = self.tuning
        c = camera_state
        cam_pos, _, ground_z = self._uav_pose(uav_state)
        axes, focal, ray, _ = view
        x, y, step = c.target_x_px, c.target_y_px, RAY_DIFF_STEP_PX
        fix = sg.ground_intersection(cam_pos, ray, ground_z)
        fix_x = sg.ground_intersection(cam_pos, sg.pixel_ray(x + step, y, focal, axes), ground_z)
        fix_y = sg.ground_intersection(cam_pos, sg.pixel_ray(x, y + step, focal, axes), ground_z)
        if fix is None or fix_x is None or fix_y is None:
            self._ground_missed = True
            return True  # the ray misses the ground (looking at or above the horizon): no ground fix, not an outlier
        # metres per pixel (rows north/east, columns image x/y)
        j00, j01 = (fix_x[0] - fix[0]) / step, (fix_y[0] - fix[0]) / step
        j10, j11 = (fix_x[1] - fix[1]) / step, (fix_y[1] - fix[1]) / step
        # A ground higher by dz moves the fix along the ray by dz / ray_z.
        h0, h1 = ray[0] / ray[2], ray[1] / ray[2]
        s2, a2 = sigma_px**2, t.agl_sigma_m**2
        R = (s2 * (j00 * j00 + j01 * j01) + a2 * (h0 * h0), s2 * (j00 * j10 + j01 * j11) + a2 * (h0 * h1),
             s2 * (j10 * j10 + j11 * j11) + a2 * (h1 * h1))  # fmt: skip
        if self._ground_missed and t.ground_gap_allowance and self.ground.initialised:
            self.ground.cov = manoeuvre_allowance(self.ground.cov, self._ground_blind_s, t.manoeuvre_accel_mps2)
        fused = self.ground.update((fix[0], fix[1]), R, t.init_velocity_sigma_mps, t.gate_chi2, t.max_rejections)
        if fused:
            self._ground_blind_s, self._ground_missed = 0.0, False
        return fused

    # -- pointing and zoom ----------------------------------------------------------------------------------

    def _integrate(self, c: CameraState) -> None:
        """The integral acts on the error the camera actually sees, not the filtered one: a constant-velocity filter
        lags a turning target, and only the measurement shows that bias. It integrates only close to the target
        (conditional integration), so an acquisition does not wind it up."""
        t = self.tuning
        pitch, yaw = self._frame_view(c).seen_deg
        zone = t.integral_zone_fov * math.degrees(2.0 * math.atan(self._k.tan_ref / c.zoom))  # of the HFOV
        bound = t.integral_limit_deg / t.ki
        i0, i1 = self._integral
        self._integral = (integrated(i0, pitch - c.pitch_deg, zone, bound),
                          integrated(i1, wrap_180(yaw - c.yaw_deg), zone, bound))  # fmt: skip

    def _aim(self, uav_state: UavState | None) -> Aim | None:
        """The line of sight from the best filter available: ground (with a UAV state), else image; None: no track."""
        lead = self.lead_s
        if uav_state is not None and self.ground.initialised:
            self.mode = "ground"
            (cx, cy, cz), (vx, vy, vz), ground_z = self._uav_pose(uav_state)
            position, cov = self.ground.predicted_position(lead)
            lx, ly, lz = cx + vx * lead, cy + vy * lead, cz + vz * lead
            x = self.ground.state
            now = sg.look_angles(x[0] - cx, x[1] - cy, ground_z - cz)
            at_lead = sg.look_angles(position[0] - lx, position[1] - ly, ground_z - lz)
            return Aim(now, at_lead, position, cov, (lx, ly, lz), ground_z, self.tuning.manoeuvre_accel_mps2)
        if self.los.initialised:
            self.mode = "image"
            position, cov = self.los.predicted_position(lead)
            x = self.los.state
            # Unit directions from the camera, put at the origin: only directions matter for the image.
            return Aim((x[0], x[1]), position, position, cov, None, 0.0, self._k.los_manoeuvre)
        return None

    def _zoom_goal(self, camera_state: CameraState, pitch: float, yaw: float, aim: Aim) -> float:
        """The zoom that keeps the target's offset + k·σ inside `zoom_fill` of the half-image."""
        t = self.tuning
        cam = self.cfg.camera
        # Where the predicted target will appear once the gimbal is at the new setpoint, how uncertain it is (the
        # filter's σ and the camera's own jitter), and how far a manoeuvre since the last report can have taken it:
        # the filter's white acceleration averages out over steps, a real turn does not, and that dominates long
        # coasts (a 6°/s turn at 12 m/s drifts 60 m from a constant-velocity prediction in 10 s).
        axes = sg.level_camera_axes(pitch, yaw)
        if aim.camera_pos is not None:
            tx, ty, j00, j01, j10, j11 = ground_jacobian(aim.position, aim.camera_pos, aim.ground_z, axes)
        else:
            tx, ty, j00, j01, j10, j11 = sight_jacobian(aim.position, axes)
        c00, c01, c11 = aim.position_cov
        var_x = (j00 * c00 + j01 * c01) * j00 + (j00 * c01 + j01 * c11) * j01  # diag(J·C·Jᵀ)
        var_y = (j10 * c00 + j11 * c01) * j10 + (j10 * c01 + j11 * c11) * j11
        k_ = self._k
        jitter = k_.pointing_sigma_rad
        sigma_x, sigma_y = (
            math.hypot(math.sqrt(max(var_x, 0.0)), jitter),
            math.hypot(math.sqrt(max(var_y, 0.0)), jitter),
        )
        drift = 0.5 * aim.manoeuvre_accel * (self.coast_s + self.lead_s) ** 2
        reach_x, reach_y = drift * math.hypot(j00, j01), drift * math.hypot(j10, j11)
        offset_x, offset_y = abs(tx), abs(ty)
        if camera_state.target_valid:
            # What the camera sees now also bounds how far off the target can be (a manoeuvre the filter lags).
            focal = self._frame_view(camera_state).focal_px
            offset_x = max(offset_x, abs(camera_state.target_x_px) / focal)
            offset_y = max(offset_y, abs(camera_state.target_y_px) / focal)
            ceiling = cam.zoom_max
        else:
            ceiling = camera_state.zoom  # coasting never zooms in
        k = t.zoom_sigma_k
        # The largest zoom at which these bounds stay within `zoom_fill` of the half-image: the focal length is
        # linear in zoom, so this is one division per axis.
        fit_x = t.zoom_fill * k_.half_w / (k_.focal_per_zoom * max(offset_x + k * sigma_x + reach_x, 1e-12))
        fit_y = t.zoom_fill * k_.half_h / (k_.focal_per_zoom * max(offset_y + k * sigma_y + reach_y, 1e-12))
        return min(min(fit_x, fit_y), ceiling)

    def _slew_zoom(self, goal: float, measured_zoom: float) -> float:
        """Move the zoom command towards `goal` no faster than the lens can follow in one period."""
        cam = self.cfg.camera
        step = self._k.zoom_step
        # Keep the command within one period's travel of the lens, so a lens that lags is not run away from.
        base = min(max(self._zoom_cmd, measured_zoom - step), measured_zoom + step)
        # never wider than the tracker can see at: a wider view would only lose the target in the clutter
        self._zoom_cmd = min(max(min(max(goal, base - step), base + step), cam.search_zoom), cam.zoom_max)
        return self._zoom_cmd
