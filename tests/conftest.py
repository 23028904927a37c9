"""Test configuration, as diffrax does it: strict dtype promotion (no silent
float64/int mixing) and the persistent compilation cache on.

The console-script runs that tests start (``harness run``, ``sweep``, ``tune``,
``replay``; Ray's workers) inherit the strict promotion through the
environment: JAX names a program's helper functions differently under the two
promotion modes, so without it a subprocess never gets a persistent-cache hit
on a program this process (or the other xdist worker) compiled, and each
closed-loop program it flies costs a second compile of half a minute."""
import os
from pathlib import Path

import jax
import pytest

ROOT = Path(__file__).resolve().parent.parent
os.environ["JAX_NUMPY_DTYPE_PROMOTION"] = "strict"   # subprocesses: the same programs, the same cache keys
jax.config.update("jax_numpy_dtype_promotion", "strict")
jax.config.update("jax_compilation_cache_dir", os.environ.get("JAX_COMPILATION_CACHE_DIR", str(ROOT / ".cache" / "jax")))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


# The files that take longest on the 2-core CI machine with a cold cache (each a few minutes of
# worker time: their closed-loop compiles and flights; docs/testing.md#time), collected first:
# `--dist loadfile` hands each xdist worker the next file in collection order as it frees, so the
# long ones start at once and the many short files fill in around them, and neither worker sits
# idle at the end waiting on the other's last long file.  The rest keep pytest's order.
LONGEST_FIRST = ("test_closed_loop.py", "test_report.py", "test_sweep.py", "test_flightlog.py",
                 "test_closed_loop_flow.py", "test_tune.py", "test_reference.py")


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))     # stable: each file's own order kept


@pytest.fixture(scope="session")
def root() -> Path:
    return ROOT
