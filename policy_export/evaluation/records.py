"""The per-step truth of a run's episodes, as both backends record it and the cache stores it."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from policy_export.evaluation.protocols import Protocol
from sim_bridge.metrics import EpisodeMetrics, episode_metrics


@dataclass
class EpisodeRecords:
    """The per-step truth of E episodes of one (backend, method, protocol): arrays [E, T], index = step id."""

    seeds: np.ndarray  # [E] the episode's seed (full simulator) or its index in the batch (world model)
    visible: np.ndarray  # target centroid in the image
    cle_px: np.ndarray
    pointing_error_deg: np.ndarray
    zoom: np.ndarray
    recognition_p: np.ndarray  # world model: the SRM's p; full simulator: the recognizer's p̄ of the rendered frame
    wall_s: float = 0.0

    ARRAYS = ("seeds", "visible", "cle_px", "pointing_error_deg", "zoom", "recognition_p")

    def save(self, path: Path) -> None:
        tmp = path.with_suffix(".tmp.npz")
        np.savez_compressed(tmp, wall_s=self.wall_s, **{k: getattr(self, k) for k in self.ARRAYS})
        tmp.replace(path)

    @classmethod
    def load(cls, path: Path) -> EpisodeRecords:
        with np.load(path) as data:
            return cls(**{k: data[k] for k in cls.ARRAYS}, wall_s=float(data["wall_s"]))

    def metrics(self, protocol: Protocol) -> list[EpisodeMetrics]:
        """sim_bridge.metrics.episode_metrics of every episode."""
        return [
            episode_metrics(i, self.visible[i], self.cle_px[i], self.pointing_error_deg[i], self.zoom[i],
                            self.recognition_p[i], protocol.loss_start, protocol.loss_steps)
            for i in range(self.visible.shape[0])
        ]  # fmt: skip
