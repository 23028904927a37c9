"""flow_mechanisms.toml in one run (one design, factors to paper), JSON lines; extra
args are --set overrides, e.g. rollouts=1024.  Reads the gravel atlas from
.whl/bank_gravel.npy where OpenCV is missing (the GPU image)."""
import json, time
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
t0 = time.time()
import sys
sc, raw = config.load("scenarios/flow_mechanisms.toml", sys.argv[1:])
res = runner.run(sc, raw)
for c in summary.by_condition(res.rows, res.conditions):
    print(json.dumps({k: c.get(k) for k in ("values", "n_rollouts", "n_failed", "failure_causes", "avg_pos_err_m", "avg_pos_err_m_ci95",
                                           "max_pos_err_m", "alt_std_m", "rollpitch_std_deg", "vel_est_rmse_mps")}), flush=True)
for f in summary.variant_factors(res.rows, res.conditions):
    print(json.dumps(f), flush=True)
print("\n".join(summary.factor_lines(summary.variant_factors(res.rows, res.conditions))))
print("wall_s", round(time.time() - t0, 1))
