"""Wind: a constant mean plus Dryden turbulence, MIL-F-8785C low-altitude form.

Low altitude (h in ft, clamped to [10, 1000] ft as the standard's form asks):
  L_w = h,  L_u = L_v = h / (0.177 + 0.000823 h)^1.2
  sigma_w = 0.1 W20,  sigma_u = sigma_v = sigma_w / (0.177 + 0.000823 h)^0.4
Spectra (Taylor's frozen turbulence advected at V, the mean wind speed, at
least 0.5 m/s since a hovering vehicle has no airspeed of its own):
  H_u(s) = sigma_u sqrt(2 L_u / (pi V)) / (1 + (L_u/V) s)
  H_v,w(s) = sigma sqrt(L / (pi V)) (1 + sqrt(3) (L/V) s) / (1 + (L/V) s)^2
Each filter is realised in state space with unit-variance stationary output
scaled by sigma, and discretised exactly (zero-order-hold noise by Van Loan),
so the sample variance of each component is sigma^2 at any step size.
Components: u along the mean wind, v across it (to its left), w up.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg

from estimators.struct import pytree

FT = 0.3048
V_MIN_MPS = 0.5


@pytree
class WindParams:
    mean_w: jnp.ndarray    # (3,) mean air velocity, world ENU, m/s
    dir_xy: jnp.ndarray    # (2,) unit vector of the mean wind (u axis)
    Ad: jnp.ndarray        # (5, 5) discrete transition (u: 1 state, v: 2, w: 2)
    Ld: jnp.ndarray        # (5, 5) Cholesky factor of the discrete noise covariance
    C: jnp.ndarray         # (3, 5) output map to (u, v, w) m/s
    P0_chol: jnp.ndarray   # (5, 5) Cholesky factor of the stationary covariance


def dryden_scales(alt_m: float, w20_mps: float):
    """(L_u, L_v, L_w) m and (sigma_u, sigma_v, sigma_w) m/s, MIL-F-8785C low altitude."""
    h = float(np.clip(alt_m / FT, 10.0, 1000.0))
    k = 0.177 + 0.000823 * h
    L_w = h * FT
    L_u = h / k ** 1.2 * FT
    s_w = 0.1 * w20_mps
    s_u = s_w / k ** 0.4
    return (L_u, L_u, L_w), (s_u, s_u, s_w)


def _second_order(tau: float):
    """Unit-variance realisation of (1 + sqrt3 tau s)/(1 + tau s)^2 (times a gain).

    x' = A x + B n (n unit-intensity white), y = C x.  Its stationary output
    variance is 1 by construction (see module docstring)."""
    A = np.array([[0.0, 1.0], [-1.0 / tau ** 2, -2.0 / tau]])
    B = np.array([[0.0], [1.0]])
    C = np.array([[1.0 / tau ** 2, np.sqrt(3.0) / tau]])
    return A, B, C


def _first_order(tau: float):
    return np.array([[-1.0 / tau]]), np.array([[1.0]]), np.array([[1.0]])


def _van_loan(A, B, dt):
    n = A.shape[0]
    M = np.zeros((2 * n, 2 * n))
    M[:n, :n] = -A
    M[:n, n:] = B @ B.T
    M[n:, n:] = A.T
    E = scipy.linalg.expm(M * dt)
    Ad = E[n:, n:].T
    Qd = Ad @ E[:n, n:]
    return Ad, 0.5 * (Qd + Qd.T)


def params(mean_speed_mps: float, direction_rad: float, turbulence: bool, w20_mps: float,
           alt_m: float, dt_s: float) -> dict[str, np.ndarray]:
    """Numpy leaves of :class:`WindParams` for one condition."""
    d = np.array([np.cos(direction_rad), np.sin(direction_rad)])
    mean = np.array([d[0], d[1], 0.0]) * mean_speed_mps
    V = max(mean_speed_mps, V_MIN_MPS)
    Ls, sig = dryden_scales(alt_m, w20_mps if turbulence else 0.0)
    blocks = [_first_order(Ls[0] / V), _second_order(Ls[1] / V), _second_order(Ls[2] / V)]
    n = 5
    A = np.zeros((n, n)); B = np.zeros((n, 3)); C1 = np.zeros((3, n))
    spans = [(0, 1), (1, 3), (3, 5)]
    for j, ((a, b, c), (lo, hi)) in enumerate(zip(blocks, spans)):
        A[lo:hi, lo:hi] = a
        B[lo:hi, j:j + 1] = b
        C1[j, lo:hi] = c[0]
    # Scale B so that each block's stationary output variance is 1 before sigma.
    P = scipy.linalg.solve_continuous_lyapunov(A, -B @ B.T)
    for j, (lo, hi) in enumerate(spans):
        var = float(C1[j, lo:hi] @ P[lo:hi, lo:hi] @ C1[j, lo:hi])
        B[lo:hi, j] /= np.sqrt(var)
    P = scipy.linalg.solve_continuous_lyapunov(A, -B @ B.T)
    C = C1 * np.asarray(sig)[:, None]
    Ad, Qd = _van_loan(A, B, dt_s)
    jitter = 1e-12 * np.eye(n)
    return dict(
        mean_w=mean, dir_xy=d, Ad=Ad, Ld=np.linalg.cholesky(Qd + jitter), C=C,
        P0_chol=np.linalg.cholesky(P + jitter),
    )


def init_state(key, p: WindParams):
    """Draw the turbulence state from its stationary distribution; (5,)."""
    return p.P0_chol @ jax.random.normal(key, (5,), p.Ad.dtype)


def step(x, key, p: WindParams):
    """Advance the turbulence one step; returns (x', air velocity world (3,))."""
    x = p.Ad @ x + p.Ld @ jax.random.normal(key, (5,), x.dtype)
    return x, velocity(x, p)


def velocity(x, p: WindParams):
    uvw = p.C @ x
    dx, dy = p.dir_xy[0], p.dir_xy[1]
    gust = jnp.stack([dx * uvw[0] - dy * uvw[1], dy * uvw[0] + dx * uvw[1], uvw[2]])
    return p.mean_w + gust
