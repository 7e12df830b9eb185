"""`just bench`: one table of every speed, memory and tracking figure of the project, each with its target, written to
reports/bench.json.

    python -m benchmarks [--quick] [--soak SIM_SECONDS] [--no-faults] [--against REV] [--out reports/bench.json]

Speed and memory are measured in this run, on this machine, side by side (the machines are shared and noisy: medians
of repeats and ratios of things measured together): lockstep over Zenoh, a fleet's aggregate steps/s through one
Zenoh router (1, 2, 4 vehicles), the controller's decision time, start-up
and memory, the world model against the full simulator, PPO training, ONNX Runtime against torch eager, tlog writes
(benchmarks.runtime, benchmarks.learning). Figures that take longer than a benchmark should are read from the
artefacts that measured them, and the row says so: `just train`'s wall time (models/checkpoints/train_report.json)
and the tracking targets of `just eval` (reports/results.json, benchmarks.tracking). Rows whose artefact does not
exist yet say so instead of printing a number. `--against REV` adds lockstep at another revision, flown in turn
with this tree's (benchmarks.against): the way to measure a change to the step on a noisy machine.
"""

from __future__ import annotations

import os

# The world model runs as `just train` runs it: OpenBLAS single-threaded (policy_export.train says why). Set before
# numpy loads OpenBLAS; nothing else in the table multiplies matrices large enough to use a second thread.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import sys
from pathlib import Path

from benchmarks.against import RevisionError, bench_against, resolve_revision
from benchmarks.learning import bench_inference, bench_training, bench_world_model
from benchmarks.runtime import (
    bench_batch_kalman,
    bench_bus_round_trip,
    bench_decision_time,
    bench_faults,
    bench_fleet,
    bench_lockstep,
    bench_soak,
    bench_startup,
    bench_tlog,
)
from benchmarks.sensing import bench_step_breakdown, bench_tracker
from benchmarks.table import Row, print_table, write_json
from benchmarks.tracking import bench_tracking
from kurl_msgs.paths import REPORTS_DIR


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="just bench", description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="short measurements (a smoke test)")
    p.add_argument("--soak", type=float, default=None,
                   help="simulated seconds of the lockstep soak (default 600, --quick 0: none); the hour-long one is "
                        "`just test-slow`'s")  # fmt: skip
    p.add_argument(
        "--no-faults",
        dest="faults",
        action="store_false",
        help="skip timing the watchdog's failsafe detection (camera states stopped 5 times)",
    )
    p.add_argument(
        "--against",
        metavar="REV",
        default=None,
        help="also fly lockstep at this git revision and here in turn (kalman and kurl_plus): their ratio",
    )
    p.add_argument("--out", type=Path, default=REPORTS_DIR / "bench.json")
    args = p.parse_args(argv)
    quick = args.quick
    if args.against:
        try:
            args.against = resolve_revision(args.against)  # before a minute of measurements, not after
        except RevisionError as exc:
            print(f"bench: --against: {exc}", file=sys.stderr)
            return 2
    if args.soak is None:
        args.soak = 0.0 if quick else 600.0
    rows: list[Row] = []
    rows += bench_lockstep(episodes=1 if quick else 3, repeats=1 if quick else 3)
    if args.against:
        try:
            rows += bench_against(args.against, episodes=1 if quick else 3, repeats=1 if quick else 5)
        except RevisionError as exc:  # the worktree could not be made (a path in use, a damaged repository)
            print(f"bench: --against: {exc}", file=sys.stderr)
            return 2
    rows += bench_step_breakdown(steps=100 if quick else 400)
    rows += bench_bus_round_trip(messages=200 if quick else 2000)
    rows += bench_tracker(frames=20 if quick else 200)
    rows += bench_fleet(episodes=1 if quick else 2)
    rows += bench_decision_time(steps=100 if quick else 400, repeats=1 if quick else 3)
    rows += bench_batch_kalman(steps=10 if quick else 50)
    rows += bench_startup(repeats=1 if quick else 5)
    rows += bench_world_model(seconds=0.3 if quick else 2.0)
    rows += bench_inference(steps=200 if quick else 2000)
    rows += bench_training(iterations=1 if quick else 3)
    rows += bench_tlog(records=2000 if quick else 20000)
    rows += bench_tracking()
    if args.faults:
        rows += bench_faults(trials=3 if quick else 5)
    if args.soak:
        rows += bench_soak(args.soak)
    print_table(rows)
    write_json(rows, args.out, quick)
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
