"""The onboard decision's scalar path is the batched one, bit for bit.

The layouts' batched functions (kurl_msgs.layout: build_observation, action_setpoint; kurl_msgs.geometry.hfov_deg) are
the one definition training uses. The onboard controller runs their twins on Python floats (`*_of_one`): the same
operations in the same order, numpy's own arctan, log and exp on 0-d values. Every comparison here is exact, on the
bit patterns (so -0.0 and 0.0 differ too), against the batched functions on the whole batch (the training side's call)
and on batches of one (what the controller called before it had the twins).
"""

from __future__ import annotations

import itertools
import tempfile
from pathlib import Path

import numpy as np
import pytest

from firmware_sim.controllers import KalmanController, OnnxPolicyController
from firmware_sim.controllers.onnx_policy import open_session
from kurl_msgs import geometry as geo
from kurl_msgs.config import KurlConfig, load_config
from kurl_msgs.layout import (
    KALMAN_RESIDUAL,
    LAYOUTS,
    ONNX_INPUT_HIDDEN,
    ONNX_INPUT_OBS,
    ONNX_INPUT_PREV_ACTION,
    ONNX_OUTPUT_HIDDEN,
    ONNX_OUTPUT_LOGITS,
    PAPER,
    PolicyInputs,
    PolicyInputsOfOne,
    PolicyLayout,
    action_setpoint,
    action_setpoint_of_one,
    build_observation,
    build_observation_of_one,
)
from kurl_msgs.paths import DEFAULT_POLICIES
from kurl_msgs.wire import CameraState, TrackerState, UavState
from tests.onnx_fixtures import build_gru_policy

CFG = load_config()
CAM = CFG.camera
N = 4000
EDGE_ROWS = 300  # random_inputs puts its edge cases first, in fewer rows than this


def bits(a: np.ndarray) -> np.ndarray:
    """The bit patterns of a float array (exact comparison, signed zeros included)."""
    a = np.ascontiguousarray(a)
    return a.view(np.uint32 if a.dtype == np.float32 else np.uint64)


def assert_bitwise_equal(got: np.ndarray, want: np.ndarray) -> None:
    assert got.dtype == want.dtype and got.shape == want.shape
    differ = np.flatnonzero((bits(got) != bits(want)).reshape(got.shape[0], -1).any(axis=1))
    assert differ.size == 0, f"{differ.size} rows differ, first {differ[0]}: {got[differ[0]]} vs {want[differ[0]]}"


def edge_values(*centres: float) -> list[float]:
    """The values and their neighbouring floats."""
    return [v for c in centres for v in (np.nextafter(c, -np.inf), c, np.nextafter(c, np.inf))]


def random_inputs(rng: np.random.Generator, n: int) -> PolicyInputs:
    """Camera states and Kalman-PID setpoints over the wire's ranges, and a head of edge cases: yaw across ±180 (the
    prior's and the measured one on either side, differences of exactly ±180), zoom at its limits, every tracker state,
    frames since detection around the clip, no detection (with stale pixels), signed zeros."""
    zoom_limits = edge_values(CAM.zoom_min, CAM.zoom_max)
    yaws = [*edge_values(-180.0, 180.0, 0.0), -360.0, 360.0, -179.99, 179.99, -0.0]
    offset = np.column_stack([rng.uniform(-600, 600, n), rng.uniform(-450, 450, n)])
    gimbal = np.column_stack([rng.uniform(-100, 40, n), rng.uniform(-360, 360, n), rng.uniform(-30, 30, n),
                              rng.uniform(CAM.zoom_min, CAM.zoom_max, n)])  # fmt: skip
    prior = np.column_stack([gimbal[:, 0] + rng.normal(0, 2, n), rng.uniform(-180, 180, n), np.zeros(n),
                             gimbal[:, 3] * np.exp(rng.normal(0, 0.2, n))])  # fmt: skip
    area = rng.uniform(0, 2e4, n)
    reported = rng.random(n) < 0.7
    state = rng.integers(0, len(TrackerState), n)
    frames = rng.integers(0, 120, n)
    tracking = rng.random(n) < 0.8
    k = 0
    for yaw, prior_yaw in itertools.product(yaws, yaws):  # the yaw wrap, every pair
        gimbal[k, 1], prior[k, 1] = yaw, prior_yaw
        k += 1
    for zoom, prior_zoom in itertools.product(zoom_limits, zoom_limits):  # the zoom at its limits, both
        gimbal[k, 3], prior[k, 3] = zoom, prior_zoom
        k += 1
    for value, count in itertools.product(TrackerState, (0, 1, 49, 50, 51, 10**6)):
        state[k], frames[k], reported[k] = value, count, value == TrackerState.TRACKING
        k += 1
    offset[k : k + 4] = [[-0.0, 0.0], [0.0, -0.0], [-0.0, -0.0], [3.0, -2.0]]
    area[k : k + 4], reported[k : k + 4] = 0.0, True
    prior[k : k + 4, :2] = gimbal[k : k + 4, :2]  # a zero residual on both angles
    k += 4
    reported[k : k + 8], tracking[k : k + 8] = False, [False, True] * 4  # no detection, stale pixels and area
    assert k + 8 <= EDGE_ROWS
    return PolicyInputs(offset, area, reported, gimbal, state, frames, prior, tracking)


def rows(inputs: PolicyInputs, index: slice | np.ndarray) -> PolicyInputs:
    return PolicyInputs(*(None if a is None else a[index] for a in vars(inputs).values()))


def of_one(inputs: PolicyInputs, i: int) -> PolicyInputsOfOne:
    """Row i as the onboard controller passes it: Python floats, ints and bools."""
    x = inputs
    return PolicyInputsOfOne(float(x.offset_px[i, 0]), float(x.offset_px[i, 1]), float(x.area_px[i]),
                             bool(x.reported[i]), tuple(x.gimbal[i].tolist()), int(x.tracker_state[i]),
                             int(x.frames_since_detection[i]), tuple(x.prior_setpoint[i].tolist()),
                             bool(x.prior_tracking[i]))  # fmt: skip


def test_hfov_of_one_is_hfov_deg() -> None:
    rng = np.random.default_rng(1)
    zoom = np.concatenate([rng.uniform(CAM.zoom_min, CAM.zoom_max, N), rng.uniform(1.0, 1000.0, N),
                           edge_values(CAM.zoom_min, CAM.zoom_max, CAM.zoom_ref, CAM.search_zoom)])  # fmt: skip
    got = np.array([geo.hfov_deg_of_one(z, CAM) for z in zoom.tolist()])
    assert_bitwise_equal(got, geo.hfov_deg(zoom, CAM))
    assert_bitwise_equal(got, np.concatenate([geo.hfov_deg(zoom[i : i + 1], CAM) for i in range(zoom.size)]))


@pytest.mark.parametrize("layout", LAYOUTS.values(), ids=lambda layout: layout.name)
def test_observation_of_one_is_build_observation(layout: PolicyLayout) -> None:
    x = random_inputs(np.random.default_rng(2), N)
    got = np.array([build_observation_of_one(layout, of_one(x, i), CAM) for i in range(N)], dtype=np.float32)
    assert_bitwise_equal(got, build_observation(layout, x, CAM))
    one = [build_observation(layout, rows(x, slice(i, i + 1)), CAM) for i in range(N)]
    assert_bitwise_equal(got, np.concatenate(one))
    # a batch whose yaw differences all lie within ±360 takes wrap_deg's other path (a floor, not %)
    within = (np.abs(x.gimbal[:, 1]) <= 180.0) & (np.abs(x.prior_setpoint[:, 1]) <= 180.0)
    assert_bitwise_equal(got[within], build_observation(layout, rows(x, within), CAM))


@pytest.mark.parametrize("layout", LAYOUTS.values(), ids=lambda layout: layout.name)
def test_setpoint_of_one_is_action_setpoint(layout: PolicyLayout) -> None:
    # every action (5^heads), each on several states, the edge cases among them
    x = random_inputs(np.random.default_rng(3), N)
    actions = np.array(list(itertools.product(range(layout.n_levels), repeat=layout.heads)))
    count = actions.shape[0]
    pick = np.random.default_rng(4).integers(0, N, (count, 2 if layout is PAPER else 16))
    for j in range(2):  # the edge cases, each with some actions
        pick[:, j] = (np.arange(count) + j * count) % EDGE_ROWS
    idx = np.repeat(np.arange(count), pick.shape[1])
    states, action = pick.ravel(), actions[idx]
    gimbal, prior = x.gimbal[states], x.prior_setpoint[states]
    tracking = x.tracker_state[states] == TrackerState.TRACKING
    got = np.array([action_setpoint_of_one(layout, tuple(a.tolist()), tuple(g.tolist()), tuple(p.tolist()), CFG,
                                           bool(t)) for a, g, p, t in zip(action, gimbal, prior, tracking)])  # fmt: skip
    assert_bitwise_equal(got, action_setpoint(layout, action, gimbal, prior, CFG, tracking))
    one = [action_setpoint(layout, action[i : i + 1], gimbal[i : i + 1], prior[i : i + 1], CFG, tracking[i : i + 1])
           for i in range(400)]  # fmt: skip
    assert_bitwise_equal(got[:400], np.concatenate(one))
    if layout.residual_while == "tracking":  # off TRACKING every action is the prior's command
        assert tracking.any() and not tracking.all()
        np.testing.assert_array_equal(got[~tracking], prior[~tracking])  # (a prior's -0.0 + 0.0 is +0.0)


# -- the controller on recorded camera states ---------------------------------------------------------------------


@pytest.fixture(scope="module")
def recorded() -> list[tuple[CameraState, UavState | None]]:
    return record_states()


def record_states() -> list[tuple[CameraState, UavState | None]]:
    """Full-simulator states (JSBSim, the camera and its tracker) of two episodes flown by the Kalman-PID, each with a
    signal loss (the tracker coasts, then searches) and a gap in the UAV states (its image-space mode)."""
    from sim_bridge.simulator import Simulator

    cfg = CFG.with_overrides(loss={"start_step": 60, "steps": 25})
    states = []
    with tempfile.TemporaryDirectory() as tmp:
        sim = Simulator(cfg, output_dir=tmp)
        for episode, seed in enumerate((3, 8)):
            sim.reset(seed=seed, episode=episode)
            kalman = KalmanController(cfg)
            for k in range(130):
                # as the onboard controller gets them: through the wire's float32 fields
                camera, uav = CameraState.decode(sim.camera_state().encode()), UavState.decode(sim.uav_state().encode())
                uav = None if 30 <= k < 45 else uav
                if k == 0:
                    kalman.reset(camera, uav)
                states.append((camera, uav))
                sim.step(kalman.step(camera, uav).setpoint)
    trackers = {c.tracker_state for c, _ in states}
    assert {TrackerState.TRACKING, TrackerState.COASTING, TrackerState.SEARCHING} <= trackers
    return states


def reference_decisions(path: Path, layout: PolicyLayout, states: list, cfg: KurlConfig) -> list[dict]:
    """The policy step as the controller took it before its scalar path: the batched layout functions on batches of
    one, a plain session.run with fresh feeds, np.argmax."""
    session = open_session(path)
    kalman = KalmanController(cfg)
    hidden = next(i.shape for i in session.get_inputs() if i.name == ONNX_INPUT_HIDDEN)
    out = []
    for camera, uav in states:
        c = camera
        if c.episode_start:
            kalman.reset(c, uav)
            h = np.zeros((hidden[0], 1, hidden[2]), dtype=np.float32)
            prev = np.zeros((1, layout.heads), dtype=np.float32)
            frames = 0
        kalman.observe(c, uav)
        frames = 0 if c.target_valid else frames + 1
        prior = kalman.command(c, uav).setpoint[None] if layout.prior == "kalman" else None
        inputs = PolicyInputs(c.target_offset_px[None], np.array([c.target_area_px]), np.array([c.target_valid]),
                              c.gimbal[None], np.array([c.tracker_state]), np.array([frames]), prior,
                              np.array([kalman.mode != "none"]))  # fmt: skip
        obs = build_observation(layout, inputs, cfg.camera)
        logits, h = session.run([ONNX_OUTPUT_LOGITS, ONNX_OUTPUT_HIDDEN],
                                {ONNX_INPUT_OBS: obs, ONNX_INPUT_PREV_ACTION: prev, ONNX_INPUT_HIDDEN: h})  # fmt: skip
        action = logits[0].argmax(axis=1)
        prev = (action - layout.hold_index)[None].astype(np.float32)
        setpoint = action_setpoint(
            layout, action[None], c.gimbal[None], prior, cfg, np.array([c.tracker_state == TrackerState.TRACKING])
        )[0]
        out.append({"obs": obs, "logits": logits[0], "h": h, "action": action, "setpoint": setpoint})
    return out


POLICIES = {
    "kurl_plus": ("kurl_plus", KALMAN_RESIDUAL),  # the trained one (its residuals are mostly zero)
    "kurl": ("kurl", PAPER),
    **{layout.name: (None, layout) for layout in LAYOUTS.values()},  # fixtures: random weights, every level taken
}


@pytest.mark.parametrize("policy", POLICIES, ids=str)
def test_the_controller_decides_as_the_batched_functions(recorded: list, policy: str, tmp_path: Path) -> None:
    name, layout = POLICIES[policy]
    if name is None:
        path = build_gru_policy(tmp_path / "policy.onnx", CFG, layout=layout, seed=2, weight_scale=5.0).path
    else:
        path = DEFAULT_POLICIES[name]
        if not path.exists():
            pytest.skip(f"{path} is not there")
    want = reference_decisions(path, layout, recorded, CFG)
    controller = OnnxPolicyController(CFG, path)
    assert controller.layout is layout
    fed = []
    run = controller._run
    controller._run = lambda observation: fed.append(observation) or run(observation)
    for (camera, uav), ref in zip(recorded, want):
        if camera.episode_start:
            controller.reset(camera, uav)
        decision = controller.step(camera, uav)
        assert not controller.fallback_active
        assert_bitwise_equal(np.array([fed[-1]], dtype=np.float32), ref["obs"])
        assert_bitwise_equal(controller.last_logits, ref["logits"])
        assert_bitwise_equal(controller._hidden(controller._state_row), ref["h"])
        assert controller.last_action.tolist() == ref["action"].tolist()
        assert_bitwise_equal(decision.setpoint[None], ref["setpoint"][None])
    if name is None:  # every head of the fixtures leaves its middle level: the residuals and steps are exercised
        actions = np.array([ref["action"] for ref in want])
        assert (actions != layout.hold_index).any(axis=0).all()
