"""Test configuration, as diffrax does it: strict dtype promotion (no silent
float64/int mixing) and the persistent compilation cache on."""
import os
from pathlib import Path

import jax
import pytest

ROOT = Path(__file__).resolve().parent.parent
jax.config.update("jax_numpy_dtype_promotion", "strict")
jax.config.update("jax_compilation_cache_dir", os.environ.get("JAX_COMPILATION_CACHE_DIR", str(ROOT / ".cache" / "jax")))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


@pytest.fixture(scope="session")
def root() -> Path:
    return ROOT
