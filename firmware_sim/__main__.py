"""The onboard computer: answers each camera state with a gimbal command from the active controller.

Imports nothing heavy (numpy, onnxruntime, zenoh, pymavlink): it starts in a fraction of a second, as a companion
computer's process must. The control logic is firmware_sim.onboard (watchdog, failsafe, safety clamp); this module
parses the command line and runs the loop over Zenoh.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import time
from pathlib import Path

from firmware_sim.controllers import ModelError
from firmware_sim.onboard import OnboardController
from firmware_sim.operator_link import OperatorLink, report_events
from firmware_sim.settings import CONTROLLERS, policy_model, settings_from_args
from kurl_msgs import cli, keys
from kurl_msgs.bus import Inbox, zenoh_config
from kurl_msgs.config import ConfigError
from kurl_msgs.parent_watch import end_with_parent
from kurl_msgs.profiling import add_profile_arg, profiled
from kurl_msgs.security import SecurityError
from kurl_msgs.wire import HEADER

UAV_STATE_WAIT_S = 0.05


def run(args: argparse.Namespace) -> int:
    try:
        settings = settings_from_args(args)
    except (ConfigError, ModelError, SecurityError, ValueError) as exc:
        print(f"firmware: {exc}", file=sys.stderr)
        return 2

    import zenoh

    cfg = settings.cfg
    onboard = OnboardController(cfg, settings.controller, settings.watchdog_s, settings.time_scale)
    try:
        link = OperatorLink.open(onboard, settings.signing_key, policy_model(args.controller, args.model))
    except (OSError, ValueError) as exc:
        print(f"firmware: MAVLink {cfg.network.mavlink_out}: {exc}", file=sys.stderr)
        return 2
    uav = cfg.network.uav_id
    camera_inbox, uav_inbox = Inbox(), Inbox()
    stop = False

    def _stop(*_: object) -> None:
        nonlocal stop
        stop = True

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    # In real time a missing UAV state is most likely lost (it is published just before its camera state, on the same
    # link): waiting for it must not make the command late, so wait at most a tenth of the period. In lockstep the
    # simulator waits for this step's command, so wait for this step's UAV state as long as the watchdog would (a
    # shorter wait let a loaded machine decide on the previous step's state: a run that depended on timing).
    uav_wait_s = min(UAV_STATE_WAIT_S, 0.1 * cfg.time.control_period_s / args.rtf) if args.rtf else settings.watchdog_s
    try:
        session = zenoh.open(
            zenoh_config(
                cfg.network.zenoh_endpoint, listen=False, mode=cfg.network.zenoh_mode, extra=settings.zenoh_extra
            )
        )
    except zenoh.ZError as exc:
        how = "open Zenoh on" if cfg.network.zenoh_mode == "peer" else "reach the Zenoh router at"
        print(f"firmware: cannot {how} {cfg.network.zenoh_endpoint}: {exc}", file=sys.stderr)
        return 2
    with session:
        cmd_pub = session.declare_publisher(keys.gimbal_cmd(uav))
        status_pub = session.declare_publisher(keys.controller_status(uav))
        session.declare_subscriber(keys.uav_state(uav), uav_inbox)
        session.declare_subscriber(keys.camera_state(uav), camera_inbox)
        token = session.liveliness().declare_token(keys.controller_alive(uav))
        print(f"firmware: {args.controller} controller up on {cfg.network.zenoh_endpoint} ({uav}, MAVLink system "
              f"{cfg.network.mavlink_system_id}), "
              f"watchdog {onboard.watchdog.timeout_s:.3f} s", flush=True)  # fmt: skip
        try:
            while not stop:
                payload = camera_inbox.get(timeout=onboard.wait_s(time.monotonic()))
                for p in uav_inbox.drain():
                    onboard.on_uav_state(p)
                if payload is not None:
                    _await_uav_state(onboard, uav_inbox, payload, uav_wait_s)
                    cmd = onboard.on_camera_state(payload, time.monotonic())
                    if cmd is not None and args.inject_delay_ms:
                        time.sleep(args.inject_delay_ms / 1000.0)  # fault injection: a slow onboard computer
                else:
                    cmd = onboard.poll_watchdog(time.monotonic())
                if cmd is not None:
                    cmd_pub.put(cmd.encode())
                    status_pub.put(onboard.status().encode())
                    onboard.after_command()
                # the reason first, then the telemetry that shows it
                report_events(onboard, link.component if link is not None else None)
                if cmd is not None and link is not None:
                    link.step()
        finally:
            token.undeclare()
            c = onboard.final_counts()
            print(f"firmware: stopped; {c['commands']} commands, {c['rx_rejected']} rejected, {c['watchdog_trips']} "
                  f"watchdog trips, {c['controller_faults']} controller faults, {c['fallback_steps']} fallback steps",
                  file=sys.stderr, flush=True)  # fmt: skip
            if args.counters_out:
                Path(args.counters_out).write_text(json.dumps(c) + "\n")
            if link is not None:
                link.close()
    return 0


def _await_uav_state(onboard: OnboardController, uav_inbox: Inbox, camera_payload: bytes, timeout_s: float) -> None:
    """Take the UAV state of the camera state's step before deciding.

    Both are published for every step, on two keys, so they may arrive in either order; pairing them by step id keeps
    the controller's inputs, and so the whole run, independent of timing (lockstep determinism).
    """
    if len(camera_payload) < HEADER.size:
        return
    _, _, _, step, episode, _ = HEADER.unpack_from(camera_payload)
    deadline = time.monotonic() + timeout_s
    while True:
        last = onboard.last_uav
        if last is not None and (last.episode, last.step_id) >= (episode, step):
            return
        payload = uav_inbox.get(timeout=max(deadline - time.monotonic(), 0.0))
        if payload is None:
            return  # decide without it: the Kalman baseline degrades to image-space prediction
        onboard.on_uav_state(payload)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m firmware_sim", description=__doc__.split("\n\n")[0])
    p.add_argument("--controller", choices=CONTROLLERS, default="kurl")
    p.add_argument("--model", default=None, help="ONNX policy file (default per controller: models/*.onnx)")
    p.add_argument("--config", type=Path, default=None)
    p.add_argument("--uav-id", type=cli.uav_id, default=None)
    p.add_argument(
        "--endpoint",
        type=cli.endpoint,
        default=None,
        help="Zenoh endpoint of the simulator (of the router with --zenoh-mode client)",
    )
    cli.add_vehicle_args(p)
    p.add_argument(
        "--rtf",
        type=cli.finite(positive=True),
        default=None,
        help="real-time mode at this real-time factor: the watchdog is 3 control periods / rtf",
    )
    p.add_argument(
        "--watchdog-s",
        type=cli.finite(positive=True),
        default=1.0,
        help="lockstep: failsafe after this many wall-clock seconds without camera states",
    )
    p.add_argument("--mavlink-out", default=None)
    p.add_argument("--signing-key", default=None, help="MAVLink 2 signing key, 64 hex digits (or KURL_MAVLINK_KEY)")
    p.add_argument("--counters-out", default=None, metavar="FILE.json", help="at stop, write the counters here")
    p.add_argument("--inject-delay-ms", type=cli.finite(), default=0.0, help="fault injection: delay every command")
    cli.add_tls_args(
        p,
        "Zenoh over mutual TLS (endpoint tls/HOST:PORT)",
        ca_help="CA certificate (PEM) that signed the simulator's certificate",
        cert_help="this controller's certificate (PEM)",
    )
    add_profile_arg(p)
    return p  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    end_with_parent()  # started by `just hil` or an evaluation: ends with it (its SIGTERM, when that one is killed)
    return profiled(args.profile_out, run, args)


if __name__ == "__main__":
    sys.exit(main())
