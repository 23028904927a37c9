"""Monte Carlo statistics from rollout rows: the one aggregator.

Every figure that `harness run` (text and --json), `harness sweep`,
summary.json, report.html and its tables print comes from here: per group of
rollouts (a condition, or all of a run) each metric's aggregate by the
statistic its column calls for (:data:`METRICS`) with a 95% percentile
bootstrap interval of that same statistic; the paired factors between
estimator variants; the paper's table with its bounds; error-vs-condition
tables; the variance law.  :func:`run_stats` computes a run's aggregates once,
for everything that shows them.  Rows only; never runs the simulator.
Failed rollouts are counted in every aggregate and excluded from its value."""
from __future__ import annotations

import dataclasses
import json
import math
import warnings
from typing import Any, Callable, Iterable

import numpy as np
from scipy import stats

from harness.experiment import rundir

N_RESAMPLES = 2000


def _mean(x, axis=-1):
    return np.mean(x, axis=axis)


def _rms(x, axis=-1):
    return np.sqrt(np.mean(np.square(x), axis=axis))


def _max(x, axis=-1):
    return np.max(x, axis=axis)


@dataclasses.dataclass(frozen=True)
class Metric:
    """How a per-rollout column aggregates over a group's rollouts.

    name: the aggregate's key; column: the rows' column it reads (default:
    name), times `scale`; stat: the statistic over rollouts (vectorised along
    `axis`), which the interval is a percentile bootstrap of; interval: False
    for extremes (a bootstrap of the max is not an interval)."""
    name: str
    label: str
    unit: str
    stat: Callable
    how: str
    interval: bool = True
    column: str = ""
    scale: float = 1.0

    @property
    def source(self) -> str:
        return self.column or self.name


POOLED = "within-flight std, pooled over rollouts: the rms of the per-rollout stds"
METRICS: tuple[Metric, ...] = (
    Metric("avg_pos_err_m", "avg position error (x,y)", "m", _mean, "mean over rollouts of the hold-phase mean"),
    Metric("max_pos_err_m", "max position error", "m", _max, "largest over rollouts of the hold-phase maximum", False),
    Metric("max_pos_err_m_mean", "mean of the max position errors", "m", _mean,
           "mean over rollouts of the hold-phase maximum", column="max_pos_err_m"),
    Metric("alt_std_m", "altitude std dev", "m", _rms, POOLED),
    Metric("rollpitch_std_deg", "roll/pitch std dev", "deg", _rms,
           "larger of roll and pitch std per rollout, pooled (rms) over rollouts"),
    Metric("roll_std_deg", "roll std dev", "deg", _rms, POOLED),
    Metric("pitch_std_deg", "pitch std dev", "deg", _rms, POOLED),
    Metric("alt_mean_m", "mean altitude", "m", _mean, "mean over rollouts of the hold-phase mean height"),
    Metric("vel_est_rmse_mps", "velocity estimate rmse", "m/s", _rms, "per-rollout rmse, pooled (rms) over rollouts"),
    Metric("pos_est_rmse_m", "dead-reckoned position rmse", "m", _rms, "per-rollout rmse, pooled (rms) over rollouts"),
    Metric("alt_est_rmse_m", "height estimate rmse", "m", _rms, "per-rollout rmse, pooled (rms) over rollouts"),
    Metric("att_est_rmse_deg", "roll/pitch estimate rmse", "deg", _rms, "per-rollout rmse, pooled (rms) over rollouts"),
    Metric("yaw_est_rmse_deg", "yaw estimate rmse", "deg", _rms, "per-rollout rmse, pooled (rms) over rollouts"),
    Metric("final_offset_rate_m_per_min", "final offset / flight time", "m/min", _mean,
           "mean over rollouts of the final horizontal distance from the setpoint divided by the time flown",
           column="final_offset_rate_mps", scale=60.0),
    Metric("camera_on_frac", "camera gated on", "-", _mean, "mean over rollouts of the fraction of frames inside "
           "the altitude gate"),
    Metric("flow_quality_mean", "flow quality", "-", _mean, "mean over rollouts of the mean over frames"),
)
BY_COLUMN = {m.name: m for m in METRICS}
ESTIMATE_ERRORS = ("vel_est_rmse_mps", "pos_est_rmse_m", "alt_est_rmse_m", "att_est_rmse_deg")


def column_values(rows: Iterable[dict[str, Any]], column: str, scale: float = 1.0) -> np.ndarray:
    """The column over the rows that flew to the end (finite values only)."""
    out = []
    for r in rows:
        if r["failed"]:
            continue
        v = r.get(column)
        if v is not None and math.isfinite(v):
            out.append(scale * float(v))
    return np.asarray(out, np.float64)


def aggregate(rows: Iterable[dict[str, Any]], metric: Metric, n_resamples: int = N_RESAMPLES) -> dict[str, Any]:
    """{value, ci95, median, n, n_values, n_failed} of one metric over rows.
    value: metric.stat over the finished rollouts' values; ci95: a 95%
    percentile bootstrap interval of that same statistic (scipy.stats.bootstrap,
    seeded), so it lies within the values' range (a pooled std's interval is
    >= 0); None for extremes or fewer than 2 values.  median: the median of
    the per-rollout values, beside the statistic."""
    rows = list(rows)
    x = column_values(rows, metric.source, metric.scale)
    out = {"value": None, "ci95": None, "median": None, "n": len(rows), "n_values": int(x.size),
           "n_failed": sum(bool(r["failed"]) for r in rows)}
    if x.size == 0:
        return out
    out["value"] = float(metric.stat(x))
    out["median"] = float(np.median(x))
    if metric.interval and x.size >= 2 and np.ptp(x) > 0:
        res = stats.bootstrap((x,), metric.stat, n_resamples=n_resamples, method="percentile", vectorized=True,
                              rng=np.random.default_rng(0))
        out["ci95"] = [float(res.confidence_interval.low), float(res.confidence_interval.high)]
    elif metric.interval and x.size >= 2:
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


def outcome_counts(rows: Iterable[dict[str, Any]]) -> dict[str, int]:
    """{held, failsafe, crash, flyaway: count} of rows (rundir.outcome of each failed row's cause)."""
    out = dict.fromkeys(rundir.OUTCOMES, 0)
    for r in rows:
        out[rundir.outcome(r["failure_cause"] if r["failed"] else "")] += 1
    return out


def outcome_text(counts: dict[str, int]) -> str:
    """'held 250, failsafe 4, crash 0, flyaway 2'."""
    return ", ".join(f"{k} {v}" for k, v in counts.items())


def group_stats(rows: Iterable[dict[str, Any]], metrics: Iterable[Metric] = METRICS) -> dict[str, Any]:
    """One group of rollouts: N, failures by cause, every metric's aggregate,
    and the rollouts' estimate errors as error_stats."""
    rs = list(rows)
    causes: dict[str, int] = {}
    for r in rs:
        if r["failed"]:
            causes[r["failure_cause"]] = causes.get(r["failure_cause"], 0) + 1
    return {"n": len(rs), "n_failed": sum(causes.values()), "failure_causes": causes, "outcomes": outcome_counts(rs),
            "metrics": {m.name: aggregate(rs, m) for m in metrics},
            "estimate_errors": {k: error_stats(column_values(rs, k)) for k in ESTIMATE_ERRORS}}


def condition_stats(rows: list[dict[str, Any]], conditions: list[dict[str, Any]],
                    metrics: Iterable[Metric] = METRICS) -> list[dict[str, Any]]:
    """Per condition: its index, values and estimator, and group_stats of its rows."""
    metrics = list(metrics)
    return [{"condition": ci, "values": values_, "estimator": rs[0]["estimator"] if rs else None,
             **group_stats(rs, metrics)}
            for (ci, values_), rs in zip(enumerate(conditions), rows_by_condition(rows, len(conditions)))]


def overall_stats(rows: list[dict[str, Any]], metrics: Iterable[Metric] = METRICS) -> dict[str, Any]:
    """group_stats over every rollout of a run (all conditions together)."""
    return {"condition": None, "values": {}, **group_stats(rows, metrics)}


@dataclasses.dataclass
class RunStats:
    """A run's aggregates, computed once (:func:`run_stats`) and passed to
    everything that shows them."""
    overall: dict[str, Any]
    conditions: list[dict[str, Any]]
    factors: list[dict[str, Any]]
    gains_factors: list[dict[str, Any]] = dataclasses.field(default_factory=list)   # harness tune's comparison


def run_stats(rows: list[dict[str, Any]], conditions: list[dict[str, Any]]) -> RunStats:
    return RunStats(overall=overall_stats(rows), conditions=condition_stats(rows, conditions),
                    factors=variant_factors(rows, conditions), gains_factors=gains_factors(rows, conditions))


# ---- factors between estimator variants --------------------------------------

def _ratio_of_means(a, b, axis=-1):
    """mean(a) / mean(b) over their finite values (a failed rollout's metric is NaN; the failures
    are counted beside the factor).  NaN for a resample that holds no finite value of a or of b,
    which a bootstrap of a few rollouts with failures draws now and then (1 in 256 resamples of 4
    rollouts with one failed): :func:`_interval` takes the interval over the other resamples."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)      # the all-NaN resample's "Mean of empty slice"
        return np.nanmean(a, axis) / np.nanmean(b, axis)


def _interval(data, statistic, paired: bool, n_resamples: int) -> list[float] | None:
    """The 95% percentile bootstrap interval of statistic over data (scipy.stats.bootstrap,
    seeded), over the resamples where the statistic is finite (the same interval as scipy's where
    all are); None if fewer than 95% are."""
    with warnings.catch_warnings():       # scipy's warning for a NaN interval: the NaN resamples are handled below
        warnings.simplefilter("ignore", stats.DegenerateDataWarning)
        res = stats.bootstrap(data, statistic, paired=paired, n_resamples=n_resamples, method="percentile",
                              vectorized=True, rng=np.random.default_rng(0))
    dist = np.asarray(res.bootstrap_distribution, np.float64)
    ok = np.isfinite(dist)
    if ok.mean() < 0.95:
        return None
    if ok.all():
        return [float(res.confidence_interval.low), float(res.confidence_interval.high)]
    lo, hi = np.percentile(dist[ok], [2.5, 97.5])
    return [float(lo), float(hi)]


def variant_factors(rows: list[dict[str, Any]], conditions: list[dict[str, Any]], reference: str = "paper",
                    metric: str = "avg_pos_err_m", n_resamples: int = N_RESAMPLES) -> list[dict[str, Any]]:
    """Ratio of each variant's mean `metric` to the reference variant's, for
    conditions that differ only in the estimator (:func:`paired_factors`)."""
    return paired_factors(rows, conditions, lambda ci, r: r["estimator"],
                          lambda k: k in ("case", "estimator.variant"), reference, metric, n_resamples)


def gains_factors(rows: list[dict[str, Any]], conditions: list[dict[str, Any]], reference: str = "default",
                  metric: str = "avg_pos_err_m", n_resamples: int = N_RESAMPLES) -> list[dict[str, Any]]:
    """Ratio of each gain set's mean `metric` to the reference set's (by
    ``gains.label``, as harness tune's comparison names them), for
    conditions that differ only in the gains (:func:`paired_factors`)."""
    if not any("gains.label" in c for c in conditions):
        return []
    return paired_factors(rows, conditions, lambda ci, r: conditions[ci].get("gains.label", "default"),
                          lambda k: k == "case" or k.startswith("gains."), reference, metric, n_resamples)


def paired_factors(rows, conditions, label_of, ignored, reference: str, metric: str = "avg_pos_err_m",
                   n_resamples: int = N_RESAMPLES) -> list[dict[str, Any]]:
    """Ratio of each label's mean `metric` to the reference label's, between
    conditions whose values are equal but for the `ignored` keys, with a 95%
    percentile bootstrap interval (scipy.stats.bootstrap).  label_of(condition
    index, row) names a row's label.  Failed rollouts are excluded from the
    means and counted.  Where both labels flew the same noise draws (rows'
    `noise_group` and `rollout` match: common random numbers), the bootstrap
    resamples the flight pairs (``paired``); otherwise it resamples each
    label's rollouts on their own."""
    def group_key(ci):
        return tuple(sorted((k, repr(v)) for k, v in conditions[ci].items() if not ignored(k)))

    def flights(rs):
        return {(r.get("noise_group"), r["rollout"]): (np.nan if r["failed"] else float(r[metric])) for r in rs}

    groups: dict[tuple, dict[str, list[dict]]] = {}
    for r in rows:
        groups.setdefault(group_key(r["condition"]), {}).setdefault(label_of(r["condition"], r), []).append(r)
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
                    item["ci95"] = _interval(data, _ratio_of_means, paired, n_resamples)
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


# Scenarios whose cases are readings of one of the paper's rows: each case is held to that row's
# bounds (paper_table's `against`; the report and benchmarks/findings.py).
READINGS_OF = {"flow_only_readings": "flow_only"}


def paper_table(per_condition: list[dict[str, Any]], against: str | None = None) -> list[dict[str, Any]]:
    """The seed's table from condition_stats of a paper_table sweep: each cell
    the measured value, its interval, the paper's bound and the verdict.  A row
    whose case is not in the sweep is left out.  against: a PAPER_ROWS case
    (e.g. "flow_only"): every condition becomes a row held to that row's bounds,
    titled by its case (the readings of one row, scenarios/flow_only_readings.toml)."""
    if against is not None:
        bounds = {case: b for _, case, b in PAPER_ROWS}[against]
        rows = [(str(c["values"].get("case") or c["condition"]), c, bounds) for c in per_condition]
    else:
        by_case = {c["values"].get("case"): c for c in per_condition}
        rows = [(title, by_case[case], bounds) for title, case, bounds in PAPER_ROWS if case in by_case]
    out = []
    for title, c, bounds in rows:
        cells = []
        for col, bound in zip(PAPER_COLUMNS, bounds):
            agg = c["metrics"][col]
            m = BY_COLUMN[col]
            cells.append({"column": col, "label": m.label, "unit": m.unit, "value": agg["value"], "ci95": agg["ci95"],
                          "median": agg["median"], "n_values": agg["n_values"], "how": m.how,
                          "bound": bound.text(m.unit), "verdict": bound.verdict(agg["value"], agg["ci95"])})
        out.append({"row": title, "case": c["values"].get("case"), "condition": c["condition"], "estimator": c["estimator"],
                    "n": c["n"], "n_failed": c["n_failed"], "failure_causes": c["failure_causes"],
                    "outcomes": c["outcomes"], "cells": cells})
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
        if key_vals.get("case") == v and len(key_vals) > 1:
            key_vals.pop("case")   # a case that only names the variant, beside what else the row varies
        key = tuple(sorted((k, repr(x)) for k, x in key_vals.items()))
        row = rows.setdefault(key, {"condition": key_vals, "cells": {}})
        row["cells"][v] = dict(c["metrics"][metric], n=c["n"], n_failed=c["n_failed"], outcomes=c["outcomes"])
    return {"metric": metric, "columns": variants, "rows": list(rows.values())}


# ---- the flow's speed ceiling -------------------------------------------------

CEILING_MIN_FRAMES = 30     # a bin of true image motion is judged on at least this many frames
CEILING_TRACKED = 0.5       # ... and is past the ceiling where fewer than this fraction are tracked


def _hist(v) -> np.ndarray:
    """A row's histogram list (in memory) or its JSON text (as read from Parquet)."""
    return np.asarray(json.loads(v) if isinstance(v, str) else v, np.float64)


def _ceiling_bin(n: np.ndarray, ok: np.ndarray) -> tuple[int, str]:
    """(bin index, bound): the first bin with enough frames whose tracked fraction is below
    CEILING_TRACKED, "measured" where a judged bin below it was tracked, "upper" where it is
    the first judged bin (the ceiling is at or below it); with no such bin, one past the last
    judged bin and "lower" (the ceiling is above it)."""
    judged = n >= CEILING_MIN_FRAMES
    lost = judged & (ok < CEILING_TRACKED * n)
    if lost.any():
        k = int(np.argmax(lost))
        return k, "measured" if judged[:k].any() else "upper"
    return (int(np.nonzero(judged)[0][-1]) + 1 if judged.any() else 0), "lower"


def flow_ceiling(rows: list[dict[str, Any]], conditions: list[dict[str, Any]],
                 n_resamples: int = 500, seed: int = 0) -> list[dict[str, Any]]:
    """The flow's measured speed ceiling per condition, from the rows' tracking histograms
    (``flow_track_n`` / ``flow_track_ok``: airborne camera frames and tracked ones per
    ``flow_track_bin_px`` bin of true image motion at the principal point; tracked: the flow
    sensor kept a region and its output lies within max(flow_track_abs_px, flow_track_rel x the
    truth) of the truth; airborne frames inside the flow chain's height gate, see
    harness/world/metrics.py).  Every rollout's frames
    are pooled, failed ones too (their frames up to the failure are what the flow saw).  The
    ceiling is the lower edge of the first bin judged on >= CEILING_MIN_FRAMES frames where
    fewer than CEILING_TRACKED of them are tracked, in px/frame and in m/s at the hold's camera
    height (v = u h_cam / (f dt), h_cam = alt_sp_m + camera_z_b_m).  ``bound``: "measured"
    where a slower judged bin was tracked; "upper" where the first judged bin is already lost
    (the vehicle never flew slowly enough: the ceiling is at or below it); "lower" where no
    judged bin is lost (the ceiling is above the fastest judged bin).  ``ceiling_px_between``
    (measured only): the top edge of the fastest tracked judged bin below it and the ceiling,
    the interval the bins resolve (wide where the bins between had too few frames to judge).  Its 95% interval is a
    percentile bootstrap over rollouts.  The design ceiling beside it is flow.max_flow_px at the
    same height; ``tracked_below`` is the tracked fraction of the frames below the ceiling, and
    ``frames_beyond`` the fraction at or past it (none for a lower bound), and
    ``wrong_used_beyond`` the fraction of those the estimator used though they were wrong (rows
    with ``flow_track_used``): past its ceiling the flow does not fall silent, it reports a
    wrong motion with some quality."""
    out = []
    rng = np.random.default_rng(seed)
    for (ci, values), rs in zip(enumerate(conditions), rows_by_condition(rows, len(conditions))):
        rs = [r for r in rs if r.get("flow_track_n") is not None]
        if not rs:
            continue
        n = np.stack([_hist(r["flow_track_n"]) for r in rs])
        ok = np.stack([_hist(r["flow_track_ok"]) for r in rs])
        used = (np.stack([_hist(r["flow_track_used"]) for r in rs]).sum(0)
                if all(r.get("flow_track_used") is not None for r in rs) else None)
        w = float(rs[0]["flow_track_bin_px"])
        k, bound = _ceiling_bin(n.sum(0), ok.sum(0))
        idx = rng.integers(0, len(rs), (n_resamples, len(rs)))
        boot = np.array([_ceiling_bin(n[i].sum(0), ok[i].sum(0))[0] for i in idx], np.float64) * w
        r0 = rs[0]
        h_cam = float(r0["alt_sp_m"]) + float(r0["camera_z_b_m"])
        mps = h_cam / (float(r0["f_px"]) * float(r0["frame_dt_s"]))   # m/s per px/frame
        tot, tot_ok = n.sum(0), ok.sum(0)
        # the resolution: the ceiling lies above the fastest judged bin below it that was tracked
        kept = np.nonzero((tot[:k] >= CEILING_MIN_FRAMES) & (tot_ok[:k] >= CEILING_TRACKED * tot[:k]))[0]
        lo = (int(kept[-1]) + 1) * w if kept.size else 0.0
        below = slice(0, k)
        out.append({"condition": ci, "values": values, "estimator": r0["estimator"], "n": len(rs),
                    "frames": int(tot.sum()), "ceiling_px": k * w, "bound": bound,
                    "ceiling_px_between": [lo, k * w] if bound == "measured" else None,
                    "ceiling_px_ci95": [float(np.percentile(boot, 2.5)), float(np.percentile(boot, 97.5))],
                    "ceiling_mps": k * w * mps,
                    "ceiling_mps_ci95": [float(np.percentile(boot, 2.5)) * mps, float(np.percentile(boot, 97.5)) * mps],
                    "design_ceiling_mps": float(r0["max_flow_px"]) * mps,
                    "bin_px": w, "tol_abs_px": r0.get("flow_track_abs_px"), "tol_rel": r0.get("flow_track_rel"),
                    "tracked_below": float(tot_ok[below].sum() / tot[below].sum()) if tot[below].sum() else None,
                    "frames_beyond": float(tot[k:].sum() / tot.sum()) if tot.sum() and bound != "lower" else None,
                    "wrong_used_beyond": (float((used - tot_ok)[k:].sum() / tot[k:].sum())
                                          if used is not None and tot[k:].sum() and bound != "lower" else None),
                    "outcomes": outcome_counts(rs)})
    return out


# ---- the drift law -----------------------------------------------------------

def hold_lengths(rows: Iterable[dict[str, Any]]) -> list[float]:
    """The distinct hold-phase lengths (s) of the rows, ascending."""
    return sorted({round(float(r["hold_s"]), 6) for r in rows if r.get("hold_s") is not None})


def drift_law(rows: list[dict[str, Any]], metric: str = "final_pos_err_m") -> dict[str, Any]:
    """How a dead-reckoned hover's error grows with the hold's length, per estimator: OLS of
    log(metric) on log(hold_s) over the held rollouts, error ~ a T^b (b = 1/2 for a random walk
    of the velocity error, 1 for a constant velocity bias), b with its 95% interval.  Failed
    rollouts (by outcome) are counted per hold time, not fitted."""
    by: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        by.setdefault(r.get("estimator") or "?", []).append(r)
    out: dict[str, Any] = {"metric": metric, "variants": {}}
    for v, rs in sorted(by.items()):
        held = [r for r in rs if not r["failed"] and r.get("hold_s") is not None and math.isfinite(r.get(metric, math.nan))]
        T = np.array([r["hold_s"] for r in held], np.float64)
        e = np.array([r[metric] for r in held], np.float64)
        per = []
        for t in hold_lengths(rs):
            at = [r for r in rs if r.get("hold_s") is not None and round(float(r["hold_s"]), 6) == t]
            ok = [r[metric] for r in at if not r["failed"] and math.isfinite(r.get(metric, math.nan))]
            per.append({"hold_s": t, "n": len(at), "outcomes": outcome_counts(at),
                        "mean": float(np.mean(ok)) if ok else None,
                        "geo_mean": float(np.exp(np.mean(np.log(np.maximum(ok, 1e-12))))) if ok else None})
        out["variants"][v] = {"fit": _loglog_fit(T, e), "per_hold": per}
    return out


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
    units sigma^2_u = sigma^2_v (f_px dt / h_cam)^2, the flow error per frame that
    it corresponds to (v = u h_cam / (f dt)), with h_cam the camera's height,
    the hold's mean CG height plus the camera's body z (alt_mean_m + camera_z_b_m).  Three fits of log-log lines:
    ``pixel`` (sigma^2_u on x), ``metric`` (sigma^2_v on x) and
    ``metric_attitude_only`` (sigma^2_v on sigma^2_dphi, where f cancels).
    Also per condition the geometric means, to show where the law bends."""
    pts = []
    for r in rows:
        if r["failed"]:
            continue
        need = ("dframe_att_var_rad2", "vel_est_rmse_mps", "f_px", "frame_dt_s", "alt_mean_m", "camera_z_b_m")
        vals = [r.get(k) for k in need]
        if any(v is None or not math.isfinite(v) for v in vals):
            continue
        var_att, vel_rmse, f_px, dt, h_cg, cam_z = vals
        h = h_cg + cam_z
        if h <= 0:
            continue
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
