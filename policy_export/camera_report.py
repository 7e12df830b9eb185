"""What the camera's tracker reports in the world model, one frame at a time: the simulator's side of the tracker.

The track (prediction, gate, binning, α-β update, states) is policy_export.tracker_model's and reads no truth. This
module is where the truth meets it, as the rendered pixels meet the real tracker in the full simulator:

* No frame (a signal loss): a miss.
* A frame: the gate is read only if the prediction is in front of the camera and the gate holds image pixels. The
  detection model (policy_export.detection) gives P(the vehicle), P(something else) for this gate, this geometry and
  the ground the vehicle drives on (the simulator's own ground texture, as it renders it); a
  vehicle whose centroid lies more than `GATE_REACH` vehicle lengths outside the gate is not in the pixels read.
* Frames of one scene are not independent draws: the outcome is drawn from u = Φ(√ρ·η + √(1−ρ)·ε), ε the frame's,
  η the track's scene latent (AR(1), SCENE_TIME_S) and ρ the detection model's measured persistence; each frame keeps
  the model's probabilities, and a scene the tracker finds hard stays hard for a while (as the rendered one does).
* A track that holds something else (clutter it took, a static ground object) keeps it while the object is in its
  gate and the detector finds it again (the model's hold probability); only otherwise is the frame drawn afresh.
* The report: the vehicle's centroid, area and blob box from the report model (around the geometric centroid and
  four-point area, with the scene's residuals drawn once per track, and the area's own noise and drops drawn per
  frame; the area follows the size the track expects), or the other object's pixel and the track's
  expected area and shape; the track is updated with it (the box sizes its next gate, as the blob's box sizes the
  real tracker's). Nothing: a miss.

`tracked` (the report is the vehicle) is the frame's score, as sim_bridge.simulator scores the real tracker's.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kurl_msgs import geometry as geo
from kurl_msgs.config import KurlConfig
from policy_export.detection import FEATURE_NAMES, detection_features, length_shortfall, view_terms
from policy_export.tracker_model import TrackerModel
from sim_bridge.render import ground_albedo

GATE_REACH = 0.5  # vehicle lengths: a centroid this far outside the gate still leaves part of its blob inside
# the scene's share of a frame's outcome (the detection model's persistence ρ) drifts as the vehicle drives over other
# ground and turns: an AR(1) latent of this time constant (an assumption: the data set measures adjacent frames only)
SCENE_TIME_S = 2.0
MARGIN = FEATURE_NAMES.index("margin")


@dataclass
class Report:
    """The tracker's report on one frame of environments `rows` (None: all)."""

    reported: np.ndarray  # [k] a detection (the observation's flag f)
    centroid: np.ndarray  # [k, 2] its centroid, px from the image centre
    area: np.ndarray  # [k] px
    tracked: np.ndarray  # [k] the detection is the vehicle


class CameraReports:
    """The trackers of N environments and what they hold; draws each frame's outcome with its own random stream."""

    def __init__(self, n: int, cfg: KurlConfig, detection: object, rng: np.random.Generator) -> None:
        self.cfg, self.detection, self.rng = cfg, detection, rng
        self.tracker = TrackerModel(n, cfg.camera)
        self.holds_other = np.zeros(n, dtype=bool)  # the track is on something other than the vehicle ...
        self.other_pos = np.zeros((n, 3))  # ... at this ground point
        self.gate = np.zeros((n, 4))  # the region each track read in its last frame, where gate_valid
        self.gate_valid = np.zeros(n, dtype=bool)
        # the scene's residuals of the report model (area, centroid x, y), standard normal, drawn once per track
        self.residual = np.zeros((n, 3))
        self.scene_latent = np.zeros(n)  # η (module docstring)
        period = cfg.time.control_period_s
        self.scene_memory = float(np.exp(-period / SCENE_TIME_S))
        cam = cfg.camera
        self.half = (cam.image_width_px / 2.0, cam.image_height_px / 2.0)
        self.rows = np.arange(n)

    def designate(self, idx: np.ndarray, gimbal: np.ndarray) -> None:
        self.tracker.designate(idx, gimbal)
        self.holds_other[idx] = False
        self.residual[idx] = self.rng.standard_normal((len(self.rows[idx]), 3))
        self.scene_latent[idx] = self.rng.standard_normal(len(self.rows[idx]))

    def frame(
        self,
        idx: np.ndarray | slice,
        gimbal: np.ndarray,
        offset: np.ndarray,
        area: np.ndarray,
        lost: np.ndarray,
        cam_pos: np.ndarray,
        pointing: np.ndarray,
        rel: np.ndarray,
        heading: np.ndarray,
    ) -> Report:
        """One frame of environments `idx`: the gimbal's encoder states [k, 4], the vehicle's true image (centroid
        [k, 2], four-point area [k]), the signal loss [k], the camera's position [k, 3] and true pointing [k, 3]
        (vibration included), the vehicle's position relative to the camera [k, 3] float32 and its heading [k]
        (rad)."""
        if lost.all():  # no video anywhere: every track misses the frame
            k = lost.shape[0]
            rows = self.rows[idx]
            self.tracker.no_frame(rows)
            self.gate_valid[rows] = False
            return Report(
                np.zeros(k, dtype=bool),
                np.zeros((k, 2), dtype=np.float32),
                np.zeros(k, dtype=np.float32),
                np.zeros(k, dtype=bool),
            )
        # every row is read, the ones without video as frames with nothing in them: a few wasted rows cost less than
        # gathering the others (a training batch has some environment in a loss window at almost every step)
        return self._read(
            idx, gimbal, offset, area, cam_pos, pointing, rel, heading, np.flatnonzero(lost) if lost.any() else None
        )

    def _read(
        self,
        sub: np.ndarray | slice,
        gimbal: np.ndarray,
        offset: np.ndarray,
        area: np.ndarray,
        cam_pos: np.ndarray,
        pointing: np.ndarray,
        rel: np.ndarray,
        heading: np.ndarray,
        lost: np.ndarray | None,
    ) -> Report:
        """The frames of tracks `sub`; the rows `lost` (indices; None: none) got no video: their tracks read nothing
        and miss the frame (as TrackerModel.no_frame). What the detector would find is computed where a gate is read
        (the others find nothing), the report of the vehicle for every row and picked where it was found."""
        tracker, det, cfg = self.tracker, self.detection, self.cfg
        k = gimbal.shape[0]
        axes = geo.camera_axes_f32(gimbal)  # the encoders' pointing: the prediction's and the update's
        centroid, front, sigma_px, length, expected_area = tracker.predict(sub, gimbal, axes)
        gate, binning, valid = tracker.gate(sub, centroid, front, sigma_px, length)
        if lost is not None:
            valid[lost] = False
        _put_rows(self.gate, sub, gate, lost)  # a frame without video keeps the last gate
        self.gate_valid[sub] = valid
        slant = np.sqrt(rel[:, 0] ** 2 + rel[:, 1] ** 2 + rel[:, 2] ** 2)
        residual = self.residual[sub]
        px_per_m = (tracker.focal_per_zoom * gimbal[:, 3]) / slant
        # where a gate is read: the vehicle's blob as the tracker would measure it (its area, and its box: what the
        # gate must hold) and the detection model's features
        r = product_rows(valid)
        binning_r, area_r, length_r = binning[r], area[r], length[r]
        view = view_terms(rel[r], heading[r])
        shortfall = length_shortfall(length_r, px_per_m[r] * np.float32(cfg.target.length_m))
        rows_r = binning_r.shape[0]
        frame_term = det.frame_term(binning_r, self.rng.standard_normal(rows_r), self.rng.random((rows_r, 2)))
        vehicle_area_r = det.area(area_r, binning_r, view, ~np.isnan(length_r), residual[r, 0], shortfall, frame_term)
        vehicle_box_r = det.box(np.sqrt(vehicle_area_r * np.float32(2.5)), binning_r, view)
        centre = det.centroid(offset[r], px_per_m[r], None)
        albedo = ground_albedo(cam_pos[r, 0] + rel[r, 0], cam_pos[r, 1] + rel[r, 1])  # under the vehicle
        features_r = detection_features(
            gimbal[r, 3],
            slant[r],
            area_r,
            length_r,
            gate[r],
            binning_r,
            centre,
            vehicle_box_r,
            albedo,
            tracker.focal_per_zoom,
            self.half,
            cfg.target.length_m,
        )
        if isinstance(r, slice):
            features, vehicle_area, vehicle_box = features_r, vehicle_area_r, vehicle_box_r
        else:  # the network over every row (each row's output is its own; the products round as for the whole batch)
            features = np.zeros((len(FEATURE_NAMES), k), dtype=np.float32).T
            features[r] = features_r
            vehicle_area, vehicle_box = np.zeros(k, dtype=vehicle_area_r.dtype), np.zeros((k, 2), dtype=np.float32)
            vehicle_area[r], vehicle_box[r] = vehicle_area_r, vehicle_box_r
        p_vehicle, p_other = det.outcome_probabilities(features)
        p_vehicle = np.where(valid & (features[:, MARGIN] > -GATE_REACH), p_vehicle, 0.0)
        u = self._outcome_draw(sub, k, r, lost)
        vehicle = u < p_vehicle
        other = valid & ~vehicle & (u < p_vehicle + p_other)
        out_centroid = det.centroid(offset, px_per_m, residual[:, 1:])
        holds = self.holds_other[sub]
        fresh = other
        if holds.any():  # a track on something else keeps it while it is in the gate and found again
            h = np.flatnonzero(holds & valid)
            seen, inside = self._project(
                self.other_pos[self.rows[sub][h]], cam_pos[h], pointing[h], gimbal[h, 3], gate[h]
            )
            keep = inside & (self.rng.random(h.size) < det.holds(gimbal[h, 3]))
            kept = h[keep]
            vehicle[kept], other[kept], out_centroid[kept] = False, True, seen[keep]
            fresh = other.copy()
            fresh[kept] = False
        f = np.flatnonzero(fresh)
        if f.size:  # something else in the gate took the track: a point of the gate, a ground object
            pixel = self.rng.uniform(gate[f, :2], gate[f, 2:]) - np.array(self.half)
            out_centroid[f] = pixel
            self.other_pos[self.rows[sub][f]] = self._ground_points(pixel, cam_pos[f], pointing[f], gimbal[f, 3])
        self.holds_other[sub] = (holds | other) & ~vehicle
        out_area = np.where(vehicle, vehicle_area, np.where(np.isnan(expected_area), area, expected_area))
        seen_any = vehicle | other
        # the box the next gate is sized by: the vehicle's blob's, or (something else) the track's own shape
        box = vehicle_box
        o = np.flatnonzero(other)
        if o.size:
            out_length = np.sqrt(out_area[o] * np.float32(2.5))
            box[o, 0] = out_length * tracker.box_ratio_x[sub][o]
            box[o, 1] = out_length * tracker.box_ratio_y[sub][o]
        tracker.update(sub, seen_any, out_centroid, out_area, gimbal, axes, box_px=box)
        if lost is not None:
            out_centroid[lost] = 0.0  # nothing reported without video
        return Report(seen_any, out_centroid, np.where(seen_any, out_area, np.float32(0.0)), vehicle)

    def _outcome_draw(
        self, sub: np.ndarray | slice, k: int, read: np.ndarray | slice, lost: np.ndarray | None = None
    ) -> np.ndarray:
        """u [k], uniform on (0, 1) for each frame, shared by a scene's frames as the detection model's persistence
        says (module docstring), at the rows `read` (indices or a slice: those whose gate is read, and any others); 1
        (a draw that finds nothing) at the others, which skip Φ (most rows in training: their tracks are searching).
        The rows `lost` (indices) have no frame: they draw nothing and keep their scene latent (their u is
        meaningless)."""
        rho, memory = self.detection.persistence_rho, self.scene_memory
        if lost is None:
            scene, shot = self.rng.standard_normal(k), None
        else:  # the framed rows' draws, in the same order as if only they were drawn for
            framed = np.ones(k, dtype=bool)
            framed[lost] = False
            scene, shot = np.zeros(k), np.zeros(k)
            scene[framed] = self.rng.standard_normal(k - lost.size)
        eta = memory * self.scene_latent[sub] + np.sqrt(1.0 - memory * memory) * scene
        _put_rows(self.scene_latent, sub, eta, lost)
        if shot is None:
            shot = self.rng.standard_normal(k)
        else:
            shot[framed] = self.rng.standard_normal(k - lost.size)
        if isinstance(read, slice):
            return _normal_cdf(np.sqrt(rho) * eta + np.sqrt(1.0 - rho) * shot)
        u = np.ones(k)
        u[read] = _normal_cdf(np.sqrt(rho) * eta[read] + np.sqrt(1.0 - rho) * shot[read])
        return u

    def _project(
        self, points: np.ndarray, cam_pos: np.ndarray, pointing: np.ndarray, zoom: np.ndarray, gate: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Ground points [h, 3] in the image (px from its centre) and whether they lie in the gates [h, 4]."""
        rel = (points - cam_pos).astype(np.float32)
        offset, front = geo.world_pixel_f32(
            (rel[:, 0], rel[:, 1], rel[:, 2]), _camera(pointing, zoom), self.tracker.focal_per_zoom
        )
        x, y = offset[:, 0] + self.half[0], offset[:, 1] + self.half[1]
        inside = front & (x >= gate[:, 0]) & (x < gate[:, 2]) & (y >= gate[:, 1]) & (y < gate[:, 3])
        return offset, inside

    def _ground_points(
        self, pixel: np.ndarray, cam_pos: np.ndarray, pointing: np.ndarray, zoom: np.ndarray
    ) -> np.ndarray:
        """The ground points [f, 3] seen at pixel offsets [f, 2] (one far down the ray where it misses the ground)."""
        dx, dy, dz = (
            d.astype(np.float64)
            for d in geo.pixel_direction_f32(pixel, _camera(pointing, zoom), self.tracker.focal_per_zoom)
        )
        down = dz > 1e-6  # NED: the ray must point down to meet the ground (z = 0) below the camera
        t = np.where(down, -cam_pos[:, 2] / np.where(down, dz, 1.0), 1e4)
        return cam_pos + t[:, None] * np.stack([dx, dy, dz], axis=1)


SUBSET_MIN_ROWS = 1024  # below this, evaluating the rows that matter costs more in gathers than it saves
SUBSET_MAX_SHARE = 0.75


def product_rows(mask: np.ndarray) -> np.ndarray | slice:
    """The rows worth evaluating where only those in `mask` [k] matter: slice(None) (every row) for a small batch or
    most of one, else their indices, and another where that leaves one row of several: numpy runs a matrix product
    over a batch of one as a matrix-vector product, which rounds differently from a column of a larger batch. For
    the small products evaluated on such rows (the SRM's, the report model's box) every row of a batch of two or more
    rounds as in any other batch to a unit in the last place, and on many CPUs bit for bit (OpenBLAS picks its kernel
    at run time; tests/test_world_model.py checks); the detection network's does not (its kernel's column blocks
    depend on the batch), so it runs over every row."""
    k = mask.shape[0]
    if k < SUBSET_MIN_ROWS:
        return slice(None)
    rows = np.flatnonzero(mask)
    if rows.size > SUBSET_MAX_SHARE * k:
        return slice(None)
    if rows.size < 2:
        rows = np.sort(np.r_[rows, [i for i in range(3) if i not in rows][: 2 - rows.size]]).astype(np.intp)
    return rows


def _camera(pointing: np.ndarray, zoom: np.ndarray) -> np.ndarray:
    """np.c_[pointing, zoom] [k, 4] (pitch, yaw, roll, zoom), without np.c_'s per-call cost."""
    camera = np.empty((zoom.shape[0], 4))
    camera[:, :3], camera[:, 3] = pointing, zoom
    return camera


def _put_rows(array: np.ndarray, sub: np.ndarray | slice, values: np.ndarray, keep: np.ndarray | None) -> None:
    """array[sub] = values, except that the rows `keep` (indices into `sub`; None: none) keep their own."""
    if keep is None:
        array[sub] = values
    elif isinstance(sub, slice):  # few rows to keep: save and restore them rather than masking every row
        view = array[sub]
        kept = view[keep]
        view[...] = values
        view[keep] = kept
    else:
        rows = np.delete(sub, keep)
        array[rows] = np.delete(values, keep, axis=0)


def _normal_cdf(x: np.ndarray) -> np.ndarray:
    """Φ(x) [N] (Abramowitz and Stegun 7.1.26 for erf: |error| < 1.5e-7), numpy has no erf."""
    # in place, in the order of t·(a1 + t·(a2 + t·(a3 + t·(a4 + t·a5)))) and 1 − poly·e^(−z²)
    z = np.abs(x)
    z *= 1.0 / np.sqrt(2.0)
    t = np.multiply(z, 0.3275911)
    t += 1.0
    np.divide(1.0, t, out=t)
    poly = t * 1.061405429
    for a in (-1.453152027, 1.421413741, -0.284496736, 0.254829592):
        poly += a
        poly *= t
    np.multiply(z, z, out=z)
    np.negative(z, out=z)
    poly *= np.exp(z, out=z)
    erf = np.subtract(1.0, poly, out=poly)
    out = np.where(x >= 0.0, erf, -erf)
    out += 1.0
    out *= 0.5
    return out
