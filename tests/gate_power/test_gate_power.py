"""The regression gate's power at the shipped sizes (issue 13, item 1): the
shipped scenario against the committed baseline, flown six times.

Four perturbations must fail the gate, and it must be the paired check that
fails them (with --set the resolved scenario differs, so the exact check is
"not checked" and cannot be what catches them); the unchanged code flown at
another batch size, and with the rollout axis sharded over 2 CPU devices,
must pass (the exact check "not checked": another layout rounds
differently; the paired check passing).

Run by `make regress-power` (HARNESS_GATE_POWER=1; tests/gate_power/conftest.py
keeps it out of `make test`).  Runs go under pytest's tmp dir, one run
directory per case, reused by nothing else.  The failing cases fly in this
process, so the three that change no compiled shape share one compile."""
import json
import os
import subprocess
import sys

import pytest

from harness.apps import gate

# (--set overrides, metrics of which at least one must fail the paired check)
FAILING = {
    "kp_vel_x0.8": (["gains.horizontal_loop.kp_vel=1.44"], {"avg_pos_err_m", "max_pos_err_m", "pos_est_rmse_m"}),
    "accel_bias_x2": (["imu.accel_bias_sigma=0.098"], {"avg_pos_err_m", "max_pos_err_m", "att_est_rmse_deg",
                                                        "vel_est_rmse_mps", "pos_est_rmse_m"}),
    # the sonar's range noise: its echo-time jitter and time quantum, both x 1.5
    "sonar_noise_x1.5": (["sonar.timing_jitter_s=2.625e-5", "sonar.time_resolution_s=2.625e-5"],
                         {"alt_est_rmse_m", "alt_std_m"}),
    "lk_iters_8_to_4": (["flow.iters=4"], {"vel_est_rmse_mps", "pos_est_rmse_m", "avg_pos_err_m", "max_pos_err_m",
                                           "rollpitch_std_deg", "att_est_rmse_deg"}),
}
OTHER_BATCH = 36      # the shipped plan flies the camera group as one batch of 72 (on 1 device): 36 + 36


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    return tmp_path_factory.mktemp("gate_power")


def verdict(out):
    return json.loads((out / "regression.json").read_text())


@pytest.mark.parametrize("name", list(FAILING))
def test_the_gate_fails_a_perturbation_on_the_paired_check(name, runs, capsys):
    sets, expect = FAILING[name]
    out = runs / name
    rc = gate.gate(gate.SCENARIO, sets, gate.BASELINE, out)
    text = capsys.readouterr().out
    v = verdict(out)
    worse = sorted({(c["condition"], c["metric"]) for c in v["checks"] if c["paired_verdict"] == "WORSE"
                    and c["metric"] != "failed_rollouts"})
    print(f"{name}: exit {rc}; failed {v['failed']}; paired WORSE {len(worse)}: {worse}")
    assert rc == 1
    assert v["exact"] == "not checked" and "scenario" in v["exact_detail"]
    assert v["paired"] == "FAIL" and "paired" in v["failed"]
    assert {m for _, m in worse} & expect, (worse, expect)
    last = text.strip().splitlines()[-1]
    assert last.startswith("regression gate: FAIL (") and "paired check" in last, last


def test_the_unchanged_code_at_another_batch_size_passes(runs, capsys):
    out = runs / f"batch{OTHER_BATCH}"
    rc = gate.gate(gate.SCENARIO, [], gate.BASELINE, out, batch_rollouts=OTHER_BATCH)
    text = capsys.readouterr().out
    v = verdict(out)
    print(text)
    assert rc == 0, text
    assert v["exact"] == "not checked" and "layout" in v["exact_detail"]
    assert v["paired"] == "pass" and v["failed"] == []
    assert text.strip().splitlines()[-1] == "regression gate: pass"


def test_the_unchanged_code_sharded_over_two_cpu_devices_passes(runs):
    out = runs / "sharded2"
    r = subprocess.run([sys.executable, "-m", "harness", "regress", "--out", str(out)], capture_output=True,
                       text=True, timeout=1800,
                       env={**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2"})
    print(r.stdout[-3000:])
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-2000:]
    assert json.loads((out / "provenance.json").read_text())["devices"] == ["cpu:0", "cpu:1"]
    v = verdict(out)
    assert v["exact"] == "not checked" and "layout" in v["exact_detail"]
    assert v["paired"] == "pass" and v["failed"] == []
    assert r.stdout.strip().splitlines()[-1] == "regression gate: pass"
