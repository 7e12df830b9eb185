"""Onboard controllers (firmware_sim.controllers) in a synthetic closed loop built from kurl_msgs.geometry.

The loop is kinematic and small on purpose: a UAV circling at constant speed around a point that moves with
the target's initial velocity (so a turning target drifts off the orbit's centre, as it does from a real
guidance loop), a first-order, rate-limited gimbal integrated at the physics rate, and the camera projection
of the paper. Step k: the world reports camera state k, the controller answers a setpoint, the gimbal
moves for one period.
"""

from __future__ import annotations

import math
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from firmware_sim.controllers import (
    CONTROLLER_NAMES,
    KalmanController,
    KalmanTuning,
    ModelError,
    OnnxPolicyController,
    PidController,
    make_controller,
)
from firmware_sim.controllers.constant_velocity import ConstantVelocityFilter
from firmware_sim.controllers.kalman import lag_compensated_lead_s
from firmware_sim.onboard import OnboardController
from kurl_msgs import geometry as geo
from kurl_msgs.config import KurlConfig, load_config
from kurl_msgs.layout import ACTION_HEADS, ACTION_LEVELS, apply_action, make_observation
from kurl_msgs.wire import CameraFlags, CameraState, ControllerId, TrackingState, UavState
from tests.onnx_fixtures import GruPolicy, build_gru_policy, corrupt_copy, reference_step

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def cfg() -> KurlConfig:
    return load_config()


class OrbitWorld:
    """A UAV orbiting a ground vehicle, an earth-stabilised gimbal and a pinhole camera, stepped per period."""

    def __init__(
        self,
        cfg: KurlConfig,
        *,
        seed: int = 0,
        target_speed_mps: float = 12.0,
        target_heading_deg: float = 30.0,
        turn_rate_deg_s: float = 0.0,
        radius_m: float = 1470.0,
        altitude_m: float = 300.0,
        uav_speed_mps: float = 45.0,
        pixel_noise_px: float = 1.0,
        gimbal_offset_deg: tuple[float, float] = (0.0, 0.0),
    ) -> None:
        self.cfg = cfg
        self.rng = np.random.default_rng(seed)
        self.step_id = 0
        self.time_s = 0.0
        self.target = np.zeros(3)
        self.heading = math.radians(target_heading_deg)
        self.speed = target_speed_mps
        self.turn_rate = math.radians(turn_rate_deg_s)
        self.centre = np.zeros(3)
        self.centre_velocity = self.target_velocity()
        self.radius, self.altitude, self.uav_speed = radius_m, altitude_m, uav_speed_mps
        self.phase = math.pi  # the UAV starts south of the target
        self.pixel_noise = pixel_noise_px
        pitch, yaw = geo.look_angles((self.target - self.camera_pos())[None])
        self.gimbal = np.array(
            [pitch[0] + gimbal_offset_deg[0], yaw[0] + gimbal_offset_deg[1], 0.0, cfg.camera.zoom_start]
        )

    def target_velocity(self) -> np.ndarray:
        return self.speed * np.array([math.cos(self.heading), math.sin(self.heading), 0.0])

    def uav_pos(self) -> np.ndarray:
        ring = self.radius * np.array([math.cos(self.phase), math.sin(self.phase), 0.0])
        return self.centre + ring + np.array([0.0, 0.0, -self.altitude])

    def uav_velocity(self) -> np.ndarray:
        tangent = np.array([-math.sin(self.phase), math.cos(self.phase), 0.0])
        return self.centre_velocity + self.uav_speed * tangent

    def attitude(self) -> tuple[float, float, float]:
        v = self.uav_velocity()
        bank = math.atan2(self.uav_speed**2 / self.radius, 9.81) if self.uav_speed else 0.0
        return bank, 0.0, math.atan2(v[1], v[0])

    def camera_pos(self) -> np.ndarray:
        roll, pitch, yaw = self.attitude()
        body = geo.euler_to_matrix(np.array([roll]), np.array([pitch]), np.array([yaw]))
        return geo.camera_position(self.uav_pos()[None], body, self.cfg.camera)[0]

    def target_image(self, zoom: float | None = None) -> tuple[np.ndarray, float, bool]:
        """(offset_px, area_px, visible) of the true target, at the camera's zoom or another one."""
        g = self.gimbal
        rotation = geo.camera_to_world(g[None, 0], g[None, 1], g[None, 2])
        z = np.array([g[3] if zoom is None else zoom])
        offset, area, visible = geo.target_in_image(
            self.target[None], np.array([self.heading]), self.camera_pos()[None], rotation, z, self.cfg.camera
        )
        return offset[0], float(area[0]), bool(visible[0])

    def camera_state(self, lost: bool = False) -> CameraState:
        offset, area, visible = self.target_image()
        valid = visible and not lost
        report = offset + self.rng.normal(0.0, self.pixel_noise, 2) if valid else np.zeros(2)
        g = self.gimbal
        return CameraState(
            step_id=self.step_id,
            sim_time_us=round(self.time_s * 1e6),
            flags=int(CameraFlags.TARGET_VALID) if valid else 0,
            pitch_deg=float(g[0]),
            yaw_deg=float(g[1]),
            roll_deg=float(g[2]),
            zoom=float(g[3]),
            target_x_px=float(report[0]),
            target_y_px=float(report[1]),
            target_area_px=area if valid else 0.0,
        )

    def uav_state(self) -> UavState:
        p, v = self.uav_pos(), self.uav_velocity()
        roll, pitch, yaw = self.attitude()
        return UavState(
            step_id=self.step_id,
            sim_time_us=round(self.time_s * 1e6),
            north_m=float(p[0]),
            east_m=float(p[1]),
            down_m=float(p[2]),
            vn_mps=float(v[0]),
            ve_mps=float(v[1]),
            vd_mps=float(v[2]),
            roll_rad=roll,
            pitch_rad=pitch,
            yaw_rad=yaw,
            airspeed_mps=self.uav_speed,
            alt_agl_m=self.altitude,
        )

    def advance(self, setpoint: np.ndarray) -> None:
        """One control period: the gimbal follows the setpoint (lag, rate limits) at the physics rate."""
        g = self.cfg.gimbal
        dt = self.cfg.time.physics_dt_s
        tau = np.array(g.time_constant_s)
        rate = np.array([*g.rate_limit_deg_s, g.zoom_rate_limit_per_s])
        for _ in range(self.cfg.time.substeps):
            gap = np.asarray(setpoint, dtype=np.float64) - self.gimbal
            gap[1] = geo.wrap_deg(gap[1])
            self.gimbal = self.gimbal + np.clip(gap / tau, -rate, rate) * dt
            self.gimbal[1] = geo.wrap_deg(self.gimbal[1])
            self.heading += self.turn_rate * dt
            self.target = self.target + self.target_velocity() * dt
            self.centre = self.centre + self.centre_velocity * dt
            self.phase += self.uav_speed / self.radius * dt
        self.time_s += self.cfg.time.control_period_s
        self.step_id += 1


def run_loop(world: OrbitWorld, controller, steps: int, lost=lambda k: False, with_uav: bool = True) -> dict:
    """Close the loop for `steps` periods; per-step records of what the camera truly saw and what was commanded."""
    controller.reset(world.camera_state(), world.uav_state() if with_uav else None)
    rec: dict[str, list] = {"offset": [], "offset_400": [], "visible": [], "zoom": [], "setpoint": [], "tracking": []}
    for k in range(steps):
        state = world.camera_state(lost=lost(k))
        decision = controller.step(state, world.uav_state() if with_uav else None)
        offset, _, visible = world.target_image()
        rec["offset"].append(offset)
        rec["offset_400"].append(world.target_image(zoom=world.cfg.camera.zoom_max)[0])
        rec["visible"].append(visible)
        rec["zoom"].append(state.zoom)
        rec["setpoint"].append(decision.setpoint)
        rec["tracking"].append(decision.tracking)
        world.advance(decision.setpoint)
    return {key: np.array(values) for key, values in rec.items()}


def inside_400x(offset_400: np.ndarray, cfg: KurlConfig, margin: float = 1.0) -> np.ndarray:
    """Whether pixel offsets computed at 400x lie inside `margin` of the half-image."""
    half = np.array([cfg.camera.image_width_px, cfg.camera.image_height_px]) / 2.0
    return np.all(np.abs(offset_400) <= margin * half, axis=-1)


def signal_loss(k: int) -> bool:
    return 100 <= k < 120


# --- the process stays light ------------------------------------------------------------------------------------


def test_import_pulls_in_nothing_heavy() -> None:
    # what it imports, not how long it takes: the start-up time is a `just bench` row (0.2 s import, 0.7 s to ready)
    code = (
        "import sys; import firmware_sim.controllers; "
        "print(sorted({m.split('.')[0] for m in sys.modules} & {'torch', 'cv2', 'jsbsim', 'onnx', 'scipy'}))"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, check=True)
    heavy = out.stdout.strip()
    assert heavy == "[]", f"firmware_sim.controllers imports {heavy}"


def test_make_controller_names_and_errors(cfg: KurlConfig, tmp_path: Path) -> None:
    assert make_controller("pid", cfg).controller_id == ControllerId.PID
    assert make_controller("kalman", cfg).controller_id == ControllerId.KALMAN
    policy = build_gru_policy(tmp_path / "policy.onnx", cfg)
    onnx_controller = make_controller("onnx", cfg, policy.path)
    assert onnx_controller.controller_id == ControllerId.ONNX
    assert {make_controller(n, cfg, policy.path).name for n in CONTROLLER_NAMES} == set(CONTROLLER_NAMES)
    with pytest.raises(ModelError, match="needs a policy file"):
        make_controller("onnx", cfg)
    with pytest.raises(ValueError, match="unknown controller"):
        make_controller("lqr", cfg)


# --- PID ----------------------------------------------------------------------------------------------------------


def test_pid_converges_on_stationary_offset_without_overshoot(cfg: KurlConfig) -> None:
    # Everything still, the gimbal 2° high and 3° left of the target: a step of ~180 px at 50x.
    world = OrbitWorld(cfg, target_speed_mps=0.0, uav_speed_mps=0.0, pixel_noise_px=0.0, gimbal_offset_deg=(2.0, -3.0))
    rec = run_loop(world, PidController(cfg), steps=30)
    offset = rec["offset"]
    start = offset[0]
    assert np.all(np.abs(start) > 90)
    along = offset * np.sign(start)  # positive while short of the target, negative once past it
    assert along.min() > -2.0, f"overshoot of {-along.min():.2f} px"
    assert np.hypot(*offset[4]) < 0.05 * np.hypot(*start)  # fast: under 5 % after four periods
    assert np.hypot(*offset[-1]) < 1.0
    assert np.all(rec["setpoint"][:, 3] == cfg.camera.zoom_start)
    assert np.all(rec["setpoint"][:, 2] == 0.0)


def test_pid_tracks_the_orbit_and_holds_through_loss(cfg: KurlConfig) -> None:
    world = OrbitWorld(cfg, seed=3)
    rec = run_loop(world, PidController(cfg), steps=140, lost=signal_loss)
    cle = np.hypot(*rec["offset"].T)
    assert np.median(cle[50:100]) < 4.0  # the integral has taken out the lag behind the turning line of sight
    held = rec["setpoint"][100:120]
    assert np.all(held == rec["setpoint"][99]), "PID has no memory: it must hold its last setpoint"
    assert all(t == TrackingState.COASTING for t in rec["tracking"][100:120])
    assert all(t == TrackingState.TRACKING for t in rec["tracking"][:100])
    # It drifts by the orbit's turn: at 50x it still sees the target, at 400x it would have lost it.
    assert rec["visible"][100:120].all()
    assert not inside_400x(rec["offset_400"][119], cfg)


# --- Kalman -------------------------------------------------------------------------------------------------------


def test_lead_compensates_a_first_order_gimbal() -> None:
    # A setpoint held for T with the gimbal closing 1 - a per period: T/(1 - a) ahead puts it on a ramp exactly.
    period, tau, rate = 0.1, 0.06, 1.75
    lead = lag_compensated_lead_s(period, tau)
    a = math.exp(-period / tau)
    position = 0.0
    for k in range(30):
        setpoint = rate * (k * period + lead)
        position = setpoint + (position - setpoint) * a
    assert position == pytest.approx(rate * 30 * period, abs=1e-9)
    assert lag_compensated_lead_s(period, 0.0) == period


@pytest.mark.parametrize("with_uav", [True, False])
def test_feed_forward_alone_keeps_up_with_the_turning_line_of_sight(cfg: KurlConfig, with_uav: bool) -> None:
    # No integral: only the line-of-sight rate × the lag-compensated lead keeps the camera on the orbit's turn.
    # Without it the camera would trail by one period and the gimbal's lag, ~0.2°: 85 px at 400x.
    world = OrbitWorld(cfg, seed=6, pixel_noise_px=0.5)
    rec = run_loop(world, KalmanController(cfg, KalmanTuning(ki=0.0)), steps=80, with_uav=with_uav)
    assert rec["zoom"][40] > 0.95 * cfg.camera.zoom_max
    assert np.median(np.hypot(*rec["offset"][40:].T)) < 5.0


def test_constant_velocity_filter_estimates_from_noisy_positions() -> None:
    rng = np.random.default_rng(7)
    kf = ConstantVelocityFilter(accel_sigma=0.5)
    velocity = np.array([8.0, -9.0])
    sigma = 3.0
    for k in range(150):
        kf.predict(0.1 if k else 0.0)
        truth = np.array([100.0, 50.0]) + velocity * 0.1 * k
        kf.update(truth + rng.normal(0, sigma, 2), (sigma**2, 0.0, sigma**2), 12.0, 16.0, 3)
    assert np.linalg.norm(kf.x[:2] - truth) < 1.5
    assert np.linalg.norm(kf.x[2:] - velocity) < 0.6
    # 20 steps of prediction keep the constant-velocity track.
    kf.predict(2.0)
    assert np.linalg.norm(kf.x[:2] - (truth + velocity * 2.0)) < 3.0
    # An outlier is gated out, and the track jumps only if the target really went there.
    before = kf.x.copy()
    assert kf.update(kf.x[:2] + 200.0, (sigma**2, 0.0, sigma**2), 12.0, 16.0, 3) is False
    assert np.array_equal(kf.x, before)


@pytest.mark.parametrize("turn_rate", [0.0, 6.0])
def test_kalman_estimates_target_and_predicts_through_loss(cfg: KurlConfig, turn_rate: float) -> None:
    world = OrbitWorld(cfg, seed=1, turn_rate_deg_s=turn_rate, pixel_noise_px=2.0)
    controller = KalmanController(cfg)
    controller.reset(world.camera_state(), world.uav_state())
    estimates = []
    rec: dict[str, list] = {"offset_400": [], "zoom": [], "visible": []}
    for k in range(140):
        state = world.camera_state(lost=signal_loss(k))
        decision = controller.step(state, world.uav_state())
        if k == 99:
            estimates = [controller.ground.x.copy(), world.target[:2].copy(), world.target_velocity()[:2]]
        rec["offset_400"].append(world.target_image(zoom=cfg.camera.zoom_max)[0])
        rec["zoom"].append(state.zoom)
        rec["visible"].append(world.target_image()[2])
        world.advance(decision.setpoint)
    assert controller.mode == "ground"
    x, position, velocity = estimates
    if turn_rate == 0.0:  # a constant-velocity target: the filter's own model
        assert np.linalg.norm(x[:2] - position) < 3.0
        assert np.linalg.norm(x[2:] - velocity) < 1.0
    zoom = np.array(rec["zoom"])
    assert zoom[100] > 0.95 * cfg.camera.zoom_max  # the loss finds it zoomed in: the hard case
    # Through the 2 s gap the camera stays on the prediction: the target remains in the 400x field of view,
    # with room to spare, and is in the image when the tracker comes back.
    assert inside_400x(np.array(rec["offset_400"][100:121]), cfg, margin=0.5).all()
    assert all(rec["visible"][100:140])


def test_kalman_without_uav_state_predicts_in_image_space(cfg: KurlConfig) -> None:
    world = OrbitWorld(cfg, seed=2, pixel_noise_px=1.0)
    controller = KalmanController(cfg)
    rec = run_loop(world, controller, steps=130, lost=signal_loss, with_uav=False)
    assert controller.mode == "image"
    assert rec["zoom"][100] > 0.95 * cfg.camera.zoom_max
    # It carries the line of sight's turn (~1.75°/s) through the gap: still inside the 400x view.
    assert inside_400x(rec["offset_400"][100:121], cfg, margin=0.5).all()
    assert np.hypot(*controller.los_rate_deg_s) == pytest.approx(45.0 / 1470.0 * 180 / math.pi, rel=0.15)


def test_zoom_schedule_in_while_tracking_out_while_coasting(cfg: KurlConfig) -> None:
    world = OrbitWorld(cfg, seed=4, turn_rate_deg_s=6.0)
    long_loss = lambda k: 60 <= k < 160  # noqa: E731 - a 10 s loss: the prediction's uncertainty must grow
    rec = run_loop(world, KalmanController(cfg), steps=230, lost=long_loss)
    commanded = rec["setpoint"][:, 3]
    lens_step = cfg.gimbal.zoom_rate_limit_per_s * cfg.time.control_period_s
    assert np.all(np.abs(np.diff(commanded)) <= lens_step + 1e-9)
    # Tracking from 50x with a small error: zoom in, monotonically, to the top of the range.
    assert np.all(np.diff(commanded[:40]) >= 0)
    assert commanded[40] > 0.99 * cfg.camera.zoom_max
    # Coasting: never zoom in, and zoom out as the predicted position's uncertainty grows ...
    assert np.all(np.diff(commanded[60:160]) <= 1e-9)
    assert commanded[159] < 0.8 * cfg.camera.zoom_max
    # ... enough to keep the target in the image all along (a 6°/s turn the filter does not model).
    assert rec["visible"][60:160].all()
    # Back in track: zoom in again.
    assert commanded[-1] > 0.99 * cfg.camera.zoom_max


@pytest.mark.parametrize("gap_steps", [50, 100])
def test_kalman_ground_track_survives_a_gap_in_the_uav_states(cfg: KurlConfig, gap_steps: int) -> None:
    # A turning target seen all along, but no UAV state for 5 or 10 s: the image-space filter points meanwhile, the
    # ground filter predicts blind. When the UAV state is back, its first fix is weighed against that prediction
    # widened by a sustained manoeuvre; the bare prediction (36 m off after 5 s of a 6°/s turn) would gate it out
    # and point the camera there: 240-850 px off at 400x, out of the image after 10 s.
    def fly(allowance: bool) -> np.ndarray:
        world = OrbitWorld(cfg, seed=3, turn_rate_deg_s=6.0)
        no_uav = lambda k: 80 <= k < 80 + gap_steps  # noqa: E731
        controller = KalmanController(cfg, KalmanTuning(ground_gap_allowance=allowance))
        controller.reset(world.camera_state(), world.uav_state())
        offsets = []
        for k in range(80 + gap_steps + 15):
            decision = controller.step(world.camera_state(), None if no_uav(k) else world.uav_state())
            offsets.append(world.target_image()[0] if world.target_image()[2] else np.full(2, np.inf))
            world.advance(decision.setpoint)
        assert controller.mode == "ground"
        return np.hypot(*np.array(offsets[80 + gap_steps :]).T)

    assert fly(allowance=True).max() < 40.0  # px at ~400x: the camera stays on the target
    assert fly(allowance=False).max() > 200.0  # the bare prediction: what the allowance fixes


def test_kalman_coasts_and_widens_without_any_track(cfg: KurlConfig) -> None:
    world = OrbitWorld(cfg)
    controller = KalmanController(cfg)
    rec = run_loop(world, controller, steps=10, lost=lambda k: True)
    assert controller.mode == "none"
    assert all(t == TrackingState.COASTING for t in rec["tracking"])
    widening = rec["setpoint"][:, 3]  # widening the view to search, at the lens's pace
    assert np.all(np.diff(widening) <= 0) and widening[0] < cfg.camera.zoom_start
    assert widening[-1] == cfg.camera.search_zoom
    assert np.all(rec["setpoint"][:, :2] == rec["setpoint"][0, :2])


# --- every controller: commands within the gimbal's limits --------------------------------------------------------


def random_camera_states(cfg: KurlConfig, n: int, seed: int) -> list[CameraState]:
    rng = np.random.default_rng(seed)
    g, c = cfg.gimbal, cfg.camera
    states = []
    for k in range(n):
        states.append(
            CameraState(
                step_id=k,
                sim_time_us=k * 100_000,
                flags=int(CameraFlags.TARGET_VALID) if rng.random() < 0.7 else 0,
                pitch_deg=float(rng.uniform(*g.pitch_limits_deg)),
                yaw_deg=float(rng.uniform(-180, 180)),
                roll_deg=float(rng.uniform(*g.roll_limits_deg)),
                zoom=float(rng.uniform(c.zoom_min, c.zoom_max)),
                target_x_px=float(rng.uniform(-1, 1) * c.image_width_px / 2),
                target_y_px=float(rng.uniform(-1, 1) * c.image_height_px / 2),
                target_area_px=float(rng.uniform(0, 500)),
            )
        )
    return states


def assert_within_limits(setpoint: np.ndarray, cfg: KurlConfig) -> None:
    g, c = cfg.gimbal, cfg.camera
    assert setpoint.shape == (4,) and np.isfinite(setpoint).all()
    assert g.pitch_limits_deg[0] <= setpoint[0] <= g.pitch_limits_deg[1]
    if g.yaw_limits_deg[1] - g.yaw_limits_deg[0] >= 360.0:
        assert -180.0 <= setpoint[1] < 180.0
    else:
        assert g.yaw_limits_deg[0] <= setpoint[1] <= g.yaw_limits_deg[1]
    assert g.roll_limits_deg[0] <= setpoint[2] <= g.roll_limits_deg[1]
    assert c.zoom_min <= setpoint[3] <= c.zoom_max


@pytest.mark.parametrize("yaw_limits", [(-180.0, 180.0), (-60.0, 75.0)], ids=["continuous", "end_stops"])
@pytest.mark.parametrize("name", CONTROLLER_NAMES)
def test_every_command_the_loop_sends_is_within_the_configured_limits(
    cfg: KurlConfig, tmp_path: Path, name: str, yaw_limits: tuple[float, float]
) -> None:
    # Arbitrary frames, including ones at the mechanical limits asking to go past them: controllers say what they
    # want (finite), the loop's one safety clamp holds every command to the limits, yaw end stops included.
    cfg = cfg.with_overrides(gimbal={"yaw_limits_deg": yaw_limits})
    policy = build_gru_policy(tmp_path / "policy.onnx", cfg, weight_scale=3.0)
    controller = make_controller(name, cfg, policy.path)
    onboard = OnboardController(cfg, controller)
    at_end_stop = 0
    for state in random_camera_states(cfg, 200, seed=11):
        cmd = onboard.on_camera_state(state.encode(), now=float(state.step_id))
        assert onboard.counters.controller_faults == 0
        assert_within_limits(cmd.setpoint, cfg)
        at_end_stop += cmd.yaw_deg in (np.float32(yaw_limits[0]), np.float32(yaw_limits[1]))
    if yaw_limits[1] - yaw_limits[0] < 360.0:
        assert at_end_stop > 0, "the frames must ask for yaw beyond the end stops, or the clamp is not tested"


def test_onnx_setpoints_past_the_limits_are_clamped_by_the_loop(cfg: KurlConfig, tmp_path: Path) -> None:
    bias = np.zeros((ACTION_HEADS, ACTION_LEVELS))
    bias[0, 0] = bias[1, 4] = bias[2, 4] = bias[3, 4] = 50.0  # pitch -2, yaw +2, roll +2, zoom +2, always
    policy = build_gru_policy(tmp_path / "pinned.onnx", cfg, weight_scale=0.1, logit_bias=bias)
    controller = OnnxPolicyController(cfg, policy.path)
    state = CameraState(
        step_id=0,
        sim_time_us=0,
        flags=int(CameraFlags.TARGET_VALID | CameraFlags.EPISODE_START),
        pitch_deg=-109.9,
        yaw_deg=179.9,
        roll_deg=39.9,
        zoom=398.0,
        target_x_px=3.0,
        target_y_px=-2.0,
    )
    cmd = OnboardController(cfg, controller).on_camera_state(state.encode(), now=0.0)
    assert controller.last_action.tolist() == [0, 4, 4, 4]
    # the policy asked for pitch < -110, roll > 40, zoom > 400 and yaw past 180: the command is at the limits
    assert cmd.pitch_deg == cfg.gimbal.pitch_limits_deg[0]
    assert cmd.roll_deg == cfg.gimbal.roll_limits_deg[1]
    assert cmd.zoom == cfg.camera.zoom_max
    assert cmd.yaw_deg == pytest.approx(np.float32(179.9) + 2 * cfg.action.alpha / 398.0 - 360.0, abs=1e-4)  # wraps
    assert_within_limits(cmd.setpoint, cfg)


# --- ONNX policy --------------------------------------------------------------------------------------------------


def frames(cfg: KurlConfig, n: int = 12) -> list[CameraState]:
    """A short sequence of varied frames, the target lost in some."""
    rng = np.random.default_rng(5)
    return [
        CameraState(
            step_id=k,
            sim_time_us=k * 100_000,
            flags=0 if k in (5, 6) else int(CameraFlags.TARGET_VALID),
            pitch_deg=-11.0 + 0.1 * k,
            yaw_deg=30.0 + 0.2 * k,
            zoom=50.0 + 10 * k,
            target_x_px=float(rng.normal(0, 40)),
            target_y_px=float(rng.normal(0, 30)),
            target_area_px=20.0 + k,
        )
        for k in range(n)
    ]


def reference_logits(policy: GruPolicy, cfg: KurlConfig, states: list[CameraState], feed_back: bool) -> np.ndarray:
    """The fixture network run in numpy over frames, with the hidden state and previous action fed back or not."""
    h = np.zeros((1, 1, policy.hidden))
    prev = np.zeros((1, ACTION_HEADS))
    out = []
    for s in states:
        obs = make_observation(
            np.array([[s.target_x_px, s.target_y_px]]),
            np.array([s.target_area_px]),
            np.array([s.target_valid]),
            np.array([s.zoom]),
            cfg.camera,
        )
        logits, h_new = reference_step(policy, obs, prev, h)
        out.append(logits[0])
        if feed_back:
            h, prev = h_new, (np.argmax(logits[0], axis=-1) - ACTION_LEVELS // 2)[None].astype(np.float64)
    return np.array(out)


def test_onnx_feeds_back_its_recurrent_state(cfg: KurlConfig, tmp_path: Path) -> None:
    policy = build_gru_policy(tmp_path / "policy.onnx", cfg, seed=3)
    controller = OnnxPolicyController(cfg, policy.path)
    states = frames(cfg)
    controller.reset(states[0], None)
    logits, setpoints = [], []
    for s in states:
        decision = controller.step(s, None)
        logits.append(controller.last_logits.copy())
        setpoints.append(decision.setpoint)
        # the paper's mapping: the measured state plus the argmax increments
        measured = np.array([[s.pitch_deg, s.yaw_deg, s.roll_deg, s.zoom]])
        assert np.allclose(decision.setpoint, apply_action(measured, controller.last_action[None], cfg)[0])
        assert decision.tracking == (TrackingState.TRACKING if s.target_valid else TrackingState.COASTING)
        assert 0.0 < controller.inference_time_s < 0.05
    logits = np.array(logits)
    np.testing.assert_allclose(logits, reference_logits(policy, cfg, states, feed_back=True), rtol=1e-4, atol=1e-5)
    memoryless = reference_logits(policy, cfg, states, feed_back=False)
    assert np.abs(logits[1:] - memoryless[1:]).max() > 0.1
    # The same frames with a reset before every step (no memory) give other commands.
    forgetful = OnnxPolicyController(cfg, policy.path)
    forgetful_setpoints = []
    for s in states:
        forgetful.reset(s, None)
        forgetful_setpoints.append(forgetful.step(s, None).setpoint)
    assert not np.allclose(setpoints, forgetful_setpoints)
    # reset() clears the memory: the sequence replays exactly.
    controller.reset(states[0], None)
    replay = []
    for s in states:
        controller.step(s, None)
        replay.append(controller.last_logits.copy())
    np.testing.assert_array_equal(replay, logits)


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ({"alpha": "40.0"}, "alpha"),
        ({"beta": "2"}, "beta"),
        ({"zoom_max": "300"}, "zoom_max"),
        ({"control_period_s": "0.05"}, "control_period_s"),
        ({"policy_layout": "kurl-paper-v0"}, "policy layout 'kurl-paper-v0' is not one"),
        ({"obs_names": "x,y,z,area,f"}, "obs_names"),
        ({"action_axes": "yaw,pitch,roll,zoom"}, "action_axes"),
        ({"action_levels": "3"}, "action_levels"),
        ({"alpha": "fifty"}, "alpha"),
    ],
)
def test_onnx_rejects_metadata_of_another_configuration(
    cfg: KurlConfig, tmp_path: Path, override: dict[str, str], message: str
) -> None:
    policy = build_gru_policy(tmp_path / "policy.onnx", cfg, metadata=override)
    with pytest.raises(ModelError, match=message):
        OnnxPolicyController(cfg, policy.path)


def test_onnx_rejects_missing_metadata_and_a_changed_config(cfg: KurlConfig, tmp_path: Path) -> None:
    policy = build_gru_policy(tmp_path / "policy.onnx", cfg, drop_metadata=["weights_sha256", "train_config"])
    with pytest.raises(ModelError, match="'train_config' is missing; metadata key 'weights_sha256' is missing"):
        OnnxPolicyController(cfg, policy.path)
    good = build_gru_policy(tmp_path / "good.onnx", cfg)
    with pytest.raises(ModelError, match="beta"):
        OnnxPolicyController(cfg.with_overrides(action={"beta": 4.0}), good.path)


@pytest.mark.parametrize(
    ("variant", "message"),
    [
        ({"obs_dim": 6}, "obs: shape"),
        ({"levels": 3}, "logits: shape"),
        ({"with_prev_action": False}, "inputs are"),
        ({"runtime_logits_shape": (-1, 2, 10)}, r"returns logits \[1, 2, 10\]"),
    ],
)
def test_onnx_rejects_wrong_shapes(cfg: KurlConfig, tmp_path: Path, variant: dict, message: str) -> None:
    policy = build_gru_policy(tmp_path / "policy.onnx", cfg, **variant)
    with pytest.raises(ModelError, match=message):
        OnnxPolicyController(cfg, policy.path)


def test_onnx_rejects_missing_and_corrupted_files(cfg: KurlConfig, tmp_path: Path) -> None:
    with pytest.raises(ModelError, match="not found"):
        OnnxPolicyController(cfg, tmp_path / "nowhere.onnx")
    policy = build_gru_policy(tmp_path / "policy.onnx", cfg)
    with pytest.raises(ModelError, match="cannot load"):
        OnnxPolicyController(cfg, corrupt_copy(policy.path, tmp_path / "truncated.onnx"))
    (tmp_path / "empty.onnx").write_bytes(b"")
    with pytest.raises(ModelError):
        OnnxPolicyController(cfg, tmp_path / "empty.onnx")
    with pytest.raises(ModelError):
        OnnxPolicyController(cfg, tmp_path)  # a directory


def test_onnx_nan_output_is_the_kalman_controller(cfg: KurlConfig, tmp_path: Path) -> None:
    # A policy that always returns NaN flies exactly as the Kalman controller would.
    policy = build_gru_policy(tmp_path / "nan.onnx", cfg, nan_output="always")
    onnx_world, kalman_world = OrbitWorld(cfg, seed=9), OrbitWorld(cfg, seed=9)
    controller = OnnxPolicyController(cfg, policy.path)
    onnx_rec = run_loop(onnx_world, controller, steps=130, lost=signal_loss)
    kalman_rec = run_loop(kalman_world, KalmanController(cfg), steps=130, lost=signal_loss)
    np.testing.assert_array_equal(onnx_rec["setpoint"], kalman_rec["setpoint"])
    assert controller.fallbacks == 130 and controller.fallback_active
    assert controller.last_fallback_reason == "non-finite policy output"


def test_onnx_falls_back_only_while_output_is_not_finite(cfg: KurlConfig, tmp_path: Path) -> None:
    # This policy holds the camera still while it sees the target and returns NaN while it does not: the Kalman
    # fallback, which has watched every frame, must take over with the target's track and steer onto it.
    hold = np.zeros((ACTION_HEADS, ACTION_LEVELS))
    hold[:, ACTION_LEVELS // 2] = 50.0
    policy = build_gru_policy(tmp_path / "nan_when_lost.onnx", cfg, nan_output="when_lost", logit_bias=hold)
    world = OrbitWorld(cfg, seed=4)
    controller = OnnxPolicyController(cfg, policy.path)
    loss = lambda k: 30 <= k < 50  # noqa: E731
    rec = run_loop(world, controller, steps=50, lost=loss)
    assert controller.fallbacks == 20 and controller.fallback_active
    # Held by the policy for 30 steps, the camera fell behind the orbit's turn ...
    assert np.hypot(*rec["offset"][29]) > 100
    # ... and the fallback, steering on the prediction alone, brought the target back near the centre.
    assert np.hypot(*rec["offset"][-1]) < 10
    state = world.camera_state()
    controller.step(state, world.uav_state())
    assert not controller.fallback_active and controller.fallbacks == 20


def _fused(kalman: KalmanController) -> bytes:
    """Everything a Kalman controller holds of the frames it has seen."""
    return pickle.dumps({k: v for k, v in vars(kalman).items() if k not in ("cfg", "tuning", "_k")})


def test_the_fallback_fuses_each_frame_once_the_command_is_out_and_flies_the_same(
    cfg: KurlConfig, tmp_path: Path
) -> None:
    # A paper-layout policy leaves its fallback's fusion of a frame until its command is out (after_command). The
    # fallback still fuses every frame: after each one it holds what a Kalman filter watching the same frames holds,
    # and the commands (the policy's, then the fallback's through a loss) are those of a controller whose
    # after_command is never called (it catches up when the next frame comes).
    hold = np.zeros((ACTION_HEADS, ACTION_LEVELS))
    hold[:, ACTION_LEVELS // 2] = 50.0
    policy = build_gru_policy(tmp_path / "nan_when_lost.onnx", cfg, nan_output="when_lost", logit_bias=hold)
    later, never = OnnxPolicyController(cfg, policy.path), OnnxPolicyController(cfg, policy.path)
    watcher = KalmanController(cfg)
    world = OrbitWorld(cfg, seed=4)
    for controller in (later, never, watcher):
        controller.reset(world.camera_state(), world.uav_state())
    deferred = 0
    for k in range(60):
        state, uav = world.camera_state(lost=30 <= k < 50), world.uav_state()
        decision, reference = later.step(state, uav), never.step(state, uav)
        np.testing.assert_array_equal(decision.setpoint, reference.setpoint)
        unfused = _fused(later.fallback)
        later.after_command()
        deferred += _fused(later.fallback) != unfused
        if k < 30:  # the policy in control: the fallback has only watched
            watcher.observe(state, uav)
            assert _fused(later.fallback) == _fused(watcher)
        world.advance(decision.setpoint)
    assert later.fallbacks == never.fallbacks == 20
    assert deferred >= 30  # the frames the policy commanded were fused after their command


def test_a_kalman_step_leaves_the_line_of_sight_correction_until_after_its_command_and_flies_the_same(
    cfg: KurlConfig,
) -> None:
    # With a ground track the command aims with the ground filter, so step() only gates the line-of-sight report and
    # after_command() corrects that filter. A controller fusing at once (observe without defer, then command) and one
    # whose after_command is never called (its filter settles when it is next read) command the same on every frame,
    # and after after_command all three hold the same state; the last loses the target for a while, so the
    # line-of-sight filter is read (image aiming, the coast) while a correction may wait.
    deferring, at_once, never = KalmanController(cfg), KalmanController(cfg), KalmanController(cfg)
    world = OrbitWorld(cfg, seed=6)
    for controller in (deferring, at_once, never):
        controller.reset(world.camera_state(), world.uav_state())
    waited = 0
    for k in range(80):
        lost, with_uav = 40 <= k < 55, not 20 <= k < 30  # a loss, and a gap in the UAV states (image aiming)
        state, uav = world.camera_state(lost=lost), world.uav_state() if with_uav else None
        decision = deferring.step(state, uav)
        waited += deferring.los._deferred is not None
        at_once.observe(state, uav)
        reference = at_once.command(state, uav)
        np.testing.assert_array_equal(decision.setpoint, reference.setpoint)
        np.testing.assert_array_equal(never.step(state, uav).setpoint, reference.setpoint)
        deferring.after_command()
        assert _fused(deferring) == _fused(at_once), k
        world.advance(decision.setpoint)
    assert waited >= 40  # the frames with a ground track and a report deferred their correction
    never.los.settle()
    assert _fused(never) == _fused(at_once)


def test_a_residual_layout_policy_flies_the_kalman_pid_plus_its_residual(cfg: KurlConfig, tmp_path: Path) -> None:
    # One controller runs any layout it knows: a kurl_plus policy pinned at its middle levels commands exactly what the
    # Kalman-PID commands on the same frames; pinned at its outer levels, that plus the levels' residuals.
    from kurl_msgs.layout import KALMAN_RESIDUAL, action_setpoint

    states = frames(cfg, 24)
    for pinned, label in ((KALMAN_RESIDUAL.hold_index, "hold"), (np.array([4, 0, 3]), "residual")):
        bias = np.zeros((KALMAN_RESIDUAL.heads, KALMAN_RESIDUAL.n_levels))
        bias[np.arange(KALMAN_RESIDUAL.heads), pinned] = 50.0
        policy = build_gru_policy(tmp_path / f"{label}.onnx", cfg, layout=KALMAN_RESIDUAL, weight_scale=0.1,
                                  logit_bias=bias)  # fmt: skip
        controller = OnnxPolicyController(cfg, policy.path)
        assert controller.layout is KALMAN_RESIDUAL
        reference = KalmanController(cfg)
        controller.reset(states[0], None)
        reference.reset(states[0], None)
        for s in states:
            decision = controller.step(s, None)
            prior = reference.step(s, None).setpoint
            assert controller.last_action.tolist() == pinned.tolist()
            want = action_setpoint(KALMAN_RESIDUAL, pinned[None], s.gimbal[None], prior[None], cfg)[0]
            np.testing.assert_allclose(decision.setpoint, want, rtol=0, atol=1e-9)
        assert label == "residual" or np.allclose(want, prior)


def test_a_policy_whose_observation_does_not_match_its_layout_is_refused(cfg: KurlConfig, tmp_path: Path) -> None:
    from kurl_msgs.layout import KALMAN_RESIDUAL

    policy = build_gru_policy(tmp_path / "short.onnx", cfg, layout=KALMAN_RESIDUAL, obs_dim=5)
    with pytest.raises(ModelError, match=r"obs: shape .* the contract wants \[batch, 13\]"):
        OnnxPolicyController(cfg, policy.path)
