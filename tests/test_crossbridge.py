"""Distribution-moment cross-bridge model and the stretch-trial machinery."""

import casadi as ca
import numpy as np
import pytest
from scipy.integrate import quad
from scipy.optimize import fsolve

from myocal.muscle.crossbridge import (DMParameters, dm_function, guarded_phi_integrals, huxley_isometric_force,
                                       phi_integrals)
from myocal.muscle import crossbridge
from myocal.stretch import Trial, simulate, simulate_dm
from pathlib import Path

DATA = Path(__file__).resolve().parents[1] / "data" / "herzog_leonard2002"


def phi_numeric(Q0, Q1, Q2, f1, g1, g2, g3):
    p = Q1 / Q0
    q = np.sqrt(Q2 / Q0 - p * p)
    n = lambda x: Q0 / (np.sqrt(2 * np.pi) * q) * np.exp(-(x - p) ** 2 / (2 * q * q))  # noqa: E731

    def rate(x):
        f = f1 * x if 0 <= x <= 1 else 0.0
        g = g2 if x < 0 else (g1 * x if x <= 1 else g1 * x + g3 * (x - 1))
        return f + g
    return [quad(lambda x: x**lam * rate(x) * n(x), p - 12 * q, p + 12 * q, points=[0, 1], limit=400)[0]
            for lam in range(3)]


def test_phi_integrals_equal_the_reference_values_and_quadrature():
    # closed-form phi of Zahalak (1981), checked against direct quadrature to 1e-4 when the model was
    # written: at Q = (0.6, 0.35, 0.25), f1 30, g1 8, g2 170, g3 30: phi = (13.9298, 7.9874, 6.1053)
    phi = [float(ca.evalf(v)) for v in phi_integrals(0.6, 0.35, 0.25, 30, 8, 170, 30)]
    np.testing.assert_allclose(phi, [13.9298, 7.9874, 6.1053], atol=1e-4)
    np.testing.assert_allclose(phi, phi_numeric(0.6, 0.35, 0.25, 30, 8, 170, 30), rtol=1e-9)
    other = [float(ca.evalf(v)) for v in phi_integrals(0.3, 0.05, 0.09, 45, 12, 200, 60)]
    np.testing.assert_allclose(other, phi_numeric(0.3, 0.05, 0.09, 45, 12, 200, 60), rtol=1e-8)


def test_isometric_steady_state_is_close_to_huxleys():
    # Exact Huxley: Q1 = f1 / (2 (f1 + g1)).  The Gaussian closure's steady state differs a little
    # (the distribution is uniform on [0, 1], not Gaussian): measured 5.0 % above for these rates.
    f1, g1, g2, g3 = 30.0, 8.0, 170.0, 30.0

    def steady(Q):
        phi = [float(ca.evalf(v)) for v in phi_integrals(*Q, f1, g1, g2, g3)]
        return [f1 / 2 - phi[0], f1 / 3 - phi[1], f1 / 4 - phi[2]]

    Q = fsolve(steady, [0.7, 0.35, 0.25], xtol=1e-12)
    exact = huxley_isometric_force(f1, g1)
    assert exact == pytest.approx(30 / 76)
    assert Q[1] == pytest.approx(exact, rel=0.06)
    assert Q[1] / exact == pytest.approx(1.050, abs=0.005)


def test_closure_guard_is_exact_at_rest_and_negligible_where_bridges_are_attached():
    # at rest (no bridges) the guarded integrals vanish exactly and stay finite with derivatives
    Q = ca.SX.sym("Q", 3)
    phi = ca.vertcat(*guarded_phi_integrals(Q[0], Q[1], Q[2], 30, 8, 170, 30))
    f = ca.Function("phi", [Q], [phi, ca.jacobian(phi, Q)])
    for rest in ([0, 0, 0], [-1e-9, 1e-11, -1e-11], [1e-12, 1e-9, 1e-12]):
        value, jac = (np.asarray(v) for v in f(rest))
        assert np.all(np.isfinite(value)) and np.all(np.isfinite(jac))
        assert np.max(np.abs(value)) < 1e-6
    np.testing.assert_allclose(np.asarray(f([0, 0, 0])[0]).ravel(), 0.0, atol=1e-18)  # zero up to round-off
    # where bridges are attached it is the unguarded closure to ~GHOST (crossbridge.GHOST = 1e-3)
    for Q, rtol in (((0.6, 0.35, 0.25), 2e-4), ((0.3, 0.05, 0.09), 2e-3), ((0.05, 0.04, 0.035), 1e-4)):
        exact = [float(ca.evalf(v)) for v in phi_integrals(*Q, 30, 8, 170, 30)]
        np.testing.assert_allclose(np.asarray(f(Q)[0]).ravel(), exact, rtol=rtol)
    # the model's residual at the resting state is finite and zero
    dm = dm_function()
    out = dm(x=[0, 0, 0, 0, 0.038], xdot=np.zeros(5), u=0, p=DMParameters().to_vector(), lm=0.1 + 0.038)
    assert np.all(np.isfinite(np.asarray(out["f"])))
    np.testing.assert_allclose(np.asarray(out["f"]).ravel()[:4], 0.0, atol=1e-15)


def ramp_trial(stretch_mm, speed_mm_s, duration=3.0, on=0.2, off=2.6, start=1.0, sample=0.002):
    t = np.arange(0, duration, sample)
    dl = np.clip((t - start) * speed_mm_s, 0, stretch_mm) * 1e-3
    return Trial("ramp", Path("ramp.csv"), t, dl, np.zeros(t.size), on, off, None)  # length used as given


def test_dm_isometric_force_settles_at_its_steady_state():
    params = DMParameters(max_isometric_force=20.0, tendon_slack_length=0.06, pee_slack_length=1.2)
    trial = ramp_trial(0.0, 0.0, duration=2.0, off=1.5)
    force = simulate_dm(trial, params, 0.06 * 1.02 + 0.038)
    t = trial.time_s
    plateau = force[(t > 1.2) & (t < 1.45)]
    assert np.ptp(plateau) < 1e-3 * plateau.mean()
    assert force[-1] < 0.05 * plateau.mean()  # relaxed after the stimulation


def steady_state_q1(u, f1=30.0, g1=8.0, g2=170.0, g3=30.0):
    """Q1 of the moment equations at constant sliding velocity u (h/s), r = alpha = 1 (unguarded closure)."""
    def equations(Q):
        phi = [float(ca.evalf(v)) for v in phi_integrals(*Q, f1, g1, g2, g3)]
        return [f1 / 2 - phi[0], f1 / 3 - phi[1] - u * Q[0], f1 / 4 - phi[2] - 2 * u * Q[1]]
    return fsolve(equations, [0.7, 0.35, 0.25], xtol=1e-12)[1]


def test_dm_force_under_a_slow_stretch_approaches_the_steady_state_force_velocity_relation():
    # 4 mm at 2 mm/s: the bridges' relaxation (~1/(f1 + g1) = 26 ms) is fast compared with the stretch,
    # so at every instant the force should be the steady state at the current velocity and length:
    # F = Fmax alpha(lm) r Q1_ss(u) / Q1_iso + F_PEE(lm), steady-state moments scaling with r alpha.
    params = DMParameters(max_isometric_force=20.0, tendon_slack_length=0.06, pee_slack_length=1.2)
    trial = ramp_trial(4.0, 2.0, duration=4.0, off=3.8)
    force, t, x, _ = simulate(crossbridge.MODEL, params.to_vector(), trial, 0.06 * 1.02 + 0.038, states=True)
    lm = x[4]
    velocity = np.gradient(lm, t)
    K = params.sarcomere_length / (2 * params.optimal_fiber_length * params.attachment_range)
    window = np.flatnonzero((t > 2.2) & (t < 2.9))  # late in the stretch (1.0 .. 3.0 s)
    q1_iso = huxley_isometric_force(params.f1, params.g1)
    u = -K * np.median(velocity[window])
    assert u < -1.0  # lengthening, a few h per second
    q1_ss = steady_state_q1(u)
    alpha = np.exp(-(2.727 * np.log(lm[window] / params.optimal_fiber_length)) ** 2)
    r = 1 / (1 + params.mu + params.mu**2)  # c = 1
    pee = params.max_isometric_force * params.pee_stiffness * np.maximum(lm[window] / params.optimal_fiber_length
                                                                          - params.pee_slack_length, 0) ** 2
    expected = params.max_isometric_force * alpha * r * q1_ss / q1_iso + pee
    grid_force = np.interp(t[window], trial.time_s, force)
    np.testing.assert_allclose(grid_force, expected, rtol=0.01)
    # and it is the eccentric branch: clearly above the isometric steady state
    assert q1_ss > 1.1 * steady_state_q1(0.0)


def test_the_closure_variance_of_newly_attached_bridges_is_one_eighteenth_and_trajectories_keep_it_positive():
    """``closure_variance``: fresh bridges (``f1 x`` on [0, 1], density 2x) have mean 2/3 and E[x^2] = 1/2, so
    the variance 1/2 - 4/9 = 1/18; the ghost alone (rest) has exactly that.  Every state of simulated stretches
    (slow and fast, two rate-constant sets) stays above the floor the calibration holds its iterates to."""
    x = ca.SX.sym("x", 5)
    variance = ca.Function("v", [x], [crossbridge.closure_variance(x) + crossbridge.VARIANCE_FLOOR])
    assert float(variance([0, 0, 0, 0, 0.038])) == pytest.approx(1 / 18, rel=1e-12)
    assert float(variance([0, 0.6, 0.4, 0.3, 0.038])) == pytest.approx((0.3 + 5e-4) / 0.601
                                                                         - ((0.4 + 2e-3 / 3) / 0.601) ** 2, rel=1e-12)
    from myocal.muscle.crossbridge import MODEL
    for params in (DMParameters(max_isometric_force=20.0, tendon_slack_length=0.06, pee_slack_length=1.2),
                   DMParameters(max_isometric_force=20.0, f1=60.0, g1=4.0, g2=400.0, g3=10.0,
                                tendon_slack_length=0.06, pee_slack_length=1.2)):
        for speed in (3.0, 50.0):
            trial = ramp_trial(6.0, speed)
            states = simulate(MODEL, params.to_vector(), trial, 0.06 * 1.02 + 0.038, states=True)[2]
            margins = np.array(variance.map(states.shape[1])(states)).ravel() - crossbridge.VARIANCE_FLOOR
            assert margins.min() > 100 * crossbridge.VARIANCE_FLOOR, (speed, margins.min())
