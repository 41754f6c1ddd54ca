"""Cohort calibration (``myocal cohort``): population recovery, shrinkage, resume, a Dask scheduler.

The generated cohorts come from ``myocal synth`` with problems/populations/strength_and_slack.toml
(strength scale 0.85 +- 0.15, SEE slack lengths +- 4 %, log-normal), so every subject's truth is
known (``population_truth.csv``) and so is the population's.
"""

from __future__ import annotations

import csv
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from myocal.body.parameter_sets import parameter_set
from myocal.cli import main
from myocal.errors import InputError
from myocal.isometric.cohort import fit_subject, template
from myocal.isometric.hierarchical import data_only, update_prior
from myocal.isometric.population import load_population
from myocal.isometric.problem import load_problem
from myocal.isometric.subjects import load_subjects

ROOT = Path(__file__).resolve().parents[1]
POPULATION = ROOT / "problems" / "populations" / "strength_and_slack.toml"
MYOCAL = [sys.executable, "-m", "myocal.cli"]


def _problem(tmp: Path, noise_sd: float, rounds: int = 10, tolerance: float = 0.01, population=None) -> Path:
    text = (ROOT / "problems" / "cohort.toml").read_text()
    text = text.replace('folders = ["../results/synth_cohort"]', "folders = []")
    leg = ROOT / "problems" / "legs" / "leg8_synthetic_physiological.toml"
    text = text.replace('parameters = "legs/leg8_synthetic_physiological.toml"', f'parameters = "{leg}"')
    text = text.replace("noise_sd_Nm = 2.0", f"noise_sd_Nm = {noise_sd}")
    text = text.replace("rounds = 10", f"rounds = {rounds}").replace("tolerance = 0.01", f"tolerance = {tolerance}")
    if population is not None:
        text = text.replace("population_subjects = 20", f"population_subjects = {population}")
    path = tmp / "cohort.toml"
    path.write_text(text)
    return path


def _synth(folder: Path, n: int, seed: int, noise_sd: float, points: int) -> Path:
    assert main(["synth", "--out", str(folder), "--n-subjects", str(n), "--seed", str(seed), "--noise-sd",
                 str(noise_sd), "--points", str(points), "--population", str(POPULATION)]) == 0
    return folder


def _csv(path: Path) -> dict:
    return {r["subject"]: r for r in csv.DictReader(path.open())}


@pytest.fixture(scope="module")
def noisy_cohort(tmp_path_factory):
    """20 generated subjects with 10 N m noise and 4 points per sweep: the subjects' own data leave the
    small muscles' slack lengths loosely determined, where the population prior should help."""
    tmp = tmp_path_factory.mktemp("cohort20")
    subjects = _synth(tmp / "subjects", 20, 5, 10.0, 4)
    problem = _problem(tmp, 10.0, rounds=20)
    out = tmp / "out"
    assert main(["cohort", str(problem), "--subjects", str(subjects), "--out", str(out), "--workers", "2",
                 "--quiet"]) == 0
    return tmp, subjects, problem, out


@pytest.mark.slow
def test_population_means_recovered_within_their_intervals(noisy_cohort):
    _, _, _, out = noisy_cohort
    pop = json.loads((out / "population.json").read_text())
    truth = {p.label: p for p in load_population(POPULATION, lambda n: parameter_set(n or "published")[1])
             .parameters}
    assert pop["settled"], pop["history"][-1]
    inside, z = 0, []
    for p in pop["personal"]:
        t = truth[p["label"]]
        assert p["scale"] == "log"
        z.append((p["log_mean"] - t.log_mean) / p["log_mean_se"])
        inside += p["median_ci95_lower"] <= math.exp(t.log_mean) <= p["median_ci95_upper"]
        if p["subjects_data_dominate"] >= 15:
            # where the subjects' data determine their values the spread is found too: 20 subjects give
            # the log SD to about +- 1/sqrt(2 x 20) of itself
            assert 0.6 * t.log_sd < p["log_sd"] < 1.5 * t.log_sd, (p["label"], p["log_sd"], t.log_sd)
    # 95 % intervals of 9 parameters: all but (by chance) one contain the truth, none is far off
    assert inside >= len(pop["personal"]) - 1, z
    assert max(abs(v) for v in z) < 3.5, z


@pytest.mark.slow
def test_cohort_report_renders_in_chromium(noisy_cohort, in_browser):
    _, _, _, out = noisy_cohort
    seen = in_browser(out / "report.html", "cohort_report.png")
    assert {i["file"] for i in seen["images"]} == {"population.png"}
    page = (out / "report.html").read_text()
    assert "population prior settled" in page and "Population of the personal parameters" in page


@pytest.mark.slow
def test_population_prior_lowers_the_personal_error(noisy_cohort):
    tmp, subjects_dir, problem, out = noisy_cohort
    truth = _csv(subjects_dir / "population_truth.csv")
    personal = _csv(out / "cohort.csv")
    state = json.loads((out / "state.json").read_text())
    tmpl = template(load_problem(problem), state["population_stage"])
    independent = {s.id: fit_subject(tmpl, s, None, 0) for s in load_subjects([subjects_dir])}
    labels = [p["label"] for p in json.loads((out / "population.json").read_text())["personal"]]
    err_personal, err_independent = [], []
    for label in labels:
        for sid, row in personal.items():
            t = float(truth[sid][label])
            err_personal.append(abs(math.log(float(row[label]) / t)))
            err_independent.append(abs(math.log(independent[sid]["parameters"][label]["value"] / t)))
    assert all(r["status"] == "converged" for r in independent.values())
    # with these data each subject is identifiable alone (the report says so per subject), but loosely
    assert all(r["identifiable_from_data_alone"] for r in independent.values())
    assert np.mean(err_personal) < 0.8 * np.mean(err_independent), (np.mean(err_personal), np.mean(err_independent))
    # every personal interval comes from the posterior: narrower than the population spread
    pop = {p["label"]: p for p in json.loads((out / "population.json").read_text())["personal"]}
    row = personal["synth00"]
    for label in labels:
        lo, hi = float(row[f"{label}_ci95_lower"]), float(row[f"{label}_ci95_upper"])
        assert lo < float(row[label]) < hi
        assert math.log(hi / lo) < 2 * 1.96 * pop[label]["log_sd"] * 1.01


@pytest.fixture(scope="module")
def small_cohort(tmp_path_factory):
    """8 subjects and one uninterrupted run: the reference of the resume and scheduler tests."""
    tmp = tmp_path_factory.mktemp("cohort8")
    subjects = _synth(tmp / "subjects", 8, 11, 6.0, 4)
    # a tolerance it does not reach: all 7 rounds run (a kill can land in any), and the run says so (exit 3)
    problem = _problem(tmp, 6.0, rounds=6, tolerance=1e-9, population=6)
    out = tmp / "reference"
    assert main(["cohort", str(problem), "--subjects", str(subjects), "--out", str(out), "--workers", "2",
                 "--quiet"]) == 3
    assert not json.loads((out / "population.json").read_text())["settled"]
    return tmp, subjects, problem, out


def _rounds_done(out: Path) -> int:
    try:
        return len(json.loads((out / "state.json").read_text()).get("rounds", []))
    except (OSError, ValueError):
        return 0


@pytest.mark.slow
def test_killed_run_resumes_to_the_same_cohort(small_cohort):
    tmp, subjects, problem, reference = small_cohort
    out = tmp / "killed"
    cmd = MYOCAL + ["cohort", str(problem), "--subjects", str(subjects), "--out", str(out), "--workers", "2",
                    "--quiet"]
    # its own process group: the kill takes the Dask workers too, as a power cut would
    proc = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.time() + 300
    while _rounds_done(out) < 2 and proc.poll() is None and time.time() < deadline:
        time.sleep(0.02)
    assert proc.poll() is None, "the run finished before it could be killed: " + proc.stderr.read().decode()
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not (out / "cohort.csv").exists()
    assert 2 <= _rounds_done(out) < 7
    done = subprocess.run(cmd + ["--resume"], capture_output=True, text=True, timeout=600)
    assert done.returncode == 3 and "did not settle" in done.stderr, done.stderr
    assert (out / "cohort.csv").read_text() == (reference / "cohort.csv").read_text()
    a, b = (json.loads((d / "population.json").read_text()) for d in (out, reference))
    assert a["personal"] == b["personal"] and a["history"] == b["history"]


@pytest.mark.slow
def test_resume_refuses_other_data(small_cohort, tmp_path):
    tmp, subjects, problem, reference = small_cohort
    out = tmp_path / "copy"
    shutil.copytree(reference, out)
    other = tmp_path / "subjects"
    shutil.copytree(subjects, other)
    csv_path = other / "synth03" / "isometric.csv"
    lines = csv_path.read_text().splitlines()
    lines[1] = lines[1].rsplit(",", 1)[0] + ",123.456"
    csv_path.write_text("\n".join(lines) + "\n")
    with pytest.raises(InputError, match="subjects synth03 are new, gone or have other data files"):
        from myocal.isometric.cohort import run_cohort

        run_cohort(load_problem(problem), [other], out, workers=1, resume=True, quiet=True)


@pytest.mark.slow
def test_scheduler_gives_the_local_result(small_cohort, tmp_path):
    tmp, subjects, problem, reference = small_cohort
    scheduler_file = tmp_path / "scheduler.json"
    dask = str(Path(sys.executable).parent / "dask")  # the `dask` command of this environment
    procs = [subprocess.Popen([dask, "scheduler", "--host", "127.0.0.1", "--port", "0",
                                          "--no-dashboard", "--scheduler-file", str(scheduler_file)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)]
    try:
        deadline = time.time() + 60
        while not scheduler_file.is_file() and time.time() < deadline:
            time.sleep(0.1)
        address = json.loads(scheduler_file.read_text())["address"]
        assert address.startswith("tcp://127.0.0.1:")
        for _ in range(2):
            procs.append(subprocess.Popen([dask, "worker", address, "--nthreads", "1",
                                                      "--nworkers", "1", "--no-dashboard"],
                                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                          start_new_session=True, env={**os.environ, "OMP_NUM_THREADS": "1"}))
        out = tmp_path / "remote"
        run = subprocess.run(MYOCAL + ["cohort", str(problem), "--subjects", str(subjects), "--out", str(out),
                                       "--scheduler", address, "--quiet"], capture_output=True, text=True,
                             timeout=600)
        assert run.returncode == 3, run.stderr  # as the reference: not settled at this tolerance
        assert (out / "cohort.csv").read_text() == (reference / "cohort.csv").read_text()
    finally:
        for p in procs:
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            p.wait()


def _record(mode_u: float, var_u: float) -> dict:
    return {"status": "converged", "parameters": {"x": {"value": float(math.exp(mode_u))}},
            "posterior": {"labels": ["x"], "mean": [float(mode_u)], "covariance": [[float(var_u)]]}}


def test_population_update_is_the_random_effects_reml_estimate():
    """Posteriors under a prior are turned back into data-only estimates y_i (s^2 each); with equal s^2
    the REML spread has the closed form tau^2 = var(y, ddof=1) - s^2 and the mean is mean(y)."""
    rng = np.random.default_rng(3)
    y = rng.normal(-1.0, 0.15, 30)
    s2, mu_p, tau_p = 0.05 ** 2, -0.9, 0.2
    v = 1 / (1 / s2 + 1 / tau_p ** 2)
    m = v * (y / s2 + mu_p / tau_p ** 2)  # the posterior modes under the prior
    prior = {"x": {"log": True, "mean": mu_p, "sd": tau_p}}
    new, estimate = update_prior(prior, [_record(mi, v) for mi in m] + [{"status": "failed"}])
    tau2 = np.var(y, ddof=1) - s2
    assert new["x"]["mean"] == pytest.approx(y.mean(), rel=1e-9)
    assert new["x"]["sd"] ** 2 == pytest.approx(tau2, rel=1e-4)
    assert estimate["x"]["se_mean"] == pytest.approx(math.sqrt((tau2 + s2) / 30), rel=1e-4)
    assert estimate["x"]["subjects"] == 30
    # no spread beyond the noise: the SD stops at its floor instead of going to 0
    flat = v * (np.full(30, -1.0) / s2 + mu_p / tau_p ** 2)
    new, estimate = update_prior(prior, [_record(mi, v) for mi in flat])
    assert estimate["x"]["at_floor"] and new["x"]["sd"] == pytest.approx(1e-3)


def test_data_only_estimate_keeps_the_posterior_correlation():
    """Two parameters, a prior on the first only: the inversion returns the data-only estimate and its
    marginal variance exactly (a linear model)."""
    Fd = np.array([[400.0, -300.0], [-300.0, 500.0]])
    y = np.array([-1.2, 0.3])
    P = np.diag([1 / 0.1 ** 2, 0.0])
    mu_p = np.array([-1.0, 0.0])
    F = Fd + P
    m = np.linalg.solve(F, Fd @ y + P @ mu_p)
    record = {"posterior": {"labels": ["x", "own"], "mean": m.tolist(), "covariance": np.linalg.inv(F).tolist()}}
    got = data_only(record, {"x": {"log": True, "mean": -1.0, "sd": 0.1}})
    assert set(got) == {"x"}
    assert got["x"][0] == pytest.approx(y[0], rel=1e-10)
    assert got["x"][1] == pytest.approx(np.linalg.inv(Fd)[0, 0], rel=1e-10)


@pytest.mark.parametrize("text, message, line", [
    ("[population]\nname = \"x\"\n\n[parameters.tendon_slack_length]\nmuscles = \"all\"\nrelative_sd = 0.05\n"
     "sd = 0.01\n", "exactly one of sd and relative_sd", None),
    ("[parameters.strength_scale]\nmean = 0.8\nsdd = 0.1\n", "unknown key 'sdd'", 3),
    ("[parameters.fiber_width]\nmuscles = [\"soleus\"]\nmean = -1.0\nsd = 0.1\n", "must be positive", None),
    ("[parameters.strength_scale]\nmean = 50\nsd = 1\n", "outside the physical range", 2),
    ("[parameters.fiber_width]\nmuscles = [\"soleus\", \"soleus\"]\nmean = 1.0\nsd = 0.1\n", "listed twice", None),
])
def test_population_file_errors_name_the_line(tmp_path, text, message, line):
    bad = tmp_path / "pop.toml"
    bad.write_text(text)
    with pytest.raises(InputError, match=message) as err:
        load_population(bad, lambda n: parameter_set("published")[1])
    if line is not None:
        assert err.value.line == line


def test_synth_refuses_draws_outside_the_physical_range(tmp_path, capsys):
    pop = tmp_path / "pop.toml"
    pop.write_text("[parameters.pee_stiffness]\nmuscles = [\"soleus\"]\nmean = 1.0\nrelative_sd = 1.9\n")
    assert main(["synth", "--out", str(tmp_path / "s"), "--n-subjects", "50", "--points", "2",
                 "--population", str(pop)]) == 2
    assert "outside its physical range" in capsys.readouterr().err and not (tmp_path / "s").exists()


def test_synth_draws_from_the_declared_population(tmp_path):
    pop = tmp_path / "pop.toml"
    pop.write_text("[parameters.strength_scale]\nmean = 0.5\nsd = 0.0\n\n[parameters.fiber_width]\n"
                   "muscles = [\"soleus\"]\nmean = 1.2\nsd = 0.1\n")
    assert main(["synth", "--out", str(tmp_path / "s"), "--n-subjects", "200", "--points", "2",
                 "--population", str(pop), "--noise-sd", "0"]) == 0
    rows = list(csv.DictReader((tmp_path / "s" / "population_truth.csv").open()))
    assert len(rows) == 200 and {float(r["strength_scale"]) for r in rows} == {0.5}
    w = np.array([float(r["fiber_width[soleus]"]) for r in rows])
    assert w.min() > 0 and abs(w.mean() - 1.2) < 3 * 0.1 / math.sqrt(200) and abs(w.std() - 0.1) < 0.025
    subject = load_subjects([tmp_path / "s" / "synth007"])[0]
    assert subject.extra["truth"]["fiber_width[soleus]"] == pytest.approx(float(rows[7]["fiber_width[soleus]"]))


def test_cohort_needs_personal_parameters(tmp_path, capsys):
    _synth(tmp_path / "s", 2, 0, 2.0, 2)
    assert main(["cohort", str(ROOT / "problems" / "width_slack.toml"), "--subjects", str(tmp_path / "s"),
                 "--out", str(tmp_path / "o")]) == 2
    assert "sharing = \"personal\"" in capsys.readouterr().err


def test_cohort_table_is_checked(tmp_path):
    path = _problem(tmp_path, 2.0)
    path.write_text(path.read_text().replace("rounds = 10", "rounds = -1"))
    with pytest.raises(InputError, match="rounds must be an integer") as err:
        load_problem(path)
    assert err.value.line is not None


def test_personal_outside_a_cohort_is_per_subject(tmp_path):
    """In ``myocal fit`` a personal parameter is each subject's own, without a prior."""
    from myocal.isometric.identification import resolve

    _synth(tmp_path / "s", 2, 0, 2.0, 2)
    ident = resolve(load_problem(_problem(tmp_path, 2.0)), [tmp_path / "s"])
    strength = [f for f in ident.free if f.name == "strength_scale"]
    assert [f.subject for f in strength] == ["synth00", "synth01"] and not any(f.has_prior for f in strength)


def test_a_template_nlp_serves_every_subject_with_the_plain_result(tmp_path):
    """The workers' NLP built once (the subject's data as NLP parameters) gives each subject the result of
    its own NLP, and refuses a subject measured in other tasks."""
    from myocal.isometric.cohort import initial_prior, personal_free, population_spec
    from myocal.isometric.assembly import bind
    from myocal.isometric.nlp import compiled_from_template
    from myocal.isometric.resolution import Identification, resolve
    from myocal.isometric.solve import solve

    _synth(tmp_path / "s", 3, 2, 2.0, 3)
    spec = load_problem(_problem(tmp_path, 2.0))
    subjects = load_subjects([tmp_path / "s"])
    ident = resolve(population_spec(spec), [tmp_path / "s"])
    stage = {"subject_paths": [str(s.path) for s in subjects], "noise_variance": None,
             "parameters": [{"label": f.label, "value": f.start} for f in ident.free]}
    tmpl = template(spec, stage)
    prior = initial_prior(tmpl, 0.2)
    templates = {}
    for s in subjects:
        plain = solve(Identification(tmpl.spec, tmpl.leg, [s], personal_free(tmpl, s.id, prior)), verbose=False,
                      workers=1)
        shared = Identification(tmpl.spec, tmpl.leg, [s], personal_free(tmpl, s.id, prior))
        compiled_from_template(shared, templates)
        result = solve(shared, verbose=False, workers=1)
        # the same NLP built two ways: the same optimum within what Ipopt's tolerance resolves (a
        # thousandth of a standard error), not to the bit (MUMPS may order the two KKT systems apart)
        assert result.success and abs(result.iterations - plain.iterations) <= 2
        for a, b in zip(result.estimates, plain.estimates):
            assert a.value == pytest.approx(b.value, rel=1e-9, abs=1e-3 * (b.standard_error or 0.0))
            assert a.standard_error == pytest.approx(b.standard_error, rel=1e-6)
    assert len(templates) == 1  # one build for the three subjects
    other = load_subjects([_synth(tmp_path / "o", 1, 2, 2.0, 2)])[0]
    with pytest.raises(ValueError, match="other tasks"):
        bind(next(iter(templates.values())), Identification(tmpl.spec, tmpl.leg, [other],
                                                           personal_free(tmpl, other.id, prior)))


@pytest.mark.slow
def test_a_failing_subject_is_recorded_and_the_others_go_on(tmp_path):
    """A subject whose fit raises in the worker (here: no data at all) becomes a ``failed`` record with the
    reason; the subjects before and after it are fitted."""
    from dataclasses import replace as dc_replace

    from myocal.isometric.cohort import failed_job, fit_subjects, initial_prior, population_spec
    from myocal.runtime.cluster import DaskRunner
    from myocal.isometric.identification import resolve

    _synth(tmp_path / "s", 2, 4, 2.0, 2)
    spec = load_problem(_problem(tmp_path, 2.0))
    subjects = load_subjects([tmp_path / "s"])
    ident = resolve(population_spec(spec), [tmp_path / "s"])
    tmpl = template(spec, {"subject_paths": [str(s.path) for s in subjects], "noise_variance": None,
                           "parameters": [{"label": f.label, "value": f.start} for f in ident.free]})
    prior = initial_prior(tmpl, 0.2)
    broken = dc_replace(subjects[0], id="broken", data=None)
    records = []
    runner = DaskRunner(1)
    try:
        runner.map(fit_subjects, tmpl, [(subjects[0], prior, 0), (broken, prior, 0), (subjects[1], prior, 0)],
                   records.append, failed_job)
    finally:
        runner.close()
    by_id = {r["subject"]: r for r in records}
    assert set(by_id) == {"synth00", "synth01", "broken"}
    assert by_id["broken"]["status"] == "failed" and "AttributeError" in by_id["broken"]["reason"]
    assert by_id["synth00"]["status"] == by_id["synth01"]["status"] == "converged"


def test_population_stage_on_declared_ids_in_any_order_and_a_shared_strength_is_kept(tmp_path):
    """The stage's subjects named in another order than the cohort's; a shared strength scale is baked
    into every Fmax of the personal stage."""
    from myocal.isometric.cohort import run_population_stage

    _synth(tmp_path / "s", 3, 6, 2.0, 2)
    problem = _problem(tmp_path, 2.0)
    text = problem.read_text().replace("population_subjects = 20", 'population_subjects = ["synth02", "synth00"]')
    text = text.replace('[parameters.strength_scale]\nsharing = "personal"', '[parameters.strength_scale]\nsharing = "shared"')
    problem.write_text(text)
    spec = load_problem(problem)
    subjects = load_subjects([tmp_path / "s"])
    stage = run_population_stage(spec, subjects)
    assert stage["subjects"] == ["synth02", "synth00"]
    tmpl = template(spec, stage, subjects)
    strength = next(p["value"] for p in stage["parameters"] if p["label"] == "strength_scale")
    assert abs(strength - 1) > 1e-3
    published = parameter_set("published")[1]
    for m in tmpl.leg.muscles:
        fmax = published.muscles[published.index(m.name)].parameters.max_isometric_force
        assert m.parameters.max_isometric_force == pytest.approx(fmax * strength, rel=1e-12)
    assert [f.name for f in tmpl.personal] == ["tendon_slack_length"] * 8 and not tmpl.own


def test_cohort_refuses_task_peak_weights_without_a_noise(tmp_path):
    path = _problem(tmp_path, 2.0)
    path.write_text(path.read_text().replace("noise_sd_Nm = 2.0", 'weighting = "task_peak"'))
    from myocal.isometric.cohort import check_cohort_problem

    with pytest.raises(InputError, match="task_peak") as err:
        check_cohort_problem(load_problem(path))
    assert err.value.line is not None


@pytest.mark.parametrize("address, message", [("garbage", "missing port"), ("http://127.0.0.1:1", "unknown scheme"),
                                              ("", "is empty")])
def test_a_bad_scheduler_address_is_refused_before_any_work(tmp_path, capsys, address, message):
    _synth(tmp_path / "s", 2, 0, 2.0, 2)
    out = tmp_path / "o"
    assert main(["cohort", str(_problem(tmp_path, 2.0, population=2)), "--subjects", str(tmp_path / "s"), "--out",
                 str(out), "--scheduler", address]) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()  # nothing written, not even the folder


@pytest.mark.slow
def test_a_failed_rerun_keeps_the_earlier_results_and_a_damaged_state_is_refused(small_cohort, tmp_path, capsys):
    tmp, subjects, problem, reference = small_cohort
    out = tmp_path / "copy"
    shutil.copytree(reference, out)
    before = {p.name: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    failing = tmp_path / "failing.toml"
    failing.write_text(problem.read_text().replace("max_iter = 500", "max_iter = 2"))
    assert main(["cohort", str(failing), "--subjects", str(subjects), "--out", str(out), "--quiet"]) == 3
    assert "population stage did not converge" in capsys.readouterr().err
    assert {p.name: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before
    (out / "state.json").write_text('{"format": 1, "rounds": ')
    assert main(["cohort", str(problem), "--subjects", str(subjects), "--out", str(out), "--resume"]) == 2
    assert "state.json: unreadable" in capsys.readouterr().err
    (out / "subjects" / "mine.json").write_text("{}")  # not a subject record: someone else's file
    assert main(["cohort", str(problem), "--subjects", str(subjects), "--out", str(out)]) == 2
    assert "not myocal results (subjects/)" in capsys.readouterr().err


@pytest.mark.slow
def test_temporary_files_a_kill_leaves_do_not_make_the_folder_foreign(small_cohort, tmp_path):
    from myocal.fileio import is_myocal_folder

    _, _, _, reference = small_cohort
    out = tmp_path / "copy"
    shutil.copytree(reference, out)
    (out / ".state.json.k2j3h4.json").write_text('{"form')
    (out / "subjects" / ".synth01.json.a8b9.json").write_text("")
    assert is_myocal_folder(out)
    (out / ".notes.txt").write_text("mine")
    assert not is_myocal_folder(out)
