"""Fault-injection figures: the watchdog's failsafe detection latency, and tracking over a lossy, slow link.

`python -m benchmarks.faults` prints both tables. The tests in tests/test_firmware_node.py and tests/test_faults.py
use the same harness (`BusSimulator`, `start_firmware`) and functions, so the figures in the note come from the code
that the tests check.
"""

from __future__ import annotations

import argparse
import json
import re
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from kurl_msgs import keys
from kurl_msgs.bus import Inbox, zenoh_config
from kurl_msgs.config import KurlConfig, load_config
from kurl_msgs.paths import REPO_ROOT
from kurl_msgs.wire import ControllerStatus, GimbalCmd, GimbalMode, TrackingState

PY = sys.executable
COUNTERS_LINE = re.compile(r"(\d+) commands, (\d+) rejected, (\d+) watchdog trips, (\d+) controller faults")


def free_port() -> int:
    from sim_bridge.hil import free_port as _free_port

    return _free_port()


class BusSimulator:
    """The simulator's side of the bus under a caller's control: the real simulator's physics, one step per call.

    A test (or benchmark) decides when states go out, and so can stop them (a dead simulator) and resume them, or slip
    malformed payloads in between. It listens on `endpoint`, like `python -m sim_bridge`.
    """

    def __init__(self, endpoint: str, cfg: KurlConfig | None = None, seed: int = 0, zenoh_extra: dict | None = None):
        import zenoh

        from sim_bridge.simulator import Simulator

        self.cfg = cfg or load_config()
        uav = self.cfg.network.uav_id
        self.session = zenoh.open(zenoh_config(endpoint, listen=True, extra=zenoh_extra))
        self.camera_pub = self.session.declare_publisher(keys.camera_state(uav))
        self.uav_pub = self.session.declare_publisher(keys.uav_state(uav))
        self.commands, self._status = Inbox(), Inbox()
        self._subs = [
            self.session.declare_subscriber(keys.gimbal_cmd(uav), self.commands),
            self.session.declare_subscriber(keys.controller_status(uav), self._status),
        ]
        self._alive = threading.Event()
        self._live = self.session.liveliness().declare_subscriber(
            keys.controller_alive(uav), lambda s: self._alive.set(), history=True
        )
        self._tmp = tempfile.TemporaryDirectory(prefix="kurl-bus-sim-")
        self.sim = Simulator(self.cfg, output_dir=self._tmp.name)
        self.sim.reset(seed=seed, episode=0)
        self.sim.recognize()  # one-time initialisation outside any timed period
        self.setpoint = self.sim.truth.gimbal_state.copy()
        self.other_commands: list[GimbalCmd] = []  # failsafe, late or foreign commands seen while waiting
        self.last_camera_payload = b""

    def wait_for_controller(self, timeout_s: float = 30.0) -> None:
        if not self._alive.wait(timeout_s):
            raise TimeoutError(f"no controller within {timeout_s} s")

    def publish(self) -> float:
        """Publish the current step's UAV and camera states; returns the monotonic time it went out."""
        self.uav_pub.put(self.sim.uav_state().encode())
        self.last_camera_payload = self.sim.camera_state().encode()
        self.camera_pub.put(self.last_camera_payload)
        return time.monotonic()

    def put_raw(self, stream: str, payload: bytes) -> None:
        """A raw payload on "camera" or "uav" state: for malformed input."""
        (self.camera_pub if stream == "camera" else self.uav_pub).put(payload)

    def command_for_step(self, timeout_s: float) -> GimbalCmd | None:
        """The command answering the current step, waiting up to `timeout_s`; others go to `other_commands`."""
        deadline = time.monotonic() + timeout_s
        truth = self.sim.truth
        while (left := deadline - time.monotonic()) > 0:
            payload = self.commands.get(left)
            if payload is None:
                break
            cmd = GimbalCmd.decode(payload)
            if (cmd.episode, cmd.step_id) == (self.sim.episode, truth.step) and cmd.mode != GimbalMode.FAILSAFE:
                return cmd
            self.other_commands.append(cmd)
        return None

    def advance(self, cmd: GimbalCmd | None) -> None:
        """Apply `cmd` (or hold the last setpoint) for one period."""
        if cmd is not None:
            self.setpoint = np.array([cmd.pitch_deg, cmd.yaw_deg, cmd.roll_deg, cmd.zoom])
        self.sim.step(self.setpoint)

    def step(self, timeout_s: float = 2.0) -> GimbalCmd | None:
        self.publish()
        cmd = self.command_for_step(timeout_s)
        self.advance(cmd)
        return cmd

    def drain_other_commands(self) -> list[GimbalCmd]:
        """Commands that arrived while no step was waited for (e.g. failsafe commands during an outage)."""
        for payload in self.commands.drain():
            self.other_commands.append(GimbalCmd.decode(payload))
        found, self.other_commands = self.other_commands, []
        return found

    def statuses(self) -> list[tuple[float, ControllerStatus]]:
        """(arrival time, status) received since the last call; malformed ones would be a controller bug: raised."""
        now = time.monotonic()
        return [(now, ControllerStatus.decode(p)) for p in self._status.drain()]

    def wait_status(self, predicate, timeout_s: float) -> tuple[float, ControllerStatus] | None:
        """The first status (and its arrival time) that satisfies `predicate`, within `timeout_s`."""
        deadline = time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            payload = self._status.get(min(left, 0.05))
            if payload is None:
                continue
            arrived = time.monotonic()
            status = ControllerStatus.decode(payload)
            if predicate(status):
                return arrived, status
        return None

    def close(self) -> None:
        self.session.close()
        self._tmp.cleanup()


def start_firmware(endpoint: str, log_path: Path, *args: str, controller: str = "kalman") -> subprocess.Popen:
    """`python -m firmware_sim` connected to `endpoint`, output to `log_path` (a pipe nobody reads could block it)."""
    with open(log_path, "w") as log:  # the child holds its own copy of the descriptor
        return subprocess.Popen(
            [PY, "-m", "firmware_sim", "--controller", controller, "--endpoint", endpoint, *args],
            stdout=log, stderr=subprocess.STDOUT, cwd=REPO_ROOT,
        )  # fmt: skip


def stop(proc: subprocess.Popen, grace_s: float = 10.0) -> int:
    """SIGTERM, then SIGKILL after `grace_s`; the exit status."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(grace_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode


def firmware_counters(log_text: str) -> dict[str, int] | None:
    """The counters the controller prints when it stops."""
    m = COUNTERS_LINE.search(log_text)
    if m is None:
        return None
    return dict(zip(("cmds_sent", "rx_rejected", "watchdog_trips", "controller_faults"), map(int, m.groups())))


@contextmanager
def processes() -> Iterator[list[subprocess.Popen]]:
    """Children appended to the yielded list are stopped on the way out, whatever happened."""
    children: list[subprocess.Popen] = []
    try:
        yield children
    finally:
        for proc in reversed(children):
            stop(proc)


# ---- the watchdog's detection latency -------------------------------------------------------------------------------
def failsafe_detection_latency(trials: int = 5, rtf: float = 1.0, steps_between: int = 10) -> dict[str, Any]:
    """Stop the camera states `trials` times and time the controller's reaction.

    Latency = arrival of the first ControllerStatus with tracking FAILSAFE - the moment the last camera state went
    out (both on this process's monotonic clock; the bus adds well under a millisecond on loopback). Between outages
    the states run for `steps_between` periods at the real-time rate, so each outage starts from normal tracking.
    """
    period_s = load_config().time.control_period_s / rtf
    watchdog_s = 3 * period_s
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    latencies, trips, failsafe_cmds, zooms, resumed = [], [], 0, [], 0
    with tempfile.TemporaryDirectory() as tmp, processes() as children:
        bus = BusSimulator(endpoint)
        try:
            children.append(start_firmware(endpoint, Path(tmp) / "fw.log", "--rtf", str(rtf), "--mavlink-out", "none"))
            bus.wait_for_controller()
            for _ in range(trials):
                for _ in range(steps_between):
                    t0 = time.monotonic()
                    last_out = bus.publish()
                    bus.advance(bus.command_for_step(period_s))
                    time.sleep(max(period_s - (time.monotonic() - t0), 0.0))
                bus.statuses()
                bus.drain_other_commands()
                hit = bus.wait_status(lambda s: s.tracking == TrackingState.FAILSAFE, 10 * watchdog_s)
                if hit is None:
                    raise RuntimeError("the controller never reported FAILSAFE")
                latencies.append(hit[0] - last_out)
                trips.append(hit[1].watchdog_trips)
                time.sleep(3 * period_s)  # a few failsafe commands go out meanwhile
                fs = [c for c in bus.drain_other_commands() if c.mode == GimbalMode.FAILSAFE]
                failsafe_cmds += len(fs)
                zooms += [c.zoom for c in fs]
                # resume: the next camera state ends the failsafe
                bus.publish()
                cmd = bus.command_for_step(1.0)
                bus.advance(cmd)
                back = bus.wait_status(lambda s: s.tracking != TrackingState.FAILSAFE, 1.0)
                resumed += cmd is not None and back is not None
        finally:
            bus.close()
    return {
        "rtf": rtf,
        "watchdog_s": watchdog_s,
        "trials": trials,
        "latencies_s": latencies,
        "median_s": statistics.median(latencies),
        "max_s": max(latencies),
        "failsafe_commands": failsafe_cmds,
        "failsafe_zoom_max": max(zooms) if zooms else None,
        "resumed": resumed,
        "watchdog_trips": trips,  # the counter in each trip's first FAILSAFE status
    }


# ---- tracking over a lossy, slow link ---------------------------------------------------------------------------------
def lossy_link_run(
    out: Path, drop: float, delay_ms: float, steps: int = 200, rtf: float = 1.0, seed: int = 7,
    controller: str = "kalman", blackout: tuple[float, float] | None = None,
) -> dict[str, Any]:  # fmt: skip
    """One real-time run with the relay between the simulator and the controller; summary and relay counters.

    `blackout` (start, duration), wall seconds: a one-way outage of the simulator-to-controller direction."""
    out.mkdir(parents=True, exist_ok=True)
    upstream, downstream = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    with processes() as children:
        with open(out / "relay.log", "w") as relay_log:
            children.append(subprocess.Popen(
                [PY, "-m", "sim_bridge.relay", "--upstream", upstream, "--listen", downstream, "--drop", str(drop),
                 "--delay-ms", str(delay_ms), "--seed", str(seed), "--stats", str(out / "relay.json"),
                 *(["--blackout", *map(str, blackout)] if blackout else [])],
                stdout=relay_log, stderr=subprocess.STDOUT, cwd=REPO_ROOT,
            ))  # fmt: skip
        fw = start_firmware(
            downstream, out / "fw.log", "--rtf", str(rtf), "--mavlink-out", "none", controller=controller
        )
        children.append(fw)
        sim = subprocess.run(
            [PY, "-m", "sim_bridge", "--realtime", "--rtf", str(rtf), "--steps", str(steps), "--seed", str(seed),
             "--endpoint", upstream, "--out", str(out), "--mavlink-out", "none", "--label", controller],
            capture_output=True, text=True, timeout=steps * 0.1 / rtf + 120, cwd=REPO_ROOT,
        )  # fmt: skip
        if sim.returncode != 0:
            raise RuntimeError(f"simulator failed ({sim.returncode}): {sim.stderr[-2000:]}")
        stop(fw)
        stop(children[0])
    summary = json.loads((out / "summary.json").read_text())
    relay = json.loads((out / "relay.json").read_text())
    counters = firmware_counters((out / "fw.log").read_text()) or {}
    return {
        "drop_percent": 100 * drop,
        "delay_ms": delay_ms,
        "steps": summary["steps"],
        "lost_frames_percent": summary["lost_frames_percent"],
        "cle_px_median": summary["cle_px_median"],
        "cle_px_p90": summary["cle_px_p90"],
        "commands_missed": summary["commands_missed"],
        "commands_late": summary["commands_late"],
        "failsafe_commands": summary["failsafe_commands"],
        "watchdog_trips": counters.get("watchdog_trips"),
        "relay_dropped": relay["sim_to_fw"]["dropped"] + relay["fw_to_sim"]["dropped"],
        "relay_received": relay["sim_to_fw"]["received"] + relay["fw_to_sim"]["received"],
        "relay_blacked_out": relay["sim_to_fw"]["blacked_out"],
    }


def lossy_link_table(
    drops: Sequence[float] = (0.0, 0.05, 0.2), delays_ms: Sequence[float] = (0.0, 20.0, 50.0), steps: int = 200,
    rtf: float = 1.0, seed: int = 7,
) -> list[dict[str, Any]]:  # fmt: skip
    """`lossy_link_run` for every (drop, delay), same seed: the note's table."""
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for drop in drops:
            for delay in delays_ms:
                rows.append(lossy_link_run(Path(tmp) / f"d{drop}-{delay}", drop, delay, steps, rtf, seed))
    return rows


def format_table(rows: list[dict[str, Any]]) -> str:
    header = ("drop %", "delay ms", "lost frames %", "CLE med px", "CLE p90 px", "missed", "late", "failsafe cmds",
              "watchdog trips")  # fmt: skip
    lines = [" | ".join(header), " | ".join("---" for _ in header)]
    for r in rows:
        lines.append(" | ".join([
            f"{r['drop_percent']:.0f}", f"{r['delay_ms']:.0f}", f"{r['lost_frames_percent']:.1f}",
            f"{r['cle_px_median']:.1f}" if r["cle_px_median"] is not None else "-",
            f"{r['cle_px_p90']:.1f}" if r["cle_px_p90"] is not None else "-",
            f"{r['commands_missed']}/{r['steps']}", str(r["commands_late"]), str(r["failsafe_commands"]),
            str(r["watchdog_trips"]),
        ]))  # fmt: skip
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.faults", description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, default=200, help="steps per lossy-link run (real time)")
    p.add_argument("--trials", type=int, default=5, help="watchdog trips to time")
    p.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = p.parse_args(argv)
    latency = failsafe_detection_latency(args.trials)
    print(f"failsafe detection latency at rtf 1 (watchdog {latency['watchdog_s'] * 1e3:.0f} ms): "
          f"median {latency['median_s'] * 1e3:.1f} ms, max {latency['max_s'] * 1e3:.1f} ms over {args.trials} trips")  # fmt: skip
    rows = lossy_link_table(steps=args.steps)
    print(format_table(rows))
    if args.json is not None:
        args.json.write_text(json.dumps({"failsafe_latency": latency, "lossy_link": rows}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
