"""``harness``: the command line.  It parses arguments, calls the Python API (harness/api.py) and\nprints what reports/summary.py makes of the results."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from harness import scenario
from harness.errors import HarnessError, ScenarioError


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="harness", description="Monte Carlo hover harness (optical flow + sonar)")
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run", help="fly a scenario's rollouts and print a summary")
    r.add_argument("scenario")
    r.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a scenario value")
    r.add_argument("--json", action="store_true", help="print one JSON object to stdout")
    r.add_argument("--engine", default="mjx", choices=("mjx", "reference"),
                   help="mjx: the vectorised engine; reference: one rollout at a time, MuJoCo C + OpenCV")
    s = sub.add_parser("sweep", help="fly a scenario into a run directory (rows, summary, report)")
    s.add_argument("scenario")
    s.add_argument("--out", type=Path, default=None, metavar="RUN_DIR")
    s.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    s.add_argument("--ray", default=None, metavar="ADDRESS", help="send batches to a Ray cluster ('local' starts one here)")
    s.add_argument("--batch-rollouts", type=int, default=None, metavar="N",
                   help="rollouts per batch (default: 256 on a CPU, sized to memory on an accelerator)")
    s.add_argument("--engine", default="mjx", choices=("mjx", "reference"),
                   help="mjx: the vectorised engine; reference: one rollout at a time, MuJoCo C + OpenCV")
    s.add_argument("--record", type=int, default=None, metavar="K",
                   help="write rollouts 0..K-1 of every condition as MCAP flight logs to RUN_DIR/mcap/ "
                        "(sets output.record_rollouts)")
    v = sub.add_parser("validate", help="check a scenario file without running it")
    v.add_argument("scenario")
    v.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    sub.add_parser("list", help="list the shipped scenarios")
    rp = sub.add_parser("report", help="write the HTML report of run directories (and their tables as CSV/JSON)")
    rp.add_argument("run_dirs", nargs="+", type=Path, metavar="RUN_DIR")
    rp.add_argument("--out", type=Path, default=None, help="report file (default: RUN_DIR/report.html for one run)")
    rd = sub.add_parser("rundir", help="print the run directory `sweep` would use (takes sweep's options)")
    rd.add_argument("scenario")
    rd.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    rd.add_argument("--out", type=Path, default=None)
    rd.add_argument("--ray", default=None)
    rd.add_argument("--batch-rollouts", type=int, default=None)
    rd.add_argument("--engine", default="mjx", choices=("mjx", "reference"))
    rd.add_argument("--record", type=int, default=None)
    g = sub.add_parser("regress", help="the regression gate: fly the regression scenario and compare with the baselines")
    g.add_argument("scenario", nargs="?", default=None, help="default: scenarios/regression.toml")
    g.add_argument("--baseline", type=Path, default=None, help="default: tests/baselines/regression.json")
    g.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scenario value (e.g. to check that a worse estimator fails)")
    g.add_argument("--out", type=Path, default=None, metavar="RUN_DIR")
    g.add_argument("--update", action="store_true", help="rewrite the baseline instead of comparing")
    g.add_argument("--reason", default=None, help="why the baseline is rewritten (required with --update)")
    g.add_argument("--all", action="store_true", help="print every check, not only those that moved")
    t = sub.add_parser("tune", help="fit the loop gains and filter noises from identification flights (cvxpy)")
    t.add_argument("scenario")
    t.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a scenario value (tune.* too)")
    t.add_argument("--out", type=Path, default=None, metavar="GAINS.toml", help="gains file to write (default: WORK/tuned.toml)")
    t.add_argument("--loops", default=None, metavar="LOOPS", help="comma-separated: altitude,horizontal (default: tune.loops)")
    t.add_argument("--work", type=Path, default=None, metavar="DIR",
                   help="where tune.json (and compare.toml) go (default: runs/NAME-tune)")
    t.add_argument("--compare-scenario", type=Path, default=None, metavar="FILE.toml",
                   help="where to write the comparison scenario (default: WORK/compare.toml)")
    t.add_argument("--compare", action="store_true",
                   help="then fly the comparison scenario (both gain sets, same rollouts) into a run directory with its report")
    t.add_argument("--compare-set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a value of the comparison (e.g. rollouts=1024)")
    rl = sub.add_parser("replay", help="run an estimator open-loop on MCAP flight logs and score it (docs/flight-logs.md)")
    rl.add_argument("logs", nargs="+", type=Path, metavar="LOG.mcap",
                    help="flight logs (MCAP, or PX4 .ulg: imported first), or folders of them")
    rl.add_argument("--estimator", default=None, metavar="VARIANT",
                    help="estimator variant (default: the recording's, else the scenario's)")
    rl.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a scenario value (gains.*, estimator.*, sonar.mount_offset_m, flow.* with --flow image)")
    rl.add_argument("--scenario", type=Path, default=None, metavar="FILE.toml",
                    help="parameters the log does not carry (default: the recording's embedded scenario, else "
                         "scenarios/hover.toml)")
    rl.add_argument("--flow", default="auto", choices=("auto", "flow", "image"),
                    help="flow input: the /flow topic, or the flow sensor run on /camera/image (auto: /flow if present)")
    rl.add_argument("--from-s", type=float, default=None, metavar="S",
                    help="score from this time, s after the first /imu message (default: the recording's hold start, else 0)")
    rl.add_argument("--out", type=Path, default=None, metavar="OUT.mcap",
                    help="write the estimates as MCAP (a folder when several logs are given)")
    rl.add_argument("--csv", type=Path, default=None, metavar="FILE", help="write the estimates as CSV (a folder for several logs)")
    rl.add_argument("--json", action="store_true", help="print one JSON object to stdout")
    im = sub.add_parser("import", help="convert a PX4 ULog (.ulg) or ArduPilot DataFlash log (.bin) into a replayable "
                                       "MCAP flight log (docs/flight-logs.md)")
    im.add_argument("log", type=Path, metavar="LOG.ulg|LOG.bin")
    im.add_argument("--out", type=Path, default=None, metavar="OUT.mcap", help="default: LOG.mcap beside the log")
    im.add_argument("--allow-sparse", action="store_true",
                    help="write it even when its topics are logged too sparsely to replay (for viewing)")
    dg = sub.add_parser("diagnose", help="the flow sensor's axes, sign, scale and time offset, from a log's rotation")
    dg.add_argument("logs", nargs="+", type=Path, metavar="LOG", help="flight logs (.mcap, .ulg or .bin)")
    dg.add_argument("--json", action="store_true", help="print one JSON object to stdout")
    ex = sub.add_parser("export", help="write a flight log (a recording, or a run directory's) as a PX4 ULog or an "
                                       "ArduPilot DataFlash log")
    ex.add_argument("src", type=Path, metavar="RUN_DIR|LOG.mcap")
    fmt = ex.add_mutually_exclusive_group(required=True)
    fmt.add_argument("--ulog", type=Path, metavar="OUT.ulg", help="the ULog to write (a folder when the source holds several logs)")
    fmt.add_argument("--bin", type=Path, metavar="OUT.bin", help="the DataFlash log to write (a folder for several)")
    ref = sub.add_parser("reference", help="print the scenario reference page (Markdown)")
    ref.add_argument("--out", type=Path, default=None, help="write it to this file instead")
    return ap


def cmd_run(a) -> int:
    from harness import api
    from reports import summary
    scn = api.load(a.scenario, a.set)
    run = api.run(scn, engine=a.engine)
    if a.json:
        json.dump(summary.json_view(run.summary, scn.name), sys.stdout, default=float)
        sys.stdout.write("\n")
    else:
        print(summary.run_text(run.summary, scn.spec))
    return 0


def _record_set(a) -> list[str]:
    """--record K as the scenario override it stands for."""
    if getattr(a, "record", None) is None:
        return list(a.set)
    if a.record < 0:
        raise ScenarioError(f"--record: must be >= 0 (got {a.record})")
    return list(a.set) + [f"output.record_rollouts={list(range(a.record))}"]


def _check_batch(a) -> None:
    if a.batch_rollouts is not None and a.batch_rollouts < 1:
        raise ScenarioError(f"--batch-rollouts: must be >= 1 (got {a.batch_rollouts})")


def cmd_sweep(a) -> int:
    from harness import api
    from reports import summary
    scn = api.load(a.scenario, _record_set(a))
    _check_batch(a)
    run = api.sweep(scn, a.out, batch_rollouts=a.batch_rollouts, engine=a.engine, ray=a.ray, display=True)
    print(summary.sweep_text(run, run.summary, run.written, recorded=bool(scn.spec.output.record_rollouts)))
    return 0


def cmd_validate(a) -> int:
    scn = scenario.load(a.scenario, a.set)
    print(f"{a.scenario}: ok ({len(scn.conditions)} condition(s) x {scn.rollouts} rollouts)")
    return 0


def cmd_list(a) -> int:
    for p in sorted(scenario.SCENARIO_DIR.glob("*.toml")):
        try:
            print(f"{p.stem:<16} {scenario.load(p).description}")
        except ScenarioError as e:
            print(f"{p.stem:<16} (invalid: {e})")
    return 0


def cmd_report(a) -> int:
    from harness import api
    if a.out is None and len(a.run_dirs) > 1:
        raise ScenarioError("report: --out is needed for more than one RUN_DIR")
    out = api.report([api.read(d) for d in a.run_dirs], a.out or a.run_dirs[0] / "report.html")
    print(f"report: {out}")
    return 0


def cmd_rundir(a) -> int:
    from harness.experiment import runner, sweep
    scn = scenario.load(a.scenario, _record_set(a))
    _check_batch(a)
    # What `sweep` with these options refuses, this refuses too (before naming a directory).
    runner.check_engine(scn.conditions, a.engine)
    print(a.out or sweep.default_dir(scn.spec, sweep.run_key(scn.spec, a.engine)))
    return 0


def cmd_regress(a) -> int:
    from harness.apps import gate
    if a.update and a.reason is None:
        raise ScenarioError("regress --update: --reason is required (make regress-update MSG=\"why\")")
    return gate.gate(a.scenario or gate.SCENARIO, a.set, a.baseline or gate.BASELINE, a.out,
                     a.reason if a.update else None, a.all)


def cmd_tune(a) -> int:
    import time
    from harness import api
    from reports import summary
    loops = None if a.loops is None else [x.strip() for x in a.loops.split(",") if x.strip()]
    res = api.tune(a.scenario, sets=a.set, out=a.out, work=a.work, loops=loops, compare_scenario=a.compare_scenario,
                   progress=lambda m: print(m, file=sys.stderr), display=True)
    print(summary.tune_text(res))
    if not a.compare:
        return 0
    t0 = time.perf_counter()
    run = api.tune_compare(res, a.compare_set)
    print(summary.text_table(run.summary))
    for line in summary.all_factor_lines(run.summary):
        print(line)
    print(f"comparison: {time.perf_counter() - t0:.1f} s; results: {run.path / 'results'}")
    if run.path / "report.html" in (run.written or []):
        print(f"report:  {run.path / 'report.html'}")
    return 0


def cmd_replay(a) -> int:
    from harness import api
    from reports import summary
    results = api.replay(a.logs, estimator=a.estimator, sets=a.set, scenario=a.scenario, flow=a.flow,
                         from_s=a.from_s, csv=a.csv, out=a.out, strict=False)
    rows = [r.scores if r.error is None else {"log": r.log, "estimator": a.estimator, "error": r.error}
            for r in results]
    for r in results:
        if r.error is not None:
            print(f"harness: error: {r.error}", file=sys.stderr)
    if a.json:
        json.dump({"logs": rows}, sys.stdout, default=float)
        sys.stdout.write("\n")
    else:
        print(summary.replay_text(rows))
    return 2 if any(r.error is not None for r in results) else 0


def cmd_import(a) -> int:
    from harness import api
    res = api.import_log(a.log, a.out, allow_sparse=a.allow_sparse)
    print(f"{a.log} -> {res['out']}")
    for topic, (n, src) in res["topics"].items():
        print(f"  {topic:<20} {n:>7} messages from {src}")
    print(f"  reference: {res['reference'] or 'none (replay will report no errors)'}")
    for n in res["notes"]:
        print(f"  note: {n}")
    return 0


def cmd_diagnose(a) -> int:
    from harness import api
    res = [api.diagnose(p) for p in a.logs]
    if a.json:
        json.dump({"logs": res}, sys.stdout, default=float)
        sys.stdout.write("\n")
        return 0
    for r in res:
        print(f"{r['log']}:")
        for line in r["verdict"]:
            print(f"  {line}")
    return 0


def cmd_export(a) -> int:
    from harness import api
    for src, out, counts in api.export_log(a.src, a.ulog or a.bin, "ulog" if a.ulog else "dataflash"):
        print(f"{src} -> {out}: " + ", ".join(f"{k} {v}" for k, v in counts.items()))
    return 0


def cmd_reference(a) -> int:
    from harness.scenario import reference
    text = reference.reference_markdown() + "\n"
    if a.out:
        a.out.write_text(text)
    else:
        sys.stdout.write(text)
    return 0


COMMANDS = {"run": cmd_run, "sweep": cmd_sweep, "validate": cmd_validate, "list": cmd_list,
            "reference": cmd_reference, "report": cmd_report, "rundir": cmd_rundir,
            "regress": cmd_regress, "tune": cmd_tune, "replay": cmd_replay, "import": cmd_import,
            "export": cmd_export, "diagnose": cmd_diagnose}


def main(argv: list[str] | None = None) -> int:
    a = _parser().parse_args(argv)
    try:
        return COMMANDS[a.cmd](a)
    except HarnessError as e:           # every error a user can cause: one line, its exit code
        print(f"harness: error: {e.line()}", file=sys.stderr)
        return e.exit_code
    except OSError as e:  # an unwritable or full output folder outside a sweep's own handling
        print(f"harness: error: {getattr(e, 'filename', '') or ''}: {e.strerror or e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("harness: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
