"""The regression gate's statistics (reports/regression.py) on synthetic rows
with known spread, and the committed baseline's bookkeeping."""
import json
import math

import numpy as np
import pytest

from reports import regression

PLAT = {"cpu": "x", "lock_sha256": "abc"}
SCEN = {"name": "t", "resolved_sha256": "s1"}


def rows(means, n=8, sd=0.01, seed=0, failed=(), shift=None):
    """One row per rollout: every gated metric ~ N(mean, sd) per condition."""
    rng = np.random.default_rng(seed)
    out = []
    for ci, m in enumerate(means):
        for r in range(n):
            row = {"condition": ci, "rollout": r, "failed": (ci, r) in failed}
            for col in regression.GATED:
                v = m + sd * rng.standard_normal()
                if shift and col in shift.get(ci, {}):
                    v += shift[ci][col]
                row[col] = v
            out.append(row)
    return out


CONDS = [{"case": "a"}, {"case": "b"}, {"case": "c"}]


def base_doc(rs, conds=CONDS):
    return regression.build(rs, conds, reason="test", commit="c0", platform=PLAT, scenario=SCEN)


def test_same_rows_are_identical_and_pass():
    rs = rows([0.05, 0.1, 0.2])
    cmp = regression.compare(base_doc(rs), rs, CONDS, platform=PLAT, scenario=SCEN)
    assert cmp.ok and cmp.exact == "identical"
    assert all(c.verdict == "pass" for c in cmp.checks)
    assert len(cmp.checks) == 3 * (len(regression.GATED) + 1)


def test_bound_is_the_prediction_bound_from_the_spread():
    rs = rows([0.05, 0.1, 0.2], n=8, sd=0.01)
    doc = base_doc(rs)
    m = doc["n_checks"]
    x = np.array([r["avg_pos_err_m"] for r in rs if r["condition"] == 0])
    from scipy import stats
    want = x.mean() + stats.t.ppf(1 - 0.05 / m, 7) * math.sqrt(2) * x.std(ddof=1) / math.sqrt(8)
    got = doc["conditions"][0]["metrics"]["avg_pos_err_m"]["allowed"]
    assert got == pytest.approx(want, rel=1e-12)


def test_a_fresh_draw_of_the_same_distribution_passes_mostly():
    """Numerics that changed but accuracy that did not: new noise draws.  The
    family-wise false-alarm rate must stay near FAMILY_ALPHA (Bonferroni is
    conservative, so below it)."""
    fails = 0
    trials = 200
    for t in range(trials):
        b = base_doc(rows([0.05, 0.1, 0.2], seed=2 * t))
        now = rows([0.05, 0.1, 0.2], seed=2 * t + 1)
        cmp = regression.compare(b, now, CONDS, platform={"cpu": "other"}, scenario=SCEN)
        assert cmp.exact == "not checked"
        fails += any(c.failed for c in cmp.checks)
    assert fails / trials <= 2 * regression.FAMILY_ALPHA


def test_a_worse_metric_fails_only_where_it_moved():
    """Shift one metric of one condition by 4 sd: that check fails, the rest pass."""
    b = base_doc(rows([0.05, 0.1, 0.2], seed=1))
    now = rows([0.05, 0.1, 0.2], seed=3, shift={1: {"alt_std_m": 0.04}})
    cmp = regression.compare(b, now, CONDS, platform={"cpu": "other"}, scenario=SCEN)
    bad = [(c.condition, c.metric) for c in cmp.checks if c.failed]
    assert bad == [("b", "alt_std_m")]
    assert not cmp.ok
    txt = regression.table(cmp)
    worse = [ln.split() for ln in txt.splitlines() if ln.endswith("WORSE")]
    assert len(worse) == 1 and worse[0][:2] == ["b", "alt_std_m"]
    assert txt.splitlines()[0].split() == ["condition", "metric", "baseline", "now", "allowed", "verdict"]


def test_exact_check_catches_a_tiny_change_the_statistics_let_pass():
    rs = rows([0.05, 0.1, 0.2])
    b = base_doc(rs)
    now = [dict(r) for r in rs]
    now[5]["vel_est_rmse_mps"] *= 1 + 1e-4
    cmp = regression.compare(b, now, CONDS, platform=PLAT, scenario=SCEN)
    assert not any(c.failed for c in cmp.checks)
    assert cmp.exact == "differs" and not cmp.ok
    assert "1 of" in cmp.exact_detail
    # ... and within float tolerance it is identical
    now[5]["vel_est_rmse_mps"] = rs[5]["vel_est_rmse_mps"] * (1 + 1e-8)
    assert regression.compare(b, now, CONDS, platform=PLAT, scenario=SCEN).exact == "identical"


def test_exact_check_applies_only_on_the_same_platform_and_scenario():
    rs = rows([0.05, 0.1, 0.2])
    b = base_doc(rs)
    now = [dict(r, avg_pos_err_m=r["avg_pos_err_m"] * 1.001) for r in rs]
    assert regression.compare(b, now, CONDS, platform=dict(PLAT, cpu="y"), scenario=SCEN).exact == "not checked"
    c = regression.compare(b, now, CONDS, platform=PLAT, scenario=dict(SCEN, resolved_sha256="s2"))
    assert c.exact == "not checked" and "scenario" in c.exact_detail


def test_new_failures_fail_beyond_the_binomial_bound():
    n = 8
    b = base_doc(rows([0.05, 0.1, 0.2], n=n))
    allowed = b["conditions"][0]["metrics"][regression.FAILED]["allowed"]
    from scipy import stats
    assert allowed == math.floor(n * stats.beta.ppf(1 - 0.05 / b["n_checks"], 1, n))
    many = {(0, r) for r in range(int(allowed) + 1)}
    cmp = regression.compare(b, rows([0.05, 0.1, 0.2], n=n, failed=many), CONDS, platform={}, scenario=SCEN)
    assert [(c.condition, c.metric) for c in cmp.checks if c.failed] == [("a", regression.FAILED)]
    few = {(0, r) for r in range(int(allowed))}
    cmp = regression.compare(b, rows([0.05, 0.1, 0.2], n=n, failed=few), CONDS, platform={}, scenario=SCEN)
    assert not any(c.failed for c in cmp.checks)


def test_missing_or_extra_conditions_are_problems():
    rs = rows([0.05, 0.1, 0.2])
    b = base_doc(rs)
    two = [r for r in rs if r["condition"] < 2]
    cmp = regression.compare(b, two, CONDS[:2], platform=PLAT, scenario=SCEN)
    assert not cmp.ok and any("c" in p and "not flown" in p for p in cmp.problems)


def test_a_baseline_needs_a_reason_and_three_rollouts():
    with pytest.raises(ValueError):
        regression.build(rows([0.1]), CONDS[:1], reason="  ", commit="c", platform={}, scenario=SCEN)
    with pytest.raises(ValueError):
        regression.build(rows([0.1], n=2), CONDS[:1], reason="r", commit="c", platform={}, scenario=SCEN)


def test_the_committed_baseline_records_commit_reason_and_matches_the_scenario(root):
    """tests/baselines/regression.json: made by `make regress-update`, for the
    shipped regression scenario, with every one of its conditions."""
    from harness import config
    from harness_cli import gate as regress
    doc = json.loads((root / "tests" / "baselines" / "regression.json").read_text())
    assert doc["format"] == regression.FORMAT
    assert len(doc["commit"]) >= 40 and doc["reason"].strip()
    sc, raw = config.load(regress.SCENARIO)
    assert doc["scenario"]["resolved_sha256"] == regress.scenario_info(sc, [])["resolved_sha256"]
    conds = config.conditions(sc, raw, "regression")
    assert {c["id"] for c in doc["conditions"]} == {regression.condition_id(v) for v, _ in conds}
    for c in doc["conditions"]:
        assert len(c["rollouts"]) == sc.rollouts
        for col in regression.GATED:
            m = c["metrics"][col]
            assert m["allowed"] is None or m["allowed"] >= m["mean"]
