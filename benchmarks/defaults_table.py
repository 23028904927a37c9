"""The defaults' decision table (issue 28 item 3): each candidate camera rate and LK setting's
measured fidelity beside its measured GPU cost, from finished runs' rows and one cost file.

    python benchmarks/defaults_table.py \
        --ceiling findings/2026-12-21-h100-flow_ceiling.rows.jsonl.gz \
        --range findings/2026-12-21-h100-flow_range.rows.jsonl.gz \
        --cost benchmarks/results/defaults-cost-gpu-NVIDIA_H200.txt [--height 1.0]

Fidelity, per wind speed at the given hold height: the rollouts that held of N (with a 95% Wilson
interval on the fraction) and the held rollouts' average position error [95% bootstrap CI].
Cost: the bench's full closed loop (paper indoor, 5 s) at one batch for each candidate, in one
process (benchmarks/gpu/defaults_cost.py), and its ratio to the current default's.  Rows only;
never flies.
"""
from __future__ import annotations

import argparse
import gzip
import json
import math
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from reports import stats  # noqa: E402
from reports.summary import _with_ci as _ci, markdown as _md  # noqa: E402

# candidate: (rows file key, how a row is picked), in the cost file's names
CANDIDATES = {
    "100hz_lk1_8px": ("ceiling", lambda r: r["cond.camera.rate_hz"] == 100),
    "250hz_lk1_8px": ("ceiling", lambda r: r["cond.camera.rate_hz"] == 250),
    "500hz_lk1_8px": ("ceiling", lambda r: r["cond.camera.rate_hz"] == 500),
    "100hz_lk2_16px": ("range", lambda r: r.get("cond.case") == "lk2_16px"),
    "100hz_lk3_24px": ("range", lambda r: r.get("cond.case") == "lk3_24px"),
}


def _rows(path: Path) -> list[dict]:
    with gzip.open(path, "rt") as f:
        return [json.loads(line) for line in f]


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval of a binomial fraction k / n."""
    if n == 0:
        return (math.nan, math.nan)
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return (max(0.0, c - h), min(1.0, c + h))


def costs(path: Path) -> dict[str, dict]:
    out = {}
    for line in path.read_text().splitlines():
        if line.startswith("COST {"):
            d = json.loads(line[5:])
            out[d["name"]] = d
    return out


def table(rows: dict[str, list[dict]], cost: dict[str, dict], height: float, reference: str = "100hz_lk1_8px"):
    winds = sorted({r["cond.wind.mean_speed_mps"] for rs in rows.values() for r in rs})
    head = ["candidate", "GPU flight-s/s (x default)"] + [f"{w:g} m/s: held of N [95% CI]; avg pos err m" for w in winds]
    body = []
    ref_cost = cost.get(reference, {}).get("flight_s_per_s")
    for name, (src, pick) in CANDIDATES.items():
        if src not in rows:
            continue
        rs = [r for r in rows[src] if pick(r) and abs(r["alt_sp_m"] - height) < 1e-6]
        if not rs:
            continue
        c = cost.get(name)
        cells = [name, "not measured" if c is None else
                 f'{c["flight_s_per_s"]:,.0f} ({c["flight_s_per_s"] / ref_cost:.2f}x)' if ref_cost else f'{c["flight_s_per_s"]:,.0f}']
        for w in winds:
            g = [r for r in rs if r["cond.wind.mean_speed_mps"] == w]
            o = stats.outcome_counts(g)
            lo, hi = wilson(o["held"], len(g))
            err = stats.aggregate(g, stats.BY_COLUMN["avg_pos_err_m"])
            cells.append(f'{o["held"]} of {len(g)} [{lo:.2f}, {hi:.2f}]; {_ci(err)}')
        body.append(cells)
    return _md(head, body)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--ceiling", type=Path, required=True, help="flow_ceiling's rows (benchmarks/findings.py)")
    ap.add_argument("--range", type=Path, required=True, help="flow_range's rows")
    ap.add_argument("--cost", type=Path, required=True, help="benchmarks/gpu/defaults_cost.py's output")
    ap.add_argument("--height", type=float, default=1.0, help="hold height [m] (flow_range flies 1 m only)")
    a = ap.parse_args(argv)
    for p in (a.ceiling, a.range, a.cost):
        if not p.is_file():
            print(f"defaults_table: {p}: no such file", file=sys.stderr)
            return 2
    print(table({"ceiling": _rows(a.ceiling), "range": _rows(a.range)}, costs(a.cost), a.height))
    return 0


if __name__ == "__main__":
    sys.exit(main())
