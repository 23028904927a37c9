"""Kalman filter noise fitting by autocovariance least squares (tuning/als.py).

Simulated records with known noise: the sonar altitude filter (white-
acceleration constant-velocity model at 50 Hz) and the flow filter (random
walk per image axis).  ALS starts from guesses x10 / x0.1 off and must land
within 30 % (accel_psd, q_px) and 20 % (r_m, r_px) on every seed tried, with
a mean error well inside that (so the tolerance is not met by luck).  The
innovation autocovariance formula is also checked on its own against a long
simulated run with a deliberately suboptimal gain, and the identifiability
note (full 2x2 Q from a scalar height: rank 3 of 4) and the errors (too short
a record, an unstable gain) are pinned; so are records with burst dropouts as
missing samples (the gapped autocovariance against simulation, the fit
against cutting the records at the gaps).  Pure numpy; about 50 s.
"""
import numpy as np
import pytest

from tuning import als as A_

T_SONAR = 0.02                  # s, 50 Hz
PSD, R_M = 0.5, 0.01            # m^2/s^3, m
Q_PX, R_PX = 0.2, 0.5           # px/frame (stds)


def sim_altitude(rng, n, T=T_SONAR, psd=PSD, r_m=R_M, accel=None):
    """Heights z (n,) of x_{k+1} = A x_k + B u_k + w_k, w ~ N(0, psd Q_shape), z = h + v."""
    Qs = np.array([[T ** 3 / 3, T ** 2 / 2], [T ** 2 / 2, T]])   # written out: not the module's
    w = rng.standard_normal((n, 2)) @ np.linalg.cholesky(psd * Qs).T
    if accel is not None:
        w = w + np.outer(accel, [T * T / 2, T])
    v = 0.3 * rng.standard_normal() + np.concatenate([[0.0], np.cumsum(w[:-1, 1])])     # v_k
    h = 1.0 + np.concatenate([[0.0], np.cumsum(T * v[:-1] + w[:-1, 0])])              # h_k
    return h + r_m * rng.standard_normal(n)


def sim_flow(rng, n, q=Q_PX, r=R_PX, axes=2):
    x = rng.standard_normal(axes) + np.cumsum(q * rng.standard_normal((n, axes)), axis=0)
    return x + r * rng.standard_normal((n, axes))


def rel_err(got, want):
    return got / want - 1.0


# ------------------------------------------------------------------ the formula itself

@pytest.mark.parametrize("gain", [(1.2, 10.0), (0.3, 2.0)])
def test_innovation_autocovariance_formula_matches_simulation(gain):
    """C_j = C Abar^j P C' - C Abar^(j-1) A L R against the sample values of a
    200k-sample run with gains far from Kalman's, one too fast (lag 1 at -0.58
    C_0, from the R term) and one too slow (lags 1..5 at +0.5 .. +0.36 C_0,
    from Q): a sign or ordering slip in Abar = A (I - L C) or in the R term
    shows at lags 0..5."""
    rng = np.random.default_rng(7)
    A, C, _, Qs = A_.altitude_model(T_SONAR)
    L = np.array(gain)[:, None]
    z = sim_altitude(rng, 200_000)
    e = A_.innovations(z, A, C, L)[200:]
    got = A_.sample_autocov([e], 6)[:, 0, 0]
    want = A_._model_autocov(A, C, L, PSD * Qs, np.eye(1) * R_M ** 2, 6)[:, 0, 0]
    se = want[0] * 3.0 / np.sqrt(e.shape[0])          # generous standard error of a sample autocov
    assert np.all(np.abs(got - want) < 4 * se), (got, want, se)
    # the lags really carry structure here (not all ~0, which a wrong formula could also 'match')
    assert abs(want[1]) > 20 * se, (want, se)


# ------------------------------------------------------------------ altitude (the Done-when)

@pytest.mark.parametrize("seed", [0, 1, 2])
def test_altitude_recovers_psd_and_sonar_noise(seed):
    rng = np.random.default_rng(seed)
    segs = [sim_altitude(rng, 5000) for _ in range(8)]          # 40k samples, 13 min of sonar
    guesses = [(PSD * 10, R_M * 0.1), (PSD * 0.1, R_M * 10)] if seed == 0 else [(PSD * 10, R_M * 0.1)]
    for psd0, r0 in guesses:
        res = A_.fit_altitude_kf(segs, T_SONAR, psd0, r0)
        e_psd, e_r = rel_err(res["accel_psd"], PSD), rel_err(res["r_m"], R_M)
        print(f"seed {seed} guess ({psd0:g}, {r0:g}): accel_psd {res['accel_psd']:.4f} ({e_psd:+.1%}), "
              f"r_m {res['r_m']:.5f} ({e_r:+.1%}), {res.n_samples} samples, {res.note}")
        assert res.names == ("accel_psd", "r_m")
        assert res.n_segments == 8 and res.n_samples > 38_000 and res.status == "optimal"
        assert "converged" in res.note and "NOT" not in res.note
        assert abs(e_psd) < 0.30 and abs(e_r) < 0.20, (e_psd, e_r)
        # far tighter than the tolerance at this sample size (measured: <= 7 % and <= 2 % over 20 seeds)
        assert abs(e_psd) < 0.12 and abs(e_r) < 0.04, (e_psd, e_r)
        d = res.as_dict()
        assert set(d["values"]) == {"accel_psd", "r_m"} and d["n_lags"] == 15


def test_altitude_short_records_far_guesses():
    """5000 samples (100 s of sonar, 4 records) from guesses x100 / x0.01 off:
    the refits converge (the x10-per-pass trust region keeps them from
    wandering) and land within the tolerance on each of 8 seeds."""
    errs = []
    for seed in range(8):
        rng = np.random.default_rng(seed)
        segs = [sim_altitude(rng, 1250) for _ in range(4)]
        for f in (100.0, 0.01):
            res = A_.fit_altitude_kf(segs, T_SONAR, PSD * f, R_M / f)
            errs.append((rel_err(res["accel_psd"], PSD), rel_err(res["r_m"], R_M)))
            assert "NOT" not in res.note, (seed, f, res.note)
    errs = np.abs(np.array(errs))
    print("5000 samples: |err| accel_psd max %.3f mean %.3f, r_m max %.3f mean %.3f"
          % (errs[:, 0].max(), errs[:, 0].mean(), errs[:, 1].max(), errs[:, 1].mean()))
    assert errs[:, 0].max() < 0.30 and errs[:, 1].max() < 0.20, errs


def test_altitude_with_accelerometer_input():
    """Driven by a known acceleration (maneuvers of 1-3 m/s^2): with the input
    the fit is right; ignoring it, the maneuvers read as process noise."""
    rng = np.random.default_rng(11)
    segs, accs = [], []
    for s in range(4):
        t = np.arange(5000) * T_SONAR
        u = 2.0 * np.sin(2 * np.pi * 0.3 * t + s) + np.sign(np.sin(2 * np.pi * 0.05 * t))
        segs.append(sim_altitude(rng, 5000, accel=u))
        accs.append(u)
    res = A_.fit_altitude_kf(segs, T_SONAR, PSD * 10, R_M * 0.1, accel_segments=accs)
    print("with input:", res.values, res.note)
    assert abs(rel_err(res["accel_psd"], PSD)) < 0.30 and abs(rel_err(res["r_m"], R_M)) < 0.20, res.values
    assert "measured acceleration" in res.note
    blind = A_.fit_altitude_kf(segs, T_SONAR, PSD * 10, R_M * 0.1)
    assert blind["accel_psd"] > 1.5 * PSD, blind.values


# ------------------------------------------------------------------ flow

@pytest.mark.parametrize("seed", [0, 1])
def test_flow_recovers_q_and_r_pooled_and_per_axis(seed):
    rng = np.random.default_rng(100 + seed)
    segs = [sim_flow(rng, 5000) for _ in range(4)]               # (n, 2): 2 x 20k frames
    for q0, r0 in [(Q_PX * 10, R_PX * 0.1), (Q_PX * 0.1, R_PX * 10)]:
        res = A_.fit_flow_kf(segs, q0, r0)
        e_q, e_r = rel_err(res["q_px"], Q_PX), rel_err(res["r_px"], R_PX)
        print(f"seed {seed} guess ({q0:g}, {r0:g}): q_px {res['q_px']:.4f} ({e_q:+.1%}), "
              f"r_px {res['r_px']:.4f} ({e_r:+.1%}); per axis {res.per_axis}")
        assert res.names == ("q_px", "r_px") and res.n_segments == 8      # 4 records x 2 axes pooled
        assert abs(e_q) < 0.30 and abs(e_r) < 0.20, (e_q, e_r)
        assert abs(e_q) < 0.08 and abs(e_r) < 0.04, (e_q, e_r)              # measured <= 3 % / 1.3 %
        assert len(res.per_axis) == 2
        for q_ax, r_ax in res.per_axis:
            assert abs(rel_err(q_ax, Q_PX)) < 0.30 and abs(rel_err(r_ax, R_PX)) < 0.20, res.per_axis
        assert len(res.as_dict()["per_axis"]) == 2
    # short records (400 frames): the x0.1 / x10 guess's filter settles in ~2300
    # frames, so its gain is sped up (ALS holds for any stable gain)
    short = [sim_flow(rng, 400) for _ in range(20)]
    res = A_.fit_flow_kf(short, Q_PX * 0.1, R_PX * 10)
    assert "sped up" in res.note and res.n_segments == 40, res.note
    assert abs(rel_err(res["q_px"], Q_PX)) < 0.30 and abs(rel_err(res["r_px"], R_PX)) < 0.20, res.values
    one_axis = A_.fit_flow_kf([s[:, 0] for s in segs], Q_PX, R_PX)
    assert one_axis.per_axis == () and abs(rel_err(one_axis["q_px"], Q_PX)) < 0.30


# ------------------------------------------------------------------ structure and errors

def test_full_altitude_Q_is_rank_deficient_and_noted():
    A, C, _, Qs = A_.altitude_model(T_SONAR)
    L = A_.kalman_gain(A, C, PSD * Qs, np.eye(1) * R_M ** 2)
    full = [np.array([[1.0, 0], [0, 0]]), np.array([[0, 1.0], [1.0, 0]]), np.array([[0, 0], [0, 1.0]])]
    idf = A_.identifiability(A, C, L, full, [np.eye(1)])
    print("full Q + R:", idf)
    assert idf["n_params"] == 4 and idf["rank"] == 3 and idf["singular_values"][-1] < 1e-12
    assert idf["singular_values"][2] > 1e-3                    # the other three are well resolved
    # the null direction: Q11 and Q12 enter only through Q11 - T Q12
    M = A_.als_matrix(A, C, L, full, [np.eye(1)], 15)
    null = np.array([T_SONAR, 1.0, 0.0, 0.0])
    assert np.linalg.norm(M @ null) < 1e-12 * np.linalg.norm(M[:, 0])
    st = A_.identifiability(A, C, L, [Qs], [np.eye(1)])
    assert st["rank"] == 2 and st["cond"] < 10
    # and the general ALS refuses the full parametrization outright
    rng = np.random.default_rng(3)
    with pytest.raises(A_.AlsError, match="rank 3 of 4"):
        A_.als([sim_altitude(rng, 3000)], A, C, full, [np.eye(1)], L)
    res = A_.fit_altitude_kf([sim_altitude(rng, 3000)], T_SONAR, PSD, R_M)
    assert "full 2x2 Q + R: rank 3 of 4" in res.note and "rank 2 of 2" in res.note, res.note
    assert "not identifiable" in res.note


def test_errors_short_record_and_unstable_gain():
    rng = np.random.default_rng(5)
    with pytest.raises(A_.AlsError, match="too few samples"):
        A_.fit_altitude_kf([sim_altitude(rng, 300)], T_SONAR, PSD, R_M)
    with pytest.raises(A_.AlsError, match="too few samples"):
        A_.fit_flow_kf([sim_flow(rng, 200, axes=1)[:, 0]], Q_PX, R_PX)
    z = sim_flow(rng, 2000, axes=1)
    with pytest.raises(A_.AlsError, match=r"not stable.*1 >= 1"):
        A_.als([z], np.eye(1), np.eye(1), [np.eye(1)], [np.eye(1)], np.zeros((1, 1)))
    with pytest.raises(A_.AlsError, match="input segment 0 has 1 non-finite"):
        A_.fit_altitude_kf([sim_altitude(rng, 2000)], T_SONAR, PSD, R_M,
                           accel_segments=[np.where(np.arange(2000) == 900, np.nan, 0.0)])


# ------------------------------------------------------------------ missing samples (dropouts, spikes)

def dropouts(rng, n, p_start=0.02, mean_len=10):
    """(n,) bool, False in bursts: a burst starts with probability p_start per sample and
    lasts a geometric number of samples of mean mean_len (about 17 % of the samples missing)."""
    ok = np.ones(n, bool)
    k = 0
    while k < n:
        if rng.random() < p_start:
            m = rng.geometric(1.0 / mean_len)
            ok[k:k + m] = False
            k += m
        else:
            k += 1
    return ok


def test_gapped_autocovariance_formula_matches_simulation():
    """The time-varying model (module docstring) against a 400k-sample run with a
    fixed, deliberately slow gain and burst dropouts, lags 0..4: the stationary
    formula is off by 1.7 to 3.8x there (the error grows over every gap), the gapped
    one within the sampling error; and with nothing missing the gapped matrix
    is the stationary one."""
    rng = np.random.default_rng(3)
    A, C, _, Qs = A_.altitude_model(T_SONAR)
    L = np.array([[0.3], [2.0]])
    n = 400_000
    z = sim_altitude(rng, n)
    ok = dropouts(rng, n)
    z[~ok] = np.nan
    e = A_.innovations(z, A, C, L)
    e[:200] = np.nan
    acc, cnt = A_._pair_sums([e], 5)
    got = acc[:, 0, 0] / cnt
    want = A_.als_matrix_missing(A, C, L, [Qs], [np.eye(1)], 5, [ok], 200, cnt) @ [PSD, R_M ** 2]
    stationary = A_._model_autocov(A, C, L, PSD * Qs, np.eye(1) * R_M ** 2, 5)[:, 0, 0]
    print("sample", got, "gapped model", want, "stationary", stationary)
    assert np.all(np.abs(got / want - 1) < 0.06), got / want
    assert np.all(want / stationary > 1.5), want / stationary
    full = np.ones(3000, bool)
    cnt_full = np.array([3000 - 100 - j for j in range(5)], float)
    M_gap = A_.als_matrix_missing(A, C, L, [Qs], [np.eye(1)], 5, [full], 100, cnt_full)
    np.testing.assert_allclose(M_gap, A_.als_matrix(A, C, L, [Qs], [np.eye(1)], 5), rtol=1e-9, atol=1e-15)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_altitude_fit_through_dropouts_beats_cutting_at_them(seed):
    """Eight 5000-sample records with burst dropouts (about 17 % missing): fitted
    with the gaps as missing samples, accel_psd within 6 % and r_m within 3 %,
    on every record's samples; cut into pieces at the gaps (min 50 samples, as
    the fit did before) the same data lose a third of their samples to the
    pieces' burn-ins and short pieces.  The whitening matters: unweighted (one
    ALS pass at the true Kalman gain), the innovations just after the long gaps
    dominate the lag sums (accel_psd -7.9 %, +43 %, -6.2 % on seeds 0, 1, 2,
    against -0.2 %, +2.6 %, +1.2 % whitened)."""
    rng = np.random.default_rng(seed)
    recs = []
    for _ in range(8):
        z = sim_altitude(rng, 5000)
        z[~dropouts(rng, 5000)] = np.nan
        recs.append(z)
    res = A_.fit_altitude_kf(recs, T_SONAR, PSD * 10, R_M * 0.1)
    e_psd, e_r = rel_err(res["accel_psd"], PSD), rel_err(res["r_m"], R_M)
    print(f"seed {seed}: accel_psd {e_psd:+.1%}, r_m {e_r:+.1%}, {res.n_samples} samples, {res.n_missing} missing")
    assert res.n_segments == 8 and res.n_missing > 5000 and res.n_samples > 32_000
    assert "NOT" not in res.note
    assert abs(e_psd) < 0.06 and abs(e_r) < 0.03, (e_psd, e_r)
    pieces = []
    for z in recs:
        edges = np.diff(np.concatenate([[0], np.isfinite(z).astype(np.int8), [0]]))
        pieces += [z[a:b] for a, b in zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)) if b - a >= 50]
    cut = A_.fit_altitude_kf(pieces, T_SONAR, PSD * 10, R_M * 0.1)
    print(f"  cut into {cut.n_segments} pieces: accel_psd {rel_err(cut['accel_psd'], PSD):+.1%}, {cut.n_samples} samples")
    assert cut.n_samples < 0.7 * res.n_samples
    A, C, _, Qs = A_.altitude_model(T_SONAR)
    Q, R = PSD * Qs, np.eye(1) * R_M ** 2
    L = A_.kalman_gain(A, C, Q, R)
    q_w = A_.als(recs, A, C, [Qs], [np.eye(1)], L, guess=(Q, R))[0][0]
    q_u = A_.als(recs, A, C, [Qs], [np.eye(1)], L)[0][0]
    print(f"  one pass at the Kalman gain: whitened {rel_err(q_w, PSD):+.1%}, unweighted {rel_err(q_u, PSD):+.1%}")
    assert abs(rel_err(q_w, PSD)) < abs(rel_err(q_u, PSD)) and abs(rel_err(q_w, PSD)) < 0.03


def test_mask_outliers_drops_dropouts_and_spikes():
    rng = np.random.default_rng(9)
    z = sim_altitude(rng, 6000)
    valid = np.ones(6000, bool)
    valid[1000:1100] = False
    z[[500, 3000, 3001, 5990]] += 0.5                         # sonar spikes
    m = A_.mask_outliers(z, valid, spike_sigma=6.0)
    missing = np.flatnonzero(~np.isfinite(m))
    # the dropout, each spike and the neighbours a spike pulls past the threshold
    want = set(range(1000, 1100)) | {499, 500, 501, 2999, 3000, 3001, 3002, 5989, 5990, 5991}
    assert set(missing.tolist()) == want, sorted(set(missing.tolist()) ^ want)
    assert np.array_equal(m[np.isfinite(m)], z[np.isfinite(m)])
    assert np.isfinite(A_.mask_outliers(z, valid)).sum() == 5900          # no spike test: only the dropout
    res = A_.fit_altitude_kf([m], T_SONAR, PSD * 10, R_M * 0.1)
    assert res.n_segments == 1 and abs(rel_err(res["r_m"], R_M)) < 0.20, res.values
    spiky = A_.fit_altitude_kf([np.where(valid, z, np.nan)], T_SONAR, PSD * 10, R_M * 0.1)
    assert rel_err(spiky["r_m"], R_M) > 0.5, spiky.values                 # what the spikes do unmasked
