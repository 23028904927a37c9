"""Monte Carlo statistics from rollout rows: per-condition aggregates with 95%
bootstrap intervals, estimate-error statistics, the paper's table with its
bounds, and error-vs-condition tables.  Rows only; never runs the simulator.
Failed rollouts are counted in every aggregate and excluded from its value."""
from __future__ import annotations

import dataclasses
import math
from typing import Any, Callable, Iterable

import numpy as np
from scipy import stats

N_RESAMPLES = 2000


def _mean(x, axis=-1):
    return np.mean(x, axis=axis)


def _rms(x, axis=-1):
    return np.sqrt(np.mean(np.square(x), axis=axis))


def _max(x, axis=-1):
    return np.max(x, axis=axis)


@dataclasses.dataclass(frozen=True)
class Metric:
    """How a per-rollout column aggregates over a condition's rollouts."""
    column: str
    label: str
    unit: str
    stat: Callable          # over rollouts, vectorised along `axis`
    how: str                # what the aggregate is, in words
    bootstrap: bool = True  # False for extremes (a bootstrap of the max is not an interval)


METRICS: tuple[Metric, ...] = (
    Metric("avg_pos_err_m", "avg position error (x,y)", "m", _mean, "mean over rollouts of the hold-phase mean"),
    Metric("max_pos_err_m", "max position error", "m", _max, "largest over rollouts of the hold-phase maximum", False),
    Metric("alt_std_m", "altitude std dev", "m", _rms, "within-flight std, pooled (rms) over rollouts"),
    Metric("rollpitch_std_deg", "roll/pitch std dev", "deg", _rms, "larger of roll and pitch std, pooled over rollouts"),
    Metric("vel_est_rmse_mps", "velocity estimate rmse", "m/s", _rms, "pooled over rollouts"),
    Metric("pos_est_rmse_m", "dead-reckoned position rmse", "m", _rms, "pooled over rollouts"),
    Metric("alt_est_rmse_m", "height estimate rmse", "m", _rms, "pooled over rollouts"),
    Metric("att_est_rmse_deg", "roll/pitch estimate rmse", "deg", _rms, "pooled over rollouts"),
    Metric("drift_m_per_min", "dead-reckoning drift", "m/min", _mean, "final distance from the setpoint per minute flown"),
    Metric("camera_on_frac", "camera gated on", "-", _mean, "fraction of frames inside the altitude gate"),
    Metric("flow_quality_mean", "flow quality", "-", _mean, "mean over frames"),
)
BY_COLUMN = {m.column: m for m in METRICS}


def _values(rows: list[dict[str, Any]], column: str) -> np.ndarray:
    """The column over the rows that flew to the end (finite values only)."""
    out = []
    for r in rows:
        if r["failed"]:
            continue
        v = r.get(column) if column != "drift_m_per_min" else _drift_m_per_min(r)
        if v is not None and math.isfinite(v):
            out.append(float(v))
    return np.asarray(out, np.float64)


def _drift_m_per_min(r: dict[str, Any]) -> float | None:
    v = r.get("drift_mps")
    return None if v is None else 60.0 * float(v)


def aggregate(rows: Iterable[dict[str, Any]], metric: Metric, n_resamples: int = N_RESAMPLES) -> dict[str, Any]:
    """{value, ci95, n, n_failed} of one metric over rows; ci95 is a 95%
    percentile bootstrap interval (scipy.stats.bootstrap, seeded), None for
    extremes or fewer than 2 values."""
    rows = list(rows)
    x = _values(rows, metric.column)
    out = {"value": None, "ci95": None, "n": len(rows), "n_failed": sum(bool(r["failed"]) for r in rows)}
    if x.size == 0:
        return out
    out["value"] = float(metric.stat(x))
    if metric.bootstrap and x.size >= 2 and np.ptp(x) > 0:
        res = stats.bootstrap((x,), metric.stat, n_resamples=n_resamples, method="percentile", vectorized=True,
                              rng=np.random.default_rng(0))
        out["ci95"] = [float(res.confidence_interval.low), float(res.confidence_interval.high)]
    elif metric.bootstrap and x.size >= 2:
        out["ci95"] = [out["value"], out["value"]]
    return out


def rows_by_condition(rows: Iterable[dict[str, Any]], n_conditions: int) -> list[list[dict[str, Any]]]:
    """The rows of each condition index 0..n_conditions-1, each list sorted by
    rollout: the one grouping every aggregate, table and the gate use."""
    out: list[list[dict[str, Any]]] = [[] for _ in range(n_conditions)]
    for r in rows:
        out[r["condition"]].append(r)
    for rs in out:
        rs.sort(key=lambda r: r["rollout"])
    return out


def error_stats(x: np.ndarray) -> dict[str, float | None]:
    """The columns trajectory-evaluation tools print (evo's APE): rmse, mean,
    median, std, min, max of a set of errors."""
    x = np.asarray(x, np.float64)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return {k: None for k in ("rmse", "mean", "median", "std", "min", "max")}
    return {"rmse": float(np.sqrt(np.mean(x ** 2))), "mean": float(x.mean()), "median": float(np.median(x)),
            "std": float(x.std()), "min": float(x.min()), "max": float(x.max())}


def condition_stats(rows: list[dict[str, Any]], conditions: list[dict[str, Any]],
                    metrics: Iterable[Metric] = METRICS) -> list[dict[str, Any]]:
    """Per condition: its values, N, failures by cause, every metric's aggregate,
    and the rollouts' estimate errors as error_stats."""
    metrics = list(metrics)
    out = []
    for (ci, values), rs in zip(enumerate(conditions), rows_by_condition(rows, len(conditions))):
        causes: dict[str, int] = {}
        for r in rs:
            if r["failed"]:
                causes[r["failure_cause"]] = causes.get(r["failure_cause"], 0) + 1
        item = {"condition": ci, "values": values, "estimator": rs[0]["estimator"] if rs else None,
                "n": len(rs), "n_failed": sum(causes.values()), "failure_causes": causes,
                "metrics": {m.column: aggregate(rs, m) for m in metrics},
                "estimate_errors": {k: error_stats(_values(rs, k))
                                    for k in ("vel_est_rmse_mps", "pos_est_rmse_m", "alt_est_rmse_m", "att_est_rmse_deg")}}
        out.append(item)
    return out


# ---- the paper's table -----------------------------------------------------

@dataclasses.dataclass(frozen=True)
class Bound:
    """A claim of the paper's table: value `op` limit, op in <, >, ~ (~: within
    a factor of 2 either way, our reading of the paper's "about")."""
    op: str
    limit: float

    def text(self, unit: str) -> str:
        return f"{self.op} {self.limit:g} {unit}".replace("~ ", "~ ")

    def verdict(self, value: float | None, ci: list[float] | None) -> str:
        """'holds', 'fails' or 'inconclusive' (the interval straddles the bound)."""
        if value is None:
            return "no data"
        lo, hi = ci if ci else (value, value)
        if self.op == "<":
            return "holds" if hi < self.limit else ("fails" if lo >= self.limit else "inconclusive")
        if self.op == ">":
            return "holds" if lo > self.limit else ("fails" if hi <= self.limit else "inconclusive")
        a, b = self.limit / 2, self.limit * 2
        return "holds" if a <= lo and hi <= b else ("fails" if hi < a or lo > b else "inconclusive")


PAPER_COLUMNS = ("avg_pos_err_m", "max_pos_err_m", "alt_std_m", "rollpitch_std_deg")
# (row title, case name in scenarios/paper_table.toml, bounds by column)
PAPER_ROWS = (
    ("Optical Flow Only (No Altitude Hold)", "flow_only",
     (Bound(">", 0.5), Bound(">", 1.5), Bound("~", 0.15), Bound("~", 2.5))),
    ("Proposed Hybrid System (Indoor)", "indoor",
     (Bound("<", 0.1), Bound("<", 0.3), Bound("<", 0.03), Bound("<", 1.0))),
    ("Proposed Hybrid System (Outdoor, Calm)", "outdoor_calm",
     (Bound("<", 0.15), Bound("<", 0.4), Bound("<", 0.04), Bound("<", 1.5))),
)


def paper_table(per_condition: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The seed's table from condition_stats of a paper_table sweep: each cell
    the measured value, its interval, the paper's bound and the verdict.  A row
    whose case is not in the sweep is left out."""
    by_case = {c["values"].get("case"): c for c in per_condition}
    out = []
    for title, case, bounds in PAPER_ROWS:
        c = by_case.get(case)
        if c is None:
            continue
        cells = []
        for col, bound in zip(PAPER_COLUMNS, bounds):
            agg = c["metrics"][col]
            m = BY_COLUMN[col]
            cells.append({"column": col, "label": m.label, "unit": m.unit, "value": agg["value"], "ci95": agg["ci95"],
                          "bound": bound.text(m.unit), "verdict": bound.verdict(agg["value"], agg["ci95"])})
        out.append({"row": title, "case": case, "n": c["n"], "n_failed": c["n_failed"], "cells": cells})
    return out


# ---- error-vs-condition tables ---------------------------------------------

def swept_keys(conditions: list[dict[str, Any]]) -> list[str]:
    """Condition keys that take more than one value (the estimator aside)."""
    keys: dict[str, set] = {}
    for v in conditions:
        for k, x in v.items():
            keys.setdefault(k, set()).add(repr(x))
    return [k for k, s in keys.items() if len(s) > 1 and k != "estimator.variant"]


def condition_table(per_condition: list[dict[str, Any]], metric: str = "avg_pos_err_m") -> dict[str, Any]:
    """One row per condition (its values without the estimator), one column
    group per estimator variant: {columns: [variant], rows: [{condition,
    cells: {variant: aggregate}}]}."""
    variants: list[str] = []
    rows: dict[tuple, dict[str, Any]] = {}
    for c in per_condition:
        v = c["estimator"]
        if v not in variants:
            variants.append(v)
        key_vals = {k: x for k, x in c["values"].items() if k not in ("estimator.variant",)}
        if "case" in key_vals and key_vals["case"] == v:
            key_vals.pop("case")   # a case that only names the variant
        key = tuple(sorted((k, repr(x)) for k, x in key_vals.items()))
        row = rows.setdefault(key, {"condition": key_vals, "cells": {}})
        row["cells"][v] = dict(c["metrics"][metric], n=c["n"], n_failed=c["n_failed"])
    return {"metric": metric, "columns": variants, "rows": list(rows.values())}


# ---- the variance law --------------------------------------------------------

def _loglog_fit(x: np.ndarray, y: np.ndarray) -> dict[str, Any]:
    """OLS of log y on log x: slope b with its 95% interval (Student t), a, R^2."""
    ok = (x > 0) & (y > 0) & np.isfinite(x) & np.isfinite(y)
    lx, ly = np.log(x[ok]), np.log(y[ok])
    if lx.size < 3 or np.ptp(lx) == 0:
        return {"n": int(lx.size), "b": None, "b_ci95": None, "a": None, "r2": None}
    r = stats.linregress(lx, ly)
    h = float(stats.t.ppf(0.975, lx.size - 2)) * r.stderr
    return {"n": int(lx.size), "b": float(r.slope), "b_ci95": [float(r.slope - h), float(r.slope + h)],
            "a": float(r.intercept), "r2": float(r.rvalue ** 2)}


def variance_law(rows: list[dict[str, Any]], conditions: list[dict[str, Any]]) -> dict[str, Any]:
    """The paper's sigma^2_v ~ (R/F)^2 sigma^2_dphi over a sweep, per rollout.

    (R/F): the image's pixels per radian, f_px.  sigma^2_dphi: the variance of
    the true roll/pitch change between frames (dframe_att_var_rad2).
    sigma^2_v: the horizontal velocity estimate's mean square error; in pixel
    units sigma^2_u = sigma^2_v (f_px dt / h)^2, the flow error per frame that
    it corresponds to (v = u h / (f dt)).  Three fits of log-log lines:
    ``pixel`` (sigma^2_u on x), ``metric`` (sigma^2_v on x) and
    ``metric_attitude_only`` (sigma^2_v on sigma^2_dphi, where f cancels).
    Also per condition the geometric means, to show where the law bends."""
    pts = []
    for r in rows:
        if r["failed"]:
            continue
        need = ("dframe_att_var_rad2", "vel_est_rmse_mps", "f_px", "frame_dt_s", "alt_mean_m")
        vals = [r.get(k) for k in need]
        if any(v is None or not math.isfinite(v) for v in vals):
            continue
        var_att, vel_rmse, f_px, dt, h = vals
        var_v = vel_rmse ** 2
        pts.append({"condition": r["condition"], "x": f_px ** 2 * var_att, "var_att": var_att,
                    "var_v": var_v, "var_u": var_v * (f_px * dt / h) ** 2, "f_px": f_px})
    col = lambda k: np.array([p[k] for p in pts], np.float64)
    out: dict[str, Any] = {"n_points": len(pts)}
    if not pts:
        return out | {"pixel": _loglog_fit(np.array([]), np.array([])), "metric": None, "metric_attitude_only": None,
                      "per_condition": [], "points": []}
    out["pixel"] = _loglog_fit(col("x"), col("var_u"))
    out["metric"] = _loglog_fit(col("x"), col("var_v"))
    out["metric_attitude_only"] = _loglog_fit(col("var_att"), col("var_v"))
    per = []
    for ci, values in enumerate(conditions):
        ps = [p for p in pts if p["condition"] == ci]
        if ps:
            g = lambda k: float(np.exp(np.mean(np.log([p[k] for p in ps]))))
            per.append({"condition": ci, "values": values, "n": len(ps), "x": g("x"), "var_u": g("var_u"),
                        "var_v": g("var_v"), "var_att": g("var_att"), "f_px": ps[0]["f_px"]})
    out["per_condition"] = per
    out["points"] = pts
    return out
