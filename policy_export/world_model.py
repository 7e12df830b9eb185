"""The batched world model of paper §3.4: N gimbal-tracking environments advanced by ONE `step(actions[N, 4])`.

Interior function: the ground vehicles (sim_bridge.target.GroundVehicles), the UAVs flying the standoff orbit
(sim_bridge.guidance.KinematicUav, the guidance the JSBSim aircraft flies), the camera vibration of the `uav`
disturbance (sim_bridge.gimbal.CameraVibration) and the camera geometry of kurl_msgs.geometry. Correction model:
next gimbal state = CorrectionNumpy(gimbal_state, action) (without one, the interior update
kurl_msgs.layout.apply_action). SRM: p = SrmNumpy(srm_features(...)).

The camera's tracker, as in the simulator: the simulator's observation is what the payload's tracker reports, not the
projection. Here the tracker's own logic runs batched (policy_export.tracker_model: its prediction from its last report
and the gimbal's encoders, its gate and binning, TRACKING / COASTING / SEARCHING), and what it finds in its gate is
drawn from the detection model fitted on the real tracker's outcomes (policy_export.camera_report,
policy_export.detection): the vehicle (the report model's centroid and area), something else (which the track then
holds while it stays in the gate), or nothing. Episodes start with a designation at the image centre, as the
simulator's. The observation's flag f, centroid and area are that report; info["tracked"] is "the report is the
vehicle" (the simulator's score), info["visible"] the geometric truth (the centroid in the image). Without a detection
model the tracker reports the vehicle whenever it is in the image (and the signal not lost).

One step, in the simulator's order (sim_bridge.simulator.Simulator.step): the action moves the gimbal, the UAV
flies towards where the vehicle is, the vehicle drives, the camera vibrates, then the camera looks:
offset, area and visibility of the target, the tracker's report, p, the reward and the next observation.

Reward (paper §3.3, kurl_msgs.layout.tracking_reward): r = m·r_k + n·r_v.
  * r_k = p where the tracker reports the vehicle, else 0. p̄ exists only on the tracker's blob: the simulator runs the
    recognizer on the tracker's window and reports 0 when its track is not the vehicle, so a policy is paid for
    recognition only where the payload would recognise (a vehicle in the image but outside the gate, or too small to
    be detected, earns nothing), and info["p"] is the same figure as the simulator's recorded p.
  * r_v = -sqrt((x/w)² + (y/h)²) of the true image if the vehicle is in it, else -1. The centring term stays on the
    truth: the vehicle is physically there during a signal loss and after a missed detection, so a policy that keeps
    the camera on it through a loss, which is what lets the tracker find it again, is paid for it at once; scored on
    the report instead, every frame without video would pay -1 whatever the camera does, and the memory would get no
    signal to carry the target through the loss.
  Termination uses the running sum of this reward. The "no SRM" ablation sets m = 0 (`use_srm=False`).

Early termination: the running sum is Σ r over the last `cfg.reward.terminate_window` steps of the episode
(fewer at its start); the episode terminates when it falls below `cfg.reward.terminate_below`. With r ≥ -0.1 per
step, the defaults (-3 over 50 steps) end an episode once the target has been out of the image for most of the
last 50 steps.

Truncation at `cfg.time.episode_steps`. Finished environments reset in the same step (gymnasium's SAME_STEP
autoreset): the returned observation is the new episode's first, `info["final_obs"]` holds the last one.
info: p, visible, tracked, reported, tracker_state, cle_px (from the target's image centre), zoom, lost, step, done,
and "true_obs" (the observation of the true image, as a tracker that never misses would report it: for a privileged
critic); "final_*" versions where episodes ended.
Start state as the paper: 50x, aimed at the target (plus an optional aim error for training).

Signal loss: no frames reach the tracker (a miss each step), so the observation is [0, 0, z/zmax, 0, 0]; afterwards
the target is back only when the tracker finds it in its gate again. A `Scenario` fixes a loss window (the paper's
protocol: kurl_msgs.config.PAPER_SIGNAL_LOSS) and/or draws random windows per episode (training: up to two, 5-30 steps each),
so that the memory learns to carry the target through them.

Scenarios: every environment has a fixed (motion, disturbance) pair for the model's lifetime, in contiguous
blocks of equal size, so a training batch holds every combination in equal shares. The `vehicle` disturbance
changes how the vehicle drives; `uav` enables the camera vibration. Domain randomisation (per episode): UAV
airspeed, orbit radius and direction, the start's aim error (and optionally its zoom); the `vehicle` disturbance
varies the vehicle's speed (0-20 m/s) and heading.

Speed: the camera is observed by `kurl_msgs.geometry.target_in_image_f32`, the closed form of
kurl_msgs.geometry.target_in_image for the earth-stabilised gimbal, in float32 after the relative position (tests check
it against the reference to 0.05 px);
the general function builds and multiplies [N, 3, 3] float64 matrices and costs ~3 ms at N = 4096, the closed
form ~0.2 ms. `geometry="reference"` uses kurl_msgs.geometry itself. numpy's float64 sin/cos are ~8x slower than
float32's, which is why the trigonometry runs in float32. Keep OpenBLAS single-threaded (policy_export.train
does): the SRM's and the correction model's small matrix products are much slower with threads. A step is mostly
numpy's per-call cost, so every environment's frame is read in place (those in a loss window as frames with nothing in
them) rather than gathering the others, and in large batches the SRM and the report model run only on the rows that
need them (policy_export.camera_report.product_rows); the results are the same either way to a unit in the last
place of float32, and bit for bit where OpenBLAS's kernel for the CPU rounds a row alike in any batch (its choice at
run time: on an AMD EPYC host one SRM row in 449 differed).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv

from kurl_msgs import geometry as geo
from kurl_msgs.config import DISTURBANCES, MOTIONS, PAPER_SIGNAL_LOSS, KurlConfig
from kurl_msgs.layout import OBS_DIM, PAPER, PolicyLayout, apply_action, clamp_gimbal, tracking_reward
from kurl_msgs.wire import TrackerState
from policy_export.camera_report import CameraReports, Report, product_rows
from policy_export.setpoint_actions import SetpointActions
from policy_export.srm import srm_features
from sim_bridge.gimbal import CameraVibration
from sim_bridge.guidance import KinematicUav
from sim_bridge.target import GroundVehicles

_SENSOR_STREAM = 1  # the tracker's random stream: [seed, 1], as the simulator's sensor
_FRAME_INFO = ("p", "visible", "cle_px", "lost", "tracked", "reported", "tracker_state")  # also as final_* at an end


@dataclass
class _Frame:
    """One frame of environments `rows` (None: all): the true image, the signal loss, the tracker's report, p, CLE."""

    rows: np.ndarray | None
    offset: np.ndarray  # [k, 2] the target's centroid from the image centre (truth)
    area: np.ndarray  # [k] its four-point area (truth)
    visible: np.ndarray  # [k] the centroid is in the image (truth)
    lost: np.ndarray  # [k] no video (signal loss)
    report: Report
    p: np.ndarray = field(default_factory=lambda: np.zeros(0))
    cle: np.ndarray = field(default_factory=lambda: np.zeros(0))


@dataclass(frozen=True)
class Scenario:
    """What the environments fly: scenario lists, signal loss, domain randomisation, start error."""

    motions: tuple[str, ...] = ("random",)
    disturbances: tuple[str, ...] = ("none",)
    loss_start: int = -1  # fixed loss window (the paper's protocol: PAPER_SIGNAL_LOSS.start_step); -1 for none
    loss_steps: int = PAPER_SIGNAL_LOSS.steps
    random_loss_windows: int = 0  # random loss windows per episode (training), each drawn with random_loss_prob
    random_loss_prob: float = 0.0
    random_loss_start: tuple[int, int] = (20, 340)  # uniform, inclusive
    random_loss_steps: tuple[int, int] = (5, 30)
    uav_speed_mps: tuple[float, float] | None = None  # uniform per episode; None: the configured airspeed
    radius_scale: tuple[float, float] = (1.0, 1.0)  # orbit radius × uniform per episode
    clockwise_fraction: float = (
        0.0  # share of environments orbiting clockwise (KinematicUav's default is anticlockwise)
    )
    aim_error_deg: float = 0.0  # 1-sigma pointing error of the start state (pitch and yaw)
    start_zoom_prob: float = 0.0  # share of episodes that start at a log-uniform zoom in start_zoom_range (training)
    start_zoom_range: tuple[float, float] = (50.0, 400.0)

    def __post_init__(self) -> None:
        for m in self.motions:
            if m not in MOTIONS:
                raise ValueError(f"unknown motion {m!r}; expected one of {MOTIONS}")
        for d in self.disturbances:
            if d not in DISTURBANCES:
                raise ValueError(f"unknown disturbance {d!r}; expected one of {DISTURBANCES}")
        if not self.motions or not self.disturbances:
            raise ValueError("a scenario needs at least one motion and one disturbance")


def _runs(keys: list[Any], bounds: np.ndarray) -> list[tuple[slice, Any]]:
    """Merge consecutive blocks [bounds[i], bounds[i+1]) with equal keys into (slice, key) runs (empty ones dropped)."""
    runs: list[tuple[slice, Any]] = []
    for key, lo, hi in zip(keys, bounds[:-1], bounds[1:]):
        if runs and runs[-1][1] == key:
            runs[-1] = (slice(runs[-1][0].start, int(hi)), key)
        else:
            runs.append((slice(int(lo), int(hi)), key))
    return [(sl, key) for sl, key in runs if sl.stop > sl.start]


def training_scenario() -> Scenario:
    """Every motion × disturbance, random loss windows and what the full simulator will differ in."""
    return Scenario(
        motions=MOTIONS,
        disturbances=DISTURBANCES,
        loss_start=-1,
        random_loss_windows=2,
        random_loss_prob=0.6,
        uav_speed_mps=(40.0, 55.0),
        radius_scale=(0.9, 1.1),
        clockwise_fraction=0.5,
        aim_error_deg=0.3,
    )


def evaluation_scenario(
    motion: str = "random", disturbance: str = "none", loss_start: int = -1, loss_steps: int = PAPER_SIGNAL_LOSS.steps
) -> Scenario:
    """One scenario of the paper's experiments, as the simulator flies it (no randomisation)."""
    return Scenario(motions=(motion,), disturbances=(disturbance,), loss_start=loss_start, loss_steps=loss_steps)


# ----------------------------------------------------------------------------------------------------------------
# the environments
# ----------------------------------------------------------------------------------------------------------------
class WorldModel(VectorEnv):
    """N environments of the KURL tracking task, batched; a gymnasium VectorEnv with same-step autoreset."""

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP}

    def __init__(
        self,
        num_envs: int,
        cfg: KurlConfig,
        scenario: Scenario | None = None,
        *,
        srm: Any = None,
        correction: Any = None,
        detection: Any = None,
        use_srm: bool = True,
        early_termination: bool = True,
        seed: int = 0,
        geometry: str = "fast",
        layout: PolicyLayout = PAPER,
    ) -> None:
        """`srm`: callable features [N, 5] → p [N] (policy_export.srm.SrmNumpy); `correction`: callable
        (gimbal_state [N, 4], action_idx [N, 4]) → next state [N, 4] within the gimbal's limits
        (policy_export.correction.CorrectionNumpy); `detection`: the camera tracker's detection model
        (policy_export.detection.DetectionNumpy; without one the report is the target whenever it is in the image).
        `early_termination=False` flies every episode to the time limit (evaluation, as the simulator does).
        `layout`: what the policy observes and how its actions act (kurl_msgs.layout); a layout of setpoints
        (policy_export.setpoint_actions) moves the simulator's gimbal plant (the correction model is for the paper's
        increments), with the Kalman-PID's command as the prior where the layout adds residuals to it."""
        if geometry not in ("fast", "reference"):
            raise ValueError("geometry must be 'fast' or 'reference'")
        self.num_envs = num_envs
        self.cfg = cfg
        self.scenario = scenario or evaluation_scenario()
        self.srm = srm
        self.correction = correction
        self.detection = detection
        self.use_srm = use_srm
        self.early_termination = early_termination
        self.geometry = geometry
        self.layout = layout
        self.setpoints = SetpointActions(cfg, layout, num_envs) if layout.steps != "paper" else None
        dim, heads, levels = layout.obs_dim, layout.heads, layout.n_levels
        self.single_observation_space = gym.spaces.Box(-np.inf, np.inf, (dim,), np.float32)
        self.single_action_space = gym.spaces.MultiDiscrete([levels] * heads)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (num_envs, dim), np.float32)
        self.action_space = gym.spaces.MultiDiscrete(np.full((num_envs, heads), levels))
        cam = cfg.camera
        self._focal_per_zoom = float(geo.focal_px(1.0, cam))
        self._half_w, self._half_h = cam.image_width_px / 2.0, cam.image_height_px / 2.0
        self._dt = cfg.time.control_period_s
        self._m = cfg.reward.m if use_srm else 0.0
        self._n = cfg.reward.n
        self._build(seed)

    # -- construction and resets ---------------------------------------------------------------------------------
    def _build(self, seed: int) -> None:
        n, cfg, sc = self.num_envs, self.cfg, self.scenario
        self.rng = np.random.default_rng(seed)
        # (motion, disturbance) blocks of contiguous environments, ordered none | uav | both | vehicle within a
        # motion so that one GroundVehicles serves each (motion, vehicle-disturbed) run of blocks and one
        # CameraVibration each uav-disturbed run: few objects to step, and slices rather than gathers
        order = {"none": 0, "uav": 1, "both": 2, "vehicle": 3}
        combos = [(m, d) for m in sc.motions for d in sorted(sc.disturbances, key=order.__getitem__)]
        bounds = np.linspace(0, n, len(combos) + 1).round().astype(int)
        self.motion = np.empty(n, dtype=object)
        self.disturbance = np.empty(n, dtype=object)
        for (motion, disturbance), lo, hi in zip(combos, bounds[:-1], bounds[1:]):
            self.motion[lo:hi], self.disturbance[lo:hi] = motion, disturbance
        self._groups: list[tuple[slice, GroundVehicles]] = []
        for sl, (motion, disturbed) in _runs([(m, d in ("vehicle", "both")) for m, d in combos], bounds):
            target_cfg = cfg.with_overrides(
                target={"motion": motion, "disturbance": "vehicle" if disturbed else "none"}
            )
            self._groups.append((sl, GroundVehicles(sl.stop - sl.start, target_cfg.target, self.rng)))
        self._vibrations: list[tuple[slice, CameraVibration]] = [
            (sl, CameraVibration(sl.stop - sl.start, cfg.gimbal, self.rng, True))
            for sl, shaking in _runs([d in ("uav", "both") for _, d in combos], bounds)
            if shaking
        ]
        # One anticlockwise fleet flies every UAV. A clockwise orbit is the mirror image (east → -east) of an
        # anticlockwise one, and the guidance and the turn dynamics are mirror-symmetric, so clockwise UAVs fly
        # in a mirrored frame: their target is mirrored in, their position and attitude mirrored out.
        self.fleet = KinematicUav(n, cfg, self.rng, clockwise=False)
        self.clockwise = np.zeros(n, dtype=bool)
        self._mirror = np.ones((n, 3))
        self._mirrored = False  # any clockwise UAV: skip the mirroring when there is none
        self.target_pos = np.zeros((n, 3))
        self.target_vel = np.zeros((n, 3))
        for sl, vehicles in self._groups:  # the vehicles move in place: their states live in these rows (no gather)
            self.target_pos[sl], self.target_vel[sl] = vehicles.pos, vehicles.vel
            vehicles.pos, vehicles.vel = self.target_pos[sl], self.target_vel[sl]
        self.target_heading = np.zeros(n)
        self.uav_pos = np.zeros((n, 3))
        self.uav_att = np.zeros((n, 3))  # roll, pitch, yaw rad
        self.gimbal = np.zeros((n, 4))
        self._env_rows = np.arange(n)
        self.vib = np.zeros((n, 3))
        self.t = np.zeros(n, dtype=np.int64)
        # loss windows [N, W]: the fixed one, then the random ones; -1 where a window is unused
        windows = 1 + sc.random_loss_windows
        # stored window-major (contiguous rows for the per-step comparisons); loss_start, loss_end are [N, W] views
        self._loss_start_w = np.full((windows, n), -1, dtype=np.int64)
        self._loss_end_w = np.full((windows, n), -1, dtype=np.int64)
        self.loss_start, self.loss_end = self._loss_start_w.T, self._loss_end_w.T
        # the windows this scenario can open (the fixed one only with a protocol, the random ones with a probability)
        fixed = sc.loss_start >= 0 and sc.loss_steps > 0
        self._open_windows = ([0] if fixed else []) + (list(range(1, windows)) if sc.random_loss_prob > 0 else [])
        # the camera's tracker and what it holds, with the sensor's own random stream (the world's stays the same)
        self.reports = CameraReports(n, cfg, self.detection, np.random.default_rng([seed, _SENSOR_STREAM]))
        self.tracker = self.reports.tracker
        self._r_buffer = np.zeros((max(1, cfg.reward.terminate_window), n))
        self._r_sum = np.zeros(n)
        self._slot = 0

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start every environment (re-seeded when `seed` is given); returns (obs [N, 5], info)."""
        if seed is not None:
            self._build(seed)
        cam_pos = self._reset_envs(np.ones(self.num_envs, dtype=bool))
        frame = self._look(slice(None), cam_pos)
        info = self._info(frame, np.zeros(self.num_envs, dtype=bool))
        obs, info["true_obs"] = self._observations(frame, info)
        return obs, info

    def _reset_envs(self, mask: np.ndarray) -> np.ndarray:
        """New episodes for the environments in `mask` [N] bool; returns their cameras' positions [k, 3] (what their
        first frame sees from: the UAVs do not move until the next step)."""
        cfg, sc, rng = self.cfg, self.scenario, self.rng
        idx = np.flatnonzero(mask)
        k = idx.size
        for sl, vehicles in self._groups:
            sub = mask[sl]
            if sub.any():
                vehicles.reset(sub)
        self._gather_targets()
        # the orbit, domain-randomised per episode
        fleet = self.fleet
        speed = rng.uniform(*sc.uav_speed_mps, k) if sc.uav_speed_mps else np.full(k, cfg.uav.airspeed_mps)
        radius = cfg.uav.standoff_radius_m * rng.uniform(*sc.radius_scale, k)
        clockwise = rng.random(k) < sc.clockwise_fraction
        sign = np.where(clockwise, -1.0, 1.0)
        self.clockwise[idx] = clockwise
        self._mirror[idx, 1] = sign
        self._mirrored = bool(self.clockwise.any())
        fleet.airspeed_mps[idx] = speed
        fleet.radius_m[idx] = radius
        fleet.reset(self.target_pos * self._mirror if self._mirrored else self.target_pos, mask)
        self._gather_uavs(idx)  # only they moved
        # signal loss: the fixed protocol window, or a random one with the scenario's probability
        windows = self.loss_start.shape[1]
        start = np.full((k, windows), -1, dtype=np.int64)
        length = np.zeros((k, windows), dtype=np.int64)
        if sc.loss_start >= 0 and sc.loss_steps > 0:
            start[:, 0], length[:, 0] = sc.loss_start, sc.loss_steps
        if windows > 1:
            drawn = rng.random((k, windows - 1)) < sc.random_loss_prob
            lo, hi = sc.random_loss_start
            start[:, 1:] = np.where(drawn, rng.integers(lo, hi + 1, (k, windows - 1)), -1)
            length[:, 1:] = rng.integers(sc.random_loss_steps[0], sc.random_loss_steps[1] + 1, (k, windows - 1))
        self.loss_start[idx] = start
        self.loss_end[idx] = np.where(start >= 0, start + length, -1)
        # the camera: 50x, aimed at the vehicle (as the simulator starts), within an optional aim error
        cam_pos = self._camera_pos(idx)
        pitch, yaw = geo.look_angles(self.target_pos[idx] - cam_pos)
        if sc.aim_error_deg > 0:
            error = rng.normal(0.0, sc.aim_error_deg, (k, 2))
            pitch, yaw = pitch + error[:, 0], yaw + error[:, 1]
        zoom = np.full(k, cfg.camera.zoom_start)
        if sc.start_zoom_prob > 0:
            lo, hi = np.log(sc.start_zoom_range)
            zoom = np.where(rng.random(k) < sc.start_zoom_prob, np.exp(rng.uniform(lo, hi, k)), zoom)
        start_state = np.stack([pitch, yaw, np.zeros(k), zoom], axis=-1)
        self.gimbal[idx] = clamp_gimbal(start_state, cfg.gimbal, cfg.camera)
        if self.setpoints is not None:
            self.setpoints.reset(mask, self.gimbal)
        self.reports.designate(idx, self.gimbal[idx])  # the operator's box at the image centre, as the simulator
        for sl, vibration in self._vibrations:
            vibration.reset(mask[sl])
        self.vib[idx] = 0.0
        self.t[idx] = 0
        self._r_sum[idx] = (
            0.0  # (the reward buffer keeps the last episode's: step() reads it only once it is this one's)
        )
        return cam_pos

    def _gather_targets(self) -> None:
        for sl, vehicles in self._groups:
            # positions and velocities are views of these rows (_build); copied only if a vehicle replaced its array
            if vehicles.pos.base is not self.target_pos:
                self.target_pos[sl] = vehicles.pos
            if vehicles.vel.base is not self.target_vel:
                self.target_vel[sl] = vehicles.vel
            self.target_heading[sl] = vehicles.heading_rad

    def _gather_uavs(self, idx: np.ndarray | None = None) -> None:
        """The fleet's state, mirrored back to the world for clockwise orbits (of the UAVs `idx`; None: all)."""
        fleet = self.fleet
        if idx is not None:  # ±1 products: the same numbers as the copies and products below
            self.uav_pos[idx] = fleet.pos[idx] * self._mirror[idx]
            sign = self._mirror[idx, 1]
            self.uav_att[idx, 0], self.uav_att[idx, 1] = fleet.roll_rad[idx] * sign, fleet.pitch_rad[idx]
            self.uav_att[idx, 2] = fleet.yaw_rad[idx] * sign
            return
        sign = self._mirror[:, 1]
        self.uav_att[:, 1] = fleet.pitch_rad
        if self._mirrored:
            np.multiply(fleet.pos, self._mirror, out=self.uav_pos)
            np.multiply(fleet.roll_rad, sign, out=self.uav_att[:, 0])
            np.multiply(fleet.yaw_rad, sign, out=self.uav_att[:, 2])
        else:
            self.uav_pos[:] = fleet.pos
            self.uav_att[:, 0] = fleet.roll_rad
            self.uav_att[:, 2] = fleet.yaw_rad

    # -- sensing -------------------------------------------------------------------------------------------------
    def _camera_pos(self, idx: np.ndarray | slice) -> np.ndarray:
        return geo.camera_position_f32(self.uav_pos[idx], self.uav_att[idx], self.cfg.camera.mount_offset_body_m)

    def _look(self, idx: np.ndarray | slice, cam_pos: np.ndarray | None = None) -> _Frame:
        """What the camera sees in environments `idx`, and what its tracker reports of it (`cam_pos`: the cameras'
        positions [k, 3] where the caller has them)."""
        cam = self.cfg.camera
        gimbal = self.gimbal[idx]
        pointing = gimbal[:, :3] + self.vib[idx]
        if cam_pos is None:
            cam_pos = self._camera_pos(idx)
        target_pos = self.target_pos[idx]
        rel = target_pos - cam_pos
        rel32 = rel.T.astype(np.float32).T  # [k, 3] with contiguous columns
        if self.geometry == "fast":
            offset, area, visible = geo.target_in_image_rel_f32(
                rel32,
                self.target_heading[idx],
                pointing,
                gimbal[:, 3],
                self._focal_per_zoom,
                self._half_w,
                self._half_h,
            )
        else:
            cam_to_world = geo.camera_to_world(pointing[:, 0], pointing[:, 1], pointing[:, 2])
            offset, area, visible = geo.target_in_image(
                target_pos, self.target_heading[idx], cam_pos, cam_to_world, gimbal[:, 3], cam
            )
        lost = self._lost(idx)
        if self.detection is None:  # a tracker that sees the target whenever it is in the image
            seen = visible & ~lost
            report = Report(seen, offset, area, seen)
        else:
            report = self.reports.frame(
                idx, gimbal, offset, area, lost, cam_pos, pointing, rel32, self.target_heading[idx]
            )
        frame = _Frame(None if isinstance(idx, slice) else idx, offset, area, visible, lost, report)
        frame.p = self._recognition(target_pos, gimbal, visible, report.tracked, idx)
        if self.detection is not None:  # the centre of the target's image: the blob's mean offset from the centroid
            # np.linalg.norm(rel, axis=1) sums in this order, ~8x slower
            slant = np.sqrt((rel[:, 0] * rel[:, 0] + rel[:, 1] * rel[:, 1]) + rel[:, 2] * rel[:, 2])
            px_per_m = self._focal_per_zoom * gimbal[:, 3] / slant
            shift = self.detection.centroid_offset_m
            frame.cle = np.hypot(offset[:, 0] + px_per_m * shift[0], offset[:, 1] + px_per_m * shift[1])
        else:
            frame.cle = np.hypot(offset[:, 0], offset[:, 1])
        return frame

    def _recognition(
        self,
        target_pos: np.ndarray,
        gimbal: np.ndarray,
        visible: np.ndarray,
        tracked: np.ndarray,
        idx: np.ndarray | slice,
    ) -> np.ndarray:
        """The SRM's p where the tracker has the target (p̄ is computed on its blob), else 0."""
        k = visible.shape[0]
        if self.srm is None:
            return np.zeros(k)
        rows = product_rows(tracked)  # evaluated where the tracker has it (a third of the rows early in training)
        if isinstance(rows, slice):
            features = srm_features(self.uav_pos[idx], target_pos, gimbal[:, 0], gimbal[:, 3], visible)
            return np.where(tracked, self.srm(features), 0.0)
        env_rows = self._env_rows[idx][rows]
        features = srm_features(
            self.uav_pos[env_rows], target_pos[rows], gimbal[rows, 0], gimbal[rows, 3], visible[rows]
        )
        p = self.srm(features)
        out = np.zeros(k, dtype=np.result_type(p, 0.0))
        out[rows] = np.where(tracked[rows], p, 0.0)
        return out

    def _lost(self, idx: np.ndarray | slice = slice(None)) -> np.ndarray:
        """Whether the signal is lost at each environment's current step (inside one of its loss windows)."""
        t = self.t[idx]
        lost = np.zeros(t.shape[0], dtype=bool)
        for w in self._open_windows:
            lost |= (t >= self._loss_start_w[w, idx]) & (t < self._loss_end_w[w, idx])
        return lost

    def _true_observation(self, frame: _Frame, zoom: np.ndarray) -> np.ndarray:
        """kurl_msgs.layout.make_observation of the true image [k, 5] float32 (a perfect tracker's report, for a
        privileged critic and the reward's r_v)."""
        return self._make_observation(frame.offset, frame.area, frame.visible, zoom)

    def _observation(self, frame: _Frame, zoom: np.ndarray) -> np.ndarray:
        """The policy's observation [k, 5] float32: the tracker's report ([0, 0, z/zmax, 0, 0] without a detection)."""
        r = frame.report
        return self._make_observation(r.centroid, r.area, r.reported, zoom)

    def _make_observation(self, offset: np.ndarray, area: np.ndarray, seen: np.ndarray, zoom: np.ndarray) -> np.ndarray:
        """kurl_msgs.layout.make_observation [k, 5] float32 (without its per-call conversions)."""
        cam = self.cfg.camera
        obs = np.empty((seen.shape[0], OBS_DIM), dtype=np.float32)
        obs[:, 0] = np.where(seen, offset[:, 0] * np.float32(1.0 / cam.image_width_px), 0.0)
        obs[:, 1] = np.where(seen, offset[:, 1] * np.float32(1.0 / cam.image_height_px), 0.0)
        obs[:, 2] = zoom * (1.0 / cam.zoom_max)
        obs[:, 3] = np.where(seen, area * np.float32(1.0 / (cam.image_width_px * cam.image_height_px)), 0.0)
        obs[:, 4] = seen
        return obs

    # -- stepping ------------------------------------------------------------------------------------------------
    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """Advance every environment by one control period with action indices [N, 4] in 0..4.

        Returns (obs [N, 5] float32, reward [N], terminated [N], truncated [N], info); finished environments are
        already reset (info["final_obs"] holds their last observation).
        """
        cfg, n = self.cfg, self.num_envs
        actions = np.asarray(actions)
        if actions.shape != (self.num_envs, self.layout.heads):
            raise ValueError(f"actions must be [{self.num_envs}, {self.layout.heads}], got {actions.shape}")
        dt = self._dt
        # the gimbal moves; then the UAV flies towards where the vehicle is, the vehicle drives, the camera shakes
        if self.setpoints is not None:
            self.gimbal = self.setpoints.move(actions, self.gimbal)
        elif self.correction is not None:
            self.gimbal = self.correction(self.gimbal, actions)
        else:
            self.gimbal = apply_action(self.gimbal, actions, cfg)
        if self._mirrored:
            self.fleet.step(self.target_pos * self._mirror, self.target_vel * self._mirror, dt)
        else:
            self.fleet.step(self.target_pos, self.target_vel, dt)
        self._gather_uavs()
        for _, vehicles in self._groups:
            vehicles.step(dt)
        self._gather_targets()
        for sl, vibration in self._vibrations:
            self.vib[sl] = vibration.step(dt)
        self.t += 1
        frame = self._look(slice(None))
        # the paper's reward: r_k on the tracker's blob, r_v on the true image (module docstring); its running sum
        true_obs = self._true_observation(frame, self.gimbal[:, 3])
        reward = tracking_reward(true_obs, frame.p, self._m, self._n)
        # the reward that leaves the window: none while the episode is no longer than the window (the slot then still
        # holds an earlier episode's; zeroing every reset's column instead costs more than this)
        window = self._r_buffer.shape[0]
        self._r_sum += reward - np.where(self.t > window, self._r_buffer[self._slot], 0.0)
        self._r_buffer[self._slot] = reward
        self._slot = (self._slot + 1) % self._r_buffer.shape[0]
        terminated = (self._r_sum < cfg.reward.terminate_below) if self.early_termination else np.zeros(n, dtype=bool)
        truncated = (self.t >= cfg.time.episode_steps) & ~terminated
        done = terminated | truncated
        info = self._info(frame, done)
        if self.setpoints is not None:
            return self._step_with_setpoints(frame, info, reward, terminated, truncated, done)
        obs = self._observation(frame, self.gimbal[:, 3])
        info["true_obs"] = true_obs
        if done.any():
            info.update(
                final_obs=obs.copy(),
                _final_obs=done,
                final_true_obs=true_obs.copy(),
                **{f"final_{key}": info[key].copy() for key in _FRAME_INFO},
            )
            cam_pos = self._reset_envs(done)
            idx = np.flatnonzero(done)
            first = self._look(idx, cam_pos)
            zoom = self.gimbal[idx, 3]
            true_obs[idx] = self._true_observation(first, zoom)
            obs[idx] = self._observation(first, zoom)
            for key, values in self._info(first, done[idx]).items():
                info[key][idx] = values
        return obs, reward, terminated, truncated, info

    def _step_with_setpoints(
        self,
        frame: _Frame,
        info: dict[str, Any],
        reward: np.ndarray,
        terminated: np.ndarray,
        truncated: np.ndarray,
        done: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """The end of a step for a layout of setpoints: the finished episodes reset first, then every environment's
        frame is observed once (a new episode's first where one ended; the Kalman-PID, where it is the prior, keeps its
        filters and its command is the returned observation's prior). A finished episode's last observation
        (`final_obs`, only for the critic's bootstrap at the time limit) carries the prior of the step before."""
        if done.any():
            info.update(_final_obs=done, **{f"final_{key}": info[key].copy() for key in _FRAME_INFO},
                        final_obs=self.setpoints.observation(self.gimbal, frame.report.reported, frame.report.centroid,
                                                         frame.report.area, info["tracker_state"]),
                        final_true_obs=self.setpoints.observation(self.gimbal, frame.visible, frame.offset, frame.area,
                                                              info["tracker_state"]))  # fmt: skip
            cam_pos = self._reset_envs(done)
            idx = np.flatnonzero(done)
            first = self._look(idx, cam_pos)
            for name in ("offset", "area", "visible", "lost", "p", "cle"):
                getattr(frame, name)[idx] = getattr(first, name)
            for name in ("reported", "centroid", "area", "tracked"):
                getattr(frame.report, name)[idx] = getattr(first.report, name)
            for key, values in self._info(first, done[idx]).items():
                info[key][idx] = values
        obs, info["true_obs"] = self._observations(frame, info)
        return obs, reward, terminated, truncated, info

    def _observations(self, frame: _Frame, info: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
        """(the policy's observation, the true image's) of a frame of every environment; for a layout of setpoints,
        seen once by its SetpointActions (the Kalman-PID prior keeps filters)."""
        zoom = self.gimbal[:, 3]
        if self.setpoints is None:
            return self._observation(frame, zoom), self._true_observation(frame, zoom)
        r, state = frame.report, info["tracker_state"]
        vel = self.fleet.vel.copy()
        vel[:, 1] *= np.where(self.clockwise, -1.0, 1.0)  # the clockwise orbits are flown mirrored in east
        obs = self.setpoints.observe(self.gimbal, r.reported, r.centroid, r.area, state, self.t, self.uav_pos, vel,
                                 self.uav_att, self.target_pos[:, 2] - self.uav_pos[:, 2])  # fmt: skip
        return obs, self.setpoints.observation(self.gimbal, frame.visible, frame.offset, frame.area, state)

    def _info(self, frame: _Frame, done: np.ndarray) -> dict[str, Any]:
        """Truth and report of the returned observation (a new episode's first where `done`)."""
        idx = frame.rows if frame.rows is not None else slice(None)
        return {
            "p": frame.p, "visible": frame.visible, "cle_px": frame.cle, "lost": frame.lost,
            "tracked": frame.report.tracked, "reported": frame.report.reported,
            "tracker_state": self.tracker.state[idx].copy() if self.detection is not None
            else np.where(frame.report.reported, int(TrackerState.TRACKING), int(TrackerState.COASTING)),
            "zoom": self.gimbal[idx, 3].copy(), "step": self.t[idx].copy(), "done": done,
        }  # fmt: skip

    def close_extras(self, **kwargs: Any) -> None:
        pass
