"""The report's findings: the headline, where KURL loses and wins against the targets and the other methods, every
target check, and why the paper's PID collapse does not happen here. The limit (the truth-fed bound) is a column of
the headline, never a method that wins or loses; KURL+'s own checks are its section's (plus_tables.py)."""

from __future__ import annotations

from typing import Any

from policy_export.evaluation.targets import PLUS_KIND
from policy_export.report import query
from policy_export.report.formatting import METHOD_LABELS, WILCOXON_NAMES, fmt, markdown_table, short_backend
from sim_bridge.metrics import RECOGNISED_P, first_step_reaching


def _wilcoxon_tally(results: dict[str, Any]) -> dict[tuple[str, str, str], list[int]]:
    """(backend, other method, metric) → [protocols where KURL is significantly worse, better, neither]."""
    tally: dict[tuple[str, str, str], list[int]] = {}
    for backend, by_protocol in results["wilcoxon"].items():
        for by_other in by_protocol.values():
            for other, by_metric in by_other.items():
                for metric, w in by_metric.items():
                    counts = tally.setdefault((backend, other, metric), [0, 0, 0])
                    significant = w["p_value"] is not None and w["p_value"] < 0.05 and w["kurl_better"] is not None
                    counts[0 if significant and not w["kurl_better"] else 1 if significant else 2] += 1
    return tally


def _tally_lines(results: dict[str, Any], worse: bool) -> list[str]:
    """A bullet per (backend, other method, metric) where KURL is significantly worse (or better), most first."""
    column = 0 if worse else 1
    tally = sorted(
        ((k, v) for k, v in _wilcoxon_tally(results).items() if v[column] > 0), key=lambda kv: -kv[1][column]
    )
    lines = []
    for (backend, other, metric), (w, b, n) in tally:
        head = f"* {short_backend(backend)}: {'worse' if worse else 'better'} than {METHOD_LABELS[other]} on "
        tail = f" (better in {b})" if worse else ""
        lines.append(f"{head}{WILCOXON_NAMES[metric]} in {w if worse else b} of {w + b + n} protocols{tail}")
    return lines


def _failed_group(kind: str, where: str, group: list[dict[str, Any]]) -> str:
    """One bullet for the checks of one kind that failed; long lists are counted, not enumerated."""
    failed = [c for c in group if c["met"] is False]
    if len(group) == 1:
        c = failed[0]
        return f"* {kind}{where}, {c['protocol']}: {_check_value(c)} (target {c['target']}){'; ' + c['note'] if c['note'] else ''}"
    head = f"* {kind}{where} (target {group[0]['target']}): not met in {len(failed)} of {len(group)} protocols"
    if len(failed) <= 4 or "kurl_better" not in failed[0]:
        return head + ". " + "; ".join(f"{c['protocol']}: {_check_value(c)}" + (f" ({c['note']})" if c["note"] else "")
                                       for c in failed)  # fmt: skip
    worse = [c for c in failed if c["kurl_better"] is False and c["value"] is not None and c["value"] < 0.05]
    rest = [c for c in failed if c not in worse]
    text = head
    if worse:
        text += f": KURL significantly worse in {len(worse)} (p ≤ {max(c['value'] for c in worse):.2g})"
    if rest:
        text += (
            ("," if worse else ":")
            + " no significant difference in "
            + ", ".join(f"{c['protocol']} (p = {_check_value(c)})" for c in rest)
        )
    return text


def _kurl_checks(results: dict[str, Any]) -> list[dict[str, Any]]:
    """The target checks of KURL (KURL+'s are its own section's)."""
    return [c for c in results["checks"] if not c["kind"].startswith(PLUS_KIND)]


def _check_groups(checks: list[dict[str, Any]]) -> dict[tuple[str, str | None], list[dict[str, Any]]]:
    """The target checks by (kind, backend), in their order."""
    groups: dict[tuple[str, str | None], list[dict[str, Any]]] = {}
    for c in checks:
        groups.setdefault((c["kind"], c["backend"]), []).append(c)
    return groups


def _where(backend: str | None) -> str:
    return f" ({short_backend(backend)})" if backend else ""


def losses_section(results: dict[str, Any]) -> list[str]:
    """Where KURL loses: every target missed, every significant Wilcoxon result against it, counted."""
    lines = ["## Where KURL loses", ""]
    checks = _kurl_checks(results)
    missed = [c for c in checks if c["met"] is False]
    if missed:
        lines += ["Targets that are **not met**:", ""]
        for (kind, backend), group in _check_groups(checks).items():
            if any(c["met"] is False for c in group):
                lines.append(_failed_group(kind, _where(backend), group))
        lines.append("")
    worse = _tally_lines(results, worse=True)
    if worse:
        lines += ["Significantly worse than another method (Wilcoxon p < 0.05), in how many protocols:", ""]
        lines += [*worse, ""]
    if not missed and not worse:
        lines += ["Nowhere in these experiments: every target is met and no method is significantly better.", ""]
    return lines


def wins_section(results: dict[str, Any]) -> list[str]:
    """Where KURL wins: every target met, every significant Wilcoxon result for it, counted."""
    checks = _kurl_checks(results)
    met = [c for c in checks if c["met"] is True]
    better = _tally_lines(results, worse=False)
    lines = ["## Where KURL wins", ""]
    if met:
        lines += ["Targets met:", ""]
        for (kind, backend), group in _check_groups(checks).items():
            ok = [c for c in group if c["met"] is True]
            where = _where(backend)
            if len(group) == 1 and ok:
                lines.append(f"* {kind}{where}, {ok[0]['protocol']}: {_check_value(ok[0])} (target {ok[0]['target']})")
            elif ok:
                values = [c["value"] for c in ok if isinstance(c["value"], (int, float))]
                worst = f", largest {max(values):.3g}" if values else ""
                lines.append(f"* {kind}{where}: met in {len(ok)} of {len(group)} protocols{worst}")
        lines.append("")
    if better:
        lines += [*better, ""]
    if not met and not better:
        lines += ["Nowhere: no target is met and no method is significantly worse than KURL.", ""]
    return lines


def checks_section(results: dict[str, Any]) -> list[str]:
    """Every target check, one row each."""
    checks = results["checks"]
    if not checks:
        return []
    met = {True: "yes", False: "**no**", None: "–"}
    rows = [[_check_name(c), _check_value(c), c["target"], met[c["met"]], c["note"]] for c in checks]
    return ["## Every target check", "", *markdown_table(["check", "value", "target", "met", "note"], rows)]


def _check_value(c: dict[str, Any]) -> str:
    return fmt(c["value"], ".4g") if isinstance(c["value"], (int, float)) else "–"


def _check_name(c: dict[str, Any]) -> str:
    where = f", {short_backend(c['backend'])}" if c["backend"] else ""
    return f"{c['kind']}, {c['protocol']}{where}"


def paper_pid_note(results: dict[str, Any]) -> list[str]:
    """Why the paper's PID collapse does not happen here, when it does not."""
    figures = []
    for backend in query.backends(results):
        ro = query.summary(results, backend, "loss/paper", "pid", "ro_percent")
        if ro is not None:
            figures.append((backend, ro, query.summary(results, backend, "loss/long60", "pid", "ro_percent")))
    if not figures or any(ro >= 10 for _, ro, _ in figures):
        return []
    paper = ", ".join(f"{fmt(ro, '.2f', ' %')} in the {short_backend(b)}" for b, ro, _ in figures)
    text = (
        f"**The paper's PID collapse (Ro {results['paper']['table1']['PID']['total']:.2f} %) does not happen here**: "
        f"pid (fixed 50x) has Ro {paper} on the "
        "paper's protocol. The line of sight from the orbit turns ~1.75°/s, so during the 2 s loss a frozen camera "
        "drifts ~3.5°, well inside the ±10° view at 50x: the target is still in the image when the signal returns "
        "and PID re-centres it."
    )
    long = [(b, r) for b, _, r in figures if r is not None]
    if long:
        text += (
            " A 6 s loss drifts ~10°, the edge of the view: there pid has Ro "
            + ", ".join(f"{fmt(r, '.1f', ' %')} in the {short_backend(b)}" for b, r in long)
            + " (loss/long60, our extension)."
        )
    return [text, ""]


def _headline_row(
    results: dict[str, Any], backend: str, name: str, protocol: str, key: str, spec: str, paper: str, unit: str = ""
) -> list[str]:
    return [
        name,
        short_backend(backend),
        *(fmt(query.summary(results, backend, protocol, m, key), spec, unit) for m in query.rows(results)),
        paper,
    ]


def headline_section(results: dict[str, Any]) -> list[str]:
    methods = query.rows(results)
    paper = results["paper"]
    kurl = paper["table1"]["KURL"]
    outfov_episodes = f"{kurl['outfov'][1]} of {kurl['infov'][1] + kurl['outfov'][1]}"
    normal = "stability/random/none"
    rows = []
    for b in query.backends(results):
        rows += [
            _headline_row(results, b, "Ro total, loss/paper", "loss/paper", "ro_percent", ".2f",
                          f"{kurl['total']:.2f} %", " %"),
            _headline_row(results, b, "Ro outFoV, loss/paper", "loss/paper", "ro_outfov_percent", ".2f",
                          f"{kurl['outfov'][0]:.2f} %", " %"),
            _headline_row(results, b, "outFoV episodes, loss/paper", "loss/paper", "outfov", "d", outfov_episodes),
        ]  # fmt: skip
        if any(p["name"] == "loss/long60" for p in results["protocols"]):
            rows.append(
                _headline_row(results, b, "Ro total, loss/long60 (ext.)", "loss/long60", "ro_percent", ".2f", "–", " %")
            )
        rows.append(_headline_row(results, b, "mean p, normal", normal, "recognition_p_mean", ".3f", "→ ~1"))
        reach = [first_step_reaching((query.run(results, b, normal, m) or {}).get("p_by_step")) for m in methods]
        rows.append([f"first step mean p ≥ {RECOGNISED_P}, normal", short_backend(b), *(fmt(r, "d") for r in reach),
                     f"~{paper['steps_to_p_1']}"])  # fmt: skip
        rows.append(
            _headline_row(results, b, "pointing error, normal (deg)", normal, "pointing_error_deg_median", ".3f", "–")
        )
    return [
        "## Headline",
        "",
        *markdown_table(["figure", "backend", *(METHOD_LABELS[m] for m in methods), "paper (KURL)"], rows),
    ]
