"""The report of `just eval`: PNG figures in the paper's layout and reports/paper_comparison.md, from results.json.

    python -m policy_export.report [reports/results.json] [--out reports/]

Figures (the paper's numbers): fig5_cle_<backend>.png (CLE box plots per scenario, Fig. 5) and fig5_pointing_<backend>
(the same in degrees), fig6_ro_<backend>.png (Ro violins per inFoV/outFoV, Fig. 6), fig7_p_over_time.png (Fig. 7),
fig8_training_speed.png (Fig. 8), zoom_over_time.png. Everything is drawn from results.json alone, so the report can
be rebuilt without rerunning the experiments.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

METHOD_LABELS = {"kurl": "KURL", "kurl_nosrm": "KURL w/o SRM", "pid": "PID (50x)", "kalman": "Kalman-PID"}
METHOD_COLORS = {"kurl": "#d62728", "kurl_nosrm": "#ff9896", "pid": "#1f77b4", "kalman": "#2ca02c"}
BACKEND_LABELS = {"world_model": "world model", "full_sim": "full simulator (Zenoh, lockstep)"}
TRAINING_LABELS = {"world_model": "world model", "full_sim": "full simulator (gymnasium env, in-process)"}
BACKEND_STYLES = {"full_sim": "-", "world_model": "--"}
MOTION_LABELS = {"rectilinear": "rectilinear", "s_curve": "S-curve", "random": "random"}


# ----------------------------------------------------------------------------------------------------------------
# small helpers
# ----------------------------------------------------------------------------------------------------------------
def _fmt(value: float | None, spec: str = ".2f", unit: str = "") -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "–"
    return f"{value:{spec}}{unit}"


def _p_value(p: float | None) -> str:
    if p is None:
        return "–"
    return "<1e-4" if p < 1e-4 else f"{p:.3g}"


def _methods(results: dict[str, Any]) -> list[str]:
    present = {m for by_protocol in results["runs"].values() for by_method in by_protocol.values() for m in by_method}
    return [m for m in results["plan"]["methods"] if m in present]


def _backends(results: dict[str, Any]) -> list[str]:
    return [b for b in ("full_sim", "world_model") if b in results["runs"]]


def _protocols(results: dict[str, Any], family: str) -> list[dict[str, Any]]:
    return [p for p in results["protocols"] if p["family"] == family]


def _run(results: dict[str, Any], backend: str, protocol: str, method: str) -> dict[str, Any] | None:
    return results["runs"].get(backend, {}).get(protocol, {}).get(method)


def _summary(results: dict[str, Any], backend: str, protocol: str, method: str, key: str) -> Any:
    run = _run(results, backend, protocol, method)
    return None if run is None else run["summary"].get(key)


def _episodes(results: dict[str, Any], backend: str, family: str, extension: bool = False) -> int | None:
    episodes = results["plan"]["episodes"]
    if extension and f"{backend}/extension" in episodes:
        return episodes[f"{backend}/extension"]
    return episodes.get(f"{backend}/{family}")


def first_step_reaching(p_by_step: list[float] | None, level: float) -> int | None:
    """The first step at which the mean p reaches `level`, or None."""
    if not p_by_step:
        return None
    hits = np.flatnonzero(np.asarray(p_by_step, dtype=float) >= level)
    return int(hits[0]) if hits.size else None


def _figure():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


# ----------------------------------------------------------------------------------------------------------------
# figures
# ----------------------------------------------------------------------------------------------------------------
def plot_boxes(
    results: dict[str, Any], backend: str, key: str, ylabel: str, title: str, path: Path, floor: float
) -> Path | None:
    """Fig. 5: one panel per (motion, disturbance), one box per method (whiskers at the 5th/95th percentiles).

    The axis is logarithmic; values below `floor` (the resolution episodes.csv records them at) are drawn at it."""
    protocols = _protocols(results, "stability")
    if not protocols or backend not in results["runs"]:
        return None
    plt = _figure()
    motions = list(dict.fromkeys(p["motion"] for p in protocols))
    disturbances = list(dict.fromkeys(p["disturbance"] for p in protocols))
    methods = _methods(results)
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
            run = _run(results, backend, p["name"], m)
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
    n = _episodes(results, backend, "stability")
    fig.suptitle(
        f"{title}, {BACKEND_LABELS[backend]}: {n} episodes × 400 steps per box "
        "(box: quartiles, whiskers: 5th-95th percentile; floored at the record's resolution)",
        fontsize=10,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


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
    """Fig. 6: per-episode Ro of each method, split by inFoV/outFoV at the end of the loss, one panel per protocol."""
    protocols = _protocols(results, "robustness")
    if not protocols or backend not in results["runs"]:
        return None
    plt = _figure()
    methods = _methods(results)
    cols = min(2, len(protocols))
    rows = math.ceil(len(protocols) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(6.5 * cols, 4.2 * rows), squeeze=False)
    for ax in axes.flat[len(protocols) :]:
        ax.set_axis_off()
    for ax, p in zip(axes.flat, protocols):
        ticks, labels = [], []
        for i, m in enumerate(methods):
            run = _run(results, backend, p["name"], m)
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
        ax.set_title(
            f"{p['name']}{tag}\nloss at {p['loss_start']} for {p['loss_steps']} steps, {p['disturbance']}", fontsize=9
        )
        ax.grid(axis="y", alpha=0.3)
    fig.suptitle(f"Robustness (Fig. 6), {BACKEND_LABELS[backend]}: per-episode Ro; (n) = episodes", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


P_CASES = (
    ("Normal (random motion, no loss)", "stability/random/none", "p_by_step"),
    ("inFoV (loss/paper)", "loss/paper", "p_by_step_infov"),
    ("outFoV (loss/paper)", "loss/paper", "p_by_step_outfov"),
    ("outFoV (loss/long60, extension)", "loss/long60", "p_by_step_outfov"),
)


def plot_p_over_time(results: dict[str, Any], path: Path) -> Path | None:
    """Fig. 7: mean p per step in the normal case (stability random/none), in the paper protocol's inFoV and outFoV
    episodes and in the outFoV episodes of our 60-step loss; solid lines the full simulator, dashed the world model."""
    methods, backends = _methods(results), _backends(results)
    cases = [c for c in P_CASES if any(_run(results, b, c[1], m) for b in backends for m in methods)]
    if not cases:
        return None
    plt = _figure()
    fig, axes = plt.subplots(1, len(cases), figsize=(4.6 * len(cases), 4), sharey=True, squeeze=False)
    axes = axes[0]
    protocols = {p["name"]: p for p in results["protocols"]}
    for ax, (title, protocol, key) in zip(axes, cases):
        drawn = 0
        for backend in backends:
            for m in methods:
                run = _run(results, backend, protocol, m)
                series = run.get(key) if run else None
                if series:
                    drawn += 1
                    ax.plot(series, BACKEND_STYLES[backend], color=METHOD_COLORS[m], linewidth=1.2,
                            label=f"{METHOD_LABELS[m]}, {backend.replace('_', ' ')}")  # fmt: skip
        if not drawn:
            ax.text(200, 0.5, "no episode of any method\nended its loss out of view", ha="center", fontsize=9)
        p = protocols[protocol]
        if p["loss_start"] >= 0:
            start, end = p["loss_start"], p["loss_start"] + p["loss_steps"]
            ax.axvspan(start, end, color="grey", alpha=0.2)
            ax.text(start, 1.03, "start", ha="right", fontsize=7, color="grey")
            ax.text(end, 1.03, "end", ha="left", fontsize=7, color="grey")
        ax.axhline(0.124, color="black", linewidth=0.6, linestyle="-.")
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("step")
        ax.set_xlim(0, 400)
        ax.set_ylim(-0.02, 1.08)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("mean recognition probability p")
    axes[0].text(0.99, 0.14, "paper's 50x start: 0.124", ha="right", fontsize=7,
                 transform=axes[0].get_yaxis_transform())  # fmt: skip
    handles, labels = max((ax.get_legend_handles_labels() for ax in axes), key=lambda hl: len(hl[0]))
    fig.legend(handles, labels, loc="lower center", ncol=4, fontsize=8, frameon=False)
    fig.suptitle(
        "Image quality (Fig. 7): solid = full simulator (recognizer's p̄ of the rendered frame), "
        "dashed = world model (the SRM's p)",
        fontsize=10,
    )
    fig.tight_layout(rect=(0, 0.12, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_zoom_over_time(results: dict[str, Any], path: Path) -> Path | None:
    """Mean zoom per step, normal case and loss/paper: what each method does with the lens."""
    protocols = [
        name
        for name in ("stability/random/none", "loss/paper", "loss/long60")
        if any(_run(results, b, name, m) for b in _backends(results) for m in _methods(results))
    ]
    if not protocols:
        return None
    plt = _figure()
    fig, axes = plt.subplots(1, len(protocols), figsize=(5 * len(protocols), 3.6), squeeze=False, sharey=True)
    for ax, name in zip(axes[0], protocols):
        for backend in _backends(results):
            for m in _methods(results):
                run = _run(results, backend, name, m)
                if run:
                    ax.plot(
                        run["zoom_by_step"],
                        BACKEND_STYLES[backend],
                        color=METHOD_COLORS[m],
                        linewidth=1.2,
                        label=f"{METHOD_LABELS[m]}, {backend.replace('_', ' ')}",
                    )
        p = next(p for p in results["protocols"] if p["name"] == name)
        if p["loss_start"] >= 0:
            ax.axvspan(p["loss_start"], p["loss_start"] + p["loss_steps"], color="grey", alpha=0.15)
        ax.set_title(name, fontsize=10)
        ax.set_xlabel("step")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("mean zoom (x)")
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=4, fontsize=8, frameon=False)
    fig.suptitle("Zoom over time (shaded: the signal loss); solid = full simulator, dashed = world model", fontsize=10)
    fig.tight_layout(rect=(0, 0.14, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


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
    plt = _figure()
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
    fig.suptitle(
        "Training speed (Fig. 8): PPO from scratch, same hyperparameters, same wall-clock budget "
        "(shaded: ±1 std within each time bin)",
        fontsize=10,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# ----------------------------------------------------------------------------------------------------------------
# the markdown
# ----------------------------------------------------------------------------------------------------------------
def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    return [
        "| " + " | ".join(header) + " |",
        "|" + "|".join(" --- " for _ in header) + "|",
        *("| " + " | ".join(r) + " |" for r in rows),
        "",
    ]


def _ro_cell(results: dict[str, Any], backend: str, protocol: str, method: str, case: str) -> str:
    s = _run(results, backend, protocol, method)
    if s is None:
        return "–"
    s = s["summary"]
    if case == "total":
        return _fmt(s["ro_percent"], ".2f", " %")
    count = s[case]
    return f"{_fmt(s[f'ro_{case}_percent'], '.2f', ' %')} ({count})"


def table1_section(results: dict[str, Any]) -> list[str]:
    lines = ["## Robustness: the paper's Table 1", ""]
    paper = results["paper"]["table1"]
    methods = _methods(results)
    for backend in _backends(results):
        if _run(results, backend, "loss/paper", methods[0]) is None and not any(
            _run(results, backend, "loss/paper", m) for m in methods
        ):
            continue
        n = _episodes(results, backend, "robustness")
        lines.append(
            f"**{BACKEND_LABELS[backend]}**, random motion, loss at step 100 for 20 steps, {n} runs per "
            "method: Ro = % of frames after step 120 without the target in the image, (n) = episodes."
        )
        lines.append("")
        header = ["", *(f"{METHOD_LABELS[m]} (ours)" for m in methods), *(f"{k} (paper)" for k in paper)]
        rows = []
        for case, name in (("infov", "inFoV"), ("outfov", "outFoV"), ("total", "Total")):
            ours = [_ro_cell(results, backend, "loss/paper", m, case) for m in methods]
            theirs = [
                f"{v['total']:.2f} %" if case == "total" else f"{v[case][0]:.2f} % ({v[case][1]})"
                for v in paper.values()
            ]
            rows.append([name, *ours, *theirs])
        rows.append(
            [
                "zoom at loss start",
                *(_fmt(_summary(results, backend, "loss/paper", m, "zoom_at_loss_mean"), ".0f", "x") for m in methods),
                *("50x" if k != "KURL" else "~400x" for k in paper),
            ]
        )
        lines += _table(header, rows)
    ext = [p for p in _protocols(results, "robustness") if p["extension"]]
    if ext:
        lines += [
            "### Our harder loss protocols (extension, not in the paper)",
            "",
            "Where the paper's 20-step loss does not separate the methods (see the note above), these variants lengthen "
            "the loss and/or let the vehicle manoeuvre during it.",
            "",
        ]
        header = ["protocol", "backend", *(METHOD_LABELS[m] for m in methods)]
        rows = []
        for p in ext:
            for backend in _backends(results):
                cells = []
                for m in methods:
                    s = _run(results, backend, p["name"], m)
                    if s is None:
                        cells.append("–")
                        continue
                    s = s["summary"]
                    cells.append(
                        f"Ro {_fmt(s['ro_percent'], '.1f', ' %')}, outFoV {s['outfov']}/{s['episodes']}, "
                        f"p {_fmt(s['recognition_p_mean'], '.2f')}"
                    )
                rows.append(
                    [
                        f"{p['name']}: {p['description'].removeprefix('extension: ')}",
                        f"{BACKEND_LABELS[backend].split(' (')[0]} ({_episodes(results, backend, 'robustness', True)})",
                        *cells,
                    ]
                )
        lines += _table(header, rows)
    return lines


def stability_section(results: dict[str, Any]) -> list[str]:
    lines = [
        "## Stability (Fig. 5)",
        "",
        "CLE is the paper's pixel distance of the target centroid from the image centre, over the frames in which "
        "the target is in the image (pooled over episodes, as the paper's box plots). A pixel at 400x is an "
        "eighth of the angle of a pixel at 50x, so a zoomed-in method pays up to 8× in CLE for the same pointing: "
        "the pointing error (angle between optical axis and line of sight, every frame, median per episode) is "
        "the fair comparison across zoom levels.",
        "",
    ]
    methods = _methods(results)
    for backend in _backends(results):
        if not any(_run(results, backend, p["name"], m) for p in _protocols(results, "stability") for m in methods):
            continue
        lines.append(
            f"**{BACKEND_LABELS[backend]}**, {_episodes(results, backend, 'stability')} episodes × 400 steps "
            "per scenario: CLE median (px) / pointing error (deg, mean of episode medians) / lost frames (%) / "
            "mean p"
        )
        lines.append("")
        rows = []
        for p in _protocols(results, "stability"):
            cells = []
            for m in methods:
                s = _run(results, backend, p["name"], m)
                if s is None:
                    cells.append("–")
                    continue
                s = s["summary"]
                cells.append(
                    f"{_fmt(s['cle_px_median'], '.1f')} / {_fmt(s['pointing_error_deg_median'], '.3f')} / "
                    f"{_fmt(s['lost_frames_percent'], '.1f')} / {_fmt(s['recognition_p_mean'], '.2f')}"
                )
            rows.append([f"{MOTION_LABELS[p['motion']]}, {p['disturbance']}", *cells])
        lines += _table(["scenario", *(METHOD_LABELS[m] for m in methods)], rows)
        lines += [
            f"![CLE box plots, {backend}](fig5_cle_{backend}.png)",
            "",
            f"![pointing error box plots, {backend}](fig5_pointing_{backend}.png)",
            "",
        ]
    return lines


def image_quality_section(results: dict[str, Any]) -> list[str]:
    lines = [
        "## Image quality (Fig. 7)",
        "",
        "Mean recognition probability p per step. Full simulator: the pixel-reading recognizer's p̄ of the "
        "rendered frame (0 when the target is outside the image); world model: the SRM's p. The paper: ~0.124 at "
        "50x, KURL reaches nearly 1 within about 40 steps.",
        "",
    ]
    methods = _methods(results)
    rows = []
    for backend in _backends(results):
        for m in methods:
            normal = _run(results, backend, "stability/random/none", m)
            loss = _run(results, backend, "loss/paper", m)
            if normal is None and loss is None:
                continue
            series = normal["p_by_step"] if normal else None
            infov = loss.get("p_by_step_infov") if loss else None
            outfov = loss.get("p_by_step_outfov") if loss else None
            rows.append([
                BACKEND_LABELS[backend].split(" (")[0], METHOD_LABELS[m],
                _fmt(series[0] if series else None, ".3f"), _fmt(float(np.mean(series)) if series else None, ".3f"),
                _fmt(first_step_reaching(series, 0.9), "d"),
                _fmt(float(np.mean(infov)) if infov else None, ".3f"),
                _fmt(float(np.mean(outfov)) if outfov else None, ".3f"),
                _fmt(float(np.mean(outfov[120:])) if outfov else None, ".3f"),
            ])  # fmt: skip
    lines += _table(
        [
            "backend",
            "method",
            "p at step 0",
            "mean p, normal",
            "first step mean p ≥ 0.9",
            "mean p, inFoV",
            "mean p, outFoV",
            "outFoV after step 120",
        ],
        rows,
    )
    lines += ["![p over time](fig7_p_over_time.png)", "", "![zoom over time](zoom_over_time.png)", ""]
    return lines


WILCOXON_NAMES = {
    "cle_px_median": "CLE",
    "pointing_error_deg_median": "pointing",
    "lost_frames_percent": "lost frames",
    "ro_percent": "Ro",
    "recognition_p_mean": "mean p",
}


def wilcoxon_section(results: dict[str, Any]) -> list[str]:
    lines = [
        "## Wilcoxon signed-rank tests: KURL against each method",
        "",
        "Two-sided p-values (scipy.stats.wilcoxon), episodes paired by seed; per episode the metric is the "
        "episode's median CLE / median pointing error / lost frames / mean p / Ro. A cell reads `p-value "
        "(KURL better|worse)`; `tie` where every pair is equal. Significant at p < 0.05 in bold.",
        "",
    ]
    for backend in _backends(results):
        by_protocol = results["wilcoxon"].get(backend, {})
        if not by_protocol:
            continue
        others = [m for m in _methods(results) if m != "kurl"]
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
                    cell = f"{_p_value(w['p_value'])} ({verdict})"
                    cells.append(f"**{cell}**" if w["p_value"] < 0.05 and verdict != "tie" else cell)
                rows.append([p["name"], WILCOXON_NAMES[metric], *cells])
        lines.append(f"**{BACKEND_LABELS[backend]}**")
        lines.append("")
        lines += _table(["protocol", "metric", *(f"vs {METHOD_LABELS[m]}" for m in others)], rows)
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
    lines = [
        "## Sim-to-sim gap: world model against the full simulator",
        "",
        "The gap is |world model − full simulator| relative to the full simulator's value (Ro: relative to at least 1 "
        "percentage point, so that 0.0 % against 0.1 % is not a 100 % gap). Target for KURL: at most 10 % on Ro "
        "and on mean p. The world model's p is the SRM's and the full simulator's the recognizer's, so the p gap "
        "includes the SRM's error; the episode counts differ (see the sections above).",
        "",
    ]
    # the robustness protocols one by one (Ro lives there), the twelve stability scenarios summarised
    rows = []
    methods = _methods(results)
    for p in _protocols(results, "robustness"):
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
                            _fmt(g["world_model"], ".3g"),
                            _fmt(g["full_sim"], ".3g"),
                            _gap_cell(g),
                        ]
                    )
    lines += _table(["protocol", "method", "metric", "world model", "full simulator", "gap (≤ 10 %?)"], rows)
    stability = [p["name"] for p in _protocols(results, "stability") if p["name"] in results["gap"]]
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
                        _fmt(100 * float(np.median(rel)), ".1f", " %"),
                        f"{_fmt(100 * max(rel), '.1f', ' %')} ({worst.removeprefix('stability/')})",
                    ]
                )
        lines += _table(["method", "metric", "median gap", "largest gap (scenario)"], rows)
    return lines


def _gap_cell(g: dict[str, Any]) -> str:
    cell = _fmt(None if g["rel"] is None else 100 * g["rel"], ".1f", " %")
    if g["met"] is None:
        return cell
    return f"{cell} (yes)" if g["met"] else f"**{cell} (no)**"


def training_section(results: dict[str, Any]) -> list[str]:
    training = results.get("training_speed")
    if not training:
        return []
    runs = training["runs"]
    lines = [
        "## Training speed (Fig. 8)",
        "",
        f"PPO (policy_export.ppo with `just train`'s hyperparameters, one torch thread) trained from scratch for "
        f"{training['spec']['budget_s']:.0f} s of wall-clock time in each environment, both at once on the two "
        "cores: the world model (one batched step for all environments, SRM and correction model) and the full "
        "simulator's gymnasium environment (JSBSim, gimbal plant, rendered-frame recognizer; sim_bridge.env, "
        "batched by policy_export.evaluate.SimulatorVecEnv). Same task: every motion × disturbance, no loss, "
        "the paper's reward with early termination (the world model's p is the SRM's, the simulator's the "
        "recognizer's).",
        "",
    ]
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
    lines += _table(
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
            f"({target:+.4f}) after {_fmt(reach, '.1f', ' s')} of its {training['spec']['budget_s']:.0f} s."
        )
        lines.append("")
    lines += ["![training speed](fig8_training_speed.png)", ""]
    return lines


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


def losses_section(results: dict[str, Any]) -> list[str]:
    """Where KURL loses (every target missed, every significant Wilcoxon result against it, counted) and wins."""
    lines = ["## Where KURL loses", ""]
    missed = [c for c in results["checks"] if c["met"] is False]
    if missed:
        lines += ["Targets of issue 5 that are **not met**:", ""]
        groups: dict[tuple[str, str | None], list[dict[str, Any]]] = {}
        for c in results["checks"]:
            groups.setdefault((c["kind"], c["backend"]), []).append(c)
        for (kind, backend), group in groups.items():
            if any(c["met"] is False for c in group):
                lines.append(
                    _failed_group(kind, f" ({BACKEND_LABELS[backend].split(' (')[0]})" if backend else "", group)
                )
        lines.append("")
    tally = _wilcoxon_tally(results)
    worse = sorted(((k, v) for k, v in tally.items() if v[0] > 0), key=lambda kv: -kv[1][0])
    if worse:
        lines += ["Significantly worse than another method (Wilcoxon p < 0.05), in how many protocols:", ""]
        lines += [f"* {BACKEND_LABELS[b].split(' (')[0]}: worse than {METHOD_LABELS[o]} on {WILCOXON_NAMES[m]} in {w} "
                  f"of {w + bt + n} protocols (better in {bt})" for (b, o, m), (w, bt, n) in worse]  # fmt: skip
        lines.append("")
    if not missed and not worse:
        lines += ["Nowhere in these experiments: every target is met and no method is significantly better.", ""]
    met = [c for c in results["checks"] if c["met"] is True]
    better = sorted(((k, v) for k, v in tally.items() if v[1] > 0), key=lambda kv: -kv[1][1])
    lines += ["## Where KURL wins", ""]
    if met:
        lines += ["Targets met:", ""]
        groups = {}
        for c in results["checks"]:
            groups.setdefault((c["kind"], c["backend"]), []).append(c)
        for (kind, backend), group in groups.items():
            ok = [c for c in group if c["met"] is True]
            where = f" ({BACKEND_LABELS[backend].split(' (')[0]})" if backend else ""
            if len(group) == 1 and ok:
                lines.append(f"* {kind}{where}, {ok[0]['protocol']}: {_check_value(ok[0])} (target {ok[0]['target']})")
            elif ok:
                values = [c["value"] for c in ok if isinstance(c["value"], (int, float))]
                worst = f", largest {max(values):.3g}" if values else ""
                lines.append(f"* {kind}{where}: met in {len(ok)} of {len(group)} protocols{worst}")
        lines.append("")
    if better:
        lines += [f"* {BACKEND_LABELS[b].split(' (')[0]}: better than {METHOD_LABELS[o]} on {WILCOXON_NAMES[m]} in "
                  f"{bt} of {w + bt + n} protocols" for (b, o, m), (w, bt, n) in better]  # fmt: skip
        lines.append("")
    if not met and not better:
        lines += ["Nowhere: no target is met and no method is significantly worse than KURL.", ""]
    return lines


def _check_value(c: dict[str, Any]) -> str:
    return _fmt(c["value"], ".4g") if isinstance(c["value"], (int, float)) else "–"


def _check_name(c: dict[str, Any]) -> str:
    where = f", {BACKEND_LABELS[c['backend']].split(' (')[0]}" if c["backend"] else ""
    return f"{c['kind']}, {c['protocol']}{where}"


def paper_pid_note(results: dict[str, Any]) -> list[str]:
    """Why the paper's PID collapse does not happen here, when it does not."""
    figures = []
    for backend in _backends(results):
        ro = _summary(results, backend, "loss/paper", "pid", "ro_percent")
        if ro is not None:
            figures.append((backend, ro, _summary(results, backend, "loss/long60", "pid", "ro_percent")))
    if not figures or any(ro >= 10 for _, ro, _ in figures):
        return []
    paper = ", ".join(f"{_fmt(ro, '.2f', ' %')} in the {BACKEND_LABELS[b].split(' (')[0]}" for b, ro, _ in figures)
    text = (
        f"**The paper's PID collapse (Ro 78.50 %) does not happen here**: pid (fixed 50x) has Ro {paper} on the "
        "paper's protocol. The line of sight from the orbit turns ~1.75°/s, so during the 2 s loss a frozen camera "
        "drifts ~3.5°, well inside the ±10° view at 50x: the target is still in the image when the signal returns "
        "and PID re-centres it."
    )
    long = [(b, r) for b, _, r in figures if r is not None]
    if long:
        text += (
            " A 6 s loss drifts ~10°, the edge of the view: there pid has Ro "
            + ", ".join(f"{_fmt(r, '.1f', ' %')} in the {BACKEND_LABELS[b].split(' (')[0]}" for b, r in long)
            + " (loss/long60, our extension)."
        )
    return [text, ""]


def _headline_row(
    results: dict[str, Any], backend: str, name: str, protocol: str, key: str, spec: str, paper: str, unit: str = ""
) -> list[str]:
    return [
        name,
        BACKEND_LABELS[backend].split(" (")[0],
        *(_fmt(_summary(results, backend, protocol, m, key), spec, unit) for m in _methods(results)),
        paper,
    ]


def headline_section(results: dict[str, Any]) -> list[str]:
    methods = _methods(results)
    rows = []
    for b in _backends(results):
        rows.append(
            _headline_row(results, b, "Ro total, loss/paper", "loss/paper", "ro_percent", ".2f", "2.51 %", " %")
        )
        rows.append(
            _headline_row(results, b, "Ro outFoV, loss/paper", "loss/paper", "ro_outfov_percent", ".2f", "2.84 %", " %")
        )
        rows.append(_headline_row(results, b, "outFoV episodes, loss/paper", "loss/paper", "outfov", "d", "44 of 50"))
        if any(p["name"] == "loss/long60" for p in results["protocols"]):
            rows.append(
                _headline_row(results, b, "Ro total, loss/long60 (ext.)", "loss/long60", "ro_percent", ".2f", "–", " %")
            )
        rows.append(
            _headline_row(results, b, "mean p, normal", "stability/random/none", "recognition_p_mean", ".3f", "→ ~1")
        )
        reach = [
            first_step_reaching((_run(results, b, "stability/random/none", m) or {}).get("p_by_step"), 0.9)
            for m in methods
        ]
        rows.append(
            ["first step mean p ≥ 0.9, normal", BACKEND_LABELS[b].split(" (")[0], *(_fmt(r, "d") for r in reach), "~40"]
        )
        rows.append(
            _headline_row(
                results,
                b,
                "pointing error, normal (deg)",
                "stability/random/none",
                "pointing_error_deg_median",
                ".3f",
                "–",
            )
        )
    return [
        "## Headline",
        "",
        *_table(["figure", "backend", *(METHOD_LABELS[m] for m in methods), "paper (KURL)"], rows),
    ]


def _workers(workers: Any) -> str:
    if isinstance(workers, dict):
        return f"{workers['world_model']} world-model runs and {workers['full_sim']} hil runs at a time"
    return f"{workers} runs at a time"


def write_markdown(results: dict[str, Any], path: Path) -> Path:
    meta = results["meta"]
    plan = results["plan"]
    counts = ", ".join(f"{k}: {v}" for k, v in plan["episodes"].items())
    lines = [
        "# KURL against the paper's experiments",
        "",
        f"Generated by `{meta['command'].strip()}` on {meta['created']} (revision {meta['revision']}, "
        f"{meta['machine']['cpus']} CPUs, {_workers(meta['workers'])}, {meta['wall_s_this_run'] / 60:.1f} min "
        f"for what was not cached). Episodes per run: {counts}.{' **Quick run.**' if plan['quick'] else ''}",
        "",
        "Methods: KURL (models/kurl_policy.onnx), KURL without the SRM reward (models/kurl_nosrm.onnx), PID at a "
        "fixed 50x (the paper's baseline) and Kalman-PID (a constant-velocity Kalman filter on the target's ground "
        "position, PI pointing with line-of-sight-rate feed-forward and zoom scheduling: the strong classical "
        "baseline; it predicts through losses). The paper's AOT and C3Net are not reimplemented; their numbers are "
        "quoted.",
        "",
        "Backends: the **full simulator** runs `sim_bridge.hil` (JSBSim UAV, gimbal plant, rendered frames read by the "
        "recognizer) and the onboard firmware as separate processes over Zenoh, in lockstep; the **world model** is "
        "the batched training environment (interior function + correction model + SRM). Every method flies the same "
        "seeds per protocol.",
        "",
    ]
    for note in results["notes"]:
        lines.append(f"* Note: {note}")
    if results["notes"]:
        lines.append("")
    models = meta.get("models", {})
    if models:
        lines.append(
            "Policy files: " + ", ".join(f"{k} = `{v['path']}` (sha256 {v['sha256_16']}…)" for k, v in models.items())
        )
        lines.append("")
    lines += headline_section(results)
    lines += losses_section(results)
    lines += paper_pid_note(results)
    lines += table1_section(results)
    lines += [f"![Ro violins, {b}](fig6_ro_{b}.png)" for b in _backends(results) if results["runs"].get(b)] + [""]
    lines += stability_section(results)
    lines += image_quality_section(results)
    lines += wilcoxon_section(results)
    lines += gap_section(results)
    lines += training_section(results)
    checks = results["checks"]
    if checks:
        lines += ["## Every target check", ""]
        lines += _table(
            ["check", "value", "target", "met", "note"],
            [
                [
                    _check_name(c),
                    _check_value(c),
                    c["target"],
                    {True: "yes", False: "**no**", None: "–"}[c["met"]],
                    c["note"],
                ]
                for c in checks
            ],
        )
    path.write_text("\n".join(lines) + "\n")
    return path


def write_report(results: dict[str, Any], out_dir: Path) -> Path:
    """Every figure and paper_comparison.md into `out_dir`; returns the markdown's path."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    for backend in _backends(results):
        plot_boxes(
            results,
            backend,
            "cle_px_box",
            "CLE (px, log scale)",
            "Stability (Fig. 5): centre location error",
            out_dir / f"fig5_cle_{backend}.png",
            floor=1e-3,
        )
        plot_boxes(
            results,
            backend,
            "pointing_error_deg_box",
            "pointing error (deg, log scale)",
            "Stability: pointing error",
            out_dir / f"fig5_pointing_{backend}.png",
            floor=1e-4,
        )
        plot_ro_violins(results, backend, out_dir / f"fig6_ro_{backend}.png")
    plot_p_over_time(results, out_dir / "fig7_p_over_time.png")
    plot_zoom_over_time(results, out_dir / "zoom_over_time.png")
    plot_training_speed(results, out_dir / "fig8_training_speed.png")
    return write_markdown(results, out_dir / "paper_comparison.md")


def main(argv: list[str] | None = None) -> int:
    import json

    p = argparse.ArgumentParser(prog="python -m policy_export.report", description=__doc__.split("\n\n")[0])
    p.add_argument(
        "results", nargs="?", type=Path, default=Path(__file__).resolve().parent.parent / "reports" / "results.json"
    )
    p.add_argument(
        "--out", type=Path, default=None, help="folder for the figures and the markdown (default: beside results.json)"
    )
    args = p.parse_args(argv)
    results = json.loads(args.results.read_text())
    print(f"wrote {write_report(results, args.out or args.results.parent)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
