# Two entry points for a fresh machine: `make demo` (train + evaluate on the synthetic set)
# and `make test` (lint + tests). Both create or reuse .venv.
VENV ?= .venv
PY := $(VENV)/bin/python
PYTEST := $(PY) -m pytest -q -n 2 --dist loadfile

$(VENV)/.base: pyproject.toml
	python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e .
	touch $@

$(VENV)/.dev: $(VENV)/.base
	$(PY) -m pip install -q -e '.[dev]'
	touch $@

.PHONY: demo test test-without-onednn test-fast test-explore lint bench
demo: $(VENV)/.base
	$(PY) train.py --demo --overwrite

lint: $(VENV)/.dev
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

# derandomized Hypothesis: the same examples on every clone, every run
# the oneDNN extension is built (or found unavailable) once, before the test workers start; the test run ends with
# the same status line and the number of tests skipped without it (tests/conftest.py)
test: lint
	$(PY) -c "from pcjax import onednn; print('oneDNN:', onednn.status()['version'] or onednn.status()['reason'])"
	HYPOTHESIS_PROFILE=ci $(PYTEST)

# the suite on XLA's kernels alone, as where oneDNN is not installed (CI runs `make test`, with oneDNN)
test-without-onednn: $(VENV)/.dev
	PCJAX_ONEDNN=0 HYPOTHESIS_PROFILE=ci $(PYTEST)

# the edit-test loop: no lint, no tests marked slow
test-fast: $(VENV)/.dev
	HYPOTHESIS_PROFILE=ci $(PYTEST) -m "not slow"

# random Hypothesis examples, 20x as many: hunting for counterexamples (pin what it finds with @example)
test-explore: $(VENV)/.dev
	HYPOTHESIS_PROFILE=explore $(PYTEST) -m "not slow"

bench: $(VENV)/.dev
	$(PY) -m benchmarks --json runs/bench.json --markdown runs/bench.md
