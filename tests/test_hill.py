"""The Hill model's implicit state equation and its isometric equilibrium."""

import numpy as np
import pytest

from myocal.numerics.equilibrium import solve_isometric
from myocal.muscle import hill
from myocal.muscle.force_length import ForceLengthShape
from myocal.muscle.hill import HILL_PARAMETERS, HillParameters

SOLEUS = HillParameters(max_isometric_force=4000, optimal_fiber_length=0.055, fiber_width=1.039,
                        tendon_slack_length=0.245)


def test_function_has_named_inputs_and_outputs():
    f = hill.state_function()
    assert f.name() == "hill_muscle"
    assert f.name_in() == ["x", "xdot", "u", "p", "lm"]
    assert f.name_out() == ["f", "force"]
    assert f.size_in("p") == (len(HILL_PARAMETERS), 1)


def test_parameter_vector_round_trip():
    assert HillParameters.from_vector(SOLEUS.to_vector()) == SOLEUS
    with pytest.raises(ValueError):
        HillParameters.from_vector([1.0, 2.0])


def test_residual_is_zero_at_a_hand_computed_equilibrium():
    # At Lce = 1, a = 1, Vce = 0 the CE force is 1 + F_PEE(1) (slack PEE: -0.2 Lceopt * 0.01 Fmax/m,
    # gait2dc.c); put the tendon at the elongation where F_SEE equals that.
    p = SOLEUS
    target = 1 + 0.01 * p.optimal_fiber_length * (1 - 1.2)
    k = 1 / (p.tendon_strain_at_max_force * p.tendon_slack_length) ** 2
    x = (-0.01 + np.sqrt(0.01**2 + 4 * k * target)) / (2 * k)
    lm = p.optimal_fiber_length + p.tendon_slack_length + x
    f = hill.state_function()
    out = f(x=[1.0, 1.0], xdot=[0.0, 0.0], u=1.0, p=p.to_vector(), lm=lm)
    assert np.abs(np.asarray(out["f"])).max() < 1e-12
    assert float(out["force"]) == pytest.approx(4000 * target, rel=1e-12)


def _central_difference(fun, x0, h=1e-6):
    x0 = np.asarray(x0, dtype=float)
    cols = []
    for i in range(x0.size):
        step = h * max(1.0, abs(x0[i]))
        xp, xm = x0.copy(), x0.copy()
        xp[i] += step
        xm[i] -= step
        cols.append((np.asarray(fun(xp)).ravel() - np.asarray(fun(xm)).ravel()) / (2 * step))
    return np.column_stack(cols)


@pytest.mark.parametrize("shape", list(ForceLengthShape))
def test_jacobians_equal_central_finite_differences(shape, rng):
    f = hill.state_function(shape)
    names = ["x", "xdot", "u", "p", "lm"]
    jac = {n: f.factory(f"jac_{n}", names, [f"jac:f:{n}"]) for n in names}
    p0 = SOLEUS.to_vector()
    for trial in range(20):
        # Interior points of every branch: shortening and lengthening, slack and taut
        # tendon, a = 0 included; the parabola only inside its active range.
        lce = rng.uniform(0.6, 1.4)
        vce = rng.choice([-1, 1]) * rng.uniform(0.05, 8.0)
        a = 0.0 if trial == 0 else rng.uniform(0, 1)
        lm = SOLEUS.tendon_slack_length + lce * SOLEUS.optimal_fiber_length + rng.uniform(-0.01, 0.02)
        args = dict(x=np.array([a, lce]), xdot=np.array([rng.normal(), vce]), u=np.array([rng.uniform()]),
                    p=p0 * rng.uniform(0.9, 1.1, p0.size), lm=np.array([lm]))
        args["p"][HILL_PARAMETERS.index("optimal_pennation_angle")] = rng.uniform(0, 0.4)
        for name in names:
            def fun(v, name=name):
                return f(**{**args, name: v})["f"]
            exact = np.asarray(jac[name](**args)[f"jac_f_{name}"])
            numeric = _central_difference(fun, args[name])
            np.testing.assert_allclose(exact, numeric, rtol=1e-5, atol=1e-6 * max(1.0, np.abs(exact).max()))


def _wide_grid(params: HillParameters, n=60):
    lceopt, slack = params.optimal_fiber_length, params.tendon_slack_length
    # From a tendon slack even with no fibre at all to a fibre stretched far beyond PEE slack.
    lm = np.linspace(0.8 * slack, slack + 2.5 * lceopt, n)
    a = np.array([0.0, 1e-3, 0.05, 0.3, 0.7, 1.0])
    A, LM = np.meshgrid(a, lm)
    return A.ravel(), LM.ravel()


@pytest.mark.parametrize("shape", list(ForceLengthShape))
@pytest.mark.parametrize("pee", [True, False])
@pytest.mark.parametrize("phi0", [0.0, 0.35])
def test_equilibrium_residual_below_1e_10_on_a_wide_grid(shape, pee, phi0):
    from dataclasses import replace

    fn = hill.isometric_function(shape, pee)
    for base in (SOLEUS, HillParameters(3000, 0.104, 0.54, 0.334), HillParameters(7000, 0.093, 0.627, 0.223)):
        params = replace(base, optimal_pennation_angle=phi0)
        a, lm = _wide_grid(params)
        if phi0 > 0:
            # a pennated muscle needs room for its fibres: tendon slack lengths only
            lm = np.maximum(lm, params.tendon_slack_length * 1.001)
        result = solve_isometric(fn, a, lm, params.to_vector())
        assert result.converged.all(), f"{result.n_failed} failures"
        assert np.abs(result.residual).max() < 1e-10
        # independent check with the state equation itself (xdot = 0, u = a)
        f = hill.state_function(shape, pee)
        for i in range(0, a.size, 37):
            out = f(x=[a[i], result.fiber_length[i]], xdot=[0, 0], u=a[i], p=params.to_vector(), lm=lm[i])
            assert abs(float(out["f"][1])) < 1e-10
            assert float(out["force"]) == pytest.approx(result.force[i], rel=1e-12, abs=1e-9)


def test_slack_tendon_with_zero_activation_gives_near_zero_force():
    fn = hill.isometric_function(ForceLengthShape.GAUSSIAN, False)
    lm = SOLEUS.tendon_slack_length * 0.9
    result = solve_isometric(fn, [0.0], [lm], SOLEUS.to_vector())
    assert result.converged.all()
    assert abs(result.force[0]) < 1e-9


def test_force_increases_with_activation_at_a_fixed_length():
    fn = hill.isometric_function()
    a = np.linspace(0, 1, 11)
    lm = np.full(a.size, SOLEUS.tendon_slack_length * 1.03 + SOLEUS.optimal_fiber_length)
    result = solve_isometric(fn, a, lm, SOLEUS.to_vector())
    assert np.all(np.diff(result.force) > 0)


def test_zero_pennation_equals_parallel_fibred_model():
    from dataclasses import replace

    fn = hill.isometric_function()
    lm = np.linspace(0.28, 0.36, 9)
    plain = solve_isometric(fn, np.ones(9), lm, SOLEUS.to_vector())
    tiny = solve_isometric(fn, np.ones(9), lm, replace(SOLEUS, optimal_pennation_angle=1e-9).to_vector())
    np.testing.assert_allclose(plain.fiber_length, tiny.fiber_length, rtol=1e-9)


def test_activation_residual_and_force_balance_units():
    f = hill.state_function()
    out = f(x=[0.2, 1.0], xdot=[0.0, 0.0], u=1.0, p=SOLEUS.to_vector(), lm=0.31)
    # da/dt = 0 while u = 1 > a: the residual is -(u - a)(c1 u + c2) = -0.8/Tact
    assert float(out["f"][0]) == pytest.approx(-0.8 / SOLEUS.activation_time, rel=1e-12)


def test_parabola_with_several_equilibria_gives_the_shortest_force_producing_one():
    """With the parabolic force-length curve (zero force beyond 1 +- W) and a slack PEE, the isometric
    force balance can have three roots: on the active curve, where it leaves it, and on the slack
    part.  The solver's start (the tendon carrying the activation's force) and bracket give the
    shortest root where g falls through zero (dg/dLce < 0), the one that carries force."""
    from myocal.body.leg import load_leg

    leg = load_leg()
    fn = hill.isometric_function(ForceLengthShape.PARABOLA, False)
    x = np.linspace(-1.0, 3.5, 1500)
    several = 0
    for m in leg.muscles:
        p = m.parameters
        for a in (0.3, 0.6, 1.0):
            for belly in np.linspace(0.2, 2.0, 40):
                lm = p.tendon_slack_length + belly * p.optimal_fiber_length
                g = np.asarray(fn.map(x.size)(x, a, lm, p.to_vector())[0]).ravel()
                crossings = np.flatnonzero(np.sign(g[:-1]) != np.sign(g[1:]))
                if crossings.size < 2:
                    continue
                several += 1
                falling = x[np.flatnonzero((g[:-1] > 0) & (g[1:] <= 0))]
                eq = solve_isometric(fn, [a], [lm], p.to_vector())
                assert eq.converged[0]
                assert eq.fiber_length[0] == pytest.approx(falling[0], abs=4e-3), (m.name, a, belly)
    assert several >= 3  # the case exists on the shipped leg


def test_pennated_muscles_below_slack_length_find_every_equilibrium_that_exists():
    """Where the muscle-tendon unit is shorter than the SEE slack length, a pennated fibre at its shortest
    (sin phi0) has g <= 0; if g > 0 somewhere above, the force-producing root (g falling through zero)
    must be found: the bracket's lower end moves up, or a scan finds the crossing."""
    from dataclasses import replace

    from myocal.body.leg import load_leg

    fn = hill.isometric_function()
    cases = 0
    for m in load_leg().muscles:
        for phi in (0.2, 0.35, 0.5):
            p = replace(m.parameters, optimal_pennation_angle=phi)
            x = np.linspace(np.sin(phi) * (1 + 1e-12), 3.0, 300)
            for a in (0.0, 0.2, 1.0):
                for below in np.linspace(-0.3, 0.0, 7):
                    lm = p.tendon_slack_length + below * p.optimal_fiber_length
                    g = np.asarray(fn.map(x.size)(x, a, lm, p.to_vector())[0]).ravel()
                    if not (g[0] <= 0 and (g > 0).any() and (g < 0)[np.argmax(g > 0):].any()):
                        continue
                    cases += 1
                    eq = solve_isometric(fn, [a], [lm], p.to_vector())
                    assert eq.converged[0], (m.name, phi, a, below)
                    i = int(np.argmax(g > 0))
                    falling = x[i + np.flatnonzero((g[i:-1] > 0) & (g[i + 1:] <= 0))[0]]
                    assert eq.fiber_length[0] == pytest.approx(falling, abs=0.02)
    assert cases >= 20
