"""The CPU's C++ vision kernels (estimators.native) against their XLA paths: the region LK
against estimators.flow._lk_level (d0 = 0) on photographic frame pairs and against their known
motion, the texture render against harness.world.camera.render's XLA path, both under jax.vmap; and the
engine's frames and flow with the kernels on against the XLA path."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from estimators import flow, native
from harness.world import camera, textures
from test_flow_pallas import CENTRES, D_TOL, EIG_RTOL, PAIRS, _compare, _ref, pair

pytestmark = pytest.mark.skipif(not native.available(), reason=f"no native kernels: {native.unavailable_reason()}")


def _nat(region, iters, batched=False):
    f = lambda p, c, cen: native.region_lk(p, c, cen, region, iters)
    return jax.jit(jax.vmap(f, in_axes=(0, 0, None)) if batched else f)


def test_region_lk_equals_xla_per_pair():
    """Region 30, 8 iterations, 18 regions, four photographic pairs with shifts up to 3 px (one
    with 3 DN noise): the flow to 1e-3 px and the min eigenvalue to 1e-4 relative of XLA's.
    Measured: ~6e-6 px, ~7e-7."""
    for kind, shift, noise in PAIRS:
        a, b = pair(kind, shift, noise=noise)
        dr, er = _ref(30, 8)(a, b, CENTRES)
        dk, ek = _nat(30, 8)(a, b, CENTRES)
        assert dk.shape == (18, 2) and ek.shape == (18,) and dk.dtype == ek.dtype == jnp.float32
        dd, re = _compare(dk, ek, dr, er)
        print(f"{kind} {shift} noise {noise}: max|d_native - d_xla| = {dd:.2e} px, min_eig rel {re:.2e}")
        assert dd < D_TOL and re < EIG_RTOL


def test_region_lk_under_vmap_and_on_uint8_frames():
    """jax.vmap over 3 pairs (the engine's batch): each pair's result is the unbatched XLA one;
    uint8 frames (the engine's) read as their float32 values."""
    pairs = [pair(k, s, noise=n) for k, s, n in PAIRS[1:]]
    A = jnp.stack([jnp.round(p[0]).astype(jnp.uint8) for p in pairs])
    B = jnp.stack([jnp.round(p[1]).astype(jnp.uint8) for p in pairs])
    dk, ek = _nat(30, 8, batched=True)(A, B, CENTRES)
    assert dk.shape == (3, 18, 2) and ek.shape == (3, 18)
    for i in range(3):
        dd, re = _compare(dk[i], ek[i], *_ref(30, 8)(A[i].astype(jnp.float32), B[i].astype(jnp.float32), CENTRES))
        assert dd < D_TOL and re < EIG_RTOL, (i, dd, re)


def test_region_lk_recovers_the_true_shift():
    """Gravel moved by (1.3, -0.7) px: every well-textured region finds it to 0.05 px, and zero
    motion gives zero flow (the kernel computes flow, not only what the reference computes)."""
    shift = np.array([1.3, -0.7])
    a, b = pair("gravel", tuple(shift))
    d, e = _nat(30, 8)(a, b, CENTRES)
    good = np.asarray(e) > 10.0
    assert good.sum() >= 12
    assert np.abs(np.asarray(d) - shift)[good].max() < 0.05
    d0, _ = _nat(30, 8)(a, a, CENTRES)
    assert np.abs(np.asarray(d0)).max() < 1e-4


def test_region_lk_off_grid_centres_and_clamped_windows():
    """Region 12, 3 iterations, centres off the pixel grid and at the corners, and an 11 px
    shift into the clamped edge of the padded image: still XLA's arithmetic."""
    cen = jnp.asarray([[0.3, 0.7], [187.2, 119.9], [90.25, 60.6], [5.5, 114.1], [150.8, 3.2]], jnp.float32)
    for shift in ((0.7, -1.2), (11.0, -9.5)):
        a, b = pair("gravel", shift, offset=(200.0, 13.0))
        dd, re = _compare(*_nat(12, 3)(a, b, cen), *_ref(12, 3)(a, b, cen))
        assert dd < D_TOL and re < EIG_RTOL, (shift, dd, re)


def test_region_flow_takes_the_native_kernel_on_the_cpu():
    """FlowParams.lk_kernel "auto" is the native kernel here (the CPU): region_flow's vectors
    equal the "xla" kernel's to 1e-3 px with the same validity."""
    from harness.engine import params
    from harness import scenario
    from harness.world import vehicle
    sc = scenario.load(scenario.SCENARIO_DIR / "paper_table.toml").spec
    fp = params.condition_params(sc, vehicle.geometry(vehicle.load_mjmodel(500))).flow
    assert fp.lk_kernel == "auto"
    a, b = pair("grass", (-2.6, 2.2))
    calls = [e.primitive.name for e in jax.make_jaxpr(lambda a, b: flow.region_flow(a, b, fp))(a, b).jaxpr.eqns]
    assert "ffi_call" in calls
    dn, vn = jax.jit(lambda a, b: flow.region_flow(a, b, fp))(a, b)
    dx, vx = jax.jit(lambda a, b: flow.region_flow(a, b, fp.replace(lk_kernel="xla")))(a, b)
    assert np.abs(np.asarray(dn) - np.asarray(dx)).max() < D_TOL
    assert np.array_equal(np.asarray(vn), np.asarray(vx))


def test_floor_render_equals_xla_under_vmap():
    """camera.render's grey levels (no noise, no ADC) with sample_kernel "native" against "xla"
    for poses from nadir to 0.3 rad of tilt, 0.3 to 2.5 m, a yaw, and a camera below the floor
    (nothing visible), under jax.vmap (the engine's batch): within 0.05 DN (2e-4 of the grey
    range: float rounding of the tap coordinates; measured ~0.02) on a photograph and on random
    texels, and exactly 0 where the floor is not seen."""
    from test_camera import H, NO_BOXES, W, cam, qpos
    poses = jnp.asarray([qpos(0.0, 0.0, 1.0), qpos(0.3, -0.2, 0.3, (0.1, -0.05, 0.4)),
                         qpos(-1.2, 2.0, 2.5, (-0.3, 0.2, -2.0)), qpos(0.1, 0.1, -0.5)])
    render = jax.jit(jax.vmap(camera.render, in_axes=(0, None, None, None, None, None, None)), static_argnums=(6,))
    for tile in (textures.make("gravel", 1.0), np.random.default_rng(0).random((512, 512)).astype(np.float32)):
        bank = jnp.asarray(textures.atlas(tile))
        got, ref = (np.asarray(render(poses, jnp.float32(0.0), jax.random.key(0), cam().replace(sample_kernel=k),
                                      bank, NO_BOXES, (H, W))) for k in ("native", "xla"))
        assert got.shape == (4, H, W) and ref[:3].std() > 10.0
        err = float(np.abs(got - ref).max())
        print(f"max |frame_native - frame_xla| = {err:.3f} DN")
        assert err < 0.05
        assert not got[3].any() and not ref[3].any()


def test_rendered_frames_match_the_xla_render():
    """camera.render with sample_kernel "native" (the CPU's "auto") against "xla", the same pose,
    key and photometry: the 8-bit frames agree to 1 DN everywhere (a tap's rounding can move a
    pixel across an ADC step) and exactly on at least 99% of the pixels."""
    from test_camera import H, NO_BOXES, W, cam, qpos
    bank = jnp.asarray(textures.atlas(textures.make("gravel", 1.0)))
    key = jax.random.key(3)
    q = jnp.asarray(qpos(0.3, -0.2, 1.1, (0.05, -0.03, 0.4)))
    render = jax.jit(camera.render, static_argnums=(6,))
    frames = {}
    for k in ("native", "xla"):
        cp = cam(exposure=0.5, full_well_e=15850.0, read_noise_e=28.0, adc_levels=255.0).replace(sample_kernel=k)
        frames[k] = np.asarray(render(q, jnp.float32(0.0), key, cp, bank, NO_BOXES, (H, W)))
    diff = np.abs(frames["native"] - frames["xla"])
    assert frames["xla"].std() > 10.0      # a textured frame, not a blank one
    assert diff.max() <= 1.0 + 1e-6 and (diff == 0).mean() >= 0.99, (diff.max(), (diff == 0).mean())
