"""Generated C: compiles warning-free, equals the symbolic Functions, example agrees with Python."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from myocal.body.leg import TASKS, load_leg
from myocal.export import codegen
from myocal.isometric.moments import isometric_moments
from myocal.reports.fit import leg_from_fit
from myocal.muscle import hill
from myocal.muscle.hill import HILL_PARAMETERS

pytestmark = pytest.mark.skipif(codegen.compiler() is None or not codegen.shutil.which("make"),
                                reason="no C compiler or make on this machine: generated C cannot be built")

LEG = load_leg()


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    out = tmp_path_factory.mktemp("c")
    generated = codegen.generate(out, LEG, muscles=["soleus"])
    result = codegen.build(out)
    return out, generated, result, codegen.CompiledModel(out)


def test_compiles_without_warnings_under_wall_wextra(built):
    out, _, result, _ = built
    assert "-Wall -Wextra" in result.stdout
    assert "warning" not in result.stderr.lower(), result.stderr
    assert (out / "libmyocal_model.so").is_file() and (out / "example").is_file()


def _random_muscle_points(rng, n=40):
    p = LEG.muscles[LEG.index("soleus")].parameters
    points = []
    for k in range(n):
        lce = rng.uniform(0.4, 1.7)
        # edge cases first: slack tendon, a = 0, fast eccentric, fast concentric
        lm = {0: p.tendon_slack_length * 0.9, 1: None}.get(k, None)
        if lm is None:
            lm = p.tendon_slack_length + lce * p.optimal_fiber_length + rng.uniform(-0.02, 0.03)
        a = 0.0 if k in (1, 2) else rng.uniform()
        vce = {2: 9.0, 3: -11.0}.get(k, rng.uniform(-10, 10))
        points.append(dict(x=[a, lce], xdot=[rng.normal(), vce], u=rng.uniform(),
                           p=p.to_vector() * rng.uniform(0.8, 1.2, len(HILL_PARAMETERS)), lm=lm))
    return points


def _assert_equal(compiled, symbolic, args, names):
    c = compiled(**args)
    s = symbolic(**args)
    for name in names:
        a, b = c[name], s[name]
        assert a.sparsity() == b.sparsity(), name
        a, b = np.asarray(a.full()), np.asarray(b.full())
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12 * max(1.0, np.abs(b).max()), err_msg=name)


def test_muscle_function_and_jacobians_equal_the_symbolic_ones(built, rng):
    _, _, _, model = built
    f = hill.state_function()
    jac = f.factory("ref_jac", f.name_in(), ["jac:f:x", "jac:f:xdot", "jac:f:u"])
    jac_p = f.factory("ref_jac_p", f.name_in(), ["jac:f:p", "jac:force:p"])
    cf, cj, cjp = (model.function(n) for n in ("myocal_muscle", "myocal_muscle_jac", "myocal_muscle_jac_p"))
    for args in _random_muscle_points(rng):
        _assert_equal(cf, f, args, ["f", "force"])
        _assert_equal(cj, jac, args, ["jac_f_x", "jac_f_xdot", "jac_f_u"])
        _assert_equal(cjp, jac_p, args, ["jac_f_p", "jac_force_p"])


def test_leg_function_and_jacobians_equal_the_symbolic_ones(built, rng):
    from myocal.body.leg import state_function

    _, _, _, model = built
    f = state_function()
    jac = f.factory("ref_leg_jac", f.name_in(), ["jac:f:x", "jac:f:xdot", "jac:f:u"])
    jac_p = f.factory("ref_leg_jac_p", f.name_in(), ["jac:f:p", "jac:moment:p"])
    cf, cj, cjp = (model.function(n) for n in ("myocal_leg8", "myocal_leg8_jac", "myocal_leg8_jac_p"))
    baked, baked_jac = model.function("myocal_leg8_baked"), model.function("myocal_leg8_baked_jac")
    for k in range(15):
        a = np.zeros(8) if k == 0 else rng.uniform(0, 1, 8)
        args = dict(x=np.concatenate([a, rng.uniform(0.5, 1.5, 8)]), xdot=rng.uniform(-8, 8, 16),
                    u=rng.uniform(0, 1, 8), p=LEG.parameter_vector(), q=rng.uniform([-0.5, 0, -0.6], [1.3, 1.8, 0.5]))
        _assert_equal(cf, f, args, ["f", "force", "moment"])
        _assert_equal(cj, jac, args, ["jac_f_x", "jac_f_xdot", "jac_f_u"])
        _assert_equal(cjp, jac_p, args, ["jac_f_p", "jac_moment_p"])
        no_p = {k2: v for k2, v in args.items() if k2 != "p"}
        _assert_equal(baked, lambda **kw: f(p=LEG.parameter_vector(), **kw), no_p, ["f", "force", "moment"])
        ref = jac(**args)
        out = baked_jac(**no_p)
        for name in ("jac_f_x", "jac_f_xdot", "jac_f_u"):
            np.testing.assert_allclose(out[name].full(), ref[name].full(), rtol=1e-12, atol=1e-9)


def test_baked_single_muscle(built, rng):
    _, _, _, model = built
    f = hill.state_function()
    p = LEG.muscles[LEG.index("soleus")].parameters.to_vector()
    cs = model.function("myocal_soleus")
    for args in _random_muscle_points(rng, 10):
        args = {k: v for k, v in args.items() if k != "p"}
        np.testing.assert_allclose(cs(**args)["f"].full(), f(p=p, **args)["f"].full(), rtol=1e-12, atol=1e-12)


def test_c_equilibrium_equals_python_equilibrium(built, rng):
    from myocal.numerics.equilibrium import solve_isometric

    _, _, _, model = built
    fn = hill.isometric_function()
    for muscle in LEG.muscles:
        p = muscle.parameters
        lm = np.linspace(0.8 * p.tendon_slack_length, p.tendon_slack_length + 2.5 * p.optimal_fiber_length, 200)
        a = rng.choice([0.0, 0.01, 0.5, 1.0], lm.size)
        lce, force, failures = model.isometric(p.to_vector(), a, lm)
        assert failures == 0
        ref = solve_isometric(fn, a, lm, p.to_vector())
        np.testing.assert_allclose(lce, ref.fiber_length, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(force, ref.force, rtol=1e-9, atol=1e-7)


def test_c_leg_isometric_moment_equals_python(built):
    _, _, _, model = built
    q = np.radians([20.0, 45.0, 10.0])
    for task in TASKS:
        a = LEG.activations(task)
        _, _, moment, failures = model.leg_isometric(LEG.parameter_vector(), q, a)
        assert failures == 0
        ref = isometric_moments(LEG, task, q[None, :]).moment_Nm[0]
        assert task.direction * moment[task.joint_index] == pytest.approx(ref, rel=1e-9)


def test_example_program_prints_pythons_numbers(built):
    from myocal.body.leg import state_function

    out, _, _, _ = built
    text = subprocess.run([str(out / "example")], capture_output=True, text=True, check=True).stdout
    values = {}
    for line in text.splitlines():
        key, value = line.split(" = ")
        values[key] = float(value)
    x = np.concatenate([0.1 + 0.1 * np.arange(8), 0.8 + 0.05 * np.arange(8)])
    xdot = np.concatenate([np.zeros(8), -0.5 + 0.15 * np.arange(8)])
    q = np.array([0.3, 0.5, -0.1])
    ref = state_function()(x=x, xdot=xdot, u=np.full(8, 0.5), p=LEG.parameter_vector(), q=q)
    for i in range(16):
        assert values[f"f[{i}]"] == pytest.approx(float(ref["f"][i]), rel=1e-12, abs=1e-12)
    for i in range(3):
        assert values[f"moment[{i}]"] == pytest.approx(float(ref["moment"][i]), rel=1e-12, abs=1e-12)
    from myocal.isometric.moments import equilibrium

    a = np.array([1.0 if i % 2 == 0 else 0.0 for i in range(8)])
    eq = equilibrium(LEG, a, q[None, :])
    for i in range(8):
        assert values[f"equilibrium lce[{i}]"] == pytest.approx(eq.fiber_length[i], rel=1e-9)


def test_cli_writes_nothing_outside_out(tmp_path):
    work = tmp_path / "work"
    work.mkdir()
    env = dict(os.environ)
    out = subprocess.run([sys.executable, "-m", "myocal.cli", "codegen", "--out", "gen", "--no-build"], cwd=work,
                         capture_output=True, text=True, env=env)
    assert out.returncode == 0, out.stderr
    assert os.listdir(work) == ["gen"]
    assert {"myocal_model.c", "myocal_model.h", "myocal.h", "myocal_equilibrium.c", "example.c",
            "Makefile"} <= set(os.listdir(work / "gen"))


def test_header_documents_layout_units_and_sparsity(built):
    out, _, _, _ = built
    header = (out / "myocal.h").read_text()
    assert "tendon_slack_length (m)" in header
    assert "jac_f_x: df/dx, stored column-compressed" in header
    assert "structural nonzeros" in header
    assert "int myocal_muscle(const casadi_real** arg" in header and "bound method" not in header
    assert "#define MYOCAL_EQ_BRACKET_HALF_WIDTH 0.25" in header


def test_params_from_a_fit_json(tmp_path):
    import json

    fit = {"success": True, "model": {"parameter_set": "published"},
           "muscles": {"soleus": {"width": 0.9, "tendon_slack_length_m": 0.25, "fitted": ["width"]}}}
    path = tmp_path / "fit.json"
    path.write_text(json.dumps(fit))
    leg = leg_from_fit(path)
    assert leg.muscles[leg.index("soleus")].parameters.fiber_width == 0.9
    fit["success"] = False
    path.write_text(json.dumps(fit))
    with pytest.raises(Exception, match="did not converge"):
        leg_from_fit(path)


def pennated_leg_file(tmp_path, phi, per_muscle=None):
    """The shipped leg with ``optimal_pennation_angle`` (rad) in [common], or per muscle."""
    from importlib import resources

    text = resources.files("myocal.body").joinpath("data/leg8_gait2dc.toml").read_text()
    text = text.replace("[common]  # gait2dc_par.xls, common to all muscles",
                        f"[common]\noptimal_pennation_angle = {phi!r}")
    for muscle, angle in (per_muscle or {}).items():
        text = text.replace(f"[muscles.{muscle}]", f"[muscles.{muscle}]\noptimal_pennation_angle = {angle!r}")
    path = tmp_path / f"leg_pennation_{phi}.toml"
    path.write_text(text)
    return path


@pytest.mark.parametrize("phi", [0.0, 0.2, 0.35, 0.5])
def test_verify_c_and_python_equilibria_agree_at_every_pennation_angle(tmp_path, phi):
    from myocal.cli import main

    leg_file = pennated_leg_file(tmp_path, phi)
    assert load_leg(leg_file).muscles[0].parameters.optimal_pennation_angle == phi
    out = tmp_path / "c"
    assert main(["codegen", "--params", str(leg_file), "--out", str(out), "--verify"]) == 0
    doc = json.loads((out / "verify.json").read_text())
    assert doc["pennation_angles_rad"] == [phi]
    assert doc["points"] == 8 * 35 * 6
    assert doc["failures_c"] == 0 and doc["failures_python"] == 0
    # both stop at |g| <= 1e-12 Fmax; with a slack tendon and a = 0 the slope is ~0.01 Fmax/Lceopt
    assert doc["max_abs_diff_lce_norm"] <= 1e-9
    assert doc["max_abs_diff_f"] <= 1e-9
    assert doc["passed"] is True


def test_verify_covers_per_muscle_pennation_and_catches_a_library_that_disagrees(tmp_path):
    from myocal.body.leg import ModelOptions
    from myocal.export.verify import verify
    from myocal.muscle.force_length import ForceLengthShape

    leg = load_leg(pennated_leg_file(tmp_path, 0.0, {"soleus": 0.45, "vasti": 0.3}))
    out = tmp_path / "c"
    codegen.generate(out, leg)
    codegen.build(out)
    doc = verify(out, leg)
    assert doc["passed"] and doc["pennation_angles_rad"] == [0.0, 0.3, 0.45]
    assert doc["muscles"]["soleus"]["optimal_pennation_angle_rad"] == 0.45
    # a library built for the Gaussian force-length curve does not solve the parabola's equilibria
    other = verify(out, leg, ModelOptions(force_length=ForceLengthShape.PARABOLA))
    assert not other["passed"] and other["max_abs_diff_lce_norm"] > 1e-3


def test_verify_without_a_c_compiler_is_a_clear_error(tmp_path, monkeypatch, capsys):
    from myocal.cli import main

    monkeypatch.setattr(codegen, "compiler", lambda: None)
    assert main(["codegen", "--out", str(tmp_path / "c"), "--verify"]) == 2
    assert "no C compiler found" in capsys.readouterr().err
    assert not (tmp_path / "c" / "verify.json").exists()


def test_below_the_slack_length_c_and_python_fail_on_the_same_points(tmp_path):
    from myocal.export.verify import verify

    leg = load_leg(pennated_leg_file(tmp_path, 0.35))
    out = tmp_path / "c"
    codegen.generate(out, leg)
    codegen.build(out)
    doc = verify(out, leg, belly_range=(-0.3, 0.2))
    assert doc["failure_mismatch"] == 0
    assert doc["failures_c"] == doc["failures_python"] > 0  # some of these points have no equilibrium
    assert doc["max_abs_diff_lce_norm"] <= 1e-9 and not doc["passed"]
