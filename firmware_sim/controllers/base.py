"""What every onboard controller shares: the decision it returns, the interface the control loop calls, and
the few measurements all of them derive from a camera state.

The gimbal is earth-stabilised, so its measured angles together with the tracker's pixel offset give the
line of sight to the target in the local level frame without any UAV state (kurl_msgs.geometry).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from kurl_msgs.config import KurlConfig
from kurl_msgs.geometry import camera_to_world_of_one, focal_px_of_one, look_angles_of_one, pixel_ray_of_one, wrap_180
from kurl_msgs.wire import CameraState, ControllerId, TrackingState, UavState


@dataclass(frozen=True)
class Decision:
    """One control period's output."""

    setpoint: np.ndarray  # [4] pitch_deg, yaw_deg, roll_deg, zoom as the controller wants it; the loop clamps it
    tracking: TrackingState  # TRACKING when the target is seen, COASTING when predicted or held without it
    cle_px: float | None  # centre location error of this frame, None when the target is not seen


class TargetEstimator(Protocol):
    """A controller's estimate of the target, which the failsafe flies forward on a copy (firmware_sim.failsafe)."""

    def observe(self, camera_state: CameraState, uav_state: UavState | None) -> None:
        """Predict to this frame and fuse the tracker's report, if any."""
        ...

    def command(self, camera_state: CameraState, uav_state: UavState | None) -> Decision:
        """The setpoint that points at the estimate (after `observe` for the same frame)."""
        ...


class Controller(Protocol):
    """Everything the onboard control loop (firmware_sim.onboard) reads from a controller, once per control period."""

    controller_id: ControllerId
    name: str
    description: str  # what it flies, for the operator: a policy's layout and file ("" for a classical controller)
    fallback_active: bool  # the last step was commanded by a fallback, not by the controller itself
    fallbacks: int  # steps commanded by the fallback, in total
    last_fallback_reason: str  # why the fallback last took over ("" if it never did)

    @property
    def estimator(self) -> TargetEstimator | None:
        """The target estimate the failsafe points with; None for a controller that keeps none."""
        ...

    def reset(self, camera_state: CameraState, uav_state: UavState | None) -> None:
        """Forget everything: a new episode, or tracking (re-)engaged."""
        ...

    def step(self, camera_state: CameraState, uav_state: UavState | None) -> Decision:
        """The gimbal setpoint for this camera state."""
        ...

    def after_command(self) -> None:
        """Work on this frame that the command did not wait for (a policy's fallback fusing it), done once the command
        has gone out; nothing for most controllers."""
        ...


class WithoutFallback:
    """The fallback state of a controller that commands every step itself."""

    description = ""
    fallback_active = False
    fallbacks = 0
    last_fallback_reason = ""

    def after_command(self) -> None:
        """Nothing waits: the controller's step did all of its work."""


def centre_location_error(camera_state: CameraState) -> float | None:
    """CLE in pixels, or None when the tracker has no target this frame."""
    if not camera_state.target_valid:
        return None
    return math.hypot(camera_state.target_x_px, camera_state.target_y_px)


def pointing_error_deg(camera_state: CameraState, cfg: KurlConfig) -> tuple[float, float]:
    """(pitch, yaw) the gimbal must turn, in degrees, to put the reported target on the optical axis.

    Exact through the camera model rather than pixels × a gain, so the loop gain does not change with zoom or
    with the roll of the image. On kurl_msgs.geometry's forms for one camera, bit for bit its batched ones: on one
    camera numpy's cost per call would be many times the arithmetic.
    """
    c = camera_state
    rows = camera_to_world_of_one(c.pitch_deg, c.yaw_deg, c.roll_deg)
    pitch, yaw = look_angles_of_one(*pixel_ray_of_one(c.target_x_px, c.target_y_px, focal_px_of_one(c.zoom, cfg.camera),
                                                      rows))  # fmt: skip
    return pitch - c.pitch_deg, wrap_180(yaw - c.yaw_deg)


def integrated(acc: float, error: float, zone: float, bound: float) -> float:
    """One axis of a PI loop's integral (conditional integration): the error added only within `zone` of the target,
    the sum held to ±bound."""
    return min(max(acc + (error if abs(error) < zone else 0.0), -bound), bound)


def tracking_state(camera_state: CameraState) -> TrackingState:
    return TrackingState.TRACKING if camera_state.target_valid else TrackingState.COASTING
