VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.dolfinx_st_stamp
PYTEST := -m pytest -q

export OMP_NUM_THREADS=1

.PHONY: setup test test-fast test-slow ci demo lint clean

setup: $(STAMP)

$(STAMP): pyproject.toml scripts/install.sh
	scripts/install.sh $(VENV)

# the fast tier (serially and on 2 ranks), then the slow tier (rates, the paper's table)
test: test-fast test-slow

test-fast: setup
	$(PY) $(PYTEST) -m "not slow"
	timeout 1500 $(VENV)/bin/mpiexec -n 2 $(PY) -m mpi4py $(PYTEST) -m "not slow" tests

test-slow: setup
	timeout 3600 $(PY) $(PYTEST) -m slow

# what .ci/run runs
ci: test lint

demo: setup
	DOLFINX_ST_DEMO_ORDERS=2 DOLFINX_ST_DEMO_LEVELS=5 $(PY) demos/demo_geometry_convergence.py
	DOLFINX_ST_DEMO_ORDERS=2 DOLFINX_ST_DEMO_LEVELS=5 $(PY) demos/demo_l2_projection.py

lint: setup
	$(PY) -m ruff check .
	$(PY) -m mypy dolfinx_st

clean:
	rm -rf build results .pytest_cache out_*/ *.bp/ dolfinx_st.egg-info
	find . -path ./$(VENV) -prune -o -name __pycache__ -type d -exec rm -rf {} +
