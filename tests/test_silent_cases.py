"""Nothing wrong passes silently (issue 29): each case a hostile-input review found accepted without a word
is now refused with a clear error or recorded as a warning.  The output-folder cases (a second writer, a
symlinked --out, a killed run's leftovers, a failed rerun, an unwritable --out) are in
test_output_safety.py, the stimulation detector's in test_stretch.py."""

import csv
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
from fitting import make_subjects, write_leg_file, write_problem
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from myocal.body.leg import load_leg
from myocal.cli import main
from myocal.errors import InputError
from myocal.isometric.resolution import resolve
from myocal.isometric.solve import result_warnings, solve
from myocal.isometric.problem import load_problem
from myocal.isometric.subjects import load_subject

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def subjects(tmp_path_factory):
    return make_subjects(tmp_path_factory.mktemp("silent") / "subjects", noise_sd=2.0, n_subjects=1, points=5)


def _problem(tmp_path, subjects, objective="", extra_parameters="", ipopt=""):
    path = write_problem(tmp_path / "p.toml", "published", subjects, extra=ipopt)
    text = path.read_text()
    if extra_parameters:
        text = text.replace("[parameters.strength_scale]", extra_parameters + "\n[parameters.strength_scale]")
    path.write_text(text + ("\n[objective]\n" + objective + "\n" if objective else ""))
    return path


def _refusal(path, capsys, *args) -> str:
    assert main(["fit", str(path), "--out", str(path.parent / "out"), "--quiet", "--figures", "none", *args]) == 2
    assert not (path.parent / "out").exists()
    return capsys.readouterr().err


# --- declared numbers checked for sense --------------------------------------------------------------------

def test_a_noise_sd_in_kilonewton_metres_is_refused_at_its_line(tmp_path, subjects, capsys):
    err = _refusal(_problem(tmp_path, subjects, "noise_sd_Nm = 0.002"), capsys)
    assert "unit slip" in err and "noise_sd_Nm" in err
    line = next(i for i, t in enumerate((tmp_path / "p.toml").read_text().splitlines(), 1) if "noise_sd_Nm" in t)
    assert f"p.toml:{line}:" in err


def test_a_noise_sd_above_the_signal_is_warned_on_the_terminal_and_in_fit_json(tmp_path, subjects, capsys):
    path = _problem(tmp_path, subjects, "noise_sd_Nm = 2000")
    assert main(["fit", str(path), "--out", str(tmp_path / "out"), "--quiet", "--figures", "none"]) == 0
    err = capsys.readouterr().err
    codes = {w["code"] for w in json.loads((tmp_path / "out" / "fit.json").read_text())["warnings"]}
    assert {"noise_above_signal", "declared_noise_inconsistent"} <= codes
    assert "larger than the peak moment" in err and "chi-square per degree of freedom" in err


def test_a_noise_sd_far_above_every_moment_is_refused(tmp_path, subjects, capsys):
    assert "every subject's largest moment" in _refusal(_problem(tmp_path, subjects, "noise_sd_Nm = 9000"), capsys)


def test_a_relative_prior_sd_of_thirty_is_refused(tmp_path, subjects, capsys):
    path = _problem(tmp_path, subjects)
    path.write_text(path.read_text().replace('relative_upper = 1.3\n', 'relative_upper = 1.3\nprior = "published"\n'
                                             'prior_relative_sd = 30\n', 1))
    err = _refusal(path, capsys)
    assert "carries no information" in err and "0.3 = 30 %" in err


@pytest.mark.parametrize("option", ["tol=1e10", "constr_viol_tol=5", "acceptable_tol=0.5"])
def test_a_tolerance_that_makes_the_fit_meaningless_is_refused(tmp_path, subjects, capsys, option):
    assert "this loose" in _refusal(_problem(tmp_path, subjects), capsys, "--ipopt", option)


def test_tol_1e10_in_the_problem_file_is_refused_at_its_line(tmp_path, subjects, capsys):
    path = _problem(tmp_path, subjects)
    path.write_text(path.read_text().replace("tol = 1e-12", "tol = 1e10"))
    err = _refusal(path, capsys)
    assert "this loose" in err and "p.toml:" in err


def test_a_best_start_at_the_acceptable_level_is_the_result_with_its_status(tmp_path, subjects, monkeypatch):
    """An acceptable-level start better than every fully converged one is kept (polished if it can be), never
    dropped for a worse converged one."""
    from myocal.isometric import solve as idf

    ident = resolve(load_problem(_problem(tmp_path, subjects, ipopt="[multistart]\nstarts = 3\n")))
    real = idf._run_starts

    def acceptable_best(*args, **kwargs):
        starts, best, ranked, limits = real(*args, **kwargs)
        worse = {**best[1], "start": 99, "cost": best[1]["cost"] * 2.2}
        best_entry = {**best[1], "status": idf.ACCEPTABLE}
        return starts, (True, best_entry, best[2]), [(worse, best[2])], limits

    monkeypatch.setattr(idf, "_run_starts", acceptable_best)
    monkeypatch.setattr(idf, "_polished", lambda ident, asm, x, p, options, entry: (x, entry))  # cannot tighten
    result = solve(ident, verbose=False)
    assert result.success and result.status == idf.ACCEPTABLE
    assert "acceptable_level" in {w["code"] for w in result_warnings(result)}
    monkeypatch.undo()
    polished = solve(ident, verbose=False)  # the real polish from a converged optimum converges at once
    assert polished.status == "Solve_Succeeded"


# --- a calibration used elsewhere is checked against its use -----------------------------------------------

@pytest.fixture(scope="module")
def calibration(tmp_path_factory, subjects):
    tmp = tmp_path_factory.mktemp("calibration")
    start = write_leg_file(tmp / "start.toml", load_leg(), widths=0.54, slack_factor=1.04)
    out = tmp / "fit"
    assert main(["fit", str(write_problem(tmp / "gauss.toml", start, subjects)),
                 "--out", str(out), "--quiet", "--figures", "none"]) == 0
    return out / "fit.json"


@pytest.mark.parametrize("change,key", [('force_length = "gaussian"', "force_length"),
                                        ("parallel_elastic = false", "parallel_elastic")])
def test_a_calibration_under_another_model_is_refused(tmp_path, subjects, calibration, capsys, change, key):
    path = write_problem(tmp_path / "applied.toml", str(calibration), subjects)
    replacement = {"force_length": 'force_length = "parabola"', "parallel_elastic": "parallel_elastic = true"}[key]
    path.write_text(path.read_text().replace(change, replacement))
    err = _refusal(path, capsys)
    assert f"was fitted with {key}" in err and "describe another muscle" in err


def test_design_refuses_a_fit_made_on_other_data(tmp_path, subjects, calibration, capsys):
    fit_problem = calibration.parent / "problem_resolved.toml"
    other = tmp_path / "other"
    shutil.copytree(subjects, other)
    for f in other.glob("*/isometric.csv"):
        rows = list(csv.reader(f.open()))
        rows[1:] = [r[:-1] + [repr(1.6 * float(r[-1]))] for r in rows[1:]]
        with f.open("w", newline="") as fh:
            csv.writer(fh, lineterminator="\n").writerows(rows)
    assert main(["design", str(fit_problem), "--fit", str(calibration), "--subjects", str(other), "--points", "3",
                 "--out", str(tmp_path / "d")]) == 2
    assert "fitted on other data" in capsys.readouterr().err
    assert main(["design", str(fit_problem), "--fit", str(calibration), "--subjects", str(subjects), "--points",
                 "3", "--out", str(tmp_path / "d")]) == 0


# --- flags travel ---------------------------------------------------------------------------------------------

def test_a_leg_written_from_an_extrapolating_fit_carries_its_warnings_to_moments(tmp_path, subjects, calibration,
                                                                                   capsys):
    assert any(w["code"] == "fiber_length_outside_range" for w in json.loads(calibration.read_text())["warnings"])
    leg = tmp_path / "leg.toml"
    assert main(["params", str(calibration), "--out", str(leg)]) == 0
    assert len(load_leg(leg).warnings) >= 1
    capsys.readouterr()
    assert main(["moments", "--params", str(leg), "--subjects", str(subjects), "--out", str(tmp_path / "m")]) == 0
    assert "come from a fit that extrapolates" in capsys.readouterr().err
    assert json.loads((tmp_path / "m" / "summary.json").read_text())["warnings"]


def test_passive_moments_of_the_wrong_sign_are_warned(tmp_path):
    source = ROOT / "subjects_passive" / "silder2007_young_adults"
    flipped = tmp_path / "flipped" / source.name
    shutil.copytree(source, flipped)
    rows = list(csv.reader((flipped / "passive.csv").open()))
    rows[1:] = [r[:4] + [repr(-float(r[4]))] + r[5:] for r in rows[1:]]
    with (flipped / "passive.csv").open("w", newline="") as fh:
        csv.writer(fh, lineterminator="\n").writerows(rows)
    assert not [w for w in load_subject(source).warnings if w["code"] == "passive_moment_sign"]
    warned = [w for w in load_subject(flipped).warnings if w["code"] == "passive_moment_sign"]
    assert len(warned) == 3 and "passive.csv" in warned[0]["file"]


def test_synth_refuses_a_sweep_of_one_point(tmp_path, capsys):
    assert main(["synth", "--out", str(tmp_path / "s"), "--points", "1"]) == 2
    assert "no sweep" in capsys.readouterr().err and not (tmp_path / "s").exists()


# --- declared values across their whole range: refused, or stated in the result ----------------------------

def _log_uniform(lo, hi):
    return st.floats(math.log10(lo), math.log10(hi)).map(lambda e: 10.0 ** e)


@settings(max_examples=24, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(kind=st.sampled_from(["noise_sd_Nm", "prior_relative_sd", "tol"]), value=_log_uniform(1e-6, 1e6))
def test_declared_values_are_refused_or_stated_in_the_result(tmp_path_factory, subjects, kind, value):
    """One declared number drawn over 1e-6..1e6 (the others sensible): refused at its line, or the fit's
    result states it, with a warning where it contradicts the data."""
    noise, prior_sd, tol = (value if kind == k else d for k, d in (("noise_sd_Nm", 2.0), ("prior_relative_sd", 0.3),
                                                                    ("tol", 1e-10)))
    tmp = tmp_path_factory.mktemp("drawn")
    path = _problem(tmp, subjects, f"noise_sd_Nm = {noise!r}")
    path.write_text(path.read_text().replace("relative_upper = 1.3\n", "relative_upper = 1.3\nprior = \"start\"\n"
                                             f"prior_relative_sd = {prior_sd!r}\n", 1)
                    .replace("tol = 1e-12", f"tol = {tol!r}"))
    try:
        ident = resolve(load_problem(path))
    except InputError as exc:
        assert str(path) in str(exc) and kind in str(exc) and exc.line is not None  # refused where declared
        return
    from myocal.reports.fit import fit_dict

    result = solve(ident, verbose=False)
    if not result.success:  # reported as such (failure.json), never as a result: nothing more to state
        assert result.status != "Solve_Succeeded"
        return
    doc = fit_dict(result)
    assert doc["noise"]["noise_sd_Nm"] == noise and "declared noise" in doc["noise"]["statement"]
    slack = [p for p in doc["parameters"] if p["label"].startswith("tendon_slack")]
    assert slack and all(p["prior"]["sd"] == pytest.approx(prior_sd * abs(p["prior"]["mean"])) for p in slack)
    assert doc["ipopt_options"]["tol"] == tol
    codes = {w["code"] for w in doc["warnings"]}
    peaks = [float(np.abs(s.data.select(t).moment_Nm).max()) for s in ident.subjects for t in s.data.task_set]
    assert ("noise_above_signal" in codes) == (noise > min(peaks))
    assert ("noise_below_resolution" in codes) == (noise < 1e-3 * max(peaks))
    info = result.information
    assert ("declared_noise_inconsistent" in codes) == (not 0.1 <= info.chi2 / info.dof <= 10)


# --- found by the fresh-clone hostile pass of this change --------------------------------------------------

def test_a_calibrations_model_options_travel_with_its_parameters(tmp_path, subjects, calibration, capsys):
    """A fit's widths belong to its force-length shape and PEE setting: codegen, moments and a leg TOML
    made from it use them, and another choice is refused."""
    fitted = json.loads(calibration.read_text())["model"]
    assert main(["codegen", "--params", str(calibration), "--no-build", "--out", str(tmp_path / "c"),
                 "--pee", "on" if not fitted["parallel_elastic"] else "off"]) == 2
    assert "describe another muscle" in capsys.readouterr().err
    assert main(["codegen", "--params", str(calibration), "--no-build", "--out", str(tmp_path / "c")]) == 0
    assert json.loads((tmp_path / "c" / "myocal_codegen.json").read_text())["parallel_elastic"] \
        == fitted["parallel_elastic"]
    leg = tmp_path / "leg.toml"
    assert main(["params", str(calibration), "--out", str(leg)]) == 0
    assert load_leg(leg).options.parallel_elastic == fitted["parallel_elastic"]
    path = write_problem(tmp_path / "p.toml", str(leg), subjects, pee=not fitted["parallel_elastic"])
    assert "describe another muscle" in _refusal(path, capsys)


def test_moments_of_a_fit_say_its_strength_scales_are_not_applied(tmp_path, subjects, calibration, capsys):
    assert main(["moments", "--params", str(calibration), "--subjects", str(subjects), "--out",
                 str(tmp_path / "m")]) == 0
    codes = {w["code"] for w in json.loads((tmp_path / "m" / "summary.json").read_text())["warnings"]}
    scales = [s["strength_scale"] for s in json.loads(calibration.read_text())["subjects"].values()]
    assert ("strength_not_applied" in codes) == any(abs(v - 1) > 0.01 for v in scales)


@pytest.mark.parametrize("table,fragment", [
    ("[parameters.strength_scale]\nsharing = \"per_subject\"\nlower = 1.0\nupper = 1.0\nstart = 1.0\n",
     "leaves nothing to fit"),
    ("[parameters.strength_scale]\nsharing = \"per_subject\"\nlower = 0.1\nupper = 5.0\nscale = 1e-9\n",
     "scale = 1e-09"),
])
def test_degenerate_parameter_declarations_are_refused(tmp_path, subjects, capsys, table, fragment):
    path = _problem(tmp_path, subjects)
    text = path.read_text()
    head, rest = text.split("[parameters.strength_scale]")
    path.write_text(head + table + rest.split("\n", 4)[-1])
    assert fragment in _refusal(path, capsys)


def test_an_absolute_prior_sd_wider_than_its_mean_is_refused(tmp_path, subjects, capsys):
    path = _problem(tmp_path, subjects)
    path.write_text(path.read_text().replace("upper = 3.0\n", "upper = 3.0\nprior = {mean = 0.5, sd = 30}\n", 1))
    assert "carries no information" in _refusal(path, capsys)


def test_a_subject_copied_under_another_id_is_warned(tmp_path, subjects, capsys):
    twins = tmp_path / "twins"
    shutil.copytree(subjects, twins)
    original = next(p for p in twins.iterdir() if p.is_dir())
    twin = twins / "twin"
    shutil.copytree(original, twin)
    meta = twin / "subject.toml"
    meta.write_text(meta.read_text().replace(f'id = "{original.name}"', 'id = "twin"'))
    ident = resolve(load_problem(write_problem(tmp_path / "p.toml", "published", twins)))
    assert [w["code"] for w in ident.warnings] == ["duplicate_subject_data"]


def test_ipopt_overrides_are_part_of_the_resolved_problem(tmp_path, subjects):
    out = tmp_path / "out"
    assert main(["fit", str(_problem(tmp_path, subjects)), "--out", str(out), "--quiet", "--figures", "none",
                 "--ipopt", "max_iter=777"]) == 0
    assert "max_iter = 777" in (out / "problem_resolved.toml").read_text()
    assert json.loads((out / "fit.json").read_text())["ipopt_options"]["max_iter"] == 777


def test_design_refuses_a_fit_weighted_otherwise(tmp_path, subjects, calibration, capsys):
    problem = calibration.parent / "problem_resolved.toml"
    other = tmp_path / "noise.toml"
    other.write_text(problem.read_text().replace('weighting = "task_peak"', "noise_sd_Nm = 2.0"))
    assert "noise_sd_Nm" in other.read_text()
    assert main(["design", str(other), "--fit", str(calibration), "--points", "2", "--out", str(tmp_path / "d")]) == 2
    assert "weighs the data as the fit did" in capsys.readouterr().err


def test_a_stretch_step_longer_than_a_fitted_time_constant_is_warned():
    from myocal.stretch.calibration import step_warnings

    assert step_warnings({"activation_time": 0.04, "deactivation_time": 0.08}, 0.005) == []
    warned = step_warnings({"activation_time": 0.0128, "deactivation_time": 0.08}, 0.1)
    assert [w["code"] for w in warned] == ["step_too_long", "step_too_long"] and "activation_time" in warned[0]["message"]


def test_an_osim_verification_that_compared_nothing_fails():
    from myocal.osim.verify import verdict

    task = {"points": 16, "compared": 0, "max_diff_pct_of_peak_in_domain": None, "expected_max_diff_pct_of_peak": None}
    none = verdict({"tasks": {"hip_flexion": task}, "points": 16, "opensim_equilibrium_failures": 16}, "m.osim")
    assert not none["passed"] and "no point was compared" in none["problems"][0]
    good = {**task, "compared": 12, "max_diff_pct_of_peak_in_domain": 1.2, "expected_max_diff_pct_of_peak": 2.0}
    some = verdict({"tasks": {"hip_flexion": good, "knee_flexion": task}, "points": 32,
                    "opensim_equilibrium_failures": 20}, "m.osim")
    assert some["passed"] and {w["code"] for w in some["warnings"]} == {"osim_task_not_compared",
                                                                         "osim_equilibrium_failures"}
    worse = verdict({"tasks": {"hip_flexion": {**good, "max_diff_pct_of_peak_in_domain": 9.0}}, "points": 16,
                     "opensim_equilibrium_failures": 4}, "m.osim")
    assert not worse["passed"] and "above the 2.00 %" in worse["problems"][0]


# --- found by the second hostile pass -----------------------------------------------------------------------

def test_a_leg_baked_from_a_fit_keeps_the_fits_bounds_and_says_what_it_does_not_hold(tmp_path, subjects,
                                                                                       calibration, capsys):
    """A width the fit left at its upper bound (3 + 2e-8) reads back inside the same bounds; a fit's
    per-subject strength scales are said not to be part of its parameter set."""
    leg = tmp_path / "leg.toml"
    assert main(["params", str(calibration), "--out", str(leg)]) == 0
    ident = resolve(load_problem(write_problem(tmp_path / "again.toml", str(leg), subjects)))
    assert all(f.lower <= f.start <= f.upper for f in ident.free)
    assert main(["codegen", "--params", str(calibration), "--no-build", "--out", str(tmp_path / "c")]) == 0
    scales = [s["strength_scale"] for s in json.loads(calibration.read_text())["subjects"].values()]
    if any(abs(v - 1) > 0.01 for v in scales):
        assert "strength_not_applied" in {w["code"] for w in
                                          json.loads((tmp_path / "c" / "myocal_codegen.json").read_text())["warnings"]}


def test_a_fit_with_per_subject_muscle_parameters_says_its_set_holds_the_shared_ones(tmp_path, subjects):
    from myocal.body.parameter_sets import leg_from_fit

    path = write_problem(tmp_path / "ps.toml", "published", subjects)
    path.write_text(path.read_text().replace("[parameters.fiber_width]\nmuscles = \"all\"",
                                             "[parameters.fiber_width]\nmuscles = \"all\"\nsharing = \"per_subject\""))
    out = tmp_path / "ps"
    assert main(["fit", str(path), "--out", str(out), "--quiet", "--figures", "none"]) == 0
    assert "per_subject_parameters_not_baked" in {w["code"] for w in leg_from_fit(out / "fit.json").warnings}


def test_moments_refuses_two_sets_of_one_name(tmp_path, calibration, capsys):
    copy = tmp_path / "other" / "fit.json"
    copy.parent.mkdir()
    shutil.copy(calibration, copy)
    assert main(["moments", "--params", str(calibration), str(copy), "--out", str(tmp_path / "m")]) == 2
    assert "one name" in capsys.readouterr().err


def test_design_refuses_a_fit_made_without_the_declared_priors(tmp_path, calibration, capsys):
    problem = (calibration.parent / "problem_resolved.toml").read_text()
    other = tmp_path / "priors.toml"
    other.write_text(problem.replace("[parameters.tendon_slack_length]\n",
                                     "[parameters.tendon_slack_length]\nprior = \"start\"\nprior_relative_sd = 0.3\n", 1))
    assert "prior = " in other.read_text()
    assert main(["design", str(other), "--fit", str(calibration), "--points", "2", "--out", str(tmp_path / "d")]) == 2
    assert "priors" in capsys.readouterr().err


def test_a_fit_json_with_an_untyped_pee_setting_is_refused(tmp_path, calibration, capsys):
    doc = json.loads(calibration.read_text())
    doc["model"]["parallel_elastic"] = "yes"
    bad = tmp_path / "fit.json"
    bad.write_text(json.dumps(doc))
    assert main(["params", str(bad)]) == 2
    assert "parallel_elastic must be true or false" in capsys.readouterr().err


def _trial_rows(transform):
    source = ROOT / "data" / "herzog_leonard2002" / "trial45_active_stretch_3mmps.csv"
    lines = source.read_text().splitlines()
    header = next(i for i, line in enumerate(lines) if line.startswith("time_s"))
    return "\n".join(lines[:header + 1] + [r for r in (transform(line) for line in lines[header + 1:]) if r]) + "\n"


def test_a_trial_cut_while_still_stimulated_is_refused(tmp_path):
    from myocal.stretch.trials import load_trial

    cut = tmp_path / "cut.csv"
    cut.write_text(_trial_rows(lambda line: line if float(line.split(",")[0]) < 4.6 else None))
    with pytest.raises(InputError, match="end of the contraction is not recorded"):
        load_trial(cut)


def test_a_trial_force_in_millinewtons_is_warned(tmp_path):
    from myocal.stretch.trials import load_trial

    def milli(line):
        t, dl, f = line.split(",")[:3]
        return f"{t},{dl},{float(f) * 1000!r}"

    trial = load_trial(_write(tmp_path / "mN.csv", _trial_rows(milli)))
    assert "force_unit" in {w["code"] for w in trial.warnings}


def _write(path, text):
    path.write_text(text)
    return path


def test_the_stated_precision_separates_rounding_from_a_different_result():
    from myocal.isometric.precision import fit_differences, loop_differences, moment_differences

    doc = {"success": True, "cost": 0.8165770489, "warnings": [{"code": "w", "muscle": "soleus"}],
           "parameters": [{"label": "fiber_width[soleus]", "value": 0.5, "standard_error": 0.02, "at_bound": None}]}
    rounding = {**doc, "cost": doc["cost"] * (1 + 3.7e-13),
                "parameters": [{**doc["parameters"][0], "value": 0.5 + 1e-5}]}
    assert fit_differences(doc, rounding) == []
    moved = {**doc, "parameters": [{**doc["parameters"][0], "value": 0.5 + 0.1 * 0.02}]}
    assert "fiber_width[soleus]" in fit_differences(doc, moved)[0]
    assert "at bound" in fit_differences(doc, {**doc, "parameters": [{**doc["parameters"][0], "at_bound": "upper"}]})[0]
    assert "cost" in fit_differences(doc, {**doc, "cost": doc["cost"] * 1.01})[0]
    assert moment_differences([10.0, 20.0], [10.0 + 1e-9, 20.0]) == []
    assert moment_differences([10.0], [10.01]) != []
    loop = {"effects_added": ["coactivation"], "rejected": [], "baseline": {"rms_Nm": 41.378}, "final": {"rms_Nm": 40.426}}
    assert loop_differences(loop, {**loop, "final": {"rms_Nm": 40.426 + 1e-6}}) == []
    assert loop_differences(loop, {**loop, "effects_added": []}) != []
