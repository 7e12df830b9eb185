"""A harness's children end with it, even when it was killed outright.

`just hil` starts the simulator, the firmware, the recorder (and a fleet's router); `just eval` and `just train` start
pool workers, which start `just hil` runs. A harness stopped by SIGTERM or Ctrl-C stops its children itself; one
killed by SIGKILL (a test's timeout, the out-of-memory killer, a crashed pool worker) runs no `finally`, and its
children would fly on, holding the cores and the bus, for as long as their episodes last.

So a parent names itself in its child's environment (`child_env`), and the child, at start, calls `end_with_parent`:
it takes the name out of its own environment (its own children are not that parent's) and watches the parent on a
daemon thread. Once the parent is gone the child stops the way its own SIGTERM handler stops it (a simulator closes
its run, a recorder its tlog), and exits regardless `GRACE_S` later. A process started by hand (no name in its
environment) is left alone: on a vehicle the onboard computer outlives any shell that started it.

Standard library only: the onboard process imports it.
"""

from __future__ import annotations

import os
import signal
import threading
import time
from collections.abc import Callable, Mapping

PARENT_PID_ENV = "KURL_END_WITH_PARENT"  # the process id of the parent a child ends with
POLL_S = 0.5  # how often the parent is looked for: a child outlives it by at most this, plus its own stop
GRACE_S = 10.0  # then the child exits however far its stop got (a main thread blocked in a C call never returns)


def child_env(env: Mapping[str, str] | None = None) -> dict[str, str]:
    """`env` (default: this process's environment) with this process named as the parent the child ends with."""
    return {**(os.environ if env is None else env), PARENT_PID_ENV: str(os.getpid())}


def end_with_parent(stop: Callable[[], None] | None = None) -> threading.Thread | None:
    """When the environment names a parent (`child_env`): watch it, and `stop` this process once it is gone (default:
    SIGTERM to this process, so that its own handler stops it). Returns the watching thread, None when no parent is
    named. ValueError when the name is not a process id."""
    value = os.environ.pop(PARENT_PID_ENV, None)
    if value is None:
        return None
    try:
        parent_pid = int(value)
    except ValueError:
        raise ValueError(f"{PARENT_PID_ENV}={value!r} is not a process id") from None
    return watch_parent(parent_pid, stop)


def watch_parent(parent_pid: int, stop: Callable[[], None] | None = None) -> threading.Thread:
    """Call `stop` (default: SIGTERM to this process) as soon as this process's parent is no longer `parent_pid` (it
    died, and the orphan was handed to init or a subreaper), already at the start included; exit `GRACE_S` later if
    the process is still there."""
    thread = threading.Thread(target=_watch, args=(parent_pid, stop or _terminate_self), name="parent-watch",
                              daemon=True)  # fmt: skip
    thread.start()
    return thread


def _terminate_self() -> None:
    os.kill(os.getpid(), signal.SIGTERM)


def _watch(parent_pid: int, stop: Callable[[], None]) -> None:
    while os.getppid() == parent_pid:
        time.sleep(POLL_S)
    stop()
    time.sleep(GRACE_S)
    os._exit(1)


__all__ = ["GRACE_S", "PARENT_PID_ENV", "POLL_S", "child_env", "end_with_parent", "watch_parent"]
