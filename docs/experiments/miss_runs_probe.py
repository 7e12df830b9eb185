"""A probe, not product code: how the camera tracker misses a steady track at high zoom, in the simulator and in the
world model, the Kalman-PID pointing in both (in the world model: an ONNX policy of the residual layout, iterate 1 of
ppo_selection_curve.py being the prior exactly). Of the frames that follow a TRACKING frame on the target at zoom
≥ Z, the share whose report is not the target; and the runs of frames not on the target at zoom ≥ Z, by length.

    .venv/bin/python docs/experiments/miss_runs_probe.py sim --episodes 100
    .venv/bin/python docs/experiments/miss_runs_probe.py world_model --episodes 400 --policy runs/kurl_plus_iterate1.onnx
        [--persistence 0.3] [--scene-time 0.3]

`--persistence` replaces the detection model's fitted ρ, `--scene-time` policy_export.camera_report.SCENE_TIME_S (the
scene latent's time constant, 2 s, an assumption): what the world model's runs of misses would be with either.

The simulator runs in process on validation seeds 2,010,000 + i; the world model on the selection's normal-scenario
episodes of training seed 0 (seed 2,000,001), both random/none. Measured (2026-12-25), per 100 episodes at ≥ 350x:

    simulator (100 episodes):    miss share 0.97 % of 37,409 steady frames; 361 runs, 11 of ≥ 3 frames, 1 of ≥ 10
    world model (400 episodes):  miss share 0.23 % of 150,338 steady frames; 85 runs, 33.5 of ≥ 3 frames, 1.75 of ≥ 10
    (the faster zoom, iterate 10, in the world model: 0.29 %; 114 runs, 33 of ≥ 3, 2.25 of ≥ 10)

The world model misses a steady track at high zoom a quarter as often as the simulator's tracker, but in runs: 39 % of
its runs last three frames or more, 3 % of the simulator's. Its misses persist (policy_export.detection's persistence,
ρ = 0.8, fitted on the next frame of the same scene); the simulator's are single frames in a scene that moves.
With `--persistence 0.3` the prior's runs come near the simulator's (per 100 episodes 7.5 of ≥ 3 frames, 0 of ≥ 10),
with `--scene-time 0.3` too (11, 0); the faster zoom still loses more than 20 % of the frames in 2 of 400 episodes
under either (3 as fitted).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "docs" / "experiments"))  # its sibling probes
TRACKING = 1  # kurl_msgs.wire.TrackerState.TRACKING


def miss_figures(on_target: np.ndarray, zoom: np.ndarray, state: np.ndarray, zoom_min: float) -> str:
    """[steps, episodes] arrays: the steady frames' miss share and the runs of frames off the target at high zoom."""
    steady = (state[:-1] == TRACKING) & on_target[:-1] & (zoom[1:] >= zoom_min)
    miss_share = float((~on_target[1:])[steady].mean())
    runs = []
    for e in range(on_target.shape[1]):
        run = 0
        for k in range(1, on_target.shape[0]):
            if not on_target[k, e] and zoom[k, e] >= zoom_min:
                run += 1
            elif run:
                runs.append(run)
                run = 0
        if run:
            runs.append(run)
    runs_a = np.array(runs, dtype=int)
    return (f"zoom ≥ {zoom_min:.0f}x: miss share {100 * miss_share:.2f} % of {int(steady.sum()):,} steady frames; "
            f"{len(runs_a)} runs, {(runs_a >= 3).sum()} of ≥ 3 frames, {(runs_a >= 10).sum()} of ≥ 10")  # fmt: skip


def simulator_episodes(episodes: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """[steps, episodes] on-target, zoom and tracker state of the Kalman-PID in the simulator (tracker_rules_probe)."""
    from tracker_rules_probe import episode_frames

    frames = np.stack(episode_frames(("random/none", "kalman", "prediction", episodes, 0)), axis=1)
    return frames[..., 0] > 0.5, frames[..., 2], frames[..., 3].astype(int)


def world_model_episodes(
    episodes: int, policy: Path, persistence: float | None = None, scene_time_s: float | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The same of a policy in the world model (world_model_episodes.world_model_truth)."""
    from world_model_episodes import world_model_truth

    truth = world_model_truth(policy, episodes, persistence=persistence, scene_time_s=scene_time_s)
    return truth["tracked"], truth["zoom"], truth["tracker_state"].astype(int)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("backend", choices=("sim", "world_model"))
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--policy", type=Path, default=Path("runs/kurl_plus_iterate1.onnx"), help="(world_model)")
    p.add_argument("--zoom", default="300,350,390", help="the zooms Z, comma-separated")
    p.add_argument("--persistence", type=float, default=None, help="(world_model) ρ instead of the fitted one")
    p.add_argument("--scene-time", type=float, default=None, help="(world_model) the scene latent's time constant, s")
    args = p.parse_args()
    if args.backend == "sim":
        arrays = simulator_episodes(args.episodes)
    else:
        arrays = world_model_episodes(args.episodes, args.policy, args.persistence, args.scene_time)
    lost = 100.0 * (1.0 - arrays[0].mean(axis=0))
    print(
        f"{args.backend}, {args.episodes} episodes: lost {lost.mean():.2f} %, {(lost > 20).sum()} lose more than 20 %"
    )
    for zoom_min in (float(z) for z in args.zoom.split(",")):
        print(f"{args.backend}, {args.episodes} episodes, {miss_figures(*arrays, zoom_min)}", flush=True)


if __name__ == "__main__":
    main()
