"""The ground station's MAVLink 2 UDP link, with routing to each vehicle component.

Dialect `common`. In `udpin` mode the ground station listens (port 14550 by default) and learns each component's
source address from what it receives: the autopilot and the camera send from different sockets, so a command
for the camera must go to the camera's address, not to whoever spoke last (as MAVProxy routes). In `udpout` mode
it talks to a vehicle that listens. Optional `outs` relay everything the vehicle sends to further ground stations
(MAVProxy's --out) and route what those send back to the component it targets, so `kurl-gs cmd` works while
`kurl-gs monitor` holds the port. With a signing key, everything the ground station sends is signed;
what it receives is not checked (the vehicle checks the commands; telemetry is only displayed).
"""

from __future__ import annotations

import contextlib
import select
import socket
import time
from collections.abc import Sequence
from dataclasses import dataclass

from kurl_msgs.mavlink import GCS_COMPONENT_ID, GCS_SYSTEM_ID, DatagramParser, mavlink, setup_signing

DEFAULT_LISTEN = "udpin:0.0.0.0:14550"
MAX_DATAGRAM = 65535
MAX_DATAGRAMS_PER_RECEIVE = 2000  # keeps a dashboard responsive under a flood

Address = tuple[str, int]


class NoRouteError(LookupError):
    """No address is known for the component a message targets (nothing heard from it yet)."""


@dataclass(frozen=True)
class Packet:
    """One MAVLink packet as received: wall-clock arrival (µs since the epoch), the decoded message, the sender."""

    wall_us: int
    msg: mavlink.MAVLink_message
    source: Address

    @property
    def raw(self) -> bytes:
        return bytes(self.msg.get_msgbuf())


def parse_udp_url(url: str) -> tuple[str, Address]:
    """("udpin" | "udpout", (host, port)) from `udpin:HOST:PORT` or `udpout:HOST:PORT`."""
    mode, _, rest = url.partition(":")
    host, _, port = rest.rpartition(":")
    # port 0 lets a listener take any free port (tests); a destination needs a real one
    if (
        mode not in ("udpin", "udpout")
        or not host
        or not port.isdigit()
        or not int(mode == "udpout") <= int(port) < 65536
    ):
        raise ValueError(f"expected udpin:HOST:PORT or udpout:HOST:PORT, got {url!r}")
    return mode, (host, int(port))


class GroundLink:
    """A UDP MAVLink endpoint for the ground station: receive everything, send to the component targeted."""

    def __init__(
        self,
        url: str = DEFAULT_LISTEN,
        signing_key: bytes | None = None,
        system_id: int = GCS_SYSTEM_ID,
        component_id: int = GCS_COMPONENT_ID,
        outs: Sequence[str] = (),
    ) -> None:
        mode, address = parse_udp_url(url)
        self._socket = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._socket.setblocking(False)
        self._default_peer: Address | None = None
        if mode == "udpin":
            self._socket.bind(address)
        else:
            self._default_peer = (socket.gethostbyname(address[0]), address[1])
        self._outs: list[Address] = []
        for out in outs:
            out_mode, out_address = parse_udp_url(out)
            if out_mode != "udpout":
                raise ValueError(f"an out link is udpout:HOST:PORT, got {out!r}")
            self._outs.append((socket.gethostbyname(out_address[0]), out_address[1]))
        self.routes: dict[tuple[int, int], Address] = {}
        self.malformed = 0
        self.relayed = 0  # packets from out links routed to the vehicle
        self._parser = DatagramParser()  # no key: what arrives is displayed, not trusted (the vehicle checks)
        self._packer = mavlink.MAVLink(None, system_id, component_id)
        if signing_key is not None:
            setup_signing(self._packer, signing_key, link_id=1)

    @property
    def local_address(self) -> Address:
        return self._socket.getsockname()

    def receive(self, timeout_s: float = 0.0) -> list[Packet]:
        """Packets from the vehicle that arrive within `timeout_s` (returns as soon as there are some)."""
        ready, _, _ = select.select([self._socket], [], [], max(0.0, timeout_s))
        packets: list[Packet] = []
        if not ready:
            return packets
        for _ in range(MAX_DATAGRAMS_PER_RECEIVE):
            try:
                datagram, source = self._socket.recvfrom(MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                continue  # ICMP errors from an earlier send surface here; the next datagram may be fine
            wall_us = time.time_ns() // 1000
            messages, bad = self._parser.parse(datagram)
            self.malformed += len(bad)
            if source in self._outs:
                self._relay_to_vehicle(messages)
                continue
            for msg in messages:
                self.routes[(msg.get_srcSystem(), msg.get_srcComponent())] = source
                packets.append(Packet(wall_us, msg, source))
            if self._outs and messages:
                relay = b"".join(bytes(m.get_msgbuf()) for m in messages)
                for out in self._outs:
                    self._sendto(relay, out)
        return packets

    def _relay_to_vehicle(self, messages: list[mavlink.MAVLink_message]) -> None:
        for msg in messages:
            system = getattr(msg, "target_system", 0)
            component = getattr(msg, "target_component", 0)
            # forwarded as received: a signature made by the other ground station stays valid
            for address in self._route_or_none(system, component):
                self._sendto(bytes(msg.get_msgbuf()), address)
                self.relayed += 1

    def _route_or_none(self, system: int, component: int) -> list[Address]:
        """MAVLink routing: the component's own address; for component 0 every address of the system, for system 0 all."""
        if (system, component) in self.routes:
            return [self.routes[(system, component)]]
        matches = {a for (s, c), a in self.routes.items() if s != GCS_SYSTEM_ID and system in (0, s) and component == 0}
        if matches:
            return sorted(matches)
        return [self._default_peer] if self._default_peer is not None else []

    def route(self, system: int, component: int) -> list[Address]:
        addresses = self._route_or_none(system, component)
        if not addresses:
            known = ", ".join(f"{s}:{c}" for s, c in sorted(self.routes)) or "none"
            raise NoRouteError(f"no route to component {system}:{component} yet (heard from: {known})")
        return addresses

    def send(self, msg: mavlink.MAVLink_message, target_system: int, target_component: int) -> list[Address]:
        """Pack (and sign) `msg` and send it to the targeted component's address; returns where it went."""
        addresses = self.route(target_system, target_component)
        buf = bytes(msg.pack(self._packer))
        self._packer.seq = (self._packer.seq + 1) % 256
        for address in addresses:
            self._sendto(buf, address)
        return addresses

    def _sendto(self, buf: bytes, address: Address) -> None:
        # UDP: a peer that went away is the link-loss alert's business, not an exception
        with contextlib.suppress(OSError):
            self._socket.sendto(buf, address)

    def close(self) -> None:
        self._socket.close()

    def __enter__(self) -> GroundLink:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()
