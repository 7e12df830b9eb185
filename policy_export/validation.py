"""The world-model checks of a policy during and after training: the paper's two experiments (EvalResult, `evaluate`)
and the best-iterate selection (BestPolicy), each on seeds of its own.

Seeds: the evaluation (policy_export.evaluation) draws each protocol's episodes from its seed, below 1,000,000 plus
its episode count (Protocol.seed). Training environments draw from TRAIN_SEED + 1000·(training seed), the selection
from VALIDATION_SEED + 1000·(training seed) (its two scenarios: that seed and the next) and the chain's closing check
from CHECK_SEED: never an evaluation seed (`disjoint_from_evaluation`), so no model is trained or selected on the
episodes it is judged on.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from kurl_msgs.config import PAPER_SIGNAL_LOSS, KurlConfig
from kurl_msgs.layout import PAPER, PolicyLayout
from policy_export.ppo import PPO, read_checkpoint
from policy_export.rollout import GreedyPolicy, InfoRecorder, PolicyStep, fly
from policy_export.world_model import WorldModel, evaluation_scenario
from sim_bridge import metrics

TRAIN_SEED = 3_000_000
VALIDATION_SEED = 2_000_000
CHECK_SEED = 2_500_000
# the world-model seeds every training seed's policy is scored on when one is picked to ship (`just train --seeds`):
# the same episodes for all, apart from each run's own validation seeds (VALIDATION_SEED + 1000·k and + 1)
SEED_SELECTION_SEED = VALIDATION_SEED + 500
EVALUATION_SEEDS_BELOW = 1_100_000  # Protocol.seed < 1,000,000, plus at most this many episodes


def disjoint_from_evaluation(seeds: list[int]) -> bool:
    """Whether none of these world-model or episode seeds can be one an evaluation protocol draws from."""
    return all(seed >= EVALUATION_SEEDS_BELOW for seed in seeds)


@dataclass(frozen=True)
class EvalResult:
    """A greedy policy's figures in the world model, as sim_bridge.metrics defines them."""

    episodes: int
    ro_percent: float  # frames lost after the signal returns (loss protocol)
    infov: int  # target in the image when the signal returns
    outfov: int
    zoom_at_loss: float  # mean zoom when the loss began
    lost_frames_percent: float  # normal scenario
    cle_px_median: float  # normal scenario, tracked frames
    cle_px_p90: float
    p_mean: float  # mean p over every step and episode of the normal scenario
    p_start: float  # mean p at step 0 of the normal scenario
    p_step_reaching_0_9: int | None  # first step at which the mean p is at least 0.9
    p_by_step: list[float] = field(repr=False)  # mean p per step (normal scenario)
    zoom_by_step: list[float] = field(repr=False)

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def greedy_truth(
    policy_step: PolicyStep, hidden_shape: tuple[int, int], env: WorldModel, steps: int
) -> dict[str, np.ndarray]:
    """Fly a greedy policy for `steps` observations from a reset; per-step truth [steps, N] (p, tracked, visible,
    cle_px, zoom). The environment must fly without early termination and `steps` must not exceed the time limit."""
    truth = InfoRecorder(("p", "tracked", "visible", "cle_px", "zoom"), steps, env.num_envs)
    fly(env, GreedyPolicy(policy_step, hidden_shape, env.num_envs, env.layout), steps, truth)
    for key in ("tracked", "visible"):
        truth.arrays[key] = truth.arrays[key].astype(bool)
    return truth.arrays


def evaluate(
    policy_step: PolicyStep,
    hidden_shape: tuple[int, int],
    cfg: KurlConfig,
    srm: Any,
    correction: Any,
    detection: Any = None,
    episodes: int = 200,
    seed: int = VALIDATION_SEED,
    layout: PolicyLayout = PAPER,
) -> EvalResult:
    """The paper's experiments, in the world model: the signal-loss protocol (random motion, PAPER_SIGNAL_LOSS) for
    Ro, inFoV/outFoV and the zoom at the loss (seed `seed`); the normal scenario (random motion) for p and CLE
    (`seed` + 1)."""
    steps = cfg.time.episode_steps
    loss_start, loss_steps = PAPER_SIGNAL_LOSS.start_step, PAPER_SIGNAL_LOSS.steps
    loss_env = WorldModel(episodes, cfg, evaluation_scenario("random", "none", loss_start, loss_steps), srm=srm,
                          correction=correction, detection=detection, early_termination=False, seed=seed,
                          layout=layout)  # fmt: skip
    loss = greedy_truth(policy_step, hidden_shape, loss_env, steps)
    normal_env = WorldModel(
        episodes,
        cfg,
        evaluation_scenario("random", "none"),
        srm=srm,
        correction=correction,
        detection=detection,
        early_termination=False,
        seed=seed + 1,
        layout=layout,
    )
    normal = greedy_truth(policy_step, hidden_shape, normal_env, steps)
    p_by_step = normal["p"].mean(axis=1)
    end = metrics.recovery_step(loss_start, loss_steps, steps)
    assert end is not None, "the episodes must last past the signal loss"
    in_view_at_return = metrics.in_view_at_recovery(loss["visible"].T, end)
    cle_median, cle_p90 = metrics.cle_percentiles(normal["cle_px"][normal["tracked"]])
    return EvalResult(
        episodes=episodes,
        ro_percent=metrics.ro_percent(loss["tracked"].T, end),
        infov=int(in_view_at_return.sum()),
        outfov=int((~in_view_at_return).sum()),
        zoom_at_loss=float(loss["zoom"][loss_start].mean()),
        lost_frames_percent=metrics.lost_frames_percent(normal["tracked"]),
        cle_px_median=math.nan if cle_median is None else cle_median,
        cle_px_p90=math.nan if cle_p90 is None else cle_p90,
        p_mean=float(normal["p"].mean()),
        p_start=float(p_by_step[0]),
        p_step_reaching_0_9=metrics.first_step_reaching(p_by_step),
        p_by_step=p_by_step.round(4).tolist(),
        zoom_by_step=normal["zoom"].mean(axis=1).round(2).tolist(),
    )


@contextmanager
def single_torch_thread() -> Iterator[None]:
    """Batch-of-a-hundred inference is fastest on one thread (2 threads: 5x slower on a loaded machine)."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def selection_score(result: EvalResult) -> float:
    """Lower is better, in percent of frames: those lost after a signal loss (Ro) and in normal tracking, those whose
    target goes unrecognised in normal tracking (100·(1 − mean p): what the reward trains for and the evaluation
    judges first; without it a policy that recognises the target better but loses one more frame ranks below its
    prior), and a twentieth of the step at which p reaches 0.9."""
    reach = result.p_step_reaching_0_9 if result.p_step_reaching_0_9 is not None else len(result.p_by_step)
    return result.ro_percent + result.lost_frames_percent + 100.0 * (1.0 - result.p_mean) + 0.05 * reach


def validate_actor(
    model: Any,
    cfg: KurlConfig,
    srm: Any,
    correction: Any,
    detection: Any,
    episodes: int,
    seed: int = VALIDATION_SEED,
) -> EvalResult:
    """The greedy actor of a PPO `model` (policy_export.ppo) on `episodes` world-model episodes of the validation
    seeds, on one torch thread: what the best-iterate selection scores (selection_score)."""
    from policy_export.export import torch_step

    with single_torch_thread():
        return evaluate(torch_step(model), (model.layers, model.hidden), cfg, srm, correction, detection, episodes, seed,
                        model.layout)  # fmt: skip


class BestPolicy:
    """Keeps the actor that scores best (`selection_score`) in the world model during the second part of a run.

    PPO's last iterate is noisy (with a constant learning rate the loss-protocol Ro of successive iterates varied
    from 0 to 13 % in one run): every `every` iterations from `start_iteration` on, the greedy actor flies held-out
    episodes of the validation seeds (VALIDATION_SEED), and the best one is saved to `path`.
    """

    def __init__(
        self,
        ppo: PPO,
        cfg: KurlConfig,
        srm: Any,
        correction: Any,
        detection: Any,
        path: Path,
        every: int,
        start_iteration: int,
        episodes: int,
        seed: int = VALIDATION_SEED,
    ) -> None:
        self.ppo, self.cfg, self.srm, self.correction, self.path = ppo, cfg, srm, correction, path
        self.detection = detection
        self.every, self.start_iteration, self.episodes, self.seed = every, start_iteration, episodes, seed
        self.score, self.iteration = math.inf, None
        if path.exists():
            saved = read_checkpoint(path, ("model", "score", "iteration"))
            self.score, self.iteration = saved["score"], saved["iteration"]

    def __call__(self, stats: Any) -> None:
        final = stats.steps >= self.ppo.cfg.total_steps
        if stats.iteration < self.start_iteration or (stats.iteration % self.every and not final):
            return
        model = self.ppo.model
        result = validate_actor(model, self.cfg, self.srm, self.correction, self.detection, self.episodes, self.seed)
        score = selection_score(result)
        if score < self.score:
            self.score, self.iteration = score, stats.iteration
            # loadable by policy_export.ppo.load_model, so `just export` can export the selected actor
            train_config = {**self.ppo.train_config, "selected_iteration": stats.iteration, "selection_score": score}
            torch.save(
                {
                    "model": model.state_dict(),
                    "ppo_config": dataclasses.asdict(self.ppo.cfg),
                    "train_config": train_config,
                    "score": score,
                    "iteration": stats.iteration,
                    "ro_percent": result.ro_percent,
                    "lost_frames_percent": result.lost_frames_percent,
                    "p_step_reaching_0_9": result.p_step_reaching_0_9,
                },
                self.path,
            )

    def load_best(self) -> None:
        """Put the best actor (and its critic) into the PPO's model."""
        if self.path.exists():
            self.ppo.model.load_state_dict(read_checkpoint(self.path, ("model",))["model"])
