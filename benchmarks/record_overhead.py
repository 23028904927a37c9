"""What recording K flight logs adds to a sweep (issue 15: at most 20% at CPU size).

Flies the same sweep with and without `--record K` in fresh child processes,
each with an empty persistent compile cache (the recording program compiles
apart: its compile is part of the cost), alternating the order, and reports
the wall times side by side, the ratio, and the MCAP bytes written.  Raw JSON
in benchmarks/results/record-overhead-<backend>.json.

    python benchmarks/record_overhead.py [--scenario S] [--rollouts N] [--record K] [--pairs P]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def fly(scenario: str, rollouts: int, record: int | None, work: Path) -> dict:
    out = work / ("rec" if record else "plain")
    env = dict(os.environ, JAX_COMPILATION_CACHE_DIR=str(work / ("cache-rec" if record else "cache-plain")))
    cmd = [sys.executable, "-m", "harness", "sweep", scenario, "--set", f"rollouts={rollouts}", "--out", str(out)]
    if record:
        cmd += ["--record", str(record)]
    t0 = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, env=env)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        raise SystemExit(f"record_overhead: {' '.join(cmd)} failed:\n{r.stderr[-2000:]}")
    logs = sorted((out / "mcap").glob("*.mcap")) if record else []
    return {"wall_s": wall, "logs": len(logs), "mcap_bytes": sum(p.stat().st_size for p in logs)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenario", default="scenarios/paper_table.toml")
    ap.add_argument("--rollouts", type=int, default=32)
    ap.add_argument("--record", type=int, default=2)
    ap.add_argument("--pairs", type=int, default=2)
    a = ap.parse_args(argv)
    import jax
    from harness.experiment import rundir
    runs = []
    for i in range(a.pairs):
        order = (None, a.record) if i % 2 == 0 else (a.record, None)
        pair = {}
        for rec in order:
            with tempfile.TemporaryDirectory() as d:
                pair["record" if rec else "plain"] = fly(a.scenario, a.rollouts, rec, Path(d))
        pair["ratio"] = pair["record"]["wall_s"] / pair["plain"]["wall_s"]
        runs.append(pair)
        print(f"pair {i}: plain {pair['plain']['wall_s']:.1f} s, --record {a.record} {pair['record']['wall_s']:.1f} s "
              f"({pair['record']['logs']} logs, {pair['record']['mcap_bytes'] / 1e6:.1f} MB): ratio {pair['ratio']:.3f}")
    ratios = sorted(p["ratio"] for p in runs)
    import statistics
    res = {"command": f"python benchmarks/record_overhead.py --scenario {a.scenario} --rollouts {a.rollouts} "
                      f"--record {a.record} --pairs {a.pairs}",
           "backend": jax.default_backend(), "machine": platform.platform(), "cpu_count": os.cpu_count(),
           "commit": rundir.git_commit(short=True),
           "runs": runs, "ratio_max": ratios[-1], "ratio_median": statistics.median(ratios),
           "date": time.strftime("%Y-%m-%d")}
    path = ROOT / "benchmarks" / "results" / f"record-overhead-{jax.default_backend()}.json"
    path.write_text(json.dumps(res, indent=1) + "\n")
    print(f"overhead of --record {a.record}: median {100 * (res['ratio_median'] - 1):.1f}%, "
          f"max {100 * (res['ratio_max'] - 1):.1f}% ({path.relative_to(ROOT)})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
