"""The self-contained HTML report of one or more run directories.

One page, no network: plotly.js is embedded once, images are inline PNG.
Every text that comes from a scenario file is escaped.  Reads RunData only;
never runs the simulator."""
from __future__ import annotations

import base64
import csv
import html
import io
import json
import math
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from harness import rundir  # the run directory's file formats (no simulator)
from reports import stats, summary
from reports.rundata import RunData

MAX_TRAJ_PER_RUN = 16        # top-view trajectories per run (the traced rollouts, by condition)
TRAJ_POINTS = 400            # samples kept per trajectory


def esc(x: Any) -> str:
    return html.escape(str(x), quote=True)


def _fmt(v: float | None, nd: int = 3) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return f"{v:.{nd}g}" if abs(v) < 1e-3 and v != 0 else f"{v:.{nd}f}"


def _cell(agg: dict[str, Any], nd: int = 3) -> str:
    ci = agg.get("ci95")
    s = _fmt(agg.get("value"), nd)
    if ci:
        s += f' <span class="ci">[{_fmt(ci[0], nd)}, {_fmt(ci[1], nd)}]</span>'
    return s


def _cond_name(values: dict[str, Any]) -> str:
    return ", ".join(f"{k}={v}" for k, v in values.items()) or "all"


class Page:
    """Accumulates sections and plots; plots are (div id, plotly figure dict)."""

    def __init__(self):
        self.parts: list[str] = []
        self.plots: list[tuple[str, dict]] = []

    def h(self, level: int, text: str, anchor: str | None = None) -> None:
        a = f' id="{esc(anchor)}"' if anchor else ""
        self.parts.append(f"<h{level}{a}>{esc(text)}</h{level}>")

    def p(self, text: str, raw: bool = False) -> None:
        self.parts.append(f"<p>{text if raw else esc(text)}</p>")

    def table(self, head: list[str], body: list[list[str]], raw: bool = True) -> None:
        th = "".join(f"<th>{esc(h)}</th>" for h in head)
        trs = "".join("<tr>" + "".join(f"<td>{c if raw else esc(c)}</td>" for c in r) + "</tr>" for r in body)
        self.parts.append(f'<table><thead><tr>{th}</tr></thead><tbody>{trs}</tbody></table>')

    def plot(self, fig: dict) -> None:
        pid = f"plot{len(self.plots)}"
        self.plots.append((pid, fig))
        self.parts.append(f'<div class="plot" id="{pid}"></div>')

    def img(self, png: bytes, alt: str) -> None:
        b64 = base64.b64encode(png).decode()
        self.parts.append(f'<figure><img src="data:image/png;base64,{b64}" alt="{esc(alt)}"><figcaption>{esc(alt)}</figcaption></figure>')


def _plotly_js() -> str:
    from plotly.offline import get_plotlyjs
    return get_plotlyjs()


def _json(x: Any) -> str:
    def default(o):
        if isinstance(o, np.ndarray):
            return o.tolist()
        if isinstance(o, (np.floating, np.integer)):
            return o.item()
        raise TypeError(type(o))
    # "</" cannot end the script element early.
    return json.dumps(x, default=default, allow_nan=False).replace("</", "<\\/")


def _finite(xs: Iterable) -> list:
    return [None if (x is None or (isinstance(x, float) and not math.isfinite(x))) else x for x in xs]


# ---- sections ---------------------------------------------------------------

def _summary(pg: Page, runs: list[RunData], per_run: dict[str, list]) -> None:
    pg.h(2, "Summary", "summary")
    body = []
    for run in runs:
        n = len(run.rows)
        nf = sum(bool(r["failed"]) for r in run.rows)
        overall = summary.summarize(run.rows)
        body.append([esc(run.name), esc(run.description), str(len(run.conditions)), str(n), str(nf),
                     _fmt(overall.get("avg_pos_err_m")), _fmt(overall.get("max_pos_err_m"))])
    pg.table(["run", "description", "conditions", "rollouts", "failed", "avg pos err m", "max pos err m"], body)
    pg.p("Failed rollouts (NaN, hit the floor, tilted past 60 deg, 10 m away) are counted and excluded from "
         "every value.  Intervals are 95% percentile bootstrap intervals over rollouts (scipy.stats.bootstrap); "
         "max position error is the worst rollout's, without an interval.")


def _paper_table(pg: Page, runs: list[RunData], per_run: dict[str, list]) -> None:
    pg.h(2, "The paper's table", "paper-table")
    run = next((r for r in runs if any(c.get("case") in ("indoor", "flow_only") for c in r.conditions)), None)
    if run is None:
        pg.p("No paper_table run in this report (scenarios/paper_table.toml).")
        return
    table = stats.paper_table(per_run[run.name])
    head = ["test condition", "N (failed)"] + [BY_LABEL[c] for c in stats.PAPER_COLUMNS]
    body, notes = [], []
    for row in table:
        cells = []
        for c in row["cells"]:
            cls = {"holds": "ok", "fails": "bad", "inconclusive": "warn"}.get(c["verdict"], "")
            cells.append(f'<span class="{cls}">{_cell(c)}</span><br><span class="bound">paper {esc(c["bound"])}: '
                         f'{esc(c["verdict"])}</span>')
            if c["verdict"] != "holds":
                notes.append(f'{row["row"]}, {c["label"]}: measured {_fmt(c["value"])} '
                             f'{c["unit"]}, the paper says {c["bound"]} ({c["verdict"]}).')
        body.append([esc(row["row"]), f'{row["n"]} ({row["n_failed"]})'] + cells)
    pg.table(head, body)
    pg.p(f"From run {esc(run.name)} ({esc(run.path)}).  '~' is read as within a factor of 2.  A verdict is "
         "'holds' when the whole interval is inside the bound, 'fails' when it is wholly outside, "
         "'inconclusive' otherwise.", raw=True)
    if notes:
        pg.h(3, "Cells outside their bound, and the measured causes")
        items = "".join(f"<li>{esc(n)}</li>" for n in notes)
        pg.parts.append(f"<ul>{items}</ul>")
        pg.p(CAUSES_TEXT)


CAUSES_TEXT = (
    "Measured causes (README 'Findings', H100 runs of 64 to 1024 rollouts): flow_only is about 1.9x paper in average "
    "position error, not more than 5x; removing its scale error, its divergent flow or its noisier altitude loop one "
    "at a time does not close the gap; its barometer (MS5611 noise, an assumed 0.3 m drift) gives an altitude std "
    "near 0.15 m as the paper reports, but its attitude stays within 1 deg.  With the calibrated MPU-6000 bias the "
    "indoor row holds; with RotorS's uncalibrated bias (0.196 m/s^2) it does not, because the climb below the 0.5 m "
    "flow gate is flown without position feedback.  Small CPU-sized runs give wide intervals: 'inconclusive' there "
    "means more rollouts, not a different answer.  Outdoors the row differs from the indoor one by grass, a 20% "
    "absorbent floor and 1.5 m/s of wind with Dryden turbulence (same estimator and gains); which of them drives "
    "the larger error has not been isolated yet.")
BY_LABEL = {m.column: m.label for m in stats.METRICS}


def eval_repr(x: str) -> str:
    """A condition value's repr back as plain text (strings without quotes)."""
    return x[1:-1] if len(x) >= 2 and x[0] == x[-1] == "'" else x


def _numeric(vals: list) -> bool:
    return all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in vals)


def _condition_sections(pg: Page, runs: list[RunData], per_run: dict[str, list]) -> None:
    pg.h(2, "Error against condition", "conditions")
    shown = False
    for run in runs:
        per = per_run[run.name]
        keys = stats.swept_keys(run.conditions)
        if not keys or len(per) < 2:
            continue
        shown = True
        pg.h(3, f"{run.name}: " + ", ".join(keys))
        t = stats.condition_table(per)
        head = ["condition"] + [f"{v}: avg pos err m" for v in t["columns"]]
        body = [[esc(_cond_name(r["condition"]))] + [
            (_cell(r["cells"][v]) + f' <span class="ci">N={r["cells"][v]["n"]}, failed {r["cells"][v]["n_failed"]}</span>')
            if v in r["cells"] else "-" for v in t["columns"]] for r in t["rows"]]
        pg.table(head, body)
        x_key = next((k for k in keys if k != "case" and _numeric([c.get(k) for c in run.conditions])), None)
        fig = {"data": [], "layout": {"title": {"text": f"{run.name}: avg position error"},
                                      "yaxis": {"title": {"text": "avg pos err [m]"}},
                                      "xaxis": {"title": {"text": x_key or "condition"}}, "height": 380}}
        others = [k for k in keys if k != x_key] if x_key else []
        series: list[tuple[str, dict]] = []   # (trace name, {other key: value}), one line per combination
        for v in t["columns"]:
            combos = {tuple((k, repr(r["condition"].get(k))) for k in others) for r in t["rows"] if v in r["cells"]}
            for combo in sorted(combos):
                series.append((v + "".join(f", {k}={eval_repr(x)}" for k, x in combo), (v, dict(combo))))
        for name, (v, combo) in series:
            pts = [(r["condition"].get(x_key) if x_key else _cond_name(r["condition"]), r["cells"][v])
                   for r in t["rows"] if v in r["cells"] and r["cells"][v]["value"] is not None
                   and all(repr(r["condition"].get(k)) == x for k, x in combo.items())]
            if x_key:
                pts.sort(key=lambda p: p[0])
            xs = [p[0] for p in pts]
            ys = [p[1]["value"] for p in pts]
            lo = [(p[1]["ci95"] or [p[1]["value"]] * 2)[0] for p in pts]
            hi = [(p[1]["ci95"] or [p[1]["value"]] * 2)[1] for p in pts]
            if x_key:
                fig["data"].append({"type": "scatter", "x": xs + xs[::-1], "y": hi + lo[::-1], "fill": "toself",
                                    "mode": "lines", "line": {"width": 0}, "opacity": 0.25, "name": f"{name} 95% CI",
                                    "hoverinfo": "skip"})
                fig["data"].append({"type": "scatter", "x": xs, "y": ys, "mode": "lines+markers", "name": name})
            else:
                fig["data"].append({"type": "bar", "x": xs, "y": ys, "name": name,
                                    "error_y": {"type": "data", "symmetric": False,
                                                "array": [h - y for h, y in zip(hi, ys)],
                                                "arrayminus": [y - l for l, y in zip(lo, ys)]}})
        if fig["data"]:
            pg.plot(fig)
    if not shown:
        pg.p("No run in this report sweeps a condition.")


def _variance_law(pg: Page, runs: list[RunData]) -> None:
    pg.h(2, "The variance law", "variance-law")
    run = next((r for r in runs if "camera.binning" in stats.swept_keys(r.conditions)), None)
    if run is None:
        pg.p("No variance_law run in this report (scenarios/variance_law.toml).")
        return
    law = stats.variance_law(run.rows, run.conditions)
    if not law["n_points"] or law["pixel"]["b"] is None:
        pg.p(f"Run {run.name}: too few rollouts with a velocity estimate and attitude changes to fit.")
        return
    body = []
    for name, label in (("pixel", "sigma_u^2 [px^2] on (R/F)^2 sigma_dphi^2"),
                        ("metric", "sigma_v^2 [m^2/s^2] on (R/F)^2 sigma_dphi^2"),
                        ("metric_attitude_only", "sigma_v^2 [m^2/s^2] on sigma_dphi^2 (R/F cancels)")):
        f = law[name]
        ci = f["b_ci95"]
        body.append([esc(label), _fmt(f["b"]), f"[{_fmt(ci[0])}, {_fmt(ci[1])}]" if ci else "-", _fmt(f["r2"]), str(f["n"])])
    pg.table(["fit (log-log, per rollout)", "exponent b", "95% CI", "R^2", "points"], body)
    px, m, ma = law["pixel"], law["metric"], law["metric_attitude_only"]
    holds = px["b_ci95"] and px["b_ci95"][0] <= 1.0 <= px["b_ci95"][1]
    width = px["b_ci95"][1] - px["b_ci95"][0] if px["b_ci95"] else float("inf")
    if law["n_points"] < 30 or abs(ma["r2"] - m["r2"]) < 0.1:
        verdict = (f"with {law['n_points']} rollouts the two metric fits cannot be told apart (R^2 {_fmt(ma['r2'])} "
                   f"against sigma_dphi^2 alone, {_fmt(m['r2'])} with (R/F)^2): fly more rollouts")
    elif ma["r2"] > m["r2"]:
        verdict = (f"R^2 {_fmt(ma['r2'])} against sigma_dphi^2 alone versus {_fmt(m['r2'])} with (R/F)^2: the data "
                   "support the law in pixel units, with R/F cancelling in metric velocity")
    else:
        verdict = (f"R^2 {_fmt(m['r2'])} with (R/F)^2 versus {_fmt(ma['r2'])} without: the data support the law "
                   "with R/F in metric velocity too")
    big = sum(1 for p_ in law["points"] if p_["var_u"] > 9.0)
    pg.p(f"The paper's law predicts b = 1.  In pixel units the fitted exponent is {_fmt(px['b'])}, 95% interval "
         f"{_fmt(px['b_ci95'][0])} to {_fmt(px['b_ci95'][1])} ({'consistent with' if holds else 'not consistent with'} "
         f"1; interval width {_fmt(width, 2)}).  In metric velocity the focal length cancels (v = u h / (f dt)); "
         f"{verdict}.  {big} rollout(s) have a flow error above 3 px rms per frame (the loop diverging or the flow "
         "saturating at flow.max_flow_px); they are in the fit and above the line in the plot.")
    x = [p["x"] for p in law["points"]]
    y = [p["var_u"] for p in law["points"]]
    text = [_cond_name(run.conditions[p["condition"]]) for p in law["points"]]
    xs = np.geomspace(min(x), max(x), 20)
    fig = {"data": [{"type": "scatter", "mode": "markers", "x": x, "y": y, "text": text, "name": "rollouts"},
                    {"type": "scatter", "mode": "lines", "x": xs, "y": np.exp(px["a"]) * xs ** px["b"],
                     "name": f"fit b = {px['b']:.2f}"}],
           "layout": {"title": {"text": f"{run.name}: variance law (pixel units)"}, "height": 420,
                      "xaxis": {"type": "log", "title": {"text": "(R/F)^2 sigma_dphi^2 [px^2]"}},
                      "yaxis": {"type": "log", "title": {"text": "sigma_u^2 [px^2 per frame^2]"}}}}
    pg.plot(fig)


def _trajectories(pg: Page, runs: list[RunData]) -> None:
    pg.h(2, "Trajectories (top view)", "trajectories")
    shown = False
    for run in runs:
        keys = [k for k in sorted(run.traces) if "pos_m" in run.traces[k]][:MAX_TRAJ_PER_RUN]
        if not keys:
            continue
        shown = True
        fig = {"data": [], "layout": {"title": {"text": f"{run.name}: true (solid) and estimated (dotted) x-y"},
                                      "height": 460, "xaxis": {"title": {"text": "x east [m]"}},
                                      "yaxis": {"title": {"text": "y north [m]"}, "scaleanchor": "x"}}}
        for (c, r) in keys:
            tr = run.traces[(c, r)]
            step = max(1, len(tr["pos_m"]) // TRAJ_POINTS)
            name = f"c{c} r{r}: {_cond_name(run.conditions[c])}"[:80]
            pos, est = tr["pos_m"][::step], tr["est_pos_xy_m"][::step]
            fig["data"].append({"type": "scatter", "mode": "lines", "x": _finite(pos[:, 0].tolist()),
                                "y": _finite(pos[:, 1].tolist()), "name": name})
            fig["data"].append({"type": "scatter", "mode": "lines", "line": {"dash": "dot"},
                                "x": _finite(est[:, 0].tolist()), "y": _finite(est[:, 1].tolist()),
                                "name": name + " (est)", "showlegend": False})
        pg.plot(fig)
    if not shown:
        pg.p("No traced rollouts (output.trace_rollouts) in these runs.")


def frame_png(tr: dict[str, np.ndarray], scale: int = 2) -> bytes:
    """The second frame of the pair with the region flow vectors drawn on it
    (OpenCV), 4x their length: green kept, red rejected by the Liang-Barsky
    filter, grey unusable (untextured or out of range)."""
    import cv2
    img = np.clip(tr["frame_cur"], 0, 255).astype(np.uint8)
    img = cv2.cvtColor(cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST), cv2.COLOR_GRAY2BGR)
    valid = tr.get("flow_valid", tr["flow_kept"])
    for (cx, cy), (du, dv), ok, keep in zip(tr["flow_centres"], tr["flow_vec"], valid, tr["flow_kept"]):
        p0 = (int(round(cx * scale)), int(round(cy * scale)))
        p1 = (int(round((cx + 4 * du) * scale)), int(round((cy + 4 * dv) * scale)))
        colour = (60, 200, 60) if keep else ((40, 40, 230) if ok else (150, 150, 150))
        cv2.arrowedLine(img, p0, p1, colour, 2, tipLength=0.3)
    ok, png = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 9])
    return png.tobytes()


def _frames(pg: Page, runs: list[RunData]) -> None:
    pg.h(2, "Camera frames and region flow", "frames")
    shown = 0
    for run in runs:
        for (c, r), tr in sorted(run.traces.items()):
            if "frame_cur" in tr:
                kept = int(np.sum(tr["flow_kept"]))
                lb = int(np.sum(tr.get("flow_valid", tr["flow_kept"]))) - kept
                pg.img(frame_png(tr), f"{run.name}, {_cond_name(run.conditions[c])}, rollout {r}: "
                                      f"{kept}/{len(tr['flow_kept'])} region vectors kept, {lb} rejected by "
                                      "Liang-Barsky (red), the rest unusable (grey)")
                shown += 1
    if not shown:
        pg.p("No camera frames in these runs (oracle-only runs, or no traced rollouts).")


def _estimators(pg: Page, runs: list[RunData], per_run: dict[str, list]) -> None:
    pg.h(2, "Estimator comparison", "estimators")
    body = []
    for run in runs:
        for f in summary.variant_factors(run.rows, run.conditions):
            if f["factor"] is None:
                continue
            ci = f"[{_fmt(f['ci95'][0], 2)}, {_fmt(f['ci95'][1], 2)}]" if f["ci95"] else "-"
            body.append([esc(run.name), esc(f["variant"]), esc(_cond_name(f["condition"])), _fmt(f["factor"], 2), ci,
                         "yes" if f.get("paired") else "no", f"{f['failed'][0]}/{f['n'][0]} vs {f['failed'][1]}/{f['n'][1]}"])
    if body:
        pg.table(["run", "variant", "condition", "avg pos err / paper's", "95% CI", "paired", "failed"], body)
    else:
        pg.p("No run in this report compares a variant with paper.")
    pg.h(3, "Estimate errors per condition")
    pg.p("Over each condition's rollouts (per-rollout rmse values), in the columns trajectory-evaluation tools "
         "use; dead-reckoning drift is the final distance from the setpoint per minute flown, with its interval.")
    for run in runs:
        body = []
        for c in per_run[run.name]:
            for col, label in (("vel_est_rmse_mps", "velocity rmse m/s"), ("pos_est_rmse_m", "dead-reckoned position rmse m")):
                e = c["estimate_errors"][col]
                body.append([esc(_cond_name(c["values"])), esc(c["estimator"]), esc(label)]
                            + [_fmt(e[k]) for k in ("rmse", "mean", "median", "std", "min", "max")]
                            + [_cell(c["metrics"]["drift_m_per_min"]) if col == "pos_est_rmse_m" else ""])
        if body:
            pg.p(f"<b>{esc(run.name)}</b>", raw=True)
            pg.table(["condition", "estimator", "error", "rmse", "mean", "median", "std", "min", "max", "drift m/min"], body)


def _provenance(pg: Page, runs: list[RunData]) -> None:
    pg.h(2, "Provenance", "provenance")
    body = []
    for run in runs:
        p = run.provenance
        pk = p.get("packages", {})
        body.append([esc(run.name), esc(run.path), esc(p.get("git_commit")), esc(p.get("code_version")),
                     esc(", ".join(p.get("devices", []))), esc(p.get("seed")), esc(p.get("started")), esc(p.get("ended")),
                     esc(", ".join(f"{k} {v}" for k, v in pk.items() if v))])
    pg.table(["run", "directory", "git commit", "code version", "devices", "seed", "started", "ended", "packages"], body)


CSS = """
body{font-family:system-ui,sans-serif;max-width:1200px;margin:2em auto;padding:0 1em;color:#222}
table{border-collapse:collapse;margin:1em 0;font-size:0.9em}th,td{border:1px solid #ccc;padding:4px 8px;vertical-align:top}
th{background:#f3f3f3}.ci{color:#777;font-size:0.85em}.bound{color:#555;font-size:0.8em}
.ok{color:#176b1a;font-weight:600}.bad{color:#b00020;font-weight:600}.warn{color:#a06000;font-weight:600}
.plot{width:100%;min-height:360px}figure{display:inline-block;margin:0.5em}img{border:1px solid #ccc}
nav a{margin-right:1em}
"""


def build(runs: list[RunData]) -> str:
    """The report page of these runs."""
    per_run = {run.name: stats.condition_stats(run.rows, run.conditions) for run in runs}
    pg = Page()
    pg.parts.append('<nav>' + "".join(f'<a href="#{a}">{t}</a>' for a, t in (
        ("summary", "Summary"), ("paper-table", "Paper table"), ("conditions", "Conditions"),
        ("variance-law", "Variance law"), ("trajectories", "Trajectories"), ("frames", "Frames"),
        ("estimators", "Estimators"), ("gains", "Gain fitting"), ("provenance", "Provenance"))) + "</nav>")
    _summary(pg, runs, per_run)
    _paper_table(pg, runs, per_run)
    _condition_sections(pg, runs, per_run)
    _variance_law(pg, runs)
    _trajectories(pg, runs)
    _frames(pg, runs)
    _estimators(pg, runs, per_run)
    pg.h(2, "Gain fitting", "gains")
    pg.p("Not yet: `harness tune` is a later issue.")
    _provenance(pg, runs)
    plots = "\n".join(f"Plotly.newPlot({_json(pid)}, {_json(fig['data'])}, {_json(fig['layout'])}, "
                      "{responsive: true});" for pid, fig in pg.plots)
    title = "Hover harness report: " + ", ".join(run.name for run in runs)
    return (f"<!DOCTYPE html>\n<html><head><meta charset=\"utf-8\"><title>{esc(title)}</title>"
            f"<style>{CSS}</style><script>{_plotly_js()}</script></head><body>"
            f"<h1>{esc(title)}</h1>" + "\n".join(pg.parts) + f"<script>{plots}</script></body></html>\n")


def exports(runs: list[RunData]) -> dict[str, Any]:
    """Every table of the report as plain data (written as JSON and CSV)."""
    out: dict[str, Any] = {}
    for run in runs:
        per = stats.condition_stats(run.rows, run.conditions)
        out[f"{run.name}.conditions"] = per
        if any(c.get("case") in ("indoor", "flow_only") for c in run.conditions):
            out[f"{run.name}.paper_table"] = stats.paper_table(per)
        if "camera.binning" in stats.swept_keys(run.conditions):
            law = stats.variance_law(run.rows, run.conditions)
            out[f"{run.name}.variance_law"] = {k: v for k, v in law.items() if k != "points"}
        out[f"{run.name}.variant_factors"] = summary.variant_factors(run.rows, run.conditions)
    return out


def _csv_rows(name: str, table: Any) -> tuple[list[str], list[list]] | None:
    """Flatten an export table for CSV (conditions and paper tables)."""
    if name.endswith(".conditions"):
        head = ["condition", "values", "estimator", "metric", "value", "ci95_low", "ci95_high", "n", "n_failed"]
        body = [[c["condition"], json.dumps(c["values"], default=str), c["estimator"], m, a["value"],
                 *(a["ci95"] or [None, None]), a["n"], a["n_failed"]] for c in table for m, a in c["metrics"].items()]
        return head, body
    if name.endswith(".paper_table"):
        head = ["row", "n", "n_failed", "column", "value", "ci95_low", "ci95_high", "bound", "verdict"]
        body = [[r["row"], r["n"], r["n_failed"], c["column"], c["value"], *(c["ci95"] or [None, None]), c["bound"],
                 c["verdict"]] for r in table for c in r["cells"]]
        return head, body
    if name.endswith(".variant_factors"):
        head = ["variant", "reference", "metric", "condition", "factor", "ci95_low", "ci95_high", "paired"]
        body = [[f["variant"], f["reference"], f["metric"], json.dumps(f["condition"]), f["factor"],
                 *(f["ci95"] or [None, None]), f.get("paired")] for f in table]
        return head, body
    return None


def write(runs: list[RunData], out: Path) -> list[Path]:
    """report.html at `out`, and every table as JSON and CSV in `out`'s
    folder under tables/.  Returns the paths written."""
    out = Path(out)
    tables = out.parent / "tables"
    tables.mkdir(parents=True, exist_ok=True)
    written = []
    for name, table in exports(runs).items():
        written.append(tables / f"{name}.json")
        rundir.write_text(written[-1], json.dumps(table, indent=1, default=float) + "\n")
        flat = _csv_rows(name, table)
        if flat:
            buf = io.StringIO()
            w = csv.writer(buf)
            w.writerow(flat[0])
            w.writerows(flat[1])
            written.append(tables / f"{name}.csv")
            rundir.write_text(written[-1], buf.getvalue())
    rundir.write_text(out, build(runs))
    written.append(out)
    return written
