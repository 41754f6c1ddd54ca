# myocal: two commands on a fresh machine -- `make demo` and `make test`.
PYTHON ?= python3
VENV   ?= .venv
BIN     = $(VENV)/bin
OUT    ?= results/demo

.PHONY: demo moments calibrations loop test test-fast bench subjects clean

$(BIN)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --disable-pip-version-check -e '.[test]'
	touch $@

# Main job on the shipped subjects: the width / SEE-slack identification of the
# 1998 paper (problems/width_slack.toml) as one Ipopt NLP, with its report.
demo: $(BIN)/.installed
	$(BIN)/myocal fit problems/width_slack.toml --out $(OUT)
	@echo "open $(OUT)/report.md"

# Moment-angle curves of the published and theoretical (width 0.54) sets, PEE off
# and parabolic force-length as in the 1998 paper's Fig. 3, with the subjects overlaid.
moments: $(BIN)/.installed
	$(BIN)/myocal moments --subjects subjects --out results/moments --pee off --force-length parabola

# The four hybrid calibrations in turn, tabulated (results/compare/comparison.md).
calibrations: $(BIN)/.installed
	$(BIN)/myocal compare --out results/compare

# The residual loop on the shipped subjects (results/width_slack_loop/report.md).
loop: $(BIN)/.installed
	$(BIN)/myocal loop problems/width_slack.toml

# The whole suite, slow tests included.
test: $(BIN)/.installed
	$(BIN)/python -m pytest

test-fast: $(BIN)/.installed
	$(BIN)/python -m pytest -m "not slow"

bench: $(BIN)/.installed
	$(BIN)/python bench/bench_equilibrium.py
	$(BIN)/python bench/bench_codegen.py
	$(BIN)/python bench/bench_fit.py

# Rebuild subjects/ from data/anderson2007/ (the shipped files are its output).
subjects: $(BIN)/.installed
	$(BIN)/python scripts/build_anderson2007_subjects.py --out subjects

clean:
	rm -rf $(VENV) results build .pytest_cache
