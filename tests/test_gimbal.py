"""The gimbal plant (lag, slew-rate limits, angle limits, yaw wrap, log zoom) and the camera vibration."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from kurl_msgs.config import load_config
from sim_bridge.gimbal import PITCH, ROLL, YAW, ZOOM, CameraVibration, GimbalPlant, servo_ticks

CFG = load_config()
G, CAM = CFG.gimbal, CFG.camera
DT, SUBSTEPS = CFG.time.control_period_s, CFG.time.substeps  # 0.1 s, 12 ticks: the physics rate
START = np.array([-11.0, 30.0, 0.0, 50.0])


def plant(n: int = 1, state: np.ndarray = START, **kw: object) -> GimbalPlant:
    p = GimbalPlant(n, G, CAM, **kw)
    p.reset(np.tile(state, (n, 1)))
    return p


def reference_ticks(error: np.ndarray, decay: np.ndarray, max_step: np.ndarray, ticks: int):
    """The servo tick by tick, as the module docstring defines it."""
    e = error.copy()
    move = np.zeros_like(e)
    for _ in range(ticks):
        move = np.clip((1.0 - decay) * e, -max_step, max_step)
        e = e - move
    return e, move


def test_closed_form_equals_tick_by_tick_loop() -> None:
    rng = np.random.default_rng(1)
    error = rng.normal(size=(2000, 4)) * np.array([40.0, 200.0, 30.0, 1.5])
    error[:10] = 0.0
    tau = np.array(G.time_constant_s)
    for ticks, tick in ((1, 1 / 120), (12, 1 / 120), (12, 1 / 30), (50, 1 / 500)):
        decay = np.exp(-tick / tau)
        max_step = np.array([60.0, 90.0, 60.0, 3.0]) * tick
        got_e, got_move = servo_ticks(error, decay, max_step, ticks)
        want_e, want_move = reference_ticks(error, decay, max_step, ticks)
        np.testing.assert_allclose(got_e, want_e, rtol=0, atol=1e-10)
        np.testing.assert_allclose(got_move, want_move, rtol=0, atol=1e-12)


def test_small_step_is_a_first_order_lag() -> None:
    p = plant()
    setpoint = START + np.array([0.5, 0.0, 0.0, 0.0])  # 0.5°: far below the slew limit's reach
    first = p.step(setpoint[None], DT, SUBSTEPS)[0, PITCH]
    expected = START[PITCH] + 0.5 * (1.0 - math.exp(-DT / G.time_constant_s[PITCH]))
    assert first == pytest.approx(expected, abs=1e-12)
    assert first < setpoint[PITCH]  # it lags: not there after one control period
    for _ in range(10):
        p.step(setpoint[None], DT, SUBSTEPS)
    assert p.state[0, PITCH] == pytest.approx(setpoint[PITCH], abs=1e-6)
    np.testing.assert_allclose(p.state[0, [YAW, ROLL, ZOOM]], START[[YAW, ROLL, ZOOM]])


@pytest.mark.parametrize(
    ("axis", "limit", "delta"), [(PITCH, G.rate_limit_deg_s[0], -60.0), (YAW, G.rate_limit_deg_s[1], 60.0)]
)
def test_large_step_slews_at_the_rate_limit(axis: int, limit: float, delta: float) -> None:
    p = plant()
    setpoint = START.copy()
    setpoint[axis] += delta
    history = [START[axis]]
    for _ in range(20):
        history.append(p.step(setpoint[None], DT, SUBSTEPS)[0, axis])
    moves = np.abs(np.diff(history))
    assert moves[0] == pytest.approx(limit * DT, rel=1e-12)  # slewing the whole first period
    assert abs(p.rate[0, axis]) <= limit + 1e-9
    assert np.all(moves <= limit * DT + 1e-9)  # never faster
    assert np.all(np.sign(np.diff(history)) * np.sign(delta) >= 0.0)  # never overshoots
    assert history[-1] == pytest.approx(setpoint[axis], abs=1e-3)


def test_rate_is_the_last_tick_rate() -> None:
    p = plant(state=np.array([-11.0, 30.0, 0.0, 50.0]))
    before = p.state.copy()
    # one tick per call: the reported rate is exactly the state's change over the tick
    after = p.step((START + np.array([2.0, -3.0, 1.0, 20.0]))[None], 1 / 120, 1)
    np.testing.assert_allclose(p.rate, (after - before) * 120, rtol=1e-9)


def test_angle_and_zoom_limits_clamp() -> None:
    p = plant()
    setpoint = np.array([[-170.0, 30.0, 70.0, 900.0]])
    for _ in range(60):
        state = p.step(setpoint, DT, SUBSTEPS)[0]
        assert G.pitch_limits_deg[0] <= state[PITCH] and state[ROLL] <= G.roll_limits_deg[1]
        assert state[ZOOM] <= CAM.zoom_max
    np.testing.assert_allclose(state[[PITCH, ROLL, ZOOM]], [G.pitch_limits_deg[0], G.roll_limits_deg[1], CAM.zoom_max])
    for _ in range(60):
        state = p.step(np.array([[90.0, 30.0, -90.0, 0.1]]), DT, SUBSTEPS)[0]
    np.testing.assert_allclose(state[[PITCH, ROLL, ZOOM]], [G.pitch_limits_deg[1], G.roll_limits_deg[0], CAM.zoom_min])
    p.reset(np.array([[-200.0, 190.0, 99.0, 1.0]]))  # a reset is clamped too
    np.testing.assert_allclose(p.state[0], [G.pitch_limits_deg[0], -170.0, G.roll_limits_deg[1], CAM.zoom_min])


def test_yaw_takes_the_short_way_across_180() -> None:
    p = plant(state=np.array([-11.0, 170.0, 0.0, 50.0]))
    yaws = [p.step(np.array([[-11.0, -170.0, 0.0, 50.0]]), DT, SUBSTEPS)[0, YAW] for _ in range(20)]
    assert all(abs(y) >= 170.0 - 1e-9 for y in yaws)  # through ±180, not through 0
    assert all(-180.0 <= y < 180.0 for y in yaws)
    assert yaws[0] == pytest.approx(170.0 + G.rate_limit_deg_s[1] * DT)  # 20° away: slewing, positive direction
    assert yaws[-1] == pytest.approx(-170.0, abs=1e-6)
    # and back the other way
    p = plant(state=np.array([-11.0, -175.0, 0.0, 50.0]))
    y = p.step(np.array([[-11.0, 175.0, 0.0, 50.0]]), DT, SUBSTEPS)[0, YAW]
    assert 175.0 < y < 180.0 and p.rate[0, YAW] < 0.0


def test_zoom_moves_in_focal_length_ratio() -> None:
    # doubling takes the same time from any zoom, and the zoom rate limit is quoted at zoom_ref
    times = []
    for start in (25.0, 100.0):
        p = plant(state=np.array([-11.0, 0.0, 0.0, start]))
        steps = 0
        while p.state[0, ZOOM] < 2.0 * start * 0.99:
            p.step(np.array([[-11.0, 0.0, 0.0, 2.0 * start]]), DT, SUBSTEPS)
            steps += 1
        times.append(steps)
    assert times[0] == times[1]
    p = plant(state=np.array([-11.0, 0.0, 0.0, CAM.zoom_ref]))
    p.step(np.array([[-11.0, 0.0, 0.0, CAM.zoom_max]]), 1 / 120, 1)  # one tick, slewing
    assert p.rate[0, ZOOM] == pytest.approx(G.zoom_rate_limit_per_s, rel=0.02)
    linear = plant(state=np.array([-11.0, 0.0, 0.0, 20.0]), log_zoom=False)
    linear.step(np.array([[-11.0, 0.0, 0.0, CAM.zoom_max]]), DT, SUBSTEPS)
    assert linear.state[0, ZOOM] == pytest.approx(20.0 + G.zoom_rate_limit_per_s * DT)


def test_batch_equals_rows_and_reset_mask() -> None:
    rng = np.random.default_rng(3)
    n = 64
    states = np.column_stack([rng.uniform(-100, 20, n), rng.uniform(-180, 180, n), rng.uniform(-30, 30, n),
                              rng.uniform(10, 400, n)])  # fmt: skip
    setpoints = states + rng.normal(size=(n, 4)) * np.array([20.0, 150.0, 20.0, 80.0])
    batch = GimbalPlant(n, G, CAM)
    batch.reset(states)
    out = batch.step(setpoints, DT, SUBSTEPS)
    for i in (0, 17, 63):
        single = GimbalPlant(1, G, CAM)
        single.reset(states[i : i + 1])
        np.testing.assert_array_equal(single.step(setpoints[i : i + 1], DT, SUBSTEPS)[0], out[i])
    mask = np.zeros(n, bool)
    mask[5] = True
    batch.reset(np.tile(START, (n, 1)), mask)
    np.testing.assert_array_equal(batch.state[5], START)
    assert np.all(batch.rate[5] == 0.0)
    np.testing.assert_array_equal(batch.state[6], out[6])


def test_vibration_statistics() -> None:
    n, steps = 2000, 60
    vib = CameraVibration(n, G, np.random.default_rng(0), enabled=True)
    samples = np.stack([vib.step(DT) for _ in range(steps)])  # [T, N, 3]
    assert np.all(samples[..., YAW] == 0.0)
    for axis in (PITCH, ROLL):
        x = samples[..., axis]
        assert x.std() == pytest.approx(G.vibration_deg, rel=0.03)
        assert abs(x.mean()) < 0.01
        lag1 = np.mean(x[1:] * x[:-1]) / np.mean(x * x)
        assert lag1 == pytest.approx(math.exp(-DT * 2 * math.pi * G.vibration_bandwidth_hz), abs=0.02)
    assert abs(np.corrcoef(samples[..., PITCH].ravel(), samples[..., ROLL].ravel())[0, 1]) < 0.02


def test_vibration_disabled_is_zero_and_draws_nothing() -> None:
    rng = np.random.default_rng(5)
    before = rng.bit_generator.state
    vib = CameraVibration(8, G, rng, enabled=False)
    vib.reset()
    for _ in range(5):
        assert np.all(vib.step(DT) == 0.0)
    assert rng.bit_generator.state == before


def test_vibration_is_deterministic_and_mask_keeps_streams() -> None:
    a = CameraVibration(4, G, np.random.default_rng(9), enabled=True)
    b = CameraVibration(4, G, np.random.default_rng(9), enabled=True)
    mask = np.array([True, False, False, False])
    a.reset(mask)
    b.reset(np.zeros(4, bool))
    out_a, out_b = a.step(DT), b.step(DT)
    np.testing.assert_array_equal(out_a[1:], out_b[1:])
    assert not np.array_equal(out_a[0], out_b[0])


def test_a_yaw_with_end_stops_clamps_instead_of_wrapping() -> None:
    limited = dataclasses.replace(G, yaw_limits_deg=(-120.0, 120.0))
    p = GimbalPlant(1, limited, CAM)
    p.reset(np.array([[-11.0, 110.0, 0.0, 50.0]]))
    for _ in range(50):
        yaw = p.step(np.array([[-11.0, -170.0, 0.0, 50.0]]), DT, SUBSTEPS)[0, YAW]
        assert -120.0 <= yaw <= 110.0  # the long way round, through 0, to the end stop
    assert yaw == pytest.approx(-120.0, abs=1e-6)
