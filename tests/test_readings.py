"""The readings of the seed's "Optical Flow Only (No Altitude Hold)" row (issue 22): the flow scaled
by an assumed height, and no altitude loop in the hold (a fixed throttle meeting the vehicle's thrust
spread), each against an exact answer."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from estimators import pipeline
from harness import scenario
from harness.engine import params
from harness.experiment import runner
from harness.world import vehicle
from test_closed_loop import write_scenario

GEO = vehicle.geometry(vehicle.load_mjmodel(500))


def _estimator(variant, h_set=1.0):
    """The paper table's estimator params of one variant at altitude setpoint h_set."""
    sc = scenario.load(scenario_path(), [f"estimator.variant={variant}", f"flight.altitude_setpoint_m={h_set}"]).spec
    return jax.tree_util.tree_map(jnp.asarray, params.condition_params(sc, GEO).est)


def scenario_path():
    from harness import paths
    return paths.ROOT / "scenarios" / "paper_table.toml"


@jax.jit
def _fly_flow(p, h_baro_m, h_sonar_m):
    """The estimator at rest and level, a barometer reading h_baro_m and a sonar h_sonar_m (m above
    the take-off point / range), a constant flow (2, -1) px every 10th of 600 ticks: the final
    Estimate.  One program for every variant (its codes are data)."""
    m = pipeline.Measurements(
        gyro_rps=jnp.zeros(3), accel_mps2=jnp.asarray([0.0, 0.0, 9.81], jnp.float32),
        mag=jnp.asarray(p.attitude.mag_ref_world, jnp.float32), mag_valid=jnp.array(True),
        sonar_range_m=jnp.asarray(h_sonar_m, jnp.float32), sonar_valid=jnp.array(True),
        baro_alt_m=jnp.asarray(h_baro_m, jnp.float32), baro_valid=jnp.array(True), vel_mps=jnp.zeros(3),
        vel_valid=jnp.array(False), flow_px=jnp.asarray([2.0, -1.0], jnp.float32), flow_quality=jnp.float32(1.0),
        flow_valid=jnp.array(False))
    s = pipeline.init(m, m.sonar_range_m + p.altitude.offset_m, jnp.zeros(2), p)

    def body(s, k):
        s, e = pipeline.step(s, m.replace(flow_valid=k % 10 == 0), p)
        return s, e

    s, e = jax.lax.scan(body, s, jnp.arange(600))
    return jax.tree_util.tree_map(lambda x: x[-1], e)


def test_assumed_height_scales_the_flow_by_the_setpoint_not_a_measurement():
    """flow_only_assumed_h scales the flow by the altitude setpoint, whatever the sensors read: the
    velocity it reports is the sonar-scaled one times (h_assumed + camera z) / (h_true + camera z),
    exactly the scale error of flying at a height other than the one assumed (the sonar-scaled
    velocity, flow_only_sonar_scale, is the reference).  A setpoint twice as high doubles the
    camera height in that ratio."""
    h_true = 0.7        # the vehicle hovers 0.3 m under the assumed 1.0 m
    ref = _fly_flow(_estimator("flow_only_sonar_scale"), h_true, h_true)
    p1 = _estimator("flow_only_assumed_h", 1.0)
    got = _fly_flow(p1, h_true, h_true)
    got2 = _fly_flow(_estimator("flow_only_assumed_h", 2.0), h_true, h_true)
    cam_z = float(p1.flow.cam_pos_b[2])
    assert float(got.scale_h_m) == 1.0 and float(got2.scale_h_m) == 2.0
    h_ref = float(ref.scale_h_m)
    assert abs(h_ref - (h_true + float(p1.altitude.offset_m))) < 0.02        # the sonar filter's CG height
    v_ref = np.asarray(ref.vel_xy_mps)
    assert np.linalg.norm(v_ref) > 0.1
    for e, h_a in ((got, 1.0), (got2, 2.0)):
        ratio = (h_a + cam_z) / (h_ref + cam_z)
        np.testing.assert_allclose(np.asarray(e.vel_xy_mps), v_ref * ratio, rtol=1e-4)
    # and the altitude loop still holds on the barometer: the estimate's height is the baro filter's
    assert abs(float(got.h_m) - float(_fly_flow(_estimator("flow_only"), h_true, h_true).h_m)) < 1e-6


HOLD_S, T_S = 2.6, 1.6
FIXED = f"""
name = "fixed_throttle_test"
seed = 5
rollouts = 12
[sim]
duration_s = {HOLD_S + T_S}
[flight]
takeoff_at_s = 0.3
climb_rate_mps = 0.8
hold_start_s = {HOLD_S}
[wind]
turbulence = "none"
[camera]
rate_hz = 100        # the vertical is what this tests; the 250 Hz default would cost 2.5x the camera
[output]
trace_rollouts = {list(range(12))}
trace_hz = 50
[[design.cases]]
name = "spread"
set = {{ "estimator.variant" = "flow_only_fixed_throttle", "vehicle.thrust_spread" = 0.02 }}
[[design.cases]]
name = "trim"
set = {{ "estimator.variant" = "flow_only_fixed_throttle" }}
[[design.cases]]
name = "held"
set = {{ "estimator.variant" = "paper", "vehicle.thrust_spread" = 0.02 }}
"""


@pytest.fixture(scope="module")
def fixed(tmp_path_factory):
    scn = scenario.load(write_scenario(tmp_path_factory.mktemp("fixed"), FIXED))
    return scn.spec, runner.run(scn)


def test_fixed_throttle_climbs_or_sinks_with_the_thrust_spread(fixed):
    """No altitude loop in the hold: the throttle is fixed at the nominal vehicle's weight, and a
    rollout whose motors deliver (1 + eps) of their command climbs with z'' = g eps: over T the
    height changes by v0 T + g eps T^2 / 2 (eps read from the traced thrust against the command;
    ground effect at 1 m adds 0.1% lift, drag and tilt less).  Over 12 rollouts with a 2% spread the
    fitted slope of (dz - v0 T) on eps is g T^2 / 2 within 10%, and the height spread is the
    thrust spread's: std(dz - v0 T) = g T^2 / 2 std(eps).  With a perfect trim (the same draws, no
    spread) the hold moves by under a third of the 2% spread's sigma; with the altitude loop on (paper, the same 2% spread)
    the integrator absorbs it and the height stays within 10 cm of its value at the hold's start.
    Rollouts whose flow-loss failsafe triggered (it lands on the altitude loop) are left out."""
    sc, res = fixed
    g = 9.81
    by = {}
    for ci, values in enumerate(res.conditions):
        rows = []
        for r in range(12):
            tr = res.traces[(ci, r)]
            t = np.asarray(tr["t_s"])
            i0, i1 = np.searchsorted(t, HOLD_S + 0.1), len(t) - 1     # 0.1 s in: the motors have settled
            T = t[i1] - t[i0]
            z, vz = np.asarray(tr["pos_m"])[:, 2], np.asarray(tr["vel_mps"])[:, 2]
            cmd = np.asarray(tr["thrust_cmd_n"])
            act = np.asarray(tr["thrust_n"]).sum(-1)
            eps = float(np.median(act[i0:i1] / cmd[i0:i1])) - 1.0
            if not (np.asarray(tr["failsafe"]).any() or np.asarray(tr["failed"]).any()):
                rows.append((eps, z[i1] - z[i0] - vz[i0] * T, T, z[i1] - z[i0]))
        by[values["case"]] = np.asarray(rows)
    # a rollout whose flow-loss failsafe triggered lands on the altitude loop: not a fixed throttle
    assert all(len(v) >= 9 for v in by.values()), {k: len(v) for k, v in by.items()}
    s = by["spread"]
    T = s[0, 2]
    half_gt2 = 0.5 * g * T ** 2
    slope, icpt = np.polyfit(s[:, 0], s[:, 1], 1)
    print(f"slope {slope:.3f} m per unit eps against g T^2/2 = {half_gt2:.3f}; intercept {icpt:.4f} m; "
          f"std(eps) {s[:, 0].std():.4f}; std(dz) {s[:, 1].std():.3f} against {half_gt2 * s[:, 0].std():.3f}")
    assert s[:, 0].std() > 0.01                              # the spread reached the motors
    assert slope == pytest.approx(half_gt2, rel=0.10)
    assert s[:, 1].std() == pytest.approx(half_gt2 * s[:, 0].std(), rel=0.15)
    assert np.abs(by["trim"][:, 0]).max() < 1e-3             # no spread: the command is delivered
    # a perfect trim: ground effect's 0.1% (1 cm over T) and what v0 T misses; measured 0.4 to 5.2 cm,
    # under a third of one sigma of the 2% spread's effect (21 cm)
    assert np.abs(by["trim"][:, 1]).max() < 0.3 * half_gt2 * 0.02
    assert np.abs(by["held"][:, 3]).max() < 0.10
