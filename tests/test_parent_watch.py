"""kurl_msgs.parent_watch and the harnesses that use it: a child named in its parent's environment stops (through its
own SIGTERM handler) once that parent is killed outright, a `just hil` killed by SIGKILL leaves no simulator or
firmware running, a sweep's workers end with its caller, and an interrupted sweep does not wait for its running
tasks."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from kurl_msgs import parent_watch
from kurl_msgs.paths import REPO_ROOT

# The child: its own SIGTERM handler says it ran (what a simulator's or recorder's clean stop would do), and it says
# whether the name of its parent was taken out of the environment its own children get
CHILD = """
import os, signal, sys, time
from kurl_msgs.parent_watch import PARENT_PID_ENV, end_with_parent
def on_term(*_):
    print("stopped by its own handler", flush=True)
    sys.exit(0)
signal.signal(signal.SIGTERM, on_term)
end_with_parent()
print("ready", PARENT_PID_ENV in os.environ, flush=True)
time.sleep(120)
"""
# The parent: starts the child with its name in the environment, says the child's pid, and idles until killed
PARENT = """
import subprocess, sys, time
from kurl_msgs.parent_watch import child_env
child = subprocess.Popen([sys.executable, "-c", sys.argv[1]], env=child_env(), stdout=open(sys.argv[2], "w"))
print(child.pid, flush=True)
time.sleep(120)
"""


def _running(pid: int) -> bool:
    """Whether process `pid` still runs (a zombie nobody reaped has ended)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def _wait_until(condition, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, what
        time.sleep(0.05)


def _children(pid: int) -> list[int]:
    with open(f"/proc/{pid}/task/{pid}/children") as f:
        return [int(p) for p in f.read().split()]


pytestmark = pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads processes from /proc (Linux)")


def test_a_child_stops_through_its_own_handler_when_its_parent_is_killed(tmp_path):
    out = tmp_path / "child.out"
    parent = subprocess.Popen([sys.executable, "-c", PARENT, CHILD, str(out)], cwd=REPO_ROOT, stdout=subprocess.PIPE,
                              text=True)  # fmt: skip
    child = 0
    try:
        child = int(parent.stdout.readline())
        _wait_until(lambda: out.exists() and "ready" in out.read_text(), 30.0, "the child never got ready")
        assert out.read_text().split() == ["ready", "False"]  # its own children are not named after its parent
        parent.kill()  # SIGKILL: no code of the parent runs
        parent.wait()
        _wait_until(lambda: not _running(child), parent_watch.POLL_S + 10.0, "the child outlived its parent")
        assert "stopped by its own handler" in out.read_text()
    finally:
        parent.kill()
        parent.wait()
        if child and _running(child):
            os.kill(child, signal.SIGKILL)


def test_a_process_started_by_hand_is_left_alone_and_a_bad_name_is_refused(monkeypatch):
    monkeypatch.delenv(parent_watch.PARENT_PID_ENV, raising=False)
    assert parent_watch.end_with_parent() is None
    monkeypatch.setenv(parent_watch.PARENT_PID_ENV, "not-a-pid")
    with pytest.raises(ValueError, match="is not a process id"):
        parent_watch.end_with_parent()
    assert parent_watch.child_env({"A": "1"}) == {"A": "1", parent_watch.PARENT_PID_ENV: str(os.getpid())}


def test_a_hil_run_killed_outright_leaves_no_simulator_or_firmware(tmp_path):
    """SIGKILL to `just hil` (a test's timeout, the out-of-memory killer): its simulator and firmware stop too."""
    cmd = [sys.executable, "-m", "sim_bridge.hil", "--controller", "pid", "--episodes", "50", "--no-tlog", "--gcs",
           "none", "--mavlink-out", "none", "--flight-in-process", "--out", str(tmp_path / "run")]  # fmt: skip
    hil = subprocess.Popen(cmd, cwd=REPO_ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                           env={**os.environ, "PYTHONUNBUFFERED": "1"})  # fmt: skip
    children: list[int] = []
    try:
        for line in hil.stdout:  # ready: the first episode flown, so the simulator and the firmware both run
            if line.startswith("episode"):
                break
        else:
            pytest.fail("the run ended before its first episode")
        children = _children(hil.pid)
        assert len(children) == 2 and all(_running(pid) for pid in children)
        hil.kill()
        hil.wait()
        _wait_until(lambda: not any(_running(pid) for pid in children), parent_watch.POLL_S + 15.0,
                    "the simulator or the firmware outlived the killed `just hil`")  # fmt: skip
    finally:
        hil.kill()
        hil.wait()
        for pid in children:
            if _running(pid):
                os.kill(pid, signal.SIGKILL)


def test_a_local_pools_workers_end_when_the_caller_is_killed(tmp_path):
    """SIGTERM to a `just train` or `just eval` (no `finally` runs) must not leave its workers on the cores."""
    token = tmp_path / "worker.pid"
    driver = subprocess.Popen(
        [sys.executable, "-c", "import sys\nfrom policy_export.sweep import SweepPool, Task, run_tasks\n"
         "from tests.sweep_helpers import write_pid_and_wait\n"
         "run_tasks([Task('idle', write_pid_and_wait, (sys.argv[1], 60.0))], SweepPool.local(1))", str(token)],
        cwd=REPO_ROOT,
    )  # fmt: skip
    try:
        _wait_until(lambda: token.exists() or driver.poll() is not None, 60.0, "the task never started")
        assert token.exists(), "the sweep ended before its task started"  # the worker is up and running its task
        worker = int(token.read_text())
        assert _running(worker)
        driver.send_signal(signal.SIGTERM)
        driver.wait(timeout=10)
        _wait_until(lambda: not _running(worker), 10.0, "the worker outlived the process that started it")
    finally:
        driver.kill()
        driver.wait()


def test_an_interrupted_sweep_stops_its_running_tasks_instead_of_waiting_for_them(tmp_path):
    """Ctrl-C (SIGINT to the caller alone here) ends the sweep at once: the task, 120 s long, is stopped."""
    token = tmp_path / "worker.pid"
    driver = subprocess.Popen(
        [sys.executable, "-c", "import sys\nfrom policy_export.sweep import SweepPool, Task, run_tasks\n"
         "from tests.sweep_helpers import write_pid_and_wait\n"
         "try:\n    run_tasks([Task('idle', write_pid_and_wait, (sys.argv[1], 120.0))], SweepPool.local(1))\n"
         "except KeyboardInterrupt:\n    print('interrupted', flush=True)\n", str(token)],
        cwd=REPO_ROOT, stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    worker = 0
    try:
        _wait_until(lambda: token.exists() or driver.poll() is not None, 60.0, "the task never started")
        assert token.exists(), "the sweep ended before its task started"
        worker = int(token.read_text())
        driver.send_signal(signal.SIGINT)
        out, _ = driver.communicate(timeout=30.0)  # the task alone would take 120 s
        assert "interrupted" in out
        _wait_until(lambda: not _running(worker), 10.0, "the interrupted sweep's worker still runs")
    finally:
        driver.kill()
        driver.wait()
        if worker and _running(worker):
            os.kill(worker, signal.SIGKILL)
