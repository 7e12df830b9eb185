"""Where a KURL+ policy's greedy zoom residual is not "hold": per policy file and scenario, in the world model, the
share of steps it zooms, the steps of the episode it does so on, the levels it uses, and how far the hold level's
probability is above the best other level's (the greedy action is the argmax, so a small margin is a fragile one).

    python docs/experiments/greedy_residual_probe.py --models models models/seeds/seed*/kurl_plus.onnx

Measured on `just train --seeds 5 --ablations` of 2026-12-22 (runs/r13, the committed models; 256 environments, one
episode each): seeds 0, 3 and 4 zoom × e^0.3 on nearly every environment's first 5-8 steps (then on under 2 % of the
steps) and hold everywhere else, the same in random/none, random/uav and s_curve/both: PPO learnt to zoom in faster at the start
than the Kalman-PID's schedule, not a residual that depends on the state. Seeds 1 and 2 never leave hold (seed 2's
P(hold) 0.62, seed 1's 0.35 against 0.32 for the next level). The pointing heads hold on every step of every seed.
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from pathlib import Path

import numpy as np

from firmware_sim.controllers.onnx_policy import open_session
from kurl_msgs.config import load_config
from kurl_msgs.layout import KALMAN_RESIDUAL
from policy_export.correction import CorrectionNumpy
from policy_export.detection import DetectionNumpy
from policy_export.export import onnx_hidden_shape
from policy_export.rollout import GreedyPolicy, PolicyStep, fly, onnx_step
from policy_export.srm import SrmNumpy
from policy_export.world_model import Scenario, WorldModel

SCENARIOS = (("random", "none"), ("random", "uav"), ("s_curve", "both"))
ZOOM_HEAD = 2


def zoom_figures(logits: np.ndarray) -> dict[str, object]:
    """The zoom head's greedy choices and margins from logits [T, N, heads, levels]."""
    hold = KALMAN_RESIDUAL.hold_index[ZOOM_HEAD]
    z = logits[:, :, ZOOM_HEAD]
    p = np.exp(z - z.max(-1, keepdims=True))
    p /= p.sum(-1, keepdims=True)
    greedy = z.argmax(-1)
    per_step = (greedy != hold).mean(axis=1)
    return {
        "zoom_steps_percent": 100.0 * float((greedy != hold).mean()),
        "steps_zooming": {int(t): round(float(v), 2) for t, v in enumerate(per_step) if v > 0.02},
        "levels_used": np.bincount(greedy.ravel(), minlength=z.shape[-1]).tolist(),
        "p_hold": float(p[..., hold].mean()),
        "p_best_other": float(np.delete(p, hold, axis=-1).max(-1).mean()),
        "pointing_steps_percent": 100.0 * float((logits[:, :, :ZOOM_HEAD].argmax(-1)
                                                 != np.array(KALMAN_RESIDUAL.hold_index[:ZOOM_HEAD])).mean()),
    }  # fmt: skip


def recording(policy_step: PolicyStep, logged: list[np.ndarray]) -> PolicyStep:
    """`policy_step` that also appends each step's logits to `logged`."""

    def step(obs: np.ndarray, prev: np.ndarray, h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        logits, h_out = policy_step(obs, prev, h)
        logged.append(logits)
        return logits, h_out

    return step


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--models", type=Path, required=True, help="srm.npz, correction.npz, detection.npz")
    parser.add_argument("--envs", type=int, default=256)
    parser.add_argument("--seed", type=int, default=777)
    parser.add_argument("policies", type=Path, nargs="+", help="kurl_plus-kalman-residual-v1 ONNX files")
    args = parser.parse_args()
    cfg = load_config()
    srm, correction = SrmNumpy.load(args.models / "srm.npz"), CorrectionNumpy.load(args.models / "correction.npz")
    detection = DetectionNumpy.load(args.models / "detection.npz")
    for path in args.policies:
        sess = open_session(path)
        logged: list[np.ndarray] = []
        step = recording(onnx_step(sess), logged)
        for motion, disturbance in SCENARIOS:
            logged.clear()
            env = WorldModel(
                args.envs,
                cfg,
                Scenario(motions=(motion,), disturbances=(disturbance,)),
                srm=srm,
                correction=correction,
                detection=detection,
                seed=args.seed,
                layout=KALMAN_RESIDUAL,
            )
            fly(
                env,
                GreedyPolicy(step, onnx_hidden_shape(sess), args.envs, KALMAN_RESIDUAL),
                cfg.time.episode_steps,
                episodes_ended=lambda done: None,
            )
            print(path, f"{motion}/{disturbance}", zoom_figures(np.stack(logged)))


if __name__ == "__main__":
    main()
