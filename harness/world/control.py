"""Cascaded PID, as the seed and PX4 fly it.

  position loops (50 Hz):  altitude P -> vertical-velocity PI -> collective thrust
                           horizontal P -> velocity PI -> tilt setpoints
  attitude loop (250 Hz):  quaternion-error P -> body-rate setpoints
  rate loop (500 Hz):      PID on body rates (D on the measurement) -> torque
  mixer:                   [T, tau] -> four rotor thrusts, clipped to [0, T_max]

Gains are data (:class:`ControlParams`), read from the scenario's gains file.
Angular loops output angular acceleration; torque = J alpha with the
controller's nominal inertia, so the gains do not depend on the airframe.
"""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from estimators import frames
from estimators.pipeline import Estimate
from estimators.struct import pytree


@pytree
class ControlParams:
    rate_kp: jnp.ndarray        # (3,) 1/s
    rate_ki: jnp.ndarray        # (3,) 1/s^2
    rate_kd: jnp.ndarray        # (3,)
    rate_ilim: jnp.ndarray      # (3,) rad/s^2
    att_kp: jnp.ndarray         # (3,) 1/s
    att_rate_lim: jnp.ndarray   # (3,) rad/s
    alt_kp_pos: jnp.ndarray
    alt_kp_vel: jnp.ndarray
    alt_ki_vel: jnp.ndarray
    alt_ilim: jnp.ndarray
    alt_vup: jnp.ndarray
    alt_vdown: jnp.ndarray
    hor_kp_pos: jnp.ndarray
    hor_kp_vel: jnp.ndarray
    hor_ki_vel: jnp.ndarray
    hor_ilim: jnp.ndarray
    hor_vmax: jnp.ndarray
    tilt_max_rad: jnp.ndarray
    mass_kg: jnp.ndarray        # nominal, as the controller believes it
    inertia_kgm2: jnp.ndarray   # (3,) nominal
    mix_inv: jnp.ndarray        # (4, 4) [T, tau_x, tau_y, tau_z] -> rotor thrusts
    thrust_max_n: jnp.ndarray
    gravity_mps2: jnp.ndarray
    dt_s: jnp.ndarray           # rate-loop period
    dt_pos_s: jnp.ndarray       # position-loop period


@pytree
class Setpoint:
    h_m: jnp.ndarray        # () height above ground
    vz_ff_mps: jnp.ndarray  # () climb feed-forward
    pos_xy_m: jnp.ndarray   # (2,) world ENU
    yaw_rad: jnp.ndarray    # ()
    excite_mps2: jnp.ndarray  # (3,) identification input added to the acceleration commands: [vertical, world x, world y]
    excite_tilt_rad: jnp.ndarray  # () added to the roll and pitch setpoints
    level: jnp.ndarray      # () bool: no horizontal hold, zero tilt setpoints (a loss-of-position failsafe)


@pytree
class ControlState:
    rate_int: jnp.ndarray   # (3,)
    prev_rate: jnp.ndarray  # (3,)
    rate_sp: jnp.ndarray    # (3,) held between attitude updates
    thrust_n: jnp.ndarray   # () held between position updates
    tilt_sp: jnp.ndarray    # (2,) roll, pitch setpoints, rad
    alt_int: jnp.ndarray    # ()
    hor_int: jnp.ndarray    # (2,)
    motor_cmd_n: jnp.ndarray  # (4,)


@pytree
class ExcitationParams:
    """An identification input the flight controller adds to its loops (as
    PX4's system-identification mode does): signal(t) in [-1, 1] times each
    loop's amplitude, inside [start_s, start_s + duration_s)."""
    kind: jnp.ndarray          # () int32: EXCITATION_KINDS index
    start_s: jnp.ndarray
    duration_s: jnp.ndarray
    f0_hz: jnp.ndarray         # chirp: linear sweep from f0 to f1
    f1_hz: jnp.ndarray
    amp_mps2: jnp.ndarray      # (3,) [vertical, world x, world y] m/s^2
    amp_tilt_rad: jnp.ndarray  # () roll and pitch


EXCITATION_KINDS = ("none", "step", "doublet", "chirp")


def excitation(t_s, p: ExcitationParams):
    """signal(t) in [-1, 1]: step (1 in the window), doublet (+1 then -1),
    linear chirp sin(2 pi (f0 t' + (f1 - f0) t'^2 / (2 D))), t' = t - start."""
    tp = t_s - p.start_s
    on = (tp >= 0) & (tp < p.duration_s)
    phase = 2 * jnp.pi * (p.f0_hz * tp + (p.f1_hz - p.f0_hz) * tp * tp / (2 * p.duration_s))
    sig = jnp.where(p.kind == 1, 1.0, jnp.where(p.kind == 2, jnp.where(tp < 0.5 * p.duration_s, 1.0, -1.0),
                                                   jnp.where(p.kind == 3, jnp.sin(phase), 0.0)))
    return jnp.where(on, sig, 0.0)


def mixer_inverse(rotor_pos_b: np.ndarray, spin: np.ndarray, torque_per_thrust_m: float) -> np.ndarray:
    """Inverse of the allocation [T; tau] = B f for thrust along body +z."""
    x, y = rotor_pos_b[:, 0], rotor_pos_b[:, 1]
    B = np.stack([np.ones(4), y, -x, -spin * torque_per_thrust_m])
    return np.linalg.inv(B)


def init(p: ControlParams) -> ControlState:
    z3 = jnp.zeros(3, p.rate_kp.dtype)
    z = jnp.zeros((), p.rate_kp.dtype)
    return ControlState(rate_int=z3, prev_rate=z3, rate_sp=z3, thrust_n=z, tilt_sp=jnp.zeros(2, z.dtype),
                        alt_int=z, hor_int=jnp.zeros(2, z.dtype), motor_cmd_n=jnp.zeros(4, z.dtype))


def position_loop(s: ControlState, est: Estimate, sp: Setpoint, integrate, p: ControlParams) -> ControlState:
    g = p.gravity_mps2
    vz_sp = jnp.clip(p.alt_kp_pos * (sp.h_m - est.h_m) + sp.vz_ff_mps, -p.alt_vdown, p.alt_vup)
    ez = vz_sp - est.h_dot_mps
    alt_int = jnp.where(integrate, jnp.clip(s.alt_int + p.alt_ki_vel * ez * p.dt_pos_s, -p.alt_ilim, p.alt_ilim), s.alt_int)
    az = p.alt_kp_vel * ez + alt_int + sp.excite_mps2[0]
    roll, pitch = est.rpy_rad[0], est.rpy_rad[1]
    tilt = jnp.maximum(jnp.cos(roll) * jnp.cos(pitch), 0.5)
    thrust = jnp.clip(p.mass_kg * (g + az) / tilt, 0.0, 4.0 * p.thrust_max_n)

    v_sp = p.hor_kp_pos * (sp.pos_xy_m - est.pos_xy_m)
    n = jnp.linalg.norm(v_sp)
    v_sp = v_sp * jnp.minimum(1.0, p.hor_vmax / jnp.maximum(n, 1e-9))
    ev = v_sp - est.vel_xy_mps
    hor_int = jnp.where(integrate & ~sp.level,
                        jnp.clip(s.hor_int + p.hor_ki_vel * ev * p.dt_pos_s, -p.hor_ilim, p.hor_ilim), s.hor_int)
    a_w = jnp.where(sp.level, 0.0, p.hor_kp_vel * ev + hor_int + sp.excite_mps2[1:])
    a_h = frames.rot2d(-est.rpy_rad[2], a_w)
    tilt_sp = jnp.stack([-jnp.arctan2(a_h[1], g), jnp.arctan2(a_h[0], g)])
    tn = jnp.linalg.norm(tilt_sp)
    tilt_sp = tilt_sp * jnp.minimum(1.0, p.tilt_max_rad / jnp.maximum(tn, 1e-9))
    return s.replace(thrust_n=thrust, tilt_sp=tilt_sp, alt_int=alt_int, hor_int=hor_int)


def attitude_loop(s: ControlState, est: Estimate, sp: Setpoint, p: ControlParams) -> ControlState:
    tilt = s.tilt_sp + sp.excite_tilt_rad
    q_sp = frames.euler_to_quat_wxyz(jnp.stack([tilt[0], tilt[1], sp.yaw_rad]))
    q_e = frames.quat_wxyz_mul(frames.quat_wxyz_conj(est.quat_wxyz), q_sp)
    q_e = q_e * jnp.where(q_e[0] < 0, -1.0, 1.0)
    rate_sp = jnp.clip(2.0 * p.att_kp * q_e[1:], -p.att_rate_lim, p.att_rate_lim)
    return s.replace(rate_sp=rate_sp)


def rate_loop(s: ControlState, est: Estimate, integrate, armed, p: ControlParams) -> ControlState:
    e = s.rate_sp - est.rate_rps
    rate_int = jnp.where(integrate, jnp.clip(s.rate_int + p.rate_ki * e * p.dt_s, -p.rate_ilim, p.rate_ilim), s.rate_int)
    d = -(est.rate_rps - s.prev_rate) / p.dt_s
    alpha = p.rate_kp * e + rate_int + p.rate_kd * d
    u = jnp.concatenate([s.thrust_n[None], p.inertia_kgm2 * alpha])
    f = jnp.clip(p.mix_inv @ u, 0.0, p.thrust_max_n)
    return s.replace(rate_int=rate_int, prev_rate=est.rate_rps, motor_cmd_n=jnp.where(armed, f, 0.0))
