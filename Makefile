# Two commands do all the set-up on a fresh machine (they create .venv on first use):
#   make paper    the paper reproduction on the embedded defaults (MLflow store in mlruns/)
#   make test     the test suite (fast tests; `make test-slow` runs the end-to-end ones)
# Extra arguments go through ARGS, e.g.  make paper ARGS="experiment=best seed=1"

PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

RAY_VENV ?= .venv-ray
RAY_STAMP := $(RAY_VENV)/.installed

.PHONY: paper best test test-slow test-sanitize test-ray wheel-check lint benchmark clean

# the C kernels are built by the install (pip install -e . compiles them in place)
KERNELS := tmaze/models/_csr.c tmaze/sim/_rays.c

$(STAMP): pyproject.toml $(KERNELS)
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e ".[test]"
	touch $(STAMP)

# Ray's launcher pins cloudpickle<3 and ray itself is ~250 MB: a venv of its own
$(RAY_STAMP): pyproject.toml $(KERNELS)
	$(PYTHON) -m venv $(RAY_VENV)
	$(RAY_VENV)/bin/python -m pip install --quiet --upgrade pip
	$(RAY_VENV)/bin/python -m pip install --quiet -e ".[test,ray]"
	touch $(RAY_STAMP)

paper: $(STAMP)
	OMP_NUM_THREADS=1 $(PY) -m pipelines.paper $(ARGS)

best: $(STAMP)
	OMP_NUM_THREADS=1 $(PY) -m pipelines.paper experiment=best $(ARGS)

test: $(STAMP)
	OMP_NUM_THREADS=1 $(PY) -m pytest $(ARGS)

test-slow: $(STAMP)
	OMP_NUM_THREADS=1 $(PY) -m pytest -m "slow and not wheel" $(ARGS)

# Both C kernels built with AddressSanitizer and UndefinedBehaviorSanitizer (gcc) in a
# temporary copy of the tracked files, and the tests that drive them run against that build
# (tools/sanitize.sh; this checkout's own builds are left as they are).
test-sanitize: $(STAMP)
	PY=$(abspath $(PY)) bash tools/sanitize.sh $(ARGS)

# The wheel as a user installs it: `pip install .` (not editable) into a fresh venv, then a
# quick stage run from a temporary directory outside the checkout.
wheel-check: $(STAMP)
	OMP_NUM_THREADS=1 $(PY) -m pytest -m wheel $(ARGS)

test-ray: $(STAMP) $(RAY_STAMP)
	TMAZE_RAY_PYTHON=$(abspath $(RAY_VENV))/bin/python OMP_NUM_THREADS=1 \
		$(PY) -m pytest -m slow tests/test_sweeps.py tests/test_search.py -k ray $(ARGS)

lint: $(STAMP)
	$(VENV)/bin/ruff check . && $(VENV)/bin/ruff format --check .

benchmark: $(STAMP)
	$(PY) -m benchmarks.closed_loop $(ARGS)

clean:
	rm -rf $(VENV) $(RAY_VENV) outputs multirun dist build tmaze/models/*.so tmaze/sim/*.so
