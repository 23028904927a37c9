"""Estimators alone, open loop, against exact answers."""
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from estimators import altitude, attitude, frames

R_SONAR = 0.01
DT = 0.002


def alt_params(**kw):
    base = dict(accel_psd=0.5, r_m=R_SONAR, gate_sigma=4.0, reset_count=5.0, reset_tol_m=0.05,
                accel_input=0.0, offset_m=0.0)
    base.update(kw)
    return altitude.AltitudeParams(**{k: jnp.float32(v) for k, v in base.items()})


def run_alt(z_meas, valid, p, h0=1.0, every=10):
    """Predict every 2 ms, update every `every` ticks with z_meas[i]."""
    s = altitude.init(jnp.float32(h0), p)

    def body(s, zv):
        z, v = zv
        s = altitude.predict(s, jnp.float32(0.0), jnp.float32(DT * every), p)
        s = altitude.update(s, z, v, p)
        return s, (s.x[0], s.P[0, 0])

    return jax.lax.scan(body, s, (jnp.asarray(z_meas, jnp.float32), jnp.asarray(valid)))


def test_altitude_kf_is_consistent_with_its_covariance():
    # Truth drawn from the filter's own model (white acceleration, PSD q;
    # noise exactly R): the normalised estimation error squared of [h, h_dot]
    # averages to its dimension, 2 (NEES): the covariance is honest.
    q, T, n_runs, n = 0.5, DT * 10, 300, 300
    rng = np.random.default_rng(0)
    F = np.array([[1.0, T], [0.0, 1.0]])
    L = np.linalg.cholesky(q * np.array([[T ** 3 / 3, T ** 2 / 2], [T ** 2 / 2, T]]))
    x = np.zeros((n_runs, 2)); x[:, 0] = 1.0
    truth = []
    for _ in range(n):
        x = x @ F.T + rng.normal(size=(n_runs, 2)) @ L.T
        truth.append(x.copy())
    truth = np.stack(truth, 1)                                  # (runs, n, 2)
    z = truth[..., 0] + R_SONAR * rng.normal(size=(n_runs, n))
    p = alt_params(accel_psd=q)

    def one(z):
        s = altitude.init(jnp.float32(1.0), p)
        s = s.replace(P=jnp.diag(jnp.asarray([1e-4, 1e-6], jnp.float32)))

        def body(s, z):
            s = altitude.predict(s, jnp.float32(0.0), jnp.float32(T), p)
            s = altitude.update(s, z, jnp.array(True), p)
            return s, (s.x, s.P)
        return jax.lax.scan(body, s, z)[1]

    xs, Ps = jax.jit(jax.vmap(one))(jnp.asarray(z, jnp.float32))
    e = np.asarray(xs, np.float64)[:, 100:] - truth[:, 100:]
    Pinv = np.linalg.inv(np.asarray(Ps, np.float64)[:, 100:])
    nees = np.einsum("rti,rtij,rtj->", e, Pinv, e) / e[..., 0].size
    assert 1.85 < nees < 2.15, nees
    # and it smooths: the height error is well below the raw sonar noise.
    assert np.std(e[..., 0]) < 0.8 * R_SONAR


def test_isolated_spikes_are_rejected():
    n = 200
    z = np.full(n, 1.0)
    spikes = np.arange(20, n, 17)
    z[spikes] = 2.5                      # wild, isolated readings
    s, (h, _) = run_alt(z, np.ones(n, bool), alt_params())
    assert np.abs(np.asarray(h) - 1.0).max() < 1e-3
    assert int(s.n_rejected_total) == len(spikes)


def test_spikes_without_a_gate_corrupt_the_estimate():
    n = 200
    z = np.full(n, 1.0)
    z[np.arange(20, n, 17)] = 2.5
    _, (h, _) = run_alt(z, np.ones(n, bool), alt_params(gate_sigma=1e3))
    assert np.abs(np.asarray(h) - 1.0).max() > 0.2


def test_a_real_step_in_the_ground_is_followed_after_reset_count_samples():
    n = 100
    z = np.where(np.arange(n) < 50, 1.0, 0.8)   # flew onto a 0.2 m box
    _, (h, _) = run_alt(z, np.ones(n, bool), alt_params())
    h = np.asarray(h)
    assert np.abs(h[50:54] - 1.0).max() < 1e-3   # four samples rejected
    assert h[54] == pytest.approx(0.8, abs=1e-4)  # the fifth re-initialises
    assert np.abs(h[60:] - 0.8).max() < 1e-3


def test_dropouts_only_widen_the_covariance():
    n = 100
    valid = np.ones(n, bool)
    valid[30:70] = False                  # 0.8 s without an echo
    _, (h, P) = run_alt(np.full(n, 1.0), valid, alt_params())
    P = np.asarray(P)
    assert P[69] > 10 * P[29]
    assert np.abs(np.asarray(h) - 1.0).max() < 1e-4


def att_params(kp=1.0, ki=0.1, k_mag=1.0):
    incl = math.radians(60.0)
    return attitude.AttitudeParams(kp=jnp.float32(kp), ki=jnp.float32(ki), k_mag=jnp.float32(k_mag),
                                   accel_gate=jnp.float32(0.15),
                                   mag_ref_world=jnp.asarray([0.0, math.cos(incl), -math.sin(incl)], jnp.float32),
                                   gravity_mps2=jnp.float32(9.81))


@pytest.mark.parametrize("rpy_deg", [(3.0, -2.0, 10.0), (-10.0, 5.0, -60.0)])
def test_mahony_converges_and_estimates_gyro_bias(rpy_deg):
    p = att_params()
    q_true = frames.euler_to_quat_wxyz(jnp.asarray(np.deg2rad(rpy_deg), jnp.float32))
    acc = frames.rotate_world_to_body(q_true, jnp.asarray([0.0, 0.0, 9.81], jnp.float32))
    mag = frames.rotate_world_to_body(q_true, p.mag_ref_world)
    bias = jnp.asarray([0.004, -0.006, 0.0087], jnp.float32)
    s = attitude.AttitudeState(quat_wxyz=jnp.asarray([1.0, 0, 0, 0], jnp.float32), gyro_bias_rps=jnp.zeros(3, jnp.float32))

    def body(s, _):
        s, _ = attitude.step(s, bias, acc, mag, jnp.array(True), jnp.float32(DT), p)
        return s, None

    s, _ = jax.jit(lambda s: jax.lax.scan(body, s, None, length=60000))(s)  # 120 s still
    err = np.rad2deg(np.asarray(frames.quat_wxyz_to_euler(s.quat_wxyz))) - np.asarray(rpy_deg)
    assert np.abs(err).max() < 0.05, err
    np.testing.assert_allclose(np.asarray(s.gyro_bias_rps), np.asarray(bias), atol=3e-4)


def test_triad_initialisation_is_exact_without_noise():
    p = att_params()
    for rpy in ([0.1, -0.2, 2.0], [-0.3, 0.05, -1.0]):
        q_true = frames.euler_to_quat_wxyz(jnp.asarray(rpy, jnp.float32))
        acc = frames.rotate_world_to_body(q_true, jnp.asarray([0.0, 0.0, 9.81], jnp.float32))
        mag = frames.rotate_world_to_body(q_true, p.mag_ref_world)
        q = attitude.triad_quat_wxyz(acc, mag, p.mag_ref_world)
        np.testing.assert_allclose(np.asarray(frames.quat_wxyz_to_euler(q)), rpy, atol=1e-5)


def test_joint_ekf_is_consistent_on_its_own_model():
    """The joint EKF (estimators/ekf.py) open loop on truth drawn from its own
    model: white acceleration of PSD q on [p, h, v] (level, still attitude,
    the accelerometer reading gravity only), range at 50 Hz with noise
    r_range_m, raw flow at 100 Hz drawn from its flow model (camera velocity
    over camera height) with noise flow_noise_px, gates open.  A consistent
    filter has mean NEES = 6 (state dimension) and mean NIS = 1 (range) and 2
    (flow).  Measured (300 runs x 4 s, from 1 s on): NEES 5.98, NIS range
    1.00, flow 2.00; each bound is the measured value +- 4 sd of its mean
    over runs (NEES sd of the mean 0.07, NIS 0.02 / 0.02)."""
    from estimators import ekf
    from harness import scenario
    from harness.engine import params
    from harness.world import vehicle
    sc = scenario.load(scenario.SCENARIO_DIR / "hover.toml", ["estimator.variant=ekf"]).spec
    P = params.condition_params(sc, vehicle.geometry(vehicle.load_mjmodel(500)))
    q = 0.05
    kp = P.est.ekf.replace(accel_psd=jnp.float32(q), gate_sigma=jnp.float32(1e4), gate_chi2_flow=jnp.float32(1e8))
    nav = P.est.flow.replace(gate_h_min_m=jnp.float32(-1e3), gate_h_max_m=jnp.float32(1e3), quality_min=jnp.float32(0.0))
    n_runs, n = 300, 2000
    dt = DT
    off, r, sig = float(kp.range_offset_m), float(kp.r_range_m), float(kp.flow_noise_px)
    rng = np.random.default_rng(1)
    F = np.eye(6); F[0:3, 3:6] = dt * np.eye(3)
    Q1 = q * np.array([[dt ** 3 / 3, dt ** 2 / 2], [dt ** 2 / 2, dt]])
    L = np.linalg.cholesky(np.kron(Q1, np.eye(3)))   # state order [p(3), v(3)]
    s0 = ekf.init(jnp.float32(1.0))
    x = np.asarray(s0.x, np.float64) + rng.normal(size=(n_runs, 6)) * np.sqrt(np.diag(np.asarray(s0.P, np.float64)))
    quat = jnp.asarray([1.0, 0.0, 0.0, 0.0], jnp.float32)
    zero3 = jnp.zeros(3, jnp.float32)
    pf = jax.jit(jax.vmap(lambda x: ekf.predicted_flow(x, quat, zero3, zero3, nav)))
    truth = []
    for k in range(n):
        x = x @ F.T + rng.normal(size=(n_runs, 6)) @ L.T
        truth.append(x.copy())
    truth = np.stack(truth, 1)                                          # (runs, n, 6)
    z_rng = truth[..., 2] - off + r * rng.normal(size=(n_runs, n))
    h = lambda x: np.asarray(pf(jnp.asarray(x.reshape(-1, 6), jnp.float32)), np.float64).reshape(x.shape[:-1] + (2,))
    z_flow = h(truth) + sig * rng.normal(size=(n_runs, n, 2))
    acc = jnp.asarray([0.0, 0.0, float(P.est.attitude.gravity_mps2)], jnp.float32)
    g = float(P.est.attitude.gravity_mps2)
    ks = jnp.arange(n)

    def one(zr, zf):
        def body(s, inp):
            k, zr, zf = inp
            s = ekf.predict(s, quat, acc, zero3, jnp.float32(dt), kp, g)
            pre_r = (s.x, s.P)
            s = ekf.update_range(s, zr, k % 10 == 0, kp)
            pre_f = (s.x, s.P)
            s = ekf.update_flow(s, zf, jnp.float32(1.0), k % 5 == 0, quat, zero3, nav, kp)
            return s, (s.x, s.P, pre_r, pre_f)
        return jax.lax.scan(body, s0, (ks, zr, zf))[1]

    xs, Ps, (xr, Pr), (xf, Pf) = jax.jit(jax.vmap(one))(jnp.asarray(z_rng, jnp.float32), jnp.asarray(z_flow, jnp.float32))
    xs, Ps = np.asarray(xs, np.float64), np.asarray(Ps, np.float64)
    t0 = 500
    e = (xs - truth)[:, t0:]
    nees_run = np.einsum("rti,rtij,rtj->rt", e, np.linalg.inv(Ps[:, t0:]), e).mean(1)
    # NIS from the states before each update, H of the flow model by central differences
    kr = np.arange(t0, n, 10)
    xr, Pr = np.asarray(xr, np.float64)[:, kr], np.asarray(Pr, np.float64)[:, kr]
    nis_r = ((z_rng[:, kr] + off - xr[..., 2]) ** 2 / (Pr[..., 2, 2] + r * r)).mean(1)
    kf = np.arange(t0, n, 5)
    xf, Pf = np.asarray(xf, np.float64)[:, kf].reshape(-1, 6), np.asarray(Pf, np.float64)[:, kf].reshape(-1, 6, 6)
    eps = 1e-3
    H = np.stack([(h(xf + eps * np.eye(6)[j]) - h(xf - eps * np.eye(6)[j])) / (2 * eps) for j in range(6)], -1)
    nu = z_flow[:, kf].reshape(-1, 2) - h(xf)
    S = H @ Pf @ np.swapaxes(H, 1, 2) + sig * sig * np.eye(2)
    nis_f = np.einsum("ni,nij,nj->n", nu, np.linalg.inv(S), nu).reshape(n_runs, -1).mean(1)
    sem = lambda a: a.std(ddof=1) / np.sqrt(len(a))
    print(f"NEES {nees_run.mean():.3f} +- {sem(nees_run):.3f}, NIS range {nis_r.mean():.3f} +- {sem(nis_r):.3f}, "
          f"flow {nis_f.mean():.3f} +- {sem(nis_f):.3f}")
    assert abs(nees_run.mean() - 6.0) < 4 * 0.15
    assert abs(nis_r.mean() - 1.0) < 4 * 0.007
    assert abs(nis_f.mean() - 2.0) < 4 * 0.007


@pytest.mark.parametrize("reset_count", [5, 1000])
def test_joint_ekf_follows_a_step_in_the_ground(reset_count):
    """Level hover at 1 m over a floor that steps up 0.3 m (flying onto a box) at 1 s, ranges at
    50 Hz with 3 mm noise: the range gate rejects the step, and reset_count consistent rejections
    re-initialise the height (as the seed's filter does), 0.08 s after the step.  With the reset
    off (1000), the fault this guards against, the estimate stays on the old floor until its
    variance has grown past the gate: 0.26 s here, with the flow scaled by a height 43% high."""
    from estimators import ekf
    from harness import scenario
    from harness.engine import params
    from harness.world import vehicle
    sc = scenario.load(scenario.SCENARIO_DIR / "hover.toml", ["estimator.variant=ekf"]).spec
    P = params.condition_params(sc, vehicle.geometry(vehicle.load_mjmodel(500)))
    kp = P.est.ekf.replace(reset_count=jnp.float32(reset_count))
    assert float(P.est.ekf.reset_count) == 5 and float(P.est.ekf.reset_tol_m) == pytest.approx(0.05)
    off, g = float(kp.range_offset_m), float(P.est.attitude.gravity_mps2)
    n, every = 1000, 10                                   # 2 s at 500 Hz, ranges at 50 Hz
    h_true = np.where(np.arange(n) * DT < 1.0, 1.0, 0.7)
    z = h_true - off + 0.003 * np.random.default_rng(2).normal(size=n)
    quat, zero3 = jnp.asarray([1.0, 0.0, 0.0, 0.0], jnp.float32), jnp.zeros(3, jnp.float32)
    acc = jnp.asarray([0.0, 0.0, g], jnp.float32)

    def body(s, inp):
        k, zr = inp
        s = ekf.predict(s, quat, acc, zero3, jnp.float32(DT), kp, g)
        s = ekf.update_range(s, zr, k % every == 0, kp)
        return s, (s.x[2], s.P[2, 2], s.P[2, 5])

    _, (h, Ph, Phv) = jax.jit(lambda z: jax.lax.scan(body, ekf.init(jnp.float32(1.0)), (jnp.arange(n), z)))(
        jnp.asarray(z, jnp.float32))
    h, Ph, Phv = np.asarray(h), np.asarray(Ph), np.asarray(Phv)
    step = 500
    assert np.abs(h[step - 100:step] - 1.0).max() < 0.01       # on the old floor before
    if reset_count == 5:
        k5 = step + 4 * every                                  # the 5th range after the step
        assert np.abs(h[step:k5] - 1.0).max() < 0.01           # four rejected
        assert h[k5] == pytest.approx(0.7, abs=0.012)          # the fifth re-initialises
        assert Ph[k5] == pytest.approx(float(kp.r_range_m) ** 2, rel=1e-3) and Phv[k5] == 0.0
        assert np.abs(h[k5 + 100:] - 0.7).max() < 0.01         # and it tracks the new floor
    else:   # every range rejected until the height's variance has grown past the gate
        follow = step + int(np.argmax(np.abs(h[step:] - 0.7) < 0.02))
        assert (follow - step) * DT > 0.2


# ---- the estimator step's two skips (pipeline.step's frame_tick and ekf_on) change no result


def _stream_params(variants):
    """The paper table's estimator params of each variant, stacked on a leading axis."""
    from harness import paths, scenario
    from harness.engine import params
    from harness.world import vehicle
    geo = vehicle.geometry(vehicle.load_mjmodel(500))
    ps = [params.condition_params(scenario.load(paths.ROOT / "scenarios" / "paper_table.toml",
                                                [f"estimator.variant={v}"]).spec, geo).est for v in variants]
    return jax.tree_util.tree_map(lambda *x: jnp.stack([jnp.asarray(a) for a in x]), *ps)


@functools.partial(jax.jit, static_argnums=(1,))
def _fly_stream(p, skip):
    """A batch (leading axis of p) of estimators on one moving measurement stream each: a sway in
    roll and pitch, a slow climb, a flow that changes every frame (every 10th tick, the 50 Hz camera
    at 500 Hz) with its quality and sonar dropouts.  skip: the step told what the closed loop tells
    it (frame_tick on frame ticks only, ekf_on where a rollout flies the EKF) or nothing (every update
    computed and masked).  Returns every tick's Estimate and the final state."""
    from estimators import pipeline
    B = p.dt_s.shape[0]
    ekf_on = jnp.any(p.variant.horizontal == pipeline.HORIZONTAL.index("ekf"))

    def meas(k, b):
        t = k.astype(jnp.float32) * 0.002
        w = 1.0 + 0.3 * b.astype(jnp.float32)
        rate = jnp.stack([0.3 * jnp.cos(w * t), -0.2 * jnp.sin(1.3 * w * t), 0.05 * jnp.ones_like(t)])
        acc = jnp.stack([0.4 * jnp.sin(w * t), 0.3 * jnp.cos(w * t), 9.81 + 0.2 * jnp.sin(2.0 * t)])
        frame = k % 10 == 0
        flow = jnp.stack([3.0 * jnp.sin(0.7 * t + w), -2.0 * jnp.cos(0.5 * t)])
        return pipeline.Measurements(
            gyro_rps=rate, accel_mps2=acc, mag=jnp.asarray([0.2, 0.0, -0.4]), mag_valid=k % 5 == 0,
            sonar_range_m=(0.5 + 0.25 * t).astype(jnp.float32), sonar_valid=(k % 10 == 0) & (k % 170 > 20),
            baro_alt_m=(0.45 + 0.25 * t).astype(jnp.float32), baro_valid=k % 10 == 0,
            vel_mps=jnp.stack([0.1 * jnp.sin(t), 0.0 * t, 0.25 + 0.0 * t]), vel_valid=k % 5 == 0,
            flow_px=flow, flow_quality=(0.6 + 0.4 * jnp.cos(3.0 * t) ** 2).astype(jnp.float32), flow_valid=frame)

    def one(pb, b, k, s, frame_tick, on):
        return pipeline.step(s, meas(k, b), pb, frame_tick=frame_tick, ekf_on=on)

    m0 = jax.vmap(lambda b: meas(jnp.int32(1), b))(jnp.arange(B))
    s = jax.vmap(lambda m, pb: pipeline.init(m, m.sonar_range_m, jnp.zeros(2), pb))(m0, p)

    def body(s, k):
        ft, on = ((k % 10 == 0), ekf_on) if skip else (True, True)
        s, e = jax.vmap(one, in_axes=(0, 0, None, 0, None, None))(p, jnp.arange(B), k, s, ft, on)
        return s, e

    return jax.lax.scan(body, s, jnp.arange(1, 1501))[::-1]


@pytest.mark.parametrize("variants", [("paper", "paper_guarded_hold", "flow_only", "oracle"), ("ekf", "paper")])
def test_the_step_s_skips_change_no_estimate(variants):
    """The closed loop tells the estimator step which ticks can carry a frame (frame_tick) and whether
    any rollout of its batch flies the EKF (ekf_on), unbatched, so that the work they rule out is
    branched around instead of computed and masked (the CPU loop's tick is a third cheaper,
    BENCHMARKS.md).  On a 3 s stream with a frame every 10th tick, the estimates with the skips
    agree with those without to float rounding (XLA fuses the two programs differently: 1e-8 rad in
    attitude grows to 1.5e-5 m/s of 0.4 m/s in velocity over the 3 s, hence 1e-4), for a
    batch without the EKF (its work skipped, its state held as the variant select holds it) and one
    with it; and the flow moved them (the stream's frames are used: a skip that dropped them would
    leave the velocity at zero)."""
    p = _stream_params(variants)
    e_mask, s_mask = _fly_stream(p, False)
    e_skip, s_skip = _fly_stream(p, True)
    for name in ("vel_xy_mps", "pos_xy_m", "h_m", "rpy_rad", "flow_nis"):
        a, b = np.asarray(getattr(e_mask, name)), np.asarray(getattr(e_skip, name))
        np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-4, err_msg=name)
    for a, b in zip(jax.tree_util.tree_leaves(s_mask), jax.tree_util.tree_leaves(s_skip)):
        np.testing.assert_allclose(np.asarray(b, np.float64), np.asarray(a, np.float64), rtol=1e-4, atol=1e-4)
    moved = np.abs(np.asarray(e_skip.vel_xy_mps)[-1]).max(axis=1)
    flown = [v for v in variants if v != "oracle"]
    assert (moved[[variants.index(v) for v in flown]] > 0.05).all(), moved
