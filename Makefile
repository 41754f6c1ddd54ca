# myocal: two commands on a fresh machine -- `make demo` and `make test`.
PYTHON ?= python3
VENV   ?= .venv
BIN     = $(VENV)/bin
OUT    ?= results/demo

# The documentation site (docs/, examples/) into build/docs/, warnings as errors; the examples run
# as part of the build. The sources are copied to build/docs_src/ first so that the gallery's
# generated pages stay out of the repository.
docs: $(BIN)/.installed
	rm -rf build/docs_src build/docs build/docs_doctrees
	mkdir -p build && cp -r docs build/docs_src
	MPLBACKEND=Agg $(BIN)/sphinx-build -W --keep-going -q -b html -d build/docs_doctrees build/docs_src build/docs
	@echo "open build/docs/index.html"

.PHONY: docs browser demo moments calibrations loop stretch pee-leg anatomical-leg cohort test test-fast bench subjects clean

$(BIN)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --disable-pip-version-check -e '.[test,opensim,docs]'
	touch $@

# Main job on the shipped subjects: the width / SEE-slack identification of the
# 1998 paper (problems/width_slack.toml) as one Ipopt NLP, with its report.
demo: $(BIN)/.installed
	$(BIN)/myocal fit problems/width_slack.toml --out $(OUT)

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

# The stretch study (issue 6): Hill, DM and Hill + titin calibrated on the 3 mm/s trials of
# Herzog & Leonard (2002), predicting the 9 mm/s ones (results/stretch/report.md; ~2.5 min: seeded starts
# per model until two agree, study.json models.<model>.starts).
# Passive trials (49, 58) have no stimulation to model; trial 51 is left out because its
# length column reads +9 mm while its passive force says it is the short-length trial.
HL = data/herzog_leonard2002
stretch: $(BIN)/.installed
	$(BIN)/myocal stretch study --out results/stretch --quiet --reuse \
	  --calibration $(HL)/trial43_*.csv $(HL)/trial44_*.csv $(HL)/trial45_*.csv $(HL)/trial47_*.csv $(HL)/trial50_*.csv \
	  --prediction $(HL)/trial52_*.csv $(HL)/trial53_*.csv $(HL)/trial55_*.csv $(HL)/trial57_*.csv

# The PEE of the eight muscles calibrated on the passive moments of Silder et al. (2007)
# (problems/passive.toml), baked into the leg file that problems/width_slack_calibrated_pee.toml
# uses (shipped; this rebuilds it).
pee-leg: $(BIN)/.installed
	$(BIN)/myocal fit problems/passive.toml --out results/passive --quiet
	$(BIN)/myocal params results/passive/fit.json --out problems/legs/leg8_silder2007_pee.toml

# The leg parameter sets imported from the OpenSim model LaiUhlrich2022 (data/opensim/): its muscles
# with cubic anatomical paths, and the theoretical model's muscles on those paths (for
# problems/width_slack_anatomical.toml); shipped, this rebuilds them with their .import.json.
LAI = iliopsoas=iliacus_r,psoas_r glutei=glmax1_r,glmax2_r,glmax3_r hamstrings=semimem_r,semiten_r,bflh_r \
  rectus_femoris=recfem_r vasti=vasint_r,vaslat_r,vasmed_r gastrocnemius=gasmed_r,gaslat_r soleus=soleus_r \
  tibialis_anterior=tibant_r
anatomical-leg: $(BIN)/.installed
	$(BIN)/myocal osim import data/opensim/LaiUhlrich2022.osim --muscles $(LAI) --height-m 1.70 --path-order 3 \
	  --out problems/legs/leg8_laiuhlrich2022.toml
	$(BIN)/myocal osim import data/opensim/LaiUhlrich2022.osim --muscles $(LAI) --height-m 1.70 --path-order 3 \
	  --paths-only --base theoretical --out problems/legs/leg8_theoretical_laiuhlrich2022_paths.toml

# The documentation (its examples run), then the whole suite, slow tests included.
test: $(BIN)/.installed browser docs
	MYOCAL_DOCS_BUILT=1 $(BIN)/python -m pytest -m "not study"

# Debian's Chromium for the browser test of report.html (tests/test_report_html.py); where it cannot be
# installed (no root, no registry) that test skips and says why.
browser:
	@command -v chromium >/dev/null 2>&1 || { echo "installing Debian's chromium for the report browser test"; \
	  export DEBIAN_FRONTEND=noninteractive; \
	  { apt-get install -y -q chromium >/dev/null 2>&1 || { apt-get update -q >/dev/null 2>&1 && \
	    apt-get install -y -q chromium >/dev/null 2>&1; }; } || \
	  echo "chromium could not be installed: the browser test of report.html will skip"; }

test-fast: $(BIN)/.installed
	$(BIN)/python -m pytest -m "not slow and not study"

# Speed against baselines measured in the same run, each target printed with its measured value
# where it is measured and all of them in one table at the end (bench/targets.py; bench/README.md);
# about an hour, most of it the scipy baselines, the 1000-subject growth point and the stretch
# calibrations.
bench: $(BIN)/.installed
	rm -f build/bench/targets.jsonl
	MYOCAL_FUZZ_EXAMPLES=3000 $(BIN)/python -m pytest -q tests/test_fuzz.py
	$(BIN)/python -m pytest -q -m study
	$(BIN)/python bench/bench_equilibrium.py
	$(BIN)/python bench/bench_codegen.py
	$(BIN)/python bench/bench_fit.py
	$(BIN)/python bench/bench_coverage.py
	$(BIN)/python bench/bench_stretch.py
	$(BIN)/python bench/bench_cohort.py
	$(BIN)/python bench/bench_precision.py
	$(BIN)/python bench/targets.py

# A generated cohort of 200 subjects (problems/populations/strength_and_slack.toml) calibrated with problems/cohort.toml on a
# local Dask cluster: about 30 s on 2 cores.
cohort: $(BIN)/.installed
	$(BIN)/myocal synth --out results/synth_cohort --n-subjects 200 --seed 1 --population problems/populations/strength_and_slack.toml
	$(BIN)/myocal cohort problems/cohort.toml --out results/cohort
	@echo "open results/cohort/report.md; truth: results/synth_cohort/population_truth.csv"

# Rebuild subjects/ from data/anderson2007/ (the shipped files are its output).
subjects: $(BIN)/.installed
	$(BIN)/python scripts/build_anderson2007_subjects.py --out subjects

clean:
	rm -rf $(VENV) results build .pytest_cache .hypothesis
