"""Bad input gets ``myocal: error:`` and exit 2, never a traceback and never silently accepted numbers
(issue 11, defects 5 and 6).  Each case failed before: a traceback, or exit 0 with numbers."""

import json
import shutil
from importlib import resources
from pathlib import Path

import pytest
from fitting import make_subjects, write_problem

from myocal.cli import main

ROOT = Path(__file__).resolve().parents[1]
TRIAL = ROOT / "data" / "herzog_leonard2002" / "trial43_isometric_short_3mmps.csv"
HILL = {"max_isometric_force": 22.0, "optimal_fiber_length": 0.038, "fiber_width": 0.6, "tendon_slack_length": 0.06}


@pytest.fixture(scope="module")
def subjects(tmp_path_factory):
    return make_subjects(tmp_path_factory.mktemp("hostile") / "subjects", noise_sd=0.5, n_subjects=1, points=5)


def fails_clearly(capsys, argv, fragment, code=2):
    assert main(argv) == code
    err = capsys.readouterr().err
    assert "Traceback" not in err and fragment in err, err
    return err


@pytest.mark.parametrize("extra, fragment", [
    ("[ipopt]\nmax_iter = \"abc\"\n", "max_iter = 'abc': wrong type"),
    ("[ipopt]\nno_such_option = 1\n", "No such IPOPT option: no_such_option"),
    ("[ipopt]\ntol = -1\n", "tol = -1"),
])
def test_bad_ipopt_options_in_a_problem_file(tmp_path, subjects, capsys, extra, fragment):
    problem = write_problem(tmp_path / "p.toml", "published", subjects)
    text = problem.read_text().replace("[ipopt]\ntol = 1e-12\n", "")
    problem.write_text(text + extra)
    err = fails_clearly(capsys, ["fit", str(problem), "--out", str(tmp_path / "out"), "--quiet"], fragment)
    assert f"{problem}:" in err  # file and line
    assert not (tmp_path / "out").exists()


def test_bad_ipopt_option_on_the_command_line(tmp_path, subjects, capsys):
    problem = write_problem(tmp_path / "p.toml", "published", subjects)
    fails_clearly(capsys, ["fit", str(problem), "--out", str(tmp_path / "out"), "--ipopt", "max_iter=abc"],
                  "--ipopt: max_iter = 'abc'")


@pytest.mark.parametrize("change, fragment", [
    (('lower = 0.2\nupper = 3.0', 'lower = -1\nupper = 3.0'), "must stay positive"),
    (("[parameters.fiber_width]", "[parameters.unused_table]"), "unknown parameter"),
    (('lower = 0.2\nupper = 3.0', 'lower = 0.2\nupper = ' + '9' * 400), "must be a finite number"),
])
def test_problem_bounds_that_would_be_silently_replaced(tmp_path, subjects, capsys, change, fragment):
    problem = write_problem(tmp_path / "p.toml", "published", subjects)
    problem.write_text(problem.read_text().replace(*change))
    fails_clearly(capsys, ["fit", str(problem), "--out", str(tmp_path / "out"), "--quiet"], fragment)


def test_zero_free_parameters_and_fewer_points_than_parameters(tmp_path, subjects, capsys):
    problem = tmp_path / "none.toml"
    problem.write_text(f'[model]\nparameters = "published"\n[subjects]\nfolders = ["{subjects}"]\n')
    fails_clearly(capsys, ["fit", str(problem), "--out", str(tmp_path / "out")], "no free parameters")
    one = tmp_path / "one" / "s1"
    one.mkdir(parents=True)
    shutil.copy(next(subjects.iterdir()) / "subject.toml", one / "subject.toml")
    (one / "subject.toml").write_text((one / "subject.toml").read_text().replace('id = "synth0"', 'id = "s1"'))
    (one / "isometric.csv").write_text("task,hip_flexion_deg,knee_flexion_deg,ankle_dorsiflexion_deg,moment_Nm\n"
                                       "hip_flexion,10,0,0,80\n")
    problem = write_problem(tmp_path / "p.toml", "published", tmp_path / "one")
    fails_clearly(capsys, ["fit", str(problem), "--out", str(tmp_path / "out"), "--quiet"], "only 1 data points")


def leg_file(tmp_path, old, new):
    text = resources.files("myocal.body").joinpath("data/leg8_gait2dc.toml").read_text()
    assert old in text
    path = tmp_path / "leg.toml"
    path.write_text(text.replace(old, new, 1))
    return path


@pytest.mark.parametrize("old, new, fragment", [
    ("reference_height_m", "reference_height_cm", "needs reference_height_m"),
    ("max_isometric_force = 1500", "max_isometric_force = \"1500\"", "must be a finite number"),
    ("max_isometric_force = 1500", "max_isometric_force = -1500", "must be positive"),
    ("[common]  # gait2dc_par.xls, common to all muscles", "[common]\noptimal_pennation_angle = -0.3",
     "outside its physical range 0..1.2"),
])
def test_bad_leg_files(tmp_path, capsys, old, new, fragment):
    fails_clearly(capsys, ["params", str(leg_file(tmp_path, old, new))], fragment)


@pytest.mark.parametrize("width, fragment", [(None, "must be a finite number (1 (Lceopt)), found None"),
                                             (-0.5, "found -0.5"), ("x", "found 'x'")])
def test_fit_json_values_are_checked_before_they_are_baked_into_c(tmp_path, capsys, width, fragment):
    fit = tmp_path / "fit.json"
    fit.write_text(json.dumps({"success": True, "model": {"parameter_set": "published"},
                               "muscles": {"soleus": {"width": width}}}))
    fails_clearly(capsys, ["codegen", "--params", str(fit), "--out", str(tmp_path / "c"), "--no-build"], fragment)
    assert not (tmp_path / "c").exists()


@pytest.mark.parametrize("doc, fragment", [
    ({"model": "hill", "short_length_m": 0.0975, "parameters": {**HILL, "activation_time": 0}}, "must be positive"),
    ({"model": "hill", "short_length_m": None, "parameters": HILL}, "short_length_m must be a number"),
    ({"model": "hill", "short_length_m": 0.0975, "step_s": 0, "parameters": HILL}, "step_s must be a number"),
    ({"model": "hill", "short_length_m": 0.0975, "parameters": {**HILL, "fiber_width": -1}}, "must be positive"),
    ({"model": "hill", "effect": ["titin"], "short_length_m": 0.1, "parameters": HILL}, "element must be a name"),
    ({"model": "hill", "short_length_m": 0.0975, "parameters": {**HILL, "fibre_width": 1}}, "no parameter(s) fibre"),
    ({"model": "hill", "short_length_m": 0.0975, "parameters": HILL, "step": 0.01}, "unknown key(s) step"),
])
def test_bad_params_json(tmp_path, capsys, doc, fragment):
    params = tmp_path / "params.json"
    params.write_text(json.dumps(doc))
    fails_clearly(capsys, ["stretch", "predict", "--params", str(params), "--trial", str(TRIAL), "--out",
                           str(tmp_path / "pred.csv")], fragment)
    assert not (tmp_path / "pred.csv").exists()


@pytest.mark.parametrize("argv, fragment", [
    (["synth", "--effect", "coactivation=abc"], "expected NAME=MAGNITUDE with a number"),
    (["synth", "--n-subjects", "0"], "--n-subjects"),
    (["synth", "--points", "0"], "--points"),
    (["synth", "--noise-sd", "-2"], "--noise-sd"),
    (["moments", "--posture", "500,0,0"], "outside the physiological range"),
    (["stretch", "fit", "--model", "hill", "--trials", str(TRIAL), "--step", "0"], "--step"),
])
def test_bad_command_line_values(tmp_path, capsys, argv, fragment):
    argv = argv + ["--out", str(tmp_path / "out")]
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse's own errors: exit 2 and a usage line
        code = exc.code
    err = capsys.readouterr().err
    assert code == 2 and fragment in err and "Traceback" not in err, err
    assert not (tmp_path / "out").exists()


def test_a_failed_c_build_shows_the_compiler_s_message(tmp_path, capsys, monkeypatch):
    from myocal.export import codegen

    if shutil.which("make") is None:
        pytest.skip("make is not installed: the build cannot start")
    monkeypatch.setattr(codegen, "compiler", lambda: "false")  # a "compiler" that always fails
    err = fails_clearly(capsys, ["codegen", "--out", str(tmp_path / "c")], "the C build failed", code=1)
    assert "make exited" in err
    assert not (tmp_path / "c").exists()


HL = ROOT / "data" / "herzog_leonard2002"


def edited_trial(tmp_path, edit, name="trial.csv", source=HL / "trial45_active_stretch_3mmps.csv"):
    lines = source.read_text().splitlines()
    for i, line in enumerate(lines):
        lines[i] = edit(i + 1, line)
    path = tmp_path / name
    path.write_text("\n".join(lines) + "\n")
    return path


def add_to(column, amount, at_line):
    def edit(number, line):
        if number != at_line:
            return line
        cells = line.split(",")
        cells[column] = f"{float(cells[column]) + amount:.6f}"
        return ",".join(cells)
    return edit


@pytest.mark.parametrize("line, stimulation", [(702, []), (6, ["--stimulation", "1", "10"])])
def test_a_length_glitch_is_an_error_naming_its_line_not_a_cut_trial(tmp_path, capsys, line, stimulation):
    trial = edited_trial(tmp_path, add_to(1, 3.0, line))
    params = tmp_path / "params.json"
    params.write_text(json.dumps({"model": "hill", "short_length_m": 0.0975, "parameters": HILL}))
    err = fails_clearly(capsys, ["stretch", "predict", "--params", str(params), "--trial", str(trial), "--out",
                                 str(tmp_path / "pred.csv"), *stimulation], f"at line {line} and back at line {line + 1}")
    assert f"{trial}:{line}:2:" in err
    assert not (tmp_path / "pred.csv").exists()


def test_a_recording_that_restarts_is_reported_with_the_part_used(tmp_path, capsys):
    from myocal.stretch import load_trial

    trial = load_trial(HL / "trial50_active_stretch_3mmps.csv")
    assert trial.time_s.size == 1500
    (w,) = trial.warnings
    assert w["code"] == "recording_restarts" and "line 1502" in w["message"] and "lines 2-1501" in w["message"]
    params = tmp_path / "params.json"
    params.write_text(json.dumps({"model": "hill", "short_length_m": 0.0975, "parameters": HILL}))
    assert main(["stretch", "predict", "--params", str(params), "--trial", str(HL / "trial50_active_stretch_3mmps.csv"),
                 "--out", str(tmp_path / "pred.csv")]) == 0
    assert "myocal: warning:" in capsys.readouterr().err
    # a restart after less than a second of recording is refused
    lines = (HL / "trial45_active_stretch_3mmps.csv").read_text().splitlines()[:151]
    lines = lines[:51] + [add_to(1, 5.0, n)(n, line) for n, line in enumerate(lines[51:], start=52)]
    short = tmp_path / "short.csv"
    short.write_text("\n".join(lines) + "\n")
    with pytest.raises(Exception, match="restarts at line 52 .* after only 0.49 s"):
        load_trial(short, 0.1, 0.4)


def scale_column(column, factor):
    def edit(number, line):
        if number == 1:
            return line
        cells = line.split(",")
        cells[column] = f"{float(cells[column]) * factor:.9g}"
        return ",".join(cells)
    return edit


def test_time_in_milliseconds_length_in_metres_and_stimulation_outside(tmp_path, capsys):
    from myocal.stretch import load_trial

    with pytest.raises(Exception, match="milliseconds"):
        load_trial(edited_trial(tmp_path, scale_column(0, 1000.0), "ms.csv"), 1, 10)
    metres = load_trial(edited_trial(tmp_path, scale_column(1, 1e-3), "m.csv"), 1, 10)
    assert [w["code"] for w in metres.warnings] == ["length_unit"]
    with pytest.raises(Exception, match="not inside the recording"):
        load_trial(HL / "trial45_active_stretch_3mmps.csv", 1.0, 40.0)
    assert load_trial(HL / "trial45_active_stretch_3mmps.csv").warnings == []


def edited_subject(tmp_path, edit):
    sid = "anderson2007_male_18_25"
    shutil.copytree(ROOT / "subjects" / sid, tmp_path / "subjects" / sid)
    csv_path = tmp_path / "subjects" / sid / "isometric.csv"
    lines = csv_path.read_text().splitlines()
    csv_path.write_text("\n".join([lines[0]] + [edit(i + 2, line) for i, line in enumerate(lines[1:])]) + "\n")
    return tmp_path / "subjects" / sid


def scale_moment(factor, only=None):
    def edit(number, line):
        cells = line.split(",")
        if only is None or cells[0] == only:
            cells[4] = f"{float(cells[4]) * factor:.9g}"
        return ",".join(cells)
    return edit


def test_implausible_isometric_data_are_refused_or_warned_about(tmp_path):
    from myocal.errors import InputError
    from myocal.isometric.subjects import load_subject

    with pytest.raises(InputError, match="kN m"):
        load_subject(edited_subject(tmp_path / "a", scale_moment(1e-3)))
    with pytest.raises(InputError, match="a unit or a typo") as info:
        load_subject(edited_subject(tmp_path / "b", lambda n, line: line if n != 7 else
                                    ",".join(line.split(",")[:4] + ["1e12"] + line.split(",")[5:])))
    assert info.value.line == 7
    radians = edited_subject(tmp_path / "c", lambda n, line: ",".join(
        [line.split(",")[0]] + [f"{float(v) * 3.14159 / 180:.6g}" for v in line.split(",")[1:4]] + line.split(",")[4:]))
    with pytest.raises(InputError, match="look like radians"):
        load_subject(radians)
    flipped = load_subject(edited_subject(tmp_path / "d", scale_moment(-1.0, "knee_flexion")))
    (w,) = flipped.warnings
    assert w["code"] == "moment_sign" and "knee_flexion" in w["message"]
    assert load_subject(ROOT / "subjects" / "anderson2007_male_18_25").warnings == []


def test_warnings_reach_fit_json(tmp_path, capsys):
    folder = edited_subject(tmp_path, scale_moment(-1.0, "ankle_dorsiflexion"))
    problem = write_problem(tmp_path / "p.toml", "published", folder.parent)
    assert main(["fit", str(problem), "--out", str(tmp_path / "out"), "--quiet"]) == 0
    assert "moment_Nm of ankle_dorsiflexion is negative" in capsys.readouterr().err
    warnings = json.loads((tmp_path / "out" / "fit.json").read_text())["warnings"]
    (w,) = [x for x in warnings if x["code"] == "moment_sign"]
    assert w["file"].endswith("isometric.csv")
    # any other warning is the fitted model's own (fibre lengths), never a data file's
    assert all(x["code"] == "fiber_length_outside_range" for x in warnings if x is not w)
    assert main(["fit", str(problem), "--out", str(tmp_path / "failed"), "--quiet", "--ipopt", "max_iter=1"]) == 3
    assert json.loads((tmp_path / "failed" / "failure.json").read_text())["warnings"] == [w]


# ---- a second hostile pass (every case reproduced one that ended in a traceback, a silent acceptance
# ---- or a destroyed file)

def test_ipopt_options_that_write_files_are_refused_and_nothing_is_truncated(tmp_path, subjects, capsys):
    problem = write_problem(tmp_path / "p.toml", "published", subjects)
    before = problem.read_bytes()
    fails_clearly(capsys, ["fit", str(problem), "--out", str(tmp_path / "o"), "--ipopt", f"output_file={problem}"],
                  "output_file: not supported")
    assert problem.read_bytes() == before
    for option, fragment in (("max_iter=30.9", "expected a whole number"), ("tol=nan", "expected a finite number"),
                             ("linear_solver=ma57", "Ipopt cannot use it")):
        fails_clearly(capsys, ["fit", str(problem), "--out", str(tmp_path / "o"), "--ipopt", option], fragment)


def test_folders_holding_anything_myocal_did_not_write_are_never_replaced(tmp_path, subjects, capsys):
    problem = write_problem(tmp_path / "p.toml", "published", subjects)
    out = tmp_path / "out"
    assert main(["fit", str(problem), "--out", str(out), "--quiet"]) == 0
    (out / "mynotes.txt").write_text("mine")
    fails_clearly(capsys, ["fit", str(problem), "--out", str(out), "--quiet"], "mynotes.txt")
    assert (out / "mynotes.txt").read_text() == "mine" and (out / "fit.json").exists()
    fake = tmp_path / "fake"
    fake.mkdir()
    (fake / "fit.json").write_text("{}")
    (fake / "thesis.docx").write_text("years")
    fails_clearly(capsys, ["fit", str(problem), "--out", str(fake), "--quiet"], "thesis.docx")
    # results of another kind are not replaced either, nor is an input folder written into
    (out / "mynotes.txt").unlink()
    fails_clearly(capsys, ["moments", "--out", str(out)], "another kind (fit)")
    fails_clearly(capsys, ["fit", str(problem), "--out", str(subjects / "results"), "--quiet"],
                  "lies inside the input folder")
    fails_clearly(capsys, ["compare", str(problem), "--out", str(subjects)], "contains the input")
    assert sorted(p.name for p in subjects.iterdir()) == ["synth0"]


def test_synth_keeps_a_measured_subject_among_synthetic_ones(tmp_path, capsys):
    mixed = tmp_path / "mixed"
    assert main(["synth", "--out", str(mixed), "--n-subjects", "1", "--points", "3"]) == 0
    shutil.copytree(ROOT / "subjects" / "anderson2007_male_18_25", mixed / "anderson2007_male_18_25")
    fails_clearly(capsys, ["synth", "--out", str(mixed), "--n-subjects", "1", "--points", "3"], "not myocal results")
    assert (mixed / "anderson2007_male_18_25" / "isometric.csv").exists()


@pytest.mark.parametrize("argv, fragment", [
    (["synth", "--seed", "-1"], "--seed"),
    (["synth", "--effect", "coactivation=nan"], "magnitude must be a number from 0 to 100"),
    (["synth", "--effect", "coactivation=1000"], "magnitude must be a number from 0 to 100"),
    (["synth", "--effect", "coactivation=5"], "outside its range"),
    (["synth", "--effect", "coactivation", "--effect", "coactivation"], "given twice"),
    (["synth", "--noise-sd", "1e6"], "--noise-sd"),
    (["stretch", "fit", "--model", "hill", "--trials", str(TRIAL), "--max-iter", "-1"], "--max-iter"),
    (["stretch", "fit", "--model", "hill", "--trials", str(TRIAL), "--step", "1e-9"], "--step"),
    (["stretch", "fit", "--model", "hill", "--trials", str(TRIAL), str(TRIAL)], "given twice"),
    (["codegen", "--muscles", "soleus", "soleus", "--no-build"], "named twice"),
    (["loop", str(ROOT / "problems" / "width_slack.toml"), "--candidates", "nonsense"], "unknown effect(s) nonsense"),
])
def test_more_bad_command_line_values(tmp_path, capsys, argv, fragment):
    test_bad_command_line_values(tmp_path, capsys, argv, fragment)


def test_stretch_predict_out_under_a_file_and_unwritable_places(tmp_path, capsys):
    params = tmp_path / "params.json"
    params.write_text(json.dumps({"model": "hill", "short_length_m": 0.0975, "parameters": HILL}))
    (tmp_path / "afile.txt").write_text("x")
    fails_clearly(capsys, ["stretch", "predict", "--params", str(params), "--trial", str(TRIAL), "--out",
                           str(tmp_path / "afile.txt" / "x.csv")], "is a file, not a folder")
    fails_clearly(capsys, ["moments", "--out", "/proc/myocal-test"], "cannot be written: no folder can be made in /proc")


@pytest.mark.parametrize("doc, fragment", [
    ({"model": "hill", "short_length_m": 0.0975, "parameters": {**HILL, "max_isometric_force": 1e30}},
     "outside its physical range"),
    ({"model": "hill", "short_length_m": 0.0975, "parameters": {**HILL, "eccentric_force_max": 0.5}},
     "outside its physical range"),
    ({"model": "hill", "short_length_m": 0.0975, "step_s": 1e-7, "parameters": HILL}, "step_s must be a number"),
    ({"model": "hill", "short_length_m": 0.0975, "parameters": HILL, "fit": {"success": False}}, "did not converge"),
])
def test_params_json_values_outside_physics(tmp_path, capsys, doc, fragment):
    test_bad_params_json(tmp_path, capsys, doc, fragment)


@pytest.mark.parametrize("old, new, fragment", [
    ("max_isometric_force = 1500", "max_isometric_force = 1.5e30", "outside its physical range"),
    ("moment_arm_hip = 0.05", "moment_arm_hip = 5.0", "beyond 0.3 m"),
    # integers with more digits than a float holds (found by the fuzz test): refused, not a TypeError
    ("max_isometric_force = 1500", "max_isometric_force = " + "9" * 40, "outside its physical range"),
    ("max_isometric_force = 1500", "max_isometric_force = " + "9" * 400, "must be a finite number"),
    ("moment_arm_hip = 0.05", "moment_arm_hip = " + "9" * 400, "must be a finite number"),
])
def test_leg_files_outside_physics(tmp_path, capsys, old, new, fragment):
    fails_clearly(capsys, ["params", str(leg_file(tmp_path, old, new))], fragment)


def test_a_leg_without_an_agonist_for_a_task(tmp_path, capsys):
    text = resources.files("myocal.body").joinpath("data/leg8_gait2dc.toml").read_text()
    start = text.index("[muscles.tibialis_anterior]")
    (tmp_path / "leg.toml").write_text(text[:start])
    fails_clearly(capsys, ["params", str(tmp_path / "leg.toml")], "no muscle of the leg acts in ankle_dorsiflexion")


@pytest.mark.parametrize("edit, fragment", [
    (add_to(2, 1e6, 702), "a spike"),
    (lambda n, line: line if not 600 <= n <= 640 else None, "samples are missing"),
    (scale_column(1, 1e6), "micrometres"),
])
def test_trial_spikes_gaps_and_micrometres(tmp_path, edit, fragment):
    from myocal.stretch import load_trial

    lines = [edit(i + 1, line) for i, line in enumerate(TRIAL.read_text().splitlines())]
    path = tmp_path / "t.csv"
    path.write_text("\n".join(line for line in lines if line is not None) + "\n")
    with pytest.raises(Exception, match=fragment):
        load_trial(path, 1, 10)


def test_a_task_whose_moments_are_all_zero_is_named(tmp_path):
    from myocal.errors import InputError
    from myocal.isometric.subjects import load_subject

    with pytest.raises(InputError, match="every moment_Nm of ankle_dorsiflexion is"):
        load_subject(edited_subject(tmp_path, scale_moment(0.0, "ankle_dorsiflexion")))


def test_a_fit_that_carries_force_at_impossible_fibre_lengths_says_so(tmp_path, capsys):
    # the shipped width_slack fit with its range declared "none" (the fit of earlier versions): SEE slack
    # lengths above the muscle-tendon length put loaded fibres at negative lengths (tibialis anterior at
    # all 48 of its points); the fit.json says so by muscle.  The default range keeps every one inside.
    problem = tmp_path / "extrapolating.toml"
    problem.write_text((ROOT / "problems" / "width_slack.toml").read_text().replace(
        'folders = ["../subjects"]', f'folders = ["{ROOT / "subjects"}"]') + '\n[constraints]\n'
        'active_fiber_length = "none"\npassive_fiber_length = "none"\nmax_passive_force = "none"\n')
    assert main(["fit", str(problem), "--out", str(tmp_path / "out"), "--quiet"]) == 0
    err = capsys.readouterr().err
    doc = json.loads((tmp_path / "out" / "fit.json").read_text())
    flagged = {w["muscle"]: w for w in doc["warnings"] if w["code"] == "fiber_length_outside_range"}
    assert {"tibialis_anterior", "soleus", "hamstrings", "vasti"} <= set(flagged)
    assert "rectus_femoris" not in flagged  # 0.55..1.69 Lceopt: inside
    assert "tibialis_anterior: the fitted model carries force at fibre lengths outside the physiological range" in err
    assert "at 48 of 48 of its data points" in flagged["tibialis_anterior"]["message"]
    assert doc["constraints"]["active_fiber_length"] is None and not doc["constraints"]["stable_branch"]
    low, high = doc["muscles"]["tibialis_anterior"]["fiber_length_at_data"]
    assert low < high < 0  # negative fibre lengths, as the warning says
    assert main(["fit", "problems/width_slack.toml", "--out", str(tmp_path / "default"), "--quiet"]) == 0
    doc = json.loads((tmp_path / "default" / "fit.json").read_text())
    assert not [w for w in doc["warnings"] if w["code"] == "fiber_length_outside_range"]


def test_a_finite_number_is_a_real_finite_int_or_float_of_any_size():
    import numpy as np

    from myocal.fileio import finite_number

    assert finite_number(3) and finite_number(0.5) and finite_number(np.float64(2.0)) and finite_number(10 ** 40)
    for value in (10 ** 400, -(10 ** 400), float("nan"), float("inf"), True, np.bool_(True), "1", None, [1.0]):
        assert not finite_number(value), value
