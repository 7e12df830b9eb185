"""Ground-vehicle motions and the vehicle disturbance: kinematics, physical limits, statistics, determinism."""

from __future__ import annotations

import math

import numpy as np
import pytest

from kurl_msgs.config import MOTIONS, load_config
from sim_bridge.target import GroundVehicles, VehicleLimits

CFG = load_config()
DT = CFG.time.control_period_s
STEPS = CFG.time.episode_steps
LIMITS = VehicleLimits()


def vehicles(n: int, motion: str, disturbance: str = "none", seed: int = 0) -> GroundVehicles:
    cfg = CFG.with_overrides(target={"motion": motion, "disturbance": disturbance}).target
    return GroundVehicles(n, cfg, np.random.default_rng(seed))


def run(g: GroundVehicles, steps: int = STEPS, dt: float = DT) -> dict[str, np.ndarray]:
    """Histories [T + 1, N, ...] of position, heading, speed and turn rate."""
    hist = {"pos": [g.pos.copy()], "heading": [g.heading_rad.copy()], "speed": [g.speed_mps.copy()],
            "rate": [g.turn_rate_rad_s.copy()], "vel": [g.vel.copy()]}  # fmt: skip
    for _ in range(steps):
        g.step(dt)
        hist["pos"].append(g.pos.copy())
        hist["heading"].append(g.heading_rad.copy())
        hist["speed"].append(np.broadcast_to(g.speed_mps, (g.n,)).copy())
        hist["rate"].append(g.turn_rate_rad_s.copy())
        hist["vel"].append(g.vel.copy())
    return {k: np.stack(v) for k, v in hist.items()}


def heading_change(h: np.ndarray) -> np.ndarray:
    return (np.diff(h, axis=0) + math.pi) % (2 * math.pi) - math.pi


def test_reset_starts_at_the_origin_with_random_headings() -> None:
    g = vehicles(4000, "random")
    assert np.all(g.pos == 0.0)
    np.testing.assert_allclose(g.speed_mps, CFG.target.speed_mps)
    np.testing.assert_allclose(np.hypot(g.vel[:, 0], g.vel[:, 1]), CFG.target.speed_mps)
    np.testing.assert_allclose(np.arctan2(g.vel[:, 1], g.vel[:, 0]), g.heading_rad, atol=1e-12)
    counts, _ = np.histogram(g.heading_rad, bins=8, range=(-math.pi, math.pi))
    assert counts.min() > 400  # uniform in every direction (expected 500 per bin)


def test_rectilinear_keeps_heading_and_speed() -> None:
    g = vehicles(16, "rectilinear")
    h0 = g.heading_rad.copy()
    hist = run(g)
    np.testing.assert_array_equal(hist["heading"], np.broadcast_to(h0, hist["heading"].shape))
    t = STEPS * DT
    expected = CFG.target.speed_mps * t * np.column_stack([np.cos(h0), np.sin(h0)])
    np.testing.assert_allclose(hist["pos"][-1, :, :2], expected, atol=1e-6)
    assert np.all(hist["pos"][..., 2] == 0.0)


def test_s_curve_weaves_with_the_configured_period_and_amplitude() -> None:
    g = vehicles(200, "s_curve")
    hist = run(g, steps=int(2 * CFG.target.s_curve_period_s / DT))
    heading = np.unwrap(hist["heading"], axis=0)
    swing = heading - heading.mean(axis=0)
    amplitude = math.radians(CFG.target.s_curve_amplitude_deg)
    assert np.abs(swing).max() <= amplitude * 1.01
    assert np.abs(swing).max(axis=0).min() > 0.9 * amplitude
    # heading rate crosses zero twice per period
    crossings = np.sum(np.diff(np.sign(hist["rate"]), axis=0) != 0, axis=0)
    assert np.all((crossings >= 3) & (crossings <= 5))
    np.testing.assert_allclose(hist["speed"], CFG.target.speed_mps)


def test_random_motion_turn_rate_statistics() -> None:
    g = vehicles(2000, "random")
    hist = run(g, steps=200)
    rate = hist["rate"][1:]
    assert rate.std() == pytest.approx(math.radians(CFG.target.random_turn_rate_deg_s), rel=0.08)
    assert abs(rate.mean()) < math.radians(0.3)
    # smooth: the rate's lag-1 correlation over 0.1 s is near the OU's e^(-dt/τ)
    lag1 = np.mean(rate[1:] * rate[:-1]) / np.mean(rate * rate)
    assert lag1 > 0.95
    total_turn = np.abs(np.unwrap(hist["heading"], axis=0)[-1] - hist["heading"][0])
    assert np.median(total_turn) > math.radians(20)  # it really wanders


@pytest.mark.parametrize("motion", MOTIONS)
@pytest.mark.parametrize("disturbance", ["none", "vehicle"])
def test_motion_stays_physical(motion: str, disturbance: str) -> None:
    g = vehicles(500, motion, disturbance, seed=4)
    hist = run(g)
    speed, rate = hist["speed"], hist["rate"]
    lo, hi = CFG.target.disturbed_speed_range_mps
    if disturbance == "none":
        np.testing.assert_allclose(speed, CFG.target.speed_mps)
    else:
        assert speed.min() >= lo and speed.max() <= hi + 1e-9
    accel = np.diff(speed, axis=0) / DT
    assert accel.max() <= LIMITS.max_accel_mps2 + 1e-9 and accel.min() >= -LIMITS.max_decel_mps2 - 1e-9
    assert np.abs(rate).max() <= math.radians(LIMITS.max_turn_rate_deg_s) + 1e-12
    lateral = np.abs(rate) * speed
    assert lateral.max() <= LIMITS.max_lateral_accel_mps2 + 1e-9
    assert np.all(np.abs(rate) <= speed / LIMITS.min_turn_radius_m + 1e-12)  # no turning on the spot
    # the heading follows the turn rate, the position the velocity, all on the ground plane
    np.testing.assert_allclose(heading_change(hist["heading"]), 0.5 * DT * (rate[1:] + rate[:-1]), atol=1e-12)
    steps = np.diff(hist["pos"], axis=0)
    np.testing.assert_allclose(steps, 0.5 * DT * (hist["vel"][1:] + hist["vel"][:-1]), atol=1e-9)
    np.testing.assert_allclose(np.hypot(hist["vel"][..., 0], hist["vel"][..., 1]), speed, atol=1e-5)
    assert np.all(hist["pos"][..., 2] == 0.0)


def test_vehicle_disturbance_turns_anywhere_and_changes_speed() -> None:
    g = vehicles(500, "rectilinear", "vehicle", seed=2)
    hist = run(g)
    turned = np.unwrap(hist["heading"], axis=0)[-1] - hist["heading"][0]
    assert (turned > math.radians(60)).mean() > 0.2 and (turned < -math.radians(60)).mean() > 0.2
    lo, hi = CFG.target.disturbed_speed_range_mps
    span = hist["speed"].max(axis=0) - hist["speed"].min(axis=0)
    assert np.median(span) > 5.0
    assert hist["speed"].min() < lo + 1.0 and hist["speed"].max() > hi - 1.0


def test_same_seed_same_motion_and_seeds_differ() -> None:
    a = run(vehicles(32, "random", "vehicle", seed=11), steps=100)
    b = run(vehicles(32, "random", "vehicle", seed=11), steps=100)
    c = run(vehicles(32, "random", "vehicle", seed=12), steps=100)
    for key in a:
        np.testing.assert_array_equal(a[key], b[key])
    assert np.abs(a["pos"][-1] - c["pos"][-1]).max() > 1.0


@pytest.mark.parametrize("motion", MOTIONS)
def test_vectorised_batch_equals_per_vehicle_runs(motion: str) -> None:
    n = 24
    batch = vehicles(n, motion, "vehicle", seed=7)
    singles = [batch.subset(slice(i, i + 1)) for i in range(n)]
    noise_rng = np.random.default_rng(99)
    for _ in range(150):
        noise = noise_rng.random((batch.noise_rows, n))
        batch.step(DT, noise)
        for i, single in enumerate(singles):
            single.step(DT, noise[:, i : i + 1])
    for i, single in enumerate(singles):
        np.testing.assert_array_equal(single.pos[0], batch.pos[i])
        np.testing.assert_array_equal(single.heading_rad[0], batch.heading_rad[i])
        np.testing.assert_array_equal(single.speed_mps[0], batch.speed_mps[i])


def test_masked_reset_shifts_no_other_random_stream() -> None:
    a = vehicles(10, "random", "vehicle", seed=3)
    b = vehicles(10, "random", "vehicle", seed=3)
    for _ in range(20):
        a.step(DT)
        b.step(DT)
    mask = np.zeros(10, bool)
    mask[[2, 7]] = True
    a.reset(mask)
    b.reset(np.zeros(10, bool))
    assert np.all(a.pos[mask] == 0.0) and np.all(a.speed_mps[mask] == CFG.target.speed_mps)
    for _ in range(20):
        a.step(DT)
        b.step(DT)
    np.testing.assert_array_equal(a.pos[~mask], b.pos[~mask])
    assert not np.array_equal(a.pos[mask], b.pos[mask])


def test_step_length_does_not_change_the_statistics() -> None:
    # the OU turn rate is discretised exactly: physics-rate steps give the control-rate statistics
    fine = run(vehicles(1000, "random", seed=5), steps=600, dt=DT / 12)["rate"]
    assert fine.std() == pytest.approx(math.radians(CFG.target.random_turn_rate_deg_s), rel=0.1)
