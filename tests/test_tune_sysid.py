"""tuning.sysid: first-order-with-dead-time models fitted to sampled records.

The data are made independently of the module: open loop by scipy.signal.lsim
(ZOH input, interp=False), closed loop by a sample-by-sample loop on the
scipy.signal.cont2discrete ZOH discretisation, with white measurement noise
on y and, in closed loop, a PI controller whose output the excitation is added
to (u = controller + excitation), as the caller's rollouts are flown.
"""
import json
import math

import cvxpy as cp
import numpy as np
import pytest
from scipy import optimize, signal

from tuning import sysid
from tuning.lti import Plant

DT = 0.02


def _prbs(rng, n, hold, amp):
    return np.repeat(rng.choice([-amp, amp], int(np.ceil(n / hold))), hold)[:n]


def _open_loop_fopdt(rng, K, T, nd, n=1000, noise_frac=0.10):
    """u: PRBS + chirp; y = K/(T s + 1) u(t - nd dt) at the samples + white noise (noise_frac of y's std)."""
    t = np.arange(n) * DT
    u = _prbs(rng, n, 7, 1.0) + 0.3 * signal.chirp(t, 0.1, t[-1], 5.0)
    ud = np.concatenate([np.zeros(nd), u])[:n]
    _, x, _ = signal.lsim(([K], [T, 1.0]), ud, t, interp=False)
    return u, x + noise_frac * np.std(x) * rng.standard_normal(n), x


def _closed_loop(rng, lam, beta, gamma, nd, *, kp, ki, noise, exc, n=1000, u_ff=0.0, r_amp=0.0, lag_T=None):
    """y' = -lam y + beta v + gamma, v = u(t - nd dt) (or v through 1/(lag_T s + 1) first),
    y measured with white noise (std noise), u = u_ff + PI(r - y_meas) + PRBS excitation."""
    if lag_T is None:
        A, B, g = np.array([[-lam]]), np.array([[beta]]), np.array([[gamma]])
    else:
        A = np.array([[-1.0 / lag_T, 0.0], [beta, -lam]])
        B, g = np.array([[1.0 / lag_T], [0.0]]), np.array([[0.0], [gamma]])
    nx = A.shape[0]
    Ad, Bd, *_ = signal.cont2discrete((A, np.hstack([B, g]), np.eye(nx), np.zeros((nx, 2))), DT, method="zoh")
    x, buf, integ = np.zeros(nx), [u_ff] * nd, 0.0
    e_sig = _prbs(rng, n, 5, exc)
    r = _prbs(rng, n, 150, r_amp) if r_amp else np.zeros(n)
    u, y = np.zeros(n), np.zeros(n)
    for k in range(n):
        y[k] = x[-1] + noise * rng.standard_normal()
        err = r[k] - y[k]
        integ += ki * DT * err
        u[k] = u_ff + kp * err + integ + e_sig[k]
        buf.append(u[k])
        x = Ad @ x + Bd @ np.array([buf.pop(0), 1.0])
    return u, y


# --- 1. the Done-when: a known FOPDT plant, noisy output ---------------

def test_fopdt_open_loop_noisy_recovers_gain_time_constant_and_delay():
    rng = np.random.default_rng(0)
    K, T, nd = 1.3, 0.25, 3                                    # delay 0.06 s = 3 samples at 20 ms
    train = [_open_loop_fopdt(rng, K, T, nd)[:2] for _ in range(4)]     # noise 10 % of y's std
    fit = sysid.fit_first_order(train, DT, 8)
    assert fit.gain == pytest.approx(K, rel=0.05)
    assert fit.tau_s == pytest.approx(T, rel=0.05)
    assert abs(fit.delay_steps - nd) <= 1
    assert fit.delay_s == pytest.approx(fit.delay_steps * DT)
    # the noise is enough to matter: the plain equation-error fit (no
    # Steiglitz-McBride refits) is visibly biased on T
    plain = sysid.fit_first_order(train, DT, 8, sm_iterations=0)
    assert abs(plain.tau_s / T - 1) > 0.08


def test_fopdt_closed_loop_pi_with_excitation_and_invalid_samples():
    rng = np.random.default_rng(1)
    K, T, nd = 1.3, 0.25, 3
    lam = 1.0 / T
    train = []
    for _ in range(4):
        u, y = _closed_loop(rng, lam, K * lam, 0.0, nd, kp=0.5, ki=2.0, noise=0.02, exc=0.3, r_amp=0.3)
        y[rng.random(y.size) < 0.02] = np.nan                  # invalid samples
        u[400:410] = np.nan
        train.append((u, y))
    assert 0.05 <= 0.02 / np.nanstd(train[0][1]) <= 0.10     # 5-10 % noise
    fit = sysid.fit_first_order(train, DT, 8)
    assert fit.gain == pytest.approx(K, rel=0.05)
    assert fit.tau_s == pytest.approx(T, rel=0.05)
    assert abs(fit.delay_steps - nd) <= 1
    assert fit.n_train > 3500


# --- 2. integrating with drag, hover-throttle-like offset ----------------------

def test_integrating_with_drag_recovers_thrust_gain_and_hover_throttle():
    rng = np.random.default_rng(2)
    lam, beta, u0, nd = 0.1, 0.7, 13.7, 2
    train = [_closed_loop(rng, lam, beta, -beta * u0, nd, kp=1.5, ki=0.5, noise=0.02, exc=0.5, u_ff=13.0)
             for _ in range(6)]
    fit = sysid.fit_first_order(train, DT, 8)
    assert fit.beta == pytest.approx(beta, rel=0.05)
    assert fit.offset_u == pytest.approx(u0, rel=0.01)
    assert 0.0 <= fit.lam_per_s <= 0.3
    assert abs(fit.delay_steps - nd) <= 1
    assert fit.gamma == pytest.approx(-fit.beta * fit.offset_u)


# --- 3. a known prefilter (attitude lag) before the integrator with drag --------

def test_prefilter_chain_recovers_beta_drag_and_flow_delay():
    rng = np.random.default_rng(3)
    T_att, lam, beta = 0.1, 0.3, 1.0
    att = Plant("attitude", (1.0,), (T_att, 1.0), delay_s=DT)      # its own 1-sample delay
    flow_nd = 4                                                     # the delay left to find
    train = [_closed_loop(rng, lam, beta, 0.0, 1 + flow_nd, kp=1.0, ki=0.3, noise=0.02, exc=0.5, lag_T=T_att)
             for _ in range(6)]
    fit = sysid.fit_first_order(train, DT, 8, prefilter=att, name="horizontal")
    assert fit.beta == pytest.approx(beta, rel=0.05)
    assert fit.lam_per_s == pytest.approx(lam, rel=0.10)
    assert abs(fit.delay_steps - flow_nd) <= 1
    p = fit.plant("horizontal", extra_delay_s=DT / 2)
    assert p.delay_s == pytest.approx(fit.delay_s + att.delay_s + DT / 2)
    np.testing.assert_allclose(p.den, np.polymul([1.0, fit.lam_per_s], att.den))
    np.testing.assert_allclose(p.num, [fit.beta])
    w = np.array([0.3, 3.0])
    np.testing.assert_allclose(p.freq(w), fit.beta / (1j * w + fit.lam_per_s) * att.freq(w)
                               * np.exp(-1j * w * (fit.delay_s + DT / 2)))
    # noise-free, the cascade is exact (the prefilter's interval mean as the
    # model's input, the prefilter's settling dropped at each record start):
    # a sampled-value prefilter, or none of the warm-up, misses by ~3 %
    exact = [_closed_loop(rng, lam, beta, 0.0, 1 + flow_nd, kp=1.0, ki=0.3, noise=0.0, exc=0.5, lag_T=T_att)
             for _ in range(3)]
    fit0 = sysid.fit_first_order(exact, DT, 8, prefilter=att)
    assert fit0.delay_steps == flow_nd and fit0.nrmse_train < 0.01
    assert fit0.beta == pytest.approx(beta, rel=0.005) and fit0.lam_per_s == pytest.approx(lam, rel=0.02)
    # without the prefilter the same data fit worse
    bare = sysid.fit_first_order(train, DT, 8)
    assert bare.nrmse_train > fit.nrmse_train + 0.02


# --- 4. held-out figure, thresholds and errors -----------------------------------

def test_holdout_nrmse_and_identification_errors():
    rng = np.random.default_rng(4)
    train = [_open_loop_fopdt(rng, 1.3, 0.25, 3, noise_frac=0.05)[:2] for _ in range(3)]
    same = [_open_loop_fopdt(rng, 1.3, 0.25, 3, noise_frac=0.05)[:2]]
    other = [_open_loop_fopdt(rng, 0.5, 1.0, 0, noise_frac=0.05)[:2]]
    fit = sysid.fit_first_order(train, DT, 6, same, nrmse_max=0.3)
    assert fit.nrmse_holdout is not None and fit.nrmse_holdout < 0.15
    assert fit.n_holdout > 900 and fit.fit_holdout == pytest.approx(1 - fit.nrmse_holdout)
    assert fit.nrmse_holdout == pytest.approx(fit.nrmse(same)[0])
    bad = sysid.fit_first_order(train, DT, 6, other)
    assert bad.nrmse_holdout > 0.5
    with pytest.raises(sysid.IdentificationError, match=r"^attitude: held-out NRMSE \d\.\d\d above the threshold 0\.5$"):
        sysid.fit_first_order(train, DT, 6, other, nrmse_max=0.5, name="attitude")
    with pytest.raises(sysid.IdentificationError, match="training NRMSE .* above the threshold 0.01"):
        sysid.fit_first_order(train, DT, 6, nrmse_max=0.01)
    u, y = train[0]
    with pytest.raises(sysid.IdentificationError, match=r"horizontal: input not excited \(std"):
        sysid.fit_first_order([(np.full_like(u, 0.3), y)], DT, 6, name="horizontal")
    with pytest.raises(sysid.IdentificationError, match="too few valid samples"):
        sysid.fit_first_order([(u[:40], y[:40])], DT, 6)
    y_nan = y.copy()
    y_nan[::2] = np.nan                                         # every row touches a NaN
    with pytest.raises(sysid.IdentificationError, match="too few valid samples"):
        sysid.fit_first_order([(u, y_nan)], DT, 6)


# --- 5. the bounds hold, by cvxpy -------------------------------------------------

def test_bounds_are_enforced_by_cvxpy(monkeypatch):
    calls = []
    solve = cp.Problem.solve
    monkeypatch.setattr(cp.Problem, "solve", lambda self, *a, **k: calls.append(1) or solve(self, *a, **k))
    rng = np.random.default_rng(5)
    u, y, _ = _open_loop_fopdt(rng, 1.3, 0.25, 3, noise_frac=0.02)       # lam = 4 1/s
    fit = sysid.fit_first_order([(u, y)], DT, 5, lam_max_per_s=2.0, sm_iterations=0)
    assert calls, "the constrained fit did not go through cvxpy"
    assert fit.lam_per_s == pytest.approx(2.0, rel=1e-9)
    # the same bounded least squares by scipy, at the chosen delay
    n = fit.delay_steps
    X = np.column_stack([y[n:-1], u[:y.size - 1 - n], np.ones(y.size - 1 - n)])
    ref = optimize.lsq_linear(X, y[n + 1:], bounds=([math.exp(-2.0 * DT), 0.0, -np.inf], [1.0, np.inf, np.inf]),
                              tol=1e-12)
    np.testing.assert_allclose(fit.abc, ref.x, rtol=1e-6, atol=1e-9)
    # data of the other sign: b ends on its bound 0 and the fit is refused
    with pytest.raises(sysid.IdentificationError, match="no effect of the expected sign"):
        sysid.fit_first_order([(u, y)], DT, 5, beta_sign=-1.0)
    # an (open-loop) unstable plant, lam = -0.3 1/s, flown under PI: the
    # unconstrained fit has a > 1; the bound holds lam at 0 exactly
    calls.clear()
    ui, yi = _closed_loop(rng, -0.3, 0.7, -0.7 * 13.7, 2, kp=1.5, ki=0.5, noise=0.02, exc=0.5, u_ff=13.0)
    fit0 = sysid.fit_first_order([(ui, yi)], DT, 4)
    assert calls and fit0.lam_per_s == 0.0
    assert math.isinf(fit0.gain) and math.isinf(fit0.tau_s) and fit0.to_dict()["gain"] is None


# --- 6. zoh_filter, predict, simulate, to_dict ------------------------------------

def test_zoh_filter_matches_lsim_sample_and_interval_mean():
    rng = np.random.default_rng(6)
    p = Plant("p", (2.0, 3.0), (0.05, 0.5, 1.0), delay_s=0.04)
    n = 300
    u = _prbs(rng, n, 4, 1.0)
    u[0] = 0.0                                                  # the steady state of u[0]: at rest, as lsim starts
    t = np.arange(n) * DT
    ud = np.concatenate([np.zeros(2), u])[:n]
    _, ref, _ = signal.lsim((p.num, p.den), ud, t, interp=False)
    np.testing.assert_allclose(sysid.zoh_filter(p, u, DT), ref, atol=1e-9)
    # the interval mean, from a fine grid (trapezoid over 200 substeps)
    m = 200
    tf = np.arange(n * m + 1) * (DT / m)
    _, fine, _ = signal.lsim((p.num, p.den), np.repeat(ud, m)[np.minimum(np.arange(n * m + 1), n * m - 1)], tf,
                             interp=False)
    mean = np.array([np.trapezoid(fine[k * m:(k + 1) * m + 1], dx=DT / m) / DT for k in range(n)])
    np.testing.assert_allclose(sysid.zoh_filter(p, u, DT, average=True), mean, atol=1e-5)
    # NaN stays NaN, moved by the delay; the stretch after it restarts in steady state
    un = np.ones(50)
    un[20] = np.nan
    yn = sysid.zoh_filter(p, un, DT)
    assert np.isnan(yn[22]) and np.isfinite(yn).sum() == 49
    np.testing.assert_allclose(yn[np.isfinite(yn)], 3.0)       # DC gain 3 from the steady state
    with pytest.raises(ValueError, match="improper"):
        sysid.zoh_filter(Plant("q", (1.0, 0.0), (1.0,)), u, DT)


def test_predict_simulate_and_to_dict():
    fit = sysid.FirstOrderFit(lam_per_s=2.0, beta=3.0, gamma=-1.5, delay_steps=2, dt_s=DT, nrmse_train=0.1,
                              nrmse_holdout=None, n_train=1, n_holdout=0, prefilter=None)
    rng = np.random.default_rng(7)
    u = rng.standard_normal(400)
    y = fit.simulate(u, y0=0.2)
    a, b, c = fit.abc
    assert a == pytest.approx(math.exp(-2.0 * DT)) and b == pytest.approx(3.0 * (1 - a) / 2.0)
    assert y[5] == pytest.approx(a * y[4] + b * u[2] + c)
    yhat = fit.predict(u, y, horizon_steps=25)
    assert np.isnan(yhat[:3]).all()                             # yhat[0], and u[k-2] before the record
    np.testing.assert_allclose(yhat[3:], y[3:], atol=1e-12)
    assert fit.nrmse([(u, y)])[0] < 1e-10
    # the windows restart from the measured y: an offset in y at a window
    # start is carried only to the end of that window
    y2 = y.copy()
    y2[50] += 1.0
    e = fit.predict(u, y2, horizon_steps=25) - y
    assert abs(e[51]) > 0.9 and abs(e[75]) > 0.3 and abs(e[76]) < 1e-12   # a^25 = e^-1
    assert fit.offset_u == pytest.approx(0.5) and fit.gain == pytest.approx(1.5) and fit.tau_s == pytest.approx(0.5)
    d = json.loads(json.dumps(fit.to_dict(), allow_nan=False))
    assert sysid.FirstOrderFit.from_dict(d) == fit
