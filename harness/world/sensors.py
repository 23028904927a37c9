"""Sensor models: IMU (gyro, accelerometer), magnetometer, ultrasonic sonar,
and the oracle velocity sensor.  Each draws its noise from its own key folded
with the step counter, so a rollout's noise does not depend on its batch.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from estimators import frames
from estimators.struct import pytree
from harness.world.vehicle import Boxes

GRAVITY_W = (0.0, 0.0, -9.81)
N_RIM = 32  # rays on the cone rim used against box tops


def speed_of_sound(temp_c):
    """c(T) = 331.3 + 0.606 T  m/s (T in deg C)."""
    return 331.3 + 0.606 * temp_c


@pytree
class ImuParams:
    gyro_noise_density: jnp.ndarray   # () rad/s/sqrt(Hz)
    accel_noise_density: jnp.ndarray  # () m/s^2/sqrt(Hz)
    gyro_bias_rw: jnp.ndarray         # () rad/s^2/sqrt(Hz)
    accel_bias_rw: jnp.ndarray        # () m/s^3/sqrt(Hz)
    gyro_bias_sigma: jnp.ndarray      # ()
    accel_bias_sigma: jnp.ndarray     # ()
    noise_scale: jnp.ndarray          # ()
    gyro_scale_error: jnp.ndarray     # () the gyro reads (1 + this) x the body rate
    mag_noise: jnp.ndarray            # () fraction of the field
    mag_ref_world: jnp.ndarray        # (3,) unit field, ENU


@pytree
class SonarParams:
    temperature_c: jnp.ndarray
    assumed_temperature_c: jnp.ndarray
    half_angle_rad: jnp.ndarray
    min_range_m: jnp.ndarray
    max_range_m: jnp.ndarray
    time_resolution_s: jnp.ndarray
    timing_jitter_s: jnp.ndarray
    spike_prob: jnp.ndarray
    dropout_prob: jnp.ndarray
    floor_absorption: jnp.ndarray
    outage: jnp.ndarray          # (2,) start, duration of a window with no echo, s
    pos_b_m: jnp.ndarray         # (3,) the transducer from the CG, body FLU, m (it ranges along body -z)


@pytree
class BaroParams:
    noise_m: jnp.ndarray        # () white noise
    drift_a: jnp.ndarray        # () Gauss-Markov step factor exp(-dt / tau) at the baro rate
    drift_sigma_m: jnp.ndarray  # () stationary std


def baro_sample(drift, key, z_m, p: BaroParams):
    """Barometric altitude (m above the take-off point) and the advanced drift."""
    k1, k2 = jax.random.split(key)
    drift = p.drift_a * drift + p.drift_sigma_m * jnp.sqrt(1.0 - p.drift_a ** 2) * jax.random.normal(k1, ())
    return z_m + drift + p.noise_m * jax.random.normal(k2, ()), drift


@pytree
class ImuState:
    gyro_bias_rps: jnp.ndarray   # (3,)
    accel_bias_mps2: jnp.ndarray  # (3,)


def imu_init(key, p: ImuParams) -> ImuState:
    kg, ka = jax.random.split(key)
    return ImuState(gyro_bias_rps=p.gyro_bias_sigma * jax.random.normal(kg, (3,)),
                    accel_bias_mps2=p.accel_bias_sigma * jax.random.normal(ka, (3,)))


def imu_sample(s: ImuState, key, omega_b, accel_w, quat_wxyz, dt_s, p: ImuParams):
    """One IMU sample. omega_b (3,) rad/s body; accel_w (3,) m/s^2 world
    (kinematic). Returns (state, gyro (3,), specific force (3,))."""
    k1, k2, k3, k4 = jax.random.split(key, 4)
    f_b = frames.rotate_world_to_body(quat_wxyz, accel_w - jnp.asarray(GRAVITY_W, accel_w.dtype))
    rt = jnp.sqrt(1.0 / dt_s)
    gyro = (1.0 + p.gyro_scale_error) * omega_b + s.gyro_bias_rps + p.noise_scale * p.gyro_noise_density * rt * jax.random.normal(k1, (3,))
    acc = f_b + s.accel_bias_mps2 + p.noise_scale * p.accel_noise_density * rt * jax.random.normal(k2, (3,))
    sq = jnp.sqrt(dt_s)
    s = ImuState(gyro_bias_rps=s.gyro_bias_rps + p.gyro_bias_rw * sq * jax.random.normal(k3, (3,)),
                 accel_bias_mps2=s.accel_bias_mps2 + p.accel_bias_rw * sq * jax.random.normal(k4, (3,)))
    return s, gyro, acc


def mag_sample(key, quat_wxyz, p: ImuParams):
    """Body-frame unit-field magnetometer sample (3,)."""
    return frames.rotate_world_to_body(quat_wxyz, p.mag_ref_world) + p.mag_noise * jax.random.normal(key, (3,))


def cone_range(s_w, axis_w, half_angle, boxes: Boxes, floor_absorption):
    """Distance (m) from the sensor at s_w (3,) to the nearest surface inside the
    cone of half-angle ``half_angle`` about unit axis_w (3,), and that surface's
    absorption.  Surfaces: the floor z = 0 (exact) and box tops (exact where
    the nearest point is interior or on an edge; on the rim to 1/N_RIM)."""
    inf = jnp.asarray(jnp.inf, s_w.dtype)
    cos_a = jnp.cos(half_angle)
    # Floor: nearest point in the cone is the foot of the perpendicular when
    # the tilt is inside the cone, else on the cone edge nearest the vertical.
    h = s_w[2]
    tilt = jnp.arccos(jnp.clip(-axis_w[2], -1.0, 1.0))
    edge = tilt - half_angle
    d_floor = jnp.where(tilt <= half_angle, h, h / jnp.cos(jnp.minimum(edge, 1.5)))
    d_floor = jnp.where((h > 0) & (edge < 1.5), d_floor, inf)
    if boxes.top_z_m.shape[0] == 0:
        return d_floor, floor_absorption
    c, hw, zt = boxes.center_xy_m, boxes.half_xy_m, boxes.top_z_m  # (n,2) (n,2) (n,)
    lo, hi = c - hw, c + hw
    sx, sy = s_w[0], s_w[1]

    def in_cone(p):  # p (..., 3)
        v = p - s_w
        return (v @ axis_w) >= cos_a * jnp.linalg.norm(v, axis=-1)

    cx = jnp.clip(sx, lo[:, 0], hi[:, 0])
    cy = jnp.clip(sy, lo[:, 1], hi[:, 1])
    cand = jnp.stack([
        jnp.stack([cx, cy, zt], -1),                       # interior nearest
        jnp.stack([cx, lo[:, 1], zt], -1), jnp.stack([cx, hi[:, 1], zt], -1),  # edges along x
        jnp.stack([lo[:, 0], cy, zt], -1), jnp.stack([hi[:, 0], cy, zt], -1),  # edges along y
    ], 1)                                                  # (n, 5, 3)
    d_pts = jnp.where(in_cone(cand), jnp.linalg.norm(cand - s_w, axis=-1), inf).min(-1)
    # Rim rays.
    helper = jnp.where(jnp.abs(axis_w[0]) < 0.9, jnp.array([1.0, 0, 0], s_w.dtype), jnp.array([0, 1.0, 0], s_w.dtype))
    e1 = jnp.cross(axis_w, helper); e1 = e1 / jnp.linalg.norm(e1)
    e2 = jnp.cross(axis_w, e1)
    phi = jnp.arange(N_RIM, dtype=s_w.dtype) * (2 * jnp.pi / N_RIM)
    dirs = cos_a * axis_w + jnp.sin(half_angle) * (jnp.cos(phi)[:, None] * e1 + jnp.sin(phi)[:, None] * e2)  # (M,3)
    down = -dirs[:, 2]
    t = (s_w[2] - zt[:, None]) / jnp.where(down > 1e-6, down, 1.0)[None, :]  # (n, M)
    hit = s_w[None, None, :2] + t[..., None] * dirs[None, :, :2]
    inside = jnp.all((hit >= lo[:, None, :]) & (hit <= hi[:, None, :]), -1) & (down > 1e-6)[None, :] & (t > 0)
    d_rim = jnp.where(inside, t, inf).min(-1)
    d_box = jnp.where(s_w[2] > zt, jnp.minimum(d_pts, d_rim), inf)  # (n,)
    j = jnp.argmin(d_box)
    nearest_box = d_box[j]
    use_box = nearest_box < d_floor
    return jnp.where(use_box, nearest_box, d_floor), jnp.where(use_box, boxes.absorption[j], floor_absorption)


def sonar_sample(key, qpos, boxes: Boxes, p: SonarParams, t_s=0.0):
    """One ranging. Returns (reported range m, valid bool, true nearest range m).

    The transducer sits at p.pos_b_m (body FLU) and ranges along body -z.  Time of
    flight at the true speed of sound, jittered and rounded to the time quantum, is
    converted with the speed of sound at the assumed temperature.  No echo
    (dropout, absorption, out of range) reads as max range and is invalid;
    an interference spike is a uniform range inside [min, max] and looks valid.
    """
    k_echo, k_jit, k_spk, k_val = jax.random.split(key, 4)
    R = frames.quat_wxyz_to_rotmat(qpos[3:7])
    s_w = qpos[:3] + R @ p.pos_b_m
    d_true, absorb = cone_range(s_w, -R[:, 2], p.half_angle_rad, boxes, p.floor_absorption)
    tof = 2.0 * d_true / speed_of_sound(p.temperature_c) + p.timing_jitter_s * jax.random.normal(k_jit, ())
    tick = p.time_resolution_s
    # The datasheet's 3 mm is the sensor's resolution, with no stated bias: the echo time is rounded to
    # the nearest quantum (zero-mean error, variance tick^2/12), not truncated (a floor would read
    # short by half a quantum, 1.5 mm).
    tof_q = jnp.where(tick > 0, jnp.round(tof / jnp.where(tick > 0, tick, 1.0)) * tick, tof)
    d_rep = 0.5 * speed_of_sound(p.assumed_temperature_c) * tof_q
    p_echo = (1.0 - p.dropout_prob) * (1.0 - absorb)
    in_outage = (t_s >= p.outage[0]) & (t_s < p.outage[0] + p.outage[1])
    echo = (jax.random.uniform(k_echo, ()) < p_echo) & jnp.isfinite(d_true) & ~in_outage
    spike = jax.random.uniform(k_spk, ()) < p.spike_prob
    d_spike = p.min_range_m + (p.max_range_m - p.min_range_m) * jax.random.uniform(k_val, ())
    d_out = jnp.where(spike, d_spike, d_rep)
    valid = (echo | (spike & ~in_outage)) & (d_out >= p.min_range_m) & (d_out <= p.max_range_m)
    return jnp.where(valid, d_out, p.max_range_m), valid, d_true
