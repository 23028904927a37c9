"""Cold compile time and throughput of one closed-loop program (issue 21's CPU item).

One program of the paper table's indoor row (the bench's scenario) at a batch,
flight length and camera rate: lowering and XLA compile timed with a fresh
persistent cache, then the run, ``--runs`` times (the first may pay one-time
costs), and a checksum of the rollouts (to check that a change of how the
program compiles left what it computes alone):

    python benchmarks/compile_time.py --batch 32 --duration 4 --camera-hz 100

``--devices N`` shards the batch over N CPU devices, as a sweep does on a host of N devices; the
printed ``digest`` covers every output leaf's bytes (two programs computing the same bits print
the same digest).

``--threefry rolled`` puts JAX's own CPU lowering of the threefry hash back (a ``while`` loop per
draw) in place of the engine's straight-line one (harness/engine/sim.py), for a side-by-side run.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))


def _digest(tree) -> str:
    import hashlib
    import jax
    import numpy as np
    h = hashlib.sha256()
    for leaf in jax.tree_util.tree_leaves(tree):
        h.update(np.ascontiguousarray(np.asarray(leaf)).tobytes())
    return h.hexdigest()[:16]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--duration", type=float, default=4.0)
    ap.add_argument("--camera-hz", type=int, default=100)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--threefry", choices=("straight", "rolled"), default="straight")
    ap.add_argument("--devices", type=int, default=1,
                    help="CPU devices (jax_num_cpu_devices); the rollout axis is sharded over them as a sweep does")
    a = ap.parse_args(argv)
    import jax
    if a.devices > 1:
        jax.config.update("jax_num_cpu_devices", a.devices)
    import jax.numpy as jnp
    jax.config.update("jax_compilation_cache_dir", tempfile.mkdtemp(prefix="compile-time-"))
    jax.config.update("jax_numpy_dtype_promotion", "strict")
    import bench
    from harness.engine import sim
    if a.threefry == "rolled":     # JAX's own CPU rule back in place of the engine's
        assert sim.threefry_straight_line_on_cpu(straight=False)
    sc = bench._load([f"rollouts={a.batch}", f"sim.duration_s={a.duration}", "flight.hold_start_s=1.0",
                      f"camera.rate_hz={a.camera_hz}"]).spec
    eng, p, bank = bench._inputs(sc, a.batch)
    from harness.experiment import runner
    p, bank = runner._shard(p, bank)          # over the CPU devices (a no-op on one), as a sweep's batch
    idx = jnp.zeros(0, jnp.int32)
    t0 = time.perf_counter()
    lowered = sim.Engine.run.lower(eng, p, bank, idx)
    t1 = time.perf_counter()
    compiled = lowered.compile()
    t2 = time.perf_counter()
    runs, out = [], None
    for _ in range(a.runs):
        t = time.perf_counter()
        out = compiled(p, bank, idx)
        jax.block_until_ready(out)
        runs.append(time.perf_counter() - t)
    st = out[0]
    print(json.dumps({"xla_flags": os.environ.get("XLA_FLAGS", ""), "threefry": a.threefry,
                      "devices": jax.local_device_count(), "batch": a.batch,
                      "duration_s": a.duration, "camera_hz": a.camera_hz, "lower_s": round(t1 - t0, 2),
                      "compile_s": round(t2 - t1, 2), "runs_s": [round(r, 3) for r in runs],
                      "flight_s_per_s": [round(a.batch * a.duration / r, 2) for r in runs],
                      # the same rollouts either way: a checksum of every rollout's summed position error
                      "pos_err_sum_m": float(jnp.sum(st.metrics.pos_err_sum)),
                      # and a digest of every output leaf's bytes (bit-for-bit the same program result)
                      "digest": _digest(out),
                      "cores": len(os.sched_getaffinity(0))}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
