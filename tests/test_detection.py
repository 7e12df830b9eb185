"""The detection model of the camera's tracker: frames labelled by the real tracker, the features, the fit against its
baselines, the numpy forward against torch, the report model, and the world model's detection rate against zoom next
to the real tracker's on the same episodes."""

from __future__ import annotations

import ast
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from kurl_msgs import geometry as geo
from kurl_msgs.config import load_config
from policy_export.detection import (
    FEATURE_NAMES,
    OTHER,
    TARGET,
    DetectionNetwork,
    DetectionNumpy,
    DetectionTrainConfig,
    ReportModel,
    candidate_columns,
    detection_features,
    fit_frame_noise,
    fit_report,
    length_shortfall,
    train_detection_model,
    vehicle_length_px,
    view_terms,
)
from policy_export.detection_check import compare_detection_rates
from tests.detection_fixtures import EXACT_REPORT, FITTED_SAMPLES, detection_data, fitted_detection

CFG = load_config()
CAM = CFG.camera
REPO = Path(__file__).resolve().parent.parent


def test_features_by_hand():
    # 100x at 1500 m: focal 5807 px, the vehicle 4.5 m long is 17.4 px, 8.7 binned px at binning 2; its centroid 10 px
    # right of the centre, the gate 100 px each side of the centre: 90 px (5.2 lengths, clipped to 3) to its edge; its
    # blob 150 x 20 px leaves 90 - 75 = 15 px (0.86 lengths) clear of the gate
    focal_per_zoom = float(geo.focal_px(1.0, CAM))
    gate = np.array([[412.0, 284.0, 612.0, 484.0], [412.0, 284.0, 612.0, 484.0]])
    f = detection_features(np.array([100.0, 100.0]), np.array([1500.0, 1500.0]), np.array([40.0, 40.0]),
                           np.array([np.nan, 20.0]), gate, np.array([2.0, 2.0]), np.array([[10.0, 0.0], [-150.0, 0.0]]),
                           np.array([[150.0, 20.0], [4.0, 4.0]]), np.array([0.55, 0.22]), focal_per_zoom,
                           (512.0, 384.0), 4.5)  # fmt: skip
    length = 4.5 * focal_per_zoom * 100.0 / 1500.0
    assert f.shape == (2, len(FEATURE_NAMES)) and f.dtype == np.float32
    np.testing.assert_allclose(f[:, 0], math.log(length / 2.0), rtol=1e-5)
    np.testing.assert_allclose(f[:, 1], math.log(40.0 / 4.0), rtol=1e-5)
    np.testing.assert_allclose(f[:, 2], math.log(200.0 * 200.0 / 4.0), rtol=1e-5)
    np.testing.assert_array_equal(f[:, 3], [0.0, 1.0])
    np.testing.assert_allclose(f[:, 4], [0.0, math.log(20.0 / length)], rtol=1e-5, atol=1e-6)
    # the second centroid is 50 px outside the gate's left edge, its 4 px blob 52 px
    np.testing.assert_allclose(f[:, 5], [3.0, -50.0 / length], rtol=1e-5)
    np.testing.assert_allclose(f[:, 6], [15.0 / length, -52.0 / length], rtol=1e-5)
    # the vehicle's albedo is 0.22: sand of 0.55 is 2.5 times as bright, ground as dark as the vehicle has no contrast
    np.testing.assert_allclose(f[:, 7], [math.log(2.5), 0.0], atol=1e-6)


def test_labels_are_the_real_trackers_reports():
    data = detection_data()
    n = FITTED_SAMPLES
    assert data["label"].shape == (n,) and set(np.unique(data["label"])) <= {0.0, 1.0}
    assert (data["label"] <= data["reported"]).all()  # on the vehicle is a report
    no_gate = np.isnan(data["gate_x0"])
    assert not data["reported"][no_gate].any()  # nothing is found without reading pixels
    cx = data["centroid_x_px"] + CAM.image_width_px / 2
    far_outside = ~no_gate & ((cx < data["gate_x0"] - 200) | (cx > data["gate_x1"] + 200))
    assert far_outside.any() and not data["label"][far_outside].any()  # a vehicle outside the gate is not found
    # in its gate the vehicle is found far more often at 100x than at 10-12x, as the tracker's own tests measure
    cy = data["centroid_y_px"] + CAM.image_height_px / 2
    inside = (
        ~no_gate & (cx >= data["gate_x0"]) & (cx < data["gate_x1"]) & (cy >= data["gate_y0"]) & (cy < data["gate_y1"])
    )
    low, high = inside & (data["zoom"] < 12), inside & (data["zoom"] > 100)
    assert data["label"][low].mean() < 0.3 < 0.8 < data["label"][high].mean()
    # tracks of every kind: new (size unknown), measured, coasting and searching
    assert np.isnan(data["predicted_length_px"]).any() and np.isfinite(data["predicted_length_px"]).any()
    assert (data["misses"] == 0).any() and (data["searching"] == 1).any()


def test_the_fit_beats_a_constant_and_zoom_alone_on_held_out_frames():
    _, metrics = fitted_detection()
    holdout = metrics["holdout"]
    for score in ("log_loss", "brier"):
        assert holdout["chosen"][score] < holdout["zoom alone"][score] < holdout["constant"][score]
    assert holdout["chosen"]["log_loss"] < 0.6 * holdout["zoom alone"]["log_loss"]
    assert metrics["n_train"] + metrics["n_holdout"] == sum(metrics["outcome_shares"])


def test_numpy_forward_is_the_networks_softmax_and_survives_a_save(tmp_path):
    rng = np.random.default_rng(0)
    network = DetectionNetwork(
        len(FEATURE_NAMES), rng.normal(0, 1, len(FEATURE_NAMES)), rng.uniform(0.5, 2, len(FEATURE_NAMES))
    ).eval()
    with torch.no_grad():
        for p in network.parameters():
            p.normal_(0.0, 0.5)
    model, _ = fitted_detection()
    fast = DetectionNumpy.from_torch(network, model.report)
    x = rng.normal(0.0, 2.0, (257, len(FEATURE_NAMES))).astype(np.float32)
    with torch.no_grad():
        want = torch.softmax(network(torch.from_numpy(x)), dim=1).numpy()
    p_vehicle, p_other = fast.outcome_probabilities(x)
    np.testing.assert_allclose(p_vehicle, want[:, TARGET], atol=2e-6)
    np.testing.assert_allclose(p_other, want[:, OTHER], atol=2e-6)
    fast.save(tmp_path / "detection.npz")
    again = DetectionNumpy.load(tmp_path / "detection.npz")
    np.testing.assert_array_equal(again.outcome_probabilities(x)[0], p_vehicle)
    np.testing.assert_array_equal(again.area_coef, fast.area_coef)


def test_the_report_model_reads_like_the_tracker():
    model, _ = fitted_detection()
    data = detection_data()
    on = data["label"] == 1
    # the reported area grows with the four-point area; the residual is a fraction of a decade; over all frames,
    # those whose blob the gate's edge cuts (left out of the fit: measured short) included, the bias is a few percent
    target = np.c_[data["target_pos_n"], data["target_pos_e"], np.zeros(len(on))][on]
    view = view_terms(target - data["camera_pos"][on], data["target_heading_rad"][on])
    known = np.isfinite(data["predicted_length_px"][on])
    shortfall = length_shortfall(
        data["predicted_length_px"][on], vehicle_length_px(CFG, data["zoom"][on], data["slant_range_m"][on])
    )
    predicted = model.area(data["area_px"][on], data["binning"][on], view, known, np.zeros(on.sum()), shortfall)
    ln_error = np.log(data["reported_area_px"][on]) - np.log(predicted)
    assert abs(ln_error.mean()) < 0.1 and ln_error.std() < 0.6
    assert np.corrcoef(np.log(predicted), np.log(data["reported_area_px"][on]))[0, 1] > 0.9
    # the dark blob (body and shadow) lies above the vehicle's ground point in the image: a centroid offset upwards
    assert model.centroid_offset_m[1] < -0.3 and abs(model.centroid_offset_m[0]) < 0.1
    # a track on something else at high zoom holds it (shrubs stay where they are); at low zoom rarely
    assert model.holds(np.array([400.0]))[0] > model.holds(np.array([12.0]))[0]


def _rates(model) -> tuple[dict[float, float], dict[float, float]]:
    """The world model's and the real tracker's detection rates per zoom on the same episodes."""
    rates = {
        r.zoom: r
        for r in compare_detection_rates(
            CFG, model, zooms=(10.0, 15.0, 20.0, 30.0, 50.0, 150.0), episodes=24, world_model_episodes=600
        )
    }
    return {z: r.world_model for z, r in rates.items()}, {z: r.tracker for z, r in rates.items()}


def test_world_model_detection_rate_against_zoom_follows_the_real_trackers():
    # The same episodes: the world model's draws, and the real tracker on their rendered frames. The fixture's model
    # is fitted on 3,000 frames; at 20x, where the rate climbs steepest, that many leave it up to 0.4 short (0.2 on
    # 12,000: the slow test below; the default training fits 20,000)
    wm, real = _rates(fitted_detection()[0])
    # both fall steeply below 20x and are near certain from 30x on
    for rate in (wm, real):
        assert rate[10.0] <= 0.15 and rate[15.0] < 0.6 and rate[10.0] < rate[20.0]
        assert min(rate[30.0], rate[50.0], rate[150.0]) >= 0.8, rate
    for zoom in wm:
        assert abs(wm[zoom] - real[zoom]) <= (0.4 if zoom == 20.0 else 0.25), (zoom, wm, real)


@pytest.mark.slow
def test_a_detection_model_fitted_on_more_frames_follows_the_real_tracker_at_every_zoom():
    from policy_export.detection_dataset import make_detection_dataset

    data = make_detection_dataset(12_000, CFG, np.random.default_rng(2024))
    model, _ = train_detection_model(data, CFG, DetectionTrainConfig(), seed=0)
    wm, real = _rates(model)
    for zoom in wm:
        assert abs(wm[zoom] - real[zoom]) <= 0.25, (zoom, wm, real)


def test_the_candidate_features_do_not_include_the_trackers_own_truth():
    # The model is the simulator's stand-in (it may use the geometry and the scene's ground); its inputs are what the
    # world model has: no rendered pixel, no true box of the renderer. Of the simulator it reads the ground's albedo
    # (the texture the scene is rendered with) and the vehicle's, and the sensor's binnings, nothing else.
    source = (REPO / "policy_export" / "detection.py").read_text()
    imported = {
        (node.module, alias.name)
        for node in ast.walk(ast.parse(source))
        if isinstance(node, ast.ImportFrom)
        for alias in node.names
    }
    from_simulator = {(m, name) for m, name in imported if m and m.startswith("sim_bridge")}
    assert from_simulator == {
        ("sim_bridge.render", "ground_albedo"),
        ("sim_bridge.render", "DEFAULT_RENDER"),
        ("sim_bridge.render", "BINNINGS"),
    }
    data = detection_data()
    columns, outcome = candidate_columns(data, CFG, ReportModel(fit_report(data, CFG)))
    assert set(FEATURE_NAMES) <= set(columns) and len(outcome) == len(columns["margin"])


@pytest.mark.parametrize("zoom", [12.0, 60.0])
def test_the_reported_vehicle_is_the_targets_image(zoom):
    # the report model's centroid and area, next to what the real tracker reported on frames of that zoom
    model, _ = fitted_detection()
    data = detection_data()
    on = (data["label"] == 1) & (np.abs(np.log(data["zoom"] / zoom)) < 0.3)
    px_per_m = geo.focal_px(data["zoom"][on], CAM) / data["slant_range_m"][on]
    centroid = model.centroid(
        np.c_[data["centroid_x_px"][on], data["centroid_y_px"][on]], px_per_m, np.zeros((on.sum(), 2))
    )
    error = np.hypot(centroid[:, 0] - data["reported_x_px"][on], centroid[:, 1] - data["reported_y_px"][on])
    assert np.median(error) < max(1.5, 0.3 * np.median(px_per_m) * CFG.target.length_m)


def test_a_track_that_expects_the_vehicle_short_measures_it_short():
    # the area regression's last term: ln(expected / true length) where the track expects less, else nothing
    shortfall = length_shortfall(np.array([40.0, 60.0, np.nan]), np.array([50.0, 50.0, 50.0]))
    np.testing.assert_allclose(shortfall, [math.log(0.8), 0.0, 0.0], rtol=1e-6)
    assert shortfall.dtype == np.float32


def test_a_frames_own_area_noise_is_drawn_per_binning_with_its_drops():
    report = dict(EXACT_REPORT, frame_sigma=[0.0, 0.1, 0.2, 0.3], frame_drop=[0.0, 0.0, 0.5, 1.0])
    model = ReportModel(report)
    binning = np.array([1.0, 2.0, 4.0, 4.0, 8.0], np.float32)
    normal = np.ones(5)
    uniform = np.array([[0.9, 0.0], [0.9, 0.0], [0.9, 0.0], [0.1, 1.0], [0.99, 0.5]])
    term = model.frame_term(binning, normal, uniform)
    # σ·1 at each binning; binning 4's second frame and binning 8's (drop share 1) drop, to ¼ and to ¼·√2 of the area
    np.testing.assert_allclose(
        term, [0.0, 0.1, 0.2, 0.2 + math.log(0.5), 0.3 + math.log(0.25 * math.sqrt(2.0))], rtol=1e-5, atol=1e-6
    )


def test_the_frame_noise_is_fitted_on_consecutive_frames_of_one_track():
    rng = np.random.default_rng(0)
    n = 4000
    ln_frame = rng.normal(0.0, 0.1, n)  # each frame's own residual, σ 0.1, at binning 8
    ln_frame[rng.random(n) < 0.01] += math.log(0.3)  # and 1 % of them measured at under half
    frames = {"episode_seed": np.repeat(np.arange(4), n // 4).astype(float), "label": np.ones(n),
              "binning": np.full(n, 8.0), "area_px": np.full(n, 400.0), "reported_area_px": 400.0 * np.exp(ln_frame),
              "zoom": np.full(n, 400.0), "slant_range_m": np.full(n, 1500.0), "predicted_length_px": np.full(n, np.nan),
              "target_pos_n": np.zeros(n), "target_pos_e": np.zeros(n), "camera_pos": np.tile([-1000.0, 0.0, -300.0], (n, 1)),
              "target_heading_rad": np.zeros(n)}  # fmt: skip
    noise = fit_frame_noise(frames, CFG, dict(EXACT_REPORT))
    assert noise["frame_sigma"][:3] == [0.0, 0.0, 0.0] and abs(noise["frame_sigma"][3] - 0.1) < 0.01
    assert 0.005 < noise["frame_drop"][3] < 0.015
