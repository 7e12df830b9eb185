"""`just hil`: the simulator and the onboard controller as separate processes over Zenoh on 127.0.0.1.

Starts the controller (firmware_sim), the simulator (sim_bridge) and a MAVLink recorder that writes a tlog of the run
next to summary.json, forwards each process's output, prints a summary table, and stops every child on exit or Ctrl-C.
The exit status is non-zero when any process fails. With `--vehicles N`, a fleet: one Zenoh router process
(sim_bridge.router) and N pairs, its clients, each vehicle with its own uav id, MAVLink system id, seeds and run
folder (sim_bridge.fleet); one recorder takes every vehicle's MAVLink into one tlog. `--video` adds camera.mp4 to
each vehicle's folder (sim_bridge.camera_video).
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import socket
import sys
import time
from datetime import datetime
from pathlib import Path

from kurl_msgs import cli
from kurl_msgs.config import ConfigError, load_config
from kurl_msgs.parent_watch import child_env, end_with_parent
from kurl_msgs.paths import CONTROLLER_NAMES, DEFAULT_CONTROLLER, DEFAULT_POLICIES, RUNS_DIR
from sim_bridge.child_processes import Child, ChildProcesses
from sim_bridge.cli import add_scenario_args
from sim_bridge.fleet import Vehicle, fleet, fleet_summary
from sim_bridge.router import ROUTER_READY_LINE

ROUTER_READY_TIMEOUT_S = 30.0


EPHEMERAL_PORTS = Path("/proc/sys/net/ipv4/ip_local_port_range")
# above Ray's worker ports (10002-19999 by default): a port handed out here must not be one a child process
# (a Ray node) takes for itself
LOWEST_FREE_PORT = 20000


def _ephemeral_port_start() -> int:
    try:
        return int(EPHEMERAL_PORTS.read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return 49152  # the IANA range, which macOS and Windows use


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    """A port on 127.0.0.1 that was free a moment ago, for a child process that must be given a number up front.

    Drawn below the kernel's ephemeral range: a port from that range can become the source port of an outgoing
    connection before its listener starts - a client retrying a port nobody listens on yet even connects to itself
    (TCP simultaneous open) and holds it, and the listener then fails with "address in use"."""
    start = _ephemeral_port_start()
    room = start > LOWEST_FREE_PORT + 1000  # else the kernel's choice (port 0), the best there is
    rng = random.SystemRandom()
    for _ in range(100):
        with socket.socket(socket.AF_INET, kind) as s:
            try:
                s.bind(("127.0.0.1", rng.randrange(LOWEST_FREE_PORT, start) if room else 0))
            except OSError:
                continue
            return s.getsockname()[1]
    raise OSError(f"no free port on 127.0.0.1 between {LOWEST_FREE_PORT} and {start}")


def default_controller() -> str:
    """The committed learned policy (kurl_msgs.paths.DEFAULT_CONTROLLER) when its file is there, else kalman."""
    policy = DEFAULT_POLICIES.get(DEFAULT_CONTROLLER)
    return DEFAULT_CONTROLLER if policy is None or policy.exists() else "kalman"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="just hil", description=__doc__.split("\n\n")[0])
    add_scenario_args(p)
    p.add_argument(
        "--controller",
        default=None,
        choices=CONTROLLER_NAMES,
        help=f"onboard controller (default: {DEFAULT_CONTROLLER}, the committed learned policy, when its file "
        "exists, else kalman)",
    )
    p.add_argument("--model", default=None, help="ONNX policy for --controller onnx")
    p.add_argument("--out", default=None, help="run folder (default runs/hil-<time>)")
    p.add_argument("--no-tlog", action="store_true", help="do not record a MAVLink tlog")
    p.add_argument(
        "--gcs",
        default="udpout:127.0.0.1:14550",
        help="where the recorder forwards MAVLink for a live ground station ('none' to disable)",
    )
    p.add_argument("--quiet", action="store_true", help="no per-episode lines")
    p.add_argument(
        "--vehicles",
        type=cli.positive(int),
        default=None,
        metavar="N",
        help="a fleet: N simulator and controller pairs through one Zenoh router, vehicle k as uav<k>, "
        "MAVLink system --system-id + k - 1, seeds --seed + (k - 1) * 1000, in <out>/uav<k>/",
    )
    p.add_argument(
        "--flight-in-process",
        action="store_true",
        help="each simulator flies its aircraft in its own process instead of a child a period ahead (as a "
        "fleet does: its simulators already keep every core busy)",
    )
    p.add_argument("--video", action="store_true", help="write the camera's video, camera.mp4, in the run folder")
    p.add_argument(
        "--profile",
        action="store_true",
        help="run the simulator and the controller under cProfile: simulator.prof and controller.prof in the run "
        "folder (python -m pstats FILE)",
    )
    p.add_argument(
        "--video-binning",
        type=int,
        choices=(1, 2, 4),
        default=None,
        help="the video's readout: 1 = 1024 x 768, 2 = 512 x 384 (default), 4 = 256 x 192",
    )
    return p  # fmt: skip


def _passthrough(args: argparse.Namespace) -> list[str]:
    """The scenario flags, as given, for every simulator (those that tell vehicles apart are added per vehicle)."""
    flags = []
    for name in (
        "config",
        "episodes",
        "steps",
        "motion",
        "disturbance",
        "aircraft",
        "altitude",
        "vehicle_speed",
        "wind",
        "wind_from",
        "distractors",
        "loss_start",
        "loss_steps",
        "rtf",
    ):
        value = getattr(args, name)
        if value is not None:
            flags += [f"--{name.replace('_', '-')}", str(value)]
    if args.realtime:
        flags.append("--realtime")
    if args.video_binning is not None:
        flags += ["--video-binning", str(args.video_binning)]
    return flags


def _vehicles(args: argparse.Namespace, out: Path) -> list[Vehicle]:
    """One vehicle as the flags say, or the fleet of --vehicles (ValueError for flags a fleet cannot take)."""
    if args.vehicles is None:
        return [Vehicle(args.uav_id, args.system_id, args.seed, out)]
    if args.uav_id:
        raise ValueError("--uav-id names one vehicle; a fleet's are uav1..uavN")
    if args.zenoh_mode == "peer":
        raise ValueError("a fleet's vehicles are clients of its Zenoh router: --zenoh-mode peer does not apply")
    return fleet(args.vehicles, args.seed, args.system_id or 1, args.episodes, out)


def vehicle_commands(args: argparse.Namespace, controller: str, vehicle: Vehicle, endpoint: str, zenoh_mode: str | None,
                     mavlink_out: str) -> tuple[list[str], list[str]]:  # fmt: skip
    """The controller's and the simulator's command lines for one vehicle."""
    py = sys.executable
    ident = []
    if vehicle.uav_id:
        ident += ["--uav-id", vehicle.uav_id]
    if vehicle.system_id is not None:
        ident += ["--system-id", str(vehicle.system_id)]
    if zenoh_mode:
        ident += ["--zenoh-mode", zenoh_mode]
    fw = [py, "-m", "firmware_sim", "--controller", controller, "--endpoint", endpoint, "--mavlink-out", mavlink_out,
          *ident]  # fmt: skip
    if args.model:
        fw += ["--model", args.model]
    if args.config:
        fw += ["--config", str(args.config)]
    if args.rtf or args.realtime:
        fw += ["--rtf", str(args.rtf or 1.0)]
    counters_path = vehicle.out / "controller_counters.json"  # the controller's own counts, written when it stops
    counters_path.unlink(missing_ok=True)  # a rerun into the same folder must not report the last run's
    fw += ["--counters-out", str(counters_path)]
    sim = [py, "-m", "sim_bridge", *_passthrough(args), "--seed", str(vehicle.seed), *ident, "--endpoint", endpoint,
           "--out", str(vehicle.out), "--label", controller, "--mavlink-out", mavlink_out]  # fmt: skip
    if args.video:
        sim += ["--video", str(vehicle.out / "camera.mp4")]
    if args.profile:
        fw += ["--profile-out", str(vehicle.out / "controller.prof")]
        sim += ["--profile-out", str(vehicle.out / "simulator.prof")]
    if args.flight_in_process or args.vehicles is not None:
        sim.append("--flight-in-process")
    return fw, sim


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    # SIGTERM stops the run as Ctrl-C does: every child is stopped, none is left running. SIGINT is set too: a process
    # started in the background of a non-interactive shell inherits it ignored, and Python then never raises
    # KeyboardInterrupt, so neither Ctrl-C nor `kill -INT` would stop the run
    for stop_signal in (signal.SIGTERM, signal.SIGINT):
        signal.signal(stop_signal, signal.default_int_handler)
    end_with_parent()  # started by an evaluation's worker: a SIGTERM of its own once that worker is gone
    controller = args.controller or default_controller()
    out = Path(args.out) if args.out else RUNS_DIR / f"hil-{datetime.now():%Y%m%d-%H%M%S}"
    try:
        load_config(args.config)  # every child reads it: a bad file is said once, before anything starts
        vehicles = _vehicles(args, out)
    except (ConfigError, ValueError) as exc:
        print(f"hil: {exc}", file=sys.stderr)
        return 2
    for v in vehicles:
        v.out.mkdir(parents=True, exist_ok=True)
    is_fleet = args.vehicles is not None
    endpoint = args.endpoint or f"tcp/127.0.0.1:{free_port()}"
    # every child ends with this process, even when it is killed outright (kurl_msgs.parent_watch)
    children = ChildProcesses(child_env({**os.environ, "PYTHONUNBUFFERED": "1", "MAVLINK20": "1"}))
    sims: list[Child] = []
    tlog = None
    what = f"{len(vehicles)} vehicles through the Zenoh router {endpoint}" if is_fleet else f"Zenoh {endpoint}"
    print(f"hil: {controller} controller, {args.episodes} episode(s), {what}, output {out}", flush=True)
    t0 = time.perf_counter()
    try:
        if is_fleet:
            router = children.start("router", [sys.executable, "-m", "sim_bridge.router", "--listen", endpoint],
                                    prefix="[router] ", ready_line=ROUTER_READY_LINE)  # fmt: skip
            children.wait_ready(router, ROUTER_READY_TIMEOUT_S)
        mavlink_out, tlog = _start_recorder(args, out, children)
        pairs = [vehicle_commands(args, controller, v, endpoint, "client" if is_fleet else args.zenoh_mode, mavlink_out)
                 for v in vehicles]  # fmt: skip
        controllers = [children.start(f"firmware {v.label}", fw, prefix=f"[{v.label}] " if is_fleet else None)
                       for v, (fw, _) in zip(vehicles, pairs)]  # fmt: skip
        for v, (_, sim) in zip(vehicles, pairs):
            sims.append(children.start(f"simulator {v.label}" if is_fleet else "simulator", sim, quiet=args.quiet,
                                       prefix=f"[{v.label}] " if is_fleet else None))  # fmt: skip
        rc = children.watch(sims, {s.name: c for s, c in zip(sims, controllers)})
    except RuntimeError as exc:  # the router did not come up
        print(f"hil: {exc}", file=sys.stderr)
        rc = 1
    except KeyboardInterrupt:
        print("hil: interrupted, stopping", file=sys.stderr)
        rc = 130
    rc = children.stop_all(rc, sims)
    if rc != 0:
        return rc
    summaries = [_finish_summary(v, time.perf_counter() - t0, tlog) for v in vehicles]
    if not is_fleet:
        print_summary(summaries[0])
        return 0
    for v, s in zip(vehicles, summaries):
        print(f"{v.uav_id}: MAVLink system {v.system_id}, seed {v.seed}, {v.out}")
        print_summary(s)
    facts = fleet_summary(vehicles, summaries, endpoint)
    (out / "fleet.json").write_text(json.dumps(facts, indent=2) + "\n")
    print(
        f"fleet: {facts['vehicles']} vehicles, {facts['steps']} steps in {facts['wall_seconds']:.1f} s: "
        f"{facts['aggregate_steps_per_s']} steps/s together; {out / 'fleet.json'}"
    )
    return 0


def _start_recorder(args: argparse.Namespace, out: Path, children: ChildProcesses) -> tuple[str, Path | None]:
    """The MAVLink recorder of the run (one for every vehicle: the tlog holds their system ids), forwarding to the
    live ground station; returns where the vehicles send MAVLink and the tlog (None: no recorder)."""
    if args.mavlink_out is not None or args.no_tlog:
        return args.mavlink_out or "none", None
    tlog_port = free_port(socket.SOCK_DGRAM)
    tlog = out / "flight.tlog"
    record = [sys.executable, "-m", "ground_station", "record", str(tlog), "--listen", f"udpin:127.0.0.1:{tlog_port}",
              "--quiet"]  # fmt: skip
    if args.gcs and args.gcs != "none":
        record += ["--forward", args.gcs]
    children.start("recorder", record)
    return f"udpout:127.0.0.1:{tlog_port}", tlog


def _finish_summary(vehicle: Vehicle, wall_s: float, tlog: Path | None) -> dict:
    """summary.json of one vehicle with what only `just hil` knows: its wall time, the tlog, the controller's counts."""
    summary_path = vehicle.out / "summary.json"
    summary = json.loads(summary_path.read_text())
    summary["hil_wall_seconds"] = round(wall_s, 3)
    summary["tlog"] = str(tlog) if tlog is not None else None
    summary.update(_controller_counts(vehicle.out / "controller_counters.json"))
    summary_path.write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def _controller_counts(path: Path) -> dict:
    """fallback_steps, watchdog_trips, controller_faults of the controller (None each if it left no counts)."""
    counts = json.loads(path.read_text()) if path.exists() else {}
    return {key: counts.get(key) for key in ("fallback_steps", "watchdog_trips", "controller_faults")}


def print_summary(s: dict) -> None:
    def f(key: str, spec: str = ".2f") -> str:
        v = s.get(key)
        return "-" if v is None else format(v, spec)

    def ratio(num: str, den: str, spec: str) -> str:
        return format(s[num] / s[den], spec) if s.get(num) is not None and s.get(den) else "-"

    rows = [
        ("controller", str(s.get("controller"))),
        ("episodes x steps", f"{s.get('episodes')} x {s.get('steps', 0) // max(s.get('episodes') or 1, 1)}"),
        ("CLE median / p90 (px)", f"{f('cle_px_median', '.1f')} / {f('cle_px_p90', '.1f')}"),
        ("pointing error median (deg)", f("pointing_error_deg_median", ".3f")),
        ("lost frames (%)", f("lost_frames_percent")),
        ("Ro (%)", f("ro_percent")),
        ("inFoV / outFoV", f"{f('infov', 'd')} / {f('outfov', 'd')}"),
        ("never re-acquired (%)", f("never_reacquired_percent", ".1f")),
        ("mean p", f("recognition_p_mean", ".3f")),
        ("mean zoom", f("zoom_mean", ".0f")),
        (
            "fallback steps / watchdog trips / faults",
            f"{f('fallback_steps', 'd')} / {f('watchdog_trips', 'd')} / {f('controller_faults', 'd')}",
        ),
        (
            "sim / episodes' wall / whole run (s)",
            f"{f('sim_seconds', '.1f')} / {f('loop_wall_seconds', '.2f')} / {f('wall_seconds', '.2f')}",
        ),
        (
            "real-time factor, episodes / whole run",
            f"{ratio('sim_seconds', 'loop_wall_seconds', '.1f')}x / {ratio('sim_seconds', 'wall_seconds', '.0f')}x",
        ),
        ("waiting for commands (% of episodes)", ratio("command_wait_seconds", "loop_wall_seconds", ".1%")),
    ]
    width = max(len(k) for k, _ in rows)
    print("-" * (width + 24))
    for k, v in rows:
        print(f"{k:<{width}}  {v}")
    print("-" * (width + 24))


if __name__ == "__main__":
    sys.exit(main())
