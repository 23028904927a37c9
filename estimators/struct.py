"""Pytree dataclasses: the one way state and parameter records are declared.

A field marked ``static()`` is compile-time metadata (part of the treedef);
every other field is an array leaf that jit/vmap/scan trace through.
"""
from __future__ import annotations

import dataclasses
from typing import Any

import jax


def static(default: Any = dataclasses.MISSING) -> Any:
    """A field that is metadata, not a leaf (changing it recompiles)."""
    if default is dataclasses.MISSING:
        return dataclasses.field(metadata={"static": True})
    return dataclasses.field(default=default, metadata={"static": True})


def pytree(cls):
    """Frozen dataclass registered as a JAX pytree (``replace`` included)."""
    cls = dataclasses.dataclass(frozen=True)(cls)
    fields = dataclasses.fields(cls)
    data = [f.name for f in fields if not f.metadata.get("static", False)]
    meta = [f.name for f in fields if f.metadata.get("static", False)]
    jax.tree_util.register_dataclass(cls, data_fields=data, meta_fields=meta)
    cls.replace = lambda self, **kw: dataclasses.replace(self, **kw)
    return cls


def tree_where(cond, a, b):
    """Leafwise ``jnp.where(cond, a, b)`` over two pytrees of one structure."""
    import jax.numpy as jnp
    return jax.tree_util.tree_map(lambda x, y: jnp.where(cond, x, y), a, b)
