"""Where the gimbal points while the watchdog has tripped: at the predicted target, zoomed out to search."""

from __future__ import annotations

import copy
import dataclasses

import numpy as np

from firmware_sim.controllers import TargetEstimator
from kurl_msgs.config import KurlConfig
from kurl_msgs.wire import CameraFlags, CameraState, UavState


def dead_reckoned(uav_state: UavState, dt_s: float) -> UavState:
    """The navigation solution flown forward `dt_s` at constant velocity (an orbit bends it; over the seconds a
    failsafe lasts the target prediction's error dominates)."""
    return dataclasses.replace(
        uav_state,
        sim_time_us=uav_state.sim_time_us + round(dt_s * 1e6),
        north_m=uav_state.north_m + uav_state.vn_mps * dt_s,
        east_m=uav_state.east_m + uav_state.ve_mps * dt_s,
        down_m=uav_state.down_m + uav_state.vd_mps * dt_s,
    )


class FailsafePointing:
    """The failsafe's setpoints: at the predicted target, zoomed out to the search zoom.

    Flies a private copy of the controller's estimator forward on synthetic camera states (no target, the gimbal where
    the previous failsafe command put it), so the real estimator sees the whole gap as one prediction when camera
    states return. Without an estimator (PID) it holds the last setpoint. The onboard loop clamps what it returns and
    hands the clamped command back as `commanded`: that is where the gimbal goes.
    """

    def __init__(
        self, cfg: KurlConfig, estimator: TargetEstimator | None, camera_state: CameraState,
        uav_state: UavState | None,
    ) -> None:  # fmt: skip
        self.cfg = cfg
        self._estimator = copy.deepcopy(estimator) if estimator is not None else None
        self._camera = camera_state
        self._uav = uav_state

    def update(self, elapsed_s: float, commanded: np.ndarray) -> np.ndarray:
        """The setpoint `elapsed_s` of simulation time after the last camera state, with the gimbal at `commanded`
        (the last command sent)."""
        setpoint = np.asarray(commanded, dtype=np.float64).copy()
        if self._estimator is not None:
            keep = ~(CameraFlags.TARGET_VALID | CameraFlags.EPISODE_START | CameraFlags.EPISODE_END)
            camera = dataclasses.replace(
                self._camera, sim_time_us=self._camera.sim_time_us + round(elapsed_s * 1e6),
                flags=self._camera.flags & keep, pitch_deg=float(setpoint[0]), yaw_deg=float(setpoint[1]),
                roll_deg=float(setpoint[2]), zoom=float(setpoint[3]), target_x_px=0.0, target_y_px=0.0,
                target_area_px=0.0,
            )  # fmt: skip
            uav = dead_reckoned(self._uav, elapsed_s) if self._uav is not None else None
            try:
                self._estimator.observe(camera, uav)
                predicted = np.asarray(self._estimator.command(camera, uav).setpoint, dtype=np.float64)
                if np.isfinite(predicted).all():
                    setpoint = predicted
            except (ArithmeticError, ValueError, np.linalg.LinAlgError):
                self._estimator = None  # a broken estimate is not worth following: hold from here on
        setpoint[3] = self.cfg.camera.search_zoom  # search, as wide as the tracker still sees: the lens slews out
        return setpoint
