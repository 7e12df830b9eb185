"""Camera frames without a renderer: flat ground with noise and dark boxes, read through a FrameGrabber as the camera
reads them (binning by averaging), for tests of the camera's tracker and its world-model twin."""

from __future__ import annotations

import numpy as np

from kurl_msgs.config import load_config
from sim_bridge.render import PixelRegion
from sim_bridge.tracker import FrameGrabber

CAM = load_config().camera


def synthetic_grab(blobs: list[tuple[int, int, int, int]], rng: np.random.Generator) -> FrameGrabber:
    """A FrameGrabber of a flat frame (140 DN, σ 2 DN of noise) with boxes 60 DN darker (centre x, y, half-width,
    half-height)."""
    frame = 140.0 + rng.normal(0.0, 2.0, (CAM.image_height_px, CAM.image_width_px))
    for x, y, hw, hh in blobs:
        frame[y - hh : y + hh, x - hw : x + hw] -= 60.0
    frame = np.clip(frame, 0, 255).astype(np.uint8)

    def grab(region: PixelRegion, binning: int) -> np.ndarray:
        crop = frame[region.y0 * binning : region.y1 * binning, region.x0 * binning : region.x1 * binning]
        return crop.reshape(region.height, binning, region.width, binning).mean(axis=(1, 3)).astype(np.uint8)

    return grab
