"""The simulator process: owns time, flies the world, publishes camera and UAV states, applies gimbal commands.

Lockstep (default): for each step k it publishes the states of step k and blocks until the gimbal command for step k
arrives; a missing controller is a clear error after a timeout, never a silent freewheel. Real-time (--realtime): it
paces to the wall clock and never waits for a command. At the end of each period it applies, in this order of
preference, the command answering step k; else the newest command that arrived since, answering an earlier step of
the episode (late: applied, counted in `commands_late`) or a failsafe command (mode FAILSAFE, accepted whatever its
step id, since a controller in failsafe has no step to answer; counted in `failsafe_commands`); else it holds the last
command. Every step without its own command in time counts in `commands_missed`. A controller that dies costs
nothing but misses; one that comes back takes over again (`controller_lost` counts the departures).
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from kurl_msgs import keys
from kurl_msgs.bus import Inbox, zenoh_config
from kurl_msgs.config import ConfigError, KurlConfig
from kurl_msgs.security import SecurityError, TlsIdentity, check_mavlink_url, security_config
from kurl_msgs.wire import GimbalCmd, GimbalMode, WireError
from sim_bridge.cli import add_scenario_args, config_from_args
from sim_bridge.recorder import RunRecorder
from sim_bridge.simulator import Simulator

REJECTIONS_LOGGED = 5


class PeerError(RuntimeError):
    """The controller is not there, or stopped answering."""


@dataclass(frozen=True)
class RealtimeChoice:
    """What real-time mode applies at the end of one step, and how it counts."""

    command: GimbalCmd | None  # None: hold the last command
    kind: str  # "on_time" | "late" | "failsafe" | "none"
    stale: int  # commands dropped as older than what was already applied, or of another episode


def choose_realtime_command(
    commands: list[GimbalCmd], episode: int, step: int, applied_step: int | None
) -> RealtimeChoice:
    """Real-time mode's choice among the commands that arrived during step `step` (in arrival order).

    The command answering this step wins. Otherwise the last to arrive of: a late command (this episode, newer than
    `applied_step`, the step of the last command applied) or a failsafe command. Anything else is stale.
    """
    on_time = fallback = None
    fallback_kind = "none"
    stale = 0  # includes commands superseded by a newer one of the same kind
    for cmd in commands:
        if cmd.episode == episode and cmd.step_id == step and cmd.mode != GimbalMode.FAILSAFE:
            stale += on_time is not None
            on_time = cmd
        elif cmd.mode == GimbalMode.FAILSAFE or (
            cmd.episode == episode and (applied_step is None or cmd.step_id > applied_step) and cmd.step_id < step
        ):
            stale += fallback is not None
            fallback, fallback_kind = cmd, "failsafe" if cmd.mode == GimbalMode.FAILSAFE else "late"
        else:
            stale += 1
    if on_time is not None:
        return RealtimeChoice(on_time, "on_time", stale + (fallback is not None))
    return RealtimeChoice(fallback, fallback_kind, stale)


class SimNode:
    """The simulator's side of the bus: its publishers, the command inbox, the controller's liveliness."""

    def __init__(self, cfg: KurlConfig, zenoh_extra: dict[str, Any] | None = None) -> None:
        import zenoh

        self.cfg = cfg
        uav = cfg.network.uav_id
        self.session = zenoh.open(zenoh_config(cfg.network.zenoh_endpoint, listen=True, extra=zenoh_extra))
        self.camera_pub = self.session.declare_publisher(keys.camera_state(uav))
        self.uav_pub = self.session.declare_publisher(keys.uav_state(uav))
        self.inbox = Inbox()
        self._cmd_sub = self.session.declare_subscriber(keys.gimbal_cmd(uav), self.inbox)
        self._token = self.session.liveliness().declare_token(keys.simulator_alive(uav))
        self._controller_alive = threading.Event()
        self.controller_lost = 0  # liveliness departures of the controller (it died or lost the link)
        self._live_sub = self.session.liveliness().declare_subscriber(
            keys.controller_alive(uav), self._on_liveliness, history=True
        )
        self.rejected = 0  # malformed commands
        self.stale = 0  # well-formed commands for another step

    def _on_liveliness(self, sample) -> None:
        import zenoh

        if sample.kind == zenoh.SampleKind.PUT:
            self._controller_alive.set()
        elif self._controller_alive.is_set():
            self._controller_alive.clear()
            self.controller_lost += 1

    @property
    def controller_alive(self) -> bool:
        return self._controller_alive.is_set()

    def wait_for_controller(self, timeout_s: float) -> None:
        if not self._controller_alive.wait(timeout_s):
            raise PeerError(
                f"no controller on {keys.controller_alive(self.cfg.network.uav_id)} after {timeout_s:.0f} s "
                f"(is firmware_sim running and connected to {self.cfg.network.zenoh_endpoint}?)"
            )

    def publish(self, sim: Simulator, last_step: bool) -> None:
        self.uav_pub.put(sim.uav_state().encode())
        self.camera_pub.put(sim.camera_state(last_step).encode())

    def wait_command(self, episode: int, step: int, timeout_s: float) -> GimbalCmd:
        """Block until the command answering (episode, step) arrives (lockstep). Failsafe commands answer no step."""
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise PeerError(
                    f"no gimbal command for episode {episode} step {step} within {timeout_s:.1f} s from the controller "
                    f"on {keys.gimbal_cmd(self.cfg.network.uav_id)}"
                    + ("" if self.controller_alive else " (its liveliness token is gone: the process died)")
                )
            payload = self.inbox.get(min(left, 0.25))
            if payload is None:
                continue  # a restarting controller gets the rest of the timeout
            cmd = self._decode(payload)
            if cmd is None:
                continue
            if (cmd.episode, cmd.step_id) == (episode, step) and cmd.mode != GimbalMode.FAILSAFE:
                return cmd
            self.stale += 1

    def arrived_commands(self) -> list[GimbalCmd]:
        """Real-time mode: every well-formed command that arrived since the last call, oldest first."""
        return [cmd for cmd in map(self._decode, self.inbox.drain()) if cmd is not None]

    def _decode(self, payload: bytes) -> GimbalCmd | None:
        try:
            return GimbalCmd.decode(payload)
        except WireError as exc:
            self.rejected += 1
            if self.rejected <= REJECTIONS_LOGGED:
                print(f"sim: rejected gimbal command: {exc}", file=sys.stderr)
            return None

    def close(self) -> None:
        self._token.undeclare()
        self.session.close()


@dataclass
class RealtimeCounts:
    missed: int = 0  # steps without their own command in time (late, failsafe and held ones)
    late: int = 0
    failsafe: int = 0
    overruns: int = 0  # steps whose own work ran past their deadline (the simulator fell behind the wall clock)


def _finite_number(name: str, value: float) -> None:
    if not math.isfinite(value):
        raise ValueError(f"--{name} must be a finite number, got {value}")


def tls_identity(args: argparse.Namespace) -> TlsIdentity | None:
    """The TLS identity from --tls-ca/--tls-cert/--tls-key: all three, or none."""
    given = [args.tls_ca, args.tls_cert, args.tls_key]
    if not any(given):
        return None
    if not all(given):
        raise SecurityError("TLS needs all of --tls-ca, --tls-cert and --tls-key")
    return TlsIdentity(Path(args.tls_ca), Path(args.tls_cert), Path(args.tls_key))


def settings_from_args(args: argparse.Namespace) -> tuple[KurlConfig, dict[str, Any]]:
    """The configuration and the Zenoh security fragment; raises ConfigError, SecurityError or ValueError."""
    timeouts = {}
    if args.peer_timeout is not None:
        timeouts["peer_wait_timeout_s"] = args.peer_timeout
    if args.lockstep_timeout is not None:
        timeouts["lockstep_timeout_s"] = args.lockstep_timeout
    cfg = config_from_args(args).with_overrides(network=timeouts)
    net = cfg.network
    for name, value in (("peer-timeout", net.peer_wait_timeout_s), ("lockstep-timeout", net.lockstep_timeout_s)):
        if not value > 0:
            raise ValueError(f"--{name} must be > 0 seconds, got {value}")
    if rtf_of(args) is not None and not math.isfinite(rtf_of(args)):
        raise ValueError(f"--rtf must be a finite real-time factor, got {args.rtf}")
    check_mavlink_url(net.mavlink_out)
    if net.mavlink_out and net.mavlink_out != "none":
        from kurl_msgs.mavlink import signing_key_from

        signing_key_from(None)  # a $KURL_MAVLINK_KEY that is set must be a valid key (ValueError says why)
    _finite_number("wind", args.wind)
    _finite_number("wind-from", args.wind_from)
    if args.seed < 0:
        raise ValueError(f"--seed must be >= 0, got {args.seed}")
    keys.controller_alive(net.uav_id)  # the id must make valid key expressions
    extra = security_config(net.zenoh_endpoint, tls_identity(args), args.acl_controller_cn or (), net.uav_id)
    return cfg, extra


def rtf_of(args: argparse.Namespace) -> float | None:
    """The pacing: --rtf, else 1 in real-time mode, else None (as fast as lockstep goes)."""
    return args.rtf if args.rtf is not None else (1.0 if args.realtime else None)


def run(args: argparse.Namespace) -> int:
    try:
        cfg, zenoh_extra = settings_from_args(args)
    except (ConfigError, SecurityError, ValueError) as exc:
        print(f"sim: {exc}", file=sys.stderr)
        return 2
    import zenoh

    rtf = rtf_of(args)
    out_dir = Path(args.out) if args.out else None
    try:
        node = SimNode(cfg, zenoh_extra)
    except zenoh.ZError as exc:
        print(f"sim: cannot listen on {cfg.network.zenoh_endpoint}: {exc}", file=sys.stderr)
        return 2
    recorder = RunRecorder(out_dir, cfg)
    jsb_dir = tempfile.mkdtemp(prefix="kurl-jsbsim-")
    sim = Simulator(cfg, output_dir=jsb_dir, wind_kt=args.wind, wind_from_deg=args.wind_from)
    autopilot = _autopilot_link(cfg, sim.uav)
    dt = cfg.time.control_period_s
    steps = cfg.time.episode_steps
    counts = RealtimeCounts()
    # (step wall time, wait for the command) per step, seconds; allocated up front so that measuring a soak does not
    # itself grow the resident memory it measures
    step_times = np.full((args.episodes * steps, 2), np.nan) if args.step_times else None
    done = 0
    wall_start = loop_start = time.perf_counter()
    # The first frame pays one-time initialisation (the recognizer's, ~1 s): spend it before step 0, while the
    # controller connects, not inside a real-time period. reset() reseeds everything, so runs stay bit-identical.
    sim.reset(seed=args.seed, episode=0)
    sim.recognize()
    try:
        node.wait_for_controller(cfg.network.peer_wait_timeout_s)
        loop_start = time.perf_counter()
        controller_lost_seen = 0
        for ep in range(args.episodes):
            sim.reset(seed=args.seed + ep, episode=ep)
            pace_start = time.perf_counter()
            last_setpoint = sim.truth.gimbal_state.copy()
            applied_step: int | None = None
            missed = 0
            for k in range(steps):
                step_start = time.perf_counter()
                node.publish(sim, last_step=k == steps - 1)
                sim.prefetch()  # overlaps the controller's decision
                if autopilot is not None:
                    autopilot.update(sim.truth.sim_time_us, sim.truth.uav)
                deadline = pace_start + (k + 1) * dt / rtf if rtf else None
                if args.realtime:
                    if time.perf_counter() > deadline:
                        counts.overruns += 1
                    _sleep_until(deadline)
                    waited = math.nan
                    choice = choose_realtime_command(node.arrived_commands(), ep, k, applied_step)
                    node.stale += choice.stale
                    cmd = choice.command
                    counts.late += choice.kind == "late"
                    counts.failsafe += choice.kind == "failsafe"
                    if choice.kind in ("on_time", "late"):
                        applied_step = cmd.step_id
                    missed_step = choice.kind != "on_time"
                else:
                    cmd = node.wait_command(ep, k, cfg.network.lockstep_timeout_s)
                    waited = time.perf_counter() - step_start
                    if deadline is not None:
                        _sleep_until(deadline)
                    missed_step = False
                missed += missed_step
                if cmd is not None:
                    last_setpoint = np.array([cmd.pitch_deg, cmd.yaw_deg, cmd.roll_deg, cmd.zoom])
                recorder.record(ep, sim.truth, last_setpoint, -1 if cmd is None else cmd.mode, missed_step)
                sim.step(last_setpoint)
                if node.controller_lost != controller_lost_seen:
                    controller_lost_seen = node.controller_lost
                    print(f"sim: controller gone at episode {ep} step {k}; holding the last command", file=sys.stderr)
                if step_times is not None:
                    step_times[done] = (time.perf_counter() - step_start, waited)
                done += 1
            m = recorder.end_episode(ep)
            counts.missed += missed
            print(_episode_line(m, missed if args.realtime else None), flush=True)
    except PeerError as exc:
        print(f"sim: {exc}", file=sys.stderr)
        return 3
    except KeyboardInterrupt:
        print("sim: interrupted", file=sys.stderr)
        return 130
    finally:
        wall = time.perf_counter() - wall_start
        summary = recorder.summary({
            "controller": args.label,
            "mode": "realtime" if args.realtime else "lockstep",
            "rtf_requested": rtf,
            "motion": cfg.target.motion,
            "disturbance": cfg.target.disturbance,
            "aircraft": cfg.uav.aircraft,
            "loss_start": cfg.loss.start_step if cfg.loss.enabled else None,
            "loss_steps": cfg.loss.steps if cfg.loss.enabled else None,
            "seed": args.seed,
            "sim_seconds": round(sum(e.steps for e in recorder.episodes) * dt, 3),
            "wall_seconds": round(wall, 3),
            "loop_wall_seconds": round(time.perf_counter() - loop_start, 3),  # from step 0, without the peer wait
            "commands_missed": counts.missed,
            "commands_late": counts.late,
            "failsafe_commands": counts.failsafe,
            "deadline_overruns": counts.overruns,
            "commands_rejected": node.rejected,
            "commands_stale": node.stale,
            "controller_lost": node.controller_lost,
            "inbox_dropped": node.inbox.dropped,
            "transport": zenoh_transport(cfg.network.zenoh_endpoint, zenoh_extra),
        })  # fmt: skip
        recorder.write_summary(summary)
        recorder.close()
        if step_times is not None:
            np.save(args.step_times, step_times[:done])
        if autopilot is not None:
            autopilot.close()
        node.close()
    return 0


def zenoh_transport(endpoint: str, zenoh_extra: dict[str, Any]) -> str:
    """A short description for summary.json: the protocol, and whether TLS is mutual and access control is on."""
    protocol = endpoint.split("/", 1)[0]
    if protocol == "tls" and zenoh_extra.get("transport/link/tls/enable_mtls"):
        protocol = "tls (mutual)"
    return protocol + (" + access control" if "access_control" in zenoh_extra else "")


def _autopilot_link(cfg: KurlConfig, aircraft):
    """The autopilot on MAVLink; its parameters retune `aircraft`. Signed with $KURL_MAVLINK_KEY when it is set."""
    url = cfg.network.mavlink_out
    if not url or url == "none":
        return None
    from kurl_msgs.mavlink import signing_key_from
    from sim_bridge.mavlink_autopilot import AutopilotLink

    return AutopilotLink(url, signing_key=signing_key_from(None), aircraft=aircraft)


def _sleep_until(deadline: float | None) -> None:
    if deadline is not None:
        delay = deadline - time.perf_counter()
        if delay > 0:
            time.sleep(delay)


def _fmt(v: float | None, spec: str) -> str:
    return "-" if v is None else format(v, spec)


def _episode_line(m, missed: int | None) -> str:
    parts = [
        f"episode {m.episode:3d}",
        f"CLE median {_fmt(m.cle_px_median, '7.1f')} px",
        f"lost {m.lost_frames_percent:5.1f} %",
        f"p {_fmt(m.recognition_p_mean, '.3f')}",
        f"zoom {m.zoom_mean:5.0f}x",
    ]
    if m.ro_percent is not None:
        parts.append(f"Ro {m.ro_percent:5.1f} % ({'inFoV' if m.infov else 'outFoV'}, zoom {m.zoom_at_loss:.0f}x at loss)")
    if missed is not None:
        parts.append(f"missed {missed}")
    return "  ".join(parts)


def _seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of seconds, got {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a finite number of seconds > 0, got {text}")
    return value


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m sim_bridge", description=__doc__.split("\n\n")[0])
    add_scenario_args(p)
    p.add_argument("--out", default=None, help="write episodes.csv and summary.json here")
    p.add_argument("--label", default="unknown", help="controller name recorded in summary.json")
    p.add_argument("--peer-timeout", type=_seconds, default=None, help="seconds to wait for the controller before step 0")
    p.add_argument("--lockstep-timeout", type=_seconds, default=None, help="seconds to wait for each command in lockstep")
    p.add_argument("--step-times", default=None, metavar="FILE.npy",
                   help="save per-step wall times [steps, 2] (step, wait for the command; s) for soak analysis")
    g = p.add_argument_group("Zenoh over mutual TLS (endpoint tls/HOST:PORT) and access control")
    g.add_argument("--tls-ca", default=None, help="CA certificate (PEM) that signs every peer's certificate")
    g.add_argument("--tls-cert", default=None, help="the simulator's certificate (PEM; its names must cover HOST)")
    g.add_argument("--tls-key", default=None, help="its private key (PEM)")
    g.add_argument("--acl-controller-cn", action="append", default=[], metavar="CN",
                   help="access control: only a peer whose certificate has this common name may publish gimbal "
                        "commands or declare the controller's liveliness (repeatable)")
    return p  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    return run(build_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
