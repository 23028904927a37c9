"""The full closed loop with the estimator step's skips (pipeline.step's ekf_on and frame_tick, the
default) and without them (every update computed and masked, as before they existed), same call as
the bench, each in its own process (the patch must precede the trace), alternated:

    python benchmarks/gpu/skips_loop.py 16384        # prints SKIPS lines: mode, then bench.closed_loop's result

SKIPS_MODES (default "skips masked skips masked") sets the order and the number of runs.
"""
import json
import os
import subprocess
import sys

if len(sys.argv) > 2 and sys.argv[1] == "--one":
    mode, batch = sys.argv[2], int(sys.argv[3])
    sys.path.insert(0, os.getcwd()); sys.path.insert(0, os.path.join(os.getcwd(), "benchmarks"))
    from estimators import pipeline
    if mode == "masked":
        step = pipeline.step
        pipeline.step = lambda s, m, p, frame_tick=True, ekf_on=True: step(s, m, p)
    import bench
    try:
        print("SKIPS", mode, json.dumps(bench.closed_loop(batch, 5.0, 2)), flush=True)
    except Exception as e:
        print("SKIPS", mode, "FAILED", type(e).__name__, str(e).splitlines()[0][:300], flush=True)
    sys.exit(0)

for b in [int(x) for x in sys.argv[1:]]:
    for mode in os.environ.get("SKIPS_MODES", "skips masked skips masked").split():
        out = subprocess.run([sys.executable, __file__, "--one", mode, str(b)], capture_output=True, text=True)
        print("\n".join(ln for ln in out.stdout.splitlines() if ln.startswith("SKIPS")) or out.stderr[-800:], flush=True)
