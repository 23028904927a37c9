"""The flow guards (issue 22): the region guards on rendered photographs below and past the
single-level LK's ceiling, their statistics against OpenCV, and the innovation gates against
the chi^2 law and an analytic step."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from estimators import ekf, flow, frames, horizontal
from harness import paths, scenario
from harness.engine import params, reference
from harness.experiment import runner
from harness.world import camera

ROOT = paths.ROOT


@pytest.fixture(scope="module")
def cams():
    """Per photograph: the default scenario's camera (noise, 8-bit ADC), flow and estimator
    parameters of one rollout, its texture bank and the image shape."""
    out = {}
    for kind in ("gravel", "grass"):
        sc = scenario.load(ROOT / "scenarios" / "paper_table.toml",
                           ["design.cases=[]", "estimator.variant=paper", f"floor.texture={kind}", "rollouts=1",
                            "output.trace_rollouts=[]"]).spec
        eng = runner.engine(params.static_of(sc))
        p = jax.tree_util.tree_map(lambda x: x[0], params.batch_params([(0, sc, 0, 1)], 1, sc.seed, eng.geo))
        bank, _ = params.texture_bank([sc])
        out[kind] = (p, bank, eng.static.cam_shape)
    return out


def _frames(p, bank, shape, n, lo, hi, seed):
    """n frame pairs (uint8-valued float32 (H, W) each) about the 1 m hover, the second moved so
    that the floor's image shifts by lo..hi px in a random direction; and the true shift at the
    principal point (n, 2) px."""
    rng = np.random.default_rng(seed)
    render = jax.jit(lambda q, k: jnp.clip(jnp.round(camera.render(q, jnp.float32(0.0), k, p.camera, bank, p.boxes,
                                                                     shape)), 0, 255))
    truth = jax.jit(lambda qa, qb: camera.image_offset_px(qb, p.camera.pos_b_m, p.camera.f_px,
                                                          camera.axis_floor_point(qa, p.camera.pos_b_m)[0])[0])
    out = []
    for i in range(n):
        h = rng.uniform(0.8, 1.2)
        rpy = [rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05), rng.uniform(-np.pi, np.pi)]
        xy = rng.uniform(-3.0, 3.0, 2)
        mag, ang = rng.uniform(lo, hi), rng.uniform(-np.pi, np.pi)
        dxy = mag * (h + float(p.camera.pos_b_m[2])) / float(p.camera.f_px) * np.array([np.cos(ang), np.sin(ang)])
        q = np.asarray(frames.euler_to_quat_wxyz(jnp.asarray(rpy, jnp.float32)))
        qa = jnp.asarray(np.concatenate([[*xy, h], q]), jnp.float32)
        qb = jnp.asarray(np.concatenate([[*(xy + dxy), h], q]), jnp.float32)
        out.append((render(qa, jax.random.key(2 * i)), render(qb, jax.random.key(2 * i + 1)), np.asarray(truth(qa, qb))))
    return out


def _tally(p, pairs, guard):
    """(right regions, right ones flagged, wrong regions, wrong ones flagged, frames the guard
    takes below quality_min, frames below it without the guard) over frame pairs."""
    fp = p.flow
    fg = fp.replace(guard=guard)
    run = jax.jit(lambda a, b: (flow.region_flow(a, b, fp), flow.region_flow(a, b, fg)[1]))
    q_min = float(p.est.flow.quality_min)
    t = np.zeros(6, int)
    for a, b, true_px in pairs:
        (d, valid), ok = run(a, b)
        d, valid, ok = np.asarray(d), np.asarray(valid), np.asarray(ok)
        right = valid & (np.linalg.norm(d - true_px, axis=-1) <= max(0.5, 0.1 * np.linalg.norm(true_px)))
        wrong = valid & ~right
        t += [right.sum(), (right & ~ok).sum(), wrong.sum(), (wrong & ~ok).sum(),
              ok.mean() < q_min, valid.mean() < q_min]
    return t


@pytest.mark.parametrize("guard", ["ncc", "fb"])
def test_guard_is_quiet_below_the_ceiling_and_flags_past_it(cams, guard):
    """On gravel and grass rendered with the default camera's noise and 8-bit ADC, 40 pairs per
    band: below the ceiling (0 to 5 px of image motion) at most 1% of the regions whose vector is
    right are flagged (measured, benchmarks/flow_guards.py at 200 pairs per photograph and 0 to
    6 px: ncc 0 of 6,748, fb 27 of 6,748 = 0.4%); past it (11 to 15 px) the unguarded flow
    under-reads with every frame's quality full, and the guard flags at least 85% of the wrong
    regions (measured at 10 to 16 px: ncc 99.1 and 99.7%, fb 95.3 and 88.2%) and puts at least 90%
    of the frames below quality_min."""
    for kind, (p, bank, shape) in cams.items():
        below = _tally(p, _frames(p, bank, shape, 40, 0.0, 5.0, 1), guard)
        past = _tally(p, _frames(p, bank, shape, 40, 11.0, 15.0, 2), guard)
        print(kind, guard, "below", below, "past", past)
        assert below[0] >= 500 and below[1] <= 0.01 * below[0]
        assert below[4] <= 2                          # frames it would reject below the ceiling
        assert past[0] == 0 and past[5] == 0          # unguarded: all wrong, and none below quality_min
        assert past[3] >= 0.85 * past[2]
        assert past[4] >= 0.9 * 40


def test_guard_statistics_agree_with_opencv(cams):
    """The match score is OpenCV's: flow.match_ncc against the reference engine's (getRectSubPix
    windows) on the same vectors, to 1e-3.  The forward-backward flags are the same decisions as
    OpenCV's own round trip (calcOpticalFlowPyrLK back from where it found each region) on at
    least 90% of the regions, below and past the ceiling."""
    p, bank, shape = cams["gravel"]
    H, W = shape
    centres = flow.region_centres(H, W, p.flow.region_px)
    ref = reference.ReferenceEngine.__new__(reference.ReferenceEngine)
    agree, total = 0, 0
    for lo, hi, seed in ((0.0, 5.0, 3), (11.0, 15.0, 4)):
        for a, b, _ in _frames(p, bank, shape, 8, lo, hi, seed):
            d, _ = flow.region_flow(a, b, p.flow)
            ours = np.asarray(flow.match_ncc(a, b, centres, p.flow.region_px, d))
            cv = reference._ncc(np.asarray(a), np.asarray(b), centres, np.asarray(d), p.flow.region_px)
            assert np.abs(ours - cv).max() < 1e-3
            pr = p.replace(flow=p.flow.replace(guard="fb"))
            _, v_cv = ref.region_flow(np.asarray(a), np.asarray(b), pr)
            _, v_us = flow.region_flow(a, b, pr.flow)
            agree += int((np.asarray(v_us) == v_cv).sum())
            total += len(v_cv)
    assert agree >= 0.9 * total, (agree, total)


NAV = dict(quality_min=jnp.float32(0.3), gate_h_min_m=jnp.float32(0.5), gate_h_max_m=jnp.float32(2.0),
           f_px=jnp.float32(160.0), ppr_seed=jnp.zeros(2), ppr_axis=jnp.zeros(2), cam_pos_b=jnp.zeros(3),
           frame_dt_s=jnp.float32(0.01))


def _chain(z_px, q, r, gate, flow_gate=True):
    """The seed's chain (horizontal.paper_step, one frame per tick, no compensation, 1 m, level)
    over measured flows z_px (T, 2): per frame (NIS, taken), and the final flow state."""
    nav = horizontal.FlowNavParams(q_px=jnp.float32(q), r_px=jnp.float32(r), gate_chi2=jnp.float32(gate), **NAV)
    s0 = horizontal.init(jnp.zeros(2))
    f0 = horizontal.flow_nav_init(jnp.zeros(3), nav)

    def body(c, z):
        s, f = c
        s, f, taken = horizontal.paper_step(s, f, z, jnp.float32(1.0), jnp.array(True), jnp.zeros(3), jnp.zeros(3),
                                            jnp.float32(1.0), jnp.float32(0.01), nav, "none", jnp.array(True),
                                            jnp.float32(0.0), jnp.array(False), flow_gate=jnp.array(flow_gate))
        return (s, f), (f.nis, taken)

    (_, f), (nis, taken) = jax.jit(lambda zz: jax.lax.scan(body, (s0, f0), zz))(jnp.asarray(z_px, jnp.float32))
    return np.asarray(nis), np.asarray(taken), f


def test_flow_kf_nis_is_chi2_and_the_gate_rejects_its_tail():
    """On its own model (the true flow a random walk of q px per frame, measured with r px of white
    noise), the flow KF's NIS is chi^2 with 2 dof: mean 2 (+-0.06 over 20,000 frames, 4 sigma), and
    a gate at chi^2(2) at 0.99 (9.21) rejects 1% of the frames (+-0.3% over 20,000, 4 sigma) and
    counts them."""
    q, r, T = 0.3, 0.3, 20000
    rng = np.random.default_rng(0)
    truth = np.cumsum(rng.normal(0.0, q, (T, 2)), 0)
    z = truth + rng.normal(0.0, r, (T, 2))
    nis, taken, _ = _chain(z, q, r, 1e6, flow_gate=False)
    assert abs(nis[100:].mean() - 2.0) < 0.06
    assert taken.all()
    nis_g, taken_g, f = _chain(z, q, r, 9.21)
    rate = 1.0 - taken_g[100:].mean()
    assert abs(rate - 0.01) < 0.003
    assert int(f.n_gated) == int((~taken_g).sum())


def test_flow_kf_gate_rejects_a_step_for_the_analytic_number_of_frames():
    """A step of 5 px in a noise-free flow, after the KF has settled on the old one: the gate
    rejects frames while 25 / (P_inf + (k + 1) q^2 + r^2) > gate (the covariance grows by q^2 per
    rejected frame; P_inf the steady posterior of the Riccati recursion), so for q = r = 0.3 px and
    the default gate 13.8, exactly 18 frames, then takes the step."""
    q, r, gate, step = 0.3, 0.3, 13.8, 5.0
    P = r * r
    for _ in range(500):
        P = (P + q * q) * r * r / (P + q * q + r * r)
    k = 0
    while step ** 2 / (P + (k + 1) * q * q + r * r) > gate:
        k += 1
    assert k == 18
    z = np.zeros((400, 2))
    z[200:, 0] = step
    nis, taken, f = _chain(z, q, r, gate)
    assert taken[:200].all()
    assert (~taken[200:200 + k]).all() and taken[200 + k:].all()
    assert int(f.n_gated) == k
    assert nis[200] == pytest.approx(step ** 2 / (P + q * q + r * r), rel=1e-3)


def test_ekf_logs_its_flow_gate():
    """The EKF's flow update records its NIS (the innovation's quadratic form in S = H P H' + R,
    computed here from the same Jacobian) and counts a rejected frame: a flow 20 px off its
    prediction is rejected, one on it is fused."""
    nav = horizontal.FlowNavParams(q_px=jnp.float32(0.3), r_px=jnp.float32(0.3), gate_chi2=jnp.float32(13.8), **NAV)
    pe = ekf.EkfParams(accel_psd=jnp.float32(0.5), r_range_m=jnp.float32(0.01), flow_noise_px=jnp.float32(0.3),
                       gate_sigma=jnp.float32(4.0), gate_chi2_flow=jnp.float32(13.8), range_offset_m=jnp.float32(0.0),
                       reset_count=jnp.float32(5.0), reset_tol_m=jnp.float32(0.05))
    s = ekf.init(jnp.float32(1.0))
    s = s.replace(x=s.x.at[3].set(0.5))
    q1 = jnp.asarray([1.0, 0.0, 0.0, 0.0], jnp.float32)
    z_hat = ekf.predicted_flow(s.x, q1, jnp.zeros(3), s.gyro_int, nav)
    Hj = np.asarray(jax.jacfwd(ekf.predicted_flow)(s.x, q1, jnp.zeros(3), s.gyro_int, nav), np.float64)
    S = Hj @ np.asarray(s.P, np.float64) @ Hj.T + np.eye(2) * 0.3 ** 2
    for off, fused in ((0.1, True), (20.0, False)):
        z = z_hat + jnp.asarray([off, 0.0], jnp.float32)
        out = ekf.update_flow(s, z, jnp.float32(1.0), jnp.array(True), q1, jnp.zeros(3), nav, pe)
        nu = np.array([off, 0.0])
        assert float(out.flow_nis) == pytest.approx(nu @ np.linalg.solve(S, nu), rel=1e-3)
        assert int(out.n_flow_fused) == int(fused) and int(out.n_flow_gated) == int(not fused)


def test_rejected_frames_keep_the_last_velocity_only_with_reject_hold():
    """After 50 frames of a steady 2 px/frame flow, 20 frames of quality 0 (a guard flagging every
    region): the seed's chain takes zero velocity and holds the position; reject_hold keeps the
    last velocity (the flow's v = flow h / (f dt), 2 * 1 / (160 * 0.01) = 1.25 m/s along -x) and
    goes on dead-reckoning on it, 1.25 m/s x 0.2 s = 0.25 m; outside the altitude gate both take
    zero (the seed's camera is off there)."""
    nav = horizontal.FlowNavParams(q_px=jnp.float32(0.3), r_px=jnp.float32(0.3), gate_chi2=jnp.float32(13.8), **NAV)

    def fly(hold, h_m):
        s, f = horizontal.init(jnp.zeros(2)), horizontal.flow_nav_init(jnp.zeros(3), nav)
        for k in range(70):
            q = jnp.float32(1.0 if k < 50 else 0.0)
            s, f, _ = horizontal.paper_step(s, f, jnp.asarray([2.0, 0.0], jnp.float32), q, jnp.array(True), jnp.zeros(3),
                                            jnp.zeros(3), jnp.float32(h_m if k >= 50 else 1.0), jnp.float32(0.01), nav,
                                            "none", jnp.array(True), jnp.float32(0.0), jnp.array(False),
                                            reject_hold=jnp.array(hold))
            if k == 49:
                v49, p49 = np.asarray(s.vel_xy_mps), np.asarray(s.pos_xy_m)
        return v49, p49, np.asarray(s.vel_xy_mps), np.asarray(s.pos_xy_m)

    v49, p49, v_seed, p_seed = fly(False, 1.0)
    assert v49 == pytest.approx([-1.25, 0.0], abs=1e-3)
    assert v_seed == pytest.approx([0.0, 0.0]) and p_seed == pytest.approx(p49)
    _, _, v_hold, p_hold = fly(True, 1.0)
    assert v_hold == pytest.approx(v49) and p_hold == pytest.approx(p49 + v49 * 0.2, abs=1e-4)
    _, _, v_off, _ = fly(True, 5.0)          # above the gate's 2 m
    assert v_off == pytest.approx([0.0, 0.0])
