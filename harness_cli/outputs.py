"""What a sweep leaves beside its rows: summary.json, report.md and
report.html, computed from the run directory by reports/.  Joins the
simulator's sweep and the statistics, so it lives above both."""
from __future__ import annotations

import sys
from pathlib import Path

from harness import config, rundir, sweep


class ReportError(Exception):
    """The summary of a finished sweep could not be written (one line, for the CLI)."""


def write(res: sweep.SweepResult, sc: config.Scenario) -> list[Path]:
    """The summary, its Markdown table and the HTML report of a finished sweep.
    Returns the paths written; a report that cannot be built here (plotly or
    OpenCV missing, as on a bare GPU image) is skipped with one line on
    stderr saying how to make it, and every row stays."""
    from reports import summary
    out, rows, conds = res.out, res.result.rows, res.result.conditions
    overall = summary.summarize(rows)
    per = summary.by_condition(rows, conds)
    factors = summary.variant_factors(rows, conds)
    written = [out / "summary.json", out / "report.md"]
    try:
        rundir.write_json(written[0], {"overall": overall, "conditions": per, "variant_factors": factors})
        rundir.write_text(written[1], summary.markdown_report(sc.name, sc.description, overall, per))
    except OSError as e:
        raise ReportError(f"{out}: cannot write the summary: {e.strerror or e}; every batch is kept") from None
    try:
        from reports import html, rundata
        html.write([rundata.load(out)], out / "report.html")
        written.append(out / "report.html")
    except ImportError as e:
        print(f"harness: report.html not written ({e}); run `harness report {out}` where plotly and OpenCV "
              "are installed", file=sys.stderr)
    return written


def sweep_and_report(sc: config.Scenario, raw: dict, source: str, out: Path | None = None, **kw) -> tuple[
        sweep.SweepResult, list[Path]]:
    """harness.sweep.sweep, then :func:`write`."""
    res = sweep.sweep(sc, raw, source, out, **kw)
    return res, write(res, sc)
