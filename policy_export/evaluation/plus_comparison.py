"""KURL+ against Kalman-PID against the limit: per backend and scenario (every stability scenario, every loss
protocol), the figures of the three side by side and the paired Wilcoxon signed-rank test of KURL+ against Kalman-PID
on each (episodes paired by seed, as results.wilcoxon_tests pairs them). KURL+ adds residuals to Kalman-PID's command,
so the question is whether the residuals help, hurt, or leave it where it is, and how far both are from the bound."""

from __future__ import annotations

from typing import Any

from policy_export.evaluation.protocols import LIMIT, Protocol
from policy_export.evaluation.stats import LOWER_IS_BETTER, paired_wilcoxon

PLUS, BASELINE = "kurl_plus", "kalman"
PLUS_FIGURES = {
    "stability": ("recognition_p_mean", "lost_frames_percent", "pointing_error_deg_median", "cle_px_median"),
    "robustness": ("recognition_p_mean", "lost_frames_percent", "ro_percent", "pointing_error_deg_median",
                   "cle_px_median"),
}  # fmt: skip


def plus_comparison(runs: dict[str, Any], limit: dict[str, Any], protocols: list[Protocol]) -> dict[str, Any]:
    """backend → protocol → {"figures": figure → {kurl_plus, kalman, limit}, "wilcoxon": figure → the test, with
    `kurl_plus_better`}; a (backend, protocol) without both methods is left out, a missing limit is None."""
    out: dict[str, Any] = {}
    for backend, by_protocol in runs.items():
        for protocol in protocols:
            methods = by_protocol.get(protocol.name, {})
            if PLUS not in methods or BASELINE not in methods:
                continue
            plus, base = methods[PLUS], methods[BASELINE]
            bound = limit.get(backend, {}).get(protocol.name)
            assert plus["seeds"] == base["seeds"], "episodes must pair by seed"
            figures, tests = {}, {}
            for metric in PLUS_FIGURES[protocol.family]:
                figures[metric] = {PLUS: plus["summary"][metric], BASELINE: base["summary"][metric],
                                   LIMIT: bound["summary"][metric] if bound else None}  # fmt: skip
                w = paired_wilcoxon(plus["per_episode"][metric], base["per_episode"][metric], LOWER_IS_BETTER[metric])
                w["kurl_plus_better"] = w.pop("kurl_better")
                tests[metric] = w
            out.setdefault(backend, {})[protocol.name] = {"family": protocol.family, "figures": figures,
                                                         "wilcoxon": tests}  # fmt: skip
    return out
