"""The paired factor of one run's metric to another's, condition by condition, where both flew
the same scenario but for the overridden keys (the same seeds fly the same draws: common random
numbers, so the bootstrap resamples flight pairs).  Rows only; never flies.

    python benchmarks/paired_runs.py RUN_A RUN_B [--metric avg_pos_err_m]
prints, per condition, A's mean / B's mean [95% paired bootstrap CI] and the failures of each.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from harness.experiment import rundir  # noqa: E402
from reports import stats  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("run_a", type=Path)
    ap.add_argument("run_b", type=Path)
    ap.add_argument("--metric", default="avg_pos_err_m")
    a = ap.parse_args(argv)
    try:
        ra, rb = rundir.read_run(a.run_a), rundir.read_run(a.run_b)
    except rundir.RunDirError as e:
        print(f"paired_runs: {e}", file=sys.stderr)
        return 2
    if ra.conditions != rb.conditions:
        print(f"paired_runs: {a.run_a} and {a.run_b} fly different conditions", file=sys.stderr)
        return 2
    n = len(ra.conditions)
    rows = [dict(r, condition=r["condition"]) for r in ra.rows] + [dict(r, condition=r["condition"] + n) for r in rb.rows]
    conds = ra.conditions + rb.conditions
    label = lambda ci, r: "a" if ci < n else "b"
    print(f"| condition | N a / b | failed a / b | {a.metric}: a / b [95% CI] | |\n|---|---|---|---|---|")
    for f in stats.paired_factors(rows, conds, label, lambda k: False, "b", a.metric):
        ci = f"[{f['ci95'][0]:.2f}, {f['ci95'][1]:.2f}]" if f["ci95"] else ""
        name = ", ".join(f"{k}={v}" for k, v in f["condition"].items()) or "all"
        fac = "-" if f["factor"] is None else f"{f['factor']:.2f}"
        print(f"| {name} | {f['n'][0]} / {f['n'][1]} | {f['failed'][0]} / {f['failed'][1]} | {fac} {ci} | "
              f"{'paired' if f['paired'] else 'unpaired'} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
