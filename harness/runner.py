"""Fly a scenario: expand its design, group conditions by compiled shape, run
each group as one jitted batch, and return one row per rollout."""
from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from harness import config, metrics, params, sim

_ENGINES: dict[sim.Static, sim.Engine] = {}
CACHE_DIR = Path(__file__).resolve().parent.parent / ".cache" / "jax"


def _enable_compile_cache() -> None:
    """Persistent XLA compilation cache (JAX_COMPILATION_CACHE_DIR wins)."""
    if not jax.config.jax_compilation_cache_dir:
        jax.config.update("jax_compilation_cache_dir", str(CACHE_DIR))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def engine(static: sim.Static) -> sim.Engine:
    """One Engine (and so one compiled batch function) per static configuration."""
    _enable_compile_cache()
    if static not in _ENGINES:
        _ENGINES[static] = sim.Engine(static)
    return _ENGINES[static]


@dataclasses.dataclass
class RunResult:
    rows: list[dict[str, Any]]           # one per rollout
    conditions: list[dict[str, Any]]     # condition values, by condition index
    traces: dict[tuple[int, int], dict[str, np.ndarray]]  # (condition, rollout) -> time series


def run(sc: config.Scenario, raw: dict, source: str = "scenario") -> RunResult:
    conds = config.conditions(sc, raw, source)
    groups: dict[tuple, list[int]] = {}
    for ci, (_, csc) in enumerate(conds):
        groups.setdefault(params.shape_key(csc), []).append(ci)
    noise = params.noise_groups([c[0] for c in conds])
    n = sc.rollouts
    rows: list[dict[str, Any]] = []
    traces: dict[tuple[int, int], dict[str, np.ndarray]] = {}
    for key, members in groups.items():
        eng = engine(key[0])
        scs = [conds[ci][1] for ci in members]
        if key[0].camera:
            bank, tex_ids = params.texture_bank(scs)
        else:
            bank, tex_ids = jnp.zeros(1, jnp.float32), [0] * len(scs)
        p = params.batch_params([(noise[ci], conds[ci][1]) for ci in members], n, sc.seed, eng.geo, tex_ids)
        trace_local = [(j, r) for j in range(len(members)) for r in sc.output.trace_rollouts]
        trace_idx = tuple(j * n + r for j, r in trace_local)
        state, tr = eng.run(p, bank, trace_idx)
        state = jax.device_get(state)
        cols = metrics.finalize(state.metrics, state.status.failed, state.status.cause)
        cols["t_fail_s"] = np.where(cols["failed"], np.asarray(state.status.t_fail_s), np.nan)
        # Horizontal drift, also for failed rollouts (frozen where they failed).
        qpos = np.asarray(state.data.qpos, np.float64)
        sp = np.asarray(p.flight.pos_xy_sp_m)
        t_end = np.where(cols["failed"], cols["t_fail_s"], key[0].n_steps * key[0].dt_s)
        flown = np.maximum(t_end - np.asarray(p.flight.takeoff_at_s), 1e-3)
        cols["final_pos_err_m"] = np.hypot(qpos[:, 0] - sp[:, 0], qpos[:, 1] - sp[:, 1])
        cols["drift_mps"] = cols["final_pos_err_m"] / flown
        cols["sonar_valid_frac"] = np.asarray(state.n_sonar_valid) / np.maximum(np.asarray(state.n_sonar), 1)
        cols["alt_kf_rejected"] = np.asarray(state.est.altitude.n_rejected_total).astype(np.int64)
        n_frames = np.maximum(np.asarray(state.n_frames), 1.0)
        none = np.full(len(scs) * n, np.nan)
        cols["camera_on_frac"] = np.asarray(state.n_camera_on) / n_frames if key[0].camera else none
        cols["flow_quality_mean"] = np.asarray(state.flow_quality_sum) / n_frames if key[0].camera else none
        for j, ci in enumerate(members):
            for r in range(n):
                b = j * n + r
                row = {"condition": ci, "noise_group": noise[ci], "rollout": r, "seed": sc.seed, "estimator": conds[ci][1].estimator.variant}
                row.update({f"cond.{k}": v for k, v in conds[ci][0].items()})
                row.update({k: (v[b].item() if hasattr(v[b], "item") else v[b]) for k, v in cols.items()})
                rows.append(row)
        if tr is not None:
            tr = jax.device_get(tr)
            for i, (j, r) in enumerate(trace_local):
                traces[(members[j], r)] = {k: np.asarray(v)[:, i] for k, v in tr.items()}
    rows.sort(key=lambda r: (r["condition"], r["rollout"]))
    return RunResult(rows=rows, conditions=[c[0] for c in conds], traces=traces)
