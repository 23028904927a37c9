"""Summaries and comparisons from rows alone (no simulation): the factors
between variants, and the flat views (run --json, summary.json) of the one
aggregator."""
import numpy as np
import pytest

from reports import stats, summary


def rows_for(variant, values, cond, failed=(), noise_group=None):
    return [{"condition": cond, "estimator": variant, "avg_pos_err_m": float(v), "failed": i in failed,
             "failure_cause": "flyaway" if i in failed else "", "rollout": i,
             **({} if noise_group is None else {"noise_group": noise_group})} for i, v in enumerate(values)]


def test_variant_factor_and_its_bootstrap_interval():
    rng = np.random.default_rng(1)
    paper = 0.1 + 0.02 * rng.standard_normal(200)
    flow = 0.5 + 0.1 * rng.standard_normal(200)
    rows = rows_for("paper", paper, 0) + rows_for("flow_only", flow, 1, failed={3, 7})
    conds = [{"estimator.variant": "paper"}, {"estimator.variant": "flow_only"}]
    (f,) = stats.variant_factors(rows, conds)
    ok = np.delete(flow, [3, 7])
    assert f["variant"] == "flow_only" and f["factor"] == pytest.approx(ok.mean() / paper.mean())
    lo, hi = f["ci95"]
    assert lo < 5.0 < hi and hi - lo < 0.6
    assert f["failed"] == [2, 0] and f["n"] == [200, 200]
    assert "flow_only / paper avg_pos_err_m: " in summary.factor_lines([f])[0]


def test_factors_pair_only_matching_conditions():
    rows = (rows_for("paper", [0.1, 0.1], 0) + rows_for("flow_only", [0.4, 0.4], 1)
            + rows_for("paper", [0.2, 0.2], 2) + rows_for("flow_only", [0.2, 0.2], 3))
    conds = [{"case": "a", "wind.mean_speed_mps": 0.0}, {"case": "b", "wind.mean_speed_mps": 0.0},
             {"case": "c", "wind.mean_speed_mps": 3.0}, {"case": "d", "wind.mean_speed_mps": 3.0}]
    fs = {f["condition"]["wind.mean_speed_mps"]: f["factor"] for f in stats.variant_factors(rows, conds)}
    assert fs == {"0.0": pytest.approx(4.0), "3.0": pytest.approx(1.0)}


def test_summary_excludes_failed_rollouts():
    rows = rows_for("paper", [0.1, 0.3, 99.0], 0, failed={2})
    for r in rows:
        r.update({k: 0.0 for k in ("max_pos_err_m", "alt_std_m", "rollpitch_std_deg", "roll_std_deg", "pitch_std_deg",
                                   "vel_est_rmse_mps", "pos_est_rmse_m", "alt_est_rmse_m", "att_est_rmse_deg",
                                   "yaw_est_rmse_deg", "alt_mean_m")})
    s = summary.summarize(rows)
    assert s["n_failed"] == 1 and s["failure_causes"] == {"flyaway": 1}
    assert s["avg_pos_err_m"] == pytest.approx(0.2)


def test_paired_flights_narrow_the_factor_interval():
    """Flights differ from each other far more than the variants differ on one
    flight (ratio 2 +- 2%): resampling pairs gives a tight interval around 2,
    resampling each variant alone a wide one.  A failed flight leaves only its
    own variant's mean."""
    rng = np.random.default_rng(2)
    ref = np.exp(rng.normal(np.log(0.1), 0.6, 128))
    x = 2.0 * ref * (1 + 0.02 * rng.standard_normal(128))
    conds = [{"estimator.variant": "paper"}, {"estimator.variant": "flow_only"}]
    paired = stats.variant_factors(rows_for("paper", ref, 0, noise_group=0)
                                     + rows_for("flow_only", x, 1, noise_group=0), conds)[0]
    alone = stats.variant_factors(rows_for("paper", ref, 0) + rows_for("flow_only", x, 1), conds)[0]
    assert paired["paired"] and not alone["paired"]
    failed = stats.variant_factors(rows_for("paper", ref, 0, noise_group=0)
                                     + rows_for("flow_only", x, 1, failed={5}, noise_group=0), conds)[0]
    keep = np.arange(128) != 5
    assert failed["paired"] and failed["factor"] == pytest.approx(x[keep].mean() / ref.mean())
    lo, hi = paired["ci95"]
    assert lo < 2.0 < hi and hi - lo < 0.02
    lo_a, hi_a = alone["ci95"]
    assert lo_a < 2.0 < hi_a and hi_a - lo_a > 10 * (hi - lo)
    assert "paired" in summary.factor_lines([paired])[0]


def test_noise_groups_share_draws_across_estimators_only():
    from harness.engine import params
    conds = [{"case": "a", "estimator.variant": "paper", "wind.mean_speed_mps": 0.0},
             {"case": "b", "estimator.variant": "flow_only", "wind.mean_speed_mps": 0.0},
             {"case": "c", "gains.flow.q_px": 1.0, "wind.mean_speed_mps": 0.0},
             {"case": "d", "estimator.variant": "paper", "wind.mean_speed_mps": 3.0},
             {"case": "e", "flight.failsafe.mode": "level", "wind.mean_speed_mps": 0.0},
             {"case": "f", "flight.failsafe.mode": "none", "wind.mean_speed_mps": 3.0},
             {"case": "g", "flight.hold_start_s": 4.0, "wind.mean_speed_mps": 0.0}]
    assert params.noise_groups(conds) == [0, 0, 0, 1, 0, 1, 2]


def test_flat_views_are_the_aggregator_s_numbers():
    """summarize / by_condition / json_view (run --json, summary.json) print
    stats' aggregates: the same value and interval, under flat keys."""
    rng = np.random.default_rng(4)
    rows = []
    for ci in range(2):
        for i, v in enumerate(0.05 * (ci + 1) + 0.01 * rng.standard_normal(12)):
            rows.append({"condition": ci, "rollout": i, "estimator": "paper", "failed": i == 3,
                         "failure_cause": "flyaway" if i == 3 else "", "avg_pos_err_m": float(v),
                         "alt_std_m": float(abs(v) / 10), "max_pos_err_m": float(3 * v)})
    conds = [{"wind.mean_speed_mps": 0.0}, {"wind.mean_speed_mps": 3.0}]
    rs = stats.run_stats(rows, conds)
    obj = summary.json_view(rs, "x")
    for flat, agg in [(obj, rs.overall)] + list(zip(obj["conditions"], rs.conditions)):
        for m in stats.METRICS:
            a = agg["metrics"][m.name]
            assert flat[m.name] == a["value"] and flat[m.name + "_ci95"] == a["ci95"], m.name
        assert flat["n_rollouts"] == agg["n"] and flat["n_failed"] == agg["n_failed"] == agg["failure_causes"]["flyaway"]
    assert obj["alt_std_m"] == pytest.approx(np.sqrt(np.mean([r["alt_std_m"] ** 2 for r in rows if not r["failed"]])))
    assert obj["max_pos_err_m"] == max(r["max_pos_err_m"] for r in rows if not r["failed"])
    assert summary.summarize(rows) == summary.flat(rs.overall)
    assert summary.by_condition(rows, conds) == obj["conditions"]


def test_a_failed_rollout_among_few_leaves_the_factor_an_interval():
    """Four paired flights, one of the variant's failed (its metric NaN, as a failed row's is): the
    bootstrap draws resamples holding only the failed flight (1 in 256), whose ratio is NaN; the
    interval is taken over the others (finite, around the factor, with no warning printed), where
    scipy's own would be [nan, nan].  Of two flights with one failed, a quarter of the resamples are
    NaN: no interval is given rather than one conditioned on most of them."""
    import warnings
    conds = [{"estimator.variant": "paper"}, {"estimator.variant": "flow_only"}]
    ref = np.array([0.10, 0.14, 0.08, 0.12])
    x = np.array([0.21, np.nan, 0.17, 0.25])
    rows = rows_for("paper", ref, 0, noise_group=0) + rows_for("flow_only", x, 1, failed={1}, noise_group=0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        (f,) = stats.variant_factors(rows, conds)
    assert f["paired"] and f["failed"] == [1, 0]
    assert f["factor"] == pytest.approx(np.nanmean(x) / ref.mean())
    lo, hi = f["ci95"]
    assert np.isfinite([lo, hi]).all() and lo <= f["factor"] <= hi
    # every resample's ratio lies between the extreme single-flight ratios' means
    assert 0.17 / 0.14 <= lo and hi <= 0.25 / 0.08
    two = rows_for("paper", ref[:2], 0, noise_group=0) + rows_for("flow_only", x[:2], 1, failed={1}, noise_group=0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        (g,) = stats.variant_factors(two, conds)
    assert g["factor"] == pytest.approx(0.21 / 0.12) and g["ci95"] is None
