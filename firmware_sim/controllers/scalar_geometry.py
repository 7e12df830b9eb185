"""kurl_msgs.geometry's camera model for one camera, in Python floats.

The onboard Kalman controller evaluates a handful of rays, rotations and projections per control period. On a single
camera numpy's cost per call is tens of times the arithmetic it does, so these are the same formulas (same frames,
same order of operations) on floats; tests/test_scalar_forms.py checks them against kurl_msgs.geometry.

Vectors are (x, y, z) tuples in the local NED frame; gimbal angles are in degrees, UAV attitude in radians.
"""

from __future__ import annotations

import math

Vec3 = tuple[float, float, float]
Axes = tuple[Vec3, Vec3, Vec3]  # a camera's right, down and optical axes in the level frame
MIN_TANGENT_DEPTH = 1e-9  # a point at or behind the camera projects as if at this depth (as the numpy version does)
MIN_RAY_DOWN = 1e-6  # a ray meets the ground only if it points down by more than this


def zyx_columns(roll: float, pitch: float, yaw: float) -> Axes:
    """The columns of Rz(yaw)·Ry(pitch)·Rx(roll) (radians), as kurl_msgs.geometry's closed form computes them."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    return (
        (cy * cp, sy * cp, -sp),
        (cy * sp * sr - sy * cr, sy * sp * sr + cy * cr, cp * sr),
        (cy * sp * cr + sy * sr, sy * sp * cr - cy * sr, cp * cr),
    )


def camera_axes(pitch_deg: float, yaw_deg: float, roll_deg: float) -> Axes:
    """(right, down, optical axis) of the earth-stabilised camera: the columns of geometry.camera_to_world."""
    c0, c1, c2 = zyx_columns(math.radians(roll_deg), math.radians(pitch_deg), math.radians(yaw_deg))
    return c1, c2, c0


def camera_position(north_m: float, east_m: float, down_m: float, roll_rad: float, pitch_rad: float,
                    yaw_rad: float, mount_offset_body_m: Vec3) -> Vec3:
    """The camera's world position: the UAV's plus the body-frame mount offset turned into the world frame."""
    c0, c1, c2 = zyx_columns(roll_rad, pitch_rad, yaw_rad)
    o0, o1, o2 = mount_offset_body_m
    return (
        north_m + (c0[0] * o0 + c1[0] * o1 + c2[0] * o2),
        east_m + (c0[1] * o0 + c1[1] * o1 + c2[1] * o2),
        down_m + (c0[2] * o0 + c1[2] * o1 + c2[2] * o2),
    )


def pixel_ray(x_px: float, y_px: float, focal_px: float, axes: Axes) -> Vec3:
    """Unit world direction of the ray through a pixel offset from the image centre (x right, y down)."""
    right, down, axis = axes
    u, v = x_px / focal_px, y_px / focal_px
    rx = right[0] * u + down[0] * v + axis[0]
    ry = right[1] * u + down[1] * v + axis[1]
    rz = right[2] * u + down[2] * v + axis[2]
    norm = math.sqrt(rx * rx + ry * ry + rz * rz)
    return rx / norm, ry / norm, rz / norm


def look_angles(dx: float, dy: float, dz: float) -> tuple[float, float]:
    """Gimbal (pitch_deg, yaw_deg) that put a world direction on the optical axis (roll 0)."""
    return math.degrees(math.atan2(-dz, math.hypot(dx, dy))), math.degrees(math.atan2(dy, dx))


def look_direction(pitch_deg: float, yaw_deg: float) -> Vec3:
    """The unit world direction of line-of-sight angles (the inverse of look_angles)."""
    p, y = math.radians(pitch_deg), math.radians(yaw_deg)
    cp = math.cos(p)
    return cp * math.cos(y), cp * math.sin(y), -math.sin(p)


def ground_intersection(origin: Vec3, ray: Vec3, ground_z: float) -> Vec3 | None:
    """Where a ray from `origin` meets the plane z = ground_z; None when it points up or meets it behind."""
    dz = ray[2]
    if not dz > MIN_RAY_DOWN:
        return None
    t = (ground_z - origin[2]) / dz
    if not t > 0.0:
        return None
    return origin[0] + t * ray[0], origin[1] + t * ray[1], origin[2] + t * ray[2]


def image_tangent(dx: float, dy: float, dz: float, axes: Axes) -> tuple[float, float]:
    """Image-plane tangents (x/z, y/z in the camera frame) of a world vector from the camera."""
    right, down, axis = axes
    x = right[0] * dx + right[1] * dy + right[2] * dz
    y = down[0] * dx + down[1] * dy + down[2] * dz
    depth = max(axis[0] * dx + axis[1] * dy + axis[2] * dz, MIN_TANGENT_DEPTH)
    return x / depth, y / depth
