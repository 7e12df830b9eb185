"""The batched world model: its closed-form camera against kurl_msgs.geometry, observation and reward against
hand-computed cases, signal loss, termination, truncation and auto-reset, determinism, the orbit's mirror."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest

from kurl_msgs.config import load_config
from kurl_msgs.layout import ACTION_HEADS, apply_action
from policy_export.world_model import (
    Scenario,
    WorldModel,
    evaluation_scenario,
    training_scenario,
)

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
    obs, reward, *_ , info = env.step(hold(4))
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
            assert (reward > 0).all()  # paid for keeping it in view during the loss
            assert (info["true_obs"][:, 4] == 1).all()  # what a privileged critic may see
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
    ccw = WorldModel(4, CFG, Scenario(motions=("rectilinear",), clockwise_fraction=0.0, uav_speed_mps=(50.0, 50.0)),
                     srm=constant_p(0.2), seed=0)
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
