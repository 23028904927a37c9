"""The CI regression gate: fly scenarios/regression.toml into its run
directory (a sweep, so it resumes and reuses finished batches) and compare
each condition's metrics with tests/baselines/regression.json
(reports/regression.py holds the statistics), or rewrite that baseline.
It joins the simulator and the statistics, so it lives above both."""
from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

from harness import config, rundir, sweep
from reports import regression

ROOT = Path(__file__).resolve().parent.parent
SCENARIO = ROOT / "scenarios" / "regression.toml"
BASELINE = ROOT / "tests" / "baselines" / "regression.json"


class BaselineError(Exception):
    """A missing or unreadable baseline file (one line, for the CLI)."""


def scenario_info(sc: config.Scenario, sets: list[str]) -> dict:
    return {"name": sc.name, "seed": sc.seed, "rollouts": sc.rollouts, "sets": list(sets),
            "resolved_sha256": hashlib.sha256(rundir.resolved_toml(sc).encode()).hexdigest()[:16]}


def read_baseline(path: Path) -> dict:
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise BaselineError(f"{path}: no baseline; make one with make regress-update MSG=\"why\"") from None
    except (OSError, ValueError) as e:
        raise BaselineError(f"{path}: unreadable baseline ({e})") from None


def gate(scenario: Path = SCENARIO, sets: list[str] = (), baseline: Path = BASELINE, out: Path | None = None,
         update_reason: str | None = None, verbose: bool = False) -> int:
    """Fly the scenario and compare (0 pass, 1 fail) or, with update_reason,
    rewrite the baseline (0).  Prints the table and the verdict."""
    sc, raw = config.load(scenario, list(sets))
    if update_reason is not None and not update_reason.strip():
        raise config.ScenarioError("regress --update: a reason is required (make regress-update MSG=\"why\")")
    if sc.rollouts < 3:
        raise config.ScenarioError(f"{scenario}: rollouts: the gate needs >= 3 per condition (got {sc.rollouts})")
    base = None if update_reason is not None else read_baseline(baseline)
    res = sweep.sweep(sc, raw, str(scenario), out, display=sys.stderr.isatty())   # rows only: the gate writes no report
    rows, conds = res.result.rows, res.result.conditions
    info, plat = scenario_info(sc, list(sets)), rundir.fingerprint()
    if update_reason is not None:
        try:
            rel = str(Path(baseline).resolve().relative_to(ROOT))
        except ValueError:
            rel = str(baseline)
        doc = regression.build(rows, conds, reason=update_reason, commit=rundir.git_commit(ignore=(rel,)),
                               platform=plat, scenario=info)
        Path(baseline).parent.mkdir(parents=True, exist_ok=True)
        rundir.write_json(Path(baseline), doc)
        print(f"baseline written: {baseline} ({len(conds)} conditions x {sc.rollouts} rollouts, "
              f"{doc['n_checks']} checks; commit {doc['commit']}; reason: {doc['reason']})")
        return 0
    cmp = regression.compare(base, rows, conds, platform=plat, scenario=info)
    rundir.write_json(res.out / "regression.json",
                      {"ok": cmp.ok, "exact": cmp.exact, "exact_detail": cmp.exact_detail, "problems": cmp.problems,
                       "baseline": str(baseline), "baseline_commit": base.get("commit"),
                       "checks": [c.__dict__ for c in cmp.checks]})
    print(f"baseline: {baseline} (commit {base.get('commit')}; reason: {base.get('reason')})")
    print(regression.table(cmp, only_notable=cmp.ok and not verbose))
    n_bad = sum(c.failed for c in cmp.checks)
    print(f"statistical check: {len(cmp.checks) - n_bad} of {len(cmp.checks)} pass"
          + (f", {n_bad} WORSE" if n_bad else "") + f" (family-wise alpha {base.get('family_alpha')})")
    print(f"exact check: {cmp.exact}: {cmp.exact_detail}")
    for p in cmp.problems:
        print(f"problem: {p}")
    if cmp.ok:
        print("regression gate: pass")
        return 0
    print("regression gate: FAIL" + (" (if the change is intended: make regress-update MSG=\"why\")"
                                     if cmp.exact == "differs" and not n_bad else ""))
    return 1
