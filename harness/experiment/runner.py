"""Fly a scenario: expand its design, plan batches (one compiled shape per
group of conditions, batches of a fixed size within a group), fly each batch
as one jitted call, and return one row per rollout.  No files here: the run
directory, resume and backends are :mod:`harness.experiment.sweep`."""
from __future__ import annotations

import dataclasses
import functools
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from harness import paths
from estimators import flow as est_flow
from harness import scenario
from harness.world import metrics
from harness.engine import params, sim
from harness.experiment import row, rundir

ENGINES = ("mjx", "reference")   # the vectorised MJX engine; the per-rollout CPU reference (harness/engine/reference.py)
_ENGINES: dict[sim.Static, sim.Engine] = {}
_REFERENCE: dict[sim.Static, Any] = {}
_COMPILED: dict[tuple, Any] = {}
CACHE_DIR = paths.CACHE_DIR / "jax"
CPU_BATCH_ROLLOUTS = 256      # on a CPU memory is not the limit: batches this size keep resume fine-grained
MAX_BATCH_ROLLOUTS = 65536
MEMORY_FRACTION = 0.6         # of the accelerator's free memory one batch may use


def _enable_compile_cache() -> None:
    """Persistent XLA compilation cache (JAX_COMPILATION_CACHE_DIR wins)."""
    if not jax.config.jax_compilation_cache_dir:
        jax.config.update("jax_compilation_cache_dir", str(CACHE_DIR))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def engine(static: sim.Static) -> sim.Engine:
    """One Engine (and so one compiled batch function) per static configuration."""
    _enable_compile_cache()
    if static not in _ENGINES:
        _ENGINES[static] = sim.Engine(static)
    return _ENGINES[static]


@dataclasses.dataclass(frozen=True)
class Slice:
    """Rollouts r0 <= r < r1 of condition `cond`."""
    cond: int
    r0: int
    r1: int


@dataclasses.dataclass(frozen=True)
class Batch:
    """One jitted call: `slices` flown side by side, padded to `size` rollouts
    (every batch of a group has the same size, so a group compiles once)."""
    index: int
    group: int
    size: int
    slices: tuple[Slice, ...]

    @property
    def n_rollouts(self) -> int:
        return sum(s.r1 - s.r0 for s in self.slices)


@dataclasses.dataclass
class Plan:
    conditions: list[scenario.Condition]   # (values, spec), by condition index
    noise: list[int]                                 # noise group of each condition
    batches: list[Batch]
    rollouts: int                                    # per condition
    seed: int
    trace_rollouts: tuple[int, ...]
    engine: str = "mjx"                              # one of ENGINES
    record_rollouts: tuple[int, ...] = ()            # rollouts recorded for a flight log (harness/experiment/flightlog.py)
    # Each group's texture bank, made on first use (not pickled: a Ray worker makes its own).
    _banks: dict = dataclasses.field(default_factory=dict, repr=False, compare=False)

    def flight_s(self, b: Batch) -> float:
        """Simulated flight seconds in a batch (padding excluded)."""
        return sum((s.r1 - s.r0) * self.conditions[s.cond][1].sim.duration_s for s in b.slices)

    def __getstate__(self):
        return {k: v for k, v in self.__dict__.items() if k != "_banks"}

    def __setstate__(self, d):
        self.__dict__.update(d, _banks={})


def default_batch_rollouts() -> int:
    """CPU: CPU_BATCH_ROLLOUTS.  Accelerators: sized per group from the compiled
    executable's memory (see :func:`_fit_batches`); this is only the upper bound."""
    return CPU_BATCH_ROLLOUTS if jax.default_backend() == "cpu" else MAX_BATCH_ROLLOUTS


def check_engine(conds: list[scenario.Condition], engine: str) -> None:
    """ScenarioError (one line) for an unknown engine, or for a condition the
    reference engine does not model: what `run`, `sweep` and `rundir` refuse."""
    if engine not in ENGINES:
        raise scenario.ScenarioError(f"--engine: {engine!r} is not one of {', '.join(ENGINES)}")
    if engine == "reference":
        from harness.engine import reference
        for _, csc in conds:
            reference.check_supported(csc)


def plan(scn: scenario.Scenario, batch_rollouts: int | None = None, engine: str = "mjx") -> Plan:
    """Group conditions by compiled shape (first-appearance order) and cut each
    group's (condition, rollout) list into batches of at most batch_rollouts
    (on an accelerator, of what fits its memory: :func:`_fit_batches`)."""
    sc, conds = scn.spec, scn.conditions
    check_engine(conds, engine)
    cap = batch_rollouts or default_batch_rollouts()
    keys: dict[tuple, list[int]] = {}
    for ci, (_, csc) in enumerate(conds):
        keys.setdefault(params.shape_key(csc), []).append(ci)
    n = sc.rollouts
    units = [[(ci, r) for ci in members for r in range(n)] for members in keys.values()]
    sizes = [_round_to_devices(min(cap, len(u))) for u in units]
    pl = Plan(conditions=conds, noise=params.noise_groups([c[0] for c in conds]), batches=_cut(units, sizes),
              rollouts=n, seed=sc.seed, trace_rollouts=tuple(sc.output.trace_rollouts), engine=engine,
              record_rollouts=tuple(sc.output.record_rollouts))
    if engine == "mjx":
        _fit_batches(pl, units, sizes)
    return pl


def _round_to_devices(size: int) -> int:
    ndev = jax.local_device_count()
    return -(-size // ndev) * ndev       # the rollout axis is sharded over the local devices


def _cut(units: list[list[tuple[int, int]]], sizes: list[int]) -> list[Batch]:
    """Each group's (condition, rollout) list cut into batches of its size, numbered in group order."""
    batches: list[Batch] = []
    for g, (us, size) in enumerate(zip(units, sizes)):
        for start in range(0, len(us), size):
            chunk = us[start:start + size]
            slices, (c0, r0), prev = [], chunk[0], chunk[0]
            for ci, r in chunk[1:] + [(-1, -1)]:
                if ci != prev[0] or r != prev[1] + 1:
                    slices.append(Slice(c0, r0, prev[1] + 1))
                    c0, r0 = ci, r
                prev = (ci, r)
            batches.append(Batch(index=len(batches), group=g, size=size, slices=tuple(slices)))
    return batches


MIN_FITTED_ROLLOUTS = 64      # the fitter never cuts a group's batches below this
MAX_FIT_TRIES = 4             # compiles per group at most while fitting


def _memory_budget() -> float | None:
    """Bytes one batch may use on each device (MEMORY_FRACTION of its free
    memory), or None where the device reports no memory limit (CPU)."""
    dev = jax.devices()[0]
    st = dev.memory_stats() if hasattr(dev, "memory_stats") else None
    if not st or "bytes_limit" not in st:
        return None
    return MEMORY_FRACTION * (st["bytes_limit"] - st.get("bytes_in_use", 0))


def _fit_batches(pl: Plan, units: list[list[tuple[int, int]]], sizes: list[int]) -> None:
    """On an accelerator, compile each group's first batch at its planned size
    (the executable that batch will run, kept for it) and read XLA's memory
    analysis.  A group whose batch needs more than the budget is cut again
    and the cut size is measured too (its executable is again the one kept):
    first at the size the bytes per rollout measured so far allow, then, if
    that still does not fit (memory has a part that does not grow with the
    batch: the replicated texture bank, constants), at the size the line
    through the last two measurements allows; never below
    MIN_FITTED_ROLLOUTS.  So a batch that fits compiles once, one that does
    not compiles at each size tried.  CPU: nothing to do."""
    budget = _memory_budget()
    if budget is None:
        return
    ndev = jax.local_device_count()
    for g in range(len(units)):
        measured: list[tuple[int, float]] = []
        while sizes[g] > MIN_FITTED_ROLLOUTS and len(measured) < MAX_FIT_TRIES:
            b = next(bb for bb in pl.batches if bb.group == g)
            eng, p, bank, idx, ridx, *_ = _inputs(pl, b)
            mem = _executable(eng, b.size, p, bank, idx, ridx).memory_analysis()
            need = float(mem.temp_size_in_bytes + mem.argument_size_in_bytes + mem.output_size_in_bytes)
            measured.append((b.size, need))
            if need <= budget:
                break
            fit = budget / (need / b.size)                    # bytes per rollout as measured here
            if len(measured) >= 2:                             # the line through the last two
                (s1, m1), (s2, m2) = measured[-2:]
                slope = (m1 - m2) / (s1 - s2)
                if slope > 0:
                    fit = (budget - (m2 - slope * s2)) / slope
            new = max(MIN_FITTED_ROLLOUTS, min(b.size - ndev, int(fit) // ndev * ndev))
            sizes[g] = new
            pl.batches = _cut(units, sizes)


def _bank_for(scs: list[scenario.Spec], camera_on: bool):
    if camera_on:
        return params.texture_bank(scs)
    return jnp.zeros(1, jnp.float32), [0] * len(scs)


def _group_bank(pl: Plan, group: int, camera_on: bool):
    """The texture bank of a group (every distinct floor texture of its
    conditions, so every batch of it has one shape) and each member condition's
    texture index; made once per plan and group, not per batch."""
    if group not in pl._banks:
        members = sorted({s.cond for bb in pl.batches if bb.group == group for s in bb.slices})
        bank, tex_ids = _bank_for([pl.conditions[ci][1] for ci in members], camera_on)
        pl._banks[group] = (bank, dict(zip(members, tex_ids)))
    return pl._banks[group]


def _shard(p: sim.Params, bank):
    """Split the rollout axis over this host's devices (no-op on one device);
    the texture bank is replicated."""
    devs = jax.local_devices()
    if len(devs) == 1:
        return p, bank
    from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
    mesh = Mesh(np.array(devs), ("rollout",))
    return (jax.device_put(p, NamedSharding(mesh, P("rollout"))),
            jax.device_put(bank, NamedSharding(mesh, P())))


def _pad(p: sim.Params, size: int) -> sim.Params:
    """Repeat the last rollout up to `size` (padding rows are dropped later)."""
    b = jax.tree_util.tree_leaves(p)[0].shape[0]
    if b == size:
        return p
    return jax.tree_util.tree_map(lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], size - b, 0)], 0), p)


@dataclasses.dataclass
class BatchResult:
    rows: list[dict[str, Any]]
    traces: dict[tuple[int, int], dict[str, np.ndarray]]
    compile_s: float    # lowering + compiling (about 0 when cached in this process)
    run_s: float        # the jitted call itself
    # (condition, rollout) -> the flight log's arrays (sim.Engine.run's records, one rollout)
    records: dict[tuple[int, int], dict[str, Any]] = dataclasses.field(default_factory=dict)


def _inputs(pl: Plan, b: Batch):
    """What a batch's compiled run takes: (engine, padded and sharded Params,
    texture bank, trace indices, record indices, [(condition, rollout)] of its
    rows, the traced [(row, (condition, rollout))], the recorded ones)."""
    eng = engine_of(pl, b)
    p, bank = _batch_inputs(pl, b, eng.static.camera)
    p, bank = _shard(_pad(p, b.size), bank)
    where = [(s.cond, r) for s in b.slices for r in range(s.r0, s.r1)]
    traced = [(i, cr) for i, cr in enumerate(where) if cr[1] in pl.trace_rollouts]
    idx = np.zeros(_trace_slots(pl, b.group, pl.trace_rollouts), np.int32)
    idx[:len(traced)] = [i for i, _ in traced]
    recorded = [(i, cr) for i, cr in enumerate(where) if cr[1] in pl.record_rollouts]
    ridx = np.zeros(_trace_slots(pl, b.group, pl.record_rollouts), np.int32)
    ridx[:len(recorded)] = [i for i, _ in recorded]
    return eng, p, bank, jnp.asarray(idx), jnp.asarray(ridx), where, traced, recorded


def _executable(eng: sim.Engine, size: int, p: sim.Params, bank, idx, ridx):
    """The AOT-compiled Engine.run for these input shapes, compiled once per process."""
    ckey = (eng.static, size, int(idx.shape[0]), int(ridx.shape[0]), tuple(np.shape(bank)),
            jax.tree_util.tree_structure(p), tuple(np.shape(x) for x in jax.tree_util.tree_leaves(p)))
    if ckey not in _COMPILED:
        _COMPILED[ckey] = sim.Engine.run.lower(eng, p, bank, idx, ridx).compile()
    return _COMPILED[ckey]


def run_batch(pl: Plan, b: Batch) -> BatchResult:
    """Fly one batch on the plan's engine and turn its final state into rows."""
    if pl.engine == "reference":
        return _run_batch_reference(pl, b)
    eng, p, bank, idx, ridx, where, traced, recorded = _inputs(pl, b)
    t0 = time.perf_counter()
    exe = _executable(eng, b.size, p, bank, idx, ridx)
    t1 = time.perf_counter()
    state, tr, rec = exe(p, bank, idx, ridx)
    state = jax.block_until_ready(jax.device_get(state))
    t2 = time.perf_counter()
    rows = _rows(pl, where, _columns(state, p, eng.static), eng.static.camera)
    traces = {}
    if tr is not None:
        tr = jax.device_get(tr)
        for j, (_, cr) in enumerate(traced):
            traces[cr] = {k: np.asarray(v)[:, j] for k, v in tr.items()}
    if eng.static.camera:
        first = {}
        for i, cr in traced:
            first.setdefault(cr[0], (i, cr))
        for i, cr in first.values():
            traces[cr].update(example_frames(eng, state, p, bank, i))
    records = {}
    if rec is not None:
        rec = jax.device_get(rec)
        for j, (i, cr) in enumerate(recorded):
            one = {k: jax.tree_util.tree_map(lambda x: np.asarray(x)[j] if k == "init" else np.asarray(x)[:, j], v)
                   for k, v in rec.items() if v is not None}
            records[cr] = {**one, "row": rows[i]}
    return BatchResult(rows=rows, traces=traces, compile_s=t1 - t0, run_s=t2 - t1, records=records)


def engine_of(pl: Plan, b: Batch) -> sim.Engine:
    return engine(params.static_of(pl.conditions[b.slices[0].cond][1]))


def _batch_inputs(pl: Plan, b: Batch, camera_on: bool):
    """A batch's Params (unpadded) and its group's texture bank."""
    conds = pl.conditions
    bank, tex_of = _group_bank(pl, b.group, camera_on)
    p = params.batch_params([(pl.noise[s.cond], conds[s.cond][1], s.r0, s.r1) for s in b.slices],
                            pl.rollouts, pl.seed, engine_of(pl, b).geo, [tex_of[s.cond] for s in b.slices])
    return p, bank


def _rows(pl: Plan, where: list[tuple[int, int]], cols: dict[str, np.ndarray], camera: bool) -> list[dict[str, Any]]:
    """The batch's rollout rows (harness/experiment/row.py declares their columns)."""
    conds = pl.conditions
    row.check_columns([*row.IDENTITY, *cols], camera)
    rows = []
    for i, (ci, r) in enumerate(where):
        ident = {"condition": ci, "noise_group": pl.noise[ci], "rollout": r, "seed": pl.seed,
                 "estimator": conds[ci].spec.estimator.variant}
        rows.append(row.make(ident, conds[ci].values, {
            k: (v[i].tolist() if np.ndim(v[i]) else v[i].item() if hasattr(v[i], "item") else v[i])
            for k, v in cols.items()}))
    return rows


def _run_batch_reference(pl: Plan, b: Batch) -> BatchResult:
    """The batch's rollouts on the reference engine, in lockstep (no traces)."""
    from harness.engine import reference
    for s in b.slices:
        reference.check_supported(pl.conditions[s.cond][1])
    static = engine_of(pl, b).static
    if static not in _REFERENCE:
        _REFERENCE[static] = reference.ReferenceEngine(static)
    ref = _REFERENCE[static]
    p, bank = _batch_inputs(pl, b, static.camera)
    bank = np.asarray(bank)
    where = [(s.cond, r) for s in b.slices for r in range(s.r0, s.r1)]
    one = lambda i: jax.tree_util.tree_map(lambda x: x[i], p)
    compile_s = ref.warm(one(0), batch=len(where))
    t1 = time.perf_counter()
    ps = [one(i) for i in range(len(where))]
    levels = [reference.mip_levels(bank, int(pi.camera.tex_id)) if static.camera else None for pi in ps]
    finals = [r.state for r in ref.fly_batch(ps, levels, [reference.camera_seed(pi) for pi in ps])]
    state = jax.tree_util.tree_map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *finals)
    t2 = time.perf_counter()
    return BatchResult(rows=_rows(pl, where, _columns(state, p, static), static.camera), traces={}, compile_s=compile_s, run_s=t2 - t1)


def example_frames(eng: sim.Engine, state, p: sim.Params, bank, i: int) -> dict[str, np.ndarray]:
    """A frame pair of rollout i at its final pose, the second one camera
    period on at its final velocity, with the flow sensor's region vectors:
    frame_prev, frame_cur (H, W) DN; flow_centres (n, 2) px; flow_vec (n, 2)
    px/frame, the region vectors before the Liang-Barsky filter; flow_valid
    (n,) textured and in range; flow_kept (n,) also kept by the filter."""
    one = jax.tree_util.tree_map(lambda x: jnp.asarray(x[i]), state)
    pi = jax.tree_util.tree_map(lambda x: x[i], p)
    prev, cur, d, valid, kept = _example_pair(eng, one, pi, bank)
    h, w = eng.static.cam_shape
    return {"frame_prev": np.asarray(prev, np.float32), "frame_cur": np.asarray(cur, np.float32), "flow_vec": np.asarray(d),
            "flow_valid": np.asarray(valid), "flow_kept": np.asarray(kept),
            "flow_centres": est_flow.region_centres(h, w, pi.flow.region_px)}


@functools.partial(sim.jit, static_argnums=(0,))
def _example_pair(eng: sim.Engine, one, pi: sim.Params, bank):
    """example_frames' frames and region flow, one compiled program (run op by op, its few
    hundred operations each compile on their own: 21 s in a fresh process on the 2-core
    machine, against about 1 s jitted and then from the persistent cache)."""
    st = eng.static
    kf = jnp.int32(st.n_steps // st.every_cam - 1)
    dt = st.every_cam * st.dt_s
    nxt = one.replace(data=one.data.replace(qpos=one.data.qpos.at[:3].add(one.data.qvel[:3] * dt)))
    prev, cur = eng.frame(one, kf, pi, bank), eng.frame(nxt, kf + 1, pi, bank)
    d, valid = est_flow.region_flow(prev, cur, pi.flow)
    _, kept = est_flow.lb_filter(d, valid, pi.flow)
    return prev, cur, d, valid, kept


def _trace_slots(pl: Plan, group: int, rollouts: tuple[int, ...]) -> int:
    """Trace (or record) positions compiled into the group's batches (the most any batch needs)."""
    return max((sum(1 for s in b.slices for r in range(s.r0, s.r1) if r in rollouts)
                for b in pl.batches if b.group == group), default=0)


def _columns(state, p: sim.Params, st: sim.Static) -> dict[str, np.ndarray]:
    """Per-rollout metric columns, (B,) each, from a batch's final state."""
    # A rollout the loss-of-position failsafe took over is not held: it gets the failsafe's cause
    # unless it then crashed (the crash is its outcome); its hold metrics stop at the trigger.
    sim_failed = np.asarray(state.status.failed)
    fs = np.asarray(state.status.failsafe) & ~sim_failed
    fs_cause = np.where(np.asarray(p.flight.failsafe_mode) == sim.FAILSAFE_LAND,
                        metrics.FAIL_FAILSAFE_LAND, metrics.FAIL_FAILSAFE_LEVEL)
    cause = np.where(fs, fs_cause, np.asarray(state.status.cause))
    cols = metrics.finalize(state.metrics, sim_failed | fs, cause)
    t_fs = np.where(np.asarray(state.status.failsafe), np.asarray(state.status.t_failsafe_s), np.nan)
    # when the hold ended: the failure, or the failsafe's trigger
    cols["t_fail_s"] = np.where(sim_failed, np.asarray(state.status.t_fail_s), np.where(fs, t_fs, np.nan))
    cols["t_failsafe_s"] = t_fs
    cols["failsafe_landed"] = np.asarray(state.status.landed).astype(bool)
    cols["outcome"] = np.array([rundir.outcome(c) for c in cols["failure_cause"]])
    # The final horizontal offset from the setpoint over the time flown (takeoff to the end, or to the
    # failure: failed rollouts are frozen where they failed), m/s.  A rate of the final offset, not a drift
    # measured along the flight.
    qpos = np.asarray(state.data.qpos, np.float64)
    sp = np.asarray(p.flight.pos_xy_sp_m)
    t_end = np.where(sim_failed, cols["t_fail_s"], st.n_steps * st.dt_s)   # a failsafe rollout flies to the end
    flown = np.maximum(t_end - np.asarray(p.flight.takeoff_at_s), 1e-3)
    cols["final_pos_err_m"] = np.hypot(qpos[:, 0] - sp[:, 0], qpos[:, 1] - sp[:, 1])
    cols["final_offset_rate_mps"] = cols["final_pos_err_m"] / flown
    cols["sonar_valid_frac"] = np.asarray(state.n_sonar_valid) / np.maximum(np.asarray(state.n_sonar), 1)
    cols["alt_kf_rejected"] = np.asarray(state.est.altitude.n_rejected_total).astype(np.int64)
    n_frames = np.maximum(np.asarray(state.n_frames), 1.0)
    none = np.full(qpos.shape[0], np.nan)
    cols["camera_on_frac"] = np.asarray(state.n_camera_on) / n_frames if st.camera else none
    cols["flow_quality_mean"] = np.asarray(state.flow_quality_sum) / n_frames if st.camera else none
    # the flow gate (issue 22): frames the innovation gate rejected (the chain's flow KF where the
    # variant gates, the EKF's flow gate), and its statistic's mean over the frames offered
    cols["flow_frames_gated"] = (np.asarray(state.est.flow.n_gated) + np.asarray(state.est.ekf.n_flow_gated)).astype(np.int64)
    cols["flow_nis_mean"] = np.where(np.asarray(state.n_flow_offered) > 0,
                                     np.asarray(state.flow_nis_sum) / np.maximum(np.asarray(state.n_flow_offered), 1.0), np.nan)
    # Variance of the true roll/pitch change between camera frames over the hold (rad^2), both axes pooled.
    w = state.dframe_rp
    var = np.asarray(w.m2).sum(-1) / np.maximum(2.0 * (np.asarray(w.n) - 1.0), 1.0)
    ok = st.camera & (np.asarray(w.n) >= 2) & ~cols["failed"]
    cols["dframe_att_var_rad2"] = np.where(ok, var, np.nan)
    cols["f_px"] = np.asarray(p.camera.f_px, np.float64)
    cols["frame_dt_s"] = np.asarray(p.est.flow.frame_dt_s, np.float64)
    cols["camera_z_b_m"] = np.asarray(p.camera.pos_b_m[..., 2], np.float64)   # the camera's body z (below the CG: < 0)
    cols["alt_sp_m"] = np.asarray(p.flight.h_set_m, np.float64)
    # the flow's tracking histogram (metrics.flow_track_add): frames in the gate, frames the estimator
    # used and frames it used and was right about, per metrics.FLOW_BIN_PX bin of true image motion,
    # lists of metrics.FLOW_BINS (stats.flow_ceiling)
    if st.camera:
        track = np.asarray(state.flow_track).astype(np.int64)
        cols["flow_track_n"], cols["flow_track_used"], cols["flow_track_ok"] = track[:, 0], track[:, 1], track[:, 2]
        cols["flow_track_bin_px"] = np.full(qpos.shape[0], metrics.FLOW_BIN_PX)
        cols["flow_track_abs_px"] = np.full(qpos.shape[0], metrics.FLOW_TRACK_ABS_PX)
        cols["flow_track_rel"] = np.full(qpos.shape[0], metrics.FLOW_TRACK_REL)
        cols["max_flow_px"] = np.asarray(p.flow.max_flow_px, np.float64)
    cols["hold_s"] = st.n_steps * st.dt_s - np.asarray(p.flight.hold_start_s, np.float64)   # the hold phase's length
    return cols


def run(scn: scenario.Scenario, batch_rollouts: int | None = None, engine: str = "mjx",
        display: str | None = None) -> rundir.Run:
    """Fly every batch of the scenario's plan in this process, in memory (no run directory: ``path`` is None).
    display: a name for a progress display on stderr (harness.experiment.progress), or None for none."""
    import datetime as dt
    from harness.experiment.progress import Tracker
    started = dt.datetime.now(dt.timezone.utc)
    pl = plan(scn, batch_rollouts, engine)
    rows, traces = [], {}
    track = Tracker(pl.batches, len(pl.conditions), name=display)
    try:
        for b in pl.batches:
            res = run_batch(pl, b)
            rows += res.rows
            traces.update(res.traces)
            track.finished(b, pl.flight_s(b), res.run_s, res.compile_s)
    finally:
        track.close()
    rows.sort(key=lambda r: (r["condition"], r["rollout"]))
    prov = rundir.provenance(scn.spec, started, dt.datetime.now(dt.timezone.utc), [str(d) for d in jax.devices()])
    return rundir.Run(path=None, name=scn.name, description=scn.description, key=None, rows=rows,
                      conditions=[c.values for c in pl.conditions], traces=traces, provenance=prov)
