"""``harness``: the command line.  It parses arguments and calls the library."""
from __future__ import annotations

import argparse
import datetime as dt
import json
import sys
from pathlib import Path

from harness import config


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="harness", description="Monte Carlo hover harness (optical flow + sonar)")
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run", help="fly a scenario's rollouts and print a summary")
    r.add_argument("scenario")
    r.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a scenario value")
    r.add_argument("--json", action="store_true", help="print one JSON object to stdout")
    s = sub.add_parser("sweep", help="fly a scenario into a run directory (rows, summary, report)")
    s.add_argument("scenario")
    s.add_argument("--out", type=Path, default=None, metavar="RUN_DIR")
    s.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    v = sub.add_parser("validate", help="check a scenario file without running it")
    v.add_argument("scenario")
    v.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    sub.add_parser("list", help="list the shipped scenarios")
    return ap


def _summaries(result):
    from reports import summary
    overall = summary.summarize(result.rows)
    per = summary.by_condition(result.rows, result.conditions)
    return overall, per


def cmd_run(a) -> int:
    from harness import runner
    sc, raw = config.load(a.scenario, a.set)
    result = runner.run(sc, raw, a.scenario)
    overall, per = _summaries(result)
    from reports import summary
    factors = summary.variant_factors(result.rows, result.conditions)
    if a.json:
        obj = dict(overall, scenario=sc.name)
        if len(per) > 1:
            obj["conditions"] = [dict(c) for c in per]
        if factors:
            obj["variant_factors"] = factors
        json.dump(obj, sys.stdout, default=float)
        sys.stdout.write("\n")
    else:
        print(f"{sc.name}: {overall['n_rollouts']} rollouts x {sc.sim.duration_s:g} s "
              f"(hold from {sc.flight.hold_start_s:g} s), estimator {sc.estimator.variant}")
        print(summary.text_table(overall, per))
        if overall["n_failed"]:
            print(f"failed: {overall['n_failed']} ({overall['failure_causes']}), excluded from the averages")
        for line in summary.factor_lines(factors):
            print(line)
    return 0


def cmd_sweep(a) -> int:
    import jax
    from harness import rundir, runner
    from reports import summary
    sc, raw = config.load(a.scenario, a.set)
    out = a.out or rundir.default_dir(sc)
    (out / "results").mkdir(parents=True, exist_ok=True)
    rundir.write_text(out / "scenario.resolved.toml", rundir.resolved_toml(sc))
    started = dt.datetime.now(dt.timezone.utc)
    result = runner.run(sc, raw, a.scenario)
    ended = dt.datetime.now(dt.timezone.utc)
    rundir.write_rows(out / "results" / "rollouts.parquet", result.rows)
    if result.traces:
        rundir.write_traces(out / "traces.npz", result.traces)
    overall, per = _summaries(result)
    factors = summary.variant_factors(result.rows, result.conditions)
    rundir.write_json(out / "summary.json", {"overall": overall, "conditions": per, "variant_factors": factors})
    rundir.write_json(out / "provenance.json", rundir.provenance(sc, started, ended, [str(d) for d in jax.devices()]))
    rundir.write_text(out / "report.md", summary.markdown_report(sc.name, sc.description, overall, per))
    print(summary.text_table(overall, per))
    for line in summary.factor_lines(factors):
        print(line)
    print(f"results: {out / 'results' / 'rollouts.parquet'}")
    print(f"report:  {out / 'report.md'}")
    return 0


def cmd_validate(a) -> int:
    sc, raw = config.load(a.scenario, a.set)
    conds = config.conditions(sc, raw, a.scenario)
    print(f"{a.scenario}: ok ({len(conds)} condition(s) x {sc.rollouts} rollouts)")
    return 0


def cmd_list(a) -> int:
    for p in sorted(config.SCENARIO_DIR.glob("*.toml")):
        try:
            sc, _ = config.load(p)
            print(f"{p.stem:<16} {sc.description}")
        except config.ScenarioError as e:
            print(f"{p.stem:<16} (invalid: {e})")
    return 0


def main(argv: list[str] | None = None) -> int:
    a = _parser().parse_args(argv)
    try:
        return {"run": cmd_run, "sweep": cmd_sweep, "validate": cmd_validate, "list": cmd_list}[a.cmd](a)
    except config.ScenarioError as e:
        print(f"harness: error: {e}", file=sys.stderr)
        return 2
    except Exception as e:  # a texture file that exists but is not an image
        from harness.textures import TextureError
        if not isinstance(e, TextureError):
            raise
        print(f"harness: error: floor.texture: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("harness: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
