"""The detection model: a model of the camera's tracker (sim_bridge.tracker.CameraTracker), used only by the world model.

The world model has no pixels: it stands in for the simulator, so it may use the geometry the simulator knows (the
vehicle's range, its projected centroid and four-point area). What it must reproduce is what the camera's tracker does
with the pixels that geometry would give: whether its report on a frame is the vehicle, something else or nothing,
and, when it is the vehicle, the centroid and area it reports. The tracker's own state (its prediction, gate and
binning) is not modelled but run (policy_export.tracker_model); this model gives the outcome of one frame given it.

Fitted on rendered frames labelled by the real tracker (policy_export.detection_dataset) and on the frames the real
tracker read in flown episodes (policy_export.closed_loop_frames: tracks held for minutes, which the rendered data
set's two-frame tracks are not; the persistence is the rendered set's alone):
  * P(report = vehicle), P(report = something else) | features: a small network, three-way softmax (vehicle, other,
    none), cross-entropy, torch to fit, numpy forward (DetectionNumpy) for the world model's thousands of frames.
  * The reported area: ln A = polynomial in (ln of the four-point area, ln binning) + the aspect and elevation terms
    + whether the track knew the size + a Gaussian residual (σ of new and of measured tracks).
  * The reported centroid: the geometric centroid plus a fixed offset and a Gaussian error, both in metres at the
    vehicle (pixels per metre = focal / slant range): the dark blob is the body and its shadow, above the ground point.
  Both residuals belong to the scene, not to the frame: on a still scene the real tracker's area varies by 0.3-5 %
    and its centroid by 0.003-0.06 m from frame to frame (400x-30x), against σ ≈ 0.15 (measured tracks; 0.32 for new
    ones) in ln A and 0.28 m (x), 0.19 m (y) across scenes, in the default preset's fit. The world model draws them once per track (policy_export.camera_report) and keeps them.
  * Whether a track that took something else holds it the next frame: a logistic in ln zoom.

Features (`detection_features`; chosen by held-out log-loss against the alternatives of FEATURE_SETS, which
`just train --compare-detection-features` scores again; the gate's size and the camera's pitch added nothing once these
are in):
  ln(L/b): the vehicle's length L = length·focal/range in the pixels the detector reads (binning b);
  ln(A/b²): its four-point area in those pixels (the foreshortening: the vehicle seen from low elevations);
  ln n: the pixels read (the CFAR threshold grows with them);
  known: whether the track has measured the vehicle's size (a new track searches for a blob of unknown size);
  ln(L_pred/L): the track's expected length over the vehicle's (known tracks; the association's size test);
  margin/L: the vehicle's blob's expected centre (the geometric centroid moved by the report model's mean offset: the
    body and its shadow lie above the ground point) from the gate's nearest edge, in vehicle lengths (negative outside);
  clearance/L: the background the gate leaves beside the vehicle's blob on its tightest side (the blob's box from the
    report model; negative: the edge cuts the blob), in vehicle lengths. A steady track's gate is tight around a
    centred blob (margin ~0.4, clearance > 0: found), a target near a wide gate's edge is cut (the same margin,
    clearance < 0): margin alone cannot tell them apart;
  ln(albedo/albedo_vehicle): the ground's albedo under the vehicle (sim_bridge.render.ground_albedo: the sand's darker
    and lighter patches, the tracks) over the vehicle's. The vehicle is dark; on a dark patch its blob hardly stands
    out, and a track read at a coarse binning (a wide gate under vibration) misses it frame after frame for as long as
    it drives there: in the simulator's random/uav Kalman-PID episodes, 3.3 % of the frames with the vehicle well
    inside the gate missed over the darkest tenth of the ground, none over the lightest half. Without this input the
    model gives such a frame the average ground's P(vehicle) ≈ 0.998, and the world model's misses are scattered
    where the simulator's come in runs and end in searches.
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

from kurl_msgs.config import KurlConfig
from policy_export.fitting import FitConfig, fit, fit_facts, holdout_split
from sim_bridge.render import BINNINGS, DEFAULT_RENDER, ground_albedo

TARGET, OTHER, NOTHING = 0, 1, 2  # the outcomes of a frame
OUTCOMES = 3
MARGIN_CLIP = 3.0  # vehicle lengths: farther inside or outside the gate makes no difference
MIN_AREA_PX = 1e-2  # the four-point area's floor (a vehicle seen edge-on has none)
VEHICLE_ALBEDO = DEFAULT_RENDER.vehicle_albedo  # what the ground's albedo is compared with (ln_contrast)
FEATURE_NAMES = (
    "ln_length_binned",
    "ln_area_binned",
    "ln_pixels_read",
    "known",
    "ln_size_ratio",
    "margin",
    "clearance",
    "ln_contrast",
)
# the alternatives the chosen features are scored against, on the same split (columns of `candidate_columns`)
FEATURE_SETS = {
    "zoom alone": ("ln_zoom",),  # the tracker's measured detection rate against zoom
    "the SRM's camera state": ("ln_range", "pitch", "ln_zoom"),
    "target size, pixels read, known": FEATURE_NAMES[:4],
    "+ size ratio, margin, without the area": tuple(n for n in FEATURE_NAMES if n != "ln_area_binned"),
    "without the clearance": tuple(n for n in FEATURE_NAMES if n != "clearance"),
    "without the ground's albedo": FEATURE_NAMES[:-1],
    "chosen": FEATURE_NAMES,
    "chosen + gate size, pitch": (*FEATURE_NAMES, "ln_gate", "pitch"),
}


def detection_features(
    zoom: np.ndarray,
    slant_range_m: np.ndarray,
    area_px: np.ndarray,
    predicted_length_px: np.ndarray,
    gate: np.ndarray,
    binning: np.ndarray,
    centroid_px: np.ndarray,
    box_px: np.ndarray,
    albedo: np.ndarray,
    focal_per_zoom: float,
    half_size_px: tuple[float, float],
    length_m: float,
) -> np.ndarray:
    """The model's input [N, 8] float32 (module docstring). `area_px` is the vehicle's four-point area;
    `predicted_length_px` is NaN where the track has not measured the vehicle; `gate` [N, 4] is (x0, y0, x1, y1) in
    absolute pixels; `centroid_px` [N, 2] and `box_px` [N, 2] are the centre (from the image centre) and the box's width
    and height of the vehicle's blob as the tracker would measure it (ReportModel.centroid without the scene's
    residual, ReportModel.box); `albedo` [N] the ground's under the vehicle (sim_bridge.render.ground_albedo)."""
    f32 = np.float32

    def as32(a: np.ndarray) -> np.ndarray:  # no copy of what is float32 already
        return np.asarray(a, dtype=f32)

    out = np.empty((len(FEATURE_NAMES), zoom.shape[0]), dtype=f32).T  # feature-major underneath: the network's layout
    columns = [out[:, i] for i in range(len(FEATURE_NAMES))]  # contiguous: the logarithms write into them
    length = (f32(focal_per_zoom * length_m) * as32(zoom)) / as32(slant_range_m)
    b = as32(binning)
    x0, y0, x1, y1 = (as32(gate[:, i]) for i in range(4))
    b2 = b * b
    np.log(length / b, out=columns[0])
    np.log(np.maximum(as32(area_px), f32(MIN_AREA_PX)) / b2, out=columns[1])
    np.log(np.maximum((x1 - x0) * (y1 - y0) / b2, f32(1.0)), out=columns[2])
    known = ~np.isnan(predicted_length_px)
    columns[3][...] = known
    columns[4][...] = np.where(known, np.log(np.where(known, predicted_length_px, 1.0).astype(f32) / length), f32(0.0))
    x = as32(centroid_px[:, 0]) + f32(half_size_px[0])
    y = as32(centroid_px[:, 1]) + f32(half_size_px[1])
    inside_x, inside_y = np.minimum(x - x0, x1 - x), np.minimum(y - y0, y1 - y)
    inv = f32(1.0) / length
    np.clip(np.minimum(inside_x, inside_y) * inv, -MARGIN_CLIP, MARGIN_CLIP, out=columns[5])
    half_w, half_h = f32(0.5) * as32(box_px[:, 0]), f32(0.5) * as32(box_px[:, 1])
    np.clip(np.minimum(inside_x - half_w, inside_y - half_h) * inv, -MARGIN_CLIP, MARGIN_CLIP, out=columns[6])
    np.log(as32(albedo) * f32(1.0 / VEHICLE_ALBEDO), out=columns[7])
    return out


def _usable(data: dict[str, np.ndarray]) -> np.ndarray:
    """The frames that read a gate, without the tracks that started on something else (the world model keeps a
    track on something else apart: policy_export.camera_report)."""
    return ~np.isnan(data["gate_x0"]) & ~(np.isfinite(data["predicted_length_px"]) & (data["primed_on_target"] == 0))


def candidate_columns(
    data: dict[str, np.ndarray], cfg: KurlConfig, report: ReportModel
) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Every candidate feature of a detection data set's usable frames (by name, [M] float32 each) and the outcome
    [M] (TARGET, OTHER or NOTHING); the vehicle's blob is the one `report` (fitted on the same data) expects."""
    keep = _usable(data)
    chosen = _features(data, cfg, report, keep)
    columns = {name: chosen[:, i] for i, name in enumerate(FEATURE_NAMES)}
    gate = np.c_[data["gate_x0"], data["gate_y0"], data["gate_x1"], data["gate_y1"]][keep]
    zoom, slant = data["zoom"][keep], data["slant_range_m"][keep]
    length = vehicle_length_px(cfg, zoom, slant)
    half = 0.5 * np.minimum(gate[:, 2] - gate[:, 0], gate[:, 3] - gate[:, 1])
    extra = {
        "ln_zoom": np.log(zoom),
        "ln_range": np.log(slant),
        "pitch": data["camera_pitch_deg"][keep] / 30.0,
        "ln_gate": np.log(np.maximum(half, 1.0) / length),
    }
    columns |= {k: v.astype(np.float32) for k, v in extra.items()}
    outcome = np.where(data["label"] == 1, TARGET, np.where(data["reported"] == 1, OTHER, NOTHING))[keep]
    return columns, outcome.astype(np.int64)


def _features(data: dict[str, np.ndarray], cfg: KurlConfig, report: ReportModel, keep: np.ndarray) -> np.ndarray:
    """detection_features of the frames `keep` [N] bool of a data set."""
    gate = np.c_[data["gate_x0"], data["gate_y0"], data["gate_x1"], data["gate_y1"]][keep]
    return frame_features(
        report,
        cfg,
        data["zoom"][keep],
        data["slant_range_m"][keep],
        data["area_px"][keep],
        data["predicted_length_px"][keep],
        gate,
        data["binning"][keep],
        np.c_[data["centroid_x_px"], data["centroid_y_px"]][keep],
        _data_view(data)[keep],
        ground_albedo(data["target_pos_n"][keep], data["target_pos_e"][keep]),
    )


def frame_features(
    report: ReportModel,
    cfg: KurlConfig,
    zoom: np.ndarray,
    slant_range_m: np.ndarray,
    area_px: np.ndarray,
    predicted_length_px: np.ndarray,
    gate: np.ndarray,
    binning: np.ndarray,
    centroid_px: np.ndarray,
    view: np.ndarray,
    albedo: np.ndarray,
) -> np.ndarray:
    """detection_features [N, F] of tracker frames as the fit sees them: the vehicle's geometry (zoom, slant range, the
    four-point area, the geometric centroid [N, 2] from the image centre, view_terms' columns [N, 3], the ground's
    albedo under it [N]), what the track expected (its length, NaN: not measured) and the gate it read [N, 4] at its
    binning; the blob's box and centre are the report model's, the scene's residuals at zero."""
    from kurl_msgs import geometry as geo

    cam = cfg.camera
    px_per_m = geo.focal_px(zoom, cam) / slant_range_m
    shortfall = length_shortfall(predicted_length_px, cfg.target.length_m * px_per_m)
    box = report.expected_box(area_px, binning, view, np.isfinite(predicted_length_px), shortfall)
    centre = report.centroid(centroid_px, px_per_m, np.zeros((len(zoom), 2)))
    return detection_features(
        zoom, slant_range_m, area_px, predicted_length_px, gate, binning, centre, box, albedo,
        float(geo.focal_px(1.0, cam)),
        (cam.image_width_px / 2.0, cam.image_height_px / 2.0), cfg.target.length_m,
    )  # fmt: skip


PERSISTENCE_GRID = (0.0, 0.2, 0.4, 0.5, 0.6, 0.7, 0.8, 0.85, 0.9, 0.95, 0.98)


def fit_persistence(data: dict[str, np.ndarray], cfg: KurlConfig, model: DetectionNumpy) -> dict[str, Any]:
    """How much of a frame's outcome belongs to its scene: ρ of a Gaussian copula over a scene's frames, by maximum
    likelihood on the data set's pairs of frames (the sample and the next frame of the same scene), each frame's
    P(vehicle) from `model`. The world model draws a frame's outcome from u = Φ(√ρ·η + √(1−ρ)·ε), η the track's own
    (drawn once per track), ε the frame's: each frame keeps `model`'s probability, and a scene the tracker finds hard
    stays hard (ρ = 0: independent frames)."""
    if "next_label" not in data:
        return {"rho": 0.0, "pairs": 0}
    second = data | {"gate_x0": data["next_gate_x0"], "gate_y0": data["next_gate_y0"], "gate_x1": data["next_gate_x1"],
                     "gate_y1": data["next_gate_y1"], "binning": data["next_binning"],
                     "predicted_length_px": data["next_predicted_length_px"]}  # fmt: skip
    first_other = (data["reported"] == 1) & (data["label"] == 0)  # a track on something else: its own model
    keep = _usable(data) & _usable(second) & ~first_other
    p1, _ = model.outcome_probabilities(np.ascontiguousarray(_features(data, cfg, model, keep)))
    p2, _ = model.outcome_probabilities(np.ascontiguousarray(_features(second, cfg, model, keep)))
    y1, y2 = data["label"][keep] == 1, data["next_label"][keep] == 1
    nodes, weights = np.polynomial.hermite_e.hermegauss(40)
    weights = weights / weights.sum()
    t1, t2 = (torch.special.ndtri(torch.from_numpy(np.clip(p, 1e-6, 1 - 1e-6).astype(np.float64))) for p in (p1, p2))
    eta = torch.from_numpy(nodes)[None, :]
    log_lik = []
    for rho in PERSISTENCE_GRID:
        a, b = math.sqrt(rho), math.sqrt(1.0 - rho)
        f1 = torch.special.ndtr((t1[:, None] - a * eta) / b)  # P(frame 1 is the vehicle | η)
        f2 = torch.special.ndtr((t2[:, None] - a * eta) / b)
        joint = torch.where(torch.from_numpy(y1)[:, None], f1, 1 - f1) * torch.where(torch.from_numpy(y2)[:, None], f2,
                                                                                     1 - f2)  # fmt: skip
        log_lik.append(float(torch.log((joint * torch.from_numpy(weights)[None, :]).sum(dim=1) + 1e-300).sum()))
    best = int(np.argmax(log_lik))
    agree = float(np.mean(y1 == y2))
    return {
        "rho": float(PERSISTENCE_GRID[best]),
        "pairs": int(keep.sum()),
        "agreement": agree,
        "log_likelihood": dict(zip(map(str, PERSISTENCE_GRID), log_lik)),
    }


def _data_view(data: dict[str, np.ndarray]) -> np.ndarray:
    """view_terms of every frame of a data set, as one array [N, 3]."""
    target = np.c_[data["target_pos_n"], data["target_pos_e"], np.zeros(len(data["label"]))]
    return np.stack(view_terms(target - data["camera_pos"], data["target_heading_rad"]), axis=1)


class DetectionNetwork(nn.Module):
    """features [N, F] → logits [N, 3] (vehicle, other, none): 2 hidden ReLU layers; the input normalisation is part of
    the model."""

    def __init__(
        self, n_inputs: int, input_mean: np.ndarray | None = None, input_std: np.ndarray | None = None, hidden: int = 16
    ) -> None:
        super().__init__()
        mean = np.zeros(n_inputs) if input_mean is None else np.asarray(input_mean, dtype=np.float64)
        std = np.ones(n_inputs) if input_std is None else np.maximum(np.asarray(input_std, dtype=np.float64), 1e-6)
        self.register_buffer("input_mean", torch.tensor(mean, dtype=torch.float32))
        self.register_buffer("input_std", torch.tensor(std, dtype=torch.float32))
        self.net = nn.Sequential(
            nn.Linear(n_inputs, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, OUTCOMES)
        )

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.net((features - self.input_mean) / self.input_std)


@dataclass(frozen=True, kw_only=True)
class DetectionTrainConfig(FitConfig):
    epochs: int = (
        60  # 30: held-out log-loss 0.201 instead of 0.185, and P(vehicle) too low by up to 0.1 (an earlier fit)
    )
    batch_size: int = 128
    lr: float = 3e-3
    holdout_fraction: float = 0.2
    hidden: int = 32  # 16 on 40,000 frames: held-out log-loss 0.167 instead of 0.158, and P(vehicle) of a steady
    # track's frames 0.92 instead of the data's 0.98


def _scores(p_target: np.ndarray, is_target: np.ndarray) -> dict[str, float]:
    """Brier score and log-loss of P(vehicle) against what the tracker did."""
    p = np.clip(p_target, 1e-6, 1 - 1e-6)
    return {"brier": float(np.mean((p - is_target) ** 2)),
            "log_loss": float(-np.mean(is_target * np.log(p) + (1 - is_target) * np.log(1 - p)))}  # fmt: skip


def _fit_network(
    x: np.ndarray, y: np.ndarray, hold: np.ndarray, train: np.ndarray, cfg: DetectionTrainConfig, seed: int
) -> tuple[DetectionNetwork, np.ndarray]:
    """A network on columns x (train rows), its softmax on the held-out rows."""
    loss = nn.CrossEntropyLoss()
    model, _, logits = fit(
        lambda: DetectionNetwork(x.shape[1], x[train].mean(axis=0), x[train].std(axis=0), cfg.hidden),
        lambda model, xb, yb: loss(model(xb), yb),
        x=torch.from_numpy(x[train]), y=torch.from_numpy(y[train]), holdout=torch.from_numpy(x[hold]), cfg=cfg,
        seed=seed,
    )  # fmt: skip
    return model, torch.softmax(logits, dim=1).numpy()


def train_detection(
    columns: dict[str, np.ndarray],
    outcome: np.ndarray,
    cfg: DetectionTrainConfig = DetectionTrainConfig(),
    seed: int = 0,
    compare: bool = True,
) -> tuple[DetectionNetwork, dict[str, Any]]:
    """Fit the chosen features (and, with `compare`, every alternative of FEATURE_SETS, else zoom alone) on one
    split; the metrics hold each one's held-out Brier score and log-loss of P(vehicle) and a constant's, over every
    held-out frame and over those with the vehicle's centroid in the gate."""
    start = time.perf_counter()
    hold, train = holdout_split(len(outcome), cfg.holdout_fraction, seed)
    is_target = (outcome[hold] == TARGET).astype(np.float64)
    in_gate = columns["margin"][hold] > 0
    prior = np.full(len(hold), np.mean(outcome[train] == TARGET))
    scores = {
        "constant": _scores(prior, is_target),
        "constant, in the gate": _scores(prior[in_gate], is_target[in_gate]),
    }
    chosen = None
    for name, names in FEATURE_SETS.items():
        if not compare and name not in ("zoom alone", "chosen"):
            continue
        x = np.ascontiguousarray(np.stack([columns[c] for c in names], axis=1), dtype=np.float32)
        model, p = _fit_network(x, outcome, hold, train, cfg, seed)
        scores[name] = _scores(p[:, TARGET], is_target) | {"other_share_predicted": float(p[:, OTHER].mean())}
        scores[f"{name}, in the gate"] = _scores(p[in_gate, TARGET], is_target[in_gate])
        if name == "chosen":
            chosen = model
    assert chosen is not None
    metrics = {"holdout": scores, "outcome_shares": np.bincount(outcome, minlength=OUTCOMES).tolist(),
               "other_share": float(np.mean(outcome[hold] == OTHER)), **fit_facts(train, hold, start, cfg)}  # fmt: skip
    return chosen, metrics


# ----------------------------------------------------------------------------------------------------------------
# what the tracker reports of the vehicle, and whether it holds something else
# ----------------------------------------------------------------------------------------------------------------
AREA_TERMS = 11
DROP_RANGE = (0.25, 0.5)  # a frame's blob measured at this share of its area, uniformly in ln (ReportModel.frame_term)


def vehicle_length_px(cfg: KurlConfig, zoom: np.ndarray, slant_range_m: np.ndarray) -> np.ndarray:
    """The vehicle's length in the image [N] px: its length times the focal length at `zoom` over the slant range."""
    from kurl_msgs import geometry as geo

    return cfg.target.length_m * geo.focal_px(zoom, cfg.camera) / slant_range_m


def length_shortfall(predicted_length_px: np.ndarray, length_px: np.ndarray) -> np.ndarray:
    """ln of the length a track expects over the vehicle's, where it expects less (0 where it expects more or has not
    measured the vehicle: NaN) [N] float32: the area regression's last term."""
    known = np.isfinite(predicted_length_px)
    ratio = np.where(known, predicted_length_px, length_px) / length_px
    return np.minimum(np.log(ratio), 0.0).astype(np.float32)


def _area_basis(
    ln_area: np.ndarray,
    ln_binning: np.ndarray,
    view: tuple[np.ndarray, np.ndarray, np.ndarray],
    known: np.ndarray,
    shortfall: np.ndarray,
) -> np.ndarray:
    """The area regression's terms [AREA_TERMS, N]: the four-point area and the binning (quadratic in their
    logarithms), the view (`view_terms`: the vehicle's aspect, its sides and its shadow's share, and the elevation),
    whether the track knew the size (a new track's detector measures the blob otherwise), and how much shorter than
    the vehicle the track expects it (`length_shortfall`: the detector measures the blob at the scale it expects, so
    a track that expects the vehicle short measures it short; on the flown frames ln A's residual grows by 0.48-0.65
    per unit of ln(L_pred/L) below 0 at every binning, and is flat above). DetectionNumpy.area sums the same."""
    cos2a, sin2a, ln_sin_elevation = view
    return np.stack([np.ones_like(ln_area), ln_area, ln_area**2, ln_binning, ln_binning * ln_area, cos2a, sin2a,
                     ln_sin_elevation, known, known * ln_area, shortfall], axis=0)  # fmt: skip


def fit_frame_noise(frames: dict[str, np.ndarray], cfg: KurlConfig, report: dict[str, Any]) -> dict[str, list[float]]:
    """The reported area's frame-to-frame noise, per binning (BINNINGS), from flown frames (in time order within each
    episode, `episode_seed`): on consecutive frames of one track that both found the vehicle at the same binning, the
    change of ln A's residual (against `report`'s area model) beyond a scene's: σ of a frame's own residual (the
    changes' σ / √2, those of a drop left out), and the share of frames whose blob is measured at under half the
    last frame's area (a drop: the vibration smears it, the gate cuts it), which the report model draws as a share
    of DROP_RANGE. A still scene's frames differ by a few percent (the rendered pairs); a flown track's by 2.6 % at
    binning 1 and 9-10 % at binnings 4 and 8, with drops in 0.24 % (binning 4) and 0.04 % (binning 8) of the frames:
    a track that takes a short measurement as the size it expects measures short again (`length_shortfall`), and
    can end on a ground object of that size."""
    model = ReportModel(report)
    order = np.argsort(frames["episode_seed"], kind="stable")
    f = {key: np.asarray(frames[key])[order] for key in ("episode_seed", "label", "binning", "reported_area_px",
                                                          "area_px", "zoom", "slant_range_m", "predicted_length_px",
                                                          "target_pos_n", "target_pos_e", "camera_pos",
                                                          "target_heading_rad")}  # fmt: skip
    on = f["label"] == 1
    view = tuple(_data_view(f).T)
    length = vehicle_length_px(cfg, f["zoom"], f["slant_range_m"])
    expected = model.area(f["area_px"].astype(np.float32), f["binning"].astype(np.float32), view,
                          np.isfinite(f["predicted_length_px"]), np.zeros(len(on), np.float32),
                          length_shortfall(f["predicted_length_px"], length))  # fmt: skip
    with np.errstate(invalid="ignore", divide="ignore"):
        residual = np.log(f["reported_area_px"]) - np.log(expected)
    pair = (
        (f["episode_seed"][1:] == f["episode_seed"][:-1]) & on[1:] & on[:-1] & (f["binning"][1:] == f["binning"][:-1])
    )
    change = residual[1:] - residual[:-1]
    sigma, drop = [], []
    for b in BINNINGS:
        m = pair & (f["binning"][1:] == b)
        if m.sum() < 20:
            sigma.append(0.0)
            drop.append(0.0)
            continue
        drops = change[m] < -math.log(2.0)
        sigma.append(float(np.std(change[m][np.abs(change[m]) < math.log(2.0)]) / math.sqrt(2.0)))
        drop.append(float(drops.mean()))
    return {"frame_sigma": sigma, "frame_drop": drop}


BOX_TERMS = 6


def _box_basis(
    length_px: np.ndarray, binning: np.ndarray, view: tuple[np.ndarray, np.ndarray, np.ndarray]
) -> np.ndarray:
    """The box regression's terms [BOX_TERMS, N] (of ln(box side / length), per axis): the view (the vehicle's aspect
    turns its long side across or along the image, the elevation foreshortens it), the blur and the binning's
    whole pixels (a small blob's box is wider than its length)."""
    cos2a, sin2a, ln_sin_elevation = view
    length = np.maximum(length_px, 1e-3).astype(np.float32, copy=False)
    terms = np.empty((BOX_TERMS, length.shape[0]), dtype=np.result_type(length, cos2a, sin2a, ln_sin_elevation))
    terms[0] = 1.0
    terms[1], terms[2], terms[3] = cos2a, sin2a, ln_sin_elevation
    terms[4] = 1.0 / length
    terms[5] = np.log(binning).astype(np.float32, copy=False)
    return terms


def view_terms(target_from_camera: np.ndarray, heading_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(cos 2a, sin 2a, ln sin e) [N] float32 of the vehicle's aspect a (its heading from the bearing the camera sees it
    at) and the elevation e the camera sees it from (its NED position relative to the camera [N, 3])."""
    rel = np.asarray(target_from_camera, dtype=np.float32)
    horizontal = np.sqrt(rel[:, 0] ** 2 + rel[:, 1] ** 2)
    inv = 1.0 / np.maximum(horizontal, np.float32(1e-6))
    cb, sb = rel[:, 0] * inv, rel[:, 1] * inv  # the bearing's cosine and sine
    h = heading_rad.astype(np.float32)
    ch, sh = np.cos(h), np.sin(h)
    cos_a, sin_a = ch * cb + sh * sb, sh * cb - ch * sb
    sin_e = rel[:, 2] / np.sqrt(horizontal**2 + rel[:, 2] ** 2)
    return cos_a * cos_a - sin_a * sin_a, 2.0 * sin_a * cos_a, np.log(np.maximum(sin_e, np.float32(1e-3)))


def fit_report(data: dict[str, np.ndarray], cfg: KurlConfig) -> dict[str, Any]:
    """Least squares on the frames whose report was the vehicle, its centroid at least a length inside the gate (a
    blob the gate's edge cuts is measured short): the area's coefficients and residual σ, the centroid's offset and
    σ in metres at the vehicle (x right, y down); and on the frames that took something else, the logistic of holding
    it the next frame against ln zoom."""
    from kurl_msgs import geometry as geo

    cam = cfg.camera
    length = vehicle_length_px(cfg, data["zoom"], data["slant_range_m"])
    x = data["centroid_x_px"] + cam.image_width_px / 2.0
    y = data["centroid_y_px"] + cam.image_height_px / 2.0
    with np.errstate(invalid="ignore"):  # NaN gates: no frame read
        margin = np.minimum(np.minimum(x - data["gate_x0"], data["gate_x1"] - x),
                            np.minimum(y - data["gate_y0"], data["gate_y1"] - y))  # fmt: skip
        on = (data["label"] == 1) & (margin > length)
    target = np.c_[data["target_pos_n"], data["target_pos_e"], np.zeros(len(on))][on]
    view = view_terms(target - data["camera_pos"][on], data["target_heading_rad"][on])
    ln_area = np.log(np.maximum(data["area_px"][on], 1e-3))
    known = np.isfinite(data["predicted_length_px"][on]).astype(np.float64)
    shortfall = length_shortfall(data["predicted_length_px"][on], length[on])
    basis = _area_basis(ln_area, np.log(data["binning"][on]), view, known, shortfall)
    ln_reported = np.log(data["reported_area_px"][on])
    area_coef, *_ = np.linalg.lstsq(basis.T, ln_reported, rcond=None)
    residual = ln_reported - area_coef @ basis
    box_coef = np.zeros((2, BOX_TERMS))  # the box's width and height over the target's length: 1 without box data
    if "box_w_px" in data:
        length_reported = np.sqrt(2.5 * data["reported_area_px"][on])
        terms = _box_basis(length_reported, data["binning"][on], view)
        for axis, key in enumerate(("box_w_px", "box_h_px")):
            box_coef[axis], *_ = np.linalg.lstsq(terms.T, np.log(data[key][on] / length_reported), rcond=None)
    area_sigma = [float(np.std(residual[known == k])) if (known == k).any() else 0.0 for k in (0.0, 1.0)]
    px_per_m = geo.focal_px(data["zoom"][on], cfg.camera) / data["slant_range_m"][on]
    error_m = np.c_[data["reported_x_px"][on] - data["centroid_x_px"][on],
                    data["reported_y_px"][on] - data["centroid_y_px"][on]] / px_per_m[:, None]  # fmt: skip
    other = np.isfinite(data["relocked"])
    hold_coef = _logistic(np.log(data["zoom"][other]), data["relocked"][other])
    return {
        "area_coef": area_coef,
        "area_sigma": area_sigma,
        "box_coef": box_coef,
        "centroid_offset_m": error_m.mean(axis=0),
        "centroid_sigma_m": error_m.std(axis=0),
        "hold_coef": hold_coef,
        "n_on_target": int(on.sum()),
        "n_other": int(other.sum()),
        "hold_share": float(np.mean(data["relocked"][other])) if other.any() else 0.0,
    }


REPORT_KEYS = ("label", "reported", "zoom", "slant_range_m", "area_px", "centroid_x_px", "centroid_y_px", "gate_x0",
               "gate_y0", "gate_x1", "gate_y1", "target_pos_n", "target_pos_e", "camera_pos", "target_heading_rad",
               "predicted_length_px", "binning", "reported_area_px", "reported_x_px", "reported_y_px", "box_w_px",
               "box_h_px", "relocked")  # fmt: skip


def _with_frames(data: dict[str, np.ndarray], frames: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The keys fit_report reads, of both data sets, one after the other."""
    return {key: np.concatenate([data[key], frames[key]]) for key in REPORT_KEYS}


def _logistic(x: np.ndarray, y: np.ndarray, iterations: int = 25) -> np.ndarray:
    """(a, b) of P(y) = 1 / (1 + exp(-(a + b·x))) by Newton's method (a ridge keeps a separable sample finite)."""
    coef = np.zeros(2)
    if x.size == 0:
        return coef
    basis = np.c_[np.ones_like(x), x]
    for _ in range(iterations):
        p = 1.0 / (1.0 + np.exp(-(basis @ coef)))
        hessian = basis.T @ (basis * (p * (1 - p))[:, None]) + 1e-3 * np.eye(2)
        coef -= np.linalg.solve(hessian, basis.T @ (p - y) + 1e-3 * coef)
    return coef


# ----------------------------------------------------------------------------------------------------------------
# the frozen model for the world model
# ----------------------------------------------------------------------------------------------------------------
class ReportModel:
    """What the tracker reports of the vehicle when it finds it (area, centroid, its blob's box) and whether a track on
    something else holds it: fit_report's coefficients, in numpy float32."""

    def __init__(self, report: dict[str, Any]) -> None:
        self.report = {k: np.asarray(v, dtype=np.float64) for k, v in report.items()}
        self.area_coef = self.report["area_coef"]
        if self.area_coef.shape != (AREA_TERMS,):
            raise ValueError(
                f"a report model of {self.area_coef.size} area terms; this build's are {AREA_TERMS}: fit it "
                "again (`just train`)"
            )
        # a frame's own area noise per binning (fit_frame_noise; none without flown frames)
        self.frame_sigma = np.broadcast_to(self.report.get("frame_sigma", 0.0), (len(BINNINGS),)).astype(np.float32)
        self.frame_drop = np.broadcast_to(self.report.get("frame_drop", 0.0), (len(BINNINGS),)).astype(np.float64)
        self._binnings32 = np.asarray(BINNINGS, dtype=np.float32)  # frame_term's columns, once
        self.area_sigma = np.broadcast_to(self.report["area_sigma"], (2,))  # a new track's, a measured track's
        self.centroid_offset_m = self.report["centroid_offset_m"]
        self.centroid_sigma_m = self.report["centroid_sigma_m"]
        self.hold_coef = self.report["hold_coef"]
        self.box_coef = self.report.get("box_coef", np.zeros((2, BOX_TERMS)))
        self.persistence_rho = float(self.report.get("persistence_rho", 0.0))  # fit_persistence
        self._area_coef32 = self.area_coef.astype(np.float32)
        self._area_sigma32 = self.area_sigma.astype(np.float32)
        self._box_coef32 = self.box_coef.astype(np.float32)

    def area(
        self,
        area_px: np.ndarray,
        binning: np.ndarray,
        view: tuple[np.ndarray, np.ndarray, np.ndarray],
        known: np.ndarray,
        residual: np.ndarray,
        shortfall: np.ndarray,
        frame: np.ndarray | None = None,
    ) -> np.ndarray:
        """The area [N] the tracker reports of the vehicle, from the four-point area, the binning, the view
        (view_terms), whether the track knew the size and how much shorter it expects the vehicle (length_shortfall); `residual` [N] standard normal: the scene's own, kept for a track (module docstring);
        `frame` [N] the frame's own term of ln A (frame_term; None: the expected report). _area_basis's terms, summed
        without building them."""
        c = self._area_coef32
        ln_a = np.log(np.maximum(area_px, 1e-3)).astype(np.float32, copy=False)
        ln_b = np.log(binning).astype(np.float32, copy=False)
        k = known.astype(np.float32)
        cos2a, sin2a, ln_sin_elevation = view
        ln = c[0] + ln_a * (c[1] + c[2] * ln_a + c[4] * ln_b + c[9] * k) + c[3] * ln_b + c[5] * cos2a + c[6] * sin2a
        sigma = np.where(known, self._area_sigma32[1], self._area_sigma32[0])  # a new track's or a measured one's
        ln += c[7] * ln_sin_elevation + c[8] * k + sigma * residual
        ln += c[10] * shortfall
        if frame is not None:
            ln += frame
        return np.exp(ln)

    def frame_term(self, binning: np.ndarray, normal: np.ndarray, uniform: np.ndarray) -> np.ndarray:
        """A frame's own term of ln A [N] float32 at its binning, from a standard normal and two uniforms per frame
        ([N] and [N, 2]): σ(binning)·normal, and with the binning's drop share a drop into DROP_RANGE."""
        column = np.searchsorted(self._binnings32, binning)
        term = self.frame_sigma[column] * normal.astype(np.float32)
        drop = uniform[:, 0] < self.frame_drop[column]
        if drop.any():
            lo, hi = math.log(DROP_RANGE[0]), math.log(DROP_RANGE[1])
            term[drop] += (lo + (hi - lo) * uniform[drop, 1]).astype(np.float32)
        return term

    def box(
        self, length_px: np.ndarray, binning: np.ndarray, view: tuple[np.ndarray, np.ndarray, np.ndarray]
    ) -> np.ndarray:
        """The width and height [N, 2] of the box of the blob the tracker measures, for a reported length [N]
        (√(2.5·area)) at that binning and view (view_terms): what the tracker's next gate is sized by."""
        terms = _box_basis(length_px, binning, view)
        return (length_px[:, None] * np.exp(self._box_coef32 @ terms).T).astype(np.float32, copy=False)

    def expected_box(
        self, area_px: np.ndarray, binning: np.ndarray, view: np.ndarray, known: np.ndarray, shortfall: np.ndarray
    ) -> np.ndarray:
        """The box [N, 2] of the vehicle's blob as the tracker would measure it (the scene's residual at 0), from the
        four-point area; `view` [N, 3] (view_terms' columns), `shortfall` as for `area`."""
        terms = (view[:, 0], view[:, 1], view[:, 2])
        reported = self.area(area_px, binning, terms, known, np.zeros(area_px.shape[0], np.float32), shortfall)
        return self.box(np.sqrt(2.5 * reported).astype(np.float32), binning, terms)

    def centroid(self, centroid_px: np.ndarray, px_per_m: np.ndarray, residual: np.ndarray | None) -> np.ndarray:
        """The centroid [N, 2] the tracker reports of the vehicle, from the geometric one; `residual` [N, 2] standard
        normal, the scene's own (None: zero, the blob's expected centre)."""
        out = np.empty((2, centroid_px.shape[0]), dtype=np.float32).T
        for axis in (0, 1):
            if residual is None:  # offset + σ·0, as one float64 number rather than an array of it
                shift = self.centroid_offset_m[axis] + self.centroid_sigma_m[axis] * 0.0
            else:
                shift = self.centroid_offset_m[axis] + self.centroid_sigma_m[axis] * residual[:, axis]
            out[:, axis] = centroid_px[:, axis] + px_per_m * shift
        return out

    def holds(self, zoom: np.ndarray) -> np.ndarray:
        """P [N] that a track on something else finds it again in the next frame."""
        return 1.0 / (1.0 + np.exp(-(self.hold_coef[0] + self.hold_coef[1] * np.log(zoom))))


class DetectionNumpy(ReportModel):
    """The detection model with frozen weights, in numpy float32, and the report model.

    `outcome_probabilities(features)` → (P(vehicle), P(something else)) [N]; ReportModel's methods give the report.
    The network runs feature-major (contiguous rows) with the input normalisation folded into its first layer and the
    biases on a constant-1 row."""

    def __init__(self, layers: list[np.ndarray], report: dict[str, Any]) -> None:
        super().__init__(report)
        self.layers = [np.ascontiguousarray(w, dtype=np.float32) for w in layers]  # [outputs, inputs + 1] each
        if self.n_inputs != len(FEATURE_NAMES):
            raise ValueError(
                f"a detection model of {self.n_inputs} inputs; this build's features are "
                f"{len(FEATURE_NAMES)} ({', '.join(FEATURE_NAMES)}): fit it again (`just train`)"
            )
        self._buffers: dict[int, tuple[np.ndarray, list[np.ndarray], np.ndarray]] = {}

    @classmethod
    def from_torch(cls, model: DetectionNetwork, report: dict[str, Any]) -> DetectionNumpy:
        sd = {k: v.detach().double().numpy() for k, v in model.state_dict().items()}
        mean, std = sd["input_mean"], sd["input_std"]
        (w1, b1), (w2, b2), (w3, b3) = ((sd[f"net.{i}.weight"], sd[f"net.{i}.bias"]) for i in (0, 2, 4))
        h1, h2 = w1.shape[0], w2.shape[0]
        # each layer [outputs (+ the constant 1 passed on), inputs + 1]
        l1 = np.zeros((h1 + 1, w1.shape[1] + 1))
        l1[:h1, :-1], l1[:h1, -1], l1[h1, -1] = w1 / std, b1 - w1 @ (mean / std), 1.0
        l2 = np.zeros((h2 + 1, h1 + 1))
        l2[:h2, :-1], l2[:h2, -1], l2[h2, -1] = w2, b2, 1.0
        l3 = np.zeros((OUTCOMES, h2 + 1))
        l3[:, :-1], l3[:, -1] = w3, b3
        return cls([l1, l2, l3], report)

    def save(self, path: str | Path) -> None:
        np.savez(path, **{f"layer{i}": w for i, w in enumerate(self.layers)},
                 **{f"report_{k}": v for k, v in self.report.items()})  # fmt: skip

    @classmethod
    def load(cls, path: str | Path) -> DetectionNumpy:
        with np.load(path) as data:
            layers = [data[f"layer{i}"] for i in range(sum(1 for k in data.files if k.startswith("layer")))]
            report = {k.removeprefix("report_"): data[k] for k in data.files if k.startswith("report_")}
        return cls(layers, report)

    @property
    def n_inputs(self) -> int:
        return self.layers[0].shape[1] - 1

    def _scratch(self, n: int) -> tuple[np.ndarray, list[np.ndarray], np.ndarray]:
        """A batch of n's input [F + 1, n], each layer's output and zeros as wide as the widest hidden layer."""
        if n not in self._buffers:
            if len(self._buffers) > 8:
                self._buffers.clear()
            self._buffers[n] = (np.empty((self.n_inputs + 1, n), np.float32),
                                [np.empty((w.shape[0], n), np.float32) for w in self.layers],
                                np.zeros((max(w.shape[0] for w in self.layers[:-1]), n), np.float32))  # fmt: skip
        return self._buffers[n]

    def outcome_probabilities(self, features: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """features [N, F] (detection_features) → (P(vehicle), P(something else)), each [N] float32 (new arrays)."""
        x, outs, zeros = self._scratch(features.shape[0])
        np.copyto(x[:-1], features.T)  # contiguous rows when the features are detection_features'
        x[-1] = 1.0
        h = x
        for w, out in zip(self.layers[:-1], outs[:-1]):
            np.matmul(w, h, out=out)
            # the ReLU against an array of zeros: numpy's maximum has no SIMD loop for a scalar (~5x slower here)
            np.maximum(out, zeros[: out.shape[0]], out=out)
            h = out
        logits = np.matmul(self.layers[-1], h, out=outs[-1])
        # softmax relative to "nothing": e_k = exp(l_k - l_none), p_k = e_k / (1 + e_vehicle + e_other)
        with np.errstate(over="ignore"):
            e_vehicle = np.exp(np.minimum(logits[TARGET] - logits[NOTHING], 80.0))
            e_other = np.exp(np.minimum(logits[OTHER] - logits[NOTHING], 80.0))
        inv = 1.0 / (1.0 + e_vehicle + e_other)
        return e_vehicle * inv, e_other * inv


def train_detection_model(
    data: dict[str, np.ndarray],
    cfg: KurlConfig,
    train_cfg: DetectionTrainConfig = DetectionTrainConfig(),
    seed: int = 0,
    compare: bool = True,
    closed_loop: dict[str, np.ndarray] | None = None,
) -> tuple[DetectionNumpy, dict[str, Any]]:
    """The whole fit from a detection data set: the outcome network and the report model; (model, metrics).
    `closed_loop` (policy_export.closed_loop_frames) adds the frames of flown tracks to both (the persistence is the
    rendered data set's alone: it needs its pairs of frames of one scene). A flown track's reports are what the world
    model's tracks must reproduce: at 400x without vibration the real tracker reported areas 0.19 below (in ln A) what
    the rendered data set's fit predicts, under vibration at binning 8 0.20 above, and the world model's tracks,
    expecting the wrong size, lost the vehicle where the real ones do not."""
    report = fit_report(_with_frames(data, closed_loop) if closed_loop else data, cfg)
    columns, outcome = candidate_columns(data, cfg, ReportModel(report))
    if closed_loop:
        flown, flown_outcome = candidate_columns(closed_loop, cfg, ReportModel(report))
        columns = {name: np.concatenate([columns[name], flown[name]]) for name in columns}
        outcome = np.concatenate([outcome, flown_outcome])
        report |= fit_frame_noise(closed_loop, cfg, report)
    network, metrics = train_detection(columns, outcome, train_cfg, seed, compare)
    persistence = fit_persistence(data, cfg, DetectionNumpy.from_torch(network, report))
    report["persistence_rho"] = persistence["rho"]
    metrics["persistence"] = persistence
    metrics["report"] = {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in report.items()}
    return DetectionNumpy.from_torch(network, report), metrics
