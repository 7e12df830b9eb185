"""The onboard control logic, transport-free: the operator's mode, the active controller, the one safety clamp, the
watchdog and its failsafe, and the health counters.

Watchdog and failsafe. When no valid camera state has arrived for three control periods (3 × 0.1 s / rtf in real-time
mode, `--watchdog-s` of wall clock in lockstep), the controller enters failsafe: once per control period it sends a
GimbalCmd with mode FAILSAFE that points at where its estimator predicts the target now (firmware_sim.failsafe) and
zooms out to the widest view to search. It reports TrackingState.FAILSAFE and `watchdog_trips` in ControllerStatus,
and leaves failsafe by itself on the next valid camera state. The last camera state of an episode (EPISODE_END)
disarms the watchdog until the next state arrives: between episodes and after the run's last one the simulator is
silent by design. Malformed, stale or repeated payloads are counted (`rx_rejected`) and never feed the watchdog nor
reach a controller.

The safety clamp. Controllers, the operator's pointing and the failsafe say where they want the gimbal; every command
that leaves goes through `OnboardController.safe_setpoint`, which holds it to the configured limits (pitch, roll and
zoom ranges; yaw wrapped, or clipped at end stops when the gimbal has them).
"""

from __future__ import annotations

import contextlib
import math
import sys
import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from firmware_sim.controllers import Controller
from firmware_sim.failsafe import FailsafePointing
from firmware_sim.watchdog import Watchdog
from kurl_msgs.config import KurlConfig
from kurl_msgs.layout import clamp_gimbal_of_one
from kurl_msgs.wire import (
    CameraState,
    ControllerStatus,
    GimbalCmd,
    GimbalMode,
    StepGate,
    TrackingState,
    UavState,
    WireError,
)

WATCHDOG_PERIODS = 3  # camera states missing for this many control periods trip the watchdog
IDLE_WAIT_S = 0.2  # the longest the loop blocks, so SIGTERM and the watchdog are looked at
REJECTIONS_LOGGED = 5  # the first few rejection reasons go to stderr; the counter counts them all


@dataclass
class Counters:
    rx_rejected: int = 0  # payloads that failed to decode, or stale/repeated steps
    cmds_sent: int = 0  # gimbal commands, failsafe ones included
    watchdog_trips: int = 0
    controller_faults: int = 0  # steps where the controller raised or gave a non-finite setpoint (held instead)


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
        self._failsafe: FailsafePointing | None = None
        self._next_failsafe_at = 0.0
        self.last_setpoint: np.ndarray | None = None  # the last command sent, as clamped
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

    def safe_setpoint(self, setpoint: np.ndarray) -> np.ndarray:
        """A setpoint [4] held to the configured limits: what every command carries."""
        pitch, yaw, roll, zoom = np.asarray(setpoint, dtype=np.float64).tolist()
        return np.array(clamp_gimbal_of_one(pitch, yaw, roll, zoom, self.cfg.gimbal, self.cfg.camera))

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
        self.tracking = tracking
        self._report_fallback()
        if camera.episode_end:
            # the episode's last frame: the simulator resets, or the run ends, and says so; silence until the next
            # episode's first frame is not a lost link (a stream that stops mid-episode still trips the watchdog)
            self.watchdog.disarm()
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
        """The command that goes out: the setpoint through the safety clamp, remembered and counted."""
        self.last_setpoint = self.safe_setpoint(setpoint)
        self.counters.cmds_sent += 1
        return GimbalCmd.from_setpoint(
            step_id, sim_time_us, episode, mode, self.controller.controller_id, self.last_setpoint
        )

    def _decide(self, camera: CameraState, uav: UavState | None, new_episode: bool) -> tuple[np.ndarray, TrackingState]:
        # A flight loop must outlive a controller bug: whatever a controller raises or returns that is not a finite
        # setpoint, the gimbal holds where it is for this step, and the fault is counted and reported.
        try:
            if new_episode:
                self._episode = camera.episode
                self.controller.reset(camera, uav)
            if self.mode != GimbalMode.TRACK:
                self.cle_px = None
                manual = self.manual_setpoint
                return (manual if manual is not None else camera.gimbal), TrackingState.IDLE
            decision = self.controller.step(camera, uav)
            setpoint = np.asarray(decision.setpoint, dtype=np.float64)
            # four floats through math.isfinite: a third of np.isfinite(...).all()'s cost on an array this small
            if setpoint.shape != (4,) or not all(map(math.isfinite, setpoint.tolist())):
                raise ValueError(f"non-finite or misshapen setpoint {setpoint!r}")
        except Exception as exc:  # see above: counted, reported, and the gimbal holds
            self._controller_fault("controller fault, holding", exc, camera, uav)
            self.cle_px = None
            held = self.last_setpoint
            return (held if held is not None else camera.gimbal), TrackingState.COASTING
        self.cle_px = decision.cle_px
        return setpoint, decision.tracking

    def after_command(self) -> None:
        """Once the command has gone out: the controller's work on this frame that the command did not wait for (a
        policy's fallback fusing it). A fault there is counted and reported as one in the decision, and the controller
        starts afresh from this frame; the command that went out stands."""
        try:
            self.controller.after_command()
        except Exception as exc:
            self._controller_fault("controller fault after the command", exc, self.last_camera, self.last_uav)

    def _controller_fault(self, what: str, exc: Exception, camera: CameraState | None, uav: UavState | None) -> None:
        """A controller raised: counted, reported (the first few), and the controller started afresh from `camera`,
        since its memory may hold what made it fail (a NaN in a filter)."""
        self.counters.controller_faults += 1
        if self.counters.controller_faults <= REJECTIONS_LOGGED:
            self.events.append(("warning", f"{what}: {type(exc).__name__}: {exc}"[:200]))
        if camera is not None:
            with contextlib.suppress(Exception):
                self.controller.reset(camera, uav)

    def _report_fallback(self) -> None:
        active = self.controller.fallback_active
        if active and not self._fallback_was_active:
            reason = self.controller.last_fallback_reason or "policy output rejected"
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
        self.counters.watchdog_trips += 1
        self.tracking = TrackingState.FAILSAFE
        self.cle_px = None
        camera = self.last_camera
        if self.last_setpoint is None:
            self.last_setpoint = camera.gimbal
        uav = self.last_uav if self.last_uav is not None and self.last_uav.episode == camera.episode else None
        self._failsafe = FailsafePointing(self.cfg, self.controller.estimator, camera, uav)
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
            setpoint = self._failsafe.update(elapsed_s, self.last_setpoint)
        else:
            setpoint = self.manual_setpoint if self.manual_setpoint is not None else self.last_setpoint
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

    def final_counts(self) -> dict[str, int]:
        """What the stop line and --counters-out report: commands, rejected payloads, watchdog trips, controller
        faults and the steps the policy's fallback commanded (0 for controllers without one)."""
        c = self.counters
        return {"commands": c.cmds_sent, "rx_rejected": c.rx_rejected, "watchdog_trips": c.watchdog_trips,
                "controller_faults": c.controller_faults, "fallback_steps": int(self.controller.fallbacks)}  # fmt: skip

    def status(self) -> ControllerStatus:
        cam = self.last_camera
        return ControllerStatus(
            cam.step_id if cam else 0, cam.sim_time_us if cam else 0, episode=cam.episode if cam else 0,
            tracking=self.tracking, controller=self.controller.controller_id,
            fallback_active=int(self.controller.fallback_active),
            recognition_prob=cam.recognition_prob if cam else 0.0,
            cle_px=min(float(self.cle_px), 1e6) if self.cle_px is not None else 0.0,
            decision_time_us=min(self.last_decision_us, 1e9),
            rx_rejected=_u32(self.counters.rx_rejected), cmds_sent=_u32(self.counters.cmds_sent),
            watchdog_trips=_u32(self.counters.watchdog_trips), fallbacks=_u32(self.controller.fallbacks),
        )  # fmt: skip


def _u32(n: int) -> int:
    return n % 2**32  # counters wrap like the fixed-width fields that carry them
