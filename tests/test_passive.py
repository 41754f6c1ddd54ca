"""Passive joint moments: the passive.csv format, recovery of PEE parameters, the Silder et al. (2007) fit."""

import json
from pathlib import Path

import numpy as np
import pytest

from fitting import EXTRAPOLATING
from myocal.body.leg import PASSIVE_TASKS, ModelOptions, PassiveTask, load_leg
from myocal.cli import main
from myocal.errors import InputError
from myocal.isometric.identification import resolve, solve
from myocal.isometric.problem import load_problem
from myocal.isometric.subjects import load_subject, read_passive_csv
from myocal.isometric.synth import SyntheticSubject, write_with_effects

ROOT = Path(__file__).resolve().parents[1]
LEG = load_leg()
# the truth of the generated passive data: every PEE slack 1.0 Lceopt, so that each muscle's PEE is
# stretched somewhere on Silder's postures (at the published 1.2-1.4, four of them never are)
TRUTH = LEG.with_muscle_parameters(pee_slack_length={m: 1.0 for m in LEG.muscle_names})
HEADER = "moving_joint,hip_flexion_deg,knee_flexion_deg,ankle_dorsiflexion_deg,moment_Nm\n"


def test_passive_file_is_read_and_bad_rows_name_their_line(tmp_path):
    good = tmp_path / "passive.csv"
    good.write_text(HEADER + "hip,-10,15,0,20.5\nknee,0,45,0,-3.0\nankle,0,0,10,-8.25\n")
    data = read_passive_csv(good)
    assert data.tasks == (PassiveTask.HIP, PassiveTask.KNEE, PassiveTask.ANKLE)
    assert data.task_set == PASSIVE_TASKS and all(t.passive for t in data.tasks)
    np.testing.assert_array_equal(data.moment_Nm, [20.5, -3.0, -8.25])
    bad = tmp_path / "bad.csv"
    bad.write_text(HEADER + "hip,-10,15,0,20.5\nelbow,0,45,0,-3.0\n")
    with pytest.raises(InputError, match="unknown moving joint 'elbow'") as info:
        read_passive_csv(bad)
    assert ":3:1" in str(info.value)
    bad.write_text(HEADER.replace("moving_joint", "task") + "hip,-10,15,0,20.5\n")
    with pytest.raises(InputError, match="moving_joint"):
        read_passive_csv(bad)


def test_a_subject_may_have_passive_data_only_but_not_none(tmp_path):
    folder = tmp_path / "p1"
    folder.mkdir()
    (folder / "subject.toml").write_text('id = "p1"\nbody_mass_kg = 70\nheight_m = 1.75\nsource = "test"\n')
    with pytest.raises(InputError, match="isometric.csv.*passive.csv"):
        load_subject(folder)
    (folder / "passive.csv").write_text(HEADER + "hip,-10,15,0,20.5\nhip,0,15,0,10.0\nhip,10,15,0,2.0\n")
    s = load_subject(folder)
    assert s.data.task_set == (PassiveTask.HIP,) and s.warnings == []  # negative or positive: physics, no warning


def _passive_subjects(folder, noise=0.05, seed=2):
    # the postures of Silder et al. (2007), every 5th: wide enough to stretch every muscle's PEE
    silder = read_passive_csv(ROOT / "subjects_passive" / "silder2007_young_adults" / "passive.csv")
    grid = {t: silder.angles_deg[[x is t for x in silder.tasks]][::5] for t in PASSIVE_TASKS}
    write_with_effects(folder, TRUTH, [SyntheticSubject("p1", 1.80, 75.0, 1.0, noise)], ModelOptions(), grid, {},
                       np.random.default_rng(seed))
    return folder


def _problem(path, subjects, pee=True):
    path.write_text(f"""[model]
parameters = "published"
parallel_elastic = {'true' if pee else 'false'}
[subjects]
folders = ["{subjects}"]
[parameters.pee_slack_length]
muscles = "all"
# below the truth: every PEE starts stretched.  Above its fibres' longest stretch (1.11-1.18
# Lceopt for the one-joint muscles here) a PEE carries no force and its slack length has no
# gradient, a plateau of the cost where Ipopt stops (seen: soleus and tibialis anterior at 1.4-1.6
# from this start with upper = 2.5): the bound keeps the search where the data speak.
start = 0.9
lower = 0.6
upper = 1.1
[objective]
noise_sd_Nm = 0.05
[ipopt]
tol = 1e-10
{EXTRAPOLATING}""")
    return path


def test_pee_slack_lengths_are_recovered_from_generated_passive_moments(tmp_path):
    subjects = _passive_subjects(tmp_path / "subjects")
    assert (tmp_path / "subjects" / "p1" / "passive.csv").is_file()
    assert not (tmp_path / "subjects" / "p1" / "isometric.csv").exists()
    result = solve(resolve(load_problem(_problem(tmp_path / "p.toml", subjects))), verbose=False)
    assert result.success, result.status
    for e in result.estimates:
        truth = 1.0
        # every PEE is stretched somewhere on this grid: identified, within 4 standard errors of the truth
        assert e.standard_error is not None, (e.parameter.label, e.reason)
        assert abs(e.value - truth) < 4 * e.standard_error, (e.parameter.label, e.value, truth, e.standard_error)
    assert result.rms_Nm() < 0.07


def test_passive_data_need_the_pee(tmp_path):
    subjects = _passive_subjects(tmp_path / "subjects")
    with pytest.raises(InputError, match="parallel_elastic = true") as info:
        resolve(load_problem(_problem(tmp_path / "p.toml", subjects, pee=False)))
    assert ":3" in str(info.value)


def test_the_shipped_passive_subject_is_the_source_file_unchanged():
    shipped = (ROOT / "subjects_passive" / "silder2007_young_adults" / "passive.csv").read_bytes()
    assert shipped == (ROOT / "data" / "silder2007_passive" / "passive_moments.csv").read_bytes()
    s = load_subject(ROOT / "subjects_passive" / "silder2007_young_adults")
    assert len(s.data) == 1072 and s.data.task_set == PASSIVE_TASKS


@pytest.mark.slow
def test_silder_passive_moments_are_fitted_within_a_few_newton_metres_per_sweep(tmp_path):
    # problems/passive.toml: PEE slack and stiffness of the eight muscles.  Silder's own 8-term
    # model reached 2.5 / 1.4 / 0.7 N m RMS at hip / knee / ankle; the aim here is <= 3 N m per sweep
    out = tmp_path / "out"
    assert main(["fit", str(ROOT / "problems" / "passive.toml"), "--out", str(out), "--quiet"]) == 0
    doc = json.loads((out / "fit.json").read_text())
    sweeps = doc["subjects"]["silder2007_young_adults"]["passive_sweeps"]
    assert len(sweeps) == 12 and sum(s["points"] for s in sweeps) == 1072
    rms = [s["rms_Nm"] for s in sweeps]
    assert doc["rms_Nm"] < 2.5 and max(rms) < 3.5, rms
    assert "passive.png" in doc["figures"] and "moments.png" not in doc["figures"]
    assert "## Passive sweeps" in (out / "report.md").read_text()


@pytest.mark.slow
def test_the_shipped_calibrated_pee_leg_is_what_the_passive_fit_gives_and_helps_the_isometric_fit(tmp_path):
    # problems/legs/leg8_silder2007_pee.toml is `make pee-leg`'s output: refit and bake it again
    out = tmp_path / "passive"
    assert main(["fit", str(ROOT / "problems" / "passive.toml"), "--out", str(out), "--quiet", "--figures", "none"]) == 0
    baked = tmp_path / "pee.toml"
    assert main(["params", str(out / "fit.json"), "--out", str(baked)]) == 0
    shipped, again = load_leg(ROOT / "problems" / "legs" / "leg8_silder2007_pee.toml"), load_leg(baked)
    for a, b in zip(shipped.muscles, again.muscles):
        for name in ("pee_slack_length", "pee_stiffness"):
            assert getattr(a.parameters, name) == pytest.approx(getattr(b.parameters, name), rel=1e-5, abs=1e-6)
    # with that PEE on, the width/slack fit of the shipped subjects (whose curves contain passive
    # moments) leaves less than the PEE-off fit of problems/width_slack.toml, both physiological
    result = solve(resolve(load_problem(ROOT / "problems" / "width_slack_calibrated_pee.toml")), verbose=False)
    without = solve(resolve(load_problem(ROOT / "problems" / "width_slack.toml")), verbose=False)
    assert result.success and without.success and result.rms_Nm() < 0.9 * without.rms_Nm()
