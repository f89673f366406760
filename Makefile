# Two commands matter: `make demo` and `make test`. Both create .venv on first use (Python 3.11+)
# and install the package with the pinned versions of constraints.txt.
# `make demo` keeps its compiled programs in .cache/jax and its solver runs in .cache/runs
# (JAXPEN_CACHE_DIR= JAXPEN_RUN_STORE= make demo: without).
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test notebooks bench clean

$(STAMP): pyproject.toml constraints.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -c constraints.txt -e '.[dev]'
	touch $(STAMP)

demo: $(STAMP)
	MPLBACKEND=Agg $(PY) -m calibrate.demo

test: $(STAMP)
	MPLBACKEND=Agg $(PY) -m pytest -q -n 2 --dist loadfile

# Every notebook executed at smoke resolution (studies: outside make test).
notebooks: $(STAMP)
	MPLBACKEND=Agg $(PY) -m pytest -q -n 2 -m notebooks tests/test_notebooks.py

bench: $(STAMP)
	$(PY) benchmarks/solver_benchmark.py

# Also the demo's compilation cache and run store in their default folders (a JAXPEN_CACHE_DIR
# or JAXPEN_RUN_STORE of your own stays).
clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .cache/jax .cache/runs
	rmdir .cache 2>/dev/null || true
