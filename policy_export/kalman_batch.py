"""The Kalman-predictive PID baseline over a batch of N environments, batch axis first, for the world model: the
baseline flown in thousands of environments by one call per step, and the command a learned policy can be trained
as a residual on.

It is the onboard controller (firmware_sim.controllers.kalman), not a model of it: the same filters, gating and
track restarts, lead, PI with conditional integration, feed-forward, zoom schedule and search zoom, through the same
arithmetic (firmware_sim.controllers.constant_velocity, firmware_sim.controllers.camera_geometry) on arrays;
tests/test_kalman_batch.py flies it against N KalmanControllers step by step.

API
    kalman = BatchKalman(cfg, n)                  # tuning: KalmanTuning() unless given, as on board
    kalman.reset(mask, gimbal)                    # the environments in mask [N] start afresh (filters, PI loop, zoom
                                                  # slew) from their measured gimbal [N, 4], as at an episode start
    out = kalman.step(gimbal, target_valid, offset_px, sim_time_us, uav_pos, uav_vel, uav_att, uav_agl, uav_present)

step takes per environment exactly what the onboard controller reads from CameraState and UavState:
    gimbal [N, 4]          measured pitch_deg, yaw_deg, roll_deg, zoom
    target_valid [N]       bool: the camera's tracker reports the target (CameraFlags.TARGET_VALID)
    offset_px [N, 2]       its centroid from the image centre, x right, y down (read only where valid)
    sim_time_us            int, or int [N]: the frame's simulation time (the first step after a reset predicts 0 s)
    uav_pos [N, 3]         north, east, down m     uav_vel [N, 3] NED m/s     uav_att [N, 3] roll, pitch, yaw rad
    uav_agl [N]            height above the ground under the UAV, m
    uav_present [N]        bool: a UAV state came with this frame (where False the UAV arrays are not read)
and returns a KalmanStep (arrays of its own, not views of the controller's state):
    setpoint [N, 4]        the command, before the gimbal's limits (clamp as kurl_msgs.layout.clamp_gimbal does)
    tracking [N]           TrackingState: TRACKING where the target was seen, COASTING elsewhere
    mode [N]               MODE_NONE (no track: hold and widen to the search zoom), MODE_GROUND, MODE_IMAGE
    aim_deg [N, 2]         (pitch, yaw) the estimator predicts the target at, one lead time ahead; where mode is
                           MODE_NONE, the held pointing
    sigma_tan [N, 2]       1σ of that prediction in image-plane tangents (x, y) at the setpoint, the camera's
                           jitter included (× focal length in px: pixels); 0 where mode is MODE_NONE
A learned residual observes aim_deg − gimbal and sigma_tan and adds its increments to setpoint.

Cost (`just bench`, one core): ~1.1 ms per step at N = 512 and ~4.3 ms at N = 4096 in float64, about 3x the world
model's own step; half of it is the two filters' updates (the Joseph form alone ~1 ms at N = 4096) and a sixth the
float64 sines and cosines of the gimbal's and the UAV's attitudes.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from firmware_sim.controllers import camera_geometry as cg
from firmware_sim.controllers.constant_velocity import (
    corrected_state,
    initial_moments,
    innovation_inverse,
    joseph_update,
    kalman_gain,
    manoeuvre_allowance,
    normalised_innovation,
    predict_moments,
    predicted_position,
    wrapped,
)
from firmware_sim.controllers.kalman import (
    RAY_DIFF_STEP_PX,
    KalmanTuning,
    ground_jacobian,
    loop_constants,
    sight_jacobian,
)
from kurl_msgs.config import KurlConfig
from kurl_msgs.geometry import wrap_deg
from kurl_msgs.wire import TrackingState

MODE_NONE, MODE_GROUND, MODE_IMAGE = 0, 1, 2
MODE_NAMES = ("none", "ground", "image")  # KalmanController.mode of each


class KalmanStep(NamedTuple):
    """One batched step's output (see the module's docstring)."""

    setpoint: np.ndarray  # [N, 4]
    tracking: np.ndarray  # [N] int8 TrackingState
    mode: np.ndarray  # [N] int8 MODE_*
    aim_deg: np.ndarray  # [N, 2]
    sigma_tan: np.ndarray  # [N, 2]


class BatchFilter:
    """ConstantVelocityFilter over N environments: state x [4, N], covariance entries p [10, N] (one row each)."""

    def __init__(self, n: int, accel_sigma: float, wrap_axis: int | None = None) -> None:
        self.q = accel_sigma**2
        self.wrap_axis = wrap_axis
        self.x = np.zeros((4, n))
        self.p = np.zeros((10, n))
        self.initialised = np.zeros(n, dtype=bool)
        self.rejections = np.zeros(n, dtype=np.int64)  # consecutive gated-out reports

    def clear(self, mask: np.ndarray) -> None:
        self.initialised &= ~mask
        self.rejections[mask] = 0

    def predict(self, dt: np.ndarray) -> None:
        moving = self.initialised & (dt > 0)
        if not moving.any():
            return
        # A step of 0 leaves finite moments exactly as they are: only the wrap needs the mask.
        (x0, x1, x2, x3), cov = predict_moments(self.x, self.p, np.where(moving, dt, 0.0), self.q)
        p0, p1 = wrapped((x0, x1), self.wrap_axis, wrap_deg)
        if self.wrap_axis is not None:
            p0, p1 = np.where(moving, p0, self.x[0]), np.where(moving, p1, self.x[1])
        self.x = np.array([p0, p1, x2, x3])
        self.p = np.array(cov)

    def predicted_position(self, dt: float) -> tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, ...]]:
        position, cov = predicted_position(self.x, self.p, dt, self.q)
        return wrapped(position, self.wrap_axis, wrap_deg), cov

    def update(
        self,
        z: tuple[np.ndarray, np.ndarray],
        R: tuple,
        mask: np.ndarray,
        velocity_sigma: float,
        gate_chi2: float,
        max_rejections: int,
    ) -> np.ndarray:
        """Fuse position measurements where `mask`; start a track where there is none, or where `max_rejections`
        reports in a row were gated out. Returns accepted [N] (True outside the mask)."""
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):  # outside the mask: anything, unused
            return self._update(z, R, mask, velocity_sigma, gate_chi2, max_rejections)

    def _update(
        self,
        z: tuple[np.ndarray, np.ndarray],
        R: tuple,
        mask: np.ndarray,
        velocity_sigma: float,
        gate_chi2: float,
        max_rejections: int,
    ) -> np.ndarray:
        tracked = mask & self.initialised
        innovation = wrapped((z[0] - self.x[0], z[1] - self.x[1]), self.wrap_axis, wrap_deg)
        det, inverse = innovation_inverse(self.p, R)
        nis = normalised_innovation(*innovation, inverse)
        if np.any(tracked & (det == 0.0)):
            raise np.linalg.LinAlgError("singular innovation covariance")
        rejected = tracked & (nis > gate_chi2)
        rejections = np.where(rejected, self.rejections + 1, np.where(tracked, 0, self.rejections))
        accept = tracked & ~rejected
        if accept.any():
            gain = kalman_gain(self.p, inverse)
            x0, x1, x2, x3 = corrected_state(self.x, gain, *innovation)
            np.copyto(self.x, np.array([*wrapped((x0, x1), self.wrap_axis, wrap_deg), x2, x3]), where=accept)
            np.copyto(self.p, np.array(joseph_update(self.p, gain, R)), where=accept)
        fresh = (mask & ~self.initialised) | (rejected & (rejections >= max_rejections))
        if fresh.any():
            state, cov = initial_moments(z, R, velocity_sigma)
            np.copyto(self.x, np.array(np.broadcast_arrays(*state)), where=fresh)
            np.copyto(self.p, np.array(np.broadcast_arrays(*cov)), where=fresh)
            self.initialised |= fresh
            rejections[fresh] = 0
        self.rejections = rejections
        return ~mask | accept | fresh


class _Frame(NamedTuple):
    """What a step works out of its camera and UAV inputs once (rows of [k, N] arrays)."""

    gimbal: np.ndarray  # [4, N]
    valid: np.ndarray
    offset: np.ndarray  # [2, N]
    axes: cg.Axes
    focal: np.ndarray
    ray: cg.Vec3  # the unit line of sight to the reported target
    seen: tuple[np.ndarray, np.ndarray]  # its (pitch, yaw)
    camera_pos: cg.Vec3
    ground_z: np.ndarray
    uav_present: np.ndarray


class BatchKalman:
    """KalmanController over N environments (see the module's docstring)."""

    def __init__(self, cfg: KurlConfig, n: int, tuning: KalmanTuning | None = None) -> None:
        self.cfg, self.n = cfg, n
        self.tuning = t = tuning or KalmanTuning()
        self.ground = BatchFilter(n, t.accel_sigma_mps2)  # north, east in metres
        self.los = BatchFilter(n, t.los_accel_sigma_deg_s2, wrap_axis=1)  # pitch, yaw in degrees
        self.k = loop_constants(cfg, t)
        self.mode = np.zeros(n, dtype=np.int8)  # MODE_* of the last command
        self.los_rate_deg_s = np.zeros((2, n))  # (pitch, yaw) rate of the predicted line of sight
        self.coast_s = np.zeros(n)  # time since the last accepted report
        self.rejected = np.zeros(n, dtype=np.int64)  # reports gated out as outliers, in total
        self._ground_blind_s = np.zeros(n)  # time since the ground filter last fused a fix
        self._ground_missed = np.zeros(n, dtype=bool)  # the target was reported since then, but gave no ground fix
        self._last_time_us = np.zeros(n, dtype=np.int64)
        self._has_time = np.zeros(n, dtype=bool)
        self._hold = np.zeros((4, n))
        self._hold[3] = cfg.camera.zoom_start
        self._integral = np.zeros((2, n))
        self._zoom_cmd = np.full(n, cfg.camera.zoom_start)

    def reset(self, mask: np.ndarray, gimbal: np.ndarray) -> None:
        """Restart the environments in `mask` [N] from their measured gimbal [N, 4] (KalmanController.reset)."""
        mask = np.asarray(mask, dtype=bool)
        g = np.asarray(gimbal, dtype=np.float64)[mask]
        self.ground.clear(mask)
        self.los.clear(mask)
        self.mode[mask] = MODE_NONE
        self.los_rate_deg_s[:, mask] = 0.0
        self.coast_s[mask] = 0.0
        self._ground_blind_s[mask] = 0.0
        self._ground_missed[mask] = False
        self._has_time[mask] = False
        self._hold[:, mask] = np.array([g[:, 0], wrap_deg(g[:, 1]), np.zeros(len(g)), g[:, 3]])
        self._integral[:, mask] = 0.0
        self._zoom_cmd[mask] = g[:, 3]

    def step(
        self,
        gimbal: np.ndarray,
        target_valid: np.ndarray,
        offset_px: np.ndarray,
        sim_time_us: int | np.ndarray,
        uav_pos: np.ndarray,
        uav_vel: np.ndarray,
        uav_att: np.ndarray,
        uav_agl: np.ndarray,
        uav_present: np.ndarray,
    ) -> KalmanStep:
        """Observe every environment's frame and command it (KalmanController.step); see the module's docstring."""
        frame = self._frame(gimbal, target_valid, offset_px, uav_pos, uav_att, uav_agl, uav_present)
        self._observe(frame, np.broadcast_to(np.asarray(sim_time_us, dtype=np.int64), (self.n,)))
        return self._command(frame, np.ascontiguousarray(np.asarray(uav_vel, dtype=np.float64).T))

    # -- observe --------------------------------------------------------------------------------------------------

    def _frame(
        self,
        gimbal: np.ndarray,
        target_valid: np.ndarray,
        offset_px: np.ndarray,
        uav_pos: np.ndarray,
        uav_att: np.ndarray,
        uav_agl: np.ndarray,
        uav_present: np.ndarray,
    ) -> _Frame:
        g = np.ascontiguousarray(np.asarray(gimbal, dtype=np.float64).T)
        offset = np.ascontiguousarray(np.asarray(offset_px, dtype=np.float64).T)
        axes = cg.camera_axes(g[0], g[1], g[2], np)
        focal = self.k.half_w * g[3] / self.k.tan_ref
        ray = cg.pixel_ray(offset[0], offset[1], focal, axes, np)
        # (in float64: a ray close to the horizon meets the ground far away, and multiplies any error of the
        # camera's position, even float32's 1e-7 m on the mount's lever arm)
        pos = np.ascontiguousarray(np.asarray(uav_pos, dtype=np.float64).T)
        att = np.ascontiguousarray(np.asarray(uav_att, dtype=np.float64).T)
        camera_pos = cg.camera_position(pos, att, self.cfg.camera.mount_offset_body_m, np)
        return _Frame(
            g,
            np.asarray(target_valid, dtype=bool),
            offset,
            axes,
            focal,
            ray,
            cg.look_angles(*ray, np),
            camera_pos,
            pos[2] + np.asarray(uav_agl, dtype=np.float64),
            np.asarray(uav_present, dtype=bool),
        )

    def _observe(self, f: _Frame, now_us: np.ndarray) -> None:
        t = self.tuning
        dt = np.where(self._has_time, np.maximum(now_us - self._last_time_us, 0) * 1e-6, 0.0)
        self._last_time_us = now_us.copy()
        self._has_time[:] = True
        self.ground.predict(dt)
        self.los.predict(dt)
        self.coast_s = self.coast_s + dt
        self._ground_blind_s = self._ground_blind_s + dt
        if f.valid.any():
            sigma_px = np.sqrt(t.pixel_sigma_px**2 + (self.k.pointing_sigma_rad * f.focal) ** 2)  # hypot, ~20x faster
            accepted = self._fuse_line_of_sight(f, sigma_px) & self._fuse_ground(f, sigma_px)
            self.coast_s[f.valid & accepted] = 0.0
            self.rejected += f.valid & ~accepted
        dropped = self.coast_s > t.max_coast_s
        self.ground.clear(dropped)
        self.los.clear(dropped)

    def _fuse_line_of_sight(self, f: _Frame, sigma_px: np.ndarray) -> np.ndarray:
        t = self.tuning
        sigma_deg = np.degrees(sigma_px / f.focal)
        # A yaw step of δ turns the line of sight by δ·cos(pitch): yaw is less certain looking steeply down (the
        # cosine of the unit ray's pitch is its horizontal length).
        sigma_yaw = sigma_deg / np.maximum(np.sqrt(f.ray[0] ** 2 + f.ray[1] ** 2), 0.05)
        R = (sigma_deg**2, 0.0, sigma_yaw**2)
        return self.los.update(f.seen, R, f.valid, t.init_los_rate_sigma_deg_s, t.gate_chi2, t.max_rejections)

    def _fuse_ground(self, f: _Frame, sigma_px: np.ndarray) -> np.ndarray:
        """The report's pixel ray on the ground under the UAV, its covariance from the pixel and height noise."""
        t = self.tuning
        x, y, step = f.offset[0], f.offset[1], RAY_DIFF_STEP_PX
        rays = [f.ray, cg.pixel_ray(x + step, y, f.focal, f.axes, np), cg.pixel_ray(x, y + step, f.focal, f.axes, np)]
        mask = f.valid & f.uav_present
        fixes = []
        with np.errstate(divide="ignore", invalid="ignore"):
            for ray in rays:
                down = ray[2] > cg.MIN_RAY_DOWN
                reach = np.where(down, (f.ground_z - f.camera_pos[2]) / np.where(down, ray[2], 1.0), 0.0)
                mask = mask & down & (reach > 0.0)  # a ray that misses the ground: no ground fix, not an outlier
                fixes.append((f.camera_pos[0] + reach * ray[0], f.camera_pos[1] + reach * ray[1]))
        (n0, e0), (nx, ex), (ny, ey) = fixes
        j00, j01, j10, j11 = nx - n0, ny - n0, ex - e0, ey - e0  # metres per pixel (rows north/east, columns x/y)
        if step != 1.0:
            j00, j01, j10, j11 = j00 / step, j01 / step, j10 / step, j11 / step
        with np.errstate(divide="ignore", invalid="ignore"):
            h0, h1 = rays[0][0] / rays[0][2], rays[0][1] / rays[0][2]  # a ground higher by dz: the fix moves dz/ray_z
        s2, a2 = sigma_px**2, t.agl_sigma_m**2
        R = (s2 * (j00 * j00 + j01 * j01) + a2 * (h0 * h0), s2 * (j00 * j10 + j01 * j11) + a2 * (h0 * h1),
             s2 * (j10 * j10 + j11 * j11) + a2 * (h1 * h1))  # fmt: skip
        widen = (
            mask & self._ground_missed & self.ground.initialised
        )  # a blind stretch: KalmanTuning.ground_gap_allowance
        if t.ground_gap_allowance and widen.any():
            allowed = manoeuvre_allowance(self.ground.p, self._ground_blind_s, t.manoeuvre_accel_mps2)
            np.copyto(self.ground.p, np.array(allowed), where=widen)
        accepted = self.ground.update((n0, e0), R, mask, t.init_velocity_sigma_mps, t.gate_chi2, t.max_rejections)
        fused = mask & accepted
        self._ground_blind_s[fused] = 0.0
        self._ground_missed = (self._ground_missed & ~fused) | (f.valid & ~mask)  # reported, but no ground fix
        return accepted

    # -- command --------------------------------------------------------------------------------------------------

    def _aim(self, f: _Frame, velocity: np.ndarray, ground: np.ndarray) -> tuple:
        """(now, lead, position, cov) of the best filter for each environment, and the lead camera position."""
        lead = self.k.lead_s
        (cx, cy, cz), gz = f.camera_pos, f.ground_z
        camera_lead = (cx + velocity[0] * lead, cy + velocity[1] * lead, cz + velocity[2] * lead)
        (gp0, gp1), gcov = self.ground.predicted_position(lead)
        now = cg.look_angles(self.ground.x[0] - cx, self.ground.x[1] - cy, gz - cz, np)
        at_lead = cg.look_angles(gp0 - camera_lead[0], gp1 - camera_lead[1], gz - camera_lead[2], np)
        position, cov = (gp0, gp1), gcov
        if not ground.all():  # the line-of-sight filter where the ground one is not in use
            (lp0, lp1), lcov = self.los.predicted_position(lead)
            now = tuple(np.where(ground, a, b) for a, b in zip(now, (self.los.x[0], self.los.x[1])))
            at_lead = tuple(np.where(ground, a, b) for a, b in zip(at_lead, (lp0, lp1)))
            position = tuple(np.where(ground, a, b) for a, b in zip(position, (lp0, lp1)))
            cov = tuple(np.where(ground, a, b) for a, b in zip(cov, lcov))
        return now, at_lead, position, cov, camera_lead

    def _command(self, f: _Frame, velocity: np.ndarray) -> KalmanStep:
        t, k = self.tuning, self.k
        pitch, yaw, zoom = f.gimbal[0], f.gimbal[1], f.gimbal[3]
        ground = f.uav_present & self.ground.initialised
        image = ~ground & self.los.initialised
        aiming = ground | image
        self.mode = np.where(ground, MODE_GROUND, np.where(image, MODE_IMAGE, MODE_NONE)).astype(np.int8)
        now, at_lead, position, cov, camera_lead = self._aim(f, velocity, ground)
        error = (now[0] - pitch, wrap_deg(now[1] - yaw))
        if t.ki > 0:
            self._integrate(f, f.valid & aiming)
        feed_forward = (at_lead[0] - now[0], wrap_deg(at_lead[1] - now[1]))
        self.los_rate_deg_s = np.where(aiming, np.array(feed_forward) / k.lead_s, self.los_rate_deg_s)
        i0, i1 = self._integral
        aim_pitch = pitch + t.kp * error[0] + t.ki * i0 + feed_forward[0]
        aim_yaw = wrap_deg(yaw + t.kp * error[1] + t.ki * i1 + feed_forward[1])
        # yaw as the short bearing: the zoom schedule works out the camera's rotation from it
        goal, sigma = self._zoom_goal(f, aim_pitch, aim_yaw, position, cov, camera_lead, ground, image)
        goal = np.where(aiming, goal, self.cfg.camera.search_zoom)  # no track: widen the view to search
        zoom_cmd = self._slew_zoom(goal, zoom)
        hold = self._hold
        setpoint = np.stack([np.where(aiming, aim_pitch, hold[0]), np.where(aiming, aim_yaw, hold[1]),
                             np.where(aiming, 0.0, hold[2]), zoom_cmd])  # fmt: skip
        self._hold = setpoint
        tracking = np.where(f.valid, TrackingState.TRACKING, TrackingState.COASTING).astype(np.int8)
        aim_deg = np.stack([np.where(aiming, at_lead[0], setpoint[0]), np.where(aiming, at_lead[1], setpoint[1])], 1)
        sigma_tan = np.where(aiming, np.array(sigma), 0.0).T
        return KalmanStep(setpoint.T.copy(), tracking, self.mode.copy(), aim_deg, sigma_tan)

    def _integrate(self, f: _Frame, mask: np.ndarray) -> None:
        """The integral on the error the camera sees, only close to the target (KalmanController._integrate)."""
        t = self.tuning
        seen = (f.seen[0] - f.gimbal[0], wrap_deg(f.seen[1] - f.gimbal[1]))
        zone = t.integral_zone_fov * np.degrees(2.0 * np.arctan(self.k.tan_ref / f.gimbal[3]))  # of the HFOV
        bound = t.integral_limit_deg / t.ki
        for axis, e in enumerate(seen):
            acc = self._integral[axis]
            self._integral[axis] = np.where(mask, np.clip(acc + np.where(np.abs(e) < zone, e, 0.0), -bound, bound), acc)

    def _zoom_goal(
        self,
        f: _Frame,
        aim_pitch: np.ndarray,
        aim_yaw: np.ndarray,
        position: tuple,
        cov: tuple,
        camera_lead: cg.Vec3,
        ground: np.ndarray,
        image: np.ndarray,
    ) -> tuple[np.ndarray, tuple]:
        """The zoom that keeps the target's offset + k·σ inside `zoom_fill` of the half-image, and that σ."""
        t, k = self.tuning, self.k
        axes = cg.level_camera_axes(aim_pitch, aim_yaw, np)
        tx, ty, j00, j01, j10, j11 = ground_jacobian(position, camera_lead, f.ground_z, axes, np)
        if image.any():
            idx = np.flatnonzero(image)
            sub_axes = tuple(tuple(c[idx] if np.ndim(c) else c for c in column) for column in axes)
            for out, value in zip((tx, ty, j00, j01, j10, j11),
                                  sight_jacobian((position[0][idx], position[1][idx]), sub_axes, np)):  # fmt: skip
                out[idx] = value
        c00, c01, c11 = cov
        var_x = (j00 * c00 + j01 * c01) * j00 + (j00 * c01 + j01 * c11) * j01  # diag(J·C·Jᵀ)
        var_y = (j10 * c00 + j11 * c01) * j10 + (j10 * c01 + j11 * c11) * j11
        jitter2 = k.pointing_sigma_rad**2  # hypot(√var, jitter) as a square root: numpy's hypot is ~20x slower
        sigma_x, sigma_y = np.sqrt(np.maximum(var_x, 0.0) + jitter2), np.sqrt(np.maximum(var_y, 0.0) + jitter2)
        accel = np.where(ground, t.manoeuvre_accel_mps2, k.los_manoeuvre)
        drift = 0.5 * accel * (self.coast_s + k.lead_s) ** 2
        offset_x, offset_y = np.abs(tx), np.abs(ty)
        seen_x, seen_y = np.abs(f.offset[0]) / f.focal, np.abs(f.offset[1]) / f.focal
        offset_x = np.where(f.valid, np.maximum(offset_x, seen_x), offset_x)  # what the camera sees bounds it too
        offset_y = np.where(f.valid, np.maximum(offset_y, seen_y), offset_y)
        ceiling = np.where(f.valid, self.cfg.camera.zoom_max, f.gimbal[3])  # coasting never zooms in
        kk = t.zoom_sigma_k
        bound_x = offset_x + kk * sigma_x + drift * np.sqrt(j00 * j00 + j01 * j01)
        bound_y = offset_y + kk * sigma_y + drift * np.sqrt(j10 * j10 + j11 * j11)
        fit_x = t.zoom_fill * k.half_w / (k.focal_per_zoom * np.maximum(bound_x, 1e-12))
        fit_y = t.zoom_fill * k.half_h / (k.focal_per_zoom * np.maximum(bound_y, 1e-12))
        return np.minimum(np.minimum(fit_x, fit_y), ceiling), (sigma_x, sigma_y)

    def _slew_zoom(self, goal: np.ndarray, measured_zoom: np.ndarray) -> np.ndarray:
        cam, step = self.cfg.camera, self.k.zoom_step
        base = np.minimum(np.maximum(self._zoom_cmd, measured_zoom - step), measured_zoom + step)
        slewed = np.minimum(np.maximum(goal, base - step), base + step)
        self._zoom_cmd = np.minimum(np.maximum(slewed, cam.search_zoom), cam.zoom_max)
        return self._zoom_cmd
