"""The Python API: what the command line does, as functions that return typed
results (docs/python-api.md).  ``import harness`` exposes these names lazily.

    scn = harness.load("scenarios/paper_table.toml", sets=["rollouts=4"])
    run = harness.sweep(scn, out="runs/pt")      # a run directory, resumable
    run.table                                    # pyarrow.Table, one row per rollout
    run.summary.overall["metrics"]["avg_pos_err_m"]

Errors a user can cause raise :class:`harness.errors.HarnessError` (one line).
"""
from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

from harness import scenario as _scenario
from harness.experiment import rundir as _rundir
from harness.experiment.rundir import Run
from harness.scenario import Scenario

__all__ = ["Run", "Scenario", "ReplayResult", "TuneResult", "load", "sweep", "run", "read", "report", "replay",
           "import_log", "export_log", "diagnose", "tune",
           "tune_compare"]


def load(path: str | Path, sets: Iterable[str] = ()) -> Scenario:
    """A scenario file (or a shipped one by name, e.g. ``"paper_table.toml"``) with ``KEY=VALUE`` overrides."""
    return _scenario.load(path, list(sets))


def _scn(s: Scenario | str | Path, sets: Iterable[str] = ()) -> Scenario:
    return s.with_sets(list(sets)) if isinstance(s, Scenario) else load(s, sets)


def sweep(scn: Scenario | str | Path, out: str | Path | None = None, *, sets: Iterable[str] = (),
          batch_rollouts: int | None = None, engine: str = "mjx", ray: str | None = None,
          display: bool = False, report: bool = True) -> Run:
    """Fly the scenario into a run directory (default ``runs/NAME-KEY``; an
    interrupted sweep resumes), write its summary and, with ``report``, its
    HTML report.  Returns the :class:`Run`, with ``run.summary`` (the
    statistics of reports.stats) set."""
    from harness.apps import outputs
    from harness.experiment import sweep as _sweep
    scn = _scn(scn, sets)
    if batch_rollouts is not None and batch_rollouts < 1:
        raise _scenario.ScenarioError(f"batch_rollouts: must be >= 1 (got {batch_rollouts})")
    backend = _sweep.local_backend
    if ray:
        from harness.experiment import ray_backend
        backend = ray_backend.backend(ray)
    res = _sweep.sweep(scn, None if out is None else Path(out), batch_rollouts, backend=backend,
                       display=display, engine=engine)
    if report:
        res.run.written, _ = outputs.write(res, scn.spec)
    else:
        from reports import stats
        res.run.summary = stats.run_stats(res.run.rows, res.run.conditions)
    res.run.batches_flown, res.run.batches_reused = list(res.computed), list(res.reused)
    return res.run


def run(scn: Scenario | str | Path, *, sets: Iterable[str] = (), engine: str = "mjx",
        batch_rollouts: int | None = None) -> Run:
    """Fly the scenario in memory (no run directory; ``run.path`` is None), with ``run.summary`` set."""
    from harness.experiment import runner
    from reports import stats
    r = runner.run(_scn(scn, sets), batch_rollouts, engine)
    r.summary = stats.run_stats(r.rows, r.conditions)
    return r


def read(run_dir: str | Path) -> Run:
    """A finished run directory, read back (``run.summary`` computed)."""
    from reports import stats
    r = _rundir.read_run(run_dir)
    r.summary = stats.run_stats(r.rows, r.conditions)
    return r


def report(runs: Run | Sequence[Run], out: str | Path) -> Path:
    """The self-contained HTML report of one or more runs (and its tables as CSV/JSON beside it)."""
    from reports import html
    runs = [runs] if isinstance(runs, Run) else list(runs)
    html.write(runs, Path(out), [r.summary for r in runs] if all(r.summary is not None for r in runs) else None)
    return Path(out)


@dataclasses.dataclass
class ReplayResult:
    """One flight log replayed through an estimator (``harness replay``'s row for it)."""
    log: str
    estimator: str
    scores: dict[str, Any]       # the row: errors against the logged truth, counts, where written
    error: str | None = None     # why it could not be replayed (then scores holds only the log's name)


def replay(logs: str | Path | Sequence[str | Path], *, estimator: str | None = None, sets: Iterable[str] = (),
           scenario: str | Path | None = None, flow: str = "auto", from_s: float | None = None,
           csv: str | Path | None = None, out: str | Path | None = None,
           strict: bool = True) -> list[ReplayResult]:
    """Run an estimator open loop on MCAP flight logs (files or folders) and
    score it.  ``strict``: the first log that cannot be replayed raises its
    HarnessError; otherwise it is returned with ``error`` set.  ``csv``/``out``:
    a file for one log, a folder for several."""
    from harness.apps import replay as _replay
    from harness.errors import HarnessError
    paths = _replay.logs_in([Path(p) for p in ([logs] if isinstance(logs, (str, Path)) else logs)])
    many = len(paths) > 1
    for dest in (csv, out):
        if dest is not None and many:
            Path(dest).mkdir(parents=True, exist_ok=True)
    results = []
    for p in paths:
        try:
            row = _replay.replay_log(
                p, list(sets), estimator, None if scenario is None else Path(scenario), flow, from_s,
                csv_path=None if csv is None else (Path(csv) / f"{p.stem}.csv" if many else Path(csv)),
                out_path=None if out is None else (Path(out) / f"{p.stem}.replay.mcap" if many else Path(out)))
            results.append(ReplayResult(log=str(p), estimator=row["estimator"], scores=row))
        except HarnessError as e:
            if strict:
                raise
            results.append(ReplayResult(log=str(p), estimator=estimator or "", scores={"log": str(p)},
                                        error=e.line()))
    return results


def import_log(log: str | Path, out: str | Path | None = None, *, allow_sparse: bool = False) -> dict[str, Any]:
    """A PX4 ULog (.ulg) or ArduPilot DataFlash log (.bin) as a replayable MCAP
    (docs/flight-logs.md); out defaults to LOG.mcap beside it.  Returns {"out",
    "topics": {topic: (messages, source)}, "reference", "notes"}; LogError (one
    line) when it cannot be."""
    from harness.experiment import imports
    log = Path(log)
    out = Path(out) if out is not None else log.with_suffix(".mcap")
    return {"out": out, **imports.to_mcap(log, out, allow_sparse=allow_sparse)}


def export_log(src: str | Path, out: str | Path, fmt: str = "ulog") -> list[tuple[Path, Path, dict[str, int]]]:
    """Flight logs (an MCAP, or a folder such as a run directory holding several)
    as PX4 ULogs (fmt "ulog") or ArduPilot DataFlash logs ("dataflash"): one file
    for one log, else a folder of NAME.ulg / NAME.bin.  Returns (source, written,
    messages per topic) per log."""
    from harness.apps import replay as _replay
    from harness.errors import ScenarioError
    from harness.experiment import dataflash, ulog
    if fmt not in ("ulog", "dataflash"):
        raise ScenarioError(f"export: format {fmt!r} is not one of ulog, dataflash")
    write, ext = (ulog.from_mcap, ".ulg") if fmt == "ulog" else (dataflash.from_mcap, ".bin")
    paths = [p for p in _replay.logs_in([Path(src)]) if p.suffix == ".mcap"]
    out = Path(out)
    many = len(paths) > 1 or Path(src).is_dir()
    if many:
        out.mkdir(parents=True, exist_ok=True)
    return [(p, out / f"{p.stem}{ext}" if many else out, write(p, out / f"{p.stem}{ext}" if many else out))
            for p in paths]


def diagnose(log: str | Path) -> dict[str, Any]:
    """The flow sensor's axes, sign, scale and time offset to the IMU, from a
    log's rotation (harness/apps/diagnose.py): the fit and its verdict in words."""
    from harness.apps import diagnose as _diagnose
    return _diagnose.diagnose(Path(log))


@dataclasses.dataclass
class TuneResult:
    """What ``harness tune`` fitted and wrote."""
    gains_path: Path                 # the gains file (TOML) written
    details_path: Path               # tune.json: fits, designs, noise fits, timing
    compare_scenario: Path           # the paired comparison's scenario (default against tuned gains)
    designs: dict[str, Any]          # per loop: start and tuned gains, margins per identified plant, status
    noises: dict[str, Any]           # per filter: fitted noise values, or why not fitted / not written
    timing_s: dict[str, float]
    info: dict[str, Any]             # everything tune.json holds
    comparison: Run | None = None    # with compare=True: the comparison's run (tune_compare)


def tune(scn: Scenario | str | Path, *, sets: Iterable[str] = (), out: str | Path | None = None,
         work: str | Path | None = None, loops: Sequence[str] | None = None, compare: bool = False,
         compare_sets: Iterable[str] = (), compare_scenario: str | Path | None = None,
         progress: Callable[[str], None] | None = None, display: bool = False) -> TuneResult:
    """Identify the scenario's plants, design the loop gains (cvxpy) and fit the
    filter noises; write the gains file (default ``WORK/tuned.toml``, WORK
    default ``runs/NAME-tune``) and, with ``compare``, fly the default
    against the tuned gains on the same rollouts.  progress: called with each
    stage's one-line message; display: a progress display of each stage's
    flights on stderr (rollouts, rate, ETA)."""
    from harness.apps import tune as _tune
    sets = list(sets)
    if loops is not None:
        bad = [x for x in loops if x not in _tune.LOOP_KEYS]
        if bad or not loops:
            raise _scenario.ScenarioError(f"--loops: {bad[0] if bad else ','.join(loops)!r} is not a loop "
                                          f"(allowed: {', '.join(_tune.LOOP_KEYS)}, comma-separated)")
        sets.append("tune.loops=[" + ", ".join(f'"{x}"' for x in loops) + "]")
    scn = _scn(scn, sets)
    work = Path(work) if work is not None else Path("runs") / f"{scn.name}-tune"
    out = Path(out) if out is not None else work / "tuned.toml"
    info = _tune.run(scn, out, work, progress=progress or (lambda m: None),
                     compare_path=None if compare_scenario is None else Path(compare_scenario), show=display)
    res = TuneResult(gains_path=out, details_path=work / _rundir.TUNE_FILE,
                     compare_scenario=Path(info["compare_scenario"]), designs=info["designs"],
                     noises=info["noises"], timing_s=info["timing_s"], info=info)
    if compare:
        tune_compare(res, compare_sets)
    return res


def tune_compare(res: TuneResult, sets: Iterable[str] = ()) -> Run:
    """Fly a tune's comparison scenario (the start gains against the tuned ones on the
    same rollouts) into a run directory with its report; sets ``res.comparison``."""
    from harness.apps import outputs
    sw, written, _ = outputs.fly_comparison(res.compare_scenario, list(sets), res.details_path)
    sw.run.written = written
    res.comparison = sw.run
    return sw.run
