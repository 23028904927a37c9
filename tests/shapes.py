"""Compiled shapes that several test files share.

A closed-loop program compiles once per (static configuration, batch size,
traced and recorded rollouts, texture bank) and the compile (half a minute on
the 2-core CI machine) dominates a short flight.  Files that fly the same
scenario at the same shape share it through the persistent compilation cache
(tests/conftest.py), across the two xdist workers and the console-script
subprocesses, so where a test does not care about the size of its flights it
takes one of these."""

# The paper table (scenarios/paper_table.toml: three conditions, two floor textures) at 3 x 7 s,
# rollout 0 of each condition traced: tests/test_reference.py (MJX against the reference engine)
# and tests/test_report.py (the report of a paper_table sweep).  The camera at 100 Hz, not the
# 250 Hz default: neither tests the rate, and the reference engine's OpenCV loop and the MJX
# program both cost about the camera's rate.
PAPER_TABLE_SETS = ["rollouts=3", "sim.duration_s=7", "flight.hold_start_s=3.5", "output.trace_rollouts=[0]",
                    "camera.rate_hz=100"]

# The identification flights of tests/test_tune.py's ORACLE scenario (tune.id_scenario: 3 rollouts
# of 13.5 s, all traced at 50 Hz, oracle velocity, one condition): flown there by `id_flights` and
# every `harness tune`, and at this shape also by its excitation test and by
# tests/test_runner_work.py's batch-fitter test (any oracle scenario of one condition).
TUNE_ID_SETS = ["rollouts=3", "sim.duration_s=13.5", "output.trace_rollouts=[0, 1, 2]", "output.trace_hz=50"]
