"""Camera frames rendered with OpenCV from the simulator's state: what the gimbal camera sees.

The image formation chain, in physical order:

1. Scene radiance on the ground plane: a procedural desert lit by a fixed sun. Two periodic albedo textures in
   world metres, generated once from a fixed seed: a macro layer (1 m texels, 2 km period: sand patches and dirt
   tracks) and a micro layer (5 cm texels, 200 m period: sand grain and ripples, dark shrubs). Every pixel's ray
   meets the ground plane (the pixel → ground map is a homography, so the textures are sampled by
   `cv2.warpPerspective`), at the mipmap level that matches the pixel's ground footprint, blended between levels
   per pixel (trilinear): a large pixel averages the fine detail away instead of aliasing it.
2. The vehicle: a 4.5 × 1.8 × 1.5 m box at the target's pose and heading with shaded faces, windscreen, rear and
   side windows, and its shadow on the ground; polygons from kurl_msgs.geometry's projection, rasterised
   supersampled (4×4 while the vehicle spans a few pixels, 2×2 or 1 when it is large) so that partial pixels get
   their true coverage.
3. Atmosphere (Koschmieder): L·t + A·(1 − t) with t = exp(−3.912·range/visibility) per pixel, A the airlight.
4. Optics and motion: PSF = diffraction/aberration Gaussian ⊗ defocus disk ⊗ motion streak of length
   angular_rate · exposure · focal_px along the image-motion direction.
5. Sensor: shot and read noise, 8-bit quantisation.

Per-step path: only a window of the frame is rendered (the recognizer's region around the target). Every stage is
a function of absolute pixel coordinates (the texture sampling, the supersampling grid, the per-pixel haze and
mipmap level, the noise field read at a per-frame offset of a fixed noise tile), and the window is padded by the PSF
radius before blurring, so a window's pixels equal the same pixels of the full frame (tests check it).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from kurl_msgs import geometry as geo
from kurl_msgs.config import CameraConfig, KurlConfig, TargetConfig
from sim_bridge.array_cache import cached_arrays, entry_key

KOSCHMIEDER = 3.912  # ln(1/0.02): the visibility is the range at which contrast falls to 2 %
NOISE_TILE_PX = 1024
# wrap-around margin of the texture tiles: a window whose texels lie within it is warped without border handling
# (a wrapping border doubles the warp's cost); windows span about as many texels as pixels at their mipmap level
TEXTURE_MARGIN = 192


@dataclass(frozen=True)
class CameraView:
    """What the renderer needs for one frame (NED world, metres; the simulator fills it each step)."""

    camera_pos: np.ndarray  # [3] NED
    cam_to_world: np.ndarray  # [3, 3] camera → world (kurl_msgs.geometry.camera_to_world, vibration included)
    zoom: float
    angular_rate_deg_s: float  # line-of-sight rate during the exposure (motion blur)
    target_pos: np.ndarray  # [3] NED, on the ground
    target_heading_rad: float
    visibility_m: float = 12_000.0  # meteorological visibility (haze)
    defocus_px: float = 0.0  # blur-circle radius left by the autofocus
    blur_direction_deg: float = 0.0  # image-plane direction of the motion streak (0: along +x)
    target_size_m: tuple[float, float] = (TargetConfig.length_m, TargetConfig.width_m)
    # other vehicles on the ground, the target's size: (north m, east m, heading rad) each
    distractors: tuple[tuple[float, float, float], ...] = ()


@dataclass(frozen=True)
class RenderConfig:
    """Scene, optics and sensor constants (not part of the shared config: only the renderer uses them)."""

    exposure_s: float = 0.004
    optics_sigma_px: float = 0.55  # diffraction + aberrations, Gaussian σ
    airlight: float = 0.80  # radiance of the haze (and the sky), same units as the scene
    sun_elevation_deg: float = 55.0
    sun_azimuth_deg: float = 150.0
    ambient: float = 0.30  # sky light fraction: what remains in shadow
    sand_albedo: float = 0.55
    track_albedo: float = 0.63  # compacted sand of dirt tracks is brighter
    shrub_albedo: float = 0.22
    vehicle_albedo: float = 0.22
    glass_albedo: float = 0.04
    vehicle_height_m: float = 1.5
    read_noise_dn: float = 1.5
    shot_noise_dn_per_dn: float = 0.05  # photon-noise variance per DN of signal
    supersample: int = 4
    texture_seed: int = 20240611
    # albedo textures: (feature size m, amplitude as a fraction of the sand albedo) per value-noise octave
    macro_texel_m: float = 1.0
    macro_tile_px: int = 2048
    macro_octaves: tuple[tuple[float, float], ...] = ((64.0, 0.10), (16.0, 0.07), (4.0, 0.05))
    track_feature_m: float = 32.0  # dirt tracks: the band |n| < track_half_width around a smooth field's zero contour
    track_half_width: float = 0.08  # in units of the field's σ: about 2 m wide
    micro_texel_m: float = 0.05
    micro_tile_px: int = 4096
    micro_octaves: tuple[tuple[float, float], ...] = ((0.8, 0.05), (0.2, 0.04), (0.1, 0.03))
    shrub_feature_m: float = 1.6
    shrub_threshold: float = 2.1  # shrubs where the shrub field exceeds this many σ (about 2 % of the ground)


DEFAULT_RENDER = RenderConfig()


@dataclass(frozen=True)
class PixelRegion:
    """A rectangle of the image in absolute pixel indices, half-open: columns x0..x1-1, rows y0..y1-1."""

    x0: int
    y0: int
    x1: int
    y1: int

    @property
    def width(self) -> int:
        return self.x1 - self.x0

    @property
    def height(self) -> int:
        return self.y1 - self.y0

    def padded(self, pad: int) -> PixelRegion:
        return PixelRegion(self.x0 - pad, self.y0 - pad, self.x1 + pad, self.y1 + pad)

    def clipped(self, cam: CameraConfig) -> PixelRegion:
        return PixelRegion(
            max(self.x0, 0), max(self.y0, 0), min(self.x1, cam.image_width_px), min(self.y1, cam.image_height_px)
        )

    @classmethod
    def full(cls, cam: CameraConfig) -> PixelRegion:
        return cls(0, 0, cam.image_width_px, cam.image_height_px)


# -- fixed random fields (the world's texture and the sensor's noise are the same in every process) -------------
@lru_cache(maxsize=4)
def _sensor_noise_tile(seed: int) -> np.ndarray:
    """White unit-σ Gaussian noise, read at a random offset per frame (so windows and full frames agree)."""
    tile = np.random.default_rng(seed).standard_normal((NOISE_TILE_PX, NOISE_TILE_PX)).astype(np.float32)
    tile.setflags(write=False)
    return tile


def _periodic_noise(rng: np.random.Generator, tile_px: int, texel_m: float, feature_m: float) -> np.ndarray:
    """Zero-mean, unit-σ smooth random field on a periodic tile: Gaussian values on a grid of `feature_m`
    spacing (rounded to divide the tile), bicubically interpolated with wrap-around."""
    grid = max(2, min(tile_px, 2 ** round(math.log2(tile_px * texel_m / feature_m))))
    factor = tile_px // grid
    pad = 3
    values = np.pad(rng.standard_normal((grid, grid)).astype(np.float32), pad, mode="wrap")
    up = cv2.resize(values, ((grid + 2 * pad) * factor,) * 2, interpolation=cv2.INTER_CUBIC)
    field = up[pad * factor : pad * factor + tile_px, pad * factor : pad * factor + tile_px]
    return (field - field.mean()) / field.std()


@dataclass(frozen=True)
class GroundTexture:
    """A periodic ground layer and its mipmap: level l has texels of 2^l · texel_m (2×2 box averages)."""

    texel_m: float
    levels: tuple[np.ndarray, ...]  # uint8
    scale: float  # layer value = uint8 · scale
    angle_rad: float  # placement in the world, so the two layers' grids don't align
    offset_texels: tuple[float, float]
    to_texel: tuple[np.ndarray, ...]  # per level: ground (north, east, 1) → texel coordinates (x, y, 1)
    padded: tuple[np.ndarray, ...]  # each level with TEXTURE_MARGIN texels of its own wrap-around on every side

    @classmethod
    def from_level(
        cls, level0: np.ndarray, texel_m: float, scale: float, angle_rad: float, offset_texels: tuple[float, float]
    ) -> GroundTexture:
        """The texture of a quantised tile (`quantised`), its mipmap built here."""
        levels = [level0]
        while levels[-1].shape[0] > 4:  # (4 texels: the coarsest level, a near-uniform average)
            levels.append(cv2.resize(levels[-1], None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA))
        c, s = math.cos(angle_rad) / texel_m, math.sin(angle_rad) / texel_m
        to_texel = []
        for i in range(len(levels)):
            k = 0.5**i  # level-0 texel coordinate u ↦ (u + 0.5)·2^−l − 0.5 at level l
            to_texel.append(
                np.array(
                    [
                        [c * k, s * k, (offset_texels[0] + 0.5) * k - 0.5],
                        [-s * k, c * k, (offset_texels[1] + 0.5) * k - 0.5],
                        [0.0, 0.0, 1.0],
                    ]
                )
            )
        padded = tuple(np.pad(level, TEXTURE_MARGIN, mode="wrap") for level in levels)
        for level in padded:
            level.setflags(write=False)
        # the tiles themselves are views into their padded copies (one copy of the texels in memory)
        tiles = tuple(level[TEXTURE_MARGIN:-TEXTURE_MARGIN, TEXTURE_MARGIN:-TEXTURE_MARGIN] for level in padded)
        return cls(texel_m, tiles, scale, angle_rad, offset_texels, tuple(to_texel), padded)


def quantised(values: np.ndarray, scale: float) -> np.ndarray:
    """A layer's values as its uint8 texels (value = texel · scale)."""
    return np.clip(np.rint(values / scale), 0, 255).astype(np.uint8)


def _textures(rc: RenderConfig) -> tuple[GroundTexture, GroundTexture]:
    """(macro: sand albedo with patches and tracks; micro: multiplicative grain, ripples and shrubs), built once per
    scene: configurations that differ only in optics or sensor (a binned readout) share them."""
    return _scene_textures(_scene_of(rc))


@lru_cache(maxsize=32)
def _scene_of(rc: RenderConfig) -> RenderConfig:
    """The scene's part of a configuration (the textures depend on nothing else)."""
    return dataclasses.replace(rc, exposure_s=0.0, optics_sigma_px=0.0, read_noise_dn=0.0, shot_noise_dn_per_dn=0.0)


_MACRO_SCALE, _MICRO_SCALE = 1.0 / 255.0, 2.0 / 255.0


@lru_cache(maxsize=2)
def _scene_textures(rc: RenderConfig) -> tuple[GroundTexture, GroundTexture]:
    key = entry_key(repr(rc), (_texture_tiles, _periodic_noise, quantised))
    tiles = cached_arrays("scene-textures", key, lambda: _texture_tiles(rc))
    macro = GroundTexture.from_level(tiles["macro"], rc.macro_texel_m, _MACRO_SCALE, 0.3, (17.3, 5.1))
    micro = GroundTexture.from_level(tiles["micro"], rc.micro_texel_m, _MICRO_SCALE, 1.1, (901.7, 2333.3))
    return macro, micro


def _texture_tiles(rc: RenderConfig) -> dict[str, np.ndarray]:
    """The two layers' level-0 texels (the random fields: the costly part, cached on disk by sim_bridge.array_cache)."""
    rng = np.random.default_rng(rc.texture_seed)
    n, t = rc.macro_tile_px, rc.macro_texel_m
    sand = 1.0 + sum(a * _periodic_noise(rng, n, t, size) for size, a in rc.macro_octaves)
    albedo = rc.sand_albedo * sand
    track = np.clip(1.0 - np.abs(_periodic_noise(rng, n, t, rc.track_feature_m)) / rc.track_half_width, 0.0, 1.0)
    albedo += (rc.track_albedo - albedo) * track
    n, t = rc.micro_tile_px, rc.micro_texel_m
    grain = 1.0 + sum(a * _periodic_noise(rng, n, t, size) for size, a in rc.micro_octaves)
    cover = np.clip((_periodic_noise(rng, n, t, rc.shrub_feature_m) - rc.shrub_threshold) * 3.0, 0.0, 1.0)
    factor = grain * (1.0 - cover) + cover * (rc.shrub_albedo / rc.sand_albedo)
    return {"macro": quantised(albedo, _MACRO_SCALE), "micro": quantised(factor, _MICRO_SCALE)}


# -- geometry of the frame ---------------------------------------------------------------------------------------
def _sun_direction(rc: RenderConfig) -> np.ndarray:
    """Unit vector towards the sun, NED."""
    el, az = math.radians(rc.sun_elevation_deg), math.radians(rc.sun_azimuth_deg)
    return np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), -math.sin(el)])


def _ground_irradiance(rc: RenderConfig) -> float:
    return rc.ambient + (1.0 - rc.ambient) * math.sin(math.radians(rc.sun_elevation_deg))


@dataclass(frozen=True)
class _VehicleModel:
    """The vehicle in its own axes (forward, right, up; metres): every point that is drawn, and which polygons
    belong to which face. Built once per vehicle size."""

    points: np.ndarray  # [P, 3]: 8 box corners, then face quads and their windows (4 points each)
    normals: np.ndarray  # [5, 3] outward face normals
    face_centres: np.ndarray  # [5, 3]
    polygons: tuple[tuple[int, int, bool], ...]  # (face, first point, is glass) per quad, in drawing order


_FACE_CORNERS = ((0, 1, 5, 4), (2, 3, 7, 6), (1, 2, 6, 5), (3, 0, 4, 7), (4, 5, 6, 7))  # front rear right left top
_FACE_NORMALS = ((1.0, 0.0, 0.0), (-1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, -1.0, 0.0), (0.0, 0.0, 1.0))
_TOP, _SIDES = 4, (2, 3)


@lru_cache(maxsize=16)
def _vehicle_model(length: float, width: float, height: float) -> _VehicleModel:
    corners = np.array(
        [
            [x, y, z]
            for z in (0.0, height)
            for x, y in (
                (length / 2, -width / 2),
                (length / 2, width / 2),
                (-length / 2, width / 2),
                (-length / 2, -width / 2),
            )
        ]
    )
    points = [corners]
    polygons = []
    for face, idx in enumerate(_FACE_CORNERS):
        quad = corners[list(idx)]
        polygons.append((face, sum(len(p) for p in points), False))
        points.append(quad)
        for window in _windows(face, quad):
            polygons.append((face, sum(len(p) for p in points), True))
            points.append(window)
    centres = np.array([corners[list(idx)].mean(axis=0) for idx in _FACE_CORNERS])
    return _VehicleModel(np.concatenate(points), np.array(_FACE_NORMALS), centres, tuple(polygons))


def _windows(face: int, quad: np.ndarray) -> list[np.ndarray]:
    """Glass on a face: windscreen and rear window on the roof, a window band on each side (the heading shows).

    `quad` is the face's corners in the order of _FACE_CORNERS."""

    def lerp(a: np.ndarray, b: np.ndarray, t: float) -> np.ndarray:
        return a + (b - a) * t

    if face == _TOP:  # front-left, front-right, rear-right, rear-left
        fl, fr, rr, rl = quad

        def band(t0: float, t1: float) -> np.ndarray:  # fractions from the front along the roof, sides inset
            a, b = lerp(fl, rl, t0), lerp(fr, rr, t0)
            c, d = lerp(fr, rr, t1), lerp(fl, rl, t1)
            return np.array([lerp(a, b, 0.08), lerp(a, b, 0.92), lerp(d, c, 0.92), lerp(d, c, 0.08)])

        return [band(0.18, 0.36), band(0.80, 0.90)]
    if face in _SIDES:  # bottom edge quad[0] → quad[1], top edge quad[3] → quad[2]
        b0, b1, t1, t0 = quad
        lo0, lo1 = lerp(b0, t0, 0.55), lerp(b1, t1, 0.55)
        hi0, hi1 = lerp(b0, t0, 0.9), lerp(b1, t1, 0.9)
        return [np.array([lerp(lo0, lo1, 0.2), lerp(lo0, lo1, 0.8), lerp(hi0, hi1, 0.8), lerp(hi0, hi1, 0.2)])]
    return []


def _vehicle_axes(heading_rad: float) -> np.ndarray:
    """Rows: the vehicle's forward, right and up axes in NED."""
    c, s = math.cos(heading_rad), math.sin(heading_rad)
    return np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, -1.0]])


def _to_pixels(points: np.ndarray, view: CameraView, cam: CameraConfig) -> tuple[np.ndarray, np.ndarray]:
    """World points [K, 3] → absolute pixel coordinates [K, 2] (continuous; pixel i spans [i, i+1)) and in-front."""
    pc = geo.world_to_camera(points[None], view.camera_pos[None], view.cam_to_world[None])
    offset, front = geo.project(pc, np.array([view.zoom]), cam)
    px = offset[0]
    px += (cam.image_width_px / 2.0, cam.image_height_px / 2.0)
    return px, front[0]


@dataclass(frozen=True)
class VehicleImage:
    """The vehicle as drawn, in absolute pixel coordinates: visible faces and windows as (polygon [K, 2],
    radiance) in drawing order, its convex silhouette, the outline of its shadow with its own base, its bounding
    box (x0, y0, x1, y1, vehicle and shadow) and the target position (the centroid of kurl_msgs.geometry)."""

    polygons: tuple[tuple[np.ndarray, float], ...]
    outline: np.ndarray
    shadow: np.ndarray
    centre: np.ndarray
    bbox: tuple[float, float, float, float]

    def centre_in_image(self, cam: CameraConfig) -> bool:
        """kurl_msgs.geometry.in_image's rule for the centroid: |offset from the image centre| ≤ half the size."""
        return bool(
            abs(self.centre[0] - cam.image_width_px / 2.0) <= cam.image_width_px / 2.0
            and abs(self.centre[1] - cam.image_height_px / 2.0) <= cam.image_height_px / 2.0
        )


@lru_cache(maxsize=8)
def _sun(rc: RenderConfig) -> tuple[np.ndarray, np.ndarray]:
    """(unit vector towards the sun, the ground offset of a roof corner's shadow)."""
    sun = _sun_direction(rc)
    return sun, (rc.vehicle_height_m / sun[2]) * sun  # sun[2] < 0: the shadow falls away from the sun


def vehicle_image(view: CameraView, cam: CameraConfig, rc: RenderConfig = DEFAULT_RENDER) -> VehicleImage | None:
    """Project the target vehicle, its glass and its shadow (one batched projection); None if behind the camera."""
    return vehicle_image_at(view, cam, view.target_pos, view.target_heading_rad, rc)


def vehicle_images(
    view: CameraView,
    cam: CameraConfig,
    rc: RenderConfig = DEFAULT_RENDER,
    distractors_only: bool = False,
    within: PixelRegion | None = None,
) -> list[VehicleImage]:
    """Every vehicle of the view in front of the camera: the target first (when it is), then the distractors.

    `within`: the pixels that will be drawn; a distractor that surely draws none of them is left out unprojected (the
    drawing would skip it: at high zoom most are far outside the view, and projecting one costs more than the bound)."""
    images = [] if distractors_only else [vehicle_image(view, cam, rc)]
    reach = _vehicle_reach_m(*view.target_size_m, rc)
    images += [
        vehicle_image_at(view, cam, np.array([n, e, 0.0]), h, rc)
        for n, e, h in view.distractors
        if within is None or not _surely_outside((n, e, 0.0), reach, view, cam, within)
    ]
    return [v for v in images if v is not None]


@lru_cache(maxsize=16)
def _vehicle_reach_m(length: float, width: float, rc: RenderConfig) -> float:
    """How far from its ground position any point drawn for a vehicle can be: a box corner, or its shadow's."""
    _, shadow_offset = _sun(rc)
    return math.sqrt((length / 2) ** 2 + (width / 2) ** 2 + rc.vehicle_height_m**2) + float(
        np.linalg.norm(shadow_offset)
    )


def _surely_outside(
    position: tuple[float, float, float], reach_m: float, view: CameraView, cam: CameraConfig, region: PixelRegion
) -> bool:
    """Whether every point within `reach_m` of `position` projects more than a few pixels outside `region` (False when
    the ball comes near the camera's plane: the projection decides). Each camera coordinate of a point in the ball is
    within reach_m of the centre's, which bounds the point's image coordinates; a vehicle's drawn box spans its points
    and one pixel more."""
    cx, cy, cz = view.camera_pos.tolist()
    x, y, z = geo.camera_coordinates_of_one(
        (position[0] - cx, position[1] - cy, position[2] - cz), view.cam_to_world.tolist()
    )
    near, far = z - reach_m, z + reach_m
    if near <= 1.0:
        return False
    f, margin = geo.focal_px_of_one(view.zoom, cam), 4.0

    def span(c: float, centre_px: float) -> tuple[float, float]:
        lo, hi = c - reach_m, c + reach_m  # the extremes of c / depth over the ball
        return centre_px + f * lo / (far if lo >= 0 else near), centre_px + f * hi / (near if hi >= 0 else far)

    (u0, u1), (v0, v1) = span(x, cam.image_width_px / 2.0), span(y, cam.image_height_px / 2.0)
    return (u1 < region.x0 - margin or u0 > region.x1 + margin or v1 < region.y0 - margin
            or v0 > region.y1 + margin)  # fmt: skip


def vehicle_image_at(
    view: CameraView, cam: CameraConfig, position: np.ndarray, heading_rad: float, rc: RenderConfig = DEFAULT_RENDER
) -> VehicleImage | None:
    """Project a vehicle of the target's size at `position` (NED, on the ground) and `heading_rad`."""
    model = _vehicle_model(*view.target_size_m, rc.vehicle_height_m)
    axes = _vehicle_axes(heading_rad)
    base = np.asarray(position, np.float64)
    sun, shadow_offset = _sun(rc)
    world = model.points @ axes + base
    n = len(world)
    # the roof corners cast along −sun onto the ground; the base of the box is its own shadow
    px, front = _to_pixels(np.concatenate([world, world[4:8] + shadow_offset, base[None]]), view, cam)
    if not front.all():
        return None
    normals = model.normals @ axes
    facing = ((view.camera_pos - base - model.face_centres @ axes) * normals).sum(axis=1) > 0
    light = (rc.ambient + (1.0 - rc.ambient) * np.maximum(normals @ sun, 0.0)).tolist()
    facing = facing.tolist()
    polys = tuple(
        (px[first : first + 4], (rc.glass_albedo if glass else rc.vehicle_albedo) * light[face])
        for face, first, glass in model.polygons
        if facing[face]
    )
    outline = cv2.convexHull(px[:8].astype(np.float32))[:, 0, :].astype(np.float64)
    shadow = cv2.convexHull(np.concatenate([px[:4], px[n : n + 4]]).astype(np.float32))[:, 0, :].astype(np.float64)
    lo, hi = px[: n + 4].min(axis=0), px[: n + 4].max(axis=0)  # every point drawn, the shadow's included
    return VehicleImage(polys, outline, shadow, px[n + 4], (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])))


def _ground_homography(view: CameraView, cam: CameraConfig, region: PixelRegion) -> np.ndarray:
    """H [3, 3]: region pixel (col, row, 1) → ground (north, east, 1) up to scale (rays above the horizon: w ≤ 0)."""
    f = geo.focal_px_of_one(view.zoom, cam)
    # pixel centre (i + 0.5) relative to the image centre, divided by f: the camera ray (x, y, 1)
    k_inv = np.array(
        [
            [1.0 / f, 0.0, (region.x0 + 0.5 - cam.image_width_px / 2.0) / f],
            [0.0, 1.0 / f, (region.y0 + 0.5 - cam.image_height_px / 2.0) / f],
            [0.0, 0.0, 1.0],
        ]
    )
    ray = view.cam_to_world @ k_inv  # world ray direction (unnormalised) as a linear function of (col, row, 1)
    height = -float(view.camera_pos[2])  # above the ground plane z = 0
    # ground point = cam + (height / ray_z) · ray  →  homogeneous (cam_n·ray_z + height·ray_n, ..., ray_z)
    cn, ce = float(view.camera_pos[0]), float(view.camera_pos[1])
    return np.array([cn * ray[2] + height * ray[0], ce * ray[2] + height * ray[1], ray[2]])


@dataclass(frozen=True)
class PointSpreadFunction:
    """Optics Gaussian ⊗ defocus disk ⊗ motion streak, applied as three filters (each small: a streak at an angle
    is kept to its own bounding box, the Gaussian is separable), which is several times faster than one dense
    kernel. `radius` is the half-size of their combined support, the padding a window needs."""

    sigma_px: float
    streak: np.ndarray | None
    disk: np.ndarray | None
    radius: int

    def apply(self, image: np.ndarray) -> np.ndarray:
        out = image
        for kernel in (self.streak, self.disk):
            if kernel is not None:
                out = cv2.filter2D(out, -1, kernel, borderType=cv2.BORDER_REPLICATE)
        r = math.ceil(3.0 * self.sigma_px)
        return cv2.GaussianBlur(out, (2 * r + 1, 2 * r + 1), self.sigma_px, borderType=cv2.BORDER_REPLICATE)

    @property
    def kernel(self) -> np.ndarray:
        """The combined kernel [2·radius + 1, 2·radius + 1] (for inspection; rendering uses `apply`)."""
        delta = np.zeros((2 * self.radius + 1,) * 2, np.float32)
        delta[self.radius, self.radius] = 1.0
        return self.apply(delta)


def psf(view: CameraView, cam: CameraConfig, rc: RenderConfig = DEFAULT_RENDER) -> PointSpreadFunction:
    """The PSF of this frame: the streak is angular_rate · exposure · focal_px long, along blur_direction_deg."""
    streak_px = abs(math.radians(view.angular_rate_deg_s)) * rc.exposure_s * geo.focal_px_of_one(view.zoom, cam)
    return _psf(
        round(streak_px * 4) / 4,
        float(round(view.blur_direction_deg % 180.0)),
        round(view.defocus_px * 4) / 4,
        rc.optics_sigma_px,
        rc.supersample,
    )


def _supersampled_shape(radius: int, ss: int, draw) -> np.ndarray:
    """Rasterise a shape centred in a (2·radius + 1)² kernel at ss× resolution, box-average, normalise."""
    size = 2 * radius + 1
    big = np.zeros((size * ss, size * ss), np.float32)
    draw(big, (size * ss / 2.0 - 0.5) * 16)  # the centre in the supersampled grid, 4 fractional bits
    kernel = cv2.resize(big, (size, size), interpolation=cv2.INTER_AREA)
    return kernel / kernel.sum()


@lru_cache(maxsize=512)
def _psf(streak_px: float, direction_deg: float, defocus_px: float, sigma_px: float, ss: int) -> PointSpreadFunction:
    streak = disk = None
    radius = math.ceil(3.0 * sigma_px)
    if streak_px >= 0.25:  # rasterised supersampled, so that sub-pixel lengths count
        d = np.array([math.cos(math.radians(direction_deg)), math.sin(math.radians(direction_deg))]) * streak_px / 2
        r = math.ceil(streak_px / 2 + 0.5)

        def line(big: np.ndarray, c: float) -> None:
            a, b = (np.array([c, c]) - d * ss * 16).round(), (np.array([c, c]) + d * ss * 16).round()
            cv2.line(big, (int(a[0]), int(a[1])), (int(b[0]), int(b[1])), 1.0, ss, cv2.LINE_8, 4)

        full = _supersampled_shape(r, ss, line)
        rows, cols = np.nonzero(full > 1e-6)
        ry, rx = int(np.abs(rows - r).max()), int(np.abs(cols - r).max())  # crop to the streak, centred
        streak = np.ascontiguousarray(full[r - ry : r + ry + 1, r - rx : r + rx + 1])
        radius += max(rx, ry)
    if defocus_px >= 0.25:
        r = math.ceil(defocus_px)

        def circle(big: np.ndarray, c: float) -> None:
            cv2.circle(big, (round(c), round(c)), round(defocus_px * ss * 16), 1.0, -1, cv2.LINE_8, 4)

        disk = _supersampled_shape(r, ss, circle)
        radius += r
    for k in (streak, disk):
        if k is not None:
            k.setflags(write=False)
    return PointSpreadFunction(sigma_px, streak, disk, radius)


# -- the scene ---------------------------------------------------------------------------------------------------
def _warp_level(texture: GroundTexture, level: int, h_ground: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Mip level `level` sampled at every pixel's ground point (bilinear, wrapped): uint8 texel values as float32."""
    tile = texture.levels[level]
    period = float(tile.shape[0])
    h = texture.to_texel[level] @ h_ground
    (a, b, c), (d, e, f), (g, k, m) = h.tolist()
    rows, cols = shape
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    cx, cy = cols / 2.0, rows / 2.0
    w = g * cx + k * cy + m
    if w > 1e-12:
        # keep texel coordinates small (the warp works in 16-bit fixed point): shift by whole periods of the tile,
        # so that the region's centre falls in [0, period)
        su = math.floor((a * cx + b * cy + c) / w / period) * period
        sv = math.floor((d * cx + e * cy + f) / w / period) * period
        inside = True
        for x, y in ((0.0, 0.0), (cols - 1.0, 0.0), (0.0, rows - 1.0), (cols - 1.0, rows - 1.0)):
            wc = g * x + k * y + m
            if wc <= 1e-12:
                inside = False
                break
            u, v = (a * x + b * y + c) / wc - su, (d * x + e * y + f) / wc - sv
            inside = inside and min(u, v) > 1.0 - TEXTURE_MARGIN and max(u, v) < period + TEXTURE_MARGIN - 2.0
        if inside:  # the region's texels lie within the wrap-padded copy: no border handling, twice as fast
            h[0] += (TEXTURE_MARGIN - su) * h[2]
            h[1] += (TEXTURE_MARGIN - sv) * h[2]
            out = cv2.warpPerspective(
                texture.padded[level], h, (cols, rows), flags=flags, borderMode=cv2.BORDER_REPLICATE
            )
            return out.astype(np.float32)
        h[0] -= su * h[2]
        h[1] -= sv * h[2]
    out = cv2.warpPerspective(tile, h, (cols, rows), flags=flags, borderMode=cv2.BORDER_WRAP)
    return out.astype(np.float32)


def sample_texture(
    texture: GroundTexture,
    h_ground: np.ndarray,
    log2_footprint: np.ndarray,
    log2_footprint_range: tuple[float, float] | None = None,
) -> np.ndarray:
    """Trilinear mipmap sampling: each pixel blends the two levels around log2(footprint / texel).

    Returns raw texel values (multiply by texture.scale); `log2_footprint_range` is (min, max) when known."""
    top = len(texture.levels) - 1
    offset = math.log2(texture.texel_m)
    fmin, fmax = log2_footprint_range or (float(log2_footprint.min()), float(log2_footprint.max()))
    lo = min(max(math.floor(fmin - offset), 0), top)
    hi = min(max(math.ceil(fmax - offset), 0), top)
    shape = log2_footprint.shape
    if lo == hi:
        return _warp_level(texture, lo, h_ground, shape)
    lam = log2_footprint - np.float32(offset)
    if fmin - offset < lo or fmax - offset > hi:
        lam = np.clip(lam, lo, hi)
    if hi == lo + 1:
        a, b = _warp_level(texture, lo, h_ground, shape), _warp_level(texture, hi, h_ground, shape)
        b -= a
        b *= lam - np.float32(lo)
        b += a
        return b
    out = np.zeros(shape, np.float32)
    for level in range(lo, hi + 1):
        weight = np.maximum(1.0 - np.abs(lam - np.float32(level)), 0.0)
        if float(weight.max()) > 0.0:
            out += weight * _warp_level(texture, level, h_ground, shape)
    return out


def _ground_radiance(h_ground: np.ndarray, log2_footprint: np.ndarray, rc: RenderConfig) -> np.ndarray:
    macro, micro = _textures(rc)
    span = (float(log2_footprint.min()), float(log2_footprint.max()))
    radiance = sample_texture(macro, h_ground, log2_footprint, span)
    radiance *= sample_texture(micro, h_ground, log2_footprint, span)
    radiance *= np.float32(macro.scale * micro.scale * _ground_irradiance(rc))
    return radiance


BACKGROUND_FOOTPRINT_M = 4.0  # about a vehicle's length: the ground its blob is told apart from


def ground_albedo(
    north_m: np.ndarray,
    east_m: np.ndarray,
    rc: RenderConfig = DEFAULT_RENDER,
    footprint_m: float = BACKGROUND_FOOTPRINT_M,
) -> np.ndarray:
    """The ground's albedo [N] float32 at world points (north_m, east_m [N] each): the macro layer (the sand, its
    darker and lighter patches, the tracks) averaged over `footprint_m` (the mip level of that texel size, bilinear,
    wrapped), what the frames render there. The micro layer (grain, ripples, shrubs) averages to about one over a
    vehicle's size and is left out. A dark vehicle on a dark patch has little contrast: where the camera's tracker
    loses it, and for as long as it drives there."""
    macro, _ = _textures(rc)
    level = min(max(round(math.log2(footprint_m / macro.texel_m)), 0), len(macro.levels) - 1)
    rows, cols = macro.levels[level].shape
    padded = macro.padded[level]  # the tile with its wrap-around: a texel's right and lower neighbours need no wrap
    flat, width = padded.reshape(-1), padded.shape[1]
    m = macro.to_texel[level]
    north, east = np.asarray(north_m, dtype=np.float64), np.asarray(east_m, dtype=np.float64)
    u = m[0, 0] * north + m[0, 1] * east + m[0, 2]  # column
    v = m[1, 0] * north + m[1, 1] * east + m[1, 2]  # row
    u0, v0 = np.floor(u), np.floor(v)
    fu, fv = (u - u0).astype(np.float32), (v - v0).astype(np.float32)
    u0 -= cols * np.floor(u0 * (1.0 / cols))  # into the tile
    v0 -= rows * np.floor(v0 * (1.0 / rows))
    index = ((v0 + TEXTURE_MARGIN) * width + (u0 + TEXTURE_MARGIN)).astype(np.intp)
    a, b = np.take(flat, index).astype(np.float32), np.take(flat, index + 1).astype(np.float32)
    c, d = np.take(flat, index + width).astype(np.float32), np.take(flat, index + width + 1).astype(np.float32)
    top = a + fu * (b - a)
    bottom = c + fu * (d - c)
    return (top + fv * (bottom - top)) * np.float32(macro.scale)


def _supersampling(vehicle: VehicleImage, rc: RenderConfig) -> int:
    """Supersampling factor for the vehicle's polygons: full for a target of a few pixels (where partial pixels
    decide what is seen), less for a large one (whose edges are a small part of it). Depends on the view only."""
    x0, y0, x1, y1 = vehicle.bbox
    extent = max(x1 - x0, y1 - y0)
    return rc.supersample if extent <= 24 else max(1, rc.supersample // 2) if extent <= 64 else 1


def _composite_vehicle(radiance: np.ndarray, region: PixelRegion, vehicle: VehicleImage, rc: RenderConfig) -> None:
    """Shadow and vehicle over the ground radiance of `region`, in place.

    Rasterised supersampled over the vehicle's bounding box on the absolute pixel grid (so a window and the full
    frame get the same coverage), then box-averaged: partial pixels get their true coverage."""
    x0, y0, x1, y1 = vehicle.bbox
    bx0, by0, bx1, by1 = math.floor(x0) - 1, math.floor(y0) - 1, math.ceil(x1) + 1, math.ceil(y1) + 1
    ix0, iy0, ix1, iy1 = max(bx0, region.x0), max(by0, region.y0), min(bx1, region.x1), min(by1, region.y1)
    if ix0 >= ix1 or iy0 >= iy1:
        return
    ss = _supersampling(vehicle, rc)
    w, h = bx1 - bx0, by1 - by0
    shift = 4

    # continuous pixel coordinates → the supersampled grid in fixed point (pixel centres at integers), all at once
    k1, k2 = len(vehicle.shadow), len(vehicle.shadow) + len(vehicle.outline)
    polys = [vehicle.shadow, vehicle.outline, *[p for p, _ in vehicle.polygons]]
    grid = np.rint((np.concatenate(polys) - (bx0 + 0.5 / ss, by0 + 0.5 / ss)) * (ss * 2**shift)).astype(np.int32)
    grid_polys = [grid[:k1], grid[k1:k2], *[grid[k2 + 4 * i : k2 + 4 * i + 4] for i in range(len(vehicle.polygons))]]
    # coverage of the shadow where the vehicle is not, of the vehicle, and the vehicle's radiance; box-averaged, a
    # partial pixel is then exactly ground·(1 − vehicle − k·shadow) + radiance (k: the sunlight the shadow removes)
    shadow = np.zeros((h * ss, w * ss), np.uint8)
    cover = np.zeros_like(shadow)
    value = np.zeros((h * ss, w * ss), np.float32)
    cv2.fillPoly(shadow, grid_polys[:1], 255, cv2.LINE_8, shift)
    cv2.fillPoly(shadow, grid_polys[1:2], 0, cv2.LINE_8, shift)
    cv2.fillPoly(cover, grid_polys[1:2], 255, cv2.LINE_8, shift)
    for poly, (_, shade) in zip(grid_polys[2:], vehicle.polygons):  # later polygons (glass) overwrite their face
        cv2.fillPoly(value, [poly], shade, cv2.LINE_8, shift)
    if ss > 1:
        shadow, cover, value = (cv2.resize(b, (w, h), interpolation=cv2.INTER_AREA) for b in (shadow, cover, value))
    src = (slice(iy0 - by0, iy1 - by0), slice(ix0 - bx0, ix1 - bx0))
    dst = radiance[iy0 - region.y0 : iy1 - region.y0, ix0 - region.x0 : ix1 - region.x0]
    sunlight = np.float32((1.0 - rc.ambient / _ground_irradiance(rc)) / 255.0)  # the shadow keeps the sky light
    dst *= 1.0 - cover[src] * np.float32(1.0 / 255.0) - shadow[src] * sunlight
    dst += value[src]


def render_radiance(
    view: CameraView,
    cam: CameraConfig,
    region: PixelRegion,
    rc: RenderConfig = DEFAULT_RENDER,
    vehicles: list[VehicleImage] | None = None,
) -> np.ndarray:
    """Noise-free, blur-free scene radiance after the atmosphere, [H, W] float32, for a region of the image.

    `vehicles`: vehicle_images(view, cam, rc), when the caller has them already."""
    f = geo.focal_px_of_one(view.zoom, cam)
    h_ground = _ground_homography(view, cam, region)
    # per-pixel ray (x, y, 1) in camera axes: its world z component and its length give range and footprint
    xs = (np.arange(region.x0, region.x1, dtype=np.float32) + np.float32(0.5 - cam.image_width_px / 2.0)) / f
    ys = (np.arange(region.y0, region.y1, dtype=np.float32) + np.float32(0.5 - cam.image_height_px / 2.0)) / f
    r = view.cam_to_world
    ray_z = (xs * np.float32(r[2, 0]))[None, :] + (ys * np.float32(r[2, 1]) + np.float32(r[2, 2]))[:, None]
    sky = float(ray_z.min()) <= 1e-6  # some rays miss the ground (wide views above the horizon)
    if sky:
        ground = ray_z > 1e-6
        ray_z = np.maximum(ray_z, np.float32(1e-6))
    ray_len = np.sqrt((xs * xs)[None, :] + (ys * ys + np.float32(1.0))[:, None])
    # range = height · |ray| / ray_z; ground metres per pixel: range/f across, range/(f·sin grazing) along the range,
    # and their geometric mean, range·(|ray| / ray_z)^½ / f, sets the mip level (isotropic filtering: a little
    # aliasing along the range rather than smearing across it)
    ratio = ray_len / ray_z
    range_m = ratio * np.float32(-view.camera_pos[2])
    log2_footprint = np.log2(ratio)
    log2_footprint *= np.float32(1.5)
    log2_footprint += np.float32(math.log2(-view.camera_pos[2] / f))
    radiance = _ground_radiance(h_ground, log2_footprint, rc)
    for vehicle in vehicle_images(view, cam, rc, within=region) if vehicles is None else vehicles:
        _composite_vehicle(radiance, region, vehicle, rc)
    airlight = np.float32(rc.airlight)
    radiance -= airlight  # L·t + A·(1 − t) = (L − A)·t + A
    radiance *= np.exp(range_m * np.float32(-KOSCHMIEDER / view.visibility_m))
    radiance += airlight
    if sky:
        radiance[~ground] = rc.airlight  # the sky above the horizon
    return radiance


def render_region(
    view: CameraView,
    cam: CameraConfig,
    rng: np.random.Generator | None,
    region: PixelRegion,
    rc: RenderConfig = DEFAULT_RENDER,
    vehicles: list[VehicleImage] | None = None,
    spread: PointSpreadFunction | None = None,
    noise_offset: tuple[int, int] | None = None,
) -> np.ndarray:
    """The camera's pixels (uint8 gray) over a region of the frame.

    The sensor noise is a fixed tile read at a per-frame offset: `noise_offset` (row, column) when the caller keeps
    one per frame (then every region of the frame shares its noise, as one exposure does), else one drawn from `rng`.
    `vehicles`, `spread`: vehicle_images(...) and psf(...) of this view, when the caller has them already."""
    spread = psf(view, cam, rc) if spread is None else spread
    pad = spread.radius
    radiance = spread.apply(render_radiance(view, cam, region.padded(pad), rc, vehicles))
    dn = radiance[pad : pad + region.height, pad : pad + region.width] * np.float32(255.0)
    oy, ox = rng.integers(0, NOISE_TILE_PX, size=2) if noise_offset is None else noise_offset
    tile = _sensor_noise_tile(rc.texture_seed + 1)
    y0, x0 = (region.y0 + oy) % NOISE_TILE_PX, (region.x0 + ox) % NOISE_TILE_PX
    if y0 + region.height <= NOISE_TILE_PX and x0 + region.width <= NOISE_TILE_PX:
        noise = tile[y0 : y0 + region.height, x0 : x0 + region.width]
    else:  # the window straddles the tile's edge: wrap
        rows = (np.arange(region.height) + y0) % NOISE_TILE_PX
        cols = (np.arange(region.width) + x0) % NOISE_TILE_PX
        noise = tile[rows[:, None], cols[None, :]]
    sigma = np.sqrt(dn * np.float32(rc.shot_noise_dn_per_dn) + np.float32(rc.read_noise_dn**2))  # dn ≥ 0
    sigma *= noise
    sigma += dn
    return np.clip(np.rint(sigma, out=sigma), 0, 255, out=sigma).astype(np.uint8)


BINNINGS = (1, 2, 4, 8)  # divide the 1024 × 768 sensor evenly


def binned(
    view: CameraView, cam: CameraConfig, rc: RenderConfig, binning: int
) -> tuple[CameraView, CameraConfig, RenderConfig]:
    """The same exposure read out with binning × binning pixels summed and averaged: a camera of W/b × H/b pixels with
    the same field of view (the focal length in pixels ÷ b), blur lengths in binned pixels, and the sensor noise of
    the average of b² pixels (read noise ÷ b, shot-noise variance ÷ b²)."""
    if binning == 1:
        return view, cam, rc
    if binning not in BINNINGS:
        raise ValueError(f"binning {binning} must be one of {BINNINGS}")
    cam_b = dataclasses.replace(
        cam, image_width_px=cam.image_width_px // binning, image_height_px=cam.image_height_px // binning
    )
    rc_b = dataclasses.replace(
        rc,
        optics_sigma_px=rc.optics_sigma_px / binning,
        read_noise_dn=rc.read_noise_dn / binning,
        shot_noise_dn_per_dn=rc.shot_noise_dn_per_dn / binning**2,
    )
    view_b = dataclasses.replace(view, defocus_px=view.defocus_px / binning)
    return view_b, cam_b, rc_b


def window_region(view: CameraView, cam: CameraConfig, size: int) -> PixelRegion:
    """A square window of `size` pixels centred on the target's projected centroid (clipped to the image)."""
    centre, _ = _to_pixels(np.asarray(view.target_pos, dtype=np.float64)[None], view, cam)
    x0, y0 = (np.floor(centre[0]) - size // 2).astype(int)
    return PixelRegion(int(x0), int(y0), int(x0) + size, int(y0) + size).clipped(cam)


def render_frame(
    view: CameraView,
    cam: CameraConfig,
    rng: np.random.Generator,
    window: int | None = None,
    rc: RenderConfig = DEFAULT_RENDER,
) -> np.ndarray:
    """The camera frame (uint8 gray, [768, 1024] by default), or a `window`-pixel square around the target."""
    region = PixelRegion.full(cam) if window is None else window_region(view, cam, window)
    if region.width <= 0 or region.height <= 0:
        return np.zeros((0, 0), np.uint8)
    return render_region(view, cam, rng, region, rc)


# -- views for tests, data sets and people -----------------------------------------------------------------------
def standoff_view(
    cfg: KurlConfig,
    zoom: float | None = None,
    *,
    bearing_deg: float = 0.0,
    slant_range_m: float | None = None,
    altitude_m: float | None = None,
    aim_offset_deg: tuple[float, float] = (0.0, 0.0),
    target_heading_deg: float = 60.0,
    **view_fields: float,
) -> CameraView:
    """The paper's start geometry: the UAV at the standoff slant range and altitude, seen from `bearing_deg`
    (from the target to the UAV), the camera aimed at the target plus (pitch, yaw) `aim_offset_deg`."""
    slant = cfg.uav.slant_range_m if slant_range_m is None else slant_range_m
    alt = cfg.uav.altitude_agl_m if altitude_m is None else altitude_m
    horizontal = math.sqrt(max(slant**2 - alt**2, 1.0))
    b = math.radians(bearing_deg)
    target = np.array([0.0, 0.0, 0.0])
    camera = np.array([horizontal * math.cos(b), horizontal * math.sin(b), -alt])
    pitch, yaw = geo.look_angles((target - camera)[None])
    rot = geo.camera_to_world(pitch + aim_offset_deg[0], yaw + aim_offset_deg[1], np.zeros(1))[0]
    defaults = {"angular_rate_deg_s": 0.0}
    return CameraView(
        camera_pos=camera,
        cam_to_world=rot,
        zoom=float(cfg.camera.zoom_start if zoom is None else zoom),
        target_pos=target,
        target_heading_rad=math.radians(target_heading_deg),
        target_size_m=(cfg.target.length_m, cfg.target.width_m),
        **{**defaults, **view_fields},
    )


__all__ = [
    "DEFAULT_RENDER",
    "CameraView",
    "GroundTexture",
    "PixelRegion",
    "PointSpreadFunction",
    "RenderConfig",
    "VehicleImage",
    "binned",
    "psf",
    "render_frame",
    "render_radiance",
    "render_region",
    "standoff_view",
    "vehicle_image",
    "vehicle_image_at",
    "vehicle_images",
    "window_region",
]
