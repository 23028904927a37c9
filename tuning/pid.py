"""PID and cascade loop design by convex-concave optimisation, robust over many
plants (Hast, Astrom, Bernhardsson, Boyd, "PID design by convex-concave
optimization", ECC 2013).

The controller is affine in its parameters theta on a frequency grid w (rad/s):

    C(jw) = C0(jw) + sum_j theta_j B_j(jw),     L_p(jw) = P_p(jw) C(jw)

and we maximise c'theta (ki: load-disturbance rejection) subject to, for every
plant p and every grid frequency,

* sensitivity           |1 + L| >= 1/Ms                     (reverse convex)
* complementary sens.   |L - c_t| >= r_t,  c_t = -Mt^2/(Mt^2-1), r_t = Mt/(Mt^2-1)
                        (L outside the circle of centre c_t, radius r_t: the same as
                        |T| <= Mt; note L - c_t = L + Mt^2/(Mt^2-1); reverse convex, optional)
* noise sensitivity     |C| <= Mks |1 + L|                  (optional)
* box bounds            lo <= theta <= hi.

The reverse-convex constraints are replaced by their linearisation around the
current iterate theta_k: with u = (1+L_k)/|1+L_k|,

    Re{ conj(u) (1 + L) } >= 1/Ms,

a half plane that lies inside the feasible set (|z| >= Re{conj(u) z} for
|u| = 1), so each subproblem (an LP, or an SOCP with Mks) is an inner
approximation: every iterate is feasible on the grid and the objective is
monotone.  The subproblem is a cvxpy problem with Parameters (DPP), compiled
once per problem shape and re-solved with Clarabel.

Every iterate's closed loop is checked stable with python-control (poles of
feedback(C * P_pade, 1), the delay by a Pade approximation): the half planes
keep the Nyquist curve away from -1 on the grid while it moves, so the
encirclement count should not change, but between grid points or off the grid
it could; an unstable iterate stops the design at the previous one.

design_cascade designs the position/velocity cascade.  The brief's
block-coordinate scheme (kp_pos fixed, then (kp_vel, ki_vel) fixed) is there
(method='block') but stalls at about half the optimum on first-order-plus-delay
velocity plants; the default writes the cascade as C = a + b/s + c/s^2 (affine
in a = kp_vel, b = ki_vel + kp_vel kp_pos, c = ki_eq), designs all three at
once, and keeps the zeros real (b >= 2 sqrt(a c), linearised the same way).

The plant model is tuning.lti.Plant (num/den * exp(-s delay)); responses on the
grid are exact (the delay as exp(-jw delay)).

Units: frequencies rad/s, times s, gains in the plant's units (controller
output per unit error).
"""
from __future__ import annotations

import math
import warnings
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Callable, Sequence

import control
import numpy as np
from scipy import optimize

from tuning.lti import Plant

__all__ = [
    "DesignError", "Spec", "DesignResult", "default_grid", "design_affine",
    "pid_basis", "pid_tf", "cascade_tf", "design_pid", "design_cascade", "load_h2_weights",
    "margins", "closed_loop_poles",
]

# Relative tolerance on the exact constraints for a solver's iterate (Clarabel
# meets the linear half planes to ~1e-8 of the normalised rows).
_FEAS_RTOL = 1e-6
# An H2 design's rows with a weight below this fraction of the largest are left out of its subproblems.
H2_ROW_CUT = 1e-6
# Closed-loop poles with real part >= -_STAB_TOL * (1 + |pole|) count as unstable.
_STAB_TOL = 1e-9


class DesignError(Exception):
    """A design cannot start (or run): a one-line message naming the constraint
    that is violated and the plant, e.g. 'start is not stabilizing: plant
    indoor/r0 (closed-loop pole at +0.31)'."""


@dataclass(frozen=True)
class Spec:
    """Robustness specification of a design.

    ms_max   bound on the sensitivity peak max|1/(1+L)| (> 1; 1.4..2 usual)
    mt_max   bound on the complementary sensitivity peak max|L/(1+L)| (> 1), or None
    mks_max  bound on the noise sensitivity max|C/(1+L)| (controller units), or None
    w_rps    (n_w,) design grid, rad/s, positive increasing; None: default_grid(plants)
    """
    ms_max: float = 1.5
    mt_max: float | None = None
    mks_max: float | None = None
    w_rps: np.ndarray | None = None

    def __post_init__(self):
        if not (np.isfinite(self.ms_max) and self.ms_max > 1):
            raise ValueError(f"Spec: ms_max must be a finite number > 1 (got {self.ms_max})")
        if self.mt_max is not None and not (np.isfinite(self.mt_max) and self.mt_max > 1):
            raise ValueError(f"Spec: mt_max must be a finite number > 1 or None (got {self.mt_max})")
        if self.mks_max is not None and not (np.isfinite(self.mks_max) and self.mks_max > 0):
            raise ValueError(f"Spec: mks_max must be a finite number > 0 or None (got {self.mks_max})")
        if self.w_rps is not None:
            w = np.asarray(self.w_rps, np.float64).ravel()
            if w.size < 2 or not np.all(np.isfinite(w)) or np.any(w <= 0) or np.any(np.diff(w) <= 0):
                raise ValueError("Spec: w_rps must be >= 2 positive, finite, strictly increasing frequencies (rad/s)")
            object.__setattr__(self, "w_rps", w)

    def grid(self, plants: Sequence[Plant]) -> np.ndarray:
        """The design grid (n_w,) rad/s: w_rps, or default_grid(plants)."""
        return self.w_rps if self.w_rps is not None else default_grid(plants)


@dataclass
class DesignResult:
    """theta      (m,) the design, in the order of names
    names      parameter names
    objective  c'theta at the design (design_cascade: ki_eq = ki_vel * kp_pos)
    iterations number of accepted convex subproblem solves
    status     'converged' | 'max_iter' | 'stopped: <why>'
    history    objective at the start and after each accepted iterate (monotone;
               design_cascade: ki_eq at the start and after each block step)
    binding    the constraint that limits the design: {'constraint': 'Ms'|'Mt'|'Mks'|'bound',
               'plant': name or None, 'w_rps': rad/s or None, 'slack': relative slack
               at the design (Ms: Ms*|1+L| - 1; Mt: |L-c_t|/r_t - 1; Mks: Mks|1+L|/|C| - 1;
               bound: distance to the bound / max(1, |bound|)), 'parameter' for a bound}.
               Chosen by the largest multiplier of the last subproblem (the constraint the
               objective pushes on); without one, the smallest slack.
    per_plant  one dict per plant: {'plant': name, **margins(...)} at the design
               (design_cascade: also 'inner', the inner velocity loop's margins)
    """
    theta: np.ndarray
    names: tuple
    objective: float
    iterations: int
    status: str
    history: list = field(default_factory=list)
    binding: dict = field(default_factory=dict)
    per_plant: list = field(default_factory=list)

    def as_dict(self) -> dict:
        return dict(zip(self.names, (float(t) for t in self.theta)))


# ---------------------------------------------------------------------------
# grids and transfer functions

def _time_scales(plant: Plant) -> list[float]:
    """1/|root| of the plant's poles and zeros (roots at the origin skipped), s."""
    roots = [np.roots(np.trim_zeros(np.asarray(plant.den, float), "f"))]
    num = np.trim_zeros(np.asarray(plant.num, float), "f")
    if num.size > 1:
        roots.append(np.roots(num))
    r = np.abs(np.concatenate(roots)) if roots else np.zeros(0)
    if r.size == 0:
        return []
    r = r[r > 1e-9 * max(1.0, r.max())]
    return list(1.0 / r)


def default_grid(plants: Sequence[Plant], n: int = 200) -> np.ndarray:
    """A log-spaced design grid (n,) rad/s from the plants' time scales.

    From 1e-2 / tau_max (tau over the plants' poles, zeros and delays) up to
    10 x pi / (smallest delay), the frequency where the fastest delay's phase
    has turned 10 half-turns; without delays, up to 100 / tau_min.  Without
    any time scale (pure integrators): 1e-2 .. 1e2 rad/s.
    """
    taus, delays = [], []
    for p in plants:
        taus += _time_scales(p)
        if p.delay_s > 0:
            delays.append(p.delay_s)
            taus.append(p.delay_s)
    if not taus:
        return np.logspace(-2, 2, n)
    w_lo = 1e-2 / max(taus)
    w_hi = 10 * math.pi / min(delays) if delays else 100.0 / min(taus)
    w_hi = max(w_hi, 1e3 * w_lo)
    return np.logspace(math.log10(w_lo), math.log10(w_hi), n)


def _trim(c) -> np.ndarray:
    c = np.trim_zeros(np.atleast_1d(np.asarray(c, np.float64)), "f")
    return c if c.size else np.zeros(1)


def pid_basis(w_rps: np.ndarray, Tf: float | None = None) -> np.ndarray:
    """PID basis (3, n_w) complex on w_rps (n_w,) rad/s for (kp, ki, kd):
    [1, 1/(jw), jw] so that C = kp + ki/s + kd*s; with a derivative filter time
    constant Tf (s) the last row is jw/(1 + jw Tf)."""
    s = 1j * np.asarray(w_rps, np.float64)
    d = s if not Tf else s / (1 + s * Tf)
    return np.stack([np.ones_like(s), 1 / s, d])


def pid_tf(kp: float, ki: float, kd: float, Tf: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(num, den) highest power first of C(s) = kp + ki/s + kd s/(1 + s Tf)
    (Tf None or 0: kd s).  With ki = 0 the integrator is left out (no
    cancelled pole at the origin)."""
    kp, ki, kd = float(kp), float(ki), float(kd)
    if Tf:
        if ki == 0:
            return _trim([kp * Tf + kd, kp]), np.array([Tf, 1.0])
        return _trim([kp * Tf + kd, kp + ki * Tf, ki]), np.array([Tf, 1.0, 0.0])
    if ki == 0:
        return _trim([kd, kp]), np.array([1.0])
    return _trim([kd, kp, ki]), np.array([1.0, 0.0])


def cascade_tf(kp_pos: float, kp_vel: float, ki_vel: float) -> tuple[np.ndarray, np.ndarray]:
    """(num, den) of the cascade seen at the plant input, from measured velocity
    to command: C(s) = (kp_vel + ki_vel/s)(1 + kp_pos/s) = (kp_vel s + ki_vel)(s + kp_pos)/s^2
    (a zero gain drops its integrator rather than cancel it)."""
    kp_pos, kp_vel, ki_vel = float(kp_pos), float(kp_vel), float(ki_vel)
    inner_n, inner_d = (_trim([kp_vel, ki_vel]), np.array([1.0, 0.0])) if ki_vel != 0 else (_trim([kp_vel]), np.array([1.0]))
    outer_n, outer_d = (np.array([1.0, kp_pos]), np.array([1.0, 0.0])) if kp_pos != 0 else (np.array([1.0]), np.array([1.0]))
    return _trim(np.polymul(inner_n, outer_n)), np.polymul(inner_d, outer_d)


def closed_loop_poles(plant_tf, ctrl_num, ctrl_den) -> np.ndarray:
    """Poles of feedback(C * P, 1), P = plant_tf the python-control TF (its delay by
    Pade): the roots of den_C den_P + num_C num_P, the denominator python-control's
    feedback forms for SISO transfer functions, built here with numpy (5x faster than
    going through control.tf products, which matters in the design iterations)."""
    pn, pd = np.asarray(plant_tf.num[0][0], np.float64), np.asarray(plant_tf.den[0][0], np.float64)
    char = np.polyadd(np.polymul(_trim(ctrl_den), pd), np.polymul(_trim(ctrl_num), pn))
    return np.roots(_trim(char))


def _unstable_pole(poles: np.ndarray):
    """The rightmost pole if it is not in the open left half plane, else None."""
    if poles.size == 0:
        return None
    p = poles[np.argmax(poles.real)]
    return p if p.real >= -_STAB_TOL * (1 + abs(p)) else None


def _fmt_pole(p) -> str:
    return f"{p.real:+.3g}" if abs(p.imag) < 1e-9 * (1 + abs(p)) else f"{p.real:+.3g}{p.imag:+.3g}j"


# ---------------------------------------------------------------------------
# margins

def _margin_grid(plant: Plant, cn, cd) -> np.ndarray:
    taus = _time_scales(plant)
    for c in (cn, cd):
        c = _trim(c)
        if c.size > 1:
            r = np.abs(np.roots(c))
            taus += list(1.0 / r[r > 1e-12 * max(1.0, r.max())])
    if plant.delay_s > 0:
        taus.append(plant.delay_s)
    if not taus:
        return np.logspace(-3, 3, 6000)
    w_lo = 1e-3 / max(taus)
    w_hi = 1e3 / min(taus)
    if plant.delay_s > 0:
        w_hi = max(w_hi, 30 * math.pi / plant.delay_s)
    return np.logspace(math.log10(w_lo), math.log10(w_hi), 6000)


def _wrap_pm(angle_deg):
    """Phase margin in degrees from the loop's phase: in [-180, 180)."""
    return np.remainder(angle_deg, 360.0) - 180.0


def margins(plant: Plant, ctrl_num, ctrl_den, w_rps: np.ndarray | None = None, pade_order: int = 6) -> dict:
    """Margins of the loop L = C P, C = ctrl_num/ctrl_den (highest power first).

    Returns a dict:
      stable    closed-loop poles of feedback(C * P_pade, 1) all in the open LHP
      gm        gain margin, linear (the phase crossover whose gain margin is closest
                to 1, python-control's choice); inf if the phase never crosses -180
      pm_deg    phase margin, degrees (the gain crossover with the smallest |pm|)
      wgc_rps   its gain crossover frequency, rad/s (nan if none)
      wpc_rps   the phase crossover of gm, rad/s (nan if none)
      dm_s      delay margin, s: min over gain crossovers of pm_i (rad) / w_i
                (= pm_rad / wgc for one crossover); inf without crossover
      ms        max |1/(1+L)|, exact delay, fine grid (6000 log points + local refinement)
      ms_w_rps  its frequency
      mt        max |L/(1+L)|, the same grid
      pm_source / gm_source  'pade' (python-control on the Pade loop) or 'exact'
      pm_deg_pade, pm_deg_exact, gm_pade, gm_exact   both computations
    w_rps: the fine grid (rad/s); None chooses one from the plant's and controller's
    time scales and the delay (up to 30 pi/delay).
    """
    cn, cd = _trim(ctrl_num), _trim(ctrl_den)
    w = np.asarray(w_rps, np.float64) if w_rps is not None else _margin_grid(plant, cn, cd)

    def L(wv):
        wv = np.asarray(wv, np.float64)
        s = 1j * wv
        return np.polyval(cn, s) / np.polyval(cd, s) * plant.freq(wv)

    ptf = plant.tf(pade_order)
    poles = closed_loop_poles(ptf, cn, cd)
    stable = _unstable_pole(poles) is None

    loop = control.tf(list(cn), list(cd)) * ptf
    try:
        gm_p, pm_p, _sm, wpc_p, wgc_p, _wms = control.stability_margins(loop)
        gm_p, pm_p, wpc_p, wgc_p = float(gm_p), float(pm_p), float(wpc_p), float(wgc_p)
    except Exception:  # improper or degenerate loops: the exact computation stands
        gm_p = pm_p = wpc_p = wgc_p = float("nan")

    # --- exact delay on the fine grid -----------------------------------
    Lw = L(w)
    logmag = lambda x: float(np.log(np.abs(L(x))))
    # gain crossovers |L| = 1
    lm = np.log(np.abs(Lw))
    idx = np.nonzero(np.diff(np.sign(lm)) != 0)[0]
    wgcs = np.array([optimize.brentq(logmag, w[i], w[i + 1], xtol=1e-14 * w[i], rtol=1e-13) for i in idx])
    pms = _wrap_pm(np.degrees(np.angle(L(wgcs)))) if wgcs.size else np.zeros(0)
    # phase crossovers: Im L changes sign with Re L < 0
    im = lambda x: float(np.imag(L(x)))
    idx = np.nonzero((np.diff(np.sign(Lw.imag)) != 0) & ((Lw.real[:-1] < 0) | (Lw.real[1:] < 0)))[0]
    # a delay makes many phase crossovers; refine the 4 whose grid gain margin is
    # nearest 1 (the selection rule below), the others cannot be chosen
    approx = np.abs(np.log(np.maximum(np.abs(Lw[idx]), np.abs(Lw[idx + 1]))))
    idx = idx[np.argsort(approx, kind="stable")[:4]]
    wpcs = []
    for i in idx:
        wc = optimize.brentq(im, w[i], w[i + 1], xtol=1e-14 * w[i], rtol=1e-13)
        if L(wc).real < 0:
            wpcs.append(wc)
    wpcs = np.array(wpcs)
    gms = 1.0 / np.abs(L(wpcs)) if wpcs.size else np.zeros(0)

    if pms.size:
        k = int(np.argmin(np.abs(pms)))
        pm_e, wgc_e = float(pms[k]), float(wgcs[k])
        dm = float(np.min(np.radians(pms) / wgcs))
    else:
        pm_e, wgc_e, dm = float("inf"), float("nan"), float("inf")
    if gms.size:
        k = int(np.argmin(np.abs(np.log(gms))))
        gm_e, wpc_e = float(gms[k]), float(wpcs[k])
    else:
        gm_e, wpc_e = float("inf"), float("nan")

    # The Pade loop has the exact magnitude, so python-control's wgc is exact; its
    # phase is the Pade phase.  Use python-control's numbers where they agree with
    # the exact delay (within 0.1 deg / 0.5 %), else the exact ones (pm_source /
    # gm_source say which was used).
    pm_ok = (np.isfinite(pm_p) and np.isfinite(pm_e) and abs(pm_p - pm_e) <= 0.1) \
        or (np.isinf(pm_p) and np.isinf(pm_e))
    gm_ok = (np.isfinite(gm_p) and np.isfinite(gm_e) and abs(gm_p - gm_e) <= 0.005 * gm_e) \
        or (np.isinf(gm_p) and np.isinf(gm_e))
    pm, wgc, pm_src = (pm_p, wgc_p, "pade") if pm_ok else (pm_e, wgc_e, "exact")
    gm, wpc, gm_src = (gm_p, wpc_p, "pade") if gm_ok else (gm_e, wpc_e, "exact")
    if pm_src == "pade" and np.isfinite(pm) and pms.size == 1:
        dm = math.radians(pm) / wgc

    # sensitivity peaks (exact), refined around the grid maximum
    S = 1.0 / np.abs(1 + Lw)
    T = np.abs(Lw) * S

    def peak(vals, fn):
        k = int(np.argmax(vals))
        a, b = w[max(k - 1, 0)], w[min(k + 1, w.size - 1)]
        if b > a:
            r = optimize.minimize_scalar(lambda lw: -fn(math.exp(lw)), bounds=(math.log(a), math.log(b)),
                                         method="bounded", options={"xatol": 1e-10})
            if -r.fun > vals[k]:
                return float(-r.fun), float(math.exp(r.x))
        return float(vals[k]), float(w[k])

    ms, ms_w = peak(S, lambda x: float(1.0 / abs(1 + L(x))))
    mt, _ = peak(T, lambda x: float(abs(L(x)) / abs(1 + L(x))))
    return {
        "stable": bool(stable),
        "gm": float(gm), "pm_deg": float(pm), "wgc_rps": float(wgc), "wpc_rps": float(wpc), "dm_s": float(dm),
        "ms": ms, "ms_w_rps": ms_w, "mt": mt,
        "pm_source": pm_src, "gm_source": gm_src,
        "pm_deg_pade": pm_p, "pm_deg_exact": pm_e, "gm_pade": gm_p, "gm_exact": gm_e,
        "max_pole_re": float(np.max(poles.real)) if poles.size else float("-inf"),
    }


# ---------------------------------------------------------------------------
# the convex subproblem (cvxpy, DPP: compiled once per shape, re-solved)

class _Subproblem:
    """max c'theta (or, h2: min sum 1/(Gh theta + gh)^2) s.t. Gs theta >= hs (Ms),
    Gt theta >= ht (Mt), ||(Dre theta + dre, Dim theta + dim)|| <= Gk theta + gk (Mks), bounds."""

    def __init__(self, N: int, m: int, has_mt: bool, has_mks: bool, lo_mask: tuple, hi_mask: tuple,
                 n_extra: int = 0, h2: int = 0):
        # cvxpy is imported here, not at module level: importing it probes every solver
        # interface it knows, and one of them imports jax (tests/test_layers.py keeps
        # jax out of tuning's imports); solving still loads it, cvxpy's doing.
        import cvxpy as cp
        self._cp = cp
        th = cp.Variable(m)
        self.theta = th
        self.c = cp.Parameter(m)
        self.Gs, self.hs = cp.Parameter((N, m)), cp.Parameter(N)
        self.cons = {"Ms": self.Gs @ th >= self.hs}
        if has_mt:
            self.Gt, self.ht = cp.Parameter((N, m)), cp.Parameter(N)
            self.cons["Mt"] = self.Gt @ th >= self.ht
        if has_mks:
            self.Dre, self.dre = cp.Parameter((N, m)), cp.Parameter(N)
            self.Dim, self.dim = cp.Parameter((N, m)), cp.Parameter(N)
            self.Gk, self.gk = cp.Parameter((N, m)), cp.Parameter(N)
            self.cons["Mks"] = cp.norm(cp.vstack([self.Dre @ th + self.dre, self.Dim @ th + self.dim]), 2, axis=0) \
                <= self.Gk @ th + self.gk
        self.lo_idx = np.nonzero(lo_mask)[0]
        self.hi_idx = np.nonzero(hi_mask)[0]
        if self.lo_idx.size:
            self.lo = cp.Parameter(self.lo_idx.size)
            self.cons["lo"] = th[self.lo_idx] >= self.lo
        if self.hi_idx.size:
            self.hi = cp.Parameter(self.hi_idx.size)
            self.cons["hi"] = th[self.hi_idx] <= self.hi
        if n_extra:
            self.Ge, self.he = cp.Parameter((n_extra, m)), cp.Parameter(n_extra)
            self.cons["extra"] = self.Ge @ th >= self.he
        if h2:
            # minimise sum_r 1 / (Gh theta + gh)_r^2: rows are lin|1+L| / sqrt(weight) (design_affine's
            # h2_weights), h2 of them (the rows whose weight counts, _Loop.set_h2)
            self.Gh, self.gh = cp.Parameter((h2, m)), cp.Parameter(h2)
            self.prob = cp.Problem(cp.Minimize(cp.sum(cp.power(self.Gh @ th + self.gh, -2))), list(self.cons.values()))
        else:
            self.prob = cp.Problem(cp.Maximize(self.c @ th), list(self.cons.values()))

    def solve(self):
        cp = self._cp
        try:
            with warnings.catch_warnings():
                # an inaccurate optimum is accepted here and checked exactly by the caller
                # (feasibility on the grid, stability, a monotone objective)
                warnings.filterwarnings("ignore", message="Solution may be inaccurate")
                self.prob.solve(solver=cp.CLARABEL)
        except cp.error.SolverError as e:
            return None, f"solver error ({str(e).splitlines()[0] if str(e) else type(e).__name__})"
        if self.prob.status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) or self.theta.value is None:
            return None, f"Clarabel status {self.prob.status}"
        return np.array(self.theta.value, np.float64), self.prob.status


_SUBPROBLEMS: OrderedDict = OrderedDict()


def _subproblem(*key) -> _Subproblem:
    sp = _SUBPROBLEMS.get(key)
    if sp is None:
        sp = _Subproblem(*key)
        _SUBPROBLEMS[key] = sp
        while len(_SUBPROBLEMS) > 16:
            _SUBPROBLEMS.popitem(last=False)
    else:
        _SUBPROBLEMS.move_to_end(key)
    return sp


def _row_scale(G: np.ndarray, h: np.ndarray) -> np.ndarray:
    return 1.0 / np.maximum(np.maximum(np.linalg.norm(G, axis=1), np.abs(h)), 1e-300)


# ---------------------------------------------------------------------------
# the convex-concave iteration

class _Loop:
    """Loop responses on the grid for all plants, affine in theta."""

    def __init__(self, plants, w, C0, B, spec):
        self.plants, self.w, self.spec = plants, w, spec
        self.C0, self.B = C0, B                       # (n_w,), (m, n_w)
        self.P = np.stack([p.freq(w) for p in plants])  # (n_p, n_w)
        self.A = self.P[:, None, :] * B[None]           # (n_p, m, n_w)
        self.a0 = self.P * C0                           # (n_p, n_w)
        ms = spec.ms_max
        self.ct = self.rt = None
        if spec.mt_max is not None:
            mt2 = spec.mt_max ** 2
            # self.ct = -c_t = Mt^2/(Mt^2-1) > 0, so that the constraint reads |ct + L| >= rt
            self.ct, self.rt = mt2 / (mt2 - 1), spec.mt_max / (mt2 - 1)
        self.inv_ms = 1.0 / ms
        self.h2_w = self.h2_root = None

    def set_h2(self, weights):
        """The H2 objective's weights (n_p, n_w) > 0, normalised to a largest of 1."""
        W = np.broadcast_to(np.asarray(weights, np.float64), self.P.shape)
        if not (np.all(np.isfinite(W)) and np.all(W > 0)):
            raise ValueError("design_affine: h2_weights must be finite and > 0 at every plant and grid point")
        self.h2_w = W / W.max()
        self.h2_scale = float(W.max())
        self.h2_root = np.sqrt(self.h2_w).reshape(-1)
        # Rows below H2_ROW_CUT of the largest weight are left out of the subproblems' objective (with
        # |1+L| >= 1/Ms each adds at most W Ms^2, and their 1/sqrt(W) would span many decades and stall
        # the solver); J itself (h2) and the acceptance of iterates use every row.
        self.h2_rows = np.nonzero(self.h2_w.reshape(-1) >= H2_ROW_CUT)[0]

    def h2(self, theta) -> float:
        """sum_p sum_w W |S|^2 at theta, in the weights' own scale."""
        return float(np.sum(self.h2_w / np.abs(1 + self.L(theta)) ** 2) * self.h2_scale)

    def L(self, theta):
        return self.a0 + np.einsum("pmw,m->pw", self.A, theta)

    def C(self, theta):
        return self.C0 + theta @ self.B

    def slacks(self, theta) -> dict:
        """Relative slacks (n_p, n_w) of each constraint at theta (>= 0 feasible)."""
        L = self.L(theta)
        out = {"Ms": self.spec.ms_max * np.abs(1 + L) - 1}
        if self.ct is not None:
            out["Mt"] = np.abs(self.ct + L) / self.rt - 1
        if self.spec.mks_max is not None:
            C = np.abs(self.C(theta))[None, :]
            with np.errstate(divide="ignore"):
                out["Mks"] = np.where(C > 0, self.spec.mks_max * np.abs(1 + L) / np.where(C > 0, C, 1) - 1, np.inf)
        return out

    def violation(self, theta, tol=0.0):
        """None, or a one-line description of the worst violated constraint."""
        worst = None
        for name, s in self.slacks(theta).items():
            p, k = np.unravel_index(int(np.argmin(s)), s.shape)
            if s[p, k] < -tol and (worst is None or s[p, k] < worst[1]):
                worst = (name, s[p, k], p, k)
        if worst is None:
            return None
        name, _, p, k = worst
        L = self.L(theta)[p, k]
        wk, pn = self.w[k], self.plants[p].name
        if name == "Ms":
            return (f"Ms <= {self.spec.ms_max:g} cannot be met at the start: plant {pn} has "
                    f"|1+L| = {abs(1 + L):.3g} < {self.inv_ms:.3g} at {wk:.3g} rad/s")
        if name == "Mt":
            return (f"Mt <= {self.spec.mt_max:g} cannot be met at the start: plant {pn} has "
                    f"|T| = {abs(L / (1 + L)):.3g} at {wk:.3g} rad/s")
        C = self.C(theta)[k]
        return (f"Mks <= {self.spec.mks_max:g} cannot be met at the start: plant {pn} has "
                f"|C S| = {abs(C / (1 + L)):.3g} at {wk:.3g} rad/s")

    def load(self, sp: _Subproblem, theta_k, c):
        """Set the subproblem's parameters: the linearisation around theta_k."""
        n_p, m, n_w = self.A.shape
        A = self.A.transpose(0, 2, 1).reshape(n_p * n_w, m)   # rows (plant, freq)
        a0 = self.a0.reshape(-1)
        Lk = a0 + A @ theta_k
        u = np.conj(1 + Lk) / np.abs(1 + Lk)
        G = (u[:, None] * A).real                 # lin|1+L| = G theta + g
        g = (u * (1 + a0)).real
        h = self.inv_ms - g
        s = _row_scale(G, h)
        sp.Gs.value, sp.hs.value = G * s[:, None], h * s
        if self.h2_root is not None:     # W / lin|1+L|^2 = 1 / (lin|1+L| / sqrt(W))^2, on the rows that count
            r = self.h2_rows
            # scaled so that the subproblem's objective is 1 at theta_k (its value there, ~1e-9 of the
            # weights' scale, is otherwise below the solver's tolerances and its "optimum" can be worse)
            root = self.h2_root[r] / math.sqrt(float(np.sum(self.h2_root[r] ** 2 / (G[r] @ theta_k + g[r]) ** 2)))
            sp.Gh.value, sp.gh.value = G[r] / root[:, None], g[r] / root
        if self.ct is not None:
            v = np.conj(self.ct + Lk) / np.abs(self.ct + Lk)
            Gt = (v[:, None] * A).real
            ht = self.rt - (v * (self.ct + a0)).real
            st = _row_scale(Gt, ht)
            sp.Gt.value, sp.ht.value = Gt * st[:, None], ht * st
        if self.spec.mks_max is not None:
            Bt = np.tile(self.B.T, (n_p, 1))       # (N, m), rows (plant, freq)
            c0 = np.tile(self.C0, n_p)
            M = self.spec.mks_max
            sk = 1.0 / np.maximum.reduce([np.linalg.norm(Bt, axis=1), np.abs(c0),
                                          M * np.linalg.norm(G, axis=1), M * np.abs(g), np.full(g.shape, 1e-300)])
            sp.Dre.value, sp.dre.value = Bt.real * sk[:, None], c0.real * sk
            sp.Dim.value, sp.dim.value = Bt.imag * sk[:, None], c0.imag * sk
            sp.Gk.value, sp.gk.value = M * G * sk[:, None], M * g * sk
        sp.c.value = c


def _binding(loop: _Loop, sp: _Subproblem | None, duals: dict | None, theta, lo, hi, names) -> dict:
    """The constraint with the largest multiplier in the last subproblem (rows are
    normalised, so multipliers compare), its slack at theta; without multipliers
    the smallest slack."""
    slacks = loop.slacks(theta)
    n_p, n_w = loop.P.shape
    cand = []   # (weight, dict)
    duals_ok = sp is not None and duals is not None
    if duals_ok:
        for name, d in duals.items():
            if name == "extra":     # structural constraints are not reported
                continue
            if d is None:
                duals_ok = False
                break
            d = np.abs(np.atleast_1d(np.asarray(d, np.float64)).ravel())
            if d.size == 0:
                continue
            i = int(np.argmax(d))
            if name in ("lo", "hi"):
                j = int((sp.lo_idx if name == "lo" else sp.hi_idx)[i])
                b = lo[j] if name == "lo" else hi[j]
                cand.append((d[i], {"constraint": "bound", "plant": None, "w_rps": None, "parameter": names[j],
                                    "side": name, "slack": float(abs(theta[j] - b) / max(1.0, abs(b)))}))
            else:
                p, k = divmod(i, n_w)
                cand.append((d[i], {"constraint": name, "plant": loop.plants[p].name, "w_rps": float(loop.w[k]),
                                    "slack": float(slacks[name][p, k])}))
    if duals_ok and cand and max(c[0] for c in cand) > 0:
        return max(cand, key=lambda c: c[0])[1]
    best = None
    for name, s in slacks.items():
        p, k = np.unravel_index(int(np.argmin(s)), s.shape)
        if best is None or s[p, k] < best["slack"]:
            best = {"constraint": name, "plant": loop.plants[p].name, "w_rps": float(loop.w[k]),
                    "slack": float(s[p, k])}
    return best


def design_affine(plants: Sequence[Plant], C0_fn: Callable | None, basis_fn: Callable, names: Sequence[str],
                  objective, theta0, spec: Spec, lo, hi, max_iter: int = 60, tol: float = 1e-5, *,
                  ctrl_tf: Callable | None = None, pade_order: int = 6, with_margins: bool = True,
                  extra_linearised: Callable | None = None, h2_weights=None) -> DesignResult:
    """Convex-concave design of a controller affine in theta.

    plants     list of Plant (n_p)
    C0_fn      w (n_w,) rad/s -> (n_w,) complex, the fixed part of C(jw) (None: 0)
    basis_fn   w (n_w,) -> (m, n_w) complex, C(jw) = C0 + theta @ basis
    names      m parameter names
    objective  (m,) c: maximise c'theta
    theta0     (m,) start: must meet the spec on the grid and stabilise every plant
    spec       Spec (its grid, or default_grid(plants))
    lo, hi     (m,) bounds (None / -inf / inf entries: none); None: no bounds
    max_iter   most subproblem solves; tol: stop when the objective improves by
               less than tol relative
    ctrl_tf    theta -> (num, den) of C(s), for the closed-loop stability check of
               the start and of every iterate (python-control, Pade delay of
               pade_order) and the per-plant margins.  Required.
    with_margins  compute per_plant margins (off inside design_cascade's rounds)
    extra_linearised  more reverse-convex constraints on theta itself (no plant):
               theta_k (m,) -> (G (r, m), h (r,), slack): G theta >= h is their
               linearisation at theta_k, an inner approximation, and slack their exact
               relative slack at theta_k (>= 0 feasible; checked at the start and at
               every iterate).  Not reported in binding.
    h2_weights (n_p, n_w) > 0, or None: minimise J = sum_p sum_w W_pw |S_p(jw_k)|^2
               (S = 1/(1+L); a weighted H2 norm on the grid, W carrying the quadrature
               weights) instead of maximising c'theta (objective is then ignored).
               |1+L| >= Re{conj(u)(1+L)} (the Ms linearisation), so each subproblem
               minimises an upper bound on J that touches it at theta_k
               (majorisation-minimisation: J is monotone non-increasing); objective
               and history are J.

    Raises DesignError when the start is out of bounds, violates a constraint on
    the grid or is not stabilizing (the message names the plant).  A subproblem
    that Clarabel cannot solve, or an iterate that is unstable or (numerically)
    infeasible, stops the design at the last good iterate with status
    'stopped: ...'.
    """
    if ctrl_tf is None:
        raise ValueError("design_affine needs ctrl_tf (theta -> (num, den)) to check closed-loop stability")
    plants = list(plants)
    if not plants:
        raise ValueError("design_affine: no plants")
    names = tuple(names)
    w = spec.grid(plants)
    B = np.atleast_2d(np.asarray(basis_fn(w), np.complex128))
    m = B.shape[0]
    if B.shape != (m, w.size) or len(names) != m:
        raise ValueError(f"design_affine: basis must be (m, n_w) = ({len(names)}, {w.size}), got {B.shape}")
    C0 = np.zeros(w.size, np.complex128) if C0_fn is None else np.broadcast_to(
        np.asarray(C0_fn(w), np.complex128), w.shape).copy()
    c = np.zeros(m) if h2_weights is not None else np.asarray(objective, np.float64).reshape(m)
    theta = np.asarray(theta0, np.float64).reshape(m).copy()
    lo = np.full(m, -np.inf) if lo is None else np.array([-np.inf if v is None else v for v in lo], np.float64)
    hi = np.full(m, np.inf) if hi is None else np.array([np.inf if v is None else v for v in hi], np.float64)
    for j in range(m):
        if not (lo[j] <= theta[j] <= hi[j]):
            raise DesignError(f"start violates the bounds: {names[j]} = {theta[j]:g} not in [{lo[j]:g}, {hi[j]:g}]")

    loop = _Loop(plants, w, C0, B, spec)
    if h2_weights is not None:
        loop.set_h2(h2_weights)
    # the design maximises value(theta): c'theta, or -J for an H2 design
    value = (lambda th: -loop.h2(th)) if h2_weights is not None else (lambda th: float(c @ th))
    sign = -1.0 if h2_weights is not None else 1.0     # objective and history = sign * value
    ptfs = [p.tf(pade_order) for p in plants]

    def unstable(th):
        num, den = ctrl_tf(th)
        for p, ptf in zip(plants, ptfs):
            pole = _unstable_pole(closed_loop_poles(ptf, num, den))
            if pole is not None:
                return p.name, pole
        return None

    n_extra = 0
    if extra_linearised is not None:
        Ge, he, slack = extra_linearised(theta)
        n_extra = np.atleast_2d(Ge).shape[0]
        if slack < -_FEAS_RTOL:
            raise DesignError(f"start violates the structural constraint (slack {slack:.3g})")
    bad = unstable(theta)
    if bad:
        raise DesignError(f"start is not stabilizing: plant {bad[0]} (closed-loop pole at {_fmt_pole(bad[1])})")
    msg = loop.violation(theta, tol=_FEAS_RTOL)   # the tolerance iterates are accepted with
    if msg:
        raise DesignError(msg)

    sp = _subproblem(len(plants) * w.size, m, loop.ct is not None, spec.mks_max is not None,
                     tuple(np.isfinite(lo)), tuple(np.isfinite(hi)), n_extra,
                     0 if h2_weights is None else int(loop.h2_rows.size))
    if sp.lo_idx.size:
        sp.lo.value = lo[sp.lo_idx]
    if sp.hi_idx.size:
        sp.hi.value = hi[sp.hi_idx]

    obj = value(theta)
    history = [sign * obj]
    status = "max_iter"
    solved = None    # the subproblem whose solution is theta (for the multipliers)
    duals = None
    it = 0
    for _ in range(max_iter):
        loop.load(sp, theta, c)
        if n_extra:
            Ge, he, _ = extra_linearised(theta)
            Ge, he = np.atleast_2d(np.asarray(Ge, np.float64)), np.atleast_1d(np.asarray(he, np.float64))
            se = _row_scale(Ge, he)
            sp.Ge.value, sp.he.value = Ge * se[:, None], he * se
        new, why = sp.solve()
        if new is None:
            status = f"stopped: iterate {it + 1}: {why}; returned iterate {it}"
            break
        new = np.clip(new, lo, hi)
        viol = loop.violation(new, tol=_FEAS_RTOL)
        if viol:
            status = f"stopped: iterate {it + 1} infeasible on the grid ({viol.split(': ', 1)[1]}); returned iterate {it}"
            break
        if n_extra and extra_linearised(new)[2] < -_FEAS_RTOL:
            status = f"stopped: iterate {it + 1} violates the structural constraint; returned iterate {it}"
            break
        bad = unstable(new)
        if bad:
            status = (f"stopped: iterate {it + 1} unstable for plant {bad[0]} (closed-loop pole at "
                      f"{_fmt_pole(bad[1])}); returned iterate {it}")
            break
        new_obj = value(new)
        scale = max(abs(obj), abs(new_obj), 1e-12)
        if new_obj < obj - 1e-9 * scale:   # cannot happen but for solver noise
            status = "converged"
            break
        theta, it = new, it + 1
        history.append(sign * new_obj)
        duals = {k: (None if con.dual_value is None else np.array(con.dual_value)) for k, con in sp.cons.items()}
        solved = sp
        improved = new_obj - obj
        obj = new_obj
        if improved < tol * scale:
            status = "converged"
            break

    # multipliers of the solve that produced theta (the loop may have re-solved after)
    binding = _binding(loop, solved, duals, theta, lo, hi, names)
    per_plant = []
    if with_margins:
        num, den = ctrl_tf(theta)
        per_plant = [{"plant": p.name, **margins(p, num, den, pade_order=pade_order)} for p in plants]
    return DesignResult(theta=theta, names=names, objective=sign * obj, iterations=it, status=status,
                        history=history, binding=binding, per_plant=per_plant)


# ---------------------------------------------------------------------------
# PID

_PID = ("kp", "ki", "kd")


def design_pid(plants: Sequence[Plant], spec: Spec, start: dict, free: Sequence[str] = _PID,
               bounds: dict | None = None, Tf: float | None = None, max_iter: int = 60,
               tol: float = 1e-5) -> DesignResult:
    """PID C = kp + ki/s + kd s (kd s/(1 + s Tf) with Tf, s) maximising ki
    (integrated error for a load step ~ 1/ki) robustly over plants.

    start   {'kp':, 'ki':, 'kd':} stabilising and meeting spec (missing: 0)
    free    the parameters designed ('ki' must be one); the others stay at start
    bounds  {name: (lo, hi)}, None entries unbounded; default (0, None) for each
    Returns DesignResult over all three (kp, ki, kd) in that order.
    """
    free = tuple(free)
    if "ki" not in free or any(f not in _PID for f in free):
        raise ValueError(f"design_pid: free must be a subset of {_PID} containing 'ki' (got {free})")
    full = {k: float(start.get(k, 0.0)) for k in _PID}
    bounds = dict(bounds or {})
    idx = [_PID.index(f) for f in free]
    lo = [bounds.get(f, (0.0, None))[0] for f in free]
    hi = [bounds.get(f, (0.0, None))[1] for f in free]
    fixed = [j for j in range(3) if j not in idx]

    def basis(w):
        return pid_basis(w, Tf)[idx]

    def C0(w):
        b = pid_basis(w, Tf)
        return sum((full[_PID[j]] * b[j] for j in fixed), np.zeros(np.shape(w), np.complex128))

    def to_full(th):
        g = dict(full)
        g.update(zip(free, th))
        return g

    def ctrl(th):
        g = to_full(th)
        return pid_tf(g["kp"], g["ki"], g["kd"], Tf)

    c = np.array([1.0 if f == "ki" else 0.0 for f in free])
    r = design_affine(plants, C0, basis, free, c, [full[f] for f in free], spec, lo, hi,
                      max_iter=max_iter, tol=tol, ctrl_tf=ctrl)
    g = to_full(r.theta)
    r.theta = np.array([g[k] for k in _PID])
    r.names = _PID
    return r


# ---------------------------------------------------------------------------
# cascade

_CASCADE = ("kp_pos", "kp_vel", "ki_vel")


def _cascade_realisable(th: np.ndarray):
    """C = a + b/s + c/s^2 is a cascade (kp_vel s + ki_vel)(s + kp_pos)/s^2 with real
    non-negative gains iff a, c >= 0 and b >= 2 sqrt(a c) (real zeros).  2 sqrt(a c)
    is concave, so this is reverse convex: linearised at (a_k, c_k) (sqrt is
    homogeneous, the tangent plane passes through 0), t a + c / t <= b with
    t = sqrt(c_k / a_k), the double-zero location, an inner approximation."""
    a, b, c = (float(x) for x in th)
    t = math.sqrt(max(c, 1e-300) / max(a, 1e-300))
    t = min(max(t, 1e-12), 1e12)
    slack = (b - 2 * math.sqrt(max(a, 0.0) * max(c, 0.0))) / max(abs(b), 1e-300)
    return np.array([[-t, 1.0, -1.0 / t]]), np.array([0.0]), slack


def _cascade_from_abc(a: float, b: float, c: float, inner_zero_faster: bool) -> dict:
    """(kp_pos, kp_vel, ki_vel) from C = a + b/s + c/s^2: ki_vel and kp_vel*kp_pos are
    the roots of x^2 - b x + a c; inner_zero_faster puts the larger root in ki_vel
    (inner PI zero ki_vel/kp_vel above kp_pos), as the start had it."""
    a, b, c = max(a, 0.0), max(b, 0.0), max(c, 0.0)
    if a <= 1e-15 * max(b, 1.0):           # no proportional velocity gain: C = (b s + c)/s^2
        return {"kp_vel": 0.0, "ki_vel": b, "kp_pos": c / b if b > 0 else 0.0}
    x1 = 0.5 * (b + math.sqrt(max(b * b - 4 * a * c, 0.0)))
    x2 = a * c / x1 if x1 > 0 else 0.0
    ki, akp = (x1, x2) if inner_zero_faster else (x2, x1)
    return {"kp_vel": a, "ki_vel": ki, "kp_pos": akp / a}


def load_h2_weights(plants: Sequence[Plant], w: np.ndarray, load_psd: Callable) -> np.ndarray:
    """The weights (n_p, n_w) of the position error's variance under a load at the
    plant input: a velocity plant G_v driven by a load acceleration of power
    spectrum load_psd(w) (relative) moves the position by G_v/(jw) S, so

        E[x^2] ~ (1/pi) int load_psd(w) |G_v(jw)/(jw)|^2 |S(jw)|^2 dw,

    on the grid by the trapezoid rule (the 1/pi dropped: the scale does not move
    the minimiser)."""
    w = np.asarray(w, np.float64)
    dw = np.gradient(w)
    psd = np.broadcast_to(np.asarray(load_psd(w), np.float64), w.shape)
    return np.stack([psd * np.abs(p.freq(w)) ** 2 / w ** 2 * dw for p in plants])


def design_cascade(plants: Sequence[Plant], spec: Spec, start: dict, bounds: dict | None = None,
                   max_rounds: int = 30, tol: float = 1e-5, max_iter: int = 60,
                   method: str = "auto", objective: str = "ki", load_psd: Callable | None = None) -> DesignResult:
    """The position/velocity cascade the flight controller flies,

        vel_sp = kp_pos (pos_sp - pos)
        cmd    = kp_vel (vel_sp - vel) + ki_vel * integral(vel_sp - vel),

    designed on the velocity plants G_v (command -> measured velocity; position
    = velocity / s).  The loop broken at the plant input is

        L_u(s) = (kp_vel + ki_vel/s)(1 + kp_pos/s) G_v(s)   (controller cascade_tf),

    and the spec applies to it; maximised is the equivalent load-rejection gain
    ki_eq = ki_vel * kp_pos (the 1/s^2 coefficient of the controller).

    method 'block': block-coordinate convex-concave: (A) kp_pos fixed, L_u is
      linear in (kp_vel, ki_vel): design_affine maximising ki_vel; (B)
      (kp_vel, ki_vel) fixed, L_u = L0 + kp_pos L1 is affine in kp_pos: maximise
      kp_pos.  Rounds of (A, B) alternate until ki_eq improves by less than tol
      (relative) over a round, or max_rounds.  Every step is feasible, so ki_eq
      is monotone.  It can stall: at (A)'s optimum the Ms constraint usually
      forbids a larger kp_pos, and no block may trade kp_pos for ki_vel (on a
      first-order-plus-delay plant it stops near half the optimum).
    method 'joint': the controller is C = a + b/s + c/s^2 with a = kp_vel,
      b = ki_vel + kp_vel kp_pos, c = ki_eq, affine in (a, b, c); design_affine
      maximises c over all three at once, with the constraint b >= 2 sqrt(a c)
      that keeps the zeros real (realisable as the cascade; reverse convex, so
      linearised like Ms, see _cascade_realisable), and
      the gains are recovered from the roots (ki_vel the larger root if the
      start's inner zero ki_vel/kp_vel was above kp_pos, else the smaller; both
      give the same L_u).  Then block rounds polish (they usually change nothing).
      Needs positive start gains and the default bounds (>= 0, no upper) on
      kp_pos and ki_vel; kp_vel's bounds apply.
    method 'auto' (default): 'joint' where the bounds allow it, else 'block'.
    history: ki_eq at the start and after each accepted joint iterate, then after
    each block step (monotone).

    objective 'ki' (default): maximise ki_eq, as above.  'load_h2': minimise the
      position error's variance under a load at the plant input of relative power
      spectrum load_psd(w) (rad/s -> (n_w,); load_h2_weights), summed over the
      plants: the joint parametrisation with design_affine's h2_weights, no block
      rounds (they maximise ki).  objective and history are then that variance
      (monotone non-increasing), in the units of load_psd times (m/s^2)^-2 m^2.

    start   {'kp_pos':, 'kp_vel':, 'ki_vel':} stabilising and meeting spec, all >= 0
    bounds  {name: (lo, hi)}; default (0, None) each
    per_plant: margins at the plant input, and 'inner': the velocity loop's
    margins (broken at the velocity measurement, outer loop open, C = kp_vel + ki_vel/s).
    """
    if method not in ("auto", "joint", "block"):
        raise ValueError(f"design_cascade: method must be 'auto', 'joint' or 'block' (got {method!r})")
    g = {k: float(start[k]) for k in _CASCADE}
    bounds = dict(bounds or {})
    lo = {k: bounds.get(k, (0.0, None))[0] for k in _CASCADE}
    hi = {k: bounds.get(k, (0.0, None))[1] for k in _CASCADE}
    joint_ok = all((lo[k] is None or lo[k] <= 0) and (hi[k] is None or hi[k] == np.inf) for k in ("kp_pos", "ki_vel")) \
        and all(v > 0 for v in g.values())
    if method == "joint" and not joint_ok:
        raise ValueError("design_cascade: method 'joint' needs start gains > 0 and no bounds on kp_pos, ki_vel")
    use_joint = method == "joint" or (method == "auto" and joint_ok)
    if objective not in ("ki", "load_h2"):
        raise ValueError(f"design_cascade: objective must be 'ki' or 'load_h2' (got {objective!r})")
    h2 = objective == "load_h2"
    if h2 and (load_psd is None or not joint_ok or method == "block"):
        raise ValueError("design_cascade: objective 'load_h2' needs load_psd and the joint method "
                         "(start gains > 0, no bounds on kp_pos, ki_vel)")
    plants = list(plants)
    w = spec.grid(plants)
    spec = Spec(spec.ms_max, spec.mt_max, spec.mks_max, w)    # one grid for every block

    ki_eq = g["ki_vel"] * g["kp_pos"]
    history = [ki_eq]
    iterations, last, notes = 0, None, []
    if use_joint:
        inner_faster = g["ki_vel"] >= g["kp_vel"] * g["kp_pos"]
        basis = lambda w: np.stack([np.ones(w.shape, np.complex128), 1 / (1j * w), 1 / (1j * w) ** 2])
        r = design_affine(plants, None, basis, ("a", "b", "c"), [0.0, 0.0, 1.0],
                          [g["kp_vel"], g["ki_vel"] + g["kp_vel"] * g["kp_pos"], ki_eq], spec,
                          [0.0 if lo["kp_vel"] is None else max(lo["kp_vel"], 0.0), 0.0, 0.0],
                          [hi["kp_vel"], None, None], max_iter=max_iter, tol=tol, with_margins=False,
                          ctrl_tf=lambda th: (_trim(th), np.array([1.0, 0.0, 0.0])),
                          extra_linearised=_cascade_realisable,
                          h2_weights=load_h2_weights(plants, w, load_psd) if h2 else None)
        iterations += r.iterations
        if h2:
            if r.iterations:
                g.update(_cascade_from_abc(*r.theta, inner_zero_faster=inner_faster))
            return _cascade_result(plants, g, r.objective, r.iterations, r.status, r.history, r.binding)
        if r.iterations:
            g.update(_cascade_from_abc(*r.theta, inner_zero_faster=inner_faster))
            ki_eq = g["ki_vel"] * g["kp_pos"]
            history += r.history[1:-1] + [ki_eq]
        last = r
        if r.status.startswith("stopped"):
            notes.append(f"joint: {r.status[9:]}")

    def step_a():
        q = g["kp_pos"]
        basis = lambda w: np.stack([1 + q / (1j * w), (1 + q / (1j * w)) / (1j * w)])
        return design_affine(plants, None, basis, ("kp_vel", "ki_vel"), [0.0, 1.0], [g["kp_vel"], g["ki_vel"]],
                             spec, [lo["kp_vel"], lo["ki_vel"]], [hi["kp_vel"], hi["ki_vel"]],
                             max_iter=max_iter, tol=tol, with_margins=False,
                             ctrl_tf=lambda th: cascade_tf(q, th[0], th[1]))

    def step_b():
        kv, ki = g["kp_vel"], g["ki_vel"]
        inner = lambda w: kv + ki / (1j * w)
        return design_affine(plants, inner, lambda w: (inner(w) / (1j * w))[None], ("kp_pos",), [1.0],
                             [g["kp_pos"]], spec, [lo["kp_pos"]], [hi["kp_pos"]],
                             max_iter=max_iter, tol=tol, with_margins=False,
                             ctrl_tf=lambda th: cascade_tf(th[0], kv, ki))

    status = "max_iter"
    for _ in range(max_rounds):
        start_round = ki_eq
        stopped = None
        for step in (step_a, step_b):
            r = step()
            iterations += r.iterations
            if r.iterations:
                g.update(zip(r.names, r.theta))
                ki_eq = g["ki_vel"] * g["kp_pos"]
                last = r
            history.append(ki_eq)
            if last is None:
                last = r
            if r.status.startswith("stopped"):
                stopped = f"block {'A (kp_vel, ki_vel)' if step is step_a else 'B (kp_pos)'}: {r.status[9:]}"
                break
        if stopped:
            notes.append(stopped)
            break
        if ki_eq - start_round < tol * max(abs(ki_eq), 1e-12):
            status = "converged"
            break
    if notes:
        status = "stopped: " + "; ".join(notes)
    return _cascade_result(plants, g, ki_eq, iterations, status, history, last.binding if last is not None else {})


def _cascade_result(plants, g: dict, objective: float, iterations: int, status: str, history: list,
                    binding: dict) -> DesignResult:
    """The cascade's DesignResult at gains g, with its margins per plant at the plant input
    and, as 'inner', the velocity loop's (C = kp_vel + ki_vel/s)."""
    num, den = cascade_tf(g["kp_pos"], g["kp_vel"], g["ki_vel"])
    per_plant = [{"plant": p.name, **margins(p, num, den),
                  "inner": margins(p, *pid_tf(g["kp_vel"], g["ki_vel"], 0.0))} for p in plants]
    return DesignResult(theta=np.array([g[k] for k in _CASCADE]), names=_CASCADE, objective=objective,
                        iterations=iterations, status=status, history=history, binding=binding, per_plant=per_plant)
