# Two entry points for a newcomer: `make demo` and `make test`.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
TSTAMP := $(VENV)/.installed-test

.PHONY: demo test test-all bench lint clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

$(STAMP): $(BIN)/python pyproject.toml
	$(BIN)/python -m pip install --quiet -e .
	touch $@

$(TSTAMP): $(BIN)/python pyproject.toml
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $@ $(STAMP)

demo: $(STAMP)
	$(BIN)/fabdsl fit models/paper_synthetic.py examples/paper_synthetic.npz --out examples/paper_synthetic.result.json

test: $(TSTAMP)
	$(BIN)/ruff check fabdsl models examples tests benchmarks
	$(BIN)/python -m pytest -q

# everything, the slow tests too (about 3 minutes more)
test-all: $(TSTAMP)
	$(BIN)/ruff check fabdsl models examples tests benchmarks
	$(BIN)/python -m pytest -q -m ''

# issue 4's speed and scale targets, one table (about 4 minutes; not part of `make test`)
bench: $(TSTAMP)
	$(BIN)/python -m pip install --quiet -e '.[test,bench]'
	$(BIN)/python benchmarks/targets.py

clean:
	rm -rf $(VENV) .pytest_cache
