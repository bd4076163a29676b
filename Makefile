# coaegis: `make run` runs the spring-mass-damper co-design study, `make test` runs the tests.
# Both create .venv and install everything on first use. torch is pinned to the CPU build
# that this machine class provides; a looser spec would pull a multi-GB CUDA build.

PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
TORCH  ?= torch==2.13.0
ARGS   ?=

.PHONY: install run test test-fast bench clean

$(VENV)/.installed: pyproject.toml Makefile
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet $(TORCH)
	$(PY) -m pip install --quiet -e '.[dev]'
	touch $@

install: $(VENV)/.installed

run: install
	$(VENV)/bin/coaegis run smd $(ARGS)

test: install
	$(PY) -m pytest -q -rs $(ARGS)

test-fast: install
	$(PY) -m pytest -q -m "not integration" $(ARGS)

bench: install
	$(PY) benchmarks/smd_study.py

clean:
	rm -rf $(VENV) *.egg-info
