"""The camera's tracker as the world model runs it: N tracks, batch axis first, the camera tracker's own logic.

sim_bridge.tracker.CameraTracker is the payload's tracker in the full simulator; this is the same track kept for N
environments at once, with its settings (TrackerConfig) and the same rules:

* Designation: a track starts at a pixel (the image centre) with a prediction error of the operator's box and no size.
* Prediction: the line of sight (level-frame pitch, yaw) of the last update plus its α-β rate times the frames since;
  while searching, the image centre instead where `search_centre` says so (every frame, or every other);
  σ grows by `miss_growth_deg` per missed frame; the predicted size scales with the zoom since the last update. Seen
  through the gimbal's encoders (the camera's own pan, tilt and zoom; never the vibration the encoders do not see),
  it is the gate's centre.
* Gate: half-size max(k·σ + e/2 + ring, min) per axis, e the blob box's extent on that axis (given with the report,
  else the target's length L on both: the small, blurred blobs of most frames are about that long on both axes),
  clipped to the image; read at full resolution while the pixel budget allows (the search budget while searching),
  coarser when not, down to the coarsest binning that keeps the target `min_target_px` long, and shrunk to the budget
  at that one; aligned to whole binned pixels.
* Update: the α-β filter on the measured line of sight; after a search the measurement replaces the prediction.
* States: TRACKING, COASTING (up to `coast_frames` misses), SEARCHING; a frame that does not arrive is a miss.
* Merges (`merge_area_ratio`) need a vehicle-sized blob seen beside the target: the world model draws one outcome per
  frame and has no other vehicles, so its tracks never merge and the setting changes nothing here.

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


class TrackerModel:
    """N camera trackers; every array has the environments on its first axis (one array per quantity and axis:
    contiguous rows are what makes a frame of thousands of tracks cheap)."""

    def __init__(self, n: int, cam: CameraConfig, cfg: TrackerConfig | None = None) -> None:
        self.n, self.cam, self.cfg = n, cam, cfg or TrackerConfig()
        self.focal_per_zoom = float(geo.focal_px(1.0, cam))
        # the line of sight (level-frame pitch, yaw; deg) at the last update, its rate (deg per frame) and the
        # prediction error σ (deg) of each axis; float32 (1.5e-5° at 180°: 0.006 px at 400x), as the geometry's
        # closed forms
        f32 = np.float32
        self.pitch, self.yaw = np.zeros(n, f32), np.zeros(n, f32)
        self.pitch_rate, self.yaw_rate = np.zeros(n, f32), np.zeros(n, f32)
        self.sigma_pitch, self.sigma_yaw = np.zeros(n, f32), np.zeros(n, f32)
        self.length = np.full(n, np.nan, f32)  # the target's length (√(2.5·area)) in px at `zoom`; NaN: not measured
        self.area = np.full(n, np.nan, f32)
        # the blob box's width and height over its length (zoom-invariant; 1: the box is not reported)
        self.box_ratio_x, self.box_ratio_y = np.ones(n, f32), np.ones(n, f32)
        self.zoom = np.ones(n, f32)  # the zoom of the last update
        self.misses = np.zeros(n, dtype=np.int64)
        self.frames = np.zeros(n, dtype=np.int64)  # frames since the last update
        self.state = np.full(n, int(TrackerState.IDLE), dtype=np.int64)
        self._rows = np.arange(n)
        self._prediction: tuple | None = None  # (idx, frames, pitch, yaw) of the last `predict`
        # the gate's coarsest binning by the target's length: sizes from which each binning keeps min_target_px
        # (float32, as the lengths are compared)
        self._size_steps = np.array([b * self.cfg.min_target_px for b in BINNINGS[1:]], dtype=np.float32)
        assert BINNINGS == (1, 2, 4, 8), "gate() counts the binning's steps of a factor two"
        self._binnings = np.array(BINNINGS, dtype=np.float32)

    def designate(self, idx: np.ndarray | slice, gimbal: np.ndarray) -> None:
        """New tracks at the image centre of cameras `gimbal` [k, 4] (the operator's box; size unknown)."""
        pitch, yaw = geo.pixel_look_angles_f32(np.zeros((gimbal.shape[0], 2)), gimbal, self.focal_per_zoom)
        c = self.cfg
        self.pitch[idx], self.yaw[idx] = pitch, yaw
        self.pitch_rate[idx] = self.yaw_rate[idx] = 0.0
        sigma = np.degrees(c.designation_half_px / c.gate_sigma / (self.focal_per_zoom * gimbal[:, 3]))
        self.sigma_pitch[idx] = self.sigma_yaw[idx] = sigma
        self.length[idx] = self.area[idx] = np.nan
        self.box_ratio_x[idx] = self.box_ratio_y[idx] = 1.0
        self.zoom[idx] = gimbal[:, 3]
        self.misses[idx] = self.frames[idx] = 0
        self.state[idx] = int(TrackerState.COASTING)
        self._prediction = None

    # -- one frame ---------------------------------------------------------------------------------------------
    def predict(
        self, idx: np.ndarray | slice, gimbal: np.ndarray, axes: geo.Axes | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The next frame's prediction for tracks `idx` seen by cameras `gimbal` [k, 4] (counts the frame; `axes`:
        geo.camera_axes_f32(gimbal) when the caller has them): (centroid_px [k, 2], in_front [k], sigma_px [k],
        length_px [k] (NaN: unknown), area_px [k])."""
        self.frames[idx] += 1
        frames = self.frames[idx].astype(np.float32)
        c = self.cfg
        pitch = self.pitch[idx] + self.pitch_rate[idx] * frames
        yaw = self.yaw[idx] + self.yaw_rate[idx] * frames
        self._prediction = (idx, frames, pitch, yaw)  # what `update` of the same tracks predicts again
        centroid, front = geo.look_angles_pixel_f32(pitch, yaw, gimbal, self.focal_per_zoom, axes)
        if c.search_centre != "prediction":  # a search reads around the image centre, where the controller points
            searching = (self.state[idx] == _SEARCHING) & c.searches_at_centre(self.misses[idx])
            centroid[searching] = 0.0
            front = front | searching
        sigma = np.maximum(self.sigma_pitch[idx], self.sigma_yaw[idx])
        growth = np.float32(c.miss_growth_deg) * (frames - 1)
        zoom = gimbal[:, 3].astype(np.float32)
        sigma_px = np.sqrt(sigma * sigma + growth * growth) * np.float32(np.pi / 180.0 * self.focal_per_zoom) * zoom
        scale = zoom / self.zoom[idx]
        return (
            centroid,
            front,
            np.maximum(sigma_px, c.min_sigma_px),
            self.length[idx] * scale,
            self.area[idx] * (scale * scale),
        )

    def gate(
        self,
        idx: np.ndarray | slice,
        centroid_px: np.ndarray,
        front: np.ndarray,
        sigma_px: np.ndarray,
        length_px: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The region each track reads and its binning: (gate [k, 4] x0, y0, x1, y1 in absolute pixels, binning [k],
        valid [k]: the prediction is in front of the camera and the gate holds pixels of the image)."""
        c, cam = self.cfg, self.cam
        w, h = np.float32(cam.image_width_px), np.float32(cam.image_height_px)
        size = np.where(np.isnan(length_px), np.float32(0.0), length_px)
        spread = c.gate_sigma * sigma_px + c.ring_px
        half_x = np.maximum(spread + 0.5 * size * self.box_ratio_x[idx], c.min_gate_half_px)
        half_y = np.maximum(spread + 0.5 * size * self.box_ratio_y[idx], c.min_gate_half_px)
        cx, cy = centroid_px[:, 0] + w * np.float32(0.5), centroid_px[:, 1] + h * np.float32(0.5)
        x0, y0, x1, y1 = _clipped(cx, cy, half_x, half_y, w, h)
        # the coarsest binning that keeps the target min_target_px long (1 while its size is unknown) ...
        # (BINNINGS are 1, 2, 4, 8: the binning is BINNINGS[the number of steps passed])
        steps = self._size_steps
        coarsest = self._binnings.take(_count(size >= steps[0], size >= steps[1], size >= steps[2]))
        budget = np.where(self.state[idx] == _SEARCHING, np.float32(c.search_pixel_budget), np.float32(c.pixel_budget))
        # ... and no finer than the budget allows: the finest binning whose pixels fit, else that coarsest one
        pixels = (x1 - x0) * (y1 - y0)
        fits = self._binnings.take(_count(pixels > budget, pixels > budget * 4, pixels > budget * 16))
        binning = np.minimum(fits, coarsest)
        over = np.flatnonzero(pixels > budget * binning * binning)
        if over.size:  # shrink to the budget at that binning
            half = 0.5 * np.sqrt(budget[over]) * binning[over]
            shrunk = _clipped(cx[over], cy[over], half, half, w, h)
            for edge, values in zip((x0, y0, x1, y1), shrunk):
                edge[over] = values
        valid = front & (x1 > x0) & (y1 > y0)
        gate = np.empty((4, size.shape[0]), dtype=np.float32).T  # [k, 4] with contiguous columns
        inv = np.float32(1.0) / binning
        # whole binned pixels that cover the gate
        for column, edge, rounding in ((0, x0, np.floor), (1, y0, np.floor), (2, x1, np.ceil), (3, y1, np.ceil)):
            out = gate[:, column]
            rounding(np.multiply(edge, inv, out=out), out=out)
            out *= binning
        return gate, binning, valid

    def update(
        self,
        idx: np.ndarray | slice,
        detected: np.ndarray,
        centroid_px: np.ndarray,
        area_px: np.ndarray,
        gimbal: np.ndarray,
        axes: geo.Axes | None = None,
        box_px: np.ndarray | None = None,
    ) -> None:
        """The frame's outcome for tracks `idx` (after `predict`): where `detected` [k], their target at
        `centroid_px` [k, 2] with `area_px` [k] (and its box's width and height `box_px` [k, 2], when known) updates
        the track; elsewhere the frame is a miss."""
        c = self.cfg
        prediction, self._prediction = self._prediction, None
        misses = self.misses[idx]
        # only the detected tracks' filters change, and a frame finds few of them (a fifth of the rows in training):
        # their measurement (two arctangents each) is worked out for them alone
        hit = np.flatnonzero(detected)
        if hit.size:
            if prediction is not None and prediction[0] is idx:  # the tracks `predict` has just predicted
                predicted = tuple(values[hit] for values in prediction[1:])
            else:
                predicted = (self.frames[idx][hit].astype(np.float32), None, None)
            self._measure(
                self._rows[idx][hit],
                predicted,
                misses[hit],
                centroid_px[hit],
                area_px[hit],
                gimbal[hit],
                None if axes is None else tuple(tuple(a[hit] for a in column) for column in axes),
                None if box_px is None else box_px[hit],
            )
        missed = ~detected
        misses = (misses + 1) * missed  # integers: the products are where(detected, 0, misses + 1) exactly
        self.misses[idx] = misses
        if isinstance(idx, slice):
            self.frames[idx] *= missed
        else:
            self.frames[idx] = self.frames[idx] * missed
        # TRACKING where detected (its misses are 0), else COASTING while misses <= coast_frames, else SEARCHING
        self.state[idx] = _STATES.take((misses <= c.coast_frames).view(np.int8) + detected.view(np.int8))

    def _measure(
        self,
        tracks: np.ndarray,
        predicted: tuple[np.ndarray, np.ndarray | None, np.ndarray | None],
        misses: np.ndarray,
        centroid_px: np.ndarray,
        area_px: np.ndarray,
        gimbal: np.ndarray,
        axes: geo.Axes | None,
        box_px: np.ndarray | None,
    ) -> None:
        """The α-β update of the detected tracks `tracks` (indices) with their reports; `predicted`: the frames since
        their last update (float32) and, when `predict` has them, their predicted pitch and yaw (else None)."""
        c = self.cfg
        pitch_m, yaw_m = geo.pixel_look_angles_f32(centroid_px, gimbal, self.focal_per_zoom, axes)
        frames = predicted[0]
        per_frame = np.maximum(frames, np.float32(1.0))
        searched = misses > c.coast_frames  # re-acquired after a search: the old prediction says little
        any_searched = searched.any()
        alpha, beta, memory = np.float32(c.alpha), np.float32(c.beta), np.float32(c.innovation_memory)
        for angle, rate, sigma, measured, prediction, wrap in (
            (self.pitch, self.pitch_rate, self.sigma_pitch, pitch_m, predicted[1], False),
            (self.yaw, self.yaw_rate, self.sigma_yaw, yaw_m, predicted[2], True),
        ):
            old_rate, old_sigma = rate[tracks], sigma[tracks]
            if prediction is None:
                prediction = angle[tracks] + old_rate * frames
            innovation = measured - prediction
            if wrap:
                innovation = _wrap(innovation)
            new_angle = prediction + alpha * innovation
            new_rate = old_rate + beta * innovation / per_frame
            new_sigma = np.sqrt((1 - memory) * old_sigma * old_sigma + memory * innovation * innovation)
            if any_searched:
                new_angle = np.where(searched, prediction + innovation, new_angle)
                new_rate = np.where(searched, old_rate, new_rate)
                new_sigma = np.where(searched, np.maximum(old_sigma, np.abs(innovation)), new_sigma)
            angle[tracks] = _wrap(new_angle) if wrap else new_angle
            rate[tracks] = new_rate
            sigma[tracks] = new_sigma
        self.area[tracks] = area_px
        length = np.sqrt(area_px * np.float32(2.5))
        self.length[tracks] = length
        if box_px is not None:
            safe = np.maximum(length, np.float32(1e-6))
            self.box_ratio_x[tracks] = box_px[:, 0] / safe
            self.box_ratio_y[tracks] = box_px[:, 1] / safe
        self.zoom[tracks] = gimbal[:, 3]

    def no_frame(self, idx: np.ndarray) -> None:
        """Tracks `idx` (indices) got no frame (the signal is lost): a frame that counts as a miss."""
        self._prediction = None
        self.frames[idx] += 1
        self.misses[idx] += 1
        self.state[idx] = np.where(
            self.misses[idx] <= self.cfg.coast_frames, int(TrackerState.COASTING), int(TrackerState.SEARCHING)
        )


_SEARCHING = int(TrackerState.SEARCHING)  # a plain int: numpy compares with an IntEnum member ~3x slower
# the state after a frame by (misses <= coast_frames) + detected
_STATES = np.array([TrackerState.SEARCHING, TrackerState.COASTING, TrackerState.TRACKING], dtype=np.int64)


def _wrap(angle_deg: np.ndarray) -> np.ndarray:
    """kurl_msgs.geometry.wrap_deg with a floor instead of a modulo (several times faster in numpy)."""
    f32 = np.float32
    return angle_deg - f32(360.0) * np.floor((angle_deg + f32(180.0)) * f32(1.0 / 360.0))


def _clipped(
    cx: np.ndarray, cy: np.ndarray, half_x: np.ndarray, half_y: np.ndarray, w: np.float32, h: np.float32
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The region floor(c - half) .. ceil(c + half) clipped to the image: (x0, y0, x1, y1), [k] each."""
    zero = np.float32(0.0)
    x0, y0, x1, y1 = cx - half_x, cy - half_y, cx + half_x, cy + half_y
    for edge, rounding, clip, limit in (
        (x0, np.floor, np.maximum, zero),
        (y0, np.floor, np.maximum, zero),
        (x1, np.ceil, np.minimum, w),
        (y1, np.ceil, np.minimum, h),
    ):
        clip(rounding(edge, out=edge), limit, out=edge)
    return x0, y0, x1, y1


def _count(*conditions: np.ndarray) -> np.ndarray:
    """How many of the boolean arrays hold, per element (int8)."""
    total = conditions[0].view(np.int8).copy()
    for condition in conditions[1:]:
        total += condition.view(np.int8)
    return total
