"""What a sweep leaves beside its rows: summary.json, report.md and
report.html (with tables/), computed from the run directory by reports/.
Joins the simulator's sweep and the statistics, so it lives above both.
The run's statistics are computed once here (reports.stats.run_stats) and
given to the summary, the report, its tables and the CLI's printout."""
from __future__ import annotations

import sys
from pathlib import Path

from harness import scenario
from harness.experiment import rundir, sweep
from harness.errors import ReportError




def write(res: sweep.SweepResult, sc: scenario.Spec):
    """The summary, its Markdown table and the HTML report of a finished sweep,
    from the run it handed over (``res.run``; nothing is read back).  Returns
    (the paths written, the run's stats.RunStats), and sets ``res.run.summary``.
    A report that cannot be built here (plotly or OpenCV missing, as on a bare
    GPU image) is skipped with one line on stderr saying how to make it, and
    every row stays; it is then not among the paths."""
    from reports import stats, summary
    out, run = res.out, res.run
    rs = stats.run_stats(run.rows, run.conditions)
    run.summary = rs
    written = [out / rundir.SUMMARY, out / rundir.REPORT_MD]
    try:
        rundir.write_json(written[0], summary.json_view(rs, sc.name, every_condition=True))
        rundir.write_text(written[1], summary.markdown_report(sc.name, sc.description, rs))
    except OSError as e:
        raise ReportError(f"{out}: cannot write the summary: {e.strerror or e}; every batch is kept") from None
    try:
        from reports import html
        html.write([run], out / rundir.REPORT_HTML, [rs])
        written.append(out / rundir.REPORT_HTML)
    except ImportError as e:
        print(f"harness: report.html not written ({e}); run `harness report {out}` where plotly and OpenCV "
              "are installed", file=sys.stderr)
    return written, rs


def sweep_and_report(scn: scenario.Scenario, out: Path | None = None, **kw):
    """harness.experiment.sweep.sweep, then :func:`write`: (SweepResult, paths written, RunStats)."""
    res = sweep.sweep(scn, out, **kw)
    written, rs = write(res, scn.spec)
    return res, written, rs


def fly_comparison(cmp_path: Path, sets: list[str], tune_json: Path):
    """harness tune --compare: fly the comparison scenario (both gain sets on
    the same rollouts), put tune's tune.json beside its rows so the report's
    gain-fitting section can draw it, then :func:`write`.  Returns
    (SweepResult, paths written, RunStats)."""
    cmp = scenario.load(cmp_path, sets)
    res = sweep.sweep(cmp, None)
    res.run.tune = rundir.attach_tune(res.out, tune_json)
    written, rs = write(res, cmp.spec)
    return res, written, rs
