"""``harness tune``'s judge: candidate gain sets flown on the scenario's own
conditions, scored by the hover metric the user names, chosen on one set of
seeds and confirmed against the start on another.

The design (:mod:`harness.apps.tune`) proposes; the simulator decides.  Every
candidate flies every condition of the scenario as a design case that differs
from the start only in ``gains.*``, so all candidates of a condition share one
noise group (rollout r is the same wind, biases and sensor noise for each:
common random numbers) and, the gains being per-rollout data, one compiled
program per camera group.  A failed rollout (crash, flyaway, or a failsafe
that took over) scores ``tune.select.failure_penalty`` instead of its metric
and is counted.

Selection flies every candidate on the seed ``scenario.seed + SELECT_SEED``;
the winner and the start then fly again on ``scenario.seed + CONFIRM_SEED``
(fresh flights, so the printed gain is not the maximum of the selection's
noise).  The winner is written only when the confirmation's paired factor
(winner / start, pooled over the conditions' rollout pairs) has its 95%
bootstrap interval below 1 and it fails no more rollouts than the start on
any condition; otherwise tune writes the start's gains and says so.
"""
from __future__ import annotations

import copy
import dataclasses
import math
from typing import Any

import numpy as np

from harness import scenario
from harness.errors import TuneError
from harness.experiment import row

START = "start"
SELECT_SEED = 1_000_003      # offsets from the scenario's seed: the selection's and the confirmation's flights
CONFIRM_SEED = 2_000_003
N_BOOT = 4000


@dataclasses.dataclass
class Candidate:
    """One gain set: the loops' gains it sets, the noise values it sets, and its
    margins on every identified plant (python-control, tune._margins)."""
    name: str
    loops: dict[str, dict[str, float]]        # loop ("altitude", "horizontal") -> {kp_pos, kp_vel, ki_vel}
    noises: dict[str, dict[str, float]]       # gains section ("altitude_kf", "flow") -> values it sets
    margins: dict[str, list[dict[str, Any]]]  # loop -> per identified plant: ms, dm_s, stable, ...
    ms_bound: float | None = None             # the design's |S| bound (None: not designed, e.g. the start)

    def worst(self) -> tuple[float, float, str]:
        """(largest Ms, smallest delay margin s, the plant with the largest Ms) over every loop's plants."""
        ms, dm, where = 0.0, math.inf, ""
        for loop, ms_list in self.margins.items():
            for m in ms_list:
                m_ms = m["ms"] if m.get("stable", True) else math.inf
                if m_ms > ms:
                    ms, where = m_ms, m.get("plant", loop)
                dm = min(dm, m.get("dm_s", math.inf) if m.get("stable", True) else 0.0)
        return ms, dm, where

    def meets(self, floor_ms: float, floor_dm_s: float) -> bool:
        ms, dm, _ = self.worst()
        return ms <= floor_ms and dm >= floor_dm_s

    def gains_sets(self, loop_keys: dict[str, str]) -> dict[str, float]:
        """The candidate as dotted ``gains.*`` overrides."""
        out = {}
        for loop, g in self.loops.items():
            out.update({f"gains.{loop_keys[loop]}.{k}": float(v) for k, v in g.items()})
        for sec, vals in self.noises.items():
            out.update({f"gains.{sec}.{k}": float(v) for k, v in vals.items()})
        return out


def check_metric(metric: str) -> None:
    """TuneError (one line) unless `metric` is a numeric rollout row column."""
    numeric = [c.name for c in row.COLUMNS if c.dtype in ("float", "int") and c.unit]
    if metric not in numeric:
        raise TuneError(f"tune.select.metric: {metric!r} is not a numeric rollout row column "
                        f"(columns: {', '.join(numeric)})")


def flights(scn: scenario.Scenario, cands: list[Candidate], rollouts: int, seed_offset: int,
            loop_keys: dict[str, str]) -> scenario.Scenario:
    """The scenario's conditions x the candidates, as design cases named
    ``CASE/CANDIDATE`` with ``gains.label`` the candidate's name; no traces or
    logs.  Condition order: for each of the scenario's cases, every candidate."""
    raw = copy.deepcopy(scn.tree)
    sc = scn.spec
    raw["rollouts"] = rollouts
    raw["seed"] = (sc.seed + seed_offset) % (2**31 - 1)
    raw.setdefault("output", {}).update({"trace_rollouts": [], "record_rollouts": []})
    orig = [c.model_dump() for c in sc.design.cases] or [{"name": "all", "set": {}}]
    cases = []
    for c in orig:
        for cand in cands:
            cases.append({"name": f"{c['name']}/{cand.name}",
                          "set": {**c["set"], **cand.gains_sets(loop_keys), "gains.label": cand.name}})
    raw["design"] = {**{k: v for k, v in raw.get("design", {}).items() if k != "cases"}, "cases": cases}
    try:
        return scenario.Scenario(source=scn.source, tree=raw, spec=scenario.Spec.model_validate(raw))
    except Exception as e:
        from pydantic import ValidationError
        from harness.scenario import wording
        if isinstance(e, ValidationError):
            raise TuneError(wording._one_line(f"{scn.source} (tune's candidate flights)", e)) from None
        raise


def _penalised(r: dict, metric: str, penalty: float) -> float:
    v = r.get(metric)
    if r["failed"] or v is None or not math.isfinite(float(v)):
        return penalty
    return float(v)


def table(rows: list[dict], conditions: list[dict], metric: str, penalty: float) -> dict[str, dict[tuple, dict]]:
    """{candidate: {(world condition, rollout): {"score": penalised metric, "failed": bool}}}: the
    world condition is the condition's values without the case name and ``gains.*`` (the
    scenario's own condition, which all candidates fly on the same noise draws)."""
    out: dict[str, dict[tuple, dict]] = {}
    for r in rows:
        values = conditions[r["condition"]]
        world = values["case"].rsplit("/", 1)[0]
        key = (world, tuple(sorted((k, repr(v)) for k, v in values.items()
                                   if k != "case" and not k.startswith("gains."))), r["rollout"])
        out.setdefault(values["gains.label"], {})[key] = {"score": _penalised(r, metric, penalty),
                                                          "failed": bool(r["failed"])}
    return out


def scores(tab: dict[str, dict[tuple, dict]]) -> dict[str, dict[str, Any]]:
    """Per candidate: the mean penalised score over every (condition, rollout),
    and per condition its mean and failure count."""
    out = {}
    for name, flights_ in tab.items():
        per: dict[str, list] = {}
        for (world, _, _), v in flights_.items():
            per.setdefault(world, []).append(v)
        out[name] = {"score": float(np.mean([v["score"] for v in flights_.values()])),
                     "n": len(flights_), "n_failed": sum(v["failed"] for v in flights_.values()),
                     "per_condition": {w: {"score": float(np.mean([v["score"] for v in vs])),
                                           "n_failed": sum(v["failed"] for v in vs), "n": len(vs)}
                                       for w, vs in per.items()}}
    return out


def paired_factor(x: np.ndarray, y: np.ndarray, seed: int = 0, n_boot: int = N_BOOT) -> dict[str, Any]:
    """mean(x) / mean(y) over paired flights x[i], y[i], with a 95% percentile
    bootstrap interval resampling the pairs (seeded: the same numbers give the same interval)."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    f = float(x.mean() / y.mean()) if y.mean() > 0 else math.inf
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(x), size=(n_boot, len(x)))
    with np.errstate(divide="ignore", invalid="ignore"):
        boot = x[idx].mean(1) / y[idx].mean(1)
    lo, hi = np.percentile(boot[np.isfinite(boot)], [2.5, 97.5]) if np.isfinite(boot).any() else (math.inf, math.inf)
    return {"factor": f, "ci95": [float(lo), float(hi)], "n": int(len(x))}


def confirm(tab: dict[str, dict[tuple, dict]], winner: str) -> dict[str, Any]:
    """The confirmation's verdict on `winner` against the start, on the same
    flights: the pooled paired factor and interval, per condition the factor
    and both failure counts; accepted when the interval's upper end is below 1
    and the winner fails no more rollouts than the start on any condition."""
    a, b = tab[winner], tab[START]
    keys = sorted(set(a) & set(b))
    if not keys or set(a) != set(b):
        raise RuntimeError("tune's confirmation flights are not paired (a bug)")
    x = np.array([a[k]["score"] for k in keys])
    y = np.array([b[k]["score"] for k in keys])
    pooled = paired_factor(x, y)
    per = {}
    for w in sorted({k[0] for k in keys}):
        ks = [i for i, k in enumerate(keys) if k[0] == w]
        per[w] = {**paired_factor(x[ks], y[ks]),
                  "n_failed": int(sum(a[keys[i]]["failed"] for i in ks)),
                  "n_failed_start": int(sum(b[keys[i]]["failed"] for i in ks))}
    worse_fail = [w for w, v in per.items() if v["n_failed"] > v["n_failed_start"]]
    accepted = pooled["ci95"][1] < 1.0 and not worse_fail
    why = ("" if accepted else
           f"{len(worse_fail)} condition(s) with more failures than the start ({', '.join(worse_fail)})" if worse_fail
           else f"the paired factor's 95% interval reaches {pooled['ci95'][1]:.3f} (not below 1)")
    return {"winner": winner, **pooled, "per_condition": per, "accepted": bool(accepted), "why_not": why}
