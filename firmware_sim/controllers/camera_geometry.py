"""kurl_msgs.geometry's camera model on separate x, y, z components.

The onboard Kalman controller evaluates a handful of rays, rotations and projections per control period: on one
camera numpy's cost per call is tens of times the arithmetic, so these take Python floats (with `xp=math`, the
default). The same functions take 1-D arrays over a batch of cameras with `xp=numpy` (policy_export.kalman_batch):
one implementation of the formulas for both, the same frames and order of operations as kurl_msgs.geometry;
tests/test_one_camera_forms.py checks them against it.

Vectors are (x, y, z) tuples in the local NED frame; gimbal angles are in degrees, UAV attitude in radians.
"""

from __future__ import annotations

import math
from types import ModuleType
from typing import Any

Num = Any  # a float, or an array over a batch
Vec3 = tuple[Num, Num, Num]
Axes = tuple[Vec3, Vec3, Vec3]  # a camera's right, down and optical axes in the level frame
MIN_TANGENT_DEPTH = 1e-9  # a point at or behind the camera projects as if at this depth (as the numpy version does)
MIN_RAY_DOWN = 1e-6  # a ray meets the ground only if it points down by more than this


def zyx_columns(roll: Num, pitch: Num, yaw: Num, xp: ModuleType = math) -> Axes:
    """The columns of Rz(yaw)·Ry(pitch)·Rx(roll) (radians), as kurl_msgs.geometry's closed form computes them."""
    cr, sr = xp.cos(roll), xp.sin(roll)
    cp, sp = xp.cos(pitch), xp.sin(pitch)
    cy, sy = xp.cos(yaw), xp.sin(yaw)
    return (
        (cy * cp, sy * cp, -sp),
        (cy * sp * sr - sy * cr, sy * sp * sr + cy * cr, cp * sr),
        (cy * sp * cr + sy * sr, sy * sp * cr - cy * sr, cp * cr),
    )


def camera_axes(pitch_deg: Num, yaw_deg: Num, roll_deg: Num, xp: ModuleType = math) -> Axes:
    """(right, down, optical axis) of the earth-stabilised camera: the columns of geometry.camera_to_world."""
    c0, c1, c2 = zyx_columns(xp.radians(roll_deg), xp.radians(pitch_deg), xp.radians(yaw_deg), xp)
    return c1, c2, c0


def level_camera_axes(pitch_deg: Num, yaw_deg: Num, xp: ModuleType = math) -> Axes:
    """camera_axes at roll 0 (a setpoint's): the same values, without the roll's terms (exact 0s and 1s there)."""
    p, y = xp.radians(pitch_deg), xp.radians(yaw_deg)
    cp, sp, cy, sy = xp.cos(p), xp.sin(p), xp.cos(y), xp.sin(y)
    return (-sy, cy, 0.0), (cy * sp, sy * sp, cp), (cy * cp, sy * cp, -sp)


def camera_position(
    position: Vec3, attitude_rad: Vec3, mount_offset_body_m: tuple[float, float, float], xp: ModuleType = math
) -> Vec3:
    """The camera's world position: the UAV's plus the body-frame mount offset turned into the world frame.

    `attitude_rad` is (roll, pitch, yaw).
    """
    c0, c1, c2 = zyx_columns(*attitude_rad, xp)
    o0, o1, o2 = mount_offset_body_m
    return (
        position[0] + (c0[0] * o0 + c1[0] * o1 + c2[0] * o2),
        position[1] + (c0[1] * o0 + c1[1] * o1 + c2[1] * o2),
        position[2] + (c0[2] * o0 + c1[2] * o1 + c2[2] * o2),
    )


def pixel_ray(x_px: Num, y_px: Num, focal_px: Num, axes: Axes, xp: ModuleType = math) -> Vec3:
    """Unit world direction of the ray through a pixel offset from the image centre (x right, y down)."""
    right, down, axis = axes
    u, v = x_px / focal_px, y_px / focal_px
    rx = right[0] * u + down[0] * v + axis[0]
    ry = right[1] * u + down[1] * v + axis[1]
    rz = right[2] * u + down[2] * v + axis[2]
    norm = xp.sqrt(rx * rx + ry * ry + rz * rz)
    return rx / norm, ry / norm, rz / norm


def look_angles(dx: Num, dy: Num, dz: Num, xp: ModuleType = math) -> tuple[Num, Num]:
    """Gimbal (pitch_deg, yaw_deg) that put a world direction on the optical axis (roll 0)."""
    # the horizontal length as a square root (not hypot: numpy's is ~20x slower, and these are metres, never huge)
    return xp.degrees(xp.atan2(-dz, xp.sqrt(dx * dx + dy * dy))), xp.degrees(xp.atan2(dy, dx))


def look_direction(pitch_deg: Num, yaw_deg: Num, xp: ModuleType = math) -> Vec3:
    """The unit world direction of line-of-sight angles (the inverse of look_angles)."""
    p, y = xp.radians(pitch_deg), xp.radians(yaw_deg)
    cp = xp.cos(p)
    return cp * xp.cos(y), cp * xp.sin(y), -xp.sin(p)


def ground_intersection(origin: Vec3, ray: Vec3, ground_z: float) -> Vec3 | None:
    """Where a ray from `origin` meets the plane z = ground_z; None when it points up or meets it behind (floats)."""
    dz = ray[2]
    if not dz > MIN_RAY_DOWN:
        return None
    t = (ground_z - origin[2]) / dz
    if not t > 0.0:
        return None
    return origin[0] + t * ray[0], origin[1] + t * ray[1], origin[2] + t * ray[2]


def image_tangent(dx: Num, dy: Num, dz: Num, axes: Axes, xp: ModuleType = math) -> tuple[Num, Num]:
    """Image-plane tangents (x/z, y/z in the camera frame) of a world vector from the camera."""
    right, down, axis = axes
    x = right[0] * dx + right[1] * dy + right[2] * dz
    y = down[0] * dx + down[1] * dy + down[2] * dz
    return tangent_of(x, y, axis[0] * dx + axis[1] * dy + axis[2] * dz, xp)


def tangent_of(x: Num, y: Num, z: Num, xp: ModuleType = math) -> tuple[Num, Num]:
    """Image-plane tangents of a point at (x, y, z) in camera coordinates."""
    depth = max(z, MIN_TANGENT_DEPTH) if xp is math else xp.maximum(z, MIN_TANGENT_DEPTH)
    return x / depth, y / depth
