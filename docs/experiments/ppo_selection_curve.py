"""A probe, not product code: KURL+'s PPO run as `just train` runs it (models/'s SRM, correction and detection models,
the training scenario, the run's own seeds), with its greedy actor scored by the selection rule
(policy_export.validation.selection_score, on the run's own validation episodes) at iteration 0, the prior, and then
every `--every` iterations from the first, where `just train` scores every second one from 40 % of the run on.

    .venv/bin/python docs/experiments/ppo_selection_curve.py [--seed 0] [--lr-actor 1e-3] [--every 2] [--out curve.csv]
        [--export-at 10 --export runs/iterate10.onnx]

`--export-at N` also writes iterate N's actor as an ONNX policy (policy_export.export.export_policy, its parity checks
included), for the simulator to fly (docs/experiments/tracker_rules_probe.py flies a policy by path).

Measured (2026-12-25, on the committed models/, seed 0, 100 validation episodes per scenario, 10 min each, two at a
time on two cores). For most of the run the greedy actor flies one of two behaviours on those episodes, each with
its own score to four decimals: the prior exactly (5.8914: Ro 0.58 %, lost 1.52 %, mean p 0.9681, p ≥ 0.9 from step
12), or the prior with a faster zoom on the first steps (8.1004: Ro 1.59 %, lost 2.50 %, mean p 0.9634, from step 7).

    lr_actor 1e-3 (as trained): the prior at iterations 0-4 and 8; the faster zoom at 6, 10-22, 28, 38, 40 and 46
        (8.1008-8.1016 at 24, 32, 36); others at 26 (5.1499: `just train`'s selected iterate of seed 0, reproduced),
        30 (6.1421), 34 (7.2129), 42 (7.2342) and 44 (6.1367: mean p 0.9732, lost 1.51 %, Ro 1.59 %)
    lr_actor 3e-4: the prior at 0-8, 12 and 16-36; the faster zoom at 10, 14, 44 and 46; at 38-42 a slower zoom
        (10.12-10.53: p ≥ 0.9 from step 31)

The zoom head's hold level is the argmax by a small margin (docs/experiments/greedy_residual_probe.py), and PPO's
updates move its logits across that margin as a whole: the greedy actor flips between the prior and a start-up
schedule, and reads the state only in a few iterates of the faster rate. A run that "never leaves the prior" is one
whose best scored iterate (from 40 % of the run on) is the prior; a lower rate keeps it there longer, and finds
nothing better.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seed", type=int, default=0, help="the training seed (its environment and validation seeds)")
    p.add_argument("--lr-actor", type=float, default=None, help="the actor's learning rate (default: the preset's)")
    p.add_argument("--every", type=int, default=2, help="iterations between scores")
    p.add_argument("--out", type=Path, default=Path("ppo_selection_curve.csv"))
    p.add_argument("--export-at", type=int, default=None, help="write this iteration's actor as an ONNX policy")
    p.add_argument("--export", type=Path, default=Path("runs/ppo_selection_curve.onnx"), help="... to this file")
    args = p.parse_args()

    from benchmarks.learning import training_models
    from kurl_msgs.config import load_config
    from kurl_msgs.layout import LAYOUTS
    from policy_export.export import export_policy
    from policy_export.ppo import PPO, IterationStats
    from policy_export.train import POLICIES, PRESETS, SEED_STRIDE, TRAIN_SEED, VALIDATION_SEED
    from policy_export.validation import selection_score, validate_actor
    from policy_export.world_model import WorldModel, training_scenario

    cfg = load_config()
    srm, correction, detection, missing = training_models(cfg)
    if missing:
        raise SystemExit(f"the probe needs `just train`'s models{missing}")
    preset = PRESETS["default"]
    run = next(r for r in POLICIES if r.name == "kurl_plus")
    ppo_cfg = run.ppo(preset, args.seed)
    if args.lr_actor is not None:
        ppo_cfg = dataclasses.replace(ppo_cfg, lr_actor=args.lr_actor)
    env = WorldModel(
        ppo_cfg.num_envs,
        cfg,
        training_scenario(),
        srm=srm,
        correction=correction,
        detection=detection,
        use_srm=run.use_srm,
        seed=TRAIN_SEED + SEED_STRIDE * args.seed,
        layout=LAYOUTS[ppo_cfg.layout],
    )
    validation_seed = VALIDATION_SEED + SEED_STRIDE * args.seed
    with tempfile.TemporaryDirectory() as run_dir, args.out.open("w") as out:
        ppo = PPO(env, ppo_cfg, out_dir=Path(run_dir), train_config={})
        out.write("iteration,score,ro_percent,lost_frames_percent,p_mean,p_step_reaching_0_9\n")

        def score(iteration: int) -> None:
            r = validate_actor(ppo.model, cfg, srm, correction, detection, preset.select_episodes, validation_seed)
            row = (f"{iteration},{selection_score(r):.4f},{r.ro_percent:.3f},{r.lost_frames_percent:.3f},"
                   f"{r.p_mean:.5f},{r.p_step_reaching_0_9}")  # fmt: skip
            out.write(row + "\n")
            out.flush()
            print(row, flush=True)

        def on_iteration(stats: IterationStats) -> None:
            if stats.iteration % args.every == 0 or stats.iteration == 1:
                score(stats.iteration)
            if stats.iteration == args.export_at:
                train_config = {"run": "kurl_plus", "seed": args.seed, "probe_iteration": stats.iteration,
                                "ppo": dataclasses.asdict(ppo_cfg)}  # fmt: skip
                report = export_policy(ppo.model, args.export, cfg, train_config, srm=srm, correction=correction,
                                       detection=detection)  # fmt: skip
                print(f"iteration {stats.iteration} written to {args.export} ({report})", flush=True)

        score(0)
        ppo.train(progress=False, on_iteration=on_iteration)


if __name__ == "__main__":
    main()
