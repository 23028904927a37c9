"""The previous commit's closed loop at one batch, for a same-machine ratio (run from its extracted tree)."""
import inspect
import json
import os
import sys
sys.path.insert(0, os.getcwd()); sys.path.insert(0, os.path.join(os.getcwd(), "benchmarks"))
import bench
dur = float(os.environ.get("DUR", "5.0"))
for b in [int(x) for x in sys.argv[1:]]:
    # older trees' closed_loop takes (batch, duration_s); newer ones also the number of timed runs
    args = (b, dur, int(os.environ.get("RUNS", "2")))[:len(inspect.signature(bench.closed_loop).parameters)]
    r = bench.closed_loop(*args)
    print("OLD", json.dumps(r), flush=True)
