"""A probe, not product code: kurl_plus variants, each trained in the world model as `just train` trains kurl_plus, then
flown against the Kalman-PID in the full simulator on the same episodes.

    .venv/bin/python docs/experiments/kurl_plus_variants.py --models DIR [--variant LAYOUT:ZOOM_HOLD_LOGIT ...]
        [--episodes 12] [--seed 0]

DIR holds `just train`'s data-stage models (srm.npz, correction.npz, detection.npz); each variant's PPO run (the
preset's kurl_plus run, 3M steps, the best-iterate selection on the validation seeds) goes to DIR/variants/. A variant
is a layout name (kurl_msgs.layout.LAYOUTS) and the zoom head's initial "no residual" logit (the pointing heads keep
6). The flights are in-process (sim_bridge.simulator.Simulator and the onboard OnnxPolicyController, as `just hil`
flies them without the bus), episode seeds 5,100,000 + i: neither an evaluation nor a training seed's range. The
figures below were measured with `just hil --seed 5100000 --episodes 12` over Zenoh on those seeds; in-process the
same episodes agree with them to about 2e-4 in an episode's mean p.

Measured (2026-12-21, on the data stages of `just train` seed 0 with the detection model fitted on flown frames too,
training seed 0, 12 episodes per scenario, mean p Kalman-PID → variant, episodes better, Wilcoxon p; lost frames):

  v1 (residual always), zoom logit 1.5 (`just train`'s): the greedy policy never leaves the prior: every figure equal.
  v1, zoom logit 0.75: random/none 0.9760 → 0.9794 (11/12, p = 0.0015), first p ≥ 0.9 at 5.9 against 8.8;
    rectilinear/vehicle 0.9754 → 0.9789 (12/12, p = 0.0005); but random/uav 0.9494 → 0.8612 (lost 2.4 → 12.1 %) and
    s_curve/both 0.9548 → 0.8252 (1.7 → 15.5 %): it keeps zooming in through searches under vibration, and a search at
    400x does not find the vehicle again (one episode lost from step 21 on).
  tracking-v1 (the residual only while TRACKING), zoom logit 0.75: never leaves the prior.
  tracking-v1, zoom logit 0: no long losses, but it holds the zoom near 320x where the Kalman-PID holds 400x, which
    costs p under vibration in the simulator (random/uav 0.9494 → 0.9335, better in 1 of 12, p = 0.001) while the
    world model scored it best (selection score 2.75 against the prior's 4.29).
Measured again (2026-12-22, the detection model with the ground's albedo as an input, `just train`'s data stages of
seed 0, training seed 0): v1, zoom logit 1.5 never leaves the prior; v1, zoom logit 0.75: random/none 0.9769 → 0.9792
(10/12, p = 0.04), first p ≥ 0.9 at 5.9 against 8.8; rectilinear/vehicle 0.9754 → 0.9782 (10/12, p = 0.016);
random/uav 0.9472 → 0.8215 (lost 2.6 → 16.1 %), s_curve/both 0.9463 → 0.8254 (2.7 → 15.5 %). Its lost episodes are
tracks taken by ground clutter after the tracker measured the vehicle short (docs/experiments/search_probe.py).
And on the world model whose reported area follows the track's expected size and has each frame's own noise
(policy_export.detection.fit_frame_noise; the data stages of runs/r11, training seed 0), v1, zoom logit 0.75:
random/none 0.9769 → 0.9800 (11/12, p = 0.001), random/uav 0.9472 → 0.9494 (11/12, p = 0.034; lost 2.58 → 2.92 %),
s_curve/both 0.9463 → 0.9593 (12/12, p = 0.0005; lost 2.67 → 1.69 %), rectilinear/vehicle 0.9754 → 0.9788 (11/12,
p = 0.001); first p ≥ 0.9 at 5.9 against 8.8. `just train`'s kurl_plus now starts from that prior.
Each variant is the world model's answer to a question the simulator answers differently: the first two where
searches at high zoom under vibration fail (the world model finds the vehicle again), the last where p̄ depends on the
zoom under vibration (the world model's SRM reward did not charge the lower zoom).
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
from pathlib import Path

import numpy as np
from scipy.stats import wilcoxon

from firmware_sim.controllers import KalmanController
from firmware_sim.controllers.onnx_policy import OnnxPolicyController
from kurl_msgs.config import KurlConfig, load_config
from sim_bridge import metrics
from sim_bridge.simulator import Simulator

SCENARIOS = (("random", "none"), ("random", "uav"), ("s_curve", "both"), ("rectilinear", "vehicle"))
FLIGHT_SEED = 5_100_000


def train_variant(models: Path, layout: str, zoom_hold_logit: float, seed: int) -> Path:
    """The preset's kurl_plus PPO run with this layout and zoom prior; its ONNX file (a finished run is reused)."""
    from policy_export.train import POLICIES, PRESETS, Chain, PolicyJob

    run = next(r for r in POLICIES if r.name == "kurl_plus")
    run = dataclasses.replace(run, changes={**run.changes, "layout": layout,
                                            "hold_logit": (6.0, 6.0, zoom_hold_logit)})  # fmt: skip
    tag = f"{layout}-z{zoom_hold_logit:g}-s{seed}"
    out = models / "variants"
    job = PolicyJob(run, seed, out / f"{tag}.onnx", out / "checkpoints" / tag, tag)
    chain = Chain(PRESETS["default"], models, seed=seed, resume=True)  # the data stages' models of `models`
    chain.policy(job, chain.srm(), chain.correction(), chain.detection())
    return job.onnx_path


def fly(cfg: KurlConfig, controller: object, seed: int) -> tuple[float, float, int | None]:
    """(mean p, lost frames %, first step with p ≥ 0.9) of one simulator episode flown by `controller`."""
    with tempfile.TemporaryDirectory() as tmp:
        sim = Simulator(cfg, output_dir=tmp)
        sim.reset(seed=seed)
        controller.reset(sim.camera_state(), sim.uav_state())
        p, tracked = [sim.recognize()], [sim.truth.tracked]  # the episode's frames as `just hil` logs them: from the
        for _ in range(cfg.time.episode_steps - 1):  # first, before any command
            setpoint = np.array(controller.step(sim.camera_state(), sim.uav_state()).setpoint, dtype=float)
            sim.prefetch()
            truth = sim.step(setpoint)
            p.append(sim.recognize())
            tracked.append(truth.tracked)
    return float(np.mean(p)), metrics.lost_frames_percent(np.array(tracked)), metrics.first_step_reaching(np.array(p))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--models", type=Path, required=True)
    p.add_argument("--variant", action="append", default=None, help="LAYOUT:ZOOM_HOLD_LOGIT (repeatable)")
    p.add_argument("--episodes", type=int, default=12)
    p.add_argument("--seed", type=int, default=0, help="the training seed")
    args = p.parse_args()
    variants = args.variant or ["kurl_plus-kalman-residual-v1:1.5"]
    base = load_config()
    policies = {v: train_variant(args.models, v.split(":")[0], float(v.split(":")[1]), args.seed) for v in variants}
    for motion, disturbance in SCENARIOS:
        cfg = base.with_overrides(target={"motion": motion, "disturbance": disturbance})
        seeds = [FLIGHT_SEED + i for i in range(args.episodes)]
        kalman = [fly(cfg, KalmanController(cfg), s) for s in seeds]
        kalman_p = np.array([r[0] for r in kalman])
        print(
            f"{motion}/{disturbance} Kalman-PID: mean p {kalman_p.mean():.4f}, lost "
            f"{np.mean([r[1] for r in kalman]):.2f} %",
            flush=True,
        )
        for name, path in policies.items():
            runs = [fly(cfg, OnnxPolicyController(cfg, path), s) for s in seeds]
            mean_p = np.array([r[0] for r in runs])
            test = wilcoxon(mean_p, kalman_p).pvalue if np.any(mean_p != kalman_p) else 1.0
            print(
                f"  {name}: mean p {mean_p.mean():.4f} (better in {(mean_p > kalman_p).sum()}/{len(seeds)}, "
                f"Wilcoxon p {test:.3g}), lost {np.mean([r[1] for r in runs]):.2f} %, first p >= 0.9 "
                f"{np.mean([r[2] if r[2] is not None else cfg.time.episode_steps for r in runs]):.1f}",
                flush=True,
            )


if __name__ == "__main__":
    main()
