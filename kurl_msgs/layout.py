"""Observation and action layouts of the policies; shared by the world model, the exported ONNX policy and the
onboard controller.

A `PolicyLayout` names what a policy observes and how its action indices become a gimbal setpoint. Every exported
model carries its layout's name and contents in its metadata, and the onboard controller builds exactly that
observation and decodes exactly that action, or refuses a model whose layout it does not know.

* `PAPER` (the reproduction): s_t = [x/w, y/h, z/zmax, px/(w·h), f], four heads of five levels a ∈ {−2..2}; angles
  move α·a/z, the zoom β·a, from the measured gimbal state.
* `KALMAN_RESIDUAL` (kurl_plus): the paper's five numbers, the camera tracker's state and how long ago it last detected
  the target, and the Kalman-PID's proposed setpoint relative to the measured gimbal; three heads (pitch, yaw, zoom)
  whose levels are residuals on the Kalman-PID's setpoint: angles in fractions of the field of view, the zoom as a
  factor. With every head at its middle level the policy flies the Kalman-PID exactly.
* `KALMAN_RESIDUAL_TRACKING`: the same, the residual acting only on frames the camera tracker reports TRACKING on
  (through coasting and searching the Kalman-PID's own command).
* The ablations of kurl_plus, each without one ingredient: `FOV_STEPS` (no Kalman prior: the same levels as steps
  from the measured gimbal, the tracker's state observed) and `KALMAN_RESIDUAL_PAPER_OBS` (the residual without the
  tracker's state and frames since detection).

An observation is its named columns (`OBS_COLUMNS` says what each is), so a layout is a choice of columns.
"""

from __future__ import annotations

import functools
import json
from collections.abc import Callable
from dataclasses import dataclass
from operator import itemgetter
from typing import NamedTuple

import numpy as np

from kurl_msgs.config import CameraConfig, GimbalConfig, KurlConfig
from kurl_msgs.geometry import hfov_deg, hfov_deg_of_one, wrap_180, wrap_deg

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


def observation_of_one(
    x_px: float, y_px: float, area_px: float, visible: bool, zoom: float, cam: CameraConfig
) -> tuple[float, float, float, float, float]:
    """make_observation's row for one camera, as floats (the float32 cast is the caller's); for the onboard
    controller, where numpy's cost per call is many times the arithmetic."""
    w, h = cam.image_width_px, cam.image_height_px
    if not visible:
        return 0.0, 0.0, zoom / cam.zoom_max, 0.0, 0.0
    return x_px / w, y_px / h, zoom / cam.zoom_max, area_px / (w * h), 1.0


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


def action_increment_of_one(
    action_idx: tuple[int, int, int, int], zoom: float, cfg: KurlConfig
) -> tuple[float, float, float, float]:
    """action_increment for one camera, as floats."""
    alpha, beta = cfg.action.alpha, cfg.action.beta
    a0, a1, a2, a3 = (float(i - LEVEL_OFFSET) for i in action_idx)
    return alpha * a0 / zoom, alpha * a1 / zoom, alpha * a2 / zoom, beta * a3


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


def clamp_gimbal_of_one(
    pitch_deg: float, yaw_deg: float, roll_deg: float, zoom: float, gimbal: GimbalConfig, cam: CameraConfig
) -> tuple[float, float, float, float]:
    """clamp_gimbal for one setpoint, as floats."""
    (pitch_low, pitch_high), (roll_low, roll_high) = gimbal.pitch_limits_deg, gimbal.roll_limits_deg
    if yaw_pans_continuously(gimbal):
        yaw = wrap_180(yaw_deg)
    else:
        yaw_low, yaw_high = gimbal.yaw_limits_deg
        yaw = min(max(yaw_deg, yaw_low), yaw_high)
    return (
        min(max(pitch_deg, pitch_low), pitch_high),
        yaw,
        min(max(roll_deg, roll_low), roll_high),
        min(max(zoom, cam.zoom_min), cam.zoom_max),
    )


def apply_action(gimbal_state: np.ndarray, action_idx: np.ndarray, cfg: KurlConfig) -> np.ndarray:
    """The paper's update: new camera state = old + increment, clamped to the gimbal's limits."""
    state = np.asarray(gimbal_state, dtype=np.float64)
    return clamp_gimbal(state + action_increment(action_idx, state[:, 3], cfg), cfg.gimbal, cfg.camera)


@dataclass(frozen=True)
class PolicyLayout:
    """What a policy observes and what its action indices mean (module docstring)."""

    name: str  # versioned: a change of meaning is a new name
    obs_names: tuple[str, ...]
    action_axes: tuple[str, ...]  # one head per axis
    levels: tuple[tuple[float, ...], ...]  # per head, the value of each level (index i → levels[head][i])
    prior: str  # "measured": steps from the measured gimbal | "kalman": residuals on the Kalman-PID's setpoint
    steps: str = "paper"  # "paper": α·a/z on the angles, β·a on the zoom | "fov": a·HFOV on the angles, zoom × e^a
    residual_while: str = "always"  # "tracking": the residual acts only on frames the camera tracker reports
    # TRACKING on; on the others (coasting, searching) the prior's command stands: its search

    @property
    def obs_dim(self) -> int:
        return len(self.obs_names)

    @property
    def heads(self) -> int:
        return len(self.action_axes)

    @property
    def n_levels(self) -> int:
        return len(self.levels[0])

    @property
    def hold_index(self) -> np.ndarray:
        """The level index of "no change" per head [heads] (the paper's 0, a zero residual)."""
        return np.array([row.index(0.0) for row in self.levels])

    def level_values(self, action_idx: np.ndarray) -> np.ndarray:
        """Action indices [N, heads] → their values [N, heads] (float64)."""
        table = np.asarray(self.levels, dtype=np.float64)
        return table[np.arange(self.heads)[None, :], np.asarray(action_idx)]

    def metadata(self) -> dict[str, str]:
        return {"policy_layout": self.name, "obs_names": ",".join(self.obs_names),
                "action_axes": ",".join(self.action_axes), "action_levels": json.dumps(self.levels)}  # fmt: skip


@dataclass
class PolicyInputs:
    """What a layout's observation is built from, batched [N, ...]: the camera state's report and gimbal, the camera
    tracker's state, the frames since its last detection, and (layouts with the Kalman prior) that controller's setpoint
    and whether it has a track."""

    offset_px: np.ndarray  # [N, 2]
    area_px: np.ndarray  # [N]
    reported: np.ndarray  # [N] bool: the tracker reports the target (f)
    gimbal: np.ndarray  # [N, 4] measured
    tracker_state: np.ndarray | None = None  # [N] kurl_msgs.wire.TrackerState values
    frames_since_detection: np.ndarray | None = None  # [N]
    prior_setpoint: np.ndarray | None = None  # [N, 4] the Kalman-PID's setpoint this step
    prior_tracking: np.ndarray | None = None  # [N] bool: it points with a track (not holding)


Setpoint = tuple[float, float, float, float]  # pitch_deg, yaw_deg, roll_deg, zoom


class PolicyInputsOfOne(NamedTuple):
    """PolicyInputs of one camera, as Python scalars (build_observation_of_one)."""

    x_px: float
    y_px: float
    area_px: float
    reported: bool
    gimbal: Setpoint  # measured
    tracker_state: int = 0
    frames_since_detection: int = 0
    prior_setpoint: Setpoint | None = None
    prior_tracking: bool = False


PAPER = PolicyLayout("kurl-paper-v1", OBS_NAMES, ACTION_AXES, ((-2.0, -1.0, 0.0, 1.0, 2.0),) * 4, "measured")
# residual levels: pitch and yaw in fractions of the horizontal field of view (0.01 of it is ~10 px), zoom as ln z
_ANGLE_RESIDUALS = (-0.04, -0.01, 0.0, 0.01, 0.04)
_ZOOM_RESIDUALS = (-0.3, -0.1, 0.0, 0.1, 0.3)
_FOV_LEVELS = (_ANGLE_RESIDUALS, _ANGLE_RESIDUALS, _ZOOM_RESIDUALS)
_FOV_AXES = ("pitch", "yaw", "zoom")
FRAMES_SCALE = 50.0  # frames since the last detection, as a fraction of this (clipped to 1)
_TRACKER_COLUMNS = ("tracker_tracking", "tracker_coasting", "tracker_searching", "frames_since_detection")
_PRIOR_COLUMNS = ("prior_pitch_over_hfov", "prior_yaw_over_hfov", "prior_log_zoom_ratio", "prior_tracking")
OBS_COLUMNS = {
    **dict.fromkeys(OBS_NAMES, "the paper's s_t (make_observation)"),
    "tracker_tracking": "1 while the camera tracker's state is TRACKING", "tracker_coasting": "... COASTING",
    "tracker_searching": "... SEARCHING",
    "frames_since_detection": f"frames since the tracker last reported the target, / {FRAMES_SCALE:g}, at most 1",
    "prior_pitch_over_hfov": "the Kalman-PID's pitch setpoint minus the measured pitch, / HFOV",
    "prior_yaw_over_hfov": "... yaw (wrapped)", "prior_log_zoom_ratio": "ln(its zoom setpoint / the measured zoom)",
    "prior_tracking": "1 while the Kalman-PID points with a track (not holding)",
}  # fmt: skip
KALMAN_RESIDUAL = PolicyLayout(
    "kurl_plus-kalman-residual-v1",
    (*OBS_NAMES, *_TRACKER_COLUMNS, *_PRIOR_COLUMNS),
    _FOV_AXES,
    _FOV_LEVELS,
    "kalman",
    "fov",
)
FOV_STEPS = PolicyLayout(
    "kurl_plus-ablation-fov-steps-v1", (*OBS_NAMES, *_TRACKER_COLUMNS), _FOV_AXES, _FOV_LEVELS, "measured", "fov"
)
# kurl_plus's residual only while the camera tracker holds the target: through a coast and a search the Kalman-PID
# flies its own search (the world model does not reproduce how searches at high zoom under vibration fail in the
# simulator, so a policy trained there learns to keep zooming in through them)
KALMAN_RESIDUAL_TRACKING = PolicyLayout(
    "kurl_plus-kalman-residual-tracking-v1",
    KALMAN_RESIDUAL.obs_names,
    _FOV_AXES,
    _FOV_LEVELS,
    "kalman",
    "fov",
    "tracking",
)
KALMAN_RESIDUAL_PAPER_OBS = PolicyLayout(
    "kurl_plus-ablation-residual-paper-obs-v1", (*OBS_NAMES, *_PRIOR_COLUMNS), _FOV_AXES, _FOV_LEVELS, "kalman", "fov"
)
LAYOUTS = {
    layout.name: layout
    for layout in (PAPER, KALMAN_RESIDUAL, KALMAN_RESIDUAL_TRACKING, FOV_STEPS, KALMAN_RESIDUAL_PAPER_OBS)
}
_TRACKER_SET, _PRIOR_SET = frozenset(_TRACKER_COLUMNS), frozenset(_PRIOR_COLUMNS)  # build_observation_of_one asks often
# build_observation_of_one works out every column it can in this order, then picks the layout's by position
_OF_ONE_COLUMNS = (*OBS_NAMES, *_TRACKER_COLUMNS, *_PRIOR_COLUMNS)
_UNUSED_COLUMNS = (0.0,) * 4  # stands in for a group of columns the layout does not observe (never picked)


@functools.cache
def _of_one_picker(names: tuple[str, ...]) -> Callable[[tuple[float, ...]], tuple[float, ...]]:
    """The function that picks columns `names` (in that order) out of a row of _OF_ONE_COLUMNS."""
    unknown = [name for name in names if name not in _OF_ONE_COLUMNS]
    if unknown:
        raise KeyError(unknown[0])
    pick = itemgetter(*map(_OF_ONE_COLUMNS.index, names))
    if len(names) == 1:  # itemgetter of one index returns the item, not a 1-tuple
        return lambda row: (pick(row),)
    return pick


def build_observation(layout: PolicyLayout, inputs: PolicyInputs, cam: CameraConfig) -> np.ndarray:
    """The layout's observation [N, obs_dim] float32: its columns (OBS_COLUMNS) in its order."""
    paper = make_observation(inputs.offset_px, inputs.area_px, inputs.reported, inputs.gimbal[:, 3], cam)
    if layout.obs_names == OBS_NAMES:
        return paper
    columns = dict(zip(OBS_NAMES, paper.T))
    names = set(layout.obs_names)
    if names & set(_TRACKER_COLUMNS):
        state = np.asarray(inputs.tracker_state)
        for value, name in enumerate(_TRACKER_COLUMNS[:3], start=1):  # TRACKING, COASTING, SEARCHING
            columns[name] = state == value
        columns["frames_since_detection"] = np.minimum(np.asarray(inputs.frames_since_detection) / FRAMES_SCALE, 1.0)
    if names & set(_PRIOR_COLUMNS):
        gimbal, prior = inputs.gimbal, inputs.prior_setpoint
        fov = hfov_deg(gimbal[:, 3], cam)
        columns["prior_pitch_over_hfov"] = (prior[:, 0] - gimbal[:, 0]) / fov
        columns["prior_yaw_over_hfov"] = wrap_deg(prior[:, 1] - gimbal[:, 1]) / fov
        columns["prior_log_zoom_ratio"] = np.log(prior[:, 3] / gimbal[:, 3])
        columns["prior_tracking"] = inputs.prior_tracking
    obs = np.empty((paper.shape[0], layout.obs_dim), dtype=np.float32)
    for i, name in enumerate(layout.obs_names):
        obs[:, i] = columns[name]
    return obs


def build_observation_of_one(layout: PolicyLayout, inputs: PolicyInputsOfOne, cam: CameraConfig) -> tuple[float, ...]:
    """build_observation's row for one camera, as floats (the float32 cast is the caller's); for the onboard
    controller, where numpy's cost per call is many times the arithmetic. The same operations in the same order on
    Python floats, numpy's own arctan and log on 0-d values (libm's differ in the last bit), so the float32 row is the
    batched one bit for bit (tests/test_decision_scalar_path.py)."""
    x = inputs
    pitch, yaw, _, zoom = x.gimbal
    paper = observation_of_one(x.x_px, x.y_px, x.area_px, x.reported, zoom, cam)
    names = layout.obs_names
    if names == OBS_NAMES:
        return paper
    tracker = prior = _UNUSED_COLUMNS
    if not _TRACKER_SET.isdisjoint(names):
        state = x.tracker_state  # _TRACKER_COLUMNS: TRACKING (1), COASTING (2), SEARCHING (3), then the frames
        tracker = (float(state == 1), float(state == 2), float(state == 3),
                   min(x.frames_since_detection / FRAMES_SCALE, 1.0))  # fmt: skip
    if not _PRIOR_SET.isdisjoint(names):
        prior_pitch, prior_yaw, _, prior_zoom = x.prior_setpoint
        fov = hfov_deg_of_one(zoom, cam)
        prior = ((prior_pitch - pitch) / fov, wrap_180(prior_yaw - yaw) / fov, float(np.log(prior_zoom / zoom)),
                 float(x.prior_tracking))  # fmt: skip
    return _of_one_picker(names)(paper + tracker + prior)


def action_setpoint(
    layout: PolicyLayout,
    action_idx: np.ndarray,
    gimbal: np.ndarray,
    prior: np.ndarray | None,
    cfg: KurlConfig,
    tracking: np.ndarray | None = None,
) -> np.ndarray:
    """The setpoint [N, 4] that action indices [N, heads] ask for (the onboard loop clamps it to the limits): steps
    from the measured gimbal, or residuals on `prior` (the Kalman-PID's setpoint [N, 4]) for a layout with that prior;
    `tracking` [N] bool (the camera tracker's state is TRACKING) where the layout's residual acts only then."""
    gimbal = np.asarray(gimbal, dtype=np.float64)
    if layout.steps == "paper":
        return gimbal + action_increment(action_idx, gimbal[:, 3], cfg)
    values = layout.level_values(action_idx)
    if layout.residual_while == "tracking":
        if tracking is None:
            raise ValueError(f"layout {layout.name} needs the tracker's state to decode an action")
        values[~np.asarray(tracking, dtype=bool)] = 0.0  # exactly the prior: + 0·HFOV, × e^0
    fov = hfov_deg(gimbal[:, 3], cfg.camera)
    out = np.array(prior if layout.prior == "kalman" else gimbal, dtype=np.float64, copy=True)
    out[:, 0] += values[:, 0] * fov
    out[:, 1] += values[:, 1] * fov
    out[:, 3] *= np.exp(values[:, 2])
    return out


def action_setpoint_of_one(
    layout: PolicyLayout,
    action_idx: tuple[int, ...],
    gimbal: Setpoint,
    prior: Setpoint | None,
    cfg: KurlConfig,
    tracking: bool | None = None,
) -> Setpoint:
    """action_setpoint for one camera, as floats: the same operations in the same order, numpy's own exp on a 0-d
    value (bit for bit the batched result, tests/test_decision_scalar_path.py)."""
    if layout.steps == "paper":
        d_pitch, d_yaw, d_roll, d_zoom = action_increment_of_one(action_idx, gimbal[3], cfg)
        return gimbal[0] + d_pitch, gimbal[1] + d_yaw, gimbal[2] + d_roll, gimbal[3] + d_zoom
    if layout.residual_while == "tracking":
        if tracking is None:
            raise ValueError(f"layout {layout.name} needs the tracker's state to decode an action")
        if not tracking:
            action_idx = tuple(row.index(0.0) for row in layout.levels)  # the prior's own command
    fov = hfov_deg_of_one(gimbal[3], cfg.camera)
    (pitch_levels, yaw_levels, zoom_levels), (i_pitch, i_yaw, i_zoom) = layout.levels, action_idx
    pitch, yaw, roll, zoom = prior if layout.prior == "kalman" else gimbal
    return (pitch + pitch_levels[i_pitch] * fov, yaw + yaw_levels[i_yaw] * fov, roll,
            zoom * _exp_of_level(zoom_levels[i_zoom]))  # fmt: skip


@functools.cache
def _exp_of_level(level: float) -> float:
    """numpy's exp of a zoom level, as a float (the levels are a handful of constants)."""
    return float(np.exp(level))


def layout_of(metadata: dict[str, str]) -> PolicyLayout:
    """The layout a model's metadata names; KeyError (with the reason) for one this build does not know."""
    name = metadata.get("policy_layout")
    if name not in LAYOUTS:
        raise KeyError(f"policy layout {name!r} is not one this controller knows ({', '.join(LAYOUTS)})")
    return LAYOUTS[name]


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
    "policy_layout",  # PolicyLayout.name
    "obs_names",  # ",".join(layout.obs_names)
    "action_axes",  # ",".join(layout.action_axes)
    "action_levels",  # JSON of layout.levels
    "alpha",
    "beta",
    "zoom_max",
    "control_period_s",
    "train_config",  # JSON of the training dataclass
    "source_revision",  # git revision of the code that trained it
    "weights_sha256",  # SHA-256 of the exported weights
)

ONNX_NUMERIC_META_KEYS = ("alpha", "beta", "zoom_max", "control_period_s")  # compared as numbers, not as text


def contract_metadata(cfg: KurlConfig, layout: PolicyLayout = PAPER) -> dict[str, str]:
    """The metadata entries that tie a policy to its layout and this configuration, as an exported model carries them;
    the controller refuses a model whose entries differ. The other ONNX_META_KEYS describe its training."""
    return {
        **layout.metadata(),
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
