"""Summaries and comparisons from rows alone (no simulation)."""
import numpy as np
import pytest

from reports import summary


def rows_for(variant, values, cond, failed=()):
    return [{"condition": cond, "estimator": variant, "avg_pos_err_m": float(v), "failed": i in failed,
             "failure_cause": "flyaway" if i in failed else ""} for i, v in enumerate(values)]


def test_variant_factor_and_its_bootstrap_interval():
    rng = np.random.default_rng(1)
    paper = 0.1 + 0.02 * rng.standard_normal(200)
    flow = 0.5 + 0.1 * rng.standard_normal(200)
    rows = rows_for("paper", paper, 0) + rows_for("flow_only", flow, 1, failed={3, 7})
    conds = [{"estimator.variant": "paper"}, {"estimator.variant": "flow_only"}]
    (f,) = summary.variant_factors(rows, conds)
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
    fs = {f["condition"]["wind.mean_speed_mps"]: f["factor"] for f in summary.variant_factors(rows, conds)}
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
