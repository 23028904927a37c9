"""The regression gate's statistics: a baseline from a run's rows, and a
comparison of new rows with it.  Rows and dicts only; never runs the
simulator (harness_cli/gate.py does, and does the file I/O).

Two checks:

* **exact**: on the platform the baseline was made on (same lock file,
  packages, CPU and scenario), every rollout's gated metrics must equal the
  baseline's within float tolerance (EXACT_RTOL, EXACT_ATOL);
* **statistical**: per condition and metric, the mean over the rollouts
  that flew to the end must not exceed the baseline's one-sided Monte Carlo
  bound.  The bound is a prediction bound for the mean of a fresh set of n
  rollouts, from the baseline's per-rollout spread::

      allowed = mean_b + t(1 - alpha / m; n_b - 1) * sqrt(2) * sd_b / sqrt(n_b)

  (sqrt(2): the new mean has its own Monte Carlo error; alpha / m:
  Bonferroni over the m checks, so a run whose numerics changed but whose
  accuracy did not fails with probability <= FAMILY_ALPHA).  Failed
  rollouts: the new failure count must not exceed n times the baseline's
  one-sided Clopper-Pearson upper bound on its failure rate at 1 - alpha / m.

It stores the bound with the baseline, so the comparison needs nothing else.
"""
from __future__ import annotations

import dataclasses
import json
import math
from typing import Any

import numpy as np
from scipy import stats as sps

from reports import stats

FORMAT = 1
FAMILY_ALPHA = 0.05
EXACT_RTOL = 1e-6
EXACT_ATOL = 1e-9
# Per-rollout columns gated (all: lower is better).
GATED = ("avg_pos_err_m", "max_pos_err_m", "alt_std_m", "rollpitch_std_deg", "vel_est_rmse_mps",
         "pos_est_rmse_m", "alt_est_rmse_m", "att_est_rmse_deg")
FAILED = "failed_rollouts"


def condition_id(values: dict[str, Any]) -> str:
    """A condition's identity across runs: its design values, as canonical JSON."""
    return json.dumps(values, sort_keys=True, default=str)


def condition_name(values: dict[str, Any]) -> str:
    return str(values.get("case") or ", ".join(f"{k}={v}" for k, v in values.items()) or "base")


def _finite(rs: list[dict[str, Any]], col: str) -> np.ndarray:
    x = np.array([r[col] for r in rs if not r["failed"]], np.float64)
    return x[np.isfinite(x)]


def n_checks(n_conditions: int) -> int:
    return n_conditions * (len(GATED) + 1)


def build(rows: list[dict[str, Any]], conditions: list[dict[str, Any]], *, reason: str, commit: str,
          platform: dict[str, Any], scenario: dict[str, Any]) -> dict[str, Any]:
    """The baseline document (JSON-ready) of one run's rows.

    reason: why it was (re)generated (required, non-empty); commit: the
    commit it was made at; platform: what the exact check needs to match
    (harness.rundir.fingerprint); scenario: name, sha256 of the resolved
    scenario, seed, rollouts."""
    if not reason.strip():
        raise ValueError("a baseline needs a reason")
    m = n_checks(len(conditions))
    a = FAMILY_ALPHA / m
    conds = []
    for ci, rs in enumerate(stats.rows_by_condition(rows, len(conditions))):
        n = len(rs)
        if n < 3:
            raise ValueError(f"condition {condition_name(conditions[ci])}: {n} rollouts; the gate needs >= 3")
        mets = {}
        for col in GATED:
            x = _finite(rs, col)
            if x.size < 2:
                mets[col] = {"n": int(x.size), "mean": float(x.mean()) if x.size else None, "sd": None, "allowed": None}
                continue
            sd = float(x.std(ddof=1))
            t = float(sps.t.ppf(1.0 - a, x.size - 1))
            half = t * math.sqrt(2.0) * sd / math.sqrt(x.size)
            mean = float(x.mean())
            mets[col] = {"n": int(x.size), "mean": mean, "sd": sd,
                         "allowed": mean + max(half, EXACT_RTOL * abs(mean) + EXACT_ATOL)}
        k = sum(bool(r["failed"]) for r in rs)
        p_up = 1.0 if k == n else float(sps.beta.ppf(1.0 - a, k + 1, n - k))
        mets[FAILED] = {"n": n, "mean": float(k), "sd": None, "allowed": float(math.floor(p_up * n + 1e-9))}
        conds.append({"id": condition_id(conditions[ci]), "name": condition_name(conditions[ci]),
                      "values": conditions[ci], "metrics": mets,
                      "rollouts": [{"rollout": r["rollout"], "failed": bool(r["failed"]),
                                    **{c: _num(r[c]) for c in GATED}} for r in rs]})
    return {"format": FORMAT, "reason": reason.strip(), "commit": commit, "platform": platform,
            "scenario": scenario, "family_alpha": FAMILY_ALPHA, "n_checks": m,
            "exact_rtol": EXACT_RTOL, "exact_atol": EXACT_ATOL, "conditions": conds}


def _num(v) -> float | None:
    v = float(v)
    return v if math.isfinite(v) else None


@dataclasses.dataclass(frozen=True)
class Check:
    condition: str
    metric: str
    baseline: float | None
    now: float | None
    allowed: float | None
    verdict: str            # "pass", "better", "WORSE", "no data", "unchecked"

    @property
    def failed(self) -> bool:
        return self.verdict == "WORSE"


@dataclasses.dataclass
class Comparison:
    checks: list[Check]
    exact: str                   # "identical", "differs", or "not checked"
    exact_detail: str
    problems: list[str]          # conditions missing on either side, and the like

    @property
    def ok(self) -> bool:
        return not self.problems and self.exact != "differs" and not any(c.failed for c in self.checks)


def platform_differences(a: dict[str, Any], b: dict[str, Any]) -> list[str]:
    return sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))


def compare(base: dict[str, Any], rows: list[dict[str, Any]], conditions: list[dict[str, Any]], *,
            platform: dict[str, Any], scenario: dict[str, Any]) -> Comparison:
    """Compare a run's rows with a baseline document (see :func:`build`)."""
    problems = []
    if base.get("format") != FORMAT:
        return Comparison([], "not checked", "", [f"baseline format {base.get('format')}, this code reads {FORMAT}"])
    per = stats.rows_by_condition(rows, len(conditions))
    now_by_id = {condition_id(v): (v, rs) for v, rs in zip(conditions, per)}
    base_ids = {c["id"] for c in base["conditions"]}
    for cid, (v, _) in now_by_id.items():
        if cid not in base_ids:
            problems.append(f"condition {condition_name(v)} has no baseline")
    checks: list[Check] = []
    mismatches, compared, worst = [], 0, 0.0
    for bc in base["conditions"]:
        if bc["id"] not in now_by_id:
            problems.append(f"baseline condition {bc['name']} was not flown")
            continue
        _, rs = now_by_id[bc["id"]]
        for col in GATED + (FAILED,):
            b = bc["metrics"][col]
            if col == FAILED:
                now = float(sum(bool(r["failed"]) for r in rs))
            else:
                x = _finite(rs, col)
                now = float(x.mean()) if x.size else None
            checks.append(Check(bc["name"], col, b["mean"], now, b["allowed"], _verdict(b, now)))
        by_r = {r["rollout"]: r for r in rs}
        for br in bc["rollouts"]:
            r = by_r.get(br["rollout"])
            if r is None:
                mismatches.append(f"{bc['name']} rollout {br['rollout']}: missing")
                continue
            if bool(r["failed"]) != br["failed"]:
                mismatches.append(f"{bc['name']} rollout {br['rollout']}: failed {bool(r['failed'])}, baseline {br['failed']}")
            for col in GATED:
                compared += 1
                got, want = _num(r[col]), br[col]
                if (got is None) != (want is None):
                    mismatches.append(f"{bc['name']} rollout {br['rollout']} {col}: {got} vs baseline {want}")
                elif got is not None and not math.isclose(got, want, rel_tol=base["exact_rtol"], abs_tol=base["exact_atol"]):
                    rel = abs(got - want) / max(abs(want), 1e-300)
                    worst = max(worst, rel)
                    mismatches.append(f"{bc['name']} rollout {br['rollout']} {col}: {got:.9g} vs baseline {want:.9g}")
    diff = platform_differences(base["platform"], platform)
    if base["scenario"].get("resolved_sha256") != scenario.get("resolved_sha256"):
        diff = ["scenario"] + diff
    if diff:
        exact, detail = "not checked", "platform or scenario differs from the baseline's: " + ", ".join(diff)
    elif mismatches:
        exact = "differs"
        detail = (f"{len(mismatches)} of {compared} per-rollout values differ (largest relative difference "
                  f"{worst:.2g}); first: " + "; ".join(mismatches[:3]))
    else:
        exact, detail = "identical", f"{compared} per-rollout values equal within rtol {base['exact_rtol']:g}"
    return Comparison(checks, exact, detail, problems)


def _verdict(b: dict[str, Any], now: float | None) -> str:
    if now is None or b["mean"] is None:
        return "pass" if now is None and b["mean"] is None else "no data"
    if b["allowed"] is None:
        return "unchecked"          # the baseline had fewer than 2 finished rollouts
    if now > b["allowed"] + 1e-12:
        return "WORSE"
    if now < b["mean"] - (b["allowed"] - b["mean"]):
        return "better"
    return "pass"


def table(cmp: Comparison, only_notable: bool = False) -> str:
    """The checks as a fixed-width table: condition, metric, baseline, now, allowed, verdict."""
    head = ("condition", "metric", "baseline", "now", "allowed", "verdict")
    fmt = lambda v: "-" if v is None else f"{v:.4g}"
    body = [(c.condition, c.metric, fmt(c.baseline), fmt(c.now), fmt(c.allowed), c.verdict)
            for c in cmp.checks if not only_notable or c.verdict != "pass"]
    w = [max(len(str(r[i])) for r in [head] + body) for i in range(len(head))]
    line = lambda r: "  ".join(str(x).ljust(w[i]) if i < 2 else str(x).rjust(w[i]) if i < 5 else str(x)
                               for i, x in enumerate(r))
    return "\n".join([line(head), line(tuple("-" * n for n in w))] + [line(r) for r in body])
