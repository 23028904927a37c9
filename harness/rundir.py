"""Run directories: rows as Parquet, the resolved scenario, provenance, summary,
report, traces.  Every file is written to a temporary name and renamed."""
from __future__ import annotations

import datetime as dt
import hashlib
import json
import os
import platform
import subprocess
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import tomli_w

from harness import config

PACKAGES = ("jax", "jaxlib", "mujoco", "mujoco-mjx", "numpy", "scipy", "pydantic", "pyarrow")
# The numeric packages whose versions decide a rollout's numbers (in the run key and the platform fingerprint).
CODE_PACKAGES = ("jax", "jaxlib", "mujoco", "mujoco-mjx", "numpy", "opencv-python-headless", "scikit-image")
LOCK = Path(__file__).resolve().parent.parent / "requirements.lock"
# Instruction-set extensions that change XLA's CPU code (and so float results).
ISA = ("sse4_2", "avx", "avx2", "fma", "f16c", "avx512f", "avx512dq", "avx512bw", "avx512vl", "avx512_bf16",
       "avx512_fp16", "avx512_vnni", "amx_tile")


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


def resolved_toml(sc: config.Scenario) -> str:
    return tomli_w.dumps(_drop_none(sc.model_dump(mode="json")))


def git_commit(ignore: tuple[str, ...] = ()) -> str:
    """HEAD, with "-dirty" when tracked files (other than `ignore`, paths
    from the repository root) have uncommitted changes; "unknown" outside git."""
    try:
        root = Path(__file__).resolve().parent.parent
        out = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5)
        changed = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                                 capture_output=True, text=True, timeout=5).stdout.splitlines()
        dirty = [ln for ln in changed if ln[3:].strip() not in ignore]
        return out.stdout.strip() + ("-dirty" if dirty else "") if out.returncode == 0 else "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def provenance(sc: config.Scenario, started: dt.datetime, ended: dt.datetime, devices: list[str]) -> dict[str, Any]:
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
            cols[k].append(json.dumps(v) if isinstance(v, (list, dict)) else v)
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
