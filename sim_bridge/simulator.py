"""The full simulator of one UAV: JSBSim flight, the ground vehicles, the gimbal plant, the camera and its tracker.

`Simulator` is transport-free: the Zenoh process (sim_bridge.__main__) and the in-process gymnasium environment
(sim_bridge.env) both drive it, so they fly the same world. One call to `step` is one control period: the command
for step k is applied for 0.1 s (JSBSim and the gimbal plant integrate at 120 Hz underneath), which yields the
camera state of step k + 1.

The truth boundary. The simulator knows the truth and uses it for two things only: to render the camera's pixels
(sim_bridge.camera.Camera) and to score (`Truth`). What the camera reports comes from the payload's own tracker
(sim_bridge.tracker.CameraTracker), which reads nothing but the pixels of the regions it asks the camera for and the
gimbal's encoders: the target flag, centroid and area in `camera_state` are its detection, and after a loss the
target is back only when it finds it again. A frame is *tracked* when the tracker's centroid lies in the target's
true box (vehicle and shadow) grown by `TRACKED_MARGIN`; *lost* otherwise, a track on another vehicle included.

A period has two phases. `prefetch` runs the recognizer on the tracker's window of frame k and advances everything
the gimbal command cannot change (the aircraft, the vehicles, the vibration); `step` then moves the gimbal and looks
again. The simulator process calls `prefetch` right after publishing state k, so that work overlaps the controller's
decision; the recognizer's p̄ therefore reaches the controller one frame late, as a real detector pipeline's would.
An aircraft that flies elsewhere (sim_bridge.flight_process, the simulator process's default) is asked for period
k + 1 when the command of period k has come, and flies it on another core while this one renders and tracks.

Random streams, per episode seed: the world (vehicles, vibration, the UAV's start), the sensor's noise and the
distractors each have their own, so the scene an episode flies is the same whatever the controller does.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from kurl_msgs import geometry as geo
from kurl_msgs.config import CameraConfig, KurlConfig, LossConfig
from kurl_msgs.wire import CameraFlags, CameraState, UavState
from sim_bridge.camera import Camera
from sim_bridge.flight import JsbsimUav, UavKinematics
from sim_bridge.gimbal import CameraVibration, GimbalPlant
from sim_bridge.render import NOISE_TILE_PX, CameraView, VehicleImage
from sim_bridge.target import GroundVehicles
from sim_bridge.tracker import CameraTracker, Detection, TrackReport

if TYPE_CHECKING:
    from sim_bridge.flight_process import FlightProcess

TRACKED_MARGIN = (2.0, 0.25)  # px, and a share of the box's size: how far outside its true box a report still counts
_SENSOR_STREAM, _DISTRACTOR_STREAM = 1, 2
_OPTICAL_AXIS = np.array([0.0, 0.0, 1.0])  # camera frame


def reports_target(detection: Detection | None, target_image: VehicleImage | None, cam: CameraConfig) -> bool:
    """Scoring: a detection is the target when its centroid lies in the target's true image box (vehicle and shadow)
    grown by TRACKED_MARGIN."""
    if detection is None or target_image is None:
        return False
    x0, y0, x1, y1 = target_image.bbox
    grow_px, grow_share = TRACKED_MARGIN
    mx, my = grow_px + grow_share * (x1 - x0), grow_px + grow_share * (y1 - y0)
    cx = detection.centroid_px[0] + cam.image_width_px / 2.0
    cy = detection.centroid_px[1] + cam.image_height_px / 2.0
    return x0 - mx <= cx <= x1 + mx and y0 - my <= cy <= y1 + my


@dataclass(frozen=True)
class Truth:
    """What the simulator knows and the vehicle does not: for metrics and logs."""

    step: int
    sim_time_us: int
    uav: UavKinematics
    camera_pos: np.ndarray  # [3] NED, the camera's (the UAV's position plus its mount offset)
    target_pos: np.ndarray  # [3] NED
    target_heading_rad: float
    gimbal_state: np.ndarray  # [4] measured pitch, yaw, roll, zoom
    offset_px: np.ndarray  # [2] the target's ground point from the image centre (true pointing, vibration included)
    box_offset_px: np.ndarray  # [2] centre of the target's image (vehicle and shadow box) from the image centre
    area_px: float
    in_image: bool  # target centroid inside the image (geometry)
    signal_lost: bool  # the camera's video is withheld (signal-loss protocol)
    pointing_error_deg: float  # angle between the optical axis and the line of sight
    slant_range_m: float
    tracker: TrackReport  # what the camera's tracker made of this frame
    tracked: bool  # its report is the true target
    recognition_prob: float | None  # p̄ on the tracker's window when it is the target, else 0; None until run

    @functools.cached_property  # the recorder reads it per step and again at the episode's end
    def cle_px(self) -> float:
        """Centre location error: the target's image centre from the image centre."""
        x, y = self.box_offset_px.tolist()
        return float(np.hypot(x, y))

    @property
    def target_reported(self) -> bool:
        return self.tracker.detection is not None


class Simulator:
    """One simulated UAV, its gimbal camera and its ground target (and the vehicles around it)."""

    def __init__(
        self,
        cfg: KurlConfig,
        output_dir: str | Path | None = None,
        wind_kt: float = 0.0,
        wind_from_deg: float = 270.0,
        uav: JsbsimUav | FlightProcess | None = None,
    ) -> None:
        """`uav`: the aircraft (default: a JsbsimUav in this process, writing JSBSim's files to `output_dir`); the
        simulator's process flies a sim_bridge.flight_process.FlightProcess, a period ahead on another core."""
        self.cfg = cfg
        self.wind_kt = wind_kt
        self.wind_from_deg = wind_from_deg
        self.uav = JsbsimUav(cfg, output_dir=output_dir) if uav is None else uav
        self.plant = GimbalPlant(1, cfg.gimbal, cfg.camera)
        self.camera = Camera(cfg.camera)
        self.tracker = CameraTracker(cfg.camera)
        self._new_streams(0)
        self.step_id = 0
        self.episode = -1
        self.loss = cfg.loss  # the signal-loss window of the current episode
        self._vib = np.zeros((1, 3))
        self._last_offset: np.ndarray | None = None
        self._prefetched = False  # the current period's recognizer, aircraft, vehicles and vibration are done
        self._flight_asked = False  # the current period's flight is asked for (flown ahead during the last period)
        self._pending_uav: UavKinematics | None = None  # the aircraft after the current period, once collected
        self._reported_p = 0.0  # p̄ of the previous frame's tracker window: what the camera reports now
        self.truth: Truth | None = None
        self._centre = np.array([cfg.camera.image_width_px / 2.0, cfg.camera.image_height_px / 2.0])  # image centre

    def _new_streams(self, seed: int) -> None:
        cfg = self.cfg
        self._rng = np.random.default_rng(seed)
        self._sensor_rng = np.random.default_rng([seed, _SENSOR_STREAM])
        self.vehicle = GroundVehicles(1, cfg.target, self._rng)
        self.vibration = CameraVibration(1, cfg.gimbal, self._rng, cfg.target.uav_disturbed)
        distractor_rng = np.random.default_rng([seed, _DISTRACTOR_STREAM])
        self.distractors = GroundVehicles(cfg.scene.distractors, cfg.target, distractor_rng)
        self._distractor_rng = distractor_rng

    # -- episode -------------------------------------------------------------------------------------------------
    def reset(self, seed: int, episode: int = 0, loss: LossConfig | None = None) -> Truth:
        """Start an episode: vehicle at the origin, UAV on its orbit, camera at 50x aimed at the vehicle, the tracker
        designated at the image centre (as an operator starts a track). `loss`: this episode's signal-loss window
        instead of the configuration's."""
        self.loss = self.cfg.loss if loss is None else loss
        self._new_streams(seed)
        self.vehicle.reset()
        self.vibration.reset()
        self._place_distractors()
        uav = self.uav.reset(self.vehicle.pos[0], self.vehicle.vel[0], self._rng, self.wind_kt, self.wind_from_deg)
        cam_pos = self._camera_pos(uav)
        pitch, yaw = geo.look_angles(self.vehicle.pos - cam_pos[None])
        self.plant.reset(np.array([[pitch[0], yaw[0], 0.0, self.cfg.camera.zoom_start]]))
        self.tracker.designate(self.plant.state[0])
        self._vib = np.zeros((1, 3))
        self.step_id = 0
        self.episode = episode
        self._last_offset = None
        self._prefetched = self._flight_asked = False
        self._pending_uav = None
        self._reported_p = 0.0
        self.truth = self._observe(uav)
        return self.truth

    def _place_distractors(self) -> None:
        """The other vehicles start around the target, at a uniform distance in the configured range."""
        n = self.distractors.n
        if n == 0:
            return
        self.distractors.reset()
        lo, hi = self.cfg.scene.distractor_range_m
        distance = self._distractor_rng.uniform(lo, hi, n)
        bearing = self._distractor_rng.uniform(-math.pi, math.pi, n)
        self.distractors.pos[:, 0] = self.vehicle.pos[0, 0] + distance * np.cos(bearing)
        self.distractors.pos[:, 1] = self.vehicle.pos[0, 1] + distance * np.sin(bearing)

    def recognize(self) -> float:
        """Run the recognizer on the tracker's window of the current frame (once); p̄ is stored in `truth` when the
        tracker has the target, and reported with the next camera state."""
        t = self._require_truth()
        if t.recognition_prob is None:
            p = float(self.tracker.recognize())
            self._reported_p = p
            self.truth = t = dataclasses.replace(t, recognition_prob=p if t.tracked else 0.0)
        return t.recognition_prob

    def prefetch(self) -> None:
        """The part of the period the gimbal command cannot change: recognizer, aircraft, vehicles, vibration."""
        self._require_truth()
        if self._prefetched:
            return
        self._prefetched = True
        dt = self.cfg.time.control_period_s
        if not self._flight_asked:
            self.uav.start_step(self.vehicle.pos[0].copy(), self.vehicle.vel[0].copy())
        self.recognize()
        self.vehicle.step(dt)
        if self.distractors.n:
            self.distractors.step(dt)
        self._vib = self.vibration.step(dt)

    def step(self, setpoint: np.ndarray) -> Truth:
        """Apply a gimbal setpoint [4] for one control period (the plant stops at its own end stops); returns the truth
        of the next step."""
        self.prefetch()
        setpoint = np.asarray(setpoint, dtype=np.float64).reshape(1, 4)
        # The flight depends on the vehicle's truth only, so an aircraft that flies elsewhere (a FlightProcess) gets
        # the next period now: it flies it while this core renders and tracks, and is done before the controller,
        # which may share its core, decides the next command.
        self._flight_asked = self.uav.flies_ahead
        if self._flight_asked:
            self.uav.start_step(self.vehicle.pos[0].copy(), self.vehicle.vel[0].copy())
        self.plant.step(setpoint, self.cfg.time.control_period_s, self.cfg.time.substeps)
        uav = self._next_uav()
        self._prefetched, self._pending_uav = False, None
        self.step_id += 1
        self.truth = self._observe(uav)
        return self.truth

    def next_line_of_sight(self, knows_vibration: bool = True) -> tuple[float, float]:
        """(pitch_deg, yaw_deg) that put the true target's centre (half its height up) on the optical axis at the next
        frame, the vibration the encoders do not see taken out (unless not `knows_vibration`): the truth-fed bound
        points with it (sim_bridge.bound)."""
        self.prefetch()
        cam_pos = self._camera_pos(self._next_uav())
        centre = self.vehicle.pos[0] - np.array([0.0, 0.0, 0.5 * self.camera.rc.vehicle_height_m])
        pitch, yaw = geo.look_angles((centre - cam_pos)[None])
        if not knows_vibration:
            return float(pitch[0]), float(geo.wrap_deg(yaw[0]))
        return float(pitch[0] - self._vib[0, 0]), float(geo.wrap_deg(yaw[0] - self._vib[0, 1]))

    def _next_uav(self) -> UavKinematics:
        """The aircraft after the current period (flying since `prefetch`)."""
        if self._pending_uav is None:
            self._pending_uav = self.uav.finish_step()
        return self._pending_uav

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
        # the one-target form: the same arithmetic as geo.target_in_image, a third of its numpy calls
        offset, area_px, in_image = geo.target_in_image_one(
            target_pos, heading, cam_pos, cam_to_world[0], float(state[3]), cam
        )
        los = target_pos - cam_pos
        axis = cam_to_world[0] @ _OPTICAL_AXIS
        slant_range = np.linalg.norm(los)  # once: the pointing error and the slant range share it
        pointing_error = math.degrees(math.acos(min(max(axis @ los / slant_range, -1.0), 1.0)))  # np.clip's value
        # image motion of the target during the exposure, for motion blur
        if self._last_offset is None:
            image_rate_deg_s = 0.0
        else:
            shift_px = float(np.hypot(*(offset - self._last_offset)))
            focal = geo.focal_px_of_one(float(state[3]), cam)
            image_rate_deg_s = math.degrees(math.atan(shift_px / focal)) / self.cfg.time.control_period_s
        self._last_offset = offset
        view = CameraView(
            camera_pos=cam_pos, cam_to_world=cam_to_world[0], zoom=float(state[3]),
            angular_rate_deg_s=image_rate_deg_s, target_pos=target_pos, target_heading_rad=heading,
            target_size_m=(self.cfg.target.length_m, self.cfg.target.width_m),
            distractors=tuple((p[0], p[1], h)  # tolist: the same floats, without a numpy scalar per element
                              for p, h in zip(self.distractors.pos.tolist(), self.distractors.heading_rad.tolist())),
        )  # fmt: skip
        lost = self.loss.lost(self.step_id)
        noise_offset = tuple(self._sensor_rng.integers(0, NOISE_TILE_PX, size=2).tolist())
        self.camera.expose(view, noise_offset)
        report = self.tracker.process(None if lost else self.camera.capture, state)
        image = self.camera.target_image()
        box_offset = offset if image is None else 0.5 * (np.array(image.bbox[:2]) + image.bbox[2:]) - self._centre
        return Truth(
            step=self.step_id,
            sim_time_us=round(self.step_id * self.cfg.time.control_period_s * 1e6),
            uav=uav,
            camera_pos=cam_pos,
            target_pos=target_pos,
            target_heading_rad=heading,
            gimbal_state=state,
            offset_px=offset,
            box_offset_px=box_offset,
            area_px=area_px,
            in_image=in_image,
            signal_lost=lost,
            pointing_error_deg=pointing_error,
            slant_range_m=float(slant_range),
            tracker=report,
            tracked=reports_target(report.detection, image, cam),
            recognition_prob=None if report.detection is not None else 0.0,
        )

    # -- messages ------------------------------------------------------------------------------------------------
    def camera_state(self, last_step: bool = False) -> CameraState:
        """What the camera and its tracker report for the current step (nothing of the target during a loss)."""
        t = self._require_truth()
        detection = t.tracker.detection
        flags = CameraFlags.RECOGNITION_VALID
        if detection is not None:
            flags |= CameraFlags.TARGET_VALID
        if t.step == 0:
            flags |= CameraFlags.EPISODE_START
        if last_step:
            flags |= CameraFlags.EPISODE_END
        pitch, yaw, roll, zoom = t.gimbal_state.tolist()  # the same floats as float(g[i]), in one call
        return CameraState(
            t.step,
            t.sim_time_us,
            episode=self.episode,
            flags=int(flags),
            pitch_deg=pitch,
            yaw_deg=yaw,
            roll_deg=roll,
            zoom=zoom,
            target_x_px=float(detection.centroid_px[0]) if detection else 0.0,
            target_y_px=float(detection.centroid_px[1]) if detection else 0.0,
            target_area_px=float(detection.area_px) if detection else 0.0,
            recognition_prob=self._reported_p if detection else 0.0,
            tracker_state=int(t.tracker.state),
        )

    def uav_state(self) -> UavState:
        t = self._require_truth()
        u = t.uav
        (north, east, down), (vn, ve, vd) = u.pos_ned.tolist(), u.vel_ned.tolist()
        return UavState(
            t.step,
            t.sim_time_us,
            episode=self.episode,
            north_m=north,
            east_m=east,
            down_m=down,
            vn_mps=vn,
            ve_mps=ve,
            vd_mps=vd,
            roll_rad=float(u.roll_rad),
            pitch_rad=float(u.pitch_rad),
            yaw_rad=float(geo.wrap_deg(math.degrees(u.yaw_rad)) * math.pi / 180),
            airspeed_mps=float(u.airspeed_mps),
            alt_agl_m=float(u.alt_agl_m),
        )

    def _require_truth(self) -> Truth:
        if self.truth is None:
            raise RuntimeError("Simulator used before reset")
        return self.truth
