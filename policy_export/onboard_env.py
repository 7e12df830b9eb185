"""N in-process full simulators, each seen as the onboard controller sees it: PPO's batched environment
(policy_export.ppo.BatchedEnv) in the simulator, for any policy layout, to train or fine-tune a policy on exactly the
inputs it is flown with. sim_bridge.vec_env is the same for the paper's layout only (a gymnasium env per simulator);
docs/experiments/simulator_fine_tune.py fine-tunes kurl_plus here.

Why it exists: the world model is where a policy learns (a thousand times faster), but what it cannot reproduce it
cannot teach: more zoom while the tracker holds the target pays in the simulator under vibration and not in the world
model (docs/experiments/zoom_residual_probe.py, docs/experiments/loss_events_probe.py).

Every environment runs sim_bridge.simulator.Simulator (JSBSim, gimbal plant, rendered frames, the camera's tracker,
the recognizer) and the onboard controller's own view of it (firmware_sim.controllers.policy_view: the Kalman-PID
prior, the layout's observation, the action's setpoint; then the onboard loop's safety clamp), so the policy is
trained on exactly the inputs it is flown with. Nothing the policy observes comes from the truth; the reward and the
critic's privileged inputs do (as in the world model, policy_export.world_model):
  * reward: the paper's r = m·r_k + n·r_v, r_k = p̄ on the tracker's window while its report is the vehicle (the
    simulator's recorded p), r_v on the true image;
  * info["true_obs"]: the layout's observation with the true image in place of the tracker's report, and
    info["lost"]: the signal-loss window (for the privileged critic).
Episodes run to the time limit (no early termination). Environment i flies the i-th (motion, disturbance) pair,
round-robin (`combos`: the pairs; default every one); each episode draws a signal-loss window with probability
`loss_prob` (start and length uniform in LOSS_START and LOSS_STEPS: the evaluation's 20- and 60-step losses and
shorter ones), or environment i always has `losses[i]`. Episode seeds count up from
`seed`, which the caller keeps apart from every evaluation seed.
"""

from __future__ import annotations

import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from firmware_sim.controllers.kalman import KalmanController
from firmware_sim.controllers.policy_view import PolicyFrame, PolicyView
from kurl_msgs.config import DISTURBANCES, MOTIONS, KurlConfig, LossConfig
from kurl_msgs.layout import KALMAN_RESIDUAL, PolicyLayout, clamp_gimbal_of_one, tracking_reward
from sim_bridge.simulator import Simulator

LOSS_START = (40, 300)  # steps, uniform (inclusive)
LOSS_STEPS = (5, 60)
INFO_KEYS = ("p", "visible", "tracked", "cle_px", "zoom", "lost")


class OnboardVecEnv:
    """The world model's batched, same-step auto-resetting interface (policy_export.ppo.BatchedEnv) over N full
    simulators flown through a layout's onboard view."""

    def __init__(
        self,
        num_envs: int,
        cfg: KurlConfig,
        layout: PolicyLayout,
        *,
        use_srm_reward: bool = True,
        seed: int = 0,
        loss_prob: float = 0.6,
        combos: list[tuple[str, str]] | None = None,
        losses: list[LossConfig] | None = None,
        work_dir: Path | None = None,
    ) -> None:
        self.num_envs, self.cfg, self.layout = num_envs, cfg, layout
        self.single_action_space = gym.spaces.MultiDiscrete([layout.n_levels] * layout.heads)
        combos = combos or [(m, d) for m in MOTIONS for d in DISTURBANCES]
        self._tmp = tempfile.TemporaryDirectory(prefix="kurl-onboard-env-", dir=work_dir)
        self.sims = [Simulator(cfg.with_overrides(target={"motion": m, "disturbance": d}), output_dir=self._tmp.name)
                     for m, d in (combos[i % len(combos)] for i in range(num_envs))]  # fmt: skip
        self.views = [PolicyView(cfg, layout, KalmanController(cfg)) for _ in range(num_envs)]
        self.frames: list[PolicyFrame | None] = [None] * num_envs
        self._m = cfg.reward.m if use_srm_reward else 0.0
        self._n = cfg.reward.n
        self.loss_prob = loss_prob
        self.losses = losses  # a fixed signal-loss window per environment (evaluation), instead of random ones
        self._seed = seed
        self._episodes = 0
        self._rng = np.random.default_rng(seed)

    # -- one environment -----------------------------------------------------------------------------------------
    def _start(self, i: int) -> tuple[tuple[float, ...], tuple[float, ...], dict[str, float]]:
        """A new episode in environment i: (observation, true observation, info)."""
        loss = LossConfig()
        if self.losses is not None:
            loss = self.losses[i]
        elif self._rng.random() < self.loss_prob:
            loss = LossConfig(
                int(self._rng.integers(LOSS_START[0], LOSS_START[1] + 1)),
                int(self._rng.integers(LOSS_STEPS[0], LOSS_STEPS[1] + 1)),
            )
        sim = self.sims[i]
        sim.reset(seed=self._seed + self._episodes, episode=self._episodes, loss=loss)
        self._episodes += 1
        sim.recognize()  # p̄ of the first frame (the simulator runs it at the first step anyway)
        camera_state, uav_state = sim.camera_state(), sim.uav_state()
        self.views[i].reset(camera_state, uav_state)
        return self._see(i)

    def _see(self, i: int) -> tuple[tuple[float, ...], tuple[float, ...], dict[str, float]]:
        sim, view = self.sims[i], self.views[i]
        camera_state = sim.camera_state()
        frame = view.see(camera_state, sim.uav_state())
        self.frames[i] = frame
        t = sim.truth
        assert t is not None and t.recognition_prob is not None
        x, y = t.offset_px.tolist()
        true_obs = view.observation_row(camera_state, frame.gimbal, frame.prior_setpoint,
                                        report=(x, y, float(t.area_px), bool(t.in_image)))  # fmt: skip
        info = {"p": t.recognition_prob, "visible": float(t.in_image), "tracked": float(t.tracked),
                "cle_px": t.cle_px, "zoom": float(t.gimbal_state[3]), "lost": float(t.signal_lost)}  # fmt: skip
        return frame.observation, true_obs, info

    # -- the batch -----------------------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        return self._stack([self._start(i) for i in range(self.num_envs)])

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """One control period of every environment with action indices [N, heads]."""
        cfg, n = self.cfg, self.num_envs
        truncated = np.zeros(n, dtype=bool)
        results, finals, scored = [], {}, []
        for i, (sim, view) in enumerate(zip(self.sims, self.views)):
            frame = self.frames[i]
            assert frame is not None
            pitch, yaw, roll, zoom = view.setpoint(tuple(int(a) for a in actions[i]), frame)
            sim.step(np.array(clamp_gimbal_of_one(pitch, yaw, roll, zoom, cfg.gimbal, cfg.camera)))
            sim.recognize()  # the reward needs p̄ of the new frame
            seen = self._see(i)
            scored.append(seen)
            if sim.truth is not None and sim.truth.step >= cfg.time.episode_steps:
                truncated[i] = True
                finals[i] = seen
                seen = self._start(i)
            results.append(seen)
        obs, info = self._stack(results)
        # the paper's reward on the true image's observation (its first five columns are the paper's s_t)
        true_obs = np.array([r[1] for r in scored])[:, :5]
        reward = tracking_reward(true_obs, np.array([r[2]["p"] for r in scored]), self._m, self._n)
        if finals:
            done = truncated
            final = self._stack([finals.get(i, results[i]) for i in range(n)])
            info.update(
                final_obs=final[0],
                _final_obs=done,
                final_true_obs=final[1]["true_obs"],
                **{f"final_{key}": final[1][key] for key in INFO_KEYS},
            )
        return obs, reward, np.zeros(n, dtype=bool), truncated, info

    def _stack(
        self, results: list[tuple[tuple[float, ...], tuple[float, ...], dict[str, float]]]
    ) -> tuple[np.ndarray, dict[str, Any]]:
        obs = np.array([r[0] for r in results], dtype=np.float32)
        info: dict[str, Any] = {key: np.array([r[2][key] for r in results]) for key in INFO_KEYS}
        info["true_obs"] = np.array([r[1] for r in results], dtype=np.float32)
        return obs, info

    def close(self) -> None:
        self._tmp.cleanup()


ZOOM_HEAD = KALMAN_RESIDUAL.action_axes.index("zoom")


def fly_onboard(
    cfg: KurlConfig,
    combos: list[tuple[str, str]],
    seed: int,
    record: Callable[[int, list[Simulator]], None],
    losses: list[LossConfig] | None = None,
    zoom_levels: np.ndarray | None = None,
) -> None:
    """The Kalman-PID (kurl_plus's layout with every head holding: the onboard controller bit for bit) flown for one
    episode in each of len(combos) simulators through policy_export.rollout.fly: episode e flies combos[e] with the
    signal loss losses[e] (default: none), episode seed seed + e; `zoom_levels` [episodes, steps] gives the zoom head's
    level of every step (default: holding). `record(step, simulators)` sees every frame after the first (their `truth`
    is that frame's), the episodes' last frames included."""
    from policy_export.rollout import fly

    n = len(combos)
    env = OnboardVecEnv(n, cfg, KALMAN_RESIDUAL, seed=seed, combos=combos, losses=losses or [LossConfig()] * n)
    hold = np.tile(KALMAN_RESIDUAL.hold_index, (n, 1))

    def act(obs: np.ndarray, info: dict[str, Any], step: int) -> np.ndarray:
        if zoom_levels is None:
            return hold
        actions = hold.copy()
        actions[:, ZOOM_HEAD] = zoom_levels[:, step + 1]  # the action that makes frame step + 1
        return actions

    try:
        fly(env, act, cfg.time.episode_steps, lambda step, info: record(step, env.sims) if step else None)
    finally:
        env.close()
