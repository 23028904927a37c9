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

Missing samples (a NaN row: a sonar dropout, a rejected spike, a gated flow
frame) are not cut out: the filter predicts through them (L_k = 0 there), so
Abar_k = A (I - L_k C) and the prediction error covariance
P_{k+1} = Abar_k P_k Abar_k' + Q + A L_k R L_k' A' vary along the record, and
for a pair of samples k, k+j that are both present

    E[e_k e_k']     = C P_k C' + R
    E[e_{k+j} e_k'] = C Abar_{k+j-1} ... Abar_{k+1} (Abar_k P_k C' - A L_k R),

still linear in (q, r).  The regression then matches the sample autocovariance
at lag j, averaged over the pairs present, against this expectation averaged
over the same pairs (P_0: the stationary P of the filter without gaps).  With
no sample missing it is the stationary form above.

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
    n_samples: innovations used (samples present after burn-in), all records together.
    n_segments: records used (one too short after burn-in is skipped).
    n_missing: missing samples after the burn-in, that the filter predicted through.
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
    n_missing: int = 0
    per_axis: tuple[tuple[float, ...], ...] = ()

    def as_dict(self) -> dict:
        d = {
            "values": {n: float(v) for n, v in zip(self.names, self.values)},
            "n_samples": int(self.n_samples), "n_segments": int(self.n_segments),
            "n_missing": int(self.n_missing),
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
    over one record z (n, p).  A row with a NaN is a missing sample: the filter
    predicts through it and its innovation is NaN.  u (n, m) is the known input
    over the interval k -> k+1, entering as B u_k with B (n_x, m).  The initial
    state is the least-squares fit to the first few samples present
    (observability matrix), so only the filter's transient of that small error
    remains for the burn-in to cut."""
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
    present = np.all(np.isfinite(z), axis=1)
    m = min(int(present.sum()), max(2 * n_x, 4))
    # z_i = C A^i x0 + C sum_{l<i} A^{i-1-l} B u_l  (the first m samples present)
    rows, rhs = [], []
    Ai = np.eye(n_x)
    forced = np.zeros(n_x)
    for i in range(z.shape[0]):
        if len(rows) == m:
            break
        if present[i]:
            rows.append(C @ Ai)
            rhs.append(z[i] - C @ forced)
        if u is not None:
            forced = A @ forced + B @ u[i]
        Ai = A @ Ai
    x = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)[0]
    e = np.full_like(z, np.nan)
    for k in range(z.shape[0]):
        if present[k]:
            ek = z[k] - C @ x
            e[k] = ek
            x = A @ (x + L @ ek)
        else:
            x = A @ x
        if u is not None:
            x = x + B @ u[k]
    return e


def sample_autocov(e_segments: list[np.ndarray], n_lags: int) -> np.ndarray:
    """Pooled sample autocovariances (n_lags, p, p): C_j = sum e_{k+j} e_k' /
    (number of such pairs) over all segments, j = 0 .. n_lags-1, over the pairs
    whose two samples are present (a NaN row is missing)."""
    acc, cnt = _pair_sums(e_segments, n_lags)
    return acc / cnt[:, None, None]


def _pair_sums(e_segments, n_lags):
    """(sum over present pairs of e_{k+j} e_k' (n_lags, p, p), pair counts (n_lags,))."""
    p = e_segments[0].shape[1]
    acc = np.zeros((n_lags, p, p))
    cnt = np.zeros(n_lags)
    for e in e_segments:
        n = e.shape[0]
        ok = np.all(np.isfinite(e), axis=1)
        ez = np.where(ok[:, None], e, 0.0)
        for j in range(min(n_lags, n)):
            acc[j] += ez[j:].T @ ez[:n - j]
            cnt[j] += np.count_nonzero(ok[j:] & ok[:n - j])
    return acc, cnt


def _propagate_P(A, C, L, Qm, Rm, ok: np.ndarray) -> np.ndarray:
    """Prediction-error covariances P_k (N, m, n, n) of the fixed-gain filter
    along one record whose samples are present where ok (N,) (module
    docstring), for m noise pairs at once (Qm (m, n, n), Rm (m, p, p));
    P_0 the stationary P of the filter without gaps."""
    n = A.shape[0]
    Ab_on, AL = A @ (np.eye(n) - L @ C), A @ L
    S_on = Qm + AL @ Rm @ AL.T
    Pk = np.stack([scipy.linalg.solve_discrete_lyapunov(Ab_on, S) for S in S_on])
    P = np.empty((ok.shape[0],) + Pk.shape)
    for k in range(ok.shape[0]):
        P[k] = Pk
        Pk = (Ab_on @ Pk @ Ab_on.T + S_on) if ok[k] else (A @ Pk @ A.T + Qm)
    return P


def innovation_whitener(A, C, L, Qm, Rm, ok: np.ndarray) -> np.ndarray:
    """W_k (N, p, p) with W_k S_k W_k' = I, S_k = C P_k C' + R the innovation
    covariance that (Qm (n, n), Rm (p, p)) predict along a record with gaps
    (ok (N,) bool): the innovation just after a long gap has a far larger
    variance than the rest, and unweighted it dominates the lag sums."""
    P = _propagate_P(A, C, L, Qm[None], Rm[None], ok)[:, 0]
    S = np.einsum("in,knm,jm->kij", C, P, C) + Rm
    return np.linalg.inv(np.linalg.cholesky(S))


def _model_pair_sums(A, C, L, Qm, Rm, present: list[np.ndarray], burn_in: int, n_lags: int,
                     whiteners: list[np.ndarray] | None = None) -> np.ndarray:
    """The time-varying model's E[(W e)_{k+j} (W e)_k'] (module docstring; W_k
    the record's whiteners, identity when None) summed over the pairs present,
    (m, n_lags, p, p) for m noise pairs (Qm (m, n, n), Rm (m, p, p)), over
    records whose rows present (n_s,) bool say which samples are there; each
    record's first burn_in samples only propagate P_k."""
    n, p, m = A.shape[0], C.shape[0], Qm.shape[0]
    Ab_on = A @ (np.eye(n) - L @ C)
    ALR = (A @ L) @ Rm                                                  # (m, n, p)
    out = np.zeros((m, n_lags, p, p))
    for r, ok in enumerate(present):
        N = ok.shape[0]
        P = _propagate_P(A, C, L, Qm, Rm, ok)                           # (N, m, n, n)
        W = np.broadcast_to(np.eye(p), (N, p, p)) if whiteners is None else whiteners[r]
        Ab = np.where(ok[:, None, None], Ab_on, A)                      # (N, n, n) Abar_k
        use = ok.copy()
        use[:burn_in] = False
        S0 = np.einsum("in,kmnl,jl->kmij", C, P[use], C) + Rm
        out[:, 0] += np.einsum("kab,kmbc,kdc->mad", W[use], S0, W[use])
        # H_1[k] = Abar_k P_k C' - A L_k R, then H_j[k] = Abar_{k+j-1} H_{j-1}[k]
        H = np.einsum("kab,kmbc,pc->kmap", Ab, P, C) - np.where(ok[:, None, None, None], ALR, 0.0)
        for j in range(1, min(n_lags, N)):
            H = H[:N - 1] if j == 1 else np.einsum("kab,kmbp->kmap", Ab[j - 1:N - 1], H[:N - j])
            pair = use[:N - j] & ok[j:]
            CH = np.einsum("in,kmnp->kmip", C, H[pair])
            out[:, j] += np.einsum("kab,kmbc,kdc->mad", W[j:][pair], CH, W[:N - j][pair])
    return out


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


def als_matrix_missing(A, C, L, Q_basis, R_basis, n_lags, present, burn_in, counts, whiteners=None) -> np.ndarray:
    """:func:`als_matrix` for records with missing samples: column i is vec of
    the stacked lag averages, over the pairs present, of the time-varying
    model's E[(W e)_{k+j} (W e)_k'] (module docstring) that basis matrix i
    alone makes.  present: list of (n_s,) bool per record; counts: the pairs
    per lag (as :func:`_pair_sums` counts them); whiteners: per record
    (n_s, p, p) W_k (:func:`innovation_whitener`), or None."""
    A = np.atleast_2d(np.asarray(A, np.float64))
    C = np.atleast_2d(np.asarray(C, np.float64))
    L = np.asarray(L, np.float64).reshape(A.shape[0], C.shape[0])
    n, p = A.shape[0], C.shape[0]
    Qm = np.stack([np.atleast_2d(Qi) for Qi in Q_basis] + [np.zeros((n, n))] * len(R_basis))
    Rm = np.stack([np.zeros((p, p))] * len(Q_basis) + [np.atleast_2d(Rj) for Rj in R_basis])
    sm = _model_pair_sums(A, C, L, Qm, Rm, present, burn_in, n_lags, whiteners)
    return np.column_stack([(x / counts[:, None, None]).ravel() for x in sm])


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
        n_lags: int = 15, inputs: list[np.ndarray] | None = None, B=None, burn_in: int | None = None,
        guess: tuple[np.ndarray, np.ndarray] | None = None):
    """Structured autocovariance least squares.

    segments: list of measurement records, each (n_s,) or (n_s, p) at a fixed
    rate; a row with a NaN is a missing sample (the filter predicts through it,
    and the regression uses the time-varying model of the module docstring).
    A (n, n), C (p, n): the model at the measurement rate.  Q_basis: list of
    symmetric (n, n); R_basis: list of symmetric (p, p); the fit is
    Q = sum q_i Q_basis[i], R = sum r_j R_basis[j] with Q, R >= 0 (PSD).
    L (n, p): the gain of the stable fixed-gain filter that makes the
    innovations (see the module docstring).  inputs: optional list of (n_s, m)
    known inputs (over k -> k+1) matching segments, with B (n, m).
    burn_in: samples dropped at each record's start, counted from its first
    sample present (default: the filter's settling time from default_burn_in).
    guess: (Q, R) that L was made from; where samples are missing, each
    innovation is whitened by the covariance the guess predicts for it
    (innovation_whitener), on the sample side and the model's alike, so the
    few innovations after long gaps do not dominate the fit (without a guess:
    unweighted).

    Returns (q_weights (len(Q_basis),), r_weights (len(R_basis),), info) where
    info has 'residual' (||A_als theta - b|| / ||b||), 'status', 'n_samples'
    (samples present after the burn-in), 'n_segments', 'n_missing' (missing
    samples after the burn-in), 'n_lags', 'burn_in', 'rank', 'n_params', 'singular_values',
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

    e_used, present = [], []
    for i, z in enumerate(segments):
        z = _as_2d(z)
        if z.shape[1] != p:
            raise AlsError(f"segment {i} has {z.shape[1]} outputs, C has {p}")
        u = None if inputs is None else _as_2d(inputs[i])
        ok = np.all(np.isfinite(z), axis=1)
        if not ok.any():
            continue
        first = int(np.argmax(ok))                  # the record spans its first to its last sample present
        last = len(ok) - int(np.argmax(ok[::-1]))
        z, ok = z[first:last], ok[first:last]
        u = None if u is None else u[first:last]
        if np.count_nonzero(ok[burn_in:]) < n_lags + 1:
            continue
        if u is not None and not np.all(np.isfinite(u)):
            raise AlsError(f"input segment {i} has {int(np.sum(~np.isfinite(u)))} non-finite samples")
        e = innovations(z, A, C, L, u, B)
        e[:burn_in] = np.nan
        e_used.append(e)
        present.append(ok)
    n_samples = int(sum(np.count_nonzero(ok[burn_in:]) for ok in present))
    need = max(_MIN_SAMPLES, _MIN_SAMPLES_PER_LAG * n_lags)
    if n_samples < need:
        raise AlsError(f"too few samples: {n_samples} usable after a burn-in of {burn_in} per segment "
                       f"(need >= {need}; {len(segments)} segments given)")
    n_missing = int(sum(np.count_nonzero(~ok[burn_in:]) for ok in present))

    whiteners = None
    if n_missing and guess is not None:
        Qg, Rg = (np.atleast_2d(np.asarray(g, np.float64)) for g in guess)
        whiteners = [innovation_whitener(A, C, L, Qg, Rg, ok) for ok in present]
        e_used = [np.einsum("kab,kb->ka", W, e) for W, e in zip(whiteners, e_used)]
    acc, cnt = _pair_sums(e_used, n_lags)
    if np.any(cnt == 0):
        raise AlsError(f"no pair of samples present at lag {int(np.argmin(cnt))}")
    b = (acc / cnt[:, None, None]).ravel()
    if n_missing:
        M = als_matrix_missing(A, C, L, Q_basis, R_basis, n_lags, present, burn_in, cnt, whiteners)
    else:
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
            "n_segments": len(e_used), "n_missing": n_missing, "n_lags": n_lags, "burn_in": burn_in, "rank": rank,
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
        q, r, info = als(segments, A, C, Q_basis, R_basis, L, n_lags=n_lags, inputs=inputs, B=B, guess=(Qg, Rg))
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

    segments: list of (n_s,) measured heights z (m) at the sonar rate, NaN
    where no sample was had (a dropout, or a spike: mask_outliers).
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
                     n_samples=info["n_samples"], n_segments=info["n_segments"], n_missing=info["n_missing"],
                     n_lags=n_lags,
                     residual=info["residual"], status=info["status"], note=note)


def fit_flow_kf(segments: list[np.ndarray], q_px0: float, r_px0: float, n_lags: int = 15,
                n_iter: int = 8) -> AlsResult:
    """Fit q_px and r_px (px/frame, stds) of the flow filter x_{k+1} = x_k + w,
    z_k = x_k + v (per image axis, at the camera frame rate).

    segments: list of (n_s,) or (n_s, 2) flow records, px/frame, at the frame
    rate, NaN where a frame was not used.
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
                     n_samples=info["n_samples"], n_segments=info["n_segments"], n_missing=info["n_missing"],
                     n_lags=n_lags,
                     residual=info["residual"], status=info["status"], note=note, per_axis=per_axis)


# --------------------------------------------------------------------------- record preparation

def mask_outliers(z, valid=None, spike_sigma: float | None = None, reach: int = 5) -> np.ndarray:
    """A record with its unusable samples made missing (NaN), for :func:`als`.

    z: (n,) or (n, p) samples; valid: (n,) bool (None: all finite samples).
    spike_sigma: also drop samples whose deviation from the line through their
    nearest present neighbours exceeds spike_sigma times its robust std (1.4826
    MAD); the neighbours are the nearest present sample on each side within
    `reach` samples (the midpoint z_k - (z_{k-1} + z_{k+1}) / 2 without gaps),
    else the two nearest on one side (a sample beside a dropout, at a record's
    end); blind to a linear trend, a spike of size s shows s there (and its
    neighbours a part of it, so they go too).  Sonar spikes (multipath, a
    passing object) break the Gaussian model ALS fits, so they are dropped
    rather than fitted; one left beside a gap inflates the fitted R.  At 5, a
    Gaussian record loses a sample by chance about once per 2e6.  Returns a
    float copy of z (its shape) with NaN rows where a sample is missing."""
    z = np.array(z, np.float64)
    n = z.shape[0]
    ok = np.ones(n, bool) if valid is None else np.asarray(valid, bool).reshape(n).copy()
    ok &= np.all(np.isfinite(z.reshape(n, -1)), axis=1)
    if spike_sigma is not None and np.count_nonzero(ok) >= 3:
        zz = z.reshape(n, -1)
        idx = np.flatnonzero(ok)
        m = len(idx)
        pos = np.arange(m)
        prev, nxt = pos - 1, pos + 1
        both = (prev >= 0) & (nxt < m)
        both[both] &= (idx[nxt[both]] - idx[pos[both]] <= reach) & (idx[pos[both]] - idx[prev[both]] <= reach)
        # one-sided: the two nearest present samples on the side that has them within reach
        left2 = (pos - 2 >= 0)
        left2[left2] &= idx[pos[left2]] - idx[pos[left2] - 2] <= 2 * reach
        right2 = (pos + 2 < m)
        right2[right2] &= idx[pos[right2] + 2] - idx[pos[right2]] <= 2 * reach
        a = np.where(both, prev, np.where(left2, pos - 2, np.where(right2, pos + 1, -1)))
        b = np.where(both, nxt, np.where(left2, pos - 1, np.where(right2, pos + 2, -1)))
        have = a >= 0
        bad = np.zeros(n, bool)
        for c in range(zz.shape[1]):
            x = zz[idx, c]
            ia, ib = idx[np.where(have, a, 0)], idx[np.where(have, b, 0)]
            xa, xb = x[np.where(have, a, 0)], x[np.where(have, b, 0)]
            w = (idx - ia) / np.where(ib != ia, ib - ia, 1)
            res = np.where(have, x - (xa + w * (xb - xa)), np.nan)
            fin = np.isfinite(res)
            if np.count_nonzero(fin) < 3:
                continue
            rv = res[fin]
            med = np.median(rv)
            scale = 1.4826 * np.median(np.abs(rv - med))
            if not scale > 0:
                continue
            bad[idx[fin & (np.abs(res - med) > spike_sigma * scale)]] = True
        ok &= ~bad
    z[~ok] = np.nan
    return z
