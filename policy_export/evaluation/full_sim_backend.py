"""The full-simulator backend of `just eval`: one `python -m sim_bridge.hil` run per task, the simulator (JSBSim,
rendered-frame recognizer) and the firmware as separate processes over Zenoh, in lockstep. The limit (protocols.LIMIT)
is the simulator alone, `python -m sim_bridge --bound`: no controller, the same seeds, the same episodes.csv.

Episode i of a run with seed s flies exactly as the first episode of a run with seed s + i (each episode is reset
from its own seed, and the controller restarts its state at every episode start), so a job may be split into tasks
of consecutive episodes that run anywhere and give the records of one run."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kurl_msgs.parent_watch import child_env
from kurl_msgs.paths import CONTROLLER_NAMES, REPO_ROOT
from policy_export.evaluation.model_files import RunInputs
from policy_export.evaluation.protocols import LIMIT, Protocol
from policy_export.evaluation.records import EpisodeRecords
from policy_export.sweep import report_progress

EPISODE_LINE = re.compile(r"^episode\s+\d+ ")  # the simulator's line per finished episode


def hil_command(
    method: str,
    protocol: Protocol,
    episodes: int,
    out_dir: Path,
    model: Path | None,
    steps: int | None = None,
    seed: int | None = None,
    config: Path | None = None,
) -> list[str]:
    """The command of one run (seed: the protocol's), lockstep, without MAVLink (nothing listens): `python -m
    sim_bridge.hil` without a tlog for a method (a policy that is not a controller of its own name flies as `onnx`),
    the simulator alone with `--bound` for the limit."""
    if method == LIMIT:
        cmd = [sys.executable, "-m", "sim_bridge", "--bound", "--label", LIMIT]
    else:
        controller = method if method in CONTROLLER_NAMES else "onnx"
        cmd = [sys.executable, "-m", "sim_bridge.hil", "--controller", controller, "--no-tlog", "--gcs", "none"]
    # --flight-in-process: the tasks run side by side, one per core, so a flight process has no core of its own (two
    # runs at once on two cores: 28x each in process, 22-24x with a flight process)
    cmd += [
        "--episodes",
        str(episodes),
        "--seed",
        str(protocol.seed if seed is None else seed),
        "--motion",
        protocol.motion,
        "--disturbance",
        protocol.disturbance,
        "--out",
        str(out_dir),
        "--mavlink-out",
        "none",
        "--flight-in-process",
    ]
    if protocol.distractors:
        cmd += ["--distractors", str(protocol.distractors)]
    if config is not None:
        cmd += ["--config", str(config)]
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
    cols = ("episode", "step", "tracked", "in_image", "cle_px", "pointing_error_deg", "zoom", "recognition_p")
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
        tracked=arrays[0] > 0.5,
        in_image=arrays[1] > 0.5,
        cle_px=arrays[2],
        pointing_error_deg=arrays[3],
        zoom=arrays[4],
        recognition_p=arrays[5],
    )


def run_full_sim(
    method: str,
    protocol: Protocol,
    episodes: int,
    run_dir: Path,
    model: Path | None,
    on_episode: Callable[[], None] = lambda: None,
    steps: int | None = None,
    seed: int | None = None,
    config: Path | None = None,
) -> EpisodeRecords:
    """One `hil_command` run; its output goes to run_dir/hil.log, `on_episode` is called per finished episode."""
    run_dir.mkdir(parents=True, exist_ok=True)
    seed = protocol.seed if seed is None else seed
    cmd = hil_command(method, protocol, episodes, run_dir, model, steps, seed, config)
    t0 = time.perf_counter()
    env = child_env({**os.environ, "PYTHONUNBUFFERED": "1"})  # the run ends with this worker, even a killed one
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
    records = read_episodes_csv(run_dir / "episodes.csv", episodes, seed)
    records.wall_s = time.perf_counter() - t0
    return records


@dataclass
class FullSimPart:
    """What a full-simulator task returns: its episodes' records and the files its run folder held."""

    first_episode: int
    records: EpisodeRecords
    files: dict[str, bytes]


def full_sim_task(
    method: str, protocol: Protocol, first_episode: int, episodes: int, inputs: RunInputs, steps: int | None = None
) -> FullSimPart:
    """A sweep task: episodes first_episode … first_episode + episodes - 1 of a job (seed: the protocol's + index),
    run in a temporary folder from `inputs`; reports each finished episode as progress."""
    with tempfile.TemporaryDirectory(prefix="kurl-eval-") as tmp:
        config, models = inputs.write(Path(tmp), method)
        run_dir = Path(tmp) / "run"
        records = run_full_sim(method, protocol, episodes, run_dir, models.policies.get(method), report_progress,
                               steps, protocol.seed + first_episode, config)  # fmt: skip
        files = {p.name: p.read_bytes() for p in sorted(run_dir.iterdir()) if p.is_file()}
    return FullSimPart(first_episode, records, files)
