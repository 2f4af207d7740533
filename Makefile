# The whole set-up on a fresh machine: `make demo` and `make test` each create the
# virtual environment when missing and install what they need.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp
export MUJOCO_GL ?= egl

.PHONY: demo test test-fast bench

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	# The local CPU wheel first: a bare `torch` would pull a multi-GB CUDA build.
	$(PY) -m pip install -q torch==2.13.0
	# cluster (Ray) too, so that the suite covers `reproduce --backend ray` (about 30 s, 250 MB more)
	$(PY) -m pip install -q -e ".[all,cluster,dev]"
	touch $(STAMP)

demo: $(STAMP)
	$(PY) -m sheafpolicy demo

test: $(STAMP)
	$(PY) -m pytest -q

test-fast: $(STAMP)
	$(PY) -m pytest -q -m "not slow"

bench: $(STAMP)
	$(PY) benchmarks/sheaf_ops.py
