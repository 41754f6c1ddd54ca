import numpy as np
import pytest

from myocal.body import architecture
from myocal.body.architecture import (
    THEORETICAL_WIDTH,
    max_isometric_force,
    muscle_level_width,
    optimal_fiber_length,
    physiological_cross_sectional_area,
    sarcomeres_in_series,
    tendon_slack_for_peak_at,
    theoretical_leg,
)
from myocal.muscle.force_length import sarcomere_width


def test_optimal_fiber_length_is_276_micrometres_per_sarcomere():
    assert optimal_fiber_length(1) == pytest.approx(2.76e-6, rel=1e-14)
    assert optimal_fiber_length(36957) == pytest.approx(36957 * 2.76e-6, rel=1e-14)


def test_implied_sarcomere_counts_of_the_reference():
    # n = Lceopt / 2.76 um (van den Bogert et al. 1998) for the gait2dc_par.xls Lceopt: iliopsoas 36 957, glutei 72 464, soleus 19 928 (n = Lceopt / 2.76 um)
    assert round(sarcomeres_in_series(0.102)) == 36957
    assert round(sarcomeres_in_series(0.200)) == 72464
    assert round(sarcomeres_in_series(0.055)) == 19928


def test_theoretical_width_from_sarcomere_numbers():
    assert THEORETICAL_WIDTH == pytest.approx(sarcomere_width(), abs=0.01)


def test_fmax_is_stress_times_pcsa():
    pcsa = physiological_cross_sectional_area(muscle_volume_m3=300e-6, fiber_length_m=0.05)
    assert pcsa == pytest.approx(60e-4, rel=1e-14)  # 60 cm^2
    # sigma_max 25 N/cm^2 = 2.5e5 Pa
    assert max_isometric_force(2.5e5, pcsa) == pytest.approx(1500.0, rel=1e-12)
    with pytest.raises(ValueError):
        max_isometric_force(-1.0, pcsa)


def test_pennation_widens_the_muscle_curve_by_about_40_percent_at_most():
    # van den Bogert et al. 1998: pennation alone widens the curve by at most ~40 %
    angles = np.radians([0, 10, 20, 25, 30])
    ratios = [muscle_level_width(0.54, a) / 0.54 for a in angles]
    assert ratios[0] == pytest.approx(1.0, abs=1e-6)
    assert all(b > a for a, b in zip(ratios, ratios[1:]))
    assert ratios[-1] == pytest.approx(1.4, abs=0.1)


def test_theoretical_leg_has_all_widths_054_and_keeps_the_rest(leg):
    theo = theoretical_leg(leg)
    for a, b in zip(leg.muscles, theo.muscles):
        assert b.parameters.fiber_width == 0.54
        assert b.parameters.optimal_fiber_length == a.parameters.optimal_fiber_length
        assert b.parameters.tendon_slack_length == a.parameters.tendon_slack_length


def test_tendon_slack_identity_puts_the_peak_at_the_posture(leg):
    from myocal.body.leg import Task
    from myocal.isometric.moments import isometric_moments

    posture = np.radians([30.0, 40.0, 0.0])
    slack = tendon_slack_for_peak_at(leg, posture)
    tuned = leg.with_muscle_parameters(tendon_slack_length=slack)
    pred = isometric_moments(tuned, Task.HIP_EXTENSION, posture[None, :])
    i = tuned.index("glutei")
    # a = 1, Lce = 1, SEE at umax: the fibre sits at its optimum (the small linear terms aside)
    assert pred.fiber_length[0, i] == pytest.approx(1.0, abs=2e-3)
    assert architecture.THEORETICAL_WIDTH == 0.54
