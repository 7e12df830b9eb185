"""Rendered frames and the image-based recognizer: geometry, window = full frame, and p̄'s physical trends."""

from __future__ import annotations

import dataclasses
import itertools
import math

import cv2
import numpy as np
import pytest

from kurl_msgs import geometry as geo
from kurl_msgs.config import load_config
from sim_bridge.camera import Camera, proposal_region, recognition_prob
from sim_bridge.frames_demo import save_frames
from sim_bridge.recognizer import Recognizer, johnson_ttpf
from sim_bridge.render import (
    BACKGROUND_FOOTPRINT_M,
    DEFAULT_RENDER,
    PixelRegion,
    RenderConfig,
    binned,
    ground_albedo,
    psf,
    render_frame,
    render_radiance,
    render_region,
    standoff_view,
    vehicle_image,
    vehicle_images,
)
from sim_bridge.render import _textures as render_textures

CFG = load_config()
CAM = CFG.camera
HEADINGS = (0.0, 35.0, 70.0, 110.0, 150.0, 200.0, 250.0, 310.0)


def mean_p(zoom: float, seed: int = 0, **view_fields: float) -> float:
    """p̄ averaged over vehicle headings and viewing bearings (the aspect changes what is seen)."""
    recognizer = Recognizer(CAM)
    rng = np.random.default_rng(seed)
    ps = [
        recognition_prob(
            standoff_view(CFG, zoom, bearing_deg=37.0 * i, target_heading_deg=h, **view_fields), CAM, rng, recognizer
        )
        for i, h in enumerate(HEADINGS)
    ]
    return float(np.mean(ps))


# -- the renderer -------------------------------------------------------------------------------------------------
def test_vehicle_is_drawn_where_the_geometry_projects_it() -> None:
    view = standoff_view(CFG, 300.0, target_heading_deg=40.0, aim_offset_deg=(0.3, -0.5))
    rc = RenderConfig(sun_elevation_deg=90.0)  # shadow straight down, hidden under the vehicle
    region = PixelRegion.full(CAM)
    with_vehicle = render_radiance(view, CAM, region, rc)
    # the same ground with the vehicle 5 km away (the ground texture is fixed in the world)
    away = dataclasses.replace(view, target_pos=np.array([5000.0, 5000.0, 0.0]))
    ground_only = render_radiance(away, CAM, region, rc)
    rows, cols = np.nonzero(np.abs(with_vehicle - ground_only) > 0.02)
    # box corners projected with kurl_msgs.geometry
    corners = np.array([[x, y, z] for x in (-2.25, 2.25) for y in (-0.9, 0.9) for z in (0.0, -rc.vehicle_height_m)])
    h = view.target_heading_rad
    rot = np.array([[math.cos(h), -math.sin(h), 0.0], [math.sin(h), math.cos(h), 0.0], [0.0, 0.0, 1.0]])
    pc = geo.world_to_camera((corners @ rot.T)[None], view.camera_pos[None], view.cam_to_world[None])
    offset, _ = geo.project(pc, np.array([view.zoom]), CAM)
    px = offset[0] + (CAM.image_width_px / 2, CAM.image_height_px / 2)
    assert abs(cols.min() - px[:, 0].min()) <= 1.5 and abs(cols.max() + 1 - px[:, 0].max()) <= 1.5
    assert abs(rows.min() - px[:, 1].min()) <= 1.5 and abs(rows.max() + 1 - px[:, 1].max()) <= 1.5
    # and the centroid of kurl_msgs.geometry.target_in_image lies on the drawn vehicle's base
    centre, _, visible = geo.target_in_image(
        view.target_pos[None], np.array([h]), view.camera_pos[None], view.cam_to_world[None], np.array([view.zoom]), CAM
    )
    cx, cy = centre[0] + (CAM.image_width_px / 2, CAM.image_height_px / 2)
    assert visible[0] and cols.min() <= cx <= cols.max() + 1 and rows.min() <= cy <= rows.max() + 1


@pytest.mark.parametrize(
    ("zoom", "fields"),
    [
        (50.0, {}),
        (400.0, {}),
        (150.0, {"angular_rate_deg_s": 4.0, "blur_direction_deg": 30.0}),
        (150.0, {"defocus_px": 1.5, "visibility_m": 4000.0}),
        (10.0, {"aim_offset_deg": (6.0, 0.0)}),  # the horizon in view
    ],
)
def test_window_pixels_equal_the_full_frame(zoom: float, fields: dict) -> None:
    view = standoff_view(CFG, zoom, target_heading_deg=20.0, **fields)
    full = render_frame(view, CAM, np.random.default_rng(3))
    region = proposal_region(view, CAM)
    window = render_region(view, CAM, np.random.default_rng(3), region)
    crop = full[region.y0 : region.y1, region.x0 : region.x1]
    assert window.shape == crop.shape and window.dtype == np.uint8
    assert np.abs(window.astype(int) - crop).max() <= 1


@pytest.mark.parametrize("zoom", [20.0, 50.0, 150.0, 400.0])
def test_distractors_that_cannot_reach_the_frame_are_left_out_and_change_no_pixel(zoom: float) -> None:
    """The camera leaves a distractor unprojected when its every point lands outside the frame and the blur's border
    (sim_bridge.render.vehicle_images' `within`): frames and binned windows are the same as with every vehicle drawn."""
    rng = np.random.default_rng(int(zoom))
    left_out = 0
    for case in range(3):
        bearing = rng.uniform(0.0, 2.0 * math.pi, 4)
        distance = np.array([2.0, 12.0, 60.0, 300.0]) * rng.uniform(0.8, 1.2, 4)
        distractors = tuple(
            (float(d * math.cos(b)), float(d * math.sin(b)), float(rng.uniform(-3.0, 3.0)))
            for d, b in zip(distance, bearing)
        )
        view = standoff_view(
            CFG,
            zoom,
            bearing_deg=float(rng.uniform(0, 360)),
            target_heading_deg=40.0 * case,
            aim_offset_deg=tuple(rng.normal(0.0, 0.3, 2)),
            distractors=distractors,
        )
        camera = Camera(CAM)
        camera.expose(view, (17 * case, 29 * case))
        for binning in (1, 4):
            view_b, cam_b, rc_b = binned(view, CAM, DEFAULT_RENDER, binning)
            spread, region = psf(view_b, cam_b, rc_b), PixelRegion.full(cam_b)
            every = vehicle_images(view_b, cam_b, rc_b)  # nothing left out
            left_out += len(every) - len(vehicle_images(view_b, cam_b, rc_b, within=region.padded(spread.radius)))
            drawn_all = render_region(view_b, cam_b, None, region, rc_b, every, spread, (17 * case, 29 * case))
            assert np.array_equal(camera.frame(binning), drawn_all)
    if zoom >= 150.0:  # at high zoom most of them are far outside the view
        assert left_out > 0


def test_the_camera_reads_no_pixels_outside_its_sensor() -> None:
    camera = Camera(CAM)
    camera.expose(standoff_view(CFG, 100.0), (0, 0))
    assert camera.read(PixelRegion(0, 0, 8, 8)).shape == (8, 8)
    for region, binning in (
        (PixelRegion(-1, 0, 8, 8), 1),
        (PixelRegion(0, 0, CAM.image_width_px + 1, 8), 1),
        (PixelRegion(0, 0, 8, CAM.image_height_px // 4 + 1), 4),
    ):
        with pytest.raises(ValueError, match="not a region of the"):
            camera.read(region, binning)


def test_frames_are_deterministic_given_the_rng_and_noisy_across_draws() -> None:
    view = standoff_view(CFG, 100.0)
    a = render_frame(view, CAM, np.random.default_rng(1), window=64)
    b = render_frame(view, CAM, np.random.default_rng(1), window=64)
    rng = np.random.default_rng(1)
    c, d = render_frame(view, CAM, rng, window=64), render_frame(view, CAM, rng, window=64)
    assert a.shape == (64, 64) and np.array_equal(a, b)
    noise = (c.astype(float) - d) / math.sqrt(2.0)
    assert 1.5 < noise.std() < 5.0  # read + shot noise of a few DN


def test_full_frame_has_sky_above_the_horizon_and_ground_below() -> None:
    view = standoff_view(CFG, 10.0, aim_offset_deg=(6.0, 0.0))
    frame = render_frame(view, CAM, np.random.default_rng(0))
    assert frame.shape == (CAM.image_height_px, CAM.image_width_px)
    top, bottom = frame[:40].astype(float), frame[-40:].astype(float)
    assert top.mean() > bottom.mean() + 20  # bright haze/sky above, textured sand below
    assert bottom.std() > top.std()


def test_ground_albedo_is_the_macro_layer_sampled_bilinearly_at_the_vehicles_scale() -> None:
    macro, _ = render_textures(DEFAULT_RENDER)
    level = round(math.log2(BACKGROUND_FOOTPRINT_M / macro.texel_m))  # 4 m texels
    tile, to_texel = macro.levels[level], macro.to_texel[level]
    inverse = np.linalg.inv(to_texel)

    def world(u: float, v: float) -> tuple[float, float]:  # texel (column u, row v) -> (north, east)
        north, east, _ = inverse @ np.array([u, v, 1.0])
        return north, east

    points = [
        world(10.0, 20.0),
        world(10.5, 20.0),
        world(10.0, 20.5),
        world(10.0 + tile.shape[1], 20.0 - tile.shape[0]),
        world(tile.shape[1] - 0.5, 3.0),
    ]
    albedo = ground_albedo(np.array([p[0] for p in points]), np.array([p[1] for p in points]))
    value = tile.astype(np.float64) * macro.scale
    expected = [
        value[20, 10],
        (value[20, 10] + value[20, 11]) / 2,
        (value[20, 10] + value[21, 10]) / 2,
        value[20, 10],  # a whole tile away: the same ground
        (value[3, -1] + value[3, 0]) / 2,
    ]  # between the tile's last column and its first (it wraps)
    np.testing.assert_allclose(albedo, expected, rtol=1e-5)
    assert albedo.dtype == np.float32


def test_motion_blur_length_is_rate_times_exposure_times_focal() -> None:
    rc = RenderConfig()
    view = standoff_view(CFG, 400.0, angular_rate_deg_s=5.0, blur_direction_deg=0.0)
    streak = math.radians(5.0) * rc.exposure_s * float(geo.focal_px(400.0, CAM))
    kernel = psf(view, CAM, rc).kernel
    profile = kernel.sum(axis=0)
    x = np.arange(len(profile)) - len(profile) // 2
    second_moment = float((profile * x**2).sum())
    # a uniform streak of length L has variance L²/12; the optics Gaussian adds σ²
    assert second_moment == pytest.approx(streak**2 / 12 + rc.optics_sigma_px**2, rel=0.15)
    assert kernel.sum() == pytest.approx(1.0, abs=1e-5)


def test_saved_frames_are_the_rendered_frames_with_the_recognizer_window_drawn(tmp_path) -> None:
    views = [standoff_view(CFG, 50.0), standoff_view(CFG, 400.0, visibility_m=3000.0)]
    paths = save_frames(views, tmp_path, CAM, np.random.default_rng(0))
    rng = np.random.default_rng(0)  # the same noise draws as save_frames made
    assert [p.name for p in paths] == ["frame_000_50x.png", "frame_001_400x.png"]
    for view, path in zip(views, paths):
        image = cv2.imread(str(path))
        frame = render_frame(view, CAM, rng)
        region = proposal_region(view, CAM)
        assert image.shape == (CAM.image_height_px, CAM.image_width_px, 3)
        # the window's outline in the box colour, around the vehicle's projection
        x0, y0, x1, y1 = region.x0, region.y0, region.x1 - 1, region.y1 - 1
        outline = np.concatenate(
            [image[y0, x0 : x1 + 1], image[y1, x0 : x1 + 1], image[y0 : y1 + 1, x0], image[y0 : y1 + 1, x1]]
        )
        assert (outline == (0, 200, 255)).all()
        # below the label and away from the box, the pixels are the camera's, grey
        rows = slice(max(y1 + 2, 40), CAM.image_height_px)
        assert (image[rows, :, 0] == frame[rows]).all() and (image[rows, :, 1] == frame[rows]).all()


# -- the recognizer ----------------------------------------------------------------------------------------------
def test_ttpf_is_the_johnson_transfer_function() -> None:
    assert johnson_ttpf(4.0, 4.0) == pytest.approx(0.5)
    assert johnson_ttpf(8.0, 4.0) == pytest.approx(2.0**4.1 / (1 + 2.0**4.1))
    assert johnson_ttpf(0.0, 4.0) == 0.0


def test_default_start_is_about_the_papers_probability() -> None:
    p = mean_p(CAM.zoom_start)  # 50x, aimed at the vehicle, 1.5 km
    assert 0.1 <= p <= 0.2  # the paper reports 0.124


def test_400x_centred_is_recognised() -> None:
    recognizer = Recognizer(CAM)
    rng = np.random.default_rng(0)
    for i, heading in enumerate(HEADINGS):
        view = standoff_view(CFG, 400.0, bearing_deg=37.0 * i, target_heading_deg=heading)
        assert recognition_prob(view, CAM, rng, recognizer) >= 0.9


def test_more_pixels_on_target_raise_p() -> None:
    ps = [mean_p(z) for z in (25.0, 50.0, 100.0, 200.0)]
    assert all(a < b for a, b in itertools.pairwise(ps)), ps
    # the same pixels from farther away and closer in: range matters as zoom does
    assert mean_p(100.0, slant_range_m=2200.0) < mean_p(100.0) < mean_p(100.0, slant_range_m=1000.0)


def test_blur_lowers_p() -> None:
    sharp = mean_p(150.0)
    assert mean_p(150.0, angular_rate_deg_s=6.0) < sharp - 0.1  # motion blur during the exposure
    assert mean_p(150.0, defocus_px=2.0) < sharp - 0.1


def test_haze_lowers_p() -> None:
    assert mean_p(100.0, visibility_m=3000.0) < mean_p(100.0, visibility_m=20000.0) - 0.1


def test_target_not_in_the_image_gives_zero() -> None:
    rng = np.random.default_rng(0)
    off = standoff_view(CFG, 50.0, aim_offset_deg=(0.0, 15.0))  # 15° away, the half field of view is 10°
    assert vehicle_image(off, CAM) is not None and not vehicle_image(off, CAM).centre_in_image(CAM)
    assert proposal_region(off, CAM) is None
    assert recognition_prob(off, CAM, rng) == 0.0
    behind = standoff_view(CFG, 50.0, aim_offset_deg=(0.0, 180.0))
    assert recognition_prob(behind, CAM, rng) == 0.0


def test_the_recognizer_reads_pixels() -> None:
    recognizer = Recognizer(CAM)
    view = standoff_view(CFG, 150.0)
    region = proposal_region(view, CAM)
    crop = render_region(view, CAM, np.random.default_rng(0), region)
    p = recognizer.probability(crop)
    assert p > 0.5
    # the same pixels blurred, or with their contrast crushed under fresh sensor noise, or noise alone: changes the
    # state vector would not show
    assert recognizer.probability(cv2.GaussianBlur(crop, (0, 0), 2.0)) < p - 0.3
    sensor = np.random.default_rng(1).normal(0.0, 3.0, crop.shape)
    flat = (128 + (crop.astype(float) - crop.mean()) * 0.1 + sensor).clip(0, 255).astype(np.uint8)
    assert recognizer.probability(flat) < p - 0.3
    noise = (128 + sensor).clip(0, 255).astype(np.uint8)
    assert recognizer.probability(noise) < 0.05
    # a BGR frame reads like its gray version
    bgr = cv2.cvtColor(crop, cv2.COLOR_GRAY2BGR)
    assert recognizer.probability(bgr) == pytest.approx(p, abs=1e-6)
