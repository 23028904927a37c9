"""The full closed loop with the Pallas LK kernel (FlowParams.lk_kernel = "pallas"), same call as the bench."""
import sys, os, json
sys.path.insert(0, os.getcwd()); sys.path.insert(0, os.path.join(os.getcwd(), "benchmarks"))
import bench
_inputs = bench._inputs
def patched(sc, batch):
    eng, p, bank = _inputs(sc, batch)
    return eng, p.replace(flow=p.flow.replace(lk_kernel="pallas")), bank
bench._inputs = patched
for b in [int(x) for x in sys.argv[1:]]:
    try:
        print("PALLASLOOP", json.dumps(bench.closed_loop(b, 5.0, 2)), flush=True)
    except Exception as e:
        print("PALLASLOOP FAILED", type(e).__name__, str(e).splitlines()[0][:300], flush=True)
