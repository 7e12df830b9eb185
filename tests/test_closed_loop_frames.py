"""policy_export.closed_loop_frames: the frames the camera's tracker read in flown episodes, as detection data."""

from __future__ import annotations

import numpy as np
import pytest

from kurl_msgs.config import load_config
from kurl_msgs.layout import KALMAN_RESIDUAL
from policy_export.closed_loop_frames import (
    EXPLORE_SHARE,
    ZOOM_HEAD,
    _episode_plan,
    closed_loop_frames,
    holding_other,
)

SEED = 4_950_000
COMBOS = [("random", "uav"), ("s_curve", "both")]


@pytest.fixture(scope="module")
def cfg():
    return load_config().with_overrides(time={"episode_steps": 40})


def test_holding_something_else_by_hand():
    # frames: vehicle, other (the track takes it), nothing, other, vehicle (found again), nothing, other, other
    reported = np.array([1, 1, 0, 1, 1, 0, 1, 1], dtype=bool)
    tracked = np.array([1, 0, 0, 0, 1, 0, 0, 0], dtype=bool)
    # held before a frame: after the first report of something else, until the frame after the vehicle's report
    assert holding_other(reported, tracked).tolist() == [False, False, True, True, True, False, False, True]


def test_each_episode_draws_its_plan_from_its_own_seed():
    from policy_export.onboard_env import LOSS_START, LOSS_STEPS

    seeds = list(range(SEED, SEED + 400))
    losses, zoom = _episode_plan(seeds, 50)
    again_losses, again_zoom = _episode_plan(seeds[100:], 50)
    assert again_losses == losses[100:] and np.array_equal(again_zoom, zoom[100:])
    hold = KALMAN_RESIDUAL.hold_index[ZOOM_HEAD]
    exploring = (zoom != hold).any(axis=1)
    assert exploring.mean() == pytest.approx(EXPLORE_SHARE, abs=0.08)
    assert set(np.unique(zoom[exploring])) == set(range(KALMAN_RESIDUAL.n_levels))
    windows = [loss for loss in losses if loss.enabled]
    assert 0.4 < len(windows) / len(losses) < 0.8
    assert all(LOSS_START[0] <= w.start_step <= LOSS_START[1] and LOSS_STEPS[0] <= w.steps <= LOSS_STEPS[1]
               for w in windows)  # fmt: skip


def test_the_frames_of_an_episode_are_the_same_however_the_episodes_are_split(cfg):
    both = closed_loop_frames(cfg, COMBOS, 2, SEED)
    second = closed_loop_frames(cfg, COMBOS, 1, SEED + 1)
    mine = both["episode_seed"] == SEED + 1
    assert 0 < mine.sum() < len(mine)
    for key, value in second.items():
        np.testing.assert_array_equal(both[key][mine], value, err_msg=key)


def test_the_holding_episodes_are_the_kalman_pids_frames_as_the_detection_fit_reads_them(cfg):
    from policy_export.detection import FEATURE_NAMES, TARGET, candidate_columns
    from policy_export.onboard_env import fly_onboard
    from tests.detection_fixtures import known_outcomes

    frames = closed_loop_frames(cfg, [("random", "none")], 1, SEED, explore=False, losses=False)
    zooms = []
    fly_onboard(cfg, [("random", "none")], SEED, lambda step, sims: zooms.append(sims[0].truth.gimbal_state[3]))
    # a steady episode: every frame after the designation read a gate, none held something else
    assert len(frames["zoom"]) == cfg.time.episode_steps - 1
    np.testing.assert_array_equal(frames["zoom"], zooms)
    assert np.all(frames["camera_pos"][:, 2] < -250.0) and np.isfinite(frames["predicted_length_px"][5:]).all()
    columns, outcome = candidate_columns(frames, cfg, known_outcomes(0.9))
    assert set(FEATURE_NAMES) <= set(columns) and len(outcome) == len(frames["zoom"])
    assert np.mean(outcome == TARGET) > 0.9 and np.all(np.isfinite(np.stack([columns[n] for n in FEATURE_NAMES])))


def test_the_flown_frames_join_the_report_and_the_outcome_fits(cfg):
    from policy_export.detection import DetectionTrainConfig, fit_report, train_detection_model
    from tests.detection_fixtures import detection_data

    data = detection_data()
    frames = closed_loop_frames(cfg, [("random", "none")], 1, SEED, explore=False, losses=False)
    alone = fit_report(data, cfg)["n_on_target"]
    _, metrics = train_detection_model(data, cfg, DetectionTrainConfig(epochs=1), closed_loop=frames, compare=False)
    # every flown frame whose report is the vehicle well inside the gate is a report the area model fits; the outcome
    # network sees every flown frame besides the rendered ones
    assert alone < metrics["report"]["n_on_target"] <= alone + int(frames["label"].sum())
    _, rendered_only = train_detection_model(data, cfg, DetectionTrainConfig(epochs=1), compare=False)
    assert sum(metrics["outcome_shares"]) == sum(rendered_only["outcome_shares"]) + len(frames["label"])
