# myocal: two commands on a fresh machine -- `make demo` and `make test`.
PYTHON ?= python3
VENV   ?= .venv
BIN     = $(VENV)/bin
OUT    ?= results/demo

.PHONY: demo test test-fast bench subjects clean

$(BIN)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --disable-pip-version-check -e '.[test]'
	touch $@

# Main job on the shipped subjects: moment-angle curves of the six tasks for the
# published and the theoretical (width 0.54) parameter sets, PEE off as in the
# 1998 paper's Fig. 3a, and hip x knee maps.
demo: $(BIN)/.installed
	$(BIN)/myocal moments --subjects subjects --out $(OUT) --pee off --force-length parabola
	@echo "open $(OUT)/report.md"

# The whole suite, slow tests included.
test: $(BIN)/.installed
	$(BIN)/python -m pytest

test-fast: $(BIN)/.installed
	$(BIN)/python -m pytest -m "not slow"

bench: $(BIN)/.installed
	$(BIN)/python bench/bench_equilibrium.py

# Rebuild subjects/ from data/anderson2007/ (the shipped files are its output).
subjects: $(BIN)/.installed
	$(BIN)/python scripts/build_anderson2007_subjects.py --out subjects

clean:
	rm -rf $(VENV) results build .pytest_cache
