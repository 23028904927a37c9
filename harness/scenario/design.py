"""A scenario's design (``design.cases`` x ``design.grid`` x ``design.random``
points) expanded into its conditions; :attr:`Scenario.conditions` calls it."""
from __future__ import annotations

import itertools
from typing import Any, NamedTuple

from pydantic import ValidationError

from harness.errors import ScenarioError
from harness.scenario.schema import Spec
from harness.scenario.tree import set_dotted
from harness.scenario.wording import _one_line


class Condition(NamedTuple):
    """One point of a scenario's design: its values (dotted keys, e.g.
    ``{"case": "indoor", "wind.mean_speed_mps": 2.0}``) and its typed model."""
    values: dict[str, Any]
    spec: Spec


def expand(sc: Spec, raw: dict, source: str = "scenario") -> list[Condition]:
    """Expand the design (cases x grid x random points) into [(condition
    values, scenario)] (a single plain condition when the design is empty).
    Condition values are dotted keys."""
    grid_keys = list(sc.design.grid)
    grid_vals = [sc.design.grid[k] for k in grid_keys]
    cases = sc.design.cases or [None]
    base = {k: v for k, v in raw.items() if k != "design"}
    out = []
    points = sc.design.random.points() if sc.design.random else [{}]
    for case in cases:
        for combo, pt in itertools.product(itertools.product(*grid_vals) if grid_keys else [()], points):
            values: dict[str, Any] = {}
            tree = base
            if case is not None:
                values["case"] = case.name
                for k, v in case.set.items():
                    values[k] = v
                    tree = set_dotted(tree, k, v, source=f"{source}: design.cases[{case.name}]")
            for k, v in zip(grid_keys, combo):
                values[k] = v
                tree = set_dotted(tree, k, v, source=f"{source}: design.grid.{k}")
            for k, v in pt.items():
                values[k] = v
                tree = set_dotted(tree, k, v, source=f"{source}: design.random.ranges.{k}")
            try:
                out.append(Condition(values, Spec.model_validate(tree)))
            except ValidationError as err:
                raise ScenarioError(_one_line(f"{source} (condition {values})", err)) from None
    if not out:
        raise ScenarioError(f"{source}: design: expands to no condition")
    return out
