# AquaShield: `make test` and `make demo` set everything up from the project's own files.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.aquashield-installed

.PHONY: test demo lint bench fmu clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e ".[all]"
	touch $(STAMP)

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q --durations=25

demo: $(STAMP)
	$(BIN)/aquashield demo

lint: $(STAMP)
	$(BIN)/ruff check .

bench: $(STAMP)
	$(BIN)/aquashield bench sim

fmu: $(STAMP)
	$(BIN)/aquashield fmu build --out dist

clean:
	rm -rf $(VENV) dist .pytest_cache
