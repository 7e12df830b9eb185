"""Module-level task functions for the sweep tests (a task is sent to its worker by reference to its module)."""

from __future__ import annotations

import contextlib
import os
import time
from pathlib import Path

from kurl_msgs.provenance import KERNEL_SETTINGS
from policy_export.sweep import report_progress


def square(x: int) -> int:
    return x * x


def count_up(n: int) -> int:
    """Reports n progress steps, one at a time."""
    for _ in range(n):
        report_progress(1)
    return n


def fail(message: str) -> None:
    raise ValueError(message)


def meet(folder: str, name: str, count: int, wait_s: float = 20.0) -> bool:
    """Marks `name` in `folder` and waits until `count` tasks have marked theirs: True when all were there at once,
    False if they never were within `wait_s` (a bound so that a test fails instead of hanging)."""
    Path(folder, name).touch()
    deadline = time.monotonic() + wait_s
    while time.monotonic() < deadline:
        if len(os.listdir(folder)) >= count:
            return True
        time.sleep(0.02)
    return False


def hold(folder: str, name: str, cpus: float, hold_s: float = 0.5) -> float:
    """Marks `name` with its CPUs in `folder` for `hold_s`, and returns the most CPUs the marks there added up to
    meanwhile: what the tasks running alongside this one occupied."""
    mark = Path(folder, name)
    mark.write_text(str(cpus))
    peak = 0.0
    deadline = time.monotonic() + hold_s
    while time.monotonic() < deadline:
        total = 0.0
        for other in Path(folder).iterdir():
            with contextlib.suppress(OSError, ValueError):  # removed, or still being written
                total += float(other.read_text() or 0.0)
        peak = max(peak, total)
        time.sleep(0.01)
    mark.unlink()
    return peak


def node_at_meeting(folder: str, name: str, count: int) -> str:
    """`meet`, then the id of the Ray node this ran on."""
    import ray

    if not meet(folder, name, count):
        raise RuntimeError(f"{name}: the other tasks never ran at the same time")
    return ray.get_runtime_context().get_node_id()


def write_pid_and_wait(path: str, wait_s: float) -> int:
    """Writes this worker's pid to `path` (the test's readiness token), then idles for `wait_s` (bounded: a worker that
    is not stopped still ends)."""
    Path(path + ".tmp").write_text(str(os.getpid()))
    os.replace(path + ".tmp", path)
    time.sleep(wait_s)
    return os.getpid()


def kernel_settings_at_meeting(folder: str, name: str, count: int) -> tuple[str, dict[str, str | None]]:
    """`node_at_meeting`, and this worker's settings of the numeric libraries' kernels."""
    return node_at_meeting(folder, name, count), {key: os.environ.get(key) for key in KERNEL_SETTINGS}
