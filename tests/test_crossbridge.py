"""Distribution-moment cross-bridge model and the stretch-trial machinery."""

import casadi as ca
import numpy as np
import pytest
from scipy.integrate import quad
from scipy.optimize import fsolve

from myocal.errors import InputError
from myocal.muscle.crossbridge import (DMParameters, dm_function, guarded_phi_integrals, huxley_isometric_force,
                                       phi_integrals)
from myocal.muscle.hill import HillParameters
from myocal.stretch import Trial, load_trial, simulate_dm, simulate_hill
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
    # crossbridge.md: at Q = (0.6, 0.35, 0.25), f1 30, g1 8, g2 170, g3 30: phi = (13.9298, 7.9874, 6.1053)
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
    # where bridges are attached it is the unguarded closure to O(GHOST)
    exact = [float(ca.evalf(v)) for v in phi_integrals(0.6, 0.35, 0.25, 30, 8, 170, 30)]
    np.testing.assert_allclose(np.asarray(f([0.6, 0.35, 0.25])[0]).ravel(), exact, rtol=1e-5)
    # the model's residual at the resting state is finite and zero
    dm = dm_function()
    out = dm(x=[0, 0, 0, 0, 0.038], xdot=np.zeros(5), u=0, p=DMParameters().to_vector(), lm=0.1 + 0.038)
    assert np.all(np.isfinite(np.asarray(out["f"])))
    np.testing.assert_allclose(np.asarray(out["f"]).ravel()[:4], 0.0, atol=1e-15)


def isometric_trial(duration=2.0, on=0.2, off=1.5, length=0.0):
    t = np.arange(0, duration, 0.01)
    return Trial("iso", Path("iso.csv"), t, np.full(t.size, length), np.zeros(t.size), on, off)


def test_hill_simulation_of_an_isometric_trial_equals_the_isometric_equilibrium():
    from myocal.equilibrium import solve_isometric
    from myocal.muscle import hill

    params = HillParameters(22.0, 0.038, 0.6, 0.06, pee_slack_length=1.1, activation_time=0.03,
                            deactivation_time=0.06, max_contraction_velocity=10)
    short = 0.038 * 0.95 + 0.06 * 1.04
    force = simulate_hill(isometric_trial(), params, short)
    eq = solve_isometric(hill.isometric_function(), [1.0], [short], params.to_vector())
    t = isometric_trial().time_s
    assert force[np.searchsorted(t, 1.45)] == pytest.approx(eq.force[0], rel=1e-6)
    rest = solve_isometric(hill.isometric_function(), [0.0], [short], params.to_vector())
    assert force[-1] == pytest.approx(rest.force[0], rel=1e-3, abs=1e-3)


def test_dm_isometric_force_settles_at_its_steady_state():
    params = DMParameters(max_isometric_force=20.0, tendon_slack_length=0.06, pee_slack_length=1.2)
    force = simulate_dm(isometric_trial(), params, 0.06 * 1.02 + 0.038)
    t = isometric_trial().time_s
    plateau = force[(t > 1.2) & (t < 1.45)]
    assert np.ptp(plateau) < 1e-3 * plateau.mean()
    assert force[-1] < 0.05 * plateau.mean()  # relaxed after the stimulation


def test_real_trials_load_with_stimulation_times():
    for name in ("trial43_isometric_short_3mmps.csv", "trial45_active_stretch_3mmps.csv",
                 "trial53_active_stretch_9mmps.csv"):
        trial = load_trial(DATA / name)
        assert 0.8 < trial.stim_on_s < 1.2
        assert 8.0 < trial.stim_off_s < 10.5
    with pytest.raises(InputError, match="no stimulation found"):
        load_trial(DATA / "trial49_passive_stretch_3mmps.csv")


@pytest.mark.parametrize("text,fragment", [
    ("time_s,force_N\n0,1\n", "missing column(s) length_change_mm"),
    ("time_s,length_change_mm,force_N\n" + "".join(f"{t},0,1\n" for t in (0, 0.02, 0.01)) * 4, "time_s must increase"),
    ("time_s,length_change_mm,force_N\n0,0,nan\n", "expected a finite number"),
    ("time_s,length_change_mm,force_N\n" + "".join(f"{k / 100},0,1.0\n" for k in range(50)), "no stimulation found"),
])
def test_bad_trial_files(tmp_path, text, fragment):
    path = tmp_path / "trial.csv"
    path.write_text(text)
    with pytest.raises(InputError, match="trial.csv") as info:
        load_trial(path)
    assert fragment in str(info.value)


def synthetic_trial(model, stretch_mm=3.0, speed_mm_s=10.0, name="synthetic"):
    t = np.arange(0, 3.0, 0.01)
    dl = np.clip((t - 1.0) * speed_mm_s, 0, stretch_mm) * 1e-3
    trial = Trial(name, Path(f"{name}.csv"), t, dl, np.zeros(t.size), 0.2, 2.2)
    trial.force_N = model.simulate(trial, step=0.005)
    return trial


@pytest.mark.slow
def test_hill_calibration_on_generated_trials_recovers_known_parameters():
    from dataclasses import replace as dc_replace

    from myocal.stretch_fit import StretchModel, fit

    truth_params = HillParameters(24.0, 0.036, 0.7, 0.07, pee_slack_length=1.05, pee_stiffness=3.0,
                                  max_contraction_velocity=6.0, eccentric_force_max=1.6, activation_time=0.04,
                                  deactivation_time=0.08)
    truth = StretchModel("hill", truth_params.as_dict(), 0.07 * 1.03 + 0.036)
    trials = [synthetic_trial(truth), synthetic_trial(truth, 6.0, 30.0, "fast")]
    start_params = dc_replace(truth_params, max_isometric_force=21.0, tendon_slack_length=0.075, fiber_width=0.6)
    start = StretchModel("hill", start_params.as_dict(), truth.short_length_m * 1.02)
    model, info = fit("hill", trials, start=start, max_iter=150)
    # Known limitation (see the issue notes): with L-BFGS the multiple-shooting NLP creeps and
    # Ipopt often stops at its iteration limit near the optimum; the CLI then refuses to write
    # parameters.  Here the estimates themselves are checked against the truth.
    assert info["status"] in ("Solve_Succeeded", "Solved_To_Acceptable_Level", "Maximum_Iterations_Exceeded")
    assert info["cost"] < 1e-4
    assert model.parameters["max_isometric_force"] == pytest.approx(24.0, rel=0.01)
    assert model.short_length_m == pytest.approx(truth.short_length_m, rel=0.01)
    for trial in trials:
        err = model.simulate(trial, step=0.005) - trial.force_N
        assert np.sqrt(np.mean(err**2)) < 0.01 * trial.force_N.max()


def test_stretch_cli_predict_writes_time_and_force(tmp_path):
    import json

    from myocal.cli import main

    params = tmp_path / "params.json"
    hp = HillParameters(22.0, 0.038, 0.6, 0.06, pee_slack_length=1.1)
    params.write_text(json.dumps({"model": "hill", "short_length_m": 0.0975, "parameters": hp.as_dict()}))
    out = tmp_path / "pred.csv"
    assert main(["stretch", "predict", "--params", str(params), "--trial",
                 str(DATA / "trial43_isometric_short_3mmps.csv"), "--out", str(out)]) == 0
    lines = out.read_text().splitlines()
    assert lines[0] == "time_s,force_N"
    assert len(lines) == 1 + 1500
    params.write_text("{}")
    assert main(["stretch", "predict", "--params", str(params), "--trial",
                 str(DATA / "trial43_isometric_short_3mmps.csv"), "--out", str(out)]) == 2
