# Two commands do all the set-up on a fresh machine (they create .venv on first use):
#   make paper    the paper reproduction on the embedded defaults (MLflow store in mlruns/)
#   make test     the test suite (fast tests; `make test-slow` runs the end-to-end ones)
# Extra arguments go through ARGS, e.g.  make paper ARGS="experiment=best seed=1"

PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: paper best test test-slow lint benchmark clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e ".[test]"
	touch $(STAMP)

paper: $(STAMP)
	OMP_NUM_THREADS=1 $(PY) -m pipelines.paper $(ARGS)

best: $(STAMP)
	OMP_NUM_THREADS=1 $(PY) -m pipelines.paper experiment=best $(ARGS)

test: $(STAMP)
	OMP_NUM_THREADS=1 $(PY) -m pytest $(ARGS)

test-slow: $(STAMP)
	OMP_NUM_THREADS=1 $(PY) -m pytest -m slow $(ARGS)

lint: $(STAMP)
	$(VENV)/bin/ruff check . && $(VENV)/bin/ruff format --check .

benchmark: $(STAMP)
	$(PY) -m benchmarks.closed_loop $(ARGS)

clean:
	rm -rf $(VENV) outputs multirun
