"""The tracking figures of the last full `just eval` (reports/results.json): every target check of the evaluation
(policy_export.evaluation.targets), and how the classical baselines and KURL compare on the signal-loss protocols.

These take longer to measure than a benchmark should, so they are read from the artefact that measured them."""

from __future__ import annotations

import json
from typing import Any

from benchmarks.table import Row
from kurl_msgs.paths import REPORTS_DIR
from policy_export.evaluation.results import PAPER_FIGURES, PAPER_TABLE1
from policy_export.evaluation.targets import target_checks, value_unit
from sim_bridge.metrics import RECOGNISED_P, first_step_reaching

EVAL_RESULTS = REPORTS_DIR / "results.json"
BACKEND_NAMES = {"full_sim": "full simulator", "world_model": "world model"}
# KURL's quality bar in the full simulator, by the paper's figures (Ro 2.51 %, mean p nearly 1 within ~40 steps)
QUALITY_BAR_RO_PERCENT = 2.5
QUALITY_BAR_P_STEP = 60


def bench_tracking() -> list[Row]:
    if not EVAL_RESULTS.exists():
        return [Row("tracking (just eval)", "tracking targets", None, "", note="no reports/results.json: `just eval`")]
    results = json.loads(EVAL_RESULTS.read_text())
    source = (
        f"reports/results.json of {results['meta']['created'][:10]}{' (quick)' if results['plan']['quick'] else ''}"
    )
    checks = target_checks(results)
    rows = comparison_rows(results, source)
    for backend in (*BACKEND_NAMES, None):
        rows += check_rows([c for c in checks if c["backend"] == backend], source)
    return rows


def _summary(results: dict[str, Any], protocol: str, method: str) -> dict[str, Any] | None:
    run = results["runs"].get("full_sim", {}).get(protocol, {}).get(method)
    return None if run is None else run["summary"]


def comparison_rows(results: dict[str, Any], source: str) -> list[Row]:
    """In the full simulator: Kalman-PID below PID's Ro, and KURL at its quality bar and below Kalman-PID."""
    section = "tracking (just eval, full simulator)"
    rows = []
    for protocol, extension in (("loss/paper", ""), ("loss/long60", " (extension)")):
        kalman, pid = _summary(results, protocol, "kalman"), _summary(results, protocol, "pid")
        if kalman and pid:
            rows.append(Row(section, f"{protocol} Ro{extension}: kalman, below pid's", kalman["ro_percent"], "%",
                            f"< pid {pid['ro_percent']:.2f}", source, passed=kalman["ro_percent"] < pid["ro_percent"]))  # fmt: skip
    kurl, kalman = _summary(results, "loss/paper", "kurl"), _summary(results, "loss/paper", "kalman")
    if kurl:
        rows.append(Row(section, "loss/paper Ro: KURL, quality bar", kurl["ro_percent"], "%",
                        f"<= {QUALITY_BAR_RO_PERCENT}", f"the paper's KURL: {PAPER_TABLE1['KURL']['total']:.2f} %"))  # fmt: skip
        if kalman:
            rows.append(Row(section, "loss/paper Ro: KURL below kalman, quality bar", kurl["ro_percent"], "%",
                            f"< kalman {kalman['ro_percent']:.2f}", passed=kurl["ro_percent"] < kalman["ro_percent"]))  # fmt: skip
    normal = results["runs"].get("full_sim", {}).get("stability/random/none", {}).get("kurl")
    if normal:
        first = first_step_reaching(normal["p_by_step"])
        rows.append(Row(section, f"normal scenario: first step mean p >= {RECOGNISED_P}, KURL, quality bar", first,
                        "step", f"<= {QUALITY_BAR_P_STEP}",
                        f"the paper: ~{PAPER_FIGURES['steps_to_p_1']}" if first is not None else "never reached"))  # fmt: skip
    return rows


def check_rows(checks: list[dict[str, Any]], source: str) -> list[Row]:
    """One row per kind of check: its value where it is a single check, else how many protocols meet it."""
    groups: dict[str, list[dict[str, Any]]] = {}
    for c in checks:
        groups.setdefault(c["kind"], []).append(c)
    rows = []
    for kind, group in groups.items():
        backend = group[0]["backend"]
        section = f"tracking (just eval, {BACKEND_NAMES[backend]})" if backend else "tracking (just eval)"
        if len(group) == 1:
            c = group[0]
            rows.append(Row(section, f"{kind}, {c['protocol']}", c["value"], value_unit(c), c["target"],
                            c["note"] or source, passed=c["met"]))  # fmt: skip
        else:
            met = sum(c["met"] is True for c in group)
            rows.append(Row(section, f"{kind} ({group[0]['target']})", met, "protocols", f"all {len(group)}", source,
                            passed=met == len(group)))  # fmt: skip
    return rows
