"""Training data for the detection model: frames of the tracking scenario, rendered, and what the camera's own tracker
(sim_bridge.tracker.CameraTracker, the simulator's, unchanged) made of each.

One sample is one tracker frame, built the way a track gets there:

1. A camera view of the tracking scenario (policy_export.datasets.sample_views, the SRM's distribution: zoom 10-400x
   log-uniform, slant range 1.0-2.2 km, the vehicle's aspect, motion blur from the line-of-sight rate, the `uav`
   disturbance's vibration, the pointing), with the haze and focus the simulator renders and on the ground its vehicles
   drive on (the SRM's data vary both and range over the whole ground texture: the detection model stands in for the
   simulator's tracker, so it is fitted to the frames that tracker reads; the clutter sets its threshold).
2. A track. Either a fresh designation (an episode's start: the operator's box at a point near the vehicle, its size
   not known yet), or a track that has seen the vehicle in two frames, at this zoom or one up to 2x wider or 3x
   narrower (it zoomed since), the vehicle moving 0.02-1.2 of its lengths (log-uniform) between them (the prediction
   error: a steady track's tight gate to a manoeuvre's).
3. 0-40 frames without video: the misses of a signal loss, coasting then searching, the gate growing.
4. The frame itself, the vehicle moved from where the track last saw it: by about the prediction error, or anywhere
   in and around the gate the track will read. A quarter of the samples are a steady track's next frame (seen at this
   zoom, a prediction error of 0.005-0.05 lengths, no misses, the vehicle about that far from where it was): the frame
   the tracker reads most of the time, where the world model must be right.

The label is whether the tracker's report on that frame is the vehicle (sim_bridge.simulator.reports_target); the
tracker also reads the next frame of the same scene (`next_*`: its gate and outcome), which measures how much the
outcome belongs to the scene rather than to the frame's noise (policy_export.detection.fit_persistence). The sample
keeps what the tracker chose (gate, binning, pixels read), what it reported (centroid, area) and the geometry the
world model knows (kurl_msgs.geometry's centroid and four-point area), so that policy_export.detection can fit the
detection probability and the report on the quantities the world model has.
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np

from kurl_msgs import geometry as geo
from kurl_msgs.config import KurlConfig
from kurl_msgs.wire import TrackerState
from policy_export.datasets import sample_views
from sim_bridge.camera import Camera
from sim_bridge.recognizer import Recognizer
from sim_bridge.render import CameraView, vehicle_image
from sim_bridge.simulator import reports_target
from sim_bridge.tracker import CameraTracker, TrackerConfig, TrackReport

DESIGNATION_SHARE = 0.2  # samples that start from a designation (size unknown)
STEADY_SHARE = 0.25  # ... that are a steady track's next frame: seen at this zoom, a small prediction error, no misses
STEADY_MOVE = (0.005, 0.05)  # its prediction error in vehicle lengths, log-uniform (the tracker's usual frame)
ZOOMED_SHARE = 0.5  # tracks that last saw the vehicle at another zoom
ZOOM_CHANGE = (0.5, 3.0)  # that zoom over this frame's, log-uniform
PRIMING_AIM_PX = 3.0  # σ of the designation that starts a track which then sees the vehicle move ...
PRIMING_MOVE = (0.02, 1.2)  # ... by this many vehicle lengths, log-uniform (a track's prediction error: from a
# steady track's pixel or two, whose gate holds the blob and its ring, to a manoeuvre's length)
DESIGNATION_ERROR_PX = 15.0  # σ of the operator's aim (the world model's start: 0.3° at 50x)
NEAR_SHARE = 0.55  # frames with the vehicle about one prediction error from where it was; the rest anywhere in and
GATE_SPREAD = 1.4  # ... around the gate: uniform within this many expected gate half-sizes
MAX_MISSES = 40
DRIVE_RADIUS_M = 800.0  # the simulator's vehicles start at the origin and drive at most ~20 m/s for 40 s
SIMULATOR_VIEW = CameraView(np.zeros(3), np.eye(3), 50.0, 0.0, np.zeros(3), 0.0)  # its haze and focus: the defaults
RELOCK_PX = 3.0  # a report this close (in binned pixels) to the last one is the same object again


def _misses(rng: np.random.Generator) -> int:
    """Frames without video before the sample's frame: none (tracking), a few (coasting) or a search's worth."""
    u = rng.random()
    if u < 0.45:
        return 0
    return int(rng.integers(1, 6)) if u < 0.7 else int(rng.integers(6, MAX_MISSES + 1))


def _offset(view: CameraView, cfg: KurlConfig) -> tuple[np.ndarray, float]:
    """The vehicle's centroid from the image centre and its four-point area (kurl_msgs.geometry, as the world model)."""
    offset, area, _ = geo.target_in_image(
        view.target_pos[None],
        np.array([view.target_heading_rad]),
        view.camera_pos[None],
        view.cam_to_world[None],
        np.array([view.zoom]),
        cfg.camera,
    )
    return offset[0], float(area[0])


def _ground_at(view: CameraView, offset_px: np.ndarray, cfg: KurlConfig) -> np.ndarray | None:
    """The ground point seen at a pixel offset (None above the horizon)."""
    ray = geo.pixel_ray(offset_px[None], np.array([view.zoom]), view.cam_to_world[None], cfg.camera)
    point, valid = geo.ground_intersection(view.camera_pos[None], ray)
    return point[0] if valid[0] else None


class _Labeller:
    """Runs the tracker through one sample's history (module docstring, 2-4) and reads its report."""

    def __init__(self, cfg: KurlConfig, rng: np.random.Generator) -> None:
        self.cfg, self.rng = cfg, rng
        self.camera = Camera(cfg.camera)
        self.recognizer = Recognizer(cfg.camera)
        self.tracker_cfg = TrackerConfig()
        self.primed_on_target = False  # the last primed track measured the vehicle (not something else)

    def _frame(self, tracker: CameraTracker, view: CameraView, gimbal: np.ndarray) -> TrackReport:
        self.camera.expose(view, tuple(int(v) for v in self.rng.integers(0, 1024, 2)))
        return tracker.process(self.camera.capture, gimbal)

    def sample(self, view: CameraView, encoders: np.ndarray) -> dict[str, float]:
        """One sample: `view` is the frame's (zoom included), `encoders` the gimbal's [pitch, yaw, roll] (deg)."""
        cfg, rng, tc = self.cfg, self.rng, self.tracker_cfg
        gimbal = np.array([*encoders, view.zoom])
        u = rng.random()
        designated, steady = u < DESIGNATION_SHARE, DESIGNATION_SHARE <= u < DESIGNATION_SHARE + STEADY_SHARE
        self.primed_on_target = False
        if designated:
            tracker, sigma_px, primed_length = self._designated(view, gimbal), math.nan, math.nan
        else:
            tracker, view, sigma_px, primed_length = self._primed(view, encoders, steady)
        misses = 0 if steady else _misses(rng)
        for _ in range(misses):
            tracker.process(None, gimbal)
        state_before = tracker.state
        if not designated:  # the vehicle moved from where the track saw it
            growth_px = math.radians(tc.miss_growth_deg * misses) * float(geo.focal_px(view.zoom, cfg.camera))
            near = steady or rng.random() < NEAR_SHARE
            view = self._moved(view, math.hypot(sigma_px, growth_px), primed_length, near)
        report = self._frame(tracker, view, gimbal)
        row = self._record(view, report, primed_length, misses, state_before)
        row["relocked"] = math.nan
        # the next frame of the same scene (fresh sensor noise, the track's own update): how persistent the outcome
        # is from frame to frame (policy_export.detection.fit_persistence)
        again = self._frame(tracker, view, gimbal)
        if report.detection is not None and not row["label"]:  # locked on something else: does it hold it?
            row["relocked"] = float(again.detection is not None and math.dist(again.detection.centroid_px,
                                                                              report.detection.centroid_px)
                                    <= RELOCK_PX * report.binning)  # fmt: skip
        on_target = bool(row["label"])
        row["next_label"] = float(reports_target(again.detection, vehicle_image(view, cfg.camera), cfg.camera))
        row["next_predicted_length_px"] = (math.sqrt(2.5 * report.detection.area_px) if on_target
                                           else primed_length)  # fmt: skip
        for key, value in zip(("next_gate_x0", "next_gate_y0", "next_gate_x1", "next_gate_y1"),
                              (again.gate.x0, again.gate.y0, again.gate.x1, again.gate.y1) if again.gate
                              else (math.nan,) * 4):  # fmt: skip
            row[key] = float(value)
        row["next_binning"] = float(again.binning)
        return row

    def _designated(self, view: CameraView, gimbal: np.ndarray) -> CameraTracker:
        """An episode's start: the operator's box around a point near the vehicle (or anywhere around its box)."""
        tc, rng = self.tracker_cfg, self.rng
        centroid, _ = _offset(view, self.cfg)
        tracker = CameraTracker(self.cfg.camera, tc, self.recognizer)
        near = rng.random() < NEAR_SHARE
        aim = (rng.normal(0.0, DESIGNATION_ERROR_PX, 2) if near
               else rng.uniform(-GATE_SPREAD, GATE_SPREAD, 2) * tc.designation_half_px)  # fmt: skip
        tracker.designate(gimbal, tuple(centroid + aim))
        return tracker

    def _primed(
        self, view: CameraView, encoders: np.ndarray, steady: bool = False
    ) -> tuple[CameraTracker, CameraView, float, float]:
        """A track that has seen the vehicle, at this zoom or another: (tracker, the view with the vehicle where the
        track last saw it, the track's prediction error σ in pixels at this frame's zoom, the vehicle's length it
        expects in this frame's pixels, NaN if it never measured it).

        Two frames: the operator's box on the vehicle, then the vehicle moved by δ (PRIMING_MOVE lengths, or
        STEADY_MOVE at this frame's zoom for a `steady` track). With
        no rate learnt (β = 0) and the last innovation as the prediction error (innovation memory 1), the track ends
        with σ ≈ |δ| per axis, predicting where it saw the vehicle last. Then the tracker's own settings again."""
        cfg, rng, tc = self.cfg, self.rng, self.tracker_cfg
        zoom = view.zoom
        zoom_then = zoom
        if not steady and rng.random() < ZOOMED_SHARE:
            zoom_then = float(
                np.clip(zoom * math.exp(rng.uniform(*np.log(ZOOM_CHANGE))), cfg.camera.zoom_min, cfg.camera.zoom_max)
            )
        gimbal_then = np.array([*encoders, zoom_then])
        view_then = dataclasses.replace(view, zoom=zoom_then)
        seen, _ = _offset(view_then, cfg)
        slant = float(np.linalg.norm(view.target_pos - view.camera_pos))
        length = cfg.target.length_m * float(geo.focal_px(zoom_then, cfg.camera)) / slant
        aim = rng.normal(0.0, PRIMING_AIM_PX, 2)
        priming = dataclasses.replace(tc, designation_half_px=max(tc.designation_half_px, float(np.abs(aim).max()) + length),
                                      innovation_memory=1.0, beta=0.0)  # fmt: skip
        tracker = CameraTracker(cfg.camera, priming, self.recognizer)
        tracker.designate(gimbal_then, tuple(seen + aim))
        first = self._frame(tracker, view_then, gimbal_then).detection
        heading = rng.uniform(0.0, 2.0 * math.pi)
        move = (
            math.exp(rng.uniform(*np.log(STEADY_MOVE if steady else PRIMING_MOVE)))
            * length
            * np.array([math.cos(heading), math.sin(heading)])
        )
        moved = _ground_at(view_then, seen + move, cfg)
        if moved is not None:
            view, view_then = (dataclasses.replace(v, target_pos=moved) for v in (view, view_then))
        second = self._frame(tracker, view_then, gimbal_then).detection
        tracker.cfg = tc
        last = second or first
        self.primed_on_target = last is not None and reports_target(
            last, vehicle_image(view_then, cfg.camera), cfg.camera
        )
        primed_length = math.sqrt(2.5 * last.area_px) * zoom / zoom_then if last else math.nan
        sigma_px = max(float(np.abs(move).max()), tc.min_sigma_px) * zoom / zoom_then
        return tracker, view, sigma_px, primed_length

    def _moved(self, view: CameraView, sigma_px: float, length_px: float, near: bool) -> CameraView:
        """The view with the vehicle about one prediction error from where it was (`near`), or anywhere in and around
        the gate a track of that σ and target length reads."""
        tc, rng = self.tracker_cfg, self.rng
        centroid, _ = _offset(view, self.cfg)
        length = 0.0 if math.isnan(length_px) else length_px
        if near:
            move = rng.normal(0.0, sigma_px, 2)
        else:
            half = min(max(tc.gate_sigma * sigma_px + 0.5 * length + tc.ring_px, tc.min_gate_half_px), 400.0)
            move = rng.uniform(-GATE_SPREAD, GATE_SPREAD, 2) * half
        target = _ground_at(view, centroid + move, self.cfg)
        return view if target is None else dataclasses.replace(view, target_pos=target)

    def _record(
        self, view: CameraView, report: TrackReport, primed_length: float, misses: int, state_before: TrackerState
    ) -> dict[str, float]:
        cfg = self.cfg
        centroid, area = _offset(view, cfg)
        detection, gate = report.detection, report.gate
        box = vehicle_image(view, cfg.camera)
        centre = np.array([cfg.camera.image_width_px / 2.0, cfg.camera.image_height_px / 2.0])
        box_centre = centroid if box is None else 0.5 * (np.array(box.bbox[:2]) + box.bbox[2:]) - centre
        nan = math.nan
        return {
            "label": float(reports_target(detection, box, cfg.camera)),
            "reported": float(detection is not None),
            "reported_x_px": detection.centroid_px[0] if detection else nan,
            "reported_y_px": detection.centroid_px[1] if detection else nan,
            "reported_area_px": detection.area_px if detection else nan,
            "box_w_px": float(detection.box.width) if detection else nan,
            "box_h_px": float(detection.box.height) if detection else nan,
            "centroid_x_px": float(centroid[0]), "centroid_y_px": float(centroid[1]),
            "box_x_px": float(box_centre[0]), "box_y_px": float(box_centre[1]),
            "area_px": area,
            "zoom": view.zoom,
            "target_pos_n": float(view.target_pos[0]), "target_pos_e": float(view.target_pos[1]),
            "predicted_length_px": primed_length,
            "primed_on_target": float(self.primed_on_target),
            "misses": float(misses),
            "searching": float(state_before == TrackerState.SEARCHING),
            "gate_x0": gate.x0 if gate else nan, "gate_y0": gate.y0 if gate else nan,
            "gate_x1": gate.x1 if gate else nan, "gate_y1": gate.y1 if gate else nan,
            "binning": float(report.binning),
        }  # fmt: skip


def make_detection_dataset(n: int, cfg: KurlConfig, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """n samples (module docstring): per-sample arrays of the tracker's outcome and the geometry, and `wall_s`."""
    start = time.perf_counter()
    views, states = sample_views(n, cfg, rng)
    # the simulator renders every frame at the camera's default visibility and in focus, of the ground its vehicles
    # drive on (they start at the origin): so are these, the whole scene moved to a point of that ground
    radius = DRIVE_RADIUS_M * np.sqrt(rng.random(n))
    bearing = rng.uniform(0.0, 2.0 * math.pi, n)
    shift = np.c_[radius * np.cos(bearing), radius * np.sin(bearing), np.zeros(n)] - states["target_pos"]
    clear = {"visibility_m": SIMULATOR_VIEW.visibility_m, "defocus_px": SIMULATOR_VIEW.defocus_px}
    views = [
        dataclasses.replace(view, camera_pos=view.camera_pos + d, target_pos=view.target_pos + d, **clear)
        for view, d in zip(views, shift)
    ]
    states["uav_pos"] = states["uav_pos"] + shift
    labeller = _Labeller(cfg, rng)
    rows = [labeller.sample(view, np.array([states["camera_pitch_deg"][i], states["camera_yaw_deg"][i],
                                            states["camera_roll_deg"][i]]))
            for i, view in enumerate(views)]  # fmt: skip
    data = {key: np.array([row[key] for row in rows]) for key in rows[0]}
    data["uav_pos"] = states["uav_pos"]
    data["camera_pos"] = np.array([v.camera_pos for v in views])
    data["camera_pitch_deg"] = states["camera_pitch_deg"]
    data["target_heading_rad"] = states["target_heading_rad"]
    data["angular_rate_deg_s"] = states["angular_rate_deg_s"]
    data["slant_range_m"] = np.linalg.norm(
        np.c_[data["target_pos_n"], data["target_pos_e"], np.zeros(n)] - data["camera_pos"], axis=1
    )
    data["wall_s"] = np.array(time.perf_counter() - start)
    return data
