"""The accelerator batch-size fitter (harness/experiment/runner.py: plan -> _fit_batches)
without an accelerator: a device that reports a memory limit, and compiled
executables whose memory analysis grows with the batch as XLA's does (a fixed
part plus bytes per rollout).  The fitted batches must fit the budget, be as
large as the measured bytes per rollout allow, cover every rollout once, and
leave a group that fits alone.  (This test's first form found that a
fixed memory part made the fitted batch overshoot the budget; the fitter
now measures the cut size too.)"""
import types

import jax
import pytest

from harness import scenario
from harness.experiment import runner

GAINS = str(scenario.SCENARIO_DIR / "gains" / "default.toml")
FIXED_B, PER_ROLLOUT_B = 50e6, 2e6          # the fake executable's memory model
LIMIT_B, IN_USE_B = 1.2e9, 0.2e9


class FakeDevice:
    platform = "gpu"

    def memory_stats(self):
        return {"bytes_limit": LIMIT_B, "bytes_in_use": IN_USE_B}


@pytest.fixture
def fake_accelerator(monkeypatch):
    compiled = []

    def executable(eng, size, p, bank, idx, ridx):
        compiled.append(size)
        assert jax.tree_util.tree_leaves(p)[0].shape[0] == size   # compiled for the batch it measures
        mem = types.SimpleNamespace(temp_size_in_bytes=FIXED_B + PER_ROLLOUT_B * size,
                                    argument_size_in_bytes=0, output_size_in_bytes=0)
        return types.SimpleNamespace(memory_analysis=lambda: mem)

    real_budget, real_devices = runner._memory_budget, jax.devices

    def budget():
        # runner reads the device's memory through jax.devices(); only there is it the fake one
        jax.devices = lambda *a: [FakeDevice()]
        try:
            return real_budget()
        finally:
            jax.devices = real_devices

    monkeypatch.setattr(runner, "_memory_budget", budget)
    monkeypatch.setattr(runner, "_executable", executable)
    return compiled


def _scenario(tmp_path, rollouts):
    p = tmp_path / "fit.toml"
    p.write_text(f'include = ["{GAINS}"]\nname = "fit"\nseed = 1\nrollouts = {rollouts}\n[sim]\nduration_s = 2.0\n'
                 '[flight]\nhold_start_s = 1.0\n[[design.cases]]\nname = "a"\n'
                 '[[design.cases]]\nname = "b"\nset = { "sonar.spike_prob" = 0.1 }\n')
    scn = scenario.load(p)
    return scn


def _fit_1200(tmp_path):
    scn = _scenario(tmp_path, 600)                  # one group of 1200 rollouts
    pl = runner.plan(scn, batch_rollouts=4096)
    sizes = {b.size for b in pl.batches}
    assert len(sizes) == 1                                   # one compiled shape per group
    return pl, sizes.pop(), runner.MEMORY_FRACTION * (LIMIT_B - IN_USE_B)   # budget 600 MB


def test_fitter_cuts_a_group_to_what_the_budget_allows(tmp_path, fake_accelerator):
    """1200 rollouts need 2.45 GB against a 600 MB budget.  With memory
    50 MB + 2 MB per rollout the largest batch that fits is 275: the fitter
    must land there (it measures each size it tries, so a fixed memory part
    cannot make the kept batch overshoot), in one compiled shape, and the
    batches must cover every rollout once."""
    pl, size, budget = _fit_1200(tmp_path)
    assert fake_accelerator[0] == 1200                       # measured at the planned size first
    assert fake_accelerator[-1] == size                      # and the size it keeps was measured too
    assert FIXED_B + PER_ROLLOUT_B * size <= budget          # the kept batch fits
    assert size == int((budget - FIXED_B) // PER_ROLLOUT_B) == 275   # and is the largest that does
    units = [(s.cond, r) for b in pl.batches for s in b.slices for r in range(s.r0, s.r1)]
    assert sorted(units) == [(c, r) for c in range(2) for r in range(600)]
    assert max(b.n_rollouts for b in pl.batches) == size


def test_a_group_that_fits_is_left_alone_and_small_groups_not_measured(tmp_path, fake_accelerator):
    scn = _scenario(tmp_path, 100)                  # 200 rollouts: 450 MB, under the budget
    pl = runner.plan(scn, batch_rollouts=4096)
    assert [b.size for b in pl.batches] == [200] and fake_accelerator == [200]
    fake_accelerator.clear()
    scn = _scenario(tmp_path, 20)                   # 40 rollouts: never cut below 64, not measured
    pl = runner.plan(scn, batch_rollouts=4096)
    assert [b.size for b in pl.batches] == [40] and fake_accelerator == []


def test_fitter_never_cuts_below_its_floor(tmp_path, fake_accelerator, monkeypatch):
    monkeypatch.setattr(FakeDevice, "memory_stats", lambda self: {"bytes_limit": 0.3e9, "bytes_in_use": 0.2e9})
    scn = _scenario(tmp_path, 600)
    pl = runner.plan(scn, batch_rollouts=4096)
    assert {b.size for b in pl.batches} == {runner.MIN_FITTED_ROLLOUTS}
