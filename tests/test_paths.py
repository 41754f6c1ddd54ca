"""Anatomical (polynomial) muscle paths in the leg (issue 14, item 4).

``Lm(q)`` a polynomial of the joint angles and the moment arms its negative gradient: a
first-degree polynomial must be gait2d's constant-arm path exactly (moments, fits); the arms of
a cubic path are the finite-difference derivatives of its length, in numpy and in CasADi; leg
files carry the polynomial and read back unchanged, scaled with height; what cannot use such a
path (the C export, the moment-arm effect of the loop) refuses it with a clear error.
"""

import json
from dataclasses import replace
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
from fitting import write_problem

from myocal.body.leg import TASKS, MusclePath, leg_toml, load_leg
from myocal.body.parameter_sets import parameter_set
from myocal.cli import main
from myocal.errors import InputError
from myocal.isometric.moments import isometric_moments

ROOT = Path(__file__).resolve().parents[1]


def _as_polynomial(leg, extra=None):
    """The leg with every path written as its first-degree polynomial (plus ``extra`` terms per muscle)."""
    muscles = []
    for m in leg.muscles:
        terms = [(0, 0, 0, m.path.muscle_tendon_length_neutral)] + [
            (*(1 if a == j else 0 for a in range(3)), -r) for j, r in enumerate(m.path.moment_arms) if r != 0.0]
        muscles.append(replace(m, path=MusclePath.from_polynomial(terms + list((extra or {}).get(m.name, [])))))
    return replace(leg, muscles=tuple(muscles))


def test_a_first_degree_polynomial_is_the_constant_arm_path():
    _, leg = parameter_set("published")
    poly = _as_polynomial(leg)
    assert poly.polynomial_paths() is not None and leg.polynomial_paths() is None
    q = np.radians([[-20.0, 10.0, -25.0], [60.0, 90.0, 15.0], [100.0, 40.0, 0.0]])
    assert np.allclose(poly.muscle_tendon_lengths(q), leg.muscle_tendon_lengths(q), atol=1e-15)
    for task in TASKS:
        a, b = isometric_moments(leg, task, q), isometric_moments(poly, task, q)
        assert np.allclose(a.moment_Nm, b.moment_Nm, rtol=1e-12, atol=1e-9)


def test_the_moment_arms_of_a_cubic_path_are_minus_its_gradient():
    path = MusclePath.from_polynomial([(0, 0, 0, 0.4), (0, 1, 0, 0.03), (0, 2, 0, -0.012), (0, 3, 0, 0.002),
                                       (1, 1, 0, 0.004), (1, 0, 0, -0.02)])
    q = np.array([[0.3, 0.9, -0.2], [1.2, 0.1, 0.3]])
    h = 1e-6
    for axis in range(3):
        dq = np.zeros(3)
        dq[axis] = h
        fd = -(path.length(q + dq) - path.length(q - dq)) / (2 * h)
        assert np.allclose(path.arms(q)[:, axis], fd, atol=1e-9)
    x = ca.SX.sym("q", 3)
    length, arms = path.symbolic(x)
    f = ca.Function("f", [x], [length, arms, -ca.gradient(length, x)])
    for row in q:
        L, r, g = (np.asarray(v).ravel() for v in f(row))
        assert L[0] == pytest.approx(path.length(row[None])[0], abs=1e-14)
        assert np.allclose(r, path.arms(row[None])[0], atol=1e-14) and np.allclose(r, g, atol=1e-14)
    assert path.moment_arms == (0.02, -0.03, 0.0) and path.spans(0) and path.spans(1) and not path.spans(2)


def test_leg_files_carry_the_polynomial_and_scale_it(tmp_path):
    _, leg = parameter_set("published")
    poly = _as_polynomial(leg, {"vasti": [(0, 2, 0, 0.01), (0, 3, 0, -0.004)]})
    path = tmp_path / "poly.toml"
    path.write_text(leg_toml(poly, "Written by myocal (test)"))
    back = load_leg(path)
    assert back.muscles[back.index("vasti")].path.polynomial == poly.muscles[poly.index("vasti")].path.polynomial
    taller = back.scaled_to_height(1.98)
    q = np.radians([[30.0, 70.0, 5.0]])
    assert np.allclose(taller.muscle_tendon_lengths(q), 1.1 * back.muscle_tendon_lengths(q), rtol=1e-12)
    bad = path.read_text().replace("muscle_tendon_length_neutral = 0.2", "muscle_tendon_length_neutral = 0.3", 1)
    (tmp_path / "bad.toml").write_text(bad)
    with pytest.raises(InputError, match="disagrees with"):
        load_leg(tmp_path / "bad.toml")


def test_a_fit_on_a_polynomial_leg_equal_to_the_linear_one_gives_the_same_parameters(tmp_path):
    _, leg = parameter_set("published")
    path = tmp_path / "leg_poly.toml"
    path.write_text(leg_toml(_as_polynomial(leg), "Written by myocal (test)"))
    results = []
    for name, params in (("linear", "published"), ("poly", str(path))):
        problem = write_problem(tmp_path / f"{name}.toml", params, ROOT / "subjects")
        text = problem.read_text()
        problem.write_text(text.replace("[parameters.tendon_slack_length]\nmuscles = \"all\"\nrelative_lower = 0.7\n"
                                        "relative_upper = 1.3\n", ""))
        assert main(["fit", str(problem), "--out", str(tmp_path / name), "--quiet", "--figures", "none"]) == 0
        results.append(json.loads((tmp_path / name / "fit.json").read_text()))
    a, b = ({p["label"]: p["value"] for p in r["parameters"]} for r in results)
    assert a.keys() == b.keys()
    assert all(b[k] == pytest.approx(a[k], rel=1e-7) for k in a)


def test_what_needs_constant_arms_refuses_a_polynomial_path(tmp_path, capsys):
    _, leg = parameter_set("published")
    path = tmp_path / "poly.toml"
    path.write_text(leg_toml(_as_polynomial(leg, {"vasti": [(0, 2, 0, 0.01)]}), "Written by myocal (test)"))
    assert main(["codegen", "--params", str(path), "--out", str(tmp_path / "c"), "--no-build"]) == 2
    assert "polynomial" in capsys.readouterr().err


def test_the_shipped_anatomical_parameter_sets_load_and_fit(tmp_path):
    # problems/legs/leg8_*laiuhlrich2022*.toml: imported by `make anatomical-leg` (cubic paths); their
    # reports state the path-fit errors (measured: lengths within 1.7 mm)
    for name in ("leg8_laiuhlrich2022", "leg8_theoretical_laiuhlrich2022_paths"):
        leg = load_leg(ROOT / "problems" / "legs" / f"{name}.toml")
        assert all(m.path.polynomial is not None for m in leg.muscles)
        report = json.loads((ROOT / "problems" / "legs" / f"{name}.import.json").read_text())
        assert max(m["path"]["length_fit_max_abs_m"] for m in report["muscles"]) < 0.002
    assert main(["fit", "problems/width_slack_anatomical.toml", "--out", str(tmp_path / "fit"), "--quiet",
                 "--figures", "none"]) == 0
    doc = json.loads((tmp_path / "fit" / "fit.json").read_text())
    assert doc["success"] and doc["model"]["parameter_set"].endswith("leg8_theoretical_laiuhlrich2022_paths.toml")


def test_the_loop_does_not_offer_a_moment_arm_effect_on_anatomical_paths():
    from myocal.isometric.loop import run_loop
    from myocal.isometric.problem import load_problem

    lines = []
    result = run_loop(load_problem(ROOT / "problems" / "width_slack_anatomical.toml"),
                      candidates=["moment_arm_variation"], max_steps=1, log=lines.append)
    assert "moment_arm_variation: not a candidate on anatomical (polynomial) paths" in " ".join(lines)
    assert result.effects_added == [] and not any(step["effect"] == "moment_arm_variation" for step in result.steps)
