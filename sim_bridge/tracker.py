"""The camera payload's tracker: it finds the target in the pixels of the camera frame, as a gimbal camera's own
video tracker does, and is what the camera state reports.

Its inputs are only what a payload has: the pixels of the regions it asks the camera for (`FrameGrabber`: a region
and a binning in, pixels out), the gimbal's own telemetry (encoder angles and zoom) and its own history. It never
sees where the target really is.

Each frame:

1. **Prediction and gate.** The target's line of sight is kept as level-frame angles with an α-β filter (the gimbal
   is earth-stabilised: encoder angles plus the pixel offset give the line of sight). Its prediction for this frame,
   seen through the gimbal's current pointing and zoom, is where the gate is centred: so the gate follows the camera's
   own pan, tilt and zoom and the target's image motion. The gate's half-size is k·σ of the prediction error (learnt
   from the innovations, grown every missed frame) plus half the target's predicted size.
2. **Resolution.** The gate is read at the coarsest binning that keeps the target at least `min_target_px` long in
   binned pixels, and coarser still if the gate's pixels would exceed the frame's budget (then the gate shrinks to the
   budget at the coarsest binning the target allows). A wide search is affordable this way; a small target is not
   searched for at a resolution it cannot be seen at.
3. **Detection** (a constant-false-alarm-rate matched filter): contrast = the frame smoothed at the target's scale
   minus a local background; divided by its robust σ (clutter and noise together); a Neyman-Pearson threshold τ with
   P_fa per frame = n·(1 − Φ(τ)) over the n gate pixels; connected blobs above τ/2 whose peak passes τ and whose
   polarity is the target's are the candidates.
4. **Association.** The candidate nearest the prediction (within the gate, and of a size within a factor of four of
   the predicted one) is the target: a vehicle passing through the gate can take the track, as on a real payload.
   A vehicle that merges with the target into one blob pulls the track towards itself unless merges are recognised
   (`TrackerConfig.merge_area_ratio`, off by default): then the track follows its prediction through the merge.
5. **Measurement.** Centroid (contrast-weighted) and area of the blob at half its peak contrast, on the pixels the
   gate was read at (a binned blob's area counts b² pixels each). A full-resolution window around the blob, with a
   background ring, is the recognizer's region proposal: p̄ is computed on it (`recognize`) while the controller
   decides; it is cut from the gate's pixels when those are full resolution, read from the camera when not.
6. **States**: TRACKING (detected this frame), COASTING (missed for up to `coast_frames`; the gate follows the
   prediction and grows), SEARCHING (missed for longer: the gate keeps growing up to the whole frame, read at the
   resolution the budget allows). A frame that does not arrive (the signal is lost) is a miss.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from statistics import NormalDist

import cv2
import numpy as np

from kurl_msgs import geometry as geo
from kurl_msgs.config import CameraConfig
from kurl_msgs.wire import TrackerState
from sim_bridge.recognizer import Recognizer
from sim_bridge.render import BINNINGS, PixelRegion

FrameGrabber = Callable[[PixelRegion, int], np.ndarray]
"""(region in the binned image's pixel indices, binning) → the camera's pixels of that region (uint8 [h, w])."""

_NORMAL = NormalDist()
SEARCH_CENTRES = ("prediction", "boresight", "alternate")


@dataclass(frozen=True)
class TrackerConfig:
    false_alarms_per_frame: float = 1e-3  # the detector's Neyman-Pearson budget over the pixels it reads
    gate_sigma: float = 4.0  # gate half-size in σ of the prediction error
    min_gate_half_px: int = 12
    ring_px: int = 6  # background border the gate keeps around the target's predicted extent
    coast_frames: int = 5  # misses before the tracker calls it a search
    miss_growth_deg: float = 0.03  # prediction σ added per missed frame (the target's unknown manoeuvre)
    pixel_budget: int = 24_576  # pixels the detector reads per frame (the gate at its binning) ...
    search_pixel_budget: int = 98_304  # ... and while searching
    min_target_px: float = 6.0  # the target's length in binned pixels the detector still finds it at
    # The operator's box at the image centre that starts a track, 2 × this wide. 32 mends a first frame that starts
    # the track on another vehicle (5 of the Kalman-PID's 300 validation episodes among three), but every later
    # gate moves a little, and the limit collapsed in 2 of the evaluation's 80 such episodes
    # (docs/tracking_investigations.md).
    designation_half_px: int = 64
    size_ratio_limit: float = 4.0  # a candidate of more than this factor off the predicted area is not the target
    # Where a search (SEARCHING) centres its gate: "prediction", the α-β prediction (the rate learnt before the miss
    # carried on); "boresight", the image centre, where the controller points at its own estimate of the target;
    # "alternate", the two frame by frame (the prediction on odd misses), each gate sized and read by the same rules.
    # The prediction walks away from a target the controller keeps centred when the rate it carries was learnt under
    # vibration; the centre never finds a target the controller did not point at (the PID holds its pointing through a
    # signal loss: its Ro on the paper's protocol 0.56 to 76 % at the centre). A payload's tracker cannot know which
    # of the two holds.
    search_centre: str = "prediction"
    # Merges: a vehicle seen beside the target and then one blob more than `merge_area_ratio` times the predicted area
    # that covers where both should be is the two merged (one passing the other): its centroid lies between them, and
    # a filter updated with it follows the pair and, when they part, takes whichever is nearer. With a ratio set, the
    # track reports and follows its own prediction (when the blob holds it) through up to `coast_frames` such frames,
    # keeping the size it had, then takes the blob again. A neighbour is a blob of the last update (the last frame not
    # taken for a merge) of at least `merge_neighbour_share` of the target's area, remembered where it was relative to
    # the target (clutter, under vibration, is smaller; a blob the vibration's blur has grown has none). None: every
    # associated blob updates the track (the default).
    merge_area_ratio: float | None = None
    merge_neighbour_share: float = 0.5
    alpha: float = 0.6  # α-β filter on the line of sight's angles
    beta: float = 0.2
    innovation_memory: float = 0.2  # weight of each new innovation in the prediction-error variance
    min_sigma_px: float = 1.5  # the prediction error's floor, in pixels at the current zoom
    fine_margin_px: int = 8  # background ring around the measured blob (the recognizer's ring and the blur)

    def __post_init__(self) -> None:
        if self.search_centre not in SEARCH_CENTRES:
            raise ValueError(f"search_centre must be one of {SEARCH_CENTRES}, not {self.search_centre!r}")
        if self.merge_area_ratio is not None and not self.merge_area_ratio > 1.0:
            raise ValueError(
                f"merge_area_ratio must be > 1 (a blob larger than the predicted area), not {self.merge_area_ratio}"
            )

    def searches_at_centre(self, misses: int | np.ndarray) -> bool | np.ndarray:
        """Whether a search frame after `misses` misses centres its gate on the image centre (element-wise for the
        world model's tracks)."""
        return self.search_centre == "boresight" or (self.search_centre == "alternate" and misses % 2 == 0)


@dataclass(frozen=True)
class Detection:
    """The target as the tracker measured it, in full-resolution pixels."""

    centroid_px: tuple[float, float]  # from the image centre, x right, y down
    area_px: float  # blob pixels at half its peak contrast
    box: PixelRegion  # the blob's bounding box (absolute pixel indices)
    peak_z: float  # matched-filter peak in units of the clutter σ


@dataclass(frozen=True)
class TrackReport:
    state: TrackerState
    detection: Detection | None
    gate: PixelRegion | None  # where it looked this frame (absolute full-resolution pixels), None without a frame
    binning: int
    predicted_length_px: float | None = None  # the target's length it expected in this frame (None: not known yet)


@dataclass
class _Track:
    # (pitch, yaw) pairs of Python floats: a frame's filter arithmetic is a few dozen operations on them
    angles_deg: tuple[float, float]  # line of sight at the last update
    rate_deg: tuple[float, float]  # per frame
    sigma_deg: tuple[float, float]  # prediction error σ, learnt from the innovations
    length_px: float | None  # target's length (√area·√2.5, the vehicle's aspect) at `zoom`; None until measured
    area_px: float | None
    extent_px: tuple[float, float] | None  # the blob's box (width, height) at `zoom`
    zoom: float
    polarity: float = 0.0  # sign of the target's contrast (0: not known yet)
    misses: int = 0
    frames: int = field(default=0)  # frames since the last update (1 on the next frame)
    merged: int = 0  # frames followed on the prediction since the last update, the blob merged (merge_area_ratio)
    # the other vehicle-sized blobs of the last update: offsets (x, y) from the target, full-resolution px at `zoom`
    neighbours: tuple[tuple[float, float], ...] = ()


@dataclass(frozen=True)
class _Prediction:
    centroid_px: np.ndarray | None  # offset from the image centre; None: behind the camera
    sigma_px: float
    length_px: float | None  # the target's expected length, area and box at this zoom (None until measured)
    area_px: float | None
    extent_px: tuple[float, float] | None
    zoom_scale: float = 1.0  # this frame's image scale over the last update's (the zoom's ratio)


@dataclass
class _Candidate:
    centroid: tuple[float, float]  # in the region's own pixels (binned)
    box: tuple[int, int, int, int]  # x, y, w, h in the region's own pixels
    area: float  # region pixels
    peak_z: float
    polarity: float


@functools.lru_cache(maxsize=256)  # a pure function of the gate's size: the same few sizes recur frame after frame
def detection_threshold(false_alarms_per_frame: float, pixels: int) -> float:
    """τ with pixels·(1 − Φ(τ)) = false_alarms_per_frame: a Neyman-Pearson test per pixel at that frame rate."""
    return _NORMAL.inv_cdf(1.0 - false_alarms_per_frame / max(pixels, 1))


class CameraTracker:
    """Detection in a gate around its own prediction, coasting and search, from pixels and gimbal telemetry only."""

    def __init__(
        self, cam: CameraConfig, cfg: TrackerConfig | None = None, recognizer: Recognizer | None = None
    ) -> None:
        self.cam = cam
        self.cfg = cfg or TrackerConfig()
        self.recognizer = recognizer or Recognizer(cam)
        self._track: _Track | None = None
        # the recognizer's proposal around the last detection: (None, pixels) or (grabber, full-resolution window)
        self._proposal: tuple[FrameGrabber | None, np.ndarray | PixelRegion] | None = None
        self.state = TrackerState.IDLE
        self._rotation_key: tuple[float, float, float] | None = None
        self._rotation_value: geo.Rows = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
        self._focal_key: float | None = None
        self._focal_value = 0.0

    # -- the track ---------------------------------------------------------------------------------------------
    def designate(self, gimbal: np.ndarray, centre_px: tuple[float, float] = (0.0, 0.0)) -> None:
        """Start a track at a pixel the operator points at (the image centre by default), size unknown."""
        g = np.asarray(gimbal, dtype=np.float64)
        angles = self._angles(centre_px, g)
        sigma = math.degrees(self.cfg.designation_half_px / self.cfg.gate_sigma / self._focal(g[3]))
        self._track = _Track(angles, (0.0, 0.0), (sigma, sigma), None, None, None, float(g[3]))
        self._proposal = None
        self.state = TrackerState.COASTING

    def process(self, grab: FrameGrabber | None, gimbal: np.ndarray) -> TrackReport:
        """One frame: `grab` reads its pixels (None: no frame arrived), `gimbal` is the encoders' [4] state."""
        track = self._track
        self._proposal = None
        if track is None:
            return TrackReport(TrackerState.IDLE, None, None, 1)
        track.frames += 1
        g = np.asarray(gimbal, dtype=np.float64)
        if grab is None:
            return self._missed(None, 1)
        prediction = self._predict(track, g)
        gate, binning = self._gate(prediction)
        if gate is None:  # the prediction is off the image: nothing to read
            return self._missed(None, 1)
        found = self._detect(grab, gate, binning, prediction, track.polarity)
        if found is None:
            return self._missed(gate, binning, prediction.length_px)
        detection, polarity, merged, neighbours = found
        if merged:  # the target is in the blob, where its prediction says: no update, the track coasts on
            track.merged += 1
        else:
            self._update(track, detection, polarity, g)
            track.neighbours = neighbours
        self.state = TrackerState.TRACKING
        return TrackReport(TrackerState.TRACKING, detection, gate, binning, prediction.length_px)

    def recognize(self) -> float:
        """p̄ of the recognizer on the last detection's window (0 when this frame had none); call it before the next
        frame, while the camera still holds this exposure."""
        if self._proposal is None:
            return 0.0
        grab, window = self._proposal
        self._proposal = None
        pixels = window if grab is None else grab(window, 1)
        return self.recognizer.probability(np.ascontiguousarray(pixels))

    def _missed(self, gate: PixelRegion | None, binning: int, predicted_length_px: float | None = None) -> TrackReport:
        track = self._track
        track.misses += 1
        self.state = TrackerState.COASTING if track.misses <= self.cfg.coast_frames else TrackerState.SEARCHING
        return TrackReport(self.state, None, gate, binning, predicted_length_px)

    # -- geometry ----------------------------------------------------------------------------------------------
    def _focal(self, zoom: float) -> float:
        """Focal length (px) at `zoom`, once per zoom (prediction, gate and update of a frame share it)."""
        zoom = float(zoom)
        if zoom != self._focal_key:
            self._focal_key, self._focal_value = zoom, geo.focal_px_of_one(zoom, self.cam)
        return self._focal_value

    def _rotation(self, gimbal: np.ndarray) -> geo.Rows:
        """Camera → level frame for the encoders' angles (once per frame: prediction and update share it)."""
        key = (float(gimbal[0]), float(gimbal[1]), float(gimbal[2]))
        if key != self._rotation_key:
            self._rotation_key = key
            self._rotation_value = geo.camera_to_world_of_one(*key)
        return self._rotation_value

    # the geometry of one line of sight in Python floats (kurl_msgs.geometry's *_of_one, bit for bit the batched forms)
    def _angles(self, offset_px: tuple[float, float], gimbal: np.ndarray) -> tuple[float, float]:
        ray = geo.pixel_ray_of_one(
            float(offset_px[0]), float(offset_px[1]), self._focal(gimbal[3]), self._rotation(gimbal)
        )
        return geo.look_angles_of_one(*ray)

    def _pixel(self, angles: tuple[float, float], gimbal: np.ndarray) -> np.ndarray | None:
        direction = geo.look_direction_of_one(*angles)
        offset, front = geo.direction_pixel_of_one(direction, self._focal(gimbal[3]), self._rotation(gimbal))
        return np.array(offset) if front else None

    def _predict(self, track: _Track, gimbal: np.ndarray) -> _Prediction:
        """Where the target should be in this frame, how sure that is, and how large it should look."""
        angles = _predicted_angles(track)
        focal = self._focal(gimbal[3])
        sigma_deg = math.hypot(max(track.sigma_deg), self.cfg.miss_growth_deg * (track.frames - 1))
        sigma_px = max(math.radians(sigma_deg) * focal, self.cfg.min_sigma_px)
        scale = gimbal[3] / track.zoom  # the image scales with the zoom
        at_centre = self.state == TrackerState.SEARCHING and self.cfg.searches_at_centre(track.misses)
        centre = np.zeros(2) if at_centre else self._pixel(angles, gimbal)
        return _Prediction(
            centre, sigma_px,
            None if track.length_px is None else track.length_px * scale,
            None if track.area_px is None else track.area_px * scale**2,
            None if track.extent_px is None else (track.extent_px[0] * scale, track.extent_px[1] * scale),
            float(scale),
        )  # fmt: skip

    def _gate(self, prediction: _Prediction) -> tuple[PixelRegion | None, int]:
        """The region to read around the prediction and the binning to read it at (module docstring, 1-2)."""
        predicted, sigma_px, size_px = prediction.centroid_px, prediction.sigma_px, prediction.length_px
        if predicted is None:
            return None, 1
        c = self.cfg
        w, h = self.cam.image_width_px, self.cam.image_height_px
        # the gate holds the prediction's uncertainty and the target, and leaves the detector background around it
        extent = prediction.extent_px or (0.0, 0.0)
        half_x, half_y = (max(c.gate_sigma * sigma_px + 0.5 * e + c.ring_px, c.min_gate_half_px) for e in extent)
        cx, cy = predicted[0] + w / 2.0, predicted[1] + h / 2.0
        full = PixelRegion(
            math.floor(cx - half_x), math.floor(cy - half_y), math.ceil(cx + half_x), math.ceil(cy + half_y)
        )
        gate = full.clipped(self.cam)
        if gate.width <= 0 or gate.height <= 0:
            return None, 1
        coarsest = 1 if size_px is None else max((b for b in BINNINGS if size_px / b >= c.min_target_px), default=1)
        budget = c.search_pixel_budget if self.state == TrackerState.SEARCHING else c.pixel_budget
        # full resolution while the budget allows (one read measures and feeds the recognizer), coarser when it does not
        binning = next((b for b in BINNINGS if b <= coarsest and gate.width * gate.height / b**2 <= budget), coarsest)
        if gate.width * gate.height / binning**2 > budget:  # shrink to the budget at the coarsest binning
            half = 0.5 * math.sqrt(budget) * binning
            gate = PixelRegion(
                math.floor(cx - half), math.floor(cy - half), math.ceil(cx + half), math.ceil(cy + half)
            ).clipped(self.cam)
            if gate.width <= 0 or gate.height <= 0:
                return None, 1
        # the binned image's pixels: whole binned pixels that cover the gate
        return PixelRegion(
            gate.x0 // binning * binning,
            gate.y0 // binning * binning,
            -(-gate.x1 // binning) * binning,
            -(-gate.y1 // binning) * binning,
        ), binning

    # -- detection ---------------------------------------------------------------------------------------------
    def _detect(
        self, grab: FrameGrabber, gate: PixelRegion, binning: int, prediction: _Prediction, polarity: float
    ) -> tuple[Detection, float, bool, tuple[tuple[float, float], ...]] | None:
        b = binning
        size_px = prediction.length_px
        region_b = PixelRegion(gate.x0 // b, gate.y0 // b, gate.x1 // b, gate.y1 // b)
        pixels = grab(region_b, b)
        threshold = detection_threshold(self.cfg.false_alarms_per_frame, pixels.size)
        if size_px is not None:
            candidates = find_blobs(pixels, size_px / b, threshold, polarity)
        else:  # a new track, size unknown: a large target stands out against the border, a small one at its scale
            candidates = find_blobs(pixels, None, threshold, polarity, ring_background=True) or find_blobs(
                pixels, None, threshold, polarity, ring_background=False
            )
        w, h = self.cam.image_width_px, self.cam.image_height_px
        predicted = prediction.centroid_px
        pred_b = ((predicted[0] + w / 2.0) / b - region_b.x0, (predicted[1] + h / 2.0) / b - region_b.y0)
        area_b = None if prediction.area_px is None else prediction.area_px / b**2
        pick = self._associate(candidates, pred_b, prediction.sigma_px / b, area_b)
        if pick is None:
            return None
        x, y, bw, bh = pick.box
        box = PixelRegion(
            (region_b.x0 + x) * b, (region_b.y0 + y) * b, (region_b.x0 + x + bw) * b, (region_b.y0 + y + bh) * b
        )
        merged, neighbours = False, ()
        if self.cfg.merge_area_ratio is not None:
            merged = self._merged(pick, pred_b, area_b, prediction, b)
            neighbours = tuple(((k.centroid[0] - pick.centroid[0]) * b, (k.centroid[1] - pick.centroid[1]) * b)
                               for k in candidates
                               if k is not pick and k.area >= self.cfg.merge_neighbour_share * pick.area)  # fmt: skip
        if merged:  # reported where the prediction is, at the size the track had
            detection = Detection(centroid_px=(float(predicted[0]), float(predicted[1])), area_px=prediction.area_px,
                                  box=box, peak_z=pick.peak_z)  # fmt: skip
        else:
            detection = Detection(
                centroid_px=((region_b.x0 + pick.centroid[0]) * b - w / 2.0,
                             (region_b.y0 + pick.centroid[1]) * b - h / 2.0),
                area_px=pick.area * b * b, box=box, peak_z=pick.peak_z,
            )  # fmt: skip
        # the recognizer's proposal: the blob with a background ring, at full resolution; read when p̄ is asked for
        # (after the report went out), from the gate's own pixels when those are full resolution
        window = box.padded(self.cfg.fine_margin_px).clipped(self.cam)
        if b == 1:
            window = PixelRegion(
                max(window.x0, gate.x0), max(window.y0, gate.y0), min(window.x1, gate.x1), min(window.y1, gate.y1)
            )
            crop = pixels[window.y0 - gate.y0 : window.y1 - gate.y0, window.x0 - gate.x0 : window.x1 - gate.x0]
            self._proposal = (None, crop)
        else:
            self._proposal = (grab, window)
        return detection, pick.polarity, merged, neighbours

    def _merged(
        self, pick: _Candidate, predicted_b: tuple[float, float], area_b: float | None, prediction: _Prediction, b: int
    ) -> bool:
        """Whether the associated blob is the target merged with a neighbour of the last update (merge_area_ratio): larger
        than the ratio allows, and its box (grown by half the target's length) holds both the prediction and where a
        neighbour should be."""
        track = self._track
        if area_b is None or not track.neighbours or track.merged >= self.cfg.coast_frames:
            return False
        if pick.area <= self.cfg.merge_area_ratio * area_b:
            return False
        x, y, w, h = pick.box
        margin = 0.5 * (prediction.length_px or 0.0) / b

        def covers(px: float, py: float) -> bool:
            return x - margin <= px <= x + w + margin and y - margin <= py <= y + h + margin

        if not covers(*predicted_b):  # the prediction is not in the blob: the track is not reported there
            return False
        scale = prediction.zoom_scale / b  # the last update's full-resolution px, in this frame's binned ones
        return any(covers(predicted_b[0] + dx * scale, predicted_b[1] + dy * scale) for dx, dy in track.neighbours)

    def _associate(
        self, candidates: list[_Candidate], predicted_b: tuple[float, float], sigma_b: float, area_b: float | None
    ) -> _Candidate | None:
        """The candidate nearest the prediction, of a plausible size."""
        limit = self.cfg.size_ratio_limit
        best, best_d = None, math.inf
        for k in candidates:
            if area_b is not None and not (area_b / limit <= k.area <= area_b * limit):
                continue
            d = math.hypot(k.centroid[0] - predicted_b[0], k.centroid[1] - predicted_b[1]) / max(sigma_b, 1e-9)
            if d < best_d:
                best, best_d = k, d
        return best

    # -- the filter --------------------------------------------------------------------------------------------
    def _update(self, track: _Track, detection: Detection, polarity: float, gimbal: np.ndarray) -> None:
        c = self.cfg
        (mp, my), (pp, py) = self._angles(detection.centroid_px, gimbal), _predicted_angles(track)
        ip, iy = mp - pp, geo.wrap_180(my - py)  # the innovation
        if track.misses > c.coast_frames:  # re-acquired after a search: the old prediction says little
            track.angles_deg = (mp, my)
            track.sigma_deg = (max(track.sigma_deg[0], abs(ip)), max(track.sigma_deg[1], abs(iy)))
        else:
            track.angles_deg = (pp + c.alpha * ip, py + c.alpha * iy)
            track.rate_deg = (
                track.rate_deg[0] + c.beta * ip / track.frames,
                track.rate_deg[1] + c.beta * iy / track.frames,
            )
            keep, m = 1 - c.innovation_memory, c.innovation_memory
            sp, sy = track.sigma_deg
            track.sigma_deg = (math.sqrt(keep * (sp * sp) + m * (ip * ip)), math.sqrt(keep * (sy * sy) + m * (iy * iy)))
        track.angles_deg = (track.angles_deg[0], geo.wrap_180(track.angles_deg[1]))
        track.polarity = polarity
        track.area_px = detection.area_px
        track.length_px = math.sqrt(detection.area_px * 2.5)
        track.extent_px = (float(detection.box.width), float(detection.box.height))
        track.zoom = float(gimbal[3])
        track.misses = 0
        track.frames = 0
        track.merged = 0


def _predicted_angles(track: _Track) -> tuple[float, float]:
    """The α-β filter's line of sight `track.frames` frames after its last update."""
    (pitch, yaw), (rate_pitch, rate_yaw) = track.angles_deg, track.rate_deg
    return pitch + rate_pitch * track.frames, yaw + rate_yaw * track.frames


def _odd(n: float) -> int:
    k = max(3, math.ceil(n))
    return k if k % 2 else k + 1


def _robust_sigma(values: np.ndarray) -> float:
    """1.4826 · median absolute deviation (about the median) of a sample of `values`."""
    sample = values[::2, ::2].ravel() if values.size > 4096 else values.ravel()
    k = sample.size // 2
    centre = np.partition(sample, k)[k]
    return 1.4826 * float(np.partition(np.abs(sample - centre), k)[k])


UNKNOWN_SIZE_PX = 4.0  # the scale a new track looks for when nothing stands out against its border
LOCAL_BACKGROUND_LENGTHS = 2.5  # a region this many target lengths across has room for a local background
NOISE_FLOOR_DN = 0.3  # below this the contrast's σ is quantisation, not a measurement
RING_PX = 4


def _median_f32(values: np.ndarray) -> np.float32:
    """np.median of a float32 sample, bit for bit (the float32 mean of its middle order statistics, summed from +0 as
    numpy's mean sums), for a quarter of its cost (7 µs against 27 on 1,500 values): it runs twice a frame on the
    gate's border ring."""
    k = values.size // 2
    if values.size % 2:
        return np.float32(0.0) + np.partition(values, k)[k]
    part = np.partition(values, (k - 1, k))
    return (np.float32(0.0) + part[k - 1] + part[k]) / np.float32(2.0)


def _ring(image: np.ndarray, r: int) -> np.ndarray:
    if min(image.shape) <= 2 * r:
        return image.ravel()
    return np.concatenate([image[:r].ravel(), image[-r:].ravel(), image[r:-r, :r].ravel(), image[r:-r, -r:].ravel()])


def find_blobs(
    pixels: np.ndarray,
    size_px: float | None,
    threshold: float,
    polarity: float = 0.0,
    ring_background: bool | None = None,
) -> list[_Candidate]:
    """The CFAR matched-filter detector on one image (module docstring, step 3).

    `size_px`: the target's expected length in these pixels (None: unknown, a few pixels); `polarity`: the target's
    contrast sign (0: either). The background (None: chosen by the region's size): a local mean three target lengths
    across, with the clutter σ of the whole region, where the region is many target lengths across (a small target,
    or a search over changing terrain); the region's border ring (its median, and the clutter σ from its spread) where
    the target fills a good part of it (a local mean would be the target itself). Candidates are the blobs whose
    matched-filter peak reaches `threshold`, each segmented at half its peak contrast on the lightly smoothed pixels.
    """
    image = pixels.astype(np.float32)
    fine = cv2.GaussianBlur(image, (5, 5), 0.7, borderType=cv2.BORDER_REFLECT)  # what the blob is measured on
    scale = size_px or UNKNOWN_SIZE_PX
    sigma_m = max(0.7, 0.15 * scale)
    if sigma_m > 0.7:
        k = _odd(3.0 * sigma_m)
        smooth = cv2.GaussianBlur(image, (k, k), sigma_m, borderType=cv2.BORDER_REFLECT)
    else:
        smooth = fine
    if ring_background is None:
        ring_background = min(pixels.shape) < LOCAL_BACKGROUND_LENGTHS * scale
    if ring_background:
        ring = _ring(smooth, RING_PX)
        background = _median_f32(ring)
        contrast, measured = smooth - background, fine - background
        sigma = max(1.4826 * float(_median_f32(np.abs(ring - background))), NOISE_FLOOR_DN)
    else:
        k_bg = _odd(3.0 * scale + 9.0)
        background = cv2.blur(image, (k_bg, k_bg), borderType=cv2.BORDER_REFLECT)
        contrast, measured = smooth - background, fine - background
        sigma = max(_robust_sigma(contrast), NOISE_FLOOR_DN)
    z = contrast * np.float32(1.0 / sigma)
    h, w = z.shape
    out: list[_Candidate] = []
    for pol in (-1.0, 1.0) if polarity == 0.0 else (polarity,):
        signed = z if pol > 0 else -z
        seeds = np.flatnonzero(signed >= threshold)
        if seeds.size == 0:
            continue
        strength = signed.ravel()[seeds]
        values = pol * measured
        while seeds.size:
            # the strongest seed left (a large target's blob takes thousands of seeds at once: one argmax per blob
            # costs less than sorting them all; among equal peaks the blob found is the same)
            strongest = int(strength.argmax())
            y, x = divmod(int(seeds[strongest]), w)
            peak = float(signed[y, x])
            # the blob: pixels connected to the seed whose matched-filter output is above half the threshold
            mask = np.zeros((h + 2, w + 2), np.uint8)
            flags = 8 | cv2.FLOODFILL_MASK_ONLY | cv2.FLOODFILL_FIXED_RANGE | 255 << 8
            _, _, _, (bx, by, bw, bh) = cv2.floodFill(signed, mask, (x, y), 0, peak - 0.5 * threshold, 1e9, flags)
            # the seeds not in this blob (those of the blobs found before were taken out with them)
            left = np.ascontiguousarray(mask[1:-1, 1:-1]).ravel()[seeds] == 0
            seeds, strength = seeds[left], strength[left]
            inside = mask[by + 1 : by + bh + 1, bx + 1 : bx + bw + 1] > 0
            roi = np.where(inside, values[by : by + bh, bx : bx + bw], 0.0)
            # at half its peak contrast, on the lightly smoothed pixels: the blob's area and weighted centroid
            core = roi >= 0.5 * float(roi.max())
            weights = np.where(core, roi, 0.0)
            total = float(weights.sum())
            if total <= 0.0:
                continue
            ys, xs = np.nonzero(core)
            wv = weights[ys, xs]
            centroid = (bx + float(wv @ xs) / total + 0.5, by + float(wv @ ys) / total + 0.5)
            box = (bx + int(xs.min()), by + int(ys.min()), int(xs.max() - xs.min()) + 1, int(ys.max() - ys.min()) + 1)
            out.append(_Candidate(centroid, box, float(ys.size), peak, pol))
    return out
