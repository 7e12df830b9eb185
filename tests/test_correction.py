"""The correction model: plant samples, the residual over the interior function, the numpy forward."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from kurl_msgs.config import load_config
from kurl_msgs.layout import ACTION_HEADS, apply_action
from policy_export.correction import (
    AXES,
    CorrectionModel,
    CorrectionNumpy,
    CorrectionTrainConfig,
    apply_residual,
    collect_gimbal_samples,
    correction_inputs,
    residual,
    train_correction,
)
from sim_bridge.gimbal import GimbalPlant

CFG = load_config()


@pytest.fixture(scope="module")
def samples() -> dict[str, np.ndarray]:
    return collect_gimbal_samples(4000, CFG, np.random.default_rng(0))


@pytest.fixture(scope="module")
def trained(samples) -> tuple[CorrectionModel, dict]:
    return train_correction(samples, CorrectionTrainConfig(epochs=30), seed=1, config=CFG)


def test_samples_are_the_plants_response_to_the_controllers_setpoint(samples) -> None:
    state, action, next_state = samples["state"], samples["action"], samples["next_state"]
    assert state.shape == next_state.shape == (4000, 4) and action.shape == (4000, ACTION_HEADS)
    assert action.min() == 0 and action.max() == 4
    # replay a few through a fresh plant: setpoint = measured state + increment, one control period
    plant = GimbalPlant(10, CFG.gimbal, CFG.camera)
    plant.reset(state[:10])
    replay = plant.step(apply_action(state[:10], action[:10], CFG), CFG.time.control_period_s, CFG.time.substeps)
    np.testing.assert_allclose(replay, next_state[:10], atol=1e-9)
    # the trajectories cover the working range, limits included
    assert state[:, 3].min() < 12 and state[:, 3].max() > 380
    assert np.ptp(state[:, 0]) > 60


def test_next_state_depends_on_state_and_action_only() -> None:
    """The premise of the residual: a setpoint relative to the measured state leaves no hidden plant state."""
    state = np.array([[-20.0, 45.0, 3.0, 120.0]])
    action = np.array([[4, 0, 2, 4]])
    a = GimbalPlant(1, CFG.gimbal, CFG.camera)
    b = GimbalPlant(1, CFG.gimbal, CFG.camera)
    a.reset(state)
    b.reset(np.array([[-60.0, -100.0, -10.0, 20.0]]))
    for _ in range(60):  # b gets to the same state through a different history (slewing, then settling)
        b.step(state, CFG.time.control_period_s, CFG.time.substeps)
    np.testing.assert_allclose(b.state, state, atol=1e-9)
    nxt = [p.step(apply_action(p.state, action, CFG), CFG.time.control_period_s, CFG.time.substeps) for p in (a, b)]
    np.testing.assert_allclose(nxt[0], nxt[1], atol=1e-6)


def test_residual_round_trip(samples) -> None:
    interior = apply_action(samples["state"], samples["action"], CFG)
    r = residual(samples["next_state"], interior)
    np.testing.assert_allclose(apply_residual(interior, r, CFG), samples["next_state"], atol=1e-9)
    assert np.abs(r[:, 1]).max() < 180.0  # yaw residuals wrapped, not ±360


def test_correction_beats_the_interior_function_on_every_axis(trained) -> None:
    _, metrics = trained
    interior, corrected = metrics["holdout_mae_interior"], metrics["holdout_mae_corrected"]
    assert set(interior) == set(corrected) == set(AXES)
    for axis in AXES:
        assert corrected[axis] < 0.5 * interior[axis], (axis, interior[axis], corrected[axis])
    assert interior["zoom"] > 0.5  # the interior function's zoom steps are far from what the lens does


def test_correction_generalises_to_fresh_trajectories(trained) -> None:
    model, _ = trained
    fresh = collect_gimbal_samples(2000, CFG, np.random.default_rng(99), stickiness=0.3)
    correction = CorrectionNumpy.from_torch(model)
    interior = apply_action(fresh["state"], fresh["action"], CFG)
    err_interior = np.abs(interior - fresh["next_state"]).mean(axis=0)
    err_corrected = np.abs(correction(fresh["state"], fresh["action"]) - fresh["next_state"]).mean(axis=0)
    assert np.all(err_corrected < err_interior)


def test_numpy_forward_equals_torch(trained, samples) -> None:
    model, _ = trained
    state, action = samples["state"][:1000], samples["action"][:1000]
    with torch.no_grad():
        expected = model(torch.from_numpy(correction_inputs(state, action, CFG))).double().numpy()
    correction = CorrectionNumpy.from_torch(model)
    np.testing.assert_allclose(correction.residual(state, action), expected, atol=1e-5, rtol=0)
    nxt = correction(state, action)
    reference = apply_residual(apply_action(state, action, CFG), expected, CFG)
    np.testing.assert_allclose(nxt[:, :3], reference[:, :3], atol=1e-5)
    np.testing.assert_allclose(nxt[:, 3], reference[:, 3], rtol=1e-6)
    assert nxt.shape == (1000, 4) and nxt.flags.c_contiguous


def test_output_stays_within_the_gimbal_limits(trained) -> None:
    correction = CorrectionNumpy.from_torch(trained[0])
    g, cam = CFG.gimbal, CFG.camera
    state = np.array(
        [
            [g.pitch_limits_deg[0], 179.9, g.roll_limits_deg[1], cam.zoom_max],
            [g.pitch_limits_deg[1], -179.9, g.roll_limits_deg[0], cam.zoom_min],
        ]
    )
    action = np.array([[0, 4, 4, 4], [4, 0, 0, 0]])  # every axis pushed past its limit
    nxt = correction(state, action)
    assert np.all(nxt[:, 0] >= g.pitch_limits_deg[0]) and np.all(nxt[:, 0] <= g.pitch_limits_deg[1])
    assert np.all(nxt[:, 2] >= g.roll_limits_deg[0]) and np.all(nxt[:, 2] <= g.roll_limits_deg[1])
    assert np.all((nxt[:, 1] >= -180.0) & (nxt[:, 1] < 180.0))
    assert np.all((nxt[:, 3] >= cam.zoom_min) & (nxt[:, 3] <= cam.zoom_max))


def test_save_and_load_round_trip(tmp_path, trained, samples) -> None:
    model, _ = trained
    correction = CorrectionNumpy.from_torch(model)
    correction.save(tmp_path / "correction.npz")
    loaded = CorrectionNumpy.load(tmp_path / "correction.npz")
    assert loaded.cfg.action == CFG.action and loaded.cfg.gimbal == CFG.gimbal
    state, action = samples["state"][:200], samples["action"][:200]
    np.testing.assert_array_equal(loaded(state, action), correction(state, action))
    torch.save(model.state_dict(), tmp_path / "correction.pt")
    restored = CorrectionModel(model.net[0].in_features, hidden=model.net[0].out_features)
    restored.load_state_dict(torch.load(tmp_path / "correction.pt"))
    assert restored.kurl_config().action == CFG.action
    np.testing.assert_array_equal(CorrectionNumpy.from_torch(restored)(state, action), correction(state, action))


def test_a_different_action_scale_travels_with_the_model() -> None:
    cfg = CFG.with_overrides(action={"alpha": 30.0, "beta": 3.0})
    data = collect_gimbal_samples(600, cfg, np.random.default_rng(2))
    model, _ = train_correction(data, CorrectionTrainConfig(epochs=2), seed=0, config=cfg)
    correction = CorrectionNumpy.from_torch(model)
    assert correction.cfg.action.alpha == 30.0
    state, action = data["state"][:50], data["action"][:50]
    interior = apply_action(state, action, cfg)
    r = correction.residual(state, action)
    np.testing.assert_allclose(correction(state, action), apply_residual(interior, r, cfg), atol=1e-5, rtol=1e-6)
