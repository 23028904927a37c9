"""Optical flow as the seed computes it: region flow, Liang-Barsky filter,
average, quality.  Pure JAX on two grey frames (H, W) in DN (float32, or
uint8 as an 8-bit ADC gives them).

Region flow: the image is cut into a grid of square regions (default 30 px);
each gets one flow vector d (px per frame, image axes: +u right along columns,
+v down along rows) such that cur(x + d) ~ prev(x) over the region:

* ``lk``: iterative Lucas-Kanade (Bouguet's formulation, as in
  cv2.calcOpticalFlowPyrLK): gradients of the previous frame, bilinear
  warping of the current one, ``iters`` Gauss-Newton steps, optionally
  coarse-to-fine over ``levels`` pyramid levels (2x2 box averaging);
* ``sad``: a PX4Flow-style block matcher: sum of absolute differences over
  the region's centre block at integer shifts within +-``search`` px, then a
  parabolic sub-pixel refinement on each axis.

A region is valid when its gradient structure tensor's smaller eigenvalue per
pixel exceeds ``min_eig`` (DN^2/px^2) and its flow stays within ``max_flow``.

A guard (``guard``, not in the seed's pipeline; issue 22) can also flag a region whose
vector is wrong though the region is textured, as past the single-level LK's speed
ceiling, where it under-reads with every region valid:

* ``ncc``: the match score of the region's template in the previous frame against the
  current frame at the found shift, their normalised cross-correlation (PX4Flow's quality
  is a match score of the same kind); flagged below ``guard_ncc_min``;
* ``fb``: the forward-backward check (Kalal et al. 2010, the use of OpenCV's LK in
  tracking): the region is tracked back from where it was found in the current frame, by
  the same LK with the same settings, to the previous one; flagged where the round trip
  misses the start by more than ``guard_fb_max_px``.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from estimators.struct import pytree, static


@pytree
class FlowParams:
    min_eig: jnp.ndarray       # () DN^2/px^2, texture threshold per region
    max_flow_px: jnp.ndarray   # () larger flows are invalid
    lb_k: jnp.ndarray          # () Liang-Barsky bounds: median +- k * 1.4826 * MAD
    lb_min_halfwidth_px: jnp.ndarray  # () bounds never narrower than this
    lb_fixed: jnp.ndarray      # (4,) u_min, u_max, v_min, v_max for fixed bounds
    region_px: int = static(30)
    method: str = static("lk")        # "lk" or "sad"
    iters: int = static(8)
    levels: int = static(1)
    search_px: int = static(4)
    # "auto", "xla", "pallas" or "native": the single-level LK as the Pallas kernel of
    # estimators/flow_pallas.py (Triton on a GPU; the same numbers to 2e-5 px in
    # tests/test_flow_pallas.py, and on an H200 to 2.0e-5 px of XLA's on the gravel photograph, 2.0
    # to 2.8x its speed alone and the full loop 9,573 against 6,786 flight-s/s at batch 16,384,
    # BENCHMARKS.md), or as the C++ kernel of estimators/native (the CPU; tests/test_native.py).
    # "auto": Pallas where flow_pallas.available() (a GPU), native where native.available() (the
    # CPU with a C++ compiler), XLA elsewhere.  Levels > 1 and SAD take the XLA path.
    lk_kernel: str = static("auto")
    lb_mode: jnp.ndarray = np.int32(1)   # () int32 code, LB_MODES index (data, so the modes share one compile)
    lb_bounds: jnp.ndarray = np.int32(0)  # () int32 code, LB_BOUNDS index
    lb_origin: jnp.ndarray = np.int32(0)  # () int32 code, LB_ORIGINS index
    # The region guard (GUARDS; compile-time: "fb" costs a second LK, "ncc" one more window read)
    guard: str = static("none")
    guard_ncc_min: jnp.ndarray = np.float32(0.7)     # () "ncc": a region matching worse than this is flagged
    guard_fb_max_px: jnp.ndarray = np.float32(0.5)   # () "fb": a round trip missing by more is flagged


GUARDS = ("none", "ncc", "fb")


LB_MODES = ("off", "reject", "clip")
LB_BOUNDS = ("robust", "fixed")
LB_ORIGINS = ("zero", "centre")   # where each vector's segment starts: the zero flow, or the box's centre


def lb_codes(mode: str, bounds: str = "robust", origin: str = "zero") -> dict:
    """FlowParams fields for a Liang-Barsky mode, bounds and segment origin given by name."""
    return {"lb_mode": np.int32(LB_MODES.index(mode)), "lb_bounds": np.int32(LB_BOUNDS.index(bounds)),
            "lb_origin": np.int32(LB_ORIGINS.index(origin))}


def region_centres(height: int, width: int, region: int) -> np.ndarray:
    """(n, 2) region centres (col, row), a grid of region x region squares
    centred in the image, one pixel of margin kept for gradients."""
    nx, ny = (width - 2) // region, (height - 2) // region
    x0 = (width - nx * region) / 2.0 + region / 2.0 - 0.5
    y0 = (height - ny * region) / 2.0 + region / 2.0 - 0.5
    cx, cy = np.meshgrid(x0 + region * np.arange(nx), y0 + region * np.arange(ny), indexing="xy")
    return np.stack([cx.ravel(), cy.ravel()], -1).astype(np.float32)


def _bilinear(img, x, y):
    """Sample img (H, W) at float coords (col x, row y), clamped at the border."""
    H, W = img.shape
    x = jnp.clip(x, 0.0, W - 1.0)
    y = jnp.clip(y, 0.0, H - 1.0)
    x0 = jnp.clip(jnp.floor(x).astype(jnp.int32), 0, W - 2)
    y0 = jnp.clip(jnp.floor(y).astype(jnp.int32), 0, H - 2)
    fx, fy = x - x0.astype(x.dtype), y - y0.astype(y.dtype)
    a, b = img[y0, x0], img[y0, x0 + 1]
    c, d = img[y0 + 1, x0], img[y0 + 1, x0 + 1]
    return (1 - fx) * (1 - fy) * a + fx * (1 - fy) * b + (1 - fx) * fy * c + fx * fy * d


def _patch_offsets(region: int):
    o = jnp.arange(region, dtype=jnp.float32) - (region - 1) / 2.0
    ox, oy = jnp.meshgrid(o, o, indexing="xy")
    return ox.ravel(), oy.ravel()


def _region_windows(img_padded, pad: int, centres, region: int, d):
    """Bilinear samples (n, region * region) of each region's pixels shifted
    by that region's own d (n, 2) px: one contiguous (region + 1)^2 window per
    region (a block read, not per-pixel gathers) and four shifted slices of it
    blended with the region's fractional offset.  img_padded: the image with
    `pad` px of edge replication around it, so shifts up to `pad` px sample
    as the border-clamped bilinear of :func:`_bilinear` does."""
    Hp, Wp = img_padded.shape
    base = centres - (region - 1) / 2.0 + d                    # (n, 2) first pixel (x, y)
    i0 = jnp.floor(base)
    f = base - i0
    lim = jnp.asarray([Wp - region - 1, Hp - region - 1], jnp.int32)
    start = jnp.clip(i0.astype(jnp.int32) + pad, 0, lim)
    win = jax.vmap(lambda st: jax.lax.dynamic_slice(img_padded, (st[1], st[0]), (region + 1, region + 1)))(start)
    win = win.astype(jnp.float32)     # frames may be uint8: only the windows are widened
    fx, fy = f[:, 0, None, None], f[:, 1, None, None]
    J = ((1 - fx) * (1 - fy) * win[:, :-1, :-1] + fx * (1 - fy) * win[:, :-1, 1:]
         + (1 - fx) * fy * win[:, 1:, :-1] + fx * fy * win[:, 1:, 1:])
    return J.reshape(J.shape[0], region * region)              # row-major (y, x), as _patch_offsets


def _grid_tiles(img, centres, region: int):
    """The region windows of :func:`_region_windows` at a zero flow, shifted by (0, 0), (+-1, 0) and
    (0, +-1) px, as static slices of img (H, W) where the regions tile a grid: (n, region * region)
    float32 each, in the order ``T, x+1, x-1, y+1, y-1``, or None where they do not (centres not a
    concrete (n, 2) array, not on whole pixels, not a contiguous grid of region-px squares in
    :func:`region_centres`' order, or without a pixel of margin for the shifts).  The same numbers
    as the bilinear windows (a zero fraction blends to the pixel itself) from one slice per shift
    instead of a gather per region and shift (tests/test_flow.py)."""
    if isinstance(centres, jax.core.Tracer):
        return None
    c = np.asarray(centres, np.float64)
    H, W = img.shape
    base = c - (region - 1) / 2.0
    if c.ndim != 2 or not np.array_equal(base, np.round(base)):
        return None
    xs, ys = np.unique(base[:, 0]), np.unique(base[:, 1])
    nx, ny = len(xs), len(ys)
    x0, y0 = int(xs[0]), int(ys[0])
    grid = np.stack(np.meshgrid(x0 + region * np.arange(nx), y0 + region * np.arange(ny), indexing="xy"), -1)
    if (len(c) != nx * ny or not np.array_equal(base, grid.reshape(-1, 2))
            or x0 < 1 or y0 < 1 or x0 + nx * region + 1 > W or y0 + ny * region + 1 > H):
        return None
    img = img.astype(jnp.float32)

    def tiles(dx, dy):
        a = img[y0 + dy: y0 + dy + ny * region, x0 + dx: x0 + dx + nx * region]
        return a.reshape(ny, region, nx, region).transpose(0, 2, 1, 3).reshape(nx * ny, region * region)

    return tiles(0, 0), tiles(1, 0), tiles(-1, 0), tiles(0, 1), tiles(0, -1)


def _lk_level(prev, cur, centres, d0, region, iters, d0_zero=False):
    """One pyramid level of iterative LK. centres (n, 2), d0 (n, 2) initial flow.
    Each region's patch moves as a whole, so every sample is read through
    :func:`_region_windows` (block reads; shifts of more than `pad` px clamp).
    d0_zero: d0 is known to be zero (the template windows then may come from
    :func:`_grid_tiles`)."""
    pad = region
    C = jnp.pad(cur, pad, mode="edge")
    tiles = _grid_tiles(prev, centres, region) if d0_zero else None
    if tiles is None:
        P = jnp.pad(prev, pad, mode="edge")
        at = lambda dx, dy: _region_windows(P, pad, centres, region, d0 * 0 + jnp.asarray([dx, dy], d0.dtype))
        tiles = at(0.0, 0.0), at(1.0, 0.0), at(-1.0, 0.0), at(0.0, 1.0), at(0.0, -1.0)
    centres = jnp.asarray(centres, jnp.float32)
    T, xp, xm, yp, ym = tiles
    Ix = 0.5 * (xp - xm)
    Iy = 0.5 * (yp - ym)
    gxx, gxy, gyy = (Ix * Ix).sum(1), (Ix * Iy).sum(1), (Iy * Iy).sum(1)
    det = gxx * gyy - gxy * gxy
    safe = jnp.where(jnp.abs(det) > 1e-9, det, 1.0)

    def body(d, _):
        J = _region_windows(C, pad, centres, region, d)
        It = J - T
        bx, by = -(Ix * It).sum(1), -(Iy * It).sum(1)
        step = jnp.stack([(gyy * bx - gxy * by) / safe, (gxx * by - gxy * bx) / safe], -1)
        return d + jnp.where((jnp.abs(det) > 1e-9)[:, None], step, 0.0), None

    d, _ = jax.lax.scan(body, d0, None, length=iters)
    tr = gxx + gyy
    min_eig = 0.5 * (tr - jnp.sqrt(jnp.maximum((gxx - gyy) ** 2 + 4 * gxy * gxy, 0.0))) / (region * region)
    return d, min_eig


def _down2(img):
    H, W = img.shape
    img = img[: H // 2 * 2, : W // 2 * 2]
    return 0.25 * (img[0::2, 0::2] + img[1::2, 0::2] + img[0::2, 1::2] + img[1::2, 1::2])


def lucas_kanade(prev, cur, centres, region: int, iters: int, levels: int):
    """Region flow (n, 2) px/frame and the finest level's min eigenvalue per px (n,).
    prev, cur: (H, W) DN, float32 or uint8."""
    if levels > 1:
        prev, cur = prev.astype(jnp.float32), cur.astype(jnp.float32)
    pyr = [(prev, cur)]
    for _ in range(levels - 1):
        pyr.append((_down2(pyr[-1][0]), _down2(pyr[-1][1])))
    d = jnp.zeros(np.shape(centres), jnp.float32)
    min_eig = None
    for lvl in range(levels - 1, -1, -1):
        s = 2.0 ** lvl
        p, c = pyr[lvl]
        cen = (centres + 0.5) / s - 0.5
        d, min_eig = _lk_level(p, c, cen, d, max(4, region // int(s)), iters, d0_zero=lvl == levels - 1)
        if lvl:
            d = d * 2.0
    return d, min_eig


def sad_match(prev, cur, centres, region: int, search: int):
    """PX4Flow-style block matching: (n, 2) flow and the min eigenvalue (n,)."""
    prev, cur = prev.astype(jnp.float32), cur.astype(jnp.float32)
    block = max(4, region - 2 * search)
    ox, oy = _patch_offsets(block)
    X = centres[:, 0:1] + ox[None]
    Y = centres[:, 1:2] + oy[None]
    T = _bilinear(prev, X, Y)
    s = jnp.arange(-search, search + 1, dtype=jnp.float32)
    SX, SY = jnp.meshgrid(s, s, indexing="xy")
    SX, SY = SX.ravel(), SY.ravel()
    J = _bilinear(cur, X[:, None, :] + SX[None, :, None], Y[:, None, :] + SY[None, :, None])  # (n, k, m)
    cost = jnp.abs(J - T[:, None, :]).sum(-1)           # (n, k)
    k = jnp.argmin(cost, axis=1)
    side = 2 * search + 1
    iy, ix = k // side, k % side
    C = cost.reshape(-1, side, side)
    n = jnp.arange(C.shape[0])

    def parabola(cm, c0, cp):
        den = cm - 2 * c0 + cp
        return jnp.where(den > 1e-6, 0.5 * (cm - cp) / jnp.where(den > 1e-6, den, 1.0), 0.0)

    cx0 = C[n, iy, ix]
    sub_x = jnp.where((ix > 0) & (ix < side - 1), parabola(C[n, iy, jnp.maximum(ix - 1, 0)], cx0, C[n, iy, jnp.minimum(ix + 1, side - 1)]), 0.0)
    sub_y = jnp.where((iy > 0) & (iy < side - 1), parabola(C[n, jnp.maximum(iy - 1, 0), ix], cx0, C[n, jnp.minimum(iy + 1, side - 1), ix]), 0.0)
    d = jnp.stack([SX[k] + sub_x, SY[k] + sub_y], -1)
    Ix = 0.5 * (_bilinear(prev, X + 1, Y) - _bilinear(prev, X - 1, Y))
    Iy = 0.5 * (_bilinear(prev, X, Y + 1) - _bilinear(prev, X, Y - 1))
    gxx, gxy, gyy = (Ix * Ix).sum(1), (Ix * Iy).sum(1), (Iy * Iy).sum(1)
    tr = gxx + gyy
    min_eig = 0.5 * (tr - jnp.sqrt(jnp.maximum((gxx - gyy) ** 2 + 4 * gxy * gxy, 0.0))) / ox.shape[0]
    return d, min_eig


def liang_barsky(p0, p1, box):
    """Liang-Barsky clipping of segments p0 -> p1 (n, 2) against box
    (u_min, u_max, v_min, v_max).  Returns (t0, t1, visible): the part
    p0 + t (p1 - p0), t in [t0, t1], lies in the box."""
    d = p1 - p0
    p = jnp.stack([-d[:, 0], d[:, 0], -d[:, 1], d[:, 1]], -1)                       # (n, 4)
    q = jnp.stack([p0[:, 0] - box[0], box[1] - p0[:, 0], p0[:, 1] - box[2], box[3] - p0[:, 1]], -1)
    par = jnp.abs(p) < 1e-12
    r = q / jnp.where(par, 1.0, p)
    outside_parallel = jnp.any(par & (q < 0), -1)
    t0 = jnp.max(jnp.where(~par & (p < 0), r, 0.0), -1)
    t1 = jnp.min(jnp.where(~par & (p > 0), r, 1.0), -1)
    visible = (t0 <= t1) & ~outside_parallel
    return t0, t1, visible


def _weighted_median(x, w):
    """Median of x (n,) over the entries with w > 0 (NaN-free; 0 if none)."""
    big = jnp.where(w > 0, x, jnp.inf)
    xs = jnp.sort(big)
    cnt = jnp.sum(w > 0)
    lo = xs[jnp.maximum((cnt - 1) // 2, 0)]
    hi = xs[jnp.maximum(cnt // 2, 0)]
    return jnp.where(cnt > 0, 0.5 * (lo + hi), 0.0)


def lb_box(d, valid, p: FlowParams):
    """The Liang-Barsky filter's bounds (u_min, u_max, v_min, v_max) px/frame
    for region vectors d (n, 2) and their validity (n,): median +- k * 1.4826
    * MAD of the valid vectors per axis (``robust``), or the fixed box."""
    w = valid.astype(d.dtype)
    med = jnp.stack([_weighted_median(d[:, 0], w), _weighted_median(d[:, 1], w)])
    mad = jnp.stack([_weighted_median(jnp.abs(d[:, 0] - med[0]), w), _weighted_median(jnp.abs(d[:, 1] - med[1]), w)])
    half = jnp.maximum(p.lb_k * 1.4826 * mad, p.lb_min_halfwidth_px)
    robust = jnp.stack([med[0] - half[0], med[0] + half[0], med[1] - half[1], med[1] + half[1]])
    return jnp.where(p.lb_bounds == LB_BOUNDS.index("robust"), robust, p.lb_fixed)


def lb_filter(d, valid, p: FlowParams):
    """The seed's spatial filter.  Bounds: median +- k * 1.4826 * MAD of the
    valid vectors per axis (``robust``) or fixed.  Each vector Q = (u, v) is a
    segment clipped with Liang-Barsky against the box.  Where it starts
    (p.lb_origin):

    * ``zero``, the seed's words ("a flow vector Q with components (u, v) ...
      the algorithm parameterizes the vector"): the segment t Q, t in [0, 1],
      from the zero flow.  When the box does not hold the zero flow (the
      vehicle moving), the segment enters it at t0 > 0; one that never
      reaches the box, or passes it, is not visible;
    * ``centre``: from the box's centre, which is always inside (t0 = 0).

    ``clip`` keeps the clipped tip (the segment's exit, t1 Q) of the visible
    segments and drops the others; ``reject`` keeps only the vectors whose
    tip is in the box (for either origin a point-in-box test); ``off`` keeps
    all.  Mode, bounds and origin are data (p.lb_mode, p.lb_bounds,
    p.lb_origin codes): every one is computed and one selected.  Returns
    (vectors (n, 2), kept (n,))."""
    box = lb_box(d, valid, p)
    centre = jnp.stack([0.5 * (box[0] + box[1]), 0.5 * (box[2] + box[3])])
    origin = jnp.where(p.lb_origin == LB_ORIGINS.index("centre"), centre, jnp.zeros_like(centre))
    p0 = jnp.broadcast_to(origin, d.shape)
    _, t1, vis = liang_barsky(p0, d, box)
    inside = vis & (t1 >= 1.0 - 1e-6)
    clip = p.lb_mode == LB_MODES.index("clip")
    vec = jnp.where(clip, p0 + jnp.clip(t1, 0.0, 1.0)[:, None] * (d - p0), d)
    kept = jnp.where(p.lb_mode == LB_MODES.index("reject"), valid & inside, jnp.where(clip, valid & vis, valid))
    return vec, kept


def match_ncc(prev, cur, centres, region: int, d):
    """Each region's match score (n,) in [-1, 1]: the normalised cross-correlation of its
    template (prev at its own pixels) with cur at those pixels shifted by its vector d (n, 2)
    px (bilinear, as the LK samples it).  1 for a perfect match up to gain and offset; about
    0 for an unrelated patch of a random texture; 0 where either window is flat."""
    c = jnp.asarray(centres, jnp.float32)
    T = _region_windows(jnp.pad(prev, region, mode="edge"), region, c, region, jnp.zeros_like(d))
    J = _region_windows(jnp.pad(cur, region, mode="edge"), region, c, region, d)
    T = T - T.mean(1, keepdims=True)
    J = J - J.mean(1, keepdims=True)
    den = jnp.sqrt((T * T).sum(1) * (J * J).sum(1))
    return jnp.where(den > 1e-6, (T * J).sum(1) / jnp.maximum(den, 1e-6), 0.0)


def forward_backward_px(prev, cur, centres, d, region: int, iters: int, levels: int):
    """Each region's forward-backward error (n,) px: its template tracked back from where the
    forward LK found it in cur (centres + d) to prev, by :func:`lucas_kanade` with the same
    settings, starting from a zero flow (as OpenCV's LK starts without an initial guess);
    the distance by which the round trip misses the start, |d + d_back|."""
    back, _ = lucas_kanade(cur, prev, jnp.asarray(centres, jnp.float32) + d, region, iters, levels)
    return jnp.linalg.norm(d + back, axis=-1)


def guard_ok(prev, cur, centres, d, p: FlowParams):
    """(statistic (n,), ok (n,) bool) of p.guard for region vectors d (n, 2): the match score
    (``ncc``, ok at or above p.guard_ncc_min), the forward-backward error in px (``fb``, ok at
    or below p.guard_fb_max_px), or zeros and all ok (``none``)."""
    if p.guard == "ncc":
        s = match_ncc(prev, cur, centres, p.region_px, d)
        return s, s >= p.guard_ncc_min
    if p.guard == "fb":
        s = forward_backward_px(prev, cur, centres, d, p.region_px, p.iters, p.levels)
        return s, s <= p.guard_fb_max_px
    if p.guard != "none":
        raise ValueError(f"flow.guard {p.guard!r}: not one of {GUARDS}")
    z = jnp.zeros(d.shape[0], jnp.float32)
    return z, z == 0


def lk_kernel_of(p: FlowParams) -> str:
    """p.lk_kernel with "auto" resolved: "pallas" where flow_pallas.available() (a GPU), "native"
    where native.available() (the CPU with a C++ compiler), else "xla"."""
    if p.lk_kernel != "auto":
        return p.lk_kernel
    from estimators import flow_pallas, native
    return "pallas" if flow_pallas.available() else "native" if native.available() else "xla"


def region_flow(prev, cur, p: FlowParams):
    """Each region's dominant vector and whether it is usable before the
    Liang-Barsky filter: (d (n, 2) px/frame, valid (n,): finite, textured
    (min eigenvalue above p.min_eig), within p.max_flow_px and, with a guard
    (p.guard), passing it: :func:`guard_ok`)."""
    H, W = prev.shape
    centres = region_centres(H, W, p.region_px)     # numpy: static (estimators.flow._grid_tiles)
    kernel = lk_kernel_of(p)
    if p.method == "lk" and kernel == "pallas" and p.levels == 1:
        from estimators import flow_pallas
        d, min_eig = flow_pallas.lk_level_pallas(prev, cur, jnp.asarray(centres), p.region_px, p.iters)
    elif p.method == "lk" and kernel == "native" and p.levels == 1:
        from estimators import native
        d, min_eig = native.region_lk(prev, cur, centres, p.region_px, p.iters)
    elif p.method == "lk":
        d, min_eig = lucas_kanade(prev, cur, centres, p.region_px, p.iters, p.levels)
    else:
        d, min_eig = sad_match(prev, cur, centres, p.region_px, p.search_px)
    finite = jnp.all(jnp.isfinite(d), -1)
    d = jnp.where(finite[:, None], d, 0.0)
    valid = finite & (min_eig > p.min_eig) & (jnp.linalg.norm(d, axis=-1) <= p.max_flow_px)
    if p.guard != "none":
        valid = valid & guard_ok(prev, cur, centres, d, p)[1]
    return d, valid


def frame_flow(prev, cur, p: FlowParams):
    """The flow sensor's output for one frame pair: (flow_px (2,), quality (),
    n_valid (), region vectors (n, 2), kept mask (n,)).  Quality in [0, 1] is
    the fraction of regions that are textured, in range and kept."""
    d, valid = region_flow(prev, cur, p)
    return sensor_output(d, valid, p)


def sensor_output(d, valid, p: FlowParams):
    """From region vectors d (n, 2) px/frame and their validity (n,) (from
    :func:`region_flow`, or OpenCV's LK in the reference engine) to the flow
    sensor's output, as :func:`frame_flow` returns it."""
    vec, kept = lb_filter(d, valid, p)
    n_kept = kept.sum().astype(d.dtype)
    mean = jnp.where(kept[:, None], vec, 0.0).sum(0) / jnp.maximum(n_kept, 1.0)
    quality = n_kept / d.shape[0]
    return mean, quality, n_kept, vec, kept
