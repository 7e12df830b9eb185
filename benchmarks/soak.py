"""Soak: hours of simulated flight in lockstep over Zenoh, watching for leaks and slow-downs.

`soak(sim_seconds)` runs the simulator and the Kalman controller as two processes (episodes of about 400 steps back
to back, each reset as in the evaluation), samples both processes' resident memory from /proc ten times a second, and takes the
simulator's own per-step wall times (`--step-times`). Growth is measured from a warmed-up baseline: the median
resident memory over 10-20 % of the run (imports, first-frame initialisation and allocator pools are settled by then)
against the median over its last 10 %. Per-step latency compares the medians of the first and last 10 % of steps.
`python -m benchmarks.soak --hours 1` prints the figures as JSON.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.faults import free_port, processes, start_firmware
from kurl_msgs.paths import REPO_ROOT

PY = sys.executable
EPISODE_STEPS = 400
SAMPLE_PERIOD_S = 0.1
_VMRSS = re.compile(r"VmRSS:\s+(\d+) kB")


def resident_mib(pid: int) -> float | None:
    """Resident memory of a live process (MiB), None once it is gone."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except (FileNotFoundError, ProcessLookupError):
        return None
    m = _VMRSS.search(status)
    return int(m.group(1)) / 1024 if m else None


def window_median(times: np.ndarray, values: np.ndarray, start: float, end: float) -> float:
    """Median of `values` whose `times` fall in [start, end) of the run (fractions of its duration)."""
    if len(times) == 0:
        return math.nan
    t0, t1 = times[0], times[-1]
    pick = (times >= t0 + start * (t1 - t0)) & (times < t0 + end * (t1 - t0) + 1e-9)
    if not pick.any():  # a short run: the sample nearest the window's middle
        pick = np.argmin(np.abs(times - (t0 + 0.5 * (start + end) * (t1 - t0)))) == np.arange(len(times))
    return float(np.median(values[pick]))


def growth(samples: list[tuple[float, float]], loop_start_s: float) -> dict[str, float]:
    """Baseline (10-20 % of the stepping), final (its last 10 %), growth in percent, peak; resident MiB.

    Only samples from `loop_start_s` on count: before step 0 the processes are importing and initialising."""
    t = np.array([s[0] for s in samples if s[0] >= loop_start_s])
    rss = np.array([s[1] for s in samples if s[0] >= loop_start_s])
    baseline, final = window_median(t, rss, 0.1, 0.2), window_median(t, rss, 0.9, 1.0)
    return {
        "baseline_mib": round(baseline, 2), "final_mib": round(final, 2), "peak_mib": round(float(rss.max()), 2),
        "growth_percent": round(100.0 * (final - baseline) / baseline, 3), "samples": len(samples),
    }  # fmt: skip


# "no growth in per-step latency": the last tenth's median at most 20 % above the first's, plus 0.2 ms for the noise of
# a shared machine (the slow test and `just bench` judge by this one rule)
LATENCY_GROWTH_LIMIT, LATENCY_NOISE_MS = 1.2, 0.2


def latency_holds(step_latency: dict[str, float]) -> bool:
    """Whether `soak()`'s step_latency shows no growth by the rule above."""
    first, last = step_latency["first_10pct_median_ms"], step_latency["last_10pct_median_ms"]
    return last <= LATENCY_GROWTH_LIMIT * first + LATENCY_NOISE_MS


def soak(sim_seconds: float, controller: str = "kalman", seed: int = 0) -> dict[str, Any]:
    """Fly `sim_seconds` of simulated time in lockstep over Zenoh; memory and per-step latency figures.

    Returns steps, wall time and real-time factor; for the simulator and the controller the resident-memory baseline,
    final value, peak and growth (%); the per-step wall time's median over the first and last 10 % of steps and their
    ratio (ms); the lockstep round trip's likewise; and the run's command counters.
    """
    period_s = 0.1
    steps = max(1, round(sim_seconds / period_s))
    episodes = max(1, round(steps / EPISODE_STEPS))  # episodes of about 400 steps, as many as fill the time
    per_episode = steps // episodes
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    samples: dict[str, list[tuple[float, float]]] = {"simulator": [], "controller": []}
    with tempfile.TemporaryDirectory(prefix="kurl-soak-") as tmp, processes() as children:
        out, times_path = Path(tmp) / "run", Path(tmp) / "step_times.npy"
        fw = start_firmware(endpoint, Path(tmp) / "fw.log", "--mavlink-out", "none", controller=controller)
        children.append(fw)
        t0 = time.perf_counter()
        sim = subprocess.Popen(
            [PY, "-m", "sim_bridge", "--episodes", str(episodes), "--steps", str(per_episode), "--seed", str(seed),
             "--endpoint", endpoint, "--out", str(out), "--mavlink-out", "none", "--label", controller,
             "--step-times", str(times_path)],
            cwd=REPO_ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        children.append(sim)
        while sim.poll() is None:
            now = time.perf_counter() - t0
            for name, proc in (("simulator", sim), ("controller", fw)):
                rss = resident_mib(proc.pid)
                if rss is not None:
                    samples[name].append((now, rss))
            time.sleep(SAMPLE_PERIOD_S)
        wall = time.perf_counter() - t0
        err = sim.stderr.read()
        if sim.returncode != 0:
            raise RuntimeError(f"soak: simulator failed ({sim.returncode}): {err[-2000:]}")
        summary = json.loads((out / "summary.json").read_text())
        step_times = np.load(times_path)
    loop_start_s = wall - summary["loop_wall_seconds"]  # step 0, on the sampling clock (the exit takes a moment)
    step_s, wait_s = step_times[:, 0], step_times[:, 1]
    tenth = max(1, len(step_s) // 10)

    def first_last(values: np.ndarray) -> dict[str, float]:
        first, last = float(np.median(values[:tenth])) * 1e3, float(np.median(values[-tenth:])) * 1e3
        return {"first_10pct_median_ms": round(first, 4), "last_10pct_median_ms": round(last, 4),
                "ratio": round(last / first, 4)}  # fmt: skip

    return {
        "controller": controller,
        "steps": len(step_s),
        "sim_seconds": summary["sim_seconds"],
        "wall_seconds": round(wall, 2),
        "real_time_factor": round(summary["sim_seconds"] / summary["loop_wall_seconds"], 1),
        "memory": {name: growth(s, loop_start_s) for name, s in samples.items()},
        "step_latency": first_last(step_s),
        "round_trip": first_last(wait_s),
        "step_latency_p99_ms": round(float(np.percentile(step_s, 99)) * 1e3, 3),
        "commands_missed": summary["commands_missed"],
        "commands_rejected": summary["commands_rejected"],
        "commands_stale": summary["commands_stale"],
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.soak", description=__doc__.split("\n\n")[0])
    p.add_argument("--hours", type=float, default=1.0, help="simulated hours (default 1: 36,000 steps)")
    p.add_argument("--controller", default="kalman")
    args = p.parse_args(argv)
    print(json.dumps(soak(args.hours * 3600.0, args.controller), indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
