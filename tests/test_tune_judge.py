"""tune's judge (harness/apps/judge.py) on synthetic scores with a known
answer: no gain reported where there is none (also after picking the best of
several equal candidates on the selection flights), a real gain found, more
failures than the start refused; the margin floor; the candidate flights
pairing every candidate on the same noise draws."""
import numpy as np
import pytest

from harness import scenario
from harness.apps import judge, tune
from harness.engine import params
from harness.errors import TuneError

WORLDS = ("indoor", "outdoor", "flow_only")


def synthetic(rng, factors: dict[str, float], n: int, noise: float = 0.15, fail: dict[str, set] | None = None,
              penalty: float = 1.0):
    """A judge.table of paired flights: rollout r of a condition has a flight effect
    e (lognormal, shared by every candidate: common random numbers) and each candidate's own
    noise; candidate c scores factors[c] * e * (1 + noise * z)."""
    tab = {name: {} for name in factors}
    for w in WORLDS:
        base = rng.lognormal(np.log(0.05), 0.4, n)
        for name, f in factors.items():
            z = rng.standard_normal(n)
            for r in range(n):
                failed = bool(fail and r in fail.get((name, w), set()))
                tab[name][(w, (), r)] = {"score": penalty if failed else float(f * base[r] * (1 + noise * z[r])),
                                         "failed": failed}
    return tab


def test_no_gain_is_reported_where_there_is_none():
    """Candidate and start from the same distribution: the confirmation accepts
    at most the interval's 2.5% tail; measured over 400 independent trials."""
    rng = np.random.default_rng(11)
    accepted = [judge.confirm(synthetic(rng, {"start": 1.0, "c": 1.0}, 16), "c")["accepted"] for _ in range(400)]
    assert np.mean(accepted) <= 0.06, np.mean(accepted)


def test_the_best_of_equal_candidates_looks_better_on_selection_but_is_not_confirmed():
    """Six candidates equal to the start: the selection's best looks better than
    the start on its own flights (the maximum of noise), and the confirmation on
    fresh flights does not take it."""
    rng = np.random.default_rng(12)
    sel_factor, accepted = [], []
    for _ in range(200):
        names = {"start": 1.0, **{f"c{i}": 1.0 for i in range(6)}}
        s = judge.scores(synthetic(rng, names, 8))
        best = min((n for n in names if n != "start"), key=lambda n: s[n]["score"])
        sel_factor.append(s[best]["score"] / s["start"]["score"])
        accepted.append(judge.confirm(synthetic(rng, {"start": 1.0, best: 1.0}, 16), best)["accepted"])
    assert np.mean(sel_factor) < 0.97, np.mean(sel_factor)       # selection alone would report a gain
    assert np.mean(accepted) <= 0.06, np.mean(accepted)


def test_a_real_gain_is_confirmed_with_its_factor():
    rng = np.random.default_rng(13)
    runs = [judge.confirm(synthetic(rng, {"start": 1.0, "c": 0.8}, 16), "c") for _ in range(100)]
    assert np.mean([r["accepted"] for r in runs]) >= 0.95
    assert np.median([r["factor"] for r in runs]) == pytest.approx(0.8, abs=0.03)
    for r in runs[:5]:
        assert r["ci95"][0] <= r["factor"] <= r["ci95"][1]
        assert set(r["per_condition"]) == set(WORLDS)


def test_more_failures_than_the_start_on_one_condition_is_refused():
    """A candidate far better on average (its interval well below 1 even with the
    failure's penalty) that fails one more outdoor rollout than the start."""
    rng = np.random.default_rng(14)
    tab = synthetic(rng, {"start": 1.0, "c": 0.1}, 16, fail={("c", "outdoor"): {3}}, penalty=0.05)
    r = judge.confirm(tab, "c")
    assert r["ci95"][1] < 0.5
    assert r["per_condition"]["outdoor"]["n_failed"] == 1 and r["per_condition"]["outdoor"]["n_failed_start"] == 0
    assert not r["accepted"] and "more failures" in r["why_not"] and "outdoor" in r["why_not"]


def test_paired_factor_interval_is_seeded_and_covers_the_ratio():
    rng = np.random.default_rng(15)
    x, y = rng.lognormal(0, 0.3, 20), rng.lognormal(0, 0.3, 20)
    a, b = judge.paired_factor(x, y), judge.paired_factor(x, y)
    assert a == b and a["factor"] == pytest.approx(x.mean() / y.mean(), rel=1e-12)
    assert a["ci95"][0] < a["factor"] < a["ci95"][1]


def test_margin_floor():
    def cand(ms, dm, stable=True):
        return judge.Candidate("c", {}, {}, {"horizontal": [{"ms": 1.2, "dm_s": 0.3, "stable": True, "plant": "h a"},
                                                            {"ms": ms, "dm_s": dm, "stable": stable, "plant": "h b"}]})
    assert cand(2.4, 0.06).meets(2.5, 0.05)
    assert not cand(2.6, 0.06).meets(2.5, 0.05) and cand(2.6, 0.06).worst() == (2.6, 0.06, "h b")
    assert not cand(2.0, 0.04).meets(2.5, 0.05)
    assert not cand(2.0, 0.06, stable=False).meets(2.5, 0.05)


def test_candidate_flights_share_the_noise_draws(tmp_path):
    """Every candidate flies every condition of the scenario, differing only in
    gains.*: the scenario's own noise groups (common random numbers), the
    candidate's gains set, the selection's own seed, no traces."""
    scn = scenario.load(scenario.SCENARIO_DIR / "paper_table.toml", ["output.trace_rollouts=[0]"])
    keys = tune.LOOP_KEYS
    start = judge.Candidate("start", tune.start_loops(scn.spec), {}, {})
    other = judge.Candidate("ms2", {"horizontal": {"kp_pos": 0.5, "kp_vel": 1.1, "ki_vel": 0.2}},
                            {"altitude_kf": {"accel_psd": 0.3}}, {})
    fl = judge.flights(scn, [start, other], 5, judge.SELECT_SEED, keys)
    conds = fl.conditions
    assert len(conds) == 2 * len(scn.conditions) and fl.spec.rollouts == 5
    assert fl.spec.seed == scn.spec.seed + judge.SELECT_SEED and fl.spec.output.trace_rollouts == []
    groups = params.noise_groups([c.values for c in conds])
    own = params.noise_groups([c.values for c in scn.conditions])    # paper_table: flow_only shares indoor's world
    assert groups == [g for g in own for _ in range(2)]
    for i in range(0, len(conds), 2):
        assert groups[i] == groups[i + 1]
        a, b = conds[i].spec.gains, conds[i + 1].spec.gains
        assert (a.label, b.label) == ("start", "ms2")
        assert b.horizontal_loop.kp_pos == 0.5 and b.altitude_kf.accel_psd == 0.3
        assert a.horizontal_loop.kp_pos == scn.spec.gains.horizontal_loop.kp_pos
        assert a.altitude_kf == scn.spec.gains.altitude_kf


def test_a_metric_that_is_not_a_row_column_is_one_line():
    with pytest.raises(TuneError, match=r"tune.select.metric: 'nope' is not .*columns: .*avg_pos_err_m"):
        judge.check_metric("nope")
    judge.check_metric("max_pos_err_m")


# The identified plants of a `harness tune scenarios/paper_table.toml` run (its tune.json, rounded):
# altitude thrust -> height rate, horizontal command -> velocity, delays with the hold's half sample.
PAPER_PLANTS = {
    "altitude": [("altitude indoor", (0.97326,), (1.0, 0.024480), 0.09),
                 ("altitude outdoor_calm", (0.97570,), (1.0, 0.031315), 0.09)],
    "horizontal": [("horizontal indoor", (11.2896,), (1.0, 12.3971, 1.47166), 0.27),
                   ("horizontal outdoor_calm", (8.31921,), (1.0, 9.43465, 2.86010), 0.33)],
}


def test_the_family_designs_both_objectives_at_each_bound():
    """tune.select.objectives = [ki, load_h2]: each bound gives the ki design and, from it, the
    gust-band load design; both meet their bound on every plant, and at each bound the load
    design's position variance under that load is no larger than the ki design's (it starts
    there and its iterates are monotone), its names h2ms<bound>."""
    from tuning import pid
    from tuning.lti import Plant
    scn = scenario.load(scenario.SCENARIO_DIR / "paper_table.toml",
                        ['tune.select.objectives=["ki", "load_h2"]', "tune.select.ms_grid=[1.6, 2.5]"])
    sc = scn.spec
    plants = {k: [Plant(*p) for p in v] for k, v in PAPER_PLANTS.items()}
    cands, skipped = tune.design_family(plants, sc, tune.start_loops(sc), {})
    names = [c.name for c in cands]
    assert not skipped and names[0] == "start" and {"ms1.6", "ms2.5"} <= set(names), (names, skipped)
    fc = 2 * np.pi * sc.tune.select.load_corner_hz
    psd = lambda w: 1.0 / (1.0 + (w / fc) ** 2)

    def variance(loop, g):
        ps = plants[loop]
        w = pid.default_grid(ps, n=400)
        W = pid.load_h2_weights(ps, w, psd)
        num, den = pid.cascade_tf(g["kp_pos"], g["kp_vel"], g["ki_vel"])
        C = np.polyval(num, 1j * w) / np.polyval(den, 1j * w)
        return float(np.sum(W / np.abs(1 + C[None] * np.stack([p.freq(w) for p in ps])) ** 2))

    by = {c.name: c for c in cands}
    h2 = [n for n in names if n.startswith("h2ms")]
    assert h2, names         # at least one load design differs from every ki design
    for n in h2:
        ms = by[n].ms_bound
        assert n == f"h2ms{ms:g}"
        for loop in ("altitude", "horizontal"):
            assert all(m["stable"] and m["ms"] <= ms * 1.005 for m in by[n].margins[loop]), (n, loop)
            assert variance(loop, by[n].loops[loop]) <= variance(loop, by[f"ms{ms:g}"].loops[loop]) * (1 + 1e-6), (n, loop)
