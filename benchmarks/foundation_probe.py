"""Throughput probe of the foundation loop (physics, IMU, sonar, estimators, control;
no camera yet): hover scenario, 30 s flights, batch sizes from argv.

    python benchmarks/foundation_probe.py 64 1024 8192 32768

Not a test; the full benchmark (make bench) is a later issue."""
import time, sys, json
import jax
import jax.numpy as jnp
print("devices", jax.devices(), "jax", jax.__version__, flush=True)
from harness.scenario import config
from harness.engine import params
from harness.experiment import runner
from reports import summary
for n in [int(x) for x in sys.argv[1:]]:
    sc, raw = config.load("scenarios/hover.toml", [f"rollouts={n}", "output.trace_rollouts=[]"])
    eng = runner.engine(params.static_of(sc))
    p = params.batch_params([(0, sc, 0, n)], n, sc.seed, eng.geo)
    t0 = time.time(); s, *_ = eng.run(p, jnp.zeros(1, jnp.float32), jnp.zeros(0, jnp.int32)); jax.block_until_ready(s); t1 = time.time()
    s, *_ = eng.run(p, jnp.zeros(1, jnp.float32), jnp.zeros(0, jnp.int32)); jax.block_until_ready(s); t2 = time.time()
    sm = summary.summarize(runner.run(sc, raw).rows) if n <= 1024 else {k: None for k in ('n_failed','avg_pos_err_m','alt_std_m','rollpitch_std_deg')}
    print(json.dumps({"n": n, "first_s": round(t1 - t0, 2), "run_s": round(t2 - t1, 3),
                      "flight_s_per_s": round(n * sc.sim.duration_s / (t2 - t1), 1),
                      "n_failed": sm["n_failed"], "avg_pos_err_m": sm["avg_pos_err_m"], "alt_std_m": sm["alt_std_m"],
                      "rollpitch_std_deg": sm["rollpitch_std_deg"]}), flush=True)
