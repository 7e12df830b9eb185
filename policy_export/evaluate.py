"""`just eval`: the paper's experiments (§4) for kurl, kurl_nosrm, pid and kalman, in the world model and in the full
simulator over Zenoh, with the report (policy_export.report) and reports/results.json.

    python -m policy_export.evaluate [--quick] [--episodes N] [--methods kurl,pid,...] [--backends world_model,full_sim]
                                     [--protocols PREFIX,...] [--model NAME=PATH] [--workers 2] [--hil-workers 3]
                                     [--train-budget S] [--cache DIR] [--out DIR] [--no-report]

Protocols (DESIGN §7; the definitions of every metric are sim_bridge.metrics'):
  stability       3 motions × 4 disturbances, 400 steps: CLE in pixels (as the paper), pointing error in degrees (fair
                  across zoom levels: a pixel at 400x is 1/8 of the angle of one at 50x), lost frames, mean p.
  robustness      the paper's signal-loss protocol (random motion, loss at step 100 for 20 steps): Ro, inFoV/outFoV and
                  the zoom when the loss began; plus harder variants that are OUR extension (a 60-step loss; a loss
                  while the vehicle manoeuvres), because the paper's 20-step loss does not separate the methods here.
  image quality   mean p per step: normal (stability random/none), inFoV and outFoV (the paper protocol's runs).
  training speed  reward against wall-clock time of PPO in the world model and in the full simulator's gymnasium
                  environment (sim_bridge.env.TrackingEnv, batched by `SimulatorVecEnv`), same budget, run side by side.

Backends:
  world_model  policy_export.world_model.WorldModel, E episodes as one batch. The policies run batched through ONNX
               Runtime with their hidden state and previous action fed back (as the onboard controller does); their
               actions go through the world model's correction model, as in training. pid and kalman run in the
               onboard controller's own loop (firmware_sim.__main__.OnboardController), fed CameraState/UavState
               messages built from the world model's state; they command setpoints, which the correction model
               (a function of actions) cannot take, so their setpoints drive the simulator's gimbal plant, the
               plant the correction model was fitted to.
  full_sim     `python -m sim_bridge.hil`: the simulator (JSBSim, rendered-frame recognizer) and the firmware as separate
               processes over Zenoh, lockstep; `--hil-workers` hil runs at a time.

Pairing: for each protocol every method flies the same seeds (world model: one seed for the batch, and nothing the
world draws depends on the actions; full simulator: episode i has seed s + i), so Wilcoxon signed-rank tests pair
episodes by seed. Every finished (backend, method, protocol) is cached under --cache with the specification it
was run with; a rerun reuses what matches and runs the rest (resume).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import hashlib
import json
import math
import os
import platform
import re
import subprocess
import sys
import threading
import time
import zlib
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor, as_completed
from dataclasses import dataclass, field
from datetime import UTC, datetime
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np

from kurl_msgs import geometry as geo
from kurl_msgs.config import DISTURBANCES, MOTIONS, KurlConfig, load_config
from kurl_msgs.layout import (
    ACTION_HEADS,
    ACTION_LEVELS,
    ONNX_INPUT_HIDDEN,
    ONNX_INPUT_OBS,
    ONNX_INPUT_PREV_ACTION,
    ONNX_OUTPUT_HIDDEN,
    ONNX_OUTPUT_LOGITS,
)
from sim_bridge.metrics import EpisodeMetrics, episode_metrics, summarise

REPO = Path(__file__).resolve().parent.parent
MODELS = REPO / "models"
METHODS = ("kurl", "kurl_nosrm", "pid", "kalman")
POLICY_METHODS = ("kurl", "kurl_nosrm")
DEFAULT_POLICIES = {"kurl": MODELS / "kurl_policy.onnx", "kurl_nosrm": MODELS / "kurl_nosrm.onnx"}
BACKENDS = ("world_model", "full_sim")
EVAL_VERSION = 1  # bump when a change makes cached runs incomparable
LEVEL_OFFSET = ACTION_LEVELS // 2
HOLD_ACTION = LEVEL_OFFSET  # the index of the paper's 0: no increment
EPISODE_LINE = re.compile(r"^episode\s+\d+ ")  # the simulator's line per finished episode


# ----------------------------------------------------------------------------------------------------------------
# protocols and the plan
# ----------------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Protocol:
    """One experiment: what the vehicle does, what disturbs it, and the signal loss."""

    name: str  # "stability/<motion>/<disturbance>" or "loss/<variant>"
    family: str  # "stability" | "robustness"
    motion: str
    disturbance: str
    loss_start: int = -1
    loss_steps: int = 0
    extension: bool = False  # not in the paper: our harder variant
    description: str = ""

    @property
    def slug(self) -> str:
        return self.name.replace("/", "-")

    @property
    def seed(self) -> int:
        """The same for every method and every run (pairing), different between protocols."""
        return zlib.crc32(self.name.encode()) % 1_000_000


def stability_protocols() -> list[Protocol]:
    return [
        Protocol(f"stability/{m}/{d}", "stability", m, d, description=f"{m}, disturbance {d}")
        for m in MOTIONS
        for d in DISTURBANCES
    ]


ROBUSTNESS = (
    Protocol("loss/paper", "robustness", "random", "none", 100, 20,
             description="the paper's protocol: random motion, loss at step 100 for 20 steps"),
    Protocol("loss/long60", "robustness", "random", "none", 100, 60, extension=True,
             description="extension: a 60-step (6 s) loss; the line of sight turns ~10° meanwhile"),
    Protocol("loss/vehicle", "robustness", "random", "vehicle", 100, 20, extension=True,
             description="extension: the 20-step loss while the vehicle turns and changes speed (0-20 m/s)"),
    Protocol("loss/vehicle-long60", "robustness", "random", "vehicle", 100, 60, extension=True,
             description="extension: a 60-step loss while the vehicle manoeuvres"),
)  # fmt: skip


def all_protocols() -> list[Protocol]:
    return [*stability_protocols(), *ROBUSTNESS]


@dataclass(frozen=True)
class Plan:
    """What to run: protocols, methods, backends and the episode counts per (backend, family)."""

    protocols: tuple[Protocol, ...]
    methods: tuple[str, ...]
    backends: tuple[str, ...]
    episodes: dict[tuple[str, str], int]  # (backend, family) → episodes; extensions: ("full_sim", "extension")
    train_budget_s: float
    quick: bool

    def episodes_for(self, backend: str, protocol: Protocol) -> int:
        if protocol.extension and (backend, "extension") in self.episodes:
            return self.episodes[(backend, "extension")]
        return self.episodes[(backend, protocol.family)]


QUICK_PROTOCOLS = ("stability/random/none", "stability/s_curve/both", "loss/paper", "loss/long60")


def make_plan(
    quick: bool = False,
    episodes: int | None = None,
    methods: Iterable[str] = METHODS,
    backends: Iterable[str] = BACKENDS,
    protocol_prefixes: Iterable[str] | None = None,
    train_budget_s: float | None = None,
) -> Plan:
    """The default plan (the paper's 30/50 episodes in the world model, what fits in well under an hour in the full
    simulator) or the quick one; `episodes` overrides every count."""
    protocols = all_protocols()
    if quick:
        protocols = [p for p in protocols if p.name in QUICK_PROTOCOLS]
    if protocol_prefixes:
        prefixes = tuple(protocol_prefixes)
        protocols = [p for p in all_protocols() if p.name.startswith(prefixes)]
        if not protocols:
            raise ValueError(f"no protocol starts with any of {prefixes}")
    if quick:
        counts = {
            ("world_model", "stability"): 10,
            ("world_model", "robustness"): 20,
            ("full_sim", "stability"): 3,
            ("full_sim", "robustness"): 5,
        }
    else:
        # the paper's counts (30 per stability scenario, 50 for its loss protocol) in both backends, and 30 for each
        # of our harder loss variants; in the full simulator (~2.2 s per episode per pair of processes, three pairs
        # at a time: ~0.75 s per episode) ~2000 episodes, ~30 min on two cores
        counts = {
            ("world_model", "stability"): 30,
            ("world_model", "robustness"): 50,
            ("full_sim", "stability"): 30,
            ("full_sim", "robustness"): 50,
            ("full_sim", "extension"): 30,
        }
    if episodes is not None:
        counts = {key: episodes for key in counts}
    methods = tuple(methods)
    for m in methods:
        if m not in METHODS:
            raise ValueError(f"unknown method {m!r}; expected some of {METHODS}")
    backends = tuple(backends)
    for b in backends:
        if b not in BACKENDS:
            raise ValueError(f"unknown backend {b!r}; expected some of {BACKENDS}")
    budget = train_budget_s if train_budget_s is not None else (20.0 if quick else 120.0)
    return Plan(tuple(protocols), methods, backends, counts, budget, quick)


# ----------------------------------------------------------------------------------------------------------------
# per-step records
# ----------------------------------------------------------------------------------------------------------------
@dataclass
class EpisodeRecords:
    """The per-step truth of E episodes of one (backend, method, protocol): arrays [E, T], index = step id."""

    seeds: np.ndarray  # [E] the episode's seed (full simulator) or its index in the batch (world model)
    visible: np.ndarray  # target centroid in the image
    cle_px: np.ndarray
    pointing_error_deg: np.ndarray
    zoom: np.ndarray
    recognition_p: np.ndarray  # world model: the SRM's p; full simulator: the recognizer's p̄ of the rendered frame
    wall_s: float = 0.0

    ARRAYS = ("seeds", "visible", "cle_px", "pointing_error_deg", "zoom", "recognition_p")

    def save(self, path: Path) -> None:
        tmp = path.with_suffix(".tmp.npz")
        np.savez_compressed(tmp, wall_s=self.wall_s, **{k: getattr(self, k) for k in self.ARRAYS})
        tmp.replace(path)

    @classmethod
    def load(cls, path: Path) -> EpisodeRecords:
        with np.load(path) as data:
            return cls(**{k: data[k] for k in cls.ARRAYS}, wall_s=float(data["wall_s"]))

    def metrics(self, protocol: Protocol) -> list[EpisodeMetrics]:
        """sim_bridge.metrics.episode_metrics of every episode."""
        return [
            episode_metrics(i, self.visible[i], self.cle_px[i], self.pointing_error_deg[i], self.zoom[i],
                            self.recognition_p[i], protocol.loss_start, protocol.loss_steps)
            for i in range(self.visible.shape[0])
        ]  # fmt: skip


# ----------------------------------------------------------------------------------------------------------------
# the world model backend
# ----------------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ModelFiles:
    """The trained artefacts an evaluation uses (None where absent)."""

    policies: dict[str, Path]
    srm: Path | None
    correction: Path | None

    @classmethod
    def discover(
        cls, overrides: dict[str, Path] | None = None, srm: Path | None = None, correction: Path | None = None
    ) -> ModelFiles:
        """models/'s files (what `just train` writes), with any given paths instead."""
        policies = {name: path for name, path in DEFAULT_POLICIES.items() if path.exists()}
        policies.update(overrides or {})
        srm = srm or MODELS / "srm.npz"
        correction = correction or MODELS / "correction.npz"
        return cls(policies, srm if srm.exists() else None, correction if correction.exists() else None)

    def snapshot(self, folder: Path) -> ModelFiles:
        """Copies of every file under `folder`, named by content, for the runs to read.

        `just train` may rewrite models/ while an evaluation runs (it takes minutes): every run of one evaluation
        must fly the same files, the ones the cache specification names."""
        import shutil

        folder.mkdir(parents=True, exist_ok=True)

        def copy(path: Path | None) -> Path | None:
            if path is None:
                return None
            data = path.read_bytes()
            target = folder / f"{path.stem}-{hashlib.sha256(data).hexdigest()[:16]}{path.suffix}"
            if not target.exists():
                tmp = target.with_suffix(target.suffix + ".tmp")
                tmp.write_bytes(data)
                tmp.replace(target)
            shutil.copystat(path, target)
            return target

        return ModelFiles({name: copy(p) for name, p in self.policies.items()}, copy(self.srm), copy(self.correction))


def file_digest(path: Path | None) -> str | None:
    return hashlib.sha256(path.read_bytes()).hexdigest()[:16] if path is not None else None


class PlantGimbal:
    """The simulator's gimbal plant (sim_bridge.gimbal.GimbalPlant) as the world model's gimbal transition.

    Passed to WorldModel as its `correction` callable: the world model asks for the next gimbal state given the
    current one and an action; this ignores the action and tracks `setpoint` [N, 4], which the controllers that
    command absolute setpoints (pid, kalman) set before every step.
    """

    def __init__(self, n: int, cfg: KurlConfig) -> None:
        from sim_bridge.gimbal import GimbalPlant

        self.cfg = cfg
        self.plant = GimbalPlant(n, cfg.gimbal, cfg.camera)
        self.setpoint = self.plant.state.copy()

    def reset(self, gimbal_state: np.ndarray) -> None:
        self.plant.reset(gimbal_state)
        self.setpoint = self.plant.state.copy()

    def __call__(self, gimbal_state: np.ndarray, action_idx: np.ndarray) -> np.ndarray:
        t = self.cfg.time
        return self.plant.step(self.setpoint, t.control_period_s, t.substeps).copy()


def uav_velocity(wm: Any) -> np.ndarray:
    """World-frame UAV velocities [N, 3] of a world model (its clockwise orbits are flown mirrored in east)."""
    vel = wm.fleet.vel.copy()
    vel[:, 1] *= np.where(wm.clockwise, -1.0, 1.0)
    return vel


def world_model_pointing_error(wm: Any) -> np.ndarray:
    """Angle [N] between each camera's optical axis (vibration included) and its line of sight to the target, deg:
    sim_bridge.simulator's definition."""
    cam_pos = geo.camera_position_f32(wm.uav_pos, wm.uav_att, wm.cfg.camera.mount_offset_body_m)
    pointing = wm.gimbal[:, :3] + wm.vib
    axis = geo.camera_to_world(pointing[:, 0], pointing[:, 1], pointing[:, 2])[:, :, 2]
    los = wm.target_pos - cam_pos
    cos = np.einsum("ij,ij->i", axis, los) / np.linalg.norm(los, axis=1)
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def world_model_messages(wm: Any, obs: np.ndarray, info: dict[str, Any], step: int) -> tuple[list[bytes], list[bytes]]:
    """The encoded CameraState and UavState of every environment, as the simulator would publish them.

    The tracker's report is the observation (zeros while the signal is lost or the target is outside the image);
    the gimbal angles are the measured ones (vibration is not seen by the encoders); p is the SRM's.
    """
    from kurl_msgs.wire import CameraFlags, CameraState, UavState

    cam = wm.cfg.camera
    w, h = cam.image_width_px, cam.image_height_px
    sim_time_us = round(step * wm.cfg.time.control_period_s * 1e6)
    vel = uav_velocity(wm)
    cameras, uavs = [], []
    for i in range(wm.num_envs):
        valid = bool(obs[i, 4] > 0.5)
        flags = CameraFlags.RECOGNITION_VALID | (CameraFlags.TARGET_VALID if valid else 0)
        flags |= CameraFlags.EPISODE_START if step == 0 else 0
        g = wm.gimbal[i]
        cameras.append(
            CameraState(
                step,
                sim_time_us,
                episode=0,
                flags=int(flags),
                pitch_deg=float(g[0]),
                yaw_deg=float(g[1]),
                roll_deg=float(g[2]),
                zoom=float(g[3]),
                target_x_px=float(obs[i, 0]) * w,
                target_y_px=float(obs[i, 1]) * h,
                target_area_px=float(obs[i, 3]) * w * h,
                recognition_prob=float(info["p"][i]) if valid else 0.0,
            ).encode()
        )
        pos, att = wm.uav_pos[i], wm.uav_att[i]
        uavs.append(UavState(
            step, sim_time_us, episode=0, north_m=float(pos[0]), east_m=float(pos[1]), down_m=float(pos[2]),
            vn_mps=float(vel[i, 0]), ve_mps=float(vel[i, 1]), vd_mps=float(vel[i, 2]), roll_rad=float(att[0]),
            pitch_rad=float(att[1]), yaw_rad=float(att[2]), airspeed_mps=float(wm.fleet.airspeed_mps[i]),
            alt_agl_m=float(wm.target_pos[i, 2] - pos[2]),
        ).encode())  # fmt: skip
    return cameras, uavs


class FirmwareDriver:
    """pid or kalman in the onboard controller's own loop, one per environment, driving a PlantGimbal."""

    def __init__(self, method: str, cfg: KurlConfig, n: int, gimbal: PlantGimbal) -> None:
        from firmware_sim.controllers import make_controller
        from firmware_sim.onboard import OnboardController

        self.gimbal = gimbal
        self.onboard = [OnboardController(cfg, make_controller(method, cfg)) for _ in range(n)]
        self.period_s = cfg.time.control_period_s

    def reset(self, wm: Any) -> None:
        self.gimbal.reset(wm.gimbal)

    def act(self, wm: Any, obs: np.ndarray, info: dict[str, Any], step: int) -> np.ndarray:
        cameras, uavs = world_model_messages(wm, obs, info, step)
        setpoint = np.empty((wm.num_envs, 4))
        now = step * self.period_s  # lockstep: the watchdog sees one state per period
        for i, (onboard, camera, uav) in enumerate(zip(self.onboard, cameras, uavs)):
            onboard.on_uav_state(uav)
            cmd = onboard.on_camera_state(camera, now=now)
            if cmd is None:
                raise RuntimeError(
                    f"the onboard controller rejected a world-model camera state: {onboard.last_rejection}"
                )
            setpoint[i] = (cmd.pitch_deg, cmd.yaw_deg, cmd.roll_deg, cmd.zoom)
        self.gimbal.setpoint = setpoint
        return np.full((wm.num_envs, ACTION_HEADS), HOLD_ACTION)


class PolicyDriver:
    """An exported policy, batched: ONNX Runtime on the observations, argmax per head, hidden state and previous
    action fed back every call (firmware_sim.controllers.onnx_policy's contract, and its checks at load)."""

    def __init__(self, path: Path, cfg: KurlConfig, n: int) -> None:
        from firmware_sim.controllers.onnx_policy import ModelError, graph_ports, io_mismatches, metadata_mismatches
        from policy_export.export import session

        self.session = session(Path(path).read_bytes())
        problems = metadata_mismatches(dict(self.session.get_modelmeta().custom_metadata_map), cfg)
        io_problems, hidden_shape = io_mismatches(*graph_ports(self.session))
        if problems or io_problems or hidden_shape is None:
            raise ModelError(f"policy {path} does not fit this configuration: " + "; ".join(problems + io_problems))
        layers, hidden = hidden_shape
        self.h = np.zeros((layers, n, hidden), dtype=np.float32)
        self.prev = np.zeros((n, ACTION_HEADS), dtype=np.float32)

    def reset(self, wm: Any) -> None:
        self.h[:] = 0.0
        self.prev[:] = 0.0

    def act(self, wm: Any, obs: np.ndarray, info: dict[str, Any], step: int) -> np.ndarray:
        feeds = {
            ONNX_INPUT_OBS: np.asarray(obs, dtype=np.float32),
            ONNX_INPUT_PREV_ACTION: self.prev,
            ONNX_INPUT_HIDDEN: self.h,
        }
        logits, self.h = self.session.run([ONNX_OUTPUT_LOGITS, ONNX_OUTPUT_HIDDEN], feeds)
        action = np.argmax(logits, axis=-1)
        self.prev = (action - LEVEL_OFFSET).astype(np.float32)
        return action


def run_world_model(
    method: str, protocol: Protocol, episodes: int, cfg: KurlConfig, models: ModelFiles, steps: int | None = None
) -> EpisodeRecords:
    """`episodes` episodes of one method in the world model, as one batch, without early termination."""
    from policy_export.world_model import WorldModel, evaluation_scenario

    t0 = time.perf_counter()
    steps = steps or cfg.time.episode_steps
    srm = correction = None
    if models.srm is not None:
        from policy_export.srm import SrmNumpy

        srm = SrmNumpy.load(models.srm)
    scenario = evaluation_scenario(protocol.motion, protocol.disturbance, protocol.loss_start, protocol.loss_steps)
    if method in POLICY_METHODS:
        if method not in models.policies:
            raise FileNotFoundError(f"no policy file for {method}")
        if models.correction is not None:
            from policy_export.correction import CorrectionNumpy

            correction = CorrectionNumpy.load(models.correction)
        driver: FirmwareDriver | PolicyDriver = PolicyDriver(models.policies[method], cfg, episodes)
    else:
        correction = PlantGimbal(episodes, cfg)
        driver = FirmwareDriver(method, cfg, episodes, correction)
    wm = WorldModel(
        episodes, cfg, scenario, srm=srm, correction=correction, early_termination=False, seed=protocol.seed
    )
    obs, info = wm.reset()
    driver.reset(wm)
    shape = (steps, episodes)
    rec = {k: np.zeros(shape) for k in ("visible", "cle_px", "pointing_error_deg", "zoom", "recognition_p")}
    for t in range(steps):
        rec["visible"][t], rec["cle_px"][t], rec["zoom"][t] = info["visible"], info["cle_px"], info["zoom"]
        rec["recognition_p"][t] = info["p"]
        rec["pointing_error_deg"][t] = world_model_pointing_error(wm)
        if t == steps - 1:
            break
        action = driver.act(wm, obs, info, t)
        obs, _, terminated, truncated, info = wm.step(action)
        if (terminated | truncated).any():
            raise RuntimeError("an evaluation episode ended early; steps must not exceed the time limit")
    return EpisodeRecords(
        seeds=np.arange(episodes), visible=rec["visible"].T.astype(bool), cle_px=rec["cle_px"].T,
        pointing_error_deg=rec["pointing_error_deg"].T, zoom=rec["zoom"].T, recognition_p=rec["recognition_p"].T,
        wall_s=time.perf_counter() - t0,
    )  # fmt: skip


# ----------------------------------------------------------------------------------------------------------------
# the full-simulator backend
# ----------------------------------------------------------------------------------------------------------------
def hil_command(
    method: str, protocol: Protocol, episodes: int, out_dir: Path, model: Path | None, steps: int | None = None
) -> list[str]:
    """`python -m sim_bridge.hil` for one job: lockstep, no tlog and no MAVLink (nothing listens)."""
    cmd = [
        sys.executable,
        "-m",
        "sim_bridge.hil",
        "--controller",
        method,
        "--episodes",
        str(episodes),
        "--seed",
        str(protocol.seed),
        "--motion",
        protocol.motion,
        "--disturbance",
        protocol.disturbance,
        "--out",
        str(out_dir),
        "--no-tlog",
        "--mavlink-out",
        "none",
        "--gcs",
        "none",
    ]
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
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=REPO, env=env)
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


# ----------------------------------------------------------------------------------------------------------------
# jobs and the cache
# ----------------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Job:
    backend: str
    method: str
    protocol: Protocol
    episodes: int
    spec: dict[str, Any] = field(hash=False, compare=False)

    @property
    def label(self) -> str:
        return f"{self.backend} {self.method} {self.protocol.name}"

    def path(self, cache: Path) -> Path:
        return cache / self.backend / self.protocol.slug / f"{self.method}.npz"


def make_jobs(plan: Plan, cfg: KurlConfig, models: ModelFiles) -> tuple[list[Job], list[str]]:
    """Every job of the plan, and a note per method that cannot run (no policy file)."""
    notes, jobs = [], []
    config_digest = hashlib.sha256(repr(cfg).encode()).hexdigest()[:16]
    for method in plan.methods:
        if method in POLICY_METHODS and method not in models.policies:
            notes.append(f"{method}: no policy file ({DEFAULT_POLICIES[method].relative_to(REPO)}); not evaluated")
    for backend in plan.backends:
        for protocol in plan.protocols:
            for method in plan.methods:
                if method in POLICY_METHODS and method not in models.policies:
                    continue
                episodes = plan.episodes_for(backend, protocol)
                spec = {
                    "version": EVAL_VERSION,
                    "backend": backend,
                    "method": method,
                    "protocol": dataclasses.asdict(protocol),
                    "episodes": episodes,
                    "seed": protocol.seed,
                    "steps": cfg.time.episode_steps,
                    "config": config_digest,
                    "policy": file_digest(models.policies.get(method)),
                }
                if backend == "world_model":
                    spec["srm"] = file_digest(models.srm)
                    if method in POLICY_METHODS:
                        spec["correction"] = file_digest(models.correction)
                jobs.append(Job(backend, method, protocol, episodes, spec))
    return jobs, notes


def cached(job: Job, cache: Path) -> EpisodeRecords | None:
    path = job.path(cache)
    spec_path = path.with_suffix(".json")
    if not (path.exists() and spec_path.exists()):
        return None
    if json.loads(spec_path.read_text()) != job.spec:
        return None
    return EpisodeRecords.load(path)


def store(job: Job, cache: Path, records: EpisodeRecords) -> None:
    path = job.path(cache)
    path.parent.mkdir(parents=True, exist_ok=True)
    records.save(path)
    path.with_suffix(".json").write_text(json.dumps(job.spec, indent=1) + "\n")


def _world_model_job(job: Job, cache: str, config_path: str | None, models: ModelFiles) -> tuple[str, float]:
    """Worker process: one world-model job, stored in the cache; returns (label, wall seconds)."""
    cfg = load_config(config_path)
    records = run_world_model(job.method, job.protocol, job.episodes, cfg, models)
    store(job, Path(cache), records)
    return job.label, records.wall_s


class ProgressLog:
    """Progress of the evaluation: a line per finished job (always), and a live bar over episodes on a terminal.

    The backends' episodes cost a hundredfold apart, so the time left is estimated per phase (the world model's
    runs, then the full simulator's) from that phase's own rate."""

    def __init__(self, total_jobs: int) -> None:
        self.total_jobs, self.done_jobs = total_jobs, 0
        self.t0 = time.perf_counter()
        self._lock = threading.Lock()
        self._phase = ""
        self._phase_t0 = self.t0
        self._phase_total = self._phase_done = 0
        self._bar = None
        if sys.stdout.isatty():
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

            self._bar = Progress(
                TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TextColumn("episodes"),
                TimeElapsedColumn(),
            )  # fmt: skip
            self._bar.start()

    def phase(self, name: str, episodes: int) -> None:
        with self._lock:
            self._phase, self._phase_t0 = name, time.perf_counter()
            self._phase_total, self._phase_done = episodes, 0
            if self._bar is not None:
                self._task = self._bar.add_task(name, total=episodes)

    def episode(self, count: int = 1) -> None:
        with self._lock:
            self._phase_done += count
            if self._bar is not None:
                self._bar.update(self._task, completed=self._phase_done)

    def job(self, text: str, episodes: int = 0) -> None:
        if episodes:
            self.episode(episodes)
        with self._lock:
            self.done_jobs += 1
            now = time.perf_counter()
            frac = self._phase_done / max(self._phase_total, 1)
            left = (now - self._phase_t0) * (1 - frac) / frac / 60 if 0.02 < frac < 1 else None
            eta = f", {self._phase} done in ~{left:.1f} min" if left is not None else ""
            line = f"[{self.done_jobs:3d}/{self.total_jobs}] {text} ({(now - self.t0) / 60:.1f} min{eta})"
            if self._bar is not None:
                self._bar.console.print(line)
            else:
                print(line, flush=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.stop()


def run_jobs(
    jobs: list[Job],
    cache: Path,
    cfg_path: str | None,
    models: ModelFiles,
    workers: int,
    log: Callable[[str], None] = print,
    hil_workers: int | None = None,
) -> dict[Job, EpisodeRecords]:
    """Run what is not cached (world-model jobs in `workers` processes, then full-simulator jobs `hil_workers` hil
    runs at a time, default `workers`); returns the records of every job."""
    results: dict[Job, EpisodeRecords] = {}
    todo = []
    for job in jobs:
        hit = cached(job, cache)
        if hit is not None:
            results[job] = hit
        else:
            todo.append(job)
    log(
        f"eval: {len(jobs)} runs, {len(jobs) - len(todo)} cached, {len(todo)} to run "
        f"({sum(j.episodes for j in todo)} episodes)"
    )
    if not todo:
        return results
    progress = ProgressLog(len(todo))
    try:
        wm_jobs = [j for j in todo if j.backend == "world_model"]
        if wm_jobs:
            progress.phase("world model", sum(j.episodes for j in wm_jobs))
            # spawn, not fork: the parent may hold onnxruntime/zenoh state (NOTES.md)
            with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn")) as pool:
                futures = {pool.submit(_world_model_job, j, str(cache), cfg_path, models): j for j in wm_jobs}
                for future in as_completed(futures):
                    job = futures[future]
                    _, wall = future.result()
                    results[job] = EpisodeRecords.load(job.path(cache))
                    progress.job(
                        f"{job.label}: {job.episodes} episodes in {wall:.1f} s{_headline(job, results[job])}",
                        job.episodes,
                    )
        fs_jobs = [j for j in todo if j.backend == "full_sim"]
        if fs_jobs:
            progress.phase("full simulator", sum(j.episodes for j in fs_jobs))
            # longest first, so the last runs to finish are short ones and every worker stays busy to the end
            fs_jobs.sort(key=lambda j: -j.episodes)

            def run(job: Job) -> EpisodeRecords:
                run_dir = job.path(cache).with_suffix("")
                records = run_full_sim(
                    job.method,
                    job.protocol,
                    job.episodes,
                    run_dir,
                    models.policies.get(job.method),
                    on_episode=progress.episode,
                )
                store(job, cache, records)
                return records

            with ThreadPoolExecutor(max_workers=hil_workers or workers) as pool:
                futures = {pool.submit(run, j): j for j in fs_jobs}
                for future in as_completed(futures):
                    job = futures[future]
                    results[job] = future.result()
                    progress.job(
                        f"{job.label}: {job.episodes} episodes in {results[job].wall_s:.1f} s"
                        f"{_headline(job, results[job])}"
                    )
    finally:
        progress.close()
    return results


def _headline(job: Job, records: EpisodeRecords) -> str:
    s = summarise(records.metrics(job.protocol), records.cle_px[records.visible])
    parts = [f"p {s['recognition_p_mean']:.3f}", f"lost {s['lost_frames_percent']:.1f} %"]
    if s["ro_percent"] is not None:
        parts.insert(0, f"Ro {s['ro_percent']:.2f} % (outFoV {s['outfov']})")
    return ": " + ", ".join(parts)


# ----------------------------------------------------------------------------------------------------------------
# training speed: PPO in the world model and in the full simulator, same wall-clock budget
# ----------------------------------------------------------------------------------------------------------------
class SimulatorVecEnv:
    """N in-process full simulators (sim_bridge.env.TrackingEnv) behind the batched, same-step auto-resetting
    interface PPO trains on (policy_export.ppo.BatchedEnv). Environment i flies the i-th (motion, disturbance)
    pair, round-robin."""

    def __init__(
        self, num_envs: int, cfg: KurlConfig, use_srm_reward: bool = True, work_dir: Path | None = None, seed: int = 0
    ) -> None:
        import tempfile

        from sim_bridge.env import TrackingEnv

        self.num_envs = num_envs
        combos = [(m, d) for m in MOTIONS for d in DISTURBANCES]
        self._tmp = tempfile.TemporaryDirectory(prefix="kurl-vecenv-", dir=work_dir)
        self.envs = [
            TrackingEnv(cfg.with_overrides(target={"motion": m, "disturbance": d}), use_srm_reward=use_srm_reward,
                        output_dir=self._tmp.name)
            for m, d in (combos[i % len(combos)] for i in range(num_envs))
        ]  # fmt: skip
        self._rng = np.random.default_rng(seed)

    def _seed(self) -> int:
        return int(self._rng.integers(2**31))

    def _reset_env(self, env: Any) -> tuple[np.ndarray, dict[str, Any]]:
        obs, info = env.reset(seed=self._seed())
        # p̄ of the first frame; the simulator would run the recognizer on it at the first step anyway (cached there)
        info["p"] = env.sim.recognize()
        return obs, info

    def reset(self, *, seed: int | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        results = [self._reset_env(env) for env in self.envs]
        return np.stack([obs for obs, _ in results]), self._stack([info for _, info in results])

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        n = self.num_envs
        obs, reward = np.zeros((n, 5), np.float32), np.zeros(n)
        terminated, truncated = np.zeros(n, bool), np.zeros(n, bool)
        final_obs = np.zeros((n, 5), np.float32)
        infos = []
        for i, env in enumerate(self.envs):
            o, r, term, trunc, info = env.step(actions[i])
            reward[i], terminated[i], truncated[i] = r, term, trunc
            final_obs[i] = o
            if term or trunc:
                o, info = self._reset_env(env)
            obs[i] = o
            infos.append(info)
        info = self._stack(infos)
        done = terminated | truncated
        if done.any():
            info["final_obs"], info["_final_obs"] = final_obs, done
        return obs, reward, terminated, truncated, info

    @staticmethod
    def _stack(infos: list[dict[str, Any]]) -> dict[str, Any]:
        return {key: np.array([float(i[key]) for i in infos]) for key in ("p", "visible", "cle_px", "zoom")}

    def close(self) -> None:
        self._tmp.cleanup()


TRAIN_SPEED_ENVS = {"world_model": 256, "full_sim": 12}  # each environment's efficient batch: see `training_curve`


def training_curve(
    env_kind: str,
    budget_s: float,
    seed: int = 0,
    config_path: str | None = None,
    srm_path: str | None = None,
    correction_path: str | None = None,
) -> dict[str, Any]:
    """PPO (policy_export.ppo, one thread) for `budget_s` of wall-clock time; reward per iteration against time.

    The task is the same in both environments: every motion × disturbance, no signal loss, the paper's reward with
    early termination. The world model gets 256 environments (one batched step), the full simulator 12 (one per
    motion × disturbance; each is a JSBSim instance stepped in turn: more only lengthens an iteration). Every other
    hyperparameter is `just train`'s (policy_export.train.PRESETS["default"].ppo).
    """
    import torch

    from policy_export.ppo import PPO
    from policy_export.train import PRESETS

    cfg = load_config(config_path)
    torch.set_num_threads(1)
    n = TRAIN_SPEED_ENVS[env_kind]
    t_setup = time.perf_counter()
    if env_kind == "world_model":
        from policy_export.world_model import Scenario, WorldModel

        srm = correction = None
        if srm_path:
            from policy_export.srm import SrmNumpy

            srm = SrmNumpy.load(srm_path)
        if correction_path:
            from policy_export.correction import CorrectionNumpy

            correction = CorrectionNumpy.load(correction_path)
        env: Any = WorldModel(
            n, cfg, Scenario(motions=MOTIONS, disturbances=DISTURBANCES), srm=srm, correction=correction, seed=seed
        )
        rollout = 64
    else:
        with _stdout_silenced():  # JSBSim prints a banner per instance from C++, to file descriptor 1
            env = SimulatorVecEnv(n, cfg, seed=seed)
        rollout = 32
    ppo_cfg = dataclasses.replace(
        PRESETS["default"].ppo, seed=seed, num_envs=n, rollout_steps=rollout, total_steps=10**12, torch_threads=1
    )
    ppo = PPO(env, ppo_cfg)
    setup_s = time.perf_counter() - t_setup
    curve = []
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < budget_s:
        ro, stats = ppo.collect()
        ppo.update(ro)
        curve.append(
            {
                "wall_s": round(time.perf_counter() - t0, 3),
                "steps": ppo.global_step,
                "reward_mean": stats["reward_mean"],
                "p": stats.get("env/p", math.nan),
                "episode_return": stats["episode_return"],
            }
        )
    if env_kind == "full_sim":
        env.close()
    steps = curve[-1]["steps"] if curve else 0
    return {
        "env": env_kind,
        "num_envs": n,
        "rollout_steps": rollout,
        "budget_s": budget_s,
        "setup_s": setup_s,
        "steps": steps,
        "steps_per_s": steps / max(curve[-1]["wall_s"], 1e-9) if curve else 0.0,
        "curve": curve,
    }


@contextlib.contextmanager
def _stdout_silenced() -> Iterator[None]:
    sys.stdout.flush()
    saved = os.dup(1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)


def run_training_speed(
    budget_s: float, cache: Path, config_path: str | None, models: ModelFiles, log: Callable[[str], None] = print
) -> dict[str, Any]:
    """Both training runs side by side (one core each), cached."""
    spec = {
        "version": EVAL_VERSION,
        "budget_s": budget_s,
        "srm": file_digest(models.srm),
        "correction": file_digest(models.correction),
        "envs": TRAIN_SPEED_ENVS,
    }
    path = cache / "training_speed.json"
    if path.exists():
        stored = json.loads(path.read_text())
        if stored.get("spec") == spec:
            log("eval: training speed cached")
            return stored
    log(f"eval: training speed, PPO for {budget_s:.0f} s in the world model and in the full simulator, side by side")
    with ProcessPoolExecutor(max_workers=2, mp_context=get_context("spawn")) as pool:
        futures = {
            kind: pool.submit(
                training_curve,
                kind,
                budget_s,
                0,
                config_path,
                str(models.srm) if models.srm else None,
                str(models.correction) if models.correction else None,
            )
            for kind in ("world_model", "full_sim")
        }
        runs = {kind: f.result() for kind, f in futures.items()}
    result = {"spec": spec, "runs": runs}
    cache.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=1) + "\n")
    for kind, r in runs.items():
        log(
            f"eval: training in {kind}: {r['steps']} steps in {budget_s:.0f} s ({r['steps_per_s']:.0f} steps/s), "
            f"final reward {r['curve'][-1]['reward_mean']:+.4f}"
            if r["curve"]
            else f"eval: {kind}: no iteration"
        )
    return result


# ----------------------------------------------------------------------------------------------------------------
# statistics
# ----------------------------------------------------------------------------------------------------------------
LOWER_IS_BETTER = {
    "cle_px_median": True,
    "pointing_error_deg_median": True,
    "lost_frames_percent": True,
    "ro_percent": True,
    "recognition_p_mean": False,
}
WILCOXON_METRICS = {
    "stability": ("cle_px_median", "pointing_error_deg_median", "lost_frames_percent", "recognition_p_mean"),
    "robustness": ("ro_percent", "recognition_p_mean", "pointing_error_deg_median"),
}
PAPER_TABLE1 = {  # the paper's Table 1: Ro % (episodes)
    "KURL": {"infov": (0.12, 6), "outfov": (2.84, 44), "total": 2.51},
    "AOT": {"infov": (0.15, 9), "outfov": (11.2, 41), "total": 9.25},
    "C3Net": {"infov": (0.26, 8), "outfov": (48.49, 42), "total": 40.77},
    "PID": {"infov": (0.20, 9), "outfov": (95.69, 41), "total": 78.50},
}
TARGETS = {
    "ro_total_percent": 1.0,
    "ro_outfov_percent": 1.5,
    "wilcoxon_p": 0.05,
    "gap_relative": 0.10,
    "gap_ro_floor_pp": 1.0,
}


def box_stats(values: np.ndarray) -> dict[str, float] | None:
    """Box-plot statistics: median, quartiles, whiskers at the 5th and 95th percentiles (matplotlib's bxp keys)."""
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return None
    q = np.percentile(v, [5, 25, 50, 75, 95])
    return {
        "whislo": float(q[0]),
        "q1": float(q[1]),
        "med": float(q[2]),
        "q3": float(q[3]),
        "whishi": float(q[4]),
        "mean": float(v.mean()),
        "n": int(v.size),
    }


def paired_wilcoxon(kurl: list[float | None], other: list[float | None], lower_is_better: bool) -> dict[str, Any]:
    """Wilcoxon signed-rank test of KURL against another method, episodes paired by seed.

    Returns the two-sided p-value (1.0 when every pair is tied, None without pairs), the number of pairs, the
    median and mean of the differences (KURL − other) and whether KURL is the better one (by the mean difference,
    which also decides when the median is 0)."""
    from scipy.stats import wilcoxon

    pairs = [
        (k, o) for k, o in zip(kurl, other) if k is not None and o is not None and math.isfinite(k) and math.isfinite(o)
    ]
    if not pairs:
        return {"p_value": None, "n": 0, "median_diff": None, "mean_diff": None, "kurl_better": None}
    d = np.array([k - o for k, o in pairs])
    p = 1.0 if np.all(d == 0) else float(wilcoxon(d).pvalue)
    mean = float(d.mean())
    better = None if mean == 0 else (mean < 0) == lower_is_better
    return {"p_value": p, "n": len(pairs), "median_diff": float(np.median(d)), "mean_diff": mean, "kurl_better": better}


def summarise_records(records: EpisodeRecords, protocol: Protocol) -> dict[str, Any]:
    """Everything the report needs of one (backend, method, protocol), JSON-ready."""
    episodes = records.metrics(protocol)
    summary = summarise(episodes, records.cle_px[records.visible])
    per_episode = {
        k: [_round(getattr(e, k)) for e in episodes]
        for k in (
            "cle_px_median",
            "pointing_error_deg_median",
            "lost_frames_percent",
            "ro_percent",
            "infov",
            "zoom_at_loss",
            "recognition_p_mean",
            "zoom_mean",
        )
    }
    out: dict[str, Any] = {
        "summary": summary,
        "seeds": records.seeds.astype(int).tolist(),
        "per_episode": per_episode,
        "cle_px_box": box_stats(records.cle_px[records.visible]),
        "pointing_error_deg_box": box_stats(records.pointing_error_deg),
        "p_by_step": _mean_by_step(records.recognition_p),
        "zoom_by_step": _mean_by_step(records.zoom),
        "wall_s": records.wall_s,
    }
    if protocol.family == "robustness":
        infov = np.array([bool(x) for x in per_episode["infov"]])
        out["p_by_step_infov"] = _mean_by_step(records.recognition_p[infov]) if infov.any() else None
        out["p_by_step_outfov"] = _mean_by_step(records.recognition_p[~infov]) if (~infov).any() else None
    return out


def _round(value: Any, digits: int = 5) -> Any:
    return round(value, digits) if isinstance(value, float) else value


def _mean_by_step(a: np.ndarray) -> list[float]:
    return np.round(np.nanmean(a, axis=0), 4).tolist()


def sim_to_sim_gap(world_model: float | None, full_sim: float | None, floor: float = 0.0) -> dict[str, float | None]:
    """|world model − full simulator|, absolute and relative to max(|full simulator|, floor).

    The floor keeps near-zero percentages (Ro of 0.0 % against 0.1 %) from making a huge relative gap out of a
    few frames: Ro's gap is taken relative to at least 1 percentage point."""
    if world_model is None or full_sim is None:
        return {"world_model": world_model, "full_sim": full_sim, "abs": None, "rel": None}
    diff = abs(world_model - full_sim)
    scale = max(abs(full_sim), floor)
    return {
        "world_model": world_model,
        "full_sim": full_sim,
        "abs": diff,
        "rel": diff / scale if scale > 0 else (0.0 if diff == 0 else math.inf),
    }


def build_results(
    plan: Plan,
    jobs: list[Job],
    records: dict[Job, EpisodeRecords],
    notes: list[str],
    training: dict[str, Any] | None,
    meta: dict[str, Any],
) -> dict[str, Any]:
    """results.json: every figure of the report."""
    runs: dict[str, dict[str, dict[str, Any]]] = {}
    for job in jobs:
        if job in records:
            runs.setdefault(job.backend, {}).setdefault(job.protocol.name, {})[job.method] = summarise_records(
                records[job], job.protocol
            )
    protocols = [p for p in plan.protocols if any(p.name in runs.get(b, {}) for b in plan.backends)]
    wilcoxon: dict[str, Any] = {}
    for backend, by_protocol in runs.items():
        for protocol in protocols:
            methods = by_protocol.get(protocol.name, {})
            if "kurl" not in methods:
                continue
            for other in methods:
                if other == "kurl":
                    continue
                for metric in WILCOXON_METRICS[protocol.family]:
                    assert methods["kurl"]["seeds"] == methods[other]["seeds"], "episodes must pair by seed"
                    wilcoxon.setdefault(backend, {}).setdefault(protocol.name, {}).setdefault(other, {})[metric] = (
                        paired_wilcoxon(
                            methods["kurl"]["per_episode"][metric],
                            methods[other]["per_episode"][metric],
                            LOWER_IS_BETTER[metric],
                        )
                    )
    gap: dict[str, Any] = {}
    if {"world_model", "full_sim"} <= set(runs):
        for protocol in protocols:
            wm, fs = runs["world_model"].get(protocol.name, {}), runs["full_sim"].get(protocol.name, {})
            for method in set(wm) & set(fs):
                metrics = ["recognition_p_mean", "cle_px_median", "pointing_error_deg_median", "lost_frames_percent"]
                if protocol.family == "robustness":
                    metrics = ["ro_percent", *metrics]
                for metric in metrics:
                    floor = TARGETS["gap_ro_floor_pp"] if metric == "ro_percent" else 0.0
                    g = sim_to_sim_gap(wm[method]["summary"][metric], fs[method]["summary"][metric], floor)
                    judged = metric in ("ro_percent", "recognition_p_mean") and g["rel"] is not None
                    g["met"] = g["rel"] <= TARGETS["gap_relative"] if judged else None
                    gap.setdefault(protocol.name, {}).setdefault(method, {})[metric] = g
    results = {
        "meta": meta,
        "notes": notes,
        "plan": {
            "methods": list(plan.methods),
            "backends": list(plan.backends),
            "quick": plan.quick,
            "episodes": {f"{b}/{f}": n for (b, f), n in plan.episodes.items()},
        },
        "protocols": [dataclasses.asdict(p) | {"seed": p.seed} for p in protocols],
        "runs": runs,
        "wilcoxon": wilcoxon,
        "gap": gap,
        "training_speed": training,
        "paper": {"table1": PAPER_TABLE1, "p_start": 0.124, "steps_to_p_1": 40},
        "targets": TARGETS,
    }
    results["checks"] = target_checks(results)
    return results


def target_checks(results: dict[str, Any]) -> list[dict[str, Any]]:
    """Issue 5's targets, each with the measured value and whether it is met (None: cannot be judged).

    Every check has a `kind` (what is checked, the same for every protocol and backend) so that the report can count
    them, and its `backend`, `protocol` and `metric`."""
    checks: list[dict[str, Any]] = []

    def add(
        kind: str,
        backend: str | None,
        protocol: str,
        metric: str,
        value: float | None,
        target: str,
        met: bool | None,
        note: str = "",
    ) -> None:
        checks.append(
            {
                "kind": kind,
                "backend": backend,
                "protocol": protocol,
                "metric": metric,
                "value": value,
                "target": target,
                "met": met,
                "note": note,
            }
        )

    for backend, by_protocol in results["runs"].items():
        kurl = by_protocol.get("loss/paper", {}).get("kurl")
        if kurl is not None:
            s = kurl["summary"]
            add(
                "KURL's Ro total",
                backend,
                "loss/paper",
                "ro_percent",
                s["ro_percent"],
                f"<= {TARGETS['ro_total_percent']} %",
                s["ro_percent"] <= TARGETS["ro_total_percent"],
            )
            outfov = s["ro_outfov_percent"]
            add(
                "KURL's outFoV Ro",
                backend,
                "loss/paper",
                "ro_outfov_percent",
                outfov,
                f"<= {TARGETS['ro_outfov_percent']} %",
                None if outfov is None else outfov <= TARGETS["ro_outfov_percent"],
                "no outFoV episode" if outfov is None else f"{s['outfov']} outFoV episodes",
            )
        for protocol, by_method in results["wilcoxon"].get(backend, {}).items():
            metrics = ("ro_percent", "recognition_p_mean") if protocol.startswith("loss/") else ("recognition_p_mean",)
            for metric in metrics:
                w = by_method.get("kalman", {}).get(metric)
                if w is None:
                    continue
                met = bool(w["kurl_better"]) and w["p_value"] is not None and w["p_value"] < TARGETS["wilcoxon_p"]
                note = f"mean difference {w['mean_diff']:+.4g} over {w['n']} pairs" if w["n"] else "no pairs"
                add(f"KURL beats kalman on {metric}", backend, protocol, metric, w["p_value"], "better, Wilcoxon p < 0.05",
                    met, note)  # fmt: skip
                checks[-1]["kurl_better"] = w["kurl_better"]
    for protocol, by_method in results["gap"].items():
        for metric in ("ro_percent", "recognition_p_mean"):
            g = by_method.get("kurl", {}).get(metric)
            if g is not None:
                add(
                    f"sim-to-sim gap of KURL's {metric}",
                    None,
                    protocol,
                    metric,
                    g["rel"],
                    "<= 10 % (Ro: of at least 1 pp)",
                    g["met"],
                    f"world model {g['world_model']:.4g}, full simulator {g['full_sim']:.4g}",
                )
    return checks


# ----------------------------------------------------------------------------------------------------------------
# the command
# ----------------------------------------------------------------------------------------------------------------
def _model_override(text: str) -> tuple[str, Path]:
    name, sep, path = text.partition("=")
    if not sep or name not in POLICY_METHODS:
        raise argparse.ArgumentTypeError(f"expected kurl=PATH or kurl_nosrm=PATH, got {text!r}")
    if not Path(path).is_file():
        raise argparse.ArgumentTypeError(f"no such file: {path}")
    return name, Path(path).resolve()


def _csv(choices: tuple[str, ...] | None = None) -> Callable[[str], tuple[str, ...]]:
    def parse(text: str) -> tuple[str, ...]:
        items = tuple(x.strip() for x in text.split(",") if x.strip())
        bad = [x for x in items if choices is not None and x not in choices]
        if bad or not items:
            raise argparse.ArgumentTypeError(f"expected a comma-separated list of {choices}, got {text!r}")
        return items

    return parse


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="just eval", description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="a small version: 4 protocols, few episodes, 20 s training")
    p.add_argument("--episodes", type=int, default=None, help="episodes per run, overriding every count of the plan")
    p.add_argument("--methods", type=_csv(METHODS), default=METHODS)
    p.add_argument("--backends", type=_csv(BACKENDS), default=BACKENDS)
    p.add_argument("--protocols", type=_csv(), default=None, help="protocol name prefixes, e.g. loss/,stability/random")
    p.add_argument(
        "--model",
        type=_model_override,
        action="append",
        default=[],
        metavar="NAME=PATH",
        help="policy file for kurl or kurl_nosrm (default models/kurl_policy.onnx, models/kurl_nosrm.onnx)",
    )
    p.add_argument("--srm", type=Path, default=None, help="the world model's SRM (default models/srm.npz)")
    p.add_argument(
        "--correction",
        type=Path,
        default=None,
        help="the world model's correction model (default models/correction.npz)",
    )
    p.add_argument("--workers", type=int, default=2, help="world-model runs at a time (processes)")
    p.add_argument(
        "--hil-workers",
        type=int,
        default=3,
        help="full-simulator runs at a time (each a simulator and a firmware process; in lockstep each "
        "waits for the other half the time, so on two cores three pairs ran ~15 %% faster than two)",
    )
    p.add_argument(
        "--train-budget",
        type=float,
        default=None,
        help="seconds of PPO per environment for the training-speed figure (0 skips it)",
    )
    p.add_argument("--config", default=None, help="configuration file (default config/kurl.toml)")
    p.add_argument("--cache", type=Path, default=None, help="finished runs (default runs/eval-cache[-quick])")
    p.add_argument("--out", type=Path, default=None, help="report folder (default reports/, --quick: runs/eval-quick)")
    p.add_argument("--no-report", action="store_true", help="write results.json only")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.episodes is not None and args.episodes < 1:
        print("eval: --episodes must be >= 1", file=sys.stderr)
        return 2
    plan = make_plan(args.quick, args.episodes, args.methods, args.backends, args.protocols, args.train_budget)
    cfg = load_config(args.config)
    cache = args.cache or REPO / "runs" / ("eval-cache-quick" if args.quick else "eval-cache")
    originals = ModelFiles.discover(dict(args.model), args.srm, args.correction)
    models = originals.snapshot(cache / "models")
    out = args.out or (REPO / "runs" / "eval-quick" if args.quick else REPO / "reports")
    jobs, notes = make_jobs(plan, cfg, models)
    if models.srm is None:
        notes.append("no models/srm.npz: p in the world model is 0 (run `just train`)")
    if models.correction is None:
        notes.append("no models/correction.npz: the policies' world model uses the interior function alone")
    for note in notes:
        print(f"eval: {note}")
    t0 = time.perf_counter()
    records = run_jobs(jobs, cache, args.config, models, max(1, args.workers), hil_workers=max(1, args.hil_workers))
    training = None
    if plan.train_budget_s > 0:
        training = run_training_speed(plan.train_budget_s, cache, args.config, models)
    meta = {
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
        "command": "python -m policy_export.evaluate " + " ".join(argv if argv is not None else sys.argv[1:]),
        "wall_s_this_run": round(time.perf_counter() - t0, 1),
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "python": platform.python_version()},
        "revision": _revision(),
        "models": {
            name: {
                "path": str(path.relative_to(REPO)) if path.is_relative_to(REPO) else str(path),
                "sha256_16": file_digest(models.policies[name]),  # of the snapshot every run flew
            }
            for name, path in originals.policies.items()
        },
        "srm": file_digest(models.srm),
        "correction": file_digest(models.correction),
        "workers": {"world_model": args.workers, "full_sim": args.hil_workers},
    }
    results = build_results(plan, jobs, records, notes, training, meta)
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(dumps_compact(results) + "\n")
    print(f"eval: wrote {out / 'results.json'}")
    if not args.no_report:
        from policy_export.report import write_report

        report = write_report(results, out)
        print(f"eval: wrote {report}")
    return 0


_SCALAR_LIST = re.compile(r"\[\s*([^\[\]{}]*?)\s*\]", re.DOTALL)


def dumps_compact(obj: Any) -> str:
    """JSON indented by object, with lists of scalars (per-step and per-episode series) on one line."""
    text = json.dumps(_finite(obj), indent=1, default=_json_default, allow_nan=False)
    return _SCALAR_LIST.sub(lambda m: "[" + re.sub(r",\s+", ", ", m.group(1)) + "]", text)


def _finite(obj: Any) -> Any:
    """NaN and infinities as null (JSON has neither)."""
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    return obj


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def _revision() -> str:
    try:
        return subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True, check=True
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


if __name__ == "__main__":
    sys.exit(main())
