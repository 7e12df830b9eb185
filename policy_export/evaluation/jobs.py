"""The jobs of an evaluation plan, the cache that keeps every finished one, and the scheduler that runs the rest.

A job is one (backend, method, protocol). Its records are cached under the cache folder with the specification it
was run with (EVAL_VERSION, configuration, episode count, seed, the digests of the files it flew); a rerun reuses
what matches and runs the rest (resume).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor, as_completed
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Any

from kurl_msgs.config import KurlConfig, load_config
from kurl_msgs.paths import DEFAULT_POLICIES, REPO_ROOT
from policy_export.evaluation.full_sim_backend import run_full_sim
from policy_export.evaluation.model_files import ModelFiles, file_digest
from policy_export.evaluation.progress import ProgressLog
from policy_export.evaluation.protocols import POLICY_METHODS, Plan, Protocol
from policy_export.evaluation.records import EpisodeRecords
from policy_export.evaluation.world_model_backend import run_world_model
from sim_bridge.metrics import summarise

EVAL_VERSION = 1  # bump when a change makes cached runs incomparable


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
            notes.append(f"{method}: no policy file ({DEFAULT_POLICIES[method].relative_to(REPO_ROOT)}); not evaluated")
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
            results.update(_run_world_model_jobs(wm_jobs, cache, cfg_path, models, workers, progress))
        fs_jobs = [j for j in todo if j.backend == "full_sim"]
        if fs_jobs:
            results.update(_run_full_sim_jobs(fs_jobs, cache, models, hil_workers or workers, progress))
    finally:
        progress.close()
    return results


def _run_world_model_jobs(
    jobs: list[Job], cache: Path, cfg_path: str | None, models: ModelFiles, workers: int, progress: ProgressLog
) -> dict[Job, EpisodeRecords]:
    results = {}
    progress.phase("world model", sum(j.episodes for j in jobs))
    # spawn, not fork: the parent may hold onnxruntime or zenoh threads, which a forked child would lack
    with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn")) as pool:
        futures = {pool.submit(_world_model_job, j, str(cache), cfg_path, models): j for j in jobs}
        for future in as_completed(futures):
            job = futures[future]
            _, wall = future.result()
            results[job] = EpisodeRecords.load(job.path(cache))
            progress.job(f"{job.label}: {job.episodes} episodes in {wall:.1f} s{headline(job, results[job])}",
                         job.episodes)  # fmt: skip
    return results


def _run_full_sim_jobs(
    jobs: list[Job], cache: Path, models: ModelFiles, workers: int, progress: ProgressLog
) -> dict[Job, EpisodeRecords]:
    results = {}
    progress.phase("full simulator", sum(j.episodes for j in jobs))
    # longest first, so the last runs to finish are short ones and every worker stays busy to the end
    jobs = sorted(jobs, key=lambda j: -j.episodes)

    def run(job: Job) -> EpisodeRecords:
        run_dir = job.path(cache).with_suffix("")
        records = run_full_sim(job.method, job.protocol, job.episodes, run_dir, models.policies.get(job.method),
                               on_episode=progress.episode)  # fmt: skip
        store(job, cache, records)
        return records

    with ThreadPoolExecutor(max_workers=workers) as pool:
        futures = {pool.submit(run, j): j for j in jobs}
        for future in as_completed(futures):
            job = futures[future]
            results[job] = future.result()
            progress.job(f"{job.label}: {job.episodes} episodes in {results[job].wall_s:.1f} s"
                         f"{headline(job, results[job])}")  # fmt: skip
    return results


def headline(job: Job, records: EpisodeRecords) -> str:
    """The figures of a finished job that its progress line shows."""
    s = summarise(records.metrics(job.protocol), records.cle_px[records.visible])
    parts = [f"p {s['recognition_p_mean']:.3f}", f"lost {s['lost_frames_percent']:.1f} %"]
    if s["ro_percent"] is not None:
        parts.insert(0, f"Ro {s['ro_percent']:.2f} % (outFoV {s['outfov']})")
    return ": " + ", ".join(parts)
