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
    ("tuning", {"harness", "reports", "harness_cli", "estimators", "mujoco", "plotly"}),
])
def test_layer_imports(pkg, forbidden):
    mods = _modules_after_import([pkg])
    assert not (_top(mods) & forbidden), sorted(_top(mods) & forbidden)
    if pkg == "reports":   # the run directory's file formats only, never the engine
        assert not {m for m in mods if m.startswith("harness.") and m not in ("harness.rundir", "harness.config")}, \
            sorted(m for m in mods if m.startswith("harness."))


# Inside harness/: the simulated world and the flight software it flies
# (ARCHITECTURE.md "Layers") below the shell that plans, runs and stores it.
WORLD = ("vehicle", "wind", "sensors", "camera", "textures", "metrics", "control", "sim")
SHELL = ("config", "params", "runner", "reference", "sweep", "rundir", "ray_backend", "tune", "flightlog", "replay")


def _harness_imports(path) -> set[str]:
    """The harness modules a source file imports (any depth of the file)."""
    import ast
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module == "harness":
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("harness."):
            out.add(node.module.split(".")[1])
        elif isinstance(node, ast.Import):
            out |= {a.name.split(".")[1] for a in node.names if a.name.startswith("harness.")}
    return out


def test_the_simulated_world_imports_no_shell_module():
    mods = {p.stem for p in (ROOT / "harness").glob("*.py")} - {"__init__", "__main__"}
    assert mods == set(WORLD) | set(SHELL), "a new harness module: place it in WORLD or SHELL (ARCHITECTURE.md)"
    for m in WORLD:
        bad = _harness_imports(ROOT / "harness" / f"{m}.py") & set(SHELL)
        assert not bad, f"harness/{m}.py imports the shell: {sorted(bad)}"
