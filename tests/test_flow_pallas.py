"""The Pallas region-LK kernel (estimators.flow_pallas), run in Pallas'
interpreter on the CPU, against the XLA reference estimators.flow._lk_level
(d0 = 0) and against the known motion of photographic frame pairs."""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import ndimage

from estimators import flow, flow_pallas
from harness.world import textures

H, W = 120, 188
CENTRES = jnp.asarray(flow.region_centres(H, W, 30))
D_TOL, EIG_RTOL = 1e-3, 1e-4


@functools.lru_cache(maxsize=None)
def _tile(kind):
    return textures.make(kind, 1.0).astype(np.float64) * 255.0


def pair(kind, shift, offset=(40.0, 70.0), noise=0.0, seed=0):
    """A 120x188 frame pair (float32 DN) cut from a photographic tile: prev at
    `offset` (texels), cur the same view moved by `shift` (px, +x right, +y
    down), so cur(x + shift) = prev(x).  Cubic-spline sampling of the wrapped
    tile; optional Gaussian noise (DN) on both frames."""
    t = _tile(kind)
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    ox, oy = offset
    a = ndimage.map_coordinates(t, [yy + oy, xx + ox], order=3, mode="grid-wrap")
    b = ndimage.map_coordinates(t, [yy + oy - shift[1], xx + ox - shift[0]], order=3, mode="grid-wrap")
    if noise:
        rng = np.random.default_rng(seed)
        a, b = a + rng.normal(0, noise, a.shape), b + rng.normal(0, noise, b.shape)
    return np.clip(a, 0, 255).astype(np.float32), np.clip(b, 0, 255).astype(np.float32)


@functools.lru_cache(maxsize=None)
def _ref(region, iters):
    return jax.jit(lambda p, c, cen: flow._lk_level(p, c, cen, jnp.zeros_like(cen), region, iters))


@functools.lru_cache(maxsize=None)
def _ker(region, iters, edge="clamp", batched=False):
    f = lambda p, c, cen: flow_pallas.lk_level_pallas(p, c, cen, region, iters, interpret=True, edge=edge)
    return jax.jit(jax.vmap(f, in_axes=(0, 0, None)) if batched else f)


def _compare(dk, ek, dr, er):
    dd = float(np.abs(np.asarray(dk) - np.asarray(dr)).max())
    re = float((np.abs(np.asarray(ek) - np.asarray(er)) / np.abs(np.asarray(er))).max())
    return dd, re


PAIRS = [("gravel", (1.3, -0.7), 0.0), ("grass", (-2.6, 2.2), 0.0), ("brick", (3.0, -2.9), 0.0),
         ("gravel", (0.45, 1.8), 3.0)]


def test_kernel_equals_xla_reference_per_pair():
    """region 30, iters 8 (the defaults), 18 regions, four photographic pairs
    with shifts up to 3 px (one with 3 DN noise): same flow to 1e-3 px, same
    min eigenvalue to 1e-4 relative.  Measured: ~2e-5 px, ~4e-7."""
    for kind, shift, noise in PAIRS:
        a, b = pair(kind, shift, noise=noise)
        dr, er = _ref(30, 8)(a, b, CENTRES)
        dk, ek = _ker(30, 8)(a, b, CENTRES)
        assert dk.shape == (18, 2) and ek.shape == (18,) and dk.dtype == ek.dtype == jnp.float32
        dd, re = _compare(dk, ek, dr, er)
        print(f"{kind} {shift} noise {noise}: max|d_k - d_xla| = {dd:.2e} px, min_eig rel {re:.2e}")
        assert dd < D_TOL and re < EIG_RTOL


def test_padded_block_load_variant_equals_reference():
    """edge="pad" (frames padded in XLA, pl.ds block loads) computes the same."""
    a, b = pair("grass", (-1.1, 0.6))
    dr, er = _ref(30, 8)(a, b, CENTRES)
    dd, re = _compare(*_ker(30, 8, "pad")(a, b, CENTRES), dr, er)
    assert dd < D_TOL and re < EIG_RTOL


def test_vmap_adds_a_grid_axis_and_matches_per_pair_reference():
    """jax.vmap over 3 pairs: Pallas' batching rule makes it one call on grid
    (3, 18); each pair's result equals the unbatched XLA reference."""
    pairs = [pair(k, s, noise=n) for k, s, n in PAIRS[1:]]
    A = jnp.stack([p[0] for p in pairs])
    B = jnp.stack([p[1] for p in pairs])
    f = jax.vmap(lambda p, c: flow_pallas.lk_level_pallas(p, c, CENTRES, 30, 8, interpret=True))
    calls = [e for e in jax.make_jaxpr(f)(A, B).jaxpr.eqns if e.primitive.name == "pallas_call"]
    assert len(calls) == 1 and tuple(calls[0].params["grid_mapping"].grid) == (3, 18)
    dk, ek = _ker(30, 8, batched=True)(A, B, CENTRES)
    assert dk.shape == (3, 18, 2) and ek.shape == (3, 18)
    for i, (a, b) in enumerate(pairs):
        dd, re = _compare(dk[i], ek[i], *_ref(30, 8)(a, b, CENTRES))
        assert dd < D_TOL and re < EIG_RTOL, (i, dd, re)


def test_kernel_recovers_the_true_shift():
    """Gravel moved by (1.3, -0.7) px: every well-textured region (min_eig >
    10 DN^2/px^2) finds the motion to 0.05 px (measured ~0.02), so the kernel
    computes flow, not merely what a possibly broken reference computes."""
    shift = np.array([1.3, -0.7])
    a, b = pair("gravel", tuple(shift))
    d, e = _ker(30, 8)(a, b, CENTRES)
    good = np.asarray(e) > 10.0
    assert good.sum() >= 12
    err = np.abs(np.asarray(d) - shift)[good]
    print(f"true-shift error: max {err.max():.4f} px over {good.sum()} regions")
    assert err.max() < 0.05
    # and zero motion gives zero flow
    d0, _ = _ker(30, 8)(a, a, CENTRES)
    assert np.abs(np.asarray(d0)).max() < 1e-4


def test_small_region_off_grid_centres_and_clamped_windows():
    """region 12 (16x16 blocks), 3 iterations, centres off the half-pixel grid
    and at the image corners, and an 11 px shift that drives windows into the
    clamped edge of the padded image: still the reference's arithmetic."""
    cen = jnp.asarray([[0.3, 0.7], [187.2, 119.9], [90.25, 60.6], [5.5, 114.1], [150.8, 3.2]], jnp.float32)
    for shift in ((0.7, -1.2), (11.0, -9.5)):
        a, b = pair("gravel", shift, offset=(200.0, 13.0))
        dr, er = _ref(12, 3)(a, b, cen)
        dd, re = _compare(*_ker(12, 3)(a, b, cen), dr, er)
        assert dd < D_TOL and re < EIG_RTOL, (shift, dd, re)


@pytest.mark.parametrize("edge", ["clamp", "pad"])
def test_triton_lowering_builds_without_a_gpu(edge):
    """The non-interpret path lowers to Triton IR for CUDA here (cross-platform
    lowering via jax.export; only the PTX compile needs a GPU), batched too:
    catches non-power-of-two tensors and primitives the Triton lowering lacks.
    The Triton custom call has no serialization guarantee, hence the disabled
    check."""
    export = pytest.importorskip("jax.export")
    f = jax.vmap(lambda p, c: flow_pallas.lk_level_pallas(p, c, CENTRES, 30, 8, edge=edge))
    x = jax.ShapeDtypeStruct((4, H, W), jnp.float32)
    exp = export.export(jax.jit(f), platforms=["cuda"],
                        disabled_checks=[export.DisabledSafetyCheck.custom_call("__gpu$xla.gpu.triton")])(x, x)
    txt = exp.mlir_module()
    assert "xla.gpu.triton" in txt and "grid_x = 18" in txt and "grid_y = 4" in txt


def test_available_is_a_bool_and_false_without_a_gpu():
    ok = flow_pallas.available()
    assert isinstance(ok, bool)
    if jax.default_backend() != "gpu":
        assert not ok


def test_bad_arguments():
    a = jnp.zeros((H, W), jnp.float32)
    with pytest.raises(ValueError):
        flow_pallas.lk_level_pallas(a, a[:-1], CENTRES, 30, 8, interpret=True)
    with pytest.raises(ValueError):
        flow_pallas.lk_level_pallas(a, a, CENTRES, 30, 8, interpret=True, edge="wrap")
