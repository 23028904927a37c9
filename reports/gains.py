"""The report's "Gain fitting" section: what ``harness tune`` fitted (from the
run's tune.json: models, designs, margins, noise fit) and what the comparison
run measured (both gain sets on the same rollouts, paired).  Formatting
only: the frequency and step responses were computed by harness tune, the
statistics by reports.stats; nothing here simulates."""
from __future__ import annotations

import math


import numpy as np

from reports.cells import aid as _aid, cell as _cell, cond_name as _cond_name, esc, fmt as _fmt

GAIN_COLUMNS = (("avg_pos_err_m", "avg pos err m"), ("max_pos_err_m", "max pos err m"),
                ("alt_std_m", "alt std m"), ("rollpitch_std_deg", "roll/pitch std deg"))


def section(pg, ents) -> None:
    pg.h(2, "Gain fitting", "gains")
    tuned = [e for e in ents if e.run.tune]
    if not tuned:
        pg.p("No run in this report was flown by `harness tune SCENARIO --compare` (which identifies the loops, "
             "designs their gains, fits the filter noises and flies the default and tuned gains on the same rollouts).")
        return
    for e in tuned:
        _one(pg, e, esc)


def _one(pg, e, esc) -> None:
    t = e.run.tune
    tm = t.get("timing_s", {})
    pg.h(3, f"{e.label}: gains fitted on {t['scenario']}")
    pg.p(f"<code>harness tune {esc(t['source'])}</code> at commit {esc(t['commit'])} ({esc(t['date'])}): "
         f"{t['n_records']} identification rollouts flew to the end and {len(t['failed'])} failed"
         + (" (" + esc(", ".join(f"{f['name']}: {f['cause']} at {f['t_fail_s']:.1f} s" for f in t["failed"])) + ")"
            if t["failed"] else "")
         + f"; flights {tm.get('flights', float('nan')):.0f} s, identification {tm.get('identification', float('nan')):.1f} s, "
         f"design {tm.get('design', float('nan')):.1f} s, noise fit {tm.get('noise_fit', float('nan')):.1f} s. "
         f"Gains file: <code>{esc(t.get('gains_file'))}</code>.", raw=True)

    # ---- the verdict, computed from the comparison
    facs = [f for f in e.stats.gains_factors if f["factor"] is not None]
    for f in facs:
        pg.p(_verdict(f, t), raw=True)
    if not facs:
        pg.p("This run has no paired default/tuned pair of conditions to compare.")

    # ---- metric table, both gain sets
    body = []
    for c in e.stats.conditions:
        lab = c["values"].get("gains.label", "default")
        world = {k: v for k, v in c["values"].items() if not k.startswith("gains.") and k != "case"}
        body.append([esc(_cond_name(world)), esc(lab), f"{c['n_failed']}/{c['n']}"]
                    + [_cell(c["metrics"][k]) for k, _ in GAIN_COLUMNS])
    pg.table(["condition", "gains", "failed", *[h for _, h in GAIN_COLUMNS]], body, tid=_aid("gains-metrics", e.label))
    fb = []
    for f in facs:
        ci = f"[{_fmt(f['ci95'][0], 3)}, {_fmt(f['ci95'][1], 3)}]" if f["ci95"] else "-"
        fb.append([esc(_cond_name(f["condition"])), esc(f"{f['variant']} / {f['reference']}"), _fmt(f["factor"], 3), ci,
                   "yes" if f["paired"] else "no", f"{f['failed'][0]}/{f['n'][0]} vs {f['failed'][1]}/{f['n'][1]}"])
    if fb:
        pg.table(["condition", "gains", "avg pos err ratio", "95% CI", "paired", "failed"], fb,
                 tid=_aid("gains-factors", e.label))

    # ---- gains before and after
    body = []
    for loop, d in t["designs"].items():
        for k in d["tuned"]:
            body.append([esc(loop), esc(k), _fmt(d["start"][k], 4), _fmt(d["tuned"][k], 4)])
    for sec, v in t.get("noises", {}).items():
        if "values" in v and not v.get("not_written"):
            for n, x in v["values"].items():
                body.append([esc(sec), esc(n), _fmt(_start_noise(t, sec, n), 4), _fmt(x, 4)])
    pg.table(["section", "key", "start", "tuned"], body, tid=_aid("gains-values", e.label))
    if t.get("judge"):
        _judge(pg, e, t["judge"])

    # ---- identified models
    body = []
    for key, items in t["fits"].items():
        for it in items:
            f = it["fit"]
            body.append([esc(key), esc(it["case"]), _fmt(_num(f.get("beta")), 4), _fmt(_num(f.get("lam_per_s")), 4),
                         _fmt(f["delay_s"], 3), _fmt(_num(f.get("offset_u")), 4), _fmt(f["nrmse_train"], 3),
                         _fmt(f.get("nrmse_holdout"), 3), _fmt(it.get("nrmse_holdout_persistence"), 3),
                         f"{it['n_train']} + {it['n_holdout']}"])
    pg.p("Identified models: first order with dead time, y' = -lam y + beta u(t - delay) + gamma (offset: the "
         "input that holds y still, e.g. the hover thrust), fitted by least squares in cvxpy, the vertical and "
         "horizontal ones on the input projected on the excitation (two-stage method); NRMSE of 1 s predictions "
         "driven by the input the loop received, on the fitted and on the held-out rollouts.")
    pg.table(["model", "condition", "beta", "lam 1/s", "delay s", "offset", "NRMSE fit", "NRMSE held out",
              "NRMSE of holding the last value", "rollouts fit + held out"],
             body, tid=_aid("gains-models", e.label))
    for key, items in t["fits"].items():
        data = []
        for i, it in enumerate(items):
            ex = it["example"]
            data.append({"x": ex["t_s"], "y": ex["y"], "mode": "lines", "name": f"{it['case']} measured ({ex['record']})",
                         "line": {"color": _color(i)}})
            data.append({"x": ex["t_s"], "y": ex["yhat"], "mode": "lines", "name": f"{it['case']} model, 1 s windows",
                         "line": {"color": _color(i), "dash": "dot"}})
        pg.plot({"data": data, "layout": {"title": f"{key}: the model against a held-out rollout",
                                          "xaxis": {"title": "t s"}, "yaxis": {"title": _ylabel(key)}}})

    # ---- margins per plant
    body = []
    for loop, d in t["designs"].items():
        for p, a, b in zip(d["plants"], d["margins_start"], d["margins_tuned"]):
            body.append([esc(loop), esc(p["name"])]
                        + [f"{_fmt(a[k], 3)} &rarr; {_fmt(b[k], 3)}" for k in ("ms", "mt", "gm", "pm_deg", "dm_s")]
                        + ["yes" if b["stable"] else "<span class=\"bad\">no</span>"])
    pg.p("Margins of each identified plant, the loop broken at the plant input, start &rarr; tuned "
         "(python-control on the Pad&eacute;-approximated delay; Ms and Mt on the exact frequency response).", raw=True)
    pg.table(["loop", "plant", "Ms", "Mt", "gain margin", "phase margin deg", "delay margin s", "stable (tuned)"], body,
             tid=_aid("gains-margins", e.label))
    for loop, d in t["designs"].items():
        b = d["binding"]
        pg.p(f"{esc(loop)}: {esc(d['status'])} after {d['iterations']} iterations; the binding constraint is "
             f"{esc(b.get('constraint'))} on {esc(b.get('plant'))} at {_fmt(b.get('w_rps'), 3)} rad/s "
             f"(slack {_fmt(b.get('slack'), 3)}); Ms bound {d['spec']['ms_max']}.", raw=True)
        _loop_plots(pg, loop, d)

    # ---- noise fit
    body = []
    for sec, v in t.get("noises", {}).items():
        if "values" in v:
            body.append([esc(sec), esc(", ".join(f"{n} = {_fmt(x, 4)}" for n, x in v["values"].items())),
                         str(v.get("n_samples")), esc(("NOT written: " + v["not_written"] + ". ") if v.get("not_written") else "written. ")
                         + esc(v.get("note", ""))])
        else:
            body.append([esc(sec), "not fitted", "-", esc(v.get("error", ""))])
    if body:
        pg.p("Filter noises by autocovariance least squares (Odelson, Rajamani, Rawlings 2006) from take-off to the "
             "excitation (the climb, the hover and its gusts), dropouts and spikes as missing samples.")
        pg.table(["filter", "fitted", "samples", "note"], body, tid=_aid("gains-noise", e.label))


def _judge(pg, e, j: dict) -> None:
    """The judge's candidates (tune.json "judge"): a table and the margin-against-score
    plot, the start and the written set marked, the margin floor drawn."""
    sel = j["select"]
    pg.p(f"The judge flew {sum(1 for c in j['candidates'] if c['selection'])} candidate gain sets on the scenario's "
         f"conditions, {sel['rollouts']} rollouts each (seed {j['seeds']['selection']}, common random numbers), "
         f"scored by mean {esc(sel['metric'])} (a failed rollout scores {_fmt(sel['failure_penalty'], 3)}); "
         f"margin floor Ms &le; {_fmt(sel['floor_ms'], 3)} and delay margin &ge; {_fmt(sel['floor_dm_s'], 3)} s. "
         f"Written: {esc(j['chosen'])} ({esc(j['verdict'])}).", raw=True)
    body, pts = [], {"start": [], "written": [], "other": []}
    for c in j["candidates"]:
        s_ = c["selection"]
        body.append([esc(c["name"]), _fmt(c["max_ms"], 3), _fmt(c["min_dm_s"], 3),
                     "meets" if c["meets_floor"] else "fails", _fmt(s_["score"], 4) if s_ else "not flown",
                     f"{s_['n_failed']}/{s_['n']}" if s_ else "-"])
        if s_:
            kind = "written" if c["name"] == j["chosen"] else "start" if c["name"] == "start" else "other"
            pts[kind].append((c["max_ms"], s_["score"], c["name"]))
    pg.table(["candidate", "max Ms", "min delay margin s", "floor", "score", "failed"], body,
             tid=_aid("gains-judge", e.label))
    data = []
    for kind, sym, size in (("other", "circle", 8), ("start", "square", 12), ("written", "star", 16)):
        if pts[kind]:
            xs, ys, names = zip(*pts[kind])
            data.append({"type": "scatter", "mode": "markers", "name": kind, "x": list(xs), "y": list(ys),
                         "text": list(names), "marker": {"symbol": sym, "size": size}})
    ys_all = [p[1] for v in pts.values() for p in v]
    if ys_all:
        data.append({"type": "scatter", "mode": "lines", "name": "margin floor", "x": [sel["floor_ms"]] * 2,
                     "y": [min(ys_all), max(ys_all)], "line": {"dash": "dash"}})
    pg.plot({"data": data, "layout": {"title": "The judge: margin against score (Pareto), start and written set marked",
                                       "xaxis": {"title": "max Ms over the identified plants"},
                                       "yaxis": {"title": f"mean {sel['metric']}"}}})


def _verdict(f: dict, t: dict) -> str:
    """One sentence from the paired factor; when the tuned set is not better,
    which constraint binds and which plant limits (from tune.json)."""
    fac, ci = f["factor"], f["ci95"]
    where = esc(_cond_name(f["condition"]))
    pct = (1 - fac) * 100
    ci_t = f" (95% paired CI of the ratio {ci[0]:.3f} to {ci[1]:.3f})" if ci else ""
    fail = f"; failed {f['failed'][0]}/{f['n'][0]} tuned vs {f['failed'][1]}/{f['n'][1]} {esc(f['reference'])}"
    if ci and ci[1] < 1:
        return (f"<b>{where}</b>: the tuned gains are better on average position error: ratio {fac:.3f}, "
                f"{pct:.1f}% lower{ci_t}{fail}.")
    why = []
    for loop, d in t["designs"].items():
        worst = max(range(len(d["margins_tuned"])), key=lambda i: d["margins_tuned"][i]["ms"])
        b = d["binding"]
        w0 = max(range(len(d["margins_start"])), key=lambda i: d["margins_start"][i]["ms"])
        m0, m1 = d["margins_start"][w0], d["margins_tuned"][w0]
        why.append(f"{loop}: {b.get('constraint')} binds on {b.get('plant')} at {b.get('w_rps', float('nan')):.3g} rad/s; "
                   f"the tuned gains' largest Ms is {d['margins_tuned'][worst]['ms']:.2f} (on {d['plants'][worst]['name']}), "
                   f"the {t['start_gains'].get('label', 'default')} gains' {m0['ms']:.2f} (on {d['plants'][w0]['name']}, "
                   f"delay margin {m0['dm_s']:.3f} s against the tuned {m1['dm_s']:.3f} s)")
    verdict = "not better" if not ci or ci[0] > 1 or fac >= 1 else "not shown better (the interval includes 1)"
    if ci and ci[0] > 1:
        verdict = "worse"
    return (f"<b>{where}</b>: the tuned gains are {verdict} on average position error: ratio {fac:.3f}{ci_t}{fail}. "
            "The design maximises load-disturbance rejection (ki) under the margin bounds, not the position error "
            "the comparison measures; " + esc("; ".join(why)) + ".")


def _loop_plots(pg, loop: str, d: dict) -> None:
    c = d.get("curves")
    if not c:
        return
    w = np.asarray(c["w_rps"])
    bode_m, bode_p, nyq, steps = [], [], [], []
    ms = d["spec"]["ms_max"]
    for i, p in enumerate(c["plants"]):
        for label, dash in (("start", "dash"), ("tuned", "solid")):
            L = np.asarray(p[f"L_{label}"]["re"]) + 1j * np.asarray(p[f"L_{label}"]["im"])
            style = {"color": _color(i), "dash": dash}
            nm = f"{p['name']} {label}"
            bode_m.append({"x": w.tolist(), "y": (20 * np.log10(np.abs(L))).tolist(), "mode": "lines", "name": nm, "line": style})
            bode_p.append({"x": w.tolist(), "y": np.degrees(np.unwrap(np.angle(L))).tolist(), "mode": "lines", "name": nm,
                           "line": style, "showlegend": False})
            nyq.append({"x": L.real.tolist(), "y": L.imag.tolist(), "mode": "lines", "name": nm, "line": style})
            for kind, key in (("setpoint step", "step"), ("load step", "load")):
                y = p.get(f"{key}_{label}")
                if y is not None:
                    steps.append({"x": c["t_s"], "y": y, "mode": "lines", "name": f"{nm} {kind}",
                                  "line": {**style, "width": 1 if key == "load" else 2}})
    th = np.linspace(0, 2 * math.pi, 181)
    nyq.append({"x": (-1 + np.cos(th) / ms).tolist(), "y": (np.sin(th) / ms).tolist(), "mode": "lines",
                "name": f"Ms = {ms} circle", "line": {"color": "#b00020"}})
    log = {"type": "log", "title": "w rad/s"}
    pg.plot({"data": bode_m, "layout": {"title": f"{loop}: |L(jw)| at the plant input (dashed start, solid tuned)",
                                        "xaxis": log, "yaxis": {"title": "dB"}}})
    pg.plot({"data": bode_p, "layout": {"title": f"{loop}: phase of L(jw)", "xaxis": log, "yaxis": {"title": "deg"}}})
    pg.plot({"data": nyq, "layout": {"title": f"{loop}: Nyquist, with the Ms circle",
                                     "xaxis": {"title": "Re L", "range": [-3, 1]},
                                     "yaxis": {"title": "Im L", "range": [-2, 2], "scaleanchor": "x"}}})
    if steps:
        pg.plot({"data": steps, "layout": {"title": f"{loop}: position response to a unit setpoint step (thick) and a "
                                                    "unit load step on the command (thin), linear models",
                                           "xaxis": {"title": "t s"}, "yaxis": {"title": "position m"}}})


def _start_noise(t: dict, sec: str, name: str):
    g = t.get("start_gains", {}).get(sec, {})
    return g.get(name)


def _num(x):
    return None if x is None else float(x)


def _ylabel(key: str) -> str:
    return {"attitude": "tilt rad", "vertical": "climb rate m/s", "horizontal": "velocity m/s"}.get(key, "")


_COLORS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f")


def _color(i: int) -> str:
    return _COLORS[i % len(_COLORS)]
