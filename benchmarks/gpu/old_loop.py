"""The previous commit's closed loop at one batch, for a same-machine ratio (run from its extracted tree)."""
import json
import os
import sys
sys.path.insert(0, os.getcwd()); sys.path.insert(0, os.path.join(os.getcwd(), "benchmarks"))
import bench
for b in [int(x) for x in sys.argv[1:]]:
    r = bench.closed_loop(b, float(os.environ.get("DUR", "5.0")), int(os.environ.get("RUNS", "2")))
    print("OLD", json.dumps(r), flush=True)
