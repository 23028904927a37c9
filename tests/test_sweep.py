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
from pathlib import Path

import pytest

from harness import scenario
from harness.experiment import rundir, sweep
from tests.scenario_cli import cli

GAINS = str(scenario.SCENARIO_DIR / "gains" / "default.toml")
# Oracle hover (no camera): four batches of two 10 s rollouts, about a second each on a CPU.  Batches
# of 2: the program that test_rollout_axis_sharded_over_two_devices compares each device's shard with,
# so the reference run is that comparison too (one compile fewer).
BODY = """
name = "sweep_test"
seed = 5
rollouts = 8
[sim]
duration_s = 10.0
[flight]
takeoff_at_s = 0.5
climb_rate_mps = 0.8
hold_start_s = 4.0
[output]
trace_rollouts = [1]
"""
BATCH = 2


def same_rows(a, b, rel=0.0):
    """Row for row equal; floats to rel (0: bit for bit), everything else exactly."""
    assert len(a) == len(b)
    for ra, rb in zip(a, b):
        assert ra.keys() == rb.keys()
        for k in ra:
            x, y = ra[k], rb[k]
            if isinstance(x, float) and rel and not math.isnan(x):
                assert abs(x - y) <= rel * max(abs(x), abs(y)), (k, x, y)
                continue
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
    scn = scenario.load(scen)
    res = sweep.sweep(scn, out, BATCH, display=False)
    assert res.computed == [0, 1, 2, 3] and not res.reused
    return out, res


def test_rerun_reuses_every_batch(scen, reference):
    out, ref = reference
    scn = scenario.load(scen)
    again = sweep.sweep(scn, out, BATCH, display=False)
    assert again.computed == [] and again.reused == [0, 1, 2, 3]
    same_rows(again.run.rows, ref.run.rows)
    assert set(ref.run.traces) == {(0, 1)}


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
    r = cli("sweep", str(scen), "--out", str(out), "--batch-rollouts", str(BATCH), cwd=Path.cwd())   # the resume, in this process
    assert r.returncode == 0, r.stderr[-2000:]
    assert f"batches: {4 - len(finished)} flown, {len(finished)} reused" in r.stdout
    assert f"results: {out / 'results'}" in r.stdout
    scn = scenario.load(scen)
    same_rows(sweep.gather(out, sweep.runner.plan(scn, BATCH))[0], reference[1].run.rows)


def test_damaged_batch_files_are_recomputed_never_read(scen, reference, tmp_path):
    out = tmp_path / "run"
    shutil.copytree(reference[0], out)
    p = rundir.batch_path(out, 2)
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])          # half-written
    (out / "results" / "batch-00003.parquet.tmp").write_bytes(b"x")  # a write that never got renamed
    rundir.trace_path(out, 0).write_bytes(b"not an npz")               # batch 0 holds rollout 1's trace
    scn = scenario.load(scen)
    res = sweep.sweep(scn, out, BATCH, display=False)
    assert res.computed == [0, 2] and res.reused == [1, 3]
    same_rows(res.run.rows, reference[1].run.rows)


def test_a_run_dir_of_another_sweep_is_refused(scen, reference, tmp_path):
    out = tmp_path / "run"
    shutil.copytree(reference[0], out)
    before = sorted((p.name, p.stat().st_mtime_ns) for p in out.rglob("*"))
    r = cli("sweep", str(scen), "--out", str(out), "--set", "seed=6", cwd=Path.cwd())
    assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr
    assert "holds another sweep" in r.stderr and "--out" in r.stderr
    assert sorted((p.name, p.stat().st_mtime_ns) for p in out.rglob("*")) == before


@pytest.mark.parametrize("bad,msg", [("rollouts=0", "rollouts"), ("wind.mean_speed_mps=-1", "wind.mean_speed_mps"),
                                     ("design.grid={\"sim.duration_s\"=[1.0,-2.0]}", "sim.duration_s")])
def test_scenario_errors_write_nothing(scen, tmp_path, bad, msg):
    out = tmp_path / "run"
    r = cli("sweep", str(scen), "--out", str(out), "--set", bad, cwd=Path.cwd())
    assert r.returncode == 2 and r.stderr.startswith("harness: error: ") and msg in r.stderr, r.stderr
    assert r.stderr.count("\n") == 1 and not out.exists()


def test_an_unwritable_output_folder_is_one_line(scen, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    r = cli("sweep", str(scen), "--out", str(blocker / "run"), cwd=Path.cwd())
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "cannot write" in r.stderr, r.stderr


def test_a_full_disk_keeps_the_finished_batches(scen, reference, tmp_path, monkeypatch):
    out = tmp_path / "run"
    scn = scenario.load(scen)
    real = rundir.write_rows

    def full_after_first(path, rows, meta=None):
        if meta and meta["batch"] != "0":
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))
        real(path, rows, meta)

    monkeypatch.setattr(rundir, "write_rows", full_after_first)
    with pytest.raises(sweep.RunDirError, match="No space left on device; 1 finished batch"):
        sweep.sweep(scn, out, BATCH, display=False)
    assert rundir.batch_path(out, 0).exists() and not rundir.batch_path(out, 1).exists()
    monkeypatch.setattr(rundir, "write_rows", real)
    res = sweep.sweep(scn, out, BATCH, display=False)
    assert res.computed == [1, 2, 3] and res.reused == [0]
    same_rows(res.run.rows, reference[1].run.rows)


def test_progress_reports_flight_seconds_per_second(reference):
    pr = reference[1].progress
    assert pr.rollouts_done == pr.rollouts_total == 8 and pr.conditions_done == 1
    assert pr.flight_s == pytest.approx(8 * 10.0)
    assert pr.flight_s_per_s == pytest.approx(pr.flight_s / pr.run_s) and pr.run_s > 0
    prov = json.loads((reference[0] / "provenance.json").read_text())
    first = prov["invocations"][0]
    assert first["batches_flown"] == [0, 1, 2, 3] and first["flight_s_per_s"] == pytest.approx(pr.flight_s_per_s)


def test_the_display_line_counts_and_its_eta_is_the_rate_so_far(monkeypatch):
    """Off a terminal, a line per batch: the stage's name, rollouts and conditions done, the rate, and the
    ETA at the wall time per rollout flown so far: 8 of 32 rollouts in 20 s leave 24 x 2.5 s = 60 s."""
    import io
    from harness.experiment import progress
    clock = iter([100.0, 120.0, 150.0])
    monkeypatch.setattr(progress.time, "monotonic", lambda: next(clock))
    pr = progress.Progress(rollouts_total=32, conditions_total=4)
    out = io.StringIO()
    disp = progress.Display(pr, "tune: selection", stream=out)
    pr.rollouts_done, pr.conditions_done, pr.flight_s, pr.run_s, pr.compile_s = 8, 1, 80.0, 16.0, 4.0
    disp.update(8)
    pr.rollouts_done, pr.conditions_done, pr.flight_s, pr.run_s = 32, 4, 320.0, 64.0
    disp.update(24)
    lines = out.getvalue().splitlines()
    assert lines[0] == "tune: selection [8/32 rollouts] conditions 1/4, 5 flight-s/s, compile 4 s, ETA 60 s"
    assert lines[1] == "tune: selection [32/32 rollouts] conditions 4/4, 5 flight-s/s, compile 4 s"   # done: no ETA


def test_ray_backend_gives_the_local_rows_and_retries_a_killed_worker(scen, reference, tmp_path, monkeypatch):
    """One Ray task per batch on a local cluster gives the local rows; the task
    that the test makes kill its worker (as a crashed node would; injected
    here by monkeypatch, not in the backend) is retried."""
    ray = pytest.importorskip("ray")
    from harness.experiment import ray_backend
    marker = str(tmp_path / "killed")

    def kills_its_first_worker(pl, b, marker=marker):   # pickled by value into the workers
        import os as os_
        from harness.experiment import runner as runner_
        try:
            fd = os_.open(marker, os_.O_CREAT | os_.O_EXCL | os_.O_WRONLY)
        except FileExistsError:
            return runner_.run_batch(pl, b)
        os_.write(fd, str(b.index).encode())
        os_.close(fd)
        os_._exit(1)

    monkeypatch.setattr(ray_backend, "_task", kills_its_first_worker)
    scn = scenario.load(scen)
    try:
        res = sweep.sweep(scn, tmp_path / "run", BATCH, backend=ray_backend.backend("local"),
                          display=False)
    finally:
        ray.shutdown()
    assert os.path.exists(marker), "no worker was killed"
    assert sorted(res.computed) == [0, 1, 2, 3] and not res.reused
    same_rows(res.run.rows, reference[1].run.rows)


def test_rollout_axis_sharded_over_two_devices(scen, reference, tmp_path):
    """Two (forced) CPU devices: each batch of 4 is split 2 + 2, and each
    device flies its shard as one device flies a batch of 2: the rows equal an
    unsharded sweep in batches of 2 (the `reference` run).  On an AMD EPYC value for value; on an
    Intel Xeon with AVX-512 (Sapphire Rapids) the partitioned program rounds
    differently and the closed loop carries the round-off through the flight
    until it moves a sonar range across a 3 mm quantum: measured 1.6e-6
    relative in avg_pos_err_m at ae1913d, and 1.4e-3 in alt_std_m after
    issue 17 rounds the echo time.  So floats are compared to 1e-2 relative
    (a rollout flown with another's keys or state differs by tens of
    percent).  (Against other batch sizes the float32 round-off differs,
    as XLA vectorises each size its own way: measured up to 3.1e-3 relative
    in alt_est_rmse_m against batches of 1 on the EPYC, under 2e-3 on a Xeon.)"""
    out = tmp_path / "run"
    r = harness_cli("sweep", str(scen), "--out", str(out), "--batch-rollouts", "4",
                    env={"XLA_FLAGS": "--xla_force_host_platform_device_count=2"}, timeout=900)
    assert r.returncode == 0, r.stderr[-2000:]
    assert json.loads((out / "provenance.json").read_text())["devices"] == ["cpu:0", "cpu:1"]
    scn = scenario.load(scen)
    rows = sweep.gather(out, sweep.runner.plan(scn, 4))[0]
    assert BATCH == 2
    same_rows(rows, reference[1].run.rows, rel=1e-2)


def _main(capsys, *argv):
    from harness.cli import main
    rc = main.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def test_a_sweep_without_plotly_prints_no_report_line_and_keeps_every_row(scen, reference, tmp_path, monkeypatch,
                                                                          capsys):
    """Where plotly cannot be imported the sweep writes no report.html: it prints
    no 'report:' line, says on stderr how to make the report, and keeps every
    row (and the summary).  With plotly, the line and the file are there."""
    out = tmp_path / "run"
    shutil.copytree(reference[0], out)
    with monkeypatch.context() as m:
        m.setitem(sys.modules, "plotly", None)
        m.setitem(sys.modules, "plotly.offline", None)
        rc, o, e = _main(capsys, "sweep", scen, "--out", out, "--batch-rollouts", BATCH)
    assert rc == 0, e
    assert "report:" not in o and not (out / "report.html").exists()
    assert "report.html not written" in e and f"harness report {out}" in e and e.count("\n") == 1, e
    assert "batches: 0 flown, 4 reused" in o and f"results: {out / 'results'}" in o
    same_rows(rundir.read_run(out).rows, reference[1].run.rows)
    assert json.loads((out / "summary.json").read_text())["n_rollouts"] == 8 and (out / "report.md").exists()
    rc, o, e = _main(capsys, "sweep", scen, "--out", out, "--batch-rollouts", BATCH)
    assert rc == 0 and f"report:  {out / 'report.html'}" in o and (out / "report.html").exists()


def test_a_sweep_computes_its_statistics_once(scen, reference, tmp_path, monkeypatch, capsys):
    """Condition statistics and the variant-factor bootstrap run once per sweep
    (the printout, summary.json, report.md, report.html and its tables share them)."""
    from reports import stats
    out = tmp_path / "run"
    shutil.copytree(reference[0], out)
    calls = {"condition_stats": 0, "variant_factors": 0, "overall_stats": 0}
    for name in calls:
        real = getattr(stats, name)

        def counted(*a, _real=real, _name=name, **kw):
            calls[_name] += 1
            return _real(*a, **kw)
        monkeypatch.setattr(stats, name, counted)
    rc, o, e = _main(capsys, "sweep", scen, "--out", out, "--batch-rollouts", BATCH)
    assert rc == 0 and (out / "report.html").exists(), e
    assert calls == {"condition_stats": 1, "variant_factors": 1, "overall_stats": 1}


def test_rundir_refuses_what_run_and_sweep_refuse_for_the_reference_engine(scen, tmp_path, capsys):
    """`harness rundir ... --engine reference` checks the engine's support as
    `run` and `sweep` do: the same one-line error, exit 2, nothing written."""
    bad = ["--engine", "reference", "--set", 'flow.method="sad"']
    errs = []
    for cmd in ("run", "sweep", "rundir"):
        extra = ["--out", tmp_path / "run"] if cmd == "sweep" else []
        rc, o, e = _main(capsys, cmd, scen, *bad, *extra)
        assert rc == 2 and o == "" and e.count("\n") == 1 and "flow.method" in e, (cmd, o, e)
        errs.append(e)
    assert errs[0] == errs[1] == errs[2] and not (tmp_path / "run").exists()
    rc, ref_dir, _ = _main(capsys, "rundir", scen, "--engine", "reference")
    rc2, mjx_dir, _ = _main(capsys, "rundir", scen)
    assert rc == rc2 == 0 and ref_dir.strip() != mjx_dir.strip()


def test_the_run_s_commit_is_head_marked_dirty_or_the_copy_s_name(tmp_path, monkeypatch):
    """A run directory's git_commit: HEAD with "-dirty" for a changed tracked file (not for an
    ignored path), and in a copy of the tree without .git the HARNESS_COMMIT its maker set."""
    from harness import paths
    repo = tmp_path / "repo"
    repo.mkdir()
    git = ["git", "-C", str(repo), "-c", "user.name=t", "-c", "user.email=t@t"]
    subprocess.run(["git", "init", "-q", str(repo)], check=True)
    (repo / "a.txt").write_text("1\n")
    (repo / "b.txt").write_text("1\n")
    subprocess.run([*git, "add", "a.txt", "b.txt"], check=True)
    subprocess.run([*git, "commit", "-q", "-m", "x"], check=True)
    head = subprocess.run([*git, "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    monkeypatch.setattr(paths, "ROOT", repo)
    monkeypatch.setenv("HARNESS_COMMIT", "abc1234-dirty")
    (repo / "untracked.txt").write_text("new\n")
    assert rundir.git_commit() == head                      # git's answer wins over the variable
    short = subprocess.run([*git, "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    assert len(short) < len(head) and rundir.git_commit(short=True) == short
    (repo / "a.txt").write_text("2\n")
    assert rundir.git_commit() == head + "-dirty"
    assert rundir.git_commit(ignore=("a.txt",)) == head
    copy = tmp_path / "copy"
    copy.mkdir()
    monkeypatch.setattr(paths, "ROOT", copy)
    assert rundir.git_commit() == "abc1234-dirty"
    monkeypatch.delenv("HARNESS_COMMIT")
    assert rundir.git_commit() == "unknown"
