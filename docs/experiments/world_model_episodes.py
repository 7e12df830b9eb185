"""A probe, not product code: ONNX policies of the residual layout flown greedily in the world model (models/'s SRM,
correction and detection models) on validation episodes of random/none, the same episodes for each: mean p, lost
frames, the episodes that lose more than a fifth of their frames, and the first policy against each other one,
paired by episode.

    .venv/bin/python docs/experiments/world_model_episodes.py runs/kurl_plus_iterate1.onnx runs/kurl_plus_iterate10.onnx
        [--episodes 400] [--seed 2000001]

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


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("policies", nargs="+", type=Path)
    p.add_argument("--episodes", type=int, default=400)
    p.add_argument("--seed", type=int, default=2_000_001)
    args = p.parse_args()

    from benchmarks.learning import training_models
    from firmware_sim.controllers.onnx_policy import open_session
    from kurl_msgs.config import load_config
    from kurl_msgs.layout import KALMAN_RESIDUAL
    from policy_export.export import onnx_hidden_shape
    from policy_export.rollout import onnx_step
    from policy_export.validation import greedy_truth
    from policy_export.world_model import WorldModel, evaluation_scenario

    cfg = load_config()
    srm, correction, detection, missing = training_models(cfg)
    if missing:
        raise SystemExit(f"the probe needs `just train`'s models{missing}")
    runs = []
    for path in args.policies:
        session = open_session(path)
        env = WorldModel(args.episodes, cfg, evaluation_scenario("random", "none"), srm=srm, correction=correction,
                         detection=detection, early_termination=False, seed=args.seed, layout=KALMAN_RESIDUAL)  # fmt: skip
        truth = greedy_truth(onnx_step(session), onnx_hidden_shape(session), env, cfg.time.episode_steps)
        lost, mean_p = 100.0 * (1.0 - truth["tracked"].mean(axis=0)), truth["p"].mean(axis=0)
        runs.append((lost, mean_p))
        worst = sorted(np.round(lost[lost > 20], 1).tolist(), reverse=True)
        print(f"{path}: mean p {mean_p.mean():.4f}, lost {lost.mean():.2f} %, episodes > 20 % lost: {worst}")
    base_lost, base_p = runs[0]
    for path, (lost, mean_p) in zip(args.policies[1:], runs[1:]):
        print(f"{path} against {args.policies[0]}: mean p higher in {(mean_p > base_p).sum()} of {args.episodes} "
              f"episodes, lower in {(mean_p < base_p).sum()}; more than 0.5 % of the frames more lost in "
              f"{(lost > base_lost + 0.5).sum()}, less in {(lost < base_lost - 0.5).sum()}")  # fmt: skip


if __name__ == "__main__":
    main()
