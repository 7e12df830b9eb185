"""The evaluation's targets and their checks against a results.json: KURL's Ro on the paper's protocol, KURL
against Kalman-PID (Wilcoxon, paired by seed), the sim-to-sim gap of KURL's Ro, lost frames and mean p, and KURL+
against Kalman-PID and the limit (results.json's `kurl_plus`): never significantly worse on any figure, significantly
better where Kalman-PID is short of the limit (and on Ro on loss/long60), its mean p near the limit's."""

from __future__ import annotations

from typing import Any

WILCOXON_KIND = "KURL beats kalman on"  # + the metric
GAP_KIND = "sim-to-sim gap of KURL's"  # + the metric
GAP_JUDGED = ("ro_percent", "lost_frames_percent", "recognition_p_mean")  # the world model must match the simulator
PERCENT_OF_FRAMES = ("ro_percent", "lost_frames_percent")  # their gap relative to at least gap_ro_floor_pp
TARGETS = {
    "ro_total_percent": 1.0,
    "ro_outfov_percent": 1.5,
    "wilcoxon_p": 0.05,
    "gap_relative": 0.10,
    "gap_ro_floor_pp": 1.0,
    "kalman_short_of_limit_relative": 0.01,  # Kalman-PID's mean p this far below the limit's: KURL+ must beat it
    "plus_near_limit_relative": 0.005,  # KURL+'s mean p at most this far below the limit's, every stability scenario
}
PLUS_KIND = "KURL+"  # the start of every KURL+ check's kind
PLUS_NOT_WORSE = f"{PLUS_KIND} not significantly worse than kalman"
PLUS_BEATS_SHORT = f"{PLUS_KIND} beats kalman where kalman's mean p is short of the limit's"
PLUS_BEATS_RO = f"{PLUS_KIND} beats kalman on ro_percent"
PLUS_NEAR_LIMIT = f"{PLUS_KIND}'s mean p near the limit's"


def target_checks(results: dict[str, Any]) -> list[dict[str, Any]]:
    """Every target, each with the measured value and whether it is met (None: cannot be judged).

    Every check has a `kind` (what is checked, the same for every protocol and backend) so that the report can count
    them, and its `backend`, `protocol` and `metric`."""
    checks: list[dict[str, Any]] = []
    for backend, by_protocol in results["runs"].items():
        kurl = by_protocol.get("loss/paper", {}).get("kurl")
        if kurl is not None:
            checks += _ro_checks(backend, kurl["summary"])
        checks += _wilcoxon_checks(backend, results["wilcoxon"].get(backend, {}))
    checks += _gap_checks(results["gap"])
    checks += plus_checks(results.get("kurl_plus", {}))
    return checks


def value_unit(check: dict[str, Any]) -> str:
    """What a check's `value` is: a percentage (Ro, KURL+'s mean p below the limit's), a p-value (Wilcoxon) or a
    relative gap."""
    if check["kind"].startswith(WILCOXON_KIND) or check["kind"] in (PLUS_NOT_WORSE, PLUS_BEATS_SHORT, PLUS_BEATS_RO):
        return "p"
    if check["kind"].startswith(GAP_KIND):
        return "rel."
    return "%"


def _check(kind: str, backend: str | None, protocol: str, metric: str, value: float | None, target: str,
           met: bool | None, note: str = "") -> dict[str, Any]:  # fmt: skip
    return {"kind": kind, "backend": backend, "protocol": protocol, "metric": metric, "value": value,
            "target": target, "met": met, "note": note}  # fmt: skip


def _ro_checks(backend: str, s: dict[str, Any]) -> list[dict[str, Any]]:
    """KURL's Ro on the paper's protocol, in total and over its outFoV episodes."""
    outfov = s["ro_outfov_percent"]
    return [
        _check("KURL's Ro total", backend, "loss/paper", "ro_percent", s["ro_percent"],
               f"<= {TARGETS['ro_total_percent']} %", s["ro_percent"] <= TARGETS["ro_total_percent"]),
        _check("KURL's outFoV Ro", backend, "loss/paper", "ro_outfov_percent", outfov,
               f"<= {TARGETS['ro_outfov_percent']} %",
               None if outfov is None else outfov <= TARGETS["ro_outfov_percent"],
               "no outFoV episode" if outfov is None else f"{s['outfov']} outFoV episodes"),
    ]  # fmt: skip


def _wilcoxon_checks(backend: str, by_protocol: dict[str, Any]) -> list[dict[str, Any]]:
    """KURL better than kalman, significantly: on Ro and mean p in the loss protocols, on mean p everywhere."""
    checks = []
    for protocol, by_method in by_protocol.items():
        metrics = ("ro_percent", "recognition_p_mean") if protocol.startswith("loss/") else ("recognition_p_mean",)
        for metric in metrics:
            w = by_method.get("kalman", {}).get(metric)
            if w is None:
                continue
            met = bool(w["kurl_better"]) and w["p_value"] is not None and w["p_value"] < TARGETS["wilcoxon_p"]
            note = f"mean difference {w['mean_diff']:+.4g} over {w['n']} pairs" if w["n"] else "no pairs"
            check = _check(f"{WILCOXON_KIND} {metric}", backend, protocol, metric, w["p_value"],
                           "better, Wilcoxon p < 0.05", met, note)  # fmt: skip
            checks.append(check | {"kurl_better": w["kurl_better"]})
    return checks


def _gap_checks(gap: dict[str, Any]) -> list[dict[str, Any]]:
    """The sim-to-sim gap of KURL's Ro, lost frames and mean p, per protocol."""
    checks = []
    for protocol, by_method in gap.items():
        for metric in GAP_JUDGED:
            g = by_method.get("kurl", {}).get(metric)
            if g is not None:
                checks.append(_check(f"{GAP_KIND} {metric}", None, protocol, metric, g["rel"],
                                     "<= 10 % (Ro, lost frames: of at least 1 pp)", g["met"],
                                     f"world model {g['world_model']:.4g}, full simulator {g['full_sim']:.4g}"))  # fmt: skip
    return checks


def _significant(w: dict[str, Any], better: bool) -> bool:
    """KURL+ significantly better (or worse) than Kalman-PID in this test."""
    return w["p_value"] is not None and w["p_value"] < TARGETS["wilcoxon_p"] and w["kurl_plus_better"] is better


def _test_text(metric: str, w: dict[str, Any]) -> str:
    if not w["n"]:
        return f"{metric}: no pairs"
    verdict = {True: "better", False: "worse", None: "tie"}[w["kurl_plus_better"]]
    return f"{metric}: p = {w['p_value']:.3g}, {verdict} (mean difference {w['mean_diff']:+.4g})"


def plus_checks(comparison: dict[str, Any]) -> list[dict[str, Any]]:
    """KURL+ against Kalman-PID and the limit, per backend and scenario: (a) significantly worse on no figure;
    (b) significantly better on mean p or lost frames where Kalman-PID's mean p is more than 1 % below the limit's,
    and on Ro on loss/long60; (c) its mean p within 0.5 % of the limit's in every stability scenario."""
    checks = []
    for backend, by_protocol in comparison.items():
        for protocol, block in by_protocol.items():
            tests, p = block["wilcoxon"], block["figures"]["recognition_p_mean"]
            worse = {m: w for m, w in tests.items() if _significant(w, better=False)}
            checks.append(_check(PLUS_NOT_WORSE, backend, protocol, "every figure",
                                 min((w["p_value"] for w in worse.values()), default=None),
                                 "worse on no figure at Wilcoxon p < 0.05", not worse,
                                 "; ".join(_test_text(m, w) for m, w in worse.items()) or "worse on none"))  # fmt: skip
            limit, kalman, plus = p["limit"], p["kalman"], p["kurl_plus"]
            if (
                limit is not None
                and kalman is not None
                and kalman < limit * (1 - TARGETS["kalman_short_of_limit_relative"])
            ):
                pair = {m: tests[m] for m in ("recognition_p_mean", "lost_frames_percent")}
                met = any(_significant(w, better=True) for w in pair.values())
                checks.append(_check(PLUS_BEATS_SHORT, backend, protocol, "recognition_p_mean or lost_frames_percent",
                                     min(w["p_value"] for w in pair.values() if w["p_value"] is not None),
                                     "better on one, Wilcoxon p < 0.05", met,
                                     f"kalman's mean p {kalman:.4f}, the limit's {limit:.4f}; "
                                     + "; ".join(_test_text(m, w) for m, w in pair.items())))  # fmt: skip
            if protocol == "loss/long60":
                w = tests["ro_percent"]
                checks.append(_check(PLUS_BEATS_RO, backend, protocol, "ro_percent", w["p_value"],
                                     "better, Wilcoxon p < 0.05", _significant(w, better=True),
                                     _test_text("ro_percent", w)))  # fmt: skip
            if block["family"] == "stability":
                checks.append(_near_limit_check(backend, protocol, plus, limit))
    return checks


def _near_limit_check(backend: str, protocol: str, plus: float | None, limit: float | None) -> dict[str, Any]:
    """(c): how far KURL+'s mean p is below the limit's, in % of the limit's (negative: above it)."""
    share = TARGETS["plus_near_limit_relative"]
    target = f"<= {100 * share:g} % below the limit's"
    if plus is None or limit is None or limit <= 0:
        return _check(PLUS_NEAR_LIMIT, backend, protocol, "recognition_p_mean", None, target, None,
                      "no limit run" if limit is None else "the limit's mean p is 0")  # fmt: skip
    below = 100 * (limit - plus) / limit
    return _check(PLUS_NEAR_LIMIT, backend, protocol, "recognition_p_mean", below, target, below <= 100 * share,
                  f"KURL+ {plus:.4f}, the limit {limit:.4f}")  # fmt: skip
