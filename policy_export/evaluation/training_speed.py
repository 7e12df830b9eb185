"""The training-speed experiment (the paper's Fig. 8): PPO from scratch in the world model and in the full
simulator, the same wall-clock budget each, run side by side (one core each), reward against time."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import sys
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path
from typing import Any

from kurl_msgs.config import DISTURBANCES, MOTIONS, KurlConfig, load_config
from policy_export.evaluation.jobs import EVAL_VERSION
from policy_export.evaluation.model_files import ModelFiles, file_digest

TRAIN_SPEED_ENVS = {"world_model": 256, "full_sim": 12}  # each environment's efficient batch: see `training_curve`


def training_curve(
    env_kind: str,
    budget_s: float,
    seed: int = 0,
    config_path: str | None = None,
    srm_path: str | None = None,
    correction_path: str | None = None,
) -> dict[str, Any]:
    """PPO (policy_export.ppo, one thread) for `budget_s` of wall-clock time; reward per iteration against time.

    The task is the same in both environments: every motion × disturbance, no signal loss, the paper's reward with
    early termination. The world model gets 256 environments (one batched step), the full simulator 12 (one per
    motion × disturbance; each is a JSBSim instance stepped in turn: more only lengthens an iteration). Every other
    hyperparameter is `just train`'s (policy_export.train.PRESETS["default"].ppo).
    """
    import torch

    from policy_export.ppo import PPO
    from policy_export.train import PRESETS

    cfg = load_config(config_path)
    torch.set_num_threads(1)
    n = TRAIN_SPEED_ENVS[env_kind]
    t_setup = time.perf_counter()
    env, rollout = _training_env(env_kind, n, cfg, seed, srm_path, correction_path)
    ppo_cfg = dataclasses.replace(
        PRESETS["default"].ppo, seed=seed, num_envs=n, rollout_steps=rollout, total_steps=10**12, torch_threads=1
    )
    ppo = PPO(env, ppo_cfg)
    setup_s = time.perf_counter() - t_setup
    curve = []
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < budget_s:
        ro, stats = ppo.collect()
        ppo.update(ro)
        curve.append(
            {
                "wall_s": round(time.perf_counter() - t0, 3),
                "steps": ppo.global_step,
                "reward_mean": stats["reward_mean"],
                "p": stats.get("env/p", math.nan),
                "episode_return": stats["episode_return"],
            }
        )
    if env_kind == "full_sim":
        env.close()
    steps = curve[-1]["steps"] if curve else 0
    return {
        "env": env_kind,
        "num_envs": n,
        "rollout_steps": rollout,
        "budget_s": budget_s,
        "setup_s": setup_s,
        "steps": steps,
        "steps_per_s": steps / max(curve[-1]["wall_s"], 1e-9) if curve else 0.0,
        "curve": curve,
    }


def _training_env(env_kind: str, n: int, cfg: KurlConfig, seed: int, srm_path: str | None,
                  correction_path: str | None) -> tuple[Any, int]:  # fmt: skip
    """The environment of one training-speed run and its rollout length."""
    if env_kind == "world_model":
        from policy_export.world_model import Scenario, WorldModel

        srm = correction = None
        if srm_path:
            from policy_export.srm import SrmNumpy

            srm = SrmNumpy.load(srm_path)
        if correction_path:
            from policy_export.correction import CorrectionNumpy

            correction = CorrectionNumpy.load(correction_path)
        scenario = Scenario(motions=MOTIONS, disturbances=DISTURBANCES)
        return WorldModel(n, cfg, scenario, srm=srm, correction=correction, seed=seed), 64
    from sim_bridge.vec_env import SimulatorVecEnv

    with _stdout_silenced():  # JSBSim prints a banner per instance from C++, to file descriptor 1
        return SimulatorVecEnv(n, cfg, seed=seed), 32


@contextlib.contextmanager
def _stdout_silenced() -> Iterator[None]:
    sys.stdout.flush()
    saved = os.dup(1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)


def run_training_speed(
    budget_s: float, cache: Path, config_path: str | None, models: ModelFiles, log: Callable[[str], None] = print
) -> dict[str, Any]:
    """Both training runs side by side (one core each), cached."""
    spec = {
        "version": EVAL_VERSION,
        "budget_s": budget_s,
        "srm": file_digest(models.srm),
        "correction": file_digest(models.correction),
        "envs": TRAIN_SPEED_ENVS,
    }
    path = cache / "training_speed.json"
    if path.exists():
        stored = json.loads(path.read_text())
        if stored.get("spec") == spec:
            log("eval: training speed cached")
            return stored
    log(f"eval: training speed, PPO for {budget_s:.0f} s in the world model and in the full simulator, side by side")
    with ProcessPoolExecutor(max_workers=2, mp_context=get_context("spawn")) as pool:
        srm, correction = (str(p) if p else None for p in (models.srm, models.correction))
        futures = {
            kind: pool.submit(training_curve, kind, budget_s, 0, config_path, srm, correction)
            for kind in ("world_model", "full_sim")
        }
        runs = {kind: f.result() for kind, f in futures.items()}
    result = {"spec": spec, "runs": runs}
    cache.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=1) + "\n")
    for kind, r in runs.items():
        log(
            f"eval: training in {kind}: {r['steps']} steps in {budget_s:.0f} s ({r['steps_per_s']:.0f} steps/s), "
            f"final reward {r['curve'][-1]['reward_mean']:+.4f}"
            if r["curve"]
            else f"eval: {kind}: no iteration"
        )
    return result
