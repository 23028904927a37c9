"""A sweep into a run directory: one Parquet file per finished batch, resumable.

A run is keyed by the hash of the resolved scenario and the code version
(:func:`run_key`).  ``RUN_DIR/manifest.json`` holds the key and the batch
plan; ``results/batch-NNNNN.parquet`` (written to a temporary name and
renamed) is a batch's commit marker, and carries the run key, batch index
and row count in its metadata.  Re-running the same sweep skips every batch
whose file checks out and recomputes the rest, including damaged ones, so an
interrupted sweep ends with the rows of an uninterrupted one.

Backends: this process (one or several local devices, the rollout axis
sharded by :mod:`harness.experiment.runner`) or a Ray cluster, one task per batch."""
from __future__ import annotations

import dataclasses
import datetime as dt
import hashlib
import json
import os
import sys
from importlib import metadata
from pathlib import Path
from typing import Callable, Iterator

import jax
import numpy as np

from harness import scenario
from harness.experiment import rundir, runner
from harness.experiment.progress import Progress, Tracker
from harness.experiment.rundir import RunDirError, batch_path, trace_path  # the run directory's format lives in rundir
from harness import paths

CODE_DIRS = ("harness", "estimators")
ROOT = paths.ROOT


def code_version() -> str:
    """Hash of the simulation and estimator sources and the numeric packages'
    versions: what decides a rollout's numbers (reports/ is not in it)."""
    h = hashlib.sha256()
    for d in CODE_DIRS:
        for p in sorted((ROOT / d).rglob("*")):
            if p.suffix in (".py", ".xml") and "__pycache__" not in p.parts:
                h.update(str(p.relative_to(ROOT)).encode() + b"\0" + p.read_bytes() + b"\0")
    for pkg in rundir.CODE_PACKAGES:
        try:
            h.update(f"{pkg}={metadata.version(pkg)}\0".encode())
        except metadata.PackageNotFoundError:
            h.update(f"{pkg}=-\0".encode())
    return h.hexdigest()[:16]


def run_key(sc: scenario.Spec, engine: str = "mjx") -> str:
    h = hashlib.sha256(rundir.resolved_toml(sc).encode() + b"\0" + code_version().encode()
                       + (b"" if engine == "mjx" else b"\0engine=" + engine.encode()))
    return h.hexdigest()[:16]


def default_dir(sc: scenario.Spec, key: str, base: Path = Path("runs")) -> Path:
    """Keyed by the run, so running the same sweep again resumes it."""
    return base / f"{sc.name}-{key[:10]}"


def _batch_to_json(b: runner.Batch) -> dict:
    return {"index": b.index, "group": b.group, "size": b.size, "slices": [[s.cond, s.r0, s.r1] for s in b.slices]}


def _batch_from_json(d: dict) -> runner.Batch:
    return runner.Batch(index=d["index"], group=d["group"], size=d["size"],
                        slices=tuple(runner.Slice(*s) for s in d["slices"]))


def check_batch(out: Path, key: str, b: runner.Batch) -> str | None:
    """None if the batch's files are whole and belong to this run, else why not."""
    p = batch_path(out, b.index)
    if not p.exists():
        return "missing"
    try:
        meta, n = rundir.read_meta(p)
    except Exception as e:  # noqa: BLE001 -- any unreadable file is damaged, never data
        return f"unreadable ({type(e).__name__})"
    if meta.get("run_key") != key or meta.get("batch") != str(b.index) or n != b.n_rollouts:
        return "belongs to another run or has the wrong row count"
    if meta.get("traces") == "1":
        try:
            rundir.read_traces(trace_path(out, b.index))
        except Exception as e:  # noqa: BLE001
            return f"trace file unreadable ({type(e).__name__})"
    return None


BatchRunner = Callable[[runner.Plan, list[runner.Batch]], Iterator[tuple[runner.Batch, runner.BatchResult]]]


def local_backend(pl: runner.Plan, todo: list[runner.Batch]):
    for b in todo:
        yield b, runner.run_batch(pl, b)


@dataclasses.dataclass
class SweepResult:
    out: Path
    run: rundir.Run             # the run as written (rows read back through rundir, the one reader)
    computed: list[int]         # batch indices flown by this invocation
    reused: list[int]           # batch indices found finished
    progress: Progress


def sweep(scn: scenario.Scenario, out: Path | None = None, batch_rollouts: int | None = None,
          backend: BatchRunner = local_backend, display: bool = True, engine: str = "mjx") -> SweepResult:
    """Fly the scenario's batches that `out` lacks, then gather every batch's rows.
    Scenario errors surface before anything is written."""
    sc = scn.spec
    pl = runner.plan(scn, batch_rollouts, engine)   # expands and validates every condition first
    key, version = run_key(sc, engine), code_version()
    out = Path(out) if out is not None else default_dir(sc, key)
    started = dt.datetime.now(dt.timezone.utc)
    m = rundir.read_manifest(out)
    if m is not None:
        if m.get("run_key") != key:
            raise RunDirError(f"{out}: holds another sweep (run key {m.get('run_key')}, this one {key}); "
                              "pass another --out")
        pl.batches = [_batch_from_json(d) for d in m["batches"]]   # the plan it was started with
        started = dt.datetime.fromisoformat(m["started"])
    else:
        rundir.start(out, {"run_key": key, "code_version": version, "scenario": sc.name, "engine": engine,
                           "batch_rollouts": batch_rollouts or runner.default_batch_rollouts(),
                           "started": started.isoformat(timespec="seconds"),
                           "batches": [_batch_to_json(b) for b in pl.batches],
                           "conditions": [c[0] for c in pl.conditions]}, rundir.resolved_toml(sc))
    try:
        rundir.results_dir(out).mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise RunDirError(f"{out}: cannot write: {e.strerror or e}") from None
    reused, todo = [], []
    for b in pl.batches:
        why = check_batch(out, key, b)
        if why is None:
            reused.append(b.index)
        else:
            if why != "missing":
                print(f"harness: batch {b.index}: {why}; recomputing it", file=sys.stderr)
            todo.append(b)
    track = Tracker(pl.batches, len(pl.conditions), already=reused, name=sc.name if display else None)
    pr = track.pr
    computed = []
    try:
        for b, res in backend(pl, todo):
            try:
                if res.records:        # before the rows: a batch's rows are its commit marker
                    write_logs(out, pl, res.records, sc, key)
                if res.traces:
                    trace_path(out, b.index).parent.mkdir(exist_ok=True)
                    rundir.write_traces(trace_path(out, b.index), res.traces)
                rundir.write_rows(batch_path(out, b.index), res.rows,
                                  {"run_key": key, "batch": str(b.index), "traces": "1" if res.traces else "0"})
            except OSError as e:
                raise RunDirError(f"{out}: cannot write batch {b.index}: {e.strerror or e}; "
                                  f"{len(track.done)} finished batch(es) kept, run the same command again to resume") from None
            computed.append(b.index)
            track.finished(b, pl.flight_s(b), res.run_s, res.compile_s)
    finally:
        track.close()
    rows, traces = gather(out, pl)
    ended = dt.datetime.now(dt.timezone.utc)
    try:
        prov = _write_provenance(out, sc, pl, started, ended, pr, computed, key, version)
    except OSError as e:
        raise RunDirError(f"{out}: cannot write the provenance: {e.strerror or e}; every batch is kept") from None
    run = rundir.Run(path=out, name=sc.name, description=sc.description, key=key, rows=rows,
                     conditions=[c.values for c in pl.conditions], traces=traces, provenance=prov)
    return SweepResult(out=out, run=run, computed=computed, reused=reused, progress=pr)


def write_logs(out: Path, pl: runner.Plan, records: dict, sc: scenario.Spec, key: str) -> list[Path]:
    """A batch's recorded rollouts as MCAP flight logs, RUN_DIR/mcap/CCC-RRRR.mcap.  Several logs are
    written in parallel, one process per CPU core (a log is some 10^5 JSON messages through the mcap
    package's Python writer, about 2 s each at the 250 Hz camera on one core; flightlog.write_rollouts)."""
    from harness.experiment import flightlog
    from harness.world import metrics
    from harness.engine import params
    prov = rundir.provenance(sc, dt.datetime.now(dt.timezone.utc), dt.datetime.now(dt.timezone.utc),
                             [str(d) for d in jax.devices()])
    fail_names = tuple(metrics.FAIL_CAUSES[i] or "none" for i in sorted(metrics.FAIL_CAUSES))
    jobs = []
    for (ci, r), rec in sorted(records.items()):
        values, csc = pl.conditions[ci]
        st = params.static_of(csc)
        eng = runner.engine(st)
        cam_pos = csc.camera.mount_offset_m if csc.camera.mount_offset_m is not None else eng.geo.camera_pos_b
        g = flightlog.Geometry(
            physics_hz=st.physics_hz, every_cam=st.every_cam, every_sonar=st.every_sonar,
            image_hw=st.cam_shape, f_px=params.focal_px(csc),
            gate_h_m=(csc.gains.flow.gate_h_min_m, csc.gains.flow.gate_h_max_m),
            cam_pos_b_m=tuple(float(v) for v in np.asarray(cam_pos)), region_px=csc.flow.region_px,
            floor_size_m=metrics.FLYAWAY_M, camera=st.camera,
            boxes=[(list(b.center_m), list(b.size_m), float(b.height_m)) for b in csc.world.boxes])
        meta = {"scenario": {"toml": rundir.resolved_toml(csc)},
                "rollout": {"run_key": key, "scenario": csc.name, "condition_index": str(ci),
                            "condition": json.dumps(values, default=str), "rollout": str(r), "seed": str(pl.seed),
                            "noise_group": str(pl.noise[ci]), "variant": csc.estimator.variant,
                            "hold_start_s": json.dumps(csc.flight.hold_start_s),
                            "time_offset_ns": json.dumps(1_000_000_000 // st.physics_hz)},
                "provenance": {k: (v if isinstance(v, str) else json.dumps(v)) for k, v in prov.items()}}
        path = rundir.mcap_path(out, ci, r)
        path.parent.mkdir(parents=True, exist_ok=True)
        jobs.append((path, jax.device_get(rec), g, meta, csc.output.record_image_every, fail_names))
    flightlog.write_rollouts(jobs, len(os.sched_getaffinity(0)))
    return [job[0] for job in jobs]


def gather(out: Path, pl: runner.Plan) -> tuple[list[dict], dict]:
    """Every batch's rows and traces (from their files, through the run
    directory's one reader, so a resumed run reads what an uninterrupted one
    does and what the reports read), rows sorted by (condition, rollout)."""
    return rundir.read_batches(out, [b.index for b in pl.batches])


def _write_provenance(out: Path, sc, pl: runner.Plan, started, ended, pr: Progress, computed: list[int],
                      key: str, version: str) -> dict:
    import jax
    prov = rundir.provenance(sc, started, ended, [str(d) for d in jax.devices()])
    prev = rundir.read_provenance(out)
    before = prev.get("invocations", []) if isinstance(prev, dict) else []
    this = {"ended": ended.isoformat(timespec="seconds"), "batches_flown": computed,
            "flight_s": pr.flight_s, "run_s": pr.run_s, "compile_s": pr.compile_s,
            "flight_s_per_s": pr.flight_s_per_s if computed else None}
    prov.update(run_key=key, code_version=version, n_batches=len(pl.batches),
                invocations=before + [this])
    rundir.write_provenance(out, prov)
    return prov
