"""Frames the camera's tracker read in closed loop, as detection data: the Kalman-PID (and random zoom residuals on
it) flown in the full simulator, every frame the tracker read a gate in, with what it made of it.

The rendered data set (policy_export.detection_dataset) builds each track from two frames: it has no track that has
held the vehicle for minutes, and on those frames the detection model fitted on it alone is wrong where it matters
(policy_export.detection_check.closed_loop_calibration: in steady tracking it gave P(vehicle) 0.979 on frames where the
tracker found the vehicle 99.3 % of the time, so the world model's Kalman-PID lost three times the simulator's
frames and charged a policy that zooms in for misses that do not happen). These frames are the ones a flown track
reads: designation, steady tracking under vibration and clutter, zooming, coasting through a signal loss and
searching after it.

The episodes are the onboard controller's view of the simulator (policy_export.onboard_env.OnboardVecEnv: the
KALMAN_RESIDUAL layout, every head holding is the Kalman-PID bit for bit). A share of them adds a random zoom residual
on some steps (the residual policy's own action levels): a policy that zooms sooner than the Kalman-PID sees frames
it does not. Each episode draws its signal-loss window and its zoom residuals from its own seed, so the frames do not
depend on how the episodes are split over processes.

The keys are the rendered data set's that the outcome model reads (policy_export.detection.candidate_columns), and
the outcome is scored as the simulator scores it. A frame whose track holds something else (it took another object
and has not found the vehicle since) is left out, as the rendered data set leaves out tracks primed on something else:
the world model draws those frames from the hold model (policy_export.camera_report).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from kurl_msgs.config import KurlConfig, LossConfig
from kurl_msgs.layout import KALMAN_RESIDUAL
from kurl_msgs.wire import TrackerState
from policy_export.onboard_env import LOSS_START, LOSS_STEPS, ZOOM_HEAD, fly_onboard

if TYPE_CHECKING:
    from sim_bridge.render import PixelRegion
    from sim_bridge.simulator import Simulator, Truth

EXPLORE_SHARE = 0.5  # episodes that add random zoom residuals ...
EXPLORE_STEP_PROB = 0.3  # ... on this share of their steps, a level drawn uniformly
LOSS_PROB = 0.6  # episodes with a signal loss, its start and length as the onboard environment draws them


def _episode_plan(seeds: list[int], episode_steps: int) -> tuple[list[LossConfig], np.ndarray]:
    """Per episode, from its own seed: its signal-loss window, and [episodes, steps] the zoom level of each step
    (the hold level where it adds no residual)."""
    hold = int(KALMAN_RESIDUAL.hold_index[ZOOM_HEAD])
    losses, zoom_levels = [], np.full((len(seeds), episode_steps), hold)
    for e, seed in enumerate(seeds):
        rng = np.random.default_rng(seed)
        loss = LossConfig()
        if rng.random() < LOSS_PROB:
            loss = LossConfig(int(rng.integers(LOSS_START[0], LOSS_START[1] + 1)),
                              int(rng.integers(LOSS_STEPS[0], LOSS_STEPS[1] + 1)))  # fmt: skip
        losses.append(loss)
        if rng.random() < EXPLORE_SHARE:
            steps = rng.random(episode_steps) < EXPLORE_STEP_PROB
            zoom_levels[e, steps] = rng.integers(0, KALMAN_RESIDUAL.n_levels, int(steps.sum()))
    return losses, zoom_levels


def closed_loop_frames(
    cfg: KurlConfig, combos: list[tuple[str, str]], episodes: int, seed: int, explore: bool = True, losses: bool = True
) -> dict[str, np.ndarray]:
    """The frames of `episodes` simulator episodes (episode seeds seed, seed + 1, ...; the episode of seed s flies
    combos[s % len(combos)], so that a split of the seeds flies the same episodes) as detection data (module
    docstring); without `explore` every episode is the Kalman-PID's, without `losses` none has a signal loss."""
    seeds = [seed + e for e in range(episodes)]
    loss_plan, zoom_levels = _episode_plan(seeds, cfg.time.episode_steps)
    rows: list[dict[str, float]] = []

    def record(step: int, sims: list[Simulator]) -> None:
        for e, sim in enumerate(sims):
            t = sim.truth
            if (
                t.tracker.gate is not None and not t.signal_lost
            ):  # a frame read (without, the track keeps what it holds)
                rows.append(_row(t, t.tracker.gate) | {"episode_seed": float(seeds[e])})

    fly_onboard(
        cfg,
        [combos[s % len(combos)] for s in seeds],
        seed,
        record,
        loss_plan if losses else None,
        zoom_levels if explore else None,
    )
    if not rows:
        return {}
    data = {key: np.array([row[key] for row in rows]) for key in rows[0] if not key.startswith("camera_pos")}
    data["camera_pos"] = np.array([[row["camera_pos_n"], row["camera_pos_e"], row["camera_pos_d"]] for row in rows])
    keep = np.ones(len(rows), dtype=bool)
    for seed_of_episode in seeds:  # rows are in time order within each episode
        frames = np.flatnonzero(data["episode_seed"] == seed_of_episode)
        keep[frames] = ~holding_other(data["reported"][frames] == 1, data["label"][frames] == 1)
    return {key: value[keep] for key, value in data.items()}


def holding_other(reported: np.ndarray, tracked: np.ndarray) -> np.ndarray:
    """[frames] whether a track holds something else before each of its frames (in time order: whether it reported
    something, whether that was the vehicle): from a report of something else until it reports the vehicle."""
    out = np.zeros(reported.shape[0], dtype=bool)
    holds = False
    for k, (seen, vehicle) in enumerate(zip(reported, tracked)):
        out[k] = holds
        holds = (holds or (seen and not vehicle)) and not vehicle
    return out


def _row(t: Truth, gate: PixelRegion) -> dict[str, float]:
    """One frame's columns (the rendered data set's names) from the simulator's truth of it."""
    length, detection, nan = t.tracker.predicted_length_px, t.tracker.detection, math.nan
    return {
        "label": float(t.tracked), "reported": float(t.target_reported),
        "reported_area_px": detection.area_px if detection else nan,
        "reported_x_px": detection.centroid_px[0] if detection else nan,
        "reported_y_px": detection.centroid_px[1] if detection else nan,
        "box_w_px": float(detection.box.width) if detection else nan,
        "box_h_px": float(detection.box.height) if detection else nan,
        "relocked": nan,  # whether a track on something else holds it: the rendered data set's pairs measure it
        "zoom": float(t.gimbal_state[3]), "camera_pitch_deg": float(t.gimbal_state[0]),
        "slant_range_m": float(np.linalg.norm(t.target_pos - t.camera_pos)), "area_px": float(t.area_px),
        "centroid_x_px": float(t.offset_px[0]), "centroid_y_px": float(t.offset_px[1]),
        "target_pos_n": float(t.target_pos[0]), "target_pos_e": float(t.target_pos[1]),
        "camera_pos_n": float(t.camera_pos[0]), "camera_pos_e": float(t.camera_pos[1]),
        # the rendered data set's targets lie on the ground (z = 0), its camera positions are relative to them
        "camera_pos_d": float(t.camera_pos[2] - t.target_pos[2]),
        "target_heading_rad": float(t.target_heading_rad),
        "predicted_length_px": nan if length is None else float(length), "primed_on_target": 1.0,
        "gate_x0": float(gate.x0), "gate_y0": float(gate.y0), "gate_x1": float(gate.x1), "gate_y1": float(gate.y1),
        "binning": float(t.tracker.binning), "searching": float(t.tracker.state == TrackerState.SEARCHING),
    }  # fmt: skip
