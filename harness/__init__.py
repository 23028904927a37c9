"""GNSS-denied hover harness: batched MJX rollouts of an optical-flow and sonar
hover system, their statistics and reports.

The Python API (harness/api.py, docs/python-api.md), loaded on first use so
that importing any part of the package costs nothing more:

    import harness
    scn = harness.load("scenarios/paper_table.toml", sets=["rollouts=4"])
    run = harness.sweep(scn, out="runs/pt")     # -> harness.Run (rows, table, summary, provenance)

Layers, bottom first (tests/test_layers.py): ``world`` (the simulated
vehicle, sensors and floor), ``scenario`` (files to typed conditions),
``engine`` (the MJX engine and its reference), ``experiment`` (plans, sweeps,
run directories, the rollout row, flight logs), then ``reports/`` (outside
this package), ``apps`` (tune, replay, the gate) and the front: ``cli`` and
``api``."""

_API = ("load", "sweep", "run", "read", "report", "replay", "import_log", "export_log", "diagnose", "tune", "tune_compare", "Run",
        "Scenario", "ReplayResult", "TuneResult")
_ERRORS = ("HarnessError", "ScenarioError")


def __getattr__(name):
    if name in _API:
        from harness import api
        return getattr(api, name)
    if name in _ERRORS:
        from harness import errors
        return getattr(errors, name)
    raise AttributeError(f"module 'harness' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_API) | set(_ERRORS))
