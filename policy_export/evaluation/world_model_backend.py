"""The world-model backend of `just eval`: E episodes of one method as one batch of policy_export.world_model.

The policies fly through ONNX Runtime, greedily, with their hidden state and previous action fed back (as the
onboard controller runs them; policy_export.rollout), and their actions go through the world model's correction
model, as in training. pid and kalman run in the onboard controller's own loop, fed CameraState/UavState messages
built from the world model's state; they command setpoints, which the correction model (a function of actions)
cannot take, so their setpoints drive the simulator's gimbal plant, the plant the correction model was fitted to.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from kurl_msgs import geometry as geo
from kurl_msgs.config import KurlConfig
from kurl_msgs.layout import ACTION_HEADS, LEVEL_OFFSET
from policy_export.evaluation.model_files import ModelFiles
from policy_export.evaluation.protocols import POLICY_METHODS, Protocol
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

    The tracker's report is the observation (zeros while the signal is lost or the target is outside the image);
    the gimbal angles are the measured ones (vibration is not seen by the encoders); p is the SRM's.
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


def load_policy(path: Path, cfg: KurlConfig, n: int) -> GreedyPolicy:
    """An exported policy for `n` environments, batched, checked as the onboard controller checks it at load."""
    from firmware_sim.controllers.onnx_policy import (
        ModelError,
        graph_ports,
        io_mismatches,
        metadata_mismatches,
        open_session,
    )

    session = open_session(Path(path))
    problems = metadata_mismatches(dict(session.get_modelmeta().custom_metadata_map), cfg)
    io_problems, hidden_shape = io_mismatches(*graph_ports(session))
    if problems or io_problems or hidden_shape is None:
        raise ModelError(f"policy {path} does not fit this configuration: " + "; ".join(problems + io_problems))
    return GreedyPolicy(onnx_step(session), hidden_shape, n)


def run_world_model(
    method: str, protocol: Protocol, episodes: int, cfg: KurlConfig, models: ModelFiles, steps: int | None = None
) -> EpisodeRecords:
    """`episodes` episodes of one method in the world model, as one batch, without early termination."""
    from policy_export.world_model import WorldModel, evaluation_scenario

    t0 = time.perf_counter()
    steps = steps or cfg.time.episode_steps
    srm = correction = None
    if models.srm is not None:
        from policy_export.srm import SrmNumpy

        srm = SrmNumpy.load(models.srm)
    scenario = evaluation_scenario(protocol.motion, protocol.disturbance, protocol.loss_start, protocol.loss_steps)
    if method in POLICY_METHODS:
        if method not in models.policies:
            raise FileNotFoundError(f"no policy file for {method}")
        if models.correction is not None:
            from policy_export.correction import CorrectionNumpy

            correction = CorrectionNumpy.load(models.correction)
    else:
        correction = PlantGimbal(episodes, cfg)
    wm = WorldModel(
        episodes, cfg, scenario, srm=srm, correction=correction, early_termination=False, seed=protocol.seed
    )
    act: Act
    if method in POLICY_METHODS:
        act = load_policy(models.policies[method], cfg, episodes)
    else:
        act = FirmwareDriver(method, cfg, wm, correction)
    truth = InfoRecorder(("visible", "cle_px", "zoom", "p"), steps, episodes)
    pointing_error = np.zeros((steps, episodes))

    def record(step: int, info: dict[str, Any]) -> None:
        truth(step, info)
        pointing_error[step] = world_model_pointing_error(wm)

    fly(wm, act, steps, record)
    rec = truth.arrays
    return EpisodeRecords(
        seeds=np.arange(episodes), visible=rec["visible"].T.astype(bool), cle_px=rec["cle_px"].T,
        pointing_error_deg=pointing_error.T, zoom=rec["zoom"].T, recognition_p=rec["p"].T,
        wall_s=time.perf_counter() - t0,
    )  # fmt: skip
