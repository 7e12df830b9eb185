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

Measured (2026-12-21, before the detection model saw the ground; runs/r6's data-stage models, the ones kurl_plus_variants.py's figures were measured on; the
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

What the simulator's misses are (the Kalman-PID's first misses from TRACKING in 24 random/uav episodes, the detection
model's P(vehicle) on each): 17 of 24 are the vibration throwing the vehicle out of the gate (P ≈ 0: the model knows
them; the world model has as many, 0.7 per episode, and recovers from more of them: still missing a frame later 9 %
against the simulator's 18 %). The other 7 are misses with the vehicle well inside the gate at binning 8 where the
model said 0.998, and 6 of them lie in one episode, on a patch of ground darker than any other in the drive area
(albedo 0.24-0.33 against the sand's 0.55, the vehicle's 0.22), where it searched. So the detection
model got the ground's albedo under the vehicle as an input (policy_export.detection's ln_contrast). With it
(`just train`'s data stages of 2026-12-22), the world model's Kalman-PID (before; the simulator's):
  random/uav: lost 1.30 % (0.84; 2.58), p 0.969 (0.974; 0.947), 0.02 searches per episode (0.010; 0.50), a miss after
    one miss 0.17 (0.15; 0.52).
  s_curve/both: lost 0.96 % (0.88; 2.67), p 0.973 (0.973; 0.946), 0.025 searches per episode (0.015; 0.25).
  random/none: lost 1.37 % (2.7; 1.15), p 0.970 (0.956; 0.977), 0.025 searches per episode (0.12; none), a miss
    after one miss 0.46 (0.53; 0.10).
Without vibration the world model is now close to the simulator; under vibration it still loses half the frames the
simulator does and starts a search a twenty-fifth as often. The data sets hold almost no dark ground (54 of 40,000
rendered frames and 43 of 36,815 flown ones darker than 0.35; no flown frame at binning 8 darker than 0.30), so the
model's P(vehicle) at binning 8 falls only to 0.91 at albedo 0.27, where the simulator's tracker found the vehicle in
3 of that episode's 17 frames darker than 0.30. (15 % of the rendered samples placed on dark ground did not fix it:
those frames are read at fine binnings, and the fit lost calibration elsewhere, P(vehicle) 0.985 on the Kalman-PID's
random/none frames where the tracker found 0.993.) A policy trained in this world model still meets few searches
under vibration to learn what one costs at 400x.

The losses of kurl_plus_variants.py's v1 policy with the zoom logit at 0.75 (trained again on these models: random/uav
mean p 0.8215 against the Kalman-PID's 0.9472, lost 16.1 %) are mostly not searches but tracks taken by something
else (a report that is not the vehicle; the figures `held_other` adds): in the simulator 11.6 % of its random/uav
frames and 12.7 % of s_curve/both, 0.5 and 0.42 runs of over 10 frames per episode; in the world model 0.01 % and
0.005 %, none over 10 frames (the Kalman-PID: simulator 0.08 %, world model 0.38 %). Traced (episode seed 5,100,005,
random/uav): the policy is at 400x by step 15 (the Kalman-PID by step 38); at binning 8 the tracker measures the
vehicle 29 % short in one frame (59 px long where it is 70), expects that size next, accepts a blob 28 px long (the
association takes what is within a factor of four of the expected area), then one of 20 px, a ground object: from
step 21 to the end it tracks clutter and the camera follows it. The world model cannot do this. Its reported area
has a per-track residual and no frame-to-frame noise, where on the flown frames (`just train`'s 96 episodes) ln A
changes from frame to frame by σ 0.026, 0.056, 0.099 and 0.093 at binnings 1, 2, 4 and 8, and falls below half the
last frame's in 0.24 % (binning 4) and 0.04 % (binning 8) of them; and its outcome network gives P(something else)
0.004 (P(vehicle) 0.39) on the frame where the real tracker took the clutter: the data sets hold almost none (the
flown frames after a track took something else are left out, and the Kalman-PID's tracks seldom shrink). The
flown frames also show the real tracker measuring the vehicle at the scale it expects: ln A's residual grows by
0.48-0.65 per unit of ln(L_pred/L) below 0 at every binning (flat above). That term alone, added to the report
model's area regression (fitted: 1.06) and tried, does not make the chain: the world model's v1 policy then holds
something else on 0.20 % of its random/uav frames (0.01 % without; the simulator's 11.6 %), while its Kalman-PID
loses fewer frames under vibration (random/uav 0.82 %, further from the simulator's 2.58). With each frame's own
area noise and drops as well (policy_export.detection.fit_frame_noise, fitted on the flown frames' consecutive
reports), both are kept: the world model's Kalman-PID loses 2.70 % of its random/uav frames (simulator 2.58), 3.67 %
of s_curve/both (2.67) and 1.06 % of random/none (1.15), mean p 0.955, 0.946, 0.973 (simulator 0.947, 0.946,
0.977); it now holds something else on 1.1-1.3 % of its frames under vibration where the simulator's holds 0.08 %,
and the v1 policy trained before on 0.74 % where the simulator's holds 11.6 %: the chain's mechanism is still not
the simulator's, but the v1 policy trained on this world model (kurl_plus_variants.py) beats the Kalman-PID in the
simulator on mean p in all four of that probe's scenarios.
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
                zooms.append(float(zoom[k : max(end, k + 1), e].mean()))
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


def held_other(reported: np.ndarray, tracked: np.ndarray) -> dict[str, float]:
    """How a track holds something else (a report that is not the vehicle), frames [steps, episodes]: the share of
    such frames, the runs of them per episode and those longer than 10 frames (a track taken for good)."""
    other = reported & ~tracked
    lengths = []
    for e in range(other.shape[1]):
        edges = np.diff(np.r_[0, other[:, e].astype(np.int8), 0])
        starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
        lengths.extend((ends - starts).tolist())
    episodes = other.shape[1]
    return {"other_frames_percent": 100.0 * float(other.mean()), "other_runs_per_episode": len(lengths) / episodes,
            "other_runs_over_10_per_episode": sum(n > 10 for n in lengths) / episodes}  # fmt: skip


def figures(env: VectorEnv, act: Act, steps: int, frame: Callable[[dict[str, Any]], dict[str, np.ndarray]]
            ) -> dict[str, float]:  # fmt: skip
    """Fly `act` for an episode in every environment of `env`; `frame(info)` reads FRAME_KEYS [N] of each frame."""
    frames = {key: np.zeros((steps, env.num_envs)) for key in FRAME_KEYS}

    def keep(t: int, info: dict[str, Any]) -> None:
        for key, values in frame(info).items():
            frames[key][t] = values

    fly(env, act, steps, keep)
    tracked, state = frames["tracked"] > 0.5, frames["tracker_state"].astype(int)
    return {
        "p": float(frames["p"].mean()),
        "lost_percent": metrics.lost_frames_percent(tracked),
        **search_figures(state, tracked, frames["zoom"]),
        **miss_persistence(state, frames["reported"] > 0.5),
        **held_other(frames["reported"] > 0.5, tracked),
    }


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

    env = OnboardVecEnv(
        episodes,
        cfg,
        KALMAN_RESIDUAL,
        seed=FLIGHT_SEED,
        combos=[(cfg.target.motion, cfg.target.disturbance)],
        losses=[LossConfig()] * episodes,
    )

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
        for backend, result in (
            ("simulator", simulator_run(cfg, args.policy, args.episodes)),
            ("world model", world_model_run(cfg, args.models, args.policy, args.wm_envs)),
        ):
            print(
                f"{name} {motion}/{disturbance} {backend}: " + ", ".join(f"{k} {v:.4g}" for k, v in result.items()),
                flush=True,
            )


if __name__ == "__main__":
    main()
