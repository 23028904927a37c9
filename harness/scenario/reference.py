"""The scenario reference page (``harness reference``, docs/scenario-reference.md), generated from the schema."""
from __future__ import annotations

from pydantic import BaseModel

from harness.scenario.schema import Spec
from harness.scenario.wording import _range_text


def _type_text(ann) -> str:
    import re
    text = repr(ann).replace("typing.", "").replace("annotated_types.", "")
    text = text.replace("<class '", "").replace("'>", "").replace("harness.scenario.schema.", "").replace("harness.scenario.fields.", "")
    text = re.sub(r"Annotated\[([^,\]]+(?:\[[^\]]*\])?), Len\(min_length=(\d+), max_length=\2\)\]", r"\1 (\2)", text)
    text = re.sub(r"Optional\[(.*)\]$", r"\1 or None", text)
    return text.replace(" | ", " or ")


def reference_markdown() -> str:
    """The scenario schema as one Markdown page: every key with its type,
    default, allowed range, unit and meaning (``harness reference``)."""
    from pydantic_core import PydanticUndefined
    lines = ["# Scenario reference", "",
             "Generated from the schema in `harness/scenario/schema.py` by `harness reference` "
             "(`make docs`); a test keeps it current.  Units are in brackets; angles are "
             "degrees in files and radians inside.  `required` keys have no default in code: "
             "the shipped files set them in `scenarios/gains/default.toml`.", ""]

    def walk(model, prefix):
        rows, subs = [], []
        for name, info in model.model_fields.items():
            key = f"{prefix}{name}"
            ann = info.annotation
            args = getattr(ann, "__args__", ()) or ()
            sub = next((a for a in (ann, *args) if isinstance(a, type) and issubclass(a, BaseModel)), None)
            if sub is not None and not str(ann).startswith("list"):
                subs.append((key, sub))
                continue
            if sub is not None:
                subs.append((key + "[]", sub))     # a list of tables: its items' keys follow
            if info.default is PydanticUndefined and info.default_factory is None:
                default = "required"
            else:
                d = info.get_default(call_default_factory=True)
                default = "`" + (repr(d) if not isinstance(d, BaseModel) else "...") + "`"
            desc = (info.description or "").replace("|", "\\|")
            rows.append(f"| `{key}` | {_type_text(ann)} | {default} | {_range_text(info) or '-'} | {desc} |")
        if rows:
            lines.extend([f"## `{prefix[:-1] or '(top level)'}`", "", "| key | type | default | allowed | meaning |",
                          "|---|---|---|---|---|", *rows, ""])
        for key, sub in subs:
            walk(sub, key + ".")

    walk(Spec, "")
    return "\n".join(lines)
