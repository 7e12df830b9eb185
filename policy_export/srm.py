"""The state recognition model (SRM) of paper §3.2: recognition probability p from the camera state.

Inputs [Δd, ζ, θ, z, f]: UAV-vehicle distance (m), azimuth of the vehicle seen from the UAV (deg from north),
camera pitch (deg), zoom, target-in-image flag. Labels p̄ come from the image-based recognizer on rendered frames
(policy_export.datasets.make_srm_dataset, sim_bridge.recognizer); the SRM learns their expectation over what the
state does not show (vehicle aspect, blur, haze, noise), which is what the world model's reward needs.

Architecture as the paper's figure 2:
  state encoder   3 FC: [ln Δd, ζ, θ, ln z] (normalised with statistics stored in the model) → h → h → 32
  object encoder  1 FC: f → 16
  predictor       3 FC: [32 ‖ 16] → h → h/2 → 1, sigmoid
ReLU between the layers of each block. Two readings of the paper, written down:
  * "softmax on the last layer": a softmax over one output is the constant 1, so the output unit is a sigmoid.
  * The encoders' outputs are linear embeddings that the predictor's first layer (followed by a ReLU) joins. A
    useful consequence: that layer composes linearly with both encoders' last layers, so the numpy forward folds
    the three into one small matrix, exactly (float32 rounding aside). The world model evaluates p for thousands
    of environments per step, and a materialised N × 32 activation would cost more than the rest of the network.
Distance and zoom enter as logarithms: recognisability depends on their ratio (pixels on target ∝ z/Δd).

Training as the paper's: loss mean |p − p̄|, Adam, gradient-norm clipping at 0.5, learning rate lr0/(1 + 0.02·epoch).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from policy_export.fitting import FitConfig, fit, fit_facts, holdout_split

STATE_INPUTS = 4  # the continuous features; the flag goes to the object encoder
STATE_CODE, OBJECT_CODE = 32, 16  # the paper's encoder widths


def srm_features(
    uav_pos: np.ndarray, target_pos: np.ndarray, camera_pitch_deg: np.ndarray, zoom: np.ndarray, visible: np.ndarray
) -> np.ndarray:
    """The SRM's input [N, 5] float32 from batched states (NED positions [N, 3], pitch and zoom [N], flag [N])."""
    rel = np.asarray(target_pos, dtype=np.float64) - np.asarray(uav_pos, dtype=np.float64)
    out = np.empty((rel.shape[0], 5), dtype=np.float32)
    out[:, 0] = np.sqrt(rel[:, 0] ** 2 + rel[:, 1] ** 2 + rel[:, 2] ** 2)
    out[:, 1] = np.degrees(np.arctan2(rel[:, 1], rel[:, 0]))
    out[:, 2] = camera_pitch_deg
    out[:, 3] = zoom
    out[:, 4] = visible
    return out


def _state_inputs(features: torch.Tensor) -> torch.Tensor:
    """[ln Δd, ζ, θ, ln z] from raw features [N, 5]."""
    return torch.stack([torch.log(features[:, 0]), features[:, 1], features[:, 2], torch.log(features[:, 3])], dim=1)


class StateRecognitionModel(nn.Module):
    """p = SRM([Δd, ζ, θ, z, f]) in [0, 1]; raw features in, the normalisation is part of the model."""

    def __init__(
        self, input_mean: np.ndarray | None = None, input_std: np.ndarray | None = None, hidden: int = 12
    ) -> None:
        super().__init__()
        mean = np.zeros(STATE_INPUTS) if input_mean is None else np.asarray(input_mean, dtype=np.float64)
        std = np.ones(STATE_INPUTS) if input_std is None else np.asarray(input_std, dtype=np.float64)
        self.register_buffer("input_mean", torch.tensor(mean, dtype=torch.float32))
        self.register_buffer("input_std", torch.tensor(np.maximum(std, 1e-6), dtype=torch.float32))
        self.hidden = hidden
        self.state_encoder = nn.Sequential(
            nn.Linear(STATE_INPUTS, hidden),
            nn.ReLU(),
            nn.Linear(hidden, hidden),
            nn.ReLU(),
            nn.Linear(hidden, STATE_CODE),
        )
        self.object_encoder = nn.Linear(1, OBJECT_CODE)
        self.predictor = nn.Sequential(
            nn.Linear(STATE_CODE + OBJECT_CODE, hidden),
            nn.ReLU(),
            nn.Linear(hidden, hidden // 2),
            nn.ReLU(),
            nn.Linear(hidden // 2, 1),
        )

    def logits(self, features: torch.Tensor) -> torch.Tensor:
        state = (_state_inputs(features) - self.input_mean) / self.input_std
        code = torch.cat([self.state_encoder(state), self.object_encoder(features[:, 4:5])], dim=1)
        return self.predictor(code)[:, 0]

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """features [N, 5] → p [N]."""
        return torch.sigmoid(self.logits(features))


@dataclass(frozen=True, kw_only=True)
class SrmTrainConfig(FitConfig):
    epochs: int = 40
    lr: float = 1e-2  # lr0 of the paper's schedule (3e-3: held-out MAE 0.041 instead of 0.039 after 40 epochs)
    holdout_fraction: float = 0.15
    hidden: int = 12  # the predictor's second layer has half: 12 keeps the numpy forward < 150 us at N = 4096


def train_srm(
    features: np.ndarray, labels: np.ndarray, cfg: SrmTrainConfig = SrmTrainConfig(), seed: int = 0
) -> tuple[StateRecognitionModel, dict[str, Any]]:
    """Fit the SRM to recognizer labels p̄; returns (model in eval mode, metrics with the held-out MAE)."""
    features = np.asarray(features, dtype=np.float32)
    labels = np.asarray(labels, dtype=np.float32)
    if features.ndim != 2 or features.shape[1] != 5 or labels.shape != (features.shape[0],):
        raise ValueError(f"need features [N, 5] and labels [N], got {features.shape} and {labels.shape}")
    start = time.perf_counter()
    hold, train = holdout_split(len(labels), cfg.holdout_fraction, seed)
    state = _state_inputs(torch.from_numpy(features[train])).numpy()
    model, history, p_hold = fit(
        lambda: StateRecognitionModel(state.mean(axis=0), state.std(axis=0), cfg.hidden),
        lambda model, x, y: (model(x) - y).abs().mean(),  # the paper's loss, mean |p − p̄|
        x=torch.from_numpy(features[train]),
        y=torch.from_numpy(labels[train]),
        holdout=torch.from_numpy(features[hold]),
        cfg=cfg,
        seed=seed,
    )
    p_hold = p_hold.numpy()
    # the best constant under an absolute loss is the median of the training labels
    constant = float(np.median(labels[train]))
    visible = features[hold, 4] > 0.5
    err = np.abs(p_hold - labels[hold])
    metrics = {
        "holdout_mae": float(err.mean()),
        "holdout_mae_visible": float(err[visible].mean()) if visible.any() else math.nan,
        "holdout_mae_not_visible": float(err[~visible].mean()) if (~visible).any() else math.nan,
        "constant_mae": float(np.abs(constant - labels[hold]).mean()),
        "train_mae": history[-1],
        "train_mae_history": history,
        **fit_facts(train, hold, start, cfg),
    }
    return model, metrics


class SrmNumpy:
    """The SRM with frozen weights, evaluated in numpy float32 for the batched world model.

    Layers folded for speed (exact algebra): the input normalisation into the first layer; the state encoder's last
    layer, the object encoder and the predictor's first layer into one matrix (all linear in between). Biases ride
    on a constant-1 column and the flag on a pass-through column (both ≥ 0, so the ReLUs keep them)."""

    def __init__(self, layers: list[np.ndarray]) -> None:
        self.layers = [np.ascontiguousarray(w, dtype=np.float32) for w in layers]  # [inputs, outputs] each
        self._feature_major = [np.ascontiguousarray(w.T) for w in self.layers]
        self._buffers: dict[int, tuple[np.ndarray, list[np.ndarray], np.ndarray]] = {}

    @classmethod
    def from_torch(cls, model: StateRecognitionModel) -> SrmNumpy:
        sd = {k: v.detach().double().numpy() for k, v in model.state_dict().items()}
        mean, std = sd["input_mean"], sd["input_std"]
        w1, b1 = sd["state_encoder.0.weight"], sd["state_encoder.0.bias"]
        w2, b2 = sd["state_encoder.2.weight"], sd["state_encoder.2.bias"]
        w3, b3 = sd["state_encoder.4.weight"], sd["state_encoder.4.bias"]
        wo, bo = sd["object_encoder.weight"][:, 0], sd["object_encoder.bias"]
        p1, c1 = sd["predictor.0.weight"], sd["predictor.0.bias"]
        p2, c2 = sd["predictor.2.weight"], sd["predictor.2.bias"]
        p3, c3 = sd["predictor.4.weight"], sd["predictor.4.bias"]
        h1, h2, q1, q2 = w1.shape[0], w2.shape[0], p1.shape[0], p2.shape[0]
        p1_state, p1_object = p1[:, :STATE_CODE], p1[:, STATE_CODE:]
        # input rows: [ln Δd, ζ, θ, ln z, 1, f]; hidden layers end with the columns [1, f] (the last two: [1])
        l1 = np.zeros((STATE_INPUTS + 2, h1 + 2))
        l1[:STATE_INPUTS, :h1] = (w1 / std).T
        l1[STATE_INPUTS, :h1] = b1 - w1 @ (mean / std)
        l1[STATE_INPUTS, h1], l1[STATE_INPUTS + 1, h1 + 1] = 1.0, 1.0
        l2 = np.zeros((h1 + 2, h2 + 2))
        l2[:h1, :h2] = w2.T
        l2[h1, :h2] = b2
        l2[h1, h2], l2[h1 + 1, h2 + 1] = 1.0, 1.0
        l3 = np.zeros((h2 + 2, q1 + 1))  # predictor layer 1 ∘ (state encoder layer 3, object encoder)
        l3[:h2, :q1] = (p1_state @ w3).T
        l3[h2, :q1] = c1 + p1_state @ b3 + p1_object @ bo
        l3[h2 + 1, :q1] = p1_object @ wo
        l3[h2, q1] = 1.0
        l4 = np.zeros((q1 + 1, q2 + 1))
        l4[:q1, :q2] = p2.T
        l4[q1, :q2] = c2
        l4[q1, q2] = 1.0
        l5 = np.zeros((q2 + 1, 1))
        l5[:q2, 0] = p3[0]
        l5[q2, 0] = c3[0]
        return cls([l1, l2, l3, l4, l5])

    def save(self, path: str | Path) -> None:
        np.savez(path, **{f"layer{i}": w for i, w in enumerate(self.layers)})

    @classmethod
    def load(cls, path: str | Path) -> SrmNumpy:
        with np.load(path) as data:
            return cls([data[f"layer{i}"] for i in range(len(data.files))])

    def _scratch(self, n: int) -> tuple[np.ndarray, list[np.ndarray], np.ndarray]:
        """A batch of n's input [6, n], each layer's output and zeros as wide as the widest hidden layer."""
        if n not in self._buffers:
            if len(self._buffers) > 8:
                self._buffers.clear()
            self._buffers[n] = (
                np.empty((STATE_INPUTS + 2, n), np.float32),
                [np.empty((w.shape[0], n), np.float32) for w in self._feature_major],
                np.zeros((max(w.shape[0] for w in self._feature_major[:-1]), n), np.float32),
            )
        return self._buffers[n]

    def __call__(self, features: np.ndarray) -> np.ndarray:
        """features [N, 5] (srm_features) → p [N] float32 in [0, 1] (a new array)."""
        features = np.asarray(features, dtype=np.float32)
        x, outs, zeros = self._scratch(features.shape[0])
        # feature-major activations [width, N]: every ufunc runs over contiguous rows
        np.copyto(x[:STATE_INPUTS], features[:, :STATE_INPUTS].T)
        np.log(x[0], out=x[0])
        np.log(x[3], out=x[3])
        x[STATE_INPUTS] = 1.0
        x[STATE_INPUTS + 1] = features[:, 4]
        h = x
        layers = self._feature_major
        for w, out in zip(layers[:-1], outs[:-1]):
            np.matmul(w, h, out=out)
            # the ReLU against an array of zeros: numpy's maximum has no SIMD loop for a scalar (~4x slower here)
            np.maximum(out, zeros[: out.shape[0]], out=out)
            h = out
        logit = np.matmul(layers[-1], h, out=outs[-1])[0]
        with np.errstate(over="ignore"):  # exp(large) = inf → p = 0, as it should
            p = np.exp(-logit)
        p += 1.0
        return np.reciprocal(p, out=p)
