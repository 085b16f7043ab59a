# Two commands on a fresh machine: `make run` (paper reproduction) and `make test`.
# Each creates .venv and installs the project into it when it is missing or pyproject changed.
PYTHON ?= python3.11
VENV   := .venv
BIN    := $(VENV)/bin

.PHONY: run test bench clean

$(BIN)/.installed: pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e ".[dev,train,marl]"
	touch $@

run: $(BIN)/.installed
	$(BIN)/uav-formation simulate --scenario all --out reports/paper

test: $(BIN)/.installed
	$(BIN)/python -m pytest -q -n 2 --dist loadfile

bench: $(BIN)/.installed
	$(BIN)/python benchmarks/bench_core.py

clean:
	rm -rf $(VENV) reports .pytest_cache
