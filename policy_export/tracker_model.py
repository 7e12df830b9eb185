"""The camera's tracker as the world model runs it: N tracks, batch axis first, the camera tracker's own logic.

sim_bridge.tracker.CameraTracker is the payload's tracker in the full simulator; this is the same track kept for N
environments at once, with its settings (TrackerConfig) and the same rules:

* Designation: a track starts at a pixel (the image centre) with a prediction error of the operator's box and no size.
* Prediction: the line of sight (level-frame pitch, yaw) of the last update plus its α-β rate times the frames since;
  σ grows by `miss_growth_deg` per missed frame; the predicted size scales with the zoom since the last update. Seen
  through the gimbal's encoders (the camera's own pan, tilt and zoom; never the vibration the encoders do not see),
  it is the gate's centre.
* Gate: half-size max(k·σ + L/2, 1.5·L, min), clipped to the image; read at the coarsest binning that keeps the target
  `min_target_px` long, coarser while the gate exceeds the pixel budget (the search budget while searching), shrunk to
  the budget at the coarsest; aligned to whole binned pixels.
* Update: the α-β filter on the measured line of sight; after a search the measurement replaces the prediction.
* States: TRACKING, COASTING (up to `coast_frames` misses), SEARCHING; a frame that does not arrive is a miss.

What the tracker makes of the pixels inside its gate is the detection model's (policy_export.detection): the world
model draws the outcome. Nothing here reads the truth: the track changes only through its own reports and the
gimbal's encoder states.
"""

from __future__ import annotations

import numpy as np

from kurl_msgs import geometry as geo
from kurl_msgs.config import CameraConfig
from kurl_msgs.wire import TrackerState
from sim_bridge.render import BINNINGS
from sim_bridge.tracker import TrackerConfig

_BINNINGS = np.array(BINNINGS, dtype=np.float64)


class TrackerModel:
    """N camera trackers; every array has the environments on its first axis."""

    def __init__(self, n: int, cam: CameraConfig, cfg: TrackerConfig | None = None) -> None:
        self.n, self.cam, self.cfg = n, cam, cfg or TrackerConfig()
        self.focal_per_zoom = float(geo.focal_px(1.0, cam))
        self.half = (cam.image_width_px / 2.0, cam.image_height_px / 2.0)
        self.angles = np.zeros((n, 2))  # line of sight (pitch, yaw) deg at the last update
        self.rate = np.zeros((n, 2))  # deg per frame
        self.sigma = np.zeros((n, 2))  # prediction error σ, deg
        self.length = np.full(n, np.nan)  # the target's length (√(2.5·area)) in pixels at `zoom`; NaN: not measured
        self.area = np.full(n, np.nan)
        self.zoom = np.ones(n)  # the zoom of the last update
        self.misses = np.zeros(n, dtype=np.int64)
        self.frames = np.zeros(n, dtype=np.int64)  # frames since the last update
        self.state = np.full(n, int(TrackerState.IDLE), dtype=np.int64)

    def designate(self, idx: np.ndarray | slice, gimbal: np.ndarray) -> None:
        """New tracks at the image centre of cameras `gimbal` [k, 4] (the operator's box; size unknown)."""
        pitch, yaw = geo.pixel_look_angles_f32(np.zeros((gimbal.shape[0], 2)), gimbal, self.focal_per_zoom)
        c = self.cfg
        self.angles[idx] = np.stack([pitch, yaw], axis=1)
        self.rate[idx] = 0.0
        sigma = np.degrees(c.designation_half_px / c.gate_sigma / (self.focal_per_zoom * gimbal[:, 3]))
        self.sigma[idx] = sigma[:, None]
        self.length[idx] = np.nan
        self.area[idx] = np.nan
        self.zoom[idx] = gimbal[:, 3]
        self.misses[idx] = 0
        self.frames[idx] = 0
        self.state[idx] = int(TrackerState.COASTING)

    # -- one frame ---------------------------------------------------------------------------------------------
    def predict(self, idx: np.ndarray | slice, gimbal: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The next frame's prediction for tracks `idx` seen by cameras `gimbal` [k, 4] (counts the frame):
        (centroid_px [k, 2], in_front [k], sigma_px [k], length_px [k] (NaN: unknown), area_px [k])."""
        self.frames[idx] += 1
        frames = self.frames[idx]
        angles = self.angles[idx] + self.rate[idx] * frames[:, None]
        centroid, front = geo.look_angles_pixel_f32(angles[:, 0], angles[:, 1], gimbal, self.focal_per_zoom)
        c = self.cfg
        focal = self.focal_per_zoom * gimbal[:, 3]
        sigma_deg = np.hypot(self.sigma[idx].max(axis=1), c.miss_growth_deg * (frames - 1))
        sigma_px = np.maximum(np.radians(sigma_deg) * focal, c.min_sigma_px)
        scale = gimbal[:, 3] / self.zoom[idx]
        return centroid, front, sigma_px, self.length[idx] * scale, self.area[idx] * scale**2

    def gate(self, idx: np.ndarray | slice, centroid_px: np.ndarray, front: np.ndarray, sigma_px: np.ndarray,
             length_px: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The region each track reads and its binning: (gate [k, 4] x0, y0, x1, y1 in absolute pixels, binning [k],
        valid [k]: the prediction is in front of the camera and the gate holds pixels of the image)."""
        c, cam = self.cfg, self.cam
        w, h = cam.image_width_px, cam.image_height_px
        size = np.nan_to_num(length_px, nan=0.0)
        half = np.maximum(np.maximum(c.gate_sigma * sigma_px + 0.5 * size, c.gate_target_lengths * size),
                          c.min_gate_half_px)
        cx, cy = centroid_px[:, 0] + w / 2.0, centroid_px[:, 1] + h / 2.0
        gate = _clipped(cx, cy, half, w, h)
        # the coarsest binning that keeps the target min_target_px long (1 while its size is unknown) ...
        fits = size[:, None] / _BINNINGS[None, :] >= c.min_target_px
        coarsest = np.where(fits.any(axis=1), _BINNINGS[np.maximum(fits.sum(axis=1) - 1, 0)], 1.0)
        budget = np.where(self.state[idx] == TrackerState.SEARCHING, c.search_pixel_budget, c.pixel_budget)
        # ... and no finer than the budget allows: the finest binning whose pixels fit, else the coarsest
        pixels = (gate[:, 2] - gate[:, 0]) * (gate[:, 3] - gate[:, 1])
        fine_enough = (_BINNINGS[None, :] <= coarsest[:, None]) & (pixels[:, None] / _BINNINGS[None, :] ** 2
                                                                    <= budget[:, None])  # fmt: skip
        binning = np.where(fine_enough.any(axis=1), _BINNINGS[np.argmax(fine_enough, axis=1)], coarsest)
        over = pixels / binning**2 > budget
        if over.any():  # shrink to the budget at that binning
            gate[over] = _clipped(cx[over], cy[over], 0.5 * np.sqrt(budget[over]) * binning[over], w, h)
        valid = front & (gate[:, 2] > gate[:, 0]) & (gate[:, 3] > gate[:, 1])
        # whole binned pixels that cover the gate
        gate[:, :2] = np.floor(gate[:, :2] / binning[:, None]) * binning[:, None]
        gate[:, 2:] = np.ceil(gate[:, 2:] / binning[:, None]) * binning[:, None]
        return gate, binning, valid

    def update(self, idx: np.ndarray, centroid_px: np.ndarray, area_px: np.ndarray, gimbal: np.ndarray) -> None:
        """Tracks `idx` (indices) detected their target at `centroid_px` [k, 2] with `area_px` [k]."""
        c = self.cfg
        pitch, yaw = geo.pixel_look_angles_f32(centroid_px, gimbal, self.focal_per_zoom)
        measured = np.stack([pitch, yaw], axis=1).astype(np.float64)
        frames = self.frames[idx][:, None]
        predicted = self.angles[idx] + self.rate[idx] * frames
        innovation = measured - predicted
        innovation[:, 1] = geo.wrap_deg(innovation[:, 1])
        sigma = self.sigma[idx]
        searched = (self.misses[idx] > c.coast_frames)[:, None]  # re-acquired: the old prediction says little
        angles = np.where(searched, measured, predicted + c.alpha * innovation)
        angles[:, 1] = geo.wrap_deg(angles[:, 1])
        self.angles[idx] = angles
        self.rate[idx] = np.where(searched, self.rate[idx], self.rate[idx] + c.beta * innovation / frames)
        self.sigma[idx] = np.where(searched, np.maximum(sigma, np.abs(innovation)),
                                   np.sqrt((1 - c.innovation_memory) * sigma**2 + c.innovation_memory * innovation**2))
        self.area[idx] = area_px
        self.length[idx] = np.sqrt(area_px * 2.5)
        self.zoom[idx] = gimbal[:, 3]
        self.misses[idx] = 0
        self.frames[idx] = 0
        self.state[idx] = int(TrackerState.TRACKING)

    def no_frame(self, idx: np.ndarray) -> None:
        """Tracks `idx` (indices) got no frame (the signal is lost): a frame that counts as a miss."""
        self.frames[idx] += 1
        self.missed(idx)

    def missed(self, idx: np.ndarray | slice) -> None:
        """Tracks `idx` found nothing in this frame's gate."""
        self.misses[idx] += 1
        self.state[idx] = np.where(self.misses[idx] <= self.cfg.coast_frames, int(TrackerState.COASTING),
                                   int(TrackerState.SEARCHING))


def _clipped(cx: np.ndarray, cy: np.ndarray, half: np.ndarray, w: int, h: int) -> np.ndarray:
    """The region floor(c - half) .. ceil(c + half) clipped to the image, [k, 4]."""
    out = np.empty((cx.shape[0], 4))
    out[:, 0] = np.maximum(np.floor(cx - half), 0.0)
    out[:, 1] = np.maximum(np.floor(cy - half), 0.0)
    out[:, 2] = np.minimum(np.ceil(cx + half), float(w))
    out[:, 3] = np.minimum(np.ceil(cy + half), float(h))
    return out

