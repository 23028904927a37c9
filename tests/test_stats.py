"""Statistics from rows (no simulation): bootstrap intervals against known
distributions, error statistics, the paper's table verdicts, condition tables."""
import numpy as np
import pytest

from reports import stats


def rows_of(values, cond=0, variant="paper", failed=(), extra=None, column="avg_pos_err_m"):
    out = []
    for i, v in enumerate(values):
        r = {"condition": cond, "rollout": i, "estimator": variant, "failed": i in failed,
             "failure_cause": "flyaway" if i in failed else "", column: float(v)}
        r.update(extra or {})
        out.append(r)
    return out


def test_bootstrap_interval_covers_the_true_mean_at_its_nominal_rate():
    """Over 1000 independent samples of 64 from N(0.1, 0.03^2), the 95%
    interval of the mean covers 0.1 at close to 95% (the percentile bootstrap
    runs a point or so low at n = 64: plug-in variance, normal quantiles;
    binomial 3 sigma is +-0.02), and its width matches 2 * 1.96 * sigma / sqrt(n)."""
    rng = np.random.default_rng(12345)
    m = stats.BY_COLUMN["avg_pos_err_m"]
    hits, widths = 0, []
    for _ in range(1000):
        lo, hi = stats.aggregate(rows_of(rng.normal(0.1, 0.03, 64)), m)["ci95"]
        hits += lo <= 0.1 <= hi
        widths.append(hi - lo)
    assert 0.925 <= hits / 1000 <= 0.97
    assert np.mean(widths) == pytest.approx(2 * 1.96 * 0.03 / 8, rel=0.05)


def test_pooled_std_and_failures():
    """alt_std_m pools within-flight variances (rms); failed rollouts are
    counted and excluded, never averaged in."""
    rows = rows_of([0.01, 0.02, 0.03, 99.0], failed={3}, column="alt_std_m")
    agg = stats.aggregate(rows, stats.BY_COLUMN["alt_std_m"])
    assert agg["value"] == pytest.approx(np.sqrt((0.01 ** 2 + 0.02 ** 2 + 0.03 ** 2) / 3))
    assert agg["n"] == 4 and agg["n_failed"] == 1
    lo, hi = agg["ci95"]
    assert 0.01 <= lo <= agg["value"] <= hi <= 0.03 + 1e-12


def test_max_is_the_worst_rollout_without_an_interval():
    agg = stats.aggregate(rows_of([0.1, 0.5, 0.2], column="max_pos_err_m"), stats.BY_COLUMN["max_pos_err_m"])
    assert agg["value"] == 0.5 and agg["ci95"] is None


def test_final_offset_rate_is_in_metres_per_minute():
    """The column is the final horizontal offset over the time flown (m/s); the
    report shows it per minute."""
    rows = rows_of([0.0, 0.0], extra={"final_offset_rate_mps": 0.01})
    agg = stats.aggregate(rows, stats.BY_COLUMN["final_offset_rate_m_per_min"])
    assert agg["value"] == pytest.approx(0.6)
    assert "drift_m_per_min" not in stats.BY_COLUMN


def test_a_pooled_std_gets_an_interval_of_the_pooled_std_never_below_zero():
    """The interval is a percentile bootstrap of the statistic shown (the rms
    of the per-rollout stds), not a t-interval of their plain mean: on a
    skewed sample the t-interval of the mean goes below zero and does not
    contain the rms; the bootstrap interval of the rms is >= 0, inside the
    values' range, and contains it."""
    from scipy import stats as sps
    x = np.array([0.001, 0.0012, 0.0011, 0.3])        # one rollout's altitude wandered
    agg = stats.aggregate(rows_of(x, column="alt_std_m"), stats.BY_COLUMN["alt_std_m"])
    rms = float(np.sqrt(np.mean(x ** 2)))
    assert agg["value"] == pytest.approx(rms)
    lo, hi = agg["ci95"]
    t_lo = x.mean() - sps.t.ppf(0.975, x.size - 1) * x.std(ddof=1) / np.sqrt(x.size)
    assert t_lo < 0                                       # what the old summary printed
    assert x.min() <= lo <= rms <= hi <= x.max()
    ref = sps.bootstrap((x,), lambda v, axis=-1: np.sqrt(np.mean(v ** 2, axis=axis)), n_resamples=stats.N_RESAMPLES,
                        method="percentile", vectorized=True, rng=np.random.default_rng(0)).confidence_interval
    assert [lo, hi] == pytest.approx([ref.low, ref.high])


@pytest.mark.parametrize("metric", [m for m in stats.METRICS if m.interval], ids=lambda m: m.name)
def test_every_interval_lies_in_the_range_of_its_values(metric):
    """Means of fractions stay in [0, 1], pooled stds and rmse >= 0: a
    percentile bootstrap of each metric's own statistic cannot leave the range
    of the per-rollout values (scaled as the metric is)."""
    rng = np.random.default_rng(7)
    x = rng.beta(0.3, 3.0, 6)                            # skewed, in [0, 1], a few rollouts
    agg = stats.aggregate(rows_of(x, column=metric.source), metric)
    lo, hi = agg["ci95"]
    v = metric.scale * x
    assert v.min() - 1e-12 <= lo <= hi <= v.max() + 1e-12
    assert agg["median"] == pytest.approx(np.median(v)) and agg["n_values"] == 6


def test_error_stats_columns():
    s = stats.error_stats(np.array([3.0, 4.0, np.nan, -5.0]))
    assert s == pytest.approx({"rmse": np.sqrt(50 / 3), "mean": 2 / 3, "median": 3.0, "std": np.std([3, 4, -5.0]),
                               "min": -5.0, "max": 4.0})


@pytest.mark.parametrize("op,limit,value,ci,verdict", [
    ("<", 0.1, 0.05, [0.04, 0.06], "holds"), ("<", 0.1, 0.09, [0.08, 0.11], "inconclusive"),
    ("<", 0.1, 0.2, [0.15, 0.25], "fails"), (">", 0.5, 0.3, [0.2, 0.4], "fails"),
    (">", 0.5, 0.8, [0.6, 1.0], "holds"), ("~", 0.15, 0.16, [0.1, 0.2], "holds"),
    ("~", 0.15, 0.01, [0.005, 0.02], "fails"), ("<", 0.3, 0.25, None, "holds"), ("<", 0.3, None, None, "no data"),
])
def test_bound_verdicts(op, limit, value, ci, verdict):
    assert stats.Bound(op, limit).verdict(value, ci) == verdict


def test_paper_table_rows_cells_and_verdicts():
    rng = np.random.default_rng(1)
    cols = {"avg_pos_err_m": 0.04, "max_pos_err_m": 0.2, "alt_std_m": 0.002, "rollpitch_std_deg": 0.8}
    rows = []
    for ci, scale in ((0, 1.0), (1, 10.0)):
        for i in range(32):
            rows.append({"condition": ci, "rollout": i, "estimator": "paper", "failed": False, "failure_cause": "",
                         **{k: v * scale * (1 + 0.1 * rng.standard_normal()) for k, v in cols.items()}})
    per = stats.condition_stats(rows, [{"case": "indoor"}, {"case": "flow_only"}])
    table = stats.paper_table(per)
    assert [r["row"] for r in table] == ["Optical Flow Only (No Altitude Hold)", "Proposed Hybrid System (Indoor)"]
    flow, indoor = table
    assert [c["verdict"] for c in indoor["cells"]] == ["holds"] * 4
    assert [c["bound"] for c in indoor["cells"]] == ["< 0.1 m", "< 0.3 m", "< 0.03 m", "< 1 deg"]
    # flow_only at 10x: 0.4 m average is not > 0.5; 2 m max is > 1.5; 0.02 m and 8 deg are not ~0.15 m, ~2.5 deg
    assert [c["verdict"] for c in flow["cells"]] == ["fails", "holds", "fails", "fails"]


def test_condition_table_groups_variants_by_condition():
    conds = [{"wind.mean_speed_mps": w, "estimator.variant": v} for w in (0.0, 3.0) for v in ("paper", "ekf")]
    rows = []
    for ci, c in enumerate(conds):
        rows += rows_of([0.1 * (ci + 1)] * 3, cond=ci, variant=c["estimator.variant"])
    per = stats.condition_stats(rows, conds)
    t = stats.condition_table(per)
    assert t["columns"] == ["paper", "ekf"] and len(t["rows"]) == 2
    assert t["rows"][1]["condition"] == {"wind.mean_speed_mps": 3.0}
    assert t["rows"][1]["cells"]["ekf"]["value"] == pytest.approx(0.4)
    assert stats.swept_keys(conds) == ["wind.mean_speed_mps"]


def test_condition_table_names_a_case_that_is_its_variant():
    """paper_table's cases: `flow_only` names its variant and varies nothing else; its row is
    "case=flow_only", not an unnamed row (shown as "all"); a case named after its variant beside
    another swept key drops the case."""
    conds = [{"case": "flow_only", "estimator.variant": "flow_only"}, {"case": "indoor", "estimator.variant": "paper"}]
    rows = rows_of([0.2] * 3, cond=0, variant="flow_only") + rows_of([0.05] * 3, cond=1, variant="paper")
    t = stats.condition_table(stats.condition_stats(rows, conds))
    assert [r["condition"] for r in t["rows"]] == [{"case": "flow_only"}, {"case": "indoor"}]
    conds = [{"case": "ekf", "wind.mean_speed_mps": 3.0, "estimator.variant": "ekf"}]
    t = stats.condition_table(stats.condition_stats(rows_of([0.1] * 3, cond=0, variant="ekf"), conds))
    assert t["rows"][0]["condition"] == {"wind.mean_speed_mps": 3.0}


def test_variance_law_recovers_known_exponents():
    """Synthetic rollouts that obey sigma_u^2 = c (R/F)^2 sigma_dphi^2 exactly
    (lognormal scatter): the pixel fit finds b = 1 and c (pixels from the
    camera's height, 4 cm below the CG's), and in metric units f cancels
    (sigma_v^2 ~ sigma_dphi^2 alone, b = 1 there with R^2 near 1)."""
    rng = np.random.default_rng(3)
    rows, conds = [], []
    for ci, (binning, noise) in enumerate((b, n) for b in (2, 4, 8) for n in (1.0, 10.0, 30.0)):
        conds.append({"camera.binning": binning, "imu.noise_scale": noise})
        f_px, dt, h = 2666.7 / binning, 0.01, 1.0
        for r in range(16):
            var_att = 1e-8 * noise ** 2 * np.exp(0.1 * rng.standard_normal())
            var_u = 0.05 * f_px ** 2 * var_att * np.exp(0.05 * rng.standard_normal())
            var_v = var_u * (h / (f_px * dt)) ** 2
            rows.append({"condition": ci, "rollout": r, "failed": False, "dframe_att_var_rad2": var_att,
                         "vel_est_rmse_mps": float(np.sqrt(var_v)), "f_px": f_px, "frame_dt_s": dt,
                         "alt_mean_m": h + 0.04, "camera_z_b_m": -0.04})
    rows.append(dict(rows[0], failed=True, vel_est_rmse_mps=float("nan")))
    law = stats.variance_law(rows, conds)
    assert law["n_points"] == 144
    px, met, att = law["pixel"], law["metric"], law["metric_attitude_only"]
    assert px["b_ci95"][0] < 1.0 < px["b_ci95"][1] and px["r2"] > 0.99
    # the constant: converting with the CG's height would overstate sigma_u^2 by (1.04/1)^2, +8%
    assert abs(px["a"] - np.log(0.05)) < 0.02
    assert att["b_ci95"][0] < 1.0 < att["b_ci95"][1] and att["r2"] > 0.99
    assert met["r2"] < att["r2"]     # adding (R/F)^2 to the metric regressor only adds scatter
    assert len(law["per_condition"]) == 9


@pytest.mark.parametrize("b_true", [0.5, 1.0])
def test_drift_law_recovers_the_exponent(b_true):
    """Synthetic rollouts whose error grows as a T^b (lognormal scatter): the fit finds b inside
    its interval, failed rollouts are counted per hold time and left out of the fit."""
    rng = np.random.default_rng(7)
    rows = []
    for T in (8.0, 30.0, 60.0, 120.0):
        for r in range(32):
            rows.append({"estimator": "paper", "hold_s": T, "failed": False, "failure_cause": "",
                         "final_pos_err_m": 0.02 * T ** b_true * np.exp(0.3 * rng.standard_normal())})
        rows.append({"estimator": "paper", "hold_s": T, "failed": True, "failure_cause": "failsafe_land",
                     "final_pos_err_m": float("nan")})
    law = stats.drift_law(rows)
    fit = law["variants"]["paper"]["fit"]
    assert fit["n"] == 128 and fit["b_ci95"][0] < b_true < fit["b_ci95"][1]
    assert fit["b_ci95"][1] - fit["b_ci95"][0] < 0.2
    per = law["variants"]["paper"]["per_hold"]
    assert [p["hold_s"] for p in per] == [8.0, 30.0, 60.0, 120.0]
    assert all(p["outcomes"] == {"held": 32, "failsafe": 1, "crash": 0, "flyaway": 0} for p in per)


def _track_rows(p_tracked, frames_per_bin, n=40, cond=0, seed=0, **extra):
    """Rows whose tracking histograms draw each bin's tracked frames as Binomial(frames, p(bin))."""
    rng = np.random.default_rng(seed)
    rows = []
    for i in range(n):
        nb = np.asarray(frames_per_bin)
        ok = rng.binomial(nb, np.asarray(p_tracked))
        used = ok + rng.binomial(nb - ok, 0.5)         # half the lost frames used though wrong
        rows.append({"condition": cond, "rollout": i, "estimator": "paper", "failed": False, "failure_cause": "",
                     "flow_track_n": nb.tolist(), "flow_track_ok": ok.tolist(), "flow_track_used": used.tolist(), "flow_track_bin_px": 0.5,
                     "flow_track_abs_px": 0.5, "flow_track_rel": 0.1,
                     "alt_sp_m": 1.0, "camera_z_b_m": -0.04, "f_px": 667.0, "frame_dt_s": 0.01, "max_flow_px": 8.0,
                     **extra})
    return rows


def test_flow_ceiling_finds_the_bin_where_tracking_is_lost():
    """Synthetic histograms: frames in every bin up to 12 px/frame, tracked with p = 0.98 below
    7.5 px and 0.1 from there.  The ceiling is 7.5 px/frame ("measured"), its bootstrap interval
    is that bin, and at 0.96 m, 100 Hz, f = 667 px it is 7.5 x 0.96 x 100 / 667 m/s.  A condition
    that never flew past 3 px is a lower bound (>= 3.5 px); one whose slowest judged bin is lost
    an upper bound.  Rows read back from Parquet (JSON text) give the same answer."""
    import json
    nb = np.zeros(48, int)
    nb[:24] = 5                                       # 40 rollouts x 5 frames = 200 a bin, 0 .. 12 px
    p = np.where(np.arange(48) < 15, 0.98, 0.1)
    rows = _track_rows(p, nb)
    slow = np.zeros(48, int)
    slow[:7] = 5
    rows += _track_rows(p, slow, cond=1, seed=1)
    fast = np.zeros(48, int)
    fast[20:24] = 5
    rows += _track_rows(p, fast, cond=2, seed=2)
    conds = [{"wind.mean_speed_mps": v} for v in (4.0, 0.0, 6.0)]
    c0, c1, c2 = stats.flow_ceiling(rows, conds)
    assert (c0["ceiling_px"], c0["bound"], c0["ceiling_px_ci95"]) == (7.5, "measured", [7.5, 7.5])
    assert c0["ceiling_px_between"] == [7.5, 7.5] and c1["ceiling_px_between"] is None
    assert c0["ceiling_mps"] == pytest.approx(7.5 * 0.96 * 100 / 667.0)
    assert c0["design_ceiling_mps"] == pytest.approx(8.0 * 0.96 * 100 / 667.0)
    assert c0["tracked_below"] == pytest.approx(0.98, abs=0.01) and c0["frames_beyond"] == pytest.approx(9 / 24)
    tot = lambda k: np.sum([r[k] for r in rows if r["condition"] == 0], 0)[15:]
    assert c0["wrong_used_beyond"] == pytest.approx((tot("flow_track_used") - tot("flow_track_ok")).sum() / tot("flow_track_n").sum())
    assert 0.35 < c0["wrong_used_beyond"] < 0.55 and c1["wrong_used_beyond"] is None
    assert (c1["ceiling_px"], c1["bound"]) == (3.5, "lower")
    assert (c2["ceiling_px"], c2["bound"]) == (10.0, "upper")
    for r in rows:
        for k in ("flow_track_n", "flow_track_ok", "flow_track_used"):
            r[k] = json.dumps(r[k])
    assert [c["ceiling_px"] for c in stats.flow_ceiling(rows, conds)] == [7.5, 3.5, 10.0]
    # too few frames to judge a bin: it is skipped, not read as lost
    thin = _track_rows(np.where(np.arange(48) < 10, 0.98, 0.0), np.where(np.arange(48) < 24, 5, 0), n=5)
    assert stats.flow_ceiling(thin, conds[:1])[0]["bound"] == "lower"
