"""Per-condition summaries of rollout rows, and their text and Markdown tables.

Reads rows only; never runs the simulator.  Failed rollouts are counted, and
excluded from every average (never averaged in silently).
"""
from __future__ import annotations

import math
from typing import Any, Iterable

import numpy as np
from scipy import stats

# The seed's four columns, then estimate errors.
SEED_METRICS = ("avg_pos_err_m", "max_pos_err_m", "alt_std_m", "rollpitch_std_deg")
EST_METRICS = ("vel_est_rmse_mps", "pos_est_rmse_m", "alt_est_rmse_m", "att_est_rmse_deg", "yaw_est_rmse_deg")
POOLED_STD = ("alt_std_m", "rollpitch_std_deg", "roll_std_deg", "pitch_std_deg")


def _ci95(x: np.ndarray) -> list[float] | None:
    """Student-t 95% interval of the mean, or None below 2 samples."""
    if x.size < 2:
        return None
    m, se = float(x.mean()), float(x.std(ddof=1) / math.sqrt(x.size))
    h = float(stats.t.ppf(0.975, x.size - 1)) * se
    return [m - h, m + h]


def summarize(rows: Iterable[dict[str, Any]]) -> dict[str, Any]:
    """One summary over rows.

    avg_pos_err_m: mean over rollouts of each hold-phase mean error;
    max_pos_err_m: the largest hold-phase error of any rollout (worst case),
      with max_pos_err_m_mean the mean of the per-rollout maxima;
    *_std_*: pooled within-flight std, sqrt(mean over rollouts of variance).
    """
    rows = list(rows)
    ok = [r for r in rows if not r["failed"]]
    out: dict[str, Any] = {"n_rollouts": len(rows), "n_failed": len(rows) - len(ok)}
    causes: dict[str, int] = {}
    for r in rows:
        if r["failed"]:
            causes[r["failure_cause"]] = causes.get(r["failure_cause"], 0) + 1
    out["failure_causes"] = causes
    col = lambda k: np.array([r[k] for r in ok], dtype=np.float64)
    if not ok:
        for k in SEED_METRICS + EST_METRICS:
            out[k] = None
        return out
    out["avg_pos_err_m"] = float(col("avg_pos_err_m").mean())
    out["avg_pos_err_m_ci95"] = _ci95(col("avg_pos_err_m"))
    out["max_pos_err_m"] = float(col("max_pos_err_m").max())
    out["max_pos_err_m_mean"] = float(col("max_pos_err_m").mean())
    out["max_pos_err_m_mean_ci95"] = _ci95(col("max_pos_err_m"))
    for k in POOLED_STD:
        out[k] = float(np.sqrt(np.mean(col(k) ** 2)))
    out["alt_std_m_ci95"] = _ci95(col("alt_std_m"))
    out["rollpitch_std_deg_ci95"] = _ci95(col("rollpitch_std_deg"))
    for k in EST_METRICS:
        out[k] = float(np.sqrt(np.mean(col(k) ** 2)))
    out["alt_mean_m"] = float(col("alt_mean_m").mean())
    return out


def by_condition(rows: list[dict[str, Any]], conditions: list[dict[str, Any]]) -> list[dict[str, Any]]:
    out = []
    for ci, values in enumerate(conditions):
        s = summarize(r for r in rows if r["condition"] == ci)
        out.append({"condition": ci, **{"values": values}, **s})
    return out


def _fmt(v, nd=3):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return f"{v:.{nd}f}"


def table_rows(overall: dict[str, Any], per_cond: list[dict[str, Any]]) -> tuple[list[str], list[list[str]]]:
    head = ["condition", "n", "failed", "avg pos err m", "max pos err m", "alt std m", "roll/pitch std deg",
            "vel est rmse m/s", "alt est rmse m"]
    body = []
    items = per_cond if len(per_cond) > 1 else []
    for s in items + [dict(overall, values={"all": ""})]:
        name = ", ".join(f"{k}={v}" for k, v in s["values"].items()) if s["values"] else "-"
        body.append([name if name != "all=" else "all", str(s["n_rollouts"]), str(s["n_failed"]),
                     _fmt(s.get("avg_pos_err_m")), _fmt(s.get("max_pos_err_m")), _fmt(s.get("alt_std_m"), 4),
                     _fmt(s.get("rollpitch_std_deg")), _fmt(s.get("vel_est_rmse_mps")), _fmt(s.get("alt_est_rmse_m"), 4)])
    return head, body


def text_table(overall, per_cond) -> str:
    head, body = table_rows(overall, per_cond)
    w = [max(len(h), *(len(r[i]) for r in body)) for i, h in enumerate(head)]
    line = lambda cells: "  ".join(c.rjust(w[i]) if i else c.ljust(w[i]) for i, c in enumerate(cells))
    return "\n".join([line(head), line(["-" * x for x in w])] + [line(r) for r in body])


def markdown_table(overall, per_cond) -> str:
    head, body = table_rows(overall, per_cond)
    md = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    md += ["| " + " | ".join(c.replace("|", "\\|") for c in r) + " |" for r in body]
    return "\n".join(md)


def markdown_report(name: str, description: str, overall, per_cond) -> str:
    causes = ", ".join(f"{k}: {v}" for k, v in overall.get("failure_causes", {}).items()) or "none"
    return "\n".join([
        f"# {name}", "", description, "",
        f"{overall['n_rollouts']} rollouts, {overall['n_failed']} failed ({causes}); failed rollouts are excluded from the averages.",
        "", markdown_table(overall, per_cond), "",
        "Position error is horizontal, from the setpoint, over the hold phase, from the true state.",
        "Max pos err is the worst rollout's; std columns pool the within-flight variance of all rollouts.", ""])


def _ratio_of_means(a, b, axis=-1):
    return np.nanmean(a, axis) / np.nanmean(b, axis)


def variant_factors(rows: list[dict[str, Any]], conditions: list[dict[str, Any]], reference: str = "paper",
                    metric: str = "avg_pos_err_m", n_resamples: int = 2000) -> list[dict[str, Any]]:
    """Ratio of each variant's mean `metric` to the reference variant's, for
    conditions that differ only in the estimator, with a 95% percentile
    bootstrap interval (scipy.stats.bootstrap).  Failed rollouts are excluded
    from the means and counted.  Where both variants flew the same noise
    draws (rows' `noise_group` and `rollout` match: common random numbers),
    the bootstrap resamples the flight pairs (``paired``); otherwise it
    resamples each variant's rollouts on their own."""
    def group_key(ci):
        return tuple(sorted((k, repr(v)) for k, v in conditions[ci].items() if k not in ("case", "estimator.variant")))

    def flights(rs):
        return {(r.get("noise_group"), r["rollout"]): (np.nan if r["failed"] else float(r[metric])) for r in rs}

    groups: dict[tuple, dict[str, list[dict]]] = {}
    for r in rows:
        groups.setdefault(group_key(r["condition"]), {}).setdefault(r["estimator"], []).append(r)
    out = []
    for key, by_variant in groups.items():
        if reference not in by_variant:
            continue
        ref = flights(by_variant[reference])
        for name, rs in sorted(by_variant.items()):
            if name == reference:
                continue
            got = flights(rs)
            paired = None not in {g for g, _ in got} and got.keys() == ref.keys()
            order = sorted(ref) if paired else None
            x = np.array([got[k] for k in order] if paired else list(got.values()), np.float64)
            y = np.array([ref[k] for k in order] if paired else list(ref.values()), np.float64)
            item = {"variant": name, "reference": reference, "metric": metric, "condition": dict((k, v) for k, v in key),
                    "n": [len(rs), len(by_variant[reference])],
                    "failed": [sum(r["failed"] for r in rs), sum(r["failed"] for r in by_variant[reference])],
                    "paired": paired, "factor": None, "ci95": None}
            nx, ny = np.isfinite(x).sum(), np.isfinite(y).sum()
            if nx and ny and np.nanmean(y) > 0:
                item["factor"] = float(_ratio_of_means(x, y))
                if nx > 1 and ny > 1:
                    data = (x, y) if paired else (x[np.isfinite(x)], y[np.isfinite(y)])
                    res = stats.bootstrap(data, _ratio_of_means, paired=paired, n_resamples=n_resamples,
                                          method="percentile", vectorized=True, rng=np.random.default_rng(0))
                    item["ci95"] = [float(res.confidence_interval.low), float(res.confidence_interval.high)]
            out.append(item)
    return out


def factor_lines(factors: list[dict[str, Any]]) -> list[str]:
    lines = []
    for f in factors:
        if f["factor"] is None:
            continue
        ci = f" (95% CI {f['ci95'][0]:.2f} to {f['ci95'][1]:.2f})" if f["ci95"] else ""
        cond = ", ".join(f"{k}={v}" for k, v in f["condition"].items())
        ci = ci and (ci[:-1] + ", paired)" if f.get("paired") else ci)
        lines.append(f"{f['variant']} / {f['reference']} {f['metric']}: {f['factor']:.2f}x{ci}; failed "
                     f"{f['failed'][0]}/{f['n'][0]} vs {f['failed'][1]}/{f['n'][1]}" + (f" [{cond}]" if cond else ""))
    return lines
