"""What a policy of a given layout sees of a frame, and what its action asks of the gimbal: the one implementation that
the onboard controller (firmware_sim.controllers.onnx_policy) and the full-simulator training environment
(policy_export.onboard_env) both run, so a policy is trained on exactly the inputs it is flown with.

Per frame: the Kalman-PID observes it (it is the residual layouts' prior and every policy's fallback), the frames since
the tracker last reported the target are counted, the prior's command is worked out where the layout has one, and the
layout's observation row is built (kurl_msgs.layout.build_observation_of_one). An action's level indices then become
a setpoint through kurl_msgs.layout.action_setpoint_of_one, on that frame's measured gimbal and prior.
"""

from __future__ import annotations

from typing import NamedTuple

from firmware_sim.controllers.kalman import KalmanController
from kurl_msgs.config import KurlConfig
from kurl_msgs.layout import PolicyInputsOfOne, PolicyLayout, Setpoint, action_setpoint_of_one, build_observation_of_one
from kurl_msgs.wire import CameraState, TrackerState, UavState

_TRACKING = int(TrackerState.TRACKING)  # compared with every frame's tracker state (the enum's lookup costs more)


class PolicyFrame(NamedTuple):
    """One frame as a policy sees it."""

    observation: tuple[float, ...]  # the layout's observation row
    gimbal: Setpoint  # the measured gimbal
    prior_setpoint: Setpoint | None  # the Kalman-PID's setpoint on this frame (layouts with the Kalman prior)
    tracking: bool = False  # the camera tracker's state on this frame is TRACKING


class PolicyView:
    """A layout's view of the camera's frames, with the Kalman-PID `estimator` watching every one of them."""

    def __init__(self, cfg: KurlConfig, layout: PolicyLayout, estimator: KalmanController) -> None:
        self.cfg, self.layout, self.estimator = cfg, layout, estimator
        self.frames_since_detection = 0  # the residual layout observes it
        self._unfused: tuple[CameraState, UavState | None] | None = None  # a frame `see` left to `catch_up`

    def reset(self, camera_state: CameraState, uav_state: UavState | None) -> None:
        self.catch_up()
        self.frames_since_detection = 0
        self.estimator.reset(camera_state, uav_state)

    def see(self, camera_state: CameraState, uav_state: UavState | None, *, fuse_later: bool = False) -> PolicyFrame:
        """This frame, seen once: the estimator fuses it, and the observation row is built on its prior.

        `fuse_later` (a layout without the Kalman prior): the estimator fuses the frame at `catch_up`, which the onboard loop
        calls once the command has gone out; the policy's observation does not read it, and whatever reads the
        estimate (the fallback's command, the failsafe, the next frame) catches up first."""
        c = camera_state
        self.catch_up()
        # the estimator must know the target's track the moment it is needed (the fallback), so it watches every frame
        if fuse_later and self.layout.prior != "kalman":
            self._unfused = (c, uav_state)
        else:  # what its command does not read waits for catch_up (after_command)
            self.estimator.observe(c, uav_state, defer=True)
        self.frames_since_detection = 0 if c.target_valid else self.frames_since_detection + 1
        # the residual layout's prior: the Kalman-PID's own command of this frame (what the policy adds to)
        prior_setpoint = self.estimator.command_setpoint(c, uav_state) if self.layout.prior == "kalman" else None
        gimbal = (c.pitch_deg, c.yaw_deg, c.roll_deg, c.zoom)
        return PolicyFrame(
            self.observation_row(c, gimbal, prior_setpoint), gimbal, prior_setpoint, c.tracker_state == _TRACKING
        )

    def catch_up(self) -> None:
        """The estimator fuses the frame `see` left to it, if any, and does the work its command did not wait for."""
        if self._unfused is not None:
            (c, uav_state), self._unfused = self._unfused, None
            self.estimator.observe(c, uav_state)
        self.estimator.after_command()

    def observation_row(
        self,
        c: CameraState,
        gimbal: Setpoint,
        prior_setpoint: Setpoint | None,
        report: tuple[float, float, float, bool] | None = None,
    ) -> tuple[float, ...]:
        """build_observation's row, through its twin on Python floats: on a batch of one, numpy's cost per call is many
        times the arithmetic. `report` (x_px, y_px, area_px, seen) replaces the tracker's (training's privileged
        critic observes the true image so)."""
        x, y, area, seen = report or (c.target_x_px, c.target_y_px, c.target_area_px, c.target_valid)
        inputs = PolicyInputsOfOne(x, y, area, seen, gimbal, c.tracker_state, self.frames_since_detection,
                                   prior_setpoint, self.estimator.mode != "none")  # fmt: skip
        return build_observation_of_one(self.layout, inputs, self.cfg.camera)

    def setpoint(self, action: tuple[int, ...], frame: PolicyFrame) -> Setpoint:
        """The setpoint that the action's level indices ask for on `frame` (the onboard loop clamps it)."""
        return action_setpoint_of_one(self.layout, action, frame.gimbal, frame.prior_setpoint, self.cfg, frame.tracking)
