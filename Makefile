# quadlink: the README's two commands, and a few helpers.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP_TEST := $(VENV)/.installed-test
STAMP_PC   := $(VENV)/.installed-pc

.PHONY: test demo lint typecheck pytest bench clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

$(STAMP_TEST): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $@

$(STAMP_PC): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e '.[pc]'
	touch $@

lint: $(STAMP_TEST)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/hadolint Dockerfile

typecheck: $(STAMP_TEST)
	$(BIN)/mypy --strict .

pytest: $(STAMP_TEST)
	$(BIN)/pytest $(PYTEST_ARGS)

## make test: create .venv, install the test extras, run ruff, mypy --strict and pytest
test: lint typecheck pytest

## make demo: fly the thesis's table 1 against the simulator through a real relay,
## then a table that leaves the ground (table 1's 20-40 % is below the simulated hover power)
demo: $(STAMP_PC)
	$(BIN)/groundstation fly tables/thesis-table1.csv --sim
	@echo
	@echo "demo: table 1 stays below hover power; now a square pattern that takes off and lands:"
	$(BIN)/groundstation fly tables/square.csv --sim

bench: $(BIN)/python
	$(BIN)/python -m pip install --quiet -e '.[test,bench]'

clean:
	rm -rf $(VENV) build *.egg-info .mypy_cache .ruff_cache .pytest_cache .hypothesis
