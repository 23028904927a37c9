"""A convex quadratic surrogate of a measured score, and its trust-region step.

``harness tune``'s refinement (harness/apps/tune.py ``refine_stage``): the
judge has flown gain sets theta_i (log gains, (n, d)) and measured their
scores y_i (n,).  Near the best of them the score is modelled as

    y ~ c + b . x + 1/2 x' Q x,    x = (theta - centre) / radius,  Q PSD,

fitted by least squares with the PSD constraint (cvxpy; a small ridge on Q
and b picks the least-curved model where the points do not determine it),
and the next point is the model's minimiser inside the trust region
|x|_inf <= 1.  The caller flies it, adds it to the points and repeats.
"""
from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass
class Quadratic:
    """y = c + b . x + 1/2 x' Q x in the trust region's scaled coordinates x."""
    Q: np.ndarray        # (d, d) PSD
    b: np.ndarray        # (d,)
    c: float
    centre: np.ndarray   # (d,) theta at x = 0
    radius: float        # theta units per unit of x
    rms_residual: float  # of the fit, in the score's unit

    def x_of(self, theta: np.ndarray) -> np.ndarray:
        return (np.asarray(theta, np.float64) - self.centre) / self.radius

    def __call__(self, theta: np.ndarray) -> np.ndarray:
        x = np.atleast_2d(self.x_of(theta))
        return self.c + x @ self.b + 0.5 * np.einsum("ni,ij,nj->n", x, self.Q, x)


def fit(theta: np.ndarray, y: np.ndarray, centre: np.ndarray, radius: float, ridge: float = 1e-6,
        weight_scale: float = 2.0) -> Quadratic:
    """The PSD-constrained least-squares quadratic through the points (theta (n, d), y (n,)),
    in coordinates scaled by the trust region; points further than `weight_scale` radii
    from the centre (inf-norm) count with weight (weight_scale / distance)^2, so the
    model is local.  ridge: times the scores' variance, on |Q|_F^2 + |b|^2."""
    import cvxpy as cp
    theta = np.asarray(theta, np.float64)
    y = np.asarray(y, np.float64)
    n, d = theta.shape
    x = (theta - centre) / radius
    dist = np.max(np.abs(x), axis=1)
    w = np.where(dist > weight_scale, (weight_scale / np.maximum(dist, 1e-12)) ** 2, 1.0)
    y0, ys = float(np.mean(y)), float(np.std(y)) or 1.0
    yn = (y - y0) / ys
    Q = cp.Variable((d, d), PSD=True)
    b = cp.Variable(d)
    c = cp.Variable()
    quad = cp.hstack([0.5 * cp.quad_form(x[i], Q) for i in range(n)]) if n else 0
    pred = c + x @ b + quad
    obj = cp.sum(cp.multiply(w, cp.square(pred - yn))) + ridge * (cp.sum_squares(Q) + cp.sum_squares(b))
    cp.Problem(cp.Minimize(obj)).solve(solver=cp.CLARABEL)
    Qv = 0.5 * (Q.value + Q.value.T) * ys
    q = Quadratic(Q=Qv, b=np.asarray(b.value) * ys, c=float(c.value) * ys + y0, centre=np.asarray(centre, np.float64),
                  radius=float(radius), rms_residual=0.0)
    q.rms_residual = float(np.sqrt(np.mean((q(theta) - y) ** 2)))
    return q


def minimiser(q: Quadratic, A_ub: np.ndarray | None = None, b_ub: np.ndarray | None = None) -> np.ndarray:
    """theta minimising the model inside the trust region |x|_inf <= 1 and the
    linear constraints A_ub theta <= b_ub ((m, d), (m,); e.g. a margin floor
    linearised at the centre): a convex QP.  Where the linear constraints
    leave no point of the region, the centre."""
    import cvxpy as cp
    d = len(q.b)
    x = cp.Variable(d)
    cons = [x <= 1.0, x >= -1.0]
    if A_ub is not None and len(A_ub):
        A_ub = np.asarray(A_ub, np.float64)
        cons.append((A_ub * q.radius) @ x <= np.asarray(b_ub, np.float64) - A_ub @ q.centre)
    Qp = q.Q + 1e-9 * np.eye(d)
    prob = cp.Problem(cp.Minimize(q.b @ x + 0.5 * cp.quad_form(x, cp.psd_wrap(Qp))), cons)
    prob.solve(solver=cp.CLARABEL)
    if x.value is None or prob.status not in ("optimal", "optimal_inaccurate"):
        return q.centre.copy()
    return q.centre + q.radius * np.asarray(x.value)


def step(theta: np.ndarray, y: np.ndarray, centre: np.ndarray, radius: float,
         A_ub: np.ndarray | None = None, b_ub: np.ndarray | None = None) -> tuple[np.ndarray, Quadratic]:
    """Fit the surrogate around `centre` and return (its minimiser in the trust region
    and under A_ub theta <= b_ub, the model)."""
    q = fit(theta, y, centre, radius)
    return minimiser(q, A_ub, b_ub), q
