"""The hover Monte Carlo once per estimator variant (64 x 30 s each), one JSON line each.

    python benchmarks/variants_probe.py paper ekf flow_only paper:imu.accel_bias_sigma=0.0 ...

A spec is VARIANT[:key=value,...].  On a machine without OpenCV it reads the gravel
atlas from .whl/bank_gravel.npy (made with harness.world.textures on one that has it)."""
import json, sys, time
import jax, jax.numpy as jnp, numpy as np
print("devices", jax.devices(), "jax", jax.__version__, flush=True)
from harness.scenario import config
from harness.engine import params
from harness.experiment import runner
from reports import summary
try:
    import cv2  # noqa: F401  (textures are made here)
except ImportError:  # the GPU image has no OpenCV: use the atlas made elsewhere
    bank = jnp.asarray(np.load(".whl/bank_gravel.npy"))
    params.texture_bank = lambda scs: (bank, [0] * len(scs))
keys = ("n_rollouts", "n_failed", "failure_causes", "avg_pos_err_m", "avg_pos_err_m_ci95", "max_pos_err_m", "max_pos_err_m_mean",
        "alt_std_m", "rollpitch_std_deg", "vel_est_rmse_mps", "pos_est_rmse_m", "alt_est_rmse_m")
for spec in sys.argv[1:]:
    t0 = time.time()
    variant, *sets = spec.split(":")
    sets = sets[0].split(",") if sets else []
    sc, raw = config.load("scenarios/hover.toml", [f"estimator.variant={variant}", "floor.texture=gravel", *sets])
    rows = runner.run(sc, raw).rows
    s = summary.summarize(rows)
    extra = {k: float(np.nanmean([r[k] for r in rows])) for k in ("camera_on_frac", "flow_quality_mean", "final_offset_rate_mps")}
    bad = [r["rollout"] for r in rows if r["failed"]]
    print(json.dumps({"variant": spec, "failed_rollouts": bad, "wall_s": round(time.time() - t0, 1), **{k: s.get(k) for k in keys}, **extra}), flush=True)
