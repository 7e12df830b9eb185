"""The world-model backend of `just eval`: E episodes of one method as one batch of policy_export.world_model.

The policies fly through ONNX Runtime, greedily, with their hidden state and previous action fed back (as the
onboard controller runs them; policy_export.rollout), in the layout their metadata names: the paper's actions go
through the world model's correction model, a setpoint layout's (kurl_plus) drive the gimbal plant, as in training. pid and kalman run in the onboard controller's own loop, fed CameraState/UavState messages
built from the world model's state; they command setpoints, which the correction model (a function of actions)
cannot take, so their setpoints drive the simulator's gimbal plant, the plant the correction model was fitted to.
The limit (protocols.LIMIT) drives the same plant from the truth: sim_bridge.bound's setpoint onto the next frame's
line of sight (BoundDriver).
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from kurl_msgs import geometry as geo
from kurl_msgs.config import KurlConfig, load_config
from kurl_msgs.layout import ACTION_HEADS, LEVEL_OFFSET, PAPER
from policy_export.evaluation.model_files import ModelFiles, RunInputs
from policy_export.evaluation.protocols import LIMIT, Protocol, flies_policy
from policy_export.evaluation.records import EpisodeRecords
from policy_export.rollout import Act, GreedyPolicy, InfoRecorder, fly, onnx_step

HOLD_ACTION = LEVEL_OFFSET  # the index of the paper's 0: no increment


class PlantGimbal:
    """The simulator's gimbal plant (sim_bridge.gimbal.GimbalPlant) as the world model's gimbal transition.

    Passed to WorldModel as its `correction` callable: the world model asks for the next gimbal state given the
    current one and an action; this ignores the action and tracks `setpoint` [N, 4], which the controllers that
    command absolute setpoints (pid, kalman) set before every step.
    """

    def __init__(self, n: int, cfg: KurlConfig) -> None:
        from sim_bridge.gimbal import GimbalPlant

        self.cfg = cfg
        self.plant = GimbalPlant(n, cfg.gimbal, cfg.camera)
        self.setpoint = self.plant.state.copy()

    def reset(self, gimbal_state: np.ndarray) -> None:
        self.plant.reset(gimbal_state)
        self.setpoint = self.plant.state.copy()

    def __call__(self, gimbal_state: np.ndarray, action_idx: np.ndarray) -> np.ndarray:
        t = self.cfg.time
        return self.plant.step(self.setpoint, t.control_period_s, t.substeps).copy()


def uav_velocity(wm: Any) -> np.ndarray:
    """World-frame UAV velocities [N, 3] of a world model (its clockwise orbits are flown mirrored in east)."""
    vel = wm.fleet.vel.copy()
    vel[:, 1] *= np.where(wm.clockwise, -1.0, 1.0)
    return vel


def world_model_pointing_error(wm: Any) -> np.ndarray:
    """Angle [N] between each camera's optical axis (vibration included) and its line of sight to the target, deg:
    sim_bridge.simulator's definition."""
    cam_pos = geo.camera_position_f32(wm.uav_pos, wm.uav_att, wm.cfg.camera.mount_offset_body_m)
    pointing = wm.gimbal[:, :3] + wm.vib
    axis = geo.camera_to_world(pointing[:, 0], pointing[:, 1], pointing[:, 2])[:, :, 2]
    los = wm.target_pos - cam_pos
    cos = np.einsum("ij,ij->i", axis, los) / np.linalg.norm(los, axis=1)
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def world_model_messages(wm: Any, obs: np.ndarray, info: dict[str, Any], step: int) -> tuple[list[bytes], list[bytes]]:
    """The encoded CameraState and UavState of every environment, as the simulator would publish them.

    The tracker's report is the observation (zeros while it reports nothing: the signal is lost, or its detection
    missed); its state is the world model's tracker's; the gimbal angles are the measured ones (vibration is not seen
    by the encoders); p is the SRM's.
    """
    from kurl_msgs.wire import CameraFlags, CameraState, UavState

    cam = wm.cfg.camera
    w, h = cam.image_width_px, cam.image_height_px
    sim_time_us = round(step * wm.cfg.time.control_period_s * 1e6)
    vel = uav_velocity(wm)
    cameras, uavs = [], []
    for i in range(wm.num_envs):
        valid = bool(obs[i, 4] > 0.5)
        flags = CameraFlags.RECOGNITION_VALID | (CameraFlags.TARGET_VALID if valid else 0)
        flags |= CameraFlags.EPISODE_START if step == 0 else 0
        g = wm.gimbal[i]
        cameras.append(
            CameraState(
                step,
                sim_time_us,
                episode=0,
                flags=int(flags),
                pitch_deg=float(g[0]),
                yaw_deg=float(g[1]),
                roll_deg=float(g[2]),
                zoom=float(g[3]),
                target_x_px=float(obs[i, 0]) * w,
                target_y_px=float(obs[i, 1]) * h,
                target_area_px=float(obs[i, 3]) * w * h,
                recognition_prob=float(info["p"][i]) if valid else 0.0,
                tracker_state=int(info["tracker_state"][i]),
            ).encode()
        )
        pos, att = wm.uav_pos[i], wm.uav_att[i]
        uavs.append(UavState(
            step, sim_time_us, episode=0, north_m=float(pos[0]), east_m=float(pos[1]), down_m=float(pos[2]),
            vn_mps=float(vel[i, 0]), ve_mps=float(vel[i, 1]), vd_mps=float(vel[i, 2]), roll_rad=float(att[0]),
            pitch_rad=float(att[1]), yaw_rad=float(att[2]), airspeed_mps=float(wm.fleet.airspeed_mps[i]),
            alt_agl_m=float(wm.target_pos[i, 2] - pos[2]),
        ).encode())  # fmt: skip
    return cameras, uavs


class FirmwareDriver:
    """pid or kalman in the onboard controller's own loop, one per environment of `wm`, driving its PlantGimbal.

    An `Act` for policy_export.rollout.fly: it returns the hold action (the plant ignores actions) after setting
    the plant's setpoints from the controllers' commands."""

    def __init__(self, method: str, cfg: KurlConfig, wm: Any, gimbal: PlantGimbal) -> None:
        from firmware_sim.controllers import make_controller
        from firmware_sim.onboard import OnboardController

        self.wm, self.gimbal = wm, gimbal
        self.onboard = [OnboardController(cfg, make_controller(method, cfg)) for _ in range(wm.num_envs)]
        self.period_s = cfg.time.control_period_s

    def __call__(self, obs: np.ndarray, info: dict[str, Any], step: int) -> np.ndarray:
        wm = self.wm
        if step == 0:  # a new batch of episodes: the plant starts where the world model's gimbal does
            self.gimbal.reset(wm.gimbal)
        cameras, uavs = world_model_messages(wm, obs, info, step)
        setpoint = np.empty((wm.num_envs, 4))
        now = step * self.period_s  # lockstep: the watchdog sees one state per period
        for i, (onboard, camera, uav) in enumerate(zip(self.onboard, cameras, uavs)):
            onboard.on_uav_state(uav)
            cmd = onboard.on_camera_state(camera, now=now)
            if cmd is None:
                raise RuntimeError(
                    f"the onboard controller rejected a world-model camera state: {onboard.last_rejection}"
                )
            setpoint[i] = cmd.setpoint
        self.gimbal.setpoint = setpoint
        return np.full((wm.num_envs, ACTION_HEADS), HOLD_ACTION)


class BoundDriver:
    """The truth-fed bound in the world model: every period, sim_bridge.bound's setpoint for `wm`'s PlantGimbal onto the
    line of sight to the true target's centre (half its height up) at the next frame, the vibration the encoders miss
    taken out: the simulator's bound (sim_bridge.bound.truth_pointing), on the same point.

    The next frame's truth comes from a shadow world model of the same seed and scenario flown one step ahead: what the
    world draws (the vehicle, the orbit, the vibration) does not depend on the camera, so the shadow's next frame is
    the one `wm` will reach; every step checks that it was. An `Act` for policy_export.rollout.fly: it returns the
    hold action (the plant ignores actions)."""

    def __init__(self, cfg: KurlConfig, wm: Any, gimbal: PlantGimbal, seed: int) -> None:
        from policy_export.world_model import WorldModel
        from sim_bridge.render import DEFAULT_RENDER

        self.cfg, self.wm, self.gimbal = cfg, wm, gimbal
        self.centre_up = np.array([0.0, 0.0, -0.5 * DEFAULT_RENDER.vehicle_height_m])  # NED: up is -z
        self.shadow = WorldModel(wm.num_envs, cfg, wm.scenario, early_termination=False, seed=seed)
        self.hold = np.full((wm.num_envs, ACTION_HEADS), HOLD_ACTION)
        self._predicted: np.ndarray | None = None

    def __call__(self, obs: np.ndarray, info: dict[str, Any], step: int) -> np.ndarray:
        from sim_bridge.bound import bound_setpoint

        wm, shadow = self.wm, self.shadow
        if step == 0:  # a new batch of episodes: the plant starts where the world model's gimbal does
            self.gimbal.reset(wm.gimbal)
            shadow.reset()
        elif not np.array_equal(self._predicted, _world_truth(wm)):
            raise RuntimeError(f"the bound's shadow world model left the evaluated one at step {step}")
        shadow.step(self.hold)  # to the next frame
        self._predicted = _world_truth(shadow)
        cam_pos = geo.camera_position_f32(shadow.uav_pos, shadow.uav_att, self.cfg.camera.mount_offset_body_m)
        pitch, yaw = geo.look_angles(shadow.target_pos + self.centre_up - cam_pos)
        self.gimbal.setpoint = bound_setpoint(wm.gimbal, pitch - shadow.vib[:, 0], yaw - shadow.vib[:, 1], self.cfg)
        return self.hold


def _world_truth(wm: Any) -> np.ndarray:
    """What the bound reads of a world model's frame: target, UAV position and attitude, vibration [N, 12]."""
    return np.concatenate([wm.target_pos, wm.uav_pos, wm.uav_att, wm.vib], axis=1)


def load_policy(path: Path, cfg: KurlConfig, n: int) -> GreedyPolicy:
    """An exported policy for `n` environments, batched, checked as the onboard controller checks it at load."""
    from firmware_sim.controllers.onnx_policy import (
        ModelError,
        graph_ports,
        io_mismatches,
        metadata_mismatches,
        open_session,
    )
    from kurl_msgs.layout import layout_of

    session = open_session(Path(path))
    metadata = dict(session.get_modelmeta().custom_metadata_map)
    problems = metadata_mismatches(metadata, cfg)
    if problems:
        raise ModelError(f"policy {path} does not fit this configuration: " + "; ".join(problems))
    layout = layout_of(metadata)
    io_problems, hidden_shape = io_mismatches(*graph_ports(session), layout)
    if io_problems or hidden_shape is None:
        raise ModelError(f"policy {path} does not fit this configuration: " + "; ".join(io_problems))
    return GreedyPolicy(onnx_step(session), hidden_shape, n, layout)


def run_world_model(
    method: str, protocol: Protocol, episodes: int, cfg: KurlConfig, models: ModelFiles, steps: int | None = None
) -> EpisodeRecords:
    """`episodes` episodes of one method (or of the limit) in the world model, as one batch, without early
    termination."""
    from policy_export.world_model import WorldModel, evaluation_scenario

    t0 = time.perf_counter()
    steps = steps or cfg.time.episode_steps
    srm = correction = detection = None
    if models.srm is not None:
        from policy_export.srm import SrmNumpy

        srm = SrmNumpy.load(models.srm)
    if models.detection is not None:
        from policy_export.detection import DetectionNumpy

        detection = DetectionNumpy.load(models.detection)
    scenario = evaluation_scenario(protocol.motion, protocol.disturbance, protocol.loss_start, protocol.loss_steps)
    layout = PAPER
    policy: GreedyPolicy | None = None
    if flies_policy(method):
        if method not in models.policies:
            raise FileNotFoundError(f"no policy file for {method}")
        policy = load_policy(models.policies[method], cfg, episodes)
        layout = policy.layout
        if models.correction is not None and layout.steps == "paper":  # setpoint layouts drive the plant
            from policy_export.correction import CorrectionNumpy

            correction = CorrectionNumpy.load(models.correction)
    else:
        correction = PlantGimbal(episodes, cfg)
    wm = WorldModel(
        episodes,
        cfg,
        scenario,
        srm=srm,
        correction=correction,
        detection=detection,
        early_termination=False,
        seed=protocol.seed,
        layout=layout,
    )
    act: Act
    if policy is not None:
        act = policy
    elif method == LIMIT:
        act = BoundDriver(cfg, wm, correction, protocol.seed)
    else:
        act = FirmwareDriver(method, cfg, wm, correction)
    truth = InfoRecorder(("tracked", "visible", "cle_px", "zoom", "p"), steps, episodes)
    pointing_error = np.zeros((steps, episodes))

    def record(step: int, info: dict[str, Any]) -> None:
        truth(step, info)
        pointing_error[step] = world_model_pointing_error(wm)

    fly(wm, act, steps, record)
    rec = truth.arrays
    return EpisodeRecords(
        seeds=np.arange(episodes), tracked=rec["tracked"].T.astype(bool), in_image=rec["visible"].T.astype(bool),
        cle_px=rec["cle_px"].T,
        pointing_error_deg=pointing_error.T, zoom=rec["zoom"].T, recognition_p=rec["p"].T,
        wall_s=time.perf_counter() - t0,
    )  # fmt: skip


def world_model_task(method: str, protocol: Protocol, episodes: int, inputs: RunInputs) -> EpisodeRecords:
    """A sweep task: `run_world_model` on the configuration and model files of `inputs`."""
    with tempfile.TemporaryDirectory(prefix="kurl-eval-") as tmp:
        config, models = inputs.write(Path(tmp), method)
        return run_world_model(method, protocol, episodes, load_config(config), models)
