"""The UAV: standoff guidance (vector field, bank law, kinematic world-model aircraft) and JSBSim flight."""

from __future__ import annotations

import math

import numpy as np
import pytest

from kurl_msgs.config import load_config
from sim_bridge.flight import (
    HOME_LAT_DEG,
    HOME_LON_DEG,
    JsbsimUav,
    UavKinematics,
    geodetic_to_ned,
    ned_to_geodetic,
)
from sim_bridge.guidance import (
    GRAVITY_MPS2,
    KinematicUav,
    bank_command,
    bank_command_scalar,
    course_rate_feedforward,
    orbit_bank_rad,
    standoff_course,
    standoff_field,
    standoff_velocity,
)
from sim_bridge.target import GroundVehicles

CFG = load_config()
RADIUS = CFG.uav.standoff_radius_m
ALT = CFG.uav.altitude_agl_m
SLANT = CFG.uav.slant_range_m
V = CFG.uav.airspeed_mps
STEPS = CFG.time.episode_steps
DT = CFG.time.control_period_s


# -- guidance ---------------------------------------------------------------------------------------


def ring(radius: float, n: int = 16) -> np.ndarray:
    b = np.linspace(-math.pi, math.pi, n, endpoint=False)
    return radius * np.column_stack([np.cos(b), np.sin(b)])


def test_vector_field_has_the_speed_and_the_orbit_as_its_limit_cycle() -> None:
    for radius_factor in (0.05, 0.5, 1.0, 2.0, 20.0):
        rel = ring(radius_factor * RADIUS)
        f = standoff_field(rel, RADIUS, V)
        np.testing.assert_allclose(np.linalg.norm(f, axis=1), V, rtol=1e-12)
        radial = np.sum(f * rel, axis=1) / np.linalg.norm(rel, axis=1)
        if radius_factor < 1.0:
            assert np.all(radial > 0)  # inside: outwards
        elif radius_factor > 1.0:
            assert np.all(radial < 0)  # outside: inwards
        else:
            np.testing.assert_allclose(radial, 0.0, atol=1e-9)  # on the circle: tangent
    # far away it points almost straight at the target
    far = standoff_field(np.array([[50 * RADIUS, 0.0]]), RADIUS, V)[0]
    assert far[0] < -0.99 * V


def test_orbit_sense() -> None:
    north_of_target = np.array([[RADIUS, 0.0]])
    # seen from above with north up, clockwise past the top means heading east
    assert standoff_field(north_of_target, RADIUS, V, clockwise=True)[0, 1] == pytest.approx(V)
    assert standoff_field(north_of_target, RADIUS, V, clockwise=False)[0, 1] == pytest.approx(-V)
    assert orbit_bank_rad(V, RADIUS, clockwise=True) > 0 > orbit_bank_rad(V, RADIUS, clockwise=False)


def test_target_velocity_compensation_keeps_the_uav_speed() -> None:
    rng = np.random.default_rng(0)
    rel = rng.normal(size=(500, 2)) * RADIUS
    target_vel = rng.normal(size=(500, 2)) * 8.0
    v = standoff_velocity(rel, target_vel, RADIUS, V)
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), V, rtol=1e-10)
    # relative to the target the UAV moves along the field
    rel_v = v - target_vel
    f = standoff_field(rel, RADIUS, 1.0)
    cross = rel_v[:, 0] * f[:, 1] - rel_v[:, 1] * f[:, 0]
    np.testing.assert_allclose(cross, 0.0, atol=1e-9)
    assert np.all(np.sum(rel_v * f, axis=1) > 0)
    course = standoff_course(rel, target_vel, RADIUS, V)
    np.testing.assert_allclose(course, np.arctan2(v[:, 1], v[:, 0]))


def test_course_rate_feedforward_on_the_orbit_is_v_over_r() -> None:
    rel = ring(RADIUS)
    for clockwise, sign in ((True, 1.0), (False, -1.0)):
        vel = standoff_field(rel, RADIUS, V, clockwise)
        rate = course_rate_feedforward(rel, vel, np.zeros_like(rel), RADIUS, V, clockwise)
        np.testing.assert_allclose(rate, sign * V / RADIUS, rtol=5e-3)


def test_bank_command_law_limits_and_scalar_twin() -> None:
    rng = np.random.default_rng(1)
    course, desired = rng.uniform(-math.pi, math.pi, (2, 300))
    speed, ff = rng.uniform(20, 60, 300), rng.normal(0, 0.05, 300)
    max_bank = math.radians(CFG.uav.max_bank_deg)
    bank = bank_command(course, desired, speed, ff, max_bank, 0.3)
    assert np.all(np.abs(bank) <= max_bank)
    scalar = [bank_command_scalar(*args, max_bank, 0.3) for args in zip(course, desired, speed, ff)]
    np.testing.assert_allclose(bank, scalar, rtol=1e-12, atol=1e-15)
    # small errors: the coordinated turn tan φ = V·χ̇/g, right turn for a course to the right
    b = bank_command(np.array([0.0]), np.array([0.01]), np.array([V]), np.array([0.0]), max_bank, 0.3)[0]
    assert b == pytest.approx(math.atan(V * 0.3 * 0.01 / GRAVITY_MPS2)) and b > 0
    # the error wraps: 350° to the right is 10° to the left
    b = bank_command(np.array([0.0]), np.array([math.radians(350)]), np.array([V]), np.array([0.0]), max_bank, 0.3)
    assert b[0] < 0


@pytest.mark.parametrize("wind", [None, np.array([-6.0, 4.0])])
def test_kinematic_uav_holds_the_orbit_around_moving_targets(wind: np.ndarray | None) -> None:
    n = 512
    cfg = CFG.with_overrides(target={"motion": "random", "disturbance": "vehicle"})
    rng = np.random.default_rng(2)
    targets = GroundVehicles(n, cfg.target, rng)
    uav = KinematicUav(n, cfg, rng, wind_ne_mps=wind)
    uav.reset(targets.pos)
    start = np.hypot(*(uav.pos[:, :2] - targets.pos[:, :2]).T)
    np.testing.assert_allclose(start, RADIUS)
    max_bank = 0.0
    for _ in range(STEPS):
        uav.step(targets.pos, targets.vel, DT)
        targets.step(DT)
        slant = np.linalg.norm(uav.pos - targets.pos, axis=1)
        assert np.all(np.abs(slant / SLANT - 1.0) < 0.15)
        max_bank = max(max_bank, np.abs(uav.roll_rad).max())
    assert np.all(uav.pos[:, 2] == -ALT)
    assert max_bank <= math.radians(CFG.uav.max_bank_deg) + 1e-12
    air = uav.vel[:, :2] - (0.0 if wind is None else wind)
    np.testing.assert_allclose(np.linalg.norm(air, axis=1), V)


# -- JSBSim flight ----------------------------------------------------------------------------------


def fly(
    uav: JsbsimUav,
    motion: str,
    disturbance: str,
    seed: int,
    wind_kt: float = 0.0,
    steps: int = STEPS,
    wind_from_deg: float | None = None,
) -> dict[str, np.ndarray]:
    """One episode; histories of the UAV state and the target. The wind blows from a random direction."""
    cfg = CFG.with_overrides(target={"motion": motion, "disturbance": disturbance})
    rng = np.random.default_rng(seed)
    target = GroundVehicles(1, cfg.target, rng)
    wind_from = float(rng.uniform(0, 360)) if wind_from_deg is None else wind_from_deg
    kin = uav.reset(target.pos[0], target.vel[0], rng, wind_kt=wind_kt, wind_from_deg=wind_from)
    rows, target_rows = [kin], [target.pos[0].copy()]
    for _ in range(steps):
        kin = uav.step(target.pos[0], target.vel[0])
        target.step(DT)
        rows.append(kin)
        target_rows.append(target.pos[0].copy())
    return {
        "pos": np.array([k.pos_ned for k in rows]),
        "vel": np.array([k.vel_ned for k in rows]),
        "att": np.array([[k.roll_rad, k.pitch_rad, k.yaw_rad] for k in rows]),
        "alt": np.array([k.alt_agl_m for k in rows]),
        "airspeed": np.array([k.airspeed_mps for k in rows]),
        "heading": np.array([k.heading_deg for k in rows]),
        "course": np.array([k.course_rad for k in rows]),
        "target": np.array(target_rows),
        "last": rows[-1],
    }


@pytest.fixture(scope="module")
def c172x() -> JsbsimUav:
    with JsbsimUav(CFG) as uav:
        yield uav


SCENARIOS = [
    ("rectilinear", "none", 0.0),
    ("s_curve", "none", 0.0),
    ("random", "none", 0.0),
    ("rectilinear", "vehicle", 15.0),
    ("s_curve", "vehicle", 10.0),
    ("random", "both", 20.0),
]


def assert_holds_the_orbit(h: dict[str, np.ndarray]) -> None:
    assert np.all(np.abs(h["alt"] - ALT) <= 20.0), (h["alt"].min(), h["alt"].max())
    slant = np.linalg.norm(h["pos"] - h["target"], axis=1)
    assert np.all(np.abs(slant / SLANT - 1.0) <= 0.15), (slant.min(), slant.max())
    assert np.all(np.abs(h["airspeed"] - V) < 3.0)
    assert np.all(np.abs(h["att"][:, 0]) <= math.radians(CFG.uav.max_bank_deg) + math.radians(3.0))


@pytest.mark.parametrize(("motion", "disturbance", "wind_kt"), SCENARIOS)
def test_c172x_holds_altitude_and_standoff(c172x: JsbsimUav, motion: str, disturbance: str, wind_kt: float) -> None:
    assert_holds_the_orbit(fly(c172x, motion, disturbance, seed=3, wind_kt=wind_kt))


@pytest.mark.parametrize("aircraft", ["c182", "pa28"])
def test_other_aircraft_fly_the_orbit(aircraft: str) -> None:
    with JsbsimUav(CFG, aircraft) as uav:
        assert uav.aircraft == aircraft
        assert_holds_the_orbit(fly(uav, "random", "vehicle", seed=4, wind_kt=10.0))


def test_reset_starts_on_the_orbit_trimmed(c172x: JsbsimUav) -> None:
    target_pos, target_vel = np.array([120.0, -40.0, 0.0]), np.array([0.0, 12.0, 0.0])
    kin = c172x.reset(target_pos, target_vel, np.random.default_rng(8))
    assert isinstance(kin, UavKinematics)
    assert c172x.sim_time_s == 0.0
    rel = kin.pos_ned[:2] - target_pos[:2]
    assert np.hypot(*rel) == pytest.approx(RADIUS, abs=0.5)
    assert kin.alt_agl_m == pytest.approx(ALT, abs=0.01) and kin.pos_ned[2] == pytest.approx(-ALT, abs=0.01)
    assert kin.airspeed_mps == pytest.approx(V, rel=1e-3)
    assert kin.alt_msl_m == pytest.approx(ALT + 700.0, abs=0.5)
    clockwise_tangent = np.array([-rel[1], rel[0]]) / RADIUS  # seen from above, north up
    heading = np.array([math.cos(kin.yaw_rad), math.sin(kin.yaw_rad)])
    assert heading @ clockwise_tangent == pytest.approx(-1.0, abs=1e-6)  # the default orbit is anticlockwise
    with pytest.raises(ValueError):
        kin.pos_ned[0] = 0.0  # a snapshot: read-only
    assert kin.throttle > 0.2 and abs(kin.climb_mps) < 0.1
    c172x.step(target_pos, target_vel)
    assert c172x.sim_time_s == pytest.approx(DT)


def test_navigation_state_is_consistent_and_the_wind_blows(c172x: JsbsimUav) -> None:
    wind_kt, wind_from = 12.0, 250.0
    h = fly(c172x, "random", "none", seed=5, wind_kt=wind_kt, steps=100, wind_from_deg=wind_from)
    # positions integrate the velocities (to the Euler error of the 0.1 s sampling)
    predicted = 0.5 * DT * (h["vel"][1:] + h["vel"][:-1])
    np.testing.assert_allclose(np.diff(h["pos"], axis=0), predicted, atol=0.05)
    np.testing.assert_allclose(h["heading"], np.degrees(h["att"][:, 2]) % 360.0)
    last = h["last"]
    assert (last.lat_deg, last.lon_deg) == pytest.approx(ned_to_geodetic(last.pos_ned[0], last.pos_ned[1]))
    # ground velocity = air velocity along the heading + the wind (from 250°: towards 070°)
    yaw = h["att"][:, 2]
    air = h["airspeed"][:, None] * np.column_stack([np.cos(yaw), np.sin(yaw)])
    wind = h["vel"][:, :2] - air
    speed = wind_kt * 1852 / 3600
    to = math.radians(wind_from - 180.0)
    expected = np.array([speed * math.cos(to), speed * math.sin(to)])
    np.testing.assert_allclose(wind.mean(axis=0), expected, atol=0.3)
    assert np.abs(wind - expected).max() < 1.5  # the rest: sideslip in the turns


def test_same_seed_same_trajectory(c172x: JsbsimUav) -> None:
    a = fly(c172x, "random", "both", seed=21, wind_kt=8.0, steps=120)
    fly(c172x, "s_curve", "none", seed=2, steps=30)  # an episode in between changes nothing
    b = fly(c172x, "random", "both", seed=21, wind_kt=8.0, steps=120)
    with JsbsimUav(CFG) as fresh:
        c = fly(fresh, "random", "both", seed=21, wind_kt=8.0, steps=120)
    for key in ("pos", "vel", "att", "airspeed"):
        np.testing.assert_array_equal(a[key], b[key])
        np.testing.assert_array_equal(a[key], c[key])
    d = fly(c172x, "random", "both", seed=22, wind_kt=8.0, steps=120)
    assert np.abs(a["pos"] - d["pos"]).max() > 100.0


def test_geodetic_mapping() -> None:
    assert geodetic_to_ned(HOME_LAT_DEG, HOME_LON_DEG) == (0.0, 0.0)
    north, east = 1234.5, -2345.6
    lat, lon = ned_to_geodetic(north, east)
    assert geodetic_to_ned(lat, lon) == pytest.approx((north, east), abs=1e-9)
    assert lat - HOME_LAT_DEG == pytest.approx(north / 111_000, rel=0.01)  # ~111 km per degree of latitude
    assert lon - HOME_LON_DEG == pytest.approx(east / (111_320 * math.cos(math.radians(HOME_LAT_DEG))), rel=0.01)


def test_output_files(tmp_path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    with JsbsimUav(CFG) as uav:
        fly(uav, "rectilinear", "none", seed=0, steps=5)
    assert list(tmp_path.iterdir()) == []  # nothing in the working directory
    out = tmp_path / "jsbsim"
    with JsbsimUav(CFG, output_dir=out) as uav:
        for seed in range(2):
            fly(uav, "rectilinear", "none", seed=seed, steps=5)
    assert sorted(p.name for p in out.iterdir()) == ["JSBout172B_0000.csv", "JSBout172B_0001.csv"]


def test_bad_aircraft_and_untrimmable_flight_fail_clearly() -> None:
    with pytest.raises(ValueError, match="no aircraft model"):
        JsbsimUav(CFG, "no-such-plane")
    with JsbsimUav(CFG, "c310") as uav, pytest.raises(RuntimeError, match="cannot trim c310"):
        uav.reset(np.zeros(3), np.zeros(3), np.random.default_rng(0))  # 45 m/s is below a c310's stall


def test_kinematic_uav_takes_per_uav_airspeed_and_radius() -> None:
    n = 64
    rng = np.random.default_rng(6)
    uav = KinematicUav(n, CFG, rng)
    uav.airspeed_mps = rng.uniform(35.0, 55.0, n)
    uav.radius_m = rng.uniform(900.0, 2000.0, n)
    targets = np.zeros((n, 3))
    uav.reset(targets)
    np.testing.assert_allclose(np.hypot(uav.pos[:, 0], uav.pos[:, 1]), uav.radius_m)
    for _ in range(STEPS):
        uav.step(targets, np.zeros((n, 3)), DT)
    np.testing.assert_allclose(np.hypot(uav.pos[:, 0], uav.pos[:, 1]), uav.radius_m, rtol=0.01)
    np.testing.assert_allclose(np.linalg.norm(uav.vel, axis=1), uav.airspeed_mps)
    np.testing.assert_allclose(uav.roll_rad, orbit_bank_rad(uav.airspeed_mps, uav.radius_m), atol=math.radians(0.5))
