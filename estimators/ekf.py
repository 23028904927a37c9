"""A joint EKF on position, velocity and height from IMU, optical flow and
range, in the manner of PX4 EKF2's flow fusion and the Crazyflie Kalman
estimator: the state-of-the-art comparison the seed lacks.

State x = [p_x, p_y, h, v_x, v_y, v_z]: horizontal position (world ENU, m),
height of the CG above the floor (m), velocity (world, m/s).  Attitude comes
from the Mahony filter (not re-estimated here).  Prediction at the IMU rate
with the accelerometer rotated to the world.  Updates:

* range: h = range + offset, gated on the normalised innovation; as in the
  seed's height filter, reset_count consecutive rejected ranges within
  reset_tol_m of each other (a real step in the ground: flying onto a box)
  re-initialise the height to the range, variance r_range_m^2, its
  correlations with the rest of the state cleared;
* flow: the raw flow of a frame (px over the frame period T) is predicted
  from the state as translation over the camera's height minus nothing else
  -- the rotation over the frame, from the integrated gyro, is added to the
  prediction (PX4 subtracts it from the measurement: the same), so
      u = f T (-v_bx / h_c) + f theta_y,   v = f T (v_by / h_c) + f theta_x,
  with v_b the camera's velocity in the body frame (lever arm included) and
  h_c the camera's height.  Its noise is quality-weighted,
  sigma = flow_noise_px / max(quality, 0.1), and it is gated (chi^2, 2 dof).
  Flow is fused only inside the same altitude gate as the seed's.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from estimators import frames
from estimators.horizontal import FlowNavParams, flow_used
from estimators.struct import pytree, tree_where


@pytree
class EkfParams:
    accel_psd: jnp.ndarray      # () m^2/s^3 per axis, accelerometer noise and bias, velocity random walk
    r_range_m: jnp.ndarray      # ()
    flow_noise_px: jnp.ndarray  # () at quality 1
    gate_sigma: jnp.ndarray     # () range gate
    gate_chi2_flow: jnp.ndarray  # () flow gate on the 2-dof NIS
    range_offset_m: jnp.ndarray  # () h = range + offset
    reset_count: jnp.ndarray    # () consistent rejected ranges before the height re-initialises
    reset_tol_m: jnp.ndarray    # () rejected ranges this close to the previous one are consistent


@pytree
class EkfState:
    x: jnp.ndarray         # (6,)
    P: jnp.ndarray         # (6, 6)
    gyro_int: jnp.ndarray  # (3,) since the last frame
    n_reject: jnp.ndarray  # () int32 consecutive consistent range rejections
    last_reject_m: jnp.ndarray  # () the last rejected range + offset, m
    n_flow_fused: jnp.ndarray  # () int32 flow updates taken
    flow_nis: jnp.ndarray      # () the last frame's flow NIS (2 dof), the flow gate's statistic
    n_flow_gated: jnp.ndarray  # () int32 frames the flow gate rejected (of frames it would fuse)


def init(h0_m, dtype=jnp.float32) -> EkfState:
    x = jnp.zeros(6, dtype).at[2].set(h0_m)
    P = jnp.diag(jnp.asarray([1e-4, 1e-4, 1e-2, 1e-2, 1e-2, 1e-2], dtype))
    return EkfState(x=x, P=P, gyro_int=jnp.zeros(3, dtype), n_reject=jnp.zeros((), jnp.int32),
                    last_reject_m=jnp.zeros((), dtype), n_flow_fused=jnp.zeros((), jnp.int32),
                    flow_nis=jnp.zeros((), dtype), n_flow_gated=jnp.zeros((), jnp.int32))


def predict(s: EkfState, quat_wxyz, accel_b, rate_b, dt_s, p: EkfParams, g=9.81) -> EkfState:
    a = frames.rotate_body_to_world(quat_wxyz, accel_b) - jnp.asarray([0.0, 0.0, g], accel_b.dtype)
    F = jnp.eye(6, dtype=s.x.dtype).at[0:3, 3:6].set(jnp.eye(3, dtype=s.x.dtype) * dt_s)
    x = F @ s.x + jnp.concatenate([0.5 * dt_s * dt_s * a, dt_s * a])
    q = p.accel_psd
    Q = jnp.zeros((6, 6), s.x.dtype)
    Q = Q.at[0:3, 0:3].set(jnp.eye(3, dtype=s.x.dtype) * q * dt_s ** 3 / 3)
    Q = Q.at[0:3, 3:6].set(jnp.eye(3, dtype=s.x.dtype) * q * dt_s ** 2 / 2)
    Q = Q.at[3:6, 0:3].set(jnp.eye(3, dtype=s.x.dtype) * q * dt_s ** 2 / 2)
    Q = Q.at[3:6, 3:6].set(jnp.eye(3, dtype=s.x.dtype) * q * dt_s)
    return s.replace(x=x, P=F @ s.P @ F.T + Q, gyro_int=s.gyro_int + rate_b * dt_s)


def _update(x, P, nu, H, R):
    S = H @ P @ H.T + R
    K = P @ H.T @ jnp.linalg.inv(S)
    I_KH = jnp.eye(P.shape[0], dtype=P.dtype) - K @ H
    return x + K @ nu, I_KH @ P @ I_KH.T + K @ R @ K.T, nu @ jnp.linalg.solve(S, nu)


def update_range(s: EkfState, range_m, valid, p: EkfParams) -> EkfState:
    """Fuse one range (m, masked by valid); a run of consistent rejections re-initialises h."""
    z = range_m + p.range_offset_m
    H = jnp.zeros((1, 6), s.x.dtype).at[0, 2].set(1.0)
    x, P, nis = _update(s.x, s.P, jnp.atleast_1d(z - s.x[2]), H, jnp.atleast_2d(p.r_range_m ** 2))
    ok = nis <= p.gate_sigma ** 2
    n_rej = jnp.where(jnp.abs(z - s.last_reject_m) < p.reset_tol_m, s.n_reject + 1, 1)
    reset = ~ok & (n_rej.astype(p.reset_count.dtype) >= p.reset_count)
    keep = jnp.arange(6) != 2
    P_reset = jnp.where(keep[:, None] & keep[None, :], s.P, 0.0).at[2, 2].set(p.r_range_m ** 2)
    x = jnp.where(ok, x, jnp.where(reset, s.x.at[2].set(z), s.x))
    P = jnp.where(ok, P, jnp.where(reset, P_reset, s.P))
    out = s.replace(x=x, P=P, n_reject=jnp.where(ok | reset, 0, n_rej).astype(jnp.int32),
                    last_reject_m=jnp.where(ok, s.last_reject_m, z))
    return tree_where(valid, out, s)


def predicted_flow(x, quat_wxyz, rate_b, gyro_int, nav: FlowNavParams):
    """Flow (u, v) px over one frame predicted from the state x (6,)."""
    R = frames.quat_wxyz_to_rotmat(quat_wxyz)
    v_b = R.T @ x[3:6] + jnp.cross(rate_b, nav.cam_pos_b)       # camera velocity, body
    h_c = jnp.maximum(x[2] + (R @ nav.cam_pos_b)[2], 0.05)      # camera height
    fT = nav.f_px * nav.frame_dt_s
    return jnp.stack([-fT * v_b[0] / h_c + nav.f_px * gyro_int[1], fT * v_b[1] / h_c + nav.f_px * gyro_int[0]])


def update_flow(s: EkfState, flow_px, quality, frame, quat_wxyz, rate_b, nav: FlowNavParams, p: EkfParams) -> EkfState:
    """Fuse one frame's raw flow (on frame ticks, inside the altitude gate)."""
    z_hat = predicted_flow(s.x, quat_wxyz, rate_b, s.gyro_int, nav)
    H = jax.jacfwd(predicted_flow)(s.x, quat_wxyz, rate_b, s.gyro_int, nav)
    sigma = p.flow_noise_px / jnp.maximum(quality, 0.1)
    x, P, nis = _update(s.x, s.P, flow_px - z_hat, H, jnp.eye(2, dtype=s.x.dtype) * sigma ** 2)
    offered = flow_used(s.x[2], quality, frame, nav)
    take = offered & (nis <= p.gate_chi2_flow)
    out = s.replace(x=jnp.where(take, x, s.x), P=jnp.where(take, P, s.P),
                    n_flow_fused=s.n_flow_fused + take.astype(jnp.int32),
                    flow_nis=jnp.where(frame, nis, s.flow_nis),
                    n_flow_gated=s.n_flow_gated + (offered & ~take).astype(jnp.int32))
    return out.replace(gyro_int=jnp.where(frame, jnp.zeros_like(s.gyro_int), s.gyro_int))
