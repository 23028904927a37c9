"""The flow stage alone on the CPU, XLA's LK against OpenCV's through a callback (issue 21's CPU item).

At the paper table's indoor camera (batch B, N frame pairs in one jitted scan, compile apart), per
frame pair:

* ``xla``: ``estimators.flow.region_flow``, the engine's LK, vmapped;
* ``opencv``: a batched ``jax.pure_callback`` of the reference engine's ``region_flow``
  (``cv2.calcOpticalFlowPyrLK`` at the region centres and its per-region minimum eigenvalue in
  numpy), one rollout after another on one thread;
* ``opencv_lk_only``: the callback with OpenCV's LK alone (no texture test): what the LK itself
  costs through a callback;
* ``opencv_fast``: a complete one: OpenCV's LK and the same texture test in OpenCV's float32
  (``cv2.filter2D`` central differences, ``cv2.integral`` window sums, four reads per region),
  the batch spread over the cores by a thread pool (OpenCV releases the GIL).

It also prints how far the two routes' region vectors are apart on the frame pair flown.

    python benchmarks/flow_callback.py --batch 32 --pairs 100
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--pairs", type=int, default=100)
    a = ap.parse_args(argv)
    import cv2
    import jax
    import jax.numpy as jnp
    import numpy as np
    jax.config.update("jax_numpy_dtype_promotion", "strict")
    import bench
    from estimators import flow as est_flow
    from harness.engine import reference
    B, N = a.batch, a.pairs
    sc = bench._load([f"rollouts={B}", "sim.duration_s=2", "flight.hold_start_s=1.0", "camera.rate_hz=100"]).spec
    eng, p, _ = bench._inputs(sc, B)
    H, W = eng.static.cam_shape
    p1 = jax.tree_util.tree_map(lambda x: x[0], p)
    fp = p1.flow
    ref = reference.ReferenceEngine(eng.static)
    centres = est_flow.region_centres(H, W, fp.region_px).astype(np.float32).reshape(-1, 1, 2)
    n = len(centres)
    # a smooth random texture and its shift by 0 to 2 px (row) and 1 px (column), per rollout
    rng = np.random.default_rng(0)
    base = cv2.GaussianBlur(rng.uniform(0, 255, (H + 8, W + 8)).astype(np.float32), (0, 0), 1.5)
    prev = jnp.asarray(np.stack([base[4:4 + H, 4:4 + W]] * B))
    cur = jnp.asarray(np.stack([base[4 + i % 3:4 + i % 3 + H, 3:3 + W] for i in range(B)]))

    def lk_only(x, y):
        a8, b8 = (np.clip(np.round(z), 0, 255).astype(np.uint8) for z in (x, y))
        r = fp.region_px
        nxt, st, _ = cv2.calcOpticalFlowPyrLK(a8, b8, centres, None, winSize=(r, r), maxLevel=fp.levels - 1,
                                              criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, fp.iters, 1e-3))
        return (nxt - centres).reshape(-1, 2), st.ravel() == 1

    r = fp.region_px
    h = (r - 1) / 2.0
    x0 = np.round(centres[:, 0, 0] - h).astype(int)
    y0 = np.round(centres[:, 0, 1] - h).astype(int)

    def box(S):   # each region's window sum from an integral image S (H + 1, W + 1)
        return S[y0 + r, x0 + r] - S[y0, x0 + r] - S[y0 + r, x0] + S[y0, x0]

    KX = np.array([[-0.5, 0.0, 0.5]], np.float32)

    def fast(x, y):
        d, ok = lk_only(x, y)
        img = np.asarray(x, np.float32)
        gx = cv2.filter2D(img, -1, KX, borderType=cv2.BORDER_CONSTANT)
        gy = cv2.filter2D(img, -1, KX.T, borderType=cv2.BORDER_CONSTANT)
        gx[:, 0] = gx[:, -1] = 0.0
        gy[0, :] = gy[-1, :] = 0.0
        sa, sb, sc = (box(cv2.integral(g, sdepth=cv2.CV_64F)) for g in (cv2.multiply(gx, gx), cv2.multiply(gx, gy),
                                                                       cv2.multiply(gy, gy)))
        min_eig = 0.5 * (sa + sc - np.sqrt(np.maximum((sa - sc) ** 2 + 4 * sb * sb, 0.0))) / (r * r)
        finite = np.all(np.isfinite(d), -1)
        d = np.where(finite[:, None], d, 0.0).astype(np.float32)
        return d, ok & finite & (min_eig > float(fp.min_eig)) & (np.linalg.norm(d, axis=-1) <= float(fp.max_flow_px))

    from concurrent.futures import ThreadPoolExecutor
    pool = ThreadPoolExecutor(len(os.sched_getaffinity(0)))

    def batched(one, threads=False):
        def f(x, y):
            x, y = np.asarray(x), np.asarray(y)
            lead = x.shape[:-2]
            pairs = list(zip(x.reshape((-1, H, W)), y.reshape((-1, H, W))))
            out = list(pool.map(lambda uv: one(*uv), pairs)) if threads else [one(u, v) for u, v in pairs]
            return (np.stack([o[0] for o in out]).reshape(lead + (n, 2)).astype(np.float32),
                    np.stack([o[1] for o in out]).reshape(lead + (n,)))
        shapes = (jax.ShapeDtypeStruct((n, 2), jnp.float32), jax.ShapeDtypeStruct((n,), jnp.bool_))
        return lambda x, y: jax.pure_callback(f, shapes, x, y, vmap_method="broadcast_all")

    routes = {"xla": lambda x, y: est_flow.region_flow(x, y, fp),
              "opencv": batched(lambda x, y: ref.region_flow(x, y, p1)),
              "opencv_lk_only": batched(lk_only), "opencv_fast": batched(fast, threads=True)}
    res = {"batch": B, "pairs": N, "image": [H, W], "regions": n}
    for name, f in routes.items():
        vf = jax.vmap(f)

        @jax.jit
        def loop(prev, cur):
            def body(c, _):
                d, v = vf(prev + c, cur)    # c stays 0: the pair is the same, the scan cannot hoist it
                return c + 0.0 * jnp.sum(d), jnp.sum(v)
            return jax.lax.scan(body, jnp.zeros((), jnp.float32), jnp.arange(N))
        t0 = time.perf_counter()
        c = loop.lower(prev, cur).compile()
        t1 = time.perf_counter()
        runs = []
        for _ in range(3):
            t = time.perf_counter()
            jax.block_until_ready(c(prev, cur))
            runs.append(time.perf_counter() - t)
        res[name] = {"compile_s": round(t1 - t0, 2), "ms_per_pair": round(min(runs) / (N * B) * 1e3, 3)}
    d1, v1 = jax.jit(jax.vmap(routes["xla"]))(prev, cur)
    d2, v2 = jax.jit(jax.vmap(routes["opencv"]))(prev, cur)
    d3, v3 = jax.jit(jax.vmap(routes["opencv_fast"]))(prev, cur)
    res["max_abs_region_diff_px"] = float(jnp.max(jnp.abs(d1 - d2)))
    res["valid_agree"] = float(jnp.mean(v1 == v2))
    res["fast_vectors_equal_opencv"] = bool(jnp.all(d3 == d2))
    res["fast_valid_agree_opencv"] = float(jnp.mean(v3 == v2))
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
