"""`just train`: the whole KURL chain in one command.

    python -m policy_export.train [--preset default|tiny] [--out DIR] [--seeds K] [--ablations] [--resume]
                                  [--compare-detection-features] [--workers N] [--ray | --ray-address HOST:PORT]

SRM dataset (recognizer-labelled) → SRM → gimbal samples → correction model → detection dataset (labelled by the
camera's tracker) → detection model → the policies, PPO in the world model with the SRM reward, each exported to
ONNX → a quick evaluation in the world model, printed as a table (Ro on the paper's signal-loss protocol, mean p over
time, CLE). The policies (POLICIES):
  * kurl (DIR/kurl_policy.onnx): the paper's policy (kurl_msgs.layout.PAPER);
  * kurl_nosrm (DIR/kurl_nosrm.onnx): the paper's ablation without the SRM reward (m = 0);
  * kurl_plus (DIR/kurl_plus.onnx): residuals on the Kalman-PID's command, observing the camera tracker's state
    (kurl_msgs.layout.KALMAN_RESIDUAL);
  * with --ablations, one run per ingredient of kurl_plus left out (ABLATIONS), DIR/ablations/<name>.onnx.
`--seeds K` trains kurl and kurl_plus K times (training seeds 0 .. K-1; the data stages and the other policies once)
under DIR/seeds/seed<k>/, and copies the one the selection rule picks (the best selection score, every seed on the
same validation episodes: policy_export.validation.SEED_SELECTION_SEED) to DIR/; DIR/seeds/selection.json says which.
Artefacts: srm.npz, correction.npz, detection.npz, checkpoints/<run>/ (checkpoint.pt, best.pt, train_log.csv),
checkpoints/train_report.json. `--resume` reuses finished stages and continues PPO from its checkpoints.

Recipe of the `default` preset and why (world-model figures with the greedy policy, ONNX Runtime, 200 episodes):
  * PPO with learning rates 1e-3 (policy_export.ppo explains the deviation), 512 environments × 128 steps per
    iteration, 4 epochs, 256 chunks of 32 steps per minibatch, GRU 64, 6M steps in the training scenario
    (policy_export.world_model.training_scenario: all motions × disturbances, two random loss windows per episode
    drawn with probability 0.6, randomised orbits). The ablation: the same with m = 0, 2M steps.
  * kurl_plus: the same PPO with each head's "no residual" level favoured at the start (logits 6, 6, 0.75 for pitch,
    yaw, zoom: 99 %, 99 %, 35 %; it starts at the Kalman-PID and explores its zoom around it: _PLUS says why), half
    the steps (it starts from a good controller).
  * Best-iterate selection (BestPolicy): with a constant learning rate successive iterates differ a lot on the loss
    protocol (one run: Ro 0 % at 5.2M steps, 13 % at 6M); every second iteration of the last 60 % the greedy actor
    flies 100 validation episodes, and the best by `selection_score` is exported.
  * The runs are single-threaded (PPOConfig.torch_threads): they share the cores as separate processes, tasks of a
    sweep (policy_export.sweep: the local process pool, `--workers` at a time, or Ray with `--ray` / `--ray-address`),
    each given the data stages' models as bytes and returning what it made; the weights are the same either way.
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
import shutil
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from kurl_msgs.config import DISTURBANCES, MOTIONS, PAPER_SIGNAL_LOSS, KurlConfig, load_config
from kurl_msgs.layout import FOV_STEPS, KALMAN_RESIDUAL, KALMAN_RESIDUAL_PAPER_OBS, LAYOUTS, PAPER
from kurl_msgs.paths import MODELS_DIR
from policy_export.ppo import PPO, PPOConfig
from policy_export.sweep import (
    SweepError,
    SweepPool,
    Task,
    add_pool_arguments,
    pool_argument_error,
    pool_from_arguments,
    run_tasks,
)
from policy_export.validation import (
    CHECK_SEED,
    SEED_SELECTION_SEED,
    TRAIN_SEED,
    VALIDATION_SEED,
    BestPolicy,
    EvalResult,
    disjoint_from_evaluation,
    selection_score,
)
from policy_export.world_model import WorldModel, training_scenario
from sim_bridge import metrics

LOSS_END = PAPER_SIGNAL_LOSS.start_step + PAPER_SIGNAL_LOSS.steps  # the step at which the signal returns
DETECTION_SAMPLES = 40_000  # the default preset's detection data set (cost: `just train`'s "detection dataset" stage)
DETECTION_SEED_OFFSET = 100  # its workers' seeds, apart from the SRM data set's
SEED_STRIDE = 1000  # training seed k's environments draw from TRAIN_SEED + k·SEED_STRIDE (validation: likewise)
CLOSED_LOOP_SEED_OFFSET = 300_000  # the detection model's closed-loop check: simulator episodes from CHECK_SEED + this
FLIGHT_SEED = 4_000_000  # the detection data's closed-loop episodes: from FLIGHT_SEED + SEED_STRIDE·(data seed)
MODEL_FILES = ("srm.npz", "correction.npz", "detection.npz")  # the data stages' models, which every PPO run uses


@dataclass(frozen=True)
class PolicyRun:
    """One PPO run of the chain: its name (checkpoints/<name>), its ONNX file under the output folder, how its
    hyperparameters differ from the preset's `ppo`, and whether its reward has the SRM term."""

    name: str
    onnx: str
    changes: dict[str, Any]  # PPOConfig fields; "total_steps" as a multiple of the preset's (steps_share)
    use_srm: bool = True
    steps_share: float = 1.0
    per_seed: bool = False  # trained once per training seed with --seeds

    def ppo(self, preset: Preset, seed: int) -> PPOConfig:
        steps = max(1, round(preset.ppo.total_steps * self.steps_share))
        return dataclasses.replace(preset.ppo, **self.changes, seed=seed, total_steps=steps)


# the pointing heads start at 99 % "no residual" (the Kalman-PID's pointing is what the gimbal allows), the zoom head
# at 35 % (logit 0.75). On the world model whose reported area follows the track's expected size and has each frame's
# own noise (policy_export.detection.fit_frame_noise), (6, 6, 0.75) learns a zoom residual with a higher mean p than
# the Kalman-PID's in the full simulator in every scenario probed (docs/experiments/kurl_plus_variants.py, 12 episodes
# each, training seed 0: random/none, random/uav, s_curve/both, rectilinear/vehicle). Over 5 training seeds 3 do so
# (`just eval`: better in 10 of 10 normal-scenario episodes), and what they learn is a faster zoom on an episode's
# first 5-8 steps (docs/experiments/greedy_residual_probe.py); 2 never leave the prior. (6, 6, 1.5) never left the
# prior on the earlier world models, and (6, 6, 0.75) on them zoomed in through vibration until clutter took the track
_PLUS = {"layout": KALMAN_RESIDUAL.name, "hold_logit": (6.0, 6.0, 0.75)}
POLICIES = (
    PolicyRun("kurl", "kurl_policy.onnx", {"layout": PAPER.name}, per_seed=True),
    PolicyRun("nosrm", "kurl_nosrm.onnx", {"layout": PAPER.name}, use_srm=False, steps_share=1 / 3),
    PolicyRun("kurl_plus", "kurl_plus.onnx", _PLUS, steps_share=0.5, per_seed=True),
)
# kurl_plus with one ingredient left out, each: no Kalman prior (the same levels as steps from the measured gimbal),
# no tracker state in the observation, no SRM reward, no "start at the prior" initialisation
ABLATIONS = (
    PolicyRun("kurl_plus-no_prior", "ablations/kurl_plus-no_prior.onnx", {"layout": FOV_STEPS.name}, steps_share=0.5),
    PolicyRun("kurl_plus-paper_obs", "ablations/kurl_plus-paper_obs.onnx",
              {**_PLUS, "layout": KALMAN_RESIDUAL_PAPER_OBS.name}, steps_share=0.5),
    PolicyRun("kurl_plus-no_srm", "ablations/kurl_plus-no_srm.onnx", _PLUS, use_srm=False, steps_share=0.5),
    PolicyRun("kurl_plus-uniform_start", "ablations/kurl_plus-uniform_start.onnx", {**_PLUS, "hold_logit": 0.0},
              steps_share=0.5),
)  # fmt: skip
METHOD_OF_RUN = {"kurl": "kurl", "nosrm": "kurl_nosrm", "kurl_plus": "kurl_plus"}


@dataclass(frozen=True)
class Preset:
    """Sizes of one run of the chain. `default` is the committed policy's; `tiny` runs in seconds (tests)."""

    srm_samples: int
    correction_samples: int
    detection_samples: int
    ppo: PPOConfig  # kurl's; the other runs scale its total_steps (PolicyRun.steps_share)
    eval_episodes: int
    srm_epochs: int = 40
    correction_epochs: int = 60
    detection_epochs: int = 60
    detection_flights: int = 96  # simulator episodes whose frames join the detection model's data (closed loop)
    detection_check_episodes: int = 24  # episodes per zoom the real tracker flies in the detection rate check (the
    # world model 40 times as many)
    dataset_workers: int = 2
    episode_steps: int | None = None  # override of cfg.time.episode_steps (tiny only)
    select_every: int = 2  # iterations between evaluations for the best-policy selection
    select_from: float = 0.4  # ... from this fraction of the run on
    select_episodes: int = 100  # per scenario, each time an iterate is scored
    seed_select_episodes: int = 1_000  # per scenario, once per seed for the seed that ships: at 100 the seeds' scores
    # differ by less than the episodes' noise (docs/experiments/seed_selection_episodes.py), at 1,000 they take 8 s a seed
    workers: int = 2  # PPO runs at once, each in its own process (1: one after another, in this process)


PRESETS = {
    "default": Preset(
        srm_samples=24_000,
        correction_samples=8_000,
        detection_samples=DETECTION_SAMPLES,
        ppo=PPOConfig(total_steps=6_000_000, num_envs=512, lr_actor=1e-3, lr_critic=1e-3),
        eval_episodes=200,
    ),
    "tiny": Preset(
        srm_samples=400,
        correction_samples=200,
        detection_samples=300,
        detection_epochs=2,
        detection_flights=2,
        detection_check_episodes=2,
        ppo=PPOConfig(
            total_steps=2 * 16 * 32,
            num_envs=16,
            rollout_steps=32,
            segment_len=16,
            minibatch_segments=16,
            epochs=1,
            hidden=16,
            checkpoint_every=1,
        ),
        eval_episodes=4,
        srm_epochs=2,
        correction_epochs=2,
        dataset_workers=1,
        episode_steps=160,  # still past the end of the paper's signal loss (LOSS_END)
        select_every=1,
        select_episodes=4,
        seed_select_episodes=4,
        workers=1,
    ),
}


# ----------------------------------------------------------------------------------------------------------------
# the data stages
# ----------------------------------------------------------------------------------------------------------------
def _dataset_part(kind: str, n: int, seed: int) -> dict[str, np.ndarray]:
    """One worker's share of a rendered data set, "srm" or "detection" (a top-level function: it runs in a spawned
    process); its per-sample arrays."""
    if kind == "srm":
        from policy_export.datasets import make_srm_dataset

        data = make_srm_dataset(n, load_config(), np.random.default_rng(seed))
    else:
        from policy_export.detection_dataset import make_detection_dataset

        data = make_detection_dataset(n, load_config(), np.random.default_rng(seed))
    return {key: value for key, value in data.items() if value.ndim > 0}


def _flights_part(cfg: KurlConfig, episodes: int, seed: int) -> dict[str, np.ndarray]:
    """One worker's share of the detection model's closed-loop frames (a top-level function: it runs in a spawned
    process)."""
    from policy_export.closed_loop_frames import closed_loop_frames

    return closed_loop_frames(cfg, [(m, d) for m in MOTIONS for d in DISTURBANCES], episodes, seed)


def _in_processes(part: Any, args: list[tuple[Any, ...]]) -> list[dict[str, np.ndarray]]:
    """part(*a) for each of `args`, one spawned process each (in this process for one); the non-empty results."""
    if not args:
        return []
    if len(args) == 1:
        parts = [part(*args[0])]
    else:
        # spawn, not fork: this process may already hold onnxruntime or torch threads, which a fork does not copy
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(len(args), mp_context=multiprocessing.get_context("spawn")) as pool:
            parts = list(pool.map(part, *zip(*args)))
    return [p for p in parts if p]


def _concatenate(parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    return {key: np.concatenate([p[key] for p in parts]) for key in parts[0]} if parts else {}


def _shares(n: int, workers: int) -> list[int]:
    return [n // workers + (1 if w < n % workers else 0) for w in range(workers)]


def build_closed_loop_frames(cfg: KurlConfig, episodes: int, seed: int, workers: int) -> dict[str, np.ndarray]:
    """The frames the tracker read in `episodes` simulator episodes of the Kalman-PID and of random zoom residuals
    on it, every motion × disturbance (policy_export.closed_loop_frames), episode seeds from `seed`; the episodes split
    over processes (the same frames for any split)."""
    shares = _shares(episodes, workers)
    return _concatenate(_in_processes(_flights_part, [(cfg, share, seed + sum(shares[:w]))
                                                      for w, share in enumerate(shares) if share]))  # fmt: skip


def build_dataset(kind: str, n: int, seed: int, workers: int, seed_offset: int = 0) -> dict[str, np.ndarray]:
    """A rendered data set ("srm": recognizer-labelled, "detection": labelled by the camera's tracker); rendering is
    the slow part, so it is split over processes.

    Each worker draws from its own seed (seed·1000 + seed_offset + worker), so the data set depends on the worker
    count.
    """
    return _concatenate(_in_processes(_dataset_part, [(kind, share, seed * 1000 + seed_offset + w)
                                                      for w, share in enumerate(_shares(n, workers))]))  # fmt: skip


@dataclass
class Stage:
    name: str
    wall_s: float
    note: str = ""


@dataclass(frozen=True)
class PolicyJob:
    """One PPO run for one training seed, and where it writes."""

    run: PolicyRun
    seed: int
    onnx_path: Path
    run_dir: Path
    label: str  # its stages' name: the run's, and the seed's with --seeds


class Chain:
    """The stages of `just train`, each writing its artefact under `out`; `resume` reuses finished ones. `seeds`
    training seeds for the per-seed policies; `ablations`: the kurl_plus ablations too."""

    def __init__(
        self,
        preset: Preset,
        out: Path,
        seed: int = 0,
        resume: bool = False,
        progress: bool = True,
        cfg: KurlConfig | None = None,
        seeds: int = 1,
        ablations: bool = False,
        pool: SweepPool | None = None,
        compare_features: bool = False,
    ) -> None:
        self.preset, self.out, self.resume, self.progress = preset, out, resume, progress
        self.pool = pool  # where the PPO runs go (default: a local pool of preset.workers; one: in this process)
        self.data_seed = seed  # the data stages' (and a single-seed run's training seed)
        self.seeds = list(range(seed, seed + seeds))
        self.ablations = ablations
        self.compare_features = compare_features  # the detection model's alternative feature sets too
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
        reused = self._reused("srm", path, SrmNumpy.load, start)
        if reused is not None:
            return reused
        data = build_dataset("srm", self.preset.srm_samples, self.data_seed, self.preset.dataset_workers)
        self._stage(
            "srm dataset",
            start,
            f"{len(data['labels'])} recognizer-labelled frames, mean p̄ {float(np.mean(data['labels'])):.3f}",
        )
        start = time.perf_counter()
        model, metrics = train_srm(
            data["features"], data["labels"], SrmTrainConfig(epochs=self.preset.srm_epochs), seed=self.data_seed
        )
        srm = SrmNumpy.from_torch(model)
        srm.save(path)
        self.metrics["srm"] = {k: v for k, v in metrics.items() if k != "train_mae_history"}
        self._stage(
            "srm", start, f"held-out MAE {metrics['holdout_mae']:.4f} (a constant: {metrics['constant_mae']:.4f})"
        )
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
        reused = self._reused("correction", path, CorrectionNumpy.load, start)
        if reused is not None:
            return reused
        samples = collect_gimbal_samples(
            self.preset.correction_samples, self.cfg, np.random.default_rng(self.data_seed + 1)
        )
        model, metrics = train_correction(
            samples, CorrectionTrainConfig(epochs=self.preset.correction_epochs), seed=self.data_seed, config=self.cfg
        )
        correction = CorrectionNumpy.from_torch(model)
        correction.save(path)
        self.metrics["correction"] = {k: v for k, v in metrics.items() if k != "train_loss_history"}
        interior, corrected = metrics["holdout_mae_interior"], metrics["holdout_mae_corrected"]
        self._stage(
            "correction",
            start,
            "held-out MAE yaw {:.3f}° → {:.3f}°, zoom {:.2f}x → {:.2f}x".format(
                interior["yaw_deg"], corrected["yaw_deg"], interior["zoom"], corrected["zoom"]
            ),
        )
        return correction

    def detection(self) -> Any:
        """The detection model: rendered frames labelled by the camera's tracker and the frames it read in flown
        simulator episodes (policy_export.closed_loop_frames), the fit, the world model's detection rate against zoom
        next to the real tracker's on the same episodes, and the model on the frames of the Kalman-PID's closed loop
        in the simulator on other seeds (policy_export.detection_check.closed_loop_calibration)."""
        from policy_export.detection import DetectionNumpy, DetectionTrainConfig, train_detection_model
        from policy_export.detection_check import closed_loop_calibration, compare_detection_rates

        path = self.out / "detection.npz"
        start = time.perf_counter()
        reused = self._reused("detection", path, DetectionNumpy.load, start)
        if reused is not None:
            return reused
        p = self.preset
        data = build_dataset("detection", p.detection_samples, self.data_seed, p.dataset_workers, DETECTION_SEED_OFFSET)
        self._stage(
            "detection dataset",
            start,
            f"{len(data['label'])} frames labelled by the camera's tracker, its "
            f"report the vehicle in {100 * float(np.mean(data['label'])):.0f} %",
        )
        start = time.perf_counter()
        flight_seed = FLIGHT_SEED + SEED_STRIDE * self.data_seed
        assert disjoint_from_evaluation([flight_seed]) and p.detection_flights <= SEED_STRIDE
        flown = build_closed_loop_frames(self.cfg, p.detection_flights, flight_seed, p.dataset_workers)
        n_flown = len(flown.get("label", ()))
        self._stage(
            "detection flights",
            start,
            f"{n_flown} frames of {p.detection_flights} simulator episodes "
            f"(Kalman-PID and zoom residuals), the report the vehicle in "
            f"{100 * float(np.mean(flown['label'])) if n_flown else math.nan:.1f} %",
        )
        start = time.perf_counter()
        model, metrics = train_detection_model(
            data,
            self.cfg,
            DetectionTrainConfig(epochs=p.detection_epochs),
            seed=self.data_seed,
            compare=self.compare_features,
            closed_loop=flown,
        )
        metrics["closed_loop_frames"] = n_flown
        model.save(path)
        rates = compare_detection_rates(
            self.cfg, model, episodes=p.detection_check_episodes, world_model_episodes=40 * p.detection_check_episodes
        )
        metrics["rate_against_zoom"] = [dataclasses.asdict(r) for r in rates]
        calibration = closed_loop_calibration(self.cfg, model, max(1, p.detection_check_episodes // 4),
                                              CHECK_SEED + CLOSED_LOOP_SEED_OFFSET)  # fmt: skip
        metrics["closed_loop"] = [dataclasses.asdict(c) for c in calibration]
        self.metrics["detection"] = metrics
        scores = metrics["holdout"]
        rate_note = ", ".join(f"{r.zoom:.0f}x {r.world_model:.2f}/{r.tracker:.2f}" for r in rates)
        loop_note = ", ".join(f"{c.motion}/{c.disturbance} {c.predicted:.3f}/{c.observed:.3f}" for c in calibration)
        self._stage(
            "detection",
            start,
            "held-out log-loss {:.3f} (zoom alone {:.3f}, a constant {:.3f}); reported "
            "rate, world model/tracker: {}; in closed loop (the Kalman-PID in the simulator): {}".format(
                scores["chosen"]["log_loss"],
                scores["zoom alone"]["log_loss"],
                scores["constant"]["log_loss"],
                rate_note,
                loop_note,
            ),
        )
        return model

    def _reused(self, stage: str, path: Path, load: Callable[[Path], Any], start: float) -> Any:
        """Resuming, the finished artefact at `path`, loaded; None to build it: not resuming, not there, or damaged (a
        run killed while writing it, a bad copy), which is said and rebuilt rather than failing the chain."""
        if not (self.resume and path.exists()):
            return None
        try:
            model = load(path)
        except Exception as exc:  # numpy and zipfile raise their own types for damaged files
            print(f"[{stage}] {path} cannot be loaded ({type(exc).__name__}: {exc}): building it again",
                  file=sys.stderr, flush=True)  # fmt: skip
            return None
        self._stage(stage, start, f"reused {path}")
        return model

    # -- the policies ---------------------------------------------------------------------------------------------
    def jobs(self) -> list[PolicyJob]:
        """Every PPO run of this chain, the longest first (they share the workers)."""
        jobs = []
        many = len(self.seeds) > 1
        for run in (*POLICIES, *(ABLATIONS if self.ablations else ())):
            for seed in self.seeds if run.per_seed else self.seeds[:1]:
                if many and run.per_seed:
                    base = self.out / "seeds" / f"seed{seed}"
                    jobs.append(PolicyJob(run, seed, base / run.onnx, base / "checkpoints" / run.name,
                                          f"{run.name} seed {seed}"))  # fmt: skip
                else:
                    jobs.append(
                        PolicyJob(run, seed, self.out / run.onnx, self.out / "checkpoints" / run.name, run.name)
                    )
        return sorted(jobs, key=lambda j: -j.run.steps_share)

    def policy(self, job: PolicyJob, srm: Any, correction: Any, detection: Any) -> dict[str, Any]:
        """Train one PPO run in the world model (resuming its checkpoint with --resume), export its selected iterate to
        its ONNX file; what it did (stages, selection)."""
        from policy_export.export import export_policy

        run, seed = job.run, job.seed
        start = time.perf_counter()
        ppo_cfg = run.ppo(self.preset, seed)
        scenario = training_scenario()
        env_seed, validation_seed = TRAIN_SEED + SEED_STRIDE * seed, VALIDATION_SEED + SEED_STRIDE * seed
        assert disjoint_from_evaluation([env_seed, validation_seed, validation_seed + 1])
        train_config = {
            "ppo": dataclasses.asdict(ppo_cfg),
            "scenario": dataclasses.asdict(scenario),
            "use_srm": run.use_srm,
            "reward": dataclasses.asdict(self.cfg.reward),
            "correction_model": correction is not None,
            "detection_model": detection is not None,
            "seed": seed,
            "env_seed": env_seed,
            "validation_seed": validation_seed,
            "run": run.name,
        }
        env = WorldModel(
            ppo_cfg.num_envs,
            self.cfg,
            scenario,
            srm=srm,
            correction=correction,
            detection=detection,
            use_srm=run.use_srm,
            seed=env_seed,
            layout=LAYOUTS[ppo_cfg.layout],
        )
        ppo = PPO(env, ppo_cfg, out_dir=job.run_dir, train_config=train_config)
        checkpoint, best_path = job.run_dir / "checkpoint.pt", job.run_dir / "best.pt"
        if self.resume and checkpoint.exists():
            ppo.load(checkpoint)
        else:
            for stale in (job.run_dir / "train_log.csv", best_path):  # a fresh run starts a fresh curve and selection
                stale.unlink(missing_ok=True)
        iterations = math.ceil(ppo_cfg.total_steps / (ppo_cfg.num_envs * ppo_cfg.rollout_steps))
        best = BestPolicy(
            ppo,
            self.cfg,
            srm,
            correction,
            detection,
            best_path,
            self.preset.select_every,
            max(1, int(self.preset.select_from * iterations)),
            self.preset.select_episodes,
            seed=validation_seed,
        )
        history = ppo.train(progress=self.progress, on_iteration=best)
        last = history[-1] if history else None
        best.load_best()
        train_config.update(selected_iteration=best.iteration, selection_score=best.score)
        label = job.label
        self._stage(
            f"ppo {label}",
            start,
            f"{ppo.global_step:,} steps"
            + (
                f", {last.steps / max(last.wall_s, 1e-9):,.0f} steps/s, last reward {last.reward_mean:+.4f}, "
                f"p {last.env.get('p', math.nan):.2f}"
                if last
                else ""
            )
            + f"; best of the second half: iteration {best.iteration} (score {best.score:.2f})",
        )
        start = time.perf_counter()
        report = export_policy(
            ppo.model, job.onnx_path, self.cfg, train_config, srm=srm, correction=correction, detection=detection
        )
        assert report is not None
        self._stage(
            f"export {label}",
            start,
            f"{job.onnx_path.name}: closed-loop parity {report.closed_loop_episodes} x "
            f"{report.closed_loop_steps} steps, {report.closed_loop_action_mismatches} mismatches "
            f"({report.closed_loop_ties} with a tie), "
            f"single-step max |Δlogits| {report.single_step_max_abs_logits:.1e}",
        )
        return {
            "run": run.name,
            "seed": seed,
            "onnx": str(job.onnx_path),
            "selection_score": best.score,
            "selected_iteration": best.iteration,
        }

    def run(self) -> dict[str, EvalResult]:
        t0 = time.perf_counter()
        srm = self.srm()
        correction = self.correction()
        detection = self.detection()
        jobs = self.jobs()
        pool = self.pool or SweepPool.local(self.preset.workers)
        local_cpus = pool.cpus if pool.cpus is not None else os.cpu_count() or 1  # SweepPool.local(None): every core
        if pool.kind == "ray" or (len(jobs) > 1 and local_cpus > 1):
            done = self.policies_on(pool, jobs)
        else:
            done = [self.policy(job, srm, correction, detection) for job in jobs]
        self.metrics["policies"] = done
        if len(self.seeds) > 1:
            self.metrics["seed_selection"] = self.select_seeds(done, srm, correction, detection)
        from policy_export.export import evaluate_policy_file

        start = time.perf_counter()
        results = {}
        for run in POLICIES:
            layout = LAYOUTS[run.ppo(self.preset, 0).layout]
            results[METHOD_OF_RUN[run.name]] = evaluate_policy_file(self.out / run.onnx, self.cfg, srm, correction,
                                                                    detection, self.preset.eval_episodes, CHECK_SEED,
                                                                    layout)  # fmt: skip
        self._stage("evaluation", start, f"{self.preset.eval_episodes} episodes per scenario, ONNX Runtime")
        total = time.perf_counter() - t0
        report = {
            "wall_s": total,
            "stages": [dataclasses.asdict(s) for s in self.stages],
            "metrics": self.metrics,
            "evaluation": {k: v.as_dict() for k, v in results.items()},
        }
        report_path = self.out / "checkpoints" / "train_report.json"  # beside the other uncommitted artefacts
        report_path.parent.mkdir(parents=True, exist_ok=True)
        report_path.write_text(json.dumps(report, indent=1, default=str))
        if self.progress:
            print_table(results, total)
        return results

    def policies_on(self, pool: SweepPool, jobs: list[PolicyJob]) -> list[dict[str, Any]]:
        """The PPO runs as sweep tasks (policy_export.sweep: a local process pool or Ray), each given the data stages'
        models and, with --resume, its run folder as bytes; what a task makes is written here, where it belongs."""
        models = {name: (self.out / name).read_bytes() for name in MODEL_FILES}
        tasks = []
        for job in jobs:
            run_files = folder_files(job.run_dir) if self.resume and job.run_dir.is_dir() else {}
            tasks.append(Task(f"ppo {job.label}", train_policy_task,
                              (self.preset, self.cfg, self.data_seed, self.resume, job, models, run_files),
                              cost=job.run.steps_share))  # fmt: skip
        if self.progress:
            print(f"[ppo] {len(tasks)} runs as tasks on the {pool.describe()}", flush=True)

        def store(task: Task, outcome: PolicyOutcome) -> None:
            job = task.args[4]
            write_folder_files(job.run_dir, outcome.run_files)
            job.onnx_path.parent.mkdir(parents=True, exist_ok=True)
            job.onnx_path.write_bytes(outcome.onnx)
            for stage in outcome.stages:
                self.stages.append(stage)
                if self.progress:
                    print(f"[{stage.name}] {stage.wall_s:.1f} s  {stage.note} (a task)", flush=True)

        return [outcome.summary for outcome in run_tasks(tasks, pool, on_result=store)]

    def select_seeds(self, done: list[dict[str, Any]], srm: Any, correction: Any, detection: Any) -> dict[str, Any]:
        """The selection rule over training seeds: per per-seed policy, the seed whose exported policy scores best
        (`selection_score`) on the same validation episodes as every other seed's (SEED_SELECTION_SEED); its file is
        copied to the output folder (what `just hil` and `just eval` fly). Each run's own validation seeds, which
        picked its iterate, are not comparable across seeds: the Kalman-PID itself scores 1.41 to 2.96 on those of
        five training seeds."""
        from policy_export.export import evaluate_policy_file

        assert disjoint_from_evaluation([SEED_SELECTION_SEED, SEED_SELECTION_SEED + 1])
        picked = {}
        episodes = self.preset.seed_select_episodes
        for run in POLICIES:
            if not run.per_seed:
                continue
            rows = sorted((d for d in done if d["run"] == run.name), key=lambda d: d["seed"])
            layout = LAYOUTS[run.ppo(self.preset, 0).layout]
            scores = {}
            for d in rows:
                result = evaluate_policy_file(Path(d["onnx"]), self.cfg, srm, correction, detection, episodes,
                                              SEED_SELECTION_SEED, layout)  # fmt: skip
                scores[d["seed"]] = selection_score(result)
            best = min(rows, key=lambda d: (scores[d["seed"]], d["seed"]))
            shutil.copyfile(best["onnx"], self.out / run.onnx)
            picked[run.name] = {"seed": best["seed"],
                                "rule": f"lowest selection score on the common selection seeds ({SEED_SELECTION_SEED}, "
                                        f"{episodes} episodes per scenario)",
                                "scores": {str(seed): score for seed, score in scores.items()},
                                "own_validation_scores": {str(d["seed"]): d["selection_score"] for d in rows}}  # fmt: skip
        path = self.out / "seeds" / "selection.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(picked, indent=1))
        return picked


@dataclass(frozen=True)
class PolicyOutcome:
    """What one PPO task made: Chain.policy's summary, its stages, the ONNX file and its run folder's files."""

    summary: dict[str, Any]
    stages: list[Stage]
    onnx: bytes
    run_files: dict[str, bytes]  # checkpoint.pt, best.pt, train_log.csv (folder_files)


def train_policy_task(
    preset: Preset,
    cfg: KurlConfig,
    data_seed: int,
    resume: bool,
    job: PolicyJob,
    models: dict[str, bytes],
    run_files: dict[str, bytes],
) -> PolicyOutcome:
    """One PPO run as a sweep task: a pure function of its arguments (the data stages' model files and, resuming, the
    run folder's files as bytes), trained in a folder of its own; it writes nothing the caller reads."""
    from policy_export.correction import CorrectionNumpy
    from policy_export.detection import DetectionNumpy
    from policy_export.srm import SrmNumpy

    with tempfile.TemporaryDirectory(prefix="kurl-ppo-") as tmp:
        folder = Path(tmp)
        for name, data in models.items():
            (folder / name).write_bytes(data)
        local = dataclasses.replace(job, onnx_path=folder / job.onnx_path.name, run_dir=folder / "run")
        write_folder_files(local.run_dir, run_files)
        chain = Chain(preset, folder, data_seed, resume, progress=False, cfg=cfg)
        summary = chain.policy(
            local,
            SrmNumpy.load(folder / "srm.npz"),
            CorrectionNumpy.load(folder / "correction.npz"),
            DetectionNumpy.load(folder / "detection.npz"),
        )
        return PolicyOutcome(
            {**summary, "onnx": str(job.onnx_path)},
            chain.stages,
            local.onnx_path.read_bytes(),
            folder_files(local.run_dir),
        )


def folder_files(folder: Path) -> dict[str, bytes]:
    """Every file under `folder`, by its path relative to it."""
    return {f.relative_to(folder).as_posix(): f.read_bytes() for f in sorted(folder.rglob("*")) if f.is_file()}


def write_folder_files(folder: Path, files: dict[str, bytes]) -> None:
    """folder_files' inverse: the files written under `folder`, which is created."""
    folder.mkdir(parents=True, exist_ok=True)
    for name, data in files.items():
        (folder / name).parent.mkdir(parents=True, exist_ok=True)
        (folder / name).write_bytes(data)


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
        (
            f"Ro % (loss at {PAPER_SIGNAL_LOSS.start_step} for {PAPER_SIGNAL_LOSS.steps} steps)",
            lambda r: f"{r.ro_percent:.2f}",
        ),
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
    parser.add_argument("--seed", type=int, default=0, help="the data stages' seed and the first training seed")
    parser.add_argument("--seeds", type=int, default=1, help="training seeds of kurl and kurl_plus (default 1)")
    parser.add_argument("--ablations", action="store_true", help="also train the ablations of kurl_plus")
    parser.add_argument("--resume", action="store_true", help="reuse finished stages, continue PPO checkpoints")
    parser.add_argument(
        "--compare-detection-features",
        action="store_true",
        help="also fit the detection model on each alternative of policy_export.detection.FEATURE_SETS "
        "and report their held-out scores (3 minutes more)",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bars or table")
    add_pool_arguments(
        parser,
        "PPO runs at once on the local process pool or a local Ray instance, one CPU each "
        "(default: the preset's, 2; 1 runs them one after another in this process)",
    )
    args = parser.parse_args(argv)
    if args.seeds < 1:
        parser.error("--seeds must be at least 1")
    error = pool_argument_error(args)
    if error:
        parser.error(error)
    preset = PRESETS[args.preset]
    pool = pool_from_arguments(args, default_cpus=preset.workers)
    try:
        Chain(
            preset,
            Path(args.out),
            args.seed,
            args.resume,
            progress=not args.quiet,
            seeds=args.seeds,
            ablations=args.ablations,
            pool=pool,
            compare_features=args.compare_detection_features,
        ).run()
    except SweepError as exc:
        print(f"train: {exc}\ntrain: the finished runs are kept; --resume continues", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
