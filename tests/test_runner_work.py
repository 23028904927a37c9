"""Work the runner does once, not per batch: the accelerator batch fitter's
compile is the executable the batch then runs (checked on the CPU with a
pretend memory budget), and a group's texture bank is made once."""
import pickle

import numpy as np

from harness import scenario
from harness.engine import params
from harness.experiment import runner
from shapes import TUNE_ID_SETS

SMOKE = scenario.SCENARIO_DIR / "smoke.toml"
# The fitter's test below: 3 rollouts at the shape of tests/test_tune.py's identification flights
# (shapes.TUNE_ID_SETS), whose compile it shares, with the fitter's floor at 2 rollouts (the
# shipped 64 needs a batch of more than 64 rollouts, a compile of its own) so that the cut leaves a
# full batch and a remainder, as 70 rollouts cut to 64 do.
FIT = TUNE_ID_SETS
FLOOR = 2


def test_a_batch_that_fits_compiles_once_and_one_that_does_not_is_cut(monkeypatch):
    scn = scenario.load(SMOKE, FIT)
    monkeypatch.setattr(runner, "MIN_FITTED_ROLLOUTS", FLOOR)
    monkeypatch.setattr(runner, "_COMPILED", {})
    monkeypatch.setattr(runner, "_memory_budget", lambda: 1e15)        # everything fits
    pl = runner.plan(scn)
    assert [b.size for b in pl.batches] == [3] and len(runner._COMPILED) == 1   # compiled at plan time
    res = runner.run_batch(pl, pl.batches[0])
    assert len(runner._COMPILED) == 1 and len(res.rows) == 3             # ... and that executable ran
    monkeypatch.setattr(runner, "_memory_budget", lambda: 1.0)         # nothing fits: cut to the floor
    pl = runner.plan(scn)
    assert [b.size for b in pl.batches] == [FLOOR] * 2
    assert [b.n_rollouts for b in pl.batches] == [2, 1]
    monkeypatch.setattr(runner, "_memory_budget", lambda: None)        # CPU: no fitting, no compile
    monkeypatch.setattr(runner, "_COMPILED", {})
    pl = runner.plan(scn)
    assert [b.size for b in pl.batches] == [3] and not runner._COMPILED


def test_the_texture_bank_is_made_once_per_group(monkeypatch):
    scn = scenario.load(scenario.SCENARIO_DIR / "paper_table.toml", ["rollouts=2"])
    made = []
    real = params.texture_bank

    def counted(scs):
        made.append(len(scs))
        return real(scs)
    monkeypatch.setattr(params, "texture_bank", counted)
    pl = runner.plan(scn, batch_rollouts=2)
    groups = {b.group for b in pl.batches}
    assert len(pl.batches) == 3 and len(groups) == 1
    banks = [runner._batch_inputs(pl, b, True)[1] for b in pl.batches]
    assert made == [3]                                    # one bank over the group's three conditions
    assert all(bk is banks[0] for bk in banks)
    again = pickle.loads(pickle.dumps(pl))               # a Ray worker gets the plan without the bank
    assert again._banks == {} and again.batches == pl.batches
    np.testing.assert_array_equal(np.asarray(runner._batch_inputs(again, again.batches[0], True)[1]),
                                  np.asarray(banks[0]))
    assert made == [3, 3]


def test_a_cut_batch_is_measured_again_so_a_fixed_memory_part_still_fits(monkeypatch):
    """Memory with a part that does not grow with the batch (texture bank,
    constants): the size scaled from one measurement overshoots, so the
    fitter measures the cut size too and fits the line through the two; the
    batch it keeps fits the budget, and its executable is the last measured."""
    import types
    fixed, per, budget = 50e6, 2e6, 600e6
    compiled = []

    def executable(eng, size, p, bank, idx, ridx):
        compiled.append(size)
        mem = types.SimpleNamespace(temp_size_in_bytes=fixed + per * size, argument_size_in_bytes=0,
                                    output_size_in_bytes=0)
        return types.SimpleNamespace(memory_analysis=lambda: mem)

    monkeypatch.setattr(runner, "_executable", executable)
    monkeypatch.setattr(runner, "_memory_budget", lambda: budget)
    scn = scenario.load(SMOKE, ["rollouts=1200", "sim.duration_s=1.5", "flight.hold_start_s=1.0"])
    pl = runner.plan(scn, batch_rollouts=4096)
    size = pl.batches[0].size
    assert compiled == [1200, 293, 275] and {b.size for b in pl.batches} == {275}
    assert fixed + per * size <= budget < fixed + per * (size + 1)
    assert sum(b.n_rollouts for b in pl.batches) == 1200
