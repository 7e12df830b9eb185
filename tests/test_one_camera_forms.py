"""The float forms for one camera (firmware_sim.controllers.camera_geometry, the *_of_one functions of
kurl_msgs.layout, kurl_msgs.geometry.wrap_180) agree with the numpy forms they stand in for, over random inputs."""

from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_sim.controllers import camera_geometry as sg
from kurl_msgs import geometry as geo
from kurl_msgs.config import KurlConfig, load_config
from kurl_msgs.layout import (
    action_increment,
    action_increment_of_one,
    clamp_gimbal,
    clamp_gimbal_of_one,
    make_observation,
    observation_of_one,
)

N = 2000
ROUNDING = 1e-12  # relative: the float and numpy forms differ only in how libm and numpy round


@pytest.fixture(scope="module")
def cfg() -> KurlConfig:
    return load_config()


@pytest.fixture(scope="module")
def rng() -> np.random.Generator:
    return np.random.default_rng(17)


def close(a, b, scale: float = 1.0) -> None:
    np.testing.assert_allclose(
        np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64), rtol=ROUNDING, atol=ROUNDING * scale
    )


def test_wrap_180_is_wrap_deg_exactly(rng: np.random.Generator) -> None:
    angles = np.concatenate([rng.uniform(-1000, 1000, N), [-540.0, -180.0, 0.0, 180.0, 540.0, -0.0, 179.99999999]])
    wrapped = np.array([geo.wrap_180(float(a)) for a in angles])
    assert np.array_equal(wrapped, geo.wrap_deg(angles))
    assert wrapped.min() >= -180.0 and wrapped.max() < 180.0


def test_rotations_and_camera_axes(cfg: KurlConfig, rng: np.random.Generator) -> None:
    roll, pitch, yaw = rng.uniform(-math.pi, math.pi, (3, N))
    body = geo.euler_to_matrix(roll, pitch, yaw)
    for k in range(0, N, 7):
        close(np.array(sg.zyx_columns(roll[k], pitch[k], yaw[k])).T, body[k])
    p, y, r = rng.uniform(-110, 30, N), rng.uniform(-180, 180, N), rng.uniform(-40, 40, N)
    cam = geo.camera_to_world(p, y, r)
    for k in range(0, N, 7):
        close(np.array(sg.camera_axes(p[k], y[k], r[k])).T, cam[k])


def test_camera_position(cfg: KurlConfig, rng: np.random.Generator) -> None:
    pos = rng.uniform(-3000, 3000, (N, 3))
    att = rng.uniform(-1, 1, (N, 3))
    want = geo.camera_position(pos, geo.euler_to_matrix(att[:, 0], att[:, 1], att[:, 2]), cfg.camera)
    for k in range(0, N, 7):
        close(sg.camera_position(tuple(pos[k]), tuple(att[k]), cfg.camera.mount_offset_body_m), want[k], scale=3000.0)


def test_rays_angles_and_ground(cfg: KurlConfig, rng: np.random.Generator) -> None:
    gimbal = np.column_stack([rng.uniform(-110, 30, N), rng.uniform(-180, 180, N), rng.uniform(-40, 40, N),
                              rng.uniform(10, 400, N)])  # fmt: skip
    offset = rng.uniform(-600, 600, (N, 2))
    rotation = geo.camera_to_world(gimbal[:, 0], gimbal[:, 1], gimbal[:, 2])
    rays = geo.pixel_ray(offset, gimbal[:, 3], rotation, cfg.camera)
    pitch, yaw = geo.look_angles(rays)
    origin = rng.uniform(-500, 500, (N, 3))
    ground_z = rng.uniform(-50, 50, N)
    focal = geo.focal_px(gimbal[:, 3], cfg.camera)
    misses = 0
    for k in range(N):
        axes = sg.camera_axes(*gimbal[k, :3])
        ray = sg.pixel_ray(*offset[k], float(focal[k]), axes)
        close(ray, rays[k])
        p, y = sg.look_angles(*ray)
        close((p, y), (pitch[k], yaw[k]), scale=180.0)
        close(sg.look_direction(p, y), rays[k])
        points, valid = geo.ground_intersection(origin[k][None], rays[k][None], ground_z[k])
        fix = sg.ground_intersection(tuple(origin[k]), ray, float(ground_z[k]))
        assert (fix is not None) == bool(valid[0])
        if fix is None:
            misses += 1
        else:
            close(fix, points[0], scale=1e4)
    assert 0 < misses < N  # both branches were taken


def test_image_tangent_is_the_projection(cfg: KurlConfig, rng: np.random.Generator) -> None:
    angles = np.column_stack([rng.uniform(-110, 30, N), rng.uniform(-180, 180, N), rng.uniform(-40, 40, N)])
    rotation = geo.camera_to_world(angles[:, 0], angles[:, 1], angles[:, 2])
    rel = rng.uniform(-2000, 2000, (N, 3))
    cam = geo.world_to_camera(rel, np.zeros((N, 3)), rotation)
    depth = np.maximum(cam[:, 2], sg.MIN_TANGENT_DEPTH)
    for k in range(N):
        close(sg.image_tangent(*rel[k], sg.camera_axes(*angles[k])), cam[k, :2] / depth[k], scale=1e12)


def test_layout_of_one_camera(cfg: KurlConfig, rng: np.random.Generator) -> None:
    c = cfg.camera
    for _ in range(N):
        x, y, area, zoom = rng.uniform(-600, 600), rng.uniform(-400, 400), rng.uniform(0, 1e4), rng.uniform(1, 1000)
        visible = bool(rng.random() < 0.7)
        want = make_observation(np.array([[x, y]]), np.array([area]), np.array([visible]), np.array([zoom]), c)
        assert np.array_equal(np.array([observation_of_one(x, y, area, visible, zoom, c)], dtype=np.float32), want)
        action = tuple(int(a) for a in rng.integers(0, 5, 4))
        want_inc = action_increment(np.array([action]), np.array([zoom]), cfg)[0]
        assert np.array_equal(np.array(action_increment_of_one(action, zoom, cfg)), want_inc)


@pytest.mark.parametrize("yaw_limits", [(-180.0, 180.0), (-60.0, 75.0)], ids=["continuous", "end_stops"])
def test_clamp_of_one_setpoint(cfg: KurlConfig, rng: np.random.Generator, yaw_limits: tuple[float, float]) -> None:
    cfg = cfg.with_overrides(gimbal={"yaw_limits_deg": yaw_limits})
    setpoints = np.column_stack([rng.uniform(-300, 300, N), rng.uniform(-720, 720, N), rng.uniform(-100, 100, N),
                                 rng.uniform(-50, 1000, N)])  # fmt: skip
    want = clamp_gimbal(setpoints, cfg.gimbal, cfg.camera)
    got = np.array([clamp_gimbal_of_one(*s, cfg.gimbal, cfg.camera) for s in setpoints])
    assert np.array_equal(got, want)


def test_the_same_functions_on_arrays(cfg: KurlConfig, rng: np.random.Generator) -> None:
    # with xp=numpy they run over a batch (policy_export.kalman_batch) and agree with kurl_msgs.geometry there too
    p, y, r = rng.uniform(-110, 30, N), rng.uniform(-180, 180, N), rng.uniform(-40, 40, N)
    right, down, axis = sg.camera_axes(p, y, r, np)
    close(np.stack([np.stack(right, -1), np.stack(down, -1), np.stack(axis, -1)], -1), geo.camera_to_world(p, y, r))
    offset, zoom = rng.uniform(-600, 600, (N, 2)), rng.uniform(10, 400, N)
    ray = sg.pixel_ray(offset[:, 0], offset[:, 1], geo.focal_px(zoom, cfg.camera), (right, down, axis), np)
    want = geo.pixel_ray(offset, zoom, geo.camera_to_world(p, y, r), cfg.camera)
    close(np.stack(ray, -1), want)
    close(np.stack(sg.look_angles(*ray, np), -1), np.stack(geo.look_angles(want), -1), scale=180.0)
    close(np.stack(sg.look_direction(*sg.look_angles(*ray, np), np), -1), want)


def test_wrap_deg_on_a_batch_is_the_float_modulo_exactly(rng: np.random.Generator) -> None:
    # the batch path of wrap_deg (|x + 180| < 720) against Python's float %, boundaries and tiny angles included
    edges = [np.float64(e) for e in (-540.0, -360.0, -180.0, 0.0, 180.0, 360.0, 539.0)]
    near = [np.nextafter(e, direction) for e in edges for direction in (-np.inf, np.inf)] + edges
    angles = np.concatenate([rng.uniform(-539.9, 539.9, 100_000), near, rng.normal(0, 1e-12, 1000)])
    want = np.array([(a + 180.0) % 360.0 - 180.0 for a in angles.tolist()])
    assert np.array_equal(geo.wrap_deg(angles), want)
    assert np.array_equal(geo.wrap_deg(np.array([1000.0, -2000.0] * 40)), np.array([-80.0, 160.0] * 40))  # far out


def test_level_camera_axes_are_camera_axes_at_roll_0(rng: np.random.Generator) -> None:
    p, y = rng.uniform(-110, 30, N), rng.uniform(-180, 180, N)

    def components(axes) -> np.ndarray:  # + 0.0: -0.0 and 0.0 are the same value
        return np.array([np.broadcast_to(c, (N,)) for column in axes for c in column]) + 0.0

    assert np.array_equal(components(sg.level_camera_axes(p, y, np)), components(sg.camera_axes(p, y, 0.0, np)))
    for k in range(0, N, 7):
        assert np.array_equal(
            np.array(sg.level_camera_axes(p[k], y[k])) + 0.0, np.array(sg.camera_axes(p[k], y[k], 0.0)) + 0.0
        )
