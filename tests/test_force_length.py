import casadi as ca
import numpy as np
import pytest

from myocal.muscle.force_length import (
    ForceLengthShape,
    force_length,
    force_length_gaussian,
    force_length_parabola,
    sarcomere_width,
)


def value(expr):
    return float(ca.evalf(expr))


@pytest.mark.parametrize("shape", list(ForceLengthShape))
def test_peak_value_one_at_optimal_length(shape):
    assert value(force_length(1.0, 0.54, shape)) == pytest.approx(1.0, abs=1e-15)


def test_gaussian_known_points():
    # exp(-((Lce-1)/W)^2) at one width from the peak is exp(-1)
    assert value(force_length_gaussian(1.5, 0.5)) == pytest.approx(np.exp(-1.0), rel=1e-14)
    assert value(force_length_gaussian(0.75, 0.5)) == pytest.approx(np.exp(-0.25), rel=1e-14)


def test_parabola_known_points_and_zero_outside_active_range():
    W = 0.54
    assert value(force_length_parabola(1 + W / 2, W)) == pytest.approx(0.75, rel=1e-14)
    assert value(force_length_parabola(1 - W, W)) == pytest.approx(0.0, abs=1e-15)
    assert value(force_length_parabola(1 + 1.2 * W, W)) == 0.0
    assert value(force_length_parabola(1 - 1.5 * W, W)) == 0.0


@pytest.mark.parametrize("W", [0.44, 0.54, 1.04])
def test_both_shapes_have_curvature_minus_two_over_width_squared(W):
    lce = ca.SX.sym("lce")
    for shape in ForceLengthShape:
        curvature = ca.Function("c", [lce], [ca.hessian(force_length(lce, W, shape), lce)[0]])
        assert float(curvature(1.0)) == pytest.approx(-2 / W**2, rel=1e-12)


def test_gaussian_is_wider_than_parabola_at_low_force():
    W = 0.54
    lce = 1 + 0.9 * W
    assert value(force_length_gaussian(lce, W)) > value(force_length_parabola(lce, W))


def test_sarcomere_width_is_the_papers_054():
    # van den Bogert et al. 1998: 1.27..4.24 um active range, peak 2.76 um -> width 0.54
    assert sarcomere_width() == pytest.approx(0.54, abs=0.01)
    assert sarcomere_width() == pytest.approx((4.24 - 1.27) / (2 * 2.76), rel=1e-12)


def test_sarcomere_width_rejects_inconsistent_limits():
    with pytest.raises(ValueError):
        sarcomere_width(3.0e-6, 4.0e-6, 2.76e-6)
