"""A probe, not product code: how often the camera's tracker loses the target under the Kalman-PID, and how long it
takes to regain it, in the full simulator and in the world model, on the same scenarios.

    .venv/bin/python docs/experiments/loss_events_probe.py [--episodes 16] [--wm-envs 400]

policy_export.loss_events (the check `just train` runs with fewer episodes) on three scenarios, with the world model
as `just train` builds it (needs `just train`'s models/srm.npz and detection.npz).

Measured (2026-12-21, random motion, `uav` vibration): losses longer than 10 frames are rare, and their rate swings
with the episodes drawn. 16 simulator episodes on seeds 7000+ had two (0.31 per 1000 frames, 79 % of the lost frames,
lost frames 3.4 %), 16 on this module's seeds one (0.16, lost frames 1.0 %); the world model over 400 episodes
0.03-0.08. A rate of one or two events does not tell the backends apart; what the traces do show is what a long loss
is in the simulator (seed 7000, episode 0, frames 240-275): a search at zoom 25-50, where the vehicle covers 2-6 px²,
and the tracker takes one clutter blob after another (29, 69, 115, 368 px²), each resizing its track (8.5, 13, 17,
30 px long) so that the vehicle fails its size test. In the world model a track that takes something else keeps the
size it expected (policy_export.camera_report reports the expected area for it): its clutter never resizes a track.
One long loss traced further back (seed 7000, frame 199): the tracker found the vehicle on a frame the vibration had
thrown 0.8° off, its α-β filter took that up as a line-of-sight rate of 0.17°/frame, the vibration swung back and the
prediction ran away (1.7° after six frames).
"""

from __future__ import annotations

import argparse

from kurl_msgs.config import load_config
from policy_export.loss_events import LONG_LOSS_FRAMES, compare_loss_events

SCENARIOS = (("random", "none"), ("random", "uav"), ("s_curve", "both"))


def main() -> None:
    from benchmarks.learning import trained_models

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--episodes", type=int, default=16)
    p.add_argument("--wm-envs", type=int, default=400)
    args = p.parse_args()
    cfg = load_config()
    srm, _, detection = trained_models(cfg)
    for r in compare_loss_events(cfg, srm, detection, SCENARIOS, args.episodes, args.wm_envs):
        print(
            f"{r.motion}/{r.disturbance} {r.backend:11s} ({r.episodes} episodes): {r.events_per_1000_frames:.2f} "
            f"loss events per 1000 frames, regained after {r.mean_length:.1f} frames on average, "
            f"{r.long_per_1000_frames:.3f} longer than {LONG_LOSS_FRAMES} per 1000 frames, lost frames "
            f"{r.lost_frames_percent:.2f} %",
            flush=True,
        )


if __name__ == "__main__":
    main()
