"""The full simulator of one UAV: JSBSim flight, the ground vehicle, the gimbal plant, the camera.

`Simulator` is transport-free: the Zenoh process (sim_bridge.__main__) and the in-process gymnasium environment
(sim_bridge.env) both drive it, so they fly the same world. One call to `step` is one control period: the command
for step k is applied for 0.1 s (JSBSim and the gimbal plant integrate at 120 Hz underneath), which yields the
camera state of step k + 1.

A period has two phases. `prefetch` runs the image recognizer on frame k and advances everything the gimbal command
cannot change (the aircraft, the vehicle, the vibration); `step` then moves the gimbal and looks again. The simulator
process calls `prefetch` right after publishing state k, so that work overlaps the controller's decision instead of
adding to it; the order of every random draw is the same either way, so runs stay bit-identical. For the same reason
the recognizer's p̄ reaches the controller one frame late, as a real detector pipeline's would.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kurl_msgs import geometry as geo
from kurl_msgs.config import KurlConfig
from kurl_msgs.wire import CameraFlags, CameraState, UavState
from sim_bridge.camera import recognition_prob
from sim_bridge.flight import JsbsimUav, UavKinematics
from sim_bridge.gimbal import CameraVibration, GimbalPlant
from sim_bridge.recognizer import Recognizer
from sim_bridge.render import CameraView
from sim_bridge.target import GroundVehicles


@dataclass(frozen=True)
class Truth:
    """What the simulator knows and the controller does not: for metrics and logs."""

    step: int
    sim_time_us: int
    uav: UavKinematics
    target_pos: np.ndarray  # [3] NED
    target_heading_rad: float
    gimbal_state: np.ndarray  # [4] measured pitch, yaw, roll, zoom
    offset_px: np.ndarray  # [2] target centroid from the image centre (true pointing, vibration included)
    area_px: float
    in_image: bool  # target centroid inside the image
    signal_lost: bool  # the tracker's report is withheld (signal-loss protocol)
    recognition_prob: float | None  # p̄ of the image recognizer on this frame (0 when not in the image); None until run
    pointing_error_deg: float  # angle between the optical axis and the line of sight
    slant_range_m: float

    @property
    def cle_px(self) -> float:
        return float(np.hypot(*self.offset_px))


class Simulator:
    """One simulated UAV, its gimbal camera and its ground target."""

    def __init__(self, cfg: KurlConfig, output_dir: str | Path | None = None, wind_kt: float = 0.0,
                 wind_from_deg: float = 270.0) -> None:
        self.cfg = cfg
        self.wind_kt = wind_kt
        self.wind_from_deg = wind_from_deg
        self._rng = np.random.default_rng(0)
        self.uav = JsbsimUav(cfg, output_dir=output_dir)
        self.vehicle = GroundVehicles(1, cfg.target, self._rng)
        self.plant = GimbalPlant(1, cfg.gimbal, cfg.camera)
        self.vibration = CameraVibration(1, cfg.gimbal, self._rng, cfg.target.uav_disturbed)
        self.recognizer = Recognizer(cfg.camera)
        self.step_id = 0
        self.episode = -1
        self._vib = np.zeros((1, 3))
        self._last_offset: np.ndarray | None = None
        self._pending_uav: UavKinematics | None = None  # the aircraft after the current period (prefetch)
        self._last_p = 0.0  # p̄ of the previous frame: what the camera reports now
        self._image_rate_deg_s = 0.0
        self._view: CameraView | None = None
        self.truth: Truth | None = None

    # -- episode -------------------------------------------------------------------------------------------------
    def reset(self, seed: int, episode: int = 0) -> Truth:
        """Start an episode: vehicle at the origin, UAV on its orbit, camera at 50x aimed at the vehicle."""
        self._rng = np.random.default_rng(seed)
        rng = self._rng
        self.vehicle = GroundVehicles(1, self.cfg.target, rng)
        self.vehicle.reset()
        self.vibration = CameraVibration(1, self.cfg.gimbal, rng, self.cfg.target.uav_disturbed)
        self.vibration.reset()
        uav = self.uav.reset(self.vehicle.pos[0], self.vehicle.vel[0], rng, self.wind_kt, self.wind_from_deg)
        cam_pos = self._camera_pos(uav)
        pitch, yaw = geo.look_angles(self.vehicle.pos - cam_pos[None])
        self.plant.reset(np.array([[pitch[0], yaw[0], 0.0, self.cfg.camera.zoom_start]]))
        self._vib = np.zeros((1, 3))
        self.step_id = 0
        self.episode = episode
        self._last_offset = None
        self._pending_uav = None
        self._last_p = 0.0
        self.truth = self._observe(uav)
        return self.truth

    def recognize(self) -> float:
        """Run the image recognizer on the current frame (once); p̄ is also stored in `truth`."""
        t = self._require_truth()
        if t.recognition_prob is None:
            p = 0.0
            if self._view is not None:
                p = float(recognition_prob(self._view, self.cfg.camera, self._rng, self.recognizer))
            self.truth = t = dataclasses.replace(t, recognition_prob=p)
        return t.recognition_prob

    def prefetch(self) -> None:
        """The part of the period the gimbal command cannot change: recognizer, aircraft, vehicle, vibration."""
        self._require_truth()
        if self._pending_uav is not None:
            return
        self.recognize()
        dt = self.cfg.time.control_period_s
        target_pos, target_vel = self.vehicle.pos[0].copy(), self.vehicle.vel[0].copy()
        self._pending_uav = self.uav.step(target_pos, target_vel)
        self.vehicle.step(dt)
        self._vib = self.vibration.step(dt)

    def step(self, setpoint: np.ndarray) -> Truth:
        """Apply a gimbal setpoint [4] for one control period (the plant stops at its own end stops); returns the truth
        of the next step."""
        self.prefetch()
        setpoint = np.asarray(setpoint, dtype=np.float64).reshape(1, 4)
        self.plant.step(setpoint, self.cfg.time.control_period_s, self.cfg.time.substeps)
        uav, self._pending_uav = self._pending_uav, None
        self._last_p = self.truth.recognition_prob
        self.step_id += 1
        self.truth = self._observe(uav)
        return self.truth

    # -- sensing -------------------------------------------------------------------------------------------------
    def _camera_pos(self, uav: UavKinematics) -> np.ndarray:
        body = geo.euler_to_matrix(np.array([uav.roll_rad]), np.array([uav.pitch_rad]), np.array([uav.yaw_rad]))
        return geo.camera_position(uav.pos_ned[None], body, self.cfg.camera)[0]

    def _observe(self, uav: UavKinematics) -> Truth:
        cam = self.cfg.camera
        state = self.plant.state[0].copy()
        pointing = state[:3] + self._vib[0]  # the line of sight jitters by what the encoders don't see
        cam_to_world = geo.camera_to_world(pointing[0:1], pointing[1:2], pointing[2:3])
        cam_pos = self._camera_pos(uav)
        target_pos = self.vehicle.pos[0].copy()
        heading = float(self.vehicle.heading_rad[0])
        offset, area, visible = geo.target_in_image(
            target_pos[None], np.array([heading]), cam_pos[None], cam_to_world, state[3:4], cam
        )
        offset, area_px, in_image = offset[0], float(area[0]), bool(visible[0])
        los = target_pos - cam_pos
        axis = cam_to_world[0] @ np.array([0.0, 0.0, 1.0])
        pointing_error = math.degrees(math.acos(np.clip(axis @ los / np.linalg.norm(los), -1.0, 1.0)))
        # image motion of the target during the exposure, for motion blur
        if self._last_offset is None:
            image_rate_deg_s = 0.0
        else:
            shift_px = float(np.hypot(*(offset - self._last_offset)))
            image_rate_deg_s = math.degrees(math.atan(shift_px / geo.focal_px(state[3], cam))) / self.cfg.time.control_period_s
        self._last_offset = offset
        self._view = None
        if in_image:
            self._view = CameraView(camera_pos=cam_pos, cam_to_world=cam_to_world[0], zoom=float(state[3]),
                                    angular_rate_deg_s=image_rate_deg_s, target_pos=target_pos,
                                    target_heading_rad=heading)
        return Truth(
            step=self.step_id,
            sim_time_us=round(self.step_id * self.cfg.time.control_period_s * 1e6),
            uav=uav,
            target_pos=target_pos,
            target_heading_rad=heading,
            gimbal_state=state,
            offset_px=offset,
            area_px=area_px,
            in_image=in_image,
            signal_lost=self.cfg.loss.lost(self.step_id),
            recognition_prob=None if in_image else 0.0,
            pointing_error_deg=pointing_error,
            slant_range_m=float(np.linalg.norm(los)),
        )

    # -- messages ------------------------------------------------------------------------------------------------
    def camera_state(self, last_step: bool = False) -> CameraState:
        """What the camera and its tracker report for the current step (nothing of the target during a loss)."""
        t = self._require_truth()
        reported = t.in_image and not t.signal_lost
        flags = CameraFlags.RECOGNITION_VALID
        if reported:
            flags |= CameraFlags.TARGET_VALID
        if t.step == 0:
            flags |= CameraFlags.EPISODE_START
        if last_step:
            flags |= CameraFlags.EPISODE_END
        g = t.gimbal_state
        return CameraState(
            t.step, t.sim_time_us, episode=self.episode, flags=int(flags),
            pitch_deg=float(g[0]), yaw_deg=float(g[1]), roll_deg=float(g[2]), zoom=float(g[3]),
            target_x_px=float(t.offset_px[0]) if reported else 0.0,
            target_y_px=float(t.offset_px[1]) if reported else 0.0,
            target_area_px=t.area_px if reported else 0.0,
            recognition_prob=self._last_p if reported else 0.0,
        )

    def uav_state(self) -> UavState:
        t = self._require_truth()
        u = t.uav
        return UavState(
            t.step, t.sim_time_us, episode=self.episode,
            north_m=float(u.pos_ned[0]), east_m=float(u.pos_ned[1]), down_m=float(u.pos_ned[2]),
            vn_mps=float(u.vel_ned[0]), ve_mps=float(u.vel_ned[1]), vd_mps=float(u.vel_ned[2]),
            roll_rad=float(u.roll_rad), pitch_rad=float(u.pitch_rad), yaw_rad=float(geo.wrap_deg(math.degrees(u.yaw_rad)) * math.pi / 180),
            airspeed_mps=float(u.airspeed_mps), alt_agl_m=float(u.alt_agl_m),
        )

    def _require_truth(self) -> Truth:
        if self.truth is None:
            raise RuntimeError("Simulator used before reset")
        return self.truth
