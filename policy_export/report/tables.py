"""The report's markdown tables, one section each: the paper's Table 1 and our harder loss protocols, stability,
image quality, the Wilcoxon tests, the sim-to-sim gap and the training speed. The tables of figures show the limit
(the truth-fed bound) beside the methods; the tests and the gap compare methods only."""

from __future__ import annotations

from typing import Any

import numpy as np

from kurl_msgs.config import PAPER_SIGNAL_LOSS as LOSS
from policy_export.evaluation.protocols import ABLATION_PREFIX, LIMIT
from policy_export.report import query
from policy_export.report.formatting import (
    BACKEND_LABELS,
    METHOD_LABELS,
    MOTION_LABELS,
    TRAINING_LABELS,
    WILCOXON_NAMES,
    fmt,
    markdown_table,
    p_value_text,
    section,
    short_backend,
    workers_text,
)
from sim_bridge.metrics import RECOGNISED_P, first_step_reaching

LOSS_END = LOSS.start_step + LOSS.steps  # Ro counts the frames from the signal's return on


def _ro_cell(results: dict[str, Any], backend: str, protocol: str, method: str, case: str) -> str:
    s = query.run(results, backend, protocol, method)
    if s is None:
        return "–"
    s = s["summary"]
    if case == "total":
        return fmt(s["ro_percent"], ".2f", " %")
    count = s[case]
    return f"{fmt(s[f'ro_{case}_percent'], '.2f', ' %')} ({count})"


def table1_section(results: dict[str, Any]) -> list[str]:
    """The paper's Table 1 (Ro per inFoV/outFoV on its signal-loss protocol) beside ours, and our harder variants."""
    lines = ["## Robustness: the paper's Table 1", ""]
    methods = query.rows(results)
    for backend in query.backends(results):
        if any(query.run(results, backend, "loss/paper", m) for m in methods):
            lines += _table1(results, backend, methods)
    ext = [p for p in query.protocols(results, "robustness") if p["extension"]]
    if ext:
        lines += [
            "### Our harder loss protocols (extension, not in the paper)",
            "",
            f"Where the paper's {LOSS.steps}-step loss does not separate the methods (see the note above), these "
            "variants lengthen the loss and/or let the vehicle manoeuvre during it, or put other vehicles like the "
            "target near it (full simulator only: the camera's tracker can lock onto one).",
            "",
        ]
        lines += _extension_table(results, ext, methods)
    return lines


def _table1(results: dict[str, Any], backend: str, methods: list[str]) -> list[str]:
    paper = results["paper"]["table1"]
    lines = [
        f"**{BACKEND_LABELS[backend]}**, random motion, loss at step {LOSS.start_step} for {LOSS.steps} steps, "
        f"{query.episodes(results, backend, 'robustness')} runs per method: Ro = % of frames from step {LOSS_END} on "
        "in which the camera's tracker does not report the target, (n) = episodes; inFoV/outFoV: the target in the "
        "image or not at the signal's return; never re-acquired: runs without a tracked frame after it. The limit "
        "is the truth-fed bound, not a method.",
        "",
    ]
    header = ["", *(f"{METHOD_LABELS[m]} (ours)" for m in methods), *(f"{k} (paper)" for k in paper)]
    rows = []
    for case, name in (("infov", "inFoV"), ("outfov", "outFoV"), ("total", "Total")):
        ours = [_ro_cell(results, backend, "loss/paper", m, case) for m in methods]
        theirs = [
            f"{v['total']:.2f} %" if case == "total" else f"{v[case][0]:.2f} % ({v[case][1]})" for v in paper.values()
        ]
        rows.append([name, *ours, *theirs])
    outfov = [_count_cell(query.run(results, backend, "loss/paper", m), "outfov") for m in methods]
    rows.append(["outFoV episodes", *outfov,
                 *(f"{v['outfov'][1]} of {v['infov'][1] + v['outfov'][1]}" for v in paper.values())])  # fmt: skip
    never = [_count_cell(query.run(results, backend, "loss/paper", m), "never") for m in methods]
    rows.append(["never re-acquired", *never, *("–" for _ in paper)])
    zoom = [fmt(query.summary(results, backend, "loss/paper", m, "zoom_at_loss_mean"), ".0f", "x") for m in methods]
    rows.append(["zoom at loss start", *zoom, *("50x" if k != "KURL" else "~400x" for k in paper)])
    return lines + markdown_table(header, rows)


def _count_cell(run: dict[str, Any] | None, case: str) -> str:
    """outFoV episodes ("n of N") or the runs never re-acquired ("x % (n of N)") of a loss run."""
    if run is None:
        return "–"
    s = run["summary"]
    if case == "outfov":
        return "–" if s["outfov"] is None else f"{s['outfov']} of {s['episodes']}"
    share = s["never_reacquired_percent"]
    return "–" if share is None else f"{share:.1f} % ({round(share * s['episodes'] / 100)} of {s['episodes']})"


def _extension_table(results: dict[str, Any], ext: list[dict[str, Any]], methods: list[str]) -> list[str]:
    def cell(s: dict[str, Any]) -> str:
        return (f"Ro {fmt(s['ro_percent'], '.1f', ' %')}, outFoV {s['outfov']}/{s['episodes']}, never re-acquired "
                f"{fmt(s['never_reacquired_percent'], '.0f', ' %')}, p {fmt(s['recognition_p_mean'], '.2f')}")  # fmt: skip

    rows = []
    for p in ext:
        for backend in query.backends(results):
            runs = [query.run(results, backend, p["name"], m) for m in methods]
            if not any(runs):
                continue
            episodes = next(r["summary"]["episodes"] for r in runs if r)
            rows.append([
                f"{p['name']}: {p['description'].removeprefix('extension: ')}",
                f"{short_backend(backend)} ({episodes})",
                *query.summary_cells(results, backend, p["name"], methods, cell),
            ])  # fmt: skip
    return markdown_table(["protocol", "backend (runs)", *(METHOD_LABELS[m] for m in methods)], rows)


def stability_section(results: dict[str, Any]) -> list[str]:
    lines = section(
        "Stability (Fig. 5)",
        "CLE is the paper's pixel distance of the target centroid from the image centre, over the frames in which "
        "the target is in the image (pooled over episodes, as the paper's box plots). A pixel at 400x is an "
        "eighth of the angle of a pixel at 50x, so a zoomed-in method pays up to 8× in CLE for the same pointing: "
        "the pointing error (angle between optical axis and line of sight, every frame, median per episode) is "
        "the fair comparison across zoom levels.",
    )
    methods = query.rows(results)
    for backend in query.backends(results):
        stability = query.protocols(results, "stability")
        if not any(query.run(results, backend, p["name"], m) for p in stability for m in methods):
            continue
        lines.append(
            f"**{BACKEND_LABELS[backend]}**, {query.episodes(results, backend, 'stability')} episodes × 400 steps "
            "per scenario: CLE median (px) / pointing error (deg, mean of episode medians) / lost frames (%) / "
            "mean p"
        )
        lines.append("")
        rows = [
            [scenario_label(p), *query.summary_cells(results, backend, p["name"], methods, _stability_cell)]
            for p in stability
            if any(query.run(results, backend, p["name"], m) for m in methods)
        ]  # fmt: skip
        lines += markdown_table(["scenario", *(METHOD_LABELS[m] for m in methods)], rows)
        lines += [
            f"![CLE box plots, {backend}](fig5_cle_{backend}.png)",
            "",
            f"![pointing error box plots, {backend}](fig5_pointing_{backend}.png)",
            "",
        ]
    return lines


def scenario_label(p: dict[str, Any]) -> str:
    """A stability scenario as the tables name it: "S-curve, uav", "random, none, 3 other vehicles"."""
    others = f", {p['distractors']} other vehicles" if p.get("distractors") else ""
    return f"{MOTION_LABELS[p['motion']]}, {p['disturbance']}{others}"


def _stability_cell(s: dict[str, Any]) -> str:
    return (f"{fmt(s['cle_px_median'], '.1f')} / {fmt(s['pointing_error_deg_median'], '.3f')} / "
            f"{fmt(s['lost_frames_percent'], '.1f')} / {fmt(s['recognition_p_mean'], '.2f')}")  # fmt: skip


def image_quality_section(results: dict[str, Any]) -> list[str]:
    lines = section(
        "Image quality (Fig. 7)",
        "Mean recognition probability p per step. Full simulator: the pixel-reading recognizer's p̄ of the "
        "rendered frame (0 when the target is outside the image); world model: the SRM's p. The paper: "
        f"~{results['paper']['p_start']} at 50x, KURL reaches nearly 1 within about {results['paper']['steps_to_p_1']} "
        "steps.",
    )
    methods = query.rows(results)
    rows = []
    for backend in query.backends(results):
        for m in methods:
            normal = query.run(results, backend, "stability/random/none", m)
            loss = query.run(results, backend, "loss/paper", m)
            if normal is None and loss is None:
                continue
            series = normal["p_by_step"] if normal else None
            infov = loss.get("p_by_step_infov") if loss else None
            outfov = loss.get("p_by_step_outfov") if loss else None
            rows.append([
                short_backend(backend), METHOD_LABELS[m],
                fmt(series[0] if series else None, ".3f"), fmt(float(np.mean(series)) if series else None, ".3f"),
                fmt(first_step_reaching(series), "d"),
                fmt(float(np.mean(infov)) if infov else None, ".3f"),
                fmt(float(np.mean(outfov)) if outfov else None, ".3f"),
                fmt(float(np.mean(outfov[LOSS_END:])) if outfov else None, ".3f"),
            ])  # fmt: skip
    lines += markdown_table(
        [
            "backend",
            "method",
            "p at step 0",
            "mean p, normal",
            f"first step mean p ≥ {RECOGNISED_P}",
            "mean p, inFoV",
            "mean p, outFoV",
            f"outFoV after step {LOSS_END}",
        ],
        rows,
    )
    lines += ["![p over time](fig7_p_over_time.png)", "", "![zoom over time](zoom_over_time.png)", ""]
    return lines


def wilcoxon_section(results: dict[str, Any]) -> list[str]:
    lines = section(
        "Wilcoxon signed-rank tests: KURL against each method",
        "Two-sided p-values (scipy.stats.wilcoxon), episodes paired by seed; per episode the metric is the "
        "episode's median CLE / median pointing error / lost frames / mean p / Ro. A cell reads `p-value "
        "(KURL better|worse)`; `tie` where every pair is equal. Significant at p < 0.05 in bold.",
    )
    for backend in query.backends(results):
        by_protocol = results["wilcoxon"].get(backend, {})
        if not by_protocol:
            continue
        others = [m for m in query.methods(results) if m != "kurl"]
        rows = []
        for p in results["protocols"]:
            for metric, w_by_other in _by_metric(by_protocol.get(p["name"], {}), others).items():
                cells = []
                for other in others:
                    w = w_by_other.get(other)
                    if w is None or w["p_value"] is None:
                        cells.append("–")
                        continue
                    verdict = "tie" if w["kurl_better"] is None else ("better" if w["kurl_better"] else "worse")
                    cell = f"{p_value_text(w['p_value'])} ({verdict})"
                    cells.append(f"**{cell}**" if w["p_value"] < 0.05 and verdict != "tie" else cell)
                rows.append([p["name"], WILCOXON_NAMES[metric], *cells])
        lines.append(f"**{BACKEND_LABELS[backend]}**")
        lines.append("")
        lines += markdown_table(["protocol", "metric", *(f"vs {METHOD_LABELS[m]}" for m in others)], rows)
    return lines


def _by_metric(by_other: dict[str, dict[str, Any]], others: list[str]) -> dict[str, dict[str, Any]]:
    out: dict[str, dict[str, Any]] = {}
    for other in others:
        for metric, w in by_other.get(other, {}).items():
            out.setdefault(metric, {})[other] = w
    return out


def gap_section(results: dict[str, Any]) -> list[str]:
    if not results["gap"]:
        return []
    lines = section(
        "Sim-to-sim gap: world model against the full simulator",
        "The gap is |world model − full simulator| relative to the full simulator's value (Ro: relative to at least 1 "
        "percentage point, so that 0.0 % against 0.1 % is not a 100 % gap). Target for KURL: at most 10 % on Ro "
        "and on mean p. The world model's p is the SRM's and the full simulator's the recognizer's, so the p gap "
        "includes the SRM's error; the episode counts differ (see the sections above).",
    )
    # the robustness protocols one by one (Ro lives there), the twelve stability scenarios summarised
    rows = []
    methods = query.methods(results)
    for p in query.protocols(results, "robustness"):
        for method in methods:
            by_metric = results["gap"].get(p["name"], {}).get(method, {})
            for metric in ("ro_percent", "recognition_p_mean"):
                g = by_metric.get(metric)
                if g is not None:
                    rows.append(
                        [
                            p["name"],
                            METHOD_LABELS[method],
                            WILCOXON_NAMES[metric],
                            fmt(g["world_model"], ".3g"),
                            fmt(g["full_sim"], ".3g"),
                            _gap_cell(g),
                        ]
                    )
    lines += markdown_table(["protocol", "method", "metric", "world model", "full simulator", "gap (≤ 10 %?)"], rows)
    stability = [p["name"] for p in query.protocols(results, "stability") if p["name"] in results["gap"]]
    if stability:
        lines += [
            f"Stability, {len(stability)} scenarios: median and largest gap over the scenarios (per scenario in "
            "results.json, `gap`).",
            "",
        ]
        rows = []
        for method in methods:
            for metric in ("recognition_p_mean", "pointing_error_deg_median", "lost_frames_percent", "cle_px_median"):
                gaps = [results["gap"][name].get(method, {}).get(metric) for name in stability]
                rel = [g["rel"] for g in gaps if g is not None and g["rel"] is not None]
                if not rel:
                    continue
                worst = stability[int(np.argmax([g["rel"] if g and g["rel"] is not None else -1 for g in gaps]))]
                rows.append(
                    [
                        METHOD_LABELS[method],
                        WILCOXON_NAMES[metric],
                        fmt(100 * float(np.median(rel)), ".1f", " %"),
                        f"{fmt(100 * max(rel), '.1f', ' %')} ({worst.removeprefix('stability/')})",
                    ]
                )
        lines += markdown_table(["method", "metric", "median gap", "largest gap (scenario)"], rows)
    return lines


def _gap_cell(g: dict[str, Any]) -> str:
    cell = fmt(None if g["rel"] is None else 100 * g["rel"], ".1f", " %")
    if g["met"] is None:
        return cell
    return f"{cell} (yes)" if g["met"] else f"**{cell} (no)**"


def training_section(results: dict[str, Any]) -> list[str]:
    training = results.get("training_speed")
    if not training:
        return []
    runs = training["runs"]
    lines = section(
        "Training speed (Fig. 8)",
        f"PPO (policy_export.ppo with `just train`'s hyperparameters, one torch thread) trained from scratch for "
        f"{training['spec']['budget_s']:.0f} s of wall-clock time in each environment, both at once on the two "
        "cores: the world model (one batched step for all environments, SRM and correction model) and the full "
        "simulator's gymnasium environment (JSBSim, gimbal plant, rendered-frame recognizer; sim_bridge.env, "
        "batched by sim_bridge.vec_env.SimulatorVecEnv). Same task: every motion × disturbance, no loss, "
        "the paper's reward with early termination (the world model's p is the SRM's, the simulator's the "
        "recognizer's).",
    )
    rows = []
    for kind, r in runs.items():
        curve = r["curve"]
        if not curve:
            continue
        tail = curve[max(0, len(curve) - max(1, len(curve) // 5)) :]
        rows.append(
            [
                TRAINING_LABELS[kind],
                str(r["num_envs"]),
                f"{r['setup_s']:.1f}",
                f"{r['steps']:,}",
                f"{r['steps_per_s']:,.0f}",
                f"{curve[0]['reward_mean']:+.4f}",
                f"{np.mean([c['reward_mean'] for c in tail]):+.4f}",
            ]
        )
    lines += markdown_table(
        ["environment", "envs", "set-up (s)", "steps in the budget", "steps/s", "first reward", "reward, last fifth"],
        rows,
    )
    wm, fs = runs.get("world_model"), runs.get("full_sim")
    if wm and fs and wm["curve"] and fs["curve"]:
        ratio = wm["steps_per_s"] / max(fs["steps_per_s"], 1e-9)
        target = np.mean([c["reward_mean"] for c in fs["curve"][-max(1, len(fs["curve"]) // 5) :]])
        reach = next((c["wall_s"] for c in wm["curve"] if c["reward_mean"] >= target), None)
        lines.append(
            f"PPO trains {ratio:,.0f}× more environment steps per second in the world model (the paper: ~10× "
            f"faster, 4.5 h against 45 h). The world model's reward passes the full simulator's final one "
            f"({target:+.4f}) after {fmt(reach, '.1f', ' s')} of its {training['spec']['budget_s']:.0f} s."
        )
        lines.append("")
    lines += ["![training speed](fig8_training_speed.png)", ""]
    return lines


def _time_groups(results: dict[str, Any], backend: str) -> dict[str, list[dict[str, Any]]]:
    """The backend's runs by what they fly: each method, the limit, the training seeds' and the ablations' policies."""
    groups: dict[str, list[dict[str, Any]]] = {m: [] for m in query.rows(results)}
    groups.update({"training seeds": [], "ablations": []})
    for by_method in results["runs"].get(backend, {}).values():
        for method, run in by_method.items():
            groups.setdefault(method, []).append(run)
    for run in results.get("limit", {}).get(backend, {}).values():
        groups.setdefault(LIMIT, []).append(run)
    for by_variant in results.get("variants", {}).get(backend, {}).values():
        for name, run in by_variant.items():
            groups["ablations" if name.startswith(ABLATION_PREFIX) else "training seeds"].append(run)
    return {name: runs for name, runs in groups.items() if runs}


def eval_time_section(results: dict[str, Any]) -> list[str]:
    """Where the evaluation's time went: per backend and what a run flies, its runs, episodes and their run time."""
    meta = results["meta"]
    lines = section(
        "Where the evaluation's time went",
        f"This evaluation took {meta['wall_s_this_run'] / 60:.1f} min of wall-clock time for what was not cached "
        f"({workers_text(meta['workers'])}). Each row sums its runs' own wall time (a cached run's as measured "
        "when it ran): the pool runs several at once, so a backend's sum is more than the wall time it took, and a "
        "run's seconds per episode include its share of the cores. The training-speed experiment (the section "
        "before) adds its two runs' budget to every evaluation that does not find it cached.",
    )
    rows = []
    for backend in query.backends(results):
        # per kind of run: runs, episodes, summed wall time
        sums = {name: (len(runs), sum(r["summary"]["episodes"] for r in runs), sum(r["wall_s"] for r in runs))
                for name, runs in _time_groups(results, backend).items()}  # fmt: skip
        total = tuple(sum(column) for column in zip(*sums.values()))
        for name, (n, episodes, wall_s) in [*sums.items(), ("**all**", total)]:
            rows.append([short_backend(backend), METHOD_LABELS.get(name, name), str(n), f"{episodes:,}",
                         f"{wall_s / 60:.1f}", fmt(wall_s / max(episodes, 1), ".2f"),
                         f"{100 * wall_s / max(total[2], 1e-9):.0f} %"])  # fmt: skip
    return lines + markdown_table(
        ["backend", "flies", "runs", "episodes", "run time (min, summed)", "s per episode", "share of the backend"],
        rows,
    )
