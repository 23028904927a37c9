"""The regression gate's statistics: a baseline from a run's rows, and a
comparison of new rows with it.  Rows and dicts only; never runs the
simulator (harness/apps/gate.py does, and does the file I/O).

The baseline and the candidate fly the same seeds (rollout r of noise group
g draws fold_in(fold_in(key(seed), g), r) whatever its batch), so they fly
the same flights and can be compared rollout by rollout.  Four checks:

* **exact**: on the platform the baseline was made on (same lock file,
  packages, CPU and scenario), every rollout's gated metrics must equal the
  baseline's within float tolerance (EXACT_RTOL, EXACT_ATOL);
* **paired** (any platform, same seeds): per condition and gated metric, the
  paired mean relative difference over the rollouts that flew to the end on
  both sides::

      delta = mean_i(new_i - base_i) / max(|mean_b|, floor_metric)

  must not exceed the tolerance stored with the baseline.  The tolerance is
  learnt (:func:`learn`): a stated multiple of the largest delta measured
  between runs of the unchanged code at other batch sizes, with the rollout
  axis sharded, and on other platforms.  A condition whose flights
  legitimately diverge across those runs has its own tolerance from its own
  divergence, or is left to the statistical check (``own`` in the baseline);
* **failures**: a condition with no failed rollout in the baseline fails
  with NEW_FAILURES or more now;
* **statistical** (for intended changes, whose flights differ): per condition
  and metric, the mean over the rollouts that flew to the end must not
  exceed the baseline's one-sided Monte Carlo bound, a prediction bound for
  the mean of a fresh set of n rollouts from the baseline's per-rollout
  spread::

      allowed = mean_b + t(1 - alpha / m; n_b - 1) * sqrt(2) * sd_b / sqrt(n_b)

  (Bonferroni over the m checks); failed rollouts: the count must not exceed
  n times the baseline's one-sided Clopper-Pearson upper bound at 1 - alpha / m.

The gate fails on an exact "differs", a paired WORSE, the failures rule or a
statistical WORSE.  Bounds and tolerances are stored with the baseline, so
the comparison needs nothing else.
"""
from __future__ import annotations

import dataclasses
import json
import math
from typing import Any

import numpy as np
from scipy import stats as sps

from reports import stats

FORMAT = 2
FAMILY_ALPHA = 0.05
EXACT_RTOL = 1e-6
EXACT_ATOL = 1e-9
# Per-rollout columns gated (all: lower is better).
GATED = ("avg_pos_err_m", "max_pos_err_m", "alt_std_m", "rollpitch_std_deg", "vel_est_rmse_mps",
         "pos_est_rmse_m", "alt_est_rmse_m", "att_est_rmse_deg")
FAILED = "failed_rollouts"
NEW_FAILURES = 2          # a condition that had 0 failed rollouts fails the gate with this many or more
FLOOR_FRACTION = 0.05     # a metric's delta is normalised by at least this fraction of its median condition mean
PAIRED_STATISTIC = ("mean over rollouts flown to the end on both sides of (new - base), "
                    "divided by max(|baseline condition mean|, floor of the metric)")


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
          platform: dict[str, Any], scenario: dict[str, Any], paired: dict[str, Any] | None = None) -> dict[str, Any]:
    """The baseline document (JSON-ready) of one run's rows.

    reason: why it was (re)generated (required, non-empty); commit: the
    commit it was made at; platform: what the exact check needs to match
    (harness.experiment.rundir.fingerprint); scenario: name, sha256 of the resolved
    scenario, seed, rollouts; paired: the paired check's tolerance and its
    provenance (:func:`learn`; an update keeps the previous baseline's)."""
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
                      "values": conditions[ci], "noise_group": int(rs[0].get("noise_group", -1)) if rs else -1,
                      "metrics": mets,
                      "rollouts": [{"rollout": r["rollout"], "failed": bool(r["failed"]),
                                    **{c: _num(r[c]) for c in GATED}} for r in rs]})
    doc = {"format": FORMAT, "reason": reason.strip(), "commit": commit, "platform": platform,
           "scenario": scenario, "family_alpha": FAMILY_ALPHA, "n_checks": m,
           "exact_rtol": EXACT_RTOL, "exact_atol": EXACT_ATOL, "new_failures": NEW_FAILURES,
           "floors": floors(conds), "paired": paired, "conditions": conds}
    return doc


def floors(conds: list[dict[str, Any]]) -> dict[str, float]:
    """Per metric, FLOOR_FRACTION of the median over conditions of |condition
    mean|: the smallest normaliser of a paired difference (near-zero metrics)."""
    out = {}
    for col in GATED:
        ms = [abs(c["metrics"][col]["mean"]) for c in conds if c["metrics"][col]["mean"] is not None]
        out[col] = float(FLOOR_FRACTION * np.median(ms)) if ms else 1e-9
    return out


def _num(v) -> float | None:
    if v is None:
        return None
    v = float(v)
    return v if math.isfinite(v) else None


# -- the paired differences ---------------------------------------------------

def paired_deltas(base: dict[str, Any], rows: list[dict[str, Any]], conditions: list[dict[str, Any]]
                  ) -> dict[str, dict[str, float | None]]:
    """Per baseline condition name and gated metric, the paired mean relative
    difference of `rows` (the same scenario, same seeds) against the
    baseline's rollouts (None where no rollout flew to the end on both sides)."""
    per = stats.rows_by_condition(rows, len(conditions))
    now_by_id = {condition_id(v): rs for v, rs in zip(conditions, per)}
    out: dict[str, dict[str, float | None]] = {}
    for bc in base["conditions"]:
        rs = now_by_id.get(bc["id"])
        if rs is None:
            continue
        out[bc["name"]] = {col: _delta(bc, rs, col, base["floors"][col])[0] for col in GATED}
    return out


def _delta(bc: dict[str, Any], rs: list[dict[str, Any]], col: str, floor: float) -> tuple[float | None, int]:
    """(paired mean relative difference, number of pairs) of one condition's metric."""
    by_r = {r["rollout"]: r for r in rs}
    d = []
    for br in bc["rollouts"]:
        r = by_r.get(br["rollout"])
        if r is None or r["failed"] or br["failed"] or br[col] is None:
            continue
        v = _num(r[col])
        if v is not None:
            d.append(v - br[col])
    if not d:
        return None, 0
    mean_b = bc["metrics"][col]["mean"]
    scale = max(abs(mean_b) if mean_b is not None else 0.0, floor)
    return float(np.mean(d)) / scale, len(d)


def learn(base: dict[str, Any], runs: list[dict[str, Any]], *, multiple: float, own_above: float,
          leave_above: float) -> dict[str, Any]:
    """The paired check's tolerance from runs of the unchanged code.

    runs: [{"label", "platform" (words), "deltas": paired_deltas(...)}], each
    a run of the baseline's scenario that should give the same flights (other
    batch size, sharded rollout axis, other platform).  Per condition, its
    divergence is the largest |delta| over the runs and metrics.  The default
    tolerance is `multiple` times the largest divergence of the conditions at
    or under `own_above`; a condition above it gets its own, `multiple` times
    its own divergence, unless that exceeds `leave_above` (its flights diverge
    too far to pair: left to the statistical check, tolerance None)."""
    div: dict[str, tuple[float, str, str]] = {}
    measured = []
    for run in runs:
        worst, at, per_metric = 0.0, "-", {col: 0.0 for col in GATED}
        for cname, ds in run["deltas"].items():
            for col, v in ds.items():
                if v is None:
                    continue
                per_metric[col] = max(per_metric[col], abs(v))
                if abs(v) > worst:
                    worst, at = abs(v), f"{cname} {col}"
                if abs(v) > div.get(cname, (-1.0,))[0]:
                    div[cname] = (abs(v), col, run["label"])
        measured.append({"label": run["label"], "platform": run["platform"], "max_abs_delta": worst, "at": at,
                         "per_metric_max_abs_delta": per_metric})
    steady = [v[0] for v in div.values() if v[0] <= own_above]
    tol = multiple * max(max(steady, default=0.0), 1e-6)
    own = {}
    for cname, (v, col, label) in sorted(div.items()):
        if v <= own_above:
            continue
        t = multiple * v
        own[cname] = {"divergence": v, "at": f"{col} ({label})",
                      "tolerance": None if t > leave_above else t}
    return {"statistic": PAIRED_STATISTIC, "multiple": multiple, "own_above": own_above,
            "leave_above": leave_above, "tolerance": tol, "measured": measured,
            "divergence": {c: v[0] for c, v in sorted(div.items())}, "own": own}


def tolerance_of(paired: dict[str, Any], cname: str) -> tuple[float | None, bool]:
    """(tolerance, paired at all) of one condition."""
    own = paired.get("own", {}).get(cname)
    if own is None:
        return paired["tolerance"], True
    return own["tolerance"], own["tolerance"] is not None


# -- the comparison -----------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class Check:
    condition: str
    metric: str
    baseline: float | None
    now: float | None
    allowed: float | None
    verdict: str            # statistical: "pass", "better", "WORSE", "no data", "unchecked"
    paired: float | None = None        # the paired mean relative difference (FAILED: None)
    tolerance: float | None = None     # its tolerance (FAILED: the largest count the failures rule allows)
    paired_verdict: str = "-"          # "pass", "better", "WORSE", "unpaired", "no pairs", "-" (not checked);
                                       # for FAILED, the failures rule: "pass", "WORSE", "-"

    @property
    def failed(self) -> bool:
        return self.verdict == "WORSE"

    @property
    def paired_failed(self) -> bool:
        return self.paired_verdict == "WORSE" and self.metric != FAILED

    @property
    def rule_failed(self) -> bool:
        return self.paired_verdict == "WORSE" and self.metric == FAILED


@dataclasses.dataclass
class Comparison:
    checks: list[Check]
    exact: str                   # "identical", "differs", or "not checked"
    exact_detail: str
    problems: list[str]          # conditions missing on either side, and the like
    paired: str = "not checked"  # "pass", "FAIL", or "not checked"
    paired_detail: str = ""

    @property
    def stat_failed(self) -> list[Check]:
        return [c for c in self.checks if c.failed]

    @property
    def paired_failed(self) -> list[Check]:
        return [c for c in self.checks if c.paired_failed]

    @property
    def rule_failed(self) -> list[Check]:
        return [c for c in self.checks if c.rule_failed]

    @property
    def failed_checks(self) -> list[str]:
        """Which checks failed, in the order the verdict line names them."""
        out = []
        if self.exact == "differs":
            out.append("exact")
        if self.paired_failed:
            out.append("paired")
        if self.rule_failed:
            out.append("failures")
        if self.stat_failed:
            out.append("statistical")
        if self.problems:
            out.append("problems")
        return out

    @property
    def ok(self) -> bool:
        return not self.failed_checks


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
    pairing = base.get("paired")
    if pairing is None:
        why_unpaired = "the baseline has no paired tolerance (see docs/regression-gate.md, Learning the tolerance)"
    elif base["scenario"].get("seed") != scenario.get("seed"):
        why_unpaired = f"seed {scenario.get('seed')}, baseline's {base['scenario'].get('seed')}: not the same flights"
    else:
        why_unpaired = None
    checks: list[Check] = []
    mismatches, compared, worst = [], 0, 0.0
    n_pairs = 0
    for bc in base["conditions"]:
        if bc["id"] not in now_by_id:
            problems.append(f"baseline condition {bc['name']} was not flown")
            continue
        _, rs = now_by_id[bc["id"]]
        same_noise = all(r.get("noise_group", bc["noise_group"]) == bc["noise_group"] for r in rs)
        tol, is_paired = (None, False) if why_unpaired else tolerance_of(pairing, bc["name"])
        for col in GATED + (FAILED,):
            b = bc["metrics"][col]
            if col == FAILED:
                now = float(sum(bool(r["failed"]) for r in rs))
                if b["mean"] == 0:
                    rule, rule_tol = ("WORSE" if now >= base.get("new_failures", NEW_FAILURES) else "pass"), \
                        float(base.get("new_failures", NEW_FAILURES) - 1)
                else:
                    rule, rule_tol = "-", None
                checks.append(Check(bc["name"], col, b["mean"], now, b["allowed"], _verdict(b, now),
                                    None, rule_tol, rule))
                continue
            x = _finite(rs, col)
            now = float(x.mean()) if x.size else None
            delta, pv = None, "-"
            if why_unpaired is None and not same_noise:
                pv = "-"
            elif why_unpaired is None and not is_paired:
                pv = "unpaired"
            elif why_unpaired is None:
                delta, k = _delta(bc, rs, col, base["floors"][col])
                n_pairs += k
                if delta is None:
                    pv = "no pairs"
                elif delta > tol:
                    pv = "WORSE"
                elif delta < -tol:
                    pv = "better"
                else:
                    pv = "pass"
            checks.append(Check(bc["name"], col, b["mean"], now, b["allowed"], _verdict(b, now), delta, tol, pv))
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
    if why_unpaired:
        paired, pdetail = "not checked", why_unpaired
    else:
        pc = [c for c in checks if c.metric != FAILED and c.paired_verdict in ("pass", "better", "WORSE")]
        bad = [c for c in pc if c.paired_failed]
        left = sorted({c.condition for c in checks if c.paired_verdict == "unpaired"})
        big = max((abs(c.paired) for c in pc), default=0.0)
        paired = "FAIL" if bad else "pass"
        pdetail = (f"{len(pc) - len(bad)} of {len(pc)} pass, {len(bad)} WORSE, tolerance {pairing['tolerance']:.2g}"
                   f" ({pairing['multiple']:g} x the largest measured numerical difference"
                   + (f"; own tolerance: {', '.join(sorted(c for c in pairing.get('own', {}) if c not in left))}"
                      if any(c not in left for c in pairing.get("own", {})) else "")
                   + f"), largest |delta| {big:.2g}"
                   + (f"; left to the statistical check: {', '.join(left)}" if left else ""))
    return Comparison(checks, exact, detail, problems, paired, pdetail)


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
    """The checks as a fixed-width table: condition, metric, baseline, now,
    paired delta, tolerance, paired verdict (for failed_rollouts: the
    failures rule), statistical allowed, statistical verdict."""
    head = ("condition", "metric", "baseline", "now", "delta", "tol", "paired", "allowed", "statistical")
    fmt = lambda v: "-" if v is None else f"{v:.4g}"
    fmd = lambda v: "-" if v is None else f"{v:+.2e}"
    fmt_t = lambda v: "-" if v is None else f"{v:.2g}"
    notable = lambda c: c.verdict != "pass" or c.paired_verdict not in ("pass", "-", "unpaired")
    body = [(c.condition, c.metric, fmt(c.baseline), fmt(c.now), fmd(c.paired), fmt_t(c.tolerance), c.paired_verdict,
             fmt(c.allowed), c.verdict)
            for c in cmp.checks if not only_notable or notable(c)]
    w = [max(len(str(r[i])) for r in [head] + body) for i in range(len(head))]
    left = (0, 1, 6, 8)
    line = lambda r: "  ".join(str(x).ljust(w[i]) if i in left else str(x).rjust(w[i]) for i, x in enumerate(r)).rstrip()
    return "\n".join([line(head), line(tuple("-" * n for n in w))] + [line(r) for r in body])
