"""`just train`: the whole KURL chain in one command.

    python -m policy_export.train [--preset default|tiny] [--out DIR] [--seed N] [--resume]

SRM dataset (recognizer-labelled) → SRM → gimbal samples → correction model → PPO with the SRM reward → export
DIR/kurl_policy.onnx → PPO without the SRM reward → DIR/kurl_nosrm.onnx → a quick evaluation in the world
model, printed as a table (Ro on the paper's signal-loss protocol, mean p over time, CLE).
Artefacts under DIR (default models/): srm.npz, correction.npz, checkpoints/{kurl,nosrm}/ (checkpoint.pt, best.pt,
train_log.csv, train_report.json). `--resume` reuses finished stages and continues PPO from its checkpoints.

Recipe of the `default` preset and why (world-model figures with the greedy policy, ONNX Runtime, 200 episodes):
  * PPO with learning rates 1e-3 (policy_export.ppo explains the deviation), 512 environments × 128 steps per
    iteration, 4 epochs, 256 chunks of 32 steps per minibatch, GRU 64, 6M steps in the training scenario
    (policy_export.world_model.training_scenario: all motions × disturbances, two random loss windows per episode
    drawn with probability 0.6, randomised orbits). The ablation: the same with m = 0, 2M steps.
  * Best-iterate selection (BestPolicy): with a constant learning rate successive iterates differ a lot on the loss
    protocol (one run: Ro 0 % at 5.2M steps, 13 % at 6M); every second iteration of the last 60 % the greedy actor
    flies 100 held-out episodes, and the best by `selection_score` is exported.
  * The ablation trains in a second process on the second core, so the chain takes about one PPO run's time.
"""

from __future__ import annotations

import os

# The world model multiplies [N, ~20] matrices (SRM, correction model): OpenBLAS threads only add synchronisation,
# and with another busy process on the machine they spin (measured: 37 → 5 ms per world-model step at N = 4096).
# Set before numpy loads OpenBLAS; torch keeps its own threads (PPOConfig.torch_threads).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import dataclasses
import json
import math
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from kurl_msgs.config import PAPER_SIGNAL_LOSS, KurlConfig, load_config
from kurl_msgs.paths import MODELS_DIR
from policy_export.ppo import PPO, PPOConfig
from policy_export.rollout import GreedyPolicy, InfoRecorder, PolicyStep, fly, onnx_step
from policy_export.world_model import WorldModel, evaluation_scenario, training_scenario
from sim_bridge import metrics

LOSS_END = PAPER_SIGNAL_LOSS.start_step + PAPER_SIGNAL_LOSS.steps  # the step at which the signal returns


# ----------------------------------------------------------------------------------------------------------------
# evaluation in the world model
# ----------------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class EvalResult:
    """A greedy policy's figures in the world model, as sim_bridge.metrics defines them."""

    episodes: int
    ro_percent: float  # frames lost after the signal returns (loss protocol)
    infov: int  # target in the image when the signal returns
    outfov: int
    zoom_at_loss: float  # mean zoom when the loss began
    lost_frames_percent: float  # normal scenario
    cle_px_median: float  # normal scenario, visible frames
    cle_px_p90: float
    p_start: float  # mean p at step 0 of the normal scenario
    p_step_reaching_0_9: int | None  # first step at which the mean p is at least 0.9
    p_by_step: list[float] = field(repr=False)  # mean p per step (normal scenario)
    zoom_by_step: list[float] = field(repr=False)

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def greedy_truth(policy_step: PolicyStep, hidden_shape: tuple[int, int], env: WorldModel, steps: int
                 ) -> dict[str, np.ndarray]:
    """Fly a greedy policy for `steps` observations from a reset; per-step truth [steps, N] (p, visible, cle_px,
    zoom). The environment must fly without early termination and `steps` must not exceed the time limit."""
    truth = InfoRecorder(("p", "visible", "cle_px", "zoom"), steps, env.num_envs)
    fly(env, GreedyPolicy(policy_step, hidden_shape, env.num_envs), steps, truth)
    truth.arrays["visible"] = truth.arrays["visible"].astype(bool)
    return truth.arrays


def evaluate(policy_step: PolicyStep, hidden_shape: tuple[int, int], cfg: KurlConfig, srm: Any, correction: Any,
             episodes: int = 200, seed: int = 10_000) -> EvalResult:
    """The paper's experiments, in the world model: the signal-loss protocol (random motion, PAPER_SIGNAL_LOSS) for
    Ro, inFoV/outFoV and the zoom at the loss; the normal scenario (random motion) for p and CLE."""
    steps = cfg.time.episode_steps
    loss_start, loss_steps = PAPER_SIGNAL_LOSS.start_step, PAPER_SIGNAL_LOSS.steps
    loss_env = WorldModel(episodes, cfg, evaluation_scenario("random", "none", loss_start, loss_steps), srm=srm,
                          correction=correction, early_termination=False, seed=seed)
    loss = greedy_truth(policy_step, hidden_shape, loss_env, steps)
    normal_env = WorldModel(episodes, cfg, evaluation_scenario("random", "none"), srm=srm, correction=correction,
                            early_termination=False, seed=seed + 1)
    normal = greedy_truth(policy_step, hidden_shape, normal_env, steps)
    p_by_step = normal["p"].mean(axis=1)
    end = metrics.recovery_step(loss_start, loss_steps, steps)
    assert end is not None, "the episodes must last past the signal loss"
    in_view_at_return = metrics.in_view_at_recovery(loss["visible"].T, end)
    cle_median, cle_p90 = metrics.cle_percentiles(normal["cle_px"][normal["visible"]])
    return EvalResult(
        episodes=episodes,
        ro_percent=metrics.ro_percent(loss["visible"].T, end),
        infov=int(in_view_at_return.sum()),
        outfov=int((~in_view_at_return).sum()),
        zoom_at_loss=float(loss["zoom"][loss_start].mean()),
        lost_frames_percent=metrics.lost_frames_percent(normal["visible"]),
        cle_px_median=math.nan if cle_median is None else cle_median,
        cle_px_p90=math.nan if cle_p90 is None else cle_p90,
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


# ----------------------------------------------------------------------------------------------------------------
# the chain
# ----------------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Preset:
    """Sizes of one run of the chain. `default` is the committed policy's; `tiny` runs in seconds (tests)."""

    srm_samples: int
    correction_samples: int
    ppo: PPOConfig
    nosrm_steps: int  # the ablation's PPO budget
    eval_episodes: int
    srm_epochs: int = 40
    correction_epochs: int = 60
    dataset_workers: int = 2
    episode_steps: int | None = None  # override of cfg.time.episode_steps (tiny only)
    select_every: int = 2  # iterations between evaluations for the best-policy selection
    select_from: float = 0.4  # ... from this fraction of the run on
    select_episodes: int = 100
    parallel_ablation: bool = True  # train the no-SRM ablation in a second process, on the second core


PRESETS = {
    "default": Preset(
        srm_samples=24_000, correction_samples=8_000,
        ppo=PPOConfig(total_steps=6_000_000, num_envs=512, lr_actor=1e-3, lr_critic=1e-3),
        nosrm_steps=2_000_000, eval_episodes=200,
    ),
    "tiny": Preset(
        srm_samples=400, correction_samples=200,
        ppo=PPOConfig(total_steps=2 * 16 * 32, num_envs=16, rollout_steps=32, segment_len=16, minibatch_segments=16,
                      epochs=1, hidden=16, checkpoint_every=1),
        nosrm_steps=16 * 32, eval_episodes=4, srm_epochs=2, correction_epochs=2, dataset_workers=1,
        episode_steps=160,  # still past the end of the paper's signal loss (LOSS_END)
        select_every=1, select_episodes=4, parallel_ablation=False,
    ),
}


def _srm_dataset_part(n: int, seed: int) -> dict[str, np.ndarray]:
    """One worker's share of the SRM dataset (a top-level function: it runs in a spawned process)."""
    from policy_export.datasets import make_srm_dataset

    data = make_srm_dataset(n, load_config(), np.random.default_rng(seed))
    return {"features": data["features"], "labels": data["labels"]}


def build_srm_dataset(n: int, seed: int, workers: int) -> dict[str, np.ndarray]:
    """The recognizer-labelled SRM dataset; rendering is the slow part, so it is split over processes.

    Each worker draws from its own seed (seed·1000 + worker), so the dataset depends on the worker count.
    """
    shares = [n // workers + (1 if w < n % workers else 0) for w in range(workers)]
    if workers == 1:
        parts = [_srm_dataset_part(shares[0], seed * 1000)]
    else:
        # spawn, not fork: this process may already hold onnxruntime or torch threads, which a fork does not copy
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
            parts = list(pool.map(_srm_dataset_part, shares, [seed * 1000 + w for w in range(workers)]))
    return {key: np.concatenate([p[key] for p in parts]) for key in ("features", "labels")}


def selection_score(result: EvalResult) -> float:
    """Lower is better: frames lost after a signal loss and in normal tracking, then how fast p reaches 0.9."""
    reach = result.p_step_reaching_0_9 if result.p_step_reaching_0_9 is not None else len(result.p_by_step)
    return result.ro_percent + result.lost_frames_percent + 0.05 * reach


class BestPolicy:
    """Keeps the actor that scores best (`selection_score`) in the world model during the second part of a run.

    PPO's last iterate is noisy (with a constant learning rate the loss-protocol Ro of successive iterates varied
    from 0 to 13 % in one run): every `every` iterations from `start_iteration` on, the greedy actor flies held-out
    episodes, with seeds other than the final evaluation's, and the best one is saved to `path`.
    """

    def __init__(self, ppo: PPO, cfg: KurlConfig, srm: Any, correction: Any, path: Path, every: int,
                 start_iteration: int, episodes: int, seed: int) -> None:
        self.ppo, self.cfg, self.srm, self.correction, self.path = ppo, cfg, srm, correction, path
        self.every, self.start_iteration, self.episodes, self.seed = every, start_iteration, episodes, seed
        self.score, self.iteration = math.inf, None
        if path.exists():
            saved = torch.load(path, weights_only=False)
            self.score, self.iteration = saved["score"], saved["iteration"]

    def __call__(self, stats: Any) -> None:
        final = stats.steps >= self.ppo.cfg.total_steps
        if stats.iteration < self.start_iteration or (stats.iteration % self.every and not final):
            return
        from policy_export.export import torch_step

        model = self.ppo.model
        with single_torch_thread():
            result = evaluate(torch_step(model), (model.layers, model.hidden), self.cfg, self.srm, self.correction,
                              self.episodes, self.seed)
        score = selection_score(result)
        if score < self.score:
            self.score, self.iteration = score, stats.iteration
            # loadable by policy_export.ppo.load_model, so `just export` can export the selected actor
            train_config = {**self.ppo.train_config, "selected_iteration": stats.iteration, "selection_score": score}
            torch.save({"model": model.state_dict(), "ppo_config": dataclasses.asdict(self.ppo.cfg),
                        "train_config": train_config, "score": score, "iteration": stats.iteration,
                        "ro_percent": result.ro_percent, "lost_frames_percent": result.lost_frames_percent,
                        "p_step_reaching_0_9": result.p_step_reaching_0_9}, self.path)

    def load_best(self) -> None:
        """Put the best actor (and its critic) into the PPO's model."""
        if self.path.exists():
            self.ppo.model.load_state_dict(torch.load(self.path, weights_only=False)["model"])


@dataclass
class Stage:
    name: str
    wall_s: float
    note: str = ""


class Chain:
    """The stages of `just train`, each writing its artefact under `out`; `resume` reuses finished ones."""

    def __init__(self, preset: Preset, out: Path, seed: int, resume: bool, progress: bool = True,
                 cfg: KurlConfig | None = None) -> None:
        self.preset, self.out, self.seed, self.resume, self.progress = preset, out, seed, resume, progress
        cfg = cfg or load_config()
        if preset.episode_steps is not None:
            cfg = cfg.with_overrides(time={"episode_steps": preset.episode_steps})
        self.cfg = cfg
        self.stages: list[Stage] = []
        self.metrics: dict[str, Any] = {}
        out.mkdir(parents=True, exist_ok=True)

    def _stage(self, name: str, start: float, note: str = "") -> None:
        self.stages.append(Stage(name, time.perf_counter() - start, note))
        if self.progress:
            print(f"[{name}] {self.stages[-1].wall_s:.1f} s  {note}", flush=True)

    def srm(self) -> Any:
        from policy_export.srm import SrmNumpy, SrmTrainConfig, train_srm

        path = self.out / "srm.npz"
        start = time.perf_counter()
        if self.resume and path.exists():
            self._stage("srm", start, f"reused {path}")
            return SrmNumpy.load(path)
        data = build_srm_dataset(self.preset.srm_samples, self.seed, self.preset.dataset_workers)
        self._stage("srm dataset", start, f"{len(data['labels'])} recognizer-labelled frames, mean p̄ "
                    f"{float(np.mean(data['labels'])):.3f}")
        start = time.perf_counter()
        model, metrics = train_srm(data["features"], data["labels"], SrmTrainConfig(epochs=self.preset.srm_epochs),
                                   seed=self.seed)
        srm = SrmNumpy.from_torch(model)
        srm.save(path)
        self.metrics["srm"] = {k: v for k, v in metrics.items() if k != "train_mae_history"}
        self._stage("srm", start, f"held-out MAE {metrics['holdout_mae']:.4f} (a constant: {metrics['constant_mae']:.4f})")
        return srm

    def correction(self) -> Any:
        from policy_export.correction import (
            CorrectionNumpy,
            CorrectionTrainConfig,
            collect_gimbal_samples,
            train_correction,
        )

        path = self.out / "correction.npz"
        start = time.perf_counter()
        if self.resume and path.exists():
            self._stage("correction", start, f"reused {path}")
            return CorrectionNumpy.load(path)
        samples = collect_gimbal_samples(self.preset.correction_samples, self.cfg, np.random.default_rng(self.seed + 1))
        model, metrics = train_correction(samples, CorrectionTrainConfig(epochs=self.preset.correction_epochs),
                                          seed=self.seed, config=self.cfg)
        correction = CorrectionNumpy.from_torch(model)
        correction.save(path)
        self.metrics["correction"] = {k: v for k, v in metrics.items() if k != "train_loss_history"}
        interior, corrected = metrics["holdout_mae_interior"], metrics["holdout_mae_corrected"]
        self._stage("correction", start, "held-out MAE yaw {:.3f}° → {:.3f}°, zoom {:.2f}x → {:.2f}x".format(
            interior["yaw_deg"], corrected["yaw_deg"], interior["zoom"], corrected["zoom"]))
        return correction

    def policy(self, name: str, use_srm: bool, total_steps: int, srm: Any, correction: Any, onnx_path: Path) -> Path:
        """Train PPO in the world model (resuming its checkpoint with --resume) and export it to `onnx_path`."""
        from policy_export.export import export_policy

        start = time.perf_counter()
        ppo_cfg = dataclasses.replace(self.preset.ppo, seed=self.seed, total_steps=total_steps)
        scenario = training_scenario()
        train_config = {"ppo": dataclasses.asdict(ppo_cfg), "scenario": dataclasses.asdict(scenario),
                        "use_srm": use_srm, "reward": dataclasses.asdict(self.cfg.reward),
                        "correction_model": correction is not None, "seed": self.seed}
        env = WorldModel(ppo_cfg.num_envs, self.cfg, scenario, srm=srm, correction=correction, use_srm=use_srm,
                         seed=self.seed + 7)
        run_dir = self.out / "checkpoints" / name
        ppo = PPO(env, ppo_cfg, out_dir=run_dir, train_config=train_config)
        checkpoint, best_path = run_dir / "checkpoint.pt", run_dir / "best.pt"
        if self.resume and checkpoint.exists():
            ppo.load(checkpoint)
        else:
            for stale in (run_dir / "train_log.csv", best_path):  # a fresh run starts a fresh curve and selection
                stale.unlink(missing_ok=True)
        iterations = math.ceil(total_steps / (ppo_cfg.num_envs * ppo_cfg.rollout_steps))
        best = BestPolicy(ppo, self.cfg, srm, correction, best_path, self.preset.select_every,
                          max(1, int(self.preset.select_from * iterations)), self.preset.select_episodes,
                          seed=self.seed + 20_000)
        history = ppo.train(progress=self.progress, on_iteration=best)
        last = history[-1] if history else None
        best.load_best()
        train_config.update(selected_iteration=best.iteration, selection_score=best.score)
        self._stage(f"ppo {name}", start, f"{ppo.global_step:,} steps" + (
            f", {last.steps / max(last.wall_s, 1e-9):,.0f} steps/s, last reward {last.reward_mean:+.4f}, "
            f"p {last.env.get('p', math.nan):.2f}" if last else "") +
            f"; best of the second half: iteration {best.iteration} (score {best.score:.2f})")
        start = time.perf_counter()
        report = export_policy(ppo.model, onnx_path, self.cfg, train_config, srm=srm, correction=correction)
        assert report is not None
        self._stage(f"export {name}", start, f"{onnx_path}: closed-loop parity {report.closed_loop_episodes} x "
                    f"{report.closed_loop_steps} steps, {report.closed_loop_action_mismatches} mismatches, "
                    f"single-step max |Δlogits| {report.single_step_max_abs_logits:.1e}")
        return onnx_path

    def run(self) -> dict[str, EvalResult]:
        t0 = time.perf_counter()
        srm = self.srm()
        correction = self.correction()
        kurl_args = ("kurl", True, self.preset.ppo.total_steps, self.out / "kurl_policy.onnx")
        nosrm_args = ("nosrm", False, self.preset.nosrm_steps, self.out / "kurl_nosrm.onnx")
        if self.preset.parallel_ablation:
            # Each PPO run is single-threaded (PPOConfig.torch_threads): the ablation takes the second core in a
            # spawned process (spawn, not fork: this process holds torch threads) while this one trains KURL.
            import multiprocessing
            from concurrent.futures import ProcessPoolExecutor

            with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
                ablation = pool.submit(_policy_worker, self.preset, self.out, self.seed, self.resume, *nosrm_args)
                kurl = self.policy(*kurl_args[:3], srm, correction, kurl_args[3])
                nosrm, stages = ablation.result()
            for stage in stages:
                self.stages.append(stage)
                if self.progress:
                    print(f"[{stage.name}] {stage.wall_s:.1f} s  {stage.note} (in parallel)", flush=True)
        else:
            kurl = self.policy(*kurl_args[:3], srm, correction, kurl_args[3])
            nosrm = self.policy(*nosrm_args[:3], srm, correction, nosrm_args[3])
        policies = {"kurl": kurl, "kurl_nosrm": nosrm}
        from policy_export.export import onnx_hidden_shape, session

        start = time.perf_counter()
        results = {}
        for name, path in policies.items():
            sess = session(path.read_bytes())
            results[name] = evaluate(onnx_step(sess), onnx_hidden_shape(sess), self.cfg, srm, correction,
                                     self.preset.eval_episodes, self.seed + 10_000)
        self._stage("evaluation", start, f"{self.preset.eval_episodes} episodes per scenario, ONNX Runtime")
        total = time.perf_counter() - t0
        report = {"wall_s": total, "stages": [dataclasses.asdict(s) for s in self.stages], "metrics": self.metrics,
                  "evaluation": {k: v.as_dict() for k, v in results.items()}}
        report_path = self.out / "checkpoints" / "train_report.json"  # beside the other uncommitted artefacts
        report_path.parent.mkdir(parents=True, exist_ok=True)
        report_path.write_text(json.dumps(report, indent=1, default=str))
        if self.progress:
            print_table(results, total)
        return results


def _policy_worker(preset: Preset, out: Path, seed: int, resume: bool, name: str, use_srm: bool, total_steps: int,
                   onnx_path: Path) -> tuple[Path, list[Stage]]:
    """One PPO stage in a spawned process, with the SRM and correction model the parent saved."""
    from policy_export.correction import CorrectionNumpy
    from policy_export.srm import SrmNumpy

    chain = Chain(preset, out, seed, resume, progress=False)
    path = chain.policy(name, use_srm, total_steps, SrmNumpy.load(out / "srm.npz"),
                        CorrectionNumpy.load(out / "correction.npz"), onnx_path)
    return path, chain.stages


def print_table(results: dict[str, EvalResult], wall_s: float) -> None:
    """The quick evaluation as a table (rich)."""
    from rich.console import Console
    from rich.table import Table

    table = Table(title="world-model evaluation (greedy policy, ONNX Runtime)")
    table.add_column("figure")
    for name in results:
        table.add_column(name, justify="right")
    steps = min(len(r.p_by_step) for r in results.values())
    marks = tuple(k for k in (0, 20, 40, 60, 100, 200, 399) if k < steps - 1) + (steps - 1,)
    rows = [
        (f"Ro % (loss at {PAPER_SIGNAL_LOSS.start_step} for {PAPER_SIGNAL_LOSS.steps} steps)",
         lambda r: f"{r.ro_percent:.2f}"),
        (f"inFoV / outFoV at step {LOSS_END}", lambda r: f"{r.infov} / {r.outfov}"),
        ("zoom when the loss began", lambda r: f"{r.zoom_at_loss:.0f}x"),
        ("lost frames % (normal)", lambda r: f"{r.lost_frames_percent:.2f}"),
        ("CLE px median / p90 (normal)", lambda r: f"{r.cle_px_median:.1f} / {r.cle_px_p90:.1f}"),
        (f"first step with mean p >= {metrics.RECOGNISED_P}", lambda r: str(r.p_step_reaching_0_9)),
        *[(f"mean p at step {k}", lambda r, k=k: f"{r.p_by_step[k]:.3f}") for k in marks],
        *[(f"mean zoom at step {k}", lambda r, k=k: f"{r.zoom_by_step[k]:.0f}x") for k in marks[1:4]],
    ]
    for label, cell in rows:
        table.add_row(label, *[cell(r) for r in results.values()])
    console = Console()
    console.print(table)
    console.print(f"just train: {wall_s / 60:.1f} min wall time")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", choices=sorted(PRESETS), default="default")
    parser.add_argument("--out", default=str(MODELS_DIR), help="artefact directory (default models/)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--resume", action="store_true", help="reuse finished stages, continue PPO checkpoints")
    parser.add_argument("--quiet", action="store_true", help="no progress bars or table")
    args = parser.parse_args(argv)
    Chain(PRESETS[args.preset], Path(args.out), args.seed, args.resume, progress=not args.quiet).run()
    return 0


if __name__ == "__main__":
    sys.exit(main())
