"""`kurl-gs` / `python -m ground_station`: monitor, record, replay, summary, cmd. See docs/mavlink.md."""

from __future__ import annotations

import argparse
import signal
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import NoReturn

from ground_station import commands
from ground_station.link import DEFAULT_LISTEN, GroundLink, parse_udp_url
from ground_station.telemetry import LINK_TIMEOUT_S, FleetState, TelemetryState
from ground_station.tlog import TlogError, TlogWriter, read_tlog
from kurl_msgs import cli
from kurl_msgs.mavlink import SIGNING_KEY_ENV, VEHICLE_SYSTEM_ID, signing_key_from
from kurl_msgs.parent_watch import end_with_parent

DEFAULT_RECORD_DIR = Path("runs/gs")
REFRESH_HZ = 4.0
EXIT_REFUSED, EXIT_TIMEOUT, EXIT_USAGE = 1, 2, 64


def default_record_path(now: float | None = None) -> Path:
    return DEFAULT_RECORD_DIR / time.strftime("%Y%m%d-%H%M%S.tlog", time.localtime(now))


@contextmanager
def stop_on_signals() -> Iterator[Callable[[], bool]]:
    """Turns SIGTERM (and Ctrl-C) into a flag the receive loop checks, so the recorder closes its file cleanly."""
    stopped = False

    def handler(_signum: int, _frame: object) -> None:
        nonlocal stopped
        stopped = True

    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        yield lambda: stopped
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


def receive_loop(
    link: GroundLink,
    writer: TlogWriter | None,
    state: TelemetryState | FleetState,
    stopped: Callable[[], bool],
    on_tick: Callable[[], None] | None = None,
) -> None:
    """Receive, record (flushed per datagram batch), fold into the state, until stopped."""
    while not stopped():
        packets = link.receive(0.1)
        if writer is not None:
            writer.write((p.wall_us, p.raw) for p in packets)
        for packet in packets:
            state.apply(packet.msg, packet.wall_us / 1e6)
        if on_tick is not None:
            on_tick()


def cmd_monitor(args: argparse.Namespace) -> int:
    from rich.live import Live

    from ground_station.dashboard import render_dashboard

    state = FleetState()  # every vehicle that speaks on the link
    record_path = None if args.no_record else Path(args.record or default_record_path())
    with GroundLink(args.listen, outs=args.out) as link, stop_on_signals() as stopped:
        writer = TlogWriter(record_path) if record_path is not None else None
        title = f"KURL ground station  {args.listen}" + (f"  recording {record_path}" if record_path else "")
        next_draw = 0.0

        def render() -> object:
            return render_dashboard(state, time.time(), title=title, link_timeout_s=args.link_timeout)

        with Live(render(), auto_refresh=False, transient=False) as live:

            def draw() -> None:
                nonlocal next_draw
                if time.monotonic() >= next_draw:
                    live.update(render(), refresh=True)
                    next_draw = time.monotonic() + 1.0 / REFRESH_HZ

            try:
                receive_loop(link, writer, state, stopped, on_tick=draw)
            finally:
                if writer is not None:
                    writer.close()
                live.update(render(), refresh=True)  # the last screen shows the final state, not a throttled one
    if writer is not None:
        print(f"recorded {writer.records} messages to {record_path}")
    return 0


def cmd_record(args: argparse.Namespace) -> int:
    state = TelemetryState()
    with GroundLink(args.listen, outs=args.out) as link, stop_on_signals() as stopped:
        writer = TlogWriter(args.file)
        try:
            receive_loop(link, writer, state, stopped)
        finally:
            writer.close()
    if not args.quiet:
        print(f"recorded {writer.records} messages to {args.file}", file=sys.stderr)
    return 0


def cmd_replay(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.live import Live

    from ground_station.dashboard import render_dashboard

    if args.speed < 0:
        print("error: --speed must be >= 0 (0: as fast as possible)", file=sys.stderr)
        return EXIT_USAGE
    try:
        contents = read_tlog(args.file)
    except TlogError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_REFUSED
    state = FleetState()
    title = f"KURL ground station  replay {args.file}  x{args.speed:g}" if args.speed else f"replay {args.file}"
    if not contents.records:
        print(f"{args.file}: no MAVLink records", file=sys.stderr)
        return EXIT_REFUSED
    first_us, start = contents.records[0].stamp_us, time.monotonic()
    now_s = first_us / 1e6
    console = Console()
    with stop_on_signals() as stopped, Live(console=console, auto_refresh=False) as live:
        next_draw = 0.0
        for record in contents.records:
            if stopped():
                break
            if args.speed > 0:
                delay = start + (record.stamp_us - first_us) / 1e6 / args.speed - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            now_s = record.stamp_us / 1e6
            state.apply(record.msg, now_s)
            if time.monotonic() >= next_draw:
                live.update(render_dashboard(state, now_s, title=title, link_timeout_s=args.link_timeout), refresh=True)
                next_draw = time.monotonic() + 1.0 / REFRESH_HZ
        live.update(render_dashboard(state, now_s, title=title, link_timeout_s=args.link_timeout), refresh=True)
    damaged = f", {contents.bad_records} bad records" if contents.bad_records else ""
    truncated = f", last {contents.truncated_bytes} bytes truncated" if contents.truncated_bytes else ""
    print(f"replayed {len(contents.records)} records{damaged}{truncated}", file=sys.stderr)
    return 0


def cmd_summary(args: argparse.Namespace) -> int:
    from rich.console import Console

    from ground_station.summary import metrics_table, summarize

    try:
        metrics, plots = summarize(args.file, args.out, args.system)
    except TlogError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_REFUSED
    console = Console()
    console.print(metrics_table(metrics))
    for path in plots:
        console.print(f"wrote {path}")
    if not plots:
        console.print("no plots: the tlog holds no position, CLE, zoom or p telemetry")
    console.print(f"wrote {metrics['json']}")
    return 0


def cmd_command(args: argparse.Namespace) -> int:
    try:
        key = signing_key_from(args.signing_key)
        request = {
            "track": lambda: commands.track_point(args.x, args.y, system=args.system),
            "stop": lambda: commands.stop_tracking(system=args.system),
            "zoom": lambda: commands.set_zoom(args.percent, system=args.system),
            "point": lambda: commands.point_gimbal(args.pitch, args.yaw, system=args.system),
            "controller": lambda: commands.select_controller(args.name, system=args.system),
            "info": lambda: commands.request_camera_information(system=args.system),
        }[args.action]()
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return EXIT_USAGE
    with GroundLink(args.target, signing_key=key) as link:
        outcome = commands.run_command(link, request, system=args.system, timeout_s=args.timeout)
    if outcome.ok:
        print(outcome.message)
        return 0
    print(f"error: {outcome.message}", file=sys.stderr)
    return EXIT_TIMEOUT if outcome.reply is None else EXIT_REFUSED


udp_url = cli.checked_by(parse_udp_url)  # udpin:HOST:PORT or udpout:HOST:PORT


class _Parser(argparse.ArgumentParser):
    """argparse that exits EXIT_USAGE on bad arguments: its own status, 2, is `cmd`'s timeout."""

    def error(self, message: str) -> NoReturn:
        self.print_usage(sys.stderr)
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="kurl-gs", description="KURL ground station (MAVLink 2)")
    sub = parser.add_subparsers(dest="command", required=True)

    listen = argparse.ArgumentParser(add_help=False)
    listen.add_argument(
        "--listen", type=udp_url, default=DEFAULT_LISTEN, help=f"where the vehicle sends to (default {DEFAULT_LISTEN})"
    )
    listen.add_argument(
        "--out", "--forward", dest="out", type=udp_url, action="append", default=[], metavar="udpout:HOST:PORT",
        help="relay telemetry to another ground station and route its commands to the vehicle (repeatable)",
    )  # fmt: skip
    timeout = argparse.ArgumentParser(add_help=False)
    timeout.add_argument(
        "--link-timeout", type=cli.seconds, default=LINK_TIMEOUT_S, help="seconds without heartbeat = link lost"
    )

    p = sub.add_parser("monitor", parents=[listen, timeout], help="live dashboard (records while it runs)")
    p.add_argument("--record", metavar="FILE", help="tlog to write (default runs/gs/<timestamp>.tlog)")
    p.add_argument("--no-record", action="store_true", help="do not record")
    p.set_defaults(run=cmd_monitor)

    p = sub.add_parser("record", parents=[listen], help="record a .tlog until Ctrl-C / SIGTERM")
    p.add_argument("file")
    p.add_argument("--quiet", action="store_true", help="no closing line on stderr")
    p.set_defaults(run=cmd_record)

    p = sub.add_parser("replay", parents=[timeout], help="a .tlog through the dashboard")
    p.add_argument("file")
    p.add_argument("--speed", type=float, default=1.0, help="x real time; 0 = as fast as possible")
    p.set_defaults(run=cmd_replay)

    p = sub.add_parser("summary", help="metrics table and PNG plots of a .tlog")
    p.add_argument("file")
    p.add_argument("--out", help="output folder (default <tlog>_summary next to the tlog)")
    p.add_argument(
        "--system", type=cli.system_id, default=VEHICLE_SYSTEM_ID, help="the vehicle of a fleet's tlog (default 1)"
    )
    p.set_defaults(run=cmd_summary)

    common = argparse.ArgumentParser(add_help=False)
    common.add_argument(
        "--target",
        type=udp_url,
        default=DEFAULT_LISTEN,
        help="udpin:HOST:PORT (listen for the vehicle) or udpout:HOST:PORT",
    )
    common.add_argument("--timeout", type=cli.seconds, default=3.0, help="seconds to wait for the acknowledgement")
    common.add_argument(
        "--signing-key", metavar="HEX", help=f"32-byte MAVLink 2 signing key (default ${SIGNING_KEY_ENV})"
    )
    common.add_argument("--system", type=cli.system_id, default=VEHICLE_SYSTEM_ID, help="target system id")
    p = sub.add_parser("cmd", help="send a command to the camera and wait for its ACK")
    actions = p.add_subparsers(dest="action", required=True)
    a = actions.add_parser("track", parents=[common], help="start tracking at an image point (default centre)")
    a.add_argument("x", type=float, nargs="?", default=0.5)
    a.add_argument("y", type=float, nargs="?", default=0.5)
    actions.add_parser("stop", parents=[common], help="stop tracking")
    a = actions.add_parser("zoom", parents=[common], help="zoom to PERCENT of the range")
    a.add_argument("percent", type=float)
    a = actions.add_parser("point", parents=[common], help="manual pointing (not while tracking)")
    a.add_argument("pitch", type=float, help="degrees, negative looks down")
    a.add_argument("yaw", type=float, help="degrees, bearing from north")
    a = actions.add_parser("controller", parents=[common], help="choose the controller: pid, kalman, onnx (alias kurl)")
    a.add_argument("name")
    actions.add_parser("info", parents=[common], help="request CAMERA_INFORMATION")
    p.set_defaults(run=cmd_command)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    end_with_parent()  # `just hil`'s recorder ends with it (its SIGTERM: the tlog is closed), even when it is killed
    return int(args.run(args))


if __name__ == "__main__":
    sys.exit(main())
