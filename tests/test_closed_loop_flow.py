"""The seed's flow pipeline closing the horizontal loop (short CPU flights;
the 64 x 30 s done-when figures are in the README, from `harness run`)."""
import math

import numpy as np
import pytest

from harness import config, runner
from reports import summary

GAINS = str(config.SCENARIO_DIR / "gains" / "default.toml")

BODY = f'''include = ["{GAINS}"]
name = "flow_loop_test"
seed = 5
rollouts = 2
[sim]
duration_s = 10.0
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
set = {{ "floor.texture" = "white" }}
'''


def fly(path, body):
    """Run a scenario text; (summary per case, rows per case)."""
    path.write_text(body)
    sc, raw = config.load(path)
    res = runner.run(sc, raw, str(path))
    per = {c["values"]["case"]: c for c in summary.by_condition(res.rows, res.conditions)}
    rows = {name: [r for r in res.rows if res.conditions[r["condition"]]["case"] == name] for name in per}
    return per, rows


@pytest.fixture(scope="module")
def flights(tmp_path_factory):
    return fly(tmp_path_factory.mktemp("flow") / "t.toml", BODY)


def test_flow_closes_the_loop_over_texture(flights):
    per, rows = flights
    s = per["gravel"]
    assert s["n_failed"] == 0
    assert s["avg_pos_err_m"] < 0.15 and s["max_pos_err_m"] < 0.4
    assert s["vel_est_rmse_mps"] < 0.05
    for r in rows["gravel"]:
        # the gate: camera on from 0.5 m in the climb, so most but not all frames
        assert 0.7 < r["camera_on_frac"] < 1.0
        assert r["flow_quality_mean"] > 0.8


def test_blank_floor_degrades_without_nan_and_reports_it(flights):
    per, rows = flights
    for r in rows["white"]:
        assert r["flow_quality_mean"] < 0.05           # nothing to track
        metrics = [r[k] for k in ("avg_pos_err_m", "max_pos_err_m", "alt_std_m", "vel_est_rmse_mps")]
        if r["failed"]:
            assert r["failure_cause"] in ("flyaway", "hit_floor", "tilt_over_60deg")
        else:
            assert all(math.isfinite(m) for m in metrics)
        assert math.isfinite(r["final_pos_err_m"]) and math.isfinite(r["drift_mps"])
    # Without flow the velocity is taken as zero and the vehicle drifts on
    # its attitude-estimate error; the drift is reported (and a 10 m excursion
    # is flagged as a flyaway, not averaged in).
    drift_white = np.mean([r["drift_mps"] for r in rows["white"]])
    drift_gravel = np.mean([r["drift_mps"] for r in rows["gravel"]])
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
name = "paper_blind"
set = { "estimator.variant" = "paper", "camera.blackout" = true, "sonar.outage_start_s" = 6.0, "sonar.outage_duration_s" = 3.0 }
[[design.cases]]
name = "ekf_blind"
set = { "estimator.variant" = "ekf", "camera.blackout" = true, "sonar.outage_start_s" = 6.0, "sonar.outage_duration_s" = 3.0 }
'''


@pytest.fixture(scope="module")
def variants(tmp_path_factory):
    return fly(tmp_path_factory.mktemp("variants") / "v.toml", VARIANTS_BODY.replace("rollouts = 2", "rollouts = 3"))


def test_variants_fly_in_one_run_without_nan(variants):
    per, rows = variants
    for name, rs in rows.items():
        assert {r["estimator"] for r in rs} == {name.replace("_blind", "")}
        for r in rs:
            assert r["failed"] or all(math.isfinite(r[k]) for k in ("avg_pos_err_m", "alt_std_m", "vel_est_rmse_mps"))
            assert 0.0 <= r["flow_quality_mean"] <= 1.0 and 0.0 <= r["camera_on_frac"] <= 1.0


def test_blacked_out_camera_and_silent_sonar_degrade_without_nan(variants):
    """Lens covered for the whole flight and no echo for 3 s of the hold:
    quality is zero, the flow chains take no velocity; the rollouts either fly
    on (finite metrics) or are flagged with a cause, never NaN.  Through the
    outage the EKF propagates height on the accelerometer and holds it.  The
    seed's constant-velocity sonar filter cannot: its velocity estimate stays
    at its last value, the altitude loop's velocity integrator winds up, and
    the vehicle leaves its height (measured: up to 1.5 m in 3 s, README
    "Findings"); the metrics report that as alt_std_m, and the filter
    re-locks on the first echoes after the outage."""
    per, rows = variants
    held = 0
    for name in ("paper_blind", "ekf_blind"):
        for r in rows[name]:
            assert r["flow_quality_mean"] == 0.0
            assert math.isfinite(r["final_pos_err_m"]) and math.isfinite(r["drift_mps"])
            if r["failed"]:
                assert r["failure_cause"] in ("flyaway", "hit_floor", "tilt_over_60deg")
                continue
            assert r["sonar_valid_frac"] < 0.8             # the 3 s outage happened
            assert all(math.isfinite(r[k]) for k in ("avg_pos_err_m", "alt_std_m", "alt_est_rmse_m"))
            if name == "ekf_blind":
                assert r["alt_std_m"] < 0.02
                held += 1
    assert held >= 1


def test_ekf_estimates_velocity_better_than_the_seed_chain(variants):
    per, _ = variants
    assert per["ekf"]["n_failed"] == 0 and per["paper"]["n_failed"] == 0
    assert per["ekf"]["vel_est_rmse_mps"] < per["paper"]["vel_est_rmse_mps"]


def test_flow_only_holds_height_on_the_barometer_worse_than_on_sonar(variants):
    """The seed's baseline row: without the sonar, the height (barometer,
    MS5611 noise and an assumed drift) wanders by ~0.1 m instead of ~mm."""
    per, rows = variants
    ok = [r for r in rows["flow_only"] if not r["failed"]]
    assert ok, "every flow_only rollout failed"
    assert np.mean([r["alt_std_m"] for r in ok]) > 10 * per["paper"]["alt_std_m"]
    assert np.mean([r["alt_est_rmse_m"] for r in ok]) > 10 * per["paper"]["alt_est_rmse_m"]


def test_run_reports_the_factor_between_variants(tmp_path, root):
    """`harness run` on a design over variants prints each variant's factor to
    `paper` (here on 3 short rollouts: the plumbing, not the figure)."""
    import json
    import subprocess
    import sys
    p = tmp_path / "v.toml"
    p.write_text(VARIANTS_BODY.replace("rollouts = 2", "rollouts = 3"))
    r = subprocess.run([sys.executable, "-m", "harness", "run", str(p), "--json"], capture_output=True, text=True,
                       cwd=root, timeout=900)
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(r.stdout)
    names = {f["variant"]: f for f in out["variant_factors"]}
    assert set(names) == {"ekf", "flow_only"}
    for f in names.values():
        assert f["reference"] == "paper" and f["n"] == [3, 3]
        assert f["factor"] is None or (f["factor"] > 0 and (f["ci95"] is None or f["ci95"][0] <= f["factor"] <= f["ci95"][1]))
