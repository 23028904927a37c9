"""Kalman filter noise fitting by autocovariance least squares (ALS).

Odelson, Rajamani, Rawlings, "A new autocovariance least-squares method for
estimating noise covariances", Automatica 42 (2006); the structured form with
semidefinite constraints as in Rajamani & Rawlings, Automatica 45 (2009).

Model (discrete, at the measurement rate)::

    x_{k+1} = A x_k + B u_k + w_k,   w_k ~ N(0, Q),   Q = sum_i q_i Q_i
    z_k     = C x_k + v_k,           v_k ~ N(0, R),   R = sum_j r_j R_j

A stable fixed-gain filter, in the filter/predictor form the flight software
uses (update with gain L, then predict)::

    e_k         = z_k - C xhat_{k|k-1}                    (innovation)
    xhat_{k|k}  = xhat_{k|k-1} + L e_k
    xhat_{k+1|k} = A xhat_{k|k} + B u_k

has the prediction error eps_k = x_k - xhat_{k|k-1} obeying
eps_{k+1} = Abar eps_k + w_k - A L v_k with Abar = A (I - L C), so in steady
state, with P = Abar P Abar' + Q + A L R L' A' (a Lyapunov equation),

    C_0 = E[e_k e_k']     = C P C' + R
    C_j = E[e_{k+j} e_k'] = C Abar^j P C' - C Abar^(j-1) A L R,   j >= 1.

Every C_j is linear in (q, r); stacking C_0 .. C_{N-1} (the first block column
of the paper's autocovariance matrix) against their sample values pooled over
the records gives a least-squares problem in the weights, solved with cvxpy
subject to sum q_i Q_i >= 0 and sum r_j R_j >= 0 (PSD).  ALS is consistent for
any stable L; refitting with the Kalman gain of the first fit lowers the
variance.  Pure numerics: numpy, scipy and cvxpy only.

Units: the altitude fit works in m and s (accel_psd m^2/s^3, r_m m); the flow
fit in px/frame at the camera frame rate (q_px, r_px as standard deviations).
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import scipy.linalg

_MIN_SAMPLES_PER_LAG = 20      # usable samples needed per autocovariance lag
_MIN_SAMPLES = 500             # and at least this many in all
_RANK_RTOL = 1e-9              # relative singular value below which a direction is unidentifiable


class AlsError(Exception):
    """ALS could not produce a fit: too few samples, an unstable filter, a
    degenerate regression or a solver failure.  The message is one line and
    carries the offending figure."""


@dataclasses.dataclass(frozen=True)
class AlsResult:
    """A fitted set of noise parameters in the gains file's units.

    names / values: e.g. ('accel_psd', 'r_m') in m^2/s^3 and m (r_m a std);
        ('q_px', 'r_px') in px/frame (both stds).
    n_samples: innovations used (after burn-in), all segments together.
    n_segments: segments used (a segment too short after burn-in is skipped).
    n_lags: autocovariance lags N (C_0 .. C_{N-1}).
    residual: ||A_als theta - b|| / ||b|| of the final fit (dimensionless).
    status: the solver's status of the final fit ('optimal', ...).
    note: the structure fitted and the identifiability ranks.
    per_axis: flow only, ((q_px, r_px) of axis u, (q_px, r_px) of axis v)
        fitted separately; () otherwise.
    """
    names: tuple[str, ...]
    values: tuple[float, ...]
    n_samples: int
    n_segments: int
    n_lags: int
    residual: float
    status: str
    note: str
    per_axis: tuple[tuple[float, ...], ...] = ()

    def as_dict(self) -> dict:
        d = {
            "values": {n: float(v) for n, v in zip(self.names, self.values)},
            "n_samples": int(self.n_samples), "n_segments": int(self.n_segments),
            "n_lags": int(self.n_lags), "residual": float(self.residual),
            "status": self.status, "note": self.note,
        }
        if self.per_axis:
            d["per_axis"] = [{n: float(v) for n, v in zip(self.names, ax)} for ax in self.per_axis]
        return d

    def __getitem__(self, name: str) -> float:
        return self.values[self.names.index(name)]


# --------------------------------------------------------------------------- helpers

def _as_2d(z) -> np.ndarray:
    z = np.asarray(z, np.float64)
    if z.ndim == 1:
        z = z[:, None]
    if z.ndim != 2:
        raise AlsError(f"a segment must be (n,) or (n, p), got shape {z.shape}")
    return z


def kalman_gain(A, C, Q, R) -> np.ndarray:
    """Steady-state Kalman filter gain L (n, p) for the update
    xhat_{k|k} = xhat_{k|k-1} + L (z_k - C xhat_{k|k-1}), from the predicted
    covariance P of the discrete Riccati equation:  L = P C' (C P C' + R)^-1."""
    A = np.atleast_2d(np.asarray(A, np.float64))
    C = np.atleast_2d(np.asarray(C, np.float64))
    Q = np.atleast_2d(np.asarray(Q, np.float64))
    R = np.atleast_2d(np.asarray(R, np.float64))
    try:
        P = scipy.linalg.solve_discrete_are(A.T, C.T, Q, R)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise AlsError(f"no steady-state Kalman gain for Q = {np.round(Q, 12).tolist()}, R = {np.round(R, 12).tolist()} ({exc})") from None
    return P @ C.T @ np.linalg.inv(C @ P @ C.T + R)


def innovations(z, A, C, L, u=None, B=None) -> np.ndarray:
    """Innovations e_k = z_k - C xhat_{k|k-1} (n, p) of the fixed-gain filter
    over one contiguous record z (n, p).  u (n, m) is the known input over the
    interval k -> k+1, entering as B u_k with B (n_x, m).  The initial state is the least-squares
    fit to the first few samples (observability matrix), so only the filter's
    transient Abar^k of that small error remains for the burn-in to cut."""
    z = _as_2d(z)
    A = np.atleast_2d(A)
    C = np.atleast_2d(C)
    L = np.asarray(L, np.float64).reshape(A.shape[0], C.shape[0])
    n_x = A.shape[0]
    if u is not None:
        u = _as_2d(u)
        B = np.asarray(B, np.float64).reshape(n_x, u.shape[1])
        if u.shape[0] != z.shape[0]:
            raise AlsError(f"input segment has {u.shape[0]} samples, measurements {z.shape[0]}")
    m = min(z.shape[0], max(2 * n_x, 4))
    # z_i = C A^i x0 + C sum_{l<i} A^{i-1-l} B u_l  (i < m)
    rows, rhs = [], []
    Ai = np.eye(n_x)
    forced = np.zeros(n_x)
    for i in range(m):
        rows.append(C @ Ai)
        rhs.append(z[i] - C @ forced)
        if u is not None:
            forced = A @ forced + B @ u[i]
        Ai = A @ Ai
    x = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)[0]
    e = np.empty_like(z)
    for k in range(z.shape[0]):
        ek = z[k] - C @ x
        e[k] = ek
        x = A @ (x + L @ ek)
        if u is not None:
            x = x + B @ u[k]
    return e


def sample_autocov(e_segments: list[np.ndarray], n_lags: int) -> np.ndarray:
    """Pooled sample autocovariances (n_lags, p, p): C_j = sum e_{k+j} e_k' /
    sum (n_s - j) over all segments, j = 0 .. n_lags-1."""
    p = e_segments[0].shape[1]
    acc = np.zeros((n_lags, p, p))
    cnt = np.zeros(n_lags)
    for e in e_segments:
        n = e.shape[0]
        for j in range(min(n_lags, n)):
            acc[j] += e[j:].T @ e[:n - j]
            cnt[j] += n - j
    return acc / cnt[:, None, None]


def _model_autocov(A, C, L, Qm, Rm, n_lags) -> np.ndarray:
    """Theoretical innovation autocovariances (n_lags, p, p) for given Q, R."""
    Abar = A @ (np.eye(A.shape[0]) - L @ C)
    AL = A @ L
    P = scipy.linalg.solve_discrete_lyapunov(Abar, Qm + AL @ Rm @ AL.T)
    out = np.empty((n_lags, C.shape[0], C.shape[0]))
    out[0] = C @ P @ C.T + Rm
    Aj1 = np.eye(A.shape[0])          # Abar^(j-1)
    for j in range(1, n_lags):
        out[j] = C @ Aj1 @ (Abar @ P @ C.T - AL @ Rm)
        Aj1 = Abar @ Aj1
    return out


def als_matrix(A, C, L, Q_basis, R_basis, n_lags) -> np.ndarray:
    """The ALS regression matrix (n_lags * p * p, len(Q_basis) + len(R_basis)):
    column i is vec of the stacked C_0 .. C_{N-1} that basis matrix i alone
    (unit weight) produces."""
    A = np.atleast_2d(np.asarray(A, np.float64))
    C = np.atleast_2d(np.asarray(C, np.float64))
    L = np.asarray(L, np.float64).reshape(A.shape[0], C.shape[0])
    n, p = A.shape[0], C.shape[0]
    cols = []
    for Qi in Q_basis:
        cols.append(_model_autocov(A, C, L, np.atleast_2d(Qi), np.zeros((p, p)), n_lags).ravel())
    for Rj in R_basis:
        cols.append(_model_autocov(A, C, L, np.zeros((n, n)), np.atleast_2d(Rj), n_lags).ravel())
    return np.column_stack(cols)


def identifiability(A, C, L, Q_basis, R_basis, n_lags=15) -> dict:
    """Rank and conditioning of the ALS regression matrix (columns scaled to
    unit norm): {'rank', 'n_params', 'singular_values' (relative to the
    largest), 'cond'}.  rank < n_params: some combination of the weights
    leaves every innovation autocovariance unchanged (not identifiable)."""
    M = als_matrix(A, C, L, Q_basis, R_basis, n_lags)
    nrm = np.linalg.norm(M, axis=0)
    nrm[nrm == 0] = 1.0
    s = np.linalg.svd(M / nrm, compute_uv=False)
    rel = s / s[0] if s[0] > 0 else s
    rank = int(np.sum(rel > _RANK_RTOL))
    cond = float(s[0] / s[-1]) if s[-1] > 0 else math.inf
    return {"rank": rank, "n_params": M.shape[1], "singular_values": tuple(float(x) for x in rel), "cond": cond}


def default_burn_in(A, C, L, n_lags, tol=1e-4) -> int:
    """Samples for the filter transient to fall by tol: ceil(log tol / log rho),
    rho the spectral radius of A (I - L C); at least n_lags."""
    A = np.atleast_2d(A)
    C = np.atleast_2d(C)
    L = np.asarray(L, np.float64).reshape(A.shape[0], C.shape[0])
    rho = float(np.max(np.abs(np.linalg.eigvals(A @ (np.eye(A.shape[0]) - L @ C)))))
    if rho >= 1.0:
        raise AlsError(f"filter not stable: spectral radius of A(I - LC) = {rho:.6g} >= 1")
    if rho <= 1e-12:
        return int(n_lags)
    return int(max(n_lags, math.ceil(math.log(tol) / math.log(rho))))


# --------------------------------------------------------------------------- ALS

def als(segments: list[np.ndarray], A, C, Q_basis: list[np.ndarray], R_basis: list[np.ndarray], L,
        n_lags: int = 15, inputs: list[np.ndarray] | None = None, B=None, burn_in: int | None = None):
    """Structured autocovariance least squares.

    segments: list of contiguous measurement records, each (n_s,) or (n_s, p).
    A (n, n), C (p, n): the model at the measurement rate.  Q_basis: list of
    symmetric (n, n); R_basis: list of symmetric (p, p); the fit is
    Q = sum q_i Q_basis[i], R = sum r_j R_basis[j] with Q, R >= 0 (PSD).
    L (n, p): the gain of the stable fixed-gain filter that makes the
    innovations (see the module docstring).  inputs: optional list of (n_s, m)
    known inputs (over k -> k+1) matching segments, with B (n, m).
    burn_in: samples dropped at each segment's start (default: the filter's
    settling time from default_burn_in).

    Returns (q_weights (len(Q_basis),), r_weights (len(R_basis),), info) where
    info has 'residual' (||A_als theta - b|| / ||b||), 'status', 'n_samples',
    'n_segments', 'n_lags', 'burn_in', 'rank', 'n_params', 'singular_values',
    'cond', 'rho' (spectral radius of A(I - LC)).
    Raises AlsError on too few samples, an unstable filter, a rank-deficient
    regression or a solver failure."""
    import cvxpy as cp

    A = np.atleast_2d(np.asarray(A, np.float64))
    C = np.atleast_2d(np.asarray(C, np.float64))
    n, p = A.shape[0], C.shape[0]
    if A.shape != (n, n) or C.shape[1] != n:
        raise AlsError(f"shapes: A {A.shape}, C {C.shape}")
    L = np.asarray(L, np.float64).reshape(n, p)
    n_lags = int(n_lags)
    if n_lags < 2:
        raise AlsError(f"n_lags must be >= 2 (got {n_lags})")
    Q_basis = [np.atleast_2d(np.asarray(q, np.float64)) for q in Q_basis]
    R_basis = [np.atleast_2d(np.asarray(r, np.float64)) for r in R_basis]
    if not Q_basis and not R_basis:
        raise AlsError("no unknowns: Q_basis and R_basis are both empty")
    if inputs is not None and B is None:
        raise AlsError("inputs given without B")
    if inputs is not None and len(inputs) != len(segments):
        raise AlsError(f"{len(inputs)} input segments for {len(segments)} measurement segments")
    rho = float(np.max(np.abs(np.linalg.eigvals(A @ (np.eye(n) - L @ C)))))
    if not rho < 1.0:
        raise AlsError(f"filter not stable: spectral radius of A(I - LC) = {rho:.6g} >= 1")
    if burn_in is None:
        burn_in = default_burn_in(A, C, L, n_lags)
    burn_in = int(burn_in)

    e_used = []
    for i, z in enumerate(segments):
        z = _as_2d(z)
        if z.shape[1] != p:
            raise AlsError(f"segment {i} has {z.shape[1]} outputs, C has {p}")
        if z.shape[0] < burn_in + n_lags + 1:
            continue
        if not np.all(np.isfinite(z)):
            raise AlsError(f"segment {i} has {int(np.sum(~np.isfinite(z)))} non-finite samples (split it)")
        u = None if inputs is None else inputs[i]
        e = innovations(z, A, C, L, u, B)[burn_in:]
        e_used.append(e)
    n_samples = int(sum(e.shape[0] for e in e_used))
    need = max(_MIN_SAMPLES, _MIN_SAMPLES_PER_LAG * n_lags)
    if n_samples < need:
        raise AlsError(f"too few samples: {n_samples} usable after a burn-in of {burn_in} per segment "
                       f"(need >= {need}; {len(segments)} segments given)")

    b = sample_autocov(e_used, n_lags).ravel()
    M = als_matrix(A, C, L, Q_basis, R_basis, n_lags)
    nrm = np.linalg.norm(M, axis=0)
    if np.any(nrm == 0):
        raise AlsError(f"basis matrix {int(np.argmin(nrm))} has no effect on the innovations")
    Ms = M / nrm
    sv = np.linalg.svd(Ms, compute_uv=False)
    rel = sv / sv[0]
    rank = int(np.sum(rel > _RANK_RTOL))
    n_par = M.shape[1]
    if rank < n_par:
        raise AlsError(f"weights not identifiable: ALS matrix rank {rank} of {n_par} "
                       f"(smallest relative singular value {rel[-1]:.2e})")
    bs = np.linalg.norm(b)
    if not bs > 0:
        raise AlsError("sample autocovariances are all zero (constant records?)")

    theta = cp.Variable(n_par)
    # weights of the unscaled problem: w = theta * bs / nrm
    w = cp.multiply(theta, bs / nrm)
    nq = len(Q_basis)
    cons = []
    for basis, ws in ((Q_basis, w[:nq]), (R_basis, w[nq:])):
        if not basis:
            continue
        dim = basis[0].shape[0]
        if dim == 1:
            cons.append(sum(ws[i] * float(basis[i][0, 0]) for i in range(len(basis))) >= 0)
        else:
            S = sum(ws[i] * basis[i] for i in range(len(basis)))
            cons.append(0.5 * (S + S.T) >> 0)
    prob = cp.Problem(cp.Minimize(cp.sum_squares(Ms @ theta - b / bs)), cons)
    try:
        prob.solve(solver=cp.CLARABEL)
    except cp.error.SolverError as exc:
        raise AlsError(f"solver failure: {exc}") from None
    if prob.status not in ("optimal", "optimal_inaccurate") or theta.value is None:
        raise AlsError(f"solver failure: status {prob.status}")
    wv = np.asarray(theta.value) * bs / nrm
    residual = float(np.linalg.norm(M @ wv - b) / bs)
    info = {"residual": residual, "status": str(prob.status), "n_samples": n_samples,
            "n_segments": len(e_used), "n_lags": n_lags, "burn_in": burn_in, "rank": rank,
            "n_params": n_par, "singular_values": tuple(float(x) for x in rel),
            "cond": float(sv[0] / sv[-1]), "rho": rho}
    return wv[:nq], wv[nq:], info


def _refit(segments, A, C, Q_basis, R_basis, q0, r0, n_lags, inputs, B, n_iter, step=10.0, rtol=0.01):
    """ALS with the Kalman gain of the guess (q0, r0: weight vectors > 0),
    then up to n_iter refits, each with the Kalman gain of the previous fit.
    The guess moves by at most a factor ``step`` per weight and pass (a
    trust region in log space): a far-off gain gives a poor first fit (a fast
    filter hides the process noise, a slow one the measurement noise), and
    jumping straight to it can make the refits oscillate between the two.
    A gain whose filter settles more slowly than a quarter of the median
    segment (the burn-in would eat the records) is sped up by raising the Q
    weights x10 at a time: ALS holds for any stable gain.
    Stops once no weight moves by more than rtol.
    Returns (q, r, info, L_last, passes, converged, sped_up)."""
    g = np.concatenate([np.asarray(q0, np.float64), np.asarray(r0, np.float64)])
    nq = len(Q_basis)
    lens = [np.asarray(z).shape[0] for z in segments]
    max_burn = max(int(n_lags), int(0.25 * np.median(lens))) if lens else int(n_lags)
    w = info = L = None
    converged = sped = False
    passes = 0
    for _ in range(1 + n_iter):
        gq = g[:nq].copy()
        for _k in range(12):
            Qg = sum(gi * Qi for gi, Qi in zip(gq, Q_basis))
            Rg = sum(gi * Ri for gi, Ri in zip(g[nq:], R_basis))
            L = kalman_gain(A, C, Qg, Rg)
            if not nq or default_burn_in(A, C, L, n_lags) <= max_burn:
                break
            gq *= 10.0
            sped = True
        q, r, info = als(segments, A, C, Q_basis, R_basis, L, n_lags=n_lags, inputs=inputs, B=B)
        passes += 1
        w = np.concatenate([q, r])
        if passes > 1 and np.all(np.abs(w - g) <= rtol * g):
            converged = True
            break
        g = np.clip(w, g / step, g * step)
    return w[:nq], w[nq:], info, L, passes, converged, sped


def _passes_note(passes, converged, sped, info) -> str:
    state = "converged" if converged else "NOT converged (weights still moving by > 1 %)"
    out = (f"; {passes} ALS passes, {state}; last filter rho {info['rho']:.4f}, "
           f"burn-in {info['burn_in']} samples per segment")
    if sped:
        out += "; a gain was sped up (Q raised) to settle within a quarter of the median segment"
    return out


def altitude_model(period_s: float):
    """(A, C, B, Q_shape) of the sonar altitude filter between sonar samples:
    x = [h m, h_dot m/s], A = [[1, T], [0, 1]], C = [1, 0], B = [T^2/2, T]
    (measured vertical acceleration, m/s^2), Q = accel_psd * Q_shape with
    Q_shape = [[T^3/3, T^2/2], [T^2/2, T]] (white acceleration, s^3 .. s)."""
    T = float(period_s)
    A = np.array([[1.0, T], [0.0, 1.0]])
    C = np.array([[1.0, 0.0]])
    B = np.array([[0.5 * T * T], [T]])
    Qs = np.array([[T ** 3 / 3, T ** 2 / 2], [T ** 2 / 2, T]])
    return A, C, B, Qs


def fit_altitude_kf(segments: list[np.ndarray], period_s: float, accel_psd0: float, r_m0: float,
                    n_lags: int = 15, accel_segments: list[np.ndarray] | None = None,
                    n_iter: int = 8) -> AlsResult:
    """Fit accel_psd (m^2/s^3) and r_m (m, std) of the sonar altitude filter.

    segments: list of (n_s,) measured heights z (m) at the sonar rate, each
    contiguous (split at dropouts and spikes first: split_segments).
    period_s: sonar sample period T (s), e.g. 0.02 at 50 Hz.
    accel_psd0, r_m0: the initial guess, whose steady-state Kalman gain runs
    the first ALS pass; up to n_iter refits follow, each with the Kalman gain
    of the last fit moved at most x10 per pass, until the fit moves < 1 %.
    accel_segments: optional list of (n_s,) vertical accelerations (m/s^2,
    world up, gravity removed; mean over k -> k+1) when the filter is driven
    by the accelerometer (accel_input = 1); accel_psd then is the PSD of what
    the accelerometer misses.
    The full 2x2 Q is not identifiable from the scalar height (the innovation
    autocovariances see Q11 and Q12 only through Q11 - T Q12), so the white-
    acceleration shape is fitted; the note gives both ALS ranks."""
    if not (period_s > 0 and np.isfinite(period_s)):
        raise AlsError(f"period_s must be > 0 (got {period_s})")
    if not (accel_psd0 > 0 and r_m0 > 0):
        raise AlsError(f"initial guesses must be > 0 (accel_psd0 {accel_psd0}, r_m0 {r_m0})")
    A, C, B, Qs = altitude_model(period_s)
    segs = [np.asarray(s, np.float64).reshape(-1) for s in segments]
    inputs = None
    if accel_segments is not None:
        inputs = [np.asarray(a, np.float64).reshape(-1) for a in accel_segments]
    Rb = [np.eye(1)]
    q, r, info, L, passes, conv, sped = _refit(segs, A, C, [Qs], Rb, [accel_psd0], [r_m0 ** 2], n_lags,
                                         inputs, B if inputs is not None else None, n_iter)
    full_Q = [np.array([[1.0, 0.0], [0.0, 0.0]]), np.array([[0.0, 1.0], [1.0, 0.0]]),
              np.array([[0.0, 0.0], [0.0, 1.0]])]
    idf = identifiability(A, C, L, full_Q, Rb, n_lags)
    sv_full = ", ".join(f"{x:.1e}" for x in idf["singular_values"])
    note = (f"structured Q = accel_psd * [[T^3/3, T^2/2], [T^2/2, T]], T = {period_s:g} s, R = r_m^2: "
            f"ALS rank {info['rank']} of {info['n_params']} (cond {info['cond']:.3g}); full 2x2 Q + R: "
            f"rank {idf['rank']} of {idf['n_params']} (relative singular values {sv_full}), not identifiable"
            if idf["rank"] < idf["n_params"] else
            f"structured Q (white acceleration), rank {info['rank']} of {info['n_params']}; full 2x2 Q + R: "
            f"rank {idf['rank']} of {idf['n_params']} (cond {idf['cond']:.3g})")
    note += _passes_note(passes, conv, sped, info)
    if inputs is not None:
        note += "; driven by the measured acceleration"
    accel_psd, r2 = float(q[0]), float(r[0])
    if accel_psd <= 1e-12 * accel_psd0 or r2 <= 1e-12 * r_m0 ** 2:
        note += "; a weight is at its bound 0 (records too short or too quiet to resolve it)"
    return AlsResult(names=("accel_psd", "r_m"), values=(accel_psd, math.sqrt(max(r2, 0.0))),
                     n_samples=info["n_samples"], n_segments=info["n_segments"], n_lags=n_lags,
                     residual=info["residual"], status=info["status"], note=note)


def fit_flow_kf(segments: list[np.ndarray], q_px0: float, r_px0: float, n_lags: int = 15,
                n_iter: int = 8) -> AlsResult:
    """Fit q_px and r_px (px/frame, stds) of the flow filter x_{k+1} = x_k + w,
    z_k = x_k + v (per image axis, at the camera frame rate).

    segments: list of (n_s,) or (n_s, 2) flow records, px/frame, contiguous.
    q_px0, r_px0: the initial guess (stds) for the first pass's gain; up to
    n_iter refits follow as in fit_altitude_kf.
    The values are the pooled fit (both axes share q, r: each axis is a record
    of the same scalar model); per_axis holds each axis fitted on its own
    (for (n_s, 2) input; an axis that cannot be fitted alone is NaN)."""
    if not (q_px0 > 0 and r_px0 > 0):
        raise AlsError(f"initial guesses must be > 0 (q_px0 {q_px0}, r_px0 {r_px0})")
    arrs = [_as_2d(s) for s in segments]
    n_ax = {a.shape[1] for a in arrs}
    if len(n_ax) != 1:
        raise AlsError(f"segments disagree on the number of axes: {sorted(n_ax)}")
    n_ax = n_ax.pop()
    A, C = np.eye(1), np.eye(1)
    Qb, Rb = [np.eye(1)], [np.eye(1)]
    fit = lambda segs: _refit(segs, A, C, Qb, Rb, [q_px0 ** 2], [r_px0 ** 2], n_lags, None, None, n_iter)
    pooled = [a[:, i] for a in arrs for i in range(n_ax)]
    q, r, info, _, passes, conv, sped = fit(pooled)
    per_axis = ()
    if n_ax > 1:
        rows = []
        for i in range(n_ax):
            try:
                qa, ra, *_ = fit([a[:, i] for a in arrs])
                rows.append((math.sqrt(max(qa[0], 0.0)), math.sqrt(max(ra[0], 0.0))))
            except AlsError:
                rows.append((math.nan, math.nan))
        per_axis = tuple(rows)
    note = (f"scalar random walk per axis (A = C = 1), Q = q_px^2, R = r_px^2: ALS rank {info['rank']} of "
            f"{info['n_params']} (cond {info['cond']:.3g}); {n_ax} axis/axes pooled as independent records"
            + _passes_note(passes, conv, sped, info))
    if per_axis:
        note += "; per axis (q_px, r_px): " + ", ".join(f"({a:.4g}, {b:.4g})" for a, b in per_axis)
    return AlsResult(names=("q_px", "r_px"),
                     values=(math.sqrt(max(float(q[0]), 0.0)), math.sqrt(max(float(r[0]), 0.0))),
                     n_samples=info["n_samples"], n_segments=info["n_segments"], n_lags=n_lags,
                     residual=info["residual"], status=info["status"], note=note, per_axis=per_axis)


# --------------------------------------------------------------------------- record preparation

def split_segments(z, valid=None, min_len: int = 200, spike_sigma: float | None = None,
                   return_slices: bool = False):
    """Cut a record at invalid samples (dropouts) and, optionally, at spikes.

    z: (n,) or (n, p) samples; valid: (n,) bool (None: all finite samples).
    spike_sigma: also drop samples whose deviation from the midpoint of their
    two neighbours, z_k - (z_{k-1} + z_{k+1}) / 2, exceeds spike_sigma times
    its robust std (1.4826 MAD) (the neighbours of a large spike go too);
    sonar spikes (multipath, a passing object) break the Gaussian model ALS
    fits, so the record is cut there rather than bridged.  At 5, a Gaussian
    record is cut by chance about once per 2e6 samples.
    min_len: shorter pieces are dropped (ALS discards each segment's first
    burn-in samples anyway).  Returns the list of pieces of z, or, with
    return_slices, the list of slice objects (to cut inputs such as the
    acceleration record the same way)."""
    z = np.asarray(z, np.float64)
    n = z.shape[0]
    ok = np.ones(n, bool) if valid is None else np.asarray(valid, bool).reshape(n).copy()
    ok &= np.all(np.isfinite(z.reshape(n, -1)), axis=1)
    if spike_sigma is not None and n >= 3:
        zz = z.reshape(n, -1)
        bad = np.zeros(n, bool)
        for c in range(zz.shape[1]):
            x = np.where(ok, zz[:, c], np.nan)
            # deviation from the neighbours' midpoint: blind to a linear trend,
            # a spike of size s shows s there (and -s/2 beside it)
            res = np.full(n, np.nan)
            res[1:-1] = x[1:-1] - 0.5 * (x[:-2] + x[2:])
            fin = np.isfinite(res)
            if np.count_nonzero(fin) < 3:
                continue
            rv = res[fin]
            med = np.median(rv)
            scale = 1.4826 * np.median(np.abs(rv - med))
            if not scale > 0:
                continue
            bad |= fin & (np.abs(res - med) > spike_sigma * scale)
        ok &= ~bad
    edges = np.diff(np.concatenate([[0], ok.astype(np.int8), [0]]))
    starts, stops = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    sl = [slice(int(a), int(b)) for a, b in zip(starts, stops) if b - a >= min_len]
    return sl if return_slices else [z[s] for s in sl]
