"""Mahony complementary filter on SO(3) with gyro-bias integral.

Mahony, Hamel, Pflimlin, "Nonlinear Complementary Filters on the Special
Orthogonal Group", IEEE TAC 53(5), 2008 (the explicit filter with bias).
Accelerometer corrects roll and pitch; the magnetometer corrects heading
only (its correction is projected on the world vertical).
"""
from __future__ import annotations

import jax.numpy as jnp

from estimators import frames
from estimators.struct import pytree


@pytree
class AttitudeParams:
    kp: jnp.ndarray          # () proportional gain, rad/s per unit error
    ki: jnp.ndarray          # () bias integral gain, 1/s^2
    k_mag: jnp.ndarray       # () heading gain relative to kp
    accel_gate: jnp.ndarray  # () accel used only where | |a|/g - 1 | < accel_gate
    mag_ref_world: jnp.ndarray  # (3,) unit Earth field, world ENU
    gravity_mps2: jnp.ndarray   # ()


@pytree
class AttitudeState:
    quat_wxyz: jnp.ndarray   # (4,) body->world estimate
    gyro_bias_rps: jnp.ndarray  # (3,) body FLU


def triad_quat_wxyz(accel_body, mag_body, mag_ref_world):
    """Attitude from one accel (specific force) and one mag sample (TRIAD)."""
    up_b = accel_body / jnp.linalg.norm(accel_body)
    m_b = mag_body / jnp.linalg.norm(mag_body)
    e_b = jnp.cross(m_b, up_b)            # body-frame 'east-like' axis
    e_b = e_b / jnp.linalg.norm(e_b)
    n_b = jnp.cross(up_b, e_b)
    up_w = jnp.array([0.0, 0.0, 1.0], accel_body.dtype)
    e_w = jnp.cross(mag_ref_world, up_w)
    e_w = e_w / jnp.linalg.norm(e_w)
    n_w = jnp.cross(up_w, e_w)
    # R maps body triad to world triad: R = W B^T.
    W = jnp.stack([up_w, e_w, n_w], axis=1)
    B = jnp.stack([up_b, e_b, n_b], axis=1)
    return rotmat_to_quat_wxyz(W @ B.T)


def rotmat_to_quat_wxyz(R):
    """Quaternion of a proper rotation matrix (3, 3), branch-free (Shepperd-like)."""
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    cands = jnp.stack([
        jnp.stack([1 + tr, R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]),
        jnp.stack([R[2, 1] - R[1, 2], 1 + R[0, 0] - R[1, 1] - R[2, 2], R[0, 1] + R[1, 0], R[0, 2] + R[2, 0]]),
        jnp.stack([R[0, 2] - R[2, 0], R[0, 1] + R[1, 0], 1 - R[0, 0] + R[1, 1] - R[2, 2], R[1, 2] + R[2, 1]]),
        jnp.stack([R[1, 0] - R[0, 1], R[0, 2] + R[2, 0], R[1, 2] + R[2, 1], 1 - R[0, 0] - R[1, 1] + R[2, 2]]),
    ])
    diag = jnp.stack([tr, R[0, 0], R[1, 1], R[2, 2]])
    q = cands[jnp.argmax(diag)]
    q = q / jnp.linalg.norm(q)
    return q * jnp.where(q[0] < 0, -1.0, 1.0)


def init(accel_body, mag_body, p: AttitudeParams) -> AttitudeState:
    return AttitudeState(
        quat_wxyz=triad_quat_wxyz(accel_body, mag_body, p.mag_ref_world),
        gyro_bias_rps=jnp.zeros(3, accel_body.dtype),
    )


def step(s: AttitudeState, gyro_rps, accel_mps2, mag, mag_valid, dt_s, p: AttitudeParams):
    """One IMU sample. gyro (3,) rad/s body, accel (3,) m/s^2 specific force body,
    mag (3,) any unit body, mag_valid () bool. Returns (state, rate_rps (3,))."""
    R = frames.quat_wxyz_to_rotmat(s.quat_wxyz)
    up_b = R[2, :]  # world +z in body
    a_norm = jnp.linalg.norm(accel_mps2)
    use_acc = jnp.abs(a_norm / p.gravity_mps2 - 1.0) < p.accel_gate
    e_acc = jnp.where(use_acc, jnp.cross(accel_mps2 / jnp.maximum(a_norm, 1e-6), up_b), 0.0)
    # Heading error: measured vs reference field, both projected on the
    # horizontal plane of the estimated attitude (so the gain does not depend
    # on the field's inclination), applied about the world vertical.
    m_w = R @ mag
    m_h = m_w[:2] / jnp.maximum(jnp.linalg.norm(m_w[:2]), 1e-9)
    r_h = p.mag_ref_world[:2] / jnp.maximum(jnp.linalg.norm(p.mag_ref_world[:2]), 1e-9)
    sin_err = m_h[0] * r_h[1] - m_h[1] * r_h[0]
    e_mag = jnp.where(mag_valid, sin_err * p.k_mag, 0.0) * up_b
    e = e_acc + e_mag
    bias = s.gyro_bias_rps - p.ki * e * dt_s
    rate = gyro_rps - bias
    omega = rate + p.kp * e
    q = frames.quat_wxyz_mul(s.quat_wxyz, frames.quat_wxyz_from_rotvec(omega * dt_s))
    return AttitudeState(quat_wxyz=frames.quat_wxyz_normalize(q), gyro_bias_rps=bias), rate
