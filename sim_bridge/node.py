"""The simulator's side of the Zenoh bus: its publishers, the command inbox and the controller's liveliness."""

from __future__ import annotations

import sys
import threading
import time
from typing import Any

from kurl_msgs import keys
from kurl_msgs.bus import Inbox, zenoh_config
from kurl_msgs.config import KurlConfig
from kurl_msgs.wire import GimbalCmd, GimbalMode, WireError
from sim_bridge.simulator import Simulator

REJECTIONS_LOGGED = 5


class PeerError(RuntimeError):
    """The controller is not there, or stopped answering."""


class SimNode:
    """The simulator's side of the bus: its publishers, the command inbox, the controller's liveliness."""

    def __init__(self, cfg: KurlConfig, zenoh_extra: dict[str, Any] | None = None) -> None:
        import zenoh

        self.cfg = cfg
        uav = cfg.network.uav_id
        net = cfg.network
        # a direct link: the simulator listens for its controller; through a router, both are its clients
        self.session = zenoh.open(
            zenoh_config(net.zenoh_endpoint, listen=net.zenoh_mode == "peer", mode=net.zenoh_mode, extra=zenoh_extra)
        )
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


def zenoh_transport(endpoint: str, zenoh_extra: dict[str, Any]) -> str:
    """A short description for summary.json: the protocol, and whether TLS is mutual and access control is on."""
    protocol = endpoint.split("/", 1)[0]
    if protocol == "tls" and zenoh_extra.get("transport/link/tls/enable_mtls"):
        protocol = "tls (mutual)"
    return protocol + (" + access control" if "access_control" in zenoh_extra else "")
