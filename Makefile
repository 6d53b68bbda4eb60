# The two commands: `make demo` and `make test`. Both build .venv from nothing when needed.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: install demo test test-slow bench clean

$(STAMP): pyproject.toml Makefile
	$(PYTHON) -m venv $(VENV)
	# torch first, pinned: pip takes the CPU build from disk; anything else pulls CUDA.
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[dev]'
	# safety-gymnasium's metadata pins pygame==2.1.0 (does not build on Python 3.11) and old
	# libraries; its real run-time dependencies are in pyproject.toml, so install it alone.
	$(PY) -m pip install -q --no-deps safety-gymnasium==1.0.0
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(PY) recipes/demo.py

test: $(STAMP)
	$(PY) -m pytest -q -m "not slow" tests torchrl_cpf --doctest-modules

test-slow: $(STAMP)
	$(PY) -m pytest -q -m slow

clean:
	rm -rf $(VENV) outputs multirun .pytest_cache
