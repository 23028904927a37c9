"""One-line messages for schema errors: the source (file, or the ``--set`` behind
the error), the dotted key, what is allowed (range and unit, or the keys allowed
there) and what was given."""
from __future__ import annotations

from typing import Any

import annotated_types as at
from pydantic import BaseModel, ValidationError

from harness.scenario.fields import CrossFieldError
from harness.scenario.schema import Spec


def _field_info(loc: tuple) -> tuple[Any, str]:
    """FieldInfo for a pydantic error location, and a text of its allowed range."""
    model: Any = Spec
    info = None
    for part in loc:
        if isinstance(part, int) or model is None:
            continue
        fields = getattr(model, "model_fields", None)
        if not fields or part not in fields:
            return None, ""
        info = fields[part]
        ann = info.annotation
        args = getattr(ann, "__args__", ()) or ()
        model = next((a for a in (ann, *args) if isinstance(a, type) and issubclass(a, BaseModel)), None)
    if info is None:
        return None, ""
    return info, _range_text(info)


def _range_text(info) -> str:
    """A field's allowed interval, e.g. "(0.2, 10]", or "" when unbounded."""
    lo = hi = None
    lo_s = hi_s = ""
    for m in info.metadata:
        if isinstance(m, at.Ge):
            lo, lo_s = m.ge, "["
        elif isinstance(m, at.Gt):
            lo, lo_s = m.gt, "("
        elif isinstance(m, at.Le):
            hi, hi_s = m.le, "]"
        elif isinstance(m, at.Lt):
            hi, hi_s = m.lt, ")"
    if lo is None and hi is None:
        return ""
    return f"{lo_s or '('}{'-inf' if lo is None else lo}, {'inf' if hi is None else hi}{hi_s or ')'}"


def _error_keys(err: ValidationError) -> tuple[str, ...]:
    """The dotted keys behind the first error: its field, or for a check
    across fields every field that check reads."""
    e = err.errors()[0]
    loc = ".".join(str(p) for p in e["loc"])
    exc = e.get("ctx", {}).get("error")
    if isinstance(exc, CrossFieldError):
        pre = loc + "." if loc else ""
        return tuple(pre + k for k in (exc.key, *exc.involves))
    return (loc,)


def _override_behind(err: ValidationError, overrides: list[str]) -> str | None:
    """The key of a ``--set`` that set a key behind the error (or a table
    holding one), the reported key's first, else None."""
    sets = [item.split("=", 1)[0].strip() for item in overrides]
    for x in _error_keys(err):
        for k in sets:
            if x == k or x.startswith(k + "."):
                return k
    return None


def _one_line(source: str, err: ValidationError) -> str:
    e = err.errors()[0]
    loc = tuple(e["loc"])
    key = ".".join(str(p) for p in loc)
    info, rng = _field_info(loc)
    unit = ""
    if info is not None and info.description and info.description.endswith("]") and "[" in info.description:
        unit = " " + info.description[info.description.rindex("[") + 1:-1]
    got = e.get("input")
    got_s = repr(got) if not isinstance(got, (dict, list)) or len(repr(got)) < 60 else type(got).__name__
    if e["type"] == "extra_forbidden":
        parent = loc[:-1]
        allowed = _allowed_keys(parent)
        return f"{source}: {key}: unknown key (allowed here: {', '.join(allowed)})"
    if e["type"] == "value_error":
        msg = str(e.get("ctx", {}).get("error", e["msg"]))
        # model-level checks name their own key
        return f"{source}: {(key + '.') if key else ''}{msg}"
    allowed = e.get("ctx", {}).get("allowed")
    if allowed:
        return f"{source}: {key}: {e['msg']} (allowed {allowed}; got {got_s})"
    if e["type"] == "int_type" and isinstance(got, float):
        e = dict(e, msg="input should be a whole number")
    if rng:
        return f"{source}: {key}: {e['msg'].lower()} (allowed {rng}{unit}; got {got_s})"
    return f"{source}: {key}: {e['msg'].lower()} (got {got_s})"


def _allowed_keys(loc: tuple) -> list[str]:
    model: Any = Spec
    for part in loc:
        if isinstance(part, int):
            continue
        info = model.model_fields[part]
        ann = info.annotation
        args = getattr(ann, "__args__", ()) or ()
        model = next((a for a in (ann, *args) if isinstance(a, type) and issubclass(a, BaseModel)), None)
        if model is None:
            return []
    return sorted(model.model_fields)
