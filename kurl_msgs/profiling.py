"""A process's main loop under Python's profiler, for finding where a lockstep step's time goes.

`just hil --profile` runs the simulator and the onboard controller each with `--profile-out FILE`; each writes its
cProfile statistics there when it stops (read them with `python -m pstats FILE`, or `snakeviz`). The profiler
roughly doubles the time of Python-heavy code and leaves native code as it is, so compare functions within one
profile, not a profiled run's speed with an unprofiled one's.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

T = TypeVar("T")


def add_profile_arg(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--profile-out", type=Path, default=None, metavar="FILE.prof",
                        help="run under cProfile and write its statistics here when the process stops")  # fmt: skip


def profiled(path: Path | None, run: Callable[..., T], *args: object) -> T:
    """run(*args); under cProfile when `path` is given, whose statistics are written there however run ends."""
    if path is None:
        return run(*args)
    import cProfile  # only when asked for: the onboard process's start stays light

    profile = cProfile.Profile()
    try:
        return profile.runcall(run, *args)
    finally:
        path.parent.mkdir(parents=True, exist_ok=True)
        profile.dump_stats(path)
