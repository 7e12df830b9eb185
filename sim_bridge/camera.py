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
    binned,
    psf,
    render_region,
    vehicle_image,
    vehicle_images,
)


def proposal_region(
    view: CameraView, cam: CameraConfig, rc: RenderConfig = DEFAULT_RENDER, cfg: RecognizerConfig = DEFAULT_RECOGNIZER
) -> PixelRegion | None:
    """The recognizer's window: the vehicle's (and shadow's) box, grown by the blur and the background ring,
    clipped to the image; None when the target's centroid is not in the image."""
    vehicle = vehicle_image(view, cam, rc)
    if vehicle is None:
        return None
    return _proposal(cam, cfg, vehicle, psf(view, cam, rc))


def _proposal(
    cam: CameraConfig, cfg: RecognizerConfig, vehicle: VehicleImage, spread: PointSpreadFunction
) -> PixelRegion | None:
    if not vehicle.centre_in_image(cam):
        return None
    x0, y0, x1, y1 = vehicle.bbox
    margin = cfg.ring_px + spread.radius + 2
    region = PixelRegion(
        math.floor(x0) - margin, math.floor(y0) - margin, math.ceil(x1) + margin, math.ceil(y1) + margin
    ).clipped(cam)
    return region if region.width > 0 and region.height > 0 else None


def recognition_prob(
    view: CameraView,
    cam: CameraConfig,
    rng: np.random.Generator,
    recognizer: Recognizer | None = None,
    rc: RenderConfig = DEFAULT_RENDER,
) -> float:
    """p̄ for the simulator's state: render the proposal window, let the recognizer read it (0: not in the image)."""
    vehicle = vehicle_image(view, cam, rc)
    if vehicle is None:
        return 0.0
    recognizer = recognizer or Recognizer(cam)
    spread = psf(view, cam, rc)
    region = _proposal(cam, recognizer.cfg, vehicle, spread)
    if region is None:
        return 0.0
    return recognizer.probability(render_region(view, cam, rng, region, rc, [vehicle], spread))


class Camera:
    """The gimbal camera's sensor, one exposure at a time: the simulator exposes a frame (the view through the lens
    now, with one sensor-noise offset for the whole exposure); the tracker reads pixels of regions of it at the binning
    it chooses (`capture`, a sim_bridge.tracker.FrameGrabber). Pixels are all that leave it."""

    def __init__(self, cam: CameraConfig, rc: RenderConfig = DEFAULT_RENDER) -> None:
        self.cam, self.rc = cam, rc
        self._view: CameraView | None = None
        self._noise_offset = (0, 0)
        self._optics: dict[int, tuple[CameraView, CameraConfig, RenderConfig, list[VehicleImage],
                                      PointSpreadFunction]] = {}  # fmt: skip
        self._target: VehicleImage | bool | None = False
        self.pixels_read = 0  # pixels rendered for the tracker in this exposure (its cost)

    def expose(self, view: CameraView | None, noise_offset: tuple[int, int]) -> None:
        """A new frame (None: the camera sees nothing this period)."""
        self._view, self._noise_offset = view, noise_offset
        self._optics.clear()
        self._target: VehicleImage | bool | None = False  # not projected yet
        self.pixels_read = 0

    @property
    def view(self) -> CameraView | None:
        return self._view

    def target_image(self) -> VehicleImage | None:
        """The target as this exposure draws it at full resolution (None behind the camera): the simulator scores the
        tracker's report against its box."""
        if self._target is False:
            self._target = vehicle_image(self._view, self.cam, self.rc)
        return self._target

    def capture(self, region: PixelRegion, binning: int = 1) -> np.ndarray:
        """The pixels (uint8) of `region`, given in the binned image's pixel indices."""
        pixels = self.read(region, binning)
        self.pixels_read += region.width * region.height
        return pixels

    def read(self, region: PixelRegion, binning: int = 1) -> np.ndarray:
        """The same pixels as `capture`, not counted as the tracker's reads (a recording of the exposure). The region
        must lie on the sensor (ValueError): the exposure's vehicles leave out those that cannot reach it."""
        view, cam, rc, vehicles, spread = self._binned(binning)
        if not (
            0 <= region.x0 <= region.x1 <= cam.image_width_px and 0 <= region.y0 <= region.y1 <= cam.image_height_px
        ):
            raise ValueError(f"{region} is not a region of the {cam.image_width_px} x {cam.image_height_px} sensor")
        return render_region(view, cam, None, region, rc, vehicles, spread, self._noise_offset)

    def frame(self, binning: int = 1) -> np.ndarray:
        """The whole exposure read out at `binning` ([768 / binning, 1024 / binning] by default), not counted."""
        return self.read(PixelRegion.full(self._binned(binning)[1]), binning)

    def _binned(self, binning: int):
        if self._view is None:
            raise RuntimeError("Camera read before a frame was exposed")
        optics = self._optics.get(binning)
        if optics is None:
            view, cam, rc = binned(self._view, self.cam, self.rc, binning)
            spread = psf(view, cam, rc)
            drawn = PixelRegion.full(cam).padded(spread.radius)  # a read's region and the blur's border around it
            if binning == 1:  # the target's projection is shared with the scoring
                target = self.target_image()
                vehicles = ([target] if target is not None else []) + vehicle_images(view, cam, rc, True, drawn)
            else:
                vehicles = vehicle_images(view, cam, rc, within=drawn)
            optics = self._optics[binning] = (view, cam, rc, vehicles, spread)
        return optics
