"""`just hil`: the simulator and the onboard controller as separate processes over Zenoh on 127.0.0.1.

Starts the controller (firmware_sim), the simulator (sim_bridge) and a MAVLink recorder that writes a tlog of the run
next to summary.json, forwards each process's output, prints a summary table, and stops every child on exit or Ctrl-C.
The exit status is non-zero when any process fails.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import time
from datetime import datetime
from pathlib import Path

from kurl_msgs.paths import DEFAULT_POLICIES, RUNS_DIR
from sim_bridge.cli import add_scenario_args


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="just hil", description=__doc__.split("\n\n")[0])
    add_scenario_args(p)
    p.add_argument("--controller", default=None, choices=("kurl", "kurl_nosrm", "onnx", "kalman", "pid"),
                   help="onboard controller (default: kurl when models/kurl_policy.onnx exists, else kalman)")
    p.add_argument("--model", default=None, help="ONNX policy for --controller onnx")
    p.add_argument("--out", default=None, help="run folder (default runs/hil-<time>)")
    p.add_argument("--no-tlog", action="store_true", help="do not record a MAVLink tlog")
    p.add_argument("--gcs", default="udpout:127.0.0.1:14550",
                   help="where the recorder forwards MAVLink for a live ground station ('none' to disable)")
    p.add_argument("--quiet", action="store_true", help="no per-episode lines")
    return p


def _passthrough(args: argparse.Namespace) -> list[str]:
    """The scenario flags, as given, for the simulator."""
    flags = []
    for name in ("config", "episodes", "steps", "motion", "disturbance", "seed", "aircraft", "altitude",
                 "vehicle_speed", "wind", "wind_from", "distractors", "loss_start", "loss_steps", "uav_id", "rtf"):
        value = getattr(args, name)
        if value is not None:
            flags += [f"--{name.replace('_', '-')}", str(value)]
    if args.realtime:
        flags.append("--realtime")
    return flags


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    controller = args.controller or ("kurl" if DEFAULT_POLICIES["kurl"].exists() else "kalman")
    out = Path(args.out) if args.out else RUNS_DIR / f"hil-{datetime.now():%Y%m%d-%H%M%S}"
    out.mkdir(parents=True, exist_ok=True)
    endpoint = args.endpoint or f"tcp/127.0.0.1:{free_port()}"
    py = sys.executable
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "MAVLINK20": "1"}
    children: list[tuple[str, subprocess.Popen]] = []

    mavlink_out = args.mavlink_out
    if mavlink_out is None and not args.no_tlog:
        tlog_port = free_port(socket.SOCK_DGRAM)
        mavlink_out = f"udpout:127.0.0.1:{tlog_port}"
        record = [py, "-m", "ground_station", "record", str(out / "flight.tlog"), "--listen", f"udpin:127.0.0.1:{tlog_port}",
                  "--quiet"]
        if args.gcs and args.gcs != "none":
            record += ["--forward", args.gcs]
        children.append(("recorder", subprocess.Popen(record, env=env)))
    mavlink_out = mavlink_out or "none"

    fw = [py, "-m", "firmware_sim", "--controller", controller, "--endpoint", endpoint, "--mavlink-out", mavlink_out]
    if args.model:
        fw += ["--model", args.model]
    if args.uav_id:
        fw += ["--uav-id", args.uav_id]
    if args.config:
        fw += ["--config", str(args.config)]
    if args.rtf or args.realtime:
        fw += ["--rtf", str(args.rtf or 1.0)]
    counters_path = out / "controller_counters.json"  # the controller's own counts, written when it stops
    counters_path.unlink(missing_ok=True)  # a rerun into the same folder must not report the last run's
    fw += ["--counters-out", str(counters_path)]
    sim = [py, "-m", "sim_bridge", *_passthrough(args), "--endpoint", endpoint, "--out", str(out), "--label", controller,
           "--mavlink-out", mavlink_out]

    print(f"hil: {controller} controller, {args.episodes} episode(s), Zenoh {endpoint}, output {out}", flush=True)
    t0 = time.perf_counter()
    rc = 1
    try:
        children.append(("firmware", subprocess.Popen(fw, env=env)))
        sim_proc = subprocess.Popen(sim, env=env, stdout=subprocess.DEVNULL if args.quiet else None)
        children.append(("simulator", sim_proc))
        while sim_proc.poll() is None:
            for name, proc in children:
                if proc is not sim_proc and proc.poll() is not None and proc.returncode != 0:
                    print(f"hil: {name} exited with status {proc.returncode}", file=sys.stderr)
                    return 1
            time.sleep(0.05)
        rc = sim_proc.returncode
        if rc != 0:
            print(f"hil: simulator exited with status {rc}", file=sys.stderr)
            return rc
    except KeyboardInterrupt:
        print("hil: interrupted, stopping", file=sys.stderr)
        rc = 130
        return rc
    finally:
        for name, proc in reversed(children):
            _stop(proc)
            if proc.returncode not in (0, -signal.SIGTERM, None) and rc == 0 and name != "simulator":
                print(f"hil: {name} exited with status {proc.returncode}", file=sys.stderr)
                rc = 1
    summary_path = out / "summary.json"
    summary = json.loads(summary_path.read_text())
    summary["hil_wall_seconds"] = round(time.perf_counter() - t0, 3)
    summary["tlog"] = str(out / "flight.tlog") if not args.no_tlog and args.mavlink_out is None else None
    summary.update(_controller_counts(counters_path))
    summary_path.write_text(json.dumps(summary, indent=2) + "\n")
    print_summary(summary)
    return rc


def _controller_counts(path: Path) -> dict:
    """fallback_steps, watchdog_trips, controller_faults of the controller (None each if it left no counts)."""
    counts = json.loads(path.read_text()) if path.exists() else {}
    return {key: counts.get(key) for key in ("fallback_steps", "watchdog_trips", "controller_faults")}


def _stop(proc: subprocess.Popen, grace_s: float = 5.0) -> None:
    if proc.poll() is not None:
        return
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(grace_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def print_summary(s: dict) -> None:
    def f(key: str, spec: str = ".2f") -> str:
        v = s.get(key)
        return "-" if v is None else format(v, spec)

    rows = [
        ("controller", str(s.get("controller"))),
        ("episodes x steps", f"{s.get('episodes')} x {s.get('steps', 0) // max(s.get('episodes') or 1, 1)}"),
        ("CLE median / p90 (px)", f"{f('cle_px_median', '.1f')} / {f('cle_px_p90', '.1f')}"),
        ("pointing error median (deg)", f("pointing_error_deg_median", ".3f")),
        ("lost frames (%)", f("lost_frames_percent")),
        ("Ro (%)", f("ro_percent")),
        ("inFoV / outFoV", f"{s.get('infov', '-')} / {s.get('outfov', '-')}"),
        ("never re-acquired (%)", f("never_reacquired_percent", ".1f")),
        ("mean p", f("recognition_p_mean", ".3f")),
        ("mean zoom", f("zoom_mean", ".0f")),
        ("fallback steps / watchdog trips / faults",
         f"{f('fallback_steps', 'd')} / {f('watchdog_trips', 'd')} / {f('controller_faults', 'd')}"),
        ("sim / wall (s)", f"{f('sim_seconds', '.1f')} / {f('wall_seconds', '.2f')}"),
        ("real-time factor", f"{s['sim_seconds'] / s['wall_seconds']:.0f}x" if s.get("wall_seconds") else "-"),
    ]
    width = max(len(k) for k, _ in rows)
    print("-" * (width + 24))
    for k, v in rows:
        print(f"{k:<{width}}  {v}")
    print("-" * (width + 24))


if __name__ == "__main__":
    sys.exit(main())
