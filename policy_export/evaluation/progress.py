"""Progress of an evaluation: a line per finished job (always), and a live bar per backend on a terminal."""

from __future__ import annotations

import sys
import threading
import time

BACKEND_NAMES = {"world_model": "world model", "full_sim": "full simulator"}


class ProgressLog:
    """Both backends' jobs run in one sweep and their episodes cost a hundredfold apart, so the share done (for the
    time left) weighs each backend's episodes done by its estimated cost."""

    def __init__(self, total_jobs: int, episodes: dict[str, int], cost: dict[str, float]) -> None:
        self.total_jobs, self.done_jobs = total_jobs, 0
        self.t0 = time.perf_counter()
        self._lock = threading.Lock()
        self._total = {b: n for b, n in episodes.items() if n}
        self._done = dict.fromkeys(self._total, 0)
        self._weight = {b: cost.get(b, 0.0) / max(sum(cost.values()), 1e-9) for b in self._total}
        self._bar = None
        if sys.stdout.isatty():
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

            self._bar = Progress(
                TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TextColumn("episodes"),
                TimeElapsedColumn(),
            )  # fmt: skip
            self._tasks = {b: self._bar.add_task(BACKEND_NAMES.get(b, b), total=n) for b, n in self._total.items()}
            self._bar.start()

    def episode(self, backend: str, count: int = 1) -> None:
        with self._lock:
            self._done[backend] += count
            if self._bar is not None:
                self._bar.update(self._tasks[backend], completed=self._done[backend])

    def job(self, text: str, backend: str, episodes: int = 0) -> None:
        if episodes:
            self.episode(backend, episodes)
        with self._lock:
            self.done_jobs += 1
            now = time.perf_counter()
            frac = sum(w * self._done[b] / self._total[b] for b, w in self._weight.items())
            left = (now - self.t0) * (1 - frac) / frac / 60 if 0.02 < frac < 0.999 else None
            eta = f", ~{left:.1f} min left" if left is not None else ""
            line = f"[{self.done_jobs:3d}/{self.total_jobs}] {text} ({(now - self.t0) / 60:.1f} min{eta})"
            if self._bar is not None:
                self._bar.console.print(line)
            else:
                print(line, flush=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.stop()
