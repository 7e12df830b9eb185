"""How the report names and formats things: labels and colours of the methods and backends, numbers, markdown."""

from __future__ import annotations

import math

# the limit is the truth-fed bound (sim_bridge.bound), never a method: its label says so wherever it is shown
LIMIT_LABEL = "limit (truth-fed bound)"
METHOD_LABELS = {
    "kurl": "KURL",
    "kurl_nosrm": "KURL w/o SRM",
    "kurl_plus": "KURL+",
    "pid": "PID (50x)",
    "kalman": "Kalman-PID",
    "limit": LIMIT_LABEL,
}
METHOD_COLORS = {
    "kurl": "#d62728",
    "kurl_nosrm": "#ff9896",
    "kurl_plus": "#9467bd",
    "pid": "#1f77b4",
    "kalman": "#2ca02c",
    "limit": "#555555",
}
# what each of kurl_plus's ablations (`just train --ablations`) leaves out
ABLATION_REMOVES = {
    "kurl_plus-no_prior": "no Kalman-PID prior: the same levels as steps from the measured gimbal",
    "kurl_plus-paper_obs": "no camera-tracker state in the observation (the paper's five values and the prior)",
    "kurl_plus-no_srm": "no SRM term in the reward (m = 0)",
    "kurl_plus-uniform_start": "no start at the prior: PPO starts from a uniform policy, not one that holds",
}
BACKEND_LABELS = {"world_model": "world model", "full_sim": "full simulator (Zenoh, lockstep)"}
TRAINING_LABELS = {"world_model": "world model", "full_sim": "full simulator (gymnasium env, in-process)"}
BACKEND_STYLES = {"full_sim": "-", "world_model": "--"}
MOTION_LABELS = {"rectilinear": "rectilinear", "s_curve": "S-curve", "random": "random"}
WILCOXON_NAMES = {
    "cle_px_median": "CLE",
    "pointing_error_deg_median": "pointing",
    "lost_frames_percent": "lost frames",
    "ro_percent": "Ro",
    "recognition_p_mean": "mean p",
}


def short_backend(backend: str) -> str:
    """The backend's label without its parenthesis: "full simulator", "world model"."""
    return BACKEND_LABELS[backend].split(" (")[0]


def workers_text(workers: object) -> str:
    """Where the evaluation's jobs ran, as results.json's meta says it (a description, or older forms of it)."""
    if isinstance(workers, str):
        return workers
    if isinstance(workers, dict):
        return f"{workers['world_model']} world-model runs and {workers['full_sim']} hil runs at a time"
    return f"{workers} runs at a time"


def fmt(value: float | None, spec: str = ".2f", unit: str = "") -> str:
    """A number with its unit, "–" for none."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "–"
    return f"{value:{spec}}{unit}"


def p_value_text(p: float | None) -> str:
    if p is None:
        return "–"
    return "<1e-4" if p < 1e-4 else f"{p:.3g}"


def markdown_table(header: list[str], rows: list[list[str]]) -> list[str]:
    """A markdown table's lines, and the blank line after it."""
    return [
        "| " + " | ".join(header) + " |",
        "|" + "|".join(" --- " for _ in header) + "|",
        *("| " + " | ".join(r) + " |" for r in rows),
        "",
    ]


def section(title: str, *paragraphs: str) -> list[str]:
    """A markdown section's heading and opening paragraphs, each followed by a blank line."""
    return [f"## {title}", "", *(line for paragraph in paragraphs for line in (paragraph, ""))]
