"""What each candidate default costs on this GPU (issue 28 item 3): the bench's full closed loop
(paper indoor, 5 s) at one batch for the camera rates and LK settings the flow studies compare,
side by side in one process.  One JSON line per candidate, prefixed COST.

    python benchmarks/gpu/defaults_cost.py 4096
"""
import json
import os
import sys

sys.path.insert(0, os.getcwd())
sys.path.insert(0, os.path.join(os.getcwd(), "benchmarks"))
import bench  # noqa: E402

CANDIDATES = {   # name: (camera Hz, further overrides) -- the cases of flow_ceiling.toml and flow_range.toml
    "100hz_lk1_8px": (100, ()),
    "250hz_lk1_8px": (250, ()),
    "500hz_lk1_8px": (500, ()),
    "100hz_lk3_24px": (100, ("flow.levels=3", "flow.max_flow_px=24.0")),
    "250hz_lk3_24px": (250, ("flow.levels=3", "flow.max_flow_px=24.0")),
}
batch = int(sys.argv[1]) if len(sys.argv) > 1 else 4096
for name in (sys.argv[2].split(",") if len(sys.argv) > 2 else CANDIDATES):
    hz, sets = CANDIDATES[name]
    try:
        print("COST", json.dumps({"name": name, **bench.closed_loop(batch, 5.0, 2, camera_hz=hz, sets=sets)}), flush=True)
    except Exception as e:   # one candidate that fails (memory) is reported, the rest still run
        print("COST FAILED", name, type(e).__name__, str(e).splitlines()[0][:300], flush=True)
