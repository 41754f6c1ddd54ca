"""The identification NLP: recovery, scaling invariance, exact gradients, failure reporting."""

import json
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from fitting import make_subjects, write_leg_file, write_problem
from myocal.cli import main
from myocal.body.leg import load_leg
from myocal.errors import InputError
from myocal.isometric.assembly import assemble
from myocal.isometric.nlp import compiled
from myocal.isometric.resolution import resolve
from myocal.isometric.solve import nlp_parameters, solve, start_points
from myocal.isometric.problem import load_problem
from myocal.muscle import hill
from myocal.numerics.equilibrium import solve_isometric

ROOT = Path(__file__).resolve().parents[1]

PUBLISHED = load_leg()


@pytest.fixture(scope="module")
def noiseless(tmp_path_factory):
    root = tmp_path_factory.mktemp("recovery")
    subjects = make_subjects(root / "subjects", noise_sd=0.0)
    start = write_leg_file(root / "start.toml", PUBLISHED, widths=0.54, slack_factor=1.04)
    return root, subjects, start


def truth(name, muscle):
    return getattr(PUBLISHED.muscles[PUBLISHED.index(muscle)].parameters, name)


@pytest.mark.slow
def test_recovers_published_widths_and_slack_lengths_from_noiseless_data(noiseless):
    root, subjects, start = noiseless
    spec = load_problem(write_problem(root / "rec.toml", start, subjects))
    result = solve(resolve(spec), verbose=False)
    assert result.success, result.status
    for e in result.estimates:
        p = e.parameter
        if p.name == "strength_scale":
            expected = {"synth0": 1.0, "synth1": 0.8}[p.subject]
        else:
            expected = truth(p.name, p.muscle)
        assert e.value == pytest.approx(expected, rel=1e-4), p.label
    assert result.rms_Nm() < 1e-3


@pytest.mark.slow
def test_noisy_fit_lies_within_the_reported_standard_errors(tmp_path):
    subjects = make_subjects(tmp_path / "subjects", noise_sd=3.0, seed=7, n_subjects=3)
    start = write_leg_file(tmp_path / "start.toml", PUBLISHED, widths=0.54, slack_factor=1.04)
    result = solve(resolve(load_problem(write_problem(tmp_path / "noisy.toml", start, subjects))), verbose=False)
    assert result.success
    z_scores = []
    for e in result.estimates:
        p = e.parameter
        expected = {"synth0": 1.0, "synth1": 0.8, "synth2": 1.15}[p.subject] if p.subject else truth(p.name, p.muscle)
        assert e.standard_error is not None and e.standard_error > 0, p.label
        z_scores.append((e.value - expected) / e.standard_error)
    z = np.abs(z_scores)
    assert z.max() < 4.0
    assert np.mean(z < 2.0) > 0.8  # about 95 % expected
    # what remains is the planted noise (sd 3 N m), not model error
    assert 2.5 < result.rms_Nm() < 3.5


def test_cost_and_parameters_are_invariant_to_variable_scaling(noiseless, tmp_path):
    root, subjects, start = noiseless
    base = solve(resolve(load_problem(write_problem(tmp_path / "a.toml", start, subjects, "max_iter = 200"))),
                 verbose=False)
    rescaled = solve(resolve(load_problem(write_problem(tmp_path / "b.toml", start, subjects, "max_iter = 200",
                                                        scale_width=7.5, scale_slack=0.01))), verbose=False)
    assert base.success and rescaled.success
    assert rescaled.cost == pytest.approx(base.cost, abs=1e-12, rel=1e-6)
    for a, b in zip(base.estimates, rescaled.estimates):
        assert a.parameter.label == b.parameter.label
        assert b.value == pytest.approx(a.value, rel=1e-6)
    assert rescaled.ident.free[0].scale == 7.5 and base.ident.free[0].scale == pytest.approx(0.54)


def test_objective_gradient_equals_finite_differences(noiseless, rng):
    root, subjects, start = noiseless
    asm = assemble(resolve(load_problem(write_problem(root / "g.toml", start, subjects))))
    x = asm.x0 * (1 + 0.05 * rng.standard_normal(asm.x0.size))
    # the mask, then prior weights and means: the prior terms' gradient is checked too
    ones = np.concatenate([np.ones(asm.measured.size), rng.uniform(0, 2, 2 * asm.n_free)])
    f = ca.Function("f", [asm.nlp["x"], asm.nlp["p"]], [asm.nlp["f"]])
    grad = ca.Function("g", [asm.nlp["x"], asm.nlp["p"]], [ca.gradient(asm.nlp["f"], asm.nlp["x"])])
    exact = np.asarray(grad(x, ones)).ravel()
    for i in rng.choice(x.size, 12, replace=False):
        h = 1e-6 * max(1.0, abs(x[i]))
        xp, xm = x.copy(), x.copy()
        xp[i] += h
        xm[i] -= h
        fd = (float(f(xp, ones)) - float(f(xm, ones))) / (2 * h)
        assert exact[i] == pytest.approx(fd, rel=1e-5, abs=1e-8)


def test_reduced_gradient_through_the_equilibria_equals_finite_differences(noiseless, rng):
    # d cost / d theta with the equilibria eliminated (what the standard errors use)
    # against finite differences of the forward model (equilibria re-solved).
    root, subjects, start = noiseless
    ident = resolve(load_problem(write_problem(root / "r.toml", start, subjects)))
    asm = assemble(ident)
    fn = hill.isometric_function(ident.spec.options.force_length, ident.spec.options.parallel_elastic)
    ones = np.concatenate([np.ones(asm.measured.size), np.zeros(2 * asm.n_free)])  # no priors
    f = ca.Function("f", [asm.nlp["x"], asm.nlp["p"]], [asm.nlp["f"]])

    def cost(z):
        eq = solve_isometric(fn, asm.pair_a, asm.pair_lm, np.asarray(asm.parameter_fn(z)))
        assert eq.converged.all()
        return float(f(np.concatenate([z, eq.fiber_length]), ones)), eq.fiber_length

    z = asm.x0[:asm.n_free] * (1 + 0.03 * rng.standard_normal(asm.n_free))
    _, lce = cost(z)
    x = np.concatenate([z, lce])
    X = asm.nlp["x"]
    gf = ca.Function("gf", [X, asm.nlp["p"]], [ca.gradient(asm.nlp["f"], X)])(x, ones).full().ravel()
    Jg = ca.Function("jg", [X], [ca.jacobian(asm.nlp["g"], X)])(x).full()
    dl_dz = -Jg[:, :asm.n_free] / np.diag(Jg[:, asm.n_free:])[:, None]
    reduced = gf[:asm.n_free] + dl_dz.T @ gf[asm.n_free:]
    for i in range(0, asm.n_free, 3):
        h = 1e-6
        zp, zm = z.copy(), z.copy()
        zp[i] += h
        zm[i] -= h
        fd = (cost(zp)[0] - cost(zm)[0]) / (2 * h)
        assert reduced[i] == pytest.approx(fd, rel=1e-5, abs=1e-9)


def test_iteration_limit_is_reported_as_failure(noiseless, tmp_path):
    root, subjects, start = noiseless
    problem = write_problem(tmp_path / "short.toml", start, subjects)
    result = solve(resolve(load_problem(problem)), {"max_iter": 1}, verbose=False)
    assert not result.success
    assert result.status == "Maximum_Iterations_Exceeded"
    out = tmp_path / "out"
    code = main(["fit", str(problem), "--out", str(out), "--ipopt", "max_iter=1", "--quiet"])
    assert code == 3
    assert not (out / "fit.json").exists() and not (out / "report.md").exists()
    assert json.loads((out / "failure.json").read_text())["success"] is False


@pytest.mark.slow
def test_cli_fit_writes_the_contracted_outputs(noiseless, tmp_path):
    root, subjects, start = noiseless
    problem = write_problem(tmp_path / "cli.toml", start, subjects)
    out = tmp_path / "out"
    assert main(["fit", str(problem), "--out", str(out), "--quiet"]) == 0
    doc = json.loads((out / "fit.json").read_text())
    for key in ("success", "status", "iterations", "wall_time_s", "muscles", "subjects", "rms_Nm"):
        assert key in doc
    assert doc["success"] is True
    assert set(doc["muscles"]) == set(PUBLISHED.muscle_names)
    assert doc["muscles"]["soleus"]["width"] == pytest.approx(truth("fiber_width", "soleus"), rel=1e-4)
    assert doc["muscles"]["soleus"]["tendon_slack_length_m"] == pytest.approx(
        truth("tendon_slack_length", "soleus"), rel=1e-4)
    assert doc["subjects"]["synth1"]["strength_scale"] == pytest.approx(0.8, rel=1e-4)
    assert set(doc["subjects"]["synth0"]["rms_Nm"]) >= {"hip_flexion", "ankle_plantarflexion", "all"}
    assert all(p["standard_error"] is not None for p in doc["parameters"])
    # the resolved problem reruns to the same answer
    again = tmp_path / "again"
    assert main(["fit", str(out / "problem_resolved.toml"), "--out", str(again), "--quiet"]) == 0
    doc2 = json.loads((again / "fit.json").read_text())
    assert doc2["cost"] == pytest.approx(doc["cost"], rel=1e-6, abs=1e-12)
    assert doc["figures"] == ["moments.png", "estimates.png"]
    assert (out / "report.md").stat().st_size > 0 and (out / "moments.png").stat().st_size > 0
    assert not (out / "widths.png").exists()
    # --figures all draws the rest too, and report.md links every one
    every = tmp_path / "every"
    assert main(["fit", str(out / "problem_resolved.toml"), "--out", str(every), "--quiet", "--figures", "all"]) == 0
    doc3 = json.loads((every / "fit.json").read_text())
    # overview, estimates, one per subject, residuals, residual postures, 4 hip x knee maps, widths
    assert len(doc3["figures"]) == 2 + len(doc3["subjects"]) + 2 + 4 + 1
    report = (every / "report.md").read_text()
    for name in doc3["figures"]:
        assert (every / name).stat().st_size > 0 and f"]({name})" in report


def test_subjects_override(noiseless, tmp_path):
    root, subjects, start = noiseless
    spec = load_problem(write_problem(tmp_path / "o.toml", start, tmp_path / "nowhere"))
    ident = resolve(spec, [subjects / "synth1"])
    assert [s.id for s in ident.subjects] == ["synth1"]


@pytest.mark.parametrize("body,fragment,line", [
    ("[model]\ncolour = 1\n", "unknown key 'colour' in [model]", 2),
    ("[modle]\n", "unknown section [modle]", 1),
    ("[parameters.fibre_width]\nlower = 1\n", "unknown parameter 'fibre_width'", 1),
    ("[parameters.fiber_width]\nmuscles = \"all\"\nlowr = 0.1\n", "unknown key 'lowr'", 3),
    ("[parameters.fiber_width]\nlower = 1\nrelative_lower = 0.5\n", "not both", 3),
    ("[parameters.fiber_width]\nscale = -1\n", "scale must be positive", 2),
    ("[fixed]\nfrom_morphology = [\"fiber_width\"]\n[parameters.fiber_width]\nlower = 0.1\n",
     "both fixed from morphology and free", 3),
    ("[objective]\nweighting = \"random\"\n", "objective.weighting", 2),
    ("[model]\nforce_length = \"cubic\"\n", "model.force_length", 2),
])
def test_bad_problem_files_fail_clearly(tmp_path, body, fragment, line):
    path = tmp_path / "bad.toml"
    path.write_text(body)
    with pytest.raises(InputError) as info:
        load_problem(path)
    assert fragment in info.value.message
    assert info.value.line == line
    assert str(path) in str(info.value)


def test_unknown_muscle_and_bounds_excluding_the_start(noiseless, tmp_path):
    root, subjects, start = noiseless
    path = tmp_path / "m.toml"
    path.write_text(f'[model]\nparameters = "published"\n[subjects]\nfolders = ["{subjects}"]\n'
                    '[parameters.fiber_width]\nmuscles = ["soleus", "biceps"]\n')
    with pytest.raises(InputError, match="unknown muscle 'biceps'") as info:
        resolve(load_problem(path))
    assert info.value.line == 6
    path.write_text(f'[model]\nparameters = "published"\n[subjects]\nfolders = ["{subjects}"]\n'
                    '[parameters.fiber_width]\nmuscles = ["soleus"]\nlower = 1.5\nupper = 3\n')
    with pytest.raises(InputError, match="exclude the start value 1.039"):
        resolve(load_problem(path))


def test_no_subjects_fails_clearly(tmp_path):
    path = tmp_path / "n.toml"
    path.write_text('[parameters.fiber_width]\nmuscles = ["soleus"]\n')
    with pytest.raises(InputError, match="no subjects"):
        resolve(load_problem(path))


def test_multistart_keeps_the_best_converged_start(noiseless, tmp_path):
    root, subjects, start = noiseless
    problem = write_problem(tmp_path / "ms.toml", start, subjects, "max_iter = 300")
    problem.write_text(problem.read_text() + "\n[multistart]\nstarts = 3\nseed = 5\n")
    result = solve(resolve(load_problem(problem)), verbose=False)
    assert len(result.starts) == 3
    converged = [s["cost"] for s in result.starts if s["status"] == "Solve_Succeeded"]
    assert result.success and result.cost == pytest.approx(min(converged), rel=1e-12)
    assert result.starts[result.best_start]["cost"] == pytest.approx(result.cost, rel=1e-12)
    assert 1 <= result.n_starts_at_best <= 3
    # each seeded random start has its own, stated iteration limit (the problem's 300 is below the default cap)
    assert "max_iter" not in result.starts[0] and [s["max_iter"] for s in result.starts[1:]] == [300, 300]


def test_the_workers_take_the_longest_starts_first_and_the_record_keeps_its_order(noiseless, tmp_path):
    from myocal.isometric.solve import CONTINUATION, start_order

    x = np.zeros(2)
    assert start_order([x, x, None, x, CONTINUATION], [0, 1, 3, 4]) == [4, 0, 1, 3]
    assert start_order([None, x, x], [1, 2]) == [1, 2]  # no declared start, no continuation
    root, subjects, start = noiseless
    problem = write_problem(tmp_path / "order.toml", start, subjects, "max_iter = 300")
    problem.write_text(problem.read_text() + "\n[multistart]\nstarts = 3\nseed = 5\n")
    ident = resolve(load_problem(problem))
    serial, parallel = solve(ident, verbose=False, workers=1), solve(ident, verbose=False, workers=2)
    assert [s["start"] for s in parallel.starts] == [0, 1, 2]
    assert parallel.starts == serial.starts and parallel.best_start == serial.best_start


def test_a_random_start_stops_at_its_own_limit_and_the_declared_start_does_not(noiseless, tmp_path, monkeypatch):
    from myocal.isometric import solve as solving

    root, subjects, start = noiseless
    monkeypatch.setattr(solving, "RANDOM_START_MAX_ITER", 3)
    problem = write_problem(tmp_path / "cap.toml", start, subjects, "max_iter = 300")
    problem.write_text(problem.read_text() + "\n[multistart]\nstarts = 3\nseed = 5\n")
    result = solve(resolve(load_problem(problem)), verbose=False, workers=1)
    assert result.starts[0]["status"] == "Solve_Succeeded" and result.starts[0]["iterations"] > 3
    for entry in result.starts[1:]:
        assert entry["max_iter"] == 3 and entry["iterations"] <= 3 and entry["status"] == "Maximum_Iterations_Exceeded"
    assert result.success and result.best_start == 0


@pytest.mark.parametrize("body,fragment", [("[multistart]\nstarts = 0\n", "multistart.starts"),
                                           ("[multistart]\nseed = -1\n", "multistart.seed"),
                                           ("[multistart]\ntries = 2\n", "unknown key 'tries'")])
def test_bad_multistart(tmp_path, body, fragment):
    path = tmp_path / "bad.toml"
    path.write_text(body)
    with pytest.raises(InputError, match=fragment):
        load_problem(path)


def test_every_solver_of_one_nlp_uses_its_structured_derivatives_even_after_a_limited_memory_one():
    """Solvers of one NLP (warm starts, the profile's tolerance) take the derivatives formed from its
    structure; a limited-memory solver takes no Hessian (found by review: a later solver crashed), and a
    solver whose derivatives CasADi forms itself takes the same iterates to the same optimum."""
    from myocal.isometric.nlp import _solver
    from myocal.isometric.solve import _ipopt_options

    ident = resolve(load_problem(ROOT / "problems" / "width_slack.toml"))
    asm = compiled(ident)
    lbfgs = _solver(ident, asm, _ipopt_options(ident, {"hessian_approximation": "limited-memory"}, False, False))
    assert not lbfgs.has_function("nlp_hess_l")
    assert asm.derivatives.hessian._make is not None  # and the Hessian is not even formed for it
    exact = _solver(ident, asm, _ipopt_options(ident, None, False, False))
    warm_options = _ipopt_options(ident, None, False, True)
    warm = _solver(ident, asm, warm_options)
    assert exact.has_function("nlp_hess_l") and warm.has_function("nlp_hess_l") and len(asm.solvers) == 3
    assert asm.nlp["g"].numel() == 2 * asm.n_lce  # force balances, then the stable branch (no PEE)
    # the warm solver built on the exact one's derivatives takes the iterates of one that formed its own:
    # the same derivatives to rounding, so the first iterations agree far beyond the solver's tolerance (a
    # whole run of this non-convex NLP with its operating-range inequalities may part at a bifurcation)
    fresh_options = {**warm_options, "max_iter": 15}
    fresh = ca.nlpsol("fresh", "ipopt", asm.nlp, {"ipopt": fresh_options, "print_time": False})
    short = _solver(ident, asm, fresh_options)
    x0 = next(iter(start_points(ident, asm)))
    p = np.concatenate([nlp_parameters(ident.free, np.ones(asm.measured.size), 1.0, priors=False), asm.data])
    a = fresh(x0=x0, lbx=asm.lbx, ubx=asm.ubx, lbg=asm.lbg, ubg=asm.ubg, p=p)
    b = short(x0=x0, lbx=asm.lbx, ubx=asm.ubx, lbg=asm.lbg, ubg=asm.ubg, p=p)
    assert short.stats()["iter_count"] == fresh.stats()["iter_count"] == 15
    assert np.allclose(np.asarray(b["x"]), np.asarray(a["x"]), rtol=1e-6, atol=1e-9)
    warm = short
    # at the optimum, the Hessian the solvers use against the one CasADi formed for the fresh solver
    lam = np.asarray(b["lam_g"]).ravel()
    ours = np.asarray(ca.densify(warm.get_function("nlp_hess_l")(b["x"], p, 1.0, lam)))
    theirs = np.triu(np.asarray(ca.densify(fresh.get_function("nlp_hess_l")(b["x"], p, 1.0, lam))))
    assert np.allclose(ours, theirs, rtol=1e-11, atol=1e-11 * np.abs(theirs).max())


def _casadis_own_derivatives(asm):
    """The gradient, constraint Jacobian and Lagrangian Hessian CasADi forms of the same f and g."""
    x, p, f, g = asm.nlp["x"], asm.nlp["p"], asm.nlp["f"], asm.nlp["g"]
    lam_f, lam_g = ca.SX.sym("lam_f"), ca.SX.sym("lam_g", g.numel())
    return ca.Function("reference", [x, p, lam_f, lam_g], [
        ca.gradient(f, x), ca.jacobian(g, x), ca.triu(ca.hessian(lam_f * f + ca.dot(lam_g, g), x)[0])])


@pytest.mark.parametrize("problem,effects,template,log_priors", [
    ("width_slack.toml", (), False, False),
    ("width_slack.toml", ("activation_deficit", "angle_offset", "passive_joint_moment"), False, False),
    ("width_slack.toml", ("coactivation", "optimal_length_scale"), False, False),
    ("width_slack.toml", ("moment_arm_variation",), False, True),
    ("width_slack_prior.toml", (), False, False),
    ("width_slack_calibrated_pee.toml", (), False, False),
    ("width_slack_anatomical.toml", ("activation_deficit",), False, False),
    ("width_slack.toml", (), True, True),
])
def test_structured_derivatives_equal_casadis_own(problem, effects, template, log_priors):
    """The NLP's gradient, constraint Jacobian and exact Lagrangian Hessian formed per (data point,
    muscle) pair (with the curvature of effects, priors, and a template's data as parameters) against
    CasADi's own derivatives of the same f and g, at random points, multipliers and NLP parameters."""
    from dataclasses import replace

    from myocal.isometric.effects import make_effect

    ident = resolve(load_problem(ROOT / "problems" / problem))
    for name in effects:
        ident = ident.with_effect(make_effect(name))
    if template:
        ident = replace(ident, subjects=ident.subjects[:1])
    if log_priors:  # log-normal priors on every positive parameter
        ident = replace(ident, free=[replace(f, prior_mean=np.log(f.start) if f.start > 0 else f.start,
                                             prior_sd=0.2, prior_log=f.start > 0) for f in ident.free])
    asm = assemble(ident, template=template)
    mine = asm.derivatives.for_solver({})
    reference = _casadis_own_derivatives(asm)
    rng = np.random.default_rng(7)
    n_p = asm.nlp["p"].numel() - asm.data.size
    for _ in range(2):
        x = asm.x0 * (1 + 0.05 * rng.standard_normal(asm.x0.size))
        p = np.concatenate([rng.uniform(0.0, 1.5, n_p), asm.data])
        sigma, lam = rng.uniform(0.1, 2.0), rng.standard_normal(asm.nlp["g"].numel())
        grad, jac, hess = (np.asarray(ca.densify(v)) for v in reference(x, p, sigma, lam))
        upper = mine["hess_lag"](x, p, sigma, lam)
        assert upper.sparsity().is_triu()
        # two sums of the same terms in another order: agreement to rounding of the largest term, not to the bit
        assert np.allclose(np.asarray(mine["grad_f"](x, p)[1]).ravel(), grad.ravel(), rtol=1e-10,
                           atol=1e-10 * max(1.0, np.abs(grad).max()))
        assert np.allclose(np.asarray(ca.densify(mine["jac_g"](x, p)[1])), jac, rtol=1e-10,
                           atol=1e-10 * max(1.0, np.abs(jac).max()))
        assert np.allclose(np.asarray(ca.densify(upper)), hess, rtol=1e-11, atol=1e-11 * np.abs(hess).max())
        assert np.abs(hess[:asm.n_free, :asm.n_free]).max() > 1e-3  # not a comparison of zeros
        # the Jacobians of the analysis (errors and equilibria in x)
        je, jg = (np.asarray(ca.densify(f(x, *([asm.data] if template else [])))) for f in
                  (asm.template or asm).jacobian_fns)
        xs = asm.nlp["x"]
        data = [ca.DM(asm.data)] if template else []
        ref_e = ca.Function("je", [xs], [ca.jacobian((asm.template or asm).error_fn(xs, *data), xs)])(x)
        ref_e = np.asarray(ca.densify(ref_e))
        assert np.allclose(je, ref_e, rtol=1e-10, atol=1e-10 * max(1.0, np.abs(ref_e).max()))
        assert np.allclose(jg, jac[:asm.n_lce], rtol=1e-10, atol=1e-10 * max(1.0, np.abs(jac).max()))


def test_a_large_fit_has_its_objective_scaled_for_ipopt_to_the_same_optimum(tmp_path, monkeypatch):
    """Beyond OBJECTIVE_REFERENCE_POINTS data points Ipopt gets obj_scaling_factor = reference / points (a
    sum over 90 000 points broke its barrier update); the optimum, cost and standard errors stay those of
    the unscaled NLP, and a problem file's own obj_scaling_factor wins."""
    from myocal.isometric import solve as identification
    from myocal.isometric.solve import _ipopt_options

    subjects = make_subjects(tmp_path / "subjects", noise_sd=2.0, seed=3)
    start = write_leg_file(tmp_path / "start.toml", PUBLISHED, widths=0.54, slack_factor=1.04)
    ident = resolve(load_problem(write_problem(tmp_path / "p.toml", start, subjects)))
    points = sum(len(s.data) for s in ident.subjects)
    assert "obj_scaling_factor" not in _ipopt_options(ident, None, False, False)
    plain = solve(ident, verbose=False)
    monkeypatch.setattr(identification, "OBJECTIVE_REFERENCE_POINTS", points // 10)
    assert _ipopt_options(ident, None, False, True)["obj_scaling_factor"] == pytest.approx((points // 10) / points)
    scaled = solve(resolve(load_problem(tmp_path / "p.toml")), verbose=False)
    assert plain.success and scaled.success
    assert scaled.ipopt_options["obj_scaling_factor"] == pytest.approx((points // 10) / points)
    assert scaled.cost == pytest.approx(plain.cost, rel=1e-8)
    for a, b in zip(plain.estimates, scaled.estimates):
        assert b.value == pytest.approx(a.value, rel=1e-5, abs=1e-9)
        if a.standard_error is not None:
            assert b.standard_error == pytest.approx(a.standard_error, rel=1e-4)
    own = resolve(load_problem(write_problem(tmp_path / "q.toml", start, subjects, "obj_scaling_factor = 0.5")))
    assert _ipopt_options(own, None, False, False)["obj_scaling_factor"] == 0.5


def test_a_fit_without_any_start_to_report_writes_its_failure_record(noiseless, tmp_path, monkeypatch):
    # no start point has an isometric equilibrium: no result, exit 3, and failure.json holds every start's record
    from myocal.isometric import solve as solving

    root, subjects, start = noiseless
    problem = write_problem(tmp_path / "none.toml", start, subjects, "max_iter = 300")
    problem.write_text(problem.read_text() + "\n[multistart]\nstarts = 3\nseed = 5\n")
    monkeypatch.setattr(solving, "start_points", lambda ident, asm: iter([None, None, None]))
    out = tmp_path / "out"
    assert main(["fit", str(problem), "--out", str(out), "--quiet"]) == 3
    assert not (out / "fit.json").exists()
    doc = json.loads((out / "failure.json").read_text())
    assert doc["success"] is False and "no start point had an isometric equilibrium" in doc["status"]
    assert [(s["start"], s["status"], s["cost"]) for s in doc["starts"]] == [
        (k, "no equilibrium at the start point", None) for k in range(3)]
    assert doc["iterations"] == 0 and doc["problem_file"] == str(problem)


def test_a_start_whose_cost_is_not_finite_is_recorded_without_one():
    # JSON has no NaN: fit.json and failure.json must still be written (atomic_write_json refuses NaN)
    from myocal.reports.fit import starts_json

    starts = [{"start": 0, "status": "Invalid_Number_Detected", "cost": float("nan"), "iterations": 3},
              {"start": 1, "status": "Solve_Succeeded", "cost": 0.5, "iterations": 9},
              {"start": 2, "status": "no equilibrium at the start point", "cost": None, "iterations": 0}]
    assert [s["cost"] for s in starts_json(starts)] == [None, 0.5, None]
    assert json.loads(json.dumps(starts_json(starts), allow_nan=False))[1] == starts[1]
