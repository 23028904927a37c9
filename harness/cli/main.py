"""``harness``: the command line.  It parses arguments and calls the library."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from harness.scenario import config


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
    rl.add_argument("logs", nargs="+", type=Path, metavar="LOG.mcap", help="flight logs, or folders of them")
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
    ref = sub.add_parser("reference", help="print the scenario reference page (Markdown)")
    ref.add_argument("--out", type=Path, default=None, help="write it to this file instead")
    return ap


def cmd_run(a) -> int:
    from harness.experiment import runner
    from reports import stats, summary
    sc, raw = config.load(a.scenario, a.set)
    result = runner.run(sc, raw, a.scenario, engine=a.engine)
    rs = stats.run_stats(result.rows, result.conditions)
    if a.json:
        json.dump(summary.json_view(rs, sc.name), sys.stdout, default=float)
        sys.stdout.write("\n")
    else:
        print(f"{sc.name}: {rs.overall['n']} rollouts x {sc.sim.duration_s:g} s "
              f"(hold from {sc.flight.hold_start_s:g} s), estimator {sc.estimator.variant}")
        print(summary.text_table(rs))
        if rs.overall["n_failed"]:
            print(f"failures: {summary.failure_text(rs.overall)}, excluded from the values")
        for line in summary.all_factor_lines(rs):
            print(line)
    return 0


def _record_set(a) -> list[str]:
    """--record K as the scenario override it stands for."""
    if getattr(a, "record", None) is None:
        return list(a.set)
    if a.record < 0:
        raise config.ScenarioError(f"--record: must be >= 0 (got {a.record})")
    return list(a.set) + [f"output.record_rollouts={list(range(a.record))}"]


def cmd_sweep(a) -> int:
    from harness.experiment import sweep
    from harness.apps import outputs
    from reports import summary
    sc, raw = config.load(a.scenario, _record_set(a))
    if a.batch_rollouts is not None and a.batch_rollouts < 1:
        raise config.ScenarioError(f"--batch-rollouts: must be >= 1 (got {a.batch_rollouts})")
    backend = sweep.local_backend
    if a.ray:
        from harness.experiment import ray_backend
        backend = ray_backend.backend(a.ray)
    res, written, rs = outputs.sweep_and_report(sc, raw, a.scenario, a.out, batch_rollouts=a.batch_rollouts,
                                                backend=backend, engine=a.engine)
    print(summary.text_table(rs))
    for line in summary.all_factor_lines(rs):
        print(line)
    print(f"batches: {len(res.computed)} flown, {len(res.reused)} reused")
    print(f"results: {res.out / 'results'}")
    if sc.output.record_rollouts:
        logs = sorted((res.out / "mcap").glob("*.mcap"))
        print(f"flight logs: {res.out / 'mcap'} ({len(logs)} MCAP files; `harness replay` reads them)")
    if res.out / "report.html" in written:      # only what was written (no plotly: no report)
        print(f"report:  {res.out / 'report.html'}")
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


def cmd_report(a) -> int:
    from harness.experiment import rundir
    from reports import html
    if a.out is None and len(a.run_dirs) > 1:
        raise config.ScenarioError("report: --out is needed for more than one RUN_DIR")
    runs = [rundir.read_run(d) for d in a.run_dirs]
    out = a.out or a.run_dirs[0] / "report.html"
    html.write(runs, out)
    print(f"report: {out}")
    return 0


def cmd_rundir(a) -> int:
    from harness.experiment import runner, sweep
    sc, raw = config.load(a.scenario, _record_set(a))
    if a.batch_rollouts is not None and a.batch_rollouts < 1:
        raise config.ScenarioError(f"--batch-rollouts: must be >= 1 (got {a.batch_rollouts})")
    # What `sweep` with these options refuses, this refuses too (before naming a directory).
    runner.check_engine(config.conditions(sc, raw, a.scenario), a.engine)
    print(a.out or sweep.default_dir(sc, sweep.run_key(sc, a.engine)))
    return 0


def cmd_regress(a) -> int:
    from harness.apps import gate
    if a.update and a.reason is None:
        raise config.ScenarioError("regress --update: --reason is required (make regress-update MSG=\"why\")")
    return gate.gate(a.scenario or gate.SCENARIO, a.set, a.baseline or gate.BASELINE, a.out,
                        a.reason if a.update else None, a.all)


def cmd_tune(a) -> int:
    from harness.experiment import rundir
    from harness.apps import tune
    from harness.apps import outputs
    sets = list(a.set)
    if a.loops is not None:
        loops = [x.strip() for x in a.loops.split(",") if x.strip()]
        bad = [x for x in loops if x not in tune.LOOP_KEYS]
        if bad or not loops:
            raise config.ScenarioError(f"--loops: {bad[0] if bad else a.loops!r} is not a loop "
                                       f"(allowed: {', '.join(tune.LOOP_KEYS)}, comma-separated)")
        sets.append("tune.loops=[" + ", ".join(f'"{x}"' for x in loops) + "]")
    sc, raw = config.load(a.scenario, sets)
    work = a.work or Path("runs") / f"{sc.name}-tune"
    out = a.out or work / "tuned.toml"
    try:
        info = tune.run(sc, raw, a.scenario, out, work, progress=lambda m: print(m, file=sys.stderr),
                        compare_path=a.compare_scenario)
    except tune.TuneError as e:
        print(f"harness: error: {e} (no gains file written)", file=sys.stderr)
        return 2
    tm = info["timing_s"]
    for loop, d in info["designs"].items():
        worst = max(m["ms"] for m in d["margins_tuned"])
        print(f"{loop}: " + ", ".join(f"{k} {d['start'][k]:.3g} -> {d['tuned'][k]:.3g}" for k in d["tuned"])
              + f"; max Ms over {len(d['plants'])} plants {worst:.3f} ({d['status']}, {d['iterations']} iterations)")
    for k, v in info["noises"].items():
        print(f"{k}: " + (", ".join(f"{n} {x:.4g}" for n, x in v["values"].items()) if "values" in v
                          else f"not fitted ({v['error']})")
              + (f"; not written ({v['not_written']})" if v.get("not_written") and "values" in v else ""))
    print(f"time: flights {tm['flights']:.1f} s, identification {tm['identification']:.1f} s, design {tm['design']:.1f} s, "
          f"noise fit {tm['noise_fit']:.1f} s, total {tm['total']:.1f} s")
    print(f"gains:   {out}")
    print(f"details: {work / rundir.TUNE_FILE}")
    cmp_path = Path(info["compare_scenario"])
    print(f"compare: {cmp_path}")
    if not a.compare:
        return 0
    import time
    from reports import summary
    t0 = time.perf_counter()
    res, written, rs = outputs.fly_comparison(cmp_path, a.compare_set, work / rundir.TUNE_FILE)
    print(summary.text_table(rs))
    for line in summary.all_factor_lines(rs):
        print(line)
    print(f"comparison: {time.perf_counter() - t0:.1f} s; results: {res.out / 'results'}")
    if res.out / "report.html" in written:
        print(f"report:  {res.out / 'report.html'}")
    return 0


def cmd_replay(a) -> int:
    from harness.experiment import flightlog
    from harness.apps import replay
    from reports import summary
    logs = replay.logs_in(a.logs)
    many = len(logs) > 1
    for dest in (a.out, a.csv):
        if dest is not None and many:
            dest.mkdir(parents=True, exist_ok=True)
    results, failed = [], 0
    for path in logs:
        try:
            results.append(replay.replay_log(
                path, a.set, a.estimator, a.scenario, a.flow, a.from_s,
                csv_path=None if a.csv is None else (a.csv / f"{path.stem}.csv" if many else a.csv),
                out_path=None if a.out is None else (a.out / f"{path.stem}.replay.mcap" if many else a.out)))
        except (flightlog.LogError, config.ScenarioError) as e:
            failed += 1
            results.append({"log": str(path), "estimator": a.estimator, "error": str(e)})
            print(f"harness: error: {e}", file=sys.stderr)
    if a.json:
        json.dump({"logs": results}, sys.stdout, default=float)
        sys.stdout.write("\n")
    else:
        print(summary.replay_text(results))
    return 2 if failed else 0


def cmd_reference(a) -> int:
    text = config.reference_markdown() + "\n"
    if a.out:
        a.out.write_text(text)
    else:
        sys.stdout.write(text)
    return 0


def main(argv: list[str] | None = None) -> int:
    a = _parser().parse_args(argv)
    try:
        return {"run": cmd_run, "sweep": cmd_sweep, "validate": cmd_validate, "list": cmd_list,
                "reference": cmd_reference, "report": cmd_report, "rundir": cmd_rundir,
                "regress": cmd_regress, "tune": cmd_tune, "replay": cmd_replay}[a.cmd](a)
    except config.ScenarioError as e:
        print(f"harness: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # an unwritable or full output folder outside a sweep's own handling
        print(f"harness: error: {getattr(e, 'filename', '') or ''}: {e.strerror or e}", file=sys.stderr)
        return 2
    except Exception as e:  # a texture file that exists but is not an image
        from harness.experiment.flightlog import LogError
        from harness.experiment.rundir import RunDirError
        from harness.world.textures import TextureError
        from harness.apps.gate import BaselineError
        from harness.apps.outputs import ReportError
        if isinstance(e, (RunDirError, BaselineError, ReportError, LogError)):
            print(f"harness: error: {e}", file=sys.stderr)
            return 2
        if not isinstance(e, TextureError):
            raise
        print(f"harness: error: floor.texture: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("harness: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
