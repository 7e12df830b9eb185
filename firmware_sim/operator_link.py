"""The onboard controller's side of the ground-station link: per-step telemetry of the gimbal/camera component,
operator events as STATUSTEXT, and the operator's commands applied to the control loop."""

from __future__ import annotations

import math
import time

from firmware_sim.controllers import ModelError, make_controller
from firmware_sim.controllers.base import Controller
from firmware_sim.onboard import OnboardController
from firmware_sim.settings import resolve_controller
from kurl_msgs.config import KurlConfig
from kurl_msgs.wire import GimbalMode, TrackingState

TRACKING_NAMES = {TrackingState.IDLE: "idle", TrackingState.TRACKING: "tracking",
                  TrackingState.COASTING: "coasting", TrackingState.FAILSAFE: "failsafe"}  # fmt: skip


def controller_announcement(controller: Controller) -> str:
    """What the operator is told flies: "controller kalman", "controller onnx: <layout> (<file>)"."""
    return f"controller {controller.name}" + (f": {controller.description}" if controller.description else "")


class OperatorLink:
    """Telemetry out and commands in for one OnboardController, over its MAVLink camera component."""

    def __init__(self, onboard: OnboardController, component, policy: str | None) -> None:
        self.onboard = onboard
        self.component = component
        self.policy = policy  # what a controller switch to "onnx" flies: --model, else the policy it started with

    @classmethod
    def open(cls, onboard: OnboardController, signing_key: bytes | None, policy: str | None) -> OperatorLink | None:
        """The link to cfg.network.mavlink_out, or None when MAVLink is off ('none')."""
        cfg = onboard.cfg
        url = cfg.network.mavlink_out
        if not url or url == "none":
            return None
        from firmware_sim.gimbal_manager import GimbalLimits
        from firmware_sim.mavlink_camera import CameraComponent

        cam = cfg.camera
        component = CameraComponent(url, cfg.network.mavlink_system_id, signing_key=signing_key,
                                    zoom_range=(cam.zoom_min, cam.zoom_max),
                                    image_size=(cam.image_width_px, cam.image_height_px),
                                    gimbal_limits=GimbalLimits.from_config(cfg.gimbal),
                                    controllers=("pid", "kalman", "onnx") if policy else ("pid", "kalman"))  # fmt: skip
        onboard.events.append(("info", controller_announcement(onboard.controller)))  # the first STATUSTEXT it sends
        return cls(onboard, component, policy)

    def step(self) -> None:
        """Telemetry of this step to the ground station, then its commands.

        In failsafe there is no camera state: the telemetry carries the failsafe's own time and setpoint, and no
        target.
        """
        onboard, link, cfg = self.onboard, self.component, self.onboard.cfg
        camera = onboard.last_camera
        w, h = cfg.camera.image_width_px, cfg.camera.image_height_px
        if onboard.in_failsafe:
            sim_time_us = onboard.failsafe_sim_time_us(time.monotonic())
            pitch, yaw, roll, zoom = (float(v) for v in onboard.last_setpoint)
            seen = False
        else:
            sim_time_us, pitch, yaw, roll, zoom = (
                camera.sim_time_us, camera.pitch_deg, camera.yaw_deg, camera.roll_deg, camera.zoom
            )  # fmt: skip
            seen = camera.target_valid
        link.update(
            sim_time_us, pitch_deg=pitch, yaw_deg=yaw, roll_deg=roll, zoom=zoom,
            tracking=TRACKING_NAMES[onboard.tracking],
            target_x_norm=0.5 + camera.target_x_px / w if seen else None,
            target_y_norm=0.5 + camera.target_y_px / h if seen else None,
            recognition_prob=camera.recognition_prob if seen else None, cle_px=onboard.cle_px,
            loop_time_us=onboard.last_decision_us, controller=onboard.controller.name,
            gimbal_mode=GimbalMode(onboard.mode).name.lower(),
        )  # fmt: skip
        uav = onboard.last_uav
        uav_yaw = math.degrees(uav.yaw_rad) if uav is not None else None
        for command in link.poll():
            if command.kind == "select_controller":
                event = self._select_controller(str(command.values["controller"]), cfg)
            else:
                event = onboard.apply_operator(command.kind, command.values, uav_yaw)
            if event:
                link.statustext(event)

    def _select_controller(self, name: str, cfg: KurlConfig) -> str:
        try:
            kind, model = resolve_controller(name, self.policy)
            self.onboard.set_controller(make_controller(kind, cfg, model))
        except (ModelError, ValueError) as exc:
            return f"controller {name} refused: {exc}"
        return controller_announcement(self.onboard.controller)

    def close(self) -> None:
        self.component.close()


def report_events(onboard: OnboardController, component) -> None:
    """Operator events to stdout and, when a camera component is given, as STATUSTEXT to the ground station."""
    while onboard.events:
        level, text = onboard.events.popleft()
        print(f"firmware: {text}", flush=True)
        if component is not None:
            from kurl_msgs.mavlink import mavlink

            severity = {"warning": mavlink.MAV_SEVERITY_WARNING, "notice": mavlink.MAV_SEVERITY_NOTICE}
            component.statustext(text, severity.get(level, mavlink.MAV_SEVERITY_INFO))
