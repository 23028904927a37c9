"""The HTML report of real (tiny) sweeps: every section, escaped scenario
text, tables exported, and the page opened in headless Chromium (Debian's
chromium, driven by Playwright) with no console error, data in every plot, and
a layout a reader can read (no table past the page's width or with rows taller
than MAX_ROW_PX, no plot label cut off by its figure) at a desktop and a narrow width."""
import csv
import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from harness import scenario
from harness.apps import outputs
from harness.experiment import rundir
from reports import html, stats
from shapes import PAPER_TABLE_SETS

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
EVIL = '<script>window.__pwned = 1</script> & "quotes"'
MAX_ROW_PX = 120          # the tallest table row at the desktop width (taller: a column too narrow)
WIDTHS = (1280, 800)      # browser windows the layout is checked at: a desktop, half a laptop's screen
TINY = ["rollouts=2", "sim.duration_s=5.0", "flight.hold_start_s=3.0", "flight.takeoff_at_s=0.3",
        "flight.climb_rate_mps=0.8", "output.trace_rollouts=[0]"]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """A paper_table sweep (at the shape tests/test_reference.py flies, whose compile it shares:
    3 x 7 s, rollout 0 traced) and a tiny variance_law sweep at two image sizes."""
    base = tmp_path_factory.mktemp("report")
    out = []
    for name, sets in (("paper_table", PAPER_TABLE_SETS + [f"description={json.dumps(EVIL)}"]),
                       ("variance_law", TINY + ['design.grid={"camera.binning"=[8,4],"imu.noise_scale"=[1.0,10.0]}'])):
        scn = scenario.load(scenario.SCENARIO_DIR / f"{name}.toml", sets)
        res, *_ = outputs.sweep_and_report(scn, base / name, display=False)
        out.append(res.out)
    return out


def test_sweep_writes_its_own_report(runs):
    for d in runs:
        page = (d / "report.html").read_text()
        assert page.startswith("<!DOCTYPE html>") and (d / "tables").is_dir()


def test_report_sections_tables_and_escaping(runs, tmp_path):
    data = [rundir.read_run(d) for d in runs]
    out = tmp_path / "report.html"
    html.write(data, out)
    page = out.read_text()
    for anchor in ("summary", "paper-table", "conditions", "variance-law", "flow-ceiling", "drift-law", "trajectories",
                   "frames", "estimators", "gains", "provenance"):
        assert f'id="{anchor}"' in page
    assert "Proposed Hybrid System (Indoor)" in page and "Optical Flow Only (No Altitude Hold)" in page
    assert "exponent b" in page and "data:image/png;base64," in page
    assert EVIL not in page and html.esc(EVIL) in page
    assert page.count("Plotly.newPlot(") >= 3 and len(page.encode()) < 15e6
    assert page.count("plotly.js v") <= 2          # the library is embedded once (its banner)
    with open(tmp_path / "tables" / "paper_table.paper_table.csv") as f:
        table = list(csv.DictReader(f))
    assert {r["row"] for r in table} == {"Optical Flow Only (No Altitude Hold)", "Proposed Hybrid System (Indoor)",
                                        "Proposed Hybrid System (Outdoor, Calm)"}
    assert {r["verdict"] for r in table} <= {"holds", "fails", "inconclusive", "no data"}
    law = json.loads((tmp_path / "tables" / "variance_law.variance_law.json").read_text())
    assert law["pixel"]["b"] is not None and law["n_points"] == 8


def test_cli_report_and_bad_run_dir(runs, tmp_path, root):
    r = subprocess.run([sys.executable, "-m", "harness", "report", *map(str, runs), "--out", str(tmp_path / "r.html")],
                       capture_output=True, text=True, cwd=root)
    assert r.returncode == 0 and (tmp_path / "r.html").exists(), r.stderr[-2000:]
    r = subprocess.run([sys.executable, "-m", "harness", "report", str(tmp_path)], capture_output=True, text=True, cwd=root)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "not a finished run directory" in r.stderr


def test_report_in_headless_chromium(runs, tmp_path):
    assert Path(CHROMIUM).exists(), "Debian's chromium is missing: apt-get install -y chromium (.ci/run does)"
    from playwright.sync_api import sync_playwright
    out = tmp_path / "report.html"
    html.write([rundir.read_run(d) for d in runs], out)
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
        page = browser.new_page(viewport={"width": 1280, "height": 900})
        errors = []
        page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(out.as_uri())
        page.wait_for_function("() => [...document.querySelectorAll('.plot')].every(d => d.querySelector('.main-svg'))",
                               timeout=30000)
        plots = page.evaluate("""() => [...document.querySelectorAll('.plot')].map(d => ({
            id: d.id, traces: (d.data || []).length,
            points: (d.data || []).reduce((a, t) => a + (t.y || []).filter(v => v !== null).length, 0),
            drawn: d.querySelectorAll('.barlayer path, .scatterlayer path, .scatterlayer .point').length}))""")
        pwned = page.evaluate("() => window.__pwned === undefined")
        page.screenshot(path=str(tmp_path / "report.png"), full_page=True)
        layout = {}
        for w in WIDTHS:
            page.set_viewport_size({"width": w, "height": 900})
            page.wait_for_function(PLOTS_AT_WIDTH, timeout=10000)   # plotly's responsive relayout has run
            # at the desktop width every table fits the text column with rows of a few lines; narrower,
            # a table may scroll sideways in its own box and its rows grow
            desk = w == WIDTHS[0]
            layout[w] = page.evaluate(LAYOUT, {"maxRow": MAX_ROW_PX if desk else None, "scroll": not desk})
        page.screenshot(path=str(tmp_path / "narrow.png"), full_page=True)
        browser.close()
    assert not errors, errors
    assert pwned
    assert len(plots) >= 3
    for pl in plots:
        assert pl["traces"] > 0 and pl["points"] > 0 and pl["drawn"] > 0, pl
    broken = [f"at {w} px, {p}" for w, problems in layout.items() for p in problems]
    assert not broken, f"{len(broken)} layout problems: " + "; ".join(broken[:20])
    # A full-page screenshot is as wide as the page: the window's width, where nothing runs past it.
    for png, w in (("report.png", 1280), ("narrow.png", WIDTHS[-1])):
        shot = (tmp_path / png).read_bytes()
        assert len(shot) > 10_000 and int.from_bytes(shot[16:20], "big") == w, (png, int.from_bytes(shot[16:20], "big"))


# Every plot laid out at the window's width (plotly's responsive resize is debounced).
PLOTS_AT_WIDTH = """() => [...document.querySelectorAll('.plot')].every(d =>
    d._fullLayout && Math.abs(d._fullLayout.width - d.getBoundingClientRect().width) < 2)"""

# What a reader would call broken, as text: the page wider than the window; a table wider than
# its container (past the text column), unless `scroll` and the container scrolls sideways; a
# table row taller than maxRow px (where given); a plot without its title; a plot's title, axis
# title or tick label outside its figure (cut off), or an axis title drawn over its tick labels.
LAYOUT = """({maxRow, scroll}) => {
  const out = [], root = document.documentElement;
  if (root.scrollWidth > root.clientWidth + 1) out.push(`page ${root.scrollWidth} px wide in a ${root.clientWidth} px window`);
  document.querySelectorAll('table').forEach((t, i) => {
    const name = t.id || `table ${i} (${t.rows[0].cells[0].textContent})`;
    const w = t.getBoundingClientRect().width, box = t.parentElement, cs = getComputedStyle(box);
    const room = box.clientWidth - parseFloat(cs.paddingLeft) - parseFloat(cs.paddingRight);
    const scrolls = scroll && ['auto', 'scroll'].includes(cs.overflowX);
    if (w > room + 1 && !scrolls) out.push(`${name}: ${Math.round(w)} px wide in ${room} px`);
    [...t.rows].forEach((r, j) => { const h = r.getBoundingClientRect().height;
      if (maxRow && h > maxRow) out.push(`${name}: row ${j} is ${Math.round(h)} px tall`); });
  });
  const box = e => e.getBoundingClientRect();
  document.querySelectorAll('.plot').forEach(d => {
    const f = box(d);
    if (!d.querySelector('.gtitle')) out.push(`${d.id}: no title drawn`);
    d.querySelectorAll('.gtitle, .xtitle, .ytitle, .xtick text, .ytick text').forEach(e => {
      const q = box(e);
      if (!q.width && !q.height) return;
      if (q.left < f.left - 1 || q.right > f.right + 1 || q.top < f.top - 1 || q.bottom > f.bottom + 1)
        out.push(`${d.id}: '${e.textContent}' (${e.getAttribute('class') || 'tick'}) cut off by the figure`);
    });
    const xt = d.querySelector('.xtitle'), yt = d.querySelector('.ytitle');
    const ticks = s => [...d.querySelectorAll(s)].map(box).filter(q => q.width || q.height);
    if (xt && ticks('.xtick text').some(q => q.bottom > box(xt).top + 1 && q.top < box(xt).bottom - 1
                                          && q.right > box(xt).left && q.left < box(xt).right))
      out.push(`${d.id}: x title '${xt.textContent}' drawn over the tick labels`);
    if (yt && ticks('.ytick text').some(q => q.left < box(yt).right - 1 && q.right > box(yt).left + 1
                                          && q.bottom > box(yt).top && q.top < box(yt).bottom))
      out.push(`${d.id}: y title '${yt.textContent}' drawn over the tick labels`);
  });
  return out;
}"""


def test_plot_layouts_are_what_the_embedded_plotly_draws():
    """plotly.js 3 and later ignore a bare-string title (gains.py writes them): the report's
    layouts carry dict titles, automargin on every axis, and a div as tall as the figure."""
    lay = html.plot_layout({"title": "t", "xaxis": {"type": "log", "title": "w rad/s"}, "yaxis2": {"title": "dB"}})
    assert lay["title"]["text"] == "t" and lay["xaxis"]["title"]["text"] == "w rad/s" and lay["xaxis"]["type"] == "log"
    assert lay["yaxis2"]["title"]["text"] == "dB" and all(lay[a]["automargin"] for a in ("xaxis", "yaxis", "yaxis2"))
    pg = html.Page()
    pg.plot({"data": [], "layout": {"height": 380}})
    assert 'style="height:380px"' in pg.parts[-1]
    assert html.wrap_label("case=outdoor_calm, floor.texture=grass, wind.mean_speed_mps=1.5").count("<br>") == 2


def _table(page: str, tid: str) -> list[list[str]]:
    """The body cells of the table with this id, as text (tags stripped, entities unescaped)."""
    m = re.search(rf'<table id="{re.escape(tid)}">(.*?)</table>', page, re.S)
    assert m, f"no table {tid}"
    body = m.group(1).split("<tbody>", 1)[1]
    text = lambda c: __import__("html").unescape(re.sub(r"<[^>]+>", " ", c)).split()
    return [[" ".join(text(c)) for c in re.findall(r"<td>(.*?)</td>", tr, re.S)]
            for tr in re.findall(r"<tr>(.*?)</tr>", body, re.S)]


def _cell_text(agg) -> str:
    """What html prints for an aggregate: value [low, high]."""
    t = html._fmt(agg["value"])
    return t + (f" [{html._fmt(agg['ci95'][0])}, {html._fmt(agg['ci95'][1])}]" if agg["ci95"] else "")


def _same(a, b):
    """JSON-read tables against the statistics computed here (floats to 1e-12)."""
    if isinstance(b, dict):
        assert isinstance(a, dict) and a.keys() == b.keys(), (a, b)
        for k in b:
            _same(a[k], b[k])
    elif isinstance(b, (list, tuple)):
        assert len(a) == len(b)
        for x, y in zip(a, b):
            _same(x, y)
    elif isinstance(b, float):
        assert a == pytest.approx(b, rel=1e-12, abs=1e-15)
    else:
        assert a == b


def test_the_report_s_numbers_are_the_statistics_of_the_run(runs, tmp_path):
    """Every number in report.html's summary and paper table, and every
    tables/*.json, is what stats computes from the run's own rows."""
    data = [rundir.read_run(d) for d in runs]
    out = tmp_path / "report.html"
    html.write(data, out)
    page = out.read_text()
    paper = data[0]
    rs = stats.run_stats(paper.rows, paper.conditions)
    expected = stats.paper_table(rs.conditions)
    _same(json.loads((tmp_path / "tables" / "paper_table.paper_table.json").read_text()), expected)
    _same(json.loads((tmp_path / "tables" / "paper_table.conditions.json").read_text()), rs.conditions)
    _same(json.loads((tmp_path / "tables" / "paper_table.variant_factors.json").read_text()), rs.factors)
    body = _table(page, "paper-table-paper_table")
    assert [r[0] for r in body] == [r["row"] for r in expected]
    for tr, row in zip(body, expected):
        assert tr[1] == f'{row["n"]}: ' + ", ".join(f"{k} {v}" for k, v in row["outcomes"].items())
        assert sum(row["outcomes"].values()) == row["n"] and row["outcomes"]["held"] == row["n"] - row["n_failed"]
        for td, c in zip(tr[2:], row["cells"]):
            assert td.startswith(_cell_text(c) + " paper"), (td, c)
            assert td.endswith(f'{c["bound"]}: {c["verdict"]}')
    ceiling = stats.flow_ceiling(paper.rows, paper.conditions)
    assert len(ceiling) == 3 and all(c["frames"] > 0 for c in ceiling)
    _same(json.loads((tmp_path / "tables" / "paper_table.flow_ceiling.json").read_text()), ceiling)
    for tr, c in zip(_table(page, "flow-ceiling-paper_table"), ceiling):
        lb = {"measured": "", "lower": ">= ", "upper": "<= "}[c["bound"]]
        btw = f' (from {html._fmt(c["ceiling_px_between"][0], 2)})' if c["ceiling_px_between"] else ""
        assert tr[1] == lb + html._fmt(c["ceiling_px"], 2) + btw and tr[3] == html._fmt(c["design_ceiling_mps"], 2)
    summary_rows = {r[0]: r for r in _table(page, "summary-table")}
    for run in data:
        o = stats.overall_stats(run.rows)
        assert summary_rows[run.name][3:7] == [str(o["n"]), stats.outcome_text(o["outcomes"]), _cell_text(o["metrics"]["avg_pos_err_m"]),
                                               html._fmt(o["metrics"]["max_pos_err_m"]["value"])]


def test_findings_are_computed_from_the_run(runs):
    """No canned causes: each cell outside its bound is described by what this
    run measured (its value, interval, rollouts, failures by cause, median)."""
    run = rundir.read_run(runs[0])
    page = html.build([run])
    assert not hasattr(html, "CAUSES_TEXT") and "1.9x paper" not in page
    rs = stats.run_stats(run.rows, run.conditions)
    notes = [html.cell_findings(row, c) for row in stats.paper_table(rs.conditions) for c in row["cells"]
             if c["verdict"] != "holds"]
    assert notes, "the tiny run should leave some cell short of 'holds'"
    for n in notes:
        assert html.esc(n) in page
    row = {"row": "R", "n": 4, "n_failed": 1, "failure_causes": {"flyaway": 1}, "estimator": "flow_only"}
    cell = {"label": "avg position error (x,y)", "unit": "m", "value": 0.31, "ci95": [0.2, 0.45], "median": 0.22,
            "n_values": 3, "how": "mean over rollouts", "bound": "> 0.5 m", "verdict": "fails"}
    text = html.cell_findings(row, cell)
    assert "0.310 m" in text and "0.200 to 0.450" in text and "3 of 4 rollouts" in text
    assert "flyaway 1" in text and "median 0.220 m" in text and "> 0.5 m: fails" in text
    factor = {"variant": "flow_only", "reference": "paper", "metric": "avg_pos_err_m", "factor": 1.5,
              "ci95": [1.2, 1.9], "paired": True, "failed": [1, 0], "n": [4, 4], "condition": {}}
    (f,) = html.factor_findings(row, [factor, dict(factor, variant="ekf")])
    assert "1.50x" in f and "paired bootstrap interval 1.20 to 1.90" in f


def test_two_runs_of_one_scenario_get_two_tables(runs, tmp_path):
    """Keyed by run, not by scenario name: a second run of paper_table (here
    the first with every position error doubled) keeps its own tables and
    numbers beside the first's."""
    first = runs[0]
    second = tmp_path / "paper_table-again"
    shutil.copytree(first, second)
    for f in sorted((second / "results").glob("batch-*.parquet")):
        meta, _ = rundir.read_meta(f)
        rows = rundir.read_rows(f)
        for r in rows:
            r["avg_pos_err_m"] = 2 * r["avg_pos_err_m"] if r["avg_pos_err_m"] is not None else None
        rundir.write_rows(f, rows, meta)
    data = [rundir.read_run(d) for d in (first, second)]
    out = tmp_path / "two" / "report.html"
    html.write(data, out)
    page = out.read_text()
    labels = html.labels(data)
    assert len(set(labels)) == 2 and all(lab.startswith("paper_table@") for lab in labels)
    values = []
    for lab, run in zip(labels, data):
        rs = stats.run_stats(run.rows, run.conditions)
        got = json.loads((out.parent / "tables" / f"{lab}.conditions.json").read_text())
        _same(got, rs.conditions)
        body = _table(page, html._aid("paper-table", lab))
        assert body[1][2].startswith(_cell_text(stats.paper_table(rs.conditions)[1]["cells"][0]))
        values.append(got[1]["metrics"]["avg_pos_err_m"]["value"])
    assert values[1] == pytest.approx(2 * values[0])


def test_drift_law_section_is_the_fit_of_the_run(runs, tmp_path):
    """A run that flies three hold lengths gets the drift-law section: its table is
    stats.drift_law of the run's rows (the paper run's rows given hold lengths 8, 30 and 60 s by
    condition), and the tables/ JSON is the same fit."""
    import dataclasses
    paper = rundir.read_run(runs[0])
    rows = [dict(r, hold_s=(8.0, 30.0, 60.0)[r["condition"]]) for r in paper.rows]
    run = dataclasses.replace(paper, rows=rows)
    out = tmp_path / "report.html"
    html.write([run], out)
    law = stats.drift_law(rows)
    _same(json.loads((tmp_path / "tables" / "paper_table.drift_law.json").read_text()), law)
    body = _table(out.read_text(), "drift-law-paper_table")
    expect = [(v, ph) for v, d in law["variants"].items() for ph in d["per_hold"]]
    assert len(body) == len(expect) == sum(len(d["per_hold"]) for d in law["variants"].values())
    for tr, (v, ph) in zip(body, expect):
        assert tr[:3] == [v, html._fmt(ph["hold_s"], 1), html._fmt(ph["mean"])]
        assert tr[4] == f'{ph["n"]}: {stats.outcome_text(ph["outcomes"])}'
    assert "No run in this report flies three" not in out.read_text()


def test_drift_law_words_name_every_exponent_inside_the_interval():
    """The section's sentence names each of 0, 1/2 and 1 that the fitted interval contains
    (synthetic rows: error ~ T^0.5 with scatter, 24 rollouts per hold length)."""
    import numpy as np
    from reports.html import Page, _drift_law, Entry
    rng = np.random.default_rng(3)
    rows = [{"condition": i, "rollout": r, "estimator": "paper", "hold_s": T, "failed": False, "failure_cause": "",
             "final_pos_err_m": 0.01 * T ** 0.5 * np.exp(0.2 * rng.standard_normal())}
            for i, T in enumerate((8.0, 30.0, 60.0, 120.0)) for r in range(24)]
    run = rundir.Run(path=Path("x"), name="hold", description="", key=None, rows=rows,
                     conditions=[{"sim.duration_s": T} for T in (8.0, 30.0, 60.0, 120.0)], traces={}, provenance={})
    pg = Page()
    _drift_law(pg, [Entry("hold", run, stats.RunStats(overall={}, conditions=[], factors=[]))])
    text = " ".join(pg.parts)
    fit = stats.drift_law(rows)["variants"]["paper"]["fit"]
    assert fit["b_ci95"][0] < 0.5 < fit["b_ci95"][1] and fit["b_ci95"][0] > 0.0
    assert "consistent with a random walk (1/2)" in text and "no growth" not in text
