"""The eight-muscle leg: conventions, moments, scaling and the 1998 paper's Fig. 3 claim."""

import casadi as ca
import numpy as np
import pytest

from myocal.body.architecture import theoretical_leg
from myocal.body.leg import (
    LEG_MUSCLE_PARAMETERS,
    TASKS,
    ModelOptions,
    Task,
    isometric_function,
    load_leg,
    state_function,
)
from myocal.isometric.moments import isometric_moments, muscle_moment_at
from myocal.muscle.force_length import ForceLengthShape


def test_eight_muscles_from_the_data_file(leg):
    assert leg.muscle_names == ("iliopsoas", "glutei", "hamstrings", "rectus_femoris", "vasti",
                                "gastrocnemius", "soleus", "tibialis_anterior")
    assert leg.reference_height_m == 1.80
    assert leg.muscles[leg.index("soleus")].parameters.max_isometric_force == 4000


def test_knee_convention_is_translated_from_gait2d(leg):
    # Flexing the knee shortens the hamstrings and lengthens rectus femoris and vasti.
    lm0 = leg.muscle_tendon_lengths([0.0, 0.0, 0.0])[0]
    lm1 = leg.muscle_tendon_lengths([0.0, 0.5, 0.0])[0]
    assert lm1[leg.index("hamstrings")] < lm0[leg.index("hamstrings")]
    assert lm1[leg.index("rectus_femoris")] > lm0[leg.index("rectus_femoris")]
    assert lm1[leg.index("vasti")] > lm0[leg.index("vasti")]
    # dorsiflexion lengthens soleus, hip flexion lengthens glutei
    assert leg.muscle_tendon_lengths([0, 0, 0.3])[0][leg.index("soleus")] > lm0[leg.index("soleus")]
    assert leg.muscle_tendon_lengths([0.3, 0, 0])[0][leg.index("glutei")] > lm0[leg.index("glutei")]


def test_agonists_of_each_task(leg):
    names = lambda task: {leg.muscle_names[i] for i in leg.agonists(task)}  # noqa: E731
    assert names(Task.HIP_FLEXION) == {"iliopsoas", "rectus_femoris"}
    assert names(Task.HIP_EXTENSION) == {"glutei", "hamstrings"}
    assert names(Task.KNEE_FLEXION) == {"hamstrings", "gastrocnemius"}
    assert names(Task.KNEE_EXTENSION) == {"rectus_femoris", "vasti"}
    assert names(Task.ANKLE_DORSIFLEXION) == {"tibialis_anterior"}
    assert names(Task.ANKLE_PLANTARFLEXION) == {"gastrocnemius", "soleus"}


def test_moment_equals_virtual_work(leg):
    # M_j = -dLm/dq_j F for every muscle: check the symbolic moment against the
    # derivative of the symbolic path length.
    fn = isometric_function()
    q = ca.SX.sym("q", 3)
    p = leg.parameter_vector()
    lce = np.full(8, 0.9)
    out = fn(lce=lce, a=np.ones(8), p=p, q=q)
    n = len(LEG_MUSCLE_PARAMETERS)
    lm = ca.vertcat(*[p[i * n + 14] - ca.dot(p[i * n + 15:i * n + 18], q) for i in range(8)])
    expected = -ca.mtimes(ca.jacobian(lm, q).T, out["force"])
    check = ca.Function("check", [q], [out["moment"] - expected])
    assert np.abs(np.asarray(check([0.3, 0.5, -0.1]))).max() < 1e-10


def test_leg_state_function_agrees_with_isometric_function(leg, rng):
    f = state_function()
    g = isometric_function()
    assert f.name_in() == ["x", "xdot", "u", "p", "q"]
    for _ in range(5):
        a, lce, q = rng.uniform(0, 1, 8), rng.uniform(0.6, 1.4, 8), rng.uniform(-0.5, 1.0, 3)
        out = f(x=np.concatenate([a, lce]), xdot=np.zeros(16), u=a, p=leg.parameter_vector(), q=q)
        iso = g(lce=lce, a=a, p=leg.parameter_vector(), q=q)
        np.testing.assert_allclose(np.asarray(out["f"])[8:], np.asarray(iso["residual"]), atol=1e-12)
        np.testing.assert_allclose(np.asarray(out["f"])[:8].ravel(), 0.0, atol=1e-12)
        np.testing.assert_allclose(np.asarray(out["moment"]), np.asarray(iso["moment"]), rtol=1e-12)


def test_mapped_function_equals_point_by_point(leg, rng):
    N = 25
    q = rng.uniform([-0.5, 0, -0.5], [1.2, 1.5, 0.4], (N, 3))
    pred = isometric_moments(leg, Task.KNEE_EXTENSION, q)
    assert pred.converged.all()
    for i in range(0, N, 6):
        single = isometric_moments(leg, Task.KNEE_EXTENSION, q[i:i + 1])
        assert single.moment_Nm[0] == pytest.approx(pred.moment_Nm[i], rel=1e-10)
    # residuals of the mapped symbolic function vanish at the solved fibre lengths
    fn = isometric_function().map(N)
    a = leg.activations(Task.KNEE_EXTENSION)
    out = fn(pred.fiber_length.T, np.tile(a[:, None], N), np.tile(leg.parameter_vector()[:, None], N), q.T)
    assert np.abs(np.asarray(out[0])).max() < 1e-10
    np.testing.assert_allclose(-np.asarray(out[2])[1], pred.moment_Nm, rtol=1e-12)


def test_antagonist_passive_force_only_with_pee(leg):
    # Knee flexed 100 deg stretches rectus femoris/vasti beyond PEE slack: in a knee
    # flexion effort their passive force opposes the moment only when the PEE is on.
    q = np.radians([[0.0, 110.0, 0.0]])
    on = isometric_moments(leg, Task.KNEE_FLEXION, q, ModelOptions(parallel_elastic=True))
    off = isometric_moments(leg, Task.KNEE_FLEXION, q, ModelOptions(parallel_elastic=False))
    assert on.moment_Nm[0] < off.moment_Nm[0] - 1.0
    assert abs(off.force_N[0, leg.index("vasti")]) < 1e-6


def test_height_scaling_scales_moments_with_height(leg):
    q = np.radians([[20.0, 30.0, 5.0], [-10.0, 60.0, -10.0]])
    tall = leg.scaled_to_height(1.80)
    short = leg.scaled_to_height(1.62)
    for task in TASKS:
        ratio = isometric_moments(short, task, q).moment_Nm / isometric_moments(tall, task, q).moment_Nm
        # geometric similarity: same normalised fibre lengths, moment arms x 0.9
        # (up to the small linear slack stiffness, which is in Fmax per metre)
        np.testing.assert_allclose(ratio, 0.9, rtol=2e-3)
    with pytest.raises(ValueError):
        leg.scaled_to_height(3.0)


@pytest.mark.parametrize("shape,limit", [(ForceLengthShape.PARABOLA, 0.02), (ForceLengthShape.GAUSSIAN, 0.5)])
def test_theoretical_hamstrings_produce_far_less_hip_extension_near_neutral(leg, shape, limit):
    # van den Bogert et al. 1998, Fig. 3a vs 3c: with morphology-based widths (0.54) the
    # hamstrings produce almost no hip extension moment near the neutral posture.
    options = ModelOptions(shape, parallel_elastic=False)
    published = muscle_moment_at(leg, Task.HIP_EXTENSION, "hamstrings", (0, 0, 0), options)
    theoretical = muscle_moment_at(theoretical_leg(leg), Task.HIP_EXTENSION, "hamstrings", (0, 0, 0), options)
    assert published > 100.0
    assert theoretical < limit * published


def test_load_leg_rejects_unknown_keys(tmp_path):
    from myocal.errors import InputError

    bad = tmp_path / "leg.toml"
    bad.write_text('[model]\nreference_height_m = 1.8\n[muscles.soleus]\nmax_isometric_force = 1\nfibre_width = 1\n')
    with pytest.raises(InputError, match="unknown keys"):
        load_leg(bad)


def test_pee_linear_term_is_gait2dc_s_hundredth_fmax_per_metre(leg):
    """gait2dc.c (MuscleDynamics) uses ``k1 = 0.01 * Lceopt`` Fmax per Lceopt for the slack PEE, i.e.
    0.01 Fmax per metre.  An independent evaluation of gait2dc's PEE gives 73.10 N m of maximal hip
    extension at hip -30, knee 120, ankle -30 deg with PEE on (0.01 Fmax per Lceopt gave 68.31)."""
    from myocal.muscle import hill

    q = np.radians([[-30.0, 120.0, -30.0]])
    assert isometric_moments(leg, Task.HIP_EXTENSION, q, ModelOptions()).moment_Nm[0] == pytest.approx(73.10, abs=0.01)
    p = leg.muscles[leg.index("vasti")].parameters
    pn = p.as_dict()
    slack_pee = float(ca.evalf(hill.fiber_force(1.0, 0.0, 0.0, pn, ForceLengthShape.GAUSSIAN)))
    assert slack_pee == pytest.approx(0.01 * p.optimal_fiber_length * (1.0 - p.pee_slack_length), rel=1e-12)
