"""The HTML report of real (tiny) sweeps: every section, escaped scenario
text, tables exported, and the page opened in headless Chromium (Debian's
chromium, driven by Playwright) with no console error and data in every plot."""
import csv
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from harness import config
from harness_cli import outputs
from harness import rundir
from reports import html

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
EVIL = '<script>window.__pwned = 1</script> & "quotes"'
TINY = ["rollouts=2", "sim.duration_s=5.0", "flight.hold_start_s=3.0", "flight.takeoff_at_s=0.3",
        "flight.climb_rate_mps=0.8", "output.trace_rollouts=[0]"]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    base = tmp_path_factory.mktemp("report")
    out = []
    for name, extra in (("paper_table", [f"description={json.dumps(EVIL)}"]),
                        ("variance_law", ['design.grid={"camera.binning"=[8,4],"imu.noise_scale"=[1.0,10.0]}'])):
        sc, raw = config.load(config.SCENARIO_DIR / f"{name}.toml", TINY + extra)
        res, *_ = outputs.sweep_and_report(sc, raw, name, base / name, display=False)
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
    for anchor in ("summary", "paper-table", "conditions", "variance-law", "trajectories", "frames", "estimators",
                   "gains", "provenance"):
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
        browser.close()
    assert not errors, errors
    assert pwned
    assert len(plots) >= 3
    for pl in plots:
        assert pl["traces"] > 0 and pl["points"] > 0 and pl["drawn"] > 0, pl
    assert (tmp_path / "report.png").stat().st_size > 10_000
