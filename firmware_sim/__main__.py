"""The onboard computer: answers each camera state with a gimbal command from the active controller.

Imports nothing heavy (numpy, onnxruntime, zenoh, pymavlink): it starts in a fraction of a second, as a companion
computer's process must. A watchdog enters failsafe when camera states stop arriving (keep pointing at the predicted
target, zoom out to search) and leaves it by itself when they return.
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from firmware_sim.controllers import Controller, ModelError, make_controller
from kurl_msgs import keys
from kurl_msgs.bus import Inbox, zenoh_config
from kurl_msgs.config import ConfigError, KurlConfig, load_config
from kurl_msgs.layout import clamp_gimbal
from kurl_msgs.wire import (
    HEADER,
    CameraState,
    ControllerStatus,
    GimbalCmd,
    GimbalMode,
    StepGate,
    TrackingState,
    UavState,
    WireError,
)

REPO = Path(__file__).resolve().parent.parent
POLICIES = {"kurl": REPO / "models" / "kurl_policy.onnx", "kurl_nosrm": REPO / "models" / "kurl_nosrm.onnx"}
CONTROLLERS = ("kurl", "kurl_nosrm", "onnx", "kalman", "pid")
UAV_STATE_WAIT_S = 0.05


def resolve_controller(name: str, model: str | None) -> tuple[str, Path | None]:
    """Map a user-facing controller name onto a controller kind and model file."""
    if name in POLICIES:
        return "onnx", Path(model) if model else POLICIES[name]
    if name == "onnx":
        if not model:
            raise ModelError("--controller onnx needs --model PATH")
        return "onnx", Path(model)
    return name, None


@dataclass
class Counters:
    rx_rejected: int = 0
    cmds_sent: int = 0
    watchdog_trips: int = 0


class OnboardController:
    """Transport-free control logic: the operator's mode, the active controller, the watchdog's failsafe."""

    def __init__(self, cfg: KurlConfig, controller: Controller) -> None:
        self.cfg = cfg
        self.controller = controller
        self.mode = GimbalMode.TRACK
        self.manual_setpoint: np.ndarray | None = None
        self.counters = Counters()
        self.in_failsafe = False
        self.last_setpoint: np.ndarray | None = None
        self.last_decision_us = 0.0
        self.tracking = TrackingState.IDLE
        self.cle_px: float | None = None
        self._camera_gate = StepGate()
        self.last_camera: CameraState | None = None
        self.last_uav: UavState | None = None
        self._episode: int | None = None

    def set_controller(self, controller: Controller) -> None:
        self.controller = controller
        if self.last_camera is not None:
            controller.reset(self.last_camera, self.last_uav)

    def on_uav_state(self, payload: bytes) -> None:
        try:
            self.last_uav = UavState.decode(payload)
        except WireError:
            self.counters.rx_rejected += 1

    def on_camera_state(self, payload: bytes) -> GimbalCmd | None:
        """Decode, check and answer one camera state; None (and a counter) for anything malformed or stale."""
        try:
            camera = CameraState.decode(payload)
            if camera.episode_start:
                self._camera_gate.reset()
            self._camera_gate.admit(camera)
        except WireError:
            self.counters.rx_rejected += 1
            return None
        uav = self.last_uav if self.last_uav is not None and self.last_uav.step_id == camera.step_id else None
        if camera.episode_start or self._episode != camera.episode:
            self._episode = camera.episode
            self.controller.reset(camera, uav)
        self.in_failsafe = False
        self.last_camera = camera
        t0 = time.perf_counter()
        setpoint, tracking = self._decide(camera, uav)
        self.last_decision_us = (time.perf_counter() - t0) * 1e6
        self.last_setpoint = setpoint
        self.tracking = tracking
        self.counters.cmds_sent += 1
        return GimbalCmd(
            camera.step_id, camera.sim_time_us, episode=camera.episode, mode=self.mode,
            controller=self.controller.controller_id, pitch_deg=float(setpoint[0]), yaw_deg=float(setpoint[1]),
            roll_deg=float(setpoint[2]), zoom=float(setpoint[3]),
        )

    def _decide(self, camera: CameraState, uav: UavState | None) -> tuple[np.ndarray, TrackingState]:
        measured = np.array([camera.pitch_deg, camera.yaw_deg, camera.roll_deg, camera.zoom])
        if self.mode == GimbalMode.TRACK:
            decision = self.controller.step(camera, uav)
            self.cle_px = decision.cle_px
            return np.asarray(decision.setpoint, dtype=np.float64), decision.tracking
        self.cle_px = None
        target = self.manual_setpoint if self.manual_setpoint is not None else measured
        setpoint = clamp_gimbal(target[None], self.cfg.gimbal, self.cfg.camera)[0]
        return setpoint, TrackingState.IDLE

    def apply_operator(self, kind: str, values: dict, uav_yaw_deg: float | None) -> str | None:
        """Apply a ground-station command (already acknowledged by the MAVLink component); returns an event text."""
        measured = self.last_setpoint if self.last_setpoint is not None else None
        if kind == "track_point":
            self.mode = GimbalMode.TRACK
            self.manual_setpoint = None
            if self.last_camera is not None:
                self.controller.reset(self.last_camera, self.last_uav)
            return "tracking started"
        if kind == "stop_tracking":
            self.mode = GimbalMode.HOLD
            self.manual_setpoint = measured
            return "tracking stopped, holding"
        if kind == "set_zoom":
            if self.mode == GimbalMode.TRACK:
                return "zoom request ignored: the tracker owns the zoom while tracking"
            base = self.manual_setpoint if self.manual_setpoint is not None else measured
            if base is not None:
                self.manual_setpoint = np.array([base[0], base[1], base[2], float(values["zoom"])])
            return f"zoom {float(values['zoom']):.0f}x"
        if kind == "set_pitch_yaw":
            yaw = float(values["yaw_deg"])
            if values.get("frame") == "vehicle" and uav_yaw_deg is not None:
                yaw += uav_yaw_deg
            base = self.manual_setpoint if self.manual_setpoint is not None else measured
            zoom = float(base[3]) if base is not None else self.cfg.camera.zoom_start
            self.mode = GimbalMode.MANUAL
            self.manual_setpoint = np.array([float(values["pitch_deg"]), yaw, 0.0, zoom])
            return f"manual pointing pitch {values['pitch_deg']:.1f} yaw {yaw:.1f}"
        return None

    def enter_failsafe(self) -> None:
        """Watchdog: camera states stopped. Zoom out to search; the next camera state resumes normal control."""
        if not self.in_failsafe:
            self.in_failsafe = True
            self.counters.watchdog_trips += 1
            self.tracking = TrackingState.FAILSAFE

    def status(self) -> ControllerStatus:
        cam = self.last_camera
        return ControllerStatus(
            cam.step_id if cam else 0, cam.sim_time_us if cam else 0, episode=cam.episode if cam else 0,
            tracking=self.tracking, controller=self.controller.controller_id,
            fallback_active=int(getattr(self.controller, "fallback_active", False)),
            recognition_prob=cam.recognition_prob if cam else 0.0,
            cle_px=float(self.cle_px) if self.cle_px is not None else 0.0,
            decision_time_us=min(self.last_decision_us, 1e9),
            rx_rejected=self.counters.rx_rejected, cmds_sent=self.counters.cmds_sent,
            watchdog_trips=self.counters.watchdog_trips, fallbacks=int(getattr(self.controller, "fallbacks", 0)),
        )


def run(args: argparse.Namespace) -> int:
    try:
        cfg = load_config(args.config)
        overrides = {}
        if args.uav_id:
            overrides["uav_id"] = args.uav_id
        if args.endpoint:
            overrides["zenoh_endpoint"] = args.endpoint
        if args.mavlink_out:
            overrides["mavlink_out"] = args.mavlink_out
        cfg = cfg.with_overrides(network=overrides)
        kind, model = resolve_controller(args.controller, args.model)
        controller = make_controller(kind, cfg, model)
    except (ConfigError, ModelError) as exc:
        print(f"firmware: {exc}", file=sys.stderr)
        return 2

    import zenoh

    onboard = OnboardController(cfg, controller)
    camera_link = _camera_component(cfg, args)
    uav = cfg.network.uav_id
    camera_inbox, uav_inbox = Inbox(), Inbox()
    stop = False

    def _stop(*_: object) -> None:
        nonlocal stop
        stop = True

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    watchdog_s = 3 * cfg.time.control_period_s / args.rtf if args.rtf else args.watchdog_s
    with zenoh.open(zenoh_config(cfg.network.zenoh_endpoint, listen=False)) as session:
        cmd_pub = session.declare_publisher(keys.gimbal_cmd(uav))
        status_pub = session.declare_publisher(keys.controller_status(uav))
        session.declare_subscriber(keys.uav_state(uav), uav_inbox)
        session.declare_subscriber(keys.camera_state(uav), camera_inbox)
        token = session.liveliness().declare_token(keys.controller_alive(uav))
        print(f"firmware: {args.controller} controller up on {cfg.network.zenoh_endpoint} ({uav})", flush=True)
        last_rx = time.monotonic()
        try:
            while not stop:
                payload = camera_inbox.get(timeout=min(watchdog_s, 0.2))
                for p in uav_inbox.drain():
                    onboard.on_uav_state(p)
                if payload is None:
                    if time.monotonic() - last_rx > watchdog_s and onboard.last_camera is not None:
                        onboard.enter_failsafe()
                    continue
                last_rx = time.monotonic()
                _await_uav_state(onboard, uav_inbox, payload, UAV_STATE_WAIT_S)
                cmd = onboard.on_camera_state(payload)
                if cmd is None:
                    continue
                if args.inject_delay_ms:
                    time.sleep(args.inject_delay_ms / 1000.0)  # fault injection: a slow onboard computer
                cmd_pub.put(cmd.encode())
                status = onboard.status()
                status_pub.put(status.encode())
                if camera_link is not None:
                    _mavlink_step(camera_link, onboard, cfg, args)
        finally:
            token.undeclare()
            if camera_link is not None:
                camera_link.close()
    return 0


def _await_uav_state(onboard: OnboardController, uav_inbox: Inbox, camera_payload: bytes, timeout_s: float) -> None:
    """Take the UAV state of the camera state's step before deciding.

    Both are published for every step, on two keys, so they may arrive in either order; pairing them by step id keeps
    the controller's inputs, and so the whole run, independent of timing (lockstep determinism).
    """
    if len(camera_payload) < HEADER.size:
        return
    _, _, _, step, episode, _ = HEADER.unpack_from(camera_payload)
    deadline = time.monotonic() + timeout_s
    while True:
        last = onboard.last_uav
        if last is not None and (last.episode, last.step_id) >= (episode, step):
            return
        payload = uav_inbox.get(timeout=max(deadline - time.monotonic(), 0.0))
        if payload is None:
            return  # decide without it: the Kalman baseline degrades to image-space prediction
        onboard.on_uav_state(payload)


def _camera_component(cfg: KurlConfig, args: argparse.Namespace):
    url = cfg.network.mavlink_out
    if not url or url == "none":
        return None
    from firmware_sim.mavlink_camera import CameraComponent, parse_signing_key

    key_text = args.signing_key or os.environ.get("KURL_MAVLINK_KEY")
    key = parse_signing_key(key_text) if key_text else None
    cam = cfg.camera
    return CameraComponent(url, signing_key=key, zoom_range=(cam.zoom_min, cam.zoom_max),
                           image_size=(cam.image_width_px, cam.image_height_px))


_TRACKING_NAMES = {TrackingState.IDLE: "idle", TrackingState.TRACKING: "tracking",
                   TrackingState.COASTING: "coasting", TrackingState.FAILSAFE: "failsafe"}


def _mavlink_step(link, onboard: OnboardController, cfg: KurlConfig, args: argparse.Namespace) -> None:
    """Telemetry of this step to the ground station, then its commands."""
    camera = onboard.last_camera
    w, h = cfg.camera.image_width_px, cfg.camera.image_height_px
    seen = camera.target_valid
    link.update(
        camera.sim_time_us, pitch_deg=camera.pitch_deg, yaw_deg=camera.yaw_deg, roll_deg=camera.roll_deg,
        zoom=camera.zoom, tracking=_TRACKING_NAMES[onboard.tracking],
        target_x_norm=0.5 + camera.target_x_px / w if seen else None,
        target_y_norm=0.5 + camera.target_y_px / h if seen else None,
        recognition_prob=camera.recognition_prob if seen else None, cle_px=onboard.cle_px,
        loop_time_us=onboard.last_decision_us, controller=onboard.controller.name,
    )
    uav = onboard.last_uav
    uav_yaw = math.degrees(uav.yaw_rad) if uav is not None else None
    for command in link.poll():
        if command.kind == "select_controller":
            name = str(command.values["controller"])
            try:
                kind, model = resolve_controller(name, args.model)
                onboard.set_controller(make_controller(kind, cfg, model))
                event = f"controller {name}"
            except (ModelError, ValueError) as exc:
                event = f"controller {name} refused: {exc}"
        else:
            event = onboard.apply_operator(command.kind, command.values, uav_yaw)
        if event:
            link.statustext(event)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m firmware_sim", description=__doc__.split("\n\n")[0])
    p.add_argument("--controller", choices=CONTROLLERS, default="kurl")
    p.add_argument("--model", default=None, help="ONNX policy file (default per controller: models/*.onnx)")
    p.add_argument("--config", type=Path, default=None)
    p.add_argument("--uav-id", default=None)
    p.add_argument("--endpoint", default=None, help="Zenoh endpoint of the simulator")
    p.add_argument("--rtf", type=float, default=None, help="real-time factor (scales the watchdog)")
    p.add_argument("--watchdog-s", type=float, default=1.0, help="failsafe after this long without camera states (lockstep)")
    p.add_argument("--mavlink-out", default=None)
    p.add_argument("--signing-key", default=None, help="MAVLink 2 signing key, 64 hex digits (or KURL_MAVLINK_KEY)")
    p.add_argument("--inject-delay-ms", type=float, default=0.0, help="fault injection: delay every command")
    return p


def main(argv: list[str] | None = None) -> int:
    return run(build_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
