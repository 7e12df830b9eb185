"""The jobs of an evaluation plan, the cache that keeps every finished one, and the sweep that runs the rest.

A job is one (backend, method, protocol): a method of the plan, the limit (the truth-fed bound), or a training seed's or
an ablation's policy (protocols.is_variant). Its records are cached under the cache folder with the specification it
was run with (EVAL_VERSION, configuration, episode count, seed, the digests of the files it flew); a rerun reuses
what matches and runs the rest (resume). Jobs that fly the same thing (a seed's file that is the committed policy's
copy) run once. The rest become tasks of one sweep (policy_export.sweep) on the local
process pool or on Ray: pure functions of the job and the contents of the files it reads, whose results the caller
stores, so a cluster run gives the records of a local one.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import shutil
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from kurl_msgs.config import KurlConfig
from kurl_msgs.paths import CONFIG_PATH, DEFAULT_POLICIES, REPO_ROOT
from policy_export.evaluation.full_sim_backend import FullSimPart, full_sim_task
from policy_export.evaluation.model_files import ModelFiles, RunInputs, file_digest
from policy_export.evaluation.progress import ProgressLog
from policy_export.evaluation.protocols import (
    ABLATION_PREFIX,
    BACKENDS,
    LIMIT,
    POLICY_METHODS,
    VARIANT_FULL_SIM_PROTOCOLS,
    Plan,
    Protocol,
    flies_policy,
    is_variant,
    seed_of,
)
from policy_export.evaluation.records import EpisodeRecords
from policy_export.evaluation.world_model_backend import world_model_task
from policy_export.sweep import SweepPool, Task, run_tasks
from sim_bridge.metrics import summarise

EVAL_VERSION = 3  # bump when a change makes cached runs incomparable (2: the camera's tracker, tracked frames;
# 3: the world model's tracker)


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
        return cache / self.backend / self.protocol.slug / f"{self.method.replace(':', '-')}.npz"

    @property
    def flight(self) -> str:
        """What the job flies, whatever its method is called: jobs with the same flight give the same records."""
        return json.dumps({k: v for k, v in self.spec.items() if k != "method" or not flies_policy(v)}, sort_keys=True)


def planned_variants(plan: Plan, models: ModelFiles) -> list[str]:
    """The seeds' and ablations' policies among `models` that the plan evaluates: a method's seeds when the method is
    planned, kurl_plus's ablations when it is."""
    out = []
    for name in models.policies:
        seeded = seed_of(name)
        if seeded is not None:
            wanted = plan.seeds and seeded[0] in plan.methods
        else:
            wanted = name.startswith(ABLATION_PREFIX) and plan.ablations and "kurl_plus" in plan.methods
        if wanted:
            out.append(name)
    return out


def runs_on(backend: str, method: str, protocol: Protocol) -> bool:
    """Whether (backend, method, protocol) is a job: the distractor protocols are the full simulator's; the seeds and
    ablations fly every protocol in the world model and VARIANT_FULL_SIM_PROTOCOLS in the full simulator."""
    if protocol.distractors and backend != "full_sim":
        return False
    if is_variant(method) and backend == "full_sim":
        return protocol.name in VARIANT_FULL_SIM_PROTOCOLS
    return True


def make_jobs(plan: Plan, cfg: KurlConfig, models: ModelFiles) -> tuple[list[Job], list[str]]:
    """Every job of the plan (its methods, the limit, the seeds and ablations found), and a note per method that
    cannot run (no policy file) and per part of the plan a backend does not run."""
    notes, jobs = [], []
    config_digest = hashlib.sha256(repr(cfg).encode()).hexdigest()[:16]
    for method in plan.methods:
        if method in POLICY_METHODS and method not in models.policies:
            notes.append(f"{method}: no policy file ({DEFAULT_POLICIES[method].relative_to(REPO_ROOT)}); not evaluated")
    if "world_model" in plan.backends and any(p.distractors for p in plan.protocols):
        notes.append(
            "the protocols with other vehicles run in the full simulator only: the world model has no "
            "distractors to render or to lock onto"
        )
    methods = [m for m in plan.methods if m not in POLICY_METHODS or m in models.policies]
    methods += [LIMIT] * plan.limit + planned_variants(plan, models)
    for backend in plan.backends:
        for protocol in plan.protocols:
            for method in methods:
                if runs_on(backend, method, protocol):
                    jobs.append(_job(plan, cfg, models, backend, method, protocol, config_digest))
    return jobs, notes


def _job(plan: Plan, cfg: KurlConfig, models: ModelFiles, backend: str, method: str, protocol: Protocol,
         config_digest: str) -> Job:  # fmt: skip
    episodes = plan.episodes_for(backend, protocol)
    described = dataclasses.asdict(protocol)
    if not protocol.distractors:  # as before distractors existed, so that those cached runs stay valid
        del described["distractors"]
    spec = {
        "version": EVAL_VERSION,
        "backend": backend,
        "method": method,
        "protocol": described,
        "episodes": episodes,
        "seed": protocol.seed,
        "steps": cfg.time.episode_steps,
        "config": config_digest,
        "policy": file_digest(models.policies.get(method)),
    }
    if backend == "world_model":
        spec["srm"] = file_digest(models.srm)
        spec["detection"] = file_digest(models.detection)
        if flies_policy(method):
            spec["correction"] = file_digest(models.correction)
    return Job(backend, method, protocol, episodes, spec)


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


# seconds per episode of each job's run in the last full evaluation on two cores (the full simulator: three hil runs
# at a time), only to order the tasks; the world model's classical controllers run in the firmware's own loop
FULL_SIM_EPISODE_S = 3.4
WORLD_MODEL_EPISODE_S = {"kalman": 0.53, "pid": 0.13}
POLICY_EPISODE_S = 0.015


# the simulator alone (the limit) took 0.78 of a hil run's time per episode, and three other vehicles 1.3 times it
# (4 episodes, one run at a time on two cores: 1.38 s and 1.77 s per episode, 1.63 s and 2.30 s with the vehicles)
BOUND_COST_SHARE, DISTRACTORS_COST_FACTOR = 0.78, 1.3


def _cost_per_episode(job: Job) -> float:
    if job.backend == "full_sim":
        share = BOUND_COST_SHARE if job.method == LIMIT else 1.0
        return FULL_SIM_EPISODE_S * share * (DISTRACTORS_COST_FACTOR if job.protocol.distractors else 1.0)
    return WORLD_MODEL_EPISODE_S.get(job.method, POLICY_EPISODE_S)


def job_tasks(
    job: Job, inputs: RunInputs, hil_per_cpu: float = 1.5, episodes_per_task: int | None = None
) -> list[Task]:
    """The sweep tasks of one job: a world-model job is one batch; a full-simulator job is one hil run, or runs of at
    most `episodes_per_task` consecutive episodes (more tasks to spread over a cluster, each with its start-up)."""
    per = _cost_per_episode(job)
    if job.backend == "world_model":
        return [Task(job.label, world_model_task, (job.method, job.protocol, job.episodes, inputs), per * job.episodes)]
    size = episodes_per_task or job.episodes
    tasks = []
    for first in range(0, job.episodes, size):
        count = min(size, job.episodes - first)
        label = job.label if count == job.episodes else f"{job.label} episodes {first}-{first + count - 1}"
        tasks.append(Task(label, full_sim_task, (job.method, job.protocol, first, count, inputs), per * count,
                          cpus=1.0 / hil_per_cpu))  # fmt: skip
    return tasks


def store_full_sim_parts(job: Job, cache: Path, parts: list[FullSimPart]) -> EpisodeRecords:
    """The records of a full-simulator job from its tasks' parts, and their run folders' files under the cache."""
    parts = sorted(parts, key=lambda p: p.first_episode)
    run_dir = job.path(cache).with_suffix("")
    shutil.rmtree(run_dir, ignore_errors=True)  # a previous run's folders, perhaps split differently
    for part in parts:
        n = part.records.tracked.shape[0]
        folder = run_dir if len(parts) == 1 else run_dir / f"episodes-{part.first_episode}-{part.first_episode + n - 1}"
        folder.mkdir(parents=True, exist_ok=True)
        for name, data in part.files.items():
            (folder / name).write_bytes(data)
    records = EpisodeRecords.concatenate([p.records for p in parts])
    store(job, cache, records)
    return records


def run_jobs(
    jobs: list[Job],
    cache: Path,
    cfg_path: str | None,
    models: ModelFiles,
    pool: SweepPool | None = None,
    log: Callable[[str], None] = print,
    hil_per_cpu: float = 1.5,
    episodes_per_task: int | None = None,
) -> dict[Job, EpisodeRecords]:
    """Run what is not cached, both backends' jobs as one sweep on `pool` (default: the local process pool), the
    costliest first; each job is stored in the cache as it completes. Returns the records of every job."""
    results: dict[Job, EpisodeRecords] = {}
    todo = []
    for job in jobs:
        hit = cached(job, cache)
        if hit is not None:
            results[job] = hit
        else:
            todo.append(job)
    todo, twins = _twins(todo, results, cache)
    twin_note = f"; {sum(map(len, twins.values()))} more fly what one of them flies" if twins else ""
    log(
        f"eval: {len(jobs)} runs, {len(jobs) - len(todo) - sum(map(len, twins.values()))} cached, {len(todo)} to run "
        f"({sum(j.episodes for j in todo)} episodes){twin_note}"
    )
    if not todo:
        return results
    pool = pool or SweepPool.local()
    config = Path(cfg_path) if cfg_path else CONFIG_PATH
    owner: dict[str, Job] = {}
    tasks = []
    for job in todo:
        inputs = RunInputs.read(config, models, job.method, world_model=job.backend == "world_model")
        for task in job_tasks(job, inputs, hil_per_cpu, episodes_per_task):
            owner[task.label] = job
            tasks.append(task)
    parts: dict[Job, list[FullSimPart]] = {job: [] for job in todo if job.backend == "full_sim"}
    expected = Counter(owner.values())
    progress = ProgressLog(
        len(todo),
        {b: sum(j.episodes for j in todo if j.backend == b) for b in BACKENDS},
        {b: sum(t.cost for t in tasks if owner[t.label].backend == b) for b in BACKENDS},
    )
    log(f"eval: {len(tasks)} tasks on the {pool.describe()}")

    def on_result(task: Task, result: EpisodeRecords | FullSimPart) -> None:
        job = owner[task.label]
        if isinstance(result, FullSimPart):
            parts[job].append(result)
            if len(parts[job]) < expected[job]:
                return
            records = store_full_sim_parts(job, cache, parts.pop(job))
        else:
            records = result
            store(job, cache, records)
        results[job] = records
        for twin in twins.pop(job.flight, []):
            store(twin, cache, records)
            results[twin] = records
        progress.job(f"{job.label}: {job.episodes} episodes in {records.wall_s:.1f} s{headline(job, records)}",
                     job.backend, episodes=job.episodes if job.backend == "world_model" else 0)  # fmt: skip

    try:
        run_tasks(tasks, pool, on_result, lambda task, count: progress.episode(owner[task.label].backend, count))
    finally:
        progress.close()
    return results


def _twins(todo: list[Job], results: dict[Job, EpisodeRecords], cache: Path) -> tuple[list[Job], dict[str, list[Job]]]:
    """The jobs to run, one per flight, and per flight the other jobs to run that fly it (a seed's copy of a committed
    policy); a job whose flight is cached under another name takes its records (into `results` and the cache)."""
    have = {job.flight: records for job, records in results.items()}
    run: list[Job] = []
    twins: dict[str, list[Job]] = {}
    for job in todo:
        if job.flight in have:
            store(job, cache, have[job.flight])
            results[job] = have[job.flight]
        elif job.flight in twins:
            twins[job.flight].append(job)
        else:
            twins[job.flight] = []
            run.append(job)
    return run, {flight: jobs for flight, jobs in twins.items() if jobs}


def headline(job: Job, records: EpisodeRecords) -> str:
    """The figures of a finished job that its progress line shows."""
    s = summarise(records.metrics(job.protocol), records.cle_px[records.tracked])
    parts = [f"p {s['recognition_p_mean']:.3f}", f"lost {s['lost_frames_percent']:.1f} %"]
    if s["ro_percent"] is not None:
        parts.insert(0, f"Ro {s['ro_percent']:.2f} % (outFoV {s['outfov']})")
    return ": " + ", ".join(parts)
