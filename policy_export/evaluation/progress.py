"""Progress of an evaluation: a line per finished job (always), and a live bar over episodes on a terminal."""

from __future__ import annotations

import sys
import threading
import time


class ProgressLog:
    """The backends' episodes cost a hundredfold apart, so the time left is estimated per phase (the world model's
    runs, then the full simulator's) from that phase's own rate."""

    def __init__(self, total_jobs: int) -> None:
        self.total_jobs, self.done_jobs = total_jobs, 0
        self.t0 = time.perf_counter()
        self._lock = threading.Lock()
        self._phase = ""
        self._phase_t0 = self.t0
        self._phase_total = self._phase_done = 0
        self._bar = None
        if sys.stdout.isatty():
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

            self._bar = Progress(
                TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TextColumn("episodes"),
                TimeElapsedColumn(),
            )  # fmt: skip
            self._bar.start()

    def phase(self, name: str, episodes: int) -> None:
        with self._lock:
            self._phase, self._phase_t0 = name, time.perf_counter()
            self._phase_total, self._phase_done = episodes, 0
            if self._bar is not None:
                self._task = self._bar.add_task(name, total=episodes)

    def episode(self, count: int = 1) -> None:
        with self._lock:
            self._phase_done += count
            if self._bar is not None:
                self._bar.update(self._task, completed=self._phase_done)

    def job(self, text: str, episodes: int = 0) -> None:
        if episodes:
            self.episode(episodes)
        with self._lock:
            self.done_jobs += 1
            now = time.perf_counter()
            frac = self._phase_done / max(self._phase_total, 1)
            left = (now - self._phase_t0) * (1 - frac) / frac / 60 if 0.02 < frac < 1 else None
            eta = f", {self._phase} done in ~{left:.1f} min" if left is not None else ""
            line = f"[{self.done_jobs:3d}/{self.total_jobs}] {text} ({(now - self.t0) / 60:.1f} min{eta})"
            if self._bar is not None:
                self._bar.console.print(line)
            else:
                print(line, flush=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.stop()
