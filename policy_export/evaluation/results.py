"""results.json: every figure of the report, built from the runs' records, and written compactly.

`runs` holds the plan's methods, `limit` the truth-fed bound's runs (the same figures, never a method: no Wilcoxon
test, check or finding takes it as one), `variants` the training seeds' and ablations' headline figures; `kurl_plus`
compares KURL+ with Kalman-PID and the limit (plus_comparison.py), `seeds` the figures over training seeds
(seed_spread.py).
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
from typing import Any

import numpy as np

from kurl_msgs.provenance import source_revision
from policy_export.evaluation.jobs import Job
from policy_export.evaluation.plus_comparison import plus_comparison
from policy_export.evaluation.protocols import LIMIT, Plan, Protocol, is_variant
from policy_export.evaluation.records import EpisodeRecords
from policy_export.evaluation.seed_spread import seed_spread
from policy_export.evaluation.stats import LOWER_IS_BETTER, box_stats, paired_wilcoxon, sim_to_sim_gap
from policy_export.evaluation.targets import GAP_JUDGED, PERCENT_OF_FRAMES, TARGETS, target_checks
from sim_bridge.metrics import first_step_reaching, summarise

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
PAPER_FIGURES = {"p_start": 0.124, "steps_to_p_1": 40}  # the paper's Fig. 7: p at 50x, steps until it is nearly 1
PER_EPISODE = ("cle_px_median", "pointing_error_deg_median", "lost_frames_percent", "ro_percent", "infov",
               "zoom_at_loss", "recognition_p_mean", "zoom_mean")  # fmt: skip


def summarise_records(records: EpisodeRecords, protocol: Protocol) -> dict[str, Any]:
    """Everything the report needs of one (backend, method, protocol), JSON-ready."""
    episodes = records.metrics(protocol)
    summary = summarise(episodes, records.cle_px[records.tracked])
    per_episode = {k: [_round(getattr(e, k)) for e in episodes] for k in PER_EPISODE}
    out: dict[str, Any] = {
        "summary": summary,
        "seeds": records.seeds.astype(int).tolist(),
        "per_episode": per_episode,
        "cle_px_box": box_stats(records.cle_px[records.tracked]),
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


def variant_figures(records: EpisodeRecords, protocol: Protocol) -> dict[str, Any]:
    """What the seeds' and ablations' tables need of one of their runs: its summary and the first step at which its
    mean p reaches RECOGNISED_P."""
    episodes = records.metrics(protocol)
    return {
        "summary": summarise(episodes, records.cle_px[records.tracked]),
        "first_step_p": first_step_reaching(np.nanmean(records.recognition_p, axis=0)),
        "wall_s": records.wall_s,
    }


def build_results(
    plan: Plan,
    jobs: list[Job],
    records: dict[Job, EpisodeRecords],
    notes: list[str],
    training: dict[str, Any] | None,
    meta: dict[str, Any],
    selection: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """results.json: every figure of the report. `selection`: models/seeds/selection.json, where there is one."""
    runs: dict[str, dict[str, dict[str, Any]]] = {}
    limit: dict[str, dict[str, Any]] = {}
    variants: dict[str, dict[str, dict[str, Any]]] = {}
    for job in jobs:
        if job not in records:
            continue
        if job.method == LIMIT:
            limit.setdefault(job.backend, {})[job.protocol.name] = summarise_records(records[job], job.protocol)
        elif is_variant(job.method):
            by_protocol = variants.setdefault(job.backend, {}).setdefault(job.protocol.name, {})
            by_protocol[job.method] = variant_figures(records[job], job.protocol)
        else:
            runs.setdefault(job.backend, {}).setdefault(job.protocol.name, {})[job.method] = summarise_records(
                records[job], job.protocol
            )
    protocols = [p for p in plan.protocols if any(p.name in runs.get(b, {}) or p.name in limit.get(b, {})
                                                  for b in plan.backends)]  # fmt: skip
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
        "limit": limit,
        "variants": variants,
        **statistics_of_runs(runs, limit, protocols),
        "seeds": seed_spread(
            variants,
            plan,
            selection,
            {name: m.get("policy_sha256_16", m["sha256_16"]) for name, m in meta.get("models", {}).items()},
        ),
        "training_speed": training,
        "paper": {"table1": PAPER_TABLE1, **PAPER_FIGURES},
        "targets": TARGETS,
    }
    results["checks"] = target_checks(results)
    return results


def statistics_of_runs(runs: dict[str, Any], limit: dict[str, Any], protocols: list[Protocol]) -> dict[str, Any]:
    """What results.json derives from the methods' and the limit's runs: the Wilcoxon tests, the sim-to-sim gap and
    KURL+ against Kalman-PID and the limit (the target checks then read these)."""
    return {"wilcoxon": wilcoxon_tests(runs, protocols), "gap": sim_to_sim_gaps(runs, protocols),
            "kurl_plus": plus_comparison(runs, limit, protocols)}  # fmt: skip


def rederive_statistics(results: dict[str, Any]) -> dict[str, Any]:
    """`results` with its statistics (statistics_of_runs and the target checks) worked out again by this code from its
    runs: for a change to how they are computed, without flying the runs again. The runs, the limit, the variants and
    what is derived from the variants (seeds) are kept as they are."""
    fields = {f.name for f in dataclasses.fields(Protocol)}
    protocols = [Protocol(**{k: v for k, v in p.items() if k in fields}) for p in results["protocols"]]
    out = results | statistics_of_runs(results["runs"], results.get("limit", {}), protocols) | {"targets": TARGETS}
    out["checks"] = target_checks(out)
    revision = source_revision(short=True, dirty_paths=("policy_export",))  # the code that worked them out
    out["meta"] = results["meta"] | {"statistics_rederived": {"revision": revision}}
    return out


def wilcoxon_tests(runs: dict[str, Any], protocols: list[Protocol]) -> dict[str, Any]:
    """backend → protocol → other method → metric → KURL against the other method, episodes paired by seed."""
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
    return wilcoxon


def sim_to_sim_gaps(runs: dict[str, Any], protocols: list[Protocol]) -> dict[str, Any]:
    """protocol → method → metric → the gap between the world model and the full simulator (judged: Ro, lost frames,
    mean p: GAP_JUDGED)."""
    gap: dict[str, Any] = {}
    if not {"world_model", "full_sim"} <= set(runs):
        return gap
    for protocol in protocols:
        wm, fs = runs["world_model"].get(protocol.name, {}), runs["full_sim"].get(protocol.name, {})
        for method in set(wm) & set(fs):
            metrics = ["recognition_p_mean", "cle_px_median", "pointing_error_deg_median", "lost_frames_percent"]
            if protocol.family == "robustness":
                metrics = ["ro_percent", *metrics]
            for metric in metrics:
                floor = TARGETS["gap_ro_floor_pp"] if metric in PERCENT_OF_FRAMES else 0.0
                g = sim_to_sim_gap(wm[method]["summary"][metric], fs[method]["summary"][metric], floor)
                judged = metric in GAP_JUDGED and g["rel"] is not None
                g["met"] = g["rel"] <= TARGETS["gap_relative"] if judged else None
                gap.setdefault(protocol.name, {}).setdefault(method, {})[metric] = g
    return gap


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
