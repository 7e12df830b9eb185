"""One evaluation from plan to report: snapshot the models, run (or reuse) every job, the training-speed
experiment, results.json, seeds.json and the report."""

from __future__ import annotations

import json
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from kurl_msgs.config import load_config
from kurl_msgs.paths import REPO_ROOT
from kurl_msgs.provenance import machine_description, source_revision
from policy_export.evaluation.jobs import make_jobs, run_jobs
from policy_export.evaluation.model_files import ModelFiles, file_digest, policy_digest
from policy_export.evaluation.protocols import Plan
from policy_export.evaluation.results import build_results, dumps_compact
from policy_export.evaluation.training_speed import run_training_speed
from policy_export.sweep import SweepPool


def run_evaluation(
    plan: Plan,
    originals: ModelFiles,
    cache: Path,
    out: Path,
    config_path: str | None = None,
    pool: SweepPool | None = None,
    hil_per_cpu: float = 1.5,
    episodes_per_task: int | None = None,
    report: bool = True,
    command: str = "",
) -> Path:
    """Run `plan` with the files of `originals` (snapshotted under the cache, see ModelFiles.snapshot) on `pool`
    (default: the local process pool), caching every finished job in `cache`; writes `out`/results.json (and the
    report) and returns its path. The training-speed experiment always runs here: it measures this machine."""
    pool = pool or SweepPool.local()
    cfg = load_config(config_path)
    models = originals.snapshot(cache / "models")
    jobs, notes = make_jobs(plan, cfg, models)
    if models.srm is None:
        notes.append("no models/srm.npz: p in the world model is 0 (run `just train`)")
    if models.correction is None:
        notes.append("no models/correction.npz: the policies' world model uses the interior function alone")
    if models.detection is None:
        notes.append(
            "no models/detection.npz: the world model's tracker reports the target whenever it is in the "
            "image (run `just train`)"
        )
    for note in notes:
        print(f"eval: {note}")
    t0 = time.perf_counter()
    records = run_jobs(jobs, cache, config_path, models, pool, hil_per_cpu=hil_per_cpu,
                       episodes_per_task=episodes_per_task)  # fmt: skip
    training = None
    if plan.train_budget_s > 0:
        training = run_training_speed(plan.train_budget_s, cache, config_path, models)
    meta = {
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
        "command": command,
        "wall_s_this_run": round(time.perf_counter() - t0, 1),
        "machine": machine_description(),
        "revision": source_revision(short=True),
        "models": _model_meta(originals, models),
        "srm": file_digest(models.srm),
        "correction": file_digest(models.correction),
        "detection": file_digest(models.detection),
        "workers": f"{pool.describe()}, {hil_per_cpu:g} hil runs per CPU",
    }
    selection = json.loads(originals.selection.read_text()) if originals.selection is not None else None
    results = build_results(plan, jobs, records, notes, training, meta, selection)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "results.json"
    path.write_text(dumps_compact(results) + "\n")
    print(f"eval: wrote {path}")
    (out / "seeds.json").write_text(dumps_compact(results["seeds"]) + "\n")
    print(f"eval: wrote {out / 'seeds.json'}")
    if report:
        from policy_export.report.document import write_report

        print(f"eval: wrote {write_report(results, out)}")
    return path


def _model_meta(originals: ModelFiles, snapshot: ModelFiles) -> dict[str, Any]:
    """Each policy's given path (relative to the repository where it lies in it), the digest of the file every run
    flew and of its policy (graph and weights, without the metadata)."""
    return {
        name: {
            "path": str(path.relative_to(REPO_ROOT)) if path.is_relative_to(REPO_ROOT) else str(path),
            "sha256_16": file_digest(snapshot.policies[name]),
            "policy_sha256_16": policy_digest(snapshot.policies[name]),
        }
        for name, path in originals.policies.items()
    }
