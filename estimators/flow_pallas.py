"""Region Lucas-Kanade flow (one pyramid level) as a Pallas kernel.

What it computes
----------------
Exactly :func:`estimators.flow._lk_level` with a zero initial flow, for one
frame pair: for each region centre, the region x region patch of ``prev``
(edge-replicated beyond the border, as ``jnp.pad(.., region, mode="edge")``),
its central-difference gradients (each gradient window read through the same
bilinear window blend as the reference, with its own clamped window start),
the 2x2 structure tensor, ``iters`` Gauss-Newton steps on the bilinearly
warped ``cur`` (the step taken only where ``abs(det) > 1e-9``) and the
structure tensor's smaller eigenvalue per pixel.  Same formulas, same
operation order; only the sums' reduction order differs (a tree over the
masked power-of-two block instead of XLA's reduce).

Memory plan (one program per (frame pair, region); grid (n,), and ``jax.vmap``
adds a leading grid axis through Pallas' batching rule, so a batch runs as
one launch on grid (B, n))
----------------------------------------------------------------------------
* Inputs: the two frames (H, W) float32 as they are (the whole frame is the
  block; nothing is padded or copied in HBM), and ``centres - (region-1)/2``
  (n, 2) float32.  The edge replication is done by clamping the row/column
  indices of each load (``edge="clamp"``, default) -- the exact equivalent of
  reading the padded image.  ``edge="pad"`` instead pads the frames in XLA
  (``pad = region`` px of edge replication, plus ``bs - region`` px so a block
  never leaves the array) and reads contiguous ``pl.ds`` blocks.
* Once per program: 5 prev windows (T and the +-1 px windows for Ix, Iy), each
  the blend of 4 (bs, bs) loads at offsets (0|1, 0|1) from its start, i.e. 20
  block loads of one ~33 x 33 px neighbourhood (after the first, L1/L2 hits);
  T, Ix, Iy (bs, bs) stay in registers with the three tensor sums and det.
* Per iteration: 4 (bs, bs) loads of cur at the window's integer start (data
  dependent: floor of base + d, clamped to the padded image), the bilinear
  blend, two masked reductions, the 2x2 solve on scalars.
* Output: one (n, 4) float32 row per program [dx, dy, min_eig, 0], split
  outside.  Block shape: bs = next power of two >= region (32 for 30 px),
  the region x region part selected by an iota mask (rows/cols < region);
  every in-kernel tensor is (bs, bs), (bs,) or (4,) -- powers of two, as the
  Triton lowering requires.

Limits
------
* One pyramid level (``levels=1``); a pyramid would call this per level with
  a nonzero d0, which is not implemented (d0 is always 0).
* ``region`` >= 1; the block is next_pow2(region) square, so 30 px regions
  waste 12% of the lanes and 33 px would use 64 x 64 blocks (4x the work).
* Shifts larger than ``pad = region`` px clamp the window start, as in the
  reference.  Frames must be float32 and 2-D; centres (n, 2) float32.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import lax
from jax.experimental import pallas as pl


def available() -> bool:
    """True when the default backend is a GPU and the Pallas Triton lowering
    imports (so ``lk_level_pallas(..., interpret=False)`` can compile)."""
    try:
        if jax.default_backend() != "gpu":
            return False
        from jax.experimental.pallas import triton as pltriton  # noqa: F401
        pltriton.CompilerParams  # noqa: B018
        return True
    except Exception:  # noqa: BLE001 - any failure means "not available"
        return False


def _next_pow2(n: int) -> int:
    p = 1
    while p < n:
        p *= 2
    return p


def _kernel(b0_ref, prev_ref, cur_ref, out_ref, *, region, iters, bs, pad, H, W, edge):
    """One region of one frame pair.  b0_ref (n, 2) window base (x, y) at d = 0
    in image px; prev_ref, cur_ref the frames (H, W) (edge="clamp") or the
    padded frames (edge="pad"); out_ref (n, 4)."""
    r = pl.program_id(0)
    bx0 = b0_ref[r, 0]
    by0 = b0_ref[r, 1]
    Hp, Wp = H + 2 * pad, W + 2 * pad
    lim_x, lim_y = Wp - region - 1, Hp - region - 1          # as _region_windows' lim
    k = lax.broadcasted_iota(jnp.int32, (bs,), 0)
    ii = lax.broadcasted_iota(jnp.int32, (bs, bs), 0)
    jj = lax.broadcasted_iota(jnp.int32, (bs, bs), 1)
    inside = (ii < region) & (jj < region)

    def window(ref, bx, by):
        """_region_windows for one region at base (bx, by): a (bs, bs) block,
        valid in its top-left region x region part."""
        ix0, iy0 = jnp.floor(bx), jnp.floor(by)
        fx, fy = bx - ix0, by - iy0
        sx = jnp.clip(ix0.astype(jnp.int32) + pad, 0, lim_x)   # window start in the padded image
        sy = jnp.clip(iy0.astype(jnp.int32) + pad, 0, lim_y)
        if edge == "clamp":
            # padded[p] == img[clip(p - pad, 0, size - 1)]: the edge padding as index arithmetic
            r0 = jnp.clip(sy - pad + k, 0, H - 1)
            r1 = jnp.clip(sy - pad + 1 + k, 0, H - 1)
            c0 = jnp.clip(sx - pad + k, 0, W - 1)
            c1 = jnp.clip(sx - pad + 1 + k, 0, W - 1)
            R0, R1 = jnp.broadcast_to(r0[:, None], (bs, bs)), jnp.broadcast_to(r1[:, None], (bs, bs))
            C0, C1 = jnp.broadcast_to(c0[None, :], (bs, bs)), jnp.broadcast_to(c1[None, :], (bs, bs))
            a, b = ref[R0, C0], ref[R0, C1]
            c, d = ref[R1, C0], ref[R1, C1]
        else:
            a, b = ref[pl.ds(sy, bs), pl.ds(sx, bs)], ref[pl.ds(sy, bs), pl.ds(sx + 1, bs)]
            c, d = ref[pl.ds(sy + 1, bs), pl.ds(sx, bs)], ref[pl.ds(sy + 1, bs), pl.ds(sx + 1, bs)]
        return (1 - fx) * (1 - fy) * a + fx * (1 - fy) * b + (1 - fx) * fy * c + fx * fy * d

    zero = jnp.float32(0.0)
    T = jnp.where(inside, window(prev_ref, bx0, by0), zero)
    Ix = jnp.where(inside, 0.5 * (window(prev_ref, bx0 + 1.0, by0) - window(prev_ref, bx0 - 1.0, by0)), zero)
    Iy = jnp.where(inside, 0.5 * (window(prev_ref, bx0, by0 + 1.0) - window(prev_ref, bx0, by0 - 1.0)), zero)
    gxx, gxy, gyy = jnp.sum(Ix * Ix), jnp.sum(Ix * Iy), jnp.sum(Iy * Iy)
    det = gxx * gyy - gxy * gxy
    ok = jnp.abs(det) > 1e-9
    safe = jnp.where(ok, det, jnp.float32(1.0))

    def body(_, d):
        dx, dy = d
        J = window(cur_ref, bx0 + dx, by0 + dy)
        It = jnp.where(inside, J - T, zero)
        bx, by = -jnp.sum(Ix * It), -jnp.sum(Iy * It)
        sx = (gyy * bx - gxy * by) / safe
        sy = (gxx * by - gxy * bx) / safe
        return dx + jnp.where(ok, sx, zero), dy + jnp.where(ok, sy, zero)

    dx, dy = lax.fori_loop(0, iters, body, (zero, zero))
    tr = gxx + gyy
    min_eig = 0.5 * (tr - jnp.sqrt(jnp.maximum((gxx - gyy) ** 2 + 4 * gxy * gxy, zero))) / (region * region)
    q = lax.broadcasted_iota(jnp.int32, (4,), 0)
    out_ref[r, :] = jnp.where(q == 0, dx, jnp.where(q == 1, dy, jnp.where(q == 2, min_eig, zero)))


@functools.lru_cache(maxsize=None)
def _call(n, H, W, region, iters, interpret, edge, num_warps, num_stages):
    bs = _next_pow2(region)
    pad = region
    kern = functools.partial(_kernel, region=region, iters=iters, bs=bs, pad=pad, H=H, W=W, edge=edge)
    kw = {}
    if not interpret:
        from jax.experimental.pallas import triton as pltriton
        kw["compiler_params"] = pltriton.CompilerParams(num_warps=num_warps, num_stages=num_stages)
    return pl.pallas_call(
        kern,
        out_shape=jax.ShapeDtypeStruct((n, 4), jnp.float32),
        grid=(n,),
        interpret=interpret,
        name="lk_level",
        **kw,
    )


def lk_level_pallas(prev, cur, centres, region: int, iters: int, *, interpret: bool = False,
                    edge: str = "clamp", num_warps: int = 4, num_stages: int = 1):
    """One level of region LK from d0 = 0: (d (n, 2) px, min_eig (n,)), as
    ``estimators.flow._lk_level(prev, cur, centres, zeros_like(centres),
    region, iters)``.  prev, cur (H, W) float32 DN; centres (n, 2) (col, row).
    ``interpret=True`` runs the kernel in Pallas' interpreter (any backend);
    otherwise it compiles with the Triton lowering (GPU).  ``edge``: "clamp"
    (index clamping on the raw frames) or "pad" (frames padded in XLA, block
    loads).  vmap over frame pairs (and centres) is supported."""
    if edge not in ("clamp", "pad"):
        raise ValueError(f"edge must be 'clamp' or 'pad', not {edge!r}")
    region, iters = int(region), int(iters)
    if region < 1 or iters < 0:
        raise ValueError(f"region must be >= 1 and iters >= 0 (got {region}, {iters})")
    prev = jnp.asarray(prev, jnp.float32)
    cur = jnp.asarray(cur, jnp.float32)
    centres = jnp.asarray(centres, jnp.float32)
    if prev.ndim != 2 or prev.shape != cur.shape or centres.ndim != 2 or centres.shape[1] != 2:
        raise ValueError(f"expected prev, cur (H, W) and centres (n, 2); got {prev.shape}, {cur.shape}, {centres.shape}")
    H, W = prev.shape
    n = centres.shape[0]
    b0 = centres - (region - 1) / 2.0                          # the reference's base at d = 0
    if edge == "pad":
        extra = _next_pow2(region) - region                    # keeps every (bs, bs) block in bounds
        spec = ((region, region + extra), (region, region + extra))
        prev, cur = jnp.pad(prev, spec, mode="edge"), jnp.pad(cur, spec, mode="edge")
    out = _call(n, H, W, region, iters, bool(interpret), edge, int(num_warps), int(num_stages))(b0, prev, cur)
    return out[:, :2], out[:, 2]
