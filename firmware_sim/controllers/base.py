"""What every onboard controller shares: the decision it returns, the interface the control loop calls, and
the few measurements all of them derive from a camera state.

The gimbal is earth-stabilised, so its measured angles together with the tracker's pixel offset give the
line of sight to the target in the local level frame without any UAV state (kurl_msgs.geometry).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from kurl_msgs.config import KurlConfig
from kurl_msgs.geometry import camera_to_world, look_angles, pixel_ray, wrap_deg
from kurl_msgs.layout import clamp_gimbal
from kurl_msgs.wire import CameraState, ControllerId, TrackingState, UavState


@dataclass(frozen=True)
class Decision:
    """One control period's output."""

    setpoint: np.ndarray  # [4] pitch_deg, yaw_deg, roll_deg, zoom, within the gimbal's limits
    tracking: TrackingState  # TRACKING when the target is seen, COASTING when predicted or held without it
    cle_px: float | None  # centre location error of this frame, None when the target is not seen


class Controller(Protocol):
    """The interface the onboard control loop (firmware_sim.__main__) drives, once per control period."""

    controller_id: ControllerId
    name: str

    def reset(self, camera_state: CameraState, uav_state: UavState | None) -> None:
        """Forget everything: a new episode, or tracking (re-)engaged."""
        ...

    def step(self, camera_state: CameraState, uav_state: UavState | None) -> Decision:
        """The gimbal setpoint for this camera state."""
        ...


def measured_gimbal(camera_state: CameraState) -> np.ndarray:
    """The gimbal state vector [4] (pitch_deg, yaw_deg, roll_deg, zoom) the camera reports."""
    return np.array(
        [camera_state.pitch_deg, camera_state.yaw_deg, camera_state.roll_deg, camera_state.zoom], dtype=np.float64
    )


def target_offset_px(camera_state: CameraState) -> np.ndarray:
    """The tracker's target centroid [2] from the image centre (x right, y down), pixels."""
    return np.array([camera_state.target_x_px, camera_state.target_y_px], dtype=np.float64)


def centre_location_error(camera_state: CameraState) -> float | None:
    """CLE in pixels, or None when the tracker has no target this frame."""
    if not camera_state.target_valid:
        return None
    return float(np.hypot(camera_state.target_x_px, camera_state.target_y_px))


def camera_rotation(gimbal_state: np.ndarray) -> np.ndarray:
    """Camera → level-frame rotation [3, 3] for a gimbal state [4]."""
    g = np.asarray(gimbal_state, dtype=np.float64)
    return camera_to_world(g[None, 0], g[None, 1], g[None, 2])[0]


def line_of_sight(camera_state: CameraState, cfg: KurlConfig) -> np.ndarray:
    """Unit level-frame direction [3] (NED) from the camera to the target the tracker reports."""
    gimbal = measured_gimbal(camera_state)
    rotation = camera_rotation(gimbal)[None]
    return pixel_ray(target_offset_px(camera_state)[None], gimbal[None, 3], rotation, cfg.camera)[0]


def pointing_error_deg(camera_state: CameraState, cfg: KurlConfig) -> np.ndarray:
    """(pitch, yaw) [2] the gimbal must turn, in degrees, to put the reported target on the optical axis.

    Exact through the camera model rather than pixels × a gain, so the loop gain does not change with zoom or
    with the roll of the image.
    """
    pitch, yaw = look_angles(line_of_sight(camera_state, cfg)[None])
    return np.array([pitch[0] - camera_state.pitch_deg, wrap_deg(yaw[0] - camera_state.yaw_deg)])


def clamp_setpoint(setpoint: np.ndarray, cfg: KurlConfig) -> np.ndarray:
    """A setpoint [4] within the gimbal's mechanical limits (kurl_msgs.layout.clamp_gimbal, batch of one)."""
    return clamp_gimbal(np.asarray(setpoint, dtype=np.float64)[None], cfg.gimbal, cfg.camera)[0]


def tracking_state(camera_state: CameraState) -> TrackingState:
    return TrackingState.TRACKING if camera_state.target_valid else TrackingState.COASTING
