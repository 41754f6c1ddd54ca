import casadi as ca
import pytest

from myocal.muscle.force_velocity import eccentric_constant, force_velocity_mclean2003

V = ca.SX.sym("v")


def fv(vmax=12.0, A=0.25, gmax=1.5):
    expr = force_velocity_mclean2003(V, vmax, A, gmax)
    return ca.Function("f2", [V], [expr, ca.jacobian(expr, V)])


def test_c3_of_the_reference_example():
    # McLean et al. (2003) / gait2d manual (van den Bogert 2010): with Vmax = 10 (A 0.25, gmax 1.5), c3 = 1.0 and both slopes are 0.5
    assert eccentric_constant(10.0, 0.25, 1.5) == pytest.approx(1.0, rel=1e-14)
    f = fv(vmax=10.0)
    for v in (-1e-9, 1e-9):
        assert float(f(v)[1]) == pytest.approx(0.5, rel=1e-6)


@pytest.mark.parametrize("vmax,A,gmax", [(12.0, 0.25, 1.5), (10.0, 0.3, 1.8), (6.0, 0.2, 1.3)])
def test_continuity_and_slope_continuity_at_zero(vmax, A, gmax):
    f = fv(vmax, A, gmax)
    eps = 1e-8
    left, right = f(-eps), f(eps)
    assert float(f(0.0)[0]) == pytest.approx(1.0, abs=1e-15)
    assert float(left[0]) == pytest.approx(float(right[0]), abs=1e-7)
    expected_slope = (A + 1) / (A * vmax)
    assert float(left[1]) == pytest.approx(expected_slope, rel=1e-6)
    assert float(right[1]) == pytest.approx(expected_slope, rel=1e-6)


def test_zero_force_at_maximal_shortening_velocity():
    assert float(fv(12.0)(-12.0)[0]) == pytest.approx(0.0, abs=1e-15)


def test_eccentric_asymptote_is_gmax():
    f = fv(12.0, 0.25, 1.5)
    assert float(f(1e7)[0]) == pytest.approx(1.5, rel=1e-6)
    assert float(f(50.0)[0]) < 1.5  # approached from below


def test_monotonic_increasing():
    f = fv()
    values = [float(f(v)[0]) for v in (-11.0, -5.0, -1.0, 0.0, 1.0, 5.0, 50.0)]
    assert all(a < b for a, b in zip(values, values[1:]))
