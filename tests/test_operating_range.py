"""The physiological operating range of a fit (``[constraints]``): bounded equilibria on the stable branch,
what fit.json reports about where each muscle works, and warnings that travel with an extrapolating fit."""

import json
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from fitting import make_subjects, write_leg_file, write_loop_problem, write_problem
from myocal.body.leg import load_leg
from myocal.cli import main
from myocal.errors import InputError
from myocal.isometric.assembly import _pair_element
from myocal.isometric.nlp import compiled, equilibrium_start
from myocal.isometric.resolution import resolve
from myocal.isometric.solve import fiber_length_warnings, solve
from myocal.isometric.operating_range import OperatingRange
from myocal.isometric.problem import load_problem
from myocal.isometric.synth import physiological_truth
from myocal.muscle import hill
from myocal.muscle.force_length import ForceLengthShape
from myocal.numerics.equilibrium import solve_isometric
from myocal.reports.fit import fit_dict

ROOT = Path(__file__).resolve().parents[1]
PHYSIOLOGICAL = physiological_truth(load_leg())
DEFAULT = ""  # no [constraints] table: the default range
NONE = """
[constraints]
active_fiber_length = "none"
passive_fiber_length = "none"
max_passive_force = "none"
"""


def _active_lengths(result):
    asm = result.assembly
    lce = result.x[asm.n_free:]
    return lce[asm.pair_active], asm.pair_muscle[asm.pair_active]


@pytest.fixture(scope="module")
def physiological(tmp_path_factory):
    """Noiseless data of two subjects from a truth whose every active fibre lies in 0.6..1.6 Lceopt."""
    root = tmp_path_factory.mktemp("physiological")
    subjects = make_subjects(root / "subjects", noise_sd=0.0, leg=PHYSIOLOGICAL)
    start = write_leg_file(root / "start.toml", PHYSIOLOGICAL, widths=0.54, slack_factor=1.04)
    return root, subjects, start


def test_the_truth_of_the_generated_case_lies_inside_the_range(physiological):
    root, subjects, _ = physiological
    truth = write_leg_file(root / "truth.toml", PHYSIOLOGICAL)
    ident = resolve(load_problem(write_problem(root / "truth_problem.toml", truth, subjects, constraints=DEFAULT)))
    asm = compiled(ident)
    x = equilibrium_start(ident, asm, np.array([f.start / f.scale for f in ident.free]))
    lce = x[asm.n_free:][asm.pair_active]
    assert 0.6 <= lce.min() and lce.max() <= 1.6, (lce.min(), lce.max())


@pytest.mark.slow
def test_default_fit_recovers_the_widths_and_keeps_every_pair_inside_the_range(physiological):
    root, subjects, start = physiological
    result = solve(resolve(load_problem(write_problem(root / "default.toml", start, subjects, constraints=DEFAULT))),
                   verbose=False)
    assert result.success, result.status
    for e in result.estimates:
        if e.parameter.name == "fiber_width":
            truth = PHYSIOLOGICAL.muscles[PHYSIOLOGICAL.index(e.parameter.muscle)].parameters.fiber_width
            assert e.value == pytest.approx(truth, rel=0.05), e.parameter.label
    lce, _ = _active_lengths(result)
    assert lce.min() >= 0.5 - 1e-6 and lce.max() <= 1.8 + 1e-6
    doc = fit_dict(result)
    assert doc["constraints"]["active_fiber_length"] == [0.5, 1.8] and doc["constraints"]["stable_branch"]
    assert set(doc["constraints"]["at_bound"]) == set(PHYSIOLOGICAL.muscle_names)
    for name, entry in doc["muscles"].items():
        low, high = entry["fiber_length_at_data"]
        assert 0.5 - 1e-6 <= low <= high <= 1.8 + 1e-6, name
        assert entry["passive_force_max_fmax"] == 0.0  # PEE off
    assert not [w for w in doc["warnings"] if w["code"] == "fiber_length_outside_range"]


@pytest.mark.slow
def test_none_reproduces_the_extrapolating_fit_and_keeps_its_warnings(tmp_path):
    """Data from the published set, whose equilibria leave the range: "none" recovers it exactly (and warns
    where it extrapolates); the default range cannot, and says so."""
    published = load_leg()
    subjects = make_subjects(tmp_path / "subjects", noise_sd=0.0)
    start = write_leg_file(tmp_path / "start.toml", published, widths=0.54, slack_factor=1.04)
    free = solve(resolve(load_problem(write_problem(tmp_path / "none.toml", start, subjects, constraints=NONE))),
                 verbose=False)
    assert free.success and free.rms_Nm() < 1e-3
    assert free.assembly.nlp["g"].numel() == free.assembly.n_lce  # the force balances alone
    warned = {w["muscle"] for w in fiber_length_warnings(free)}
    assert {"hamstrings", "rectus_femoris"} <= warned
    # the default range is out of reach on these postures: refused before it is tried, naming the muscles
    # whose muscle-tendon length varies more than their fibres can (0.19 m for the hamstrings, 1.85 Lceopt)
    with pytest.raises(InputError, match="cannot be reached") as info:
        solve(resolve(load_problem(write_problem(tmp_path / "default.toml", start, subjects, constraints=DEFAULT))),
              verbose=False)
    assert "hamstrings: its muscle-tendon length varies over the data by more than its fibres can" in str(info.value)


def test_a_three_root_force_balance_is_held_on_a_stable_root():
    """With a parabolic force-length curve of width 0.3 the rectus femoris at Lm = 0.4978 m has three
    equilibria (0.986, 1.299, 1.316 Lceopt): started on the middle (unstable) one, the NLP's pair leaves
    it for a root with dg/dLce < 0, which it keeps without the operating range."""
    leg = load_leg()
    p = np.asarray(leg.muscles[leg.index("rectus_femoris")].parameters.to_vector(), float)
    p[hill.HILL_PARAMETERS.index("fiber_width")] = 0.3
    shape = ForceLengthShape.PARABOLA
    fn = hill.isometric_function(shape, True)
    lm = 0.4978
    grid = np.linspace(0.5, 1.8, 13001)
    g = np.asarray(fn.map(grid.size)(grid[None, :], 1.0, lm, p)[0]).ravel()
    crossings = grid[np.flatnonzero(np.diff(np.sign(g)) != 0)]
    assert crossings.size == 3
    middle = float(crossings[1])
    forward = solve_isometric(fn, np.array([1.0]), np.array([lm]), p)
    assert forward.converged.all() and abs(forward.fiber_length[0] - crossings[0]) < 1e-3
    for limits, stays in ((OperatingRange(), False), (OperatingRange(None, None, None), True)):
        rows = limits.rows(True)
        element = _pair_element(fn, rows, shape)
        lce = ca.SX.sym("lce")
        c, _ = element(ca.vertcat(lce, 1.0, lm, p, 1.0))
        lbg, ubg = limits.constraint_bounds(np.array([True]), True)
        lo, hi = limits.fiber_bounds(np.array([True]))
        solver = ca.nlpsol("s", "ipopt", {"x": lce, "f": 0, "g": c},
                           {"ipopt": {"print_level": 0, "sb": "yes", "tol": 1e-12}, "print_time": False})
        sol = solver(x0=middle, lbx=lo, ubx=hi, lbg=lbg, ubg=ubg)
        assert solver.stats()["success"]
        x = float(sol["x"])
        residual, slope, _ = (float(v) for v in fn(x, 1.0, lm, p))
        assert abs(residual) < 1e-8
        if stays:
            assert x == pytest.approx(middle, abs=1e-3) and slope > 0  # the unstable root is feasible there
        else:
            assert slope < 0 and min(abs(x - crossings[0]), abs(x - crossings[2])) < 1e-3


@pytest.mark.parametrize("text,message", [
    ("active_fiber_length = [1.2, 0.8]", "0 < LOW < HIGH"),
    ("active_fiber_length = [0.5]", "[LOW, HIGH]"),
    ("passive_fiber_length = [1.1, 2.0]", "must contain the optimal length 1"),
    ("max_passive_force = -1", "max_passive_force"),
    ("active_fiber_length = \"off\"", "\"none\""),
    ("stable = true", "unknown key"),
])
def test_a_bad_constraints_table_names_its_line(tmp_path, text, message):
    path = write_problem(tmp_path / "bad.toml", "published", tmp_path, constraints=f"[constraints]\n{text}\n")
    with pytest.raises(InputError) as info:
        load_problem(path)
    assert message in str(info.value) and f"{path}:" in str(info.value)
    line = [i for i, raw in enumerate(path.read_text().splitlines(), 1) if raw.startswith(text.split(" ")[0])][0]
    assert f":{line}:" in str(info.value)


def test_the_declared_range_is_resolved_and_read_back(tmp_path):
    from myocal.isometric.problem import resolved_toml

    path = write_problem(tmp_path / "p.toml", "published", tmp_path,
                         constraints='[constraints]\nactive_fiber_length = [0.6, 1.6]\nmax_passive_force = "none"\n')
    spec = load_problem(path)
    assert spec.constraints == OperatingRange((0.6, 1.6), (0.5, 2.0), None)
    again = tmp_path / "again.toml"
    again.write_text(resolved_toml(spec, []))
    assert load_problem(again).constraints == spec.constraints


@pytest.mark.slow
def test_commands_that_use_an_extrapolating_fit_repeat_its_warnings(tmp_path, capsys):
    """``params``, ``codegen --params``, ``moments --params`` and ``[model] parameters = FIT.json`` of a fit
    in the extrapolating range say so on the terminal and in their own result files."""
    subjects = make_subjects(tmp_path / "subjects", noise_sd=0.0)
    start = write_leg_file(tmp_path / "start.toml", load_leg(), widths=0.54, slack_factor=1.04)
    fit = tmp_path / "fit"
    assert main(["fit", str(write_problem(tmp_path / "none.toml", start, subjects, constraints=NONE)), "--out",
                 str(fit), "--quiet", "--figures", "none"]) == 0
    fit_json = fit / "fit.json"
    assert any(w["code"] == "fiber_length_outside_range" for w in json.loads(fit_json.read_text())["warnings"])
    capsys.readouterr()
    assert main(["params", str(fit_json), "--out", str(tmp_path / "leg.toml")]) == 0
    assert "come from a fit that extrapolates" in capsys.readouterr().err
    assert "WARNING" in (tmp_path / "leg.toml").read_text()
    assert main(["codegen", "--params", str(fit_json), "--out", str(tmp_path / "c"), "--no-build"]) == 0
    assert "come from a fit that extrapolates" in capsys.readouterr().err
    assert json.loads((tmp_path / "c" / "myocal_codegen.json").read_text())["warnings"]
    assert main(["moments", "--params", str(fit_json), "--subjects", str(subjects), "--out",
                 str(tmp_path / "m")]) == 0
    assert "come from a fit that extrapolates" in capsys.readouterr().err
    assert json.loads((tmp_path / "m" / "summary.json").read_text())["warnings"]
    # a calibration applied to the same subjects
    applied = write_problem(tmp_path / "applied.toml", str(fit_json), subjects, constraints=NONE)
    text = applied.read_text().replace("[parameters.fiber_width]", "[parameters.unused_fiber_width]")
    text = text.split("[parameters.unused_fiber_width]")[0] + "[parameters.strength_scale]\nsharing = \"per_subject\"\n" \
        + "lower = 0.1\nupper = 5.0\n" + NONE
    applied.write_text(text)
    assert main(["fit", str(applied), "--out", str(tmp_path / "applied"), "--quiet", "--figures", "none"]) == 0
    assert "come from a fit that extrapolates" in capsys.readouterr().err
    doc = json.loads((tmp_path / "applied" / "fit.json").read_text())
    assert any("come from a fit that extrapolates" in w["message"] for w in doc["warnings"])


def _physiological_loop_data(folder, planted: dict, seed: int, points: int = 5, noise: float = 2.0):
    """Two generated subjects from the physiological truth with ``planted`` effect values."""
    from myocal.body.leg import TASKS, ModelOptions
    from myocal.isometric.synth import SyntheticSubject, posture_grid, write_with_effects

    subjects = [SyntheticSubject("s1", 1.80, 75.0, 1.0, noise), SyntheticSubject("s2", 1.66, 60.0, 0.8, noise)]
    write_with_effects(folder, PHYSIOLOGICAL, subjects, ModelOptions(parallel_elastic=False),
                       {t: posture_grid(t, points) for t in TASKS}, planted, np.random.default_rng(seed))
    return folder


def _loop_problem(path, subjects, leg_file):
    return write_loop_problem(path, subjects, str(leg_file), constraints=DEFAULT)


@pytest.mark.slow
def test_the_loop_finds_a_planted_distribution_of_strength_over_the_muscles(tmp_path):
    """Glutei x1.4 and hamstrings x0.75 of their morphological Fmax (the vasti, the strongest, the
    reference): the physiological loop adds muscle_strength and recovers both ratios within 10 % and two
    standard errors.  With every width free the ratios of the muscles that share a task are weakly
    determined (SE 0.3 at 1 N m noise and 9 points per sweep; at 2 N m and 5 points the refit found an
    iliopsoas at its bound and was rejected): these data have 0.25 N m noise (SE 0.1)."""
    from myocal.isometric.loop import run_loop

    leg_file = write_leg_file(tmp_path / "truth.toml", PHYSIOLOGICAL)
    planted = {"muscle_strength": {"fmax_scale[glutei]": 1.4, "fmax_scale[hamstrings]": 0.75}}
    data = _physiological_loop_data(tmp_path / "subjects", planted, seed=3, points=9, noise=0.25)
    result = run_loop(load_problem(_loop_problem(tmp_path / "p.toml", data, leg_file)), max_steps=1,
                      candidates=["muscle_strength", "activation_deficit", "angle_offset"], log=lambda *_: None)
    assert result.effects_added == ["muscle_strength"], (result.steps, result.rejected)
    values = {e.parameter.label: e for e in result.final.estimates}
    for muscle, truth in (("glutei", 1.4), ("hamstrings", 0.75)):
        e = values[f"muscle_strength.fmax_scale[{muscle}]"]
        assert e.value == pytest.approx(truth, rel=0.1) and abs(e.value - truth) < 2 * e.standard_error, muscle
    strength = values["muscle_strength.fmax_scale[glutei]"]
    assert strength.parameter.muscle == "glutei" and strength.parameter.effect == "muscle_strength"
    assert "muscle_strength.fmax_scale[vasti]" not in values  # the reference muscle
    assert all(e.at_bound is None and e.standard_error is not None for e in result.final.estimates
               if e.parameter.effect == "muscle_strength")


@pytest.mark.slow
def test_the_loop_rejects_an_effect_whose_refit_sits_at_a_bound_and_says_why(tmp_path):
    """An ankle activation deficit of 0.75, beyond the effect's 0.6: its refit sits at the bound, so the loop
    records it in ``rejected`` with the reason and does not accept it."""
    from myocal.isometric.loop import run_loop
    from myocal.reports.loop import loop_dict

    leg_file = write_leg_file(tmp_path / "truth.toml", PHYSIOLOGICAL)
    planted = {"activation_deficit": {"hip_deficit": 0.0, "knee_deficit": 0.0, "ankle_deficit": 0.75,
                                      "hip_deficit_slope_per_rad": 0.0, "knee_deficit_slope_per_rad": 0.0,
                                      "ankle_deficit_slope_per_rad": 0.0}}
    data = _physiological_loop_data(tmp_path / "subjects", planted, seed=4)
    result = run_loop(load_problem(_loop_problem(tmp_path / "p.toml", data, leg_file)), max_steps=1,
                      candidates=["activation_deficit"], log=lambda *_: None)
    assert "activation_deficit" not in result.effects_added
    assert [r["effect"] for r in result.rejected] == ["activation_deficit"]
    assert "activation_deficit.ankle_deficit = 0.6 at its upper bound" in result.rejected[0]["reason"]
    doc = loop_dict(result)
    assert doc["rejected"] == result.rejected and doc["final"]["constraints"]["stable_branch"]
