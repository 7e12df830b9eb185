"""The onboard computer: answers each camera state with a gimbal command from the active controller.

Imports nothing heavy (numpy, onnxruntime, zenoh, pymavlink): it starts in a fraction of a second, as a companion
computer's process must.

Watchdog and failsafe. When no valid camera state has arrived for three control periods (3 × 0.1 s / rtf in real-time
mode, `--watchdog-s` of wall clock in lockstep), the controller enters failsafe: once per control period it sends a
GimbalCmd with mode FAILSAFE that points at where its estimator predicts the target now (the Kalman filter, flown
forward from the last report on a copy, so the real filter is untouched) and zooms out to the widest view to search.
It reports TrackingState.FAILSAFE and `watchdog_trips` in ControllerStatus, STATUSTEXT and tracking status "failsafe"
on MAVLink, and leaves failsafe by itself on the next valid camera state. Malformed, stale or repeated payloads are
counted (`rx_rejected`) and never feed the watchdog nor reach a controller.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import dataclasses
import json
import math
import os
import signal
import sys
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from firmware_sim.controllers import Controller, KalmanController, ModelError, make_controller
from kurl_msgs import keys
from kurl_msgs.bus import Inbox, zenoh_config
from kurl_msgs.config import ConfigError, KurlConfig, load_config
from kurl_msgs.layout import clamp_gimbal
from kurl_msgs.security import SecurityError, TlsIdentity, check_mavlink_url, endpoint_protocol, security_config
from kurl_msgs.wire import (
    HEADER,
    CameraFlags,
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
WATCHDOG_PERIODS = 3  # camera states missing for this many control periods trip the watchdog
IDLE_WAIT_S = 0.2  # the longest the loop blocks, so SIGTERM and the watchdog are looked at
REJECTIONS_LOGGED = 5  # the first few rejection reasons go to stderr; the counter counts them all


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
    rx_rejected: int = 0  # payloads that failed to decode, or stale/repeated steps
    cmds_sent: int = 0  # gimbal commands, failsafe ones included
    watchdog_trips: int = 0
    controller_faults: int = 0  # steps where the controller raised or gave a non-finite setpoint (held instead)


class Watchdog:
    """Trips when no valid camera state has been fed for `timeout_s` (monotonic seconds). Armed by the first feed:
    a controller waiting for its simulator to start is not failing."""

    def __init__(self, timeout_s: float) -> None:
        if not (math.isfinite(timeout_s) and timeout_s > 0):
            raise ValueError(f"watchdog timeout must be a positive number of seconds, got {timeout_s}")
        self.timeout_s = timeout_s
        self.last_feed: float | None = None

    def feed(self, now: float) -> None:
        self.last_feed = now

    def silence_s(self, now: float) -> float:
        """Seconds since the last feed (0 before the first)."""
        return 0.0 if self.last_feed is None else now - self.last_feed

    def expired(self, now: float) -> bool:
        return self.last_feed is not None and now - self.last_feed >= self.timeout_s

    def remaining_s(self, now: float) -> float | None:
        """Seconds until it trips; None while not armed."""
        return None if self.last_feed is None else self.last_feed + self.timeout_s - now


def target_estimator(controller: Controller) -> KalmanController | None:
    """The controller's estimate of the target, if it keeps one: the Kalman controller itself, or the Kalman fallback
    the ONNX policy feeds every frame. PID keeps none."""
    if isinstance(controller, KalmanController):
        return controller
    fallback = getattr(controller, "fallback", None)
    return fallback if isinstance(fallback, KalmanController) else None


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
    """The failsafe's setpoints: at the predicted target, zoomed out to the widest view.

    Flies a private copy of the controller's estimator forward on synthetic camera states (no target, the gimbal where
    the previous failsafe setpoint put it), so the real estimator sees the whole gap as one prediction when camera
    states return. Without an estimator (PID) it holds the last setpoint.
    """

    def __init__(
        self, cfg: KurlConfig, estimator: KalmanController | None, camera_state: CameraState,
        uav_state: UavState | None, setpoint: np.ndarray,
    ) -> None:  # fmt: skip
        self.cfg = cfg
        self._estimator = copy.deepcopy(estimator) if estimator is not None else None
        self._camera = camera_state
        self._uav = uav_state
        self.setpoint = np.asarray(setpoint, dtype=np.float64).copy()

    def update(self, elapsed_s: float) -> np.ndarray:
        """The setpoint `elapsed_s` of simulation time after the last camera state."""
        setpoint = self.setpoint.copy()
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
        setpoint[3] = self.cfg.camera.zoom_min  # search: the lens slews out at its own rate
        self.setpoint = clamp_gimbal(setpoint[None], self.cfg.gimbal, self.cfg.camera)[0]
        return self.setpoint.copy()


class OnboardController:
    """Transport-free control logic: the operator's mode, the active controller, the watchdog and its failsafe.

    Time comes in as arguments (`now`, monotonic seconds), so tests drive it without sleeping. `time_scale` is
    simulation seconds per wall second (the real-time factor; 1 in lockstep, where a stalled simulator gives no
    better guess). Events for the operator (failsafe in/out, policy fallback) queue in `events` as (level, text).
    """

    def __init__(
        self, cfg: KurlConfig, controller: Controller, watchdog_s: float | None = None, time_scale: float = 1.0
    ) -> None:
        self.cfg = cfg
        self.controller = controller
        self.mode = GimbalMode.TRACK
        self.manual_setpoint: np.ndarray | None = None
        self.counters = Counters()
        self.time_scale = time_scale
        period_wall_s = cfg.time.control_period_s / time_scale
        self.watchdog = Watchdog(watchdog_s if watchdog_s is not None else WATCHDOG_PERIODS * period_wall_s)
        # failsafe commands go out once per control period (lockstep: three per watchdog timeout)
        self.failsafe_period_s = min(period_wall_s, self.watchdog.timeout_s / WATCHDOG_PERIODS)
        self.in_failsafe = False
        self.failsafe_since: float | None = None
        self.last_detection_s: float | None = None  # silence when the watchdog last tripped
        self._failsafe: FailsafePointing | None = None
        self._next_failsafe_at = 0.0
        self.last_setpoint: np.ndarray | None = None
        self.last_decision_us = 0.0
        self.tracking = TrackingState.IDLE
        self.cle_px: float | None = None
        self._camera_gate = StepGate()
        self.last_camera: CameraState | None = None
        self.last_uav: UavState | None = None
        self._episode: int | None = None
        self._fallback_was_active = False
        self.events: deque[tuple[str, str]] = deque(maxlen=64)
        self.last_rejection = ""

    # ---- inputs ------------------------------------------------------------------------------------------------
    def set_controller(self, controller: Controller) -> None:
        self.controller = controller
        self._fallback_was_active = False
        if self.last_camera is not None:
            controller.reset(self.last_camera, self.last_uav)

    def on_uav_state(self, payload: bytes) -> None:
        try:
            self.last_uav = UavState.decode(payload)
        except WireError as exc:
            self._reject(exc)

    def on_camera_state(self, payload: bytes, now: float | None = None) -> GimbalCmd | None:
        """Decode, check and answer one camera state; None (and a counter) for anything malformed or stale."""
        now = time.monotonic() if now is None else now
        try:
            camera = CameraState.decode(payload)
            if camera.episode_start:
                self._camera_gate.reset()
            self._camera_gate.admit(camera)
            self._check_time(camera)
        except WireError as exc:
            self._reject(exc)
            return None
        self.watchdog.feed(now)
        if self.in_failsafe:
            self._leave_failsafe(now)
        uav = self.last_uav if self.last_uav is not None and self.last_uav.step_id == camera.step_id else None
        new_episode = camera.episode_start or self._episode != camera.episode
        self.last_camera = camera
        t0 = time.perf_counter()
        setpoint, tracking = self._decide(camera, uav, new_episode)
        self.last_decision_us = (time.perf_counter() - t0) * 1e6
        self.last_setpoint = setpoint
        self.tracking = tracking
        self._report_fallback()
        self.counters.cmds_sent += 1
        return self._command(camera.step_id, camera.sim_time_us, camera.episode, self.mode, setpoint)

    def _check_time(self, camera: CameraState) -> None:
        """Within an episode simulation time moves with the step count: a state whose time goes back or leaps (a
        corrupted or forged timestamp) would fly the estimators' predictions into nonsense, so it is refused."""
        last = self.last_camera
        if last is None or camera.episode_start or camera.episode != last.episode:
            return
        dt_us = camera.sim_time_us - last.sim_time_us
        most_us = 2 * (camera.step_id - last.step_id) * self.cfg.time.control_period_s * 1e6
        if not 0 < dt_us <= most_us:
            raise WireError(
                f"CameraState: sim_time_us {camera.sim_time_us} at step {camera.step_id} does not follow "
                f"{last.sim_time_us} at step {last.step_id}"
            )

    def _reject(self, exc: WireError) -> None:
        self.counters.rx_rejected += 1
        self.last_rejection = str(exc)
        if self.counters.rx_rejected <= REJECTIONS_LOGGED:
            print(f"firmware: rejected: {exc}", file=sys.stderr, flush=True)

    def _command(self, step_id: int, sim_time_us: int, episode: int, mode: int, setpoint: np.ndarray) -> GimbalCmd:
        return GimbalCmd(
            step_id, sim_time_us, episode=episode, mode=mode, controller=self.controller.controller_id,
            pitch_deg=float(setpoint[0]), yaw_deg=float(setpoint[1]), roll_deg=float(setpoint[2]),
            zoom=float(setpoint[3]),
        )  # fmt: skip

    def _decide(self, camera: CameraState, uav: UavState | None, new_episode: bool) -> tuple[np.ndarray, TrackingState]:
        measured = np.array([camera.pitch_deg, camera.yaw_deg, camera.roll_deg, camera.zoom])
        hold = clamp_gimbal(measured[None], self.cfg.gimbal, self.cfg.camera)[0]
        # A flight loop must outlive a controller bug: whatever a controller raises or returns that is not a finite
        # setpoint, the gimbal holds where it is for this step, and the fault is counted and reported.
        try:
            if new_episode:
                self._episode = camera.episode
                self.controller.reset(camera, uav)
            if self.mode != GimbalMode.TRACK:
                self.cle_px = None
                target = self.manual_setpoint if self.manual_setpoint is not None else hold
                return clamp_gimbal(np.asarray(target)[None], self.cfg.gimbal, self.cfg.camera)[0], TrackingState.IDLE
            decision = self.controller.step(camera, uav)
            setpoint = np.asarray(decision.setpoint, dtype=np.float64)
            if setpoint.shape != (4,) or not np.isfinite(setpoint).all():
                raise ValueError(f"non-finite or misshapen setpoint {setpoint!r}")
        except Exception as exc:  # see above: counted, reported, and the gimbal holds
            self.counters.controller_faults += 1
            if self.counters.controller_faults <= REJECTIONS_LOGGED:
                self.events.append(("warning", f"controller fault, holding: {type(exc).__name__}: {exc}"[:200]))
            # Its memory may hold what made it fail (a NaN in a filter): start it afresh from this frame.
            with contextlib.suppress(Exception):
                self.controller.reset(camera, uav)
            self.cle_px = None
            return (self.last_setpoint if self.last_setpoint is not None else hold), TrackingState.COASTING
        self.cle_px = decision.cle_px
        return clamp_gimbal(setpoint[None], self.cfg.gimbal, self.cfg.camera)[0], decision.tracking

    def _report_fallback(self) -> None:
        active = bool(getattr(self.controller, "fallback_active", False))
        if active and not self._fallback_was_active:
            reason = getattr(self.controller, "last_fallback_reason", "") or "policy output rejected"
            self.events.append(("warning", f"policy fallback to kalman: {reason}"))
        elif self._fallback_was_active and not active:
            self.events.append(("notice", "policy back in control"))
        self._fallback_was_active = active

    # ---- watchdog and failsafe ---------------------------------------------------------------------------------
    def wait_s(self, now: float) -> float:
        """How long the loop may block for the next camera state before the watchdog needs it."""
        left = self._next_failsafe_at - now if self.in_failsafe else self.watchdog.remaining_s(now)
        return IDLE_WAIT_S if left is None else min(max(left, 0.0), IDLE_WAIT_S)

    def poll_watchdog(self, now: float) -> GimbalCmd | None:
        """Enter failsafe when the watchdog has expired; a failsafe command whenever one is due, else None."""
        if not self.in_failsafe:
            if self.last_camera is None or not self.watchdog.expired(now):
                return None
            self._enter_failsafe(now)
        if now < self._next_failsafe_at:
            return None
        following = self._next_failsafe_at + self.failsafe_period_s
        # after a stall, one command now and the next a period later: no burst to catch up with slots long gone
        self._next_failsafe_at = following if following > now else now + self.failsafe_period_s
        return self.failsafe_command(now)

    def _enter_failsafe(self, now: float) -> None:
        silence = self.watchdog.silence_s(now)
        self.in_failsafe = True
        self.failsafe_since = now
        self.last_detection_s = silence
        self.counters.watchdog_trips += 1
        self.tracking = TrackingState.FAILSAFE
        self.cle_px = None
        camera = self.last_camera
        setpoint = self.last_setpoint if self.last_setpoint is not None else np.array(
            [camera.pitch_deg, camera.yaw_deg, camera.roll_deg, camera.zoom]
        )  # fmt: skip
        uav = self.last_uav if self.last_uav is not None and self.last_uav.episode == camera.episode else None
        self._failsafe = FailsafePointing(self.cfg, target_estimator(self.controller), camera, uav, setpoint)
        self._next_failsafe_at = now
        self.events.append((
            "warning",
            f"failsafe: no camera state for {silence:.3f} s (watchdog {self.watchdog.timeout_s:.3f} s); "
            "pointing at the predicted target, zooming out",
        ))  # fmt: skip

    def failsafe_command(self, now: float) -> GimbalCmd:
        """The failsafe's gimbal command now. The operator's own pointing (HOLD/MANUAL) stays in charge."""
        camera = self.last_camera
        elapsed_s = self.watchdog.silence_s(now) * self.time_scale
        if self.mode == GimbalMode.TRACK and self._failsafe is not None:
            setpoint = self._failsafe.update(elapsed_s)
        else:
            base = self.manual_setpoint if self.manual_setpoint is not None else self.last_setpoint
            setpoint = clamp_gimbal(np.asarray(base)[None], self.cfg.gimbal, self.cfg.camera)[0]
        self.last_setpoint = setpoint
        self.counters.cmds_sent += 1
        return self._command(
            camera.step_id, self.failsafe_sim_time_us(now), camera.episode, GimbalMode.FAILSAFE, setpoint
        )

    def failsafe_sim_time_us(self, now: float) -> int:
        """The simulation time the failsafe believes it is: the last camera state's, plus the silence since."""
        return self.last_camera.sim_time_us + round(self.watchdog.silence_s(now) * self.time_scale * 1e6)

    def _leave_failsafe(self, now: float) -> None:
        outage = now - self.failsafe_since if self.failsafe_since is not None else 0.0
        self.in_failsafe = False
        self._failsafe = None
        self.failsafe_since = None
        self.events.append(("notice", f"camera states back after {outage:.2f} s in failsafe: control resumed"))

    # ---- operator ----------------------------------------------------------------------------------------------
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
            self.manual_setpoint = np.array([float(values["pitch_deg"]), yaw, float(values.get("roll_deg", 0.0)), zoom])
            return f"manual pointing pitch {values['pitch_deg']:.1f} yaw {yaw:.1f}"
        return None

    def status(self) -> ControllerStatus:
        cam = self.last_camera
        return ControllerStatus(
            cam.step_id if cam else 0, cam.sim_time_us if cam else 0, episode=cam.episode if cam else 0,
            tracking=self.tracking, controller=self.controller.controller_id,
            fallback_active=int(getattr(self.controller, "fallback_active", False)),
            recognition_prob=cam.recognition_prob if cam else 0.0,
            cle_px=min(float(self.cle_px), 1e6) if self.cle_px is not None else 0.0,
            decision_time_us=min(self.last_decision_us, 1e9),
            rx_rejected=_u32(self.counters.rx_rejected), cmds_sent=_u32(self.counters.cmds_sent),
            watchdog_trips=_u32(self.counters.watchdog_trips),
            fallbacks=_u32(int(getattr(self.controller, "fallbacks", 0))),
        )  # fmt: skip


def _u32(n: int) -> int:
    return n % 2**32  # counters wrap like the fixed-width fields that carry them


# ---- command line ------------------------------------------------------------------------------------------------
def _finite(low_exclusive: bool):
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        if not math.isfinite(value) or value < 0 or (low_exclusive and value == 0):
            raise argparse.ArgumentTypeError(f"must be a finite number {'>' if low_exclusive else '>='} 0, got {text}")
        return value

    return parse


def _uav_id(text: str) -> str:
    try:
        keys.controller_alive(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def _endpoint(text: str) -> str:
    try:
        endpoint_protocol(text)
    except SecurityError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def tls_identity(args: argparse.Namespace) -> TlsIdentity | None:
    """The TLS identity from --tls-ca/--tls-cert/--tls-key: all three, or none."""
    given = [args.tls_ca, args.tls_cert, args.tls_key]
    if not any(given):
        return None
    if not all(given):
        raise SecurityError("TLS needs all of --tls-ca, --tls-cert and --tls-key")
    return TlsIdentity(Path(args.tls_ca), Path(args.tls_cert), Path(args.tls_key))


@dataclass(frozen=True)
class Settings:
    """Everything the process needs, checked before anything is opened."""

    cfg: KurlConfig
    controller: Controller
    watchdog_s: float
    time_scale: float
    zenoh_extra: dict
    signing_key: bytes | None


def settings_from_args(args: argparse.Namespace, environ: dict[str, str] | os._Environ[str] = os.environ) -> Settings:
    """Validate the command line, the configuration file, the policy and the keys; raises ConfigError, ModelError,
    SecurityError or ValueError with the reason."""
    overrides = {}
    if args.uav_id:
        overrides["uav_id"] = args.uav_id
    if args.endpoint:
        overrides["zenoh_endpoint"] = args.endpoint
    if args.mavlink_out:
        overrides["mavlink_out"] = args.mavlink_out
    cfg = load_config(args.config).with_overrides(network=overrides)
    keys.controller_alive(cfg.network.uav_id)  # a bad id in the file is as bad as one on the command line
    check_mavlink_url(cfg.network.mavlink_out)
    extra = security_config(cfg.network.zenoh_endpoint, tls_identity(args), uav_id=cfg.network.uav_id)
    key_text = args.signing_key or environ.get("KURL_MAVLINK_KEY")
    signing_key = None
    if key_text:
        from kurl_msgs.mavlink import parse_signing_key

        signing_key = parse_signing_key(key_text)
    kind, model = resolve_controller(args.controller, args.model)
    try:
        controller = make_controller(kind, cfg, model)
    except ArithmeticError as exc:  # a configuration the controller's design equations cannot use
        raise ConfigError(f"configuration unusable by the {kind} controller: {type(exc).__name__}: {exc}") from None
    time_scale = args.rtf if args.rtf else 1.0
    watchdog_s = WATCHDOG_PERIODS * cfg.time.control_period_s / args.rtf if args.rtf else args.watchdog_s
    return Settings(cfg, controller, watchdog_s, time_scale, extra, signing_key)


# ---- the process -------------------------------------------------------------------------------------------------
def run(args: argparse.Namespace) -> int:
    try:
        settings = settings_from_args(args)
    except (ConfigError, ModelError, SecurityError, ValueError) as exc:
        print(f"firmware: {exc}", file=sys.stderr)
        return 2

    import zenoh

    cfg = settings.cfg
    onboard = OnboardController(cfg, settings.controller, settings.watchdog_s, settings.time_scale)
    try:
        camera_link = _camera_component(cfg, settings.signing_key, _policy_model(args) is not None)
    except (OSError, ValueError) as exc:
        print(f"firmware: MAVLink {cfg.network.mavlink_out}: {exc}", file=sys.stderr)
        return 2
    uav = cfg.network.uav_id
    camera_inbox, uav_inbox = Inbox(), Inbox()
    stop = False

    def _stop(*_: object) -> None:
        nonlocal stop
        stop = True

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    # In real time a missing UAV state is most likely lost (it is published just before its camera state, on the same
    # link): waiting for it must not make the command late, so wait at most a tenth of the period.
    uav_wait_s = min(UAV_STATE_WAIT_S, 0.1 * cfg.time.control_period_s / args.rtf) if args.rtf else UAV_STATE_WAIT_S
    try:
        session = zenoh.open(zenoh_config(cfg.network.zenoh_endpoint, listen=False, extra=settings.zenoh_extra))
    except zenoh.ZError as exc:
        print(f"firmware: cannot open Zenoh on {cfg.network.zenoh_endpoint}: {exc}", file=sys.stderr)
        return 2
    with session:
        cmd_pub = session.declare_publisher(keys.gimbal_cmd(uav))
        status_pub = session.declare_publisher(keys.controller_status(uav))
        session.declare_subscriber(keys.uav_state(uav), uav_inbox)
        session.declare_subscriber(keys.camera_state(uav), camera_inbox)
        token = session.liveliness().declare_token(keys.controller_alive(uav))
        print(f"firmware: {args.controller} controller up on {cfg.network.zenoh_endpoint} ({uav}), "
              f"watchdog {onboard.watchdog.timeout_s:.3f} s", flush=True)  # fmt: skip
        try:
            while not stop:
                payload = camera_inbox.get(timeout=onboard.wait_s(time.monotonic()))
                for p in uav_inbox.drain():
                    onboard.on_uav_state(p)
                if payload is not None:
                    _await_uav_state(onboard, uav_inbox, payload, uav_wait_s)
                    cmd = onboard.on_camera_state(payload, time.monotonic())
                    if cmd is not None and args.inject_delay_ms:
                        time.sleep(args.inject_delay_ms / 1000.0)  # fault injection: a slow onboard computer
                else:
                    cmd = onboard.poll_watchdog(time.monotonic())
                if cmd is not None:
                    cmd_pub.put(cmd.encode())
                    status_pub.put(onboard.status().encode())
                _report_events(onboard, camera_link)  # the reason first, then the telemetry that shows it
                if cmd is not None and camera_link is not None:
                    _mavlink_step(camera_link, onboard, cfg, args)
        finally:
            token.undeclare()
            c = final_counters(onboard)
            print(f"firmware: stopped; {c['commands']} commands, {c['rx_rejected']} rejected, {c['watchdog_trips']} "
                  f"watchdog trips, {c['controller_faults']} controller faults, {c['fallback_steps']} fallback steps",
                  file=sys.stderr, flush=True)  # fmt: skip
            if args.counters_out:
                Path(args.counters_out).write_text(json.dumps(c) + "\n")
            if camera_link is not None:
                camera_link.close()
    return 0


def final_counters(onboard: OnboardController) -> dict[str, int]:
    """What the stop line and --counters-out report: commands, rejected payloads, watchdog trips, controller faults and
    the steps the policy's fallback commanded (0 for controllers without one)."""
    c = onboard.counters
    return {"commands": c.cmds_sent, "rx_rejected": c.rx_rejected, "watchdog_trips": c.watchdog_trips,
            "controller_faults": c.controller_faults,
            "fallback_steps": int(getattr(onboard.controller, "fallbacks", 0))}  # fmt: skip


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


def _policy_model(args: argparse.Namespace) -> str | None:
    """The policy a switch to the onnx controller loads: --model, else the one the process started with."""
    if args.model:
        return args.model
    return str(POLICIES[args.controller]) if args.controller in POLICIES else None


def _camera_component(cfg: KurlConfig, signing_key: bytes | None, policy_available: bool):
    url = cfg.network.mavlink_out
    if not url or url == "none":
        return None
    from firmware_sim.gimbal_manager import GimbalLimits
    from firmware_sim.mavlink_camera import CameraComponent

    cam = cfg.camera
    return CameraComponent(url, signing_key=signing_key, zoom_range=(cam.zoom_min, cam.zoom_max),
                           image_size=(cam.image_width_px, cam.image_height_px),
                           gimbal_limits=GimbalLimits.from_config(cfg.gimbal),
                           controllers=("pid", "kalman", "onnx") if policy_available else ("pid", "kalman"))  # fmt: skip


_TRACKING_NAMES = {TrackingState.IDLE: "idle", TrackingState.TRACKING: "tracking",
                   TrackingState.COASTING: "coasting", TrackingState.FAILSAFE: "failsafe"}  # fmt: skip


def _report_events(onboard: OnboardController, link) -> None:
    """Operator events to stdout and, as STATUSTEXT, to the ground station."""
    while onboard.events:
        level, text = onboard.events.popleft()
        print(f"firmware: {text}", flush=True)
        if link is not None:
            from kurl_msgs.mavlink import mavlink

            severity = {"warning": mavlink.MAV_SEVERITY_WARNING, "notice": mavlink.MAV_SEVERITY_NOTICE}
            link.statustext(text, severity.get(level, mavlink.MAV_SEVERITY_INFO))


def _mavlink_step(link, onboard: OnboardController, cfg: KurlConfig, args: argparse.Namespace) -> None:
    """Telemetry of this step to the ground station, then its commands.

    In failsafe there is no camera state: the telemetry carries the failsafe's own time and setpoint, and no target.
    """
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
        sim_time_us, pitch_deg=pitch, yaw_deg=yaw, roll_deg=roll, zoom=zoom, tracking=_TRACKING_NAMES[onboard.tracking],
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
            name = str(command.values["controller"])
            try:
                kind, model = resolve_controller(name, _policy_model(args))
                onboard.set_controller(make_controller(kind, onboard.cfg, model))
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
    p.add_argument("--uav-id", type=_uav_id, default=None)
    p.add_argument("--endpoint", type=_endpoint, default=None, help="Zenoh endpoint of the simulator")
    p.add_argument("--rtf", type=_finite(True), default=None,
                   help="real-time mode at this real-time factor: the watchdog is 3 control periods / rtf")
    p.add_argument("--watchdog-s", type=_finite(True), default=1.0,
                   help="lockstep: failsafe after this many wall-clock seconds without camera states")
    p.add_argument("--mavlink-out", default=None)
    p.add_argument("--signing-key", default=None, help="MAVLink 2 signing key, 64 hex digits (or KURL_MAVLINK_KEY)")
    p.add_argument("--counters-out", default=None, metavar="FILE.json", help="at stop, write the counters here")
    p.add_argument("--inject-delay-ms", type=_finite(False), default=0.0, help="fault injection: delay every command")
    g = p.add_argument_group("Zenoh over mutual TLS (endpoint tls/HOST:PORT)")
    g.add_argument("--tls-ca", default=None, help="CA certificate (PEM) that signed the simulator's certificate")
    g.add_argument("--tls-cert", default=None, help="this controller's certificate (PEM)")
    g.add_argument("--tls-key", default=None, help="its private key (PEM)")
    return p  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    return run(build_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
