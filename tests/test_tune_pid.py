"""tuning.pid: convex-concave PID / cascade design (Hast, Astrom, Bernhardsson,
Boyd, ECC 2013) against brute force on the same constraints, and margins
against analytic loops.

The brute force here is independent of tuning.pid: it evaluates |1 + L| on the
design grid with numpy and checks closed-loop stability with its own
characteristic polynomial (python-control's Pade for the delay)."""
import math

import control
import numpy as np
import pytest

from tuning import pid
from tuning.lti import Plant

MS = 1.4


def _largest_ki(P, w, C_of_ki, ki_max, ms, stable, n_scan=400):
    """The largest ki in [0, ki_max] with |1+L| >= 1/ms on the grid for every plant and
    a stable closed loop (stable(ki) -> bool), or None.  The feasible set need not be an
    interval from 0 (with a PD part alone Ms can fail where a little integral action
    helps): scan, then bisect the boundary above the largest feasible scan point.
    P (n_p, n_w); C_of_ki(ki (n,)) -> (n, n_w) controller response."""
    feas = lambda k: np.all(np.abs(1 + C_of_ki(k)[None] * P[:, None, :]) >= 1 / ms, axis=(0, 2))
    kis = np.linspace(0.0, ki_max, n_scan)
    ok = feas(kis)
    for k in np.nonzero(ok)[0][::-1]:
        a = kis[k]
        if k + 1 < n_scan:
            b = kis[k + 1]
            for _ in range(40):
                mid = 0.5 * (a + b)
                a, b = (mid, b) if feas(np.array([mid]))[0] else (a, mid)
        if stable(a):
            return a
    return None


def _stable(plants, num, den):
    for p in plants:
        pn, pd = np.array(p.num, float), np.array(p.den, float)
        if p.delay_s > 0:
            dn, dd = control.pade(p.delay_s, 6)
            pn, pd = np.polymul(pn, dn), np.polymul(pd, dd)
        char = np.polyadd(np.polymul(den, pd), np.polymul(num, pn))
        char = np.trim_zeros(char, "f")
        if np.max(np.roots(char).real) >= 0:
            return False
    return True


def _grid_ok(plants, w, C, ms):
    """min over plants and grid of |1+L| * ms (>= 1 feasible)."""
    return min(float(np.min(np.abs(1 + p.freq(w) * C) * ms)) for p in plants)


def _brute_pid(plants, w, kp_grid, kd_grid, ki_max, ms):
    P = np.stack([p.freq(w) for p in plants])
    s = 1j * w
    best = (-1.0, None, None)
    for kp in kp_grid:
        for kd in kd_grid:
            ki = _largest_ki(P, w, lambda k: kp + k[:, None] / s + kd * s, ki_max, ms,
                             lambda ki: _stable(plants, [kd, kp, ki], [1.0, 0.0]))
            if ki is not None and ki > best[0]:
                best = (ki, kp, kd)
    return best


def _brute_best_pid(plants, w, ms, kp_range, kd_range, ki_max):
    """25 x 25 over the ranges, then 25 x 25 around the best cell."""
    kp_g, kd_g = np.linspace(*kp_range, 25), np.linspace(*kd_range, 25)
    ki, kp, kd = _brute_pid(plants, w, kp_g, kd_g, ki_max, ms)
    dkp, dkd = kp_g[1] - kp_g[0], kd_g[1] - kd_g[0]
    ki2, kp2, kd2 = _brute_pid(plants, w, np.linspace(kp - dkp, kp + dkp, 25),
                               np.linspace(max(kd - dkd, 0.0), kd + dkd, 25), ki_max, ms)
    return max((ki, kp, kd), (ki2, kp2, kd2))


def _check_design_feasible(plants, w, r, num, den, ms):
    C = np.polyval(num, 1j * w) / np.polyval(den, 1j * w)
    assert _grid_ok(plants, w, C, ms) >= 1 - 1e-6
    assert _stable(plants, num, den)
    for d in r.per_plant:
        assert d["stable"]
        assert d["ms"] <= ms * 1.005, d          # the fine exact grid, between design points


@pytest.mark.parametrize("gains", [(1.0,), (0.8, 1.0, 1.2)], ids=["nominal", "gain+-20%"])
def test_design_pid_matches_brute_force(gains):
    plants = [Plant(f"p/k{k:g}", (k,), (1.0, 2.0, 1.0), 1.0) for k in gains]   # k exp(-s)/(s+1)^2
    w = pid.default_grid(plants)
    spec = pid.Spec(ms_max=MS, w_rps=w)
    r = pid.design_pid(plants, spec, dict(kp=0.2, ki=0.1, kd=0.0))
    assert r.status == "converged", r.status
    kp, ki, kd = r.theta
    assert r.names == ("kp", "ki", "kd") and r.objective == pytest.approx(ki)
    assert np.all(np.diff(r.history) >= -1e-12) and r.history[0] == pytest.approx(0.1)
    _check_design_feasible(plants, w, r, *pid.pid_tf(kp, ki, kd), MS)
    assert r.binding["constraint"] == "Ms" and abs(r.binding["slack"]) < 1e-6
    assert r.binding["plant"] == plants[-1].name                       # the highest gain binds

    ki_bf, kp_bf, kd_bf = _brute_best_pid(plants, w, MS, (0.2, 1.4), (0.0, 1.4), ki_max=2.0)
    print(f"\n{gains}: design kp {kp:.4f} ki {ki:.4f} kd {kd:.4f} ({r.iterations} it); "
          f"brute force kp {kp_bf:.4f} ki {ki_bf:.4f} kd {kd_bf:.4f}; ratio {ki / ki_bf:.4f}")
    assert ki >= 0.98 * ki_bf
    assert ki <= 1.02 * ki_bf        # nor better than the constraints allow (the brute force is fine enough)


def test_design_pid_mt_mks_and_partial():
    plants = [Plant("p", (1.0,), (1.0, 2.0, 1.0), 1.0)]
    w = pid.default_grid(plants)
    s = 1j * w
    base = pid.design_pid(plants, pid.Spec(MS, w_rps=w), dict(kp=0.2, ki=0.1))
    # |T| <= 1.1 (the circle |L + Mt^2/(Mt^2-1)| >= Mt/(Mt^2-1)) binds and costs ki
    r = pid.design_pid(plants, pid.Spec(MS, mt_max=1.1, w_rps=w), dict(kp=0.2, ki=0.1))
    assert r.status == "converged"
    kp, ki, kd = r.theta
    L = plants[0].freq(w) * (kp + ki / s + kd * s)
    assert np.max(np.abs(L / (1 + L))) == pytest.approx(1.1, abs=1e-6)
    assert np.min(np.abs(1 + L)) >= (1 - 1e-6) / MS
    assert ki < 0.95 * base.theta[1] and r.binding["constraint"] == "Mt"
    # |C S| <= 2 with a derivative filter (without one |C S| grows as kd w): active, costs ki
    Tf = 0.2
    f = pid.design_pid(plants, pid.Spec(MS, w_rps=w), dict(kp=0.2, ki=0.1), Tf=Tf)
    r = pid.design_pid(plants, pid.Spec(MS, mks_max=2.0, w_rps=w), dict(kp=0.2, ki=0.1), Tf=Tf)
    assert r.status == "converged"
    num, den = pid.pid_tf(*r.theta, Tf=Tf)
    C = np.polyval(num, s) / np.polyval(den, s)
    L = plants[0].freq(w) * C
    assert np.max(np.abs(C / (1 + L))) == pytest.approx(2.0, abs=1e-6)
    assert np.max(np.abs(pid.pid_tf(*f.theta, Tf=Tf)[0])) > 0 and r.theta[1] < 0.9 * f.theta[1]
    _check_design_feasible(plants, w, r, num, den, MS)
    _check_design_feasible(plants, w, f, *pid.pid_tf(*f.theta, Tf=Tf), MS)
    # PI only: kd stays at its start, ki lower than with derivative action
    pi = pid.design_pid(plants, pid.Spec(MS, w_rps=w), dict(kp=0.2, ki=0.1), free=("kp", "ki"))
    assert pi.theta[2] == 0.0 and 0.1 < pi.theta[1] < 0.9 * base.theta[1]
    one = pid.design_pid(plants, pid.Spec(MS, w_rps=w), dict(kp=0.2, ki=0.1), max_iter=1)
    assert one.status == "max_iter" and one.iterations == 1 and len(one.history) == 2


def _cascade_poly(q, kv, ki):
    """(kv s + ki)(s + q) / s^2, written out here rather than taken from tuning.pid."""
    return [kv, ki + kv * q, ki * q], [1.0, 0.0, 0.0]


def _brute_cascade(plants, w, q_grid, kv_grid, ki_max, ms):
    P = np.stack([p.freq(w) for p in plants])
    s = 1j * w
    best = (-1.0, None, None, None)
    for q in q_grid:
        for kv in kv_grid:
            ki = _largest_ki(P, w, lambda k: (kv + k[:, None] / s) * (1 + q / s), ki_max, ms,
                             lambda ki: _stable(plants, *_cascade_poly(q, kv, ki)), n_scan=200)
            if ki is not None and ki * q > best[0]:
                best = (ki * q, q, kv, ki)
    return best


def test_design_cascade_matches_brute_force():
    # velocity plants G_v = exp(-s tau) / (s + 0.5), tau 80..120 ms
    plants = [Plant(f"vel/tau{t:g}", (1.0,), (1.0, 0.5), t) for t in (0.08, 0.10, 0.12)]
    w = pid.default_grid(plants)
    ms = 1.5
    spec = pid.Spec(ms_max=ms, w_rps=w)
    start = dict(kp_pos=0.3, kp_vel=0.5, ki_vel=0.1)
    r = pid.design_cascade(plants, spec, start)
    assert r.status == "converged", r.status
    q, kv, ki = r.theta
    assert r.names == ("kp_pos", "kp_vel", "ki_vel") and r.objective == pytest.approx(q * ki)
    h = np.array(r.history)
    assert h[0] == pytest.approx(0.03) and np.all(np.diff(h) >= -1e-9 * h[-1]) and h[-1] > 10 * h[0]
    _check_design_feasible(plants, w, r, *pid.cascade_tf(q, kv, ki), ms)
    for d in r.per_plant:
        assert d["inner"]["stable"] and d["inner"]["pm_deg"] > 0

    # the brief's block-coordinate method: monotone and feasible, but it stalls
    b = pid.design_cascade(plants, spec, start, method="block")
    hb = np.array(b.history)
    assert np.all(np.diff(hb) >= -1e-9 * hb[-1]) and hb[-1] > hb[0]
    _check_design_feasible(plants, w, b, *pid.cascade_tf(*b.theta), ms)

    best, q_bf, kv_bf, ki_bf = _brute_cascade(plants, w, np.linspace(0.2, 3.0, 20), np.linspace(0.5, 6.0, 20),
                                              ki_max=12.0, ms=ms)
    dq, dkv = 2.8 / 19, 5.5 / 19
    best2 = _brute_cascade(plants, w, np.linspace(q_bf - dq, q_bf + dq, 15),
                           np.linspace(kv_bf - dkv, kv_bf + dkv, 15), ki_max=12.0, ms=ms)
    best, q_bf, kv_bf, ki_bf = max((best, q_bf, kv_bf, ki_bf), best2)
    print(f"\ncascade: joint kp_pos {q:.4f} kp_vel {kv:.4f} ki_vel {ki:.4f} ki_eq {r.objective:.4f} "
          f"({r.iterations} it); block ki_eq {b.objective:.4f} (kp_pos, kp_vel, ki_vel) = {np.round(b.theta, 4).tolist()}; "
          f"brute force kp_pos {q_bf:.4f} kp_vel {kv_bf:.4f} ki_vel {ki_bf:.4f} ki_eq {best:.4f}; "
          f"ratio {r.objective / best:.4f}")
    assert r.objective >= 0.97 * best
    assert r.objective <= 1.03 * best
    assert b.objective <= r.objective * (1 + 1e-6)


def _brute_h2(plants, w, W, q_grid, kv_grid, ki_grid, ms):
    """The smallest sum W |S|^2 over the gain grid with |S| <= ms on the grid and a stable
    closed loop for every plant: (J, q, kv, ki)."""
    P = np.stack([p.freq(w) for p in plants])
    s = 1j * w
    best = (np.inf, None, None, None)
    for q in q_grid:
        for kv in kv_grid:
            C = (kv + ki_grid[:, None] / s) * (1 + q / s)                      # (n_ki, n_w)
            S = 1 / np.abs(1 + C[None] * P[:, None, :])                         # (n_p, n_ki, n_w)
            ok = S.max(axis=(0, 2)) <= ms
            J = np.sum(W[:, None, :] * S ** 2, axis=(0, 2))
            for i in np.argsort(J):
                if J[i] >= best[0]:
                    break
                if ok[i] and _stable(plants, *_cascade_poly(q, kv, ki_grid[i])):
                    best = (float(J[i]), q, kv, float(ki_grid[i]))
                    break
    return best


def test_load_h2_cascade_matches_brute_force():
    """design_cascade's second objective, the position variance under a gust-band load
    (first-order, corner 2 rad/s) at the plant input, on the plants of the ki test: from the
    ki design (as tune starts it) the majorisation-minimisation iterates are monotone and
    feasible, the variance they report is the grid sum written out here, and it is within
    a few percent of a brute-force search over (kp_pos, kp_vel, ki_vel)."""
    plants = [Plant(f"vel/tau{t:g}", (1.0,), (1.0, 0.5), t) for t in (0.08, 0.10, 0.12)]
    w = pid.default_grid(plants)
    ms = 1.5
    spec = pid.Spec(ms_max=ms, w_rps=w)
    psd = lambda w: 1.0 / (1.0 + (w / 2.0) ** 2)
    ki = pid.design_cascade(plants, spec, dict(kp_pos=0.3, kp_vel=0.5, ki_vel=0.1))
    r = pid.design_cascade(plants, spec, dict(zip(ki.names, ki.theta)), objective="load_h2", load_psd=psd)
    q, kv, k_i = r.theta
    # the weights, written out: psd |G_v / (jw)|^2 dw, dw the trapezoid rule's on the grid
    dw = np.empty_like(w)
    dw[1:-1] = (w[2:] - w[:-2]) / 2
    dw[0], dw[-1] = w[1] - w[0], w[-1] - w[-2]
    W = np.stack([psd(w) * np.abs(p.freq(w)) ** 2 / w ** 2 * dw for p in plants])
    num, den = _cascade_poly(q, kv, k_i)
    C = np.polyval(num, 1j * w) / np.polyval(den, 1j * w)
    J = float(np.sum(W / np.abs(1 + C[None] * np.stack([p.freq(w) for p in plants])) ** 2))
    assert r.objective == pytest.approx(J, rel=1e-9)
    h = np.array(r.history)
    assert np.all(np.diff(h) <= 1e-9 * h[0]) and h[-1] < 0.95 * h[0], h     # monotone, and it moved
    _check_design_feasible(plants, w, r, num, den, ms)
    best = _brute_h2(plants, w, W, np.linspace(0.1, 3.0, 20), np.linspace(0.3, 6.0, 20),
                     np.concatenate([[0.0], np.geomspace(1e-3, 10.0, 25)]), ms)
    _, q_bf, kv_bf, _ = best
    best2 = _brute_h2(plants, w, W, np.linspace(q_bf - 0.15, q_bf + 0.15, 13), np.linspace(kv_bf - 0.3, kv_bf + 0.3, 13),
                      np.concatenate([[0.0], np.geomspace(1e-3, 1.0, 30)]), ms)
    best = min(best, best2)
    print(f"\nload_h2: kp_pos {q:.4f} kp_vel {kv:.4f} ki_vel {k_i:.4g} J {r.objective:.5f} ({r.iterations} it, "
          f"{r.status}); ki design J {float(np.sum(W / np.abs(1 + np.polyval(*[_cascade_poly(*ki.theta)[0]], 1j * w)[None] / (1j * w) ** 2 * np.stack([p.freq(w) for p in plants])) ** 2)):.5f}; "
          f"brute force {best}")
    assert r.objective <= 1.01 * best[0]
    assert r.objective >= 0.97 * best[0]

    # an integrating load (a random walk, band-limited), at Ms 2.5, from the ki test's poor start (a
    # variance 3e4 times the ki design's): the iterates end no worse than the ki design, a feasible
    # point of the same problem (its subproblems are scaled to their value at each iterate: unscaled,
    # the solver's tolerances stop them at 70x the ki design's variance)
    spec = pid.Spec(ms_max=2.5, w_rps=w)
    walk = lambda w: 1.0 / (w ** 2 * (1.0 + (w / 2.0) ** 2))
    W = np.stack([walk(w) * np.abs(p.freq(w)) ** 2 / w ** 2 * dw for p in plants])
    ki = pid.design_cascade(plants, spec, dict(kp_pos=0.3, kp_vel=0.5, ki_vel=0.1))
    C = np.polyval(*[_cascade_poly(*ki.theta)[0]], 1j * w) / (1j * w) ** 2
    J_ki = float(np.sum(W / np.abs(1 + C[None] * np.stack([p.freq(w) for p in plants])) ** 2))
    r = pid.design_cascade(plants, spec, dict(kp_pos=0.3, kp_vel=0.5, ki_vel=0.1), objective="load_h2", load_psd=walk)
    assert r.history[0] > 1e4 * J_ki and r.objective <= 1.01 * J_ki, (r.history[0], r.objective, J_ki)


@pytest.mark.parametrize("k,tau", [(1.0, 0.5), (2.0, 0.3), (0.5, 2.0)])
def test_margins_integrator_with_delay(k, tau):
    # L = k exp(-s tau) / s: wgc = k, pm = pi/2 - k tau, dm = pi/(2k) - tau, gm = pi/(2 tau k)
    plant = Plant("int", (1.0,), (1.0, 0.0), tau)
    m = pid.margins(plant, [k], [1.0])
    assert m["stable"]
    assert m["wgc_rps"] == pytest.approx(k, rel=1e-2)
    assert math.radians(m["pm_deg"]) == pytest.approx(math.pi / 2 - k * tau, rel=1e-2)
    assert m["dm_s"] == pytest.approx(math.pi / (2 * k) - tau, rel=1e-2)
    assert m["gm"] == pytest.approx(math.pi / (2 * tau * k), rel=1e-2)
    ww = np.logspace(-3, 3, 200001)
    L = k * np.exp(-1j * ww * tau) / (1j * ww)
    assert m["ms"] == pytest.approx(np.max(1 / np.abs(1 + L)), rel=1e-3)
    # a first-order Pade is off in phase: the exact delay is used and says so
    m1 = pid.margins(plant, [k], [1.0], pade_order=1)
    assert m1["pm_source"] == "exact"
    assert math.radians(m1["pm_deg"]) == pytest.approx(math.pi / 2 - k * tau, rel=1e-2)
    assert m1["dm_s"] == pytest.approx(math.pi / (2 * k) - tau, rel=1e-2)
    # beyond the delay margin: unstable, negative phase margin
    mu = pid.margins(plant, [k * 1.2 * math.pi / (2 * k * tau)], [1.0])
    assert not mu["stable"] and mu["pm_deg"] < 0 and mu["gm"] < 1


def test_bad_start_and_impossible_spec_raise():
    w = np.logspace(-2, 1.5, 200)
    nominal = [Plant("room/r0", (1.0,), (1.0, 2.0, 1.0), 1.0)]
    with pytest.raises(pid.DesignError, match=r"not stabilizing: plant room/r0"):
        pid.design_pid(nominal, pid.Spec(MS, w_rps=w), dict(kp=3.0, ki=0.5))
    unstable = [Plant("room/r0", (1.0,), (1.0, 2.0, 1.0), 1.0), Plant("open/unstable", (1.0,), (1.0, -1.0))]
    with pytest.raises(pid.DesignError, match=r"not stabilizing: plant open/unstable \(closed-loop pole at \+0\.9"):
        pid.design_pid(unstable, pid.Spec(MS, w_rps=w), dict(kp=0.1, ki=0.0))
    robust = [Plant(f"room/k{k:g}", (k,), (1.0, 2.0, 1.0), 1.0) for k in (0.8, 1.0, 1.2)]
    with pytest.raises(pid.DesignError, match=r"Ms <= 1.05 .* plant room/k1.2 has \|1\+L\| = "):
        pid.design_pid(robust, pid.Spec(1.05, w_rps=w), dict(kp=0.2, ki=0.1))
    vel = [Plant("vel/a", (1.0,), (1.0, 0.5), 0.1)]
    with pytest.raises(pid.DesignError, match=r"Ms <= 1.02 .* plant vel/a"):
        pid.design_cascade(vel, pid.Spec(1.02), dict(kp_pos=0.3, kp_vel=0.5, ki_vel=0.1))
    # near the edge (min Ms |1+L| = 1.05 at the start): a design, not an error
    edge = pid.design_cascade(vel, pid.Spec(1.1), dict(kp_pos=0.3, kp_vel=0.5, ki_vel=0.1))
    assert edge.status == "converged" and edge.objective > 0.03
    with pytest.raises(pid.DesignError, match=r"bounds"):
        pid.design_pid(nominal, pid.Spec(MS, w_rps=w), dict(kp=0.2, ki=0.1), bounds={"kp": (0.5, 1.0)})
    with pytest.raises(ValueError):
        pid.Spec(ms_max=1.0)


def test_unstable_iterate_and_solver_failure_stop_at_last_good(monkeypatch):
    plants = [Plant("p", (1.0,), (1.0, 2.0, 1.0), 1.0)]
    spec = pid.Spec(MS, w_rps=pid.default_grid(plants))
    args = (plants, None, pid.pid_basis, ("kp", "ki", "kd"), [0.0, 1.0, 0.0], [0.2, 0.1, 0.0], spec,
            [0.0, 0.0, 0.0], None)
    # a controller model that is unstable past ki = 0.3 (the first iterate reaches ~0.48)
    fake = lambda th: pid.pid_tf(*th) if th[1] <= 0.3 else (np.array([1.0]), np.array([1.0, -1.0]))
    r = pid.design_affine(*args, ctrl_tf=fake)
    assert r.status.startswith("stopped: iterate 1 unstable for plant p") and r.status.endswith("returned iterate 0")
    assert r.iterations == 0 and np.allclose(r.theta, [0.2, 0.1, 0.0]) and r.history == [pytest.approx(0.1)]
    # the solver fails at the second subproblem: the first iterate comes back, said so
    real, calls = pid._Subproblem.solve, []

    def failing(self):
        calls.append(1)
        return (None, "Clarabel status infeasible") if len(calls) == 2 else real(self)

    monkeypatch.setattr(pid._Subproblem, "solve", failing)
    r = pid.design_affine(*args, ctrl_tf=lambda th: pid.pid_tf(*th))
    assert r.status == "stopped: iterate 2: Clarabel status infeasible; returned iterate 1"
    assert r.iterations == 1 and len(r.history) == 2 and r.objective == r.history[1] > 0.3
    assert all(d["stable"] for d in r.per_plant)
