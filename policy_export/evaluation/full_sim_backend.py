"""The full-simulator backend of `just eval`: one `python -m sim_bridge.hil` run per job, the simulator (JSBSim,
rendered-frame recognizer) and the firmware as separate processes over Zenoh, in lockstep."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from kurl_msgs.paths import REPO_ROOT
from policy_export.evaluation.protocols import Protocol
from policy_export.evaluation.records import EpisodeRecords

EPISODE_LINE = re.compile(r"^episode\s+\d+ ")  # the simulator's line per finished episode


def hil_command(
    method: str, protocol: Protocol, episodes: int, out_dir: Path, model: Path | None, steps: int | None = None
) -> list[str]:
    """`python -m sim_bridge.hil` for one job: lockstep, no tlog and no MAVLink (nothing listens)."""
    cmd = [sys.executable, "-m", "sim_bridge.hil", "--controller", method, "--episodes", str(episodes),
           "--seed", str(protocol.seed), "--motion", protocol.motion, "--disturbance", protocol.disturbance,
           "--out", str(out_dir), "--no-tlog", "--mavlink-out", "none", "--gcs", "none"]  # fmt: skip
    if model is not None:
        cmd += ["--model", str(model)]
    if protocol.loss_start >= 0:
        cmd += ["--loss-start", str(protocol.loss_start), "--loss-steps", str(protocol.loss_steps)]
    if steps is not None:
        cmd += ["--steps", str(steps)]
    return cmd


def read_episodes_csv(path: Path, episodes: int, seed: int) -> EpisodeRecords:
    """EpisodeRecords from a run's episodes.csv (sim_bridge.recorder's columns)."""
    with path.open() as f:
        header = f.readline().strip().split(",")
    cols = ("episode", "step", "in_image", "cle_px", "pointing_error_deg", "zoom", "recognition_p")
    data = np.loadtxt(path, delimiter=",", skiprows=1, usecols=[header.index(c) for c in cols], ndmin=2)
    ep, step = data[:, 0].astype(int), data[:, 1].astype(int)
    if ep.size == 0 or ep.max() + 1 != episodes:
        raise RuntimeError(f"{path} holds {0 if ep.size == 0 else ep.max() + 1} episodes, expected {episodes}")
    steps = int(step.max()) + 1
    arrays = [np.full((episodes, steps), np.nan) for _ in cols[2:]]
    for a, column in zip(arrays, data[:, 2:].T):
        a[ep, step] = column
    return EpisodeRecords(
        seeds=seed + np.arange(episodes),
        visible=arrays[0] > 0.5,
        cle_px=arrays[1],
        pointing_error_deg=arrays[2],
        zoom=arrays[3],
        recognition_p=arrays[4],
    )


def run_full_sim(
    method: str,
    protocol: Protocol,
    episodes: int,
    run_dir: Path,
    model: Path | None,
    on_episode: Callable[[], None] = lambda: None,
    steps: int | None = None,
) -> EpisodeRecords:
    """One `sim_bridge.hil` run; its output goes to run_dir/hil.log, `on_episode` is called per finished episode."""
    run_dir.mkdir(parents=True, exist_ok=True)
    cmd = hil_command(method, protocol, episodes, run_dir, model, steps)
    t0 = time.perf_counter()
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    with (run_dir / "hil.log").open("w") as log:
        log.write(" ".join(cmd) + "\n")
        proc = subprocess.Popen(
            cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=REPO_ROOT, env=env
        )
        try:
            assert proc.stdout is not None
            for line in proc.stdout:
                log.write(line)
                if EPISODE_LINE.match(line):
                    on_episode()
            rc = proc.wait(timeout=60)
        except BaseException:
            proc.terminate()
            proc.wait(10)
            raise
    if rc != 0:
        tail = "".join((run_dir / "hil.log").read_text().splitlines(keepends=True)[-15:])
        raise RuntimeError(f"hil failed with status {rc} ({' '.join(cmd[2:])}):\n{tail}")
    records = read_episodes_csv(run_dir / "episodes.csv", episodes, protocol.seed)
    records.wall_s = time.perf_counter() - t0
    return records
