"""A run's statistics as text, Markdown and flat JSON (`harness run`, the
sweep's printout, summary.json, report.md).  Formatting only: every number
comes from :mod:`reports.stats` (one aggregator), computed once per run as a
:class:`stats.RunStats`.

The flat JSON shape (`harness run --json`, summary.json): per group of
rollouts (all of a run, or one condition) ``n_rollouts``, ``n_failed``,
``failure_causes`` ({cause: count}), ``outcomes`` ({held, failsafe, crash, flyaway: count}),
and for every metric of
:data:`stats.METRICS` its value under its own name (``avg_pos_err_m``, ...),
``NAME_ci95`` ([low, high], the 95% percentile bootstrap interval of that same
statistic, or null) and ``NAME_median`` (the median of the per-rollout
values); a condition adds ``condition``, ``values`` and ``estimator``.
"""
from __future__ import annotations

import math
from typing import Any, Iterable
from pathlib import Path

from reports import stats


def flat(group: dict[str, Any]) -> dict[str, Any]:
    """One group of stats.condition_stats / stats.overall_stats as flat keys."""
    out: dict[str, Any] = {}
    if group.get("condition") is not None:
        out.update(condition=group["condition"], values=group["values"], estimator=group.get("estimator"))
    out.update(n_rollouts=group["n"], n_failed=group["n_failed"], failure_causes=group["failure_causes"],
               outcomes=group["outcomes"])
    for name, agg in group["metrics"].items():
        out[name] = agg["value"]
        out[f"{name}_ci95"] = agg["ci95"]
        out[f"{name}_median"] = agg["median"]
    return out


def json_view(rs: stats.RunStats, scenario: str | None = None, every_condition: bool = False) -> dict[str, Any]:
    """`harness run --json` and summary.json: the overall group's flat keys at
    the top, ``conditions`` (a list of flat groups) when there are several
    (summary.json: always), ``variant_factors`` when the design compares
    estimators, ``gains_factors`` when it compares gain sets (harness tune's
    comparison)."""
    obj = dict(flat(rs.overall))
    if scenario is not None:
        obj["scenario"] = scenario
    if len(rs.conditions) > 1 or every_condition:
        obj["conditions"] = [flat(c) for c in rs.conditions]
    if rs.factors:
        obj["variant_factors"] = rs.factors
    if rs.gains_factors:
        obj["gains_factors"] = rs.gains_factors
    return obj


def summarize(rows: Iterable[dict[str, Any]]) -> dict[str, Any]:
    """The flat view of stats.overall_stats(rows) (for scripts and tests)."""
    return flat(stats.overall_stats(list(rows)))


def by_condition(rows: list[dict[str, Any]], conditions: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The flat view of stats.condition_stats(rows, conditions)."""
    return [flat(c) for c in stats.condition_stats(rows, conditions)]


variant_factors = stats.variant_factors    # for the benchmark scripts; the code is in stats


def _fmt(v, nd=3):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return f"{v:.{nd}f}"


def _with_ci(agg: dict[str, Any], nd: int = 3) -> str:
    ci = agg.get("ci95")
    return _fmt(agg.get("value"), nd) + (f" [{_fmt(ci[0], nd)}, {_fmt(ci[1], nd)}]" if ci else "")


def table_rows(rs: stats.RunStats) -> tuple[list[str], list[list[str]]]:
    head = ["condition", "n", "failed", "avg pos err m [95% CI]", "max pos err m", "alt std m", "roll/pitch std deg",
            "vel est rmse m/s", "alt est rmse m"]
    body = []
    items = rs.conditions if len(rs.conditions) > 1 else []
    for g in items + [rs.overall]:
        m = g["metrics"]
        name = ", ".join(f"{k}={v}" for k, v in g["values"].items()) if g["condition"] is not None else "all"
        body.append([name or "-", str(g["n"]), str(g["n_failed"]), _with_ci(m["avg_pos_err_m"]),
                     _fmt(m["max_pos_err_m"]["value"]), _fmt(m["alt_std_m"]["value"], 4),
                     _fmt(m["rollpitch_std_deg"]["value"]), _fmt(m["vel_est_rmse_mps"]["value"]),
                     _fmt(m["alt_est_rmse_m"]["value"], 4)])
    return head, body


def text_table(rs: stats.RunStats) -> str:
    head, body = table_rows(rs)
    w = [max(len(h), *(len(r[i]) for r in body)) for i, h in enumerate(head)]
    line = lambda cells: "  ".join(c.rjust(w[i]) if i else c.ljust(w[i]) for i, c in enumerate(cells))
    return "\n".join([line(head), line(["-" * x for x in w])] + [line(r) for r in body])


def markdown(head: list[str], body: list[list[Any]]) -> str:
    """A Markdown table (cells as text, '|' escaped)."""
    md = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    md += ["| " + " | ".join(str(c).replace("|", "\\|") for c in r) + " |" for r in body]
    return "\n".join(md)


def markdown_table(rs: stats.RunStats) -> str:
    return markdown(*table_rows(rs))


def failure_text(group: dict[str, Any]) -> str:
    """'3 failed (flyaway: 1, failsafe_land: 2); outcomes held 61, failsafe 2, crash 0, flyaway 1'."""
    causes = ", ".join(f"{k}: {v}" for k, v in group["failure_causes"].items())
    outcomes = stats.outcome_text(group.get("outcomes", {}))
    return (f"{group['n_failed']} failed" + (f" ({causes})" if causes else "")
            + (f"; outcomes {outcomes}" if outcomes else ""))


def markdown_report(name: str, description: str, rs: stats.RunStats) -> str:
    o = rs.overall
    return "\n".join([
        f"# {name}", "", description, "",
        f"{o['n']} rollouts, {failure_text(o)}; failed rollouts are excluded from the values.",
        "", markdown_table(rs), "",
        "Position error is horizontal, from the setpoint, over the hold phase, from the true state.",
        "Max pos err is the worst rollout's; std columns pool the within-flight variance of all rollouts (rms).",
        "Intervals are 95% percentile bootstrap intervals of the statistic shown.", ""]
        + factor_lines(rs.factors))


def all_factor_lines(rs: stats.RunStats) -> list[str]:
    """The run's estimator-variant factors, then its gain-set factors (harness tune's comparison)."""
    return factor_lines(rs.factors) + factor_lines(rs.gains_factors, " gains")


def factor_lines(factors: list[dict[str, Any]], what: str = "") -> list[str]:
    """One line per factor: "A / B metric: ratio (CI); failed ..."; `what`
    names what A and B are (" gains" for gain sets, "" for estimator variants)."""
    lines = []
    for f in factors:
        if f["factor"] is None:
            continue
        ci = f" (95% CI {f['ci95'][0]:.2f} to {f['ci95'][1]:.2f})" if f["ci95"] else ""
        cond = ", ".join(f"{k}={v}" for k, v in f["condition"].items())
        ci = ci and (ci[:-1] + ", paired)" if f.get("paired") else ci)
        lines.append(f"{f['variant']} / {f['reference']}{what} {f['metric']}: {f['factor']:.2f}x{ci}; failed "
                     f"{f['failed'][0]}/{f['n'][0]} vs {f['failed'][1]}/{f['n'][1]}" + (f" [{cond}]" if cond else ""))
    return lines


REPLAY_ERRORS = (("vel_err_mps", "vel err m/s"), ("pos_err_m", "pos err m"), ("alt_err_m", "alt err m"),
                 ("rollpitch_err_deg", "roll/pitch err deg"))


def replay_text(results: list[dict[str, Any]]) -> str:
    """`harness replay`'s printout: a line per replayed log (steps, flow source,
    skipped messages, notes), then :func:`replay_table`."""
    lines = []
    for r in results:
        if r.get("error"):
            continue
        skipped = "; ".join(f"{t}: " + ", ".join(f"{n} {why}" for why, n in rs.items())
                            for t, rs in r["skipped"].items())
        src = {"flow": "/flow", "image": "/camera/image"}.get(r["flow"], "none (oracle)")
        lines.append(f"{r['log']}: {r['estimator']}, {r['steps']} steps, flow from {src}; "
                     f"messages skipped: {skipped or 'none'}")
        lines += [f"  note: {n}" for n in r["notes"]]
    return "\n".join(lines + [replay_table(results)])


def replay_table(results: list[dict[str, Any]]) -> str:
    """`harness replay`'s text: one row per log and error, the statistics as
    columns (results as replay's --json lists them under "logs"), and what each
    log's errors are measured against (its truth, or its reference estimate)."""
    head = ["log", "estimator", "against", "error", "rmse", "mean", "median", "std", "min", "max"]
    body = []
    for r in results:
        name = Path(r["log"]).name
        if r.get("error"):
            body.append([name, r.get("estimator") or "-", "-", "not replayed (error above)"] + [""] * 6)
            continue
        if not r.get("metrics"):
            body.append([name, r["estimator"], "-", "no truth or reference in the log"] + [""] * 6)
            continue
        ref = r["metrics"].get("reference", "truth")
        for key, label in REPLAY_ERRORS:
            s = r["metrics"].get(key)
            if s is not None:
                body.append([name, r["estimator"], ref, label] + [_fmt(s[k], 4) for k in
                                                                 ("rmse", "mean", "median", "std", "min", "max")])
    w = [max(len(h), *(len(row[i]) for row in body)) if body else len(h) for i, h in enumerate(head)]
    line = lambda cells: "  ".join(c.rjust(w[i]) if i > 3 else c.ljust(w[i]) for i, c in enumerate(cells)).rstrip()
    return "\n".join([line(head), line(["-" * x for x in w])] + [line(row) for row in body])


# ---- the command line's printouts (harness/cli/main.py prints these) ---------------------------

def run_text(rs: stats.RunStats, spec) -> str:
    """`harness run`'s text: the header line, the table, failures and the variant factors."""
    lines = [f"{spec.name}: {rs.overall['n']} rollouts x {spec.sim.duration_s:g} s "
             f"(hold from {spec.flight.hold_start_s:g} s), estimator {spec.estimator.variant}", text_table(rs)]
    if rs.overall["n_failed"]:
        lines.append(f"failures: {failure_text(rs.overall)}, excluded from the values")
    return "\n".join(lines + all_factor_lines(rs))


def sweep_text(run, rs: stats.RunStats, written: list[Path] | None = None, recorded: bool = False) -> str:
    """`harness sweep`'s text: the table, the factors, what was flown and where it went.
    `run`: the rundir.Run the sweep returned (batches_flown/reused set)."""
    out = Path(run.path)
    lines = [text_table(rs), *all_factor_lines(rs),
             f"batches: {len(run.batches_flown or [])} flown, {len(run.batches_reused or [])} reused",
             f"results: {out / 'results'}"]
    if recorded:
        from harness.experiment import rundir
        logs = rundir.flight_logs(out)
        lines.append(f"flight logs: {out / 'mcap'} ({len(logs)} MCAP files; `harness replay` reads them)")
    if written is not None and out / "report.html" in written:      # only what was written (no plotly: no report)
        lines.append(f"report:  {out / 'report.html'}")
    return "\n".join(lines)


def tune_text(res) -> str:
    """`harness tune`'s text from its harness.api.TuneResult: per loop the gains before and after and the
    worst sensitivity peak over the identified plants, per filter the fitted noises, the time, the files."""
    lines = []
    for loop, d in res.designs.items():
        worst = max(m["ms"] for m in d["margins_tuned"])
        lines.append(f"{loop}: " + ", ".join(f"{k} {d['start'][k]:.3g} -> {d['tuned'][k]:.3g}" for k in d["tuned"])
                     + f"; max Ms over {len(d['plants'])} plants {worst:.3f} ({d['status']}, {d['iterations']} iterations)")
    for k, v in res.noises.items():
        lines.append(f"{k}: " + (", ".join(f"{n} {x:.4g}" for n, x in v["values"].items()) if "values" in v
                                 else f"not fitted ({v['error']})")
                     + (f"; not written ({v['not_written']})" if v.get("not_written") and "values" in v else ""))
    j = res.info.get("judge")
    if j:
        sel = {c["name"]: c["selection"] for c in j["candidates"] if c["selection"]}
        lines.append(f"judge: {len(sel)} candidates flown, best {j['best']} (score {sel[j['best']]['score']:.4g}, "
                     f"start {sel['start']['score']:.4g}); written: {j['chosen']}: {j['verdict']}")
    tm = res.timing_s
    lines.append(f"time: flights {tm['flights']:.1f} s, identification {tm['identification']:.1f} s, design "
                 f"{tm['design']:.1f} s, noise fit {tm['noise_fit']:.1f} s, judge {tm.get('judge', 0.0):.1f} s, "
                 f"total {tm['total']:.1f} s")
    lines += [f"gains:   {res.gains_path}", f"details: {res.details_path}", f"compare: {res.compare_scenario}"]
    return "\n".join(lines)
