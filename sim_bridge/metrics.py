"""Tracking metrics (centre location error, lost frames, Ro, inFoV/outFoV), as pure functions of per-step records
(shared by `just hil` and `just eval`).

A frame is *tracked* when the camera's tracker reports the true target (the simulator scores it: sim_bridge.simulator),
*lost* otherwise: missed, or locked on something else. CLE is measured on tracked frames; lost frames and Ro count the
frames that are not tracked (Ro: after the signal returns, the paper's definition); inFoV/outFoV is the geometric
truth when the signal returns (is the target inside the image); a loss run is *re-acquired* when any frame after the
signal returns is tracked.

Per-step arrays have the steps on their last axis: one episode [T], or several [E, T] pooled where a function says so.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np


@dataclass(frozen=True)
class EpisodeMetrics:
    episode: int
    steps: int
    cle_px_median: float | None  # over the tracked frames
    cle_px_p90: float | None
    pointing_error_deg_median: float  # angle between optical axis and line of sight, every frame
    lost_frames_percent: float  # frames not tracked
    ro_percent: float | None  # frames lost after the signal returns (loss runs only)
    infov: bool | None  # target inside the image when the signal returns (loss runs only)
    reacquired: bool | None  # tracked again at some frame after the signal returns (loss runs only)
    zoom_at_loss: float | None
    recognition_p_mean: float | None
    zoom_mean: float

    def as_dict(self) -> dict:
        return asdict(self)


RECOGNISED_P = 0.9  # the mean p whose first step the experiments report ("nearly 1"; the paper's KURL: ~40 steps)


def recovery_step(loss_start: int, loss_steps: int, steps: int) -> int | None:
    """The step at which the signal returns, when a run of `steps` steps has a loss and frames after it; else None."""
    end = loss_start + loss_steps
    return end if loss_start >= 0 and loss_steps > 0 and end < steps else None


def lost_frames_percent(tracked: np.ndarray) -> float:
    """% of frames not tracked, pooled over every frame given (0 for none)."""
    tracked = np.asarray(tracked, dtype=bool)
    return 100.0 * float(np.mean(~tracked)) if tracked.size else 0.0


def ro_percent(tracked: np.ndarray, recovery: int) -> float:
    """Ro: % of the frames from the signal's return (`recovery_step`) on that are not tracked, pooled over the
    episodes given ([T] or [E, T])."""
    return lost_frames_percent(np.asarray(tracked, dtype=bool)[..., recovery:])


def in_view_at_recovery(in_image: np.ndarray, recovery: int) -> np.ndarray:
    """inFoV (True) or outFoV: whether the target is in the image at the signal's return, per episode given."""
    return np.asarray(in_image, dtype=bool)[..., recovery]


def cle_percentiles(cle_px_seen: np.ndarray) -> tuple[float | None, float | None]:
    """(median, 90th percentile) of the CLE over the tracked frames given; None without any."""
    seen = np.asarray(cle_px_seen)
    if not seen.size:
        return None, None
    return float(np.median(seen)), float(np.percentile(seen, 90))


def first_step_reaching(p_by_step: np.ndarray | list[float] | None, level: float = RECOGNISED_P) -> int | None:
    """The first step at which the mean p per step reaches `level`, or None."""
    if p_by_step is None or len(p_by_step) == 0:
        return None
    hits = np.flatnonzero(np.asarray(p_by_step, dtype=float) >= level)
    return int(hits[0]) if hits.size else None


def episode_metrics(
    episode: int,
    tracked: np.ndarray,
    in_image: np.ndarray,
    cle_px: np.ndarray,
    pointing_error_deg: np.ndarray,
    zoom: np.ndarray,
    recognition_prob: np.ndarray | None,
    loss_start: int,
    loss_steps: int,
) -> EpisodeMetrics:
    """Metrics of one episode from per-step arrays (index = step id)."""
    visible = np.asarray(tracked, dtype=bool)
    n = len(visible)
    cle_median, cle_p90 = cle_percentiles(np.asarray(cle_px)[visible])
    end = recovery_step(loss_start, loss_steps, n)
    loss_run = end is not None
    return EpisodeMetrics(
        episode=episode,
        steps=n,
        cle_px_median=cle_median,
        cle_px_p90=cle_p90,
        pointing_error_deg_median=float(np.median(pointing_error_deg)),
        lost_frames_percent=lost_frames_percent(visible),
        ro_percent=ro_percent(visible, end) if loss_run else None,
        infov=bool(in_view_at_recovery(in_image, end)) if loss_run else None,
        reacquired=bool(visible[end:].any()) if loss_run else None,
        zoom_at_loss=float(zoom[loss_start]) if loss_run else None,
        recognition_p_mean=float(np.mean(recognition_prob)) if recognition_prob is not None and n else None,
        zoom_mean=float(np.mean(zoom)),
    )


def _mean(values: list[float | None]) -> float | None:
    kept = [v for v in values if v is not None and not math.isnan(v)]
    return float(np.mean(kept)) if kept else None


def summarise(episodes: list[EpisodeMetrics], all_cle_px: np.ndarray) -> dict:
    """Run-level figures. CLE percentiles pool every tracked frame of every episode, as the paper's box plots."""
    ro = [e.ro_percent for e in episodes]
    loss_runs = [e for e in episodes if e.infov is not None]
    cle_median, cle_p90 = cle_percentiles(all_cle_px)
    return {
        "episodes": len(episodes),
        "steps": int(sum(e.steps for e in episodes)),
        "cle_px_median": cle_median,
        "cle_px_p90": cle_p90,
        "pointing_error_deg_median": _mean([e.pointing_error_deg_median for e in episodes]),
        "lost_frames_percent": _mean([e.lost_frames_percent for e in episodes]),
        "ro_percent": _mean(ro),
        "ro_infov_percent": _mean([e.ro_percent for e in loss_runs if e.infov]),
        "ro_outfov_percent": _mean([e.ro_percent for e in loss_runs if not e.infov]),
        "infov": sum(1 for e in loss_runs if e.infov) if loss_runs else None,
        "outfov": sum(1 for e in loss_runs if not e.infov) if loss_runs else None,
        "never_reacquired_percent": 100.0 * float(np.mean([not e.reacquired for e in loss_runs]))
        if loss_runs
        else None,
        "zoom_at_loss_mean": _mean([e.zoom_at_loss for e in loss_runs]),
        "recognition_p_mean": _mean([e.recognition_p_mean for e in episodes]),
        "zoom_mean": _mean([e.zoom_mean for e in episodes]),
    }
