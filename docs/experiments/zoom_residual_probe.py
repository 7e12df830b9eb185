"""A probe, not product code: how much a fixed zoom residual on the Kalman-PID's command is worth, in the full
simulator and in the world model, on the same scenarios.

    .venv/bin/python docs/experiments/zoom_residual_probe.py [--episodes 8] [--wm-envs 200]

The residual is kurl_plus's own action space (kurl_msgs.layout.KALMAN_RESIDUAL): while the camera's tracker reports
the target (TRACKING), the zoom head takes the level +0.1 ("gentle", the setpoint × e^0.1) or +0.3 ("up"); every other
head and every other frame holds the Kalman-PID's command. In the world model it is flown as a kurl_plus policy whose
logits pick those levels; in the full simulator (in-process, no bus) on top of the onboard KalmanController. The two
backends disagreeing on it is the point: a policy trained in the world model cannot find what only the full simulator
rewards. Seeds: 7000 + i (full simulator), 123456 (world model); neither is an evaluation or training seed's range.
The world model's half needs `just train`'s models/srm.npz, correction.npz and detection.npz.
"""

from __future__ import annotations

import argparse
import math
import tempfile

import numpy as np
from scipy.stats import wilcoxon

from firmware_sim.controllers import KalmanController
from kurl_msgs.config import KurlConfig, load_config
from kurl_msgs.layout import KALMAN_RESIDUAL
from kurl_msgs.wire import TrackerState
from sim_bridge import metrics
from sim_bridge.simulator import Simulator

SCENARIOS = (("random", "none"), ("random", "uav"), ("s_curve", "both"))
RULES = {"kalman": None, "gentle": 3, "up": 4}  # the zoom head's level index: 0.1 and 0.3 of _ZOOM_RESIDUALS


def full_sim_episode(cfg: KurlConfig, seed: int, level: int | None) -> tuple[float, float, int | None]:
    """(mean p, lost frames %, first step with p ≥ 0.9) of one episode of the Kalman-PID plus the rule."""
    factor = None if level is None else math.exp(KALMAN_RESIDUAL.levels[2][level])
    with tempfile.TemporaryDirectory() as tmp:
        sim = Simulator(cfg, output_dir=tmp)
        sim.reset(seed=seed)
        controller = KalmanController(cfg)
        controller.reset(sim.camera_state(), sim.uav_state())
        p, tracked = [], []
        for _ in range(cfg.time.episode_steps):
            state = sim.camera_state()
            setpoint = np.array(controller.step(state, sim.uav_state()).setpoint, dtype=float)
            if factor is not None and state.tracker_state == TrackerState.TRACKING and state.target_valid:
                setpoint[3] = min(setpoint[3] * factor, cfg.camera.zoom_max)
            sim.prefetch()
            truth = sim.step(setpoint)
            p.append(sim.recognize())
            tracked.append(truth.tracked)
    return float(np.mean(p)), metrics.lost_frames_percent(np.array(tracked)), metrics.first_step_reaching(np.array(p))


def world_model_run(
    cfg: KurlConfig, models: tuple, motion: str, disturbance: str, level: int | None, envs: int
) -> tuple[float, float]:
    """(mean p, lost frames %) of the rule flown as a kurl_plus policy in the world model as `just train` builds it."""
    from policy_export.validation import greedy_truth
    from policy_export.world_model import WorldModel, evaluation_scenario

    srm, correction, detection = models
    names = KALMAN_RESIDUAL.obs_names
    i_tracking, i_visible = names.index("tracker_tracking"), names.index("visible")
    hold = KALMAN_RESIDUAL.hold_index

    def step(obs: np.ndarray, prev: np.ndarray, h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        index = np.tile(hold, (obs.shape[0], 1))
        if level is not None:
            index[(obs[:, i_tracking] > 0.5) & (obs[:, i_visible] > 0.5), 2] = level
        logits = np.full((obs.shape[0], KALMAN_RESIDUAL.heads, KALMAN_RESIDUAL.n_levels), -10.0, np.float32)
        np.put_along_axis(logits, index[:, :, None], 10.0, axis=2)
        return logits, h

    env = WorldModel(envs, cfg, evaluation_scenario(motion, disturbance), srm=srm, correction=correction,
                     detection=detection, early_termination=False, seed=123456, layout=KALMAN_RESIDUAL)  # fmt: skip
    truth = greedy_truth(step, (1, 8), env, cfg.time.episode_steps)
    return float(truth["p"].mean()), metrics.lost_frames_percent(truth["tracked"])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--episodes", type=int, default=8)
    p.add_argument("--wm-envs", type=int, default=200)
    args = p.parse_args()
    base = load_config()
    from benchmarks.learning import trained_models

    models = trained_models(base)
    for motion, disturbance in SCENARIOS:
        cfg = base.with_overrides(target={"motion": motion, "disturbance": disturbance})
        runs = {name: [full_sim_episode(cfg, 7000 + i, level) for i in range(args.episodes)]
                for name, level in RULES.items()}  # fmt: skip
        kalman_p = np.array([r[0] for r in runs["kalman"]])
        for name, level in RULES.items():
            mean_p = np.array([r[0] for r in runs[name]])
            test = (
                ""
                if name == "kalman"
                else (
                    f", better in {(mean_p > kalman_p).sum()}/{len(mean_p)}, Wilcoxon p {wilcoxon(mean_p, kalman_p).pvalue:.3f}"
                )
            )
            wm_p, wm_lost = world_model_run(cfg, models, motion, disturbance, level, args.wm_envs)
            print(
                f"{motion}/{disturbance} {name:7s} full simulator: mean p {mean_p.mean():.4f}{test}, lost "
                f"{np.mean([r[1] for r in runs[name]]):.2f} %, first p >= 0.9 {[r[2] for r in runs[name]]}; "
                f"world model: mean p {wm_p:.4f}, lost {wm_lost:.2f} %",
                flush=True,
            )


if __name__ == "__main__":
    main()
