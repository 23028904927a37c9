"""`make bench`: throughput of the full closed loop on the MJX engine and on
the per-rollout reference engine, in one run, with a stage breakdown,
compile time, memory, scaling and a roofline note.  Writes
benchmarks/results/bench-<backend>-<host>.json and regenerates the measured
part of BENCHMARKS.md from every such file.

    python benchmarks/bench.py [--quick]

The scenario is the paper table's indoor row (scenarios/paper_table.toml,
case "indoor": paper estimator, gravel, 1 m): physics 500 Hz, camera and
flow 100 Hz at 188x120, sonar 50 Hz, estimators and control.  Throughput is
simulated flight-seconds per wall-second, compile excluded (timed apart).
"""
from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from importlib import metadata
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results"
MD = ROOT / "BENCHMARKS.md"
BEGIN, END = "<!-- make bench: begin -->", "<!-- make bench: end -->"
SCENARIO = ROOT / "scenarios" / "paper_table.toml"
# Per backend: flight length for the batch sweep, batch sizes, lengths for the
# length sweep (at the first batch size), reference rollouts, breakdown batch.
SIZES = {
    "cpu": dict(duration_s=4.0, batches=[8, 32], lengths=[2.0, 4.0], ref_rollouts=2, stage_batch=32, naive_batch=32),
    "gpu": dict(duration_s=5.0, batches=[4096, 16384, 32768], lengths=[2.5, 5.0], ref_rollouts=3,
                stage_batch=4096),
}


def _load(sets):
    from harness import scenario
    # The bench flies its camera at 100 Hz whatever the schema's default (250 Hz since issue 28), so
    # its rows compare across commits; closed_loop's camera_hz (a later override) picks another.
    return scenario.load(SCENARIO, ["design.cases=[]", "estimator.variant=paper", "output.trace_rollouts=[]",
                                    "camera.rate_hz=100"] + sets)


def _inputs(sc, batch):
    """Params (batch) of the indoor condition and its texture bank."""
    from harness.engine import params
    from harness.experiment import runner
    eng = runner.engine(params.static_of(sc))
    p = params.batch_params([(0, sc, 0, batch)], batch, sc.seed, eng.geo)
    bank, _ = params.texture_bank([sc])
    return eng, p, bank


def closed_loop(batch: int, duration_s: float, n_runs: int = 3, camera_hz: int | None = None,
                sets: tuple[str, ...] = (), xla_kernels: bool = False) -> dict:
    """One full closed-loop batch: compile (AOT, timed), then run n_runs times
    (the best run after the first is the figure); camera_hz: the camera and flow
    rate (default: the scenario's, 100 Hz); sets: further scenario overrides
    ("flow.levels=3", ...), recorded in the result; xla_kernels: the LK and the texture taps
    on XLA's path where "auto" would take the CPU's C++ kernels (estimators/native)."""
    import jax
    import jax.numpy as jnp
    from estimators import flow as est_flow
    from harness.engine import sim
    rate = [f"camera.rate_hz={camera_hz}"] if camera_hz else []
    sc = _load([f"rollouts={batch}", f"sim.duration_s={duration_s}", f"flight.hold_start_s={min(1.0, duration_s / 2)}"]
               + rate + list(sets)).spec
    eng, p, bank = _inputs(sc, batch)
    if xla_kernels:
        p = p.replace(flow=p.flow.replace(lk_kernel="xla"), camera=p.camera.replace(sample_kernel="xla"))
    idx = jnp.zeros(0, jnp.int32)
    t0 = time.perf_counter()
    lowered = sim.Engine.run.lower(eng, p, bank, idx)
    compiled = lowered.compile()
    compile_s = time.perf_counter() - t0
    mem = compiled.memory_analysis()
    per_rollout = None
    if mem is not None:
        per_rollout = (mem.temp_size_in_bytes + mem.argument_size_in_bytes + mem.output_size_in_bytes) / batch
    runs = []
    for _ in range(n_runs):
        t1 = time.perf_counter()
        st, *_ = compiled(p, bank, idx)
        jax.block_until_ready(st)
        runs.append(time.perf_counter() - t1)
    failed = int(jax.device_get(st.status.failed).sum())
    best = min(runs[1:])     # the first call may still pay one-time costs; the best of the runs after it
    return {"batch": batch, "duration_s": duration_s, "camera_hz": int(sc.camera.rate_hz), "sets": list(sets),
            "kernels": est_flow.lk_kernel_of(p.flow),
            "compile_s": compile_s,
            "run_s": best, "runs_s": runs,
            "first_run_s": runs[0], "flight_s_per_s": batch * duration_s / best,
            "bytes_per_rollout": per_rollout, "failed": failed}


def sweep_progress(batch: int, duration_s: float, n_runs: int = 2) -> dict:
    """The same loop through `harness sweep` (one batch, into fresh run
    directories, n_runs times; the compile is reused after the first): the
    throughput its progress display shows (flight-s over the batch's run
    time, compile excluded), each run and the best."""
    from harness.experiment import sweep
    sets = [f"rollouts={batch}", f"sim.duration_s={duration_s}", f"flight.hold_start_s={min(1.0, duration_s / 2)}"]
    scn = _load(sets)
    figs = []
    for _ in range(n_runs):
        with tempfile.TemporaryDirectory() as d:
            res = sweep.sweep(scn, Path(d) / "run", batch_rollouts=batch, display=False)
        figs.append(res.progress.flight_s_per_s)
    return {"batch": batch, "duration_s": duration_s, "flight_s_per_s": max(figs), "runs_flight_s_per_s": figs}


def stages(batch: int) -> dict:
    """Each stage alone, vmapped over the batch and scanned over one simulated
    second: physics (mjx.step, 500 ticks), render (100 frames), flow (100
    frame pairs), loop (sensors, estimators, control, wind, wrench, failure,
    metrics: before_physics + after_physics, 500 ticks).  Every iteration's
    input depends on the scan carry, so XLA cannot hoist the work out of the
    loop.  Returns wall seconds per simulated second of the whole batch, and
    XLA's cost analysis of one iteration (flops, bytes accessed) times the
    stage's rate, per rollout and flight-second."""
    import jax
    import jax.numpy as jnp
    from estimators import flow as est_flow
    from harness.world import camera, vehicle
    from harness.world.vehicle import mjx
    sc = _load([f"rollouts={batch}", "sim.duration_s=2.0", "flight.hold_start_s=1.0"]).spec
    eng, p, bank = _inputs(sc, batch)
    s = jax.jit(jax.vmap(eng.init))(p)
    st = eng.static
    s = s.replace(data=s.data.replace(qpos=s.data.qpos.at[:, 2].set(1.0)))   # hovering at 1 m
    n_frames = st.physics_hz // st.every_cam
    bank = camera.quad_bank(bank)    # as Engine.run does, once
    frames = jax.jit(jax.vmap(eng.frame, in_axes=(0, None, 0, None)))(s, jnp.int32(0), p, bank)

    def phys1(d, vp):
        model = vehicle.model_with(eng.mx, vp, eng.geo.body_id)
        with jax.numpy_dtype_promotion("standard"):
            return mjx.step(model, d.replace(ctrl=jnp.full(4, 3.0)))

    ahead = eng.draws_noise_ahead()   # as Engine.run: the noise drawn a frame ahead (the CPU's default)

    def render1(s, kf, z=None):
        return jax.vmap(eng.frame, in_axes=(0, None, 0, None, 0))(s, kf, p, bank, z)

    def noise1(kf):
        return jax.vmap(eng.frame_normals, in_axes=(None, 0))(kf, p)

    def flow1(a, b):
        return jax.vmap(est_flow.frame_flow, in_axes=(0, 0, 0))(a, b, p.flow)[0]

    def loop1(s, k):
        def one(s, pp):
            mid, _, _ = eng.before_physics(s, k, pp)
            return eng.after_physics(s, mid, s.data, k, pp)
        return jax.vmap(one)(s, p)

    def physics(s):
        body = lambda d, _: (jax.vmap(phys1)(d, p.vehicle), None)
        return jax.lax.scan(body, s.data, None, length=st.physics_hz)[0]

    def render(s):
        def body(carry, kf):   # the pose moves with the last frame's mean (a carry XLA cannot hoist
            s, z = carry       # and every pixel is needed: XLA drops pixels nothing reads)
            fr = render1(s, kf, z if ahead else None)
            q = s.data.qpos.at[:, 0].add(1e-9 * fr.astype(jnp.float32).mean((1, 2)))
            return (s.replace(data=s.data.replace(qpos=q)), noise1(kf + 1) if ahead else z), None
        z0 = noise1(jnp.int32(0)) if ahead else jnp.zeros((batch, 0), jnp.float32)
        return jax.lax.scan(body, (s, z0), jnp.arange(n_frames))[0][0]

    def flow(a):
        def body(b, _):    # each pair's second frame depends on the last flow (frames may be uint8)
            v = flow1(a, b)
            return b + (v[:, :1, None] > 1e9).astype(b.dtype), None
        return jax.lax.scan(body, a + jnp.ones((), a.dtype), None, length=n_frames)[0]

    def loop(s):
        return jax.lax.scan(lambda s, k: (loop1(s, k), None), s, jnp.arange(st.physics_hz))[0]

    def cost(f, *args):
        c = jax.jit(f).lower(*args).compile().cost_analysis()
        c = c[0] if isinstance(c, (list, tuple)) else (c or {})
        return float(c.get("flops", float("nan"))), float(c.get("bytes accessed", float("nan")))

    one_iter = {"physics": (cost(jax.vmap(phys1), s.data, p.vehicle), st.physics_hz),
                "render": (cost(lambda s, kf: render1(s, kf), s, jnp.int32(0)), n_frames),
                "flow": (cost(flow1, frames, frames), n_frames),
                "loop": (cost(loop1, s, jnp.int32(0)), st.physics_hz)}
    out = {}
    for name, f, arg in (("physics", physics, s), ("render", render, s), ("flow", flow, frames), ("loop", loop, s)):
        c = jax.jit(f).lower(arg).compile()
        jax.block_until_ready(c(arg))
        secs = []
        for _ in range(2):
            t0 = time.perf_counter()
            jax.block_until_ready(c(arg))
            secs.append(time.perf_counter() - t0)
        sec = min(secs)
        (fl, by), rate = one_iter[name]
        out[name] = {"s_per_flight_s_batch": sec, "flight_s_per_s": batch / sec,
                     "flops_per_flight_s": fl * rate / batch, "bytes_per_flight_s": by * rate / batch}
    return {"batch": batch, "stages": out}


def peaks() -> dict:
    """The device's measured peak: float32 matmul FLOP/s and copy bandwidth."""
    import jax
    import jax.numpy as jnp
    cpu = jax.default_backend() == "cpu"
    n = 2048 if cpu else 8192
    a = jnp.ones((n, n), jnp.float32)
    mm = jax.jit(lambda a: a @ a)
    jax.block_until_ready(mm(a))
    reps = 3 if cpu else 20
    t0 = time.perf_counter()
    for _ in range(reps):
        r = mm(a)
    jax.block_until_ready(r)
    flops = 2 * n ** 3 * reps / (time.perf_counter() - t0)
    m = (64 if cpu else 1024) * 2 ** 20 // 4
    x = jnp.ones(m, jnp.float32)
    add = jax.jit(lambda x: x * 1.0001 + 1.0)
    jax.block_until_ready(add(x))
    t0 = time.perf_counter()
    for _ in range(reps):
        x = add(x)
    jax.block_until_ready(x)
    bw = 2 * 4 * m * reps / (time.perf_counter() - t0)
    return {"f32_flops_per_s": flops, "bytes_per_s": bw}


def reference(rollouts: int, duration_s: float) -> dict:
    """The reference engine in a child process pinned to one CPU core (JAX on
    the CPU, OpenCV single-threaded)."""
    code = f"""
import json, os, sys, time
os.sched_setaffinity(0, {{sorted(os.sched_getaffinity(0))[0]}})
import cv2; cv2.setNumThreads(1)
sys.path.insert(0, {str(ROOT)!r}); sys.path.insert(0, {str(ROOT / 'benchmarks')!r})
import bench
from harness.engine import reference
from harness.experiment import runner
sc = bench._load(["rollouts={rollouts}", "sim.duration_s={duration_s}", "flight.hold_start_s={min(1.0, duration_s / 2)}"]).spec
eng, p, bank = bench._inputs(sc, {rollouts})
import jax, numpy as np
ref = reference.ReferenceEngine(eng.static)
one = lambda i: jax.tree_util.tree_map(lambda x: x[i], p)
comp = ref.warm(one(0))
bank = np.asarray(bank)
stage, wall = {{}}, 0.0
for i in range({rollouts}):
    pi = one(i)
    r = ref.fly(pi, reference.mip_levels(bank, int(pi.camera.tex_id)), reference.camera_seed(pi))
    wall += r.wall_s
    for k, v in r.stage_s.items(): stage[k] = stage.get(k, 0.0) + v
print(json.dumps({{"rollouts": {rollouts}, "duration_s": {duration_s}, "compile_s": comp, "run_s": wall,
                  "flight_s_per_s": {rollouts} * {duration_s} / wall,
                  "stages_s_per_flight_s": {{k: v / ({rollouts} * {duration_s}) for k, v in stage.items()}}}}))
"""
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=ROOT)
    if out.returncode:
        raise RuntimeError(out.stderr[-2000:])
    return json.loads(out.stdout.strip().splitlines()[-1])


def naive(batch: int, duration_s: float, rates=(50, 100), n_runs: int = 3) -> list[dict]:
    """Issue 21's CPU comparison: at each camera rate, the engine's closed loop
    (batch x duration_s, compile apart) and the naive per-rollout loop
    (benchmarks/naive_loop.py: MuJoCo C, OpenCV warp and LK, one process per
    core) on the same number of rollouts, interleaved in the same run."""
    import naive_loop
    out = []
    from estimators import native
    for hz in rates:
        eng = closed_loop(batch, duration_s, n_runs, camera_hz=hz)
        # the same program on XLA's LK and texture taps, where the C++ kernels took them above
        eng_xla = closed_loop(batch, duration_s, n_runs, camera_hz=hz, xla_kernels=True) if native.available() else None
        loops = [naive_loop.run(hz, batch, duration_s) for _ in range(2)]
        best = max(loops, key=lambda r: r["flight_s_per_s"])
        out.append({"camera_hz": hz, "engine": eng, "engine_xla_kernels": eng_xla, "naive": best,
                    "naive_runs_flight_s_per_s": [r["flight_s_per_s"] for r in loops]})
    return out


def machine() -> dict:
    import jax
    from harness.experiment import rundir
    model = rundir.fingerprint()["cpu"]
    vers = {}
    for pkg in ("jax", "jaxlib", "mujoco", "mujoco-mjx", "opencv-python-headless", "numpy"):
        try:
            vers[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            vers[pkg] = None
    commit = rundir.git_commit(short=True)   # HARNESS_COMMIT in a copy of the tree without .git (the GPU machine)
    return {"backend": jax.default_backend(), "device": jax.devices()[0].device_kind, "n_devices": jax.device_count(),
            "cpu": model, "cpu_cores": len(os.sched_getaffinity(0)), "python": platform.python_version(),
            "packages": vers, "commit": commit, "xla_flags": os.environ.get("XLA_FLAGS", ""),
            "date": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds")}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--render-only", action="store_true", help="only regenerate BENCHMARKS.md from the results")
    a = ap.parse_args(argv)
    if not a.render_only:
        import jax
        # A cold compile is what is timed: a fresh persistent cache directory.
        jax.config.update("jax_compilation_cache_dir", tempfile.mkdtemp(prefix="bench-jax-cache-"))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
        kind = "cpu" if jax.default_backend() == "cpu" else "gpu"
        z = SIZES[kind]
        if os.environ.get("BENCH_BATCHES"):   # a device call short of time: fewer batch sizes
            z = dict(z, batches=[int(b) for b in os.environ["BENCH_BATCHES"].split(",")])
        if os.environ.get("BENCH_SMOKE"):   # every code path at toy sizes (checking the script, not measuring)
            z = dict(duration_s=1.0, batches=[2], lengths=[0.5, 1.0], ref_rollouts=1, stage_batch=2, naive_batch=2)
        res = {"machine": machine(), "command": "make bench" if kind == "cpu" else "python benchmarks/bench.py",
               "scenario": "paper_table.toml, case indoor (estimator paper, gravel, 1 m)"}
        t_all = time.perf_counter()
        RESULTS.mkdir(parents=True, exist_ok=True)
        name = f"bench-{kind}-{res['machine']['device'].replace(' ', '_')}.json"
        runs = 3 if kind == "cpu" else 2
        # BENCH_PARTS (e.g. "lengths,sweep") runs only those parts and keeps the rest of this
        # machine's results file: a run cut short by a device's time limit is finished by a second one.
        every = {"reference", "batches", "stages", "lengths", "sweep"} | ({"naive"} if kind == "cpu" else set())
        parts = set(os.environ.get("BENCH_PARTS", ",".join(sorted(every))).split(","))
        if parts != every and (RESULTS / name).exists():
            old = json.loads((RESULTS / name).read_text())
            cmd = f"BENCH_PARTS={','.join(sorted(parts))} {res['command']}"
            earlier = dict(old.get("parts_from", {}))
            for part in every - parts:      # the parts kept from the earlier run(s): which commit and day made them
                if {"sweep": "sweep_progress"}.get(part, part) in old:
                    earlier.setdefault(part, f"{old['machine']['commit']}, {old['machine']['date'][:10]}")
            res = {**old, "machine": res["machine"], "command": f"{old.get('command')}; then {cmd}",
                   "scenario": res["scenario"], "parts_from": earlier}
            t_all -= old.get("bench_wall_s", 0.0)

        def save():   # after every step, so a run cut short keeps what it measured
            res["bench_wall_s"] = time.perf_counter() - t_all
            (RESULTS / name).write_text(json.dumps(res, indent=1) + "\n")

        if "reference" in parts:
            print("reference engine ...", flush=True)
            res["reference"] = reference(z["ref_rollouts"], z["duration_s"])
            print(f"  {res['reference']['flight_s_per_s']:.2f} flight-s/s", flush=True)
        if "batches" in parts:
            res["batches"] = []
            for b in z["batches"]:
                print(f"closed loop batch {b} x {z['duration_s']} s ...", flush=True)
                res["batches"].append(closed_loop(b, z["duration_s"], runs))
                print(f"  {res['batches'][-1]['flight_s_per_s']:.1f} flight-s/s", flush=True)
                save()
        if "stages" in parts:
            print("stages ...", flush=True)
            res["stages"] = stages(z["stage_batch"])
            res["peaks"] = peaks()
            if kind == "gpu":
                dev = jax.devices()[0]
                stats = dev.memory_stats() or {}
                res["memory"] = {"bytes_limit": stats.get("bytes_limit"), "peak_bytes_in_use": stats.get("peak_bytes_in_use")}
            save()
        if "lengths" in parts:
            res["lengths"] = []
            for L in z["lengths"]:
                if L == z["duration_s"]:
                    res["lengths"].append(res["batches"][0])
                    continue
                print(f"closed loop batch {z['batches'][0]} x {L} s ...", flush=True)
                res["lengths"].append(closed_loop(z["batches"][0], L, runs))
                save()
        if "naive" in parts:
            print("the engine against the naive per-rollout loop, 50 and 100 Hz ...", flush=True)
            res["naive"] = naive(z["naive_batch"], z["duration_s"], n_runs=runs)
            for r in res["naive"]:
                print(f"  {r['camera_hz']} Hz: engine {r['engine']['flight_s_per_s']:.1f}, naive "
                      f"{r['naive']['flight_s_per_s']:.1f} flight-s/s", flush=True)
            save()
        if "sweep" in parts:
            print("the same batch through harness sweep ...", flush=True)
            res["sweep_progress"] = sweep_progress(z["batches"][0], z["duration_s"])
            save()
        print(f"results: {RESULTS / name} ({res['bench_wall_s']:.0f} s)")
    render_markdown()
    print(f"written: {MD}")
    return 0


def _fmt(x, nd=3):
    if x is None:
        return "-"
    if abs(x) >= 1e3:
        return f"{x:,.0f}"
    return f"{x:.{nd}g}"


def _linear(xs, ys) -> str:
    """How close ys is to proportional to xs: the ratios (y/x) relative to the first."""
    r = [y / x for x, y in zip(xs, ys)]
    return ", ".join(f"{v / r[0]:.2f}" for v in r)


def section(res: dict) -> str:
    m = res["machine"]
    ref = res["reference"]
    L = []
    L.append(f"### {m['device']} ({m['backend']}), {m['date'][:10]}\n")
    L.append(f"Machine: {m['cpu']}, {m['cpu_cores']} cores usable; device {m['device']} x{m['n_devices']}. "
             f"Software: python {m['python']}, " + ", ".join(f"{k} {v}" for k, v in m["packages"].items())
             + f". Commit {m['commit']}. Command: `{res['command']}` ({res['bench_wall_s']:.0f} s). "
             f"Scenario: {res['scenario']}. XLA_FLAGS: `{m['xla_flags'] or '(none)'}`.\n")
    if res.get("parts_from"):
        by: dict[str, list[str]] = {}
        for part, where in sorted(res["parts_from"].items()):
            by.setdefault(where, []).append(part)
        L.append("**Parts from earlier runs** (the machine line above is the latest run's): "
                 + "; ".join(f"{', '.join(ps)} at {w}" for w, ps in by.items()) + ".\n")
    L.append("**Throughput** (simulated flight-s per wall-s, full closed loop, compile excluded; "
             "the reference engine in the same run, one rollout at a time on one CPU core):\n")
    L.append("| engine | batch | flight s | run s | flight-s/s | x reference | compile s | device bytes / rollout | failed |")
    L.append("|---|---|---|---|---|---|---|---|---|")
    L.append(f"| reference (MuJoCo C + OpenCV, 1 core) | 1 | {ref['duration_s']:g} x {ref['rollouts']} | "
             f"{ref['run_s']:.1f} | {_fmt(ref['flight_s_per_s'])} | 1 | {ref['compile_s']:.1f} | - | - |")
    for b in res["batches"]:
        L.append(f"| MJX | {b['batch']} | {b['duration_s']:g} | {b['run_s']:.2f} | {_fmt(b['flight_s_per_s'])} | "
                 f"{b['flight_s_per_s'] / ref['flight_s_per_s']:.2f} | {b['compile_s']:.1f} | "
                 f"{_fmt(b['bytes_per_rollout'])} | {b['failed']} |")
    L.append("")
    if "sweep_progress" in res:
        sp = res["sweep_progress"]
        same = [b for b in res["batches"] if b["batch"] == sp["batch"] and b["duration_s"] == sp["duration_s"]]
        if same:
            b0 = same[0]
            first = b0["batch"] * b0["duration_s"] / b0["first_run_s"]
            L.append(f"**The sweep's progress figure.** The batch of {sp['batch']} x {sp['duration_s']:g} s through "
                     f"`harness sweep` (its progress display: flight-s over the batch's run time, compile excluded), "
                     f"each sweep a fresh call: " + ", ".join(_fmt(x) for x in sp.get("runs_flight_s_per_s", [sp["flight_s_per_s"]]))
                     + f" flight-s/s.  Here, the first call after the compile: {_fmt(first)} (ratio "
                     f"{sp['flight_s_per_s'] / first:.2f}); the best later call: {_fmt(b0['flight_s_per_s'])} (ratio "
                     f"{sp['flight_s_per_s'] / b0['flight_s_per_s']:.2f}).\n")
    if "naive" in res:
        L.append("**Against the naive per-rollout loop** (`benchmarks/naive_loop.py`: a Python loop per rollout of "
                 "MuJoCo's C `mj_step`, OpenCV's `warpPerspective` render with the same photometry and "
                 "`calcOpticalFlowPyrLK` at the region centres, a PD cascade on the true state and no estimators, "
                 "so a floor on such a loop's work; one process per core), the same rollouts, interleaved in this run:\n")
        L.append("The engine's LK and texture taps are the CPU's C++ kernels (`estimators/native`) where its kernels "
                 "column says native; the XLA column is the same program on XLA's path, in the same run.\n")
        L.append("| camera Hz | rollouts x s | engine flight-s/s (kernels) | engine compile s | engine, XLA kernels | naive flight-s/s (runs) | naive s per flight-s: render, flow, physics, control | engine / naive |")
        L.append("|---|---|---|---|---|---|---|---|")
        for r in res["naive"]:
            e, n = r["engine"], r["naive"]
            ns = n["stage_s_per_flight_s"]
            comp = f"{e['compile_s']:.1f}"
            same = [b for b in res.get("batches", []) if b["batch"] == e["batch"] and b["duration_s"] == e["duration_s"]]
            if e["compile_s"] < 1.0 and same:    # the run's persistent cache held it: the batches row's program
                comp = f"{same[0]['compile_s']:.1f} (the batch-{e['batch']} row's program, cached here)"
            ex = r.get("engine_xla_kernels")
            L.append(f"| {r['camera_hz']} | {e['batch']} x {e['duration_s']:g} | {_fmt(e['flight_s_per_s'])} "
                     f"({e.get('kernels', 'xla')}) | {comp} | "
                     + (f"{_fmt(ex['flight_s_per_s'])} (compile {ex['compile_s']:.1f} s)" if ex else "-")
                     + f" | {_fmt(n['flight_s_per_s'])} ("
                     + ", ".join(_fmt(x) for x in r["naive_runs_flight_s_per_s"]) + f") | "
                     f"{ns['render']:.3f}, {ns['flow']:.3f}, {ns['physics']:.4f}, {ns['control']:.4f} | "
                     f"{e['flight_s_per_s'] / n['flight_s_per_s']:.2f} |")
        L.append("")
    rs = ref["stages_s_per_flight_s"]
    L.append("Reference engine, wall seconds per flight-second by stage: " +
             ", ".join(f"{k} {v:.3f}" for k, v in rs.items()) + ".\n")
    bs = res["batches"]
    scal = (f"against batch size ({', '.join(str(b['batch']) for b in bs)}): "
            f"{_linear([b['batch'] * b['duration_s'] for b in bs], [b['run_s'] for b in bs])}")
    if len(res.get("lengths", [])) > 1:
        lengths = ", ".join(f"{x['duration_s']:g} s" for x in res["lengths"])
        scal += (f"; against flight length ({lengths} at batch {res['lengths'][0]['batch']}): "
                 f"{_linear([x['duration_s'] for x in res['lengths']], [x['run_s'] for x in res['lengths']])}")
    L.append(f"**Scaling.** Run time per rollout-second relative to the first row (1.00 = linear): {scal}.\n")
    if "stages" not in res:
        return "\n".join(L)
    st = res["stages"]
    pk = res["peaks"]
    L.append(f"**Breakdown** at batch {st['batch']}, each stage alone over one simulated second, its inputs "
             f"chained through the scan carry so XLA cannot hoist it.  Flops and bytes are XLA's cost analysis of "
             f"one iteration times the stage's rate, per rollout and flight-second.  Roofline floor = "
             f"max(flops / peak, bytes / bandwidth) at the measured peaks, {pk['f32_flops_per_s'] / 1e9:,.0f} "
             f"GFLOP/s (f32 matmul) and {pk['bytes_per_s'] / 1e9:,.0f} GB/s (streaming add).  XLA counts the "
             f"bytes every fusion reads and writes, cache hits included, so where the working set sits in cache "
             f"(a frame is 90 kB, the texture atlas 1.4 MB) the bytes floor is pessimistic: measured/floor above 1 "
             f"means the stage beats the streaming model, not the hardware.\n")
    L.append("| stage | wall s per flight-s of the batch | flight-s/s alone | GFLOP per flight-s | MB per flight-s | roofline flight-s/s | measured / roofline |")
    L.append("|---|---|---|---|---|---|---|")
    total = 0.0
    for k, v in st["stages"].items():
        total += v["s_per_flight_s_batch"]
        floor_s = max(v["flops_per_flight_s"] / pk["f32_flops_per_s"], v["bytes_per_flight_s"] / pk["bytes_per_s"])
        floor = 1.0 / floor_s if floor_s > 0 else float("nan")
        L.append(f"| {k} | {v['s_per_flight_s_batch']:.4g} | {_fmt(v['flight_s_per_s'])} | "
                 f"{v['flops_per_flight_s'] / 1e9:.3g} | {v['bytes_per_flight_s'] / 1e6:.3g} | {_fmt(floor)} | "
                 f"{v['flight_s_per_s'] / floor:.3f} |")
    full = [b for b in bs if b["batch"] == st["batch"]]
    if full:
        L.append(f"\nSum of the stages: {st['batch'] / total:.4g} flight-s/s; the full loop at that batch: "
                 f"{full[0]['flight_s_per_s']:.4g} flight-s/s.\n")
    if "memory" in res:
        mem = res["memory"]
        per = max(b["bytes_per_rollout"] or 0 for b in bs)
        fit = int(0.6 * mem["bytes_limit"] / per) if per and mem.get("bytes_limit") else None
        L.append(f"**Memory.** Device limit {_fmt(mem['bytes_limit'] / 2**30)} GiB, peak in use "
                 f"{_fmt((mem['peak_bytes_in_use'] or 0) / 2**30)} GiB; XLA's memory analysis gives up to "
                 f"{_fmt(per / 2**20)} MiB per rollout, so the sweep's 60% budget fits about {_fmt(fit)} rollouts "
                 "in one batch (harness/experiment/runner.py _fit_batches).\n")
    return "\n".join(L)


def render_markdown() -> None:
    files = sorted(RESULTS.glob("bench-*.json"))
    body = ["## `make bench` results (generated: do not edit between the markers)\n",
            "Each section is one `benchmarks/bench.py` run, rendered from its JSON in benchmarks/results/. "
            "Ratios are within one run; no ratio crosses machines.\n"]
    for f in files:
        body.append(section(json.loads(f.read_text())))
    text = MD.read_text() if MD.exists() else "# Benchmarks\n"
    gen = BEGIN + "\n" + "\n".join(body) + "\n" + END
    if BEGIN in text and END in text:
        text = text[:text.index(BEGIN)] + gen + text[text.index(END) + len(END):]
    else:
        text = text.rstrip() + "\n\n" + gen + "\n"
    MD.write_text(text)


if __name__ == "__main__":
    sys.exit(main())
