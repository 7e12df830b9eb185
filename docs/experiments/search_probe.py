"""A probe, not product code: how often the camera's tracker loses the vehicle and searches, in the full simulator and
in the world model, for the Kalman-PID and for a kurl_plus policy.

    .venv/bin/python docs/experiments/search_probe.py --models DIR [--policy FILE.onnx] [--episodes 12]
        [--wm-envs 200]

DIR holds `just train`'s data-stage models (srm.npz, correction.npz, detection.npz); the policy is a
kurl_plus-kalman-residual-v1 ONNX file (without one, the Kalman-PID alone: in the world model as the residual layout
with every head at "no residual"). Per backend and scenario: mean p, lost frames, the share of frames the tracker is
SEARCHING, the searches started per episode, the share of searches that end TRACKING the vehicle, the mean zoom
while searching, and how misses follow one another (the chance of a miss after a TRACKING frame, after one miss and
after two: a third miss starts a search). Seeds: 5,100,000 + i (simulator, in-process), 123456 (world model); neither an evaluation nor a
training seed's range.

Measured (2026-12-21; runs/r6's data-stage models, the ones kurl_plus_variants.py's figures were measured on; the
simulator's Kalman-PID on 12 episodes, the world model's on 200):

  Kalman-PID, random/uav: simulator 0.50 searches per episode (1 in 3 found again, zoom 113x while searching), lost
    2.6 %, p 0.947; world model 0.010 per episode, lost 0.84 %, p 0.974.
  Kalman-PID, s_curve/both: simulator 0.25 per episode (none found again, 70x), lost 2.7 %, p 0.946; world model 0.015,
    lost 0.88 %, p 0.973.
  Kalman-PID, random/none: simulator no search, lost 1.1 %, p 0.977; world model 0.12 per episode (5 in 8 found
    again, 313x), lost 2.7 %, p 0.956.
  kurl_plus_variants.py's "v1, zoom logit 0.75" policy (6 simulator episodes): random/uav simulator 0.5 searches per
    episode, none found again (400x while searching), lost 23.7 %, p 0.746, world model 0.015, lost 1.4 %, p 0.974;
    s_curve/both simulator 0.17, none found again (400x), lost 30.7 %, p 0.676, world model 0.035, lost 1.5 %, p 0.973;
    random/none simulator no search, p 0.977, world model 0.09, p 0.964.

How misses follow one another (Kalman-PID; a miss after a TRACKING frame, then after one miss, after two):
  random/uav: simulator 0.0051, 0.52, 0.67 (23 first misses); world model 0.0024, 0.15, 0.29 (186).
  s_curve/both: simulator 0.0039, 0.35, 0.67 (17); world model 0.0023, 0.19, 0.54 (180).
  random/none: simulator 0.0106, 0.10, 0 (50); world model 0.0058, 0.53, 0.54 (456).
Under vibration the simulator's misses come in runs (a burst blurs several frames) and the world model's mostly do
not; without it the other way round. The detection model's inputs (policy_export.detection.detection_features) carry
nothing of the image's motion, and the persistence of the world model's outcomes (policy_export.camera_report: a
scene latent shared by a track's frames, ρ = 0.8 measured on rendered frame pairs, an AR(1) of 2 s) is the same with
and without vibration.

The world model's track loss does not depend on the vibration as the simulator's does: under vibration the simulator's
tracker starts a search some thirty times as often as the world model's, whatever flies; without it the world model
searches and the simulator does not. A policy trained in it has almost no searches under vibration to learn what one
costs at 400x (which is why the v1 policy learnt to stay zoomed in through them), and is charged for searches without
vibration that the simulator never starts.
"""

from __future__ import annotations

import argparse
import tempfile
from collections.abc import Callable
from functools import partial
from pathlib import Path

import numpy as np

from firmware_sim.controllers import KalmanController
from firmware_sim.controllers.onnx_policy import OnnxPolicyController
from kurl_msgs.config import KurlConfig, load_config
from kurl_msgs.layout import KALMAN_RESIDUAL
from kurl_msgs.wire import TrackerState
from sim_bridge import metrics
from sim_bridge.simulator import Simulator

SCENARIOS = (("random", "uav"), ("s_curve", "both"), ("random", "none"))
FLIGHT_SEED = 5_100_000


def search_figures(state: np.ndarray, tracked: np.ndarray, zoom: np.ndarray) -> dict[str, float]:
    """The search statistics of frames [steps, episodes]: tracker states, tracked flags, zooms."""
    searching = state == int(TrackerState.SEARCHING)
    steps, episodes = state.shape
    started, found, zooms = 0, 0, []
    for e in range(episodes):
        k = 1
        while k < steps:
            if searching[k, e] and not searching[k - 1, e]:
                started += 1
                end = k
                while end < steps and state[end, e] != int(TrackerState.TRACKING):
                    end += 1
                found += bool(end < steps and tracked[end, e])
                zooms.append(float(zoom[k:max(end, k + 1), e].mean()))
                k = end
            k += 1
    return {"searching_frames_percent": 100.0 * float(searching.mean()), "searches_per_episode": started / episodes,
            "found_again": found / started if started else float("nan"),
            "zoom_while_searching": float(np.mean(zooms)) if zooms else float("nan")}  # fmt: skip


def miss_persistence(state: np.ndarray, reported: np.ndarray) -> dict[str, float]:
    """How misses follow one another, frames [steps, episodes]: the chance of a miss after a TRACKING frame, after one
    miss that followed TRACKING, and after two (a third is a search)."""
    tracking = state[:-1] == int(TrackerState.TRACKING)
    miss = ~reported[1:]
    first = tracking[:-1] & miss[:-1]  # frame k - 1 TRACKING, frame k missed
    second = first[:-1] & miss[1:-1]
    return {"miss_after_tracking": float(miss[tracking].mean()),
            "miss_after_one_miss": float(miss[1:][first].mean()) if first.any() else float("nan"),
            "miss_after_two_misses": float(miss[2:][second].mean()) if second.any() else float("nan"),
            "first_misses": float(first.sum())}  # fmt: skip


def simulator_run(cfg: KurlConfig, make_controller: Callable[[], object], episodes: int) -> dict[str, float]:
    """The figures of `episodes` in-process simulator episodes."""
    frames = []
    for i in range(episodes):
        with tempfile.TemporaryDirectory() as tmp:
            sim = Simulator(cfg, output_dir=tmp)
            sim.reset(seed=FLIGHT_SEED + i)
            controller = make_controller()
            controller.reset(sim.camera_state(), sim.uav_state())
            t = sim.truth
            episode = [(sim.recognize(), t.tracked, int(t.tracker.state), t.gimbal_state[3], t.target_reported)]
            for _ in range(cfg.time.episode_steps - 1):
                setpoint = np.array(controller.step(sim.camera_state(), sim.uav_state()).setpoint, dtype=float)
                sim.prefetch()
                t = sim.step(setpoint)
                episode.append((sim.recognize(), t.tracked, int(t.tracker.state), t.gimbal_state[3], t.target_reported))
            sim.uav.close()
        frames.append(episode)
    p, tracked, state, zoom, reported = np.array(frames, dtype=float).transpose(2, 1, 0)  # each [steps, episodes]
    return {"p": float(p.mean()), "lost_percent": metrics.lost_frames_percent(tracked > 0.5),
            **search_figures(state.astype(int), tracked > 0.5, zoom),
            **miss_persistence(state.astype(int), reported > 0.5)}  # fmt: skip


def world_model_run(cfg: KurlConfig, models: Path, motion: str, disturbance: str, policy: Path | None,
                    envs: int) -> dict[str, float]:  # fmt: skip
    """The figures of `envs` world-model episodes as `just eval` flies them (no early termination)."""
    import onnxruntime as ort

    from policy_export.correction import CorrectionNumpy
    from policy_export.detection import DetectionNumpy
    from policy_export.rollout import GreedyPolicy, fly, onnx_step
    from policy_export.srm import SrmNumpy
    from policy_export.world_model import WorldModel, evaluation_scenario

    env = WorldModel(envs, cfg, evaluation_scenario(motion, disturbance), srm=SrmNumpy.load(models / "srm.npz"),
                     correction=CorrectionNumpy.load(models / "correction.npz"),
                     detection=DetectionNumpy.load(models / "detection.npz"), early_termination=False, seed=123456,
                     layout=KALMAN_RESIDUAL)  # fmt: skip
    if policy is None:
        hold = np.tile(KALMAN_RESIDUAL.hold_index, (envs, 1))
        act = lambda obs, info, t: hold  # noqa: E731
    else:
        session = ort.InferenceSession(str(policy))
        layers, _, hidden = next(i for i in session.get_inputs() if i.name == "h_in").shape
        act = GreedyPolicy(onnx_step(session), (layers, hidden), envs, KALMAN_RESIDUAL)
    steps = cfg.time.episode_steps
    record = {key: np.zeros((steps, envs)) for key in ("p", "tracked", "tracker_state", "reported", "zoom")}

    def keep(t: int, info: dict) -> None:
        for key in ("p", "tracked", "tracker_state", "reported"):
            record[key][t] = info[key]
        record["zoom"][t] = env.gimbal[:, 3]

    fly(env, act, steps, keep)
    tracked, state = record["tracked"] > 0.5, record["tracker_state"].astype(int)
    return {"p": float(record["p"].mean()), "lost_percent": metrics.lost_frames_percent(tracked),
            **search_figures(state, tracked, record["zoom"]), **miss_persistence(state, record["reported"] > 0.5)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--models", type=Path, required=True)
    p.add_argument("--policy", type=Path, default=None, help="a kurl_plus-kalman-residual-v1 policy (default: none)")
    p.add_argument("--episodes", type=int, default=12)
    p.add_argument("--wm-envs", type=int, default=200)
    args = p.parse_args()
    name = "Kalman-PID" if args.policy is None else args.policy.name
    for motion, disturbance in SCENARIOS:
        cfg = load_config().with_overrides(target={"motion": motion, "disturbance": disturbance})
        make = partial(KalmanController, cfg) if args.policy is None else partial(OnnxPolicyController, cfg, args.policy)
        for backend, figures in (("simulator", simulator_run(cfg, make, args.episodes)),
                                 ("world model", world_model_run(cfg, args.models, motion, disturbance, args.policy,
                                                                 args.wm_envs))):  # fmt: skip
            print(f"{name} {motion}/{disturbance} {backend}: " + ", ".join(f"{k} {v:.4g}" for k, v in figures.items()),
                  flush=True)


if __name__ == "__main__":
    main()
