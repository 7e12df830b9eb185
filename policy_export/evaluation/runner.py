"""One evaluation from plan to report: snapshot the models, run (or reuse) every job, the training-speed
experiment, results.json and the report."""

from __future__ import annotations

import os
import platform
import subprocess
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from kurl_msgs.config import load_config
from kurl_msgs.paths import REPO_ROOT
from policy_export.evaluation.jobs import make_jobs, run_jobs
from policy_export.evaluation.model_files import ModelFiles, file_digest
from policy_export.evaluation.protocols import Plan
from policy_export.evaluation.results import build_results, dumps_compact
from policy_export.evaluation.training_speed import run_training_speed


def run_evaluation(
    plan: Plan,
    originals: ModelFiles,
    cache: Path,
    out: Path,
    config_path: str | None = None,
    workers: int = 2,
    hil_workers: int = 3,
    report: bool = True,
    command: str = "",
) -> Path:
    """Run `plan` with the files of `originals` (snapshotted under the cache, see ModelFiles.snapshot), caching
    every finished job in `cache`; writes `out`/results.json (and the report) and returns its path."""
    cfg = load_config(config_path)
    models = originals.snapshot(cache / "models")
    jobs, notes = make_jobs(plan, cfg, models)
    if models.srm is None:
        notes.append("no models/srm.npz: p in the world model is 0 (run `just train`)")
    if models.correction is None:
        notes.append("no models/correction.npz: the policies' world model uses the interior function alone")
    for note in notes:
        print(f"eval: {note}")
    t0 = time.perf_counter()
    records = run_jobs(jobs, cache, config_path, models, max(1, workers), hil_workers=max(1, hil_workers))
    training = None
    if plan.train_budget_s > 0:
        training = run_training_speed(plan.train_budget_s, cache, config_path, models)
    meta = {
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
        "command": command,
        "wall_s_this_run": round(time.perf_counter() - t0, 1),
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "python": platform.python_version()},
        "revision": _revision(),
        "models": _model_meta(originals, models),
        "srm": file_digest(models.srm),
        "correction": file_digest(models.correction),
        "workers": {"world_model": workers, "full_sim": hil_workers},
    }
    results = build_results(plan, jobs, records, notes, training, meta)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "results.json"
    path.write_text(dumps_compact(results) + "\n")
    print(f"eval: wrote {path}")
    if report:
        from policy_export.report.document import write_report

        print(f"eval: wrote {write_report(results, out)}")
    return path


def _model_meta(originals: ModelFiles, snapshot: ModelFiles) -> dict[str, Any]:
    """Each policy's given path (relative to the repository where it lies in it) and the digest every run flew."""
    return {
        name: {
            "path": str(path.relative_to(REPO_ROOT)) if path.is_relative_to(REPO_ROOT) else str(path),
            "sha256_16": file_digest(snapshot.policies[name]),
        }
        for name, path in originals.policies.items()
    }


def _revision() -> str:
    try:
        return subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=REPO_ROOT, capture_output=True, text=True, check=True
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
