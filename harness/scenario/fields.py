"""The schema's building blocks: a section (strict, frozen, no unknown keys), a
float field with its unit and range, and the error a check across fields raises.

Every field carries its unit in its name (``_m``, ``_s``, ``_deg`` ...) and an
allowed range.  Angles are degrees in files and radians everywhere inside."""
from __future__ import annotations

import math
import re
import types
import typing
from typing import Annotated

import annotated_types as at
from pydantic import BaseModel, ConfigDict, Field, model_validator

from harness import paths

MJCF_PATH = paths.MJCF_PATH


class CrossFieldError(ValueError):
    """A check across fields, raised by a model validator: ``key`` is the
    field it reports (relative to the model), ``involves`` the other fields
    the check reads, so an error caused by a ``--set`` of any of them names
    that override."""

    def __init__(self, key: str, msg: str, involves: tuple[str, ...] = ()):
        super().__init__(f"{key}: {msg}")
        self.key, self.involves = key, tuple(involves)


def _mjcf_site_pos(name: str) -> list[float]:
    """A site's position in its body (body FLU, m), read from the MJCF without
    MuJoCo (and without an XML parser: MuJoCo accepts "--" in comments)."""
    text = re.sub(r"<!--.*?-->", "", MJCF_PATH.read_text(), flags=re.S)
    for tag in re.findall(r"<site\b[^>]*>", text):
        attrs = dict(re.findall(r'(\w+)\s*=\s*"([^"]*)"', tag))
        if attrs.get("name") == name:
            return [float(x) for x in attrs.get("pos", "0 0 0").split()]
    raise KeyError(f"{MJCF_PATH}: no site {name!r}")


# The sonar's mount has one home, the MJCF's "sonar" site (where the simulated
# sensor ranges from); the schema's default offset is read from it.
SONAR_MOUNT_OFFSET_M = -_mjcf_site_pos("sonar")[2]


def F(default, lo=None, hi=None, *, gt=None, lt=None, unit="", doc=""):
    """A float field with an allowed range, a unit and a one-line doc."""
    kw = {}
    if lo is not None:
        kw["ge"] = lo
    if hi is not None:
        kw["le"] = hi
    if gt is not None:
        kw["gt"] = gt
    if lt is not None:
        kw["lt"] = lt
    return Field(default, description=f"{doc} [{unit}]" if unit else doc, **kw)


Vec3 = Annotated[list[float], at.Len(3, 3)]
Vec2 = Annotated[list[float], at.Len(2, 2)]


def _int_shape(ann) -> str:
    """"int" for an int (or optional int) field, "list" for a list of ints, else ""."""
    def is_int(a):
        if typing.get_origin(a) is Annotated:
            a = typing.get_args(a)[0]
        return a is int
    if is_int(ann):
        return "int"
    origin, args = typing.get_origin(ann), typing.get_args(ann)
    if origin in (typing.Union, types.UnionType) and any(is_int(a) for a in args) and type(None) in args:
        return "int"
    if origin is list and args and is_int(args[0]):
        return "list"
    return ""


def _whole(v):
    """A float with an integral value as an int (500.0 -> 500); anything else unchanged."""
    return int(v) if type(v) is float and v.is_integer() else v


class Section(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False, frozen=True)

    def params(self, cls, **given):
        """The engine's parameter record ``cls`` (a pytree dataclass) from this
        section: each of ``cls``'s fields is ``given[name]`` when the caller
        computes it, else this section's field of the same name, else (a
        ``NAME_rad`` field) this section's ``NAME_deg`` in radians, else the
        record's own default.  Taken from the section, a leaf becomes a float32
        array (a bool 1.0 or 0.0) and a static field keeps its value; ``given``
        values pass as they are.  So a scalar that the schema and the record
        both name travels with no line of mapping code."""
        import dataclasses
        import numpy as np
        fields = type(self).model_fields
        kw = {}
        for f in dataclasses.fields(cls):
            if f.name in given:
                kw[f.name] = given.pop(f.name)
                continue
            if f.name in fields:
                v = getattr(self, f.name)
            elif f.name.endswith("_rad") and f.name[:-4] + "_deg" in fields:
                d = getattr(self, f.name[:-4] + "_deg")
                v = [math.radians(x) for x in d] if isinstance(d, list) else math.radians(d)
            elif f.default is not dataclasses.MISSING:
                continue
            else:
                raise TypeError(f"{cls.__name__}.{f.name}: no value (not in {type(self).__name__}, none given)")
            if v is None:
                raise TypeError(f"{cls.__name__}.{f.name}: {type(self).__name__}.{f.name} is None; give its value")
            if f.metadata.get("static", False):
                kw[f.name] = v
            else:
                kw[f.name] = np.asarray(float(v) if isinstance(v, bool) else v, np.float32)
        if given:
            raise TypeError(f"{cls.__name__}: no fields {sorted(given)}")
        return cls(**kw)

    @model_validator(mode="before")
    @classmethod
    def _integral_floats(cls, data):
        """An int field takes an integral float (``physics_hz = 500.0``, as a
        float field takes an int); 500.5 stays a float and is refused."""
        if not isinstance(data, dict):
            return data
        out = data
        for name, value in data.items():
            info = cls.model_fields.get(name)
            shape = _int_shape(info.annotation) if info is not None else ""
            if shape == "int" and type(value) is float and value.is_integer():
                out = dict(out) if out is data else out
                out[name] = int(value)
            elif shape == "list" and isinstance(value, list) and any(type(v) is float for v in value):
                out = dict(out) if out is data else out
                out[name] = [_whole(v) for v in value]
        return out
