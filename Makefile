VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.dolfinx_st_stamp
PYTEST := -m pytest -q

export OMP_NUM_THREADS=1

.PHONY: setup test test-fast test-slow ci demo lint clean notebooks test-floors \
	docker-image docker-test docker-demo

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

# the demos as notebooks (jupytext, `demo` extra), executed at the small size of the demo tests
NOTEBOOKS ?= build/notebooks
notebooks: setup
	rm -rf $(NOTEBOOKS) && mkdir -p $(NOTEBOOKS)
	for d in demos/demo_*.py; do \
	    $(VENV)/bin/jupytext -q --to notebook -o $(NOTEBOOKS)/$$(basename $$d .py).ipynb $$d || exit 1; \
	done
	cd $(NOTEBOOKS) && DOLFINX_ST_DEMO_LEVELS=3 DOLFINX_ST_DEMO_ORDERS=2 DOLFINX_ST_DEMO_SMALL=1 \
	    DOLFINX_ST_PAPER_RESULTS=$(CURDIR)/tests/data/paper_results.json MPLBACKEND=Agg \
	    $(abspath $(VENV))/bin/jupyter-execute --inplace --timeout=1800 demo_*.ipynb

# the fast tier with the lowest declared versions of the pure dependencies, in a second venv
FLOORS_VENV ?= build/floors-venv
test-floors:
	scripts/test-floors.sh $(FLOORS_VENV)

# the wheel-route image (docker/README.md): a debootstrapped Debian base, wheels downloaded on
# the host, `--network host` for the build only; the tests run with `--network none`
DOCKER ?= docker
DOCKER_BASE ?= dolfinx_st-base:trixie
DOCKER_IMAGE ?= dolfinx_st:latest
DOCKER_OUT ?= docker-out

docker-image:
	docker/local-base.sh $(DOCKER_BASE)
	docker/wheelhouse.sh
	@git diff --quiet HEAD 2>/dev/null || echo "[docker-image] note: uncommitted changes go into the image"
	start=$$(date +%s); DOCKER_BUILDKIT=0 $(DOCKER) build -q --network host \
	    --build-arg BASE=$(DOCKER_BASE) -f docker/Dockerfile -t $(DOCKER_IMAGE) . \
	    && echo "[docker-image] $(DOCKER_IMAGE) built in $$(( $$(date +%s) - start )) s"

docker-test: docker-image
	DOCKER=$(DOCKER) docker/test.sh $(DOCKER_IMAGE) $(DOCKER_OUT)

docker-demo: docker-image
	DOCKER=$(DOCKER) docker/demo.sh $(DOCKER_IMAGE) $(DOCKER_OUT)/demo

lint: setup
	$(PY) -m ruff check .
	$(PY) -m mypy dolfinx_st

clean:
	rm -rf build results .pytest_cache out_*/ *.bp/ dolfinx_st.egg-info docker-out
	find . -path ./$(VENV) -prune -o -name __pycache__ -type d -exec rm -rf {} +
