"""Zenoh session configuration shared by the processes (explicit endpoints, no multicast scouting).

zenoh is imported inside the function: this package stays importable with numpy alone (the training
side and the ground station use it without a bus).
"""

from __future__ import annotations

import json
from typing import Any

ROUTER_CONNECT_TIMEOUT_S = 10.0  # a client whose router is not there says so instead of waiting for ever


def zenoh_config(endpoint: str, *, listen: bool, mode: str = "peer", extra: dict[str, Any] | None = None) -> Any:
    """A zenoh.Config that listens on (the simulator of a direct link, a router) or connects to (the controller of a
    direct link; in mode "client", either process of a vehicle, to its router) `endpoint`."""
    import zenoh

    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps(mode))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("scouting/gossip/enabled", "false")
    # Zenoh's low-latency unicast transport: no batching between a put and the socket, a shorter lockstep round
    # trip. Its messages must fit in one batch (64 KiB; ours are a few hundred bytes) and it has no QoS priorities
    # (it requires them off; nothing here sets one). A peer that does not ask for it still connects: the transport
    # is negotiated per link.
    cfg.insert_json5("transport/unicast/lowlatency", "true")
    cfg.insert_json5("transport/unicast/qos/enabled", "false")
    cfg.insert_json5("listen/endpoints" if listen else "connect/endpoints", json.dumps([endpoint]))
    if not listen:
        # retry quickly: the listener may come up a moment after us; a peer waits for it as long as it takes (the
        # simulator's own peer timeout says when that is too long), a client fails to open without its router
        timeout_ms = round(ROUTER_CONNECT_TIMEOUT_S * 1000) if mode == "client" else -1
        cfg.insert_json5("connect/timeout_ms", str(timeout_ms))
        cfg.insert_json5(
            "connect/retry", '{"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 1.5}'
        )
    for key, value in (extra or {}).items():
        cfg.insert_json5(key, json.dumps(value))
    return cfg


class Inbox:
    """A subscriber callback that only queues raw payloads, so no Zenoh call or blocking happens inside it.

    The owner's main loop takes them with `get(timeout)`; the queue is bounded and drops the oldest payload
    when full (a stalled consumer must not grow memory without bound), counting what it dropped.
    """

    def __init__(self, maxsize: int = 1024) -> None:
        import collections
        import threading

        self._items: collections.deque[bytes] = collections.deque()
        self._maxsize = maxsize
        self._cond = threading.Condition()
        self.dropped = 0

    def __call__(self, sample: Any) -> None:
        payload = sample.payload.to_bytes()
        with self._cond:
            if len(self._items) >= self._maxsize:
                self._items.popleft()
                self.dropped += 1
            self._items.append(payload)
            self._cond.notify()

    def put(self, payload: bytes) -> None:
        """Queue a payload directly (tests, local loopback)."""
        with self._cond:
            self._items.append(payload)
            self._cond.notify()

    def get(self, timeout: float | None) -> bytes | None:
        """The oldest payload, waiting up to `timeout` seconds; None on timeout."""
        with self._cond:
            if not self._items and not self._cond.wait_for(lambda: bool(self._items), timeout):
                return None
            return self._items.popleft()

    def drain(self) -> list[bytes]:
        """Every queued payload, oldest first, without waiting."""
        with self._cond:
            items = list(self._items)
            self._items.clear()
            return items
