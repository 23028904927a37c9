"""Scenario trees (the TOML as nested dicts): reading a file with its includes,
paths made relative to the file that names them, merging, and dotted keys."""
from __future__ import annotations

import copy
import os
import tomllib
from pathlib import Path
from typing import Any

from harness.errors import ScenarioError
from harness.world import textures


def _merge(base: dict, over: dict) -> dict:
    out = copy.deepcopy(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


# Keys whose values are file paths: a relative one is taken from the directory
# of the file that names it (a --set one from the working directory).
PATH_KEYS = ("floor.texture",)


def _is_relative_path(key: str, v) -> bool:
    return (key == "floor.texture" and isinstance(v, str) and v != "" and v not in textures.KINDS
            and not Path(v).is_absolute())


def _resolve_paths(tree: dict, base: Path) -> dict:
    """The path values in one file's table (its own keys, its design's grid
    and cases), made absolute against ``base``; the tree is not modified."""
    def fix(key: str, v):
        return os.path.normpath(base / v) if _is_relative_path(key, v) else v

    def in_table(t: dict) -> dict:
        """A table of dotted or nested keys (the file's own, or a case's ``set``)."""
        out = dict(t)
        for k, v in t.items():
            if k in PATH_KEYS:
                out[k] = fix(k, v)
            elif isinstance(v, dict):
                for pk in PATH_KEYS:
                    head, _, tail = pk.partition(".")
                    if k == head and tail in v:
                        out[k] = {**v, tail: fix(pk, v[tail])}
        return out

    out = in_table(tree)
    design = tree.get("design")
    if isinstance(design, dict):
        design = dict(design)
        grid = design.get("grid")
        if isinstance(grid, dict):
            design["grid"] = {k: [fix(k, x) for x in vs] if isinstance(vs, list) else vs for k, vs in grid.items()}
        cases = design.get("cases")
        if isinstance(cases, list):
            design["cases"] = [{**c, "set": in_table(c["set"])} if isinstance(c, dict) and isinstance(c.get("set"), dict)
                               else c for c in cases]
        out["design"] = design
    return out


def _read_toml(path: Path, seen: tuple[Path, ...] = ()) -> dict:
    path = path.resolve()
    if path in seen:
        raise ScenarioError(f"{path}: include cycle through {' -> '.join(p.name for p in seen)}")
    try:
        with open(path, "rb") as f:
            raw = tomllib.load(f)
    except FileNotFoundError:
        raise ScenarioError(f"{path}: file not found") from None
    except UnicodeDecodeError as e:
        raise ScenarioError(f"{path}: not a UTF-8 text file (byte {e.start} is {e.object[e.start:e.start + 1]!r}; "
                            "a scenario is TOML)") from None
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError(f"{path}: not valid TOML: {e}") from None
    except OSError as e:
        raise ScenarioError(f"{path}: cannot be read ({e.strerror or e})") from None
    raw = _resolve_paths(raw, path.parent)
    includes = raw.pop("include", [])
    if isinstance(includes, str):
        includes = [includes]
    if not isinstance(includes, list) or not all(isinstance(i, str) for i in includes):
        raise ScenarioError(f"{path}: include: must be a file path or a list of paths")
    merged: dict = {}
    for inc in includes:
        merged = _merge(merged, _read_toml(path.parent / inc, seen + (path,)))
    return _merge(merged, raw)


def parse_value(text: str) -> Any:
    """A --set value in TOML syntax (``2``, ``true``, ``[1, 2]``); bare words are strings."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def set_dotted(tree: dict, key: str, value: Any, *, source: str) -> dict:
    out = copy.deepcopy(tree)
    node = out
    parts = key.split(".")
    for part in parts[:-1]:
        nxt = node.setdefault(part, {})
        if not isinstance(nxt, dict):
            raise ScenarioError(f"{source}: {key}: '{part}' is a value, not a table")
        node = nxt
    node[parts[-1]] = value
    return out
