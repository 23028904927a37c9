"""docs/python-api.md runs: its code blocks are executed in order, in one
namespace, in a fresh working directory; then what they returned is checked
against the run directory and the row's declaration."""
import os
import re

import numpy as np
import pytest

from harness.experiment import row, rundir
from reports import stats


def _blocks(root):
    text = (root / "docs" / "python-api.md").read_text()
    return re.findall(r"```python\n(.*?)```", text, flags=re.S)


@pytest.fixture(scope="module")
def tour(root, tmp_path_factory):
    d = tmp_path_factory.mktemp("api")
    cwd = os.getcwd()
    os.chdir(d)
    ns: dict = {}
    try:
        for code in _blocks(root):
            exec(compile(code, "docs/python-api.md", "exec"), ns)
    finally:
        os.chdir(cwd)
    return d, ns


def test_the_page_has_its_blocks(root):
    assert len(_blocks(root)) >= 4


def test_the_run_it_returns_is_its_directory(tour):
    d, ns = tour
    run, table = ns["run"], ns["table"]
    assert str(run.path) == "runs/api-tour"          # as given, relative to the page's working directory
    disk = rundir.read_run(d / run.path)
    assert table.num_rows == 2 == len(disk.rows)
    assert table.column("avg_pos_err_m").to_pylist() == [r["avg_pos_err_m"] for r in disk.rows]
    # the summary is the statistics of these rows
    again = stats.run_stats(disk.rows, disk.conditions)
    assert run.summary.overall["metrics"]["avg_pos_err_m"]["value"] == again.overall["metrics"]["avg_pos_err_m"]["value"]
    assert np.isfinite(run.summary.overall["metrics"]["avg_pos_err_m"]["value"])


def test_the_table_has_the_declared_columns_and_types(tour):
    _, ns = tour
    table = ns["table"]
    declared = {c.name for c in row.COLUMNS}
    names = set(table.column_names)
    assert declared == {n for n in names if not n.startswith(row.COND_PREFIX)}
    import pyarrow as pa
    assert table.schema.field("flow_track_n").type == pa.list_(pa.int64())
    assert table.schema.field("failed").type == pa.bool_()
    assert table.schema.field("rollout").type == pa.int64()
    assert table.schema.field("alt_std_m").metadata[b"unit"] == b"m"


def test_replay_scores_both_logs(tour):
    _, ns = tour
    res = ns["r"]  # the last replayed log
    assert res.estimator == "ekf" and res.error is None
    assert 0.0 < res.scores["metrics"]["vel_err_mps"]["rmse"] < 1.0


def test_the_error_is_one_line_naming_the_key(tour):
    _, ns = tour
    msg = ns["msg"]
    assert msg == "--set sonar.rate_hz (on smoke.toml): sonar.rate_hz: must divide sim.physics_hz=500 (got 7)"
