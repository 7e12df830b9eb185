"""The learned methods over training seeds (`just train --seeds K`): per method and seed the headline figures, and per
figure the mean over the seeds with its 95 % interval (Student t, n − 1 degrees of freedom), per backend; which seed
the selection rule picked (models/seeds/selection.json) and whether the committed policy is that seed's file."""

from __future__ import annotations

from typing import Any

import numpy as np

from policy_export.evaluation.protocols import Plan, seed_method, seed_of
from policy_export.evaluation.stats import t_interval

INTERVAL = "95 % interval of the mean over training seeds: Student t with n − 1 degrees of freedom"
# the headline figures of a seed's policy: key → (protocol, what it is)
SEED_FIGURES = {
    "ro_percent": ("loss/paper", "Ro (%)"),
    "ro_outfov_percent": ("loss/paper", "Ro over the outFoV episodes (%)"),
    "outfov": ("loss/paper", "outFoV episodes"),
    "first_step_p": ("stability/random/none", "first step with mean p ≥ 0.9"),
    "p_normal": ("stability/random/none", "mean p"),
    "lost_frames_normal": ("stability/random/none", "lost frames (%)"),
    "p_stability": ("stability", "mean p over the plan's stability scenarios"),
    "lost_frames_stability": ("stability", "lost frames over the plan's stability scenarios (%)"),
}


def seed_figures(by_protocol: dict[str, Any], stability: list[str]) -> dict[str, float | None]:
    """The headline figures of one seed's runs in one backend (protocol → results.variant_figures); the stability
    means only where every one of `stability` was run."""
    paper, normal = by_protocol.get("loss/paper"), by_protocol.get("stability/random/none")
    runs = [by_protocol.get(name) for name in stability]
    complete = bool(runs) and all(r is not None for r in runs)

    def mean(key: str) -> float | None:
        values = [r["summary"][key] for r in runs] if complete else []
        return float(np.mean(values)) if values and None not in values else None

    return {
        "ro_percent": paper["summary"]["ro_percent"] if paper else None,
        "ro_outfov_percent": paper["summary"]["ro_outfov_percent"] if paper else None,
        "outfov": paper["summary"]["outfov"] if paper else None,
        "first_step_p": normal["first_step_p"] if normal else None,
        "p_normal": normal["summary"]["recognition_p_mean"] if normal else None,
        "lost_frames_normal": normal["summary"]["lost_frames_percent"] if normal else None,
        "p_stability": mean("recognition_p_mean"),
        "lost_frames_stability": mean("lost_frames_percent"),
    }


def seed_spread(variants: dict[str, Any], plan: Plan, selection: dict[str, Any] | None,
                digests: dict[str, str | None]) -> dict[str, Any]:  # fmt: skip
    """seeds.json: {"interval", "figures", "stability_scenarios", "methods": method → {"seeds": seed → backend →
    figures, "spread": backend → figure → t_interval, "selection": its entry of selection.json or None,
    "committed_is_selected": whether the committed policy's digest is the selected seed's}}; `digests`: the
    policies' digests by method name (model_files.policy_digest: graph and weights, so a file exported again by
    another revision is still the selected seed's policy)."""
    stability = [p.name for p in plan.protocols if p.family == "stability" and not p.distractors]
    methods: dict[str, Any] = {}
    for backend, by_protocol in variants.items():
        names = sorted({n for runs in by_protocol.values() for n in runs if seed_of(n)}, key=lambda n: seed_of(n))
        for name in names:
            method, seed = seed_of(name)
            mine = {protocol: runs[name] for protocol, runs in by_protocol.items() if name in runs}
            entry = methods.setdefault(method, {"seeds": {}})
            entry["seeds"].setdefault(str(seed), {})[backend] = seed_figures(mine, stability)
    for method, entry in methods.items():
        entry["spread"] = {}
        for backend in variants:
            per_seed = [figures[backend] for figures in entry["seeds"].values() if backend in figures]
            if per_seed:
                entry["spread"][backend] = {key: t_interval([f[key] for f in per_seed]) for key in SEED_FIGURES}
        picked = (selection or {}).get(method)
        entry["selection"] = picked
        selected = digests.get(seed_method(method, picked["seed"])) if picked else None
        entry["committed_is_selected"] = None if selected is None else selected == digests.get(method)
    return {"interval": INTERVAL, "figures": {k: list(v) for k, v in SEED_FIGURES.items()},
            "stability_scenarios": stability, "methods": methods}  # fmt: skip
