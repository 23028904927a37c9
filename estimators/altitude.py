"""The seed's altitude Kalman filter: state [h, h_dot], sonar measures h.

Height h is of the centre of gravity above the surface under the vehicle, m.
Prediction runs at the IMU rate (constant-velocity model, optionally driven by
the accelerometer's vertical specific force); updates run on valid sonar
samples.  Spikes are rejected by a normalised-innovation gate; a run of
rejected samples that agree with each other (a real step in the ground, e.g.
flying onto a box) re-initialises the height.
"""
from __future__ import annotations

import jax.numpy as jnp

from estimators.struct import pytree, tree_where


@pytree
class AltitudeParams:
    accel_psd: jnp.ndarray      # () process noise PSD of vertical accel, m^2/s^3
    r_m: jnp.ndarray            # () measurement std (sonar or barometer), m
    gate_sigma: jnp.ndarray     # () reject if |innovation| > gate_sigma * sqrt(S)
    reset_count: jnp.ndarray    # () consistent rejections before re-initialising
    reset_tol_m: jnp.ndarray    # () rejections within this of each other are 'consistent'
    accel_input: jnp.ndarray    # () 1.0: drive prediction with accelerometer; 0.0: CV model
    offset_m: jnp.ndarray      # () h = measurement + offset (sonar: sensor below the CG; baro: CG at rest)


@pytree
class AltitudeState:
    x: jnp.ndarray          # (2,) [h m, h_dot m/s]
    P: jnp.ndarray          # (2, 2)
    n_reject: jnp.ndarray   # () int32 consecutive consistent rejections
    last_reject_m: jnp.ndarray  # () last rejected measurement, m
    n_rejected_total: jnp.ndarray  # () int32 for diagnostics


def init(h0_m, p: AltitudeParams) -> AltitudeState:
    dt = jnp.asarray(h0_m).dtype
    return AltitudeState(
        x=jnp.stack([jnp.asarray(h0_m), jnp.zeros((), dt)]),
        P=jnp.diag(jnp.array([1.0, 1.0], dt)),
        n_reject=jnp.zeros((), jnp.int32),
        last_reject_m=jnp.zeros((), dt),
        n_rejected_total=jnp.zeros((), jnp.int32),
    )


def predict(s: AltitudeState, accel_up_mps2, dt_s, p: AltitudeParams) -> AltitudeState:
    """accel_up_mps2: () vertical acceleration, world, gravity removed."""
    u = accel_up_mps2 * p.accel_input
    F = jnp.array([[1.0, dt_s], [0.0, 1.0]], s.x.dtype)
    x = F @ s.x + jnp.stack([0.5 * dt_s * dt_s * u, dt_s * u])
    Q = p.accel_psd * jnp.array([[dt_s ** 3 / 3, dt_s ** 2 / 2], [dt_s ** 2 / 2, dt_s]], s.x.dtype)
    return s.replace(x=x, P=F @ s.P @ F.T + Q)


def update(s: AltitudeState, range_m, valid, p: AltitudeParams) -> AltitudeState:
    """Height update from a sonar range or a barometric altitude (masked by valid)."""
    z = range_m + p.offset_m
    R = p.r_m ** 2
    nu = z - s.x[0]
    S = s.P[0, 0] + R
    accept = nu * nu <= (p.gate_sigma ** 2) * S
    K = s.P[:, 0] / S
    x_upd = s.x + K * nu
    P_upd = s.P - jnp.outer(K, s.P[0, :])
    consistent = jnp.abs(z - s.last_reject_m) < p.reset_tol_m
    n_rej = jnp.where(consistent, s.n_reject + 1, 1)
    reset = n_rej.astype(p.reset_count.dtype) >= p.reset_count
    x_reset = jnp.stack([z, s.x[1]])
    P_reset = jnp.diag(jnp.stack([R, s.P[1, 1]]))
    x_rej = jnp.where(reset, x_reset, s.x)
    P_rej = jnp.where(reset, P_reset, s.P)
    x = jnp.where(accept, x_upd, x_rej)
    P = jnp.where(accept, P_upd, P_rej)
    n_new = jnp.where(accept | reset, 0, n_rej)
    out = AltitudeState(
        x=x, P=P, n_reject=n_new.astype(jnp.int32),
        last_reject_m=jnp.where(accept, s.last_reject_m, z),
        n_rejected_total=s.n_rejected_total + (~accept).astype(jnp.int32),
    )
    return tree_where(valid, out, s)
