"""Frames, quaternions and Euler angles: the one place they are converted.

Conventions (used everywhere in the project):
* world frame ENU, z up (MuJoCo's); body frame FLU (x forward, y left, z up);
* quaternions are Hamilton, scalar first, named ``quat_wxyz``; ``quat_wxyz``
  rotates body vectors into the world: v_world = R(q) v_body;
* Euler angles are intrinsic Z-Y-X (yaw, pitch, roll) of the FLU body in ENU:
  positive pitch tilts the nose down (thrust then accelerates the vehicle
  along +x), positive roll lowers the right side (thrust accelerates along -y);
* the downward camera looks along body -z; image u runs along body +x and
  image v along body -y.
"""
from __future__ import annotations

import jax.numpy as jnp


def quat_wxyz_mul(q1, q2):
    """Hamilton product q1 * q2; (..., 4) wxyz."""
    w1, x1, y1, z1 = jnp.moveaxis(q1, -1, 0)
    w2, x2, y2, z2 = jnp.moveaxis(q2, -1, 0)
    return jnp.stack([
        w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
    ], axis=-1)


def quat_wxyz_conj(q):
    """Conjugate (the inverse of a unit quaternion); (..., 4) wxyz."""
    return q * jnp.array([1.0, -1.0, -1.0, -1.0], dtype=q.dtype)


def quat_wxyz_normalize(q):
    return q / jnp.linalg.norm(q, axis=-1, keepdims=True)


def quat_wxyz_to_rotmat(q):
    """Rotation matrix (..., 3, 3) taking body vectors to world vectors."""
    w, x, y, z = jnp.moveaxis(q, -1, 0)
    return jnp.stack([
        jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], axis=-2)


def rotate_body_to_world(q, v_body):
    """v_world = R(q) v_body; q (..., 4) wxyz, v (..., 3)."""
    return jnp.einsum("...ij,...j->...i", quat_wxyz_to_rotmat(q), v_body)


def rotate_world_to_body(q, v_world):
    """v_body = R(q)^T v_world."""
    return jnp.einsum("...ji,...j->...i", quat_wxyz_to_rotmat(q), v_world)


def quat_wxyz_to_euler(q):
    """(roll, pitch, yaw) in rad, (..., 3), intrinsic Z-Y-X."""
    w, x, y, z = jnp.moveaxis(q, -1, 0)
    roll = jnp.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = jnp.arcsin(jnp.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return jnp.stack([roll, pitch, yaw], axis=-1)


def euler_to_quat_wxyz(rpy):
    """Inverse of :func:`quat_wxyz_to_euler`; rpy (..., 3) rad."""
    r, p, y = jnp.moveaxis(rpy * 0.5, -1, 0)
    cr, sr, cp, sp, cy, sy = jnp.cos(r), jnp.sin(r), jnp.cos(p), jnp.sin(p), jnp.cos(y), jnp.sin(y)
    return jnp.stack([
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    ], axis=-1)


def quat_wxyz_from_rotvec(rv):
    """Exponential map: rotation vector (..., 3) rad -> quaternion wxyz."""
    angle = jnp.linalg.norm(rv, axis=-1, keepdims=True)
    half = 0.5 * angle
    # sin(half)/angle, with its limit 1/2 at zero angle.
    k = jnp.where(angle > 1e-8, jnp.sin(half) / jnp.where(angle > 1e-8, angle, 1.0), 0.5)
    return jnp.concatenate([jnp.cos(half), k * rv], axis=-1)


def tilt_cos(q):
    """cos of the angle between body +z and world +z."""
    w, x, y, z = jnp.moveaxis(q, -1, 0)
    return 1 - 2 * (x * x + y * y)


def rot2d(yaw, v_xy):
    """Rotate (..., 2) vectors by yaw (rad) about +z."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    return jnp.stack([c * v_xy[..., 0] - s * v_xy[..., 1], s * v_xy[..., 0] + c * v_xy[..., 1]], -1)
