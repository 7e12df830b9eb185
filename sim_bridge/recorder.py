"""Per-step records of a run (episodes.csv) and its summary (summary.json), written as the run goes."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from kurl_msgs.config import KurlConfig
from sim_bridge.metrics import EpisodeMetrics, episode_metrics, summarise
from sim_bridge.simulator import Truth

COLUMNS = (
    "episode",
    "step",
    "sim_time_s",
    "uav_north_m",
    "uav_east_m",
    "uav_alt_agl_m",
    "uav_airspeed_mps",
    "uav_roll_deg",
    "target_north_m",
    "target_east_m",
    "target_heading_deg",
    "gimbal_pitch_deg",
    "gimbal_yaw_deg",
    "gimbal_roll_deg",
    "zoom",
    "cmd_pitch_deg",
    "cmd_yaw_deg",
    "cmd_roll_deg",
    "cmd_zoom",
    "cmd_mode",
    "cmd_missed",
    "offset_x_px",
    "offset_y_px",
    "area_px",
    "in_image",
    "signal_lost",
    "cle_px",
    "pointing_error_deg",
    "recognition_p",
    "slant_range_m",
    "target_reported",
    "tracked",
    "tracker_state",
    "reported_x_px",
    "reported_y_px",
    "reported_area_px",
)


class RunRecorder:
    """Collects the truth of every step; episodes.csv is flushed after every episode so a crash loses at most one."""

    def __init__(self, out_dir: Path | None, cfg: KurlConfig) -> None:
        self.cfg = cfg
        self.out_dir = out_dir
        self.episodes: list[EpisodeMetrics] = []
        self._cle: list[np.ndarray] = []
        self._rows: list[tuple[Any, ...]] = []
        self._ep_truth: list[Truth] = []
        self._file = None
        self._csv = None
        if out_dir is not None:
            out_dir.mkdir(parents=True, exist_ok=True)
            self._file = open(out_dir / "episodes.csv", "w", newline="")  # noqa: SIM115 - kept open for the run
            self._csv = csv.writer(self._file)
            self._csv.writerow(COLUMNS)

    def record(self, episode: int, truth: Truth, cmd: np.ndarray | None, mode: int, missed: bool) -> None:
        self._ep_truth.append(truth)
        if self._csv is None:
            return
        u = truth.uav
        # the arrays' elements as Python floats in one call each (the same floats as float(a[i]))
        north, east, _ = u.pos_ned.tolist()
        target_north, target_east, _ = truth.target_pos.tolist()
        offset_x, offset_y = truth.offset_px.tolist()
        command = [math.nan] * 4 if cmd is None else np.asarray(cmd, dtype=np.float64).tolist()
        self._rows.append(
            (
                episode,
                truth.step,
                round(truth.sim_time_us / 1e6, 3),
                _r(north),
                _r(east),
                _r(u.alt_agl_m),
                _r(u.airspeed_mps),
                _r(math.degrees(u.roll_rad)),
                _r(target_north),
                _r(target_east),
                _r(math.degrees(truth.target_heading_rad)),
                *(round(v, 4) for v in truth.gimbal_state.tolist()),
                *(round(v, 4) for v in command),
                mode,
                int(missed),
                _r(offset_x),
                _r(offset_y),
                _r(truth.area_px),
                int(truth.in_image),
                int(truth.signal_lost),
                _r(truth.cle_px),
                _r(truth.pointing_error_deg, 4),
                _r(truth.recognition_prob, 4),
                _r(truth.slant_range_m),
                int(truth.target_reported),
                int(truth.tracked),
                int(truth.tracker.state),
                *(
                    (_r(d.centroid_px[0]), _r(d.centroid_px[1]), _r(d.area_px))
                    if (d := truth.tracker.detection)
                    else ("",) * 3
                ),
            )
        )

    def end_episode(self, episode: int) -> EpisodeMetrics:
        t = self._ep_truth
        visible = np.array([x.tracked for x in t])
        cle = np.array([x.cle_px for x in t])
        metrics = episode_metrics(
            episode,
            visible,
            np.array([x.in_image for x in t]),
            cle,
            np.array([x.pointing_error_deg for x in t]),
            np.array([x.gimbal_state[3] for x in t]),
            np.array([x.recognition_prob for x in t]),
            self.cfg.loss.start_step if self.cfg.loss.enabled else -1,
            self.cfg.loss.steps,
        )
        self.episodes.append(metrics)
        self._cle.append(cle[visible])
        self._ep_truth = []
        if self._csv is not None and self._file is not None:
            self._csv.writerows(self._rows)
            self._rows = []
            self._file.flush()
        return metrics

    def summary(self, extra: dict[str, Any]) -> dict[str, Any]:
        pooled = np.concatenate(self._cle) if self._cle else np.zeros(0)
        return {**extra, **summarise(self.episodes, pooled)}

    def write_summary(self, summary: dict[str, Any]) -> None:
        if self.out_dir is None:
            return
        (self.out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
        (self.out_dir / "episodes.json").write_text(json.dumps([e.as_dict() for e in self.episodes], indent=1) + "\n")

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None


def _r(value: float, digits: int = 3) -> float:
    return round(float(value), digits)
