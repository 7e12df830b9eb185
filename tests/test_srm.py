"""The state recognition model: features, architecture, training on recognizer labels, the fast numpy forward."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from kurl_msgs.config import load_config
from policy_export.datasets import make_srm_dataset, sample_views
from policy_export.srm import (
    OBJECT_CODE,
    STATE_CODE,
    SrmNumpy,
    SrmTrainConfig,
    StateRecognitionModel,
    srm_features,
    train_srm,
)

CFG = load_config()


@pytest.fixture(scope="module")
def dataset() -> dict[str, np.ndarray]:
    return make_srm_dataset(1500, CFG, np.random.default_rng(11))


@pytest.fixture(scope="module")
def trained(dataset) -> tuple[StateRecognitionModel, dict]:
    return train_srm(dataset["features"], dataset["labels"], SrmTrainConfig(epochs=40), seed=3)


def random_features(n: int, rng: np.random.Generator) -> np.ndarray:
    uav = np.c_[rng.uniform(-2000, 2000, n), rng.uniform(-2000, 2000, n), -rng.uniform(250, 350, n)]
    zoom = np.exp(rng.uniform(math.log(10), math.log(400), n))
    return srm_features(uav, np.zeros((n, 3)), rng.uniform(-40, 5, n), zoom, rng.random(n) < 0.7)


def test_features_are_distance_azimuth_pitch_zoom_flag() -> None:
    uav = np.array([[1000.0, 0.0, -300.0], [0.0, -500.0, -300.0]])
    f = srm_features(uav, np.zeros((2, 3)), np.array([-11.0, -30.0]), np.array([50.0, 400.0]), np.array([True, False]))
    assert f.dtype == np.float32 and f.shape == (2, 5)
    np.testing.assert_allclose(f[:, 0], [math.hypot(1000, 300), math.hypot(500, 300)], rtol=1e-6)
    np.testing.assert_allclose(f[:, 1], [180.0, 90.0])  # the vehicle is south, then east of the UAV
    np.testing.assert_allclose(f[:, 2:], [[-11.0, 50.0, 1.0], [-30.0, 400.0, 0.0]])


def test_architecture_is_the_papers() -> None:
    model = StateRecognitionModel()
    state = [m for m in model.state_encoder if isinstance(m, torch.nn.Linear)]
    predictor = [m for m in model.predictor if isinstance(m, torch.nn.Linear)]
    assert len(state) == 3 and state[-1].out_features == STATE_CODE == 32
    assert model.object_encoder.in_features == 1 and model.object_encoder.out_features == OBJECT_CODE == 16
    assert len(predictor) == 3 and predictor[0].in_features == 48 and predictor[-1].out_features == 1
    p = model(torch.from_numpy(random_features(64, np.random.default_rng(0))))
    assert p.shape == (64,) and bool(((p > 0) & (p < 1)).all())


def test_numpy_forward_equals_torch() -> None:
    torch.manual_seed(1)
    model = StateRecognitionModel(np.array([7.3, 10.0, -12.0, 4.0]), np.array([0.3, 100.0, 6.0, 1.1])).eval()
    for layer in model.modules():  # weights large enough that every ReLU bends somewhere
        if isinstance(layer, torch.nn.Linear):
            torch.nn.init.normal_(layer.weight, std=0.4)
            torch.nn.init.normal_(layer.bias, std=0.3)
    features = random_features(5000, np.random.default_rng(2))
    features[:7, 4] = [0.0, 0.25, 0.5, 1.0, 0.0, 1.0, 0.75]  # the fold is exact for any flag value
    with torch.no_grad():
        expected = model(torch.from_numpy(features)).numpy()
    got = SrmNumpy.from_torch(model)(features)
    assert got.dtype == np.float32 and got.shape == (5000,)
    assert expected.std() > 0.05  # not a saturated network
    np.testing.assert_allclose(got, expected, atol=1e-5, rtol=0)


def test_save_and_load_round_trip(tmp_path, trained) -> None:
    model, _ = trained
    features = random_features(300, np.random.default_rng(4))
    srm = SrmNumpy.from_torch(model)
    srm.save(tmp_path / "srm.npz")
    np.testing.assert_array_equal(SrmNumpy.load(tmp_path / "srm.npz")(features), srm(features))
    torch.save(model.state_dict(), tmp_path / "srm.pt")
    restored = StateRecognitionModel()
    restored.load_state_dict(torch.load(tmp_path / "srm.pt"))
    with torch.no_grad():
        assert torch.equal(restored(torch.from_numpy(features)), model(torch.from_numpy(features)))


def test_dataset_labels_come_from_the_recognizer(dataset) -> None:
    labels, visible, zoom = dataset["labels"], dataset["visible"], dataset["zoom"]
    assert dataset["features"].shape == (1500, 5) and labels.shape == (1500,)
    assert 0.6 < visible.mean() < 0.95  # both flags
    assert np.all(labels[~visible] == 0.0) and np.all((labels >= 0) & (labels <= 1))
    assert labels[visible & (zoom < 30)].mean() < 0.1 < 0.8 < labels[visible & (zoom > 250)].mean()
    slant = dataset["slant_range_m"]
    assert slant.min() >= 1000 and slant.max() <= 2200


def test_dataset_views_are_reproducible() -> None:
    a, sa = sample_views(20, CFG, np.random.default_rng(5))
    b, sb = sample_views(20, CFG, np.random.default_rng(5))
    assert all(np.array_equal(x.cam_to_world, y.cam_to_world) and x.zoom == y.zoom for x, y in zip(a, b))
    assert np.array_equal(sa["visible"], sb["visible"])


def test_srm_learns_the_recognizer_and_beats_a_constant(trained) -> None:
    model, metrics = trained
    assert metrics["holdout_mae"] < 0.4 * metrics["constant_mae"]
    assert metrics["holdout_mae_not_visible"] < 0.05
    assert metrics["train_mae_history"][-1] < metrics["train_mae_history"][0]
    # what it learnt has the recognizer's physics: zoom in → p up; farther → p down; not in the image → ~0
    zooms = np.array([15.0, 50.0, 120.0, 400.0])
    uav = np.tile([1470.0, 0.0, -300.0], (4, 1))
    p = SrmNumpy.from_torch(model)(srm_features(uav, np.zeros((4, 3)), np.full(4, -11.5), zooms, np.ones(4)))
    assert p[0] < p[1] < p[2] < p[3] and p[3] - p[0] > 0.5
    far = SrmNumpy.from_torch(model)(
        srm_features(
            np.array([[2150.0, 0.0, -300.0]]), np.zeros((1, 3)), np.array([-8.0]), np.array([120.0]), np.ones(1)
        )
    )
    assert far[0] < p[2]
    hidden = SrmNumpy.from_torch(model)(srm_features(uav, np.zeros((4, 3)), np.full(4, -11.5), zooms, np.zeros(4)))
    assert np.all(hidden < 0.05)


def test_training_is_seeded() -> None:
    rng = np.random.default_rng(0)
    features = random_features(600, rng)
    labels = (features[:, 4] * np.clip(features[:, 3] / 400.0, 0, 1)).astype(np.float32)
    cfg = SrmTrainConfig(epochs=3)
    a, ma = train_srm(features, labels, cfg, seed=9)
    b, mb = train_srm(features, labels, cfg, seed=9)
    assert ma["holdout_mae"] == mb["holdout_mae"]
    assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))
    with pytest.raises(ValueError):
        train_srm(features[:, :4], labels, cfg)


@pytest.mark.slow
def test_full_size_dataset() -> None:
    """The training chain's 24,000 samples (its speed is a `just bench` row, not an assertion here)."""
    data = make_srm_dataset(24_000, CFG, np.random.default_rng(0))
    features, labels = data["features"], data["labels"]
    assert features.shape == (24_000, 5) and labels.shape == (24_000,)
    assert np.isfinite(features).all() and ((labels >= 0) & (labels <= 1)).all()
    seen = features[:, 4] > 0.5
    assert 0 < seen.mean() < 1 and labels[~seen].max() == 0.0 and labels[seen].max() > 0.9
