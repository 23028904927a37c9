"""What one physics tick of the CPU closed loop costs, by ablation (issue 21's CPU item).

The paper table's indoor row (the bench's scenario, 50 Hz camera) at a batch: the closed loop's
tick (`Engine.step`: sensors, estimators, control, wind, the MJX step, failure checks and metrics)
scanned over one simulated second without the camera, compiled in this process, best of four runs.
The estimator step's parts are taken out one at a time:

* ``full``: the tick as the closed loop runs it (the EKF skipped where no rollout flies it, the
  flow updates on a period's first tick only: estimators/pipeline.step's ekf_on and frame_tick);
* ``masked``: every update computed and masked (ekf_on and frame_tick both True, as before they
  existed);
* ``no_ekf``: the EKF's predict and updates gone; ``no_chain``: the seed's flow chain gone;
  ``no_est``: both.

Ablations change what is computed (their rollouts are not the engine's); only the times mean
anything.

    python benchmarks/tick_ablation.py full masked no_ekf no_chain no_est --batch 32
prints one line per ablation: compile s and the best ms per tick of the batch.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _one(variant: str, batch: int) -> dict:
    sys.path.insert(0, str(ROOT))
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import time
    import jax
    import jax.numpy as jnp
    jax.config.update("jax_numpy_dtype_promotion", "strict")
    import bench
    from estimators import ekf, horizontal, pipeline
    from harness.engine import sim
    if variant == "masked":
        step = pipeline.step
        pipeline.step = lambda s, m, p, frame_tick=True, ekf_on=True: step(s, m, p)
    if variant in ("no_ekf", "no_est"):
        ekf.predict = ekf.update_range = ekf.update_flow = lambda s, *a, **k: s
    if variant in ("no_chain", "no_est"):
        horizontal.paper_step = lambda hs, fs, *a, **k: (hs, fs, jnp.array(False))
    sc = bench._load([f"rollouts={batch}", "sim.duration_s=2", "flight.hold_start_s=1.0", "camera.rate_hz=50"]).spec
    eng, p, _ = bench._inputs(sc, batch)
    n = eng.static.n_steps // 2                   # one simulated second of ticks
    ekf_on = jnp.any(p.est.variant.horizontal == pipeline.HORIZONTAL.index("ekf"))
    vstep = jax.vmap(eng.step, in_axes=(0, None, 0, None))

    @jax.jit
    def run(p):
        s = jax.vmap(eng.init)(p)
        return jax.lax.scan(lambda s, k: (vstep(s, k, p, ekf_on), None), s, jnp.arange(n))[0]

    t0 = time.perf_counter()
    c = run.lower(p).compile()
    comp = time.perf_counter() - t0
    runs = []
    for _ in range(4):
        t0 = time.perf_counter()
        jax.block_until_ready(c(p))
        runs.append(time.perf_counter() - t0)
    return {"ablation": variant, "batch": batch, "ticks": n, "compile_s": round(comp, 1),
            "ms_per_tick": round(min(runs) / n * 1e3, 4), "runs_s": [round(r, 3) for r in runs]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("ablations", nargs="+", choices=("full", "masked", "no_ekf", "no_chain", "no_est"))
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--one", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.one:
        print(json.dumps(_one(a.one, a.batch)), flush=True)
        return 0
    for v in a.ablations:      # each in its own process: the ablations patch modules
        out = subprocess.run([sys.executable, __file__, v, "--one", v, "--batch", str(a.batch)],
                             capture_output=True, text=True, cwd=ROOT)
        if out.returncode:
            print(out.stderr[-2000:], file=sys.stderr)
            return 1
        print(out.stdout.strip().splitlines()[-1], flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
