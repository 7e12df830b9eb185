"""N in-process full simulators (sim_bridge.env.TrackingEnv) as one batched environment.

The interface is the world model's (policy_export.world_model.WorldModel), which PPO trains on: one `step(actions
[N, 4])`, same-step automatic resets with "final_obs" in the info where episodes ended. `just eval` trains PPO on
it to compare how fast training runs in the world model and in the full simulator.
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from kurl_msgs.config import DISTURBANCES, MOTIONS, KurlConfig
from kurl_msgs.layout import OBS_DIM
from sim_bridge.env import TrackingEnv


class SimulatorVecEnv:
    """Environment i flies the i-th (motion, disturbance) pair, round-robin; each reset draws its seed from one
    generator, so a seeded run is reproducible."""

    def __init__(
        self, num_envs: int, cfg: KurlConfig, use_srm_reward: bool = True, work_dir: Path | None = None, seed: int = 0
    ) -> None:
        self.num_envs = num_envs
        combos = [(m, d) for m in MOTIONS for d in DISTURBANCES]
        self._tmp = tempfile.TemporaryDirectory(prefix="kurl-vecenv-", dir=work_dir)
        self.envs = [
            TrackingEnv(cfg.with_overrides(target={"motion": m, "disturbance": d}), use_srm_reward=use_srm_reward,
                        output_dir=self._tmp.name)
            for m, d in (combos[i % len(combos)] for i in range(num_envs))
        ]  # fmt: skip
        self._rng = np.random.default_rng(seed)

    def _seed(self) -> int:
        return int(self._rng.integers(2**31))

    def _reset_env(self, env: TrackingEnv) -> tuple[np.ndarray, dict[str, Any]]:
        obs, info = env.reset(seed=self._seed())
        # p̄ of the first frame; the simulator would run the recognizer on it at the first step anyway (cached there)
        info["p"] = env.sim.recognize()
        return obs, info

    def reset(self, *, seed: int | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        results = [self._reset_env(env) for env in self.envs]
        return np.stack([obs for obs, _ in results]), self._stack([info for _, info in results])

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        n = self.num_envs
        obs, reward = np.zeros((n, OBS_DIM), np.float32), np.zeros(n)
        terminated, truncated = np.zeros(n, bool), np.zeros(n, bool)
        final_obs = np.zeros((n, OBS_DIM), np.float32)
        infos = []
        for i, env in enumerate(self.envs):
            o, r, term, trunc, info = env.step(actions[i])
            reward[i], terminated[i], truncated[i] = r, term, trunc
            final_obs[i] = o
            if term or trunc:
                o, info = self._reset_env(env)
            obs[i] = o
            infos.append(info)
        info = self._stack(infos)
        done = terminated | truncated
        if done.any():
            info["final_obs"], info["_final_obs"] = final_obs, done
        return obs, reward, terminated, truncated, info

    @staticmethod
    def _stack(infos: list[dict[str, Any]]) -> dict[str, Any]:
        return {key: np.array([float(i[key]) for i in infos]) for key in ("p", "visible", "cle_px", "zoom")}

    def close(self) -> None:
        self._tmp.cleanup()
