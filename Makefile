# The two set-up commands of the README: `make demo` and `make test`.
# Both create or update .venv from the project's own files.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test lint bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/swarmd demo

test: $(STAMP)
	$(BIN)/ruff check swarmd tests
	$(BIN)/mypy
	$(BIN)/pytest -q

bench: $(STAMP)
	$(BIN)/swarmd bench ranging

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache
