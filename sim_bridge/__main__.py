"""The simulator process: owns time, flies the world, publishes camera and UAV states, applies gimbal commands.

Lockstep (default): for each step k it publishes the states of step k and blocks until the gimbal command for step k
arrives; a missing controller is a clear error after a timeout, never a silent freewheel. Real-time (--realtime): it
paces to the wall clock, applies whatever command arrived in time and counts the late or missing ones.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from kurl_msgs import keys
from kurl_msgs.bus import Inbox, zenoh_config
from kurl_msgs.config import ConfigError, KurlConfig
from kurl_msgs.wire import GimbalCmd, WireError
from sim_bridge.cli import add_scenario_args, config_from_args
from sim_bridge.recorder import RunRecorder
from sim_bridge.simulator import Simulator


class PeerError(RuntimeError):
    """The controller is not there, or stopped answering."""


class SimNode:
    """The simulator's side of the bus: its publishers, the command inbox, the controller's liveliness."""

    def __init__(self, cfg: KurlConfig) -> None:
        import zenoh

        self.cfg = cfg
        uav = cfg.network.uav_id
        self.session = zenoh.open(zenoh_config(cfg.network.zenoh_endpoint, listen=True))
        self.camera_pub = self.session.declare_publisher(keys.camera_state(uav))
        self.uav_pub = self.session.declare_publisher(keys.uav_state(uav))
        self.inbox = Inbox()
        self._cmd_sub = self.session.declare_subscriber(keys.gimbal_cmd(uav), self.inbox)
        self._token = self.session.liveliness().declare_token(keys.simulator_alive(uav))
        self._controller_alive = threading.Event()
        self._live_sub = self.session.liveliness().declare_subscriber(
            keys.controller_alive(uav), self._on_liveliness, history=True
        )
        self.rejected = 0  # malformed or out-of-sequence commands
        self.stale = 0  # well-formed commands for another step

    def _on_liveliness(self, sample) -> None:
        import zenoh

        if sample.kind == zenoh.SampleKind.PUT:
            self._controller_alive.set()
        else:
            self._controller_alive.clear()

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
        """Block until the command answering (episode, step) arrives (lockstep)."""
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
            if (cmd.episode, cmd.step_id) == (episode, step):
                return cmd
            self.stale += 1

    def latest_command(self, episode: int, step: int) -> GimbalCmd | None:
        """Real-time mode: the newest command for this step that has arrived, without waiting."""
        found = None
        for payload in self.inbox.drain():
            cmd = self._decode(payload)
            if cmd is None:
                continue
            if (cmd.episode, cmd.step_id) == (episode, step):
                found = cmd
            else:
                self.stale += 1
        return found

    def _decode(self, payload: bytes) -> GimbalCmd | None:
        try:
            return GimbalCmd.decode(payload)
        except WireError as exc:
            self.rejected += 1
            if self.rejected <= 5:
                print(f"sim: rejected gimbal command: {exc}", file=sys.stderr)
            return None

    def close(self) -> None:
        self._token.undeclare()
        self.session.close()


def run(args: argparse.Namespace) -> int:
    try:
        cfg = config_from_args(args)
        timeouts = {}
        if args.peer_timeout is not None:
            timeouts["peer_wait_timeout_s"] = args.peer_timeout
        if args.lockstep_timeout is not None:
            timeouts["lockstep_timeout_s"] = args.lockstep_timeout
        cfg = cfg.with_overrides(network=timeouts)
    except ConfigError as exc:
        print(f"sim: {exc}", file=sys.stderr)
        return 2
    rtf = args.rtf if args.rtf is not None else (1.0 if args.realtime else None)
    out_dir = Path(args.out) if args.out else None
    recorder = RunRecorder(out_dir, cfg)
    jsb_dir = tempfile.mkdtemp(prefix="kurl-jsbsim-")
    sim = Simulator(cfg, output_dir=jsb_dir, wind_kt=args.wind, wind_from_deg=args.wind_from)
    node = SimNode(cfg)
    autopilot = _autopilot_link(cfg)
    dt = cfg.time.control_period_s
    steps = cfg.time.episode_steps
    missed_total = 0
    wall_start = loop_start = time.perf_counter()
    try:
        node.wait_for_controller(cfg.network.peer_wait_timeout_s)
        loop_start = time.perf_counter()
        for ep in range(args.episodes):
            sim.reset(seed=args.seed + ep, episode=ep)
            pace_start = time.perf_counter()
            last_setpoint = sim.truth.gimbal_state.copy()
            missed = 0
            for k in range(steps):
                node.publish(sim, last_step=k == steps - 1)
                sim.prefetch()  # overlaps the controller's decision
                if autopilot is not None:
                    autopilot.update(sim.truth.sim_time_us, sim.truth.uav)
                deadline = pace_start + (k + 1) * dt / rtf if rtf else None
                if args.realtime:
                    _sleep_until(deadline)
                    cmd = node.latest_command(ep, k)
                else:
                    cmd = node.wait_command(ep, k, cfg.network.lockstep_timeout_s)
                    if deadline is not None:
                        _sleep_until(deadline)
                late = cmd is None
                if late:
                    missed += 1
                else:
                    last_setpoint = np.array([cmd.pitch_deg, cmd.yaw_deg, cmd.roll_deg, cmd.zoom])
                recorder.record(ep, sim.truth, last_setpoint, -1 if late else cmd.mode, late)
                sim.step(last_setpoint)
            m = recorder.end_episode(ep)
            missed_total += missed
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
            "commands_missed": missed_total,
            "commands_rejected": node.rejected,
            "commands_stale": node.stale,
        })
        recorder.write_summary(summary)
        recorder.close()
        if autopilot is not None:
            autopilot.close()
        node.close()
    return 0


def _autopilot_link(cfg: KurlConfig):
    url = cfg.network.mavlink_out
    if not url or url == "none":
        return None
    from sim_bridge.mavlink_autopilot import AutopilotLink

    return AutopilotLink(url)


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


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m sim_bridge", description=__doc__.split("\n\n")[0])
    add_scenario_args(p)
    p.add_argument("--out", default=None, help="write episodes.csv and summary.json here")
    p.add_argument("--label", default="unknown", help="controller name recorded in summary.json")
    p.add_argument("--peer-timeout", type=float, default=None, help="seconds to wait for the controller before step 0")
    p.add_argument("--lockstep-timeout", type=float, default=None, help="seconds to wait for each command in lockstep")
    return p


def main(argv: list[str] | None = None) -> int:
    return run(build_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
