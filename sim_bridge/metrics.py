"""Tracking metrics (centre location error, lost frames, Ro, inFoV/outFoV), as pure functions of per-step records
(shared by `just hil` and `just eval`).

A frame is *tracked* when the camera's tracker reports the true target (the simulator scores it: sim_bridge.simulator),
*lost* otherwise: missed, or locked on something else. CLE is measured on tracked frames; lost frames and Ro count the
frames that are not tracked (Ro: after the signal returns, the paper's definition); inFoV/outFoV is the geometric
truth when the signal returns (is the target inside the image); a loss run is *re-acquired* when any frame after the
signal returns is tracked.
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
    seen = np.asarray(cle_px)[visible]
    loss_run = loss_start >= 0 and loss_steps > 0 and loss_start + loss_steps < n
    end = loss_start + loss_steps
    return EpisodeMetrics(
        episode=episode,
        steps=n,
        cle_px_median=float(np.median(seen)) if seen.size else None,
        cle_px_p90=float(np.percentile(seen, 90)) if seen.size else None,
        pointing_error_deg_median=float(np.median(pointing_error_deg)),
        lost_frames_percent=100.0 * float(np.mean(~visible)) if n else 0.0,
        ro_percent=100.0 * float(np.mean(~visible[end:])) if loss_run else None,
        infov=bool(np.asarray(in_image, dtype=bool)[end]) if loss_run else None,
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
    return {
        "episodes": len(episodes),
        "steps": int(sum(e.steps for e in episodes)),
        "cle_px_median": float(np.median(all_cle_px)) if all_cle_px.size else None,
        "cle_px_p90": float(np.percentile(all_cle_px, 90)) if all_cle_px.size else None,
        "pointing_error_deg_median": _mean([e.pointing_error_deg_median for e in episodes]),
        "lost_frames_percent": _mean([e.lost_frames_percent for e in episodes]),
        "ro_percent": _mean(ro),
        "ro_infov_percent": _mean([e.ro_percent for e in loss_runs if e.infov]),
        "ro_outfov_percent": _mean([e.ro_percent for e in loss_runs if not e.infov]),
        "infov": sum(1 for e in loss_runs if e.infov) if loss_runs else None,
        "outfov": sum(1 for e in loss_runs if not e.infov) if loss_runs else None,
        "never_reacquired_percent": 100.0 * float(np.mean([not e.reacquired for e in loss_runs])) if loss_runs else None,
        "zoom_at_loss_mean": _mean([e.zoom_at_loss for e in loss_runs]),
        "recognition_p_mean": _mean([e.recognition_p_mean for e in episodes]),
        "zoom_mean": _mean([e.zoom_mean for e in episodes]),
    }
