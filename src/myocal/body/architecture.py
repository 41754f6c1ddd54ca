"""Morphology scaling: from sarcomeres, volume and PCSA to whole-muscle CE parameters.

The hybrid approach of van den Bogert, Gerritsen & Cole (1998): properties that
morphology determines well are computed here; the rest (force--length width, SEE
slack) are left to identification.

* ``Lceopt = 2.76 um x n`` for ``n`` sarcomeres in series;
* ``Fmax = sigma_max x PCSA`` with ``PCSA = muscle volume / fibre length``
  (sigma_max between 20 and 100 N/cm^2 in the literature);
* force--length width 0.54 from the sarcomere's active range;
* pennation in a constant-volume (constant-thickness) model where an angle is
  declared (:mod:`myocal.muscle.pennation`).
"""

from __future__ import annotations

import numpy as np

from ..muscle.force_length import SARCOMERE_OPTIMAL_LENGTH, sarcomere_width

#: The 1998 paper's morphology-based width (0.538 from the sarcomere, rounded as published).
THEORETICAL_WIDTH = 0.54


def optimal_fiber_length(sarcomeres_in_series: float, sarcomere_optimal_length: float = SARCOMERE_OPTIMAL_LENGTH) -> float:
    """``Lceopt = L_sarc,opt n`` in m (2.76 um per sarcomere; van den Bogert et al. 1998)."""
    if sarcomeres_in_series <= 0:
        raise ValueError("the number of sarcomeres in series must be positive")
    return sarcomere_optimal_length * sarcomeres_in_series


def sarcomeres_in_series(optimal_fiber_length_m: float, sarcomere_optimal_length: float = SARCOMERE_OPTIMAL_LENGTH) -> float:
    """Inverse of :func:`optimal_fiber_length`: ``n = Lceopt / 2.76 um``."""
    return optimal_fiber_length_m / sarcomere_optimal_length


def physiological_cross_sectional_area(muscle_volume_m3: float, fiber_length_m: float) -> float:
    """``PCSA = V / Lf`` (m^2), perpendicular to the fibres.

    With pennation the force along the tendon is reduced by ``cos(phi)``; the
    Hill model applies that factor (:mod:`myocal.muscle.pennation`), not the PCSA.
    """
    if muscle_volume_m3 <= 0 or fiber_length_m <= 0:
        raise ValueError("volume and fibre length must be positive")
    return muscle_volume_m3 / fiber_length_m


def max_isometric_force(max_stress_Pa: float, pcsa_m2: float) -> float:
    """``Fmax = sigma_max PCSA`` in N (sigma_max in Pa: 20--100 N/cm^2 = 2e5--1e6 Pa)."""
    if max_stress_Pa <= 0 or pcsa_m2 <= 0:
        raise ValueError("stress and PCSA must be positive")
    return max_stress_Pa * pcsa_m2


def muscle_level_width(fiber_width: float, optimal_pennation_angle: float) -> float:
    """Width of the muscle-level (belly) force--length curve of a pennated parabola.

    The fibre's active range ``[1 - W, 1 + W]`` (parabola) maps to belly lengths
    ``sqrt(Lf^2 - sin^2 phi0)``; the returned width is half that belly range
    divided by the belly length at which the belly force ``F1(Lf) cos(phi)`` peaks,
    i.e. the width an unpennated muscle would need for the same active range.
    Fibres cannot shorten below ``sin(phi0)`` (they would stand perpendicular to
    the line of action), which bounds the range from below.
    """
    from scipy.optimize import brentq  # lazy: scipy.optimize costs 0.3 s to import
    s = np.sin(optimal_pennation_angle)
    if not 0 <= s < 1:
        raise ValueError("pennation angle must be in [0, pi/2)")

    def belly(lf):
        return np.sqrt(max(lf * lf - s * s, 0.0))

    def belly_force_slope(lf):
        # d/dLf of F1(Lf) Lf cos(phi)/Lf = (1 - ((Lf-1)/W)^2) sqrt(Lf^2 - s^2)/Lf
        h = 1e-7
        f = lambda x: (1 - ((x - 1) / fiber_width) ** 2) * belly(x) / x
        return (f(lf + h) - f(lf - h)) / (2 * h)

    lo = max(1 - fiber_width, s)
    peak = brentq(belly_force_slope, max(lo, s + 1e-9) + 1e-9, 1 + fiber_width - 1e-9)
    return (belly(1 + fiber_width) - belly(lo)) / 2 / belly(peak)


def theoretical_leg(leg, width: float = THEORETICAL_WIDTH):
    """The 1998 paper's morphology-only ("theoretical") model: every width ``width``.

    Lceopt and Fmax stay as in ``leg`` (morphology); the SEE slack lengths are kept
    because the paper's own theoretical slack lengths were not available to us
    (see :func:`tendon_slack_for_peak_at` for a morphology-only alternative).
    """
    return leg.with_muscle_parameters(fiber_width={name: width for name in leg.muscle_names})


def tendon_slack_for_peak_at(leg, posture_rad) -> dict:
    """SEE slack lengths that put each muscle's isometric force peak at ``posture_rad``.

    ``SEEslack = (Lm(q*) - Lceopt) / (1 + umax)``: at full activation and Lce = 1
    the SEE carries Fmax at strain umax (csu-hmc/gait2d issue 22).
    """
    lm = leg.muscle_tendon_lengths(np.asarray(posture_rad, dtype=float)[None, :])[0]
    return {m.name: (lm[i] - m.parameters.optimal_fiber_length) / (1 + m.parameters.tendon_strain_at_max_force)
            for i, m in enumerate(leg.muscles)}


__all__ = [
    "THEORETICAL_WIDTH", "optimal_fiber_length", "sarcomeres_in_series",
    "physiological_cross_sectional_area", "max_isometric_force", "muscle_level_width",
    "theoretical_leg", "tendon_slack_for_peak_at", "sarcomere_width",
]
