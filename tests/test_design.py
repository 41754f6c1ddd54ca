"""Experiment design: D-optimal postures shrink the intervals more than random or grid postures."""

import csv
import json
import shutil

import numpy as np
import pytest

from fitting import EXTRAPOLATING
from myocal.body.leg import ANGLE_COLUMNS, TASKS, ModelOptions, load_leg
from myocal.cli import main
from myocal.isometric.design import candidate_postures
from myocal.isometric.identification import resolve, solve
from myocal.isometric.problem import load_problem
from myocal.isometric.synth import SyntheticSubject, posture_grid, write_with_effects

LEG = load_leg()
OPTIONS = ModelOptions(parallel_elastic=False)
SUBJECTS = [SyntheticSubject("s1", 1.80, 75.0, 1.0, 2.0), SyntheticSubject("s2", 1.66, 60.0, 0.8, 2.0)]
# a sparse protocol: four angles per task, the other joints at one posture
SPARSE = {"hip": {"knee_flexion_deg": (0.0,), "ankle_dorsiflexion_deg": (0.0,)},
          "knee": {"hip_flexion_deg": (80.0,), "ankle_dorsiflexion_deg": (0.0,)},
          "ankle": {"hip_flexion_deg": (0.0,), "knee_flexion_deg": (0.0,)}}
PROBLEM = """[model]
parameters = "published"
parallel_elastic = false
[subjects]
folders = ["{subjects}"]
[parameters.fiber_width]
muscles = ["glutei", "hamstrings", "vasti", "soleus", "tibialis_anterior"]
lower = 0.2
upper = 3.0
[parameters.tendon_slack_length]
muscles = ["glutei", "hamstrings", "vasti", "soleus", "tibialis_anterior"]
relative_lower = 0.7
relative_upper = 1.3
[parameters.strength_scale]
lower = 0.1
upper = 5.0
[objective]
noise_sd_Nm = 2.0
[ipopt]
tol = 1e-10
""" + EXTRAPOLATING  # the truth is the published set, whose equilibria leave the physiological range


def _subjects_with(folder, base, postures, seed):
    """A copy of the subjects in ``base`` with the generated points at ``postures`` (task, angles) added."""
    shutil.copytree(base, folder)
    if not postures:
        return folder
    extra = {t: np.array([q for task, q in postures if task is t]) for t in TASKS}
    extra = {t: q for t, q in extra.items() if q.size}
    new = folder.parent / (folder.name + "_new")
    write_with_effects(new, LEG, SUBJECTS, OPTIONS, extra, {}, np.random.default_rng(seed))
    for s in SUBJECTS:
        rows = (new / s.id / "isometric.csv").read_text().splitlines()[1:]
        with (folder / s.id / "isometric.csv").open("a") as fh:
            fh.write("\n".join(rows) + "\n")
    return folder


def _log_volume(problem_text, subjects, tmp, name):
    path = tmp / f"{name}.toml"
    path.write_text(problem_text.format(subjects=subjects))
    r = solve(resolve(load_problem(path)), verbose=False)
    assert r.success, (name, r.status)
    se = np.array([e.standard_error for e in r.estimates], dtype=float)
    assert np.isfinite(se).all(), name
    return float(np.sum(np.log(se / np.array([e.parameter.scale for e in r.estimates]))))


@pytest.mark.slow
def test_designed_postures_shrink_the_intervals_more_than_random_or_grid_ones(tmp_path, in_browser):
    base = tmp_path / "base"
    postures = {t: posture_grid(t, 4, other_deg=SPARSE) for t in TASKS}
    write_with_effects(base, LEG, SUBJECTS, OPTIONS, postures, {}, np.random.default_rng(1))
    problem = tmp_path / "p.toml"
    problem.write_text(PROBLEM.format(subjects=base))
    assert main(["fit", str(problem), "--out", str(tmp_path / "fit"), "--quiet", "--figures", "none"]) == 0
    n = 8
    assert main(["design", str(problem), "--fit", str(tmp_path / "fit" / "fit.json"), "--points", str(n),
                 "--out", str(tmp_path / "design")]) == 0
    with (tmp_path / "design" / "design.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert list(rows[0]) == ["task", *ANGLE_COLUMNS] and len(rows) == n
    names = {t.value: t for t in TASKS}
    designed = [(names[r["task"]], np.array([float(r[c]) for c in ANGLE_COLUMNS])) for r in rows]
    doc = json.loads((tmp_path / "design" / "design.json").read_text())
    assert len(doc["points"]) == n and all(p["ratio"] is None or p["ratio"] <= 1 + 1e-9 for p in doc["parameters"])
    in_browser(tmp_path / "design" / "report.html", "design_report.png", figures=False)
    measured = {(t, tuple(q)) for t in TASKS for q in postures[t]}
    candidates = [(t, q) for t, q in candidate_postures() if (t, tuple(q)) not in measured]  # new postures, as designed
    rng = np.random.default_rng(7)
    random = [candidates[k] for k in rng.choice(len(candidates), n, replace=False)]
    grid = [candidates[k] for k in np.linspace(0, len(candidates) - 1, n).round().astype(int)]
    volume = {}
    for name, pts in (("designed", designed), ("random", random), ("grid", grid)):
        folder = _subjects_with(tmp_path / name, base, pts, seed=11)
        volume[name] = _log_volume(PROBLEM, folder, tmp_path, name)
    # sum of log SEs: the log volume of the confidence box, what a D-optimal design shrinks
    assert volume["designed"] < volume["random"] - 1.0, volume
    assert volume["designed"] < volume["grid"] - 1.0, volume


def test_design_refuses_a_fit_of_another_problem_and_bad_options(tmp_path):
    problem = tmp_path / "p.toml"
    base = tmp_path / "base"
    write_with_effects(base, LEG, SUBJECTS, OPTIONS, {t: posture_grid(t, 4, other_deg=SPARSE) for t in TASKS}, {},
                       np.random.default_rng(1))
    problem.write_text(PROBLEM.format(subjects=base))
    fit = tmp_path / "fit.json"
    fit.write_text(json.dumps({"parameters": [{"label": "fiber_width[glutei]", "value": 0.6}]}))
    assert main(["design", str(problem), "--fit", str(fit), "--points", "3", "--out", str(tmp_path / "o")]) == 2
    assert not (tmp_path / "o").exists()
    fit.write_text("{not json")
    assert main(["design", str(problem), "--fit", str(fit), "--points", "3", "--out", str(tmp_path / "o")]) == 2
    assert main(["design", str(problem), "--fit", str(tmp_path / "none.json"), "--points", "3"]) == 2
    with pytest.raises(SystemExit):
        main(["design", str(problem), "--fit", str(fit), "--points", "0"])
    assert main(["design", str(problem), "--fit", str(fit), "--points", "3", "--tasks", "elbow_flexion",
                 "--out", str(tmp_path / "o")]) == 2
