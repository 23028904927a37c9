"""Horizontal velocity slot and dead reckoning.

Every horizontal estimator fills the same slot: a horizontal velocity in the
world frame (ENU) and a position obtained by integrating it (dead reckoning,
as in the seed: "these velocities are integrated ... to estimate horizontal
position").  ``oracle`` takes a velocity measurement that already is the true
velocity plus noise (harness/world/sensors.py makes it).  ``paper`` is the seed's
pipeline on the flight controller: a Kalman filter on the raw flow (A = I,
H = I), rotation compensation, scaling to metric velocity with the sonar
height, the altitude gate, then dead reckoning.
"""
from __future__ import annotations

import jax.numpy as jnp

from estimators.struct import pytree, tree_where


@pytree
class HorizontalState:
    vel_xy_mps: jnp.ndarray   # (2,) world ENU
    pos_xy_m: jnp.ndarray     # (2,) world ENU, dead-reckoned


def init(pos_xy_m) -> HorizontalState:
    return HorizontalState(vel_xy_mps=jnp.zeros(2, pos_xy_m.dtype), pos_xy_m=pos_xy_m)


def oracle_step(s: HorizontalState, vel_xy_meas, valid, dt_s) -> HorizontalState:
    """Take the measured velocity when valid, then integrate over dt_s."""
    vel = jnp.where(valid, vel_xy_meas, s.vel_xy_mps)
    return HorizontalState(vel_xy_mps=vel, pos_xy_m=s.pos_xy_m + vel * dt_s)


@pytree
class FlowNavParams:
    """The seed's flight-controller side of the flow pipeline."""
    q_px: jnp.ndarray          # () flow KF process noise std per frame
    r_px: jnp.ndarray          # () flow KF measurement noise std
    quality_min: jnp.ndarray   # ()
    gate_chi2: jnp.ndarray     # () innovation gate on the flow KF's 2-dof NIS, where the variant gates (flow_gate)
    gate_h_min_m: jnp.ndarray  # ()
    gate_h_max_m: jnp.ndarray  # ()
    f_px: jnp.ndarray          # () focal length, px
    ppr_seed: jnp.ndarray      # (2,) the paper's (R_y / F_alpha, R_x / F_beta), px/rad
    ppr_axis: jnp.ndarray      # (2,) per image axis (R_x / F_alpha, R_y / F_beta), px/rad
    cam_pos_b: jnp.ndarray     # (3,) camera position from the CG, body FLU, m
    frame_dt_s: jnp.ndarray    # () camera frame period


@pytree
class FlowNavState:
    flow_x: jnp.ndarray     # (2,) filtered flow, px/frame (u, v)
    flow_P: jnp.ndarray     # (2, 2)
    rpy_prev: jnp.ndarray   # (3,) attitude estimate at the last frame
    gyro_int: jnp.ndarray   # (3,) body rate integrated since the last frame, rad
    nis: jnp.ndarray        # () the last frame's normalised innovation squared (2 dof), the gate's statistic
    n_gated: jnp.ndarray    # () int32 frames the innovation gate rejected (of frames the chain would take)


def flow_nav_init(rpy0, p: FlowNavParams) -> FlowNavState:
    z2 = jnp.zeros(2, rpy0.dtype)
    return FlowNavState(flow_x=z2, flow_P=jnp.eye(2, dtype=rpy0.dtype) * p.r_px ** 2, rpy_prev=rpy0,
                        gyro_int=jnp.zeros(3, rpy0.dtype), nis=jnp.zeros((), rpy0.dtype),
                        n_gated=jnp.zeros((), jnp.int32))


COMPENSATIONS = ("seed", "corrected", "gyro", "none")


def rotation_flow_px(d_rpy, gyro_int, p: FlowNavParams, compensation):
    """Image flow (u, v) px that an attitude change alone produces.

    Pitching nose-down by d_theta moves the floor under the camera toward
    +u (the nose); rolling right-side-down by d_phi moves it toward +v.
    ``seed``: the paper's u_e = d_theta R_y / F_alpha, v_e = d_phi R_x / F_beta
    (note its axes are crossed); ``corrected``: each axis's own pixels per
    radian; ``gyro``: the integrated body rates times the focal length (PX4);
    ``none``: no compensation (an ablation).  compensation: a name or its
    COMPENSATIONS index (an int32 array: every mode is computed, one selected)."""
    if isinstance(compensation, str):
        compensation = COMPENSATIONS.index(compensation)
    modes = jnp.stack([
        jnp.stack([d_rpy[1] * p.ppr_seed[0], d_rpy[0] * p.ppr_seed[1]]),
        jnp.stack([d_rpy[1] * p.ppr_axis[0], d_rpy[0] * p.ppr_axis[1]]),
        p.f_px * jnp.stack([gyro_int[1], gyro_int[0]]),
        jnp.zeros(2, d_rpy.dtype)])
    return modes[compensation]


def divergence_flow_px(rpy, vz_mps, h_cam_m, p: FlowNavParams):
    """Mean region flow (u, v) px/frame that vertical motion alone produces
    under tilt: the image expands about the nadir, which a tilt moves off the
    centre of the (centred) region grid by f tan(angle), so the average picks
    up (f tan(pitch), f tan(roll)) * vz dt / h."""
    k = p.f_px * vz_mps * p.frame_dt_s / h_cam_m
    return jnp.stack([jnp.tan(rpy[1]), jnp.tan(rpy[0])]) * k


def flow_to_body_velocity(flow_c, h_cam_m, rate_rps, p: FlowNavParams):
    """Compensated flow (u, v) px/frame -> CG velocity (x, y) body m/s.

    v = flow * h / (f dt) (the seed leaves this step out); u runs along body
    +x with the floor moving opposite to the vehicle, v along body -y; then
    the lever arm omega x r of a camera off the CG is removed."""
    scale = h_cam_m / (p.f_px * p.frame_dt_s)
    v_cam = jnp.stack([-flow_c[0] * scale, flow_c[1] * scale])
    return v_cam - jnp.cross(rate_rps, p.cam_pos_b)[:2]


def in_gate(h_m, p: FlowNavParams):
    """() bool: the height h_m (m, of the CG) is inside the flow's altitude gate."""
    return (h_m >= p.gate_h_min_m) & (h_m <= p.gate_h_max_m)


def flow_used(h_m, quality, frame, p: FlowNavParams):
    """() bool: the seed's chain takes a velocity from this tick's flow (a frame tick, inside
    the altitude gate at height h_m, quality at or above quality_min)."""
    return frame & in_gate(h_m, p) & (quality >= p.quality_min)


def flow_innovation(fs: FlowNavState, flow_px, p: FlowNavParams):
    """The flow KF's prediction for a new frame: (P_pred (2, 2), K (2, 2), innovation (2,) px,
    its normalised square NIS ()): nu = flow_px - x, S = P + (q^2 + r^2) I, NIS = nu' S^-1 nu,
    chi^2 with 2 dof where the model holds."""
    eye = jnp.eye(2, dtype=fs.flow_P.dtype)
    P_pred = fs.flow_P + eye * p.q_px ** 2
    S = P_pred + eye * p.r_px ** 2
    nu = flow_px - fs.flow_x
    S_inv = jnp.linalg.inv(S)          # one factorisation per tick for the gain and the NIS
    return P_pred, P_pred @ S_inv, nu, nu @ S_inv @ nu


def paper_step(s: HorizontalState, fs: FlowNavState, flow_px, quality, frame, rpy, rate_rps, h_m, dt_s,
               p: FlowNavParams, compensation, flow_kf, vz_for_divergence, divergence_removed, flow_gate=False,
               reject_hold=False):
    """One IMU tick of the seed pipeline; the flow parts run on frame ticks.
    h_m is the height that scales the flow (and gates it).  Outside the
    altitude gate, or on a poor frame, the velocity is taken as zero (the
    seed's camera is off there) and the position is held.  The ablations are
    data: compensation (see rotation_flow_px); flow_kf () bool, False takes the
    raw flow; divergence_removed () bool, True removes the divergence term of
    vertical motion under tilt using vz_for_divergence (m/s, up); flow_gate () bool (not the
    seed's): a frame whose NIS (:func:`flow_innovation`) exceeds p.gate_chi2 is rejected as a
    poor frame is (the KF predicts over it), and counted; reject_hold () bool (not the seed's): a
    frame the chain rejects inside the altitude gate (quality below quality_min, or gated) keeps
    the last velocity, dead-reckoning on it, where the seed takes zero."""
    gyro_int = fs.gyro_int + rate_rps * dt_s
    P_pred, K, nu, nis = flow_innovation(fs, flow_px, p)
    offered = flow_used(h_m, quality, True, p)
    gated = flow_gate & offered & (nis > p.gate_chi2)
    use = (quality >= p.quality_min) & ~gated
    x_upd = fs.flow_x + K @ nu
    P_upd = (jnp.eye(2, dtype=K.dtype) - K) @ P_pred
    x = jnp.where(use, jnp.where(flow_kf, x_upd, flow_px), fs.flow_x)
    P = jnp.where(use, P_upd, P_pred)
    d = rpy - fs.rpy_prev
    d_rpy = jnp.arctan2(jnp.sin(d), jnp.cos(d))
    comp = rotation_flow_px(d_rpy, gyro_int, p, compensation)
    h_cam = h_m + p.cam_pos_b[2]
    div = divergence_flow_px(rpy, vz_for_divergence, jnp.maximum(h_cam, 0.05), p)
    comp = comp + jnp.where(divergence_removed, div, 0.0)
    v_b = flow_to_body_velocity(x - comp, h_cam, rate_rps, p)
    good = offered & ~gated
    c, sn = jnp.cos(rpy[2]), jnp.sin(rpy[2])
    v_w = jnp.stack([c * v_b[0] - sn * v_b[1], sn * v_b[0] + c * v_b[1]])
    held = reject_hold & in_gate(h_m, p)
    vel_frame = jnp.where(good, v_w, jnp.where(held, s.vel_xy_mps, 0.0))
    fs_new = FlowNavState(flow_x=x, flow_P=P, rpy_prev=rpy, gyro_int=jnp.zeros_like(gyro_int), nis=nis,
                          n_gated=fs.n_gated + gated.astype(jnp.int32))
    fs = tree_where(frame, fs_new, fs.replace(gyro_int=gyro_int))
    vel = jnp.where(frame, vel_frame, s.vel_xy_mps)
    return HorizontalState(vel_xy_mps=vel, pos_xy_m=s.pos_xy_m + vel * dt_s), fs, frame & good
