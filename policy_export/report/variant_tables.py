"""The report's sections on the training seeds and the ablations of KURL+: the headline figures over training seeds as
mean [95 % interval] with every seed's value and the seed the selection rule picked (results.json's `seeds`, also
seeds.json), and KURL+ against each of its ablations (results.json's `variants`)."""

from __future__ import annotations

from typing import Any

import numpy as np

from policy_export.evaluation.protocols import ABLATION_PREFIX
from policy_export.report import query
from policy_export.report.formatting import (
    ABLATION_REMOVES,
    BACKEND_LABELS,
    METHOD_LABELS,
    fmt,
    markdown_table,
    section,
)
from sim_bridge.metrics import RECOGNISED_P, first_step_reaching

SEED_FORMATS = {"ro_percent": ".2f", "ro_outfov_percent": ".2f", "outfov": ".0f", "first_step_p": ".0f",
                "p_normal": ".3f", "lost_frames_normal": ".1f", "p_stability": ".3f", "lost_frames_stability": ".1f"}  # fmt: skip


def _interval(spread: dict[str, Any], spec: str) -> str:
    if spread["mean"] is None:
        return "–"
    ci = spread["ci"]
    interval = f" [{ci[0]:{spec}}, {ci[1]:{spec}}]" if ci else " (one seed)"
    return f"{spread['mean']:{spec}}{interval}"


def seeds_section(results: dict[str, Any]) -> list[str]:
    """The headline figures over training seeds, per learned method and backend."""
    seeds = results.get("seeds") or {}
    methods = seeds.get("methods") or {}
    lines = ["## Headline over training seeds", ""]
    if not methods:
        return lines + ["No training seeds' policies were found (models/seeds/seed<k>/, written by `just train "
                        "--seeds K`): every learned method's figures are of one training run.", ""]  # fmt: skip
    lines += [f"Each learned method trained once per training seed and evaluated as a method of its own; per figure the "
              f"mean over the seeds and its {seeds['interval']}. Seeds fly every protocol in the world model and "
              "loss/paper and stability/random/none in the full simulator (the stability mean needs every stability "
              "scenario of the plan: world model only).", ""]  # fmt: skip
    for method, entry in methods.items():
        picked = entry.get("selection")
        selected = str(picked["seed"]) if picked else None
        if picked:
            scores = ", ".join(f"seed {k}: {v:.3g}" for k, v in picked.get("scores", {}).items())
            copy = {True: "models/ holds its policy (graph and weights)", False: "**models/ holds another policy**",
                    None: "its file was not evaluated"}[entry.get("committed_is_selected")]  # fmt: skip
            lines += [f"{METHOD_LABELS[method]}: the selection rule ({picked['rule']}) picked seed {selected} "
                      f"({scores}); {copy}.", ""]  # fmt: skip
        else:
            lines += [f"{METHOD_LABELS[method]}: no models/seeds/selection.json says which seed was selected.", ""]
        order = sorted(entry["seeds"], key=int)
        for backend in query.backends(results):
            spread = entry["spread"].get(backend)
            if not spread:
                continue
            header = ["figure", "mean [95 % CI]",
                      *(f"seed {k}{' (selected)' if k == selected else ''}" for k in order)]  # fmt: skip
            rows = []
            for key, (protocol, label) in seeds["figures"].items():
                spec = SEED_FORMATS[key]
                count = len(seeds["stability_scenarios"])
                where = f"{count} scenario{'s' if count != 1 else ''}" if protocol == "stability" else protocol
                per_seed = [fmt(entry["seeds"][k].get(backend, {}).get(key), spec) for k in order]
                rows.append([f"{label}, {where}", _interval(spread[key], spec), *per_seed])
            lines += [f"**{METHOD_LABELS[method]}, {BACKEND_LABELS[backend]}**", ""]
            lines += markdown_table(header, rows)
    return lines


def _figures(results: dict[str, Any], backend: str, name: str, stability: list[str]) -> list[str]:
    """An ablation's (or kurl_plus's) cells: stability mean p and lost frames, Ro on loss/paper and loss/long60, the
    first step with mean p ≥ RECOGNISED_P on stability/random/none."""

    def run(protocol: str) -> dict[str, Any] | None:
        if name.startswith(ABLATION_PREFIX):
            return results.get("variants", {}).get(backend, {}).get(protocol, {}).get(name)
        return query.run(results, backend, protocol, name)

    def mean(key: str) -> float | None:
        values = [run(p)["summary"][key] for p in stability]
        return None if not values or None in values else float(np.mean(values))

    def ro(protocol: str) -> float | None:
        found = run(protocol)
        return found["summary"]["ro_percent"] if found else None

    normal = run("stability/random/none")
    first = None
    if normal is not None:
        first = normal["first_step_p"] if "first_step_p" in normal else first_step_reaching(normal["p_by_step"])
    return [fmt(mean("recognition_p_mean"), ".3f"), fmt(mean("lost_frames_percent"), ".1f"),
            fmt(ro("loss/paper"), ".2f"), fmt(ro("loss/long60"), ".2f"), fmt(first, "d")]  # fmt: skip


def ablations_section(results: dict[str, Any]) -> list[str]:
    """KURL+ and each of its ablations, per backend."""
    names = sorted({n for by_protocol in results.get("variants", {}).values() for runs in by_protocol.values()
                    for n in runs if n.startswith(ABLATION_PREFIX)})  # fmt: skip
    lines = section("Ablations of KURL+", "Each ablation is KURL+ trained with one ingredient left out "
                    "(`just train --ablations`), evaluated as a method of its own on every protocol in the world model "
                    "and on loss/paper and stability/random/none in the full simulator.")  # fmt: skip
    if not names:
        return lines + ["No ablation policies were found (models/ablations/*.onnx).", ""]
    unknown = "a policy of models/ablations/ (what it leaves out is not recorded here)"
    stems = [n.removeprefix(ABLATION_PREFIX) for n in names]
    lines += [f"* {stem}: {ABLATION_REMOVES.get(stem, unknown)}" for stem in stems] + [""]
    for backend in query.backends(results):
        rows_of = ["kurl_plus", *names]
        by_protocol = results.get("variants", {}).get(backend, {})
        stability = [p["name"] for p in query.protocols(results, "stability", distractors=False)
                     if all(n in by_protocol.get(p["name"], {}) for n in names)
                     and query.run(results, backend, p["name"], "kurl_plus")]  # fmt: skip
        if not any(n in runs for runs in by_protocol.values() for n in names):
            continue
        rows = [[METHOD_LABELS.get(n, n.removeprefix(ABLATION_PREFIX)), *_figures(results, backend, n, stability)]
                for n in rows_of]  # fmt: skip
        header = [
            "policy",
            f"mean p ({len(stability)} stability scenario{'s' if len(stability) != 1 else ''})",
            "lost frames (%, the same)",
            "Ro loss/paper (%)",
            "Ro loss/long60 (%)",
            f"first step mean p ≥ {RECOGNISED_P}, random/none",
        ]
        lines += [f"**{BACKEND_LABELS[backend]}**", ""]
        lines += markdown_table(header, rows)
    return lines
