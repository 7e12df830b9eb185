"""A probe, not product code: ONNX policies of the residual layout flown greedily in the world model (models/'s SRM,
correction and detection models) on validation episodes of random/none, the same episodes for each: mean p, lost
frames, the episodes that lose more than a fifth of their frames, and the first policy against each other one,
paired by episode.

    .venv/bin/python docs/experiments/world_model_episodes.py runs/kurl_plus_iterate1.onnx runs/kurl_plus_iterate10.onnx
        [--episodes 400] [--seed 2000001] [--trace 182] [--persistence 0.3]

`--trace E` prints episode E's steps around its first lost frame for each policy (tracked, the target in the image,
zoom, the tracker's state, CLE, p).

The default seed is the selection's normal-scenario episodes of training seed 0 (policy_export.validation.evaluate:
VALIDATION_SEED + 1). Measured (2026-12-25): docs/world_model_fidelity.md, "The faster zoom in the simulator".
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))


def _trace(truth: dict[str, np.ndarray], episode: int, before: int = 4, after: int = 30) -> None:
    tracked = truth["tracked"][:, episode]
    if tracked.all():
        print(f"  episode {episode}: no frame lost")
        return
    first = int(np.argmax(~tracked))
    print(f"  episode {episode}: {100 * (1 - tracked.mean()):.1f} % lost, the first at step {first}")
    for k in range(max(0, first - before), min(len(tracked), first + after)):
        print(f"  {k:3d} tracked {int(tracked[k])} in image {int(truth['visible'][k, episode])} "
              f"zoom {truth['zoom'][k, episode]:6.1f} tracker state {int(truth['tracker_state'][k, episode])} "
              f"cle {truth['cle_px'][k, episode]:6.1f} px p {truth['p'][k, episode]:.3f}")  # fmt: skip


TRUTH_KEYS = ("p", "tracked", "visible", "zoom", "tracker_state", "cle_px")


def world_model_truth(
    policy: Path,
    episodes: int,
    seed: int = 2_000_001,
    persistence: float | None = None,
    scene_time_s: float | None = None,
) -> dict[str, np.ndarray]:
    """Per-step truth [steps, episodes] (TRUTH_KEYS) of an ONNX policy of the residual layout flown greedily in the
    world model (models/'s learnt parts) on `episodes` of random/none from `seed`. `persistence` replaces the
    detection model's fitted ρ, `scene_time_s` policy_export.camera_report.SCENE_TIME_S (the scene latent's time
    constant, an assumption)."""
    from benchmarks.learning import trained_models
    from firmware_sim.controllers.onnx_policy import open_session
    from kurl_msgs.config import load_config
    from kurl_msgs.layout import KALMAN_RESIDUAL
    from policy_export import camera_report
    from policy_export.export import onnx_hidden_shape
    from policy_export.rollout import GreedyPolicy, fly, onnx_step
    from policy_export.validation import InfoRecorder
    from policy_export.world_model import WorldModel, evaluation_scenario

    cfg = load_config()
    srm, correction, detection = trained_models(cfg)  # exits with the reason when one is missing
    if persistence is not None:
        detection.persistence_rho = persistence
    session = open_session(policy)
    steps = cfg.time.episode_steps
    recorder = InfoRecorder(TRUTH_KEYS, steps, episodes)
    assumed_scene_time = camera_report.SCENE_TIME_S
    if scene_time_s is not None:
        camera_report.SCENE_TIME_S = scene_time_s  # read when the world model builds its reports
    try:
        env = WorldModel(episodes, cfg, evaluation_scenario("random", "none"), srm=srm, correction=correction,
                         detection=detection, early_termination=False, seed=seed, layout=KALMAN_RESIDUAL)  # fmt: skip
        fly(env, GreedyPolicy(onnx_step(session), onnx_hidden_shape(session), episodes, env.layout), steps, recorder)
    finally:  # the next rollout in this process gets the assumed constant again
        camera_report.SCENE_TIME_S = assumed_scene_time
    truth = recorder.arrays
    truth["tracked"] = truth["tracked"].astype(bool)
    return truth


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("policies", nargs="+", type=Path)
    p.add_argument("--episodes", type=int, default=400)
    p.add_argument("--seed", type=int, default=2_000_001)
    p.add_argument("--trace", type=int, default=None, help="an episode to print step by step around its first loss")
    p.add_argument("--persistence", type=float, default=None, help="the detection model's ρ instead of the fitted one")
    args = p.parse_args()
    runs = []
    for path in args.policies:
        truth = world_model_truth(path, args.episodes, args.seed, args.persistence)
        lost, mean_p = 100.0 * (1.0 - truth["tracked"].mean(axis=0)), truth["p"].mean(axis=0)
        runs.append((lost, mean_p))
        worst = sorted(np.round(lost[lost > 20], 1).tolist(), reverse=True)
        print(f"{path}: mean p {mean_p.mean():.4f}, lost {lost.mean():.2f} %, episodes > 20 % lost: {worst}")
        if args.trace is not None:
            _trace(truth, args.trace)
    base_lost, base_p = runs[0]
    for path, (lost, mean_p) in zip(args.policies[1:], runs[1:]):
        print(f"{path} against {args.policies[0]}: mean p higher in {(mean_p > base_p).sum()} of {args.episodes} "
              f"episodes, lower in {(mean_p < base_p).sum()}; more than 0.5 % of the frames more lost in "
              f"{(lost > base_lost + 0.5).sum()}, less in {(lost < base_lost - 0.5).sum()}")  # fmt: skip


if __name__ == "__main__":
    main()
