"""Run directories: rows as Parquet, the resolved scenario, provenance, summary,
report, traces.  Every file is written to a temporary name and renamed.

The one home of the run directory's format: where a batch's rows and traces
live (:func:`batch_path`, :func:`trace_path`), how every batch is gathered
(:func:`read_batches`), and how a finished run is read back (:func:`read_run`),
for the sweep's resume and for the reports alike.  Files only: no simulator."""
from __future__ import annotations

import dataclasses
import datetime as dt
import hashlib
import json
import os
import platform
import subprocess
import tomllib
from importlib import metadata
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import tomli_w
from harness import paths
from harness.errors import RunDirError
from harness.experiment import row

if TYPE_CHECKING:      # file formats only: reading a run directory needs no scenario schema (nor textures)
    from harness import scenario

# The numeric packages whose versions decide a rollout's numbers (in the run key and the platform fingerprint).
CODE_PACKAGES = ("jax", "jaxlib", "mujoco", "mujoco-mjx", "numpy", "opencv-python-headless", "scikit-image")
# What provenance.json records: those, and the packages that read, check and store the rows.
PACKAGES = CODE_PACKAGES + ("scipy", "pydantic", "pyarrow")
LOCK = paths.LOCK
# Instruction-set extensions that change XLA's CPU code (and so float results).
ISA = ("sse4_2", "avx", "avx2", "fma", "f16c", "avx512f", "avx512dq", "avx512bw", "avx512vl", "avx512_bf16",
       "avx512_fp16", "avx512_vnni", "amx_tile")


# A row's outcome class, from its failure_cause (harness/world/metrics.py FAIL_CAUSES): held (no cause),
# failsafe (the loss-of-position failsafe took over), crash (nan, hit_floor, tilt_over_60deg), flyaway.
OUTCOMES = ("held", "failsafe", "crash", "flyaway")


def outcome(cause: str) -> str:
    """A rollout's outcome class (OUTCOMES) from its failure cause."""
    if not cause:
        return "held"
    if cause.startswith("failsafe"):
        return "failsafe"
    return "flyaway" if cause == "flyaway" else "crash"


def _atomic(path: Path, write) -> None:
    tmp = path.with_name(path.name + ".tmp")
    write(tmp)
    os.replace(tmp, path)


def write_text(path: Path, text: str) -> None:
    _atomic(path, lambda p: p.write_text(text))


def _drop_none(x):
    if isinstance(x, dict):
        return {k: _drop_none(v) for k, v in x.items() if v is not None}
    if isinstance(x, list):
        return [_drop_none(v) for v in x]
    return x


def resolved_toml(sc: scenario.Spec) -> str:
    return tomli_w.dumps(_drop_none(sc.model_dump(mode="json")))


def git_commit(ignore: tuple[str, ...] = (), short: bool = False) -> str:
    """HEAD (abbreviated if `short`), with "-dirty" when tracked files (other than `ignore`, paths
    from the repository root) have uncommitted changes.  Outside a git
    repository (a copy of the tree, as on the GPU machine) the environment's
    HARNESS_COMMIT, which the copy's maker sets (`git describe --always
    --dirty` there); "unknown" without it."""
    fallback = os.environ.get("HARNESS_COMMIT") or "unknown"
    try:
        root = paths.ROOT
        out = subprocess.run(["git", "-C", str(root), "rev-parse", *(["--short"] if short else []), "HEAD"],
                             capture_output=True, text=True, timeout=5)
        if out.returncode != 0:
            return fallback
        changed = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                                 capture_output=True, text=True, timeout=5).stdout.splitlines()
        dirty = [ln for ln in changed if ln[3:].strip() not in ignore]
        return out.stdout.strip() + ("-dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return fallback


def provenance(sc: scenario.Spec, started: dt.datetime, ended: dt.datetime, devices: list[str]) -> dict[str, Any]:
    versions = {}
    for p in PACKAGES:
        try:
            versions[p] = metadata.version(p)
        except metadata.PackageNotFoundError:
            versions[p] = None
    return {
        "git_commit": git_commit(), "packages": versions, "python": platform.python_version(),
        "machine": platform.platform(), "devices": devices, "seed": sc.seed, "rollouts_per_condition": sc.rollouts,
        "started": started.isoformat(timespec="seconds"), "ended": ended.isoformat(timespec="seconds"),
    }


def fingerprint() -> dict[str, str]:
    """What must match for the exact check to apply: lock file, numeric
    packages, Python, CPU (model, ISA extensions, core count) and backend."""
    import jax
    model, flags = "unknown", set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            k, _, v = line.partition(":")
            if k.strip() == "model name" and model == "unknown":
                model = v.strip()
            elif k.strip() == "flags" and not flags:
                flags = set(v.split())
    except OSError:
        pass
    pkgs = []
    for p in CODE_PACKAGES:
        try:
            pkgs.append(f"{p}={metadata.version(p)}")
        except metadata.PackageNotFoundError:
            pkgs.append(f"{p}=-")
    try:
        lock = hashlib.sha256(LOCK.read_bytes()).hexdigest()[:16]
    except OSError:
        lock = "none"
    return {"lock_sha256": lock, "packages": " ".join(pkgs), "python": platform.python_version(),
            "machine": platform.machine(), "cpu": model, "isa": "+".join(f for f in ISA if f in flags),
            "cpu_count": str(os.cpu_count()), "backend": jax.default_backend(),
            "devices": " ".join(sorted({d.device_kind for d in jax.devices()}))}


def write_rows(path: Path, rows: list[dict[str, Any]], meta: dict[str, str] | None = None) -> None:
    """Rows as one Parquet file (lists and dicts as JSON text); `meta` goes
    into the file's schema metadata."""
    cols: dict[str, list] = {}
    for r in rows:
        for k in r:
            cols.setdefault(k, [])
    for r in rows:
        for k in cols:
            v = r.get(k)
            cols[k].append(row.encode(v))
    table = pa.table(cols)
    if meta:
        table = table.replace_schema_metadata({k.encode(): v.encode() for k, v in meta.items()})
    _atomic(path, lambda p: pq.write_table(table, p))


def read_rows(path: Path) -> list[dict[str, Any]]:
    return pq.read_table(path).to_pylist()


def read_meta(path: Path) -> tuple[dict[str, str], int]:
    """(schema metadata, row count) of a Parquet file; reads every column, so a
    truncated or corrupted file raises."""
    t = pq.read_table(path)
    meta = {k.decode(): v.decode() for k, v in (t.schema.metadata or {}).items()}
    return meta, t.num_rows


def write_traces(path: Path, traces: dict[tuple[int, int], dict[str, np.ndarray]]) -> None:
    flat = {f"c{c}_r{r}/{k}": v for (c, r), tr in traces.items() for k, v in tr.items()}
    _atomic(path, lambda p: np.savez_compressed(open(p, "wb"), **flat))


def read_traces(path: Path) -> dict[tuple[int, int], dict[str, np.ndarray]]:
    out: dict[tuple[int, int], dict[str, np.ndarray]] = {}
    with np.load(path) as z:
        for name in z.files:
            cr, k = name.split("/", 1)
            c, r = cr[1:].split("_r")
            out.setdefault((int(c), int(r)), {})[k] = z[name]
    return out


def write_json(path: Path, obj: Any) -> None:
    write_text(path, json.dumps(obj, indent=2, default=float) + "\n")


# ---- the run directory's layout, and reading it back -----------------------



MANIFEST = "manifest.json"              # the run key, the batch plan and the condition values
PROVENANCE = "provenance.json"          # machine, packages, commit, each invocation's timing
RESOLVED = "scenario.resolved.toml"     # the scenario as flown (includes merged, --set applied)
SUMMARY = "summary.json"                # the statistics (reports.summary.json_view)
REPORT_MD = "report.md"
REPORT_HTML = "report.html"
REGRESSION = "regression.json"        # the gate's verdict (harness regress)


def results_dir(out: Path) -> Path:
    return Path(out) / "results"


def read_manifest(out: Path) -> dict[str, Any] | None:
    """The manifest of a run directory, None when it has none; RunDirError when damaged."""
    f = Path(out) / MANIFEST
    if not f.exists():
        return None
    try:
        return json.loads(f.read_text())
    except json.JSONDecodeError as e:
        raise RunDirError(f"{f}: damaged manifest ({e.msg}); remove the run directory or pass another --out") from None
    except OSError as e:
        raise RunDirError(f"{f}: cannot be read: {e.strerror or e}") from None


def start(out: Path, manifest: dict[str, Any], resolved_toml_text: str) -> None:
    """A new run directory: its results folder, the resolved scenario and the manifest."""
    try:
        results_dir(out).mkdir(parents=True, exist_ok=True)
        write_text(Path(out) / RESOLVED, resolved_toml_text)
        write_json(Path(out) / MANIFEST, manifest)
    except OSError as e:
        raise RunDirError(f"{out}: cannot write: {e.strerror or e}") from None


def read_provenance(out: Path) -> dict[str, Any] | None:
    """provenance.json, None when missing or unreadable (a sweep then starts its invocation list anew)."""
    try:
        return json.loads((Path(out) / PROVENANCE).read_text())
    except (OSError, ValueError):
        return None


def write_provenance(out: Path, prov: dict[str, Any]) -> None:
    write_json(Path(out) / PROVENANCE, prov)


def rows_and_platform(path: Path) -> tuple[list[dict[str, Any]], str]:
    """Every finished batch's rows of a run directory (finished or not), and
    its platform in words from provenance.json ("?" when it has none)."""
    rows: list[dict[str, Any]] = []
    for f in sorted(results_dir(path).glob("batch-*.parquet")):
        rows += read_rows(f)
    prov = read_provenance(path)
    words = "?" if prov is None else (f"{','.join(prov.get('devices', []))} jax={prov.get('packages', {}).get('jax')} "
                                      f"commit={prov.get('git_commit', '?')[:12]}")
    return rows, words


def batch_path(out: Path, i: int) -> Path:
    """Batch i's rows (its commit marker)."""
    return results_dir(out) / f"batch-{i:05d}.parquet"


def trace_path(out: Path, i: int) -> Path:
    """Batch i's traced time series, if it traced any rollout."""
    return Path(out) / "traces" / f"batch-{i:05d}.npz"


def mcap_path(out: Path, cond: int, rollout: int) -> Path:
    """The flight log of a recorded rollout (output.record_rollouts; harness/experiment/flightlog.py)."""
    return Path(out) / "mcap" / f"{cond:03d}-{rollout:04d}.mcap"   # flight_logs() lists them


def flight_logs(out: Path) -> list[Path]:
    """The run's recorded flight logs (RUN_DIR/mcap/CCC-RRRR.mcap), sorted."""
    return sorted((Path(out) / "mcap").glob("*.mcap"))


def read_batches(out: Path, indices) -> tuple[list[dict[str, Any]], dict[tuple[int, int], dict[str, np.ndarray]]]:
    """The rows of the batches `indices`, sorted by (condition, rollout), and
    their traces.  A missing batch file raises RunDirError."""
    rows: list[dict[str, Any]] = []
    traces: dict[tuple[int, int], dict[str, np.ndarray]] = {}
    for i in indices:
        f = batch_path(out, i)
        if not f.exists():
            raise RunDirError(f"{f}: missing (the sweep has not finished; run it again to resume)")
        rows += read_rows(f)
        t = trace_path(out, i)
        if t.exists():
            traces.update(read_traces(t))
    rows.sort(key=lambda r: (r["condition"], r["rollout"]))
    return rows, traces


@dataclasses.dataclass
class Run:
    """A finished run directory, read back."""
    path: Path | None                          # the run directory (None: flown in memory, harness.run)
    name: str                                   # the scenario's name
    description: str
    key: str | None                             # the run key (manifest.json)
    rows: list[dict[str, Any]]                  # one per rollout, by (condition, rollout)
    conditions: list[dict[str, Any]]            # condition values, by condition index
    traces: dict[tuple[int, int], dict[str, np.ndarray]]
    provenance: dict[str, Any]
    tune: dict[str, Any] | None = None          # TUNE_FILE, where harness tune --compare flew the run
    summary: Any = None                         # reports.stats.RunStats, once the apps layer has computed it
    batches_flown: list[int] | None = None      # a sweep's batches flown by this call (harness.sweep)
    batches_reused: list[int] | None = None     # ... and found finished
    written: list[Path] | None = None           # summary and report files this call wrote beside the rows

    @property
    def table(self):
        """The rows as a typed ``pyarrow.Table`` (columns: harness/experiment/row.py)."""
        return row.table(self.rows)


# What harness tune leaves (harness/apps/tune.py): its fits, designs and noise fit;
# copied into the comparison's run directory so the report can show them.
TUNE_FILE = "tune.json"


def attach_tune(out: Path, tune_json: Path) -> dict[str, Any]:
    """Put harness tune's tune.json beside a comparison's rows (the report's
    gain-fitting section draws it); returns its contents."""
    import shutil
    shutil.copy(tune_json, Path(out) / TUNE_FILE)
    return json.loads((Path(out) / TUNE_FILE).read_text())


def read_run(path: str | Path) -> Run:
    """Read a finished run directory (what `harness sweep` wrote); RunDirError
    when it is not one."""
    path = Path(path)
    try:
        manifest = json.loads((path / MANIFEST).read_text())
        scen = tomllib.loads((path / RESOLVED).read_text())
        prov = json.loads((path / PROVENANCE).read_text())
    except (OSError, ValueError) as e:
        raise RunDirError(f"{path}: not a finished run directory ({type(e).__name__}: {e})") from None
    rows, traces = read_batches(path, [b["index"] for b in manifest["batches"]])
    conds = manifest.get("conditions")
    if conds is None:  # run directories written before the manifest listed them
        try:
            conds = [c["values"] for c in json.loads((path / SUMMARY).read_text())["conditions"]]
        except (OSError, ValueError, KeyError) as e:
            raise RunDirError(f"{path}: no condition list ({type(e).__name__})") from None
    tune = None
    if (path / TUNE_FILE).exists():
        try:
            tune = json.loads((path / TUNE_FILE).read_text())
        except (OSError, ValueError) as e:
            raise RunDirError(f"{path / TUNE_FILE}: unreadable ({type(e).__name__}: {e})") from None
    return Run(path=path, name=scen.get("name", path.name), description=scen.get("description", ""),
               key=manifest.get("run_key"), rows=rows, conditions=conds, traces=traces, provenance=prov, tune=tune)
