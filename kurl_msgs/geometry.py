"""Camera geometry of the paper's world-model section, vectorised with the batch axis first.

One implementation serves the simulator (batch of 1), the world model (batch of thousands) and the
onboard Kalman baseline. The world model's hot path uses the float32 closed forms at the end of this module
(`target_in_image_f32`, `camera_position_f32`), tested against the float64 reference to 0.05 px.

Frames
  world   local NED: x north, y east, z down, metres; the ground is the plane z = 0.
  body    the UAV's FRD frame (x forward, y right, z down); `euler_to_matrix` gives body → world.
  camera  x right, y down, z along the optical axis (the pinhole convention behind K).

The gimbal is earth-stabilised: its angles are in the local-level frame. With P the fixed permutation
that takes camera axes to body axes (optical axis forward), the camera → world rotation is
    R = Rz(yaw) · Ry(pitch) · Rx(roll) · P
which is the paper's R_c^u = P · Ry(θ) · Rx(ψ) · Rz(φ) rewritten about the level axes (P·Ry = Rz·P
and so on); the names follow the axis each angle turns about: pitch < 0 looks down, yaw is the bearing
from north, roll turns the image about the optical axis.

Angles are in degrees in every public signature that takes gimbal angles (as on the wire), radians for
UAV attitude (as JSBSim and MAVLink ATTITUDE give it).
"""

from __future__ import annotations

import functools
import math

import numpy as np

from kurl_msgs.config import CameraConfig

# The paper's pixel area: four points 2 m ahead, behind, left and right of the vehicle.
AREA_POINT_OFFSET_M = 2.0
MIN_DEPTH_M = 1e-5


def _zyx(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """Rz(yaw)·Ry(pitch)·Rx(roll) [N, 3, 3] in closed form (one allocation: this runs every physics step)."""
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    r = np.empty((*np.shape(roll), 3, 3))
    r[..., 0, 0] = cy * cp
    r[..., 0, 1] = cy * sp * sr - sy * cr
    r[..., 0, 2] = cy * sp * cr + sy * sr
    r[..., 1, 0] = sy * cp
    r[..., 1, 1] = sy * sp * sr + cy * cr
    r[..., 1, 2] = sy * sp * cr - cy * sr
    r[..., 2, 0] = -sp
    r[..., 2, 1] = cp * sr
    r[..., 2, 2] = cp * cr
    return r


def euler_to_matrix(roll_rad: np.ndarray, pitch_rad: np.ndarray, yaw_rad: np.ndarray) -> np.ndarray:
    """Body → world rotation [N, 3, 3] from aerospace ZYX Euler angles (the paper's R_u^w)."""
    roll, pitch, yaw = (np.asarray(a, dtype=np.float64) for a in (roll_rad, pitch_rad, yaw_rad))
    return _zyx(roll, pitch, yaw)


def camera_to_world(pitch_deg: np.ndarray, yaw_deg: np.ndarray, roll_deg: np.ndarray) -> np.ndarray:
    """Camera → world rotation [N, 3, 3] of the earth-stabilised gimbal: Rz(yaw)·Ry(pitch)·Rx(roll)·P."""
    p, y, r = (np.radians(np.asarray(a, dtype=np.float64)) for a in (pitch_deg, yaw_deg, roll_deg))
    # right-multiplying by P permutes columns: camera x, y, z are level y, z, x
    return _zyx(r, p, y)[..., [1, 2, 0]]


def hfov_deg(zoom: np.ndarray, cam: CameraConfig) -> np.ndarray:
    """Horizontal field of view: HFOV(z) = 2·atan(tan(10°)·50/z)."""
    z = np.asarray(zoom, dtype=np.float64)
    return np.degrees(2.0 * np.arctan(np.tan(np.radians(cam.half_fov_ref_deg)) * cam.zoom_ref / z))


def hfov_deg_of_one(zoom: float, cam: CameraConfig) -> float:
    """hfov_deg of one zoom, as a float: numpy's arctan on a 0-d value, not math's (libm's atan is not numpy's to the
    last bit), without the array conversions. tan(10°)·50 is worked out once per camera (the same float64 product), and
    the conversion to degrees is math's: numpy's is the same one multiplication by 180/π."""
    return math.degrees(2.0 * float(np.arctan(_tan_half_fov_ref(cam.half_fov_ref_deg, cam.zoom_ref) / zoom)))


@functools.cache
def _tan_half_fov_ref(half_fov_ref_deg: float, zoom_ref: float) -> float:
    """hfov_deg's and focal_px's tan(half_fov_ref)·zoom_ref, on numpy's tan."""
    return float(np.tan(np.radians(half_fov_ref_deg)) * zoom_ref)


def focal_px(zoom: np.ndarray, cam: CameraConfig) -> np.ndarray:
    """Focal length in pixels (square pixels): (w/2) / tan(HFOV/2), linear in zoom."""
    z = np.asarray(zoom, dtype=np.float64)
    return (cam.image_width_px / 2.0) * z / (np.tan(np.radians(cam.half_fov_ref_deg)) * cam.zoom_ref)


def intrinsics(zoom: np.ndarray, cam: CameraConfig) -> np.ndarray:
    """Intrinsic matrix K [N, 3, 3]; the principal point is the image centre."""
    f = focal_px(zoom, cam)
    k = np.zeros((*f.shape, 3, 3))
    k[..., 0, 0] = f
    k[..., 1, 1] = f
    k[..., 0, 2] = cam.image_width_px / 2.0
    k[..., 1, 2] = cam.image_height_px / 2.0
    k[..., 2, 2] = 1.0
    return k


def camera_position(uav_pos: np.ndarray, uav_body_to_world: np.ndarray, cam: CameraConfig) -> np.ndarray:
    """World position [N, 3] of the camera: UAV position plus the body-frame mount offset."""
    offset = np.asarray(cam.mount_offset_body_m, dtype=np.float64)
    return np.asarray(uav_pos, dtype=np.float64) + uav_body_to_world @ offset


def world_to_camera(points: np.ndarray, camera_pos: np.ndarray, cam_to_world: np.ndarray) -> np.ndarray:
    """Points [N, ..., 3] in world → camera frame: P_c = R^T (P_v − P_cam)."""
    rel = np.asarray(points, dtype=np.float64) - _expand(camera_pos, points)
    rot = cam_to_world.reshape(cam_to_world.shape[0], *([1] * (rel.ndim - 2)), 3, 3)
    return np.einsum("...ji,...j->...i", rot, rel)


def _expand(x: np.ndarray, like: np.ndarray) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    return x.reshape(x.shape[0], *([1] * (np.ndim(like) - 2)), 3)


def project(points_cam: np.ndarray, zoom: np.ndarray, cam: CameraConfig) -> tuple[np.ndarray, np.ndarray]:
    """Pinhole projection P_p = K·P_c / max(P_c[2], 1e-5).

    Returns (offset_px [N, ..., 2], in_front [N, ...]): pixel offsets from the image centre (x right,
    y down) and whether the point is in front of the camera.
    """
    depth = points_cam[..., 2]
    f = focal_px(zoom, cam).reshape(-1, *([1] * (depth.ndim - 1)))
    safe = np.maximum(depth, MIN_DEPTH_M)
    offset = np.empty((*depth.shape, 2))  # written in place: np.stack costs more than the arithmetic on a few points
    np.divide(f * points_cam[..., 0], safe, out=offset[..., 0])
    np.divide(f * points_cam[..., 1], safe, out=offset[..., 1])
    return offset, depth > MIN_DEPTH_M


def in_image(offset_px: np.ndarray, in_front: np.ndarray, cam: CameraConfig) -> np.ndarray:
    """True where a projected point lies inside the image and in front of the camera."""
    return (
        in_front
        & (np.abs(offset_px[..., 0]) <= cam.image_width_px / 2.0)
        & (np.abs(offset_px[..., 1]) <= cam.image_height_px / 2.0)
    )


def area_points(target_pos: np.ndarray, target_heading_rad: np.ndarray) -> np.ndarray:
    """The four points [N, 4, 3] 2 m ahead, right, behind and left of the vehicle (in that order)."""
    h = np.asarray(target_heading_rad, dtype=np.float64)
    fwd = np.stack([np.cos(h), np.sin(h), np.zeros_like(h)], axis=-1)
    right = np.stack([-np.sin(h), np.cos(h), np.zeros_like(h)], axis=-1)
    d = AREA_POINT_OFFSET_M
    offsets = np.stack([d * fwd, d * right, -d * fwd, -d * right], axis=1)
    return np.asarray(target_pos, dtype=np.float64)[:, None, :] + offsets


def polygon_area(corners_px: np.ndarray) -> np.ndarray:
    """Shoelace area [N] of polygons [N, K, 2] given in order."""
    x, y = corners_px[..., 0], corners_px[..., 1]
    return 0.5 * np.abs(np.sum(x * np.roll(y, -1, axis=-1) - np.roll(x, -1, axis=-1) * y, axis=-1))


def target_in_image(
    target_pos: np.ndarray,
    target_heading_rad: np.ndarray,
    camera_pos: np.ndarray,
    cam_to_world: np.ndarray,
    zoom: np.ndarray,
    cam: CameraConfig,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The target as the camera sees it.

    Returns (offset_px [N, 2] of the centroid from the image centre, area_px [N] of the four-point
    region, visible [N]: centroid in front of the camera and inside the image).
    """
    target_pos = np.asarray(target_pos, dtype=np.float64)
    centre_cam = world_to_camera(target_pos, camera_pos, cam_to_world)
    offset, front = project(centre_cam, zoom, cam)
    visible = in_image(offset, front, cam)
    corners_cam = world_to_camera(area_points(target_pos, target_heading_rad), camera_pos, cam_to_world)
    corners, corners_front = project(corners_cam, zoom, cam)
    area = np.where(corners_front.all(axis=-1), polygon_area(corners), 0.0)
    return offset, area, visible


_AREA_POINT_SIGNS = np.array([[1.0], [1.0], [-1.0], [-1.0]]) * AREA_POINT_OFFSET_M  # ahead, right, behind, left
_NEXT_CORNER = [1, 2, 3, 0]  # np.roll(·, -1) of the four area points, as an index (np.roll costs ~5 µs a call)


def target_in_image_one(
    target_pos: np.ndarray,
    target_heading_rad: float,
    camera_pos: np.ndarray,
    cam_to_world: np.ndarray,
    zoom: float,
    cam: CameraConfig,
) -> tuple[np.ndarray, float, bool]:
    """target_in_image of one camera and one target, bit for bit (the simulator's per-step call): `target_pos`,
    `camera_pos` [3], `cam_to_world` [3, 3]; returns (offset_px [2], area_px, visible). The centre and the four area
    points go through one world_to_camera and one project (the same element-wise arithmetic and einsum), and the
    corners are formed by one product with their signs instead of four stacks."""
    h = np.array([target_heading_rad], dtype=np.float64)
    c, s = np.cos(h)[0], np.sin(h)[0]
    target = np.asarray(target_pos, dtype=np.float64)
    # the rows fwd, right, fwd, right (of area_points) scaled by +d, +d, -d, -d: the same products as d·fwd, -d·fwd
    axes = np.array([[c, s, 0.0], [-s, c, 0.0], [c, s, 0.0], [-s, c, 0.0]])
    points = np.empty((1, 5, 3))
    points[0, 0] = target
    np.add(target, _AREA_POINT_SIGNS * axes, out=points[0, 1:])
    offset, front = project(world_to_camera(points, camera_pos[None], cam_to_world[None]), np.array([zoom]), cam)
    centre = offset[0, 0]
    visible = bool(
        front[0, 0] and abs(centre[0]) <= cam.image_width_px / 2.0 and abs(centre[1]) <= cam.image_height_px / 2.0
    )
    if not front[0, 1:].all():
        return centre, 0.0, visible
    x, y = offset[:, 1:, 0], offset[:, 1:, 1]
    area = 0.5 * np.abs(np.sum(x * y[:, _NEXT_CORNER] - x[:, _NEXT_CORNER] * y, axis=-1))
    return centre, float(area[0]), visible


def look_angles(direction_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Gimbal (pitch_deg, yaw_deg) that put a world direction [N, 3] on the optical axis (roll 0)."""
    d = np.asarray(direction_world, dtype=np.float64)
    horizontal = np.hypot(d[..., 0], d[..., 1])
    pitch = np.degrees(np.arctan2(-d[..., 2], horizontal))
    yaw = np.degrees(np.arctan2(d[..., 1], d[..., 0]))
    return pitch, yaw


def pixel_ray(offset_px: np.ndarray, zoom: np.ndarray, cam_to_world: np.ndarray, cam: CameraConfig) -> np.ndarray:
    """Unit world direction [N, 3] of the ray through a pixel offset [N, 2] from the image centre."""
    f = focal_px(zoom, cam)
    ray_cam = np.stack([offset_px[..., 0] / f, offset_px[..., 1] / f, np.ones_like(f)], axis=-1)
    ray = np.einsum("nij,nj->ni", cam_to_world, ray_cam)
    return ray / np.linalg.norm(ray, axis=-1, keepdims=True)


def direction_pixel(
    direction_world: np.ndarray, zoom: np.ndarray, cam_to_world: np.ndarray, cam: CameraConfig
) -> tuple[np.ndarray, np.ndarray]:
    """Where world directions [N, 3] appear: (offset_px [N, 2] from the image centre, in_front [N]); the inverse of
    pixel_ray for a camera at the origin."""
    d = np.asarray(direction_world, dtype=np.float64)
    return project(np.einsum("nji,nj->ni", cam_to_world, d), zoom, cam)


def look_direction(pitch_deg: np.ndarray, yaw_deg: np.ndarray) -> np.ndarray:
    """Unit world directions [N, 3] for line-of-sight angles (the inverse of look_angles)."""
    p, y = np.radians(np.asarray(pitch_deg, dtype=np.float64)), np.radians(np.asarray(yaw_deg, dtype=np.float64))
    return np.stack([np.cos(p) * np.cos(y), np.cos(p) * np.sin(y), -np.sin(p)], axis=-1)


def ground_intersection(origin: np.ndarray, ray: np.ndarray, ground_z: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Where rays [N, 3] from origins [N, 3] meet the ground plane; (points [N, 3], valid [N])."""
    dz = ray[..., 2]
    valid = dz > 1e-6  # the ray must point down (NED z grows downwards)
    t = np.where(valid, (ground_z - origin[..., 2]) / np.where(valid, dz, 1.0), 0.0)
    valid &= t > 0
    return origin + t[..., None] * ray, valid


def wrap_360(angle_deg: float) -> float:
    """A compass heading in [0, 360) degrees."""
    return angle_deg % 360.0


def wrap_deg(angle_deg: np.ndarray) -> np.ndarray:
    """Wrap angles to [-180, 180)."""
    shifted = np.asarray(angle_deg) + 180.0
    if shifted.size >= 64 and np.all(np.abs(shifted) < 720.0):
        # x − 360·⌊x/360⌋ is exactly x % 360 while |x| < 720 (its subtraction is exact there, or the same rounding
        # as %'s own), and numpy's float % is several times slower than these four operations on a batch
        return shifted - 360.0 * np.floor(shifted / 360.0) - 180.0
    return shifted % 360.0 - 180.0


def wrap_180(angle_deg: float) -> float:
    """wrap_deg of one float, as a float (Python's float % has numpy's sign convention, so the two agree exactly)."""
    return (angle_deg + 180.0) % 360.0 - 180.0


# ----------------------------------------------------------------------------------------------------------------
# one camera, one direction, as Python floats: the camera payload's tracker runs these a few times a frame, where the
# batched forms' array handling costs many times their arithmetic. Each equals its batched form bit for bit
# (tests/test_geometry.py) for a rotation of camera_to_world: the same products and sums in the same order (einsum's
# order, which follows its operands' memory layout, where it sums), and numpy's transcendental functions (math's may
# differ from them in the last bit on another CPU's numpy build).
# ----------------------------------------------------------------------------------------------------------------
Vec3 = tuple[float, float, float]
Rows = tuple[Vec3, Vec3, Vec3]


def focal_px_of_one(zoom: float, cam: CameraConfig) -> float:
    """focal_px of one zoom (its denominator, tan(10°)·50, worked out once per camera)."""
    return (cam.image_width_px / 2.0) * zoom / _tan_half_fov_ref(cam.half_fov_ref_deg, cam.zoom_ref)


def camera_to_world_of_one(pitch_deg: float, yaw_deg: float, roll_deg: float) -> Rows:
    """camera_to_world of one gimbal, as rows."""
    p, y, r = math.radians(pitch_deg), math.radians(yaw_deg), math.radians(roll_deg)
    cr, sr = float(np.cos(r)), float(np.sin(r))
    cp, sp = float(np.cos(p)), float(np.sin(p))
    cy, sy = float(np.cos(y)), float(np.sin(y))
    # _zyx's elements, its columns permuted as camera_to_world's [1, 2, 0]
    return ((cy * sp * sr - sy * cr, cy * sp * cr + sy * sr, cy * cp),
            (sy * sp * sr + cy * cr, sy * sp * cr - cy * sr, sy * cp),
            (cp * sr, cp * cr, -sp))  # fmt: skip


def pixel_ray_of_one(x_px: float, y_px: float, focal: float, cam_to_world: Rows) -> Vec3:
    """pixel_ray of one pixel offset, `focal` = focal_px(zoom)."""
    u, v = x_px / focal, y_px / focal
    (a0, a1, a2), (b0, b1, b2), (c0, c1, c2) = cam_to_world
    x, y, z = a0 * u + a1 * v + a2, b0 * u + b1 * v + b2, c0 * u + c1 * v + c2  # the ray's z is 1
    norm = math.sqrt(x * x + y * y + z * z)
    return x / norm, y / norm, z / norm


def look_angles_of_one(dx: float, dy: float, dz: float) -> tuple[float, float]:
    """look_angles of one direction: (pitch_deg, yaw_deg)."""
    horizontal = float(np.hypot(dx, dy))
    return math.degrees(float(np.arctan2(-dz, horizontal))), math.degrees(float(np.arctan2(dy, dx)))


def look_direction_of_one(pitch_deg: float, yaw_deg: float) -> Vec3:
    """look_direction of one line of sight."""
    p, y = math.radians(pitch_deg), math.radians(yaw_deg)
    cp = float(np.cos(p))
    return cp * float(np.cos(y)), cp * float(np.sin(y)), -float(np.sin(p))


def camera_coordinates_of_one(direction: Vec3, cam_to_world: Rows) -> Vec3:
    """A world vector in camera axes (x right, y down, z along the optical axis): Rᵀ·d, as direction_pixel forms it."""
    (a0, a1, a2), (b0, b1, b2), (c0, c1, c2) = cam_to_world
    d0, d1, d2 = direction
    # on camera_to_world's matrices, einsum("nji,nj->ni") sums the three products as (first + last) + middle
    return (a0 * d0 + c0 * d2) + b0 * d1, (a1 * d0 + c1 * d2) + b1 * d1, (a2 * d0 + c2 * d2) + b2 * d1


def direction_pixel_of_one(direction: Vec3, focal: float, cam_to_world: Rows) -> tuple[tuple[float, float], bool]:
    """direction_pixel of one direction, `focal` = focal_px(zoom): ((x_px, y_px), in front)."""
    x, y, depth = camera_coordinates_of_one(direction, cam_to_world)
    safe = max(depth, MIN_DEPTH_M)
    return (focal * x / safe, focal * y / safe), depth > MIN_DEPTH_M


# ----------------------------------------------------------------------------------------------------------------
# float32 closed forms: the world model's hot path (thousands of cameras a step), tested against the above
# ----------------------------------------------------------------------------------------------------------------
# np.radians and np.degrees of float32 are one product by these constants (bit for bit), and ~7x slower as ufuncs
_RAD_PER_DEG_F32 = np.radians(np.float32(1.0))
_DEG_PER_RAD_F32 = np.degrees(np.float32(1.0))


def _zyx_columns(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> tuple[tuple[np.ndarray, ...], ...]:
    """Columns (c0, c1, c2), each (x, y, z), of Rz(yaw)·Ry(pitch)·Rx(roll); angles in radians."""
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    spcy, spsy = sp * cy, sp * sy
    c0 = (cp * cy, cp * sy, -sp)
    c1 = (sr * spcy - cr * sy, sr * spsy + cr * cy, sr * cp)
    c2 = (cr * spcy + sr * sy, cr * spsy - sr * cy, cr * cp)
    return c0, c1, c2


def camera_position_f32(
    uav_pos: np.ndarray, uav_att_rad: np.ndarray, mount_offset_body_m: tuple[float, float, float]
) -> np.ndarray:
    """camera_position(uav_pos, euler_to_matrix(roll, pitch, yaw), cam) in closed form [N, 3].

    `uav_att_rad` [N, 3] is (roll, pitch, yaw). The rotation is evaluated in float32 (numpy's float64 sin/cos is
    ~8x slower); on a 0.5 m lever arm that is an error of ~1e-7 m. Only the columns of non-zero offsets are formed.
    """
    att = uav_att_rad.astype(np.float32)
    columns = _zyx_columns(att[:, 0], att[:, 1], att[:, 2])
    out = np.array(uav_pos, dtype=np.float64, copy=True)
    for offset, column in zip(mount_offset_body_m, columns):
        if offset:
            for axis in range(3):
                out[:, axis] += offset * column[axis]
    return out


def target_in_image_f32(
    target_pos: np.ndarray,
    target_heading_rad: np.ndarray,
    camera_pos: np.ndarray,
    pointing_deg: np.ndarray,
    zoom: np.ndarray,
    focal_per_zoom: float,
    half_w: float,
    half_h: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """target_in_image for the earth-stabilised camera at `pointing_deg` [N, 3] (pitch, yaw, roll).

    The camera axes are columns of R = Rz(yaw)·Ry(pitch)·Rx(roll)·P: right = c1, down = c2, optical axis = c0,
    so a world vector d has camera coordinates (c1·d, c2·d, c0·d). The four area points ±2 m along the vehicle's
    heading h and its right are corners pc ± 2·Rᵀ(cos h, sin h, 0) and pc ± 2·Rᵀ(-sin h, cos h, 0); the
    shoelace area of a quadrilateral is half the cross product of its diagonals. The relative position is formed
    in float64, everything after it in float32 (errors ~1e-3 px at 400x, far below a pixel).
    Returns (offset_px [N, 2] float32, area_px [N] float32, visible [N]).
    """
    rel = (target_pos - camera_pos).astype(np.float32)
    return target_in_image_rel_f32(rel, target_heading_rad, pointing_deg, zoom, focal_per_zoom, half_w, half_h)


def target_in_image_rel_f32(
    rel: np.ndarray,
    target_heading_rad: np.ndarray,
    pointing_deg: np.ndarray,
    zoom: np.ndarray,
    focal_per_zoom: float,
    half_w: float,
    half_h: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """target_in_image_f32 from the target's position relative to the camera, `rel` [N, 3] float32 (for a caller
    that needs it too)."""
    f32 = np.float32
    deg, r = pointing_deg.astype(f32), _RAD_PER_DEG_F32
    c0, c1, c2 = _zyx_columns(deg[:, 2] * r, deg[:, 0] * r, deg[:, 1] * r)
    dx, dy, dz = rel[:, 0], rel[:, 1], rel[:, 2]
    px = c1[0] * dx + c1[1] * dy + c1[2] * dz
    py = c2[0] * dx + c2[1] * dy + c2[2] * dz
    pz = c0[0] * dx + c0[1] * dy + c0[2] * dz
    f = (focal_per_zoom * zoom).astype(f32)
    min_depth = f32(MIN_DEPTH_M)
    inv = f / np.maximum(pz, min_depth)
    offset = np.empty((2, rel.shape[0]), dtype=f32).T  # [N, 2] with contiguous columns
    offset[:, 0] = px * inv
    offset[:, 1] = py * inv
    visible = (pz > min_depth) & (np.abs(offset[:, 0]) <= half_w) & (np.abs(offset[:, 1]) <= half_h)
    # corner offsets in camera axes: a = Rᵀ·fwd, b = Rᵀ·right (both horizontal: only the x, y rows of R count)
    heading = target_heading_rad.astype(f32)
    d = f32(AREA_POINT_OFFSET_M)
    ch, sh = d * np.cos(heading), d * np.sin(heading)
    ax, ay, az = c1[0] * ch + c1[1] * sh, c2[0] * ch + c2[1] * sh, c0[0] * ch + c0[1] * sh
    bx, by, bz = c1[1] * ch - c1[0] * sh, c2[1] * ch - c2[0] * sh, c0[1] * ch - c0[0] * sh
    z0, z1, z2, z3 = pz + az, pz + bz, pz - az, pz - bz
    i0, i1 = 1.0 / np.maximum(z0, min_depth), 1.0 / np.maximum(z1, min_depth)
    i2, i3 = 1.0 / np.maximum(z2, min_depth), 1.0 / np.maximum(z3, min_depth)
    u0, v0, u1, v1 = (px + ax) * i0, (py + ay) * i0, (px + bx) * i1, (py + by) * i1
    u2, v2, u3, v3 = (px - ax) * i2, (py - ay) * i2, (px - bx) * i3, (py - by) * i3
    area = (0.5 * f * f) * np.abs((u0 - u2) * (v1 - v3) - (u1 - u3) * (v0 - v2))
    corners_front = np.minimum(np.minimum(z0, z1), np.minimum(z2, z3)) > min_depth
    return offset, np.where(corners_front, area, f32(0.0)), visible


Axes = tuple[tuple[np.ndarray, ...], ...]  # camera axes as world columns (optical axis, right, down), each (x, y, z)


def camera_axes_f32(gimbal_deg: np.ndarray) -> Axes:
    """The axes of earth-stabilised cameras at gimbal states [N, ≥3] (pitch, yaw, roll deg) in float32: (c0, c1, c2),
    the optical axis, the image's right and its down as world vectors (the columns of camera_to_world, reordered)."""
    deg, r = gimbal_deg.astype(np.float32), _RAD_PER_DEG_F32  # whole rows: a column slice casts ~4x slower
    return _zyx_columns(deg[:, 2] * r, deg[:, 0] * r, deg[:, 1] * r)


def pixel_direction_f32(
    offset_px: np.ndarray, gimbal_deg: np.ndarray, focal_per_zoom: float, axes: Axes | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The world direction (x, y, z) [N] each, float32, not normalised, of the rays through pixel offsets [N, 2] of
    earth-stabilised cameras at gimbal states [N, 4] (pitch, yaw, roll deg, zoom): c0 + (u/f)·c1 + (v/f)·c2, the
    closed form of pixel_ray. `axes`: camera_axes_f32(gimbal_deg), when the caller has them."""
    f32 = np.float32
    c0, c1, c2 = axes or camera_axes_f32(gimbal_deg)
    inv_f = f32(1.0) / (f32(focal_per_zoom) * gimbal_deg[:, 3].astype(f32))
    u, v = np.asarray(offset_px[:, 0], dtype=f32) * inv_f, np.asarray(offset_px[:, 1], dtype=f32) * inv_f
    return c0[0] + u * c1[0] + v * c2[0], c0[1] + u * c1[1] + v * c2[1], c0[2] + u * c1[2] + v * c2[2]


def pixel_look_angles_f32(
    offset_px: np.ndarray, gimbal_deg: np.ndarray, focal_per_zoom: float, axes: Axes | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """look_angles(pixel_ray(offset_px, zoom, camera_to_world(pitch, yaw, roll))) in closed form: the line of sight
    (pitch_deg, yaw_deg) [N] each, float32, through pixel offsets [N, 2] (as pixel_direction_f32)."""
    dx, dy, dz = pixel_direction_f32(offset_px, gimbal_deg, focal_per_zoom, axes)
    degrees = _DEG_PER_RAD_F32
    return np.arctan2(-dz, np.sqrt(dx * dx + dy * dy)) * degrees, np.arctan2(dy, dx) * degrees


def world_pixel_f32(
    direction: tuple[np.ndarray, np.ndarray, np.ndarray],
    gimbal_deg: np.ndarray,
    focal_per_zoom: float,
    axes: Axes | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Where world vectors from the camera (x, y, z) [N] each appear to earth-stabilised cameras at gimbal states
    [N, 4]: (offset_px [N, 2] float32 from the image centre, in_front [N]); the closed form of
    project(world_to_camera(...)) (camera coordinates (c1·d, c2·d, c0·d))."""
    f32 = np.float32
    c0, c1, c2 = axes or camera_axes_f32(gimbal_deg)
    dx, dy, dz = direction
    depth = c0[0] * dx + c0[1] * dy + c0[2] * dz
    min_depth = f32(MIN_DEPTH_M)
    scale = (f32(focal_per_zoom) * gimbal_deg[:, 3].astype(f32)) / np.maximum(depth, min_depth)
    offset = np.empty((2, dx.shape[0]), dtype=f32).T  # [N, 2] with contiguous columns
    offset[:, 0] = (c1[0] * dx + c1[1] * dy + c1[2] * dz) * scale
    offset[:, 1] = (c2[0] * dx + c2[1] * dy + c2[2] * dz) * scale
    return offset, depth > min_depth


def look_angles_pixel_f32(
    pitch_deg: np.ndarray, yaw_deg: np.ndarray, gimbal_deg: np.ndarray, focal_per_zoom: float, axes: Axes | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """direction_pixel(look_direction(pitch_deg, yaw_deg), zoom, camera_to_world(...)) in closed form: where lines of
    sight [N] appear to earth-stabilised cameras at gimbal states [N, 4] (`axes` as in pixel_direction_f32);
    (offset_px [N, 2] float32, in_front [N])."""
    f32, r = np.float32, _RAD_PER_DEG_F32
    p, y = np.asarray(pitch_deg, dtype=f32) * r, np.asarray(yaw_deg, dtype=f32) * r
    cp = np.cos(p)
    return world_pixel_f32((cp * np.cos(y), cp * np.sin(y), -np.sin(p)), gimbal_deg, focal_per_zoom, axes)
