"""A probe, not product code: does a short PPO fine-tuning in the full simulator teach kurl_plus what the world model
cannot (the zoom residual that docs/experiments/zoom_residual_probe.py measures)?

    .venv/bin/python docs/experiments/simulator_fine_tune.py [--checkpoint RUN/best.pt] [--steps 80000]
                                                              [--lr-actor 1e-3] [--validation-episodes 8] [--out DIR]

It continues PPO (policy_export.ppo, critic included) in policy_export.onboard_env (N in-process full simulators seen
through the onboard controller's own view), from a kurl_plus checkpoint or, without one, from kurl_plus's
initialisation (every head favouring "no residual": it flies the Kalman-PID); then the policy it started from and the
fine-tuned one fly the same validation episodes in the simulator (seeds 4,500,000 on: never an evaluation seed), and it
prints both and the fine-tuned zoom head's mean probabilities while the tracker holds the target under vibration.

Measured (2026-12-21, from the initialisation, 80k steps, actor learning rate 1e-3, 16 simulators, ~130 steps/s on the
2-core machine beside a training run): the greedy policy did not change (validation identical, mean p 0.9455, lost
frames 3.38 %), and while tracking under vibration the zoom head's "no residual" probability rose from 0.53 to 0.73
while "× e^0.1" fell to 0.05: PPO learned to explore less, not the zoom residual that is worth +0.06 mean p there.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from kurl_msgs.config import PAPER_SIGNAL_LOSS, KurlConfig, LossConfig
from kurl_msgs.layout import LAYOUTS, PolicyLayout
from policy_export.onboard_env import OnboardVecEnv
from policy_export.ppo import PPO, ActorCritic, PPOConfig
from policy_export.rollout import GreedyPolicy, InfoRecorder, PolicyStep, fly
from sim_bridge import metrics

FINE_TUNE_SEED = 4_000_000  # the fine-tuning's simulator episodes count up from here
SIM_VALIDATION_SEED = 4_500_000  # ... the validation's
# the validation's scenarios, round-robin, every second round with the paper's signal loss: the undisturbed task,
# the camera vibration alone and with a manoeuvring vehicle, the vehicle disturbance
VALIDATION_COMBOS = (("random", "none"), ("random", "uav"), ("s_curve", "both"), ("rectilinear", "vehicle"))


@dataclass(frozen=True)
class FineTuneConfig:
    """What the fine-tuning changes of the run's PPOConfig, and its validation."""

    steps: int = 100_000
    num_envs: int = 16  # simulators, in this process
    rollout_steps: int = 128
    segment_len: int = 32
    minibatch_segments: int = 16
    epochs: int = 4
    lr_actor: float = 3e-4  # a third of the world model's: the policy is already good
    lr_critic: float = 1e-3  # the critic has to learn the simulator's values
    loss_prob: float = 0.6  # episodes with a signal loss (policy_export.onboard_env)
    validation_episodes: int = 24  # per policy compared

    def ppo(self, base: PPOConfig) -> PPOConfig:
        return dataclasses.replace(base, total_steps=self.steps, num_envs=self.num_envs,
                                   rollout_steps=self.rollout_steps, segment_len=self.segment_len,
                                   minibatch_segments=self.minibatch_segments, epochs=self.epochs,
                                   lr_actor=self.lr_actor, lr_critic=self.lr_critic)  # fmt: skip


@dataclass(frozen=True)
class SimulatorValidation:
    """A greedy policy on the validation episodes in the simulator."""

    episodes: int
    mean_p: float
    lost_frames_percent: float

    @property
    def score(self) -> float:
        """simulator_score: lower is better."""
        return simulator_score(self.mean_p, self.lost_frames_percent)


def simulator_score(mean_p: float, lost_frames_percent: float) -> float:
    """Lower is better: the recognition probability missed and the frames without the target, both in per cent."""
    return 100.0 * (1.0 - mean_p) + lost_frames_percent


def validate_in_simulator(
    step: PolicyStep, hidden_shape: tuple[int, int], layout: PolicyLayout, cfg: KurlConfig, episodes: int, seed: int
) -> SimulatorValidation:
    """`episodes` greedy episodes in the simulator (VALIDATION_COMBOS round-robin, every second round with the paper's
    signal loss), all at once, episode seeds from `seed`."""
    rounds = len(VALIDATION_COMBOS)
    combos = [VALIDATION_COMBOS[i % rounds] for i in range(episodes)]
    losses = [PAPER_SIGNAL_LOSS if (i // rounds) % 2 else LossConfig() for i in range(episodes)]
    env = OnboardVecEnv(episodes, cfg, layout, seed=seed, combos=combos, losses=losses)
    try:
        steps = cfg.time.episode_steps
        truth = InfoRecorder(("p", "tracked"), steps, episodes)
        fly(env, GreedyPolicy(step, hidden_shape, episodes, layout), steps, truth)
    finally:
        env.close()
    tracked = truth.arrays["tracked"].astype(bool)
    return SimulatorValidation(episodes, float(truth.arrays["p"].mean()), metrics.lost_frames_percent(tracked))


@dataclass
class FineTuneOutcome:
    """The fine-tuned model, and the validation of the policy it started from and of itself."""

    model: ActorCritic
    start: SimulatorValidation
    tuned: SimulatorValidation
    steps: int
    wall_s: float

    def summary(self) -> dict[str, Any]:
        return {"steps": self.steps, "wall_s": round(self.wall_s, 1), "steps_per_s": round(self.steps / self.wall_s, 1),
                "validation": {"start": dataclasses.asdict(self.start) | {"score": self.start.score},
                               "fine-tuned": dataclasses.asdict(self.tuned) | {"score": self.tuned.score}}}  # fmt: skip


def fine_tune(
    model: ActorCritic, ppo_cfg: PPOConfig, cfg: KurlConfig, ft: FineTuneConfig, out_dir: Path, progress: bool = False
) -> FineTuneOutcome:
    """Fine-tune a copy of `model` (trained with `ppo_cfg`) in the simulator, checkpoints and curve under `out_dir`;
    then both fly the validation episodes."""
    from policy_export.export import torch_step

    start = time.perf_counter()
    layout = LAYOUTS[ppo_cfg.layout]
    env = OnboardVecEnv(ft.num_envs, cfg, layout, seed=FINE_TUNE_SEED, loss_prob=ft.loss_prob)
    ppo = PPO(env, ft.ppo(ppo_cfg), out_dir=out_dir, train_config={"fine_tune": dataclasses.asdict(ft)})
    ppo.model.load_state_dict(model.state_dict())
    try:
        ppo.train(progress=progress)
    finally:
        env.close()
    wall = time.perf_counter() - start
    shape = (model.layers, model.hidden)
    before = validate_in_simulator(torch_step(model), shape, layout, cfg, ft.validation_episodes, SIM_VALIDATION_SEED)
    after = validate_in_simulator(torch_step(ppo.model), shape, layout, cfg, ft.validation_episodes,
                                  SIM_VALIDATION_SEED)  # fmt: skip
    return FineTuneOutcome(ppo.model, before, after, ppo.global_step, wall)


def zoom_head_while_tracking(model: ActorCritic, cfg: KurlConfig, episodes: int = 4, steps: int = 150) -> np.ndarray:
    """The zoom head's mean action probabilities [levels] on the frames where the tracker holds the target, flying the
    greedy policy in random/uav (vibration) episodes."""
    import torch

    from policy_export.export import torch_step

    layout = model.layout
    env = OnboardVecEnv(episodes, cfg, layout, seed=4_700_000, combos=[("random", "uav")], loss_prob=0.0)
    step = torch_step(model)
    zoom_logits: list[np.ndarray] = []

    def recorded(obs: np.ndarray, prev: np.ndarray, h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        logits, h_out = step(obs, prev, h)
        zoom_logits.append(logits[:, 2])
        return logits, h_out

    policy = GreedyPolicy(recorded, (model.layers, model.hidden), episodes, layout)
    tracking = layout.obs_names.index("tracker_tracking")
    rows = []
    try:
        obs, _ = env.reset()
        for _ in range(steps):
            action = policy(obs)
            rows.append(torch.softmax(torch.from_numpy(zoom_logits[-1]), -1).numpy()[obs[:, tracking] > 0.5])
            obs, *_ = env.step(action)
    finally:
        env.close()
    return np.concatenate(rows).mean(axis=0)


def main() -> None:
    import argparse
    import tempfile

    from kurl_msgs.config import load_config
    from kurl_msgs.layout import KALMAN_RESIDUAL
    from policy_export.ppo import load_model

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", help="a kurl_plus run's best.pt (default: kurl_plus's initialisation)")
    p.add_argument("--steps", type=int, default=80_000)
    p.add_argument("--lr-actor", type=float, default=1e-3)
    p.add_argument("--validation-episodes", type=int, default=8)
    p.add_argument("--out", help="the fine-tuning's checkpoints and curve (default: a temporary folder)")
    args = p.parse_args()
    cfg = load_config()
    if args.checkpoint:
        model, base, _ = load_model(args.checkpoint)
    else:  # kurl_plus's recipe (policy_export.train): every head favours "no residual" at the start
        base = PPOConfig(layout=KALMAN_RESIDUAL.name, hold_logit=(6.0, 6.0, 1.5), lr_actor=1e-3, lr_critic=1e-3)
        model = ActorCritic(KALMAN_RESIDUAL, base.hidden, base.layers, base.roll_hold_logit, base.hold_logit)
    ft = FineTuneConfig(steps=args.steps, lr_actor=args.lr_actor, validation_episodes=args.validation_episodes)
    with tempfile.TemporaryDirectory() as tmp:
        outcome = fine_tune(model, base, cfg, ft, Path(args.out or tmp), progress=True)
    print(outcome.summary())
    print(
        "zoom head while tracking under vibration, levels",
        model.layout.levels[2],
        ":",
        zoom_head_while_tracking(outcome.model, cfg).round(3),
    )


if __name__ == "__main__":
    main()
