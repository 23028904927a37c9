"""Every estimator variant, open loop, on the worst streams it can meet: no
flow quality at all (blank floor, blacked-out camera) and the sonar silent
for seconds.  Nothing may turn NaN; the flow chains must stop believing flow."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from estimators import pipeline
from estimators.variants import VARIANTS
from harness import scenario
from harness.engine import params
from harness.world import vehicle

GEO = vehicle.geometry(vehicle.load_mjmodel(500))
SC = scenario.load(scenario.SCENARIO_DIR / "hover.toml").spec
P = params.condition_params(SC, GEO)
N = 3000  # 6 s at 500 Hz


def stream(rng):
    """Hovering still at 1 m: IMU noise, mag at 100 Hz, baro at 50 Hz, sonar
    at 50 Hz but silent from 1 s to 5 s, flow every 5 ticks with quality 0."""
    k = np.arange(N)
    g = np.array([0.0, 0.0, 9.81])
    sonar_ok = (k % 10 == 0) & ~((k >= 500) & (k < 2500))
    return pipeline.Measurements(
        gyro_rps=jnp.asarray(1e-3 * rng.standard_normal((N, 3)), jnp.float32),
        accel_mps2=jnp.asarray(g + 0.02 * rng.standard_normal((N, 3)), jnp.float32),
        mag=jnp.asarray(np.tile(np.asarray(P.est.attitude.mag_ref_world), (N, 1)), jnp.float32),
        mag_valid=jnp.asarray(k % 5 == 0),
        sonar_range_m=jnp.asarray(np.where(sonar_ok, 0.96, 4.0), jnp.float32),
        sonar_valid=jnp.asarray(sonar_ok),
        baro_alt_m=jnp.asarray(0.9 + 0.1 * rng.standard_normal(N), jnp.float32), baro_valid=jnp.asarray(k % 10 == 0),
        vel_mps=jnp.zeros((N, 3), jnp.float32), vel_valid=jnp.asarray(k % 5 == 0),
        flow_px=jnp.zeros((N, 2), jnp.float32), flow_quality=jnp.zeros(N, jnp.float32),
        flow_valid=jnp.asarray(k % 5 == 1))


@jax.jit
def _fly(m, p):
    """The estimator over the stream; the variant is data (p.variant), so
    every variant runs this one compiled program."""
    m0 = jax.tree_util.tree_map(lambda x: x[0], m)
    s0 = pipeline.init(m0, jnp.float32(1.0), jnp.zeros(2, jnp.float32), p)

    def body(s, mk):
        s, e = pipeline.step(s, mk, p)
        return s, e

    return jax.lax.scan(body, s0, m)[1]


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_no_nan_without_flow_and_without_sonar(variant):
    p = P.est.replace(variant=jax.tree_util.tree_map(jnp.asarray, pipeline.variant_code(variant)))
    est = _fly(stream(np.random.default_rng(0)), p)
    for name, x in vars(est).items():
        assert np.all(np.isfinite(np.asarray(x))), (variant, name)
    if VARIANTS[variant].horizontal == "flow":
        np.testing.assert_array_equal(np.asarray(est.vel_xy_mps), 0.0)  # no quality: velocity taken as zero
    # the height stays near 1 m through the sonar outage (predicted, then re-acquired)
    assert abs(float(est.h_m[-1]) - 1.0) < 0.3, variant
