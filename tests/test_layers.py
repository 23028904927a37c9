"""The layers of ARCHITECTURE.md, read from the folders.

Every module of ours belongs to the layer its folder names (``LAYERS``, bottom
first); an import may point down or sideways, never up, and the module graph
(lazy imports inside functions included) has no cycle.  Then each package is
imported alone in a fresh process, to check what it pulls in from outside:
estimators/ neither the simulator, I/O nor plotting; reports/ never the
engine."""
import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("harness", "estimators", "reports", "tuning")

# Bottom first.  A module's layer is the first prefix of its dotted name found here.
LAYERS = (
    ("foundation", ("estimators", "tuning", "harness.paths", "harness.errors")),
    ("world", ("harness.world",)),
    ("scenario", ("harness.scenario",)),
    ("engine", ("harness.engine",)),
    ("experiment", ("harness.experiment",)),
    ("reports", ("reports",)),
    ("apps", ("harness.apps",)),
    ("front", ("harness.cli", "harness.api", "harness.__main__", "harness")),
)


def layer_of(mod: str) -> int:
    for i, (_, prefixes) in enumerate(LAYERS):
        if any(mod == p or mod.startswith(p + ".") for p in prefixes):
            return i
    raise KeyError(mod)


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for p in sorted((ROOT / pkg).rglob("*.py")):
            rel = p.relative_to(ROOT).with_suffix("")
            parts = list(rel.parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = p
    return out


def _imports(path: Path, name: str, known: set[str]) -> set[str]:
    """Our modules that a file imports, at any depth of the file (lazy imports too)."""
    out = set()
    pkg = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = pkg.split(".")[: len(pkg.split(".")) - node.level + 1]
                base = ".".join(up + ([base] if base else []))
            targets = [f"{base}.{a.name}" for a in node.names]
            if not any(x in known for x in targets):     # "from pkg import name": the package; "from pkg import mod": the module
                targets.append(base)
        else:
            continue
        for t in targets:
            while t and t not in known:
                t = t.rpartition(".")[0]
            if t and t != name:
                out.add(t)
    return out


def _graph() -> dict[str, set[str]]:
    mods = _modules()
    known = set(mods)
    return {m: _imports(p, m, known) - {m} for m, p in mods.items()}


def test_every_module_has_a_layer():
    for m in _modules():
        layer_of(m)   # raises for a module outside every layer's folder


def test_no_module_imports_a_layer_above_its_own():
    bad = []
    for m, deps in _graph().items():
        if m == "harness":          # the package's own __init__: the API's lazy names (front layer)
            continue
        for d in deps:
            if d == "harness":      # a package parent imported only to reach a sibling ("from harness import paths")
                continue
            if layer_of(d) > layer_of(m):
                bad.append(f"{m} ({LAYERS[layer_of(m)][0]}) imports {d} ({LAYERS[layer_of(d)][0]})")
    assert not bad, "\n".join(sorted(bad))


def _cycles(g: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, out, n = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = n[0]
        n[0] += 1
        stack.append(v)
        on.add(v)
        for w in g.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    sys.setrecursionlimit(10000)
    for v in g:
        if v not in index:
            visit(v)
    return out


def test_no_import_cycle():
    g = {m: {d for d in deps if d != "harness"} for m, deps in _graph().items() if m != "harness"}
    assert not _cycles(g), _cycles(g)


def test_the_cycle_check_finds_a_cycle():
    """The checker itself: a planted two-module cycle and a three-module one are found."""
    assert _cycles({"a": {"b"}, "b": {"a"}, "c": {"a"}}) == [["a", "b"]]
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_the_up_check_sees_an_upward_import(tmp_path):
    """The parser resolves absolute, relative and lazy imports to our modules."""
    f = tmp_path / "m.py"
    f.write_text("def f():\n    from harness.apps import tune\n    from . import rundir\n")
    known = set(_modules())
    got = _imports(f, "harness.experiment.m", known)
    assert got == {"harness.apps.tune", "harness.experiment.rundir"}
    assert layer_of("harness.apps.tune") > layer_of("harness.experiment.m")


def _modules_after_import(pkgs: list[str]) -> set[str]:
    code = ("import importlib, json, pkgutil, sys\n"
            f"for p in {pkgs!r}:\n"
            "    m = importlib.import_module(p)\n"
            "    for info in pkgutil.walk_packages(getattr(m, '__path__', []), p + '.'):\n"
            "        if not info.name.endswith('__main__'):\n"
            "            importlib.import_module(info.name)\n"
            "print(json.dumps(sorted(sys.modules)))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    return set(json.loads(out.stdout.strip().splitlines()[-1]))


def _top(mods: set[str]) -> set[str]:
    return {m.split(".")[0] for m in mods}


@pytest.mark.parametrize("pkg, forbidden", [
    ("estimators", {"harness", "reports", "mujoco", "pyarrow", "plotly", "cv2", "matplotlib"}),
    ("tuning", {"harness", "reports", "estimators", "mujoco", "plotly"}),
    ("reports", {"mujoco", "cv2"}),
])
def test_package_imports_alone(pkg, forbidden):
    mods = _modules_after_import([pkg])
    assert not (_top(mods) & forbidden), sorted(_top(mods) & forbidden)
    if pkg == "reports":   # the run directory's format and the scenario schema only, never the engine
        bad = {m for m in mods if m.startswith("harness.") and not m.startswith(
            ("harness.experiment.rundir", "harness.experiment.row", "harness.scenario", "harness.errors",
             "harness.paths", "harness.world.textures", "harness.experiment"))}
        assert not bad, sorted(bad)
        assert "harness.engine.sim" not in mods and "harness.experiment.runner" not in mods


def test_importing_the_package_loads_no_layer():
    """``import harness`` (and so any ``harness.x.y``) costs nothing: the API's names load on use."""
    mods = _modules_after_import([])  # baseline
    code = "import harness, json, sys; print(json.dumps(sorted(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    got = set(json.loads(out.stdout.strip().splitlines()[-1])) - mods
    assert not {m for m in got if m.startswith("harness.")} - {"harness.paths", "harness.errors"}, sorted(got)
    assert "jax" not in got and "mujoco" not in got
