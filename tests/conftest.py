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


@pytest.fixture(scope="session")
def root() -> Path:
    return ROOT
