"""Low-order loop models fitted to sampled closed-loop flight records.

The one model here is first order with dead time, continuous in time, driven
by a zero-order-hold (ZOH) input sampled every dt_s:

    y'(t) = -lam * y(t) + beta * u(t - delay) + gamma,      lam >= 0

(lam = 0: integrating).  Its exact ZOH discretisation, with the delay n whole
samples, is

    y[k+1] = a * y[k] + b * u[k-n] + c,
    a = exp(-lam dt),   b = beta * (1 - a) / lam,   c = gamma * (1 - a) / lam

((1 - a)/lam -> dt as lam -> 0).  The caller's three loops:

* attitude:   u = tilt setpoint (rad), y = estimated tilt (rad); a lag of
  gain K = beta/lam ~ 1 and time constant T = 1/lam;
* vertical:   u = thrust command (N), y = estimated vertical velocity (m/s);
  beta = thrust gain (m/s^2 per N), lam = damping (1/s), the hover throttle
  u0 = -gamma/beta (N);
* horizontal: u = acceleration command (m/s^2) passed first through an
  already identified attitude model (``prefilter``, simulated with the same
  ZOH by ``zoh_filter``), y = estimated horizontal velocity (m/s); beta ~ 1,
  lam = drag/mass, the delay = the camera/flow filter lag.

Method (``fit_first_order``): for every delay n in 0..max_delay_steps, a
least-squares fit of (a, b, c) with 0 <= a <= 1 (a >= exp(-lam_max dt) when
lam_max_per_s is given) and sign(b) = beta_sign, solved in closed form when
no bound is active and by cvxpy (CLARABEL, else OSQP) when one is; then
Steiglitz-McBride iterations: the regression rows are filtered by
1/(1 - a z^-1) with a from the previous iterate and refitted, which removes
the bias that noise on y gives the plain equation-error fit (at convergence
the criterion is the output error, consistent for white measurement noise,
in closed loop too).  The delay kept is the one of the lowest windowed
multi-step prediction error on the training records (``FirstOrderFit.predict``):
from every window start (each horizon_s) the model is simulated from the
measured y with the measured u for horizon_s, and

    NRMSE = ||y - yhat|| / ||y - mean(y)||     over all windows' samples

(the windows keep an integrating model's open-loop drift out of the figure).
fit = 1 - NRMSE, on the training and on held-out records.

Samples may be NaN (invalid): regression rows touching a NaN are dropped and
the Steiglitz-McBride filter restarts after each gap.

Pure numerics: numpy, scipy, cvxpy and tuning.lti only.
"""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import cvxpy as cp
import numpy as np
from scipy import signal

from tuning.lti import Plant

MIN_ROWS = 50           # fewest valid regression rows (training) a fit accepts
SM_ITERATIONS = 12      # Steiglitz-McBride refits at most (stops earlier on convergence)
SM_TOL = 1e-9           # ... convergence: largest change of the scaled parameters
_SOLVERS = ("CLARABEL", "OSQP")

Record = tuple[np.ndarray, np.ndarray]


class IdentificationError(Exception):
    """An identification that cannot be trusted; the message is one line that
    names the loop, what failed and the figure, e.g. 'altitude: held-out NRMSE
    0.71 above the threshold 0.5' or 'horizontal: input not excited (std 1e-09)'."""


# ---------------------------------------------------------------------------
# continuous <-> discrete

def _hold_factor(lam: float, dt: float) -> float:
    """(1 - exp(-lam dt)) / lam, -> dt as lam -> 0 (s)."""
    x = lam * dt
    return dt if x == 0.0 else float(-math.expm1(-x) / lam)


def _discrete(lam: float, beta: float, gamma: float, dt: float) -> tuple[float, float, float]:
    f = _hold_factor(lam, dt)
    return math.exp(-lam * dt), beta * f, gamma * f


def _continuous(a: float, b: float, c: float, dt: float) -> tuple[float, float, float]:
    """(lam, beta, gamma) of y[k+1] = a y[k] + b u + c, 0 < a <= 1."""
    x = 1.0 - a
    lam = 0.0 if x <= 0.0 else -math.log1p(-x) / dt
    inv_f = (1.0 + x / 2.0) / dt if x < 1e-8 else lam / x      # lam / (1 - a)
    return lam, b * inv_f, c * inv_f


# ---------------------------------------------------------------------------
# the model: fit result

@dataclasses.dataclass(frozen=True)
class FirstOrderFit:
    """y' = -lam y + beta u(t - delay) + gamma at dt_s with a ZOH input (after
    ``prefilter`` when there is one).

    lam_per_s (1/s, >= 0), beta (units of y per second per unit of u), gamma
    (units of y per second), delay_steps (samples of dt_s, on top of the
    prefilter's own delay).  nrmse_train / nrmse_holdout: the windowed
    multi-step prediction NRMSE (None: no held-out records); n_train /
    n_holdout: the samples scored in them.  prefilter: the Plant the input
    went through first (None: u drives the model directly).
    """
    lam_per_s: float
    beta: float
    gamma: float
    delay_steps: int
    dt_s: float
    nrmse_train: float
    nrmse_holdout: float | None
    n_train: int
    n_holdout: int
    prefilter: Plant | None = None
    horizon_s: float = 1.0

    # -- derived figures
    @property
    def delay_s(self) -> float:
        """the fitted dead time, s (the prefilter's delay not included)."""
        return self.delay_steps * self.dt_s

    @property
    def gain(self) -> float:
        """steady-state gain beta/lam (units of y per unit of u); inf when integrating."""
        return math.inf if self.lam_per_s == 0.0 else self.beta / self.lam_per_s

    @property
    def tau_s(self) -> float:
        """time constant 1/lam, s; inf when integrating."""
        return math.inf if self.lam_per_s == 0.0 else 1.0 / self.lam_per_s

    @property
    def offset_u(self) -> float:
        """-gamma/beta: the input (after the prefilter) that holds y at 0,
        e.g. the hover throttle (N) of the vertical loop."""
        return -self.gamma / self.beta if self.beta != 0.0 else math.nan

    @property
    def fit_train(self) -> float:
        return 1.0 - self.nrmse_train

    @property
    def fit_holdout(self) -> float | None:
        return None if self.nrmse_holdout is None else 1.0 - self.nrmse_holdout

    @property
    def abc(self) -> tuple[float, float, float]:
        """(a, b, c) of y[k+1] = a y[k] + b u[k - delay_steps] + c."""
        return _discrete(self.lam_per_s, self.beta, self.gamma, self.dt_s)

    # -- uses
    def plant(self, name: str, extra_delay_s: float = 0.0) -> Plant:
        """beta/(s + lam) * prefilter * exp(-s (delay_s + prefilter delay +
        extra_delay_s)); extra_delay_s (s, >= 0) is for the caller's own
        additions, e.g. the controller's half-sample ZOH delay dt/2.  The
        offset gamma is not part of the (incremental) Plant."""
        num: np.ndarray = np.array([self.beta], np.float64)
        den: np.ndarray = np.array([1.0, self.lam_per_s], np.float64)
        delay = self.delay_s + extra_delay_s
        if self.prefilter is not None:
            num = np.polymul(num, np.asarray(self.prefilter.num, np.float64))
            den = np.polymul(den, np.asarray(self.prefilter.den, np.float64))
            delay += self.prefilter.delay_s
        return Plant(name=name, num=tuple(float(v) for v in num), den=tuple(float(v) for v in den),
                     delay_s=float(delay))

    def _input(self, u) -> np.ndarray:
        u = np.asarray(u, np.float64)
        return u if self.prefilter is None else _prefiltered(self.prefilter, u, self.dt_s)

    def predict(self, u, y, horizon_steps: int) -> np.ndarray:
        """Windowed multi-step prediction: u (n,) the raw input (the prefilter,
        if any, is applied here), y (n,) the measured output; from every
        window start k0 = 0, H, 2H, ... (H = horizon_steps) the model runs
        from yhat[k0] = y[k0] with the measured u and predicts y[k0+1 .. k0+H];
        where y[k0] or the input u[k0 - delay] is NaN (or precedes the
        record) it starts at the window's first sample with both finite, and
        after a NaN input it restarts so, up to the same window end.  Returns
        yhat (n,), NaN where nothing was predicted (always yhat[0])."""
        a, b, c = self.abc
        return _predict(a, b, c, self.delay_steps, self._input(u), np.asarray(y, np.float64), int(horizon_steps))

    def simulate(self, u, y0: float) -> np.ndarray:
        """Open-loop response y (n,) to the raw input u (n,) from y[0] = y0;
        u before the record is held at u[0]."""
        a, b, c = self.abc
        u = np.asarray(u, np.float64)
        ue = u if self.prefilter is None else zoh_filter(self.prefilter, u, self.dt_s, average=True)
        n = self.delay_steps
        ud = np.concatenate([np.full(n, ue[0]), ue])[:ue.size]          # u[k - n]
        w = b * ud[:-1] + c
        out = np.empty(ue.size)
        out[0] = y0
        if ue.size > 1:
            out[1:] = signal.lfilter([1.0], [1.0, -a], w, zi=[a * y0])[0]
        return out

    def nrmse(self, records: Sequence[Record], horizon_s: float | None = None) -> tuple[float, int]:
        """(NRMSE, samples scored) of the windowed prediction over records."""
        h = _horizon_steps(self.horizon_s if horizon_s is None else horizon_s, self.dt_s)
        a, b, c = self.abc
        return _score([(self._input(u), np.asarray(y, np.float64)) for u, y in records],
                      a, b, c, self.delay_steps, h)

    def to_dict(self) -> dict:
        """JSON-safe (inf and NaN become None)."""
        def num(v):
            return None if v is None or not math.isfinite(v) else float(v)
        return {"model": "first_order_dead_time", "lam_per_s": num(self.lam_per_s), "beta": num(self.beta),
                "gamma": num(self.gamma), "delay_steps": int(self.delay_steps), "dt_s": num(self.dt_s),
                "delay_s": num(self.delay_s), "gain": num(self.gain), "tau_s": num(self.tau_s),
                "offset_u": num(self.offset_u), "nrmse_train": num(self.nrmse_train),
                "nrmse_holdout": num(self.nrmse_holdout), "fit_train": num(self.fit_train),
                "fit_holdout": num(self.fit_holdout), "n_train": int(self.n_train),
                "n_holdout": int(self.n_holdout), "horizon_s": num(self.horizon_s),
                "prefilter": None if self.prefilter is None else self.prefilter.to_dict()}

    @classmethod
    def from_dict(cls, d: dict) -> "FirstOrderFit":
        return cls(lam_per_s=float(d["lam_per_s"]), beta=float(d["beta"]), gamma=float(d["gamma"]),
                   delay_steps=int(d["delay_steps"]), dt_s=float(d["dt_s"]),
                   nrmse_train=float(d["nrmse_train"]),
                   nrmse_holdout=None if d.get("nrmse_holdout") is None else float(d["nrmse_holdout"]),
                   n_train=int(d["n_train"]), n_holdout=int(d["n_holdout"]),
                   prefilter=None if d.get("prefilter") is None else Plant.from_dict(d["prefilter"]),
                   horizon_s=float(d.get("horizon_s", 1.0)))


# ---------------------------------------------------------------------------
# ZOH simulation of a Plant (the prefilter)

def zoh_filter(plant: Plant, u, dt_s: float, *, average: bool = False) -> np.ndarray:
    """The sampled response y (n,) of a proper rational Plant to u (n,) held
    constant over each dt_s (exact ZOH discretisation, scipy.signal.cont2discrete),
    its delay rounded to whole samples.

    average=False: y[k] = y(k dt).  average=True: y[k] = the mean of y(t) over
    [k dt, (k+1) dt), exact too (the output's integral as an extra state): the
    input a following integrator really sees over the hold interval, which
    the first-order fit's prefilter uses (the sample value would put the
    cascade half a sample off).

    Each NaN-free stretch of u starts in the steady state of its first sample
    (from rest if the plant integrates); NaN stays NaN (moved by the delay);
    the first delay samples hold y's first value."""
    u = np.asarray(u, np.float64)
    if u.ndim != 1:
        raise ValueError(f"zoh_filter: u must be 1-D (got shape {u.shape})")
    num = np.trim_zeros(np.asarray(plant.num, np.float64), "f")
    den = np.asarray(plant.den, np.float64)
    if num.size == 0:
        return np.where(np.isfinite(u), 0.0, np.nan)
    if num.size > den.size:
        raise ValueError(f"zoh_filter: plant {plant.name} is improper (num degree {num.size - 1} > den degree {den.size - 1})")
    if den.size == 1:                             # a static gain
        numd, dend = np.array([num[0] / den[0]]), np.array([1.0])
    else:
        A, B, C, D = signal.tf2ss(num, den)
        nx = A.shape[0]
        if average:
            Aa = np.block([[A, np.zeros((nx, 1))], [C, np.zeros((1, 1))]])
            Ba = np.vstack([B, D])
            Ada, Bda, *_ = signal.cont2discrete((Aa, Ba, np.eye(nx + 1), np.zeros((nx + 1, 1))), dt_s, method="zoh")
            Ad, Bd = Ada[:nx, :nx], Bda[:nx]
            Cd, Dd = Ada[nx:, :nx] / dt_s, Bda[nx:] / dt_s
        else:
            Ad, Bd, Cd, Dd, _ = signal.cont2discrete((A, B, C, D), dt_s, method="zoh")
        numd, dend = signal.ss2tf(Ad, Bd, Cd, Dd)
        numd = np.atleast_1d(np.squeeze(numd))
        dend = np.atleast_1d(np.asarray(dend, np.float64))
        numd, dend = numd / dend[0], dend / dend[0]
    steady = dend.size > 1 and abs(float(np.sum(dend))) > 1e-9 * float(np.sum(np.abs(dend)))
    zi_unit = signal.lfilter_zi(numd, dend) if steady else np.zeros(max(dend.size, numd.size) - 1)
    y = np.full(u.size, np.nan)
    for s, e in _runs(np.isfinite(u)):
        y[s:e] = signal.lfilter(numd, dend, u[s:e], zi=zi_unit * u[s])[0]
    nd = int(round(plant.delay_s / dt_s))
    if nd <= 0 or y.size == 0:
        return y
    out = np.empty_like(y)
    out[nd:] = y[:max(y.size - nd, 0)]
    out[:min(nd, y.size)] = y[0]
    return out


# ---------------------------------------------------------------------------
# helpers

def _settle_steps(plant: Plant, dt_s: float) -> int:
    """Samples for the plant's slowest stable mode to settle to e^-5 (0 if it has a pole
    in the closed right half plane: no steady state to start from)."""
    den = np.trim_zeros(np.asarray(plant.den, np.float64), "f")
    if den.size < 2:
        return 0
    re = np.roots(den).real
    if np.any(re >= 0):
        return 0
    return int(math.ceil(5.0 / float(np.min(-re)) / dt_s))


def _prefiltered(plant: Plant, u: np.ndarray, dt_s: float) -> np.ndarray:
    """The fit's input after the prefilter: zoh_filter(average=True), NaN over
    the prefilter's delay and settling after the start of each finite run of u
    (zoh_filter starts each run in a steady state the flight need not have been in)."""
    ue = zoh_filter(plant, u, dt_s, average=True)
    warm = int(round(plant.delay_s / dt_s)) + _settle_steps(plant, dt_s)
    if warm:
        for s, _ in _runs(np.isfinite(u)):
            ue[s:s + warm] = np.nan
    return ue


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, end) of each run of True in a 1-D bool mask."""
    m = np.concatenate([[False], np.asarray(mask, bool), [False]])
    d = np.flatnonzero(np.diff(m.astype(np.int8)))
    return list(zip(d[0::2].tolist(), d[1::2].tolist()))


def _horizon_steps(horizon_s: float, dt_s: float) -> int:
    if not (horizon_s > 0 and math.isfinite(horizon_s)):
        raise ValueError(f"horizon_s must be > 0 (got {horizon_s})")
    return max(1, int(round(horizon_s / dt_s)))


def _predict(a: float, b: float, c: float, n: int, u: np.ndarray, y: np.ndarray, h: int) -> np.ndarray:
    N = y.size
    yhat = np.full(N, np.nan)
    ud = np.full(N, np.nan)                       # u[k - n]
    if N > n:
        ud[n:] = u[:N - n]
    w = b * ud + c
    wok = np.isfinite(w)
    startable = np.isfinite(y) & wok
    for k0 in range(0, N - 1, h):
        end = min(k0 + h, N - 1)                  # the window predicts up to y[end]
        pos = k0
        while pos < end:                          # (re)start at a finite y with a finite input
            cand = np.flatnonzero(startable[pos:end])
            if cand.size == 0:
                break
            s = pos + int(cand[0])
            gap = np.flatnonzero(~wok[s:end])
            e = end if gap.size == 0 else s + int(gap[0])
            yhat[s + 1:e + 1] = signal.lfilter([1.0], [1.0, -a], w[s:e], zi=[a * y[s]])[0]
            pos = e
    return yhat


def _score(records: Sequence[Record], a, b, c, n, h) -> tuple[float, int]:
    errs, ys = [], []
    for u, y in records:
        yhat = _predict(a, b, c, n, u, y, h)
        ok = np.isfinite(yhat) & np.isfinite(y)
        errs.append(y[ok] - yhat[ok])
        ys.append(y[ok])
    e = np.concatenate(errs) if errs else np.zeros(0)
    yy = np.concatenate(ys) if ys else np.zeros(0)
    if yy.size < 2:
        return math.nan, int(yy.size)
    den = float(np.sum((yy - yy.mean()) ** 2))
    return (math.sqrt(float(np.sum(e ** 2)) / den) if den > 0 else math.inf), int(yy.size)


def _blocks(records: Sequence[Record], n: int, ybar: float, ubar: float) -> list[np.ndarray]:
    """Regression rows for delay n, one (m, 4) block [y[k]-ybar, u[k-n]-ubar, 1, y[k+1]-ybar]
    per NaN-free run of rows."""
    out = []
    for u, y in records:
        N = y.size
        if N - 1 - n < 1:
            continue
        yk, yk1, uk = y[n:N - 1], y[n + 1:N], u[:N - 1 - n]
        ok = np.isfinite(yk) & np.isfinite(yk1) & np.isfinite(uk)
        for s, e in _runs(ok):
            out.append(np.column_stack([yk[s:e] - ybar, uk[s:e] - ubar, np.ones(e - s), yk1[s:e] - ybar]))
    return out


class _BoundedLS:
    """min ||X theta - Y||^2, lo <= theta[0] <= hi, sgn * theta[1] >= 0, for
    theta = (a, b, c).  Compressed to 3 x 3 by a QR of the column-scaled
    regressors; the closed-form solution when no bound is active, else
    cvxpy on the compressed problem (one DPP problem, reused)."""

    def __init__(self, lo: float, hi: float, sgn: float):
        self.lo, self.hi, self.sgn = lo, hi, sgn
        self.n_cvxpy = 0
        self._prob = None

    def _problem(self):
        if self._prob is None:
            th = cp.Variable(3)
            self._R, self._q = cp.Parameter((3, 3)), cp.Parameter(3)
            self._lo, self._hi, self._s = cp.Parameter(), cp.Parameter(), cp.Parameter()
            cons = [th[0] >= self._lo, th[0] <= self._hi, self._s * th[1] >= 0]
            self._prob = cp.Problem(cp.Minimize(cp.sum_squares(self._R @ th - self._q)), cons)
            self._th = th
        return self._prob

    def solve(self, M: np.ndarray, what: str) -> np.ndarray:
        X, Y = M[:, :3], M[:, 3]
        d = np.sqrt(np.sum(X ** 2, axis=0))
        if not np.all(d > 0):
            raise IdentificationError(f"{what}: a regressor is identically zero")
        Q, R = np.linalg.qr(X / d)
        rd = np.abs(np.diag(R))
        if rd.min() < 1e-10 * rd.max():
            raise IdentificationError(f"{what}: regressors collinear (condition {rd.max() / max(rd.min(), 1e-300):.1e})")
        q = Q.T @ Y
        th = np.linalg.solve(R, q) / d
        if self.lo <= th[0] <= self.hi and self.sgn * th[1] >= 0:
            return th
        prob = self._problem()
        self._R.value, self._q.value = R, q
        # theta_scaled = d * theta: the bounds scale by d[0]; the sign bound is scale-free
        self._lo.value, self._hi.value, self._s.value = self.lo * d[0], self.hi * d[0], self.sgn
        for solver in _SOLVERS:
            try:
                prob.solve(solver=solver)
            except (cp.error.SolverError, cp.error.DCPError):
                continue
            if prob.status in ("optimal", "optimal_inaccurate") and self._th.value is not None:
                break
        else:
            raise IdentificationError(f"{what}: the bounded least squares failed ({prob.status})")
        self.n_cvxpy += 1
        ths = np.asarray(self._th.value, np.float64)
        return self._polish(R, q, ths, d) / d

    def _polish(self, R: np.ndarray, q: np.ndarray, ths: np.ndarray, d: np.ndarray) -> np.ndarray:
        """The solver's point with its active bounds made exact: the bounds it
        (nearly) touches are fixed and the rest solved in closed form; kept if
        feasible and no worse than the solver's point, else the solver's point clipped."""
        lo, hi = self.lo * d[0], self.hi * d[0]
        tol = 1e-6 * max(1.0, abs(hi))
        fixed = {}
        if abs(ths[0] - lo) <= tol:
            fixed[0] = lo
        elif abs(ths[0] - hi) <= tol:
            fixed[0] = hi
        if abs(ths[1]) <= 1e-6 * max(1.0, float(np.max(np.abs(ths)))):
            fixed[1] = 0.0
        clipped = ths.copy()
        clipped[0] = min(max(clipped[0], lo), hi)
        if self.sgn * clipped[1] < 0:
            clipped[1] = 0.0
        if not fixed:
            return clipped
        th = np.zeros(3)
        free = [i for i in range(3) if i not in fixed]
        for i, v in fixed.items():
            th[i] = v
        rhs = q - R[:, list(fixed)] @ th[list(fixed)]
        th[free] = np.linalg.lstsq(R[:, free], rhs, rcond=None)[0]
        feasible = lo <= th[0] <= hi and self.sgn * th[1] >= 0
        if feasible and np.sum((R @ th - q) ** 2) <= np.sum((R @ clipped - q) ** 2) * (1 + 1e-9) + 1e-300:
            return th
        return clipped


def _fit_delay(blocks: list[np.ndarray], ls: _BoundedLS, sm_iterations: int, what: str) -> np.ndarray:
    """(a, b, c_centred) for one delay: bounded LS, then Steiglitz-McBride refits."""
    M = np.concatenate(blocks)
    th = ls.solve(M, what)
    scale = np.maximum(np.abs(th), 1e-12)
    for _ in range(sm_iterations):
        a = float(th[0])
        F = np.concatenate([signal.lfilter([1.0], [1.0, -a], B, axis=0) for B in blocks])
        if not np.all(np.isfinite(F)):
            break
        new = ls.solve(F, what)
        done = np.max(np.abs(new - th) / scale) < SM_TOL
        th = new
        if done:
            break
    return th


def _as_records(recs, what: str) -> list[Record]:
    out = []
    for i, r in enumerate(recs):
        u, y = (np.asarray(v, np.float64) for v in r)
        if u.ndim != 1 or u.shape != y.shape:
            raise ValueError(f"{what}: record {i}: u and y must be 1-D of one length (got {u.shape}, {y.shape})")
        out.append((u, y))
    return out


def _within_std(records: Sequence[Record], which: int) -> tuple[float, float]:
    """(rms deviation from each record's own mean, rms level) over the finite samples."""
    dev, lev, n = 0.0, 0.0, 0
    for r in records:
        v = r[which][np.isfinite(r[which])]
        if v.size:
            dev += float(np.sum((v - v.mean()) ** 2))
            lev += float(np.sum(v ** 2))
            n += v.size
    return (math.sqrt(dev / n), math.sqrt(lev / n)) if n else (0.0, 0.0)


# ---------------------------------------------------------------------------
# the fit

def fit_first_order(train: Sequence[Record], dt_s: float, max_delay_steps: int, holdout: Sequence[Record] = (), *,
                    horizon_s: float = 1.0, beta_sign: float = 1.0, lam_max_per_s: float | None = None,
                    prefilter: Plant | None = None, name: str = "loop", nrmse_max: float | None = None,
                    sm_iterations: int = SM_ITERATIONS) -> FirstOrderFit:
    """Fit y' = -lam y + beta u(t - delay) + gamma to sampled records.

    train, holdout: lists of records (u, y), each two (n_i,) float arrays at
    dt_s (s), NaN where a sample is invalid; u is the raw input (the
    prefilter, a Plant, is applied to it first when given).  The delay is
    searched over 0..max_delay_steps samples (on top of the prefilter's
    delay); horizon_s (s): the window of the multi-step prediction figure;
    beta_sign: the known sign of beta (b = 0 allowed by the bound, rejected
    after); lam_max_per_s (1/s): an upper bound of lam (None: a >= 0 only).

    Raises IdentificationError (one-line message prefixed by name) when the
    input or output is not excited, too few valid samples remain, the bounds
    leave no usable model, or the held-out NRMSE (the training NRMSE when no
    holdout is given) exceeds nrmse_max.
    """
    if not (dt_s > 0 and math.isfinite(dt_s)):
        raise ValueError(f"{name}: dt_s must be > 0 (got {dt_s})")
    if int(max_delay_steps) != max_delay_steps or max_delay_steps < 0:
        raise ValueError(f"{name}: max_delay_steps must be an integer >= 0 (got {max_delay_steps})")
    if beta_sign == 0 or not math.isfinite(beta_sign):
        raise ValueError(f"{name}: beta_sign must be +1 or -1 (got {beta_sign})")
    if lam_max_per_s is not None and not lam_max_per_s >= 0:
        raise ValueError(f"{name}: lam_max_per_s must be >= 0 (got {lam_max_per_s})")
    h = _horizon_steps(horizon_s, dt_s)
    raw = _as_records(train, name)
    raw_ho = _as_records(holdout, name + " holdout")
    if not raw:
        raise IdentificationError(f"{name}: no training records")

    for label, recs in (("input", [(u,) for u, _ in raw]), ("output", [(y,) for _, y in raw])):
        std, rms = _within_std(recs, 0)
        if not std > 1e-6 * max(1.0, rms):
            raise IdentificationError(f"{name}: {label} not excited (std {std:.1g})")

    def prep(recs):
        return [(u if prefilter is None else _prefiltered(prefilter, u, dt_s), y) for u, y in recs]
    recs, recs_ho = prep(raw), prep(raw_ho)

    std_u, rms_u = _within_std(recs, 0)
    if not std_u > 1e-6 * max(1.0, rms_u):
        raise IdentificationError(f"{name}: prefiltered input not excited (std {std_u:.1g})")
    uu = np.concatenate([u[np.isfinite(u)] for u, _ in recs])
    yy = np.concatenate([y[np.isfinite(y)] for _, y in recs])
    ubar, ybar = float(uu.mean()), float(yy.mean())

    lo = 0.0 if lam_max_per_s is None else math.exp(-lam_max_per_s * dt_s)
    ls = _BoundedLS(lo, 1.0, float(np.sign(beta_sign)))
    best = None
    for n in range(int(max_delay_steps) + 1):
        blocks = _blocks(recs, n, ybar, ubar)
        rows = sum(B.shape[0] for B in blocks)
        if rows < MIN_ROWS:
            if n == 0:
                raise IdentificationError(f"{name}: too few valid samples ({rows} regression rows, {MIN_ROWS} needed)")
            break
        a, b, cc = _fit_delay(blocks, ls, sm_iterations, name)
        c = cc + ybar * (1.0 - a) - b * ubar
        if a <= 0.0:
            continue                              # no finite lam
        score, n_sc = _score(recs, a, b, c, n, h)
        if math.isfinite(score) and (best is None or score < best[0]):
            best = (score, n_sc, n, a, b, c)
    if best is None:
        raise IdentificationError(f"{name}: no delay gave a usable model (pole at a = 0: lag faster than dt {dt_s:g} s; pass lam_max_per_s)")
    score, n_sc, n, a, b, c = best
    if b == 0.0:
        raise IdentificationError(f"{name}: the input has no effect of the expected sign (beta = 0 at sign {beta_sign:+g})")
    lam, beta, gamma = _continuous(a, b, c, dt_s)

    nrmse_ho, n_ho = None, 0
    if recs_ho:
        nrmse_ho, n_ho = _score(recs_ho, a, b, c, n, h)
        if n_ho < 2 or not math.isfinite(nrmse_ho):
            raise IdentificationError(f"{name}: held-out records unusable ({n_ho} samples scored, NRMSE {nrmse_ho:.2g})")
    fit = FirstOrderFit(lam_per_s=lam, beta=beta, gamma=gamma, delay_steps=n, dt_s=float(dt_s),
                        nrmse_train=score, nrmse_holdout=nrmse_ho, n_train=n_sc, n_holdout=n_ho,
                        prefilter=prefilter, horizon_s=float(horizon_s))
    if nrmse_max is not None:
        fig, label = (nrmse_ho, "held-out") if nrmse_ho is not None else (score, "training")
        if fig > nrmse_max:
            raise IdentificationError(f"{name}: {label} NRMSE {fig:.2f} above the threshold {nrmse_max:g}")
    return fit
