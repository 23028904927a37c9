"""The gate's power test flies the regression scenario six times (10.5
minutes on 2 quiet cores), so `make test` leaves it out: it is collected only with
HARNESS_GATE_POWER=1, which `make regress-power` sets (CI runs it after
`make regress`)."""
import os

collect_ignore_glob = [] if os.environ.get("HARNESS_GATE_POWER") == "1" else ["test_*.py"]
