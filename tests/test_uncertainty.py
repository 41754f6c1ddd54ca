"""Trust in estimates: declared noise, identifiability directions, profile-likelihood intervals, priors."""

import json

import numpy as np
import pytest

from fitting import EXTRAPOLATING, make_subjects, write_leg_file, write_problem
from myocal.body.leg import load_leg
from myocal.cli import main
from myocal.errors import InputError
from myocal.isometric.nlp import compiled
from myocal.isometric.profile import profile_likelihood
from myocal.isometric.resolution import noise_sd_Nm, resolve
from myocal.isometric.solve import nlp_parameters, solve, total_jacobian
from myocal.isometric.problem import load_problem, resolved_toml
from myocal.isometric.uncertainty import CHI2_95, combination_text

PUBLISHED = load_leg()
TRUE_STRENGTH = {"synth0": 1.0, "synth1": 0.8}
NOISE = "\n[objective]\nnoise_sd_Nm = 2.0\n"


def truth(p):
    if p.name == "strength_scale":
        return TRUE_STRENGTH[p.subject]
    return getattr(PUBLISHED.muscles[PUBLISHED.index(p.muscle)].parameters, p.name)


@pytest.fixture(scope="module")
def noisy(tmp_path_factory):
    root = tmp_path_factory.mktemp("uncertainty")
    subjects = make_subjects(root / "subjects", noise_sd=2.0, seed=11)
    start = write_leg_file(root / "start.toml", PUBLISHED, widths=0.54, slack_factor=1.04)
    return root, subjects, start


def _problem(root, start, subjects, name, extra=NOISE, **kw):
    return load_problem(write_problem(root / f"{name}.toml", start, subjects, extra=extra, **kw))


# --- problem files -------------------------------------------------------------------------------


def _with(tmp_path, objective="", width_extra=""):
    path = tmp_path / "p.toml"
    path.write_text(f"""[model]
parameters = "published"
[subjects]
folders = ["."]
[parameters.fiber_width]
muscles = ["vasti"]
{width_extra}
[objective]
{objective}
""")
    return path


@pytest.mark.parametrize("objective, width_extra, message, line", [
    ("noise_sd_Nm = -2", "", "positive number", 9),
    ("noise_sd_Nm = 2\nweighting = \"task_peak\"", "", "contradict", 10),
    ("weighting = \"noise\"", "", "needs noise_sd_Nm", 9),
    ("noise_sd_relative = 5.0e1", "", "percentage", 9),
    ("", "prior_relative_sd = 0.3", "without a prior", 7),
    ("", "prior = \"published\"", "needs prior_relative_sd", 7),
    ("", "prior = \"paper\"\nprior_relative_sd = 0.3", "must be \"published\"", 7),
    ("", "prior = {mean = 0.5}", "exactly one of sd and relative_sd", 7),
    ("", "prior = {mean = 0.5, sd = 0}", "positive number", 7),
    ("", "prior = {mean = 0.5, sigma = 1}", "unknown key", 7),
])
def test_bad_noise_and_prior_declarations_name_their_line(tmp_path, objective, width_extra, message, line):
    with pytest.raises(InputError, match=message) as info:
        load_problem(_with(tmp_path, objective, width_extra))
    assert f":{line}" in str(info.value)


def test_noise_and_priors_round_trip_through_the_resolved_problem(tmp_path):
    spec = load_problem(_with(tmp_path, "noise_sd_Nm = 1.5\nnoise_sd_relative = 0.04",
                              "prior = \"published\"\nprior_relative_sd = 0.3"))
    assert (spec.weighting, spec.noise_sd_Nm, spec.noise_sd_relative) == ("noise", 1.5, 0.04)
    again = tmp_path / "again.toml"
    again.write_text(resolved_toml(spec, [tmp_path]))
    spec2 = load_problem(again)
    assert (spec2.weighting, spec2.noise_sd_Nm, spec2.noise_sd_relative) == ("noise", 1.5, 0.04)
    assert spec2.parameters[0].prior == spec.parameters[0].prior == ("published", None, None, 0.3)


def test_declared_noise_weights_each_error_by_its_sd(noisy):
    root, subjects, start = noisy
    spec = _problem(root, start, subjects, "w", extra="\n[objective]\nnoise_sd_Nm = 3.0\nnoise_sd_relative = 0.04\n")
    ident = resolve(spec)
    s = ident.subjects[0]
    sd = noise_sd_Nm(s, spec)
    task = s.data.tasks[0]
    peak = np.abs(s.data.select(task).moment_Nm).max()
    assert sd[0] == pytest.approx(np.hypot(3.0, 0.04 * peak))
    asm = compiled(ident)
    np.testing.assert_allclose(asm.weights[:len(sd)], 1 / sd)


# --- identifiability ---------------------------------------------------------------------------


def test_strength_traded_against_every_fmax_is_named_as_the_non_identifiable_direction(noisy, tmp_path):
    # M = s * Fmax_m * f(...): a shared strength scale up and every Fmax down by the same factor
    # leaves every moment unchanged, exactly
    root, subjects, start = noisy
    problem = tmp_path / "fmax.toml"
    problem.write_text(f"""[model]
parameters = "{start}"
parallel_elastic = false
[subjects]
folders = ["{subjects}"]
[parameters.max_isometric_force]
muscles = "all"
relative_lower = 0.3
relative_upper = 3.0
[parameters.strength_scale]
sharing = "shared"
lower = 0.2
upper = 5.0
[objective]
noise_sd_Nm = 2.0
{EXTRAPOLATING}""")
    result = solve(resolve(load_problem(problem)), verbose=False)
    assert result.success
    info = result.information
    assert not result.identifiable and info.condition_number > 1e8
    null = [d for d in info.directions if not d["identifiable"]]
    assert len(null) == 1
    combo = null[0]["combination"]
    labels = {f"max_isometric_force[{m}]" for m in PUBLISHED.muscle_names} | {"strength_scale"}
    assert set(combo) == labels
    signs = {np.sign(w) for k, w in combo.items() if k != "strength_scale"}
    assert signs == {-np.sign(combo["strength_scale"])}
    # it is a null vector of the sensitivities: moving along it changes no error (to first order)
    J, _ = total_jacobian(result.assembly, result.x, result.ident.free)
    scales = np.array([f.scale for f in result.ident.free])
    v = np.array([combo.get(f.label, 0.0) for f in result.ident.free])
    # (loadings are rounded to 4 decimals in the report)
    assert np.linalg.norm((J * scales) @ v) < 1e-3 * np.linalg.norm(J * scales, 2)
    # no standard error for any of them, and the reason names the combination
    for e in result.estimates:
        assert e.standard_error is None and "do not determine" in e.reason
    assert "strength_scale" in combination_text(combo)
    # a prior on the strength scale settles the direction: every parameter gets its SE back
    problem.write_text(problem.read_text().replace('sharing = "shared"', 'sharing = "shared"\nprior = {mean = 0.9, sd = 0.01}'))
    with_prior = solve(resolve(load_problem(problem)), verbose=False)
    assert all(e.standard_error is not None for e in with_prior.estimates)
    assert not with_prior.identifiable  # the data alone still do not


def test_well_posed_generated_fit_is_identifiable_with_every_interval(noisy):
    root, subjects, start = noisy
    result = solve(resolve(_problem(root, start, subjects, "ok")), verbose=False)
    assert result.success and result.identifiable
    assert result.information.condition_number < 1e8
    for e in result.estimates:
        iv = e.interval()
        assert iv["ci_method"] == "wald" and iv["ci95_lower"] < e.value < iv["ci95_upper"]


# --- profile likelihood ---------------------------------------------------------------------------


@pytest.mark.slow
def test_profile_interval_ends_are_where_the_cost_rises_by_the_chi_square_quantile(noisy):
    root, subjects, start = noisy
    result = solve(resolve(_problem(root, start, subjects, "prof")), verbose=False)
    assert result.success
    profiles = profile_likelihood(result)
    assert len(profiles) == len(result.estimates)
    asm, ident = result.assembly, result.ident
    from myocal.isometric.nlp import _solver
    from myocal.isometric.solve import _ipopt_options

    solver = _solver(ident, asm, _ipopt_options(ident, {"tol": 1e-8}, False, warm=True))
    p = nlp_parameters(ident.free, result.mask)
    checked = 0
    for j, e in enumerate(result.estimates):
        pr = e.profile
        assert pr.open_at is None, (e.parameter.label, pr.open_reasons)
        assert pr.ci95_lower < e.value < pr.ci95_upper
        wald = 1.959963984540054 * e.standard_error
        # near-quadratic here: the profile interval is close to the Wald interval
        assert (pr.ci95_upper - pr.ci95_lower) == pytest.approx(2 * wald, rel=0.25), e.parameter.label
        if e.parameter.name == "fiber_width" and checked < 3:
            for end in (pr.ci95_lower, pr.ci95_upper):
                lbx, ubx, x0 = asm.lbx.copy(), asm.ubx.copy(), result.x.copy()
                lbx[j] = ubx[j] = x0[j] = end / e.parameter.scale
                sol = solver(x0=x0, lbx=lbx, ubx=ubx, lbg=asm.lbg, ubg=asm.ubg, p=p)
                assert str(solver.stats()["return_status"]) == "Solve_Succeeded"
                rise = 2 * (float(sol["f"]) - result.cost) / result.information.noise_variance
                assert rise == pytest.approx(CHI2_95, rel=0.05), e.parameter.label
            checked += 1
    assert checked == 3


@pytest.mark.slow
def test_a_profile_that_reaches_a_bound_leaves_the_interval_open_there(noisy, tmp_path):
    root, subjects, start = noisy
    first = solve(resolve(_problem(root, start, subjects, "free")), verbose=False)
    vasti = next(e for e in first.estimates if e.parameter.label == "fiber_width[vasti]")
    # a bound just above the estimate, inside its interval
    ident = resolve(_problem(root, start, subjects, "bounded"))
    j = next(k for k, f in enumerate(ident.free) if f.label == "fiber_width[vasti]")
    from dataclasses import replace

    ident.free[j] = replace(ident.free[j], upper=vasti.value + 0.3 * vasti.standard_error)
    result = solve(ident, verbose=False)
    profile_likelihood(result)
    pr = result.estimates[j].profile
    assert pr.open_at == "upper" and pr.ci95_upper is None and pr.open_reasons == {"upper": "bound"}
    assert pr.ci95_lower is not None and pr.ci95_lower < result.estimates[j].value


def _coverage(replicates, seed0=100, noise=2.0, tmp=None):
    covered = total = 0
    start = write_leg_file(tmp / "start.toml", PUBLISHED, widths=0.54, slack_factor=1.04)
    for k in range(replicates):
        subjects = make_subjects(tmp / f"rep{k}", noise_sd=noise, seed=seed0 + k)
        result = solve(resolve(_problem(tmp, start, subjects, f"rep{k}")), verbose=False)
        assert result.success, result.status
        profile_likelihood(result)
        for e in result.estimates:
            iv = e.interval()
            lo = -np.inf if iv["ci95_lower"] is None else iv["ci95_lower"]
            hi = np.inf if iv["ci95_upper"] is None else iv["ci95_upper"]
            covered += lo <= truth(e.parameter) <= hi
            total += 1
    return covered, total


@pytest.mark.slow
def test_profile_intervals_cover_the_truth_in_noisy_replicates_smoke(tmp_path):
    # 5 replicates here (make bench: 50).  With a true 95 % coverage, fewer than 80 % of
    # 90 intervals covering has a probability below 1e-6.
    covered, total = _coverage(5, tmp=tmp_path)
    assert total == 90 and covered / total >= 0.8, (covered, total)


# --- priors ----------------------------------------------------------------------------------------


def test_a_tight_prior_holds_its_parameter_and_a_vague_one_leaves_the_data_in_charge(noisy):
    root, subjects, start = noisy
    label = "fiber_width[glutei]"

    def fit(prior, name):
        # one width free (a prior table applies to every muscle it lists), with the slacks and strengths
        spec_path = write_problem(root / f"{name}.toml", start, subjects, extra=NOISE)
        text = spec_path.read_text().replace('[parameters.fiber_width]\nmuscles = "all"',
                                             '[parameters.fiber_width]\nmuscles = ["glutei"]'
                                             + (f"\nprior = {prior}" if prior else ""))
        spec_path.write_text(text)
        r = solve(resolve(load_problem(spec_path)), verbose=False)
        assert r.success
        return next(e for e in r.estimates if e.parameter.label == label), r

    base, _ = fit(None, "np")
    mean = base.value + 2 * base.standard_error  # near: where the model is nearly linear
    tight, _ = fit(f"{{mean = {mean}, sd = {base.standard_error / 100}}}", "tight")
    assert tight.value == pytest.approx(mean, abs=base.standard_error / 20)
    assert tight.standard_error == pytest.approx(base.standard_error / 100, rel=0.01)
    vague, r = fit(f"{{mean = {mean}, sd = {base.standard_error * 100}}}", "vague")
    assert vague.value == pytest.approx(base.value, abs=base.standard_error / 100)
    assert vague.standard_error == pytest.approx(base.standard_error, rel=0.01)
    # in between, the posterior is the precision-weighted mean (to first order): shrinkage by w
    # equal prior and data precision: (nearly, the model is not linear) half way, and SD / sqrt(2)
    mid, _ = fit(f"{{mean = {mean}, sd = {base.standard_error}}}", "mid")
    assert mid.value == pytest.approx(base.value + 1.0 * base.standard_error, abs=0.15 * base.standard_error)
    assert mid.standard_error == pytest.approx(base.standard_error / np.sqrt(2), rel=0.1)


def test_priors_with_an_estimated_noise_take_it_from_a_prior_free_first_fit(noisy, tmp_path):
    root, subjects, start = noisy
    path = write_problem(tmp_path / "est.toml", start, subjects)
    path.write_text(path.read_text().replace('[parameters.fiber_width]\nmuscles = "all"',
                                             '[parameters.fiber_width]\nmuscles = "all"\nprior = "published"\n'
                                             'prior_relative_sd = 0.3'))
    out = tmp_path / "out"
    assert main(["fit", str(path), "--out", str(out), "--quiet", "--figures", "none"]) == 0
    doc = json.loads((out / "fit.json").read_text())
    assert doc["noise"]["source"] == "residual"
    stage = doc["priors"]["prior_free_stage"]
    assert stage["status"] == "Solve_Succeeded" and stage["noise_sd_weighted"] > 0
    widths = [p for p in doc["parameters"] if p["name"] == "fiber_width"]
    for p in widths:
        pub = p["prior"]["mean"]
        assert pub == truth(type("P", (), {"name": "fiber_width", "muscle": p["muscle"]}))
        assert p["prior"]["sd"] == pytest.approx(0.3 * pub)
        assert p["prior"]["held_by_prior"] in (True, False)
    assert "Priors (MAP estimation)" in (out / "report.md").read_text()


# --- the command -----------------------------------------------------------------------------------


@pytest.mark.slow
def test_fit_profile_writes_the_interval_keys_and_the_figure(noisy, tmp_path):
    root, subjects, start = noisy
    path = write_problem(tmp_path / "cli.toml", start, subjects, extra=NOISE)
    out = tmp_path / "out"
    assert main(["fit", str(path), "--out", str(out), "--quiet", "--profile"]) == 0
    doc = json.loads((out / "fit.json").read_text())
    for p in doc["parameters"]:
        assert p["ci_method"] == "profile_likelihood"
        assert p["ci95_lower"] < p["value"] < p["ci95_upper"] and p["open_at"] is None
        assert len(p["profile"]["values"]) == len(p["profile"]["delta_chi2"]) >= 3
    ident = doc["identifiability"]
    assert ident["identifiable"] and ident["condition_number"] > 1 and isinstance(ident["directions"], list)
    assert doc["noise"]["source"] == "declared" and 0.5 < doc["noise"]["chi2_per_dof"] < 2
    assert "profiles.png" in doc["figures"] and (out / "profiles.png").stat().st_size > 0
    # without --profile: Wald intervals
    out2 = tmp_path / "out2"
    assert main(["fit", str(path), "--out", str(out2), "--quiet", "--figures", "none"]) == 0
    doc2 = json.loads((out2 / "fit.json").read_text())
    assert {p["ci_method"] for p in doc2["parameters"]} == {"wald"}


# --- noise from the data file, and the shipped subjects ---------------------------------------------


def test_the_data_files_sd_column_is_read_checked_and_required_when_declared(noisy, tmp_path):
    from myocal.isometric.subjects import read_isometric_csv

    good = tmp_path / "good.csv"
    good.write_text("task,hip_flexion_deg,knee_flexion_deg,ankle_dorsiflexion_deg,moment_Nm,moment_sd_Nm\n"
                    "knee_extension,80,30,0,150.0,12.5\nknee_extension,80,60,0,180.0,14.0\n")
    data = read_isometric_csv(good)
    np.testing.assert_array_equal(data.moment_sd_Nm, [12.5, 14.0])
    np.testing.assert_array_equal(data.select(data.tasks[0]).moment_sd_Nm, [12.5, 14.0])
    bad = tmp_path / "bad.csv"
    bad.write_text(good.read_text().replace("14.0", "-1"))
    with pytest.raises(InputError, match="must be positive") as info:
        read_isometric_csv(bad)
    assert ":3:6" in str(info.value)
    root, subjects, start = noisy  # generated subjects have no SD column
    spec = _problem(root, start, subjects, "fromdata", extra="\n[objective]\nnoise_sd_from_data = true\n")
    with pytest.raises(InputError, match="no moment_sd_Nm column"):
        compiled(resolve(spec))


@pytest.mark.study  # 4-5 min: 2 x 20 profile walks of the bounded shipped fits; `make bench` runs it
def test_shipped_subjects_every_parameter_has_an_interval_or_a_reason():
    # the 'done when' of the trust issue, on problems/width_slack_prior.toml (published priors,
    # 30 % SD; noise: the between-subject SD of Anderson et al. 2007) and width_slack.toml
    from pathlib import Path

    root = Path(__file__).resolve().parents[1] / "problems"
    for name in ("width_slack.toml", "width_slack_prior.toml"):
        result = solve(resolve(load_problem(root / name)), verbose=False)
        assert result.success, (name, result.status)
        profile_likelihood(result)
        for e in result.estimates:
            iv = e.interval()
            has_interval = iv["ci95_lower"] is not None or iv["ci95_upper"] is not None
            assert has_interval or e.reason, (name, e.parameter.label)
            if iv["open_at"]:
                assert e.profile.open_reasons, (name, e.parameter.label)
    # with the priors every interior parameter has a posterior SD
    assert all(e.standard_error is not None for e in result.estimates if e.at_bound is None)


# --- a calibration applied to new people ------------------------------------------------------------


@pytest.mark.slow
def test_a_calibration_validated_on_new_subjects_and_baked_to_a_leg_toml(noisy, tmp_path):
    from myocal.body.leg import load_leg as read_leg
    from myocal.body.parameter_sets import leg_from_fit

    root, subjects, start = noisy
    cal = tmp_path / "cal"
    assert main(["fit", str(write_problem(tmp_path / "cal.toml", start, subjects, extra=NOISE)), "--out", str(cal),
                 "--quiet", "--figures", "none"]) == 0
    # the leg TOML of the calibration reads back to exactly the fitted values
    leg_file = tmp_path / "calibrated.toml"
    assert main(["params", str(cal / "fit.json"), "--out", str(leg_file)]) == 0
    baked, direct = read_leg(leg_file), leg_from_fit(cal / "fit.json")
    for a, b in zip(baked.muscles, direct.muscles):
        assert a.parameters == b.parameters and a.path == b.path
    assert main(["params", str(cal / "fit.json"), "--out", str(tmp_path / "x.txt")]) == 2
    # new subjects (other sizes and noise), only their strength free: a validation of the calibration
    new = make_subjects(tmp_path / "new", noise_sd=2.0, n_subjects=4, seed=99)
    for params in (cal / "fit.json", leg_file):
        problem = tmp_path / f"val_{params.suffix[1:]}.toml"
        problem.write_text(f"""[model]
parameters = "{params}"
parallel_elastic = false
[subjects]
folders = ["{new}"]
[parameters.strength_scale]
lower = 0.1
upper = 5.0
[objective]
noise_sd_Nm = 2.0
{EXTRAPOLATING}""")
        out = tmp_path / f"val_{params.suffix[1:]}"
        assert main(["fit", str(problem), "--out", str(out), "--quiet", "--figures", "none"]) == 0
        doc = json.loads((out / "fit.json").read_text())
        assert doc["rms_Nm"] < 3.0  # the calibration carries over: noise level on unseen subjects
        if params.suffix == ".json":
            assert doc["calibration"]["fit_file"] == str(cal / "fit.json")
            assert "The calibration on new subjects" in (out / "report.md").read_text()
        else:
            assert doc["calibration"] is None


@pytest.mark.parametrize("loading,identifiable", [(1e-7, True), (0.02, False)])
def test_a_tiny_reach_into_a_flat_direction_leaves_a_parameter_determined(loading, identifiable):
    """The shipped fit: the gastrocnemius pair (insensitive) spans a flat direction that the soleus reaches
    by 1e-7, which made it 'not identifiable' although its profile interval is finite: within the bounds
    the flat direction moves it by far less than its SE. A loading of 0.02 moves it by more."""
    from myocal.isometric.identification import FreeParameter
    from myocal.isometric.uncertainty import information

    rng = np.random.default_rng(3)
    J = rng.standard_normal((60, 5))
    v = np.array([loading, 0.0, 0.93, -0.37, 0.0])
    v /= np.linalg.norm(v)
    J -= np.outer(J @ v, v)  # v is now an exact null direction of J' J
    free = [FreeParameter(n, None, None, 1.0, 0.1, 10.0, 1.0) for n in ("a", "b", "c", "d", "e")]
    info = information(J, rng.standard_normal(60), free, np.ones(60), [None] * 5, True, 1.0)
    assert info.reasons[2] and info.reasons[3]  # the pair itself stays undetermined
    assert bool(np.isfinite(info.se[0]) and not info.reasons[0]) == identifiable, (info.se[0], info.reasons[0])
    assert np.isfinite(info.se[1]) and np.isfinite(info.se[4])


def test_a_parameter_spread_thinly_over_a_degenerate_null_space_is_still_undetermined():
    """Many null directions: small loadings on each eigenvector can add up to a large projection on
    their span; the rule must not depend on how the degenerate eigenvectors are rotated."""
    from myocal.isometric.identification import FreeParameter
    from myocal.isometric.uncertainty import information

    rng = np.random.default_rng(5)
    n, k = 30, 20
    # a 20-dimensional null space that parameter 0 reaches by 9e-4 along each of its basis vectors:
    # 4e-3 in all, above the 1e-3 threshold, while each single loading is below it
    basis = np.vstack([np.full(k, 9e-4), np.linalg.qr(rng.standard_normal((n - 1, k)))[0]])
    null = np.linalg.qr(basis)[0]
    J = rng.standard_normal((200, n))
    J -= (J @ null) @ null.T
    free = [FreeParameter(f"p{j}", None, None, 1.0, 0.1, 10.0, 1.0) for j in range(n)]
    info = information(J, rng.standard_normal(200), free, np.ones(200), [None] * n, True, 1.0)
    reach = np.linalg.norm(null[0])
    assert 3e-3 < reach < 5e-3 and np.abs(null[0]).max() < 1e-3
    assert info.reasons[0] and not np.isfinite(info.se[0]), (reach, info.reasons[0])


@pytest.mark.parametrize("relative", [1e-10, 1e-12])
def test_a_weak_but_resolved_direction_is_judged_by_its_variance_not_by_the_bounds(relative):
    """An eigenvalue 1e-10 of the largest is tiny but real: a 9e-4 loading on it adds a variance far above
    the parameter's own (SE 90 instead of 0.7), so the parameter is not identifiable (found by review)."""
    from myocal.isometric.identification import FreeParameter
    from myocal.isometric.uncertainty import information

    rng = np.random.default_rng(8)
    n = 6
    Q = np.linalg.qr(rng.standard_normal((n, n)))[0]
    v = np.array([9e-4, 0.0, 0.8, -0.6, 0.0, 0.0])
    v /= np.linalg.norm(v)
    Q[:, 0] = v
    Q = np.linalg.qr(Q)[0]
    lam = np.array([relative, 1.0, 2.0, 3.0, 4.0, 5.0])
    F = (Q * lam) @ Q.T
    J = np.linalg.cholesky(F + 1e-300 * np.eye(n)).T  # J' J = F
    free = [FreeParameter(f"p{j}", None, None, 1.0, 0.1, 10.0, 1.0) for j in range(n)]
    info = information(J, np.zeros(n), free, np.ones(n), [None] * n, True, 1.0)
    assert info.reasons[0] and not np.isfinite(info.se[0]), (info.se[0], info.reasons[0])


def test_the_sparse_total_jacobian_and_information_agree_with_the_dense_ones(noisy):
    """A large shared fit keeps the total derivative sparse (``DENSE_JACOBIAN_LIMIT``): the same numbers as
    the dense path, at a fit's optimum and at its start, with points held out and parameters at a bound."""
    import casadi as ca
    from myocal.isometric.uncertainty import information

    root, subjects, start = noisy
    result = solve(resolve(_problem(root, start, subjects, "sparse")), verbose=False)
    ident, asm = result.ident, result.assembly
    scales = np.array([f.scale for f in ident.free])

    def dense_reference(x):  # the implicit function theorem with dense matrices (the form used before)
        Je, Jg = (fn(x) for fn in asm.jacobian_fns)
        nz = asm.n_free
        dl_dz = -np.array(Jg[:, :nz]) / np.array(ca.diag(Jg[:, nz:])).ravel()[:, None]
        return (np.array(Je[:, :nz]) + np.array(ca.mtimes(Je[:, nz:], ca.DM(dl_dz)))) / scales[None, :]

    for x in (result.x, asm.x0):
        dense, e_dense = total_jacobian(asm, x, ident.free)
        sparse, e_sparse = total_jacobian(asm, x, ident.free, dense=False)
        assert isinstance(sparse, ca.DM) and sparse.nnz() < dense.size
        reference = dense_reference(x)
        assert np.abs(reference).max() > 0 and np.all(np.isfinite(reference))
        # the same numbers within rounding: sparse and dense products may sum in another order (and a BLAS
        # of another CPU make in another one again), so each entry agrees to a few ulps of its row's scale
        row_scale = np.abs(reference).max(axis=1, keepdims=True) + np.finfo(float).tiny
        ulps = 64 * np.finfo(float).eps
        assert np.all(np.abs(dense - reference) <= ulps * row_scale)
        assert np.all(np.abs(np.array(sparse) - reference) <= ulps * row_scale)
        np.testing.assert_allclose(e_sparse, e_dense, rtol=ulps, atol=ulps * np.abs(e_dense).max())
        mask = (np.arange(e_dense.size) % 3 != 0).astype(float)
        at_bound = [None] * len(ident.free)
        at_bound[0] = "lower"
        for declared in (True, False):
            a = information(dense, e_dense, ident.free, mask, at_bound, declared, None, x[:asm.n_free] * scales)
            b = information(sparse, e_sparse, ident.free, mask, at_bound, declared, None, x[:asm.n_free] * scales)
            # the inverse of the information matrix amplifies rounding by its condition number: the
            # tolerance the numbers can carry (a fixed 1e-12 failed on an AMD EPYC by 1.05e-12)
            carried = 1e3 * np.finfo(float).eps * max(a.condition_number, 1.0)
            assert carried < 1e-3, f"condition number {a.condition_number:.3g}: the comparison would say nothing"
            np.testing.assert_allclose(b.se, a.se, rtol=carried, equal_nan=True)
            np.testing.assert_allclose(b.correlation, a.correlation, rtol=0, atol=carried)
            assert b.reasons == a.reasons and b.identifiable == a.identifiable and b.dof == a.dof


def test_the_total_jacobian_is_the_derivative_of_the_forward_solved_errors(noisy):
    """Finite differences of the errors with every equilibrium solved anew (the forward model): the total
    derivative the analysis uses, here by central differences in each physical parameter."""
    from myocal.isometric.nlp import equilibrium_start

    root, subjects, start = noisy
    result = solve(resolve(_problem(root, start, subjects, "fd")), verbose=False)
    ident, asm = result.ident, result.assembly
    z = result.x[:asm.n_free]
    J, _ = total_jacobian(asm, result.x, ident.free, dense=False)
    J = np.array(J)
    for j, f in enumerate(ident.free):
        h = 1e-6 * max(abs(z[j]), 1.0)
        errors = []
        for sign in (1, -1):
            zz = z.copy()
            zz[j] += sign * h
            x = equilibrium_start(ident, asm, zz)
            assert x is not None
            errors.append(np.asarray(asm.error_fn(x)).ravel())
        fd = (errors[0] - errors[1]) / (2 * h * f.scale)  # d/d(value) = d/dz / scale
        np.testing.assert_allclose(J[:, j], fd, rtol=1e-5, atol=1e-6 * np.abs(J).max())


def test_a_fit_too_large_for_the_dense_analysis_gets_the_same_standard_errors(noisy, monkeypatch):
    from myocal.isometric import solve as identification

    root, subjects, start = noisy
    ident = resolve(_problem(root, start, subjects, "limit"))
    dense = solve(ident, verbose=False)
    monkeypatch.setattr(identification, "DENSE_JACOBIAN_LIMIT", 0)
    sparse = solve(ident, verbose=False, x0=dense.x)
    for a, b in zip(dense.estimates, sparse.estimates):
        assert b.value == pytest.approx(a.value, rel=1e-8)
        assert (a.standard_error is None) == (b.standard_error is None)
        if a.standard_error is not None:
            assert b.standard_error == pytest.approx(a.standard_error, rel=1e-6)
    assert sparse.identifiable == dense.identifiable
