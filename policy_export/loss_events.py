"""The camera tracker's loss events in closed loop, in the full simulator and in the world model: a fidelity check of
the world model that `just train` runs after fitting the detection model (its report: metrics.detection.loss_events).

Both backends fly the Kalman-PID (kurl_plus's layout with every head holding: policy_export.onboard_env flies the
onboard controller bit for bit) on the same scenario. A loss event is a frame on which the tracker leaves TRACKING; its
length is the number of frames until it tracks again (to the episode's end at most). What the world model has to
reproduce is not only how often the tracker loses the target but how long it takes to find it again: a long loss is a
search at a zoom where the vehicle is a few pixels long and clutter takes the track
(docs/experiments/loss_events_probe.py traces one), and those long losses are where a policy can gain.

Seeds: the simulator's episodes count up from CHECK_SEED + 100,000, the world model's from CHECK_SEED + 200,000
(policy_export.validation: never an evaluation seed; nothing is trained or selected on them).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from kurl_msgs.config import KurlConfig
from kurl_msgs.layout import KALMAN_RESIDUAL
from kurl_msgs.wire import TrackerState
from policy_export.validation import CHECK_SEED

LONG_LOSS_FRAMES = 10  # a loss longer than this is a search, not a missed frame or two
SIMULATOR_SEED = CHECK_SEED + 100_000
WORLD_MODEL_SEED = CHECK_SEED + 200_000
_TRACKING = int(TrackerState.TRACKING)


def loss_lengths(tracker_states: np.ndarray) -> list[int]:
    """The length of every loss event in tracker states [frames, episodes]: frames from one that leaves TRACKING to the
    next that is TRACKING again (or to the episode's end)."""
    lengths = []
    for column in (np.asarray(tracker_states) == _TRACKING).T:
        starts = np.flatnonzero(column[:-1] & ~column[1:]) + 1
        returns = np.flatnonzero(column)
        for start in starts:
            later = returns[returns > start]
            lengths.append(int((later[0] if later.size else column.size) - start))
    return lengths


@dataclass(frozen=True)
class LossEvents:
    """One backend's loss events on one scenario."""

    backend: str  # "simulator" or "world model"
    motion: str
    disturbance: str
    episodes: int
    frames: int
    events_per_1000_frames: float
    mean_length: float  # frames to regain the target, per event
    long_per_1000_frames: float  # events longer than LONG_LOSS_FRAMES
    lost_frames_percent: float  # frames whose report is not the vehicle


def loss_events(
    backend: str, motion: str, disturbance: str, tracker_states: np.ndarray, tracked: np.ndarray
) -> LossEvents:
    """The figures of one run: tracker states and tracked flags [frames, episodes]."""
    lengths = np.array(loss_lengths(tracker_states), dtype=float)
    frames = int(np.asarray(tracker_states).size)
    per_1000 = 1000.0 / max(frames, 1)
    return LossEvents(backend, motion, disturbance, int(np.asarray(tracker_states).shape[1]), frames,
                      lengths.size * per_1000, float(lengths.mean()) if lengths.size else 0.0,
                      float((lengths > LONG_LOSS_FRAMES).sum()) * per_1000,
                      100.0 * (1.0 - float(np.mean(tracked))))  # fmt: skip


def simulator_loss_events(cfg: KurlConfig, motion: str, disturbance: str, episodes: int) -> LossEvents:
    """The Kalman-PID in `episodes` full-simulator episodes."""
    from policy_export.onboard_env import fly_onboard

    states, tracked = [], []

    def record(step: int, sims: list[Any]) -> None:
        states.append([int(sim.truth.tracker.state) for sim in sims])
        tracked.append([sim.truth.tracked for sim in sims])

    fly_onboard(cfg, [(motion, disturbance)] * episodes, SIMULATOR_SEED, record)
    return loss_events("simulator", motion, disturbance, np.array(states), np.array(tracked))


def world_model_loss_events(
    cfg: KurlConfig, motion: str, disturbance: str, episodes: int, srm: Any, detection: Any
) -> LossEvents:
    """The Kalman-PID in `episodes` world-model episodes, as `just train` builds the world model."""
    from policy_export.world_model import WorldModel, evaluation_scenario

    wm = WorldModel(episodes, cfg, evaluation_scenario(motion, disturbance), srm=srm, detection=detection,
                    early_termination=False, seed=WORLD_MODEL_SEED, layout=KALMAN_RESIDUAL)  # fmt: skip
    hold = np.tile(KALMAN_RESIDUAL.hold_index, (episodes, 1))
    wm.reset()
    states, tracked = [], []
    for _ in range(cfg.time.episode_steps - 1):
        _, _, _, _, info = wm.step(hold)
        states.append(info["tracker_state"].copy())
        tracked.append(info["tracked"].copy())
    return loss_events("world model", motion, disturbance, np.array(states), np.array(tracked))


def compare_loss_events(
    cfg: KurlConfig,
    srm: Any,
    detection: Any,
    scenarios: tuple[tuple[str, str], ...],
    simulator_episodes: int,
    world_model_episodes: int,
) -> list[LossEvents]:
    """Both backends on every (motion, disturbance) of `scenarios`: the simulator's row, then the world model's."""
    out = []
    for motion, disturbance in scenarios:
        out.append(simulator_loss_events(cfg, motion, disturbance, simulator_episodes))
        out.append(world_model_loss_events(cfg, motion, disturbance, world_model_episodes, srm, detection))
    return out
