"""The correction model of paper §3.4: what the gimbal really does with an action, on top of the interior function.

The interior function is the ideal update kurl_msgs.layout.apply_action: next = clamp(state + α·a/z, ..., z + β·a).
The simulator's gimbal (sim_bridge.gimbal.GimbalPlant: first-order servos with slew-rate limits, zoom on ln z) gets
that as its setpoint every 0.1 s (the controller commands measured state + increment) and falls short of it: by the
lag within the period, by the rate limit on large steps (wide zoom, zoom steps at high zoom). Because the setpoint is
always relative to the measured state, the next state is a function of (state, action) alone and the residual

    r = next − interior    (angles in degrees, yaw wrapped; zoom as ln next_z − ln interior_z)

is what a small network can learn. Paper: 3 FC layers, state + action in, next state out, mean absolute error, 8,000
samples from the simulator, Adam (its learning rate 0.2 would make Adam diverge here; 3e-3 with the SRM's schedule).

Inputs (normalised with statistics stored in the model): pitch, roll, ln zoom, the commanded increment (the action
through the interior function's α/z and β) and the action levels −2..2. Yaw is left out when the gimbal pans
continuously: the plant is then invariant to it (a yaw-limited gimbal adds its normalised yaw as an input).
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from kurl_msgs.config import KurlConfig, load_config
from kurl_msgs.geometry import wrap_deg
from kurl_msgs.layout import ACTION_HEADS, ACTION_LEVELS, LEVEL_OFFSET, action_increment, apply_action, clamp_gimbal
from policy_export.fitting import FitConfig, fit, fit_facts, holdout_split
from sim_bridge.gimbal import GimbalPlant

AXES = ("pitch_deg", "yaw_deg", "roll_deg", "zoom")


def _continuous_yaw(cfg: KurlConfig) -> bool:
    lo, hi = cfg.gimbal.yaw_limits_deg
    return hi - lo >= 360.0


def correction_inputs(gimbal_state: np.ndarray, action_idx: np.ndarray, cfg: KurlConfig) -> np.ndarray:
    """Raw model inputs [N, F]: pitch, roll, ln z, increment (4), levels (4) [, yaw]."""
    state = np.asarray(gimbal_state, dtype=np.float64)
    action = np.asarray(action_idx)
    inc = action_increment(action, state[:, 3], cfg)
    cols = [state[:, 0:1], state[:, 2:3], np.log(state[:, 3:4]), inc, action - LEVEL_OFFSET]
    if not _continuous_yaw(cfg):
        cols.append(state[:, 1:2])
    return np.concatenate(cols, axis=1).astype(np.float32)


def residual(next_state: np.ndarray, interior: np.ndarray) -> np.ndarray:
    """next − interior [N, 4]: angles in degrees (yaw wrapped), zoom as a log ratio."""
    r = np.asarray(next_state, dtype=np.float64) - interior
    r[:, 1] = wrap_deg(r[:, 1])
    r[:, 3] = np.log(next_state[:, 3] / interior[:, 3])
    return r


def apply_residual(interior: np.ndarray, r: np.ndarray, cfg: KurlConfig) -> np.ndarray:
    """interior + residual, clamped to the gimbal's limits."""
    out = np.array(interior, dtype=np.float64)
    out[:, :3] += r[:, :3]
    out[:, 3] *= np.exp(r[:, 3])
    return clamp_gimbal(out, cfg.gimbal, cfg.camera)  # (copies; the world model clamps what it keeps anyway)


# -- data --------------------------------------------------------------------------------------------------------
def random_gimbal_states(n: int, cfg: KurlConfig, rng: np.random.Generator) -> np.ndarray:
    """States [n, 4] spread over the working range: pitch down to well below the horizon, any yaw, small roll,
    log-uniform zoom."""
    cam = cfg.camera
    return np.stack(
        [
            rng.uniform(-70.0, 10.0, n),
            rng.uniform(-180.0, 180.0, n),
            rng.normal(0.0, 8.0, n),
            np.exp(rng.uniform(math.log(cam.zoom_min), math.log(cam.zoom_max), n)),
        ],
        axis=1,
    )


def collect_gimbal_samples(
    n: int, cfg: KurlConfig, rng: np.random.Generator, envs: int = 64, stickiness: float = 0.6, reset_prob: float = 0.02
) -> dict[str, np.ndarray]:
    """n (state, action, next_state) samples from trajectories of random actions through the simulator's plant.

    `envs` plants run side by side; each head repeats its last action with probability `stickiness` (a policy's
    actions persist, which drives the zoom and the angles across their ranges, limits included) and each plant
    restarts from a random state with probability `reset_prob` per step. The command is the controller's: setpoint
    = apply_action(measured state, action)."""
    envs = max(1, min(envs, n))
    steps = math.ceil(n / envs)
    dt, substeps = cfg.time.control_period_s, cfg.time.substeps
    plant = GimbalPlant(envs, cfg.gimbal, cfg.camera)
    plant.reset(random_gimbal_states(envs, cfg, rng))
    action = rng.integers(0, ACTION_LEVELS, (envs, ACTION_HEADS))
    states, actions, nexts = [], [], []
    for _ in range(steps):
        keep = rng.random((envs, ACTION_HEADS)) < stickiness
        action = np.where(keep, action, rng.integers(0, ACTION_LEVELS, (envs, ACTION_HEADS)))
        state = plant.state.copy()
        next_state = plant.step(apply_action(state, action, cfg), dt, substeps).copy()
        states.append(state)
        actions.append(action.copy())
        nexts.append(next_state)
        restart = rng.random(envs) < reset_prob
        if restart.any():
            plant.reset(np.where(restart[:, None], random_gimbal_states(envs, cfg, rng), plant.state), restart)
    return {
        "state": np.concatenate(states)[:n],
        "action": np.concatenate(actions)[:n].astype(np.int64),
        "next_state": np.concatenate(nexts)[:n],
    }


# -- the model ---------------------------------------------------------------------------------------------------
def _interior_sections(cfg: KurlConfig) -> dict[str, dict[str, Any]]:
    """The configuration the interior function depends on (action scale, gimbal and camera limits)."""
    return {"action": asdict(cfg.action), "gimbal": asdict(cfg.gimbal), "camera": asdict(cfg.camera)}


class CorrectionModel(nn.Module):
    """Residual of the next gimbal state over the interior function: 3 FC layers (ReLU between). The input
    normalisation, the residual scale and the interior function's configuration are stored in the model."""

    def __init__(
        self,
        n_inputs: int,
        input_mean: np.ndarray | None = None,
        input_std: np.ndarray | None = None,
        residual_scale: np.ndarray | None = None,
        hidden: int = 16,
        config: KurlConfig | None = None,
    ) -> None:
        super().__init__()
        self.interior = _interior_sections(config or KurlConfig())

        def buffer(values: np.ndarray | None, default: float, size: int) -> torch.Tensor:
            return torch.tensor(np.full(size, default) if values is None else np.asarray(values), dtype=torch.float32)

        self.register_buffer("input_mean", buffer(input_mean, 0.0, n_inputs))
        self.register_buffer(
            "input_std", buffer(None if input_std is None else np.maximum(input_std, 1e-6), 1.0, n_inputs)
        )
        self.register_buffer("residual_scale", buffer(residual_scale, 1.0, 4))
        self.net = nn.Sequential(
            nn.Linear(n_inputs, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, 4)
        )

    def forward(self, inputs: torch.Tensor) -> torch.Tensor:
        """Raw inputs [N, F] (correction_inputs) → residual [N, 4] (deg, deg, deg, ln z)."""
        return self.net((inputs - self.input_mean) / self.input_std) * self.residual_scale

    def kurl_config(self) -> KurlConfig:
        """The configuration of the interior function this model corrects."""
        return KurlConfig().with_overrides(**self.interior)

    def get_extra_state(self) -> dict[str, Any]:
        return {"interior": self.interior}

    def set_extra_state(self, state: dict[str, Any]) -> None:
        self.interior = state["interior"]


@dataclass(frozen=True, kw_only=True)
class CorrectionTrainConfig(FitConfig):
    epochs: int = 60
    lr: float = 3e-3
    holdout_fraction: float = 0.2
    hidden: int = 16  # held-out error vs the interior function: 1/6 (24: 1/7, 32: 1/9, at up to 2x the numpy cost)


def per_axis_mae(predicted: np.ndarray, actual: np.ndarray) -> dict[str, float]:
    """Mean absolute error per axis in the gimbal's units (deg, deg, deg, zoom x), yaw wrapped."""
    err = np.abs(np.asarray(predicted, dtype=np.float64) - actual)
    err[:, 1] = np.abs(wrap_deg(predicted[:, 1] - actual[:, 1]))
    return {axis: float(e) for axis, e in zip(AXES, err.mean(axis=0))}


def train_correction(
    samples: dict[str, np.ndarray],
    train_cfg: CorrectionTrainConfig = CorrectionTrainConfig(),
    seed: int = 0,
    config: KurlConfig | None = None,
) -> tuple[CorrectionModel, dict[str, Any]]:
    """Fit the residual over the interior function to (state, action, next_state) samples; metrics: held-out MAE
    per axis of the interior function alone and of interior + correction, in the gimbal's units.

    `config`: the configuration the samples were collected with (default: config/kurl.toml)."""
    start = time.perf_counter()
    cfg = config or load_config()
    state, action, next_state = samples["state"], samples["action"], samples["next_state"]
    interior = apply_action(state, action, cfg)
    inputs = correction_inputs(state, action, cfg)
    target = residual(next_state, interior).astype(np.float32)
    hold, train = holdout_split(len(state), train_cfg.holdout_fraction, seed)
    scale = np.maximum(np.abs(target[train]).mean(axis=0), 1e-6)

    def batch_loss(model: CorrectionModel, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        # the paper's loss: mean absolute error, summed over the axes (each in units of its typical residual)
        out = model.net((x - model.input_mean) / model.input_std)
        return (out - y).abs().sum(dim=1).mean()

    model, history, r_hold = fit(
        lambda: CorrectionModel(
            inputs.shape[1], inputs[train].mean(axis=0), inputs[train].std(axis=0), scale, train_cfg.hidden, cfg
        ),
        batch_loss,
        x=torch.from_numpy(inputs[train]),
        y=torch.from_numpy(target[train] / scale),
        holdout=torch.from_numpy(inputs[hold]),
        cfg=train_cfg,
        seed=seed,
    )
    r_hold = r_hold.double().numpy()
    corrected = apply_residual(interior[hold], r_hold, cfg)
    metrics = {
        "holdout_mae_interior": per_axis_mae(interior[hold], next_state[hold]),
        "holdout_mae_corrected": per_axis_mae(corrected, next_state[hold]),
        "train_loss_history": history,
        **fit_facts(train, hold, start, train_cfg),
    }
    return model, metrics


class CorrectionNumpy:
    """The correction model with frozen weights, in numpy float32: next state = clamp(interior + residual).

    Carries the interior function's configuration (α, β, limits) it was trained with, saved in the .npz too. For the
    batched world model the inputs are assembled feature-major (contiguous rows), the input normalisation and the
    residual scale are folded into the first and last layers and the biases ride on a constant-1 column."""

    def __init__(self, layers: list[np.ndarray], cfg: KurlConfig) -> None:
        self.layers = [np.ascontiguousarray(w, np.float32) for w in layers]
        self.cfg = cfg
        self.continuous_yaw = _continuous_yaw(cfg)
        self._zeros: dict[int, np.ndarray] = {}  # the ReLUs' other operand by batch size (_forward)

    @classmethod
    def from_torch(cls, model: CorrectionModel) -> CorrectionNumpy:
        sd = {k: v.detach().double().numpy() for k, v in model.state_dict().items() if isinstance(v, torch.Tensor)}
        mean, std, scale = sd["input_mean"], sd["input_std"], sd["residual_scale"]
        (w1, b1), (w2, b2), (w3, b3) = ((sd[f"net.{i}.weight"], sd[f"net.{i}.bias"]) for i in (0, 2, 4))
        n_in, h1, h2 = w1.shape[1], w1.shape[0], w2.shape[0]
        # rows of each matrix: inputs, then the constant 1 (which the next layer passes on in its last column)
        l1 = np.zeros((n_in + 1, h1 + 1))
        l1[:n_in, :h1] = (w1 / std).T
        l1[n_in, :h1] = b1 - w1 @ (mean / std)
        l1[n_in, h1] = 1.0
        l2 = np.zeros((h1 + 1, h2 + 1))
        l2[:h1, :h2], l2[h1, :h2], l2[h1, h2] = w2.T, b2, 1.0
        l3 = np.zeros((h2 + 1, 4))
        l3[:h2], l3[h2] = (w3 * scale[:, None]).T, b3 * scale
        return cls([l1, l2, l3], model.kurl_config())

    def save(self, path: str | Path) -> None:
        np.savez(
            path,
            interior=np.array(json.dumps(_interior_sections(self.cfg))),
            **{f"layer{i}": w for i, w in enumerate(self.layers)},
        )

    @classmethod
    def load(cls, path: str | Path) -> CorrectionNumpy:
        with np.load(path) as data:
            count = sum(1 for k in data.files if k.startswith("layer"))
            cfg = KurlConfig().with_overrides(**json.loads(str(data["interior"])))
            return cls([data[f"layer{i}"] for i in range(count)], cfg)

    def _forward(self, gimbal_state: np.ndarray, action_idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(interior [4, N] before clamping, residual [N, 4]), feature-major where that is faster."""
        state = np.ascontiguousarray(np.asarray(gimbal_state, dtype=np.float64).T)  # [4, N]
        levels = np.subtract(np.asarray(action_idx).T, LEVEL_OFFSET, dtype=np.float64)  # [4, N]
        inc = np.empty_like(state)  # kurl_msgs.layout.action_increment
        np.multiply(levels[:3], self.cfg.action.alpha / state[3], out=inc[:3])
        np.multiply(levels[3], self.cfg.action.beta, out=inc[3])
        rows = 12 if self.continuous_yaw else 13  # correction_inputs' columns, and the constant 1
        x = np.empty((rows, state.shape[1]), np.float32)
        x[0], x[1] = state[0], state[2]
        np.log(state[3], out=x[2], casting="same_kind")
        x[3:7], x[7:11] = inc, levels
        if not self.continuous_yaw:
            x[11] = state[1]
        x[-1] = 1.0
        h = x.T
        zeros = self._relu_zeros(h.shape[0])
        for w in self.layers[:-1]:
            h = h @ w
            np.maximum(h, zeros[:, : h.shape[1]], out=h)
        return state + inc, h @ self.layers[-1]

    def _relu_zeros(self, n: int) -> np.ndarray:
        """Zeros [n, widest hidden layer]: the ReLU against an array runs numpy's SIMD loop for maximum, which a
        scalar operand does not (~4x slower over [4096, 17])."""
        if n not in self._zeros:
            if len(self._zeros) > 8:
                self._zeros.clear()
            self._zeros[n] = np.zeros((n, max(w.shape[1] for w in self.layers[:-1])), np.float32)
        return self._zeros[n]

    def residual(self, gimbal_state: np.ndarray, action_idx: np.ndarray) -> np.ndarray:
        """The learnt residual [N, 4] (deg, deg, deg, ln z)."""
        return self._forward(gimbal_state, action_idx)[1]

    def __call__(self, gimbal_state: np.ndarray, action_idx: np.ndarray) -> np.ndarray:
        """Next gimbal state [N, 4] = interior + residual, clamped (a new array)."""
        interior, r = self._forward(gimbal_state, action_idx)
        out = self._clamp(interior)  # = kurl_msgs.layout.apply_action, feature-major
        out[:3] += r[:, :3].T
        out[3] *= np.exp(r[:, 3])
        return np.ascontiguousarray(self._clamp(out).T)

    def _clamp(self, state: np.ndarray) -> np.ndarray:
        """kurl_msgs.layout.clamp_gimbal on a feature-major [4, N] array, in place."""
        g, cam = self.cfg.gimbal, self.cfg.camera
        np.clip(state[0], *g.pitch_limits_deg, out=state[0])
        state[1] -= 360.0 * np.floor((state[1] + 180.0) * (1.0 / 360.0))  # wrap to [-180, 180)
        np.clip(state[2], *g.roll_limits_deg, out=state[2])
        np.clip(state[3], cam.zoom_min, cam.zoom_max, out=state[3])
        return state
