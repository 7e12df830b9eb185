"""The one greedy rollout (policy_export.rollout): what the policy is fed back every step, and episodes that end."""

from __future__ import annotations

import numpy as np
import pytest

from firmware_sim.controllers.onnx_policy import open_session
from kurl_msgs.config import load_config
from kurl_msgs.layout import LEVEL_OFFSET
from policy_export.rollout import GreedyPolicy, InfoRecorder, fly, onnx_step
from policy_export.world_model import WorldModel, evaluation_scenario
from tests.onnx_fixtures import build_gru_policy, reference_step

CFG = load_config()


def test_the_hidden_state_and_the_previous_action_are_fed_back(tmp_path):
    fixture = build_gru_policy(tmp_path / "policy.onnx", CFG, seed=4)
    policy_step = onnx_step(open_session(fixture.path))
    calls = []

    def step(obs: np.ndarray, prev: np.ndarray, h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        logits, h_out = policy_step(obs, prev, h)
        calls.append((obs.copy(), prev.copy(), h.copy(), logits, h_out))
        return logits, h_out

    env = WorldModel(3, CFG, evaluation_scenario("random", "none"), early_termination=False, seed=2)
    truth = InfoRecorder(("zoom", "visible"), 12, 3)
    actions = fly(env, GreedyPolicy(step, (1, fixture.hidden), 3), 12, truth)
    assert actions.shape == (11, 3, 4) and len(calls) == 11
    assert np.all(calls[0][1] == 0.0) and np.all(calls[0][2] == 0.0)  # a fresh start
    for t, (obs, prev, h, logits, h_out) in enumerate(calls):
        np.testing.assert_array_equal(actions[t], np.argmax(logits, axis=-1))
        want_logits, want_h = reference_step(fixture, obs, prev, h)  # the network itself, in numpy
        np.testing.assert_allclose(logits, want_logits, atol=1e-4)
        np.testing.assert_allclose(h_out, want_h, atol=1e-5)
        if t:
            np.testing.assert_array_equal(prev, actions[t - 1] - LEVEL_OFFSET)
            np.testing.assert_array_equal(h, calls[t - 1][4])
    assert truth.arrays["zoom"][0] == pytest.approx(np.full(3, CFG.camera.zoom_start))
    assert not np.array_equal(truth.arrays["zoom"][-1], truth.arrays["zoom"][0])  # the policy's actions flew


def test_episodes_that_end_start_afresh_and_are_refused_where_they_must_not_end(tmp_path):
    # every head pinned at +2: the camera slews away from the target and zooms in, so episodes terminate early
    runaway = np.zeros((4, 5))
    runaway[:, 4] = 6.0
    fixture = build_gru_policy(tmp_path / "runaway.onnx", CFG, weight_scale=0.05, logit_bias=runaway)
    session = open_session(fixture.path)

    def env() -> WorldModel:
        return WorldModel(2, CFG, evaluation_scenario("random", "none"), seed=5)

    with pytest.raises(RuntimeError, match="ended early"):
        fly(env(), GreedyPolicy(onnx_step(session), (1, fixture.hidden), 2), 200)
    policy = GreedyPolicy(onnx_step(session), (1, fixture.hidden), 2)
    ended = []

    def episodes_ended(done: np.ndarray) -> None:
        assert np.all(policy.prev[done] == 4 - LEVEL_OFFSET) and np.any(policy.h[:, done] != 0.0)
        policy.end_episodes(done)
        assert np.all(policy.prev[done] == 0.0) and np.all(policy.h[:, done] == 0.0)
        assert np.all(policy.prev[~done] == 4 - LEVEL_OFFSET)  # the others fly on
        ended.append(done.copy())

    actions = fly(env(), policy, 200, episodes_ended=episodes_ended)
    assert ended and actions.shape == (199, 2, 4) and np.all(actions == 4)
