"""Camera geometry against hand-computed cases."""

import math

import numpy as np
import pytest

from kurl_msgs import geometry as geo
from kurl_msgs.config import CameraConfig

CAM = CameraConfig()


def _f(zoom: float) -> float:
    # (w/2)/tan(HFOV/2) with tan(HFOV/2) = tan(10°)·50/z
    return 512.0 / (math.tan(math.radians(10.0)) * 50.0 / zoom)


def test_hfov_calibration_matches_design():
    assert geo.hfov_deg(np.array([50.0]), CAM)[0] == pytest.approx(20.0)
    assert geo.hfov_deg(np.array([400.0]), CAM)[0] == pytest.approx(
        2.0 * math.degrees(math.atan(math.tan(math.radians(10)) / 8))
    )
    assert geo.hfov_deg(np.array([400.0]), CAM)[0] == pytest.approx(
        2.5, abs=0.03
    )  # 2.5° at 400x, as config/kurl.toml says
    assert geo.focal_px(np.array([50.0]), CAM)[0] == pytest.approx(2903.70, abs=0.01)


def test_intrinsics_principal_point_is_image_centre():
    k = geo.intrinsics(np.array([50.0, 400.0]), CAM)
    assert k.shape == (2, 3, 3)
    np.testing.assert_allclose(k[:, 0, 2], 512.0)
    np.testing.assert_allclose(k[:, 1, 2], 384.0)
    np.testing.assert_allclose(k[1, 0, 0], _f(400.0))


@pytest.mark.parametrize("angles", [(0, 0, 0), (-30, 45, 5), (-90, 170, -20), (20, -135, 40)])
def test_rotations_are_orthonormal(angles):
    r = geo.camera_to_world(*(np.array([a], dtype=float) for a in angles))[0]
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0)
    b = geo.euler_to_matrix(np.array([0.3]), np.array([-0.2]), np.array([2.0]))[0]
    np.testing.assert_allclose(b @ b.T, np.eye(3), atol=1e-12)


def test_zero_angles_look_north_with_image_right_east():
    r = geo.camera_to_world(np.zeros(1), np.zeros(1), np.zeros(1))[0]
    np.testing.assert_allclose(r @ [0, 0, 1], [1, 0, 0], atol=1e-12)  # optical axis -> north
    np.testing.assert_allclose(r @ [1, 0, 0], [0, 1, 0], atol=1e-12)  # image right -> east
    np.testing.assert_allclose(r @ [0, 1, 0], [0, 0, 1], atol=1e-12)  # image down -> down


def test_target_on_optical_axis_projects_to_centre():
    cam_pos = np.array([[0.0, 0.0, -300.0]])
    target = np.array([[1000.0, 500.0, 0.0]])
    pitch, yaw = geo.look_angles(target - cam_pos)
    assert pitch[0] == pytest.approx(-math.degrees(math.atan2(300.0, math.hypot(1000.0, 500.0))))
    assert yaw[0] == pytest.approx(math.degrees(math.atan2(500.0, 1000.0)))
    r = geo.camera_to_world(pitch, yaw, np.zeros(1))
    offset, area, visible = geo.target_in_image(target, np.zeros(1), cam_pos, r, np.array([50.0]), CAM)
    np.testing.assert_allclose(offset, 0.0, atol=1e-9)
    assert visible[0]
    assert area[0] > 0


@pytest.mark.parametrize("zoom", [50.0, 400.0])
def test_known_yaw_offset_gives_expected_pixels(zoom):
    # Level camera, target straight north at the camera's height: a camera yawed 0.5° east of it sees the target
    # left of centre by f·tan(0.5°).
    cam_pos = np.array([[0.0, 0.0, -300.0]])
    target = np.array([[1500.0, 0.0, -300.0]])
    r = geo.camera_to_world(np.zeros(1), np.array([0.5]), np.zeros(1))
    offset, _, visible = geo.target_in_image(target, np.zeros(1), cam_pos, r, np.array([zoom]), CAM)
    assert offset[0, 0] == pytest.approx(-_f(zoom) * math.tan(math.radians(0.5)), rel=1e-9)
    assert offset[0, 1] == pytest.approx(0.0, abs=1e-9)
    assert visible[0]


def test_known_pitch_offset_moves_target_down():
    cam_pos = np.array([[0.0, 0.0, 0.0]])
    target = np.array([[1000.0, 0.0, 0.0]])
    r = geo.camera_to_world(np.array([1.0]), np.zeros(1), np.zeros(1))  # camera tilted 1° up
    offset, _, _ = geo.target_in_image(target, np.zeros(1), cam_pos, r, np.array([50.0]), CAM)
    assert offset[0, 1] == pytest.approx(_f(50.0) * math.tan(math.radians(1.0)), rel=1e-9)


def test_behind_and_outside_are_not_visible():
    cam_pos = np.zeros((3, 3))
    targets = np.array([[-1000.0, 0.0, 0.0], [1000.0, 300.0, 0.0], [1000.0, 10.0, 0.0]])
    r = geo.camera_to_world(np.zeros(3), np.zeros(3), np.zeros(3))
    _, _, visible = geo.target_in_image(targets, np.zeros(3), cam_pos, r, np.full(3, 50.0), CAM)
    # behind; 16.7° right (outside ±10°); 0.57° right (inside)
    assert visible.tolist() == [False, False, True]


def test_pixel_area_of_nadir_view_is_the_diamond():
    # Looking straight down from H: the four points 2 m out make a diamond with half-diagonals f·2/H.
    h = 1500.0
    cam_pos = np.array([[0.0, 0.0, -h]])
    r = geo.camera_to_world(np.array([-90.0]), np.zeros(1), np.zeros(1))
    _, area, visible = geo.target_in_image(np.zeros((1, 3)), np.array([0.3]), cam_pos, r, np.array([400.0]), CAM)
    half = _f(400.0) * 2.0 / h
    assert area[0] == pytest.approx(2.0 * half**2, rel=1e-9)
    assert visible[0]


def test_pixel_ray_inverts_projection_and_hits_the_ground():
    cam_pos = np.array([[10.0, -20.0, -300.0]])
    target = np.array([[900.0, 700.0, 0.0]])
    r = geo.camera_to_world(np.array([-12.0]), np.array([40.0]), np.array([3.0]))
    offset, _, _ = geo.target_in_image(target, np.zeros(1), cam_pos, r, np.array([80.0]), CAM)
    ray = geo.pixel_ray(offset, np.array([80.0]), r, CAM)
    ground, valid = geo.ground_intersection(cam_pos, ray)
    assert valid[0]
    np.testing.assert_allclose(ground, target, atol=1e-6)


def test_batch_equals_single():
    rng = np.random.default_rng(0)
    n = 64
    cam_pos = rng.normal(0, 50, (n, 3)) + np.array([0.0, 0.0, -300.0])
    targets = np.c_[rng.normal(1200, 200, (n, 2)), np.zeros(n)]
    ang = rng.uniform(-30, 30, (3, n)) + np.array([[-12], [30], [0]])
    zoom = rng.uniform(10, 400, n)
    heading = rng.uniform(-3, 3, n)
    r = geo.camera_to_world(*ang)
    batch = geo.target_in_image(targets, heading, cam_pos, r, zoom, CAM)
    for i in (0, 17, 63):
        single = geo.target_in_image(
            targets[i : i + 1], heading[i : i + 1], cam_pos[i : i + 1], r[i : i + 1], zoom[i : i + 1], CAM
        )
        for b, s in zip(batch, single):
            np.testing.assert_allclose(b[i], s[0])


def test_wrap_deg():
    np.testing.assert_allclose(
        geo.wrap_deg(np.array([180.0, -180.0, 190.0, -190.0, 359.0])), [-180, -180, -170, 170, -1]
    )


# ---- the float32 closed forms of the world model's hot path ----------------------------------------------------------
def test_f32_target_in_image_matches_the_reference():
    rng = np.random.default_rng(1)
    n = 2000
    target = np.column_stack([rng.uniform(-50, 50, n), rng.uniform(-50, 50, n), np.zeros(n)])
    heading = rng.uniform(-math.pi, math.pi, n)
    cam_pos = np.column_stack([rng.uniform(-1600, 1600, n), rng.uniform(-1600, 1600, n), np.full(n, -300.0)])
    pitch, yaw = geo.look_angles(target - cam_pos)
    zoom = rng.uniform(CAM.zoom_min, CAM.zoom_max, n)
    # point near the target, within about a field of view, with roll
    half_fov = geo.hfov_deg(zoom, CAM) / 2
    pointing = np.column_stack(
        [pitch + rng.uniform(-1, 1, n) * half_fov, yaw + rng.uniform(-1, 1, n) * half_fov, rng.uniform(-20, 20, n)]
    )
    focal_per_zoom = float(geo.focal_px(1.0, CAM))
    offset, area, visible = geo.target_in_image_f32(
        target, heading, cam_pos, pointing, zoom, focal_per_zoom, CAM.image_width_px / 2, CAM.image_height_px / 2
    )
    rot = geo.camera_to_world(pointing[:, 0], pointing[:, 1], pointing[:, 2])
    ref_offset, ref_area, ref_visible = geo.target_in_image(target, heading, cam_pos, rot, zoom, CAM)
    # float32 after the relative position: well below a pixel, and the area to 1e-3 relative
    np.testing.assert_allclose(offset, ref_offset, atol=0.05, rtol=1e-4)
    np.testing.assert_allclose(area, ref_area, rtol=2e-3, atol=1e-3)
    edge = (np.abs(np.abs(ref_offset[:, 0]) - CAM.image_width_px / 2) < 0.1) | (
        np.abs(np.abs(ref_offset[:, 1]) - CAM.image_height_px / 2) < 0.1
    )
    assert np.array_equal(visible[~edge], ref_visible[~edge])
    assert 0.2 < visible.mean() < 0.9  # the sample covers both cases


def test_f32_target_behind_the_camera_is_not_visible():
    cam_pos = np.array([[0.0, 0.0, -300.0]])
    target = np.array([[-1000.0, 0.0, 0.0]])  # south of the camera, which looks north
    _offset, _area, visible = geo.target_in_image_f32(
        target,
        np.zeros(1),
        cam_pos,
        np.array([[-10.0, 0.0, 0.0]]),
        np.array([50.0]),
        float(geo.focal_px(1.0, CAM)),
        512,
        384,
    )
    assert not visible[0]


def test_f32_camera_position_matches_the_reference():
    rng = np.random.default_rng(2)
    n = 100
    att = rng.uniform(-0.5, 0.5, (n, 3)) * np.array([1, 1, 6])
    uav = rng.uniform(-2000, 2000, (n, 3))
    ref = geo.camera_position(uav, geo.euler_to_matrix(att[:, 0], att[:, 1], att[:, 2]), CAM)
    np.testing.assert_allclose(geo.camera_position_f32(uav, att, CAM.mount_offset_body_m), ref, atol=1e-6)


def test_f32_target_off_axis_gives_the_hand_computed_offset():
    # camera 1500 m north... looking south, level; a target 10 m east of the axis appears f·10/1500 px to the left
    cam_pos = np.array([[1500.0, 0.0, 0.0]])
    target = np.array([[0.0, 10.0, 0.0]])
    for zoom in (50.0, 400.0):
        offset, _, visible = geo.target_in_image_f32(
            target,
            np.zeros(1),
            cam_pos,
            np.array([[0.0, 180.0, 0.0]]),
            np.array([zoom]),
            float(geo.focal_px(1.0, CAM)),
            512,
            384,
        )
        f = 512 * zoom / (math.tan(math.radians(10)) * 50)
        # float32 angles: 1e-7 rad is 3e-4 px at 50x, 2e-3 px at 400x
        assert offset[0, 0] == pytest.approx(-f * 10 / 1500, abs=0.01)
        assert offset[0, 1] == pytest.approx(0.0, abs=0.01)
        assert visible[0] == (f * 10 / 1500 <= 512)


# -- the environment --------------------------------------------------------------------------------------------


def test_f32_line_of_sight_of_a_pixel_by_hand():
    # Level camera looking north (pitch 0, yaw 0, roll 0) at 50x: the centre looks north; a pixel one focal length
    # right looks 45° east; one focal length down looks 45° down (pitch < 0); the camera's yaw adds to the bearing.
    f = _f(50.0)
    gimbal = np.array([[0.0, 0.0, 0.0, 50.0], [0.0, 0.0, 0.0, 50.0], [0.0, 0.0, 0.0, 50.0], [-10.0, 90.0, 0.0, 50.0]])
    offset = np.array([[0.0, 0.0], [f, 0.0], [0.0, f], [0.0, 0.0]])
    pitch, yaw = geo.pixel_look_angles_f32(offset, gimbal, _f(1.0))
    np.testing.assert_allclose(pitch, [0.0, 0.0, -45.0, -10.0], atol=1e-4)
    np.testing.assert_allclose(yaw, [0.0, 45.0, 0.0, 90.0], atol=1e-4)
    # rolled 90° the image's right is the level frame's down: the pixel one focal length right looks 45° down
    p_roll, y_roll = geo.pixel_look_angles_f32(np.array([[f, 0.0]]), np.array([[0.0, 0.0, 90.0, 50.0]]), _f(1.0))
    assert (p_roll[0], y_roll[0]) == (pytest.approx(-45.0, abs=1e-4), pytest.approx(0.0, abs=1e-4))


def test_f32_pixel_of_a_line_of_sight_by_hand_and_behind():
    f = _f(100.0)
    gimbal = np.array([[0.0, 0.0, 0.0, 100.0]] * 3)
    offset, front = geo.look_angles_pixel_f32(
        np.array([0.0, -45.0, 0.0]), np.array([45.0, 0.0, 180.0]), gimbal, _f(1.0)
    )
    np.testing.assert_allclose(offset[:2], [[f, 0.0], [0.0, f]], rtol=1e-5)
    assert list(front) == [True, True, False]  # due south is behind a camera looking north


def test_f32_line_of_sight_round_trip_matches_the_reference():
    rng = np.random.default_rng(0)
    n = 500
    gimbal = np.c_[
        rng.uniform(-60, 10, n),
        rng.uniform(-180, 180, n),
        rng.uniform(-20, 20, n),
        np.exp(rng.uniform(np.log(10), np.log(400), n)),
    ]
    offset = rng.uniform(-500, 500, (n, 2))
    pitch, yaw = geo.pixel_look_angles_f32(offset, gimbal, _f(1.0))
    rotation = geo.camera_to_world(gimbal[:, 0], gimbal[:, 1], gimbal[:, 2])
    ref_pitch, ref_yaw = geo.look_angles(geo.pixel_ray(offset, gimbal[:, 3], rotation, CAM))
    np.testing.assert_allclose(pitch, ref_pitch, atol=1e-4)
    np.testing.assert_allclose(geo.wrap_deg(yaw - ref_yaw), 0.0, atol=1e-4)
    back, front = geo.look_angles_pixel_f32(ref_pitch, ref_yaw, gimbal, _f(1.0))
    assert front.all()
    np.testing.assert_allclose(back, offset, atol=0.02)  # ~0.005 px in float32


def test_one_target_form_is_target_in_image_bit_for_bit():
    rng = np.random.default_rng(7)
    for k in range(3000):
        target = np.array([rng.uniform(-50, 50), rng.uniform(-50, 50), 0.0 if k % 2 else rng.normal()])
        heading = float(rng.uniform(-4.0, 4.0))
        cam_pos = np.array([rng.uniform(-1600, 1600), rng.uniform(-1600, 1600), -rng.uniform(0.0, 500.0)])
        pitch, yaw = geo.look_angles((target - cam_pos)[None])
        # around the target, and often far off it (behind the camera, corners behind it)
        spread = 5.0 if k % 3 else 120.0
        rot = geo.camera_to_world(
            pitch + rng.uniform(-spread, spread), yaw + rng.uniform(-spread, spread), np.array([rng.uniform(-20, 20)])
        )
        zoom = float(rng.uniform(CAM.zoom_min, CAM.zoom_max))
        ref_offset, ref_area, ref_visible = geo.target_in_image(
            target[None], np.array([heading]), cam_pos[None], rot, np.array([zoom]), CAM
        )
        offset, area, visible = geo.target_in_image_one(target, heading, cam_pos, rot[0], zoom, CAM)
        assert offset.tobytes() == ref_offset[0].tobytes()
        assert np.float64(area).tobytes() == np.float64(ref_area[0]).tobytes()
        assert visible is bool(ref_visible[0])


def test_one_line_of_sight_forms_are_the_batched_ones_bit_for_bit():
    """The camera tracker's *_of_one geometry against the batched functions, on camera_to_world's rotations (the
    einsum sums in an order that follows its operands' layout): a last-bit difference would change every run."""
    rng = np.random.default_rng(11)
    for k in range(3000):
        gimbal = np.array(
            [
                rng.uniform(-90.0, 10.0),
                rng.uniform(-400.0, 400.0),
                rng.uniform(-5.0, 5.0) * (k % 2),
                rng.uniform(CAM.zoom_min, CAM.zoom_max),
            ]
        )
        focal = geo.focal_px_of_one(float(gimbal[3]), CAM)
        assert np.float64(focal).tobytes() == geo.focal_px(gimbal[None, 3], CAM)[0].tobytes()
        rot = geo.camera_to_world(gimbal[None, 0], gimbal[None, 1], gimbal[None, 2])
        rows = geo.camera_to_world_of_one(*gimbal[:3].tolist())
        assert np.array(rows).tobytes() == rot[0].tobytes()
        offset = rng.uniform(-700.0, 700.0, 2) * (0.01 if k % 3 else 1.0)
        ray = geo.pixel_ray(offset[None], gimbal[None, 3], rot, CAM)
        ray_one = geo.pixel_ray_of_one(float(offset[0]), float(offset[1]), focal, rows)
        assert np.array(ray_one).tobytes() == ray[0].tobytes()
        pitch, yaw = geo.look_angles(ray)
        assert np.array(geo.look_angles_of_one(*ray_one)).tobytes() == np.array([pitch[0], yaw[0]]).tobytes()
        # a line of sight near the ray, or far off it (behind the camera)
        los = (float(pitch[0]) + rng.normal(0.0, 1.0 if k % 4 else 100.0), float(yaw[0]) + rng.normal(0.0, 1.0))
        direction = geo.look_direction(np.array([los[0]]), np.array([los[1]]))
        direction_one = geo.look_direction_of_one(*los)
        assert np.array(direction_one).tobytes() == direction[0].tobytes()
        pixel, front = geo.direction_pixel(direction, gimbal[None, 3], rot, CAM)
        pixel_one, front_one = geo.direction_pixel_of_one(direction_one, focal, rows)
        assert np.array(pixel_one).tobytes() == pixel[0].tobytes()
        assert front_one is bool(front[0])


def test_one_line_of_sight_forms_by_hand():
    """Looking north and level at 50x: a pixel 100 px right is atan(100 / f) east of north, and back."""
    focal = geo.focal_px_of_one(50.0, CAM)
    assert focal == pytest.approx(_f(50.0))
    rows = geo.camera_to_world_of_one(0.0, 0.0, 0.0)
    pitch, yaw = geo.look_angles_of_one(*geo.pixel_ray_of_one(100.0, 0.0, focal, rows))
    assert pitch == pytest.approx(0.0, abs=1e-12)
    assert yaw == pytest.approx(math.degrees(math.atan(100.0 / focal)))
    (x, y), front = geo.direction_pixel_of_one(geo.look_direction_of_one(pitch, yaw), focal, rows)
    assert front and x == pytest.approx(100.0) and y == pytest.approx(0.0, abs=1e-9)
    _, front = geo.direction_pixel_of_one(geo.look_direction_of_one(0.0, 180.0), focal, rows)
    assert not front
