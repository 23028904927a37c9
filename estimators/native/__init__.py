"""The CPU's vision kernels in C++ (kernels.cc), called from jitted code as XLA FFI custom calls.

On the CPU, XLA runs the region LK's window reads and the texture's taps as scalar gather
loops; these kernels are the same arithmetic as :func:`estimators.flow._lk_level` (one level,
zero initial flow) and :func:`harness.world.camera.render`'s floor taps (one level of detail per frame),
written as loops a compiler vectorises.  tests/test_native.py holds them to the XLA path; the
bench measures what they buy (BENCHMARKS.md).

The shared library is compiled on first use with the system's C++ compiler (``CXX``, else
``g++``) against jaxlib's FFI headers, into a cache keyed by the source, the flags, jaxlib's
version and the CPU (``HARNESS_NATIVE_CACHE``, default ``~/.cache/harness/native``).  Where no
compiler is found or the build fails, :func:`available` is False with the reason in
:func:`unavailable_reason`, and the callers' "auto" kernels take the XLA path (the same
numbers to float rounding).  ``HARNESS_NATIVE=0`` turns the kernels off.
"""
from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

SOURCE = Path(__file__).with_name("kernels.cc")
FLAGS = ("-O3", "-march=native", "-ffp-contract=off", "-fno-fast-math", "-std=c++17", "-shared", "-fPIC",
         "-pthread")
_TARGETS = {"harness_region_lk": "HarnessRegionLk", "harness_floor_render": "HarnessFloorRender"}
_reason: str | None = None


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def _library() -> Path:
    """The compiled kernels (built here if the cache has none); RuntimeError if it cannot be built."""
    cxx = os.environ.get("CXX") or shutil.which("g++") or shutil.which("c++")
    if not cxx:
        raise RuntimeError("no C++ compiler (set CXX or install g++)")
    import jaxlib
    key = hashlib.sha256(SOURCE.read_bytes() + repr((FLAGS, cxx, jaxlib.__version__, platform.machine(),
                                                      _cpu_model())).encode()).hexdigest()[:16]
    cache = Path(os.environ.get("HARNESS_NATIVE_CACHE", Path.home() / ".cache" / "harness" / "native"))
    lib = cache / f"kernels-{key}.so"
    if lib.exists():
        return lib
    cache.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=cache) as d:      # built aside, then renamed: parallel builds are safe
        tmp = Path(d) / "kernels.so"
        cmd = [cxx, *FLAGS, "-I", jax.ffi.include_dir(), str(SOURCE), "-o", str(tmp)]
        r = subprocess.run(cmd, capture_output=True, text=True)
        if r.returncode:
            raise RuntimeError(f"{' '.join(cmd)} failed: {r.stderr.strip().splitlines()[-1] if r.stderr else r.returncode}")
        os.replace(tmp, lib)
    return lib


@functools.lru_cache(maxsize=None)
def _registered() -> bool:
    global _reason
    if os.environ.get("HARNESS_NATIVE", "1") == "0":
        _reason = "HARNESS_NATIVE=0"
        return False
    try:
        so = ctypes.cdll.LoadLibrary(str(_library()))
        for name, symbol in _TARGETS.items():
            jax.ffi.register_ffi_target(name, jax.ffi.pycapsule(getattr(so, symbol)), platform="cpu")
    except (RuntimeError, OSError, AttributeError) as e:
        _reason = str(e)
        if jax.default_backend() == "cpu":
            import warnings
            warnings.warn(f"estimators.native: the CPU's vision kernels are not built ({_reason}); "
                          "the LK and the texture taps take XLA's path", RuntimeWarning, stacklevel=2)
        return False
    return True


def available() -> bool:
    """The kernels can run here: the default backend is the CPU and the library is built."""
    return jax.default_backend() == "cpu" and _registered()


def unavailable_reason() -> str | None:
    """Why :func:`available` is False (None where it is True or was not asked)."""
    return _reason if jax.default_backend() == "cpu" else f"backend {jax.default_backend()}"


def _check():
    if not _registered():
        raise RuntimeError(f"estimators.native: the CPU kernels are not available ({_reason})")


def region_lk(prev, cur, centres, region: int, iters: int):
    """:func:`estimators.flow._lk_level` from a zero flow, one level: prev, cur (H, W) DN (any
    real dtype; read as float32), centres (n, 2) px -> (d (n, 2) px/frame, min_eig (n,) per px)."""
    _check()
    n = np.shape(centres)[0]
    call = jax.ffi.ffi_call("harness_region_lk", (jax.ShapeDtypeStruct((n, 2), jnp.float32),
                                                   jax.ShapeDtypeStruct((n,), jnp.float32)),
                            vmap_method="expand_dims")
    return call(jnp.asarray(prev, jnp.float32), jnp.asarray(cur, jnp.float32), jnp.asarray(centres, jnp.float32),
                region=np.int64(region), iters=np.int64(iters))


def floor_render(bank, base, ray_m, cam_w, lod, texel_m, offsets, sizes, shape: tuple[int, int]):
    """:func:`harness.world.camera.render`'s grey levels of a floor-only frame, before the
    photometry: bank (N,) float32 (params.texture_bank's flat bank), base () int32 (the texture's
    first texel), ray_m (3, 3) the pixel (col, row, 1) -> world ray matrix, cam_w (3,) m the
    camera in the world, lod () and texel_m (), offsets and sizes (levels,) the atlas layout ->
    grey (H, W) float32, 0 where the pixel does not see the floor."""
    _check()
    call = jax.ffi.ffi_call("harness_floor_render", jax.ShapeDtypeStruct(tuple(shape), jnp.float32),
                            vmap_method="expand_dims")
    return call(jnp.asarray(bank, jnp.float32), jnp.asarray(base, jnp.int32), jnp.asarray(ray_m, jnp.float32),
                jnp.asarray(cam_w, jnp.float32), jnp.asarray(lod, jnp.float32), jnp.asarray(texel_m, jnp.float32),
                jnp.asarray(offsets, jnp.int32), jnp.asarray(sizes, jnp.int32))
