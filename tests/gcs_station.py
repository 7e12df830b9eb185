"""Test helper: a ground station that plays what QGroundControl and Mission Planner send, over a GroundLink.

`LiveRun` starts `just hil --rtf 1` (the module it runs) with its MAVLink relayed to a GroundLink of the test, and
waits until both vehicle components have been heard (their heartbeats, not a fixed time). `Station.command` sends a
COMMAND_LONG or COMMAND_INT, resends it every second until the component acknowledges it (the retry ground stations
do for requests), and returns the COMMAND_ACK with the message that was asked for, if any.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

from ground_station.link import GroundLink, NoRouteError
from kurl_msgs.mavlink import char_field, decode_param_value, mavlink
from tests.mavproxy_helper import REPO, free_udp_port

HIL_START_S = 120.0  # a cold first start (bytecode, onnxruntime, JSBSim) on a loaded 2-core machine


class Station:
    """Sends as ground station 255:190 and keeps what arrived, so that no answer is lost between two questions."""

    def __init__(self, link: GroundLink) -> None:
        self.link = link
        self.inbox: list[mavlink.MAVLink_message] = []

    def _pump(self, timeout_s: float) -> None:
        self.inbox.extend(p.msg for p in self.link.receive(timeout_s))

    def wait_for(self, predicate: Callable[[mavlink.MAVLink_message], bool], timeout_s: float = 10.0):
        """The first message (kept or arriving) that `predicate` accepts, taken out of the inbox; None on timeout."""
        deadline = time.monotonic() + timeout_s
        while True:
            for i, msg in enumerate(self.inbox):
                if predicate(msg):
                    return self.inbox.pop(i)
            if time.monotonic() >= deadline:
                return None
            self._pump(min(0.1, max(0.0, deadline - time.monotonic())))

    def drain(self) -> None:
        self.inbox.clear()
        self._pump(0.0)
        self.inbox.clear()

    def send(self, msg: mavlink.MAVLink_message, system: int = 1, component: int = 0) -> None:
        deadline = time.monotonic() + HIL_START_S
        while True:
            try:
                self.link.send(msg, system, component)
                return
            except NoRouteError:
                if time.monotonic() > deadline:
                    raise
                self._pump(0.1)

    def command(
        self, component: int, command: int, *params: float, then: str | None = None, use_int: bool = False,
        timeout_s: float = 10.0,
    ):  # fmt: skip
        """(COMMAND_ACK, the `then` message or None) from `component`; the ACK is None when none came in time."""
        p = [float(v) for v in (*params, *([0.0] * (7 - len(params))))]

        def from_component(kind: str) -> Callable[[mavlink.MAVLink_message], bool]:
            return lambda m: m.get_type() == kind and m.get_srcComponent() == component

        def is_ack(m: mavlink.MAVLink_message) -> bool:
            return from_component("COMMAND_ACK")(m) and m.command == command

        deadline = time.monotonic() + timeout_s
        ack, attempt = None, 0
        while ack is None and time.monotonic() < deadline:
            if use_int:
                msg = mavlink.MAVLink_command_int_message(
                    1, component, 0, command, 0, 0, *p[:4], round(p[4]), round(p[5]), p[6]
                )
            else:
                msg = mavlink.MAVLink_command_long_message(1, component, command, min(attempt, 255), *p)
            self.send(msg, 1, component)
            attempt += 1
            ack = self.wait_for(is_ack, min(1.0, max(0.0, deadline - time.monotonic())))
        reply = None
        if ack is not None and then is not None and ack.result == mavlink.MAV_RESULT_ACCEPTED:
            reply = self.wait_for(from_component(then), 3.0)
        return ack, reply

    def parameters(self, component: int = 0, timeout_s: float = 10.0) -> dict[int, dict[str, tuple]]:
        """PARAM_REQUEST_LIST (to every component by default, as QGroundControl asks): for each component that
        answered, name -> (decoded value, type, index, count)."""
        self.send(mavlink.MAVLink_param_request_list_message(1, component), 1, component)
        found: dict[int, dict[str, tuple]] = {}
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            msg = self.wait_for(lambda m: m.get_type() == "PARAM_VALUE", 0.5)
            if msg is None:
                if found and all(len(v) == next(iter(v.values()))[3] for v in found.values()):
                    break
                continue
            value = decode_param_value(msg.param_value, msg.param_type)
            entry = (value, msg.param_type, msg.param_index, msg.param_count)
            found.setdefault(msg.get_srcComponent(), {})[char_field(msg.param_id)] = entry
        return found

    def set_parameter(self, component: int, name: str, raw_value: float, param_type: int):
        """PARAM_SET; the PARAM_VALUE echo of `name` from `component` (None when none came)."""
        self.send(mavlink.MAVLink_param_set_message(1, component, name.encode(), raw_value, param_type), 1, component)
        return self.wait_for(
            lambda m: m.get_type() == "PARAM_VALUE" and m.get_srcComponent() == component
            and char_field(m.param_id) == name
        )  # fmt: skip


class LiveRun:
    """`python -m sim_bridge.hil --rtf 1` (what `just hil --rtf 1` runs) with its MAVLink relayed to `station`."""

    def __init__(self, out: Path, steps: int = 3000, extra: tuple[str, ...] = ()) -> None:
        self.port = free_udp_port()
        self.link = GroundLink(f"udpin:127.0.0.1:{self.port}")
        self.station = Station(self.link)
        self.log = out / "hil.log"
        out.mkdir(parents=True, exist_ok=True)
        command = [sys.executable, "-m", "sim_bridge.hil", "--rtf", "1", "--episodes", "1", "--steps", str(steps),
                   "--out", str(out / "run"), "--gcs", f"udpout:127.0.0.1:{self.port}", *extra]  # fmt: skip
        with open(self.log, "wb") as log:
            self.process = subprocess.Popen(
                command, cwd=REPO, stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
                env={**os.environ, "PYTHONUNBUFFERED": "1"},
            )  # fmt: skip

    def wait_ready(self) -> None:
        """Until both components have sent a heartbeat (then the ground station has their routes)."""
        heard: set[int] = set()
        deadline = time.monotonic() + HIL_START_S
        while heard != {1, 100}:
            if self.process.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(
                    f"hil not up (status {self.process.poll()}):\n{self.log.read_text(errors='replace')}"
                )
            msg = self.station.wait_for(lambda m: m.get_type() == "HEARTBEAT", 0.5)
            if msg is not None and msg.get_srcSystem() == 1:
                heard.add(msg.get_srcComponent())

    def stop(self) -> None:
        """Ctrl-C, as a user stops it: hil stops its children itself; the group is killed if it hangs."""
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGINT)
            try:
                self.process.wait(30)
            except subprocess.TimeoutExpired:
                os.killpg(self.process.pid, signal.SIGKILL)
                self.process.wait(10)
        self.link.close()
