"""The processes `just hil` starts: each one's output passed through (with a prefix naming it when several vehicles
share the terminal), a ready line waited for, the run watched until the simulators finish, everything stopped."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field


@dataclass
class Child:
    name: str
    proc: subprocess.Popen
    ready: threading.Event = field(default_factory=threading.Event)
    copier: threading.Thread | None = None


class ChildProcesses:
    """Children started in order and stopped in reverse order; a failure of any of them ends the run."""

    def __init__(self, env: dict[str, str]) -> None:
        self.env = env
        self.children: list[Child] = []

    def start(self, name: str, cmd: list[str], *, prefix: str | None = None, quiet: bool = False,
              ready_line: str | None = None) -> Child:  # fmt: skip
        """Start `cmd`. Its output goes to ours: as it is; or (`quiet`) its stderr only; or, with `prefix` or
        `ready_line`, stdout and stderr line by line behind `prefix`; `ready_line` starts the line that says it is
        ready (`wait_ready`)."""
        if quiet or (prefix is None and ready_line is None):
            child = Child(name, subprocess.Popen(cmd, env=self.env, stdout=subprocess.DEVNULL if quiet else None))
        else:
            proc = subprocess.Popen(cmd, env=self.env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                    bufsize=1)  # fmt: skip
            child = Child(name, proc)
            child.copier = threading.Thread(target=self._copy, args=(child, prefix or "", ready_line), daemon=True)
            child.copier.start()
        self.children.append(child)
        return child

    @staticmethod
    def _copy(child: Child, prefix: str, ready_line: str | None) -> None:
        for line in child.proc.stdout:
            if not line.strip():
                continue  # the blank lines of a library's banner, which a prefix would only make noisier
            if ready_line is not None and line.startswith(ready_line):
                child.ready.set()
            sys.stdout.write(f"{prefix}{line}")
            sys.stdout.flush()

    def wait_ready(self, child: Child, timeout_s: float) -> None:
        """Block until `child` printed its ready line; RuntimeError when it exits or `timeout_s` passes first."""
        deadline = time.monotonic() + timeout_s
        while not child.ready.wait(0.05):
            if child.proc.poll() is not None:
                raise RuntimeError(f"{child.name} exited with status {child.proc.returncode} before it was ready")
            if time.monotonic() > deadline:
                raise RuntimeError(f"{child.name} not ready after {timeout_s:.0f} s")

    def watch(self, awaited: list[Child], partners: dict[str, Child] | None = None) -> int:
        """Until every `awaited` child has exited: 0 when all of them succeeded; the status of the first that failed,
        or 1 when another child fails meanwhile (each said on stderr). `partners`: by an awaited child's name, a child
        stopped as soon as that one has finished well (a vehicle's controller, whose watchdog would otherwise trip while
        the rest of a fleet still flies)."""
        partners = dict(partners or {})
        while any(c.proc.poll() is None for c in awaited):
            for c in awaited:
                if c.proc.poll() == 0 and c.name in partners:
                    stop(partners.pop(c.name).proc)
            for c in self.children:
                status = c.proc.poll()
                if status is not None and status != 0:
                    print(f"hil: {c.name} exited with status {status}", file=sys.stderr)
                    return status if c in awaited else 1
            time.sleep(0.05)
        for c in awaited:
            if c.proc.returncode != 0:
                print(f"hil: {c.name} exited with status {c.proc.returncode}", file=sys.stderr)
                return c.proc.returncode
        return 0

    def stop_all(self, rc: int, awaited: list[Child]) -> int:
        """Stop every child, newest first; `rc`, or 1 when it was 0 and a child other than the awaited ones had
        failed."""
        for c in reversed(self.children):
            stop(c.proc)
            if c.copier is not None:
                c.copier.join(5.0)
            if c.proc.returncode not in (0, -signal.SIGTERM, None) and rc == 0 and c not in awaited:
                print(f"hil: {c.name} exited with status {c.proc.returncode}", file=sys.stderr)
                rc = 1
        return rc


def stop(proc: subprocess.Popen, grace_s: float = 5.0) -> None:
    """SIGTERM, then SIGKILL after `grace_s`."""
    if proc.poll() is not None:
        return
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(grace_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
