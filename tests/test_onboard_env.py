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


def test_loss_lengths_by_hand():
    from policy_export.loss_events import loss_events, loss_lengths

    t, c, s = 1, 2, 3  # TRACKING, COASTING, SEARCHING
    states = np.array([[t, t], [c, t], [c, c], [t, s], [t, s], [c, s]])  # frames x episodes
    # episode 0: lost at frame 1 for 2 frames, at frame 5 until the end (1); episode 1: lost at frame 2 to the end (4)
    assert loss_lengths(states) == [2, 1, 4]
    assert loss_lengths(np.full((5, 3), t)) == [] and loss_lengths(np.full((4, 1), c)) == []  # never tracked: no event
    tracked = states == t
    events = loss_events("simulator", "random", "uav", states, tracked)
    assert events.frames == 12 and events.episodes == 2
    assert events.events_per_1000_frames == pytest.approx(3000 / 12) and events.mean_length == pytest.approx(7 / 3)
    assert events.long_per_1000_frames == 0.0 and events.lost_frames_percent == pytest.approx(100 * 7 / 12)


def test_loss_events_in_both_backends(cfg):
    from policy_export.loss_events import compare_loss_events
    from tests.detection_fixtures import known_outcomes

    rows = compare_loss_events(cfg, None, known_outcomes(0.9), (("random", "uav"),), simulator_episodes=1,
                               world_model_episodes=8)  # fmt: skip
    assert [r.backend for r in rows] == ["simulator", "world model"]
    assert rows[0].frames == cfg.time.episode_steps - 1 and rows[1].frames == 8 * (cfg.time.episode_steps - 1)
    # the world model's tracker misses a tenth of the frames it could see: it loses the target, and regains it
    assert rows[1].events_per_1000_frames > 0 and 0 < rows[1].lost_frames_percent < 100


def test_closed_loop_calibration_scores_the_detection_model_on_the_simulators_frames(cfg):
    from policy_export.detection_check import closed_loop_calibration
    from tests.detection_fixtures import known_outcomes

    rows = closed_loop_calibration(cfg, known_outcomes(0.9), episodes=1, seed=SEED, scenarios=(("random", "none"),))
    (row,) = rows
    assert (row.motion, row.disturbance) == ("random", "none")
    assert 0 < row.frames <= cfg.time.episode_steps - 1 and sum(b[2] for b in row.bins) == row.frames
    # every gate the tracker reads holds the vehicle on this short, steady episode: the model's 0.9 on every frame,
    # against the real tracker's (nearly) sure reports
    assert row.bins[0][:2] == (0.8, 0.95) and row.predicted == pytest.approx(0.9, abs=1e-6)
    assert row.observed > 0.9
