"""policy_export.onboard_env: the full simulator as PPO's batched environment flies exactly what the onboard controller
flies and pays the paper's reward."""

from __future__ import annotations

import numpy as np
import pytest

from firmware_sim.controllers import KalmanController
from kurl_msgs.config import LossConfig, load_config
from kurl_msgs.layout import KALMAN_RESIDUAL, PAPER, clamp_gimbal_of_one, tracking_reward
from policy_export.onboard_env import OnboardVecEnv
from sim_bridge.simulator import Simulator

SEED = 4_900_000
COMBOS = [("random", "uav"), ("s_curve", "none")]
LOSSES = [LossConfig(), LossConfig(start_step=10, steps=8)]


@pytest.fixture(scope="module")
def cfg():
    return load_config().with_overrides(time={"episode_steps": 30})


def kalman_reference(cfg, steps: int) -> list[list[np.ndarray]]:
    """The onboard Kalman-PID flown on the simulator directly (the probe's loop): gimbal states per env and step."""
    runs = []
    for i, ((motion, disturbance), loss) in enumerate(zip(COMBOS, LOSSES)):
        sim = Simulator(cfg.with_overrides(target={"motion": motion, "disturbance": disturbance}))
        sim.reset(seed=SEED + i, episode=i, loss=loss)
        sim.recognize()
        controller = KalmanController(cfg)
        controller.reset(sim.camera_state(), sim.uav_state())
        states = [sim.truth.gimbal_state.copy()]
        for _ in range(steps):
            setpoint = controller.step(sim.camera_state(), sim.uav_state()).setpoint
            sim.step(np.array(clamp_gimbal_of_one(*setpoint.tolist(), cfg.gimbal, cfg.camera)))
            sim.recognize()
            states.append(sim.truth.gimbal_state.copy())
        runs.append(states)
    return runs


def test_the_holding_residual_flies_the_onboard_kalman_pid_and_earns_the_papers_reward(cfg):
    env = OnboardVecEnv(2, cfg, KALMAN_RESIDUAL, seed=SEED, combos=COMBOS, losses=LOSSES)
    try:
        obs, info = env.reset()
        assert obs.shape == (2, KALMAN_RESIDUAL.obs_dim) and info["true_obs"].shape == obs.shape
        hold = np.tile(KALMAN_RESIDUAL.hold_index, (2, 1))
        states = [[sim.truth.gimbal_state.copy()] for sim in env.sims]
        lost_seen = False
        for _ in range(cfg.time.episode_steps - 1):
            obs, reward, terminated, truncated, info = env.step(hold)
            assert not terminated.any() and not truncated.any()
            for i, sim in enumerate(env.sims):
                states[i].append(sim.truth.gimbal_state.copy())
            want = tracking_reward(info["true_obs"][:, :5].astype(np.float64), info["p"], cfg.reward.m, cfg.reward.n)
            np.testing.assert_allclose(reward, want, rtol=1e-6, atol=1e-7)
            lost_seen |= bool(info["lost"][1])
            assert info["lost"][0] == 0.0
        assert lost_seen  # the second environment's fixed loss window came
        reference = kalman_reference(cfg, cfg.time.episode_steps - 1)
        for got, want in zip(states, reference):
            np.testing.assert_array_equal(np.array(got), np.array(want))
        # the time limit: every episode ends, the final observation is kept and the next episode starts
        obs, reward, terminated, truncated, info = env.step(hold)
        assert truncated.all() and info["_final_obs"].all() and info["final_obs"].shape == obs.shape
        assert all(sim.truth.step == 0 for sim in env.sims) and env._episodes == 4
    finally:
        env.close()


def test_random_loss_windows_and_the_measured_layout(cfg):
    env = OnboardVecEnv(3, cfg, PAPER, seed=SEED, loss_prob=1.0)
    try:
        env.reset()
        assert all(sim.loss.enabled for sim in env.sims)
        assert env.step(np.full((3, PAPER.heads), 2))[0].shape == (3, PAPER.obs_dim)
    finally:
        env.close()
