"""The barometer model (harness/sensors.baro_sample with the scenario's
MS5611 figures, through params.condition_params): white noise plus a
Gauss-Markov drift, against the moments of a long sampled series."""
import math

import jax
import jax.numpy as jnp
import numpy as np

from harness import scenario
from harness.engine import params
from harness.world import sensors, vehicle

SC = scenario.load(scenario.SCENARIO_DIR / "hover.toml").spec
P = params.condition_params(SC, vehicle.geometry(vehicle.load_mjmodel(500))).baro


def test_barometer_noise_and_drift_have_the_stated_statistics():
    """512 chains x 60 s at baro.rate_hz, the drift started from its
    stationary law (as sim.init does), the vehicle still at 1 m:
    * mean error 0, variance drift_sigma^2 + noise^2 (0.3^2 + 0.1^2);
    * sample-to-sample differences: variance 2 noise^2 + 2 drift_sigma^2 (1 - a),
      i.e. the white part is the datasheet's 0.10 m RMS;
    * the error's autocovariance at 20 s (one drift_tau_s) is drift_sigma^2 / e,
      so the step factor a = exp(-1 / (rate tau)) made by params is right.
    Bounds are 4 sd of each estimate over chains (measured below in comments)."""
    rate, tau = SC.baro.rate_hz, SC.baro.drift_tau_s
    s_n, s_d = SC.baro.noise_m, SC.baro.drift_sigma_m
    n_chain, n = 512, 60 * rate

    def one(key):
        k0, k1 = jax.random.split(key)
        d0 = P.drift_sigma_m * jax.random.normal(k0, ())

        def body(d, k):
            alt, d = sensors.baro_sample(d, k, jnp.float32(1.0), P)
            return d, alt
        return jax.lax.scan(body, d0, jax.random.split(k1, n))[1]

    err = np.asarray(jax.jit(jax.vmap(one))(jax.random.split(jax.random.key(4), n_chain)), np.float64) - 1.0
    sem = lambda a: a.std(ddof=1) / math.sqrt(len(a))
    # stationary variance: per chain the time-averaged squared error (chains independent)
    var_c = (err ** 2).mean(1)
    # measured: 0.0980 (expected 0.100), sd of the mean over chains 0.0030
    assert abs(var_c.mean() - (s_d ** 2 + s_n ** 2)) < 4 * sem(var_c)
    assert abs(err.mean()) < 4 * sem(err.mean(1))
    inc = np.diff(err, axis=1)
    a = math.exp(-1.0 / (rate * tau))
    inc_c = (inc ** 2).mean(1)
    # measured: 0.02016 (expected 0.02018), sd of the mean 0.00003
    assert abs(inc_c.mean() - (2 * s_n ** 2 + 2 * s_d ** 2 * (1 - a))) < 4 * sem(inc_c)
    lag = int(tau * rate)
    cov_c = (err[:, lag:] * err[:, :-lag]).mean(1)
    # measured: 0.0316 (expected 0.09 / e = 0.0331), sd of the mean 0.0030
    assert abs(cov_c.mean() - s_d ** 2 * math.exp(-1.0)) < 4 * sem(cov_c)
    print(f"var {var_c.mean():.4f} +- {sem(var_c):.4f}, inc {inc_c.mean():.5f} +- {sem(inc_c):.5f}, "
          f"cov(tau) {cov_c.mean():.4f} +- {sem(cov_c):.4f}")
