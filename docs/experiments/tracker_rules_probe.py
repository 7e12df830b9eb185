"""A probe, not product code: rules of the camera tracker (sim_bridge.tracker.TrackerConfig: its association, how long
it carries its rate through a miss, where it searches) in closed loop, on validation seeds, per scenario and pointing: mean p, lost
frames and the episodes that lose more than a fifth of their frames (collapses); each rule after the first, paired
with the first on the same episodes: the collapses it mends and makes.

    .venv/bin/python docs/experiments/tracker_rules_probe.py [--episodes 30] [--pointing kalman,pid,bound]
        [--rules prediction,alternate] [--protocols s_curve/both,random/none+3,random/none@100:20]
        [--first-episode 0] [--episode-list]

Pointing: `kalman`, `pid`, a policy of models/ by name (`kurl_plus` flies models/kurl_plus.onnx through the onnx
controller) or an ONNX policy by path (ending in .onnx), `bound` (the truth-fed bound,
sim_bridge.bound.truth_pointing) or `bound_novib` (the bound that does not know the vibration the encoders miss).
Rules: `prediction` (the search's gate around the α-β prediction, the default),
`boresight` (at the image centre), `alternate` (the two frame by frame; TrackerConfig.search_centre), `ratio:R`
(the default, with the size gate at a factor R), `merge:R[:S]` (merges recognised: TrackerConfig.merge_area_ratio R,
merge_neighbour_share S, default 0.5) or `designation:N` (TrackerConfig.designation_half_px N, the operator's box at
the image centre that starts a track, 2N px wide). The first two tables' `likelihood[:σ]` (position and size together,
σ of ln area) and `rate:N` (the α-β rate carried for at most N frames of a miss) were switches of TrackerConfig at
9e2640b, removed since as measured not to help; `nearest` there is `prediction` here. The simulator runs in process,
as benchmarks.runtime.recorded_payloads flies it: no bus, no clamp of the onboard loop, so its figures are close to,
not equal to, the evaluation's. Seeds 2,010,000 + i (i from --first-episode on): the validation range, apart from
every evaluation seed.

Measured (2026-12-24, 945749a, 30 episodes per scenario; mean p, lost %, collapses):

  scenario          pointing     nearest                likelihood:0.25        likelihood:0.5         ratio:2
  rectilinear/both  Kalman-PID   0.9690 0.30 % 0        same                   -                      0.9675 0.46 % 0
                    bound        0.9786 1.47 % 1        same                   -                      0.9506 4.27 % 2
  s_curve/uav       Kalman-PID   0.9710 0.24 % 0        same                   same                   0.9568 1.72 % 1
                    bound        0.9825 1.09 % 1        0.9925 0.09 % 0        0.9925 0.09 % 0        0.9920 0.13 % 0
  s_curve/both      Kalman-PID   0.9640 0.82 % 0        0.9609 1.21 % 1        0.9609 1.21 % 1        -
                    bound        0.9785 1.48 % 1        0.9922 0.12 % 0        0.9922 0.12 % 0        -
  random/none+3     Kalman-PID   0.9462 4.16 % 1        0.9133 7.48 % 2        same as nearest        -
                    bound        0.9524 4.06 % 1        0.9193 7.38 % 2        same as nearest        -
  rectilinear/both  KURL+        0.9642 0.94 % 0        -                      0.9588 1.57 % 1        -
  s_curve/both      KURL+        0.9657 0.82 % 0        -                      same                   -
  s_curve/uav       KURL+        0.9726 0.27 % 0        -                      same                   -
  random/none+3     KURL+        0.9490 4.06 % 1        -                      same                   -
  ("same": every episode equal to nearest's. Under likelihood:0.25 random/uav, random/none and s_curve/vehicle are
  the same for both pointings, rectilinear/uav and random/both for the Kalman-PID; the bound's differ in one episode
  each, by less than 0.0001 of the scenario's mean p.)

What it says: under vibration the bound's collapses are the association's (a clutter blob of a third of the target's
area nearer the prediction, in a gate the vibration has grown to hundreds of pixels), and weighing the size removes
them; the Kalman-PID's are not (a long miss while searching), and weighing the size makes one of them longer, as it
makes one of KURL+'s in rectilinear/both (19.8 % of the frames lost to 38.7 %). With
three vehicles like the target a tight size term prefers another vehicle whose blob happens to match better; at
σ = 0.5 it no longer does. The hard size gate at 2 instead of 4 rejects the target when its blob changes size (a
change of binning): worse for the Kalman-PID in both scenarios it was flown in, and for the bound in rectilinear/both.
None of the rules is better for the controllers, so the tracker keeps `nearest`. (The Kalman-PID and bound rows were
measured with this loop in a scratch script before it was written up here; the KURL+ rows with this file.)

The rate through a search (2026-12-24, the same episodes, `rate:5`: carried through the coast's 5 frames, then held).
The Kalman-PID's long loss in s_curve/both (validation episode 26) is the tracker's rate carried through a search: its
prediction walks 440 px above the image's top while the filter keeps the target within 30 px of the centre, and the
gate, clipped to the top 120 rows, never holds it for 150 frames. Holding the rate after the coast:

  scenario          pointing     nearest                rate:5
  s_curve/both      Kalman-PID   0.9640 0.82 % 0        0.9700 0.27 % 0 (worst 18.8 % to 2.2 %)
  rectilinear/both  bound        0.9786 1.47 % 1        0.9905 0.27 % 0 (its long miss, 38.5 %, gone)
  rectilinear/uav   Kalman-PID   0.9699 0.57 % 0        0.9652 1.04 % 1 (worst 7.3 % to 22.5 %)
                    bound        0.9887 0.46 % 0        0.9848 0.85 % 1 (worst 10.3 % to 22.0 %)
  s_curve/vehicle   Kalman-PID   0.9746 1.33 % 0        0.9748 1.31 % 0
                    bound        0.9797 1.34 % 0        0.9800 1.31 % 0
  rectilinear/both  KURL+        0.9642 0.94 % 0        0.9700 0.38 % 0 (worst 19.8 % to 3.0 %)
  s_curve/both      KURL+        0.9657 0.82 % 0        0.9717 0.27 % 0 (worst 19.0 % to 2.2 %)
  rectilinear/uav   KURL+        0.9715 0.59 % 0        0.9668 1.07 % 1 (worst 7.0 % to 22.3 %)
  (The Kalman-PID's and the bound's other scenarios of the nine: the same mean p, lost frames and collapses; the
  bound's association collapses in s_curve/uav and s_curve/both stay.)

It mends the stale prediction where the target stopped turning in the image and makes a loss longer where it kept
turning (rectilinear/uav), for the three pointings alike: a prediction that is either carried or held is wrong for one
of them; the switch stays off.

A search at the image centre (`boresight`: while SEARCHING the gate is centred where the controller points the camera,
at its own estimate of the target, not at the α-β prediction; TrackerConfig.search_centre = "boresight"):

  scenario          pointing     nearest                boresight
  s_curve/both      Kalman-PID   0.9640 0.82 % 0        0.9704 0.24 % 0 (worst 18.8 % to 1.5 %)
  rectilinear/both  bound        0.9786 1.47 % 1        0.9908 0.24 % 0 (worst 38.5 % to 2.2 %)
  rectilinear/uav   bound        0.9887 0.46 % 0        0.9897 0.37 % 0 (worst 10.3 % to 7.5 %)
  rectilinear/both  KURL+        0.9642 0.94 % 0        0.9702 0.36 % 0 (worst 19.8 % to 2.7 %)
  s_curve/both      KURL+        0.9657 0.82 % 0        0.9721 0.24 % 0 (worst 19.0 % to 1.5 %)
  (Every other scenario of the nine for the Kalman-PID and the bound, and rectilinear/uav and random/none+3 for
  KURL+: the same mean p, lost frames and collapses. The association collapses, the bound's in s_curve/uav and
  s_curve/both and the three-vehicle ones, stay.)

It mends every long search of these runs and worsens nothing here; but these runs have no signal loss and no PID.
The full plan's Kalman-PID, PID and limit runs with it (2026-12-24, `just eval --methods kalman,pid --backends
full_sim`, the committed report's episodes) show what it breaks: a search at the image centre finds the target only
where the controller points at it. The PID holds its pointing through a signal loss, the target drives on (212 px off
the centre at 50x when the video returns, in one episode traced), and the gate at the centre never reaches it: the
PID's Ro on the paper's loss protocol goes from 0.56 to 76 %, 46 of 50 episodes worse, and 0.05 to 87 % while the vehicle
manoeuvres (loss/vehicle). The Kalman-PID's loss/vehicle-long60 goes from Ro 2.40 to 12.0 % (4 of 30 episodes worse) and
loss/paper+3vehicles 12.2 to 14.1 %, while its random/uav goes from 0.9515 to 0.9669 (the long search of episode
index 7, 39 % of the frames lost, to 1.5 %) and the limit's from 0.9759 to 0.9884; the other protocols of the three
change in at most two episodes. A payload's tracker cannot know where the controller points, so the switch stays
off: the walk of the carried rate wants a fix inside the tracker (a search that covers both, or a rate that decays
with the miss), measured on the loss protocols and the PID as well as here. The probe flies losses since
(`random/none@100:20` is the paper's protocol); 4 validation episodes of it for the PID: prediction mean p 0.1644,
5.25 % lost, no collapse; boresight 0.1022, 40.0 % lost, 2 collapses.

A search that looks at both (`alternate`: while SEARCHING the gate is centred on the image centre on even misses and on
the α-β prediction on odd ones, each frame read as its rule reads it; TrackerConfig.search_centre), 2026-12-24 at
979f4a9, the default protocols, 30 episodes each, for the Kalman-PID, the PID and the bound:

  scenario              pointing     prediction             alternate
  rectilinear/both      bound        0.9786 1.47 % 1        0.9907 0.25 % 0 (worst 38.5 % to 2.5 %)
  s_curve/both          Kalman-PID   0.9640 0.82 % 0        0.9704 0.24 % 0 (worst 18.8 % to 1.5 %)
  rectilinear/uav       bound        0.9887 0.46 % 0        0.9897 0.37 % 0 (worst 10.2 % to 7.5 %)
  random/none           PID          0.1562 0.92 % 0        0.1563 0.88 % 0
  s_curve/vehicle       PID          0.1565 1.03 % 0        0.1565 1.05 % 0
  random/none+3         PID          0.1462 6.76 % 2        0.1462 6.72 % 2
  random/none@100:20    PID          0.1479 5.80 % 0        0.1476 6.07 % 0
  random/none@100:60    PID          0.0847 45.24 % 15      0.0844 45.38 % 15
  random/vehicle@100:60 PID          0.0898 43.23 % 14      0.0896 43.37 % 14
  (Every other row of the 36: the same mean p, lost frames and collapses, the losses of the Kalman-PID and the
  bound included: random/vehicle@100:60, where the search at the centre lost the Kalman-PID 4 episodes in the full
  plan, is 0.8222 16.33 % 2 under both rules.)

It mends the long searches the centre mended (the Kalman-PID's and the bound's, worst 18.8-38.5 % of the frames lost
to 1.5-2.5 %) and keeps the PID's re-acquisitions after a loss: the first frame back from a 20- or 60-step loss (20 or
60 misses, even) is read at the centre, the second at the prediction, so the PID finds the target one frame later
than it did, 0.1-0.3 % more of its frames lost in the three loss protocols. The bound's association collapses
(s_curve/uav, s_curve/both, the three-vehicle scenario) are not a search's and stay.

Flown through the full plan (2026-12-24: the policies retrained with it as the default, `just train --seeds 5
--ablations`, 75 min; `just eval`, stopped after its first runs), the paper's loss among 3 other vehicles, which this
probe did not fly, breaks it as it broke the search at the centre: loss/paper+3vehicles, 50 episodes, Ro
prediction → alternate: the PID 9.39 → 58.92 % (the centre: 76.8 %), the Kalman-PID 12.16 → 14.13 % (the centre's
figure to the digit), the limit 6.41 → 6.40 %, KURL+ 12.33 → 12.26 %; the paper's loss without them: the PID 0.56 →
0.82 %, the Kalman-PID 1.23 → 1.23 %, KURL+ 1.18 → 1.19 %. The likely mechanism (not traced): a gate read at the
image centre after a loss, where the controller held its pointing or coasted on its own estimate, can hold another
vehicle nearer its centre than the target, and nothing in a blob of the same size tells them apart. It stays off; the probe flies a loss among other vehicles
since (`random/none+3@100:20`).

Merges (`merge:1.6`: TrackerConfig.merge_area_ratio = 1.6, a neighbour of at least half the target's area),
2026-12-24, the thirteen default protocols, 30 episodes each, for the Kalman-PID, the PID, the bound and KURL+
(models/kurl_plus.onnx, trained without the rule): at b4da50d (44 min on 2 cores), then the rule as it is now, which
also asks the merged blob to hold the prediction (the merge column again, 39 min, its first 27 beside a training).
Traced first: the three-vehicle collapse of the last tables (validation episode 10, the same episode for the Kalman-PID, the bound and KURL+, worst 90.8 %) is
another vehicle passing the target at 400x while it is TRACKING: two blobs 37 px apart (1087 and 597 px), then one
blob of 1.7-2.7 times the target's area for six frames whose centroid the filter followed, then two again, and the
track took the other, nearer its prediction. With the rule the track follows its prediction through the merge, keeps
the target's size, and takes the target when they part:

  scenario              pointing     prediction             merge:1.6
  random/none+3         Kalman-PID   0.9462 4.16 % 1        0.9759 1.18 % 0 (worst 90.8 % to 4.0 %)
                        bound        0.9524 4.06 % 1        0.9826 1.04 % 0 (worst 90.8 % to 3.0 %)
                        KURL+        0.9490 4.06 % 1        0.9791 1.05 % 0 (worst 90.8 % to 4.0 %)
                        PID          0.1462 6.76 % 2        0.1461 6.78 % 2
  random/none+3@100:20  Kalman-PID   0.8977 9.01 % 1        0.9263 6.15 % 0 (worst 90.8 % to 8.0 %)
                        bound        0.9044 8.87 % 1        0.9329 6.02 % 0 (worst 90.8 % to 8.0 %)
                        KURL+        0.8994 9.02 % 1        0.9279 6.17 % 0 (worst 90.8 % to 8.2 %)
                        PID          0.1385 11.30 % 2       0.1384 11.31 % 2
  (Every other row of the 52: the same mean p, lost frames and collapses, under vibration included, where a blob the
  blur has grown has no neighbour beside it. At b4da50d, without the prediction's test, the bound's rectilinear/both
  moved too, 1.47 → 1.48 % of its frames lost; a first version without the neighbour, an area ratio alone, cost the
  Kalman-PID's rectilinear/both 0.30 → 4.37 % and two collapses.)

Among three other vehicles the three pointings that zoom in now score what they score without them (random/none: the
Kalman-PID 0.9764, the bound 0.9827, KURL+ 0.9780). The evidence is one traced event: on these seeds every
three-vehicle collapse is the same episode. The PID's losses among vehicles at 50x are not merges and stay. A
neighbour is remembered where it was, relative to the target, at the last update: a target that drives past it moves
away from that place, which leaves the merged blob after a few frames, and the rest of the merge is followed as before
(tests/test_tracker.py's parked vehicle: three merged frames on the prediction, then the pair's centroid for six).
Following each neighbour's own motion would close that. Flown through the first nine runs of the full plan it mends
none of the evaluation's three-vehicle collapses and makes three, and on 100 validation episodes per scenario
(`--episodes 100 --episode-list`) it mends 9 of 600 and makes none: it stays off
(docs/tracking_investigations.md, which also sorts the three-vehicle collapses by cause, and measures `designation:N`).
"""

from __future__ import annotations

import argparse
import sys
from multiprocessing import Pool
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

SEED = 2_010_000
# motion/disturbance[+other vehicles][@loss start:steps]; a rule of the search must be flown through the losses too,
# and through a loss among other vehicles (where the full plan's PID lost most to a search that reads the image centre)
PROTOCOLS = ("rectilinear/both", "random/uav", "s_curve/uav", "s_curve/both", "rectilinear/uav", "random/both",
             "random/none", "s_curve/vehicle", "random/none+3", "random/none@100:20", "random/none@100:60",
             "random/vehicle@100:60", "random/none+3@100:20")  # fmt: skip


def tracker_config(rule: str):
    """TrackerConfig of a rule spec (see the module docstring)."""
    from sim_bridge.tracker import SEARCH_CENTRES, TrackerConfig

    name, _, value = rule.partition(":")
    if name == "ratio":
        return TrackerConfig(size_ratio_limit=float(value))
    if name == "designation":  # designation:N, the operator's box of 2N px
        return TrackerConfig(designation_half_px=int(value))
    if name == "merge":  # merge:R or merge:R:S (the neighbour's share of the target's area)
        ratio, _, share = value.partition(":")
        return TrackerConfig(merge_area_ratio=float(ratio), merge_neighbour_share=float(share or 0.5))
    if name in SEARCH_CENTRES:
        return TrackerConfig(search_centre=name)
    raise SystemExit(f"unknown rule {rule!r}: {', '.join(SEARCH_CENTRES)}, ratio:R, merge:R[:S] or designation:N")


def fly(job: tuple[str, str, str, int, int]) -> tuple[str, str, str, list[float], list[float]]:
    """Lost frames % and mean p of each episode of one (protocol, pointing, rule, episodes, first episode)."""
    from sim_bridge.metrics import lost_frames_percent

    protocol, pointing, rule, _, _ = job
    frames = episode_frames(job)
    lost = [lost_frames_percent(f[:, 0] > 0.5) for f in frames]
    return protocol, pointing, rule, lost, [float(np.mean(f[:, 1])) for f in frames]


def episode_frames(job: tuple[str, str, str, int, int]) -> list[np.ndarray]:
    """Each episode's frames [steps, 4] of one (protocol, pointing, rule, episodes, first episode): whether the report
    is the target and p (the simulator's truth, to score), the camera state's zoom and tracker state."""
    protocol, pointing, rule, episodes, first = job
    from firmware_sim.controllers import make_controller
    from kurl_msgs.config import load_config
    from sim_bridge import tracker
    from sim_bridge.bound import truth_pointing
    from sim_bridge.flight import JsbsimUav
    from sim_bridge.simulator import Simulator

    chosen = tracker_config(rule)
    make_tracker = tracker.CameraTracker.__init__

    def with_rule(self, cam, cfg=None, recognizer=None) -> None:  # the simulator builds its tracker with the default
        make_tracker(self, cam, chosen, recognizer)

    tracker.CameraTracker.__init__ = with_rule  # a process per job (maxtasksperchild=1): nothing else sees it
    scene, _, loss = protocol.partition("@")
    scenario, _, distractors = scene.partition("+")
    motion, disturbance = scenario.split("/")
    overrides = {"target": {"motion": motion, "disturbance": disturbance}}
    if distractors:
        overrides["scene"] = {"distractors": int(distractors)}
    if loss:  # a signal loss: @start:steps (the paper's protocol is random/none@100:20)
        start, steps = loss.split(":")
        overrides["loss"] = {"start_step": int(start), "steps": int(steps)}
    cfg = load_config().with_overrides(**overrides)
    sim = Simulator(cfg, uav=JsbsimUav(cfg))
    out = []
    for episode in range(first, first + episodes):
        sim.reset(seed=SEED + episode, episode=episode)
        if pointing.startswith("bound"):
            controller = None
        elif pointing in ("kalman", "pid"):
            controller = make_controller(pointing, cfg)
        else:
            policy = Path(pointing) if pointing.endswith(".onnx") else ROOT / "models" / f"{pointing}.onnx"
            controller = make_controller("onnx", cfg, policy)
        rows = []
        for k in range(cfg.time.episode_steps):
            camera, uav = sim.camera_state(), sim.uav_state()
            if controller is not None and k == 0:
                controller.reset(camera, uav)
            sim.prefetch()
            rows.append((float(sim.truth.tracked), sim.truth.recognition_prob, camera.zoom, int(camera.tracker_state)))
            if controller is None:
                setpoint = truth_pointing(sim, knows_vibration=pointing == "bound")
            else:
                setpoint = controller.step(camera, uav).setpoint
                getattr(controller, "after_command", lambda: None)()
            sim.step(setpoint)
        out.append(np.array(rows, dtype=float))
    sim.uav.close()  # JSBSim's scratch folder
    return out


def paired_outcome(
    base: str, base_lost: np.ndarray, base_p: np.ndarray, lost: np.ndarray, mean_p: np.ndarray, first: int
) -> str:
    """A rule against `base` on the same episodes: the collapses (> 20 % of frames lost) it mends and makes, and the
    episodes whose mean p moves by more than 0.02 either way."""
    mended = first + np.flatnonzero((base_lost > 20) & (lost <= 20))
    made = first + np.flatnonzero((base_lost <= 20) & (lost > 20))
    better, worse = int((mean_p - base_p > 0.02).sum()), int((base_p - mean_p > 0.02).sum())
    return (
        f"against {base}: mends {mended.tolist()}, makes {made.tolist()}; mean p better by > 0.02 in {better} "
        f"episodes, worse in {worse}"
    )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--episodes", type=int, default=30)
    p.add_argument("--pointing", default="kalman,pid,bound")
    p.add_argument("--rules", default="prediction,alternate")
    p.add_argument("--protocols", default=",".join(PROTOCOLS))
    p.add_argument("--first-episode", type=int, default=0, help="the first episode: seed 2,010,000 + this")
    p.add_argument("--episode-list", action="store_true", help="also list each job's collapsed and lossy episodes")
    args = p.parse_args()
    first = args.first_episode
    jobs = [(protocol, pointing, rule, args.episodes, first) for protocol in args.protocols.split(",")
            for pointing in args.pointing.split(",") for rule in args.rules.split(",")]  # fmt: skip
    first_rule = {}  # (protocol, pointing): the first rule's per-episode figures, which the others are paired with
    with Pool(2, maxtasksperchild=1) as pool:
        for protocol, pointing, rule, lost, mean_p in pool.imap(fly, jobs):
            lost_a = np.array(lost)
            paired = first_rule.setdefault((protocol, pointing), (rule, lost_a, np.array(mean_p)))
            print(
                f"{protocol:18s} {pointing:12s} {rule:16s} mean p {np.mean(mean_p):.4f}  lost {lost_a.mean():5.2f} %"
                f"  collapses {int((lost_a > 20).sum())} (worst {lost_a.max():.1f} %)",
                flush=True,
            )
            if args.episode_list:  # which episodes collapse, and each episode's lost frames beyond 5 %
                print(
                    f"    collapsed: {(first + np.flatnonzero(lost_a > 20)).tolist()}; lost % > 5: "
                    f"{ {first + i: round(float(v), 1) for i, v in enumerate(lost_a) if v > 5} }",
                    flush=True,
                )
            if paired[0] != rule:
                print(
                    "    " + paired_outcome(paired[0], paired[1], paired[2], lost_a, np.array(mean_p), first),
                    flush=True,
                )


if __name__ == "__main__":
    main()
