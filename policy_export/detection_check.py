"""The world model's tracker against the camera's real tracker on the same frames: detection rate against zoom.

For each zoom, a batch of world-model episodes starts there (the camera aimed at the vehicle, the tracker designated
at the image centre, as the simulator starts) and holds the camera still for a few frames. The world model reports
what its tracker model draws; the same episodes' geometry (camera position, true pointing, zoom, the vehicle's pose,
the image motion for the blur) is rendered (sim_bridge.camera.Camera) and given to the real tracker
(sim_bridge.tracker.CameraTracker, fed the world model's gimbal encoder states), scored as the simulator scores it.
Both rates are over the same frames after the designation.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from kurl_msgs import geometry as geo
from kurl_msgs.config import KurlConfig
from kurl_msgs.layout import ACTION_HEADS, LEVEL_OFFSET

CHECK_ZOOMS = (10.0, 15.0, 20.0, 25.0, 30.0, 50.0, 150.0, 400.0)


@dataclass(frozen=True)
class RateComparison:
    zoom: float
    world_model: float  # share of the frames whose report is the vehicle, world model
    tracker: float  # the same, the real tracker on the same episodes' rendered frames
    world_model_frames: int
    tracker_frames: int


def compare_detection_rates(
    cfg: KurlConfig,
    detection: Any,
    zooms: tuple[float, ...] = CHECK_ZOOMS,
    episodes: int = 24,
    world_model_episodes: int = 1000,
    frames: tuple[int, int] = (2, 5),
    seed: int = 0,
) -> list[RateComparison]:
    """Rates over frames frames[0] .. frames[1] - 1 after the designation (frame 0 is the first one), per zoom; the
    real tracker runs on the first `episodes` of the world model's `world_model_episodes`."""
    from policy_export.world_model import Scenario, WorldModel

    out = []
    for zoom in zooms:
        scenario = Scenario(motions=("rectilinear",), start_zoom_prob=1.0, start_zoom_range=(zoom, zoom))
        wm = WorldModel(max(world_model_episodes, episodes), cfg, scenario, detection=detection,
                        early_termination=False, seed=seed)  # fmt: skip
        _, info = wm.reset()
        views, tracked = [_views(wm, episodes)], [info["tracked"]]
        hold = np.full((wm.num_envs, ACTION_HEADS), LEVEL_OFFSET)
        for _ in range(frames[1] - 1):
            _, _, _, _, info = wm.step(hold)
            views.append(_views(wm, episodes))
            tracked.append(info["tracked"])
        wm_tracked = np.array(tracked[frames[0] : frames[1]])
        real = _real_tracker(cfg, views, seed)[frames[0] : frames[1]]
        out.append(RateComparison(zoom, float(wm_tracked.mean()), float(real.mean()), wm_tracked.size, real.size))
    return out


def _views(wm: Any, episodes: int) -> list[tuple[Any, np.ndarray]]:
    """The first `episodes` environments' frames: (CameraView without the blur yet, the gimbal's encoder state)."""
    from sim_bridge.render import CameraView

    cfg = wm.cfg
    pointing = wm.gimbal[:episodes, :3] + wm.vib[:episodes]
    cam_to_world = geo.camera_to_world(pointing[:, 0], pointing[:, 1], pointing[:, 2])
    cam_pos = geo.camera_position_f32(wm.uav_pos[:episodes], wm.uav_att[:episodes], cfg.camera.mount_offset_body_m)
    size = (cfg.target.length_m, cfg.target.width_m)
    return [(CameraView(camera_pos=cam_pos[i], cam_to_world=cam_to_world[i], zoom=float(wm.gimbal[i, 3]),
                        angular_rate_deg_s=0.0, target_pos=wm.target_pos[i].copy(),
                        target_heading_rad=float(wm.target_heading[i]), target_size_m=size), wm.gimbal[i].copy())
            for i in range(episodes)]  # fmt: skip


def _real_tracker(cfg: KurlConfig, frames: list[list[tuple[Any, np.ndarray]]], seed: int) -> np.ndarray:
    """[frames, episodes] whether the real tracker's report on each rendered frame is the vehicle."""
    import dataclasses

    from sim_bridge.camera import Camera
    from sim_bridge.recognizer import Recognizer
    from sim_bridge.render import vehicle_image
    from sim_bridge.simulator import reports_target
    from sim_bridge.tracker import CameraTracker

    cam = cfg.camera
    rng = np.random.default_rng(seed)
    camera, recognizer = Camera(cam), Recognizer(cam)
    out = np.zeros((len(frames), len(frames[0])), dtype=bool)
    for e in range(len(frames[0])):
        tracker = CameraTracker(cam, recognizer=recognizer)
        tracker.designate(frames[0][e][1])
        last = None
        for k, views in enumerate(frames):
            view, gimbal = views[e]
            offset, _, _ = geo.target_in_image(view.target_pos[None], np.array([view.target_heading_rad]),
                                               view.camera_pos[None], view.cam_to_world[None], np.array([view.zoom]),
                                               cam)  # fmt: skip
            if last is not None:  # the image motion during the exposure, as the simulator computes it
                shift = float(np.hypot(*(offset[0] - last)))
                rate = math.degrees(math.atan(shift / float(geo.focal_px(view.zoom, cam)))) / cfg.time.control_period_s
                view = dataclasses.replace(view, angular_rate_deg_s=rate)
            last = offset[0]
            camera.expose(view, tuple(int(v) for v in rng.integers(0, 1024, 2)))
            report = tracker.process(camera.capture, gimbal)
            out[k, e] = reports_target(report.detection, vehicle_image(view, cam), cam)
    return out


# ---- in closed loop ---------------------------------------------------------------------------------------------------
CALIBRATION_SCENARIOS = (("random", "none"), ("random", "uav"))
CALIBRATION_BINS = (0.0, 0.5, 0.8, 0.95, 0.99, 1.0)


@dataclass(frozen=True)
class ClosedLoopCalibration:
    """The detection model on the frames the simulator's own tracker read while the Kalman-PID flew one scenario: the
    probability of the vehicle the world model would draw for each frame against what the real tracker made of it."""

    motion: str
    disturbance: str
    frames: int
    predicted: float  # mean P(report = vehicle) of the world model
    observed: float  # share of the frames whose report is the vehicle
    bins: list[tuple[float, float, int, float, float]]  # (from, to) of P, frames, mean P, observed share


def closed_loop_calibration(
    cfg: KurlConfig,
    detection: Any,
    episodes: int,
    seed: int,
    scenarios: tuple[tuple[str, str], ...] = CALIBRATION_SCENARIOS,
) -> list[ClosedLoopCalibration]:
    """Per scenario: `episodes` simulator episodes of the Kalman-PID without signal losses
    (policy_export.closed_loop_frames), and on every frame the tracker read a gate in, the detection model's
    P(vehicle) from the features the fit defines (none where the vehicle lies beyond the gate's reach, as the world
    model has it) against the real tracker's outcome.

    The rate check above starts tracks afresh and holds the camera still; this one sees the frames a closed loop
    makes (coasting through vibration, zooming while the track is uncertain), where a world model that finds the
    vehicle too often or too rarely teaches a policy the wrong things."""
    from policy_export.camera_report import GATE_REACH, MARGIN
    from policy_export.closed_loop_frames import closed_loop_frames
    from policy_export.detection import FEATURE_NAMES, TARGET, candidate_columns

    out = []
    for motion, disturbance in scenarios:
        frames = closed_loop_frames(cfg, [(motion, disturbance)], episodes, seed, explore=False, losses=False)
        if not frames:
            out.append(ClosedLoopCalibration(motion, disturbance, 0, math.nan, math.nan, []))
            continue
        columns, outcome = candidate_columns(frames, cfg, detection)
        features = np.ascontiguousarray(np.stack([columns[name] for name in FEATURE_NAMES], axis=1))
        p_vehicle, _ = detection.outcome_probabilities(features)
        p = np.where(features[:, MARGIN] > -GATE_REACH, p_vehicle, 0.0).astype(np.float64)
        observed = outcome == TARGET
        bins = []
        for lo, hi in itertools.pairwise(CALIBRATION_BINS):
            inside = (p >= lo) & ((p < hi) if hi < 1.0 else (p <= hi))
            if inside.any():
                bins.append((lo, hi, int(inside.sum()), float(p[inside].mean()), float(observed[inside].mean())))
        out.append(ClosedLoopCalibration(motion, disturbance, int(observed.size), float(p.mean()),
                                         float(observed.mean()), bins))  # fmt: skip
    return out
