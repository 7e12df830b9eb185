"""The camera's video of a SIL run (`--video`): every frame the camera exposed, with what its tracker made of it.

One frame per control step (10 frames/s: the video plays in simulated real time), H.264 in MP4 through PyAV
(libx264, yuv420p), so that browsers and every player open it; OpenCV's own writer has only MPEG-4 Part 2 here.
The picture is the camera's whole field of view read out b × b binned (default 2: 512 × 384 of the 1024 × 768
sensor; a full-resolution frame costs four times as much to render). Drawn over it:

* the tracker's state as a badge in its colour (TRACKING green, COASTING amber, SEARCHING red, IDLE grey), the
  gate it read this frame and the box of its detection in the same colour, its centroid as a cross;
* the true target's box (vehicle and shadow) in magenta, labelled "truth": this is a simulator's video, and the
  truth is drawn only here, never handed to the vehicle;
* episode, step, simulated time, the recognizer's p̄ on the tracker's window, zoom and gimbal angles;
* an inset with the pixels the tracker read (its gate at its own binning, scaled up), and a banner while the signal
  is lost (the tracker gets no frame then).

This module is imported only when a video is asked for: without `--video` a run pays one `if` per step.
"""

from __future__ import annotations

import math
import time
from fractions import Fraction
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from kurl_msgs.wire import TrackerState
from sim_bridge.camera import Camera
from sim_bridge.render import PixelRegion, vehicle_image
from sim_bridge.simulator import Truth

VIDEO_BINNINGS = (1, 2, 4)
DEFAULT_VIDEO_BINNING = 2
CODEC = "h264"
STATE_COLOURS = {  # BGR
    TrackerState.TRACKING: (60, 200, 60),
    TrackerState.COASTING: (0, 180, 255),
    TrackerState.SEARCHING: (40, 40, 230),
    TrackerState.IDLE: (190, 190, 190),
}
TRUTH_COLOUR = (255, 0, 255)
TEXT_COLOUR = (255, 255, 255)
INSET_FRACTION = 0.3  # of the frame's width
FONT = cv2.FONT_HERSHEY_SIMPLEX


class VideoError(RuntimeError):
    """The video cannot be written (no encoder, an unusable path or setting)."""


def badge_region(width: int) -> tuple[int, int, int, int]:
    """x0, y0, x1, y1 of the state badge in a frame `width` pixels wide (the tests read its colour here)."""
    s = _scale(width)
    return 4, 4, 4 + round(100 * s), 4 + round(20 * s)


def _scale(width: int) -> float:
    return width / 512.0


class CameraVideo:
    """Writes camera.mp4: call `add` once per step with the camera's exposure and the step's truth, then `close`."""

    def __init__(self, path: str | Path, fps: float, binning: int = DEFAULT_VIDEO_BINNING, width_px: int = 1024,
                 height_px: int = 768) -> None:  # fmt: skip
        if binning not in VIDEO_BINNINGS:
            raise VideoError(f"video binning {binning} must be one of {VIDEO_BINNINGS}")
        if width_px % (2 * binning) or height_px % (2 * binning):
            raise VideoError(f"a {width_px} x {height_px} frame binned {binning} x {binning} is not an even size")
        try:
            import av
        except ImportError:
            raise VideoError("the camera video needs PyAV: pip install -e '.[video]' (`just hil --video` installs "
                             "it)") from None  # fmt: skip
        self.path, self.binning, self.fps = Path(path), binning, fps
        self.width, self.height = width_px // binning, height_px // binning
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.path.open("wb").close()  # FFmpeg opens the file only when it writes: find out now, not at step 0
            self._container = av.open(str(self.path), "w", format="mp4", options={"movflags": "faststart"})
        except (OSError, ValueError, av.FFmpegError) as exc:
            raise VideoError(f"cannot write {self.path}: {exc}") from None
        self._stream = self._container.add_stream("libx264", rate=Fraction(fps).limit_denominator(1000))
        self._stream.width, self._stream.height, self._stream.pix_fmt = self.width, self.height, "yuv420p"
        # one encoder thread: the simulator and the controller share the machine's cores with it
        self._stream.options = {"crf": "20", "preset": "veryfast", "threads": "1"}
        self._av = av
        self.frames = 0
        self._render_ms: list[float] = []
        self._draw_encode_ms: list[float] = []

    def add(self, camera: Camera, truth: Truth, episode: int) -> None:
        """One frame: the exposure `camera` holds (step `truth.step`), with the overlay."""
        t0 = time.perf_counter()
        image = cv2.cvtColor(camera.frame(self.binning), cv2.COLOR_GRAY2BGR)
        inset = _tracker_read(camera, truth)
        t1 = time.perf_counter()
        draw_overlay(image, camera, truth, episode, self.binning, inset)
        frame = self._av.VideoFrame.from_ndarray(image, format="bgr24")
        for packet in self._stream.encode(frame):
            self._container.mux(packet)
        self.frames += 1
        self._render_ms.append((t1 - t0) * 1e3)
        self._draw_encode_ms.append((time.perf_counter() - t1) * 1e3)

    def close(self) -> dict[str, Any]:
        """Flush the encoder and close the file; what was written and what it cost, for summary.json."""
        for packet in self._stream.encode():
            self._container.mux(packet)
        self._container.close()
        total = np.add(self._render_ms, self._draw_encode_ms)
        return {
            "path": str(self.path), "codec": CODEC, "width": self.width, "height": self.height, "fps": self.fps,
            "binning": self.binning, "frames": self.frames, "seconds": round(self.frames / self.fps, 3),
            "ms_per_frame_median": _median(total), "ms_per_frame_p90": _percentile(total, 90),
            "render_ms_median": _median(self._render_ms), "draw_encode_ms_median": _median(self._draw_encode_ms),
        }  # fmt: skip


def _median(values: Any) -> float | None:
    return _percentile(values, 50)


def _percentile(values: Any, q: float) -> float | None:
    return round(float(np.percentile(values, q)), 2) if len(values) else None


def _tracker_read(camera: Camera, truth: Truth) -> np.ndarray | None:
    """The pixels the tracker read this frame: its gate at its binning (None: it read nothing)."""
    report = truth.tracker
    if truth.signal_lost or report.gate is None:
        return None
    b, g = report.binning, report.gate
    return camera.read(PixelRegion(g.x0 // b, g.y0 // b, g.x1 // b, g.y1 // b), b)


def draw_overlay(image: np.ndarray, camera: Camera, truth: Truth, episode: int, binning: int,
                 inset: np.ndarray | None) -> None:  # fmt: skip
    """Draw the tracker's gate, box and state, the truth's box, the figures and the inset onto `image` (BGR, the
    frame binned `binning` × `binning`), in place."""
    s = _scale(image.shape[1])
    report = truth.tracker
    colour = STATE_COLOURS.get(report.state, TEXT_COLOUR)
    thin, bold = max(1, round(s)), max(2, round(2 * s))

    def box(region: PixelRegion, bgr: tuple[int, int, int], thickness: int) -> None:
        cv2.rectangle(image, (region.x0 // binning, region.y0 // binning),
                      ((region.x1 - 1) // binning, (region.y1 - 1) // binning), bgr, thickness)  # fmt: skip

    target = vehicle_image(camera.view, camera.cam) if camera.view is not None else None
    full_w, full_h = camera.cam.image_width_px, camera.cam.image_height_px
    if target is not None and target.bbox[2] >= 0 and target.bbox[3] >= 0 and target.bbox[0] < full_w \
            and target.bbox[1] < full_h:  # fmt: skip
        x0, y0, x1, y1 = target.bbox
        pad = 3 * binning
        box(
            PixelRegion(math.floor(x0) - pad, math.floor(y0) - pad, math.ceil(x1) + pad, math.ceil(y1) + pad),
            TRUTH_COLOUR,
            thin,
        )
        # the label beside the box, where it hides none of the vehicle
        _text(
            image,
            "truth",
            ((math.ceil(x1) + pad) // binning + 3, (math.floor(y0) - pad) // binning + round(8 * s)),
            0.35 * s,
            TRUTH_COLOUR,
        )
    if report.gate is not None and not truth.signal_lost:
        box(report.gate, colour, thin)
    if report.detection is not None:
        box(report.detection.box, colour, bold)
        cx = round((report.detection.centroid_px[0] + camera.cam.image_width_px / 2) / binning)
        cy = round((report.detection.centroid_px[1] + camera.cam.image_height_px / 2) / binning)
        arm = round(5 * s)
        cv2.line(image, (cx - arm, cy), (cx + arm, cy), colour, thin)
        cv2.line(image, (cx, cy - arm), (cx, cy + arm), colour, thin)
    _boresight(image, s)
    _figures(image, truth, episode, colour, s)
    if inset is not None or truth.signal_lost:
        _inset(image, inset, report, colour, s)
    if truth.signal_lost:
        _banner(image, "SIGNAL LOST: the tracker gets no frame", s)


def _text(image: np.ndarray, text: str, origin: tuple[int, int], size: float, bgr: tuple[int, int, int]) -> None:
    """Text on a dark backdrop, readable on sand and sky alike."""
    (tw, th), base = cv2.getTextSize(text, FONT, size, 1)
    x, y = max(origin[0], 2), origin[1]
    y0, y1, x1 = max(y - th - 3, 0), min(y + base + 1, image.shape[0]), min(x + tw + 3, image.shape[1])
    if y1 > y0 and x1 > x:
        image[y0:y1, max(x - 2, 0) : x1] //= 3
    cv2.putText(image, text, (x, y), FONT, size, bgr, 1, cv2.LINE_AA)


def _boresight(image: np.ndarray, s: float) -> None:
    h, w = image.shape[:2]
    cx, cy, gap, arm = w // 2, h // 2, round(6 * s), round(14 * s)
    for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
        cv2.line(image, (cx + dx * gap, cy + dy * gap), (cx + dx * arm, cy + dy * arm), TEXT_COLOUR, 1)


def _figures(image: np.ndarray, truth: Truth, episode: int, colour: tuple[int, int, int], s: float) -> None:
    """The state badge, then episode/step/time and p̄/zoom/gimbal lines under it."""
    x0, y0, x1, y1 = badge_region(image.shape[1])
    cv2.rectangle(image, (x0, y0), (x1, y1), colour, cv2.FILLED)
    cv2.putText(image, truth.tracker.state.name, (x0 + round(5 * s), y1 - round(5 * s)), FONT, 0.45 * s, (0, 0, 0),
                1, cv2.LINE_AA)  # fmt: skip
    g = truth.gimbal_state
    p = "-" if truth.recognition_prob is None else f"{truth.recognition_prob:.2f}"
    lines = (f"episode {episode}  step {truth.step}  t {truth.sim_time_us / 1e6:5.1f} s",
             f"p {p}  zoom {g[3]:3.0f}x  pitch {g[0]:+6.2f}  yaw {g[1]:+7.2f}")  # fmt: skip
    for i, line in enumerate(lines):
        _text(image, line, (x0 + 2, y1 + round((17 + 16 * i) * s)), 0.4 * s, TEXT_COLOUR)


def _inset(image: np.ndarray, pixels: np.ndarray | None, report: Any, colour: tuple[int, int, int], s: float) -> None:
    """Top right: what the tracker read, scaled to INSET_FRACTION of the width (nearest neighbour: its pixels)."""
    w = image.shape[1]
    side = round(INSET_FRACTION * w)
    x1, y0 = w - 4, 4
    x0, y1 = x1 - side, y0 + side
    if pixels is None or pixels.size == 0:
        image[y0:y1, x0:x1] = 0
        _text(image, "no frame", (x0 + round(8 * s), y0 + side // 2), 0.4 * s, TEXT_COLOUR)
    else:
        ph, pw = pixels.shape
        k = side / max(ph, pw)
        shown = cv2.resize(pixels, (max(1, round(pw * k)), max(1, round(ph * k))), interpolation=cv2.INTER_NEAREST)
        image[y0:y1, x0:x1] = 0
        image[y0 : y0 + shown.shape[0], x0 : x0 + shown.shape[1]] = shown[:, :, None]
    cv2.rectangle(image, (x0 - 1, y0 - 1), (x1, y1), colour, max(1, round(s)))
    caption = (
        "tracker reads"
        if pixels is None or report.gate is None
        else (f"tracker reads {report.gate.width}x{report.gate.height} @{report.binning}x{report.binning}")
    )
    _text(image, caption, (x0 + 2, y1 + round(14 * s)), 0.35 * s, TEXT_COLOUR)


def _banner(image: np.ndarray, text: str, s: float) -> None:
    h = image.shape[0]
    _text(image, text, (round(8 * s), h - round(10 * s)), 0.5 * s, STATE_COLOURS[TrackerState.SEARCHING])
