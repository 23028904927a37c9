"""harness tune end to end: the excitation in the engine, the identification
flights, design, noise fit, the gains file it writes (loaded back), the
comparison scenario (one noise group), the paired gains factor, and the
refusals (exit 2, one line, no gains file)."""
import dataclasses
import json
import re
import math
import tomllib

import numpy as np
import pytest

from harness import scenario
from harness.scenario import schema
from harness.world import control
from harness.experiment import runner
from harness.apps import tune
from reports import stats
from tests.scenario_cli import cli, write
from tests.shapes import TUNE_ID_SETS

# A hover on the oracle velocity (no camera: seconds on a CPU) that tune can identify.
ORACLE = """
name = "tune_oracle"
seed = 3
rollouts = 2
[sim]
duration_s = 6.0
[flight]
takeoff_at_s = 0.5
climb_rate_mps = 0.8
hold_start_s = 3.0
[tune]
rollouts = 3
quiet_s = 2.0
[tune.excitation]
duration_s = 8.0
[tune.select]
rollouts = 2
confirm_rollouts = 6
refine_rounds = 1
"""
# The judge's flights at one compiled shape (12 rollouts of 6 s): the default ms_grid's 5 designs and
# the start x 2 rollouts, the confirmation's 2 sets x 6, and the never-worse test's 2 sets x 6.


# The excitation test flies the identification flights' shape (shapes.TUNE_ID_SETS), so it shares
# their compile with `id_flights` and every `harness tune` here.
ID_SETS = TUNE_ID_SETS


def test_excitation_signal_is_the_chirp_and_zero_amplitude_changes_nothing(tmp_path):
    from harness.engine import params
    base = write(tmp_path, ORACLE)
    s0 = scenario.load(base, ID_SETS)
    sc0 = s0.spec
    isc = tune.id_scenario(scenario.load(write(tmp_path, ORACLE, name="o.toml"))).spec
    assert params.shape_key(sc0) == params.shape_key(isc)                              # one compile
    assert (sc0.rollouts, sc0.output.trace_rollouts) == (isc.rollouts, isc.output.trace_rollouts)
    # the chirp over the hold (3 s to 13 s of the 13.5 s flight): the hold's altitude std is the excited one
    t0, dur, f0, f1 = 3.0, 10.0, 0.5, 2.0
    on = ["flight.excitation.signal=chirp", f"flight.excitation.start_s={t0}", f"flight.excitation.duration_s={dur}",
          f"flight.excitation.f0_hz={f0}", f"flight.excitation.f1_hz={f1}"]
    s1 = scenario.load(base, ID_SETS + on)                                   # amplitudes 0
    s2 = scenario.load(base, ID_SETS + on + ["flight.excitation.altitude_mps2=1.5",
                                            "flight.excitation.horizontal_mps2=0.4"])
    r0, r1, r2 = (runner.run(s) for s in (s0, s1, s2))
    for a, b in zip(r0.rows, r1.rows):
        assert a["avg_pos_err_m"] == b["avg_pos_err_m"] and a["alt_std_m"] == b["alt_std_m"]
    assert r2.rows[0]["alt_std_m"] > 3 * r0.rows[0]["alt_std_m"]
    tr = r2.traces[(0, 0)]
    t = tr["t_s"].astype(np.float64)
    # The trace holds the setpoint of the last tick before its sample (1/500 s earlier).
    tk = t - 1.0 / 500
    tp = tk - t0
    ph = 2 * math.pi * (f0 * tp + (f1 - f0) * tp * tp / (2 * dur))
    want = np.where((tp >= 0) & (tp < dur), np.sin(ph), 0.0)
    np.testing.assert_allclose(tr["excite_mps2"][:, 0], 1.5 * want, atol=2e-4)
    np.testing.assert_allclose(tr["excite_mps2"][:, 1], 0.4 * want, atol=2e-4)
    e = control.ExcitationParams(kind=np.int32(2), start_s=np.float32(1.0), duration_s=np.float32(2.0),
                                 f0_hz=np.float32(1), f1_hz=np.float32(1), amp_mps2=np.zeros(3, np.float32),
                                 amp_tilt_rad=np.float32(0))
    assert [float(control.excitation(np.float32(x), e)) for x in (0.5, 1.5, 2.5, 3.5)] == [0.0, 1.0, -1.0, 0.0]


@pytest.fixture(scope="module")
def tuned(tmp_path_factory):
    d = tmp_path_factory.mktemp("tune")
    p = write(d, ORACLE)
    out = d / "gains" / "tuned.toml"
    r = cli("tune", str(p), "--out", str(out), "--work", str(d / "work"), cwd=d)
    return d, p, out, r


def test_tune_writes_a_gains_file_that_loads_and_meets_ms(tuned):
    d, p, out, r = tuned
    assert r.returncode == 0, r.stderr[-3000:]
    info = json.loads((d / "work" / "tune.json").read_text())
    for loop in ("altitude", "horizontal"):
        dd = info["designs"][loop]
        assert dd["plants"], loop
        for m in dd["margins_tuned"]:
            assert m["stable"] and m["ms"] <= 1.5 + 1e-6, (loop, m)
        # the design improved the load-rejection gain ki_vel * kp_pos from its (feasible) start
        ki = lambda g: g["ki_vel"] * g["kp_pos"]
        assert ki(dd["tuned"]) >= ki(dd["design_start"]) * (1 - 1e-9), dd
    # the identified vertical model: thrust gain ~ 1/mass, hover throttle ~ m g (MJCF mass 1.4 kg)
    for item in info["fits"]["vertical"]:
        f = item["fit"]
        assert f["beta"] == pytest.approx(1 / 1.4, rel=0.1), f
        assert f["offset_u"] == pytest.approx(1.4 * 9.81, rel=0.03), f
        assert f["nrmse_holdout"] < 0.5
    # the attitude model: unit gain
    for item in info["fits"]["attitude"]:
        assert item["fit"]["gain"] == pytest.approx(1.0, abs=0.15), item["fit"]
    text = out.read_text()
    assert text.startswith("# Written by `harness tune") and "| altitude |" in text and "Ms" in text
    g = tomllib.loads(text)["gains"]
    schema.Gains.model_validate(g)
    assert g["label"] == "tuned"
    # what is written is the judge's choice: a candidate confirmed on fresh seeds, or the start
    j = info["judge"]
    chosen = next(c for c in j["candidates"] if c["name"] == j["chosen"])
    for loop, vals in chosen["loops"].items():
        for k, v in vals.items():
            assert g[tune.LOOP_KEYS[loop]][k] == pytest.approx(v, rel=1e-3), (loop, k)
    if j["chosen"] != "start":
        assert j["confirmation"]["accepted"] and j["confirmation"]["ci95"][1] < 1.0
        assert chosen["meets_floor"]
    assert "| candidate | Ms bound |" in text and f"Written: {j['chosen']}" in text
    flown = [c for c in j["candidates"] if c["selection"]]
    assert flown[0]["name"] == "start" and len(flown) >= 2
    assert all(c["selection"]["n"] == 2 for c in flown)             # tune.select.rollouts x 1 condition
    # the refinement: poll points +- refine_radius in log gain around the best floor-meeting candidate, each
    # inside the floor, then the surrogate's step, inside its trust region around its centre
    rf = j["refine"]
    names = {c["name"]: c for c in j["candidates"]}
    polls = [c for c in j["candidates"] if c["name"].startswith("poll.")]
    assert polls and all(c["meets_floor"] and c["selection"] for c in polls), rf
    log_g = lambda c: np.log([c["loops"][l][k] for l in ("altitude", "horizontal") for k in tune.GAIN_KEYS])
    centre = log_g(names[rf["steps"][0]["centre"]]) if rf["steps"] else None
    for c in polls:
        moved = np.abs(log_g(c) - log_g(polls[0]))
        assert np.sum(moved > 1e-3) <= 2, c          # two polls differ in at most two axes
    for st in rf["steps"]:
        if "score" in st:
            new = names[f"surrogate{st['round']}"]
            assert new["meets_floor"] and np.max(np.abs(log_g(new) - centre)) <= rf["radius"] * (1 + 1e-3), st
    # every stage's flights showed their progress (stderr is no terminal here: a line per batch), the
    # last line of each stage all of its rollouts: the selection's candidates x conditions x rollouts
    stages = {}
    for ln in r.stderr.splitlines():
        m = re.match(r"(tune: [a-z ]+\d*) \[(\d+)/(\d+) rollouts\] conditions (\d+)/(\d+), .* flight-s/s", ln)
        if m:
            stages[m.group(1)] = tuple(int(x) for x in m.groups()[1:])
    assert {"tune: identification", "tune: selection", "tune: poll"} <= set(stages), r.stderr[-3000:]
    for name, (done, total, cdone, ctotal) in stages.items():
        assert done == total and cdone == ctotal, (name, stages)
    n_sel = len([c for c in flown if not c["name"].startswith(("poll.", "surrogate"))])
    assert stages["tune: selection"][1] == 2 * n_sel, (stages, n_sel)
    # a scenario includes it
    s2 = d / "uses_tuned.toml"
    s2.write_text('include = ["gains/tuned.toml"]\n[sim]\nduration_s = 10.0\n')
    sc = scenario.load(s2).spec
    assert sc.gains.label == "tuned"


def test_comparison_pairs_default_and_tuned_on_the_same_rollouts(tuned, tmp_path):
    """The comparison flies both gain sets in one noise group; the paired factor
    is the rows' ratio, and the report's gain-fitting section states it (and
    tune.json's models and margins) from the run it describes."""
    d, p, out, r = tuned
    assert r.returncode == 0, r.stderr[-3000:]
    from harness.engine import params
    from harness.experiment import rundir, sweep
    from reports import html
    src = d / "work" / "compare.toml"
    # at the judge's shape (batches of 2 rollouts of 6 s, no traces: tune.judge_batch), whose
    # program the tune run compiled
    scn = scenario.load(src, ["rollouts=3", "sim.duration_s=6.0", "flight.hold_start_s=3.0", "output.trace_rollouts=[]"])
    conds = scn.conditions
    assert [c[0]["gains.label"] for c in conds] == ["default", "tuned"]
    assert len(set(params.noise_groups([c[0] for c in conds]))) == 1
    res = sweep.sweep(scn, tmp_path / "run", tune.judge_batch(2), display=False)
    fs = stats.gains_factors(res.run.rows, res.run.conditions)
    assert len(fs) == 1 and fs[0]["paired"] and fs[0]["variant"] == "tuned"
    x = np.array([rw["avg_pos_err_m"] for rw in res.run.rows if rw["condition"] == 1])
    y = np.array([rw["avg_pos_err_m"] for rw in res.run.rows if rw["condition"] == 0])
    assert fs[0]["factor"] == pytest.approx(x.mean() / y.mean(), rel=1e-12)
    (tmp_path / "run" / rundir.TUNE_FILE).write_text((d / "work" / "tune.json").read_text())
    page = html.build([rundir.read_run(tmp_path / "run")])
    sec = page[page.index('id="gains"'):page.index('id="provenance"')]
    assert f"ratio {fs[0]['factor']:.3f}" in sec
    info = json.loads((d / "work" / "tune.json").read_text())
    b = info["designs"]["horizontal"]["binding"]
    assert f"{b['constraint']} binds on {b['plant']}" in sec or fs[0]["ci95"][1] < 1
    assert "Ms = 1.5 circle" in page and "Nyquist" in page
    ms = info["designs"]["altitude"]["margins_tuned"][0]["ms"]
    assert f"&rarr; {ms:.3f}" in sec
    # the judge's candidates as tune.json has them, and the margin-against-score plot
    rows = dict((c["name"], c) for c in info["judge"]["candidates"])
    at = sec.index('id="gains-judge')
    shown = re.findall(r'<tr><td>([^<]+)</td><td>([^<]+)</td><td>[^<]*</td><td>[^<]*</td><td>([^<]+)</td>',
                       sec[at:sec.index("</table>", at)])
    assert {n for n, _, _ in shown} == set(rows)
    for n, max_ms, score in shown:      # shown to 3 and 4 decimals
        assert float(max_ms) == pytest.approx(rows[n]["max_ms"], abs=5.01e-4)
        if rows[n]["selection"]:
            assert float(score) == pytest.approx(rows[n]["selection"]["score"], abs=5.01e-5)
    assert "margin against score (Pareto)" in page      # the plots are the page's data, not the section's text


@pytest.fixture(scope="module")
def id_flights(tmp_path_factory):
    """The identification flights of ORACLE, in this process: (scenario, id scenario, records, conditions)."""
    d = tmp_path_factory.mktemp("idf")
    scn = scenario.load(write(d, ORACLE))
    sc = scn.spec
    ids = tune.id_scenario(scn)
    isc, conds = ids.spec, ids.conditions
    recs, failed = tune.records(runner.run(ids), conds)
    assert not failed
    return sc, isc, recs, conds


def test_margins_that_cannot_be_met_name_the_plant(id_flights):
    sc, isc, recs, conds = id_flights
    fits = tune.identify(recs, isc, 1, conds)
    plants = tune.design_plants(fits, isc)
    tight = sc.model_copy(update={"tune": sc.tune.model_copy(update={"design": sc.tune.design.model_copy(update={"ms_max": 1.05})})})
    with pytest.raises(tune.TuneError, match=r"altitude loop: .*Ms .* on plant altitude c0.*cannot be met"):
        tune.design(plants, tight)


def test_a_fit_that_explains_nothing_is_refused(id_flights):
    sc, isc, recs, conds = id_flights
    strict = isc.model_copy(update={"tune": isc.tune.model_copy(update={"nrmse_max": 0.001})})
    with pytest.raises(tune.TuneError, match=r"attitude c0: held-out NRMSE .* of holding the last value"):
        tune.identify(recs, strict, 1, conds)
    # a record of another loop's signals (the thrust command against the tilt) explains nothing
    bad = [dataclasses.replace(r, tilt_sp=np.stack([r.thrust_cmd, r.thrust_cmd], 1)) for r in recs]
    with pytest.raises(tune.TuneError, match="attitude c0"):
        tune.identify(bad, isc, 1, conds)


@pytest.mark.parametrize("sets, needle", [
    (["tune.excitation.horizontal_mps2=4.0"], "saturates"),      # tilt setpoints at tilt_max
    (["tune.excitation.altitude_mps2=15.0"], "identification rollouts failed"),   # every rollout crashes
])
def test_tune_refuses_with_one_line_and_writes_no_gains(tmp_path, sets, needle):
    p = write(tmp_path, ORACLE)
    out = tmp_path / "g.toml"
    args = ["tune", str(p), "--out", str(out), "--work", str(tmp_path / "w")]
    for s in sets:
        args += ["--set", s]
    r = cli(*args, cwd=tmp_path)
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    err = [ln for ln in r.stderr.splitlines() if ln.startswith("harness: error:")]
    assert len(err) == 1 and needle in err[0], r.stderr[-2000:]
    assert "Traceback" not in r.stderr
    assert not out.exists()


def test_bad_loops_flag_is_one_line(tmp_path):
    p = write(tmp_path, ORACLE)
    r = cli("tune", str(p), "--loops", "altitude,yaw", cwd=tmp_path)
    assert r.returncode == 2 and "--loops: 'yaw' is not a loop" in r.stderr and "Traceback" not in r.stderr


def test_tune_never_writes_gains_worse_than_its_start(tmp_path):
    """A candidate family of one conservative design and the ALS fit (|S| <= 1.3: a sluggish
    hold; measured on these selection flights, 6 rollouts, 0.201 m against the
    start's 0.033 m average position error) against the hand-set start (max Ms 2.05):
    the judge flies both and writes the start's loop gains, saying why."""
    p = write(tmp_path, ORACLE.replace("rollouts = 2\nconfirm", "rollouts = 6\nconfirm")
              .replace("refine_rounds = 1", "refine_rounds = 0") + "ms_grid = [1.3]\n")
    out = tmp_path / "g.toml"
    r = cli("tune", str(p), "--out", str(out), "--work", str(tmp_path / "w"), cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    info = json.loads((tmp_path / "w" / "tune.json").read_text())
    j = info["judge"]
    sel = {c["name"]: c["selection"] for c in j["candidates"] if c["selection"]}
    assert set(sel) - {"noise_fit"} == {"start", "ms1.3"}     # and the ALS fit, where one is usable
    print("selection scores", {k: v["score"] for k, v in sel.items()}, j["verdict"])
    g = tomllib.loads(out.read_text())["gains"]
    start = tune.start_loops(scenario.load(p).spec)
    if j["chosen"] == "start":
        for loop, vals in start.items():
            assert all(g[tune.LOOP_KEYS[loop]][k] == pytest.approx(v, rel=1e-4) for k, v in vals.items())
        assert "the start" in r.stdout
    else:
        assert j["confirmation"]["accepted"]
    assert sel["ms1.3"]["score"] > 2 * sel["start"]["score"]
    # the ALS fit scores within noise of the start here: its confirmation, when it runs, refuses it
    assert j["chosen"] == "start" and (j["confirmation"] is None or not j["confirmation"]["accepted"])
