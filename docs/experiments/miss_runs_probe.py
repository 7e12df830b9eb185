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
TRACKING = 1  # kurl_msgs.wire.TrackerState.TRACKING
SEED = 2_010_000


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
    from firmware_sim.controllers import make_controller
    from kurl_msgs.config import load_config
    from sim_bridge.flight import JsbsimUav
    from sim_bridge.simulator import Simulator

    cfg = load_config()
    sim = Simulator(cfg, uav=JsbsimUav(cfg))
    rows = []
    for episode in range(episodes):
        sim.reset(seed=SEED + episode, episode=episode)
        controller = make_controller("kalman", cfg)
        row = []
        for k in range(cfg.time.episode_steps):
            camera, uav = sim.camera_state(), sim.uav_state()
            if k == 0:
                controller.reset(camera, uav)
            sim.prefetch()
            row.append((bool(sim.truth.tracked), camera.zoom, int(camera.tracker_state)))  # truth scores only
            sim.step(controller.step(camera, uav).setpoint)
        rows.append(row)
    sim.uav.close()
    a = np.array(rows, dtype=float).transpose(1, 0, 2)  # [steps, episodes, 3]
    return a[..., 0] > 0.5, a[..., 1], a[..., 2].astype(int)


def world_model_episodes(
    episodes: int, policy: Path, persistence: float | None = None, scene_time_s: float | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    from benchmarks.learning import training_models
    from firmware_sim.controllers.onnx_policy import open_session
    from kurl_msgs.config import load_config
    from kurl_msgs.layout import KALMAN_RESIDUAL
    from policy_export.export import onnx_hidden_shape
    from policy_export.rollout import GreedyPolicy, fly, onnx_step
    from policy_export.validation import InfoRecorder
    from policy_export.world_model import WorldModel, evaluation_scenario

    cfg = load_config()
    srm, correction, detection, missing = training_models(cfg)
    if missing:
        raise SystemExit(f"the probe needs `just train`'s models{missing}")
    if persistence is not None:
        detection.persistence_rho = persistence
    if scene_time_s is not None:
        from policy_export import camera_report

        camera_report.SCENE_TIME_S = scene_time_s  # read when the world model builds its reports
    session = open_session(policy)
    env = WorldModel(episodes, cfg, evaluation_scenario("random", "none"), srm=srm, correction=correction,
                     detection=detection, early_termination=False, seed=2_000_001, layout=KALMAN_RESIDUAL)  # fmt: skip
    steps = cfg.time.episode_steps
    recorder = InfoRecorder(("tracked", "zoom", "tracker_state"), steps, episodes)
    fly(env, GreedyPolicy(onnx_step(session), onnx_hidden_shape(session), episodes, env.layout), steps, recorder)
    a = recorder.arrays
    return a["tracked"].astype(bool), a["zoom"], a["tracker_state"].astype(int)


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
