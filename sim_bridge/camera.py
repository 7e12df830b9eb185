"""The camera payload as the simulator runs it: render the window the recognizer reads, and let it read the pixels.

The recognizer (sim_bridge.recognizer) knows nothing of the scene; the renderer (sim_bridge.render) knows nothing of
recognition. This module is the one place that puts them together: the region proposal around the vehicle's image
(its box grown by the blur and the recognizer's background ring), the pixels of that window, and p̄ from them.
"""

from __future__ import annotations

import math

import numpy as np

from kurl_msgs.config import CameraConfig
from sim_bridge.recognizer import DEFAULT_RECOGNIZER, Recognizer, RecognizerConfig
from sim_bridge.render import (
    DEFAULT_RENDER,
    CameraView,
    PixelRegion,
    PointSpreadFunction,
    RenderConfig,
    VehicleImage,
    psf,
    render_region,
    vehicle_image,
)


def proposal_region(view: CameraView, cam: CameraConfig, rc: RenderConfig = DEFAULT_RENDER,
                    cfg: RecognizerConfig = DEFAULT_RECOGNIZER) -> PixelRegion | None:
    """The recognizer's window: the vehicle's (and shadow's) box, grown by the blur and the background ring,
    clipped to the image; None when the target's centroid is not in the image."""
    vehicle = vehicle_image(view, cam, rc)
    if vehicle is None:
        return None
    return _proposal(cam, cfg, vehicle, psf(view, cam, rc))


def _proposal(cam: CameraConfig, cfg: RecognizerConfig, vehicle: VehicleImage,
              spread: PointSpreadFunction) -> PixelRegion | None:
    if not vehicle.centre_in_image(cam):
        return None
    x0, y0, x1, y1 = vehicle.bbox
    margin = cfg.ring_px + spread.radius + 2
    region = PixelRegion(math.floor(x0) - margin, math.floor(y0) - margin, math.ceil(x1) + margin,
                         math.ceil(y1) + margin).clipped(cam)
    return region if region.width > 0 and region.height > 0 else None


def recognition_prob(view: CameraView, cam: CameraConfig, rng: np.random.Generator,
                     recognizer: Recognizer | None = None, rc: RenderConfig = DEFAULT_RENDER) -> float:
    """p̄ for the simulator's state: render the proposal window, let the recognizer read it (0: not in the image)."""
    vehicle = vehicle_image(view, cam, rc)
    if vehicle is None:
        return 0.0
    recognizer = recognizer or Recognizer(cam)
    spread = psf(view, cam, rc)
    region = _proposal(cam, recognizer.cfg, vehicle, spread)
    if region is None:
        return 0.0
    return recognizer.probability(render_region(view, cam, rng, region, rc, vehicle, spread))
