"""Closed-loop flights: the foundation's done-when, sonar faults ridden out or
rejected in the loop, drag against a force balance, failures flagged."""
import json
import math
import subprocess
import sys

import numpy as np
import pytest

from harness import scenario
from harness.experiment import runner
from harness.world import sensors
from reports import summary

GAINS = str(scenario.SCENARIO_DIR / "gains" / "default.toml")


def write_scenario(tmp_path, body, name="t.toml"):
    p = tmp_path / name
    p.write_text(f'include = ["{GAINS}"]\n' + body)
    return p


BASE = """
name = "closed_loop_test"
seed = 3
rollouts = 8
[sim]
duration_s = 16.0
[flight]
takeoff_at_s = 0.5
climb_rate_mps = 0.8
hold_start_s = 8.0
[sonar]
spike_prob = 0.0
dropout_prob = 0.0
"""

CASES = """
[[design.cases]]
name = "baseline"
[[design.cases]]
name = "spikes"
set = { "sonar.spike_prob" = 0.1 }
[[design.cases]]
name = "spikes_no_gate"
set = { "sonar.spike_prob" = 0.1, "gains.altitude_kf.gate_sigma" = 1000.0 }
[[design.cases]]
name = "dropouts"
set = { "sonar.dropout_prob" = 0.5 }
[[design.cases]]
name = "cold"
set = { "sonar.temperature_c" = 0.0 }
[[design.cases]]
name = "absorbent"
set = { "world.floor_absorption" = 0.6 }
[[design.cases]]
name = "wind3"
set = { "wind.mean_speed_mps" = 3.0, "wind.turbulence" = "none" }
[[design.cases]]
name = "accel_input"
set = { "gains.altitude_kf.accel_input" = true }
[[design.cases]]
name = "imu_noise_x10"
set = { "imu.noise_scale" = 10.0 }
[[design.cases]]
name = "baseline_gain_restated"
set = { "gains.horizontal_loop.kp_pos" = 0.95 }
[[design.cases]]
name = "wind3_body_drag_only"
set = { "wind.mean_speed_mps" = 3.0, "wind.turbulence" = "none", "vehicle.rotor_drag_coeff" = 0.0 }
"""


# The failure cases (test_failures_are_flagged_and_not_averaged): a push at 9 s that no loop can
# ride out.  They fly in the `cases` batch, so the base carries a zero pulse (one pulse in every
# condition, the one compiled shape; a zero force moves nothing).
ZERO_PULSE = """
[[disturbance.pulses]]
start_s = 9.0
duration_s = 0.002
force_n = [0.0, 0.0, 0.0]
"""
FAILURES = """
[[design.cases]]
name = "none"
[[design.cases]]
name = "flip"
set = { "disturbance.pulses" = [{ start_s = 9.0, duration_s = 0.4, torque_nm = [3.0, 0.0, 0.0] }] }
[[design.cases]]
name = "slam"
set = { "disturbance.pulses" = [{ start_s = 9.0, duration_s = 1.0, force_n = [0.0, 0.0, -60.0] }] }
[[design.cases]]
name = "blowup"
set = { "disturbance.pulses" = [{ start_s = 9.0, duration_s = 0.01, force_n = [3e38, 0.0, 0.0] }] }
"""
FAILURE_CASES = ("none", "flip", "slam", "blowup")


@pytest.fixture(scope="module")
def flown(tmp_path_factory):
    """The CASES and the FAILURES, 8 rollouts each, in one batch (one compile)."""
    p = write_scenario(tmp_path_factory.mktemp("cl"), BASE + ZERO_PULSE + CASES + FAILURES)
    scn = scenario.load(p)
    sc, raw = scn.spec, scn.tree
    return sc, raw, p, runner.run(scn)


@pytest.fixture(scope="module")
def cases(flown):
    """(scenario, raw, path, the run, {case: (rows, summary)}) of the CASES (not the failure cases)."""
    sc, raw, p, res = flown
    by_name = {}
    for ci, values in enumerate(res.conditions):
        if values["case"] in FAILURE_CASES:
            continue
        rows = [r for r in res.rows if r["condition"] == ci]
        by_name[values["case"]] = (rows, summary.summarize(rows))
    assert len(by_name) == CASES.count("[[design.cases]]")
    return sc, raw, p, res, by_name


# `harness run scenarios/hover.toml` measured on the 2-core CI machine
# (2026-12-16, runner.run in-process, the same flights; the altitude rows again
# on 2026-12-18 after the sonar's echo time is rounded, not truncated: the
# 1.5 mm the truncation read short had held the CG 1.5 mm high): each summary figure
# and its standard error over the 64 rollouts (half the summary's 95%
# interval / 2.0; for the averages also sd / sqrt(64) of the per-rollout
# values: avg pos err sd 0.0068 m, alt mean sd 0.00012 m).  The test asks
# for each figure within 4 standard errors of the measured one (a Monte Carlo
# margin: another noise draw of the same model passes; a broken loop, metric
# or sensor model moves a figure by far more).
HOVER = {
    "avg_pos_err_m": (0.01585, 0.00083),
    "alt_std_m": (0.001344, 0.0000128),        # pooled within-flight std
    "rollpitch_std_deg": (0.0931, 0.0011),     # pooled
    "alt_mean_m": (0.999552, 0.0000142),
    "vel_est_rmse_mps": (0.02826, 0.0000357),  # the oracle sensor's 0.02 m/s per axis, held between samples
    "alt_est_rmse_m": (0.002225, 0.0000105),
}
# The worst rollout's maximum (0.0451 m measured) is an extreme of 64: per
# rollout the maximum is 0.0284 m mean, 0.0085 m sd.  Bound: above the mean
# rollout's maximum, below the mean + 4 sd.
MAX_POS_ERR = (0.0284, 0.0085)


def test_hover_scenario_meets_done_when(root):
    """`harness run scenarios/hover.toml` (the console script): 64 rollouts x
    30 s, oracle horizontal velocity, sonar altitude hold, still air, flat
    floor.  Against the seed's indoor row (avg < 0.1 m, max < 0.3 m, alt std
    < 0.03 m, roll/pitch std < 1 deg) the hold is far inside; the bounds here
    are the measured figures with their Monte Carlo margin."""
    from pathlib import Path
    exe = Path(sys.executable).with_name("harness")
    r = subprocess.run([str(exe), "run", "scenarios/hover.toml", "--json"],
                       capture_output=True, text=True, cwd=root, timeout=900)
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(r.stdout)
    assert out["n_rollouts"] == 64 and out["n_failed"] == 0
    for k, (value, se) in HOVER.items():
        assert abs(out[k] - value) < 4 * se, (k, out[k], value, se)
    mean, sd = MAX_POS_ERR
    assert mean < out["max_pos_err_m"] < mean + 4 * sd
    assert abs(out["max_pos_err_m_mean"] - mean) < 4 * sd / math.sqrt(64)


def test_no_failures_and_baseline_holds(cases):
    *_, by = cases
    for name, (rows, s) in by.items():
        assert s["n_failed"] == 0, (name, s["failure_causes"])
    s = by["baseline"][1]
    assert s["alt_std_m"] < 0.03 and s["rollpitch_std_deg"] < 1.0


# A box far from every flight (neither the sonar's cone nor the gear ever reaches it): `small`
# carries it so that it has the box step's compiled shape (one box; 9 rollouts, all traced) and
# the two share one compile.
FAR_BOX = """
[[world.boxes]]
center_m = [40.0, 40.0]
size_m = [0.2, 0.2]
height_m = 0.2
"""

SMALL = BASE.replace("rollouts = 8", "rollouts = 3") + FAR_BOX + """
[output]
trace_rollouts = [0, 1, 2]
[[design.cases]]
name = "baseline"
[[design.cases]]
name = "heavy"
set = { "vehicle.mass_kg" = 1.8 }
[[design.cases]]
name = "light"
set = { "vehicle.mass_kg" = 1.1 }
"""

ROWS_SCRIPT = """
import json, sys
import jax
jax.config.update("jax_numpy_dtype_promotion", "strict")   # as tests/conftest.py: the same compile-cache key
from harness import scenario
from harness.experiment import runner
scn = scenario.load(sys.argv[1])
sc, raw = scn.spec, scn.tree
rows = runner.run(scn).rows
json.dump(rows, sys.stdout, default=lambda o: o.item())
"""


def _canon(rows):
    """Rows as JSON values (numpy scalars to Python), NaN made comparable."""
    rows = json.loads(json.dumps(rows, default=lambda o: o.item()))
    return [{k: ("NaN" if isinstance(v, float) and v != v else v) for k, v in r.items()} for r in rows]


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """3 rollouts of the baseline (a batch of another size than `cases`) and
    of two other airframe masses, traced (and an inert far box: FAR_BOX)."""
    p = write_scenario(tmp_path_factory.mktemp("small"), SMALL)
    scn = scenario.load(p)
    sc = scn.spec
    return sc, p, runner.run(scn)


def test_same_seed_same_numbers_in_another_process(small, root):
    """The same scenario flown again by a separate Python process (its own
    hash seed, its own JAX runtime) gives the same rows, bit for bit."""
    import os
    sc, p, res = small
    env = dict(os.environ, PYTHONHASHSEED="12345")
    r = subprocess.run([sys.executable, "-c", ROWS_SCRIPT, str(p)], capture_output=True, text=True, cwd=root,
                       timeout=900, env=env)
    assert r.returncode == 0, r.stderr[-2000:]
    mine, theirs = _canon(res.rows), _canon(json.loads(r.stdout))
    assert len(mine) == len(theirs) == 9
    for a, b in zip(mine, theirs):
        assert a == b
    # and not trivially: the rollouts are different flights
    assert len({r["avg_pos_err_m"] for r in mine}) == len(mine)


def test_per_rollout_airframe_mass_reaches_the_physics(small):
    """Three airframe masses in one batch, the controller believing the
    nominal 1.4 kg: in the hold each rollout's rotors carry its own weight
    (MuJoCo's activations, the traced thrust), so vehicle.mass_kg reached
    MJX per rollout.  Ground effect adds 0.095% lift at the rotors' 1.03 m
    (Cheeseman-Bennett, R / 4z = 0.031), so thrust / (m g) = 1 / 1.00095.
    Measured 0.9988 to 0.9992 over the 9 rollouts (a wrong mass would give
    the mass ratio, 0.78 or 1.27); bound +-0.0005."""
    sc, _, res = small
    g = 9.81
    for ci, values in enumerate(res.conditions):
        m = {"baseline": 1.4, "heavy": 1.8, "light": 1.1}[values["case"]]
        for r in range(3):
            tr = res.traces[(ci, r)]
            hold = tr["t_s"] >= sc.flight.hold_start_s
            thrust = tr["thrust_n"][hold].sum(-1).mean()
            assert thrust / (m * g) == pytest.approx(1 / 1.00095, abs=0.0005), (values["case"], r, thrust)


def test_a_rollout_does_not_depend_on_its_batch(cases, small):
    _, _, _, _, by = cases
    _, _, res = small
    base = [r for r in res.rows if res.conditions[r["condition"]]["case"] == "baseline"]
    # Keys are per rollout, so the flight is the same; XLA vectorises a batch
    # of 9 differently from one of 120, so float32 round-off differs (measured
    # ~1e-4 relative on the hold metrics).  A batch-dependent key would change
    # these by tens of percent.
    for a, b in zip(base, by["baseline"][0][:3]):
        for k in ("avg_pos_err_m", "max_pos_err_m", "alt_std_m", "rollpitch_std_deg", "alt_est_rmse_m"):
            assert a[k] == pytest.approx(b[k], rel=2e-3), k


def test_conditions_that_differ_only_in_the_estimator_fly_the_same_draws(cases):
    """Common random numbers: a case that only restates a gain (the default
    kp_pos) is the same world as the baseline, so rollout r draws the same
    IMU biases and noise and flies the same flight; the windy case does not."""
    *_, by = cases
    base, again, wind = by["baseline"][0], by["baseline_gain_restated"][0], by["wind3"][0]
    assert {r["noise_group"] for r in base} == {r["noise_group"] for r in again} != {r["noise_group"] for r in wind}
    for a, b in zip(base, again):
        for k in ("avg_pos_err_m", "max_pos_err_m", "alt_std_m", "rollpitch_std_deg", "att_est_rmse_deg"):
            assert a[k] == pytest.approx(b[k], rel=1e-6), k
    # and different rollouts of one condition are different flights
    assert len({round(r["att_est_rmse_deg"], 6) for r in base}) == len(base)


def test_spikes_are_rejected_by_the_gate(cases):
    *_, by = cases
    base, spk, nog = by["baseline"][1], by["spikes"][1], by["spikes_no_gate"][1]
    spk_rows = by["spikes"][0]
    # The gate rejects the spikes (hundreds per flight) and the loop does not notice.
    assert min(r["alt_kf_rejected"] for r in spk_rows) > 40
    assert spk["alt_est_rmse_m"] < 1.5 * base["alt_est_rmse_m"] + 0.002
    assert spk["alt_std_m"] < 0.03
    # Without the gate the same spikes reach the estimate and the vehicle.
    assert nog["alt_est_rmse_m"] > 4 * spk["alt_est_rmse_m"]
    assert nog["alt_std_m"] > 3 * spk["alt_std_m"]


def test_dropouts_and_absorbent_ground_are_ridden_out(cases):
    *_, by = cases
    drop_rows, drop = by["dropouts"]
    abs_rows, ab = by["absorbent"]
    assert np.mean([r["sonar_valid_frac"] for r in drop_rows]) == pytest.approx(0.5, abs=0.03)
    assert np.mean([r["sonar_valid_frac"] for r in abs_rows]) == pytest.approx(0.4, abs=0.03)
    for s in (drop, ab):
        assert s["alt_std_m"] < 0.03
        assert abs(s["alt_mean_m"] - by["baseline"][1]["alt_mean_m"]) < 0.005


def test_accelerometer_driven_altitude_filter_flies(cases):
    *_, by = cases
    s, base = by["accel_input"][1], by["baseline"][1]
    assert s["alt_std_m"] < 0.03 and abs(s["alt_mean_m"] - base["alt_mean_m"]) < 0.01


def test_attitude_noise_knob_raises_attitude_error(cases):
    """imu.noise_scale multiplies the IMU white noise: the flight's roll/pitch
    jitter grows with it.  (The attitude-estimate RMSE is dominated by the
    accelerometer's bias, ~0.3 deg per 0.05 m/s^2, which the knob leaves
    alone, so it is not the quantity to compare.)"""
    *_, by = cases
    lo, hi = by["baseline"][1], by["imu_noise_x10"][1]
    assert hi["rollpitch_std_deg"] > 2 * lo["rollpitch_std_deg"]


def test_cold_air_biases_the_hold_height_by_the_speed_of_sound(cases):
    """At 0 C the sensor (assuming 20 C) reads long by c(20)/c(0); the filter
    cannot see a scale error, so the vehicle holds low by exactly that ratio."""
    sc, *_ , by = cases
    off = sc.sonar.mount_offset_m
    base, cold = by["baseline"][1]["alt_mean_m"], by["cold"][1]["alt_mean_m"]
    ratio = float(sensors.speed_of_sound(0.0) / sensors.speed_of_sound(20.0))
    assert (cold - off) / (base - off) == pytest.approx(ratio, abs=0.002)
    assert base - cold > 0.03  # a 3.4 cm effect, not noise
    assert by["cold"][1]["alt_std_m"] < 0.03


def _drag_tilt_deg(cd, k_rd, v=3.0, m=1.4, g=9.81, ct=1.105e-5):
    th = 0.0
    for _ in range(50):  # force balance at constant tilt, rotor drag on the rotor-plane velocity
        T = m * g / math.cos(th)
        omega = math.sqrt(T / 4 / ct)
        f = cd * v * v + 4 * k_rd * omega * v * math.cos(th) ** 2
        th = math.atan(f / (m * g))
    return math.degrees(th)


@pytest.mark.parametrize("case,k_rd", [("wind3", 8.06428e-5), ("wind3_body_drag_only", 0.0)])
def test_steady_wind_tilt_balances_the_drag_model(cases, case, k_rd):
    """Wind toward +x at 3 m/s: holding position, the vehicle pitches nose-up
    (negative pitch) by the angle at which thrust balances body + rotor drag."""
    *_, by = cases
    rows, s = by[case]
    # Per rollout the true heading differs from 0 by the heading-estimate
    # error (~1 deg), which turns part of the tilt into roll: compare the tilt
    # magnitude, and its direction (into the wind) within a few degrees.
    pitch = np.array([r["pitch_mean_deg"] for r in rows])
    roll = np.array([r["roll_mean_deg"] for r in rows])
    tilt = np.hypot(pitch, roll)
    assert tilt.mean() == pytest.approx(_drag_tilt_deg(0.055, k_rd), abs=0.1)
    assert np.all(pitch < 0) and np.all(np.abs(roll) < np.sin(np.deg2rad(10.0)) * tilt)


def test_box_step_makes_the_range_jump_and_the_filter_follows(tmp_path):
    """A 0.2 m box whose near edge is 0.2 m from the hover point.  Climbing
    past ~0.95 m sensor height, the cone's edge finds the box edge nearer than
    the floor: the range jumps, the filter rejects the first samples, then
    re-initialises on the new level, and the height hold then keeps the slant
    range to the box edge (not the height above the floor) at the setpoint.
    9 rollouts, all traced: the shape of `small`, whose compile it shares."""
    p = write_scenario(tmp_path, BASE.replace("rollouts = 8", "rollouts = 9") + """
[[world.boxes]]
center_m = [1.2, 0.0]
size_m = [2.0, 2.0]
height_m = 0.2
""" + '[output]\ntrace_rollouts = [0, 1, 2, 3, 4, 5, 6, 7, 8]\n')
    scn = scenario.load(p)
    sc = scn.spec
    res = runner.run(scn)
    assert summary.summarize(res.rows)["n_failed"] == 0
    off, h_set, reset = sc.sonar.mount_offset_m, sc.flight.altitude_setpoint_m, sc.gains.altitude_kf.reset_count
    saw_box = 0
    for r in range(9):
        tr = res.traces[(0, r)]
        rng = tr["sonar_range_m"]
        hold = tr["t_s"] >= sc.flight.hold_start_s
        x, z = tr["pos_m"][hold, 0], tr["pos_m"][hold, 2]
        dx, dz = 0.2 - x, (z - off) - 0.2
        edge_in_cone = np.degrees(np.arctan2(dx, dz)) < 15.0
        if edge_in_cone.all():
            saw_box += 1
            jump = int(np.argmin(np.diff(rng))) + 1
            assert rng[jump] - rng[jump - 1] < -0.15       # the range jumps by about the box height
            # traces are at the sonar rate: the estimate follows within reset_count samples
            assert abs(tr["est_h_m"][jump + reset] - (rng[jump + reset] + off)) < 0.03
            assert np.mean(np.hypot(dx, dz)) == pytest.approx(h_set - off, abs=0.01)
            assert np.mean(z) > h_set + 0.1                # higher above the floor than commanded
            assert res.rows[r]["alt_kf_rejected"] >= reset - 1  # the jump's first samples were rejected
        else:
            # A rollout that drifted away from the box while climbing never had
            # the edge in its cone: it holds height above the floor.
            assert not edge_in_cone.any()
            assert np.mean(z) == pytest.approx(h_set, abs=0.01)
    assert saw_box >= 2


def test_failures_are_flagged_and_not_averaged(flown):
    """FAILURES (in the `cases` batch, 16 s): a flip, a slam into the floor and an infinite push,
    each at 9 s, fail every rollout with its cause within the second after the push; the failed
    rollouts are excluded from the averages."""
    *_, res = flown
    per = {c["values"]["case"]: c for c in summary.by_condition(res.rows, res.conditions)}
    assert per["none"]["n_failed"] == 0
    assert per["flip"]["failure_causes"] == {"tilt_over_60deg": 8}
    assert per["slam"]["failure_causes"] == {"hit_floor": 8}
    assert set(per["blowup"]["failure_causes"]) <= {"nan", "flyaway"} and per["blowup"]["n_failed"] == 8
    rows = [r for r in res.rows if res.conditions[r["condition"]]["case"] in FAILURE_CASES]
    assert len(rows) == 4 * 8
    overall = summary.summarize(rows)
    assert overall["n_failed"] == 24
    # the failed rollouts are excluded: the overall average is the healthy one's
    assert overall["avg_pos_err_m"] == pytest.approx(per["none"]["avg_pos_err_m"])
    for r in rows:
        if r["failed"]:
            assert math.isnan(r["avg_pos_err_m"]) and 9.0 <= r["t_fail_s"] <= 10.0


@pytest.fixture(scope="module")
def engine_pair(tmp_path_factory):
    """A 1.5 s paper flight of 3 rollouts (rollout 0 recorded), flown by the
    engine with the CPU's backend choices (noise drawn a period ahead, float32
    frames) and by one with the other choices (noise in the render, uint8
    frames); the first also flies it with rollout 1 pushed by an infinite force
    at 1.0 s.  Two compiles in all.  Returns {"a": (state, records), "b": ...,
    "blow": ...}."""
    import jax
    import jax.numpy as jnp
    from harness.engine import params, sim
    p_ = write_scenario(tmp_path_factory.mktemp("engines"),
                  BASE.replace("duration_s = 16.0", "duration_s = 1.5").replace("hold_start_s = 8.0", "hold_start_s = 1.0")
                  + '[[disturbance.pulses]]\nstart_s = 1.0\nduration_s = 0.01\nforce_n = [0.0, 0.0, 0.0]\n'
                  + '[estimator]\nvariant = "paper"\n')
    sc = scenario.load(p_, ["rollouts=3"]).spec
    st = params.static_of(sc)
    assert st.frame_u8
    bank, _ = params.texture_bank([sc])
    idx, ridx = jnp.zeros(0, jnp.int32), jnp.arange(1, dtype=jnp.int32)
    out = {}
    for name, ahead, u8 in (("a", True, False), ("b", False, True)):
        eng = sim.Engine(st)
        eng.noise_ahead, eng.frames_u8 = ahead, u8
        p = params.batch_params([(0, sc, 0, 3)], 3, sc.seed, eng.geo)
        run = eng.run        # the product's own top-level program (its compiler options: sim.COMPILER_OPTIONS)
        state, _, rec = run(p, bank, idx, ridx)
        out[name] = (state, rec)
        if name == "a":
            blow = p.replace(pulses=p.pulses.at[1, 0, 2].set(3e38))   # rollout 1: an infinite push at 1.0 s
            state, _, rec = run(blow, bank, idx, ridx)
            out["blow"] = (state, rec)
    return out


def test_a_nan_in_one_rollout_never_reaches_another(engine_pair):
    """The frozen-rollout path selects only the body's state and the row counts
    (harness/engine/sim.py _freeze): a rollout whose physics blows up to inf/NaN
    leaves the other rollouts of its batch bit-identical to a batch without
    it, and its own frozen state stays finite.  The camera loop (paper) so
    the frame path's freeze is covered too."""
    import jax
    a, b = engine_pair["a"][0], engine_pair["blow"][0]
    fa, fb = np.asarray(a.status.failed), np.asarray(b.status.failed)
    assert not fa.any() and fb.tolist() == [False, True, False]
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(np.asarray(x)[[0, 2]], np.asarray(y)[[0, 2]])
    frozen = jax.tree_util.tree_map(lambda x: np.asarray(x)[1], b.data)
    for f in ("qpos", "qvel", "act", "qacc_warmstart"):
        assert np.all(np.isfinite(getattr(frozen, f))), f
    assert float(b.metrics.n[1]) <= float(a.metrics.n[1])


def test_engine_backend_switches_give_the_same_numbers(engine_pair):
    """Engine.run's two backend choices change how, not what, it computes
    (harness/engine/sim.py): the CPU draws each frame's pixel noise a period ahead
    (noise_ahead), a GPU carries the frames as uint8 (frames_u8, exact with an
    8-bit ADC).  The CPU's setting (ahead, float32) and the other one (noise in
    the render, uint8) fly the same paper flight (one comparison for both switches).

    Not to the bit: compiled with the engine's XLA options (sim.COMPILER_OPTIONS, the CPU's
    elemental fusion emitter) the two programs fuse the render differently and round a pixel's
    value differently in the last place now and then, so a pixel on a DN's rounding edge can
    read 1 DN apart (measured: the first at frame 67, then 78 of 3.4 million recorded pixels;
    qpos 4e-8 m and qvel 1e-6 m/s apart after 1.5 s).  The in-render noise drawn from the next
    frame's key moves most pixels by many DN (measured: 10 DN, on 73% of them)."""
    import jax
    ia, ib = (np.asarray(engine_pair[k][1]["image"]).astype(np.int16) for k in ("a", "b"))
    d = np.abs(ia - ib)
    assert d.max() <= 1 and (d > 0).mean() < 1e-4, (int(d.max()), float((d > 0).mean()))
    sa, sb = engine_pair["a"][0], engine_pair["b"][0]
    for x, y in zip(jax.tree_util.tree_leaves(sa), jax.tree_util.tree_leaves(sb)):
        if np.asarray(x).dtype.kind != "f":
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))   # counts, flags, failure causes
    # the body, what the estimator believes and the row's metrics, within float32 noise
    for get, atol in ((lambda s: s.data.qpos, 1e-6), (lambda s: s.data.qvel, 1e-5), (lambda s: s.estimate, 1e-5),
                      (lambda s: s.metrics, 1e-5)):
        for x, y in zip(jax.tree_util.tree_leaves(get(sa)), jax.tree_util.tree_leaves(get(sb))):
            if np.asarray(x).dtype.kind == "f":
                np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-5, atol=atol)
    rec = engine_pair["a"][1]
    assert np.asarray(rec["image"]).std() > 5.0                               # a textured floor was rendered
    assert np.asarray(rec["frame"]["frame_quality"])[-10:].mean() > 0.5     # and the flow saw it (airborne)


@pytest.mark.parametrize("variant", ["paper", "flow_only_sonar_hold", "flow_only_sonar_scale"])
def test_camera_on_counts_the_flow_chains_gate(tmp_path, variant):
    """camera_on_frac counts the frames that the flow chain's altitude gate lets through, and that
    gate is on the height that scales the flow (the variant's scale source), not the held one: for
    flow_only_sonar_* the two differ.  One take_flow, with each height put in and out of the gate
    (init and take_flow jitted: eagerly, init's few hundred small ops cost 13 s of op-by-op
    compiles on the 2-core machine, jitted 5 s, and the variants share the programs)."""
    import jax
    import jax.numpy as jnp
    from harness.engine import params, sim
    sc = scenario.load(write_scenario(tmp_path, BASE + f'[estimator]\nvariant = "{variant}"\n'), ["rollouts=1"]).spec
    eng = sim.Engine(params.static_of(sc))
    p = jax.tree_util.tree_map(lambda x: x[0], params.batch_params([(0, sc, 0, 1)], 1, sc.seed, eng.geo))
    s0 = jax.jit(eng.init)(p)
    take_flow = jax.jit(eng.take_flow)
    lo, hi = float(p.est.flow.gate_h_min_m), float(p.est.flow.gate_h_max_m)
    inside, outside = 0.5 * (lo + hi), hi + 1.0
    for h_hold, h_scale in ((inside, outside), (outside, inside)):
        s = s0.replace(estimate=s0.estimate.replace(h_m=jnp.float32(h_hold), scale_h_m=jnp.float32(h_scale)))
        new = take_flow(s, jnp.zeros(2, jnp.float32), jnp.float32(1.0), jnp.int32(0), p)
        assert float(new.n_frames - s.n_frames) == 1.0
        assert float(new.n_camera_on - s.n_camera_on) == (1.0 if h_scale == inside else 0.0)

