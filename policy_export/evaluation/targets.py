"""The evaluation's targets and their checks against a results.json: KURL's Ro on the paper's protocol, KURL
against Kalman-PID (Wilcoxon, paired by seed) and the sim-to-sim gap of KURL's Ro and mean p."""

from __future__ import annotations

from typing import Any

WILCOXON_KIND = "KURL beats kalman on"  # + the metric
GAP_KIND = "sim-to-sim gap of KURL's"  # + the metric
TARGETS = {
    "ro_total_percent": 1.0,
    "ro_outfov_percent": 1.5,
    "wilcoxon_p": 0.05,
    "gap_relative": 0.10,
    "gap_ro_floor_pp": 1.0,
}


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
    return checks


def value_unit(check: dict[str, Any]) -> str:
    """What a check's `value` is: a percentage (Ro), a p-value (Wilcoxon) or a relative gap."""
    if check["kind"].startswith(WILCOXON_KIND):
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
    """The sim-to-sim gap of KURL's Ro and mean p, per protocol."""
    checks = []
    for protocol, by_method in gap.items():
        for metric in ("ro_percent", "recognition_p_mean"):
            g = by_method.get("kurl", {}).get(metric)
            if g is not None:
                checks.append(_check(f"{GAP_KIND} {metric}", None, protocol, metric, g["rel"],
                                     "<= 10 % (Ro: of at least 1 pp)", g["met"],
                                     f"world model {g['world_model']:.4g}, full simulator {g['full_sim']:.4g}"))  # fmt: skip
    return checks
