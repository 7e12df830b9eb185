"""The report's figures, in the paper's layout, drawn from results.json alone (matplotlib, no display). Each draws the
limit (the truth-fed bound) beside the methods, labelled as the bound."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from policy_export.evaluation.protocols import LIMIT
from policy_export.report import query
from policy_export.report.formatting import (
    BACKEND_LABELS,
    BACKEND_STYLES,
    METHOD_COLORS,
    METHOD_LABELS,
    MOTION_LABELS,
    TRAINING_LABELS,
)


def pyplot() -> Any:
    """matplotlib.pyplot on the Agg backend (files only)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(plt: Any, fig: Any, path: Path, title: str, rect: tuple[float, ...] | None = None) -> Path:
    """Title, lay out, write and close a figure."""
    fig.suptitle(title, fontsize=10)
    fig.tight_layout(rect=rect)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_boxes(
    results: dict[str, Any], backend: str, key: str, ylabel: str, title: str, path: Path, floor: float
) -> Path | None:
    """Fig. 5: one panel per (motion, disturbance), one box per method and the limit (whiskers at the 5th/95th
    percentiles); the scenarios with other vehicles are in the tables only.

    The axis is logarithmic; values below `floor` (the resolution episodes.csv records them at) are drawn at it."""
    protocols = query.protocols(results, "stability", distractors=False)
    if not protocols or backend not in query.backends(results):
        return None
    plt = pyplot()
    motions = list(dict.fromkeys(p["motion"] for p in protocols))
    disturbances = list(dict.fromkeys(p["disturbance"] for p in protocols))
    methods = query.rows(results)
    fig, axes = plt.subplots(
        len(motions),
        len(disturbances),
        figsize=(3.2 * len(disturbances), 2.7 * len(motions)),
        squeeze=False,
        sharey=True,
    )
    for p in protocols:
        ax = axes[motions.index(p["motion"])][disturbances.index(p["disturbance"])]
        stats, colors = [], []
        for m in methods:
            run = query.run(results, backend, p["name"], m)
            box = run.get(key) if run else None
            if box:
                floored = {k: max(v, floor) for k, v in box.items() if k in ("whislo", "q1", "med", "q3", "whishi")}
                stats.append({**box, **floored, "label": METHOD_LABELS[m].replace(" ", "\n", 1)})
                colors.append(METHOD_COLORS[m])
        if stats:
            artists = ax.bxp(stats, showfliers=False, patch_artist=True, widths=0.6)
            for patch, color in zip(artists["boxes"], colors):
                patch.set_facecolor(color)
                patch.set_alpha(0.75)
            for median in artists["medians"]:
                median.set_color("black")
        ax.set_yscale("log")
        ax.set_title(f"{MOTION_LABELS.get(p['motion'], p['motion'])}, {p['disturbance']}", fontsize=9)
        ax.tick_params(axis="x", labelsize=7)
        ax.grid(axis="y", alpha=0.3, which="both")
    used = {(motions.index(p["motion"]), disturbances.index(p["disturbance"])) for p in protocols}
    for i, row in enumerate(axes):
        row[0].set_ylabel(ylabel)
        for j, ax in enumerate(row):
            if (i, j) not in used:
                ax.set_axis_off()
    n = query.episodes(results, backend, "stability")
    heading = (
        f"{title}, {BACKEND_LABELS[backend]}: {n} episodes × 400 steps per box "
        "(box: quartiles, whiskers: 5th-95th percentile; floored at the record's resolution)"
    )
    return _save(plt, fig, path, heading)


def _violin(ax, values: list[float], position: float, color: str) -> None:
    """A violin of per-episode values; a flat line with points where they all agree (a KDE of one value is
    undefined)."""
    v = np.asarray([x for x in values if x is not None], dtype=float)
    if v.size == 0:
        return
    if v.size < 2 or np.ptp(v) < 1e-9:
        ax.hlines(v.mean(), position - 0.3, position + 0.3, color=color, linewidth=3)
    else:
        parts = ax.violinplot(v, positions=[position], widths=0.7, showmedians=True, showextrema=True)
        for body in parts["bodies"]:
            body.set_facecolor(color)
            body.set_alpha(0.6)
        for name in ("cmedians", "cmins", "cmaxes", "cbars"):
            parts[name].set_color(color)
    jitter = np.random.default_rng(0).uniform(-0.12, 0.12, v.size)
    ax.scatter(position + jitter, v, s=6, color="black", alpha=0.5, zorder=3)


def plot_ro_violins(results: dict[str, Any], backend: str, path: Path) -> Path | None:
    """Fig. 6: per-episode Ro of each method and the limit, split by inFoV/outFoV at the end of the loss, one panel per
    protocol the backend ran."""
    protocols = [p for p in query.protocols(results, "robustness")
                 if any(query.run(results, backend, p["name"], m) for m in query.rows(results))]  # fmt: skip
    if not protocols:
        return None
    plt = pyplot()
    methods = query.rows(results)
    cols = min(2, len(protocols))
    rows = math.ceil(len(protocols) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(6.5 * cols, 4.2 * rows), squeeze=False)
    for ax in axes.flat[len(protocols) :]:
        ax.set_axis_off()
    for ax, p in zip(axes.flat, protocols):
        ticks, labels = [], []
        for i, m in enumerate(methods):
            run = query.run(results, backend, p["name"], m)
            if run is None:
                continue
            ro, infov = run["per_episode"]["ro_percent"], run["per_episode"]["infov"]
            for j, (case, want) in enumerate((("inFoV", True), ("outFoV", False))):
                values = [r for r, f in zip(ro, infov) if bool(f) == want]
                pos = 3 * i + j
                _violin(ax, values, pos, METHOD_COLORS[m])
                ticks.append(pos)
                labels.append(f"{METHOD_LABELS[m]}\n{case} ({len(values)})")
        ax.set_xticks(ticks, labels, fontsize=7, rotation=90)
        ax.set_ylim(-5, 105)
        ax.set_ylabel("Ro (% of frames after the loss)")
        tag = " (extension)" if p["extension"] else ""
        others = f", {p['distractors']} other vehicles" if p.get("distractors") else ""
        ax.set_title(f"{p['name']}{tag}\nloss at {p['loss_start']} for {p['loss_steps']} steps, {p['disturbance']}"
                     f"{others}", fontsize=9)  # fmt: skip
        ax.grid(axis="y", alpha=0.3)
    return _save(plt, fig, path, f"Robustness (Fig. 6), {BACKEND_LABELS[backend]}: per-episode Ro; (n) = episodes")


def _line_style(method: str) -> dict[str, Any]:
    """A method's line; the limit's wide, pale and underneath, so that the methods it bounds stay visible."""
    if method == LIMIT:
        return {"color": METHOD_COLORS[method], "linewidth": 2.4, "alpha": 0.45, "zorder": 1}
    return {"color": METHOD_COLORS[method], "linewidth": 1.2, "zorder": 2}


P_CASES = (
    ("Normal (random motion, no loss)", "stability/random/none", "p_by_step"),
    ("inFoV (loss/paper)", "loss/paper", "p_by_step_infov"),
    ("outFoV (loss/paper)", "loss/paper", "p_by_step_outfov"),
    ("outFoV (loss/long60, extension)", "loss/long60", "p_by_step_outfov"),
)


def plot_p_over_time(results: dict[str, Any], path: Path) -> Path | None:
    """Fig. 7: mean p per step in the normal case (stability random/none), in the paper protocol's inFoV and outFoV
    episodes and in the outFoV episodes of our 60-step loss; solid lines the full simulator, dashed the world model."""
    methods, backends = query.rows(results), query.backends(results)
    cases = [c for c in P_CASES if any(query.run(results, b, c[1], m) for b in backends for m in methods)]
    if not cases:
        return None
    plt = pyplot()
    fig, axes = plt.subplots(1, len(cases), figsize=(4.6 * len(cases), 4), sharey=True, squeeze=False)
    axes = axes[0]
    protocols = {p["name"]: p for p in results["protocols"]}
    paper_p_start = results["paper"]["p_start"]
    for ax, (title, protocol, key) in zip(axes, cases):
        drawn = 0
        for backend in backends:
            for m in methods:
                run = query.run(results, backend, protocol, m)
                series = run.get(key) if run else None
                if series:
                    drawn += 1
                    ax.plot(series, BACKEND_STYLES[backend], label=f"{METHOD_LABELS[m]}, {backend.replace('_', ' ')}",
                            **_line_style(m))  # fmt: skip
        if not drawn:
            ax.text(200, 0.5, "no episode of any method\nended its loss out of view", ha="center", fontsize=9)
        p = protocols[protocol]
        if p["loss_start"] >= 0:
            start, end = p["loss_start"], p["loss_start"] + p["loss_steps"]
            ax.axvspan(start, end, color="grey", alpha=0.2)
            ax.text(start, 1.03, "start", ha="right", fontsize=7, color="grey")
            ax.text(end, 1.03, "end", ha="left", fontsize=7, color="grey")
        ax.axhline(paper_p_start, color="black", linewidth=0.6, linestyle="-.")
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("step")
        ax.set_xlim(0, 400)
        ax.set_ylim(-0.02, 1.08)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("mean recognition probability p")
    axes[0].text(0.99, 0.14, f"paper's 50x start: {paper_p_start}", ha="right", fontsize=7,
                 transform=axes[0].get_yaxis_transform())  # fmt: skip
    handles, labels = max((ax.get_legend_handles_labels() for ax in axes), key=lambda hl: len(hl[0]))
    fig.legend(handles, labels, loc="lower center", ncol=4, fontsize=8, frameon=False)
    title = (
        "Image quality (Fig. 7): solid = full simulator (recognizer's p̄ of the rendered frame), "
        "dashed = world model (the SRM's p)"
    )
    return _save(plt, fig, path, title, rect=(0, 0.12, 1, 1))


def plot_zoom_over_time(results: dict[str, Any], path: Path) -> Path | None:
    """Mean zoom per step, normal case and loss/paper: what each method does with the lens."""
    protocols = [
        name
        for name in ("stability/random/none", "loss/paper", "loss/long60")
        if any(query.run(results, b, name, m) for b in query.backends(results) for m in query.rows(results))
    ]
    if not protocols:
        return None
    plt = pyplot()
    fig, axes = plt.subplots(1, len(protocols), figsize=(5 * len(protocols), 3.6), squeeze=False, sharey=True)
    for ax, name in zip(axes[0], protocols):
        for backend in query.backends(results):
            for m in query.rows(results):
                run = query.run(results, backend, name, m)
                if run:
                    ax.plot(run["zoom_by_step"], BACKEND_STYLES[backend],
                            label=f"{METHOD_LABELS[m]}, {backend.replace('_', ' ')}", **_line_style(m))  # fmt: skip
        p = query.protocol(results, name)
        if p["loss_start"] >= 0:
            ax.axvspan(p["loss_start"], p["loss_start"] + p["loss_steps"], color="grey", alpha=0.15)
        ax.set_title(name, fontsize=10)
        ax.set_xlabel("step")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("mean zoom (x)")
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=4, fontsize=8, frameon=False)
    title = "Zoom over time (shaded: the signal loss); solid = full simulator, dashed = world model"
    return _save(plt, fig, path, title, rect=(0, 0.14, 1, 1))


def binned_curve(curve: list[dict[str, float]], bins: int = 20) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Training reward in equal wall-clock bins: (bin centre s, mean, standard deviation within the bin)."""
    t = np.array([c["wall_s"] for c in curve])
    r = np.array([c["reward_mean"] for c in curve])
    edges = np.linspace(0.0, t.max(), min(bins, len(t)) + 1)
    idx = np.clip(np.searchsorted(edges, t, side="right") - 1, 0, len(edges) - 2)
    keep = [i for i in range(len(edges) - 1) if np.any(idx == i)]
    centre = np.array([0.5 * (edges[i] + edges[i + 1]) for i in keep])
    mean = np.array([r[idx == i].mean() for i in keep])
    std = np.array([r[idx == i].std() for i in keep])
    return centre, mean, std


def plot_training_speed(results: dict[str, Any], path: Path) -> Path | None:
    """Fig. 8: PPO's reward per step against wall-clock time in each environment, mean ± 1 std per time bin."""
    training = results.get("training_speed")
    if not training or not any(r["curve"] for r in training["runs"].values()):
        return None
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(12, 4))
    colors = {"world_model": "#d62728", "full_sim": "#1f77b4"}
    for kind, run in training["runs"].items():
        if not run["curve"]:
            continue
        label = f"{TRAINING_LABELS[kind]} ({run['num_envs']} envs, {run['steps_per_s']:,.0f} steps/s)"
        centre, mean, std = binned_curve(run["curve"])
        for ax, x in ((axes[0], centre), (axes[1], None)):
            if x is None:
                steps = np.array([c["steps"] for c in run["curve"]])
                ax.plot(steps, [c["reward_mean"] for c in run["curve"]], ".-", color=colors[kind], label=label)
            else:
                ax.plot(x, mean, ".-", color=colors[kind], label=label)
                ax.fill_between(x, mean - std, mean + std, color=colors[kind], alpha=0.25)
    axes[0].set_xlabel("wall-clock time (s), one CPU core each, run side by side")
    axes[1].set_xlabel("environment steps")
    axes[1].set_xscale("log")
    for ax in axes:
        ax.set_ylabel("mean reward per step (m·r_k + n·r_v)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    title = (
        "Training speed (Fig. 8): PPO from scratch, same hyperparameters, same wall-clock budget "
        "(shaded: ±1 std within each time bin)"
    )
    return _save(plt, fig, path, title)
