"""Foreign flight logs onto the replay contract, by their file ending: PX4 ULog
(.ulg, harness.experiment.ulog) and ArduPilot DataFlash (.bin,
harness.experiment.dataflash)."""
from __future__ import annotations

import contextlib
import tempfile
from pathlib import Path
from typing import Any

from harness.errors import LogError

IMPORTABLE = (".ulg", ".bin")


def to_mcap(path: Path, out: Path, allow_sparse: bool = False) -> dict[str, Any]:
    """The log at `path` as an MCAP of the replay contract at `out` (see the importers)."""
    suffix = Path(path).suffix.lower()
    if suffix == ".ulg":
        from harness.experiment import ulog
        return ulog.to_mcap(Path(path), Path(out), allow_sparse=allow_sparse)
    if suffix == ".bin":
        from harness.experiment import dataflash
        return dataflash.to_mcap(Path(path), Path(out), allow_sparse=allow_sparse)
    raise LogError(f"{path}: not a log this harness imports (its ending must be one of {', '.join(IMPORTABLE)})")


@contextlib.contextmanager
def as_mcap(path: Path):
    """(the MCAP to read, the import's result or None): a .ulg or .bin imported into a
    temporary file for the block, an MCAP as it is."""
    path = Path(path)
    if path.suffix.lower() not in IMPORTABLE:
        yield path, None
        return
    with tempfile.TemporaryDirectory(prefix="harness-import-") as tmp:
        mc = Path(tmp) / (path.stem + ".mcap")
        res = to_mcap(path, mc)
        yield mc, res
