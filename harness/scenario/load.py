"""Reading scenario files: includes, paths relative to the file that names
them, ``--set`` overrides and validation, into one :class:`Scenario`.

Bad input raises :class:`harness.errors.ScenarioError`, whose message is one
line naming the file, the key path and what is allowed."""
from __future__ import annotations

import dataclasses
import functools
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from harness import paths
from harness.errors import ScenarioError
from harness.scenario.design import Condition, expand
from harness.scenario.schema import Spec
from harness.scenario.tree import _read_toml, _resolve_paths, parse_value, set_dotted
from harness.scenario.wording import _one_line, _override_behind

SCENARIO_DIR = paths.SCENARIO_DIR


@dataclasses.dataclass(frozen=True, eq=False)
class Scenario:
    """A scenario as loaded: where it came from (``source``: the file, or what
    the caller calls it), its resolved tree (includes merged, paths made
    absolute, ``--set`` applied; the design still in it) and its typed model
    ``spec``.  ``conditions`` expands the design once."""
    source: str
    tree: dict[str, Any]
    spec: Spec

    @functools.cached_property
    def conditions(self) -> list[Condition]:
        return expand(self.spec, self.tree, self.source)

    @property
    def name(self) -> str:
        return self.spec.name

    @property
    def description(self) -> str:
        return self.spec.description

    @property
    def rollouts(self) -> int:
        return self.spec.rollouts

    def with_sets(self, overrides: list[str]) -> "Scenario":
        """This scenario with more ``--set`` overrides (errors name this source)."""
        return load_tree(self.tree, self.source, overrides)


def load(path: str | Path, overrides: list[str] = ()) -> Scenario:
    """Read a scenario file (or a shipped one by its name under scenarios/),
    include, override and validate."""
    p = Path(path)
    if not p.exists() and (SCENARIO_DIR / p).exists():
        p = SCENARIO_DIR / p
    return load_tree(_read_toml(p), str(path), overrides)


def load_tree(raw: dict, source: str, overrides: list[str] = ()) -> Scenario:
    """:func:`load` of a scenario already read (a resolved scenario carries no
    includes): override and validate; errors name `source`."""
    for item in overrides:
        if "=" not in item:
            raise ScenarioError(f"--set {item}: expected key.path=value")
        k, v = item.split("=", 1)
        k = k.strip()
        value = parse_value(v.strip())
        # a path given on the command line is relative to the working directory
        value = _resolve_paths(set_dotted({}, k, value, source=f"--set {k}"), Path.cwd())
        for part in k.split("."):
            value = value[part]
        raw = set_dotted(raw, k, value, source=f"--set {k}")
    try:
        return Scenario(source=str(source), tree=raw, spec=Spec.model_validate(raw))
    except ValidationError as err:
        over = _override_behind(err, list(overrides))
        src = f"--set {over} (on {source})" if over else source
        raise ScenarioError(_one_line(src, err)) from None
