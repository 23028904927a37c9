"""The per-rollout reference engine (MuJoCo's C engine, OpenCV's renderer and
LK) against the MJX engine over the paper table's three conditions: every
metric's mean agrees within the MJX engine's Monte Carlo interval, and the
renderer agrees with the JAX one on a frame."""
import numpy as np
import pytest
from scipy import stats

from harness import scenario
from harness.engine import reference
from harness.experiment import runner
from shapes import PAPER_TABLE_SETS

METRICS = ("avg_pos_err_m", "max_pos_err_m", "alt_std_m", "rollpitch_std_deg", "vel_est_rmse_mps",
           "pos_est_rmse_m", "alt_est_rmse_m", "att_est_rmse_deg", "flow_quality_mean", "camera_on_frac")
N = 3
# 3 rollouts x 7 s; rollout 0 traced (the reference engine keeps no traces): the shape that
# tests/test_report.py's paper_table sweep flies too, so the MJX program compiles once.
SETS = PAPER_TABLE_SETS
assert f"rollouts={N}" in SETS


@pytest.fixture(scope="module")
def both():
    src = scenario.SCENARIO_DIR / "paper_table.toml"
    scn = scenario.load(src, SETS)
    return {e: runner.run(scn, engine=e) for e in runner.ENGINES}


def test_reference_agrees_with_mjx_within_the_monte_carlo_interval(both):
    mjx, ref = both["mjx"], both["reference"]
    assert [r["condition"] for r in mjx.rows] == [r["condition"] for r in ref.rows]
    assert not any(r["failed"] for r in mjx.rows + ref.rows)
    for ci, values in enumerate(mjx.conditions):
        for m in METRICS:
            a = np.array([r[m] for r in mjx.rows if r["condition"] == ci])
            b = np.array([r[m] for r in ref.rows if r["condition"] == ci])
            half = stats.t.ppf(0.975, N - 1) * a.std(ddof=1) / np.sqrt(N)
            print(f"{values.get('case')}: {m}: mjx {a.mean():.4g}, reference {b.mean():.4g}, interval +-{half:.2g}")
            assert abs(b.mean() - a.mean()) <= half, (values, m, a, b)


# Per rollout, the two engines fly the same noise streams through the same
# sensor, estimator and control code; what differs is MuJoCo C vs MJX
# (float64 / float32) and OpenCV's renderer and LK vs the JAX ones, and those
# small differences grow where the loop is chaotic.  Measured largest
# per-rollout relative difference over every metric (3 rollouts x 7 s):
# indoor 0.8% (alt est rmse), outdoor calm 2.7% (pos est rmse), flow_only
# 16% (vel est rmse, one rollout; rollpitch std 9%).  Bounds: about 3x that (indoor:
# 2%, the tolerance this test had on the indoor altitude metrics).
# indoor 0.05: the height estimate's rmse (2.3 mm) rests on 3 mm sonar quanta, and a sample whose
# echo time the two engines' positions put on either side of a quantum boundary reads a quantum
# apart: measured 3.2% on one rollout of three (the others 0.08% and 0.03%) after issue 17.
REL_TOL = {"indoor": 0.05, "outdoor_calm": 0.08, "flow_only": 0.5}


def test_reference_rollouts_fly_the_same_flights(both):
    """Paired by rollout, every metric: (1) the engines agree within REL_TOL of
    the value; (2) the paired difference is far smaller than the spread
    between rollouts (mean |ref - mjx| under half the MJX rollouts' sd;
    measured at most 0.25, on the outdoor alt est rmse), so each reference
    rollout is the same flight as its MJX twin, not just a draw from the same
    distribution (independent flights would differ by about 1.4 sd)."""
    mjx, ref = both["mjx"], both["reference"]
    for ci, values in enumerate(mjx.conditions):
        case = values["case"]
        a_rows = [r for r in mjx.rows if r["condition"] == ci]
        b_rows = [r for r in ref.rows if r["condition"] == ci]
        assert [r["rollout"] for r in a_rows] == [r["rollout"] for r in b_rows]
        for m in METRICS:
            a = np.array([r[m] for r in a_rows])
            b = np.array([r[m] for r in b_rows])
            d = np.abs(b - a)
            print(f"{case}: {m}: max rel diff {np.max(d / np.abs(a)):.3g}, mean |d| / sd {d.mean() / max(a.std(ddof=1), 1e-12):.2f}")
            assert np.all(d <= REL_TOL[case] * np.abs(a) + 1e-9), (case, m, a, b)
            if a.std(ddof=1) > 1e-6 * np.abs(a).mean():
                assert d.mean() < 0.5 * a.std(ddof=1), (case, m, a, b)


def test_opencv_frame_matches_the_jax_frame():
    """The reference renderer (cv2.warpPerspective of the mip level of the
    nadir footprint) against camera.render at a tilted hover pose: equal to
    within the sensor noise (both add shot and read noise)."""
    import jax
    import jax.numpy as jnp
    from harness.engine import params
    scn = scenario.load(scenario.SCENARIO_DIR / "hover.toml", ["estimator.variant=paper"])
    sc = scn.spec
    st = params.static_of(sc)
    ref = reference.ReferenceEngine(st)
    bank, _ = params.texture_bank([sc])
    p = params.batch_params([(0, sc, 0, 1)], 1, 0, ref.geo)
    p1 = jax.tree_util.tree_map(lambda x: x[0], p)
    qpos = np.array([0.3, -0.2, 1.1, *np.asarray(_quat(0.05, -0.03, 0.4))])
    levels = reference.mip_levels(np.asarray(bank), 0)
    a = ref.render(qpos, 0.0, np.random.default_rng(0), p1, levels)
    s = jax.jit(ref.eng.init)(p1)
    s = s.replace(data=s.data.replace(qpos=jnp.asarray(qpos, jnp.float32)))
    b = np.asarray(jax.jit(ref.eng.frame)(s, jnp.int32(-1), p1, bank))
    diff = np.abs(a - b).mean()
    shifted = np.abs(a[:, 2:] - b[:, :-2]).mean()     # the same picture two pixels off
    print(f"|cv2 - jax|: mean {diff:.2f} DN (2 px shift: {shifted:.2f}); image std {a.std():.1f} DN")
    assert abs((a - b).mean()) < 1.0                 # no brightness or exposure error
    assert diff < 0.5 * shifted                      # registered to well under a pixel
    assert diff < 0.5 * np.abs(a[:, ::-1] - b).mean()  # and not mirrored
    # Without the sensor noise the two renderers are one picture: the same
    # homography and the same level of detail per frame (camera.frame_lod), so
    # the mean |diff| is the two bilinear implementations' round-off, also where
    # the level is between mip levels (2.5 m) and under tilt.
    cp = p1.camera.replace(read_noise_e=jnp.float32(0.0), full_well_e=jnp.float32(1e12))
    quiet = p1.replace(camera=cp)
    for pose in [(0.3, -0.2, 1.1, 0.05, -0.03, 0.4), (0.1, 0.2, 2.5, 0.1, 0.05, -0.3), (0.0, 0.0, 0.6, 0.15, -0.1, 1.0)]:
        q = np.array([*pose[:3], *np.asarray(_quat(*pose[3:]))])
        a = ref.render(q, 0.0, np.random.default_rng(0), quiet, levels)
        s = s.replace(data=s.data.replace(qpos=jnp.asarray(q, jnp.float32)))
        b = np.asarray(jax.jit(ref.eng.frame)(s, jnp.int32(-1), quiet, bank))
        print(f"noise-free |cv2 - jax| at {pose}: mean {np.abs(a - b).mean():.4f} DN")
        assert np.abs(a - b).mean() < 0.05 and a.std() > 5.0


def _quat(roll, pitch, yaw):
    from estimators import frames
    import jax.numpy as jnp
    return frames.euler_to_quat_wxyz(jnp.asarray([roll, pitch, yaw], jnp.float32))


def test_unsupported_scenarios_are_refused_in_one_line(tmp_path):
    src = scenario.SCENARIO_DIR / "texture.toml"
    scn = scenario.load(src)
    with pytest.raises(scenario.ScenarioError, match="camera.people"):
        runner.plan(scn, engine="reference")
