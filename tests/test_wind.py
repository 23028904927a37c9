"""Dryden turbulence (MIL-F-8785C low altitude) against its analytic statistics."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from harness.world import wind

DT = 0.002


def mil_f_8785c(alt_m, w20_mps):
    """The standard's low-altitude scales, written from MIL-F-8785C (h in ft,
    at least 10 ft): L_w = h, L_u = L_v = h / (0.177 + 0.000823 h)^1.2,
    sigma_w = 0.1 W20, sigma_u = sigma_v = sigma_w / (0.177 + 0.000823 h)^0.4.
    The tests below compare the simulated process with these numbers, not with
    wind.dryden_scales (which they would otherwise only restate)."""
    h = max(alt_m / 0.3048, 10.0)
    k = 0.177 + 0.000823 * h
    L = (h / k ** 1.2 * 0.3048, h / k ** 1.2 * 0.3048, h * 0.3048)
    s = (0.1 * w20_mps / k ** 0.4, 0.1 * w20_mps / k ** 0.4, 0.1 * w20_mps)
    return L, s


def _psd_long(S, f, sigma, L, V):
    """Dryden one-sided PSD in Hz (S(f) integrates to sigma^2), folded over
    the sampling rate's aliases (the series is the process sampled at DT_SPEC)."""
    def one(f):
        x = 2 * np.pi * f * L / V
        if S == "u":
            return sigma ** 2 * 4 * L / V / (1 + x * x)
        return sigma ** 2 * 2 * L / V * (1 + 3 * x * x) / (1 + x * x) ** 2
    return sum(one(np.abs(f + k / DT_SPEC)) for k in range(-20, 21))


DT_SPEC = 0.05  # the discretisation is exact at any step, so a long series is cheap at 20 Hz


def test_spectrum_of_a_long_series_is_dryden_at_the_standards_scales():
    """64 chains x 16384 steps x 0.05 s (819 s each, ~35 correlation times of
    u) at V = 3 m/s, 1 m: Welch PSD of each component, then sigma and L fitted
    to the Dryden shape (log least squares, 0.015 to 4 Hz).  The fit recovers
    the MIL-F-8785C scales; a wrong exponent in either scale formula (k^1.2,
    k^0.4) moves L_u by 30% or sigma_u by 18%.
    Measured (fit on all 64 chains; spread from 8 disjoint sets of 8 chains):
    sigma_u 0.580 (spec 0.589), L_u 22.4 m (23.05), sigma_v 0.592, L_v 23.3 m,
    sigma_w 0.300 (0.300), L_w 3.04 m (3.048).  Tolerances are 4 sd of the
    64-chain estimate: L_u 15%, sigma_u 8%, L_v 5%, sigma_v 2.5%, L_w 2%,
    sigma_w 1%."""
    from scipy import optimize, signal
    V, n_chain, n_step = 3.0, 64, 16384
    p = wind.WindParams(**{k: jnp.asarray(v, jnp.float32) for k, v in wind.params(V, 0.7, True, V, 1.0, DT_SPEC).items()})

    def one(key):
        k0, k1 = jax.random.split(key)
        def body(x, k):
            return wind.step(x, k, p)
        return jax.lax.scan(body, wind.init_state(k0, p), jax.random.split(k1, n_step))[1]

    vs = np.asarray(jax.jit(jax.vmap(one))(jax.random.split(jax.random.key(0), n_chain)), np.float64)
    uvw = _uvw(vs.reshape(-1, 3), p).reshape(n_chain, n_step, 3)
    (Ls, sig) = mil_f_8785c(1.0, V)
    tol_L, tol_s = (0.15, 0.05, 0.02), (0.08, 0.025, 0.01)
    for c, shape in ((0, "u"), (1, "v"), (2, "w")):
        f, P = signal.welch(uvw[:, :, c], fs=1 / DT_SPEC, nperseg=4096, axis=-1)
        P = P.mean(0)
        m = (f > 2.5 / (4096 * DT_SPEC)) & (f < 4.0)
        (s_fit, L_fit), _ = optimize.curve_fit(lambda f, s, L: np.log(_psd_long(shape, f, s, L, V)), f[m], np.log(P[m]),
                                               p0=(sig[c], Ls[c]))
        print(f"{shape}: sigma {s_fit:.4f} (spec {sig[c]:.4f}), L {L_fit:.3f} m (spec {Ls[c]:.3f})")
        assert s_fit == pytest.approx(sig[c], rel=tol_s[c]), shape
        assert L_fit == pytest.approx(Ls[c], rel=tol_L[c]), shape


def _chains(n_chain=2048, n_step=250, speed=3.0, direction=0.7):
    p = wind.WindParams(**{k: jnp.asarray(v, jnp.float32) for k, v in wind.params(speed, direction, True, speed, 1.0, DT).items()})

    def one(key):
        k0, k1 = jax.random.split(key)
        x0 = wind.init_state(k0, p)

        def body(x, k):
            x, v = wind.step(x, k, p)
            return x, v
        _, vs = jax.lax.scan(body, x0, jax.random.split(k1, n_step))
        return wind.velocity(x0, p), vs[-1]

    v0, v1 = jax.jit(jax.vmap(one))(jax.random.split(jax.random.key(0), n_chain))
    return p, np.asarray(v0, np.float64), np.asarray(v1, np.float64)


def _uvw(v, p):
    d = np.asarray(p.dir_xy, np.float64)
    g = v - np.asarray(p.mean_w, np.float64)
    return np.stack([g[:, 0] * d[0] + g[:, 1] * d[1], -g[:, 0] * d[1] + g[:, 1] * d[0], g[:, 2]], 1)


def test_mean_and_stationary_std():
    p, v0, v1 = _chains()
    (Lu, Lv, Lw), sig = mil_f_8785c(1.0, 3.0)
    n = v1.shape[0]
    np.testing.assert_allclose(v1.mean(0), np.asarray(p.mean_w), atol=4 * max(sig) / math.sqrt(n))
    for comp in (0, 1, 2):
        s = _uvw(v1, p)[:, comp].std()
        assert s == pytest.approx(sig[comp], rel=4 / math.sqrt(2 * n)), comp


def test_autocorrelation_matches_dryden():
    # lag 0.5 s at V = 3 m/s.  Longitudinal: exp(-xi); vertical: (1 - xi/2) exp(-xi).
    p, v0, v1 = _chains()
    (Lu, Lv, Lw), sig = mil_f_8785c(1.0, 3.0)
    a, b = _uvw(v0, p), _uvw(v1, p)
    lag = 250 * DT
    xi_u, xi_w = lag * 3.0 / Lu, lag * 3.0 / Lw
    rho = lambda i: np.corrcoef(a[:, i], b[:, i])[0, 1]
    n = v0.shape[0]
    assert rho(0) == pytest.approx(math.exp(-xi_u), abs=4 / math.sqrt(n))
    assert rho(2) == pytest.approx((1 - xi_w / 2) * math.exp(-xi_w), abs=4 / math.sqrt(n))
    assert rho(1) == pytest.approx((1 - xi_u / 2) * math.exp(-xi_u), abs=4 / math.sqrt(n))


def test_no_turbulence_is_the_mean_exactly():
    p = wind.WindParams(**{k: jnp.asarray(v, jnp.float32) for k, v in wind.params(2.0, 0.0, False, 2.0, 1.0, DT).items()})
    x, v = wind.step(wind.init_state(jax.random.key(1), p), jax.random.key(2), p)
    np.testing.assert_allclose(np.asarray(v), [2.0, 0.0, 0.0], atol=1e-6)
