"""Sweeps into run directories: resume after kill -9, damaged batches, refused
run directories, full disks, the Ray backend and the sharded rollout axis,
each against one uninterrupted reference run."""
import errno
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time

import pytest

from harness import config, rundir, sweep

GAINS = str(config.SCENARIO_DIR / "gains" / "default.toml")
# Oracle hover (no camera): four batches of one 30 s rollout, ~2 s each on a CPU.
BODY = """
name = "sweep_test"
seed = 5
rollouts = 4
[sim]
duration_s = 30.0
[flight]
takeoff_at_s = 0.5
climb_rate_mps = 0.8
hold_start_s = 4.0
[output]
trace_rollouts = [1]
"""
BATCH = 1


def same_rows(a, b):
    assert len(a) == len(b)
    for ra, rb in zip(a, b):
        assert ra.keys() == rb.keys()
        for k in ra:
            x, y = ra[k], rb[k]
            assert x == y or (isinstance(x, float) and math.isnan(x) and math.isnan(y)), (k, x, y)


def harness_cli(*args, env=None, **kw):
    return subprocess.run([sys.executable, "-m", "harness", *args], capture_output=True, text=True,
                          env={**os.environ, **(env or {})}, **kw)


@pytest.fixture(scope="module")
def scen(tmp_path_factory):
    p = tmp_path_factory.mktemp("sw") / "sweep_test.toml"
    p.write_text(f'include = ["{GAINS}"]\n' + BODY)
    return p


@pytest.fixture(scope="module")
def reference(scen, tmp_path_factory):
    out = tmp_path_factory.mktemp("ref") / "run"
    sc, raw = config.load(scen)
    res = sweep.sweep(sc, raw, str(scen), out, BATCH, display=False)
    assert res.computed == [0, 1, 2, 3] and not res.reused
    return out, res


def test_rerun_reuses_every_batch(scen, reference):
    out, ref = reference
    sc, raw = config.load(scen)
    again = sweep.sweep(sc, raw, str(scen), out, BATCH, display=False)
    assert again.computed == [] and again.reused == [0, 1, 2, 3]
    same_rows(again.result.rows, ref.result.rows)
    assert set(ref.result.traces) == {(0, 1)}


def test_kill_9_mid_sweep_then_resume_gives_identical_rows(scen, reference, tmp_path):
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "harness", "sweep", str(scen), "--out", str(out),
                             "--batch-rollouts", str(BATCH)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    first = rundir.batch_path(out, 0)
    deadline = time.time() + 600
    while not first.exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL, "the sweep ended before it could be killed"
    finished = [i for i in range(4) if rundir.batch_path(out, i).exists()]
    assert 0 in finished and len(finished) < 4
    r = harness_cli("sweep", str(scen), "--out", str(out), "--batch-rollouts", str(BATCH))
    assert r.returncode == 0, r.stderr[-2000:]
    assert f"batches: {4 - len(finished)} flown, {len(finished)} reused" in r.stdout
    assert f"results: {out / 'results'}" in r.stdout
    sc, raw = config.load(scen)
    same_rows(sweep.gather(out, sweep.runner.plan(sc, raw, str(scen), BATCH)).rows, reference[1].result.rows)


def test_damaged_batch_files_are_recomputed_never_read(scen, reference, tmp_path):
    out = tmp_path / "run"
    shutil.copytree(reference[0], out)
    p = rundir.batch_path(out, 2)
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])          # half-written
    (out / "results" / "batch-00003.parquet.tmp").write_bytes(b"x")  # a write that never got renamed
    rundir.trace_path(out, 1).write_bytes(b"not an npz")               # batch 1 holds rollout 1's trace
    sc, raw = config.load(scen)
    res = sweep.sweep(sc, raw, str(scen), out, BATCH, display=False)
    assert res.computed == [1, 2] and res.reused == [0, 3]
    same_rows(res.result.rows, reference[1].result.rows)


def test_a_run_dir_of_another_sweep_is_refused(scen, reference, tmp_path):
    out = tmp_path / "run"
    shutil.copytree(reference[0], out)
    before = sorted((p.name, p.stat().st_mtime_ns) for p in out.rglob("*"))
    r = harness_cli("sweep", str(scen), "--out", str(out), "--set", "seed=6")
    assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr
    assert "holds another sweep" in r.stderr and "--out" in r.stderr
    assert sorted((p.name, p.stat().st_mtime_ns) for p in out.rglob("*")) == before


@pytest.mark.parametrize("bad,msg", [("rollouts=0", "rollouts"), ("wind.mean_speed_mps=-1", "wind.mean_speed_mps"),
                                     ("design.grid={\"sim.duration_s\"=[1.0,-2.0]}", "sim.duration_s")])
def test_scenario_errors_write_nothing(scen, tmp_path, bad, msg):
    out = tmp_path / "run"
    r = harness_cli("sweep", str(scen), "--out", str(out), "--set", bad)
    assert r.returncode == 2 and r.stderr.startswith("harness: error: ") and msg in r.stderr, r.stderr
    assert r.stderr.count("\n") == 1 and not out.exists()


def test_an_unwritable_output_folder_is_one_line(scen, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    r = harness_cli("sweep", str(scen), "--out", str(blocker / "run"))
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "cannot write" in r.stderr, r.stderr


def test_a_full_disk_keeps_the_finished_batches(scen, reference, tmp_path, monkeypatch):
    out = tmp_path / "run"
    sc, raw = config.load(scen)
    real = rundir.write_rows

    def full_after_first(path, rows, meta=None):
        if meta and meta["batch"] != "0":
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))
        real(path, rows, meta)

    monkeypatch.setattr(rundir, "write_rows", full_after_first)
    with pytest.raises(sweep.RunDirError, match="No space left on device; 1 finished batch"):
        sweep.sweep(sc, raw, str(scen), out, BATCH, display=False)
    assert rundir.batch_path(out, 0).exists() and not rundir.batch_path(out, 1).exists()
    monkeypatch.setattr(rundir, "write_rows", real)
    res = sweep.sweep(sc, raw, str(scen), out, BATCH, display=False)
    assert res.computed == [1, 2, 3] and res.reused == [0]
    same_rows(res.result.rows, reference[1].result.rows)


def test_progress_reports_flight_seconds_per_second(reference):
    pr = reference[1].progress
    assert pr.rollouts_done == pr.rollouts_total == 4 and pr.conditions_done == 1
    assert pr.flight_s == pytest.approx(4 * 30.0)
    assert pr.flight_s_per_s == pytest.approx(pr.flight_s / pr.run_s) and pr.run_s > 0
    prov = json.loads((reference[0] / "provenance.json").read_text())
    first = prov["invocations"][0]
    assert first["batches_flown"] == [0, 1, 2, 3] and first["flight_s_per_s"] == pytest.approx(pr.flight_s_per_s)


def test_ray_backend_gives_the_local_rows_and_retries_a_killed_worker(scen, reference, tmp_path):
    pytest.importorskip("ray")
    out, marker = tmp_path / "run", tmp_path / "killed"
    r = harness_cli("sweep", str(scen), "--out", str(out), "--batch-rollouts", str(BATCH), "--ray", "local",
                    env={"HARNESS_TEST_KILL_WORKER_ONCE": str(marker)}, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    assert marker.exists(), "no worker was killed"
    assert "batches: 4 flown, 0 reused" in r.stdout
    sc, raw = config.load(scen)
    same_rows(sweep.gather(out, sweep.runner.plan(sc, raw, str(scen), BATCH)).rows, reference[1].result.rows)


def test_rollout_axis_sharded_over_two_devices(scen, reference, tmp_path):
    """Two (forced) CPU devices: each batch of 4 is split 2 + 2.  The flights
    are the same; XLA vectorises a shard of 2 unlike a batch of 1, so float32
    round-off differs (as across batch sizes, test_closed_loop)."""
    out = tmp_path / "run"
    r = harness_cli("sweep", str(scen), "--out", str(out), "--batch-rollouts", "4",
                    env={"XLA_FLAGS": "--xla_force_host_platform_device_count=2"}, timeout=900)
    assert r.returncode == 0, r.stderr[-2000:]
    assert json.loads((out / "provenance.json").read_text())["devices"] == ["cpu:0", "cpu:1"]
    sc, raw = config.load(scen)
    rows = sweep.gather(out, sweep.runner.plan(sc, raw, str(scen), 4)).rows
    for a, b in zip(rows, reference[1].result.rows):
        for k in ("avg_pos_err_m", "max_pos_err_m", "alt_std_m", "rollpitch_std_deg", "alt_est_rmse_m"):
            assert a[k] == pytest.approx(b[k], rel=2e-3), k
