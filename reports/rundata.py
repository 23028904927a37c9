"""Read a finished run directory (what `harness sweep` wrote) for reporting.
Reads files only; never runs the simulator."""
from __future__ import annotations

import dataclasses
import json
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from harness import rundir  # the run directory's file formats (no simulator)


class RunDataError(Exception):
    """A directory that is not a finished run (one line, for the CLI)."""


@dataclasses.dataclass
class RunData:
    path: Path
    name: str
    description: str
    rows: list[dict[str, Any]]                  # one per rollout, by (condition, rollout)
    conditions: list[dict[str, Any]]            # condition values, by condition index
    traces: dict[tuple[int, int], dict[str, np.ndarray]]
    provenance: dict[str, Any]


def load(path: str | Path) -> RunData:
    path = Path(path)
    try:
        manifest = json.loads((path / "manifest.json").read_text())
        scen = tomllib.loads((path / "scenario.resolved.toml").read_text())
        prov = json.loads((path / "provenance.json").read_text())
    except (OSError, ValueError) as e:
        raise RunDataError(f"{path}: not a finished run directory ({type(e).__name__}: {e})") from None
    rows: list[dict[str, Any]] = []
    traces: dict[tuple[int, int], dict[str, np.ndarray]] = {}
    for b in manifest["batches"]:
        f = path / "results" / f"batch-{b['index']:05d}.parquet"
        if not f.exists():
            raise RunDataError(f"{f}: missing (the sweep has not finished; run it again to resume)")
        rows += rundir.read_rows(f)
        t = path / "traces" / f"batch-{b['index']:05d}.npz"
        if t.exists():
            traces.update(rundir.read_traces(t))
    rows.sort(key=lambda r: (r["condition"], r["rollout"]))
    conds = manifest.get("conditions")
    if conds is None:  # run directories written before the manifest listed them
        try:
            conds = [c["values"] for c in json.loads((path / "summary.json").read_text())["conditions"]]
        except (OSError, ValueError, KeyError) as e:
            raise RunDataError(f"{path}: no condition list ({type(e).__name__})") from None
    return RunData(path=path, name=scen.get("name", path.name), description=scen.get("description", ""),
                   rows=rows, conditions=conds, traces=traces, provenance=prov)
