"""GPU probe (not a test): the Pallas region-LK kernel vs the XLA reference.

Run from the repository root: python benchmarks/pallas_lk_probe.py [B ...]
"""
import os
import sys
import time
import traceback

sys.path.insert(0, os.getcwd())

import numpy as np  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

H, W, REGION, ITERS = 120, 188, 30, 8


def say(*a):
    print(*a, flush=True)


def fail(what, e):
    lines = "".join(traceback.format_exception_only(type(e), e)).strip().splitlines()
    say(f"  !! {what} FAILED: " + " | ".join(l[:300] for l in lines[:6]))


say("=" * 72)
say("jax", jax.__version__, "backend", jax.default_backend(), jax.devices())
try:
    import jaxlib
    say("jaxlib", jaxlib.__version__)
except Exception as e:  # noqa: BLE001
    fail("jaxlib version", e)

from estimators import flow  # noqa: E402
from estimators import flow_pallas  # noqa: E402

say("flow_pallas.available():", flow_pallas.available())
CEN = jnp.asarray(flow.region_centres(H, W, REGION))


def make_tile():
    try:
        from harness.world import textures
        t = textures.make("gravel", 1.0)
        say("tile: harness gravel", t.shape)
        return np.asarray(t, np.float32) * 255.0
    except Exception as e:  # noqa: BLE001
        fail("gravel tile (falling back to smoothed noise)", e)
        rng = np.random.default_rng(0)
        n = np.fft.fft2(rng.standard_normal((512, 512)))
        f = np.fft.fftfreq(512)
        g = np.exp(-(f[:, None] ** 2 + f[None, :] ** 2) / (2 * 0.08 ** 2))
        t = np.real(np.fft.ifft2(n * g))
        t = (t - t.min()) / (t.max() - t.min())
        return (t * 255.0).astype(np.float32)


TILE = jnp.asarray(make_tile())


def frames(B, seed=0):
    """B frame pairs sampled (bilinear, wrapped) from the tile at random
    offsets; cur = prev moved by a random shift in [-2, 2] px per axis."""
    k1, k2 = jax.random.split(jax.random.PRNGKey(seed))
    off = jax.random.uniform(k1, (B, 2), jnp.float32, 0.0, 512.0)
    sh = jax.random.uniform(k2, (B, 2), jnp.float32, -2.0, 2.0)
    yy, xx = jnp.mgrid[0:H, 0:W].astype(jnp.float32)

    def one(o, s):
        p = jax.scipy.ndimage.map_coordinates(TILE, [yy + o[1], xx + o[0]], order=1, mode="wrap")
        c = jax.scipy.ndimage.map_coordinates(TILE, [yy + o[1] - s[1], xx + o[0] - s[0]], order=1, mode="wrap")
        return p, c

    p, c = jax.jit(jax.vmap(one))(off, sh)
    return jax.block_until_ready(p), jax.block_until_ready(c), sh


def ref_fn(p, c):
    return flow._lk_level(p, c, CEN, jnp.zeros_like(CEN), REGION, ITERS)


INTERPRET = os.environ.get("PROBE_INTERPRET") == "1"  # only to dry-run this script on a CPU


def ker_fn(edge, nw, ns=1):
    return lambda p, c: flow_pallas.lk_level_pallas(p, c, CEN, REGION, ITERS, edge=edge, num_warps=nw,
                                                    num_stages=ns, interpret=INTERPRET)


def bench(f, args, reps=3):
    t0 = time.perf_counter()
    out = jax.block_until_ready(f(*args))
    first = time.perf_counter() - t0
    best = np.inf
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args))
        best = min(best, time.perf_counter() - t0)
    return out, best, first


VARIANTS = [("clamp", 4), ("clamp", 2), ("clamp", 1), ("clamp", 8), ("pad", 4), ("pad", 2)]

# ---- correctness on a small batch, compiled (Triton) kernel vs XLA --------------------------
say("-" * 72)
say("correctness, B=64, compiled kernel vs jax.vmap(_lk_level)")
try:
    p, c, sh = frames(64, seed=1)
    dr, er = jax.jit(jax.vmap(ref_fn))(p, c)
    good = np.asarray(er) > 10.0
    say(f"  XLA: median |d - true shift| on regions with min_eig>10: "
        f"{np.median(np.abs(np.asarray(dr) - np.asarray(sh)[:, None, :])[good]):.4f} px")
    for edge, nw in VARIANTS[:1] + VARIANTS[4:5]:
        try:
            dk, ek = jax.jit(jax.vmap(ker_fn(edge, nw)))(p, c)
            dd = np.abs(np.asarray(dk) - np.asarray(dr))
            re = np.abs(np.asarray(ek) - np.asarray(er)) / np.maximum(np.abs(np.asarray(er)), 1e-6)
            say(f"  kernel edge={edge} nw={nw}: max|d_k - d_xla| = {np.nanmax(dd):.3e} px "
                f"(finite-only: {np.isfinite(dd).all()}), max rel min_eig diff = {np.nanmax(re):.3e}")
        except Exception as e:  # noqa: BLE001
            fail(f"kernel edge={edge} nw={nw}", e)
    try:
        d1, e1 = jax.jit(ker_fn("clamp", 4))(p[0], c[0])
        say(f"  unbatched call: max|d - d_xla[0]| = {np.abs(np.asarray(d1) - np.asarray(dr[0])).max():.3e}")
    except Exception as e:  # noqa: BLE001
        fail("unbatched kernel call", e)
except Exception as e:  # noqa: BLE001
    fail("correctness section", e)

# ---- throughput --------------------------------------------------------------------------------
sizes = [int(a) for a in sys.argv[1:]] or [4096, 16384]
for B in sizes:
    say("-" * 72)
    say(f"B = {B} frame pairs ({len(CEN)} regions each, region {REGION}, iters {ITERS})")
    try:
        p, c, _ = frames(B, seed=2)
    except Exception as e:  # noqa: BLE001
        fail("frames", e)
        continue
    t_ref, dr = None, None
    try:
        (dr, er), t_ref, first = bench(jax.jit(jax.vmap(ref_fn)), (p, c))
        say(f"  XLA  _lk_level          : {t_ref * 1e3:9.2f} ms  {B / t_ref:12.0f} pairs/s  (first call {first:.1f} s)")
    except Exception as e:  # noqa: BLE001
        fail("XLA reference", e)
    for edge, nw in VARIANTS:
        try:
            (dk, ek), t, first = bench(jax.jit(jax.vmap(ker_fn(edge, nw))), (p, c))
            msg = f"  Pallas edge={edge:5s} nw={nw}: {t * 1e3:9.2f} ms  {B / t:12.0f} pairs/s  (first call {first:.1f} s)"
            if t_ref is not None:
                msg += f"  speedup x{t_ref / t:.2f}"
                dd = np.abs(np.asarray(dk) - np.asarray(dr))
                msg += f"  max|dd|={np.nanmax(dd):.2e} px"
            say(msg)
        except Exception as e:  # noqa: BLE001
            fail(f"Pallas edge={edge} nw={nw}", e)
    del p, c
say("=" * 72)
say("done")
