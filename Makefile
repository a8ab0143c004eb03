# Two commands on a fresh machine: `make demo` (the main job) and `make test`.
# Each creates the virtual environment it needs on first use.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test test-full test-matrix test-serial fuzz lint bench clean

# MAVProxy (a client the tests drive) without its declared map and camera dependencies (vtk,
# opencv, ~200 MB): its console needs only what the test extra lists.
MAVPROXY := MAVProxy==1.8.75

$(STAMP): pyproject.toml Makefile
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	$(PY) -m pip install --quiet --no-deps '$(MAVPROXY)'
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/gfmav demo

# on two workers, one per group of tests/conftest.py (see docs/development.md); the 25
# slowest tests are listed at the end (where a CI run's time went)
test: $(STAMP)
	$(PY) -m pytest -q -n 2 --dist loadgroup --durations=25

# make test and the second variants of what it checks once (tests marked `full`)
test-full: $(STAMP)
	GFMAV_FULL=1 $(PY) -m pytest -q -n 2 --dist loadgroup --durations=25

test-matrix: $(STAMP)  # the whole crossing matrix on delayed stubs, 78 hosted agents a mission
	GFMAV_MATRIX=1 $(PY) -m pytest -q -s tests/runtime/test_crossing_stub.py -k whole_crossing_matrix

fuzz: $(STAMP)  # the loaders' fuzz at 25x the suite's cases
	GFMAV_FUZZ_EXAMPLES=5000 $(PY) -m pytest -q tests/test_fuzz_files.py

# the suite on one worker, one test after the other
test-serial: $(STAMP)
	$(PY) -m pytest -q

lint: $(STAMP)
	$(VENV)/bin/ruff check gfmav sim_stub tests bench

bench: $(STAMP)
	$(PY) bench/bench_sim.py
	$(PY) bench/bench_stub.py
	$(PY) bench/bench_agent.py

clean:
	rm -rf $(VENV) runs .pytest_cache
