"""The report's section on KURL+ against Kalman-PID against the limit (results.json's `kurl_plus` and KURL+'s target
checks): per backend a table of every scenario's figures side by side with the paired Wilcoxon test of KURL+ against
Kalman-PID, then each check with its numbers."""

from __future__ import annotations

from typing import Any

from policy_export.evaluation.targets import PLUS_BEATS_RO, PLUS_BEATS_SHORT, PLUS_NEAR_LIMIT, PLUS_NOT_WORSE, TARGETS
from policy_export.report import query
from policy_export.report.formatting import BACKEND_LABELS, LIMIT_LABEL, fmt, markdown_table, p_value_text, section

PLUS_COLUMNS = (  # figure, its column, its format
    ("recognition_p_mean", "mean p", ".3f"),
    ("lost_frames_percent", "lost frames (%)", ".1f"),
    ("ro_percent", "Ro (%)", ".2f"),
    ("pointing_error_deg_median", "pointing error (deg)", ".3f"),
    ("cle_px_median", "CLE (px)", ".1f"),
)
CHECK_TEXT = {
    PLUS_NOT_WORSE: "(a) significantly worse than Kalman-PID on no figure",
    PLUS_BEATS_SHORT: "(b) significantly better on mean p or lost frames where Kalman-PID's mean p is more than "
                      f"{100 * TARGETS['kalman_short_of_limit_relative']:g} % below the limit's",
    PLUS_BEATS_RO: "(b) significantly better on Ro on loss/long60",
    PLUS_NEAR_LIMIT: f"(c) mean p within {100 * TARGETS['plus_near_limit_relative']:g} % of the limit's in every "
                     "stability scenario",
}  # fmt: skip


def _cell(figures: dict[str, Any], test: dict[str, Any] | None, spec: str) -> str:
    values = " / ".join(fmt(figures[k], spec) for k in ("kurl_plus", "kalman", "limit"))
    if test is None or test["p_value"] is None:
        return values
    verdict = {True: "better", False: "worse", None: "tie"}[test["kurl_plus_better"]]
    text = f"p {p_value_text(test['p_value'])} {verdict}"
    significant = test["p_value"] < TARGETS["wilcoxon_p"] and test["kurl_plus_better"] is not None
    return f"{values}; {f'**{text}**' if significant else text}"


def plus_section(results: dict[str, Any]) -> list[str]:
    comparison = results.get("kurl_plus") or {}
    if not comparison:
        return []
    lines = section(
        "KURL+ against Kalman-PID against the limit",
        "KURL+ adds learned residuals to Kalman-PID's command. Each cell: KURL+ / Kalman-PID / "
        f"{LIMIT_LABEL}; then the two-sided Wilcoxon signed-rank p-value of KURL+ against Kalman-PID (episodes paired "
        "by seed; per episode its mean p, lost frames, Ro, median pointing error, median CLE) and whether KURL+ is "
        "better or worse, in bold where p < 0.05. The limit points at the true target and zooms fully; it is a "
        "bound, not a method, and is in no test.",
    )
    for backend in query.backends(results):
        by_protocol = comparison.get(backend)
        if not by_protocol:
            continue
        rows = []
        for name, block in by_protocol.items():
            figures, tests = block["figures"], block["wilcoxon"]
            rows.append([name, *(_cell(figures[k], tests.get(k), spec) if k in figures else "–"
                                 for k, _, spec in PLUS_COLUMNS)])  # fmt: skip
        lines += [f"**{BACKEND_LABELS[backend]}**", ""]
        lines += markdown_table(["scenario", *(column for _, column, _ in PLUS_COLUMNS)], rows)
    lines += plus_check_lines(results)
    return lines


def plus_check_lines(results: dict[str, Any]) -> list[str]:
    """Each of KURL+'s checks per backend: met in how many scenarios, and every one not met with its numbers."""
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for c in results["checks"]:
        if c["kind"] in CHECK_TEXT:
            groups.setdefault((c["kind"], c["backend"]), []).append(c)
    if not groups:
        return []
    lines = ["KURL+'s checks:", ""]
    for backend, by_protocol in results.get("kurl_plus", {}).items():
        short = [c["protocol"] for c in groups.get((PLUS_BEATS_SHORT, backend), [])]
        lines.append(f"* (b) applies in {len(short)} of {len(by_protocol)} scenarios in the "
                     f"{BACKEND_LABELS[backend].split(' (')[0]}: where Kalman-PID's mean p is more than "
                     f"{100 * TARGETS['kalman_short_of_limit_relative']:g} % below the limit's"
                     + (f" ({', '.join(short)})" if short else ""))  # fmt: skip
    for (kind, backend), group in groups.items():
        met = [c for c in group if c["met"] is True]
        judged = [c for c in group if c["met"] is not None]
        head = f"* {CHECK_TEXT[kind]}, {BACKEND_LABELS[backend].split(' (')[0]}: "
        head += "**pass**" if len(met) == len(judged) and judged else "**fail**" if judged else "not judged"
        head += f", met in {len(met)} of {len(judged)} scenarios"
        if kind == PLUS_NEAR_LIMIT and judged:
            head += f" (largest shortfall {max(c['value'] for c in judged):.2f} %)"
        failed = [c for c in group if c["met"] is False]
        unjudged = [c for c in group if c["met"] is None]
        if failed:
            head += ". Not met: " + "; ".join(f"{c['protocol']}: {_value(c)} ({c['note']})" for c in failed)
        if unjudged:
            head += ". Not judged: " + "; ".join(f"{c['protocol']} ({c['note']})" for c in unjudged)
        lines.append(head)
    return [*lines, ""]


def _value(c: dict[str, Any]) -> str:
    if c["value"] is None:
        return "–"
    return f"{c['value']:.2f} % below" if c["kind"] == PLUS_NEAR_LIMIT else f"p = {p_value_text(c['value'])}"
