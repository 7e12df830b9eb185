"""Policy layouts: what each observes, how its actions become setpoints, and how a model names its layout."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from kurl_msgs.config import load_config
from kurl_msgs.layout import (
    KALMAN_RESIDUAL,
    LAYOUTS,
    PAPER,
    PolicyInputs,
    action_setpoint,
    build_observation,
    contract_metadata,
    layout_of,
)
from kurl_msgs.wire import TrackerState

CFG = load_config()
CAM = CFG.camera


def inputs(prior: np.ndarray | None = None) -> PolicyInputs:
    gimbal = np.array([[-11.5, 30.0, 0.0, 200.0], [-12.0, 179.0, 0.0, 50.0]])
    return PolicyInputs(
        offset_px=np.array([[10.24, -7.68], [0.0, 0.0]]), area_px=np.array([786.432, 0.0]),
        reported=np.array([True, False]), gimbal=gimbal, tracker_state=np.array([1, 3]),
        frames_since_detection=np.array([0, 80]),
        prior_setpoint=prior if prior is not None else np.array([[-11.0, 30.5, 0.0, 220.0], [-12.0, -179.0, 0.0, 40.0]]),
        prior_tracking=np.array([True, False]),
    )  # fmt: skip


def test_the_paper_layout_is_the_papers_five_numbers_and_increments_from_the_measured_gimbal() -> None:
    obs = build_observation(PAPER, inputs(), CAM)
    np.testing.assert_allclose(obs[0], [0.01, -0.01, 0.5, 0.001, 1.0], rtol=1e-6)
    np.testing.assert_allclose(obs[1], [0.0, 0.0, 50.0 / 400.0, 0.0, 0.0])
    # +2 on yaw at 200x: α·2/z = 0.5°; +1 on zoom: β = 5x; the middle levels hold
    action = np.array([[2, 4, 2, 3]])
    setpoint = action_setpoint(PAPER, action, inputs().gimbal[:1], None, CFG)
    np.testing.assert_allclose(setpoint[0], [-11.5, 30.5, 0.0, 205.0])


def test_the_residual_layout_observes_the_kalman_setpoint_and_holds_it_at_its_middle_levels() -> None:
    x = inputs()
    obs = build_observation(KALMAN_RESIDUAL, x, CAM)
    assert obs.shape == (2, KALMAN_RESIDUAL.obs_dim) and obs.dtype == np.float32
    hfov_200 = 2 * math.degrees(math.atan(math.tan(math.radians(10.0)) * 50 / 200))  # 5.0°
    hfov_50 = 20.0
    np.testing.assert_allclose(obs[0, 5:], [1, 0, 0, 0.0, 0.5 / hfov_200, 0.5 / hfov_200, math.log(1.1), 1.0],
                               rtol=1e-5)  # fmt: skip
    # the second: searching, 80 frames since the target was last seen (clipped to 1), the prior's yaw across ±180
    np.testing.assert_allclose(obs[1, 5:], [0, 0, 1, 1.0, 0.0, 2.0 / hfov_50, math.log(0.8), 0.0], rtol=1e-5)
    hold = np.tile(KALMAN_RESIDUAL.hold_index, (2, 1))
    np.testing.assert_array_equal(
        action_setpoint(KALMAN_RESIDUAL, hold, x.gimbal, x.prior_setpoint, CFG), x.prior_setpoint
    )
    # the outermost levels: 0.04 of the view in pitch and yaw, and ln z ± 0.3
    far = np.array([[4, 0, 4]])
    setpoint = action_setpoint(KALMAN_RESIDUAL, far, x.gimbal[:1], x.prior_setpoint[:1], CFG)
    np.testing.assert_allclose(setpoint[0], [-11.0 + 0.04 * hfov_200, 30.5 - 0.04 * hfov_200, 0.0,
                                             220.0 * math.exp(0.3)], rtol=1e-9)  # fmt: skip


def test_the_tracking_residual_acts_only_while_the_tracker_tracks() -> None:
    from kurl_msgs.layout import KALMAN_RESIDUAL_TRACKING

    x = inputs()  # the first camera tracking, the second searching
    tracking = x.tracker_state == TrackerState.TRACKING
    assert tracking.tolist() == [True, False]
    far = np.array([[4, 0, 4], [4, 0, 4]])
    got = action_setpoint(KALMAN_RESIDUAL_TRACKING, far, x.gimbal, x.prior_setpoint, CFG, tracking)
    ungated = action_setpoint(KALMAN_RESIDUAL, far, x.gimbal, x.prior_setpoint, CFG)
    np.testing.assert_array_equal(got[0], ungated[0])
    np.testing.assert_array_equal(got[1], x.prior_setpoint[1])  # searching: the Kalman-PID's own search
    with pytest.raises(ValueError, match="needs the tracker's state"):
        action_setpoint(KALMAN_RESIDUAL_TRACKING, far, x.gimbal, x.prior_setpoint, CFG)


def test_a_model_names_its_layout_and_an_unknown_one_is_refused() -> None:
    for layout in LAYOUTS.values():
        meta = contract_metadata(CFG, layout)
        assert layout_of(meta) is layout
        assert json.loads(meta["action_levels"]) == [list(row) for row in layout.levels]
        assert meta["obs_names"].split(",") == list(layout.obs_names)
    with pytest.raises(KeyError, match="not one this controller knows"):
        layout_of({"policy_layout": "kurl-paper-v0"})
    with pytest.raises(KeyError):
        layout_of({})
