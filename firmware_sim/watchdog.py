"""The onboard watchdog: how long the camera states have been silent, and whether that is too long."""

from __future__ import annotations

import math


class Watchdog:
    """Trips when no valid camera state has been fed for `timeout_s` (monotonic seconds). Armed by the first feed:
    a controller waiting for its simulator to start is not failing; disarmed (`disarm`) when the stream says it stops,
    until the next feed."""

    def __init__(self, timeout_s: float) -> None:
        if not (math.isfinite(timeout_s) and timeout_s > 0):
            raise ValueError(f"watchdog timeout must be a positive number of seconds, got {timeout_s}")
        self.timeout_s = timeout_s
        self.last_feed: float | None = None

    def feed(self, now: float) -> None:
        self.last_feed = now

    def disarm(self) -> None:
        """No camera state is due until the next one arrives (it re-arms the watchdog)."""
        self.last_feed = None

    def silence_s(self, now: float) -> float:
        """Seconds since the last feed (0 before the first)."""
        return 0.0 if self.last_feed is None else now - self.last_feed

    def expired(self, now: float) -> bool:
        return self.last_feed is not None and now - self.last_feed >= self.timeout_s

    def remaining_s(self, now: float) -> float | None:
        """Seconds until it trips; None while not armed."""
        return None if self.last_feed is None else self.last_feed + self.timeout_s - now
