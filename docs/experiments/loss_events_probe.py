"""A probe, not product code: how often the camera's tracker loses the target under the Kalman-PID, and how long it
takes to regain it, in the full simulator and in the world model, on the same scenarios.

    .venv/bin/python docs/experiments/loss_events_probe.py [--episodes 8] [--wm-envs 200]

Both fly kurl_plus's layout with every head holding (the Kalman-PID itself: tests/test_onboard_env.py checks that, in
the simulator, bit for bit): the simulator through policy_export.onboard_env, the world model as `just train` builds
it (needs `just train`'s models/srm.npz and detection.npz). A loss event is a frame on which the tracker leaves
TRACKING; its length the frames until it tracks again (to the episode's end at most). Seeds: 7000 + i (simulator),
123456 (world model): neither is an evaluation or training seed's range.

Measured (2026-12-21, random motion, `uav` vibration, 8 simulator episodes, 200 world-model episodes): the world
model loses the target about as often (4.9 events per 1000 frames against 4.4) but regains it after 1.7 frames on
average against 14.4: in the simulator a loss under vibration turns into a search (the Kalman-PID zooms out while
coasting, and at the search zoom the vehicle is too small for the tracker to find again), in the world model the
detection model finds it in the next frame or two. Counted over 16 simulator and 400 world-model episodes, losses
longer than 10 frames happen 0.31 times per 1000 frames in the simulator (2 losses, 79 % of its lost frames) against
0.031 in the world model (35 %): rare events, so the simulator's lost-frame figure under vibration swings with the
episodes drawn (3.4 % over 16 episodes, 6.5 % over the first 8). That is the world model's fidelity gap that keeps a learner from
the zoom residual of docs/experiments/zoom_residual_probe.py. One such loss traced (simulator seed 7000, frame 199):
the tracker found the vehicle on a frame the vibration had thrown 0.8° off, its α-β filter took that up as a line-of-
sight rate of 0.17°/frame, the next frame the vibration swung back and the prediction ran away at that rate (1.7° off
after six frames), so the gate never held the vehicle again; the world model's tracks rarely take up such a jump.
"""

from __future__ import annotations

import argparse

import numpy as np

from kurl_msgs.config import load_config
from kurl_msgs.layout import KALMAN_RESIDUAL
from kurl_msgs.wire import TrackerState
from policy_export.onboard_env import OnboardVecEnv

SCENARIOS = (("random", "none"), ("random", "uav"), ("s_curve", "both"))
TRACKING = int(TrackerState.TRACKING)


def loss_events(states: np.ndarray) -> tuple[int, list[int]]:
    """(frames, the length of every loss event) of tracker states [T, N]."""
    tracking = states == TRACKING
    lengths = []
    for column in tracking.T:
        t = 1
        while t < len(column):
            if column[t - 1] and not column[t]:
                end = t
                while end < len(column) and not column[end]:
                    end += 1
                lengths.append(end - t)
                t = end
            t += 1
    return tracking.size, lengths


def simulator_states(cfg, motion: str, disturbance: str, episodes: int) -> tuple[np.ndarray, np.ndarray]:
    """Tracker states and tracked flags [T, N] of the Kalman-PID in the simulator."""
    env = OnboardVecEnv(episodes, cfg, KALMAN_RESIDUAL, seed=7000, combos=[(motion, disturbance)], loss_prob=0.0)
    hold = np.tile(KALMAN_RESIDUAL.hold_index, (episodes, 1))
    states, tracked = [], []
    try:
        env.reset()
        for _ in range(cfg.time.episode_steps - 1):
            env.step(hold)
            states.append([int(sim.truth.tracker.state) for sim in env.sims])
            tracked.append([sim.truth.tracked for sim in env.sims])
    finally:
        env.close()
    return np.array(states), np.array(tracked)


def world_model_states(cfg, motion: str, disturbance: str, envs: int) -> tuple[np.ndarray, np.ndarray]:
    """The same in the world model."""
    from benchmarks.learning import training_models
    from policy_export.world_model import WorldModel, evaluation_scenario

    srm, _, detection, missing = training_models(cfg)
    if missing or detection is None:
        raise SystemExit("the world model needs the trained models/srm.npz and detection.npz (not in git): run "
                         "`just train` first")
    wm = WorldModel(envs, cfg, evaluation_scenario(motion, disturbance), srm=srm, detection=detection,
                    early_termination=False, seed=123456, layout=KALMAN_RESIDUAL)  # fmt: skip
    hold = np.tile(KALMAN_RESIDUAL.hold_index, (envs, 1))
    wm.reset()
    states, tracked = [], []
    for _ in range(cfg.time.episode_steps - 1):
        _, _, _, _, info = wm.step(hold)
        states.append(info["tracker_state"].copy())
        tracked.append(info["tracked"].copy())
    return np.array(states), np.array(tracked)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--episodes", type=int, default=8)
    p.add_argument("--wm-envs", type=int, default=200)
    args = p.parse_args()
    cfg = load_config()
    for motion, disturbance in SCENARIOS:
        for name, run, n in (("simulator", simulator_states, args.episodes),
                             ("world model", world_model_states, args.wm_envs)):  # fmt: skip
            states, tracked = run(cfg, motion, disturbance, n)
            frames, lengths = loss_events(states)
            mean = np.mean(lengths) if lengths else 0.0
            p90 = np.percentile(lengths, 90) if lengths else 0.0
            print(f"{motion}/{disturbance} {name:11s} ({n} episodes): {1000 * len(lengths) / frames:.2f} loss events "
                  f"per 1000 frames, regained after {mean:.1f} frames on average (p90 {p90:.0f}), lost frames "
                  f"{100 * (1 - tracked.mean()):.2f} %", flush=True)


if __name__ == "__main__":
    main()
