# Two entry points for a fresh machine: `make demo` (train + evaluate on the synthetic set)
# and `make test` (lint + tests). Both create or reuse .venv.
VENV ?= .venv
PY := $(VENV)/bin/python

$(VENV)/.base: pyproject.toml
	python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e .
	touch $@

$(VENV)/.dev: $(VENV)/.base
	$(PY) -m pip install -q -e '.[dev]'
	touch $@

.PHONY: demo test lint bench
demo: $(VENV)/.base
	$(PY) train.py

lint: $(VENV)/.dev
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

test: lint
	$(PY) -m pytest -q -n 2 --dist loadfile

bench: $(VENV)/.dev
	$(PY) benchmarks/run_all.py
