"""An effect declared outside myocal (here, in this test file) is a candidate of the loop like the shipped ones:
registered with ``register_effect``, planted in generated data, found by the loop, recovered."""

import numpy as np
import pytest

from myocal.body.leg import JOINTS, TASKS, ModelOptions, load_leg
from myocal.isometric.effects import CANDIDATES, Effect, EffectParameter, planted_values, register_effect
from myocal.isometric.loop import run_loop
from myocal.isometric.problem import load_problem
from myocal.isometric.synth import SyntheticSubject, posture_grid, write_with_effects

ROOT = __import__("pathlib").Path(__file__).resolve().parents[1]
TRUTH = ROOT / "problems" / "legs" / "leg8_synthetic_physiological.toml"


class DynamometerZeroOffset(Effect):
    """``dynamometer_zero_offset``: a constant moment per joint that the dynamometer adds to every reading
    (a zero set with the limb's weight on the arm, or drift), in the joint's flexion direction."""

    name = "dynamometer_zero_offset"
    typical = {"hip_zero_offset_Nm": 8.0, "knee_zero_offset_Nm": -6.0, "ankle_zero_offset_Nm": 4.0}
    predicts = "the same residual at every posture of a joint, of opposite sign in its flexion and extension tasks"

    def parameters(self, leg):
        return [EffectParameter(f"{j}_zero_offset_Nm", 0.0, -40.0, 40.0, 5.0, "N m") for j in JOINTS]

    def extra_moment(self, q, theta, ctx):
        return ctx.task.direction * theta[f"{JOINTS[ctx.task.joint_index]}_zero_offset_Nm"]


@pytest.fixture
def registered():
    """The effect registered for one test, and taken out again: the rest of the suite sees the shipped
    candidates only (a loop without --candidates tests every registered effect)."""
    assert register_effect(DynamometerZeroOffset) is DynamometerZeroOffset
    try:
        yield DynamometerZeroOffset
    finally:
        CANDIDATES.pop(DynamometerZeroOffset.name, None)


def test_the_registry_refuses_what_is_not_an_effect_of_its_own(registered):
    assert CANDIDATES["dynamometer_zero_offset"] is DynamometerZeroOffset
    assert register_effect(DynamometerZeroOffset) is DynamometerZeroOffset  # registering twice is harmless
    with pytest.raises(ValueError, match="already registered"):
        register_effect(type("Another", (Effect,), {"name": "coactivation"}))
    with pytest.raises(ValueError, match="needs a name of its own"):
        register_effect(type("Nameless", (Effect,), {}))
    with pytest.raises(TypeError, match="not a subclass"):
        register_effect(dict)
    with pytest.raises(ValueError, match="typical must map"):
        register_effect(type("Odd", (Effect,), {"name": "odd_effect", "typical": {"x": "big"}}))
    assert "odd_effect" not in CANDIDATES


@pytest.mark.slow
def test_an_effect_declared_in_a_test_file_is_planted_found_and_recovered(tmp_path, registered):
    truth = load_leg(TRUTH)
    planted = planted_values("dynamometer_zero_offset", 1.5, truth)
    assert planted == {"hip_zero_offset_Nm": 12.0, "knee_zero_offset_Nm": -9.0, "ankle_zero_offset_Nm": 6.0}
    subjects = [SyntheticSubject("s1", 1.80, 75.0, 1.0, 1.0), SyntheticSubject("s2", 1.66, 60.0, 0.8, 1.0)]
    write_with_effects(tmp_path / "subjects", truth, subjects, ModelOptions(parallel_elastic=False),
                       {t: posture_grid(t, 7) for t in TASKS}, {"dynamometer_zero_offset": planted},
                       np.random.default_rng(7))
    problem = tmp_path / "p.toml"
    problem.write_text(f'[model]\nparameters = "{TRUTH}"\nparallel_elastic = false\n[subjects]\n'
                       f'folders = ["{tmp_path / "subjects"}"]\n[parameters.fiber_width]\nlower = 0.2\nupper = 3.0\n'
                       '[parameters.strength_scale]\nlower = 0.1\nupper = 5.0\n')
    result = run_loop(load_problem(problem), candidates=["coactivation", "dynamometer_zero_offset", "activation_deficit"],
                      max_steps=1, log=lambda *_: None)
    assert result.effects_added == ["dynamometer_zero_offset"], (result.steps, result.rejected)
    found = {e.parameter.name: e for e in result.final.estimates if e.parameter.effect == "dynamometer_zero_offset"}
    # within 10 % (the free widths take a little of the ankle's offset: 5.6 of 6 N m when measured)
    for name, value in planted.items():
        assert found[name].value == pytest.approx(value, rel=0.1) and found[name].standard_error is not None, name


def test_the_shipped_candidates_are_all_registered_and_the_test_effect_is_gone_after_its_tests():
    assert list(CANDIDATES)[:7] == ["passive_joint_moment", "angle_offset", "coactivation", "optimal_length_scale",
                                    "moment_arm_variation", "activation_deficit", "muscle_strength"]
    assert "dynamometer_zero_offset" not in CANDIDATES
