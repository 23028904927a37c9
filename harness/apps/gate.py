"""The CI regression gate: fly scenarios/regression.toml into its run
directory (a sweep, so it resumes and reuses finished batches) and compare
each condition's metrics with tests/baselines/regression.json
(reports/regression.py holds the statistics), or rewrite that baseline.
It joins the simulator and the statistics, so it lives above both.

``python -m harness.apps.gate learn LABEL=RUN_DIR ...`` (re)learns the paired
check's tolerance from runs of the unchanged code (other batch sizes, the
rollout axis sharded, other platforms) and writes it into the baseline."""
from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path

from harness import scenario
from harness.experiment import rundir, sweep
from reports import regression
from harness import paths
from harness.errors import BaselineError

ROOT = paths.ROOT
SCENARIO = ROOT / "scenarios" / "regression.toml"
BASELINE = ROOT / "tests" / "baselines" / "regression.json"


def scenario_info(sc: scenario.Spec, sets: list[str]) -> dict:
    """The regression scenario as the baseline records it; its hash is over the
    resolved scenario without ``tune.*``, which no flight reads (a key added
    there would otherwise make every baseline stale with its rows unchanged)."""
    tree = sc.model_dump(mode="json")
    tree.pop("tune", None)
    return {"name": sc.name, "seed": sc.seed, "rollouts": sc.rollouts, "sets": list(sets),
            "resolved_sha256": hashlib.sha256(json.dumps(tree, sort_keys=True).encode()).hexdigest()[:16]}


def read_baseline(path: Path) -> dict:
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise BaselineError(f"{path}: no baseline; make one with make regress-update MSG=\"why\"") from None
    except (OSError, ValueError) as e:
        raise BaselineError(f"{path}: unreadable baseline ({e})") from None


def layout(out: Path) -> str:
    """How the rollouts were cut and spread: local devices and each group's
    batch size (part of the platform for the exact check: another batch size
    or a sharded rollout axis rounds differently, so only the paired check
    applies)."""
    import jax
    try:
        batches = (rundir.read_manifest(out) or {})["batches"]
        sizes = {}
        for b in batches:
            sizes.setdefault(b["group"], b["size"])
        cut = "batches " + ",".join(str(sizes[g]) for g in sorted(sizes))
    except (rundir.RunDirError, KeyError):
        cut = "batches ?"
    n = jax.local_device_count()
    return f"{n} device{'s' if n > 1 else ''}, {cut}"


def _previous_paired(path: Path) -> dict | None:
    """The paired tolerance of the baseline being replaced (an update keeps it)."""
    try:
        old = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None
    return old.get("paired") if old.get("format") == regression.FORMAT else None


def gate(path: Path = SCENARIO, sets: list[str] = (), baseline: Path = BASELINE, out: Path | None = None,
         update_reason: str | None = None, verbose: bool = False, batch_rollouts: int | None = None) -> int:
    """Fly the scenario and compare (0 pass, 1 fail) or, with update_reason,
    rewrite the baseline (0).  Prints the table, one line per check and the
    verdict, which names the checks that failed."""
    scn = scenario.load(path, list(sets))
    sc = scn.spec
    if update_reason is not None and not update_reason.strip():
        raise scenario.ScenarioError("regress --update: a reason is required (make regress-update MSG=\"why\")")
    if sc.rollouts < 3:
        raise scenario.ScenarioError(f"{path}: rollouts: the gate needs >= 3 per condition (got {sc.rollouts})")
    base = None if update_reason is not None else read_baseline(baseline)
    res = sweep.sweep(scn, out, batch_rollouts, display=sys.stderr.isatty())   # rows only
    rows, conds = res.run.rows, res.run.conditions
    info, plat = scenario_info(sc, list(sets)), dict(rundir.fingerprint(), layout=layout(res.out))
    if update_reason is not None:
        try:
            rel = str(Path(baseline).resolve().relative_to(ROOT))
        except ValueError:
            rel = str(baseline)
        paired = _previous_paired(baseline)
        doc = regression.build(rows, conds, reason=update_reason, commit=rundir.git_commit(ignore=(rel,)),
                               platform=plat, scenario=info, paired=paired)
        Path(baseline).parent.mkdir(parents=True, exist_ok=True)
        rundir.write_json(Path(baseline), doc)
        print(f"baseline written: {baseline} ({len(conds)} conditions x {sc.rollouts} rollouts, "
              f"{doc['n_checks']} checks; commit {doc['commit']}; reason: {doc['reason']})")
        print("paired tolerance: " + (f"kept from the previous baseline ({paired['tolerance']:.2g})" if paired else
                                      "none (learn one: python -m harness.apps.gate learn LABEL=RUN_DIR ...)"))
        return 0
    cmp = regression.compare(base, rows, conds, platform=plat, scenario=info)
    rundir.write_json(res.out / rundir.REGRESSION,
                      {"ok": cmp.ok, "failed": cmp.failed_checks, "exact": cmp.exact, "exact_detail": cmp.exact_detail,
                       "paired": cmp.paired, "paired_detail": cmp.paired_detail, "problems": cmp.problems,
                       "baseline": str(baseline), "baseline_commit": base.get("commit"),
                       "checks": [c.__dict__ for c in cmp.checks]})
    print(f"baseline: {baseline} (commit {base.get('commit')}; reason: {base.get('reason')})")
    print(regression.table(cmp, only_notable=not verbose))
    print(verdict_lines(cmp, base))
    return 0 if cmp.ok else 1


def verdict_lines(cmp: regression.Comparison, base: dict) -> str:
    """One line per check, then the verdict (naming the checks that failed)."""
    n_bad = len(cmp.stat_failed)
    rule = cmp.rule_failed
    lines = [f"exact check: {cmp.exact}: {cmp.exact_detail}",
             f"paired check: {cmp.paired}: {cmp.paired_detail}"
             + ("; worse: " + ", ".join(f"{c.condition} {c.metric} {c.paired:+.2g}" for c in cmp.paired_failed[:12])
                + (" ..." if len(cmp.paired_failed) > 12 else "") if cmp.paired_failed else ""),
             "failures rule: " + ("FAIL: " + ", ".join(f"{c.condition} {c.baseline:.0f} -> {c.now:.0f}" for c in rule)
                                  if rule else f"pass (no condition went from 0 failed rollouts to "
                                               f"{base.get('new_failures', regression.NEW_FAILURES)} or more)"),
             f"statistical check: {len(cmp.checks) - n_bad} of {len(cmp.checks)} pass"
             + (f", {n_bad} WORSE" if n_bad else "") + f" (family-wise alpha {base.get('family_alpha')})"]
    lines += [f"problem: {p}" for p in cmp.problems]
    failed = cmp.failed_checks
    if not failed:
        lines.append("regression gate: pass")
    else:
        hint = ""
        if "statistical" not in failed and "failures" not in failed and "problems" not in failed:
            hint = ("; the statistical check passes: if the change is intended, make regress-update MSG=\"why\"")
        lines.append("regression gate: FAIL (" + ", ".join(f"{f} check" if f not in ("failures", "problems") else
                                                         ("failures rule" if f == "failures" else "problems")
                                                         for f in failed) + ")" + hint)
    return "\n".join(lines)


# -- learning the paired tolerance -------------------------------------------

def run_rows(path: Path) -> tuple[list[dict], str]:
    """The rows of a run directory (results/*.parquet) or of a JSON file (a
    list of rows, or {"rows": [...]}), and the platform in words (from the
    run directory's provenance.json, or the JSON's "platform")."""
    path = Path(path)
    if path.is_dir():
        return rundir.rows_and_platform(path)
    doc = json.loads(path.read_text())
    rows = doc if isinstance(doc, list) else doc["rows"]
    return rows, (doc.get("platform", "?") if isinstance(doc, dict) else "?")


def learn_main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="python -m harness.apps.gate learn",
                                 description="learn the paired check's tolerance from runs of the unchanged code")
    ap.add_argument("runs", nargs="+", metavar="LABEL=RUN_DIR", help="a run directory (or JSON of rows) of the "
                    "regression scenario flown by the baseline's code elsewhere (batch size, sharding, platform)")
    ap.add_argument("--baseline", type=Path, default=BASELINE)
    ap.add_argument("--scenario", type=Path, default=SCENARIO)
    ap.add_argument("--multiple", type=float, default=10.0)
    ap.add_argument("--own-above", type=float, default=1e-3,
                    help="a condition that diverged more than this gets its own tolerance")
    ap.add_argument("--leave-above", type=float, default=0.05,
                    help="... unless that exceeds this: it is left to the statistical check")
    ap.add_argument("--dry-run", action="store_true", help="print, do not write the baseline")
    a = ap.parse_args(argv)
    base = read_baseline(a.baseline)
    conds = [c.values for c in scenario.load(a.scenario).conditions]
    runs = []
    for spec in a.runs:
        label, _, path = spec.partition("=")
        rows, words = run_rows(Path(path))
        if not rows:
            raise BaselineError(f"{path}: no rows")
        runs.append({"label": label, "platform": words, "rows": len(rows),
                     "deltas": regression.paired_deltas(base, rows, conds)})
    paired = regression.learn(base, runs, multiple=a.multiple, own_above=a.own_above, leave_above=a.leave_above)
    paired["against"] = {"commit": base.get("commit"), "platform": base.get("platform", {}).get("cpu")}
    for m, run in zip(paired["measured"], runs):
        m["rows"] = run["rows"]
        print(f"{m['label']:14s} {m['platform']}: largest |delta| {m['max_abs_delta']:.2g} at {m['at']}")
    for c, v in paired["divergence"].items():
        own = paired["own"].get(c)
        print(f"  {c:24s} divergence {v:.2g}" + ("" if own is None else
              f"  own tolerance {own['tolerance']:.2g}" if own["tolerance"] is not None else "  left to the statistical check"))
    print(f"tolerance {paired['tolerance']:.2g} ({a.multiple:g} x {paired['tolerance'] / a.multiple:.2g})")
    if not a.dry_run:
        base["paired"] = paired
        rundir.write_json(Path(a.baseline), base)
        print(f"written: {a.baseline}")
    return 0


if __name__ == "__main__":
    if sys.argv[1:2] == ["learn"]:
        sys.exit(learn_main(sys.argv[2:]))
    sys.exit("usage: python -m harness.apps.gate learn LABEL=RUN_DIR ... (the gate itself: harness regress)")
