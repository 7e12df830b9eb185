"""A lossy, slow Zenoh hop for fault injection: `python -m sim_bridge.relay --upstream A --listen B --drop 0.05 --delay-ms 20`.

It sits between the simulator and the controller as a process of its own, with two sessions that do not route to
each other: one connects to the simulator's endpoint A, the other listens on B, where the controller connects. It
forwards the simulator's publications (`kurl/<uav>/sim/**`) from A to B and the controller's (`kurl/<uav>/fw/**`) from
B to A, dropping each message independently with probability `--drop` and delaying every other one by `--delay-ms`
(a constant delay keeps the order, as a real link with latency does). `--blackout START DURATION` adds a one-way
outage: nothing reaches the controller for DURATION seconds while its commands still reach the simulator (the
case for which the simulator accepts failsafe commands in real time). Liveliness tokens are mirrored at once and never
dropped: they stand for the session layer's view of who is up, which a lossy data link does not change.

Subscriber callbacks only queue (no Zenoh call inside a callback); one worker thread publishes what is due.
On SIGTERM it prints its counters as one JSON line and writes them to `--stats` if given.
"""

from __future__ import annotations

import argparse
import heapq
import json
import math
import random
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from kurl_msgs import cli, keys
from kurl_msgs.bus import zenoh_config


@dataclass
class DirectionStats:
    received: int = 0
    dropped: int = 0  # by the loss model and by a blackout
    blacked_out: int = 0
    forwarded: int = 0


@dataclass(frozen=True)
class Blackout:
    """The simulator-to-controller direction goes dark from `start_s` to `start_s + duration_s` after its first
    message (the controller's direction stays up): the controller hears nothing while its commands still arrive."""

    start_s: float
    duration_s: float

    def dark(self, since_first_s: float) -> bool:
        return self.start_s <= since_first_s < self.start_s + self.duration_s


@dataclass
class RelayStats:
    sim_to_fw: DirectionStats = field(default_factory=DirectionStats)
    fw_to_sim: DirectionStats = field(default_factory=DirectionStats)
    tokens_mirrored: int = 0


class LossyLink:
    """The link model, transport-free: decides per message whether it is dropped and when it is due.

    `offer(now, item)` returns False for a dropped message; `due(now)` pops the messages whose delay has passed, in
    the order they were offered. Seeded, so a run's drop pattern is reproducible.
    """

    def __init__(self, drop: float, delay_s: float, seed: int = 0) -> None:
        if not 0.0 <= drop <= 1.0:
            raise ValueError(f"drop must be a probability in [0, 1], got {drop}")
        if not (math.isfinite(delay_s) and delay_s >= 0.0):
            raise ValueError(f"delay must be a finite number of seconds >= 0, got {delay_s}")
        self.drop = drop
        self.delay_s = delay_s
        self._rng = random.Random(seed)
        self._queue: list[tuple[float, int, Any]] = []
        self._seq = 0  # ties broken by arrival: the order is kept

    def offer(self, now: float, item: Any) -> bool:
        if self.drop > 0.0 and self._rng.random() < self.drop:
            return False
        heapq.heappush(self._queue, (now + self.delay_s, self._seq, item))
        self._seq += 1
        return True

    def next_due(self) -> float | None:
        return self._queue[0][0] if self._queue else None

    def due(self, now: float) -> list[Any]:
        items = []
        while self._queue and self._queue[0][0] <= now:
            items.append(heapq.heappop(self._queue)[2])
        return items


class Relay:
    """Two Zenoh sessions and the worker that carries messages between them through a `LossyLink`."""

    def __init__(
        self, uav_id: str, upstream: str, listen: str, link: LossyLink, blackout: Blackout | None = None
    ) -> None:
        import zenoh

        self.uav_id = uav_id
        self.stats = RelayStats()
        self._link = link
        self._blackout = blackout
        self._first_sim_message: float | None = None
        self._cond = threading.Condition()
        self._stopped = False
        self._token_ops: list[tuple[Any, str, bool]] = []  # (session, key, present), applied by the worker
        self._tokens: dict[tuple[int, str], Any] = {}
        root = f"{keys.ROOT}/{uav_id}"
        self.sim_side = zenoh.open(zenoh_config(upstream, listen=False))
        self.fw_side = zenoh.open(zenoh_config(listen, listen=True))
        self._pubs: dict[tuple[int, str], Any] = {}
        self._subs = [
            self.sim_side.declare_subscriber(f"{root}/sim/**", self._on_sample(self.fw_side, self.stats.sim_to_fw)),
            self.fw_side.declare_subscriber(f"{root}/fw/**", self._on_sample(self.sim_side, self.stats.fw_to_sim)),
            self.sim_side.liveliness().declare_subscriber(f"{root}/sim/**", self._on_token(self.fw_side), history=True),
            self.fw_side.liveliness().declare_subscriber(f"{root}/fw/**", self._on_token(self.sim_side), history=True),
        ]
        self._worker = threading.Thread(target=self._run, name="relay", daemon=True)
        self._worker.start()

    def _on_sample(self, target: Any, stats: DirectionStats) -> Callable[[Any], None]:
        def callback(sample: Any) -> None:
            item = (target, str(sample.key_expr), sample.payload.to_bytes(), stats)
            now = time.monotonic()
            with self._cond:
                stats.received += 1
                if stats is self.stats.sim_to_fw and self._blackout is not None:
                    self._first_sim_message = self._first_sim_message or now
                    if self._blackout.dark(now - self._first_sim_message):
                        stats.dropped += 1
                        stats.blacked_out += 1
                        return
                if self._link.offer(now, item):
                    self._cond.notify()
                else:
                    stats.dropped += 1

        return callback

    def _on_token(self, target: Any) -> Callable[[Any], None]:
        import zenoh

        def callback(sample: Any) -> None:
            with self._cond:
                self._token_ops.append((target, str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT))
                self._cond.notify()

        return callback

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._stopped and not self._token_ops and not self._due_now():
                    due = self._link.next_due()
                    self._cond.wait(None if due is None else max(due - time.monotonic(), 0.0))
                if self._stopped:
                    return
                token_ops, self._token_ops = self._token_ops, []
                items = self._link.due(time.monotonic())
            for session, key, present in token_ops:
                self._mirror_token(session, key, present)
            for session, key, payload, stats in items:
                self._publisher(session, key).put(payload)
                stats.forwarded += 1

    def _due_now(self) -> bool:
        due = self._link.next_due()
        return due is not None and due <= time.monotonic()

    def _publisher(self, session: Any, key: str) -> Any:
        pub = self._pubs.get((id(session), key))
        if pub is None:
            pub = self._pubs[(id(session), key)] = session.declare_publisher(key)
        return pub

    def _mirror_token(self, session: Any, key: str, present: bool) -> None:
        slot = (id(session), key)
        if present and slot not in self._tokens:
            self._tokens[slot] = session.liveliness().declare_token(key)
            self.stats.tokens_mirrored += 1
        elif not present and slot in self._tokens:
            self._tokens.pop(slot).undeclare()

    def close(self) -> None:
        with self._cond:
            self._stopped = True
            self._cond.notify()
        self._worker.join(5.0)
        for token in self._tokens.values():
            token.undeclare()
        self.fw_side.close()
        self.sim_side.close()


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m sim_bridge.relay", description=__doc__.split("\n\n")[0])
    p.add_argument("--upstream", type=cli.endpoint, required=True, help="the simulator's endpoint (connects to it)")
    p.add_argument("--listen", type=cli.endpoint, required=True, help="the endpoint the controller connects to")
    p.add_argument("--uav-id", type=cli.uav_id, default="uav1")
    p.add_argument("--drop", type=cli.probability, default=0.0, help="probability that a message is dropped")
    p.add_argument("--delay-ms", type=cli.finite(), default=0.0, help="delay of every message not dropped")
    p.add_argument("--seed", type=int, default=0, help="seed of the drop pattern")
    p.add_argument("--blackout", type=cli.finite(), nargs=2, metavar=("START_S", "DURATION_S"), default=None,
                   help="drop everything from the simulator to the controller for DURATION_S seconds, START_S seconds "
                        "after its first message (a one-way outage)")  # fmt: skip
    p.add_argument("--stats", type=Path, default=None, help="write the counters here (JSON) on exit")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    import zenoh

    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    try:
        blackout = Blackout(*args.blackout) if args.blackout else None
        link = LossyLink(args.drop, args.delay_ms / 1e3, args.seed)
        relay = Relay(args.uav_id, args.upstream, args.listen, link, blackout)
    except zenoh.ZError as exc:
        print(f"relay: cannot open {args.upstream} / {args.listen}: {exc}", file=sys.stderr)
        return 2
    print(f"relay: {args.upstream} <-> {args.listen}, drop {args.drop:.0%}, delay {args.delay_ms:g} ms", flush=True)
    try:
        while not stop.wait(0.2):
            pass
    finally:
        relay.close()
        stats = asdict(relay.stats)
        print(json.dumps({"relay": stats}), flush=True)
        if args.stats is not None:
            args.stats.write_text(json.dumps(stats, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
