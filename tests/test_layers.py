"""The layers of ARCHITECTURE.md, checked by importing each one alone in a
fresh process: estimators/ pulls in neither the simulator, I/O nor plotting;
harness/ never reaches reports/ or the shell above it; reports/ never
reaches the simulator."""
import json
import subprocess
import sys

import pytest

ROOT = __import__("pathlib").Path(__file__).resolve().parent.parent


def _modules_after_import(pkgs: list[str]) -> set[str]:
    code = ("import importlib, json, pkgutil, sys\n"
            f"for p in {pkgs!r}:\n"
            "    m = importlib.import_module(p)\n"
            "    for info in pkgutil.walk_packages(m.__path__, p + '.'):\n"
            "        if not info.name.endswith('__main__'):\n"
            "            importlib.import_module(info.name)\n"
            "print(json.dumps(sorted(sys.modules)))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    return set(json.loads(out.stdout.strip().splitlines()[-1]))


def _top(mods: set[str]) -> set[str]:
    return {m.split(".")[0] for m in mods}


@pytest.mark.parametrize("pkg, forbidden", [
    ("estimators", {"harness", "reports", "harness_cli", "mujoco", "pyarrow", "plotly", "cv2", "matplotlib"}),
    ("harness", {"reports", "harness_cli", "plotly"}),
    ("reports", {"harness_cli", "mujoco"}),
])
def test_layer_imports(pkg, forbidden):
    mods = _modules_after_import([pkg])
    assert not (_top(mods) & forbidden), sorted(_top(mods) & forbidden)
    if pkg == "reports":   # the run directory's file formats only, never the engine
        assert not {m for m in mods if m.startswith("harness.") and m not in ("harness.rundir", "harness.config")}, \
            sorted(m for m in mods if m.startswith("harness."))
