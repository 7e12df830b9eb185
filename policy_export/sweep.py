"""Sweeps: independent tasks run on this machine's process pool or on a Ray cluster, with the same results either way.

A Task is a module-level function with its arguments, a label, an estimate of its cost and the CPUs it occupies. It
must be a pure function of its arguments: on a cluster it runs on another machine, so seeds, configuration and the
contents of the files it reads are passed in, and what it makes is returned for the caller to store, never written
where the caller or another task would read it. `run_tasks` starts the costliest tasks first, as many at a time as
their CPU requests fit in the pool (this machine's cores, or the cluster's), calls `on_result` as each one finishes
and `on_progress` for each `report_progress` call a task makes, and returns the results in task order.

    from policy_export.sweep import SweepPool, Task, run_tasks

    tasks = [Task(f"seed {s}", train_one_seed, (s, config_text)) for s in range(8)]
    results = run_tasks(tasks, SweepPool.local(), on_result=lambda task, result: print(task.label, "done"))

`SweepPool.local()` (the default of every entry point) needs nothing beyond the standard library. `SweepPool.ray()`
starts a Ray instance on this machine, listening on 127.0.0.1 only; `SweepPool.ray("HOST:PORT")` joins a running
cluster (`ray start --head` on one machine, `ray start --address HOST:PORT` on the others), whose nodes must run this
checkout in the same virtual environment, since a task is sent by reference to its module. Ray is imported by these
two alone. When a task fails, no further task starts; the ones running finish and are delivered, then SweepError is
raised with every failure.
"""

from __future__ import annotations

import argparse
import importlib.util
import math
import os
import queue
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass
from multiprocessing import get_context
from typing import Any

from kurl_msgs.parent_watch import watch_parent
from kurl_msgs.provenance import KERNEL_SETTINGS

RAY_MISSING = "Ray is not installed here: pip install -c constraints.txt -e '.[ray]' (or just setup-dev)"
POLL_S = 0.25  # how often progress reports are read while tasks run
REPORT_WAIT_S = 30.0  # a finished task's last reports are in flight for milliseconds; this only bounds a hang
_FIT = 1e-9  # CPU requests such as 3 × 2/3 must fit in 2 cores despite rounding


@dataclass(frozen=True)
class Task:
    """One unit of a sweep: `fn(*args)`, where `fn` is a module-level function (it is sent by reference)."""

    label: str
    fn: Callable[..., Any]
    args: tuple[Any, ...] = ()
    cost: float = 1.0  # relative, for the order: the costliest start first so that the last to finish are short
    cpus: float = 1.0  # what it occupies while it runs; may be fractional


def add_pool_arguments(parser: argparse.ArgumentParser, workers_help: str) -> None:
    """The command-line options that choose a SweepPool: --workers CPUS, and --ray or --ray-address HOST:PORT."""
    parser.add_argument("--workers", type=float, default=None, help=workers_help)
    ray = parser.add_mutually_exclusive_group()
    ray.add_argument("--ray", action="store_true", help="run the tasks on a local Ray instance")
    ray.add_argument(
        "--ray-address",
        metavar="HOST:PORT",
        default=None,
        help="run the tasks on a running Ray cluster (every node with this checkout and its .venv)",
    )


def pool_argument_error(args: argparse.Namespace) -> str | None:
    """What is wrong with add_pool_arguments' options, if anything (Ray missing included)."""
    if args.workers is not None and not args.workers > 0:
        return "--workers must be > 0"
    if args.ray_address is not None and args.workers is not None:
        return "--workers sets the CPUs of a local pool; a Ray cluster has its nodes' CPUs"
    if args.ray or args.ray_address:
        if args.workers is not None and args.workers != int(args.workers):
            return f"a Ray instance has a whole number of CPUs, got --workers {args.workers}"
        if importlib.util.find_spec("ray") is None:
            return RAY_MISSING
    return None


def pool_from_arguments(args: argparse.Namespace, default_cpus: float | None = None) -> SweepPool:
    """The SweepPool add_pool_arguments' options name (checked by pool_argument_error first)."""
    if args.ray or args.ray_address is not None:
        return SweepPool.ray(args.ray_address, args.workers)
    return SweepPool.local(args.workers if args.workers is not None else default_cpus)


class SweepError(RuntimeError):
    """One or more tasks raised; `failures` holds each failed task and its exception."""

    def __init__(self, failures: list[tuple[Task, BaseException]]) -> None:
        self.failures = failures
        lines = [f"{task.label}: {type(exc).__name__}: {exc}" for task, exc in failures]
        super().__init__(f"{len(failures)} task(s) failed:\n" + "\n".join(lines))


@dataclass(frozen=True)
class SweepPool:
    """Where a sweep runs: `local(cpus)`, `ray()` (a local Ray instance) or `ray("HOST:PORT")` (a cluster)."""

    kind: str  # "local" | "ray"
    cpus: float | None = None  # local pool and local Ray instance: cores to use (default: all of this machine)
    address: str | None = None  # Ray cluster to join; None starts a local instance

    @classmethod
    def local(cls, cpus: float | None = None) -> SweepPool:
        return cls("local", cpus)

    @classmethod
    def ray(cls, address: str | None = None, cpus: float | None = None) -> SweepPool:
        if address is not None and cpus is not None:
            raise ValueError("a Ray cluster has the CPUs its nodes declared; cpus applies to a local instance")
        if cpus is not None and (cpus < 1 or cpus != int(cpus)):
            raise ValueError(f"a Ray instance has a whole number of CPUs, got {cpus}")
        return cls("ray", cpus, address)

    def describe(self) -> str:
        if self.kind == "local":
            return f"local process pool, {self.cpus or os.cpu_count()} CPUs"
        return f"Ray cluster at {self.address}" if self.address else "local Ray instance"


def report_progress(count: int = 1) -> None:
    """Called inside a task: passes `count` to the caller's `on_progress`. Does nothing outside a sweep."""
    global _reports
    if _channel is not None:
        _channel.put((_task_index, count))
        _reports += 1


def run_tasks(
    tasks: Sequence[Task],
    pool: SweepPool,
    on_result: Callable[[Task, Any], None] | None = None,
    on_progress: Callable[[Task, int], None] | None = None,
) -> list[Any]:
    """Run every task on `pool`; returns their results in the order of `tasks`."""
    tasks = list(tasks)
    if not tasks:
        return []
    runner = _RayRunner(pool) if pool.kind == "ray" else _LocalRunner(pool, tasks)
    try:
        results = _schedule(tasks, runner, on_result, on_progress)
    except BaseException:  # Ctrl-C, SIGTERM or a failed caller's callback: the running tasks are not waited for
        runner.close(abandon=True)
        raise
    runner.close()
    return results


def _schedule(
    tasks: list[Task],
    runner: _LocalRunner | _RayRunner,
    on_result: Callable[[Task, Any], None] | None,
    on_progress: Callable[[Task, int], None] | None,
) -> list[Any]:
    order = sorted(range(len(tasks)), key=lambda i: -tasks[i].cost)  # stable: equal costs keep the given order
    results: list[Any] = [None] * len(tasks)
    running: dict[Any, int] = {}  # handle -> task index
    failures: list[tuple[Task, BaseException]] = []
    received = [0] * len(tasks)  # progress reports read, per task
    busy = 0.0

    def read_progress(wait: bool) -> None:
        for index, count in runner.progress(wait):
            received[index] += 1
            if on_progress is not None:
                on_progress(tasks[index], count)

    while order or running:
        if not failures:
            capacity = runner.capacity()
            # a task larger than the whole pool still runs, alone
            while order and (busy + tasks[order[0]].cpus <= capacity + _FIT or not running):
                i = order.pop(0)
                running[runner.submit(i, tasks[i])] = i
                busy += tasks[i].cpus
        elif order:
            order.clear()
        done = runner.wait(list(running), POLL_S)
        read_progress(wait=False)
        for handle in done:
            i = running.pop(handle)
            busy -= tasks[i].cpus
            try:
                reports, results[i] = runner.result(handle)
            except Exception as exc:
                failures.append((tasks[i], exc))
                continue
            while received[i] < reports:  # a task's last reports may arrive after its result: all come first
                read_progress(wait=True)
            if on_result is not None:
                on_result(tasks[i], results[i])
    if failures:
        raise SweepError(failures)
    return results


# -- inside a worker: where report_progress sends its counts -----------------------------------------------------------
_channel: Any = None  # a multiprocessing queue (local pool) or a ray.util.queue.Queue (Ray)
_task_index = -1
_reports = 0  # sent by the task running now


def _attach_local(channel: Any, parent_pid: int) -> None:
    """A local pool's worker starts: its progress channel, and a watch on its parent. A parent killed outright
    (SIGTERM, SIGKILL: no `finally` runs) leaves its workers to init, and a PPO task would go on using the cores for
    many minutes: the worker ends itself as soon as it is orphaned (and a `just hil` it started, with it)."""
    global _channel
    _channel = channel
    watch_parent(parent_pid)


def _run_local(index: int, fn: Callable[..., Any], args: tuple[Any, ...]) -> tuple[int, Any]:
    """In a pool worker: (progress reports sent, result)."""
    global _task_index, _reports
    _task_index, _reports = index, 0
    result = fn(*args)
    return _reports, result


def _run_remote(index: int, fn: Callable[..., Any], args: tuple[Any, ...], channel: Any) -> tuple[int, Any]:
    """In a Ray worker: (progress reports sent, result)."""
    global _channel
    _channel = channel
    try:
        return _run_local(index, fn, args)
    finally:
        _channel = None


class _LocalRunner:
    """A spawned process pool (not forked: the caller may hold onnxruntime or Zenoh threads a child would lack)."""

    def __init__(self, pool: SweepPool, tasks: list[Task]) -> None:
        self.cpus = float(pool.cpus or os.cpu_count() or 1)
        slots = max(1, math.floor(self.cpus / min(t.cpus for t in tasks) + _FIT))
        ctx = get_context("spawn")
        self.channel = ctx.Queue()
        self.pool = ProcessPoolExecutor(
            max_workers=min(slots, len(tasks)),
            mp_context=ctx,
            initializer=_attach_local,
            initargs=(self.channel, os.getpid()),
        )

    def capacity(self) -> float:
        return self.cpus

    def submit(self, index: int, task: Task) -> Future:
        return self.pool.submit(_run_local, index, task.fn, task.args)

    def wait(self, handles: list[Future], timeout: float) -> list[Future]:
        return list(wait(handles, timeout, return_when=FIRST_COMPLETED).done)

    def result(self, handle: Future) -> Any:
        return handle.result()

    def progress(self, wait: bool) -> list[tuple[int, int]]:
        reports = []
        try:
            if wait:  # the worker's queue thread is still sending them
                reports.append(self.channel.get(timeout=REPORT_WAIT_S))
            while True:
                reports.append(self.channel.get_nowait())
        except queue.Empty:
            if wait and not reports:
                raise RuntimeError("a task's progress reports were lost") from None
            return reports

    def close(self, abandon: bool = False) -> None:
        """Shut the pool down; `abandon`: the running tasks are stopped, not waited for (a `just eval` interrupted
        mid-run would otherwise wait minutes for its running tasks). A worker's children (a `just hil` run) end with
        it (kurl_msgs.parent_watch)."""
        if abandon:
            terminate = getattr(self.pool, "terminate_workers", None)  # Python 3.14; before it, no public way
            if terminate is not None:
                terminate()
            else:
                for worker in list((self.pool._processes or {}).values()):
                    worker.terminate()
        self.pool.shutdown(wait=True, cancel_futures=True)
        self.channel.close()


class _RayRunner:
    """Tasks as Ray tasks with `num_cpus` = Task.cpus; progress through a Ray queue (an actor that holds no CPU)."""

    def __init__(self, pool: SweepPool) -> None:
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
        if pool.address is None:
            # Ray's single-machine mode: every service on 127.0.0.1, none on the network
            os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
        try:
            import ray
            from ray.util.queue import Queue
        except ImportError:
            raise RuntimeError(RAY_MISSING) from None
        self.ray = ray
        # the numeric libraries' kernels as this process has them held (the justfile's settings): a cluster's nodes
        # need not have been started with them, and their tasks must round as the pool's here do
        kernels = {key: os.environ[key] for key in KERNEL_SETTINGS if key in os.environ}
        runtime_env = {"env_vars": kernels} if kernels else None
        if pool.address is None:
            ray.init(address="local", num_cpus=int(pool.cpus or os.cpu_count() or 1), include_dashboard=False,
                     runtime_env=runtime_env)  # fmt: skip
        else:
            ray.init(address=pool.address, runtime_env=runtime_env)
        self.remote = ray.remote(_run_remote)
        self.channel = Queue(actor_options={"num_cpus": 0})

    def capacity(self) -> float:
        return float(self.ray.cluster_resources().get("CPU", 0.0))

    def submit(self, index: int, task: Task) -> Any:
        return self.remote.options(num_cpus=task.cpus, name=task.label).remote(index, task.fn, task.args, self.channel)

    def wait(self, handles: list[Any], timeout: float) -> list[Any]:
        first, _ = self.ray.wait(handles, num_returns=1, timeout=timeout)
        return self.ray.wait(handles, num_returns=len(handles), timeout=0)[0] if first else []

    def result(self, handle: Any) -> Any:
        return self.ray.get(handle)

    def progress(self, wait: bool) -> list[tuple[int, int]]:
        # a report is in the queue actor before report_progress returns: by a task's end all of its reports are
        size = self.channel.qsize()
        if wait and not size:
            raise RuntimeError("a task's progress reports were lost")
        return self.channel.get_nowait_batch(size) if size else []

    def close(self, abandon: bool = False) -> None:
        """A local instance stops its workers at shutdown, and a cluster a driver's running tasks when the driver
        leaves, finished or not (`abandon` changes nothing here); a worker's children end with it
        (kurl_msgs.parent_watch)."""
        self.channel.shutdown()
        self.ray.shutdown()
