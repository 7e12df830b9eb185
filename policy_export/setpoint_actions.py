"""The world model's side of a policy layout whose actions are setpoints (kurl_msgs.layout: every layout but the
paper's): the gimbal answers them with the simulator's own plant (sim_bridge.gimbal.GimbalPlant, batched; the
correction model approximates that plant for the paper's increments only), and the observation is built as the
onboard controller builds it.

For a layout with the Kalman-PID as its prior (kurl_plus) that controller runs in every environment on exactly what
the onboard controller would read (the tracker's report, the encoders, the navigation solution); its command is the
prior the policy's residual is added to.
"""

from __future__ import annotations

import numpy as np

from kurl_msgs.config import KurlConfig
from kurl_msgs.layout import PolicyInputs, PolicyLayout, action_setpoint, build_observation, clamp_gimbal
from kurl_msgs.wire import TrackerState
from policy_export.kalman_batch import MODE_NONE, BatchKalman
from sim_bridge.gimbal import GimbalPlant


class SetpointActions:
    """N environments' gimbal plants driven by a layout's setpoints, with the Kalman-PID where it is the prior."""

    def __init__(self, cfg: KurlConfig, layout: PolicyLayout, n: int) -> None:
        self.cfg, self.layout, self.n = cfg, layout, n
        self.kalman = BatchKalman(cfg, n) if layout.prior == "kalman" else None
        self.plant = GimbalPlant(n, cfg.gimbal, cfg.camera)
        self.setpoint = np.zeros((n, 4))  # the prior of the current observation
        self.tracking = np.zeros(n, dtype=bool)  # the Kalman-PID points with a track
        # the camera tracker's state is TRACKING on the observed frame, where the layout's residual depends on it
        self.tracker_tracking = np.zeros(n, dtype=bool) if layout.residual_while == "tracking" else None
        self.frames_since_detection = np.zeros(n)

    def reset(self, mask: np.ndarray, gimbal: np.ndarray) -> None:
        """Episodes start in `mask` [N] with the gimbal at `gimbal` [N, 4] (at rest)."""
        self.plant.reset(gimbal, mask)
        if self.kalman is not None:
            self.kalman.reset(mask, gimbal)
        self.frames_since_detection[mask] = 0.0

    def move(self, actions: np.ndarray, gimbal: np.ndarray) -> np.ndarray:
        """The gimbal [N, 4] after one period of the setpoints the actions ask for (held to the limits as the onboard
        loop holds them)."""
        setpoint = action_setpoint(self.layout, actions, gimbal, self.setpoint, self.cfg, self.tracker_tracking)
        clamped = clamp_gimbal(setpoint, self.cfg.gimbal, self.cfg.camera)
        return self.plant.step(clamped, self.cfg.time.control_period_s, self.cfg.time.substeps).copy()

    def observe(
        self,
        gimbal: np.ndarray,
        reported: np.ndarray,
        centroid: np.ndarray,
        area: np.ndarray,
        tracker_state: np.ndarray,
        step: np.ndarray,
        uav_pos: np.ndarray,
        uav_vel: np.ndarray,
        uav_att: np.ndarray,
        agl: np.ndarray,
    ) -> np.ndarray:
        """This frame of every environment, seen once (the Kalman-PID keeps its filters; its command becomes the
        prior): the policy's observation [N, obs]."""
        if self.kalman is not None:
            sim_time_us = np.rint(step * self.cfg.time.control_period_s * 1e6).astype(np.int64)
            out = self.kalman.step(gimbal, reported, centroid, sim_time_us, uav_pos, uav_vel, uav_att, agl,
                                   np.ones(self.n, dtype=bool))  # fmt: skip
            self.setpoint, self.tracking = out.setpoint, out.mode != MODE_NONE
        self.frames_since_detection = np.where(reported, 0.0, self.frames_since_detection + 1.0)
        if self.tracker_tracking is not None:  # a layout whose residual acts only while tracking
            self.tracker_tracking = tracker_state == TrackerState.TRACKING
        return self.observation(gimbal, reported, centroid, area, tracker_state)

    def observation(
        self,
        gimbal: np.ndarray,
        reported: np.ndarray,
        centroid: np.ndarray,
        area: np.ndarray,
        tracker_state: np.ndarray,
    ) -> np.ndarray:
        """The layout's observation [N, obs] of a report, with the current prior (the true image's, for the critic)."""
        inputs = PolicyInputs(offset_px=centroid, area_px=area, reported=reported, gimbal=gimbal,
                              tracker_state=tracker_state, frames_since_detection=self.frames_since_detection,
                              prior_setpoint=self.setpoint, prior_tracking=self.tracking)  # fmt: skip
        return build_observation(self.layout, inputs, self.cfg.camera)
