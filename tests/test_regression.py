"""The regression gate's checks (reports/regression.py) on synthetic rows with
known spread, at the shipped sizes (19 conditions x 4 rollouts, 171 checks),
and the committed baseline's bookkeeping.  The gate's power on real
perturbations flown at the shipped sizes is tests/gate_power/ (make
regress-power)."""
import json
import math

import numpy as np
import pytest
from scipy import stats

from harness.apps import gate as regress
from reports import regression

PLAT = {"cpu": "x", "lock_sha256": "abc"}
SCEN = {"name": "t", "resolved_sha256": "s1", "seed": 7}
N_COND, N_ROLL = 19, 4          # the shipped regression scenario's size
MEANS = list(np.geomspace(0.01, 1.0, N_COND))
CONDS = [{"case": f"c{i}"} for i in range(N_COND)]
PAIRED = {"tolerance": 0.01, "multiple": 10.0, "own": {}, "measured": []}


def rows(means=MEANS, n=N_ROLL, sd=0.3, seed=0, failed=(), scale=None, jitter=0.0, jitter_seed=99):
    """One row per rollout: every gated metric ~ mean * (1 + sd * N(0, 1)),
    clipped positive (a relative spread like the real metrics').  scale:
    {condition: {metric: factor}} applied per rollout (a systematic change on
    the same flights); jitter: relative per-rollout numerical noise."""
    rng, jr = np.random.default_rng(seed), np.random.default_rng(jitter_seed)
    out = []
    for ci, m in enumerate(means):
        for r in range(n):
            row = {"condition": ci, "rollout": r, "noise_group": ci, "failed": (ci, r) in failed}
            for col in regression.GATED:
                v = m * max(0.05, 1.0 + sd * rng.standard_normal())
                if scale and col in scale.get(ci, {}):
                    v *= scale[ci][col]
                row[col] = v * (1.0 + jitter * jr.standard_normal())
            out.append(row)
    return out


def conds(k=N_COND):
    return CONDS[:k]


def base_doc(rs, k=N_COND, paired=PAIRED):
    return regression.build(rs, conds(k), reason="test", commit="c0", platform=PLAT, scenario=SCEN,
                            paired=paired)


def cmp_of(b, now, k=N_COND, platform=PLAT, scenario=SCEN):
    return regression.compare(b, now, conds(k), platform=platform, scenario=scenario)


def bad(cmp, what="paired"):
    sel = {"paired": cmp.paired_failed, "statistical": cmp.stat_failed, "rule": cmp.rule_failed}[what]
    return sorted((c.condition, c.metric) for c in sel)


# -- the exact and paired checks on the same flights ---------------------------

def test_same_rows_are_identical_and_pass_every_check():
    rs = rows()
    cmp = cmp_of(base_doc(rs), rs)
    assert cmp.ok and cmp.exact == "identical" and cmp.paired == "pass" and cmp.failed_checks == []
    assert len(cmp.checks) == N_COND * (len(regression.GATED) + 1) == 171
    assert all(c.verdict == "pass" for c in cmp.checks)
    assert all(c.paired == 0.0 and c.paired_verdict == "pass" for c in cmp.checks if c.metric != regression.FAILED)


def test_numerical_noise_passes_the_paired_check_but_not_the_exact_one():
    """Other batch size or sharding on the baseline's platform: every value
    moves by ~1e-4 relative.  Exact: differs; paired: pass (far under 1e-2)."""
    b = base_doc(rows())
    now = rows(jitter=1e-4)
    cmp = cmp_of(b, now)
    assert cmp.exact == "differs" and cmp.failed_checks == ["exact"]
    assert cmp.paired == "pass" and max(abs(c.paired) for c in cmp.checks if c.paired is not None) < 1e-3
    # elsewhere the exact check is not checked and the gate passes
    cmp = cmp_of(b, now, platform=dict(PLAT, cpu="y"))
    assert cmp.exact == "not checked" and cmp.ok


def test_paired_delta_is_the_mean_difference_over_pairs_normalised_by_the_baseline_mean():
    b_rows = rows()
    now = [dict(r) for r in b_rows]
    for r in now:
        if r["condition"] == 3:
            r["alt_std_m"] += 0.002 * (r["rollout"] + 1)        # mean +0.007
    now[3 * N_ROLL + N_ROLL - 1]["failed"] = True                # the last rollout leaves the pairs
    b = base_doc(b_rows)
    c = next(c for c in cmp_of(b, now).checks if c.condition == "c3" and c.metric == "alt_std_m")
    base_mean = np.mean([r["alt_std_m"] for r in b_rows if r["condition"] == 3])
    assert c.paired == pytest.approx(np.mean([0.002 * k for k in range(1, N_ROLL)]) / base_mean, rel=1e-9)
    assert c.tolerance == PAIRED["tolerance"] and c.paired_verdict == "WORSE"


def test_a_two_percent_worse_metric_fails_the_paired_check_where_it_moved_and_only_there():
    """At the shipped sizes the statistical bound lets a mean rise by ~11
    sd; the paired check catches 2% on the same flights, in one metric of
    one condition, and nothing else."""
    b = base_doc(rows())
    now = rows(scale={11: {"vel_est_rmse_mps": 1.02}})
    cmp = cmp_of(b, now, platform={"cpu": "other"})
    assert cmp.exact == "not checked"
    assert bad(cmp) == [("c11", "vel_est_rmse_mps")] and bad(cmp, "statistical") == []
    assert cmp.failed_checks == ["paired"] and not cmp.ok
    line = regress.verdict_lines(cmp, b).splitlines()[-1]
    assert line.startswith("regression gate: FAIL (paired check)") and "regress-update" in line
    txt = regression.table(cmp, only_notable=True)
    assert txt.splitlines()[0].split() == ["condition", "metric", "baseline", "now", "delta", "tol", "paired",
                                           "allowed", "statistical"]
    worse = [ln.split() for ln in txt.splitlines()[2:]]
    assert len(worse) == 1 and worse[0][:2] == ["c11", "vel_est_rmse_mps"] and worse[0][6] == "WORSE"


def test_better_is_reported_and_does_not_fail():
    b = base_doc(rows())
    cmp = cmp_of(b, rows(scale={2: {"avg_pos_err_m": 0.9}}), platform={})
    c = next(c for c in cmp.checks if c.condition == "c2" and c.metric == "avg_pos_err_m")
    assert c.paired_verdict == "better" and cmp.ok


def test_near_zero_metrics_are_normalised_by_the_floor():
    means = [1e-9] + MEANS[1:]
    b_rows = rows(means)
    b = base_doc(b_rows)
    floor = b["floors"]["alt_std_m"]
    assert floor == pytest.approx(regression.FLOOR_FRACTION * np.median(
        [c["metrics"]["alt_std_m"]["mean"] for c in b["conditions"]]))
    now = [dict(r, alt_std_m=r["alt_std_m"] + 1e-6) if r["condition"] == 0 else r for r in b_rows]
    c = next(c for c in cmp_of(b, now, platform={}).checks if c.condition == "c0" and c.metric == "alt_std_m")
    assert c.paired == pytest.approx(1e-6 / floor) and c.paired_verdict == "pass"   # not 1e-6 / 1e-9


def test_own_tolerances_and_conditions_left_to_the_statistical_check():
    paired = dict(PAIRED, own={"c4": {"tolerance": 0.2}, "c5": {"tolerance": None}})
    b = base_doc(rows(), paired=paired)
    now = rows(scale={4: {"max_pos_err_m": 1.1}, 5: {"max_pos_err_m": 1.5}, 6: {"max_pos_err_m": 1.1}})
    cmp = cmp_of(b, now, platform={})
    assert bad(cmp) == [("c6", "max_pos_err_m")]
    assert {c.paired_verdict for c in cmp.checks if c.condition == "c5" and c.metric != regression.FAILED} == {"unpaired"}
    assert "left to the statistical check: c5" in cmp.paired_detail


def test_other_seeds_are_not_paired_and_a_baseline_without_a_tolerance_neither():
    rs = rows()
    cmp = cmp_of(base_doc(rs), rows(scale={0: {"alt_std_m": 2.0}}), scenario=dict(SCEN, seed=8), platform={})
    assert cmp.paired == "not checked" and "seed" in cmp.paired_detail and bad(cmp) == []
    cmp = cmp_of(base_doc(rs, paired=None), rs, platform={})
    assert cmp.paired == "not checked" and "no paired tolerance" in cmp.paired_detail


def test_learn_sets_the_tolerance_at_a_multiple_of_the_largest_measured_difference():
    b_rows = rows()
    b = base_doc(b_rows, paired=None)
    runs = []
    for label, jit in (("batch", 1e-5), ("shard", 3e-5)):
        now = rows(jitter=jit, jitter_seed=len(label))
        for r in now:                                    # condition 7 diverges, condition 8 diverges a lot
            if r["condition"] == 7:
                r["avg_pos_err_m"] *= 1.004
            if r["condition"] == 8:
                r["avg_pos_err_m"] *= 1.2
        runs.append({"label": label, "platform": "p", "deltas": regression.paired_deltas(b, now, conds())})
    p = regression.learn(b, runs, multiple=10, own_above=1e-3, leave_above=0.05)
    steady = max(abs(v) for run in runs for cn, ds in run["deltas"].items() if cn not in ("c7", "c8")
                 for v in ds.values())
    assert steady < 1e-3 and p["tolerance"] == pytest.approx(10 * steady)
    assert p["own"]["c7"]["tolerance"] == pytest.approx(10 * p["divergence"]["c7"]) and p["divergence"]["c7"] > 3e-3
    assert p["own"]["c8"]["tolerance"] is None
    assert [m["label"] for m in p["measured"]] == ["batch", "shard"]
    assert p["measured"][1]["max_abs_delta"] == pytest.approx(0.2, rel=0.05) and "c8" in p["measured"][1]["at"]


# -- the failures rule ----------------------------------------------------------

def test_a_condition_that_had_no_failures_fails_with_two():
    b = base_doc(rows())
    one = cmp_of(b, rows(failed={(0, 1)}), platform={})
    assert bad(one, "rule") == [] and one.ok
    two = cmp_of(b, rows(failed={(0, 1), (0, 3)}), platform={})
    assert bad(two, "rule") == [("c0", regression.FAILED)]
    assert "failures" in two.failed_checks and bad(two, "statistical") == []     # the binomial bound allows 3 of 4
    assert "failures rule: FAIL: c0 0 -> 2" in regress.verdict_lines(two, b)
    # a condition that already failed some rollouts is left to the binomial bound
    b1 = base_doc(rows(failed={(0, 0)}))
    assert bad(cmp_of(b1, rows(failed={(0, 0), (0, 1), (0, 2)}), platform={}), "rule") == []


# -- the statistical check at the shipped sizes -------------------------------

def test_bound_is_the_prediction_bound_from_the_spread():
    rs = rows()
    doc = base_doc(rs)
    m = doc["n_checks"]
    assert m == 171
    x = np.array([r["avg_pos_err_m"] for r in rs if r["condition"] == 0])
    want = x.mean() + stats.t.ppf(1 - 0.05 / m, N_ROLL - 1) * math.sqrt(2) * x.std(ddof=1) / math.sqrt(N_ROLL)
    assert doc["conditions"][0]["metrics"]["avg_pos_err_m"]["allowed"] == pytest.approx(want, rel=1e-12)


def test_the_statistical_check_alone_has_no_teeth_at_the_shipped_size():
    """What issue 13 says, at the shipped 4 rollouts: t(1 - 0.05/171, 3) ~
    15.5, so a condition mean may rise by ~11 baseline sd; 3 of 4 rollouts
    may fail (the failures rule fails 2 where there were none).  The paired
    check is what catches a shift of 1 sd on the same flights."""
    k = stats.t.ppf(1 - 0.05 / 171, N_ROLL - 1) * math.sqrt(2) / math.sqrt(N_ROLL)
    assert 15.0 < stats.t.ppf(1 - 0.05 / 171, 3) < 16.0 and 10.5 < k < 11.5
    b = base_doc(rows(sd=0.3))
    # +1 sd (30%) in every metric of condition 9: statistically indistinguishable at n = 6 ...
    now = rows(sd=0.3, scale={9: {c: 1.3 for c in regression.GATED}})
    cmp = cmp_of(b, now, platform={})
    assert bad(cmp, "statistical") == []
    assert bad(cmp) == sorted(("c9", c) for c in regression.GATED)
    assert b["conditions"][0]["metrics"][regression.FAILED]["allowed"] == 3


def test_a_fresh_draw_of_the_same_distribution_passes_the_statistical_check_mostly():
    """Intended changes fly other flights: the statistical check alone decides
    then (paired: not checked with another seed).  Its family-wise false-alarm
    rate must stay near FAMILY_ALPHA (Bonferroni is conservative: below)."""
    fails = 0
    trials = 100
    for t in range(trials):
        b = base_doc(rows(seed=2 * t))
        cmp = cmp_of(b, rows(seed=2 * t + 1), platform={"cpu": "other"}, scenario=dict(SCEN, seed=8))
        assert cmp.exact == "not checked" and cmp.paired == "not checked"
        fails += bool(cmp.stat_failed)
    assert fails / trials <= 2 * regression.FAMILY_ALPHA


def test_new_failures_fail_beyond_the_binomial_bound():
    b = base_doc(rows(failed={(0, 0)}))
    allowed = b["conditions"][0]["metrics"][regression.FAILED]["allowed"]
    assert allowed == math.floor(N_ROLL * stats.beta.ppf(1 - 0.05 / b["n_checks"], 2, N_ROLL - 1))
    many = {(0, r) for r in range(int(allowed) + 1)}
    cmp = cmp_of(b, rows(failed=many), platform={})
    assert bad(cmp, "statistical") == [("c0", regression.FAILED)]
    few = {(0, r) for r in range(int(allowed))}
    assert bad(cmp_of(b, rows(failed=few), platform={}), "statistical") == []


def test_exact_check_catches_a_tiny_change_the_other_checks_let_pass():
    rs = rows()
    b = base_doc(rs)
    now = [dict(r) for r in rs]
    now[5]["vel_est_rmse_mps"] *= 1 + 1e-4
    cmp = cmp_of(b, now)
    assert cmp.exact == "differs" and "1 of" in cmp.exact_detail and cmp.failed_checks == ["exact"]
    now[5]["vel_est_rmse_mps"] = rs[5]["vel_est_rmse_mps"] * (1 + 1e-8)
    assert cmp_of(b, now).exact == "identical"


def test_exact_check_applies_only_on_the_same_platform_and_scenario():
    rs = rows()
    b = base_doc(rs)
    now = [dict(r, avg_pos_err_m=r["avg_pos_err_m"] * 1.001) for r in rs]
    assert cmp_of(b, now, platform=dict(PLAT, cpu="y")).exact == "not checked"
    c = cmp_of(b, now, scenario=dict(SCEN, resolved_sha256="s2"))
    assert c.exact == "not checked" and "scenario" in c.exact_detail


def test_missing_or_extra_conditions_are_problems():
    rs = rows()
    b = base_doc(rs)
    cmp = cmp_of(b, [r for r in rs if r["condition"] < 2], k=2)
    assert not cmp.ok and any("c2" in p and "not flown" in p for p in cmp.problems)
    assert "problems" in cmp.failed_checks


def test_a_baseline_needs_a_reason_and_three_rollouts():
    with pytest.raises(ValueError):
        regression.build(rows(MEANS[:1]), conds(1), reason="  ", commit="c", platform={}, scenario=SCEN)
    with pytest.raises(ValueError):
        regression.build(rows(MEANS[:1], n=2), conds(1), reason="r", commit="c", platform={}, scenario=SCEN)


def test_the_committed_baseline_records_commit_reason_tolerance_and_matches_the_scenario(root):
    """tests/baselines/regression.json: made by `make regress-update`, for the
    shipped regression scenario, with every one of its conditions and the
    paired tolerance with its provenance (what was measured, where)."""
    from harness import scenario
    doc = json.loads((root / "tests" / "baselines" / "regression.json").read_text())
    assert doc["format"] == regression.FORMAT
    assert len(doc["commit"]) >= 40 and doc["reason"].strip()
    scn = scenario.load(regress.SCENARIO)
    sc = scn.spec
    assert doc["scenario"]["resolved_sha256"] == regress.scenario_info(sc, [])["resolved_sha256"]
    cs = scn.conditions
    assert {c["id"] for c in doc["conditions"]} == {regression.condition_id(v) for v, _ in cs}
    for c in doc["conditions"]:
        assert len(c["rollouts"]) == sc.rollouts
        for col in regression.GATED:
            m = c["metrics"][col]
            assert m["allowed"] is None or m["allowed"] >= m["mean"]
    p = doc["paired"]
    assert p["measured"] and all(m["label"] and m["platform"] and m["rows"] > 0 for m in p["measured"])
    steady = max(v for c, v in p["divergence"].items() if c not in p["own"])
    assert steady <= p["own_above"] < min((p["divergence"][c] for c in p["own"]), default=1.0)
    assert p["tolerance"] == pytest.approx(p["multiple"] * steady, rel=1e-9) and 0 < p["tolerance"] < 0.1
    for c, own in p["own"].items():
        assert own["tolerance"] is None or own["tolerance"] == pytest.approx(p["multiple"] * p["divergence"][c])


def test_on_the_committed_baseline_a_change_twice_the_tolerance_fails_paired_and_passes_statistical(root):
    """The shipped baseline's own rollouts (19 x 4): its rows pass every
    check; every metric of a steady condition worse by twice the paired
    tolerance fails the paired check there and only there, while the
    statistical bound (mean + ~11 sd at n = 4) lets all of it pass."""
    doc = json.loads((root / "tests" / "baselines" / "regression.json").read_text())
    cs = [c["values"] for c in doc["conditions"]]
    base_rows = [{"condition": ci, "noise_group": c["noise_group"], **r}
                 for ci, c in enumerate(doc["conditions"]) for r in c["rollouts"]]
    same = regression.compare(doc, base_rows, cs, platform=doc["platform"], scenario=doc["scenario"])
    assert same.ok and same.exact == "identical" and same.paired == "pass"
    k = 1 + 2 * doc["paired"]["tolerance"]
    worse = [dict(r, **{m: r[m] * k for m in regression.GATED if r[m] is not None}) if doc["conditions"][r["condition"]]["name"] == "paper"
             else r for r in base_rows]
    cmp = regression.compare(doc, worse, cs, platform={}, scenario=doc["scenario"])
    assert bad(cmp) == sorted(("paper", m) for m in regression.GATED)
    assert bad(cmp, "statistical") == [] and cmp.failed_checks == ["paired"]


def test_the_baseline_hash_sees_the_flights_and_not_tune():
    """A change any flight reads changes the recorded scenario hash; a tune.* key does not."""
    from harness import scenario
    h = lambda sets: regress.scenario_info(scenario.load(regress.SCENARIO, sets).spec, [])["resolved_sha256"]
    base = h([])
    assert h(["tune.select.rollouts=9"]) == base and h(["tune.design.ms_max=2.0"]) == base
    assert h(["wind.mean_speed_mps=1.25"]) != base and h(["gains.horizontal_loop.kp_pos=0.9"]) != base
