"""The batched world model: its closed-form camera against kurl_msgs.geometry, observation and reward against
hand-computed cases, signal loss, termination, truncation and auto-reset, determinism, the orbit's mirror, and the
camera's tracker: its report is the observation, found only inside its own gate."""

from __future__ import annotations

import dataclasses
import math

import gymnasium as gym
import numpy as np
import pytest

from kurl_msgs.config import load_config
from kurl_msgs.layout import ACTION_HEADS, apply_action
from kurl_msgs.wire import TrackerState
from policy_export.world_model import (
    Scenario,
    WorldModel,
    evaluation_scenario,
    training_scenario,
)
from tests.detection_fixtures import known_outcomes

CFG = load_config()
CAM = CFG.camera
HOLD = 2  # action index of the paper's 0: no move


def constant_p(value: float):
    """An SRM stand-in with a known output, so rewards can be computed by hand."""
    return lambda features: np.full(features.shape[0], value)


def hold(n: int) -> np.ndarray:
    return np.full((n, ACTION_HEADS), HOLD)


def quiet_scenario(**changes) -> Scenario:
    """No aim error, no vibration, no loss: the start is exactly aimed."""
    return Scenario(**{"motions": ("rectilinear",), "disturbances": ("none",), **changes})


# -- the camera in closed form ---------------------------------------------------------------------------------
def test_vector_env_interface():
    env = WorldModel(6, CFG, training_scenario(), srm=constant_p(0.3))
    assert isinstance(env, gym.vector.VectorEnv)
    assert env.num_envs == 6
    assert env.single_observation_space.shape == (5,)
    assert isinstance(env.single_action_space, gym.spaces.MultiDiscrete)
    assert list(env.single_action_space.nvec) == [5, 5, 5, 5]
    obs, info = env.reset(seed=3)
    assert obs.shape == (6, 5) and obs.dtype == np.float32
    assert env.observation_space.contains(obs)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert reward.shape == terminated.shape == truncated.shape == (6,)
    for key in ("p", "visible", "cle_px", "zoom"):
        assert info[key].shape == (6,)


def test_start_state_is_50x_and_aimed_at_the_target():
    env = WorldModel(8, CFG, quiet_scenario(), srm=constant_p(0.25))
    obs, info = env.reset(seed=0)
    np.testing.assert_allclose(obs[:, :2], 0.0, atol=2e-5)  # aimed: the centroid at the image centre
    np.testing.assert_allclose(obs[:, 2], 50.0 / 400.0)
    assert (obs[:, 4] == 1).all()
    assert (info["zoom"] == 50.0).all()
    np.testing.assert_allclose(info["p"], 0.25)
    # the pixel area of the four-point diamond at ~1500 m and 50x: a few pixels, the paper's small target at its start
    area_px = obs[:, 3] * CAM.image_width_px * CAM.image_height_px
    assert ((area_px > 1.0) & (area_px < 30.0)).all()


def test_reward_is_the_papers_on_the_true_image():
    p = 0.4
    env = WorldModel(16, CFG, training_scenario(), srm=constant_p(p), seed=5)
    env.reset()
    rng = np.random.default_rng(0)
    seen_both = set()
    for _ in range(60):
        obs, reward, terminated, truncated, info = env.step(rng.integers(0, 5, (16, 4)))
        done = terminated | truncated
        visible = np.where(done, info.get("final_visible", info["visible"]), info["visible"])
        cle = np.where(done, info.get("final_cle_px", info["cle_px"]), info["cle_px"])
        final = info.get("final_obs", obs)
        # r = m·p + n·r_v, r_v = -|(x/w, y/h)| when the target is in the image, -1 when it is not
        x, y = final[:, 0], final[:, 1]
        in_view = visible & ~info["lost"] & ~done
        want = np.where(visible, 0.1 * p - 0.1 * np.hypot(x, y), -0.1)
        np.testing.assert_allclose(reward[in_view], want[in_view], rtol=1e-5, atol=1e-7)
        np.testing.assert_allclose(reward[~visible], -0.1)
        assert (cle[visible] <= math.hypot(512, 384) + 1e-3).all()
        seen_both.update(visible.tolist())
    assert seen_both == {True, False}


def test_no_srm_ablation_has_no_knowledge_reward():
    env = WorldModel(4, CFG, quiet_scenario(), srm=constant_p(0.9), use_srm=False)
    obs, _ = env.reset(seed=1)
    obs, reward, *_, info = env.step(hold(4))
    np.testing.assert_allclose(reward, -0.1 * np.hypot(obs[:, 0], obs[:, 1]), rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(info["p"], 0.9)  # p is still reported for evaluation


def test_signal_loss_withholds_the_target_but_not_the_truth():
    env = WorldModel(3, CFG, quiet_scenario(loss_start=3, loss_steps=2), srm=constant_p(0.5))
    env.reset(seed=0)
    for step in range(1, 7):
        obs, reward, *_, info = env.step(hold(3))
        lost = step in (3, 4)
        assert info["lost"].all() == lost
        assert info["visible"].all()  # the target is still in the image
        if lost:
            np.testing.assert_array_equal(obs[:, [0, 1, 3, 4]], 0.0)
            np.testing.assert_allclose(obs[:, 2], 0.125)
            # no frames, no recognition (r_k = 0), but r_v of the true image: paid for keeping it in view
            true = info["true_obs"]
            np.testing.assert_allclose(reward, -0.1 * np.hypot(true[:, 0], true[:, 1]), rtol=1e-5, atol=1e-7)
            assert (reward > -0.01).all()
            assert (true[:, 4] == 1).all()  # what a privileged critic may see
            assert not info["tracked"].any() and (info["p"] == 0).all()
        else:
            assert (obs[:, 4] == 1).all()
            np.testing.assert_array_equal(info["true_obs"], obs)


def test_random_loss_windows_are_drawn_per_episode():
    sc = Scenario(random_loss_windows=2, random_loss_prob=0.5, random_loss_start=(10, 20), random_loss_steps=(3, 6))
    env = WorldModel(400, CFG, sc, srm=constant_p(0.5))
    env.reset(seed=0)
    assert env.loss_start.shape == (400, 3)
    assert (env.loss_start[:, 0] == -1).all()  # no fixed window in this scenario
    start, end = env.loss_start[:, 1:], env.loss_end[:, 1:]
    used = start >= 0
    assert 0.4 < used.mean() < 0.6
    assert start[used].min() >= 10 and start[used].max() <= 20
    length = (end - start)[used]
    assert length.min() >= 3 and length.max() <= 6
    assert len(set(start[used].tolist())) > 5
    # the observation is withheld exactly inside the windows
    for step in range(1, 30):
        obs, *_, info = env.step(hold(400))
        inside = ((step >= start) & (step < end)).any(axis=1)
        np.testing.assert_array_equal(info["lost"], inside)
        assert (obs[inside, 4] == 0).all()


def test_losing_the_target_terminates_and_resets_in_the_same_step():
    env = WorldModel(2, CFG, quiet_scenario(), srm=constant_p(0.1))
    env.reset(seed=0)
    slew = hold(2)
    slew[:, 1] = 4  # yaw +2 every step: 2° per step at 50x, out of the ±10° view within a few steps
    r_sum, terminated_at = 0.0, None
    for step in range(1, 100):
        obs, reward, terminated, truncated, info = env.step(slew)
        assert not truncated.any()
        r_sum += reward[0]
        if terminated.any():
            terminated_at = step
            break
    assert terminated_at is not None and terminated.all()
    # Σr over the last 50 steps fell below -3: at -0.1 per lost step that is 30+ steps without the target
    assert CFG.reward.terminate_below > r_sum - 0.1
    assert 30 <= terminated_at <= 50
    np.testing.assert_array_equal(info["final_obs"][:, 4], 0.0)  # it ended lost ...
    np.testing.assert_allclose(obs[:, 2], 0.125)  # ... and the returned observation starts the next episode
    assert (obs[:, 4] == 1).all() and (info["step"] == 0).all()


def test_episodes_truncate_at_the_time_limit():
    cfg = CFG.with_overrides(time={"episode_steps": 20})
    env = WorldModel(3, cfg, quiet_scenario(), srm=constant_p(0.1))
    env.reset(seed=0)
    for step in range(1, 21):
        _obs, _reward, terminated, truncated, info = env.step(hold(3))
        assert truncated.all() == (step == 20)
        assert not terminated.any()
    assert (info["step"] == 0).all()
    assert info["final_obs"].shape == (3, 5)


def test_evaluation_without_early_termination_flies_to_the_time_limit():
    env = WorldModel(2, CFG, quiet_scenario(), srm=constant_p(0.1), early_termination=False)
    env.reset(seed=0)
    slew = hold(2)
    slew[:, 1] = 4
    for _ in range(120):
        _, _, terminated, truncated, info = env.step(slew)
        assert not terminated.any() and not truncated.any()
    assert not info["visible"].any()


def test_same_seed_same_trajectory_other_seed_other():
    def run(seed: int) -> tuple[np.ndarray, np.ndarray]:
        env = WorldModel(24, CFG, training_scenario(), srm=constant_p(0.2), seed=seed)
        obs, _ = env.reset()
        rng = np.random.default_rng(7)
        out, rewards = [obs], []
        for _ in range(80):
            obs, reward, *_ = env.step(rng.integers(0, 5, (24, 4)))
            out.append(obs)
            rewards.append(reward)
        return np.stack(out), np.stack(rewards)

    a, b, c = run(11), run(11), run(12)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert not np.array_equal(a[0], c[0])


def test_reset_with_a_seed_restarts_the_same_episodes():
    env = WorldModel(5, CFG, training_scenario(), srm=constant_p(0.2))
    first, _ = env.reset(seed=4)
    env.step(hold(5))
    again, _ = env.reset(seed=4)
    np.testing.assert_array_equal(first, again)


def test_every_scenario_gets_its_share():
    env = WorldModel(120, CFG, training_scenario(), srm=constant_p(0.2))
    pairs = list(zip(env.motion, env.disturbance))
    assert len(set(pairs)) == 12
    assert all(pairs.count(pair) == 10 for pair in set(pairs))


def test_clockwise_orbits_are_mirror_images():
    sc = Scenario(motions=("rectilinear",), clockwise_fraction=1.0, uav_speed_mps=(50.0, 50.0))
    cw = WorldModel(4, CFG, sc, srm=constant_p(0.2), seed=0)
    ccw = WorldModel(
        4,
        CFG,
        Scenario(motions=("rectilinear",), clockwise_fraction=0.0, uav_speed_mps=(50.0, 50.0)),
        srm=constant_p(0.2),
        seed=0,
    )
    for env, sign in ((cw, -1.0), (ccw, 1.0)):
        env.reset()
        rel0 = env.uav_pos[:, :2] - env.target_pos[:, :2]
        for _ in range(30):
            env.step(hold(4))
        rel1 = env.uav_pos[:, :2] - env.target_pos[:, :2]
        # (north, east) cross product: seen from above, clockwise (north → east) is positive
        turn = rel0[:, 0] * rel1[:, 1] - rel0[:, 1] * rel1[:, 0]
        assert (np.sign(turn) == -sign).all()
        radius = np.linalg.norm(rel1, axis=-1)
        np.testing.assert_allclose(radius, CFG.uav.standoff_radius_m, rtol=0.05)
        # a clockwise UAV banks right (roll > 0), an anticlockwise one left
        assert (np.sign(env.uav_att[:, 0]) == -sign).all()


def test_interior_function_moves_the_gimbal_by_the_papers_increment():
    env = WorldModel(2, CFG, quiet_scenario(), srm=constant_p(0.2))
    env.reset(seed=0)
    before = env.gimbal.copy()
    action = np.array([[4, 0, 2, 4], [1, 3, 2, 0]])
    env.step(action)
    np.testing.assert_allclose(env.gimbal, apply_action(before, action, CFG))
    np.testing.assert_allclose(env.gimbal[0] - before[0], [2.0, -2.0, 0.0, 10.0])


def test_reference_geometry_gives_the_same_observations():
    runs = []
    for geometry in ("fast", "reference"):
        env = WorldModel(12, CFG, training_scenario(), srm=constant_p(0.2), seed=9, geometry=geometry)
        obs, _ = env.reset()
        rng = np.random.default_rng(1)
        for _ in range(20):
            obs, *_ = env.step(rng.integers(1, 4, (12, 4)))
        runs.append(obs)
    np.testing.assert_allclose(runs[0], runs[1], atol=1e-4)


def test_evaluation_scenario_validates_names():
    with pytest.raises(ValueError, match="motion"):
        evaluation_scenario("zigzag")
    with pytest.raises(ValueError, match="disturbance"):
        evaluation_scenario("random", "storm")


# -- the camera's tracker ----------------------------------------------------------------------------------------
def follow(env: WorldModel, info: dict) -> np.ndarray:
    """A controller that keeps the true target centred (the test's, not the policy's: it reads the truth)."""
    true = info["true_obs"]
    action = hold(env.num_envs)
    action[:, 1] = np.where(true[:, 0] > 0.01, 3, np.where(true[:, 0] < -0.01, 1, HOLD))
    action[:, 0] = np.where(true[:, 1] > 0.01, 1, np.where(true[:, 1] < -0.01, 3, HOLD))
    return action


def target_length_px(env: WorldModel) -> np.ndarray:
    cam_pos = env._camera_pos(slice(None))
    return (
        CFG.target.length_m * env._focal_per_zoom * env.gimbal[:, 3] / np.linalg.norm(env.target_pos - cam_pos, axis=1)
    )


def gate_margin_px(env: WorldModel, info: dict) -> np.ndarray:
    """The true centroid's distance inside the gate the tracker read (negative outside; NaN: no gate)."""
    x = info["true_obs"][:, 0] * CAM.image_width_px + CAM.image_width_px / 2
    y = info["true_obs"][:, 1] * CAM.image_height_px + CAM.image_height_px / 2
    g = env.reports.gate
    margin = np.minimum(np.minimum(x - g[:, 0], g[:, 2] - x), np.minimum(y - g[:, 1], g[:, 3] - y))
    return np.where(env.reports.gate_valid, margin, np.nan)


def test_the_observation_is_the_trackers_report_and_visible_stays_the_truth():
    blind = WorldModel(4, CFG, quiet_scenario(), srm=constant_p(0.4), detection=known_outcomes(0.0), seed=2)
    obs, info = blind.reset()
    for _ in range(5):
        assert info["visible"].all() and not info["tracked"].any() and not info["reported"].any()
        assert (obs[:, [0, 1, 3, 4]] == 0).all() and (info["p"] == 0).all()
        obs, reward, *_, info = blind.step(hold(4))
        # no recognition without the tracker's blob (r_k = 0); r_v of the true image
        np.testing.assert_allclose(reward, -0.1 * np.hypot(*info["true_obs"][:, :2].T), rtol=1e-5, atol=1e-7)
    sure = WorldModel(4, CFG, quiet_scenario(), srm=constant_p(0.4), detection=known_outcomes(1.0), seed=2)
    obs, info = sure.reset()
    for _ in range(5):
        assert info["tracked"].all() and (obs[:, 4] == 1).all()
        np.testing.assert_allclose(obs[:, :4], info["true_obs"][:, :4], atol=1e-6)  # the exact report: the truth
        np.testing.assert_allclose(info["p"], 0.4)
        assert (info["tracker_state"] == TrackerState.TRACKING).all()
        obs, reward, *_, info = sure.step(follow(sure, info))


def test_detections_are_drawn_from_the_model_and_something_else_is_reported_but_not_tracked():
    env = WorldModel(3000, CFG, quiet_scenario(), detection=known_outcomes(0.5, 0.3), seed=3)
    _, info = env.reset()
    other = info["reported"] & ~info["tracked"]
    assert abs(info["tracked"].mean() - 0.5) < 0.04 and abs(other.mean() - 0.3) < 0.04
    assert env.reports.holds_other[other].all() and not env.reports.holds_other[info["tracked"]].any()


def _off_belief_through_a_loss(search_centre: str) -> WorldModel:
    # The camera keeps the target centred through a 20-step loss; at step 10 the tracker's belief is moved 2.8° off
    # (142 px at 50x; its line-of-sight rate stays right).
    env = WorldModel(
        6,
        CFG,
        quiet_scenario(loss_start=10, loss_steps=20),
        detection=known_outcomes(1.0),
        early_termination=False,
        seed=4,
    )
    # only the search's rule changes: nothing the tracker model derived from its settings when it was built reads it
    env.tracker.cfg = dataclasses.replace(env.tracker.cfg, search_centre=search_centre)
    return env


def test_a_search_at_the_image_centre_finds_the_target_the_camera_kept_centred_when_the_video_returns():
    env = _off_belief_through_a_loss("boresight")
    _, info = env.reset()
    for step in range(1, 31):
        if step == 10:
            env.tracker.yaw += 2.8
        _, _, _, _, info = env.step(follow(env, info))
    assert info["visible"].all() and info["tracked"].all()  # step 30: the first frame back


@pytest.mark.parametrize("search_centre", ["alternate", "prediction"])
def test_a_search_that_alternates_finds_the_target_the_camera_kept_centred_within_two_frames_of_the_video(
    search_centre,
):
    # the belief 5° off (250 px at 50x): far outside the prediction's gate when the video returns
    env = _off_belief_through_a_loss(search_centre)
    _, info = env.reset()
    found = np.zeros(env.num_envs, dtype=bool)
    for step in range(1, 32):
        if step == 10:
            env.tracker.yaw += 5.0
        _, _, _, _, info = env.step(follow(env, info))
        if step >= 30:  # the video is back: the first frame at one of the two centres, the second at the other
            found |= info["tracked"]
    assert found.all() if search_centre == "alternate" else not found.any()


def test_after_a_loss_that_ends_outside_the_gate_the_target_is_reported_only_once_it_is_back_inside():
    # A search around the tracker's prediction (the default): when the video returns the target is in the image but
    # outside the gate, which grows while the track searches.
    env = _off_belief_through_a_loss("prediction")
    _, info = env.reset()
    outside_in_view = reported_after = 0
    for step in range(1, 80):
        if step == 10:  # the track's belief moves off the target (its line-of-sight rate stays right)
            env.tracker.yaw += 2.8
        _, _, _, _, info = env.step(follow(env, info))
        if step < 30:
            continue
        margin, length = gate_margin_px(env, info), target_length_px(env)
        assert info["visible"].all()
        far_outside = ~(margin > -0.5 * length)  # no gate, or the centroid over half a length outside it
        assert not info["reported"][far_outside].any(), step
        np.testing.assert_array_equal(info["tracked"][margin > 0], True)
        outside_in_view += int((far_outside & info["visible"]).sum())
        reported_after += int(info["reported"].sum())
    assert outside_in_view > 0 and reported_after > 0
    assert info["tracked"].all()  # found again by the search


def test_the_gate_is_the_trackers_own_moving_the_target_during_a_loss_does_not_move_it():
    envs = [
        WorldModel(
            4,
            CFG,
            quiet_scenario(loss_start=5, loss_steps=10),
            detection=known_outcomes(1.0),
            early_termination=False,
            seed=5,
        )
        for _ in range(2)
    ]
    infos = [env.reset()[1] for env in envs]
    for step in range(1, 16):
        if step == 8:  # the truth changes in one of them while the tracker has no video
            vehicles = envs[1]._groups[0][1]
            vehicles.pos[:, 1] += 40.0
        infos = [env.step(hold(4))[4] for env in envs]
    # the first frame after the loss: the same gates, read where each tracker predicted; the truth differs
    np.testing.assert_array_equal(envs[0].reports.gate, envs[1].reports.gate)
    assert envs[0].reports.gate_valid.all()
    assert not np.allclose(infos[0]["true_obs"][:, 0], infos[1]["true_obs"][:, 0])


def test_a_track_on_something_else_keeps_it_while_it_is_in_the_gate_and_found_again():
    env = WorldModel(100, CFG, quiet_scenario(), detection=known_outcomes(0.0, 1.0), early_termination=False, seed=6)
    _, info = env.reset()
    assert info["reported"].all() and not info["tracked"].any()  # the designation box held something else
    assert env.reports.holds_other.all()
    # found again each frame, the other object keeps the track although the vehicle would be found
    env.reports.detection = known_outcomes(0.9, 0.0, holds=True)
    for _ in range(6):
        _, _, _, _, info = env.step(hold(100))
        assert info["reported"].mean() > 0.9 and info["tracked"].mean() < 0.1
    # not found again, the vehicle takes the track back where it is in the gate
    env.reports.detection = known_outcomes(0.9, 0.0, holds=False)
    for _ in range(6):
        _, _, _, _, info = env.step(hold(100))
    assert info["tracked"].mean() > 0.5 and not env.reports.holds_other[info["tracked"]].any()


# -- layouts of setpoints --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("loss", [(-1, 0), (30, 20)])
def test_a_residual_policy_at_zero_flies_the_kalman_pid_of_the_onboard_loop(loss):
    # kurl_plus's layout with every residual at its middle level, against the Kalman-PID run in the onboard
    # controller's own loop on the same world (the evaluation's FirmwareDriver): the same frames, step for step
    from kurl_msgs.layout import KALMAN_RESIDUAL
    from policy_export.evaluation.world_model_backend import FirmwareDriver, PlantGimbal
    from policy_export.rollout import InfoRecorder, fly

    n, steps = 6, 90
    scenario = evaluation_scenario("random", "both", *loss)
    detection = known_outcomes(0.95, 0.01)  # misses and the odd capture: the tracker states all occur

    def run(layout, act_of):
        correction = PlantGimbal(n, CFG) if layout is None else None
        env = WorldModel(
            n,
            CFG,
            scenario,
            srm=constant_p(0.5),
            correction=correction,
            detection=detection,
            early_termination=False,
            seed=11,
            **({} if layout is None else {"layout": layout}),
        )
        truth = InfoRecorder(("tracked", "cle_px", "zoom", "tracker_state"), steps, n)
        fly(env, act_of(env, correction), steps, truth)
        return truth.arrays

    residual = run(KALMAN_RESIDUAL, lambda env, _: lambda obs, info, step: np.tile(KALMAN_RESIDUAL.hold_index, (n, 1)))
    firmware = run(None, lambda env, plant: FirmwareDriver("kalman", CFG, env, plant))
    # the onboard loop reads the states through the wire's float32 fields: the same decisions, to a hundredth of a pixel
    for key in ("tracked", "tracker_state"):
        np.testing.assert_array_equal(residual[key], firmware[key], err_msg=key)
    np.testing.assert_allclose(residual["cle_px"], firmware["cle_px"], atol=0.02)
    np.testing.assert_allclose(residual["zoom"], firmware["zoom"], rtol=1e-4)
    assert residual["tracked"].mean() > 0.5 and np.median(residual["zoom"][-1]) > 100  # it tracked and zoomed in


def test_the_small_products_round_each_row_as_in_any_batch_of_two_or_more_to_a_unit_in_the_last_place():
    # the world model evaluates the SRM on the tracked rows and the report model's box where a gate is read
    # (policy_export.camera_report.product_rows): each row must come out as it would in the whole batch
    import torch

    from policy_export.camera_report import product_rows
    from policy_export.detection import AREA_TERMS, ReportModel
    from policy_export.srm import SrmNumpy, StateRecognitionModel, srm_features

    torch.manual_seed(0)
    srm = SrmNumpy.from_torch(StateRecognitionModel().eval())
    rng = np.random.default_rng(0)
    n = 1500  # product_rows picks rows from SUBSET_MIN_ROWS on
    features = srm_features(rng.uniform(-1500, 1500, (n, 3)) * [1, 1, 0] + [0, 0, -300],
                            rng.uniform(-50, 50, (n, 3)) * [1, 1, 0], rng.uniform(-30, -5, n), rng.uniform(10, 400, n),
                            rng.random(n) < 0.9)  # fmt: skip
    report = ReportModel({"area_coef": np.zeros(AREA_TERMS), "area_sigma": [0.1, 0.2], "centroid_offset_m": [0.0, 0.0],
                          "centroid_sigma_m": [0.0, 0.0], "hold_coef": [0.0, 0.0],
                          "box_coef": rng.normal(0.0, 0.5, (2, 6))})  # fmt: skip
    length = rng.uniform(1.0, 60.0, n).astype(np.float32)
    binning = rng.choice(np.array([1.0, 2.0, 4.0, 8.0], np.float32), n)
    view = tuple(rng.normal(0.0, 1.0, n).astype(np.float32) for _ in range(3))
    p, box = srm(features).copy(), report.box(length, binning, view)
    for share in (0.0, 0.001, 0.3, 0.7):
        rows = product_rows(rng.random(n) < share)
        assert isinstance(rows, np.ndarray) and rows.size >= 2
        # bit for bit on some CPUs' OpenBLAS kernels (it is a runtime choice); on an AMD EPYC host one row in 449 came
        # out a unit in the last place apart (OpenBLAS 0.3.31 chose its Haswell kernel there)
        np.testing.assert_array_max_ulp(srm(features[rows]), p[rows], maxulp=2)
        np.testing.assert_array_max_ulp(
            report.box(length[rows], binning[rows], tuple(v[rows] for v in view)), box[rows], maxulp=2
        )


def test_the_detection_model_sees_the_ground_under_the_vehicle_as_the_simulator_renders_it():
    # The world model's frames read the same ground texture as the simulator's: the contrast input of each frame is
    # the ground's albedo at the vehicle's true position over the vehicle's own.
    from policy_export.detection import FEATURE_NAMES, VEHICLE_ALBEDO
    from sim_bridge.render import ground_albedo

    detection = known_outcomes(1.0)
    seen: list[np.ndarray] = []
    outcome_probabilities = detection.outcome_probabilities

    def spy(features: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        seen.append(features.copy())
        return outcome_probabilities(features)

    detection.outcome_probabilities = spy
    env = WorldModel(8, CFG, quiet_scenario(), srm=constant_p(0.4), detection=detection, seed=5)
    env.reset()
    for _ in range(3):
        seen.clear()
        env.step(hold(8))
        expected = np.log(ground_albedo(env.target_pos[:, 0], env.target_pos[:, 1]) / VEHICLE_ALBEDO)
        np.testing.assert_allclose(seen[-1][:, FEATURE_NAMES.index("ln_contrast")], expected, rtol=1e-5, atol=1e-6)
    assert np.ptp(expected) > 0.0  # the vehicles drive over different ground
