"""A shared fit built from one template NLP per measurement design, mapped over its subjects
(``myocal.isometric.mapped``), against the expanded NLP of every (point, muscle) pair: the same NLP,
functions and derivatives to rounding, the same optimum, and the choice between the two."""

from dataclasses import replace
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from fitting import make_subjects, write_leg_file, write_problem
from myocal.body.leg import load_leg
from myocal.isometric import mapped
from myocal.isometric.effects import make_effect
from myocal.isometric.assembly import assemble, structure_key
from myocal.isometric.nlp import compiled
from myocal.isometric.resolution import resolve
from myocal.isometric.solve import solve
from myocal.isometric.problem import load_problem

ROOT = Path(__file__).resolve().parents[1]


def _two_tasks(subject):
    """``subject`` measured in its first two tasks only: another design than the others'."""
    first, second = subject.data.task_set[:2]
    return replace(subject, data=subject.data.select(first).joined(subject.data.select(second)))


def _close(a, b, rtol=1e-12):
    a, b = np.asarray(ca.densify(ca.DM(a))), np.asarray(ca.densify(ca.DM(b)))
    assert a.shape == b.shape
    assert np.allclose(a, b, rtol=rtol, atol=rtol * max(np.abs(a).max(initial=0.0), 1e-300)), np.abs(a - b).max()


@pytest.mark.parametrize("problem,effects,log_priors,mixed,designs", [
    ("width_slack.toml", (), True, False, 1),  # log-normal priors on every positive parameter, shared ones too
    ("width_slack_prior.toml", (), False, True, 2),  # a subject measured in two tasks: two templates
    ("phenomenological.toml", (), False, False, 2),  # the reference subject has no strength scale of its own
    ("width_slack_calibrated_pee.toml", (), False, False, 1),  # PEE: antagonists carry force too
    ("width_slack_anatomical.toml", (), False, False, 1),  # polynomial muscle paths, scaled to each height
    # every candidate effect: per-subject parameters (angle_offset), hooks on the joint ranges
    ("width_slack.toml", ("activation_deficit", "angle_offset", "passive_joint_moment"), False, True, 2),
    ("width_slack.toml", ("coactivation", "optimal_length_scale"), True, False, 1),
    ("width_slack.toml", ("moment_arm_variation",), False, True, 2),  # the path itself, scaled to each height
    ("width_slack_anatomical.toml", ("activation_deficit",), False, False, 1),
])
def test_mapped_nlp_equals_the_expanded_one(problem, effects, log_priors, mixed, designs):
    ident = resolve(load_problem(ROOT / "problems" / problem))
    for name in effects:
        ident = ident.with_effect(make_effect(name))
    if mixed:
        ident = replace(ident, subjects=[ident.subjects[0], _two_tasks(ident.subjects[1]), *ident.subjects[2:]])
    if log_priors:
        ident = replace(ident, free=[replace(f, prior_mean=np.log(f.start) if f.start > 0 else f.start,
                                             prior_sd=0.2, prior_log=f.start > 0) for f in ident.free])
    ranges = ident.joint_ranges()
    assert len({structure_key(mapped._one(ident, s, ranges)) for s in ident.subjects}) == designs
    expanded, mine = assemble(ident), mapped.assemble_mapped(ident)
    assert mine.n_lce == expanded.n_lce and mine.n_free == expanded.n_free
    for name in ("lbx", "ubx", "measured", "weights", "point_subject", "pair_muscle"):
        assert np.array_equal(getattr(mine, name), getattr(expanded, name)), name
    for name in ("x0", "pair_a", "pair_lm"):
        _close(getattr(mine, name), getattr(expanded, name))
    reference, ours = expanded.derivatives.for_solver({}), mine.derivatives.for_solver({})
    f_ref = ca.Function("f", [expanded.nlp["x"], expanded.nlp["p"]], [expanded.nlp["f"], expanded.nlp["g"]])
    f_ours = ca.Function("f", [mine.nlp["x"], mine.nlp["p"]], [mine.nlp["f"], mine.nlp["g"]])
    rng = np.random.default_rng(3)
    for _ in range(2):
        x = expanded.x0 * (1 + 0.05 * rng.standard_normal(expanded.x0.size))
        for j, f in enumerate(ident.free):  # effect parameters off neutral, each subject's its own
            if f.effect:
                span = f.upper - f.lower if np.isfinite(f.upper - f.lower) else 1.0
                x[j] = (f.start + rng.uniform(0.05, 0.3) * span) / f.scale
        p = rng.uniform(0.0, 1.5, expanded.nlp["p"].numel())  # the mask, prior weights and means
        sigma, lam = rng.uniform(0.1, 2.0), rng.standard_normal(expanded.nlp["g"].numel())
        for a, b in zip(f_ours(x, p), f_ref(x, p)):
            _close(a, b)
        for key in ("grad_f", "jac_g"):
            for a, b in zip(ours[key](x, p), reference[key](x, p)):
                _close(a, b)
        J_ours, J_ref = ours["jac_g"](x, p)[1], reference["jac_g"](x, p)[1]
        # the same nonzeros; entries that vanish at a constant posture of the expanded graph (a
        # (q - mid)^2 - mid^2 at q = 0) are structural in a template, whose postures are data
        assert J_ref.sparsity().is_subset(J_ours.sparsity())
        if not effects:
            assert J_ours.sparsity() == J_ref.sparsity()
        H_ours, H_ref = ours["hess_lag"](x, p, sigma, lam), reference["hess_lag"](x, p, sigma, lam)
        assert H_ours.sparsity().is_triu()
        _close(H_ours, H_ref, rtol=1e-11)
        assert np.abs(np.asarray(ca.densify(H_ref))[:len(ident.free), :len(ident.free)]).max() > 1e-3
        for name in ("moment_fn", "error_fn", "constraint_fn"):
            _close(getattr(mine, name)(x), getattr(expanded, name)(x))
        z = x[:mine.n_free]
        _close(mine.parameter_fn(z), expanded.parameter_fn(z))
        for a, b in zip(mine.pair_inputs_fn(z), expanded.pair_inputs_fn(z)):
            _close(a, b)
        for fa, fb in zip(mine.jacobian_fns, expanded.jacobian_fns):
            _close(fa(x), fb(x))


def test_a_shared_prior_counts_once():
    """Every subject's copy of the NLP holds the shared parameters; their prior is added in one."""
    ident = resolve(load_problem(ROOT / "problems" / "width_slack_prior.toml"))
    asm = mapped.assemble_mapped(ident)
    f = ca.Function("f", [asm.nlp["x"], asm.nlp["p"]], [asm.nlp["f"]])
    n_points, n_free = asm.measured.size, asm.n_free
    rng = np.random.default_rng(1)
    weight, mean = rng.uniform(0.5, 1.5, n_free), rng.uniform(0.5, 1.5, n_free)
    x = asm.x0
    without = float(f(x, np.concatenate([np.zeros(n_points), np.zeros(n_free), mean])))
    with_prior = float(f(x, np.concatenate([np.zeros(n_points), weight, mean])))
    assert without == 0.0
    assert with_prior == pytest.approx(0.5 * np.sum((weight * (x[:n_free] - mean)) ** 2), rel=1e-13)


@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    root = tmp_path_factory.mktemp("mapped")
    subjects = make_subjects(root / "subjects", noise_sd=1.0, n_subjects=3, seed=4)
    start = write_leg_file(root / "start.toml", load_leg(), widths=0.54, slack_factor=1.04)
    return load_problem(write_problem(root / "p.toml", start, subjects, "max_iter = 300"))


def test_the_mapped_fit_finds_the_expanded_fits_optimum(generated, monkeypatch):
    spec = replace(generated, starts=1)
    expanded = solve(resolve(spec), verbose=False)
    monkeypatch.setattr(mapped, "MAPPED_MIN_SUBJECTS", 2)
    ident = resolve(spec)
    assert mapped.applies(ident) and compiled(ident).template is None
    assert compiled(ident).nlp["x"].is_symbolic() and isinstance(compiled(ident).nlp["x"], ca.MX)
    mine = solve(ident, verbose=False)
    assert expanded.success and mine.success
    assert mine.cost == pytest.approx(expanded.cost, rel=1e-10)
    for a, b in zip(mine.estimates, expanded.estimates):
        assert a.parameter.label == b.parameter.label
        assert a.value == pytest.approx(b.value, rel=1e-8)
        assert a.standard_error == pytest.approx(b.standard_error, rel=1e-6)
    assert np.allclose(mine.predicted_Nm, expanded.predicted_Nm, rtol=1e-8, atol=1e-8)


def test_which_fits_are_mapped(generated, monkeypatch):
    ident = resolve(generated)
    with_effect = ident.with_effect(make_effect("angle_offset"))
    assert len(ident.subjects) < mapped.MAPPED_MIN_SUBJECTS and not mapped.applies(ident)
    assert isinstance(compiled(ident).nlp["x"], ca.SX) and isinstance(compiled(with_effect).nlp["x"], ca.SX)
    monkeypatch.setattr(mapped, "MAPPED_MIN_SUBJECTS", 2)
    again, with_effect = resolve(generated), resolve(generated).with_effect(make_effect("angle_offset"))
    assert mapped.applies(again) and isinstance(compiled(again).nlp["x"], ca.MX)
    assert mapped.applies(with_effect) and isinstance(compiled(with_effect).nlp["x"], ca.MX)


def test_a_template_with_effects_names_them_and_its_joint_ranges_in_its_structure():
    """A cohort binds a template to every subject of the same structure: a template with effects (whose
    hooks see the joint ranges) must not serve a subject of other effects or ranges."""
    from myocal.isometric.identification import Identification

    ident = resolve(load_problem(ROOT / "problems" / "width_slack.toml"))
    one = replace(ident, subjects=ident.subjects[:1], free=[f for f in ident.free if f.subject in
                                                           (None, ident.subjects[0].id)])
    plain = structure_key(one)
    effect = one.with_effect(make_effect("activation_deficit"))
    assert structure_key(effect) != plain
    assert len({structure_key(effect): 1, plain: 2}) == 2  # keys of a dict of templates (the cohort's)
    wider = {j: (lo - 0.1, hi) for j, (lo, hi) in effect.joint_ranges().items()}
    assert structure_key(replace(effect, ranges=wider)) != structure_key(effect)
    assert structure_key(replace(one, ranges=wider)) == plain  # no effect: the ranges change nothing
    given = Identification(ident.spec, ident.leg, ident.subjects[:1], one.free, ranges=wider)
    assert given.joint_ranges() == wider
    # the ranges are part of what the NLP depends on: changed, the NLP is built anew
    moved = given.with_effect(make_effect("passive_joint_moment"))
    built = compiled(moved)
    moved.ranges = effect.joint_ranges()
    assert compiled(moved) is not built
