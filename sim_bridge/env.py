"""A gymnasium environment over the full simulator, in-process (no Zenoh), with the paper's spaces.

Used by the evaluation and by the benchmark that measures how much faster the world model is. The reward is the
paper's, with p taken from the image-based recognizer on the rendered frame (the world model's SRM approximates it).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from kurl_msgs.config import KurlConfig, load_config
from kurl_msgs.layout import ACTION_HEADS, ACTION_LEVELS, OBS_DIM, apply_action, make_observation, tracking_reward
from sim_bridge.simulator import Simulator, Truth


def observation(sim: Simulator) -> np.ndarray:
    """The policy's observation [5] from what the camera reports (zeros for the target during a loss)."""
    state = sim.camera_state()
    offset = np.array([[state.target_x_px, state.target_y_px]])
    return make_observation(
        offset, np.array([state.target_area_px]), np.array([state.target_valid]), np.array([state.zoom]), sim.cfg.camera
    )[0]


class TrackingEnv(gym.Env):
    """Full-simulator tracking episode: JSBSim UAV, ground vehicle, gimbal plant, rendered-frame recognizer."""

    metadata = {"render_modes": []}

    def __init__(
        self,
        cfg: KurlConfig | None = None,
        use_srm_reward: bool = True,
        output_dir: str | Path | None = None,
        wind_kt: float = 0.0,
    ) -> None:
        self.cfg = cfg or load_config()
        self.sim = Simulator(self.cfg, output_dir=output_dir, wind_kt=wind_kt)
        self.m = self.cfg.reward.m if use_srm_reward else 0.0
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(OBS_DIM,), dtype=np.float32)
        self.action_space = gym.spaces.MultiDiscrete([ACTION_LEVELS] * ACTION_HEADS)
        self._rewards: list[float] = []
        self._episode = -1

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self._episode += 1
        truth = self.sim.reset(
            seed=int(self.np_random.integers(2**31)) if seed is None else seed, episode=self._episode
        )
        self._rewards = []
        return observation(self.sim), self._info(truth)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        measured = self.sim.truth.gimbal_state[None]
        setpoint = apply_action(measured, np.asarray(action, dtype=np.int64).reshape(1, ACTION_HEADS), self.cfg)[0]
        self.sim.step(setpoint)
        self.sim.recognize()  # the reward needs p̄ of the new frame
        truth = self.sim.truth
        obs = observation(self.sim)
        p = np.array([truth.recognition_prob if obs[4] > 0.5 else 0.0])
        reward = float(tracking_reward(obs[None], p, self.m, self.cfg.reward.n)[0])
        self._rewards.append(reward)
        window = self.cfg.reward.terminate_window
        terminated = len(self._rewards) >= window and sum(self._rewards[-window:]) < self.cfg.reward.terminate_below
        truncated = truth.step >= self.cfg.time.episode_steps
        return obs, reward, terminated, truncated, self._info(truth)

    @staticmethod
    def _info(truth: Truth) -> dict:
        return {
            "p": truth.recognition_prob,
            "visible": truth.in_image,
            "tracked": truth.tracked,
            "cle_px": truth.cle_px,
            "zoom": float(truth.gimbal_state[3]),
            "step": truth.step,
        }
