"""The HTML report's cell formatting, shared by its sections (html.py, gains.py)."""
from __future__ import annotations

import html
import math
import re
from typing import Any


def esc(x: Any) -> str:
    return html.escape(str(x), quote=True)


def fmt(v: float | None, nd: int = 3) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return f"{v:.{nd}g}" if abs(v) < 1e-3 and v != 0 else f"{v:.{nd}f}"


def cell(agg: dict[str, Any], nd: int = 3) -> str:
    """A statistic with its 95% interval, as the report's tables show it."""
    ci = agg.get("ci95")
    s = fmt(agg.get("value"), nd)
    if ci:
        s += f' <span class="ci">[{fmt(ci[0], nd)}, {fmt(ci[1], nd)}]</span>'
    return s


def cond_name(values: dict[str, Any]) -> str:
    return ", ".join(f"{k}={v}" for k, v in values.items()) or "all"


def safe(x: str) -> str:
    """A label safe as a file name and an element id."""
    return re.sub(r"[^A-Za-z0-9._-]+", "_", x).strip("_") or "run"


def aid(kind: str, label: str) -> str:
    """A table's element id: kind and run label."""
    return f"{kind}-{safe(label)}"
