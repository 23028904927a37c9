"""The seed's flow pipeline closing the horizontal loop (short CPU flights;
the 64 x 30 s done-when figures are in docs/findings.md, from `harness run`)."""
import math

import numpy as np
import pytest

from harness import scenario
from harness.experiment import runner
from reports import summary

GAINS = str(scenario.SCENARIO_DIR / "gains" / "default.toml")

BODY = f'''include = ["{GAINS}"]
name = "flow_loop_test"
seed = 5
rollouts = 2
[sim]
duration_s = 10.0
[camera]
rate_hz = 100          # below the 250 Hz default: the flights' cost, not the rate, is what is chosen here
[flight]
takeoff_at_s = 0.5
climb_rate_mps = 0.8
hold_start_s = 5.0
[estimator]
variant = "paper_corrected"
[[design.cases]]
name = "gravel"
set = {{ "floor.texture" = "gravel" }}
[[design.cases]]
name = "white"
# no failsafe: the drift of a vehicle that flies on without flow (the failsafe: the cases below)
set = {{ "floor.texture" = "white", "flight.failsafe.mode" = "none" }}
[[design.cases]]
name = "gravel_paper"
set = {{ "floor.texture" = "gravel", "estimator.variant" = "paper" }}
[[design.cases]]
name = "white_from_gate"
# the failsafe counting a position never had from the flow gate's entry (test_failsafe_counts_from_the_gate)
set = {{ "floor.texture" = "white", "flight.failsafe.count_from" = "gate" }}
''' + "".join(f'''
[[design.cases]]
name = "{mode}"
set = {{ "estimator.variant" = "paper", "floor.texture" = "gravel", "gains.flow.gate_h_max_m" = 0.6, "wind.mean_speed_mps" = 3.0, "wind.turbulence" = "none", "flight.failsafe.mode" = "{mode}" }}
''' for mode in ("none", "level", "land"))
# The last three cases: the loss-of-position failsafe (test_loss_of_position_failsafe), in the same
# batch (one compile): paper; the flow gated off above 0.6 m, so had from 0.5 m and lost at 0.6 m on
# the climb to 1 m; 3 m/s of steady wind.
FAILSAFE_MODES = ("none", "level", "land")


# Both fixtures fly batches of this size (the flights' 14 rollouts; the variants' 33 in three,
# the last padded): one compiled program for the file instead of one per fixture.
BATCH = 14


def fly(path, body):
    """Run a scenario text; (summary per case, rows per case, the RunResult)."""
    path.write_text(body)
    scn = scenario.load(path)
    res = runner.run(scn, batch_rollouts=BATCH)
    per = {c["values"]["case"]: c for c in summary.by_condition(res.rows, res.conditions)}
    rows = {name: [r for r in res.rows if res.conditions[r["condition"]]["case"] == name] for name in per}
    return per, rows, res


@pytest.fixture(scope="module")
def flights(tmp_path_factory):
    return fly(tmp_path_factory.mktemp("flow") / "t.toml", BODY)


def test_flow_closes_the_loop_over_texture(flights):
    per, rows, _ = flights
    s = per["gravel"]
    assert s["n_failed"] == 0
    assert s["avg_pos_err_m"] < 0.15 and s["max_pos_err_m"] < 0.4
    assert s["vel_est_rmse_mps"] < 0.05
    for r in rows["gravel"]:
        # the gate: camera on from 0.5 m in the climb, so most but not all frames
        assert 0.7 < r["camera_on_frac"] < 1.0
        assert r["flow_quality_mean"] > 0.8
        # the flow ceiling's histogram (metrics.flow_track_add): every frame inside the gate is
        # binned by its true image motion, slow in still air, and the flow reports nearly all of
        # them (a sign or scale error in the truth, or the frames' order, would lose them)
        n, ok = np.asarray(r["flow_track_n"]), np.asarray(r["flow_track_ok"])
        assert np.all(ok <= np.asarray(r["flow_track_used"])) and np.all(np.asarray(r["flow_track_used"]) <= n)
        assert n.sum() == pytest.approx(r["camera_on_frac"] * 10.0 / r["frame_dt_s"], abs=2)   # frames in 10 s
        assert n[int(2.0 / r["flow_track_bin_px"]):].sum() == 0
        assert ok.sum() / n.sum() > 0.97, (ok.sum(), n.sum())


def test_loss_of_position_failsafe(flights):
    """Paper in 3 m/s of wind with its flow gated off above 0.6 m: it has the flow from 0.5 m on
    the climb and loses it at 0.6 m (about 1.6 s), and 1 s later, in the climb, the failsafe
    triggers.  ``none`` dead-reckons a zero velocity and is blown downwind, no failsafe;
    ``level`` holds its height level and drifts, an outcome of its own (failsafe_level, never
    a flyaway); ``land`` descends at 0.7 m/s and touches down upright (failsafe_land, landed, no
    crash), short of where ``level`` drifts.  Two rollouts per mode, 10 s (BODY's last cases)."""
    per, rows, _ = flights
    by_rollout = lambda mode: sorted(rows[mode], key=lambda r: r["rollout"])
    pairs = list(zip(*(by_rollout(m) for m in FAILSAFE_MODES)))
    assert len(pairs) == 2
    for none, level, land in pairs:
        assert math.isnan(none["t_failsafe_s"]) and not none["failure_cause"].startswith("failsafe")
        assert none["final_pos_err_m"] > 2.0
        for mode, r in (("level", level), ("land", land)):
            assert r["failed"] and r["failure_cause"] == f"failsafe_{mode}" and r["outcome"] == "failsafe", r
            assert 2.0 < r["t_failsafe_s"] < 4.0 and r["t_fail_s"] == r["t_failsafe_s"]     # in the climb
            assert r["failsafe_landed"] == (mode == "land")
        assert level["t_failsafe_s"] == land["t_failsafe_s"]           # the same flight until then
        assert level["final_pos_err_m"] > 2.0 and land["final_pos_err_m"] < level["final_pos_err_m"]
    assert per["land"]["outcomes"] == {"held": 0, "failsafe": 2, "crash": 0, "flyaway": 0}
    assert per["land"]["failure_causes"] == {"failsafe_land": 2}


def test_blank_floor_degrades_without_nan_and_reports_it(flights):
    per, rows, _ = flights
    for r in rows["white"]:
        assert r["flow_quality_mean"] < 0.05           # nothing to track
        metrics = [r[k] for k in ("avg_pos_err_m", "max_pos_err_m", "alt_std_m", "vel_est_rmse_mps")]
        if r["failed"]:
            assert r["failure_cause"] in ("flyaway", "hit_floor", "tilt_over_60deg")
        else:
            assert all(math.isfinite(m) for m in metrics)
        assert math.isfinite(r["final_pos_err_m"]) and math.isfinite(r["final_offset_rate_mps"])
    # Without flow the velocity is taken as zero and the vehicle drifts on
    # its attitude-estimate error; the drift is reported (and a 10 m excursion
    # is flagged as a flyaway, not averaged in).
    drift_white = np.mean([r["final_offset_rate_mps"] for r in rows["white"]])
    drift_gravel = np.mean([r["final_offset_rate_mps"] for r in rows["gravel"]])
    assert drift_white > 5 * drift_gravel


VARIANTS_BODY = BODY.split("[[design.cases]]")[0].replace('variant = "paper_corrected"', 'variant = "paper"') + '''
[[design.cases]]
name = "paper"
[[design.cases]]
name = "ekf"
set = { "estimator.variant" = "ekf" }
[[design.cases]]
name = "flow_only"
set = { "estimator.variant" = "flow_only" }
[[design.cases]]
name = "ekf_blind"
set = { "estimator.variant" = "ekf", "camera.blackout" = true, "sonar.outage_start_s" = 6.0, "sonar.outage_duration_s" = 3.0 }
[[design.cases]]
name = "paper_outage"
set = { "estimator.variant" = "paper", "sonar.outage_start_s" = 6.0, "sonar.outage_duration_s" = 3.0 }
[[design.cases]]
name = "ekf_outage"
set = { "estimator.variant" = "ekf", "sonar.outage_start_s" = 6.0, "sonar.outage_duration_s" = 3.0 }
''' + "".join(f'[[design.cases]]\nname = "{v}"\nset = {{ "estimator.variant" = "{v}" }}\n'
                for v in ("paper_gyro", "paper_no_flow_kf", "flow_only_sonar_scale", "flow_only_sonar_hold",
                          "flow_only_no_divergence")) + '''
[[design.cases]]
name = "paper_white"
set = { "floor.texture" = "white" }
'''
# paper_white (the flights' white floor, so this run's texture bank is theirs) makes 12 cases x 3
# rollouts: three batches of BATCH at the flights' shape, so the file compiles one program.


@pytest.fixture(scope="module")
def variants(tmp_path_factory):
    return fly(tmp_path_factory.mktemp("variants") / "v.toml", VARIANTS_BODY.replace("rollouts = 2", "rollouts = 3"))


def test_variants_fly_in_one_run_without_nan(variants):
    per, rows, _ = variants
    for name, rs in rows.items():
        assert {r["estimator"] for r in rs} == {name.replace("_blind", "").replace("_outage", "").replace("_white", "")}
        for r in rs:
            assert r["failed"] or all(math.isfinite(r[k]) for k in ("avg_pos_err_m", "alt_std_m", "vel_est_rmse_mps"))
            assert 0.0 <= r["flow_quality_mean"] <= 1.0 and 0.0 <= r["camera_on_frac"] <= 1.0
    for name in ("paper", "ekf", "flow_only", "ekf_outage", "paper_gyro", "paper_no_flow_kf",
                 "flow_only_sonar_scale", "flow_only_sonar_hold", "flow_only_no_divergence"):
        assert per[name]["n_failed"] == 0, (name, per[name]["failure_causes"])
    assert all(r["flow_quality_mean"] < 0.05 for r in rows["paper_white"])      # nothing to track


def _paired(rows, a, b, key):
    """Per-rollout values of `key` for cases a and b, paired by rollout (the
    cases share their noise group, so rollout r is the same flight)."""
    ra, rb = sorted(rows[a], key=lambda r: r["rollout"]), sorted(rows[b], key=lambda r: r["rollout"])
    assert [r["noise_group"] for r in ra] == [r["noise_group"] for r in rb]
    return np.array([r[key] for r in ra]), np.array([r[key] for r in rb])


def test_blacked_out_camera_and_silent_sonar_degrade_without_nan(variants):
    """Lens covered for the whole flight and no echo for 3 s of the hold:
    quality is zero, the EKF fuses no flow; the rollouts are flagged with a
    cause, never NaN.  With no flow the EKF's velocity is dead-reckoned on the
    accelerometer (before issue 17, 2 of 3 flew 10 m away); now the hold's
    first second unaided triggers the default failsafe, which lands them
    (measured: all 3 at 6.0 s, landed 2.8 to 8.6 m from the setpoint)."""
    per, rows, _ = variants
    for r in rows["ekf_blind"]:
        assert r["flow_quality_mean"] == 0.0
        assert math.isfinite(r["final_pos_err_m"])
        assert r["failed"] and r["failure_cause"] in ("failsafe_land", "flyaway", "hit_floor", "tilt_over_60deg")
        if r["failure_cause"] == "failsafe_land":
            assert r["t_failsafe_s"] == pytest.approx(5.0 + 1.0, abs=0.01) and r["failsafe_landed"]
        elif r["failure_cause"] == "flyaway":
            assert r["final_pos_err_m"] >= 10.0
    assert sum(r["failure_cause"] == "failsafe_land" for r in rows["ekf_blind"]) >= 2


def test_sonar_outage_the_ekf_holds_and_the_seed_filter_does_not(variants):
    """A 3 s sonar outage in the hold (6 to 9 s), camera working.  The EKF
    propagates height on the accelerometer and keeps flying on every rollout.
    The seed's constant-velocity filter predicts at its last velocity, the
    altitude loop's velocity integrator winds up against an estimate that
    does not move, and the vehicle leaves its height (docs/findings.md).
    Paired on the same flights.  Measured after issue 17 (sonar rounded):
    EKF alt std 0.060, 0.061, 0.054 m (no outage: 0.0040 to 0.0041 m; with
    the camera on, flow updates move the unranged height through its 1/h
    scale), bound 0.09 m; the seed filter: 2 of 3 hit the floor, 2.2 and
    2.6 s into the outage, the third sinks and climbs back with alt std
    0.133 m, 2.2 times the EKF's on its flight (bound 1.5; before issue 17
    all 3 hit the floor)."""
    per, rows, _ = variants
    ekf = sorted(rows["ekf_outage"], key=lambda r: r["rollout"])
    paper = sorted(rows["paper_outage"], key=lambda r: r["rollout"])
    for e, p in zip(ekf, paper):
        assert e["sonar_valid_frac"] < 0.8 and p["sonar_valid_frac"] < 0.8    # the 3 s outage happened
        assert not e["failed"] and e["alt_std_m"] < 0.09
        assert (p["failed"] and p["failure_cause"] == "hit_floor") or p["alt_std_m"] > 1.5 * e["alt_std_m"]
    assert sum(p["failure_cause"] == "hit_floor" for p in paper) >= 2


def test_ekf_estimates_velocity_better_than_the_seed_chain(variants):
    """Paired by rollout (the same flights): the EKF's velocity error is well
    under the seed chain's on every rollout.  Measured ratios 0.36, 0.13, 0.45
    (docs/findings.md, 64 x 30 s on an H100: 0.0129 / 0.0232 = 0.56); bound 0.7."""
    per, rows, _ = variants
    assert per["ekf"]["n_failed"] == 0 and per["paper"]["n_failed"] == 0
    ekf, paper = _paired(rows, "ekf", "paper", "vel_est_rmse_mps")
    print("vel est rmse ekf / paper per rollout:", np.round(ekf / paper, 3))
    assert np.all(ekf < 0.7 * paper)


def test_flow_only_holds_height_on_the_barometer_worse_than_on_sonar(variants):
    """The seed's baseline row: without the sonar, the height (barometer,
    MS5611 noise and an assumed drift) wanders by ~0.1 m instead of ~mm."""
    per, rows, _ = variants
    fo, pa = _paired(rows, "flow_only", "paper", "alt_std_m")
    assert np.all(fo > 10 * pa)          # measured 0.077 to 0.137 m against 0.0042 to 0.0044 m
    fo, pa = _paired(rows, "flow_only", "paper", "alt_est_rmse_m")
    assert np.all(fo > 10 * pa)          # measured 0.20 to 0.41 m against 0.0022 to 0.0029 m


def test_gyro_compensation_steadies_the_attitude_and_the_velocity(variants):
    """paper_gyro (integrated gyro x focal length, as PX4) against the seed's
    crossed formula on the same flights: roll/pitch std and velocity error
    both fall.  Measured ratios per rollout: roll/pitch std 0.19, 0.17, 0.22;
    velocity error 0.32, 0.12, 0.40 (docs/findings.md, RotorS bias, 64 x 30 s:
    0.14 / 1.60 deg).  Bounds 0.5 and 0.7."""
    per, rows, _ = variants
    g, p = _paired(rows, "paper_gyro", "paper", "rollpitch_std_deg")
    assert np.all(g < 0.5 * p)
    g, p = _paired(rows, "paper_gyro", "paper", "vel_est_rmse_mps")
    assert np.all(g < 0.7 * p)


def test_without_the_flow_kalman_filter_the_attitude_is_steadier(variants):
    """paper_no_flow_kf: the flow Kalman filter's lag works against the
    instantaneous rotation compensation, so removing it lowers roll/pitch
    std on every flight (docs/findings.md).  Measured ratios 0.89, 0.91,
    0.91 on these flights; bound 0.97 (the filter is really switched off:
    the ratio would be 1 otherwise)."""
    per, rows, _ = variants
    a, b = _paired(rows, "paper_no_flow_kf", "paper", "rollpitch_std_deg")
    assert np.all(a < 0.97 * b)


def test_flow_only_variants_take_the_height_each_names(variants):
    """Each flow_only ablation swaps one height: the hold on sonar gives the
    paper's mm-level altitude std on the same flights; the hold on the
    barometer (flow_only, _sonar_scale, _no_divergence) gives flow_only's
    0.1 m.  Measured: sonar hold alt std equal to paper's within 3%
    (0.0044 / 0.0042 / 0.0044 m), baro holds within 0.1% of flow_only's.
    The two ablations that keep the baro hold still fly different horizontal
    estimates from flow_only (measured velocity-error differences 0.0017 to
    0.0077 m/s per rollout)."""
    per, rows, _ = variants
    sh, pa = _paired(rows, "flow_only_sonar_hold", "paper", "alt_std_m")
    np.testing.assert_allclose(sh, pa, rtol=0.1)
    fo = _paired(rows, "flow_only", "paper", "alt_std_m")[0]
    assert np.all(sh < 0.1 * fo)
    for name in ("flow_only_sonar_scale", "flow_only_no_divergence"):
        a, b = _paired(rows, name, "flow_only", "alt_std_m")
        np.testing.assert_allclose(a, b, rtol=0.02)
        a, b = _paired(rows, name, "flow_only", "vel_est_rmse_mps")
        assert np.all(np.abs(a - b) > 0.0008), name


def _factor(rows_a, rows_ref, metric="avg_pos_err_m"):
    """The paired ratio of means, from the rows (failed rollouts excluded)."""
    ok = lambda rs: [r[metric] for r in rs if not r["failed"]]
    return float(np.mean(ok(rows_a)) / np.mean(ok(rows_ref)))


def test_variant_factors_are_the_ratio_of_the_paired_means(variants):
    """stats.variant_factors against the ratio recomputed from the rows: the
    factor of each variant to paper on the same flights, paired, with a
    bootstrap interval around it; none where the reference rollouts all
    failed (the outage cases' own noise group)."""
    from reports import stats
    per, rows, res = variants
    fs = stats.variant_factors(res.rows, res.conditions)
    by = {(f["variant"], bool(f["condition"])): f for f in fs}
    for name in ("ekf", "flow_only", "paper_gyro", "paper_no_flow_kf", "flow_only_sonar_hold"):
        f = by[(name, False)]
        assert f["reference"] == "paper" and f["paired"] and f["n"] == [3, 3]
        assert f["factor"] == pytest.approx(_factor(rows[name], rows["paper"]), rel=1e-12)
        lo, hi = f["ci95"]
        assert lo <= f["factor"] <= hi and hi > lo
    # the outage cases' own noise group: the failures are counted, and the factor is over the
    # pairs whose reference rollout held (none where every one failed)
    f = by[("ekf", True)]
    ref_failed = sum(r["failed"] for r in rows["paper_outage"])
    assert f["failed"] == [sum(r["failed"] for r in rows["ekf_outage"]), ref_failed]
    assert (f["factor"] is None) == (ref_failed == 3)


def test_run_reports_the_factor_between_variants(tmp_path, flights, root):
    """`harness run --json` (the command line's entry point, tests/scenario_cli.cli) on
    the flights scenario prints paper_corrected's factor to paper on gravel, equal to
    the one recomputed from the fixture's rows of the same flights (so the command
    flew them again bit for bit)."""
    import json
    from tests.scenario_cli import cli
    per, rows, _ = flights
    p = tmp_path / "t.toml"
    p.write_text(BODY)
    r = cli("run", str(p), "--json", cwd=root)
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(r.stdout)
    fs = [f for f in out["variant_factors"] if f["variant"] == "paper_corrected"]
    assert len(fs) == 1
    f = fs[0]
    assert f["reference"] == "paper" and f["n"] == [2, 2] and f["paired"]
    assert f["factor"] == _factor(rows["gravel"], rows["gravel_paper"])
    assert f["ci95"][0] <= f["factor"] <= f["ci95"][1]


def test_failsafe_counts_from_the_gate(flights):
    """A white floor gives no flow frame ever.  By default (count_from = "hold") a position never
    had counts as lost from the hold's start, so the failsafe triggers at 5.0 + 1.0 s (the ekf_blind
    case of test_blacked_out_camera_and_silent_sonar_degrade_without_nan); with count_from = "gate" it
    counts from the climb's entry into the flow's altitude gate (0.5 m, about 0.6 s after the
    take-off at 0.5 s at 0.8 m/s), so the failsafe triggers 1 s after that, in the climb, and lands.
    Without a failsafe (the white case) the vehicle flies on and drifts."""
    per, rows, _ = flights
    for r in rows["white_from_gate"]:
        assert r["failure_cause"] == "failsafe_land" and r["failsafe_landed"], r
        assert 1.6 < r["t_failsafe_s"] < 2.6, r["t_failsafe_s"]
    for r in rows["white"]:
        assert math.isnan(r["t_failsafe_s"])
