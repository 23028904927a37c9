"""How long a sweep spends writing its flight logs (the part of `--record K`'s overhead that is
the mcap writer's: benchmarks/record_overhead.py times the whole sweep with and without).

One `harness sweep` of the scenario with `--record K` into a fresh folder, in this process, with
`harness.experiment.sweep.write_logs` timed around each call:

    python benchmarks/log_write.py --rollouts 16 --record 2
prints one JSON line: the logs written and the seconds spent writing them, per batch.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default=str(ROOT / "scenarios" / "paper_table.toml"))
    ap.add_argument("--rollouts", type=int, default=16)
    ap.add_argument("--record", type=int, default=2)
    a = ap.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    from harness.cli import main as cli
    from harness.experiment import sweep
    write, calls = sweep.write_logs, []

    def timed(*args, **kw):
        t0 = time.perf_counter()
        paths = write(*args, **kw)
        calls.append({"logs": len(paths), "write_s": round(time.perf_counter() - t0, 2)})
        return paths

    sweep.write_logs = timed
    with tempfile.TemporaryDirectory(prefix="log-write-") as out:
        rc = cli.main(["sweep", a.scenario, "--set", f"rollouts={a.rollouts}", "--record", str(a.record),
                       "--out", str(Path(out) / "run")])
    print(json.dumps({"scenario": Path(a.scenario).name, "rollouts": a.rollouts, "record": a.record, "rc": rc,
                      "batches": calls, "logs": sum(c["logs"] for c in calls),
                      "write_s": round(sum(c["write_s"] for c in calls), 2)}))
    return rc


if __name__ == "__main__":
    sys.exit(main())
