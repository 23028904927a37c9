"""The sonar model against analytic cases: beam cone, box steps, temperature,
quantisation, spikes, dropouts, absorbent ground, range limits."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from estimators import frames
from harness.world import sensors, vehicle

ALPHA = math.radians(15.0)
NO_BOXES = vehicle.Boxes(center_xy_m=jnp.zeros((0, 2)), half_xy_m=jnp.zeros((0, 2)),
                         top_z_m=jnp.zeros((0,)), absorption=jnp.zeros((0,)))


def boxes(*specs):
    """specs: (x0, x1, y0, y1, top_z, absorption)."""
    a = np.array(specs, np.float32)
    return vehicle.Boxes(center_xy_m=jnp.asarray(np.stack([(a[:, 0] + a[:, 1]) / 2, (a[:, 2] + a[:, 3]) / 2], 1)),
                         half_xy_m=jnp.asarray(np.stack([(a[:, 1] - a[:, 0]) / 2, (a[:, 3] - a[:, 2]) / 2], 1)),
                         top_z_m=jnp.asarray(a[:, 4]), absorption=jnp.asarray(a[:, 5]))


def axis(tilt, toward=0.0):
    """Beam axis tilted from straight down by `tilt` toward azimuth `toward`."""
    return jnp.asarray([math.sin(tilt) * math.cos(toward), math.sin(tilt) * math.sin(toward), -math.cos(tilt)], jnp.float32)


S = jnp.asarray([0.0, 0.0, 1.0], jnp.float32)


@pytest.mark.parametrize("tilt_deg", [0.0, 5.0, 10.0, 14.9])
def test_tilt_inside_cone_reads_height_not_slant(tilt_deg):
    d, _ = sensors.cone_range(S, axis(math.radians(tilt_deg)), ALPHA, NO_BOXES, 0.0)
    assert float(d) == pytest.approx(1.0, abs=1e-6)
    if tilt_deg >= 10:  # and that is measurably not h / cos(tilt)
        assert 1.0 / math.cos(math.radians(tilt_deg)) - float(d) > 0.015


@pytest.mark.parametrize("tilt_deg", [20.0, 30.0, 45.0])
def test_tilt_beyond_cone_reads_nearest_cone_edge(tilt_deg):
    d, _ = sensors.cone_range(S, axis(math.radians(tilt_deg), 1.0), ALPHA, NO_BOXES, 0.0)
    assert float(d) == pytest.approx(1.0 / math.cos(math.radians(tilt_deg) - ALPHA), rel=1e-5)


def test_box_edge_enters_cone_and_range_jumps():
    # Box top 0.3 m high with its near edge at x = dx; sensor 1 m up, beam down.
    h_rel = 0.7
    inside = 0.15   # atan(0.15/0.7) = 12.1 deg < 15: the edge is in the cone
    outside = 0.25  # 19.7 deg: not in the cone
    d_in, _ = sensors.cone_range(S, axis(0.0), ALPHA, boxes((inside, 3, -1, 1, 0.3, 0)), 0.0)
    d_out, _ = sensors.cone_range(S, axis(0.0), ALPHA, boxes((outside, 3, -1, 1, 0.3, 0)), 0.0)
    assert float(d_in) == pytest.approx(math.hypot(inside, h_rel), rel=1e-6)
    assert float(d_out) == pytest.approx(1.0, abs=1e-6)
    # Directly above the box: height above its top.
    d_on, _ = sensors.cone_range(S, axis(0.0), ALPHA, boxes((-1, 1, -1, 1, 0.3, 0)), 0.0)
    assert float(d_on) == pytest.approx(h_rel, abs=1e-6)


def test_box_on_the_cone_rim():
    # Beam tilted 30 deg toward +x; box beyond x = 0.1.  The box's own nearest
    # point is outside the cone; the nearest point inside is where the rim's
    # most vertical ray meets the top: range 0.7 / cos(15 deg).
    d, _ = sensors.cone_range(S, axis(math.radians(30.0)), ALPHA, boxes((0.1, 5, -5, 5, 0.3, 0)), 0.0)
    assert float(d) == pytest.approx(0.7 / math.cos(ALPHA), rel=2e-3)


def test_surface_absorption_is_the_nearest_surfaces():
    _, a = sensors.cone_range(S, axis(0.0), ALPHA, boxes((-1, 1, -1, 1, 0.3, 0.7)), 0.2)
    assert float(a) == pytest.approx(0.7)
    _, a = sensors.cone_range(S, axis(0.0), ALPHA, boxes((2, 3, -1, 1, 0.3, 0.7)), 0.2)
    assert float(a) == pytest.approx(0.2)


def params(**kw):
    base = dict(temperature_c=20.0, assumed_temperature_c=20.0, half_angle_rad=ALPHA, min_range_m=0.02,
                max_range_m=4.0, time_resolution_s=1.75e-5, timing_jitter_s=0.0, spike_prob=0.0, dropout_prob=0.0,
                floor_absorption=0.0, outage=[0.0, 0.0], pos_b_m=[0.0, 0.0, -0.04])
    base.update(kw)
    return sensors.SonarParams(**{k: jnp.asarray(v, jnp.float32) for k, v in base.items()})


def sample_many(p, z_cg=1.04, n=20000, tilt=0.0, bxs=NO_BOXES):
    q = frames.euler_to_quat_wxyz(jnp.asarray([tilt, 0.0, 0.0], jnp.float32))
    qpos = jnp.concatenate([jnp.asarray([0.0, 0.0, z_cg], jnp.float32), q])
    keys = jax.random.split(jax.random.key(1), n)
    f = jax.jit(jax.vmap(lambda k: sensors.sonar_sample(k, qpos, bxs, p)))
    return [np.asarray(x) for x in f(keys)]


def test_temperature_bias_is_the_speed_of_sound_ratio():
    # True 0 C, sensor assumes 20 C: ranges read long by c(20)/c(0) = 1.0366.
    rng, valid, d_true = sample_many(params(temperature_c=0.0))
    assert valid.all()
    ratio = sensors.speed_of_sound(20.0) / sensors.speed_of_sound(0.0)
    assert ratio == pytest.approx(1.0366, abs=1e-4)
    quantum = 0.5 * sensors.speed_of_sound(20.0) * 1.75e-5
    assert np.abs(rng - d_true[0] * ratio).max() <= quantum + 1e-6
    # and at the assumed temperature there is no bias beyond one quantum.
    rng20, _, _ = sample_many(params())
    assert np.abs(rng20 - d_true[0]).max() <= quantum + 1e-6


def test_time_quantisation():
    rng, _, _ = sample_many(params(time_resolution_s=1e-4), n=100)
    ticks = rng / (0.5 * float(sensors.speed_of_sound(20.0)) * 1e-4)
    np.testing.assert_allclose(ticks, np.round(ticks), atol=1e-3)


def test_quantisation_is_unbiased():
    # Jitter of one quantum spreads the echo time over several quanta: rounding leaves the mean
    # range on the truth (a truncating timer would read short by half a quantum, 1.5 mm).
    rng, valid, d_true = sample_many(params(timing_jitter_s=1.75e-5), n=40000)
    assert valid.all()
    err = rng - d_true
    half_quantum = 0.25 * float(sensors.speed_of_sound(20.0)) * 1.75e-5
    assert half_quantum == pytest.approx(1.5e-3, rel=0.01)
    assert abs(err.mean()) < 0.1 * half_quantum          # standard error here is 0.016 mm
    # and the spread is the jitter's with the rounding's uniform variance added
    q = 2 * half_quantum
    assert err.std() == pytest.approx(math.hypot(0.5 * float(sensors.speed_of_sound(20.0)) * 1.75e-5, q / math.sqrt(12)),
                                      rel=0.03)


@pytest.mark.parametrize("offset_m", [0.04, 0.1, 0.25])
def test_transducer_ranges_from_its_mount(offset_m):
    # CG 1.04 m up, level: the transducer offset_m below it reads 1.04 - offset_m.
    rng, valid, d_true = sample_many(params(time_resolution_s=0.0, pos_b_m=[0.0, 0.0, -offset_m]), n=16)
    assert valid.all()
    np.testing.assert_allclose(d_true, 1.04 - offset_m, atol=1e-6)
    np.testing.assert_allclose(rng, 1.04 - offset_m, atol=1e-6)


def test_mount_offset_key_moves_the_sensor_and_the_estimators_together():
    # `--set sonar.mount_offset_m=0.1` once moved only the estimators' offset and left the simulated
    # sonar at the MJCF's site: a silent 6 cm height bias.  Both now come from the one key.
    from harness import scenario
    from harness.scenario import schema
    from harness.engine import params as hp
    geo = vehicle.geometry(vehicle.load_mjmodel(500))
    for off in (schema.Sonar().mount_offset_m, 0.1):
        sc = scenario.load(scenario.SCENARIO_DIR / "hover.toml", [f"sonar.mount_offset_m={off}"]).spec
        t = hp.condition_params(sc, geo)
        assert float(t.sonar.pos_b_m[2]) == pytest.approx(-off, abs=1e-7)
        assert float(t.est.altitude.offset_m) == pytest.approx(off, abs=1e-7)
        assert float(t.est.ekf.range_offset_m) == pytest.approx(off, abs=1e-7)
    # the default is the MJCF's site, x and y included
    t = hp.condition_params(scenario.load(scenario.SCENARIO_DIR / "hover.toml").spec, geo)
    np.testing.assert_array_equal(np.asarray(t.sonar.pos_b_m), np.asarray(geo.sonar_pos_b))


def binom_ok(k, n, p, z=4.0):
    return abs(k - n * p) <= z * math.sqrt(n * p * (1 - p))


def test_dropouts_read_invalid_at_the_stated_rate():
    rng, valid, _ = sample_many(params(dropout_prob=0.2))
    assert binom_ok((~valid).sum(), valid.size, 0.2)
    assert np.all(rng[~valid] == pytest.approx(4.0))  # no echo reads as max range


def test_absorbent_ground_lowers_the_echo_probability():
    _, valid, _ = sample_many(params(dropout_prob=0.1, floor_absorption=0.5))
    assert binom_ok(valid.sum(), valid.size, 0.9 * 0.5)


def test_spikes_are_valid_looking_outliers_at_the_stated_rate():
    rng, valid, d_true = sample_many(params(spike_prob=0.1))
    assert valid.all()
    far = np.abs(rng - d_true) > 0.05
    p_far = 0.1 * (1 - 0.1 / (4.0 - 0.02))  # a spike within 5 cm of the truth is not 'far'
    assert binom_ok(far.sum(), far.size, p_far)
    assert rng.min() >= 0.02 and rng.max() <= 4.0


def test_outage_window_has_no_echo_not_even_spikes():
    p = params(spike_prob=0.5, outage=[1.0, 2.0])
    qpos = jnp.concatenate([jnp.asarray([0.0, 0.0, 1.04], jnp.float32), jnp.asarray([1.0, 0, 0, 0], jnp.float32)])
    keys = jax.random.split(jax.random.key(3), 500)
    f = jax.jit(jax.vmap(lambda k, t: sensors.sonar_sample(k, qpos, NO_BOXES, p, t)[1], in_axes=(0, None)))
    assert not np.asarray(f(keys, jnp.float32(1.5))).any()
    assert np.asarray(f(keys, jnp.float32(3.5))).all()


def test_out_of_range_is_invalid():
    _, valid, _ = sample_many(params(min_range_m=0.2), z_cg=0.1, n=100)   # sensor 6 cm above the floor
    assert not valid.any()
    _, valid, _ = sample_many(params(max_range_m=0.5), z_cg=1.0, n=100)
    assert not valid.any()
