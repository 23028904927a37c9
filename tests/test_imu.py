"""The IMU model against its closed form: with the noises and biases at zero
the gyro reads (1 + imu.gyro_scale_error) x the body rate and the
accelerometer the specific force in body axes."""
import jax
import jax.numpy as jnp
import numpy as np

from harness import scenario
from harness.world import sensors, vehicle
from harness.engine import params


def _imu(sets):
    sc = scenario.load("hover.toml", ["imu.gyro_noise_density=0", "imu.accel_noise_density=0", "imu.gyro_bias_rw=0",
                                      "imu.accel_bias_rw=0", *sets]).spec
    return params.condition_params(sc, vehicle.geometry(vehicle.load_mjmodel(500))).imu


def test_gyro_scale_error_scales_the_rate():
    omega = jnp.asarray([0.3, -0.2, 0.05], jnp.float32)
    s0 = sensors.ImuState(gyro_bias_rps=jnp.zeros(3), accel_bias_mps2=jnp.zeros(3))
    q = jnp.asarray([1.0, 0.0, 0.0, 0.0])
    for err in (0.0, 0.03, -0.03):
        p = _imu([f"imu.gyro_scale_error={err}"])
        _, gyro, acc = sensors.imu_sample(s0, jax.random.key(0), omega, jnp.zeros(3), q, 0.002, p)
        np.testing.assert_allclose(np.asarray(gyro), (1 + err) * np.asarray(omega), rtol=1e-6)
        np.testing.assert_allclose(np.asarray(acc), [0.0, 0.0, 9.81], rtol=1e-6)   # hovering still: +g up in FLU
