"""Scenarios: the schema (schema.py, on fields.py), reading files (tree.py) into one
:class:`Scenario` (load.py), the design's expansion into conditions
(design.py), error wording (wording.py) and the reference page (reference.py).

The names a caller needs are here: ``scenario.load(path, sets)``,
``scenario.Scenario``, ``scenario.Condition``, ``scenario.Spec`` (one
condition's typed model) and ``scenario.ScenarioError``."""
from harness.errors import ScenarioError
from harness.scenario.design import Condition
from harness.scenario.load import SCENARIO_DIR, Scenario, load, load_tree
from harness.scenario.tree import parse_value, set_dotted
from harness.scenario.schema import Spec, flow_regions

__all__ = ["SCENARIO_DIR", "Condition", "Scenario", "ScenarioError", "Spec", "flow_regions", "load", "load_tree",
           "parse_value", "set_dotted"]
