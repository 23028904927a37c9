"""The convex surrogate of tune's refinement (tuning/surrogate.py) on scores with
a known minimiser: the fit recovers an exact convex quadratic, the PSD
constraint holds where the points are not convex, and the trust-region steps
reach the minimiser."""
import numpy as np

from tuning import surrogate

A = np.array([[2.0, 0.6, 0.0], [0.6, 1.0, 0.3], [0.0, 0.3, 0.5]])   # positive definite
THETA_STAR = np.array([0.3, -0.2, 0.4])


def score(theta):
    d = np.atleast_2d(theta) - THETA_STAR
    return np.einsum("ni,ij,nj->n", d, A, d) + 0.1


def star(centre, r):
    return np.array([centre] + [centre + s * r * e for e in np.eye(len(centre)) for s in (1.0, -1.0)])


def test_the_fit_recovers_an_exact_quadratic():
    """10 points of a convex quadratic in 3 dimensions (a full quadratic has 10
    coefficients): the model predicts it at new points to 1e-3 of its range."""
    rng = np.random.default_rng(0)
    th = rng.uniform(-0.5, 0.5, (14, 3))
    q = surrogate.fit(th, score(th), np.zeros(3), 0.5)
    test = rng.uniform(-0.5, 0.5, (50, 3))
    err = np.abs(q(test) - score(test))
    assert err.max() < 1e-3 * np.ptp(score(test)), err.max()
    assert np.linalg.eigvalsh(q.Q).min() >= -1e-8


def test_a_concave_score_gets_a_psd_model_and_a_step_to_the_boundary():
    """Points of 0.5 theta_0 - |theta|^2 (no minimum inside): the model stays convex
    (PSD) and its minimiser is on the trust region's boundary downhill, theta_0 = -0.3."""
    th = star(np.zeros(2), 0.3)
    y = 0.5 * th[:, 0] - np.sum(th ** 2, 1)
    new, q = surrogate.step(th, y, np.zeros(2), 0.3)
    assert np.linalg.eigvalsh(q.Q).min() >= -1e-8
    assert abs(new[0] + 0.3) < 1e-4, new


def test_trust_region_steps_reach_the_minimiser():
    """From the origin with a trust region of 0.25 (the minimiser is 0.4 away on
    one axis), a star of 7 points, then one step per round to the model's
    minimiser around the best point so far: within 0.02 of the minimiser in 5
    rounds, and every step stays inside its trust region."""
    r = 0.25
    th = star(np.zeros(3), r)
    y = score(th)
    for _ in range(5):
        centre = th[np.argmin(y)]
        new, _ = surrogate.step(th, y, centre, r)
        assert np.max(np.abs(new - centre)) <= r + 1e-6
        th, y = np.vstack([th, new]), np.append(y, score(new))
    best = th[np.argmin(y)]
    assert np.max(np.abs(best - THETA_STAR)) < 0.02, best
    assert y.min() - 0.1 < 1e-3


def test_the_step_keeps_a_linear_constraint():
    """|theta - (1, 1)|^2 from the origin with a trust region of 2, under theta_0 + theta_1 <= 1 (a
    margin floor linearised): the step lands on the constraint's closest point (0.5, 0.5)."""
    th = star(np.zeros(2), 0.5)
    y = np.sum((th - 1.0) ** 2, 1)
    new, _ = surrogate.step(th, y, np.zeros(2), 2.0, A_ub=np.array([[1.0, 1.0]]), b_ub=np.array([1.0]))
    assert np.allclose(new, [0.5, 0.5], atol=1e-3), new
    free, _ = surrogate.step(th, y, np.zeros(2), 2.0)     # unconstrained: the minimiser (to the fit's ridge, 3e-3)
    assert np.allclose(free, [1.0, 1.0], atol=1e-2) and not np.allclose(free, new, atol=0.1), free
