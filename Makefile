# The two quick-start commands of the README: `make report` and `make test`.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
CASE := cases/avion-2024-02-22-flare

$(BIN)/smoother: pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test]'
	touch $@

.PHONY: report test slow bench
report: $(BIN)/smoother   ## set up, reconstruct the flare case with every method, write the report
	$(BIN)/smoother report $(CASE) --out reports/avion-2024-02-22-flare --rerun

test: $(BIN)/smoother     ## set up and run the default test suite (slow studies excluded)
	$(BIN)/python -m pytest -q

slow: $(BIN)/smoother     ## the slow studies, outside the default run
	$(BIN)/python -m pytest -q -m slow

bench: $(BIN)/smoother
	$(BIN)/python benchmarks/bench_smoother.py
