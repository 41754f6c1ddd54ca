"""A muscle model is one record: a model declared in this file alone simulates, calibrates and round-trips.

The model is a two-state spring-damper muscle (first-order activation; a contractile force
``Fmax a`` in parallel with a linear spring and a damper, in series with a linear tendon whose
strain at Fmax is ``e``).  Its isometric steady state is known in closed form, which the
simulation must reproduce; the calibration must recover the parameters it was generated with.
"""

import casadi as ca
import numpy as np
import pytest

from myocal.muscle import crossbridge, hill, titin
from myocal.muscle.model import MuscleModel, Parameter, State, model_for, register, registered, unregister
from myocal.numerics.integration import rest_state
from myocal.reports.stretch import read_params, write_fit
from myocal.stretch import StretchModel, Trial, simulate
from myocal.stretch.calibration import fit

PARAMETERS = (
    Parameter("max_isometric_force", "N", None, True),
    Parameter("tendon_slack_length", "m", None, True),
    Parameter("activation_time", "s", 0.05, True),
    Parameter("tendon_strain_at_max_force", "1", 0.05, True),
    Parameter("fiber_rest_length", "m", 0.04, True),
    Parameter("fiber_stiffness", "N/m", 200.0),
    Parameter("fiber_damping", "N s/m", 5.0),
)
TRUTH = {"max_isometric_force": 20.0, "tendon_slack_length": 0.06, "activation_time": 0.04,
         "tendon_strain_at_max_force": 0.05, "fiber_rest_length": 0.04, "fiber_stiffness": 200.0,
         "fiber_damping": 5.0}


def spring_damper(x, xdot, u, p, lm):
    a, fiber = x[0], x[1]
    fmax, slack, tau, strain, rest, k, b = (p[i] for i in range(7))
    tendon = fmax * (lm - fiber - slack) / (strain * slack)
    along_fiber = fmax * a + k * (fiber - rest) + b * xdot[1]
    return ca.vertcat(xdot[0] - (u - a) / tau, (tendon - along_fiber) / fmax), tendon


@pytest.fixture
def model():
    record = register(MuscleModel(
        "springdamper", "springdamper", None, "test-only spring-damper muscle", PARAMETERS,
        (State("active_state", "1", -0.5, 1.5, rest=0.0), State("fiber_length", "m", 0.001, 0.5, rest=None,
                                                                    algebraic=True)),
        spring_damper))
    yield record
    unregister("springdamper")


def steady_force(p, lm, a):
    """Closed-form isometric force: T (lm - l - s) = Fmax a + k (l - l0), T = Fmax / (e s)."""
    T = p["max_isometric_force"] / (p["tendon_strain_at_max_force"] * p["tendon_slack_length"])
    fiber = (T * (lm - p["tendon_slack_length"]) - p["max_isometric_force"] * a
             + p["fiber_stiffness"] * p["fiber_rest_length"]) / (T + p["fiber_stiffness"])
    return T * (lm - fiber - p["tendon_slack_length"])


def trial(stretch_mm, name, duration=2.5, on=0.2, off=1.6, start=0.7, speed_mm_s=5.0):
    t = np.arange(0, duration, 0.01)
    dl = np.clip((t - start) * speed_mm_s, 0, stretch_mm) * 1e-3
    return Trial(name, f"{name}.csv", t, dl, np.zeros(t.size), on, off, None)


def test_the_shipped_models_are_records_with_one_rest_state_and_a_force_balance():
    assert {"hill", "hill+titin", "dm"} <= set(registered())
    for record in (hill.MODEL, titin.MODEL, crossbridge.MODEL):
        assert record.algebraic_rows and record.states[record.rest_index].rest is None
        assert record.function().name_in() == ["x", "xdot", "u", "p", "lm"]
        assert len(record.parameter_names) == record.function().size1_in(3)
    assert model_for("hill", "titin") is titin.MODEL
    with pytest.raises(KeyError, match="not defined for the dm model"):
        model_for("dm", "titin")
    # the fit.json keys of the Hill parameters come from the record
    assert hill.MODEL.parameter("fiber_width").json_key == "width"
    assert hill.MODEL.parameter("tendon_slack_length").json_key == "tendon_slack_length_m"


def test_a_record_must_declare_one_state_for_the_resting_force_balance():
    with pytest.raises(ValueError, match="exactly one state"):
        MuscleModel("bad", "bad", None, "", PARAMETERS, (State("a", "1", 0, 1, rest=0.0, algebraic=True),),
                    spring_damper)


def test_a_model_declared_here_simulates_its_closed_form_steady_states(model):
    short = 0.1
    p = model.parameter_vector(TRUTH)
    iso = trial(0.0, "iso")
    force = simulate(model, p, iso, short)
    assert force[0] == pytest.approx(steady_force(TRUTH, short, 0.0), rel=1e-9)
    plateau = np.searchsorted(iso.time_s, 1.55)
    assert force[plateau] == pytest.approx(steady_force(TRUTH, short, 1.0), rel=1e-6)
    assert rest_state(model, p, short)[0] == 0.0
    # a 3 mm stretch at 5 mm/s while active: the fibre lengthens at v_f = v T / (T + k) (the two springs
    # share the stretch), its damper force b v_f shortens it by b v_f / (T + k) against the springs, and
    # the tendon force exceeds the static one by T b v_f / (T + k) = b v (T / (T + k))^2
    ramp = trial(3.0, "ramp")
    force = simulate(model, p, ramp, short)
    T = TRUTH["max_isometric_force"] / (TRUTH["tendon_strain_at_max_force"] * TRUTH["tendon_slack_length"])
    k, b, v = TRUTH["fiber_stiffness"], TRUTH["fiber_damping"], 5e-3
    for t in (0.9, 1.0, 1.2):
        i = np.searchsorted(ramp.time_s, t)
        excess = force[i] - steady_force(TRUTH, short + ramp.length_change_m[i], 1.0)
        assert excess == pytest.approx(b * v * (T / (T + k)) ** 2, rel=1e-3)
    i = np.searchsorted(ramp.time_s, 1.55)
    assert force[i] == pytest.approx(steady_force(TRUTH, short + 3e-3, 1.0), rel=1e-6)


def test_a_model_declared_here_calibrates_and_round_trips_through_params_json(model, tmp_path):
    truth = StretchModel("springdamper", dict(TRUTH), 0.1)
    trials = []
    for stretch, name in ((0.0, "iso"), (3.0, "ramp")):
        tr = trial(stretch, name)
        tr.force_N = truth.simulate(tr)
        trials.append(tr)
    free = {"max_isometric_force": (15.0, 5.0, 60.0), "activation_time": (0.08, 0.005, 0.5),
            "tendon_slack_length": (0.05, 0.03, 0.1)}
    start = StretchModel("springdamper", {**TRUTH, "max_isometric_force": 15.0, "activation_time": 0.08,
                                          "tendon_slack_length": 0.05}, 0.095)
    fitted, info = fit("springdamper", trials, start=start, free=free)
    assert info["success"], info["status"]
    assert info["simulation_minus_fit_max_N"] < 1e-6
    for name in free:
        assert fitted.parameters[name] == pytest.approx(TRUTH[name], rel=1e-4), name
    assert fitted.short_length_m == pytest.approx(0.1, rel=1e-4)
    write_fit(tmp_path, fitted, info, trials)
    again = read_params(tmp_path / "params.json")
    assert again.label == "springdamper" and again.parameters == fitted.parameters
    np.testing.assert_allclose(again.simulate(trials[1]), fitted.simulate(trials[1]), rtol=1e-12)
