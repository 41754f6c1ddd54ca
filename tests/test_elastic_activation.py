import casadi as ca
import pytest

from myocal.muscle.activation import activation_rate
from myocal.muscle.elastic import (
    SLACK_STIFFNESS,
    parallel_elastic_force,
    pee_stiffness_das3,
    series_elastic_force,
    series_stiffness,
)


def value(expr):
    return float(ca.evalf(expr))


def test_see_carries_fmax_at_umax_strain():
    slack, umax = 0.245, 0.05
    elongation = umax * slack
    force = value(series_elastic_force(slack + elongation, slack, umax))
    assert force == pytest.approx(1.0 + SLACK_STIFFNESS * elongation, rel=1e-14)


def test_slack_elements_are_linear_with_the_small_stiffness():
    assert value(series_elastic_force(0.30, 0.32, 0.05)) == pytest.approx(-0.02 * SLACK_STIFFNESS, rel=1e-12)
    assert value(parallel_elastic_force(1.0, 1.2)) == pytest.approx(-0.2 * SLACK_STIFFNESS, rel=1e-12)


def test_pee_quadratic_beyond_slack():
    assert value(parallel_elastic_force(1.7, 1.2, 1.0)) == pytest.approx(0.25 + 0.5 * SLACK_STIFFNESS, rel=1e-12)


def test_see_stiffness_formula():
    assert series_stiffness(0.2, 0.04) == pytest.approx(1 / (0.008**2), rel=1e-14)


def test_das3_pee_stiffness_gives_krel_at_one_width():
    W, krel = 0.6, 0.3
    k = pee_stiffness_das3(krel, W)
    assert k * W**2 == pytest.approx(krel, rel=1e-14)


def test_activation_time_constants():
    # He et al. 1991 form: time constant Tact when u = 1 and Tdeact when u = 0
    tact, tdeact = 0.01, 0.03
    assert value(activation_rate(1.0, 0.0, tact, tdeact)) == pytest.approx(1 / tact, rel=1e-14)
    assert value(activation_rate(0.0, 1.0, tact, tdeact)) == pytest.approx(-1 / tdeact, rel=1e-14)
    assert value(activation_rate(0.4, 0.4, tact, tdeact)) == 0.0
