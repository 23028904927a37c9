# Front door: `make sweep` and `make test`. Everything else is a convenience.
PYTHON ?= python3.11
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
# The default set of shipped scenarios (`make sweep`); SWEEP_ARGS is passed to
# each `harness sweep` (on a GPU: SWEEP_ARGS="--set rollouts=1024").
SWEEPS ?= paper_table altitude wind texture attitude_noise variance_law sonar_faults
SWEEP_ARGS ?=
export JAX_COMPILATION_CACHE_DIR ?= $(CURDIR)/.cache/jax

.PHONY: venv browser sweep test regress regress-power regress-update bench docs lock clean

venv: $(STAMP)

# The venv is rebuilt whenever the lock file or the project metadata changes.
$(STAMP): requirements.lock pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --require-hashes -r requirements.lock
	$(PY) -m pip install -q --no-deps --no-build-isolation -e .
	touch $(STAMP)

sweep: $(STAMP)
	@set -e; dirs=""; for s in $(SWEEPS); do \
	  echo "== $$s"; $(VENV)/bin/harness sweep scenarios/$$s.toml $(SWEEP_ARGS); \
	  dirs="$$dirs $$($(VENV)/bin/harness rundir scenarios/$$s.toml $(SWEEP_ARGS))"; done; \
	$(VENV)/bin/harness report $$dirs --out runs/default-set/report.html

# The scenario reference page, generated from the schema, the flight-log topic table,
# generated from harness/experiment/flightlog.py, and the rollout row's columns from
# harness/experiment/row.py (tests check all three are current).
docs: $(STAMP)
	$(VENV)/bin/harness reference --out docs/scenario-reference.md
	$(PY) -c "from harness.experiment import flightlog; flightlog.update_doc('docs/flight-logs.md')"
	$(PY) -c "from harness.experiment import row; open('docs/rollout-row.md', 'w').write(row.markdown())"

# Two workers, one test file each at a time (the 2-core CI machine: XLA compiles one
# program per core); `make test PYTEST_ARGS=` runs it in one process.
PYTEST_ARGS ?= -n 2 --dist loadfile
test: $(STAMP) browser
	$(PY) -m pytest -q --durations=12 $(PYTEST_ARGS)

# The report's browser test drives Debian's Chromium (tests/test_report.py), and the CPU's vision
# kernels need g++ (estimators/native): installed here when this is root on Debian (as CI is),
# otherwise one line says how to get them.
browser:
	@command -v chromium >/dev/null 2>&1 || { \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then \
	    echo "make: installing Debian's chromium for the report's browser test" >&2; \
	    apt-get install -y -q chromium >/dev/null 2>&1 || { apt-get update -q >/dev/null && apt-get install -y -q chromium >/dev/null; }; \
	  else echo "make test: the report's browser test needs Chromium on PATH: sudo apt-get install chromium" >&2; exit 2; fi; }
	@command -v g++ >/dev/null 2>&1 || { \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then \
	    echo "make: installing Debian's g++ for the CPU's vision kernels (estimators/native)" >&2; \
	    apt-get install -y -q g++ >/dev/null 2>&1 || { apt-get update -q >/dev/null && apt-get install -y -q g++ >/dev/null; }; \
	  else echo "make: no g++: the CPU takes XLA's vision path (estimators/native; sudo apt-get install g++)" >&2; fi; }

# Throughput of the closed loop, MJX against the per-rollout reference engine; writes BENCHMARKS.md.
# Then what recording two flight logs per condition adds to a sweep (benchmarks/record_overhead.py).
bench: $(STAMP)
	$(PY) benchmarks/bench.py
	$(PY) benchmarks/record_overhead.py --rollouts 16 --pairs 2

# The CI regression gate: scenarios/regression.toml against tests/baselines/regression.json.
regress: $(STAMP)
	$(VENV)/bin/harness regress

# The gate's power at the shipped sizes (tests/gate_power/, outside make test): four perturbations
# must fail its paired check; the unchanged code at another batch size and sharded over 2 CPU devices
# must pass.  Six gate runs, under pytest's tmp dir.
regress-power: $(STAMP)
	HARNESS_GATE_POWER=1 $(PY) -m pytest -q -s --durations=0 tests/gate_power

# Rewrite the baselines; the reason is recorded in the baseline file with the commit.
regress-update: $(STAMP)
	@test -n "$(MSG)" || { echo 'make regress-update: MSG="why the baselines change" is required' >&2; exit 2; }
	$(VENV)/bin/harness regress --update --reason "$(MSG)"

# Regenerate the lock file from pyproject.toml (needs network; commit the result).
lock:
	$(PY) -m pip install -q uv
	$(VENV)/bin/uv pip compile pyproject.toml --extra dev --python-version 3.11 \
	  --python-platform x86_64-manylinux_2_28 --generate-hashes -o requirements.lock

clean:
	rm -rf $(VENV) .cache .pytest_cache
