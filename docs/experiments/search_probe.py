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
training seed's range. Both backends fly through policy_export.rollout.fly, the simulator as
policy_export.onboard_env.OnboardVecEnv flies it (the onboard controller's own view, prior and safety clamp).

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
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from kurl_msgs.config import KurlConfig, LossConfig, load_config
from kurl_msgs.layout import KALMAN_RESIDUAL
from kurl_msgs.wire import TrackerState
from policy_export.rollout import Act, GreedyPolicy, VectorEnv, fly, onnx_step
from sim_bridge import metrics

SCENARIOS = (("random", "uav"), ("s_curve", "both"), ("random", "none"))
FLIGHT_SEED = 5_100_000
FRAME_KEYS = ("p", "tracked", "tracker_state", "reported", "zoom")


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


def figures(env: VectorEnv, act: Act, steps: int, frame: Callable[[dict[str, Any]], dict[str, np.ndarray]]
            ) -> dict[str, float]:  # fmt: skip
    """Fly `act` for an episode in every environment of `env`; `frame(info)` reads FRAME_KEYS [N] of each frame."""
    frames = {key: np.zeros((steps, env.num_envs)) for key in FRAME_KEYS}

    def keep(t: int, info: dict[str, Any]) -> None:
        for key, values in frame(info).items():
            frames[key][t] = values

    fly(env, act, steps, keep)
    tracked, state = frames["tracked"] > 0.5, frames["tracker_state"].astype(int)
    return {"p": float(frames["p"].mean()), "lost_percent": metrics.lost_frames_percent(tracked),
            **search_figures(state, tracked, frames["zoom"]), **miss_persistence(state, frames["reported"] > 0.5)}


def policy_act(policy: Path | None, envs: int) -> Act:
    """The policy flown greedily, or (None) the Kalman-PID: the residual layout with every head at "no residual"."""
    if policy is None:
        hold = np.tile(KALMAN_RESIDUAL.hold_index, (envs, 1))
        return lambda obs, info, t: hold
    import onnxruntime as ort

    session = ort.InferenceSession(str(policy))
    layers, _, hidden = next(i for i in session.get_inputs() if i.name == "h_in").shape
    return GreedyPolicy(onnx_step(session), (layers, hidden), envs, KALMAN_RESIDUAL)


def simulator_run(cfg: KurlConfig, policy: Path | None, episodes: int) -> dict[str, float]:
    """`episodes` simulator episodes, seeds FLIGHT_SEED + i, as the onboard controller flies them."""
    from policy_export.onboard_env import OnboardVecEnv

    env = OnboardVecEnv(episodes, cfg, KALMAN_RESIDUAL, seed=FLIGHT_SEED,
                        combos=[(cfg.target.motion, cfg.target.disturbance)], losses=[LossConfig()] * episodes)

    def frame(info: dict[str, Any]) -> dict[str, np.ndarray]:
        truths = [sim.truth for sim in env.sims]
        return {"p": info["p"], "tracked": info["tracked"], "zoom": info["zoom"],
                "tracker_state": np.array([int(t.tracker.state) for t in truths]),
                "reported": np.array([t.target_reported for t in truths])}  # fmt: skip

    try:
        return figures(env, policy_act(policy, episodes), cfg.time.episode_steps, frame)
    finally:
        env.close()


def world_model_run(cfg: KurlConfig, models: Path, policy: Path | None, envs: int) -> dict[str, float]:
    """`envs` world-model episodes as `just eval` flies them (no early termination)."""
    from policy_export.correction import CorrectionNumpy
    from policy_export.detection import DetectionNumpy
    from policy_export.srm import SrmNumpy
    from policy_export.world_model import WorldModel, evaluation_scenario

    env = WorldModel(envs, cfg, evaluation_scenario(cfg.target.motion, cfg.target.disturbance),
                     srm=SrmNumpy.load(models / "srm.npz"), correction=CorrectionNumpy.load(models / "correction.npz"),
                     detection=DetectionNumpy.load(models / "detection.npz"), early_termination=False, seed=123456,
                     layout=KALMAN_RESIDUAL)  # fmt: skip

    def frame(info: dict[str, Any]) -> dict[str, np.ndarray]:
        return {**{key: info[key] for key in ("p", "tracked", "tracker_state", "reported")}, "zoom": env.gimbal[:, 3]}

    return figures(env, policy_act(policy, envs), cfg.time.episode_steps, frame)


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
        for backend, result in (("simulator", simulator_run(cfg, args.policy, args.episodes)),
                                ("world model", world_model_run(cfg, args.models, args.policy, args.wm_envs))):
            print(f"{name} {motion}/{disturbance} {backend}: " + ", ".join(f"{k} {v:.4g}" for k, v in result.items()),
                  flush=True)


if __name__ == "__main__":
    main()
