"""The rollout row: one per (condition, rollout), the unit every report,
statistic and gate reads.  Its columns are declared here, once, with their
type, unit and meaning; the producers (:func:`harness.experiment.runner._rows`
and the metrics it gathers) must make exactly these, and
``docs/rollout-row.md`` is generated from this table (a test keeps it current).

Besides the declared columns, a row carries one ``cond.KEY`` column per
design key of its condition (``cond.case``, ``cond.wind.mean_speed_mps`` ...):
the condition's values, of the key's own type."""
from __future__ import annotations

import dataclasses
import json
from typing import Any, Iterable

COND_PREFIX = "cond."

# dtypes: int, float, bool, str, and list[int] (a histogram; stored as JSON text in Parquet)
DTYPES = ("int", "float", "bool", "str", "list[int]")


@dataclasses.dataclass(frozen=True)
class Column:
    name: str
    dtype: str          # one of DTYPES
    unit: str           # SI (deg where the name says so), "-" when dimensionless, "" for labels
    meaning: str
    camera_only: bool = False   # present only where the camera flies (not for the oracle variant)


C = Column
COLUMNS: tuple[Column, ...] = (
    # -- identity (runner._rows)
    C("condition", "int", "", "condition index in the scenario's design (manifest.json lists their values)"),
    C("noise_group", "int", "", "common-random-number group: conditions that differ only in the flight software share it"),
    C("rollout", "int", "", "rollout index within its condition (its key: fold_in(fold_in(seed, noise_group), rollout))"),
    C("seed", "int", "", "the scenario's seed"),
    C("estimator", "str", "", "estimator variant flown (estimators/variants.py)"),
    # -- outcome (metrics.finalize, runner._columns)
    C("failed", "bool", "", "the rollout did not hold to the end: it failed, or the failsafe took over"),
    C("failure_cause", "str", "", "'' when held; nan, hit_floor, tilt, flyaway, failsafe_level, failsafe_land"),
    C("outcome", "str", "", "held, failsafe, crash or flyaway (experiment.rundir.outcome of failure_cause)"),
    C("t_fail_s", "float", "s", "when the hold ended: the failure, or the failsafe's trigger (NaN when held)"),
    C("t_failsafe_s", "float", "s", "when the loss-of-position failsafe triggered (NaN when it did not)"),
    C("failsafe_landed", "bool", "", "the failsafe's landing touched down"),
    # -- hold-phase metrics from the true state (metrics.finalize; NaN for a failed rollout)
    C("hold_samples", "int", "-", "physics ticks in the hold phase that entered the metrics"),
    C("avg_pos_err_m", "float", "m", "mean horizontal distance from the setpoint over the hold"),
    C("max_pos_err_m", "float", "m", "largest horizontal distance from the setpoint over the hold"),
    C("alt_mean_m", "float", "m", "mean altitude of the CG over the hold (world z)"),
    C("alt_std_m", "float", "m", "altitude standard deviation over the hold"),
    C("roll_std_deg", "float", "deg", "roll standard deviation over the hold"),
    C("pitch_std_deg", "float", "deg", "pitch standard deviation over the hold"),
    C("rollpitch_std_deg", "float", "deg", "the larger of roll_std_deg and pitch_std_deg"),
    C("roll_mean_deg", "float", "deg", "mean roll over the hold"),
    C("pitch_mean_deg", "float", "deg", "mean pitch over the hold"),
    C("vel_est_rmse_mps", "float", "m/s", "RMSE of the estimated horizontal velocity (world)"),
    C("pos_est_rmse_m", "float", "m", "RMSE of the dead-reckoned horizontal position"),
    C("pos_est_max_m", "float", "m", "largest dead-reckoned horizontal position error"),
    C("alt_est_rmse_m", "float", "m", "RMSE of the height estimate"),
    C("att_est_rmse_deg", "float", "deg", "RMSE of the roll/pitch estimate (both axes pooled)"),
    C("yaw_est_rmse_deg", "float", "deg", "RMSE of the yaw estimate"),
    # -- whole-flight figures (runner._columns)
    C("final_pos_err_m", "float", "m", "horizontal distance from the setpoint at the end (or where it failed)"),
    C("final_offset_rate_mps", "float", "m/s", "final_pos_err_m over the time flown since takeoff"),
    C("sonar_valid_frac", "float", "-", "fraction of sonar samples that were valid (in range, no dropout)"),
    C("alt_kf_rejected", "int", "-", "sonar samples the altitude filter's gate rejected"),
    C("camera_on_frac", "float", "-", "fraction of camera frames with the flow enabled (airborne, inside the height gate)"),
    C("flow_quality_mean", "float", "-", "mean flow quality (fraction of valid regions) over the camera frames"),
    C("flow_frames_gated", "int", "frames", "flow frames the horizontal estimator's innovation gate rejected (paper_guarded's flow KF, the EKF's flow gate)"),
    C("flow_nis_mean", "float", "-", "mean normalised innovation squared of the flow frames offered to the estimator (2 where its noise model fits)"),
    C("dframe_att_var_rad2", "float", "rad^2", "variance of the true roll/pitch change between camera frames over the hold"),
    C("f_px", "float", "px", "focal length of the binned image"),
    C("frame_dt_s", "float", "s", "camera frame period"),
    C("camera_z_b_m", "float", "m", "the camera's body z from the CG (below the CG: negative)"),
    C("alt_sp_m", "float", "m", "altitude setpoint"),
    C("hold_s", "float", "s", "length of the hold phase"),
    # -- the flow's tracking histogram (metrics.flow_track_add; stats.flow_ceiling)
    C("flow_track_n", "list[int]", "frames", "frames in the gate per bin of true image motion", True),
    C("flow_track_used", "list[int]", "frames", "of those, frames the estimator used (quality >= gains.flow.quality_min)", True),
    C("flow_track_ok", "list[int]", "frames", "of those, frames whose flow was right to max(flow_track_abs_px, flow_track_rel)", True),
    C("flow_track_bin_px", "float", "px/frame", "the histogram's bin width", True),
    C("flow_track_abs_px", "float", "px/frame", "absolute tolerance of 'right'", True),
    C("flow_track_rel", "float", "-", "relative tolerance of 'right'", True),
    C("max_flow_px", "float", "px/frame", "the flow sensor's design ceiling (flow.max_flow_px)", True),
)
del C

BY_NAME: dict[str, Column] = {c.name: c for c in COLUMNS}
IDENTITY = ("condition", "noise_group", "rollout", "seed", "estimator")
METRICS = tuple(c.name for c in COLUMNS if c.name not in IDENTITY)


class RowError(ValueError):
    """A producer made a column this module does not declare, or missed one (a bug, not user input)."""


def check_columns(names: Iterable[str], camera: bool) -> None:
    """The computed columns of a batch (everything but ``cond.*``) against the declaration."""
    got = {n for n in names if not n.startswith(COND_PREFIX)}
    want = {c.name for c in COLUMNS if camera or not c.camera_only}
    if got != want:
        extra, missing = sorted(got - want), sorted(want - got)
        raise RowError(f"rollout row: undeclared columns {extra}, missing {missing} (harness/experiment/row.py)")


def make(identity: dict[str, Any], values: dict[str, Any], metrics: dict[str, Any]) -> dict[str, Any]:
    """One row: identity columns, the condition's values as ``cond.*``, then the metric columns."""
    out = dict(identity)
    out.update({f"{COND_PREFIX}{k}": v for k, v in values.items()})
    out.update(metrics)
    return out


def encode(value: Any) -> Any:
    """A value as the Parquet file stores it (lists and dicts as JSON text)."""
    return json.dumps(value) if isinstance(value, (list, dict)) else value


def table(rows: list[dict[str, Any]]):
    """Rows as a ``pyarrow.Table``, one typed column per declared column present
    (histograms as list<int64>), then the ``cond.*`` columns."""
    import pyarrow as pa
    types = {"int": pa.int64(), "float": pa.float64(), "bool": pa.bool_(), "str": pa.string(),
             "list[int]": pa.list_(pa.int64())}
    names: list[str] = []
    for r in rows:
        for k in r:
            if k not in names:
                names.append(k)
    cols, fields = [], []
    for n in names:
        vals = [r.get(n) for r in rows]
        c = BY_NAME.get(n)
        if c is not None and c.dtype == "list[int]":
            vals = [json.loads(v) if isinstance(v, str) else v for v in vals]
        typ = types[c.dtype] if c is not None else None
        arr = pa.array(vals, type=typ)
        cols.append(arr)
        fields.append(pa.field(n, arr.type, metadata={"unit": c.unit, "meaning": c.meaning} if c else None))
    return pa.Table.from_arrays(cols, schema=pa.schema(fields))


def markdown() -> str:
    """The rollout row's page (docs/rollout-row.md)."""
    lines = ["# The rollout row", "",
             "Generated from `harness/experiment/row.py` (`make docs`); a test keeps it current.  One row per "
             "(condition, rollout), in `RUN_DIR/results/batch-*.parquet` (`harness.read(RUN_DIR).table`).  "
             "Besides these columns, a row has one `cond.KEY` column per design key of its condition, holding "
             "that condition's value.  A failed rollout's hold metrics are NaN; its outcome columns say why.  "
             "Columns marked *camera* exist only where the camera flies (not for the `oracle` variant).", "",
             "| column | type | unit | meaning |", "|---|---|---|---|"]
    for c in COLUMNS:
        lines.append(f"| `{c.name}` | {c.dtype} | {c.unit or '-'} | {c.meaning}{' (*camera*)' if c.camera_only else ''} |")
    return "\n".join(lines) + "\n"
