"""Dryden turbulence (MIL-F-8785C low altitude) against its analytic statistics."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from harness import wind

DT = 0.002


def test_low_altitude_scales():
    # 1 m is below the form's 10 ft floor: evaluated at 10 ft.
    (Lu, Lv, Lw), (su, sv, sw) = wind.dryden_scales(1.0, 5.0)
    k = 0.177 + 0.000823 * 10.0
    assert Lw == pytest.approx(10 * 0.3048)
    assert Lu == pytest.approx(10 / k ** 1.2 * 0.3048) and Lv == Lu
    assert sw == pytest.approx(0.5) and su == pytest.approx(0.5 / k ** 0.4) and sv == su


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
    (Lu, Lv, Lw), sig = wind.dryden_scales(1.0, 3.0)
    n = v1.shape[0]
    np.testing.assert_allclose(v1.mean(0), np.asarray(p.mean_w), atol=4 * max(sig) / math.sqrt(n))
    for comp in (0, 1, 2):
        s = _uvw(v1, p)[:, comp].std()
        assert s == pytest.approx(sig[comp], rel=4 / math.sqrt(2 * n)), comp


def test_autocorrelation_matches_dryden():
    # lag 0.5 s at V = 3 m/s.  Longitudinal: exp(-xi); vertical: (1 - xi/2) exp(-xi).
    p, v0, v1 = _chains()
    (Lu, Lv, Lw), sig = wind.dryden_scales(1.0, 3.0)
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
