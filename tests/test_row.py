"""The rollout row's declaration (harness/experiment/row.py): its page is
current, its check refuses an undeclared or a missing column, and its typed
table keeps units and the histograms' lists."""
import json

import pyarrow as pa
import pytest

from harness.experiment import row


def test_row_page_is_current(root):
    assert (root / "docs" / "rollout-row.md").read_text() == row.markdown(), "run `make docs`"


def test_every_column_declares_a_known_type_and_a_meaning():
    assert len({c.name for c in row.COLUMNS}) == len(row.COLUMNS)
    for c in row.COLUMNS:
        assert c.dtype in row.DTYPES and c.meaning, c


def test_check_refuses_an_undeclared_or_a_missing_column():
    names = [c.name for c in row.COLUMNS]
    row.check_columns(names + ["cond.case"], camera=True)
    row.check_columns([c.name for c in row.COLUMNS if not c.camera_only], camera=False)
    with pytest.raises(row.RowError, match="undeclared columns \\['new_metric_m'\\]"):
        row.check_columns(names + ["new_metric_m"], camera=True)
    with pytest.raises(row.RowError, match="missing \\['alt_std_m'\\]"):
        row.check_columns([n for n in names if n != "alt_std_m"], camera=True)
    with pytest.raises(row.RowError, match="missing"):
        row.check_columns([c.name for c in row.COLUMNS if not c.camera_only], camera=True)


def test_table_types_units_and_stored_histograms():
    rows = [row.make({"condition": 0, "noise_group": 0, "rollout": r, "seed": 3, "estimator": "paper"},
                     {"case": "indoor", "wind.mean_speed_mps": 2.0},
                     {"avg_pos_err_m": 0.1 * r, "failed": False, "flow_track_n": json.dumps([r, 2, 0])})
            for r in range(3)]
    t = row.table(rows)
    assert t.schema.field("flow_track_n").type == pa.list_(pa.int64())
    assert t.column("flow_track_n").to_pylist()[1] == [1, 2, 0]
    assert t.schema.field("avg_pos_err_m").metadata[b"unit"] == b"m"
    assert t.column("cond.wind.mean_speed_mps").to_pylist() == [2.0] * 3
    assert row.encode([1, 2]) == "[1, 2]" and row.encode(0.5) == 0.5
