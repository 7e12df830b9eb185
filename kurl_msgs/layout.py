"""Observation and action layout of the policy (the paper's s_t and a_t); shared by the simulator, the world model,
the exported ONNX policy and the onboard controller. LAYOUT_VERSION is written into every exported
model and checked by the controller."""

from __future__ import annotations

import numpy as np

from kurl_msgs.config import CameraConfig, GimbalConfig, KurlConfig
from kurl_msgs.geometry import wrap_deg

LAYOUT_VERSION = 1
OBS_NAMES = ("x_over_w", "y_over_h", "zoom_over_zmax", "area_over_wh", "visible")
OBS_DIM = len(OBS_NAMES)
ACTION_AXES = ("pitch", "yaw", "roll", "zoom")
ACTION_HEADS = len(ACTION_AXES)
ACTION_LEVELS = 5  # indices 0..4 map to the paper's integers -2..2
LEVEL_OFFSET = ACTION_LEVELS // 2  # action index - LEVEL_OFFSET = the paper's integer; LEVEL_OFFSET itself holds still


def make_observation(
    offset_px: np.ndarray, area_px: np.ndarray, visible: np.ndarray, zoom: np.ndarray, cam: CameraConfig
) -> np.ndarray:
    """s_t = [x/w, y/h, z/zmax, px/(w·h), f] [N, 5] float32; a target not seen gives [0, 0, z/zmax, 0, 0]."""
    vis = np.asarray(visible, dtype=bool)
    w, h = cam.image_width_px, cam.image_height_px
    obs = np.zeros((vis.shape[0], OBS_DIM), dtype=np.float32)
    obs[:, 0] = np.where(vis, offset_px[:, 0] / w, 0.0)
    obs[:, 1] = np.where(vis, offset_px[:, 1] / h, 0.0)
    obs[:, 2] = np.asarray(zoom) / cam.zoom_max
    obs[:, 3] = np.where(vis, np.asarray(area_px) / (w * h), 0.0)
    obs[:, 4] = vis
    return obs


def action_increment(action_idx: np.ndarray, zoom: np.ndarray, cfg: KurlConfig) -> np.ndarray:
    """Gimbal increment [N, 4] for action indices [N, 4] in 0..4.

    Angles move α·a/z degrees, a constant fraction of the field of view; zoom moves β·a per step.
    α applies to the angles only: α·β·a would be ±500x per step, which contradicts the paper's zoom-in
    from 50x to about 400x in about 40 steps (README, "Deviations").
    """
    a = np.asarray(action_idx, dtype=np.float64) - LEVEL_OFFSET
    z = np.asarray(zoom, dtype=np.float64)[:, None]
    inc = np.empty_like(a)
    inc[:, :3] = cfg.action.alpha * a[:, :3] / z
    inc[:, 3] = cfg.action.beta * a[:, 3]
    return inc


def yaw_pans_continuously(gimbal: GimbalConfig) -> bool:
    """A yaw range of a full turn or more has no end stops: yaw wraps instead."""
    low, high = gimbal.yaw_limits_deg
    return high - low >= 360.0


def clamp_gimbal(setpoint: np.ndarray, gimbal: GimbalConfig, cam: CameraConfig) -> np.ndarray:
    """Gimbal setpoints [N, 4] within the configured limits: pitch, roll and zoom clipped, yaw wrapped when it pans
    continuously, else clipped at its end stops."""
    out = np.array(setpoint, dtype=np.float64, copy=True)
    out[:, 0] = np.clip(out[:, 0], *gimbal.pitch_limits_deg)
    out[:, 1] = wrap_deg(out[:, 1]) if yaw_pans_continuously(gimbal) else np.clip(out[:, 1], *gimbal.yaw_limits_deg)
    out[:, 2] = np.clip(out[:, 2], *gimbal.roll_limits_deg)
    out[:, 3] = np.clip(out[:, 3], cam.zoom_min, cam.zoom_max)
    return out


def apply_action(gimbal_state: np.ndarray, action_idx: np.ndarray, cfg: KurlConfig) -> np.ndarray:
    """The paper's update: new camera state = old + increment, clamped to the gimbal's limits."""
    state = np.asarray(gimbal_state, dtype=np.float64)
    return clamp_gimbal(state + action_increment(action_idx, state[:, 3], cfg), cfg.gimbal, cfg.camera)


# ONNX policy contract (written by policy_export.export, checked by firmware_sim's onnx controller).
ONNX_INPUT_OBS = "obs"  # float32 [B, OBS_DIM]
# The previous action as the paper's integers -2..2 (zeros at the first step). During training actions are sampled,
# so the memory cannot infer them from its own state: it needs them to integrate where the camera went.
ONNX_INPUT_PREV_ACTION = "prev_action"  # float32 [B, ACTION_HEADS]
ONNX_INPUT_HIDDEN = "h_in"  # float32 [num_layers, B, hidden]
ONNX_OUTPUT_LOGITS = "logits"  # float32 [B, ACTION_HEADS, ACTION_LEVELS]
ONNX_OUTPUT_HIDDEN = "h_out"  # float32 [num_layers, B, hidden]
# metadata_props keys every exported policy carries
ONNX_META_KEYS = (
    "kurl_layout_version",  # str(LAYOUT_VERSION)
    "obs_names",  # ",".join(OBS_NAMES)
    "action_axes",  # ",".join(ACTION_AXES)
    "action_levels",  # str(ACTION_LEVELS)
    "alpha", "beta", "zoom_max", "control_period_s",
    "train_config",  # JSON of the training dataclass
    "source_revision",  # git revision of the code that trained it
    "weights_sha256",  # SHA-256 of the exported weights
)

ONNX_NUMERIC_META_KEYS = ("alpha", "beta", "zoom_max", "control_period_s")  # compared as numbers, not as text


def contract_metadata(cfg: KurlConfig) -> dict[str, str]:
    """The metadata entries that tie a policy to this layout and configuration, as an exported model carries them;
    the controller refuses a model whose entries differ. The other ONNX_META_KEYS describe its training."""
    return {
        "kurl_layout_version": str(LAYOUT_VERSION),
        "obs_names": ",".join(OBS_NAMES),
        "action_axes": ",".join(ACTION_AXES),
        "action_levels": str(ACTION_LEVELS),
        "alpha": repr(float(cfg.action.alpha)),
        "beta": repr(float(cfg.action.beta)),
        "zoom_max": repr(float(cfg.camera.zoom_max)),
        "control_period_s": repr(float(cfg.time.control_period_s)),
    }


def tracking_reward(obs: np.ndarray, recognition_prob: np.ndarray, m: float, n: float) -> np.ndarray:
    """The paper's r = m·r_k + n·r_v [N]: r_k = p and r_v = −sqrt((x/w)² + (y/h)²) while the target is seen (f = 1),
    r_k = 0 and r_v = −1 otherwise. The ablation without the SRM passes m = 0."""
    seen = obs[:, 4] > 0.5
    r_k = np.where(seen, recognition_prob, 0.0)
    r_v = np.where(seen, -np.hypot(obs[:, 0], obs[:, 1]), -1.0)
    return m * r_k + n * r_v
