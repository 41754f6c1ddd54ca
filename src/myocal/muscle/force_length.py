"""Contractile-element force--length relations.

Lengths are normalised by the optimal CE length ``Lceopt``; forces by ``Fmax``.

Sources
-------
* Gaussian: van den Bogert (2010), gait2d reference manual; gait2d.c / gait2dc.c.
* Parabola: Gerritsen, van den Bogert & Nigg (1996); van den Bogert, Gerritsen &
  Cole (1998) J Electromyogr Kinesiol 8:119-124.
* Sarcomere width: van den Bogert et al. (1998): active force between 1.27 and
  4.24 um sarcomere length with its peak at 2.76 um gives width 0.54.
"""

from __future__ import annotations

from enum import Enum

import casadi as ca

#: Sarcomere length of peak active force, m (van den Bogert et al. 1998).
SARCOMERE_OPTIMAL_LENGTH = 2.76e-6
#: Shortest sarcomere length with active force (filament overlap limit), m.
SARCOMERE_MIN_ACTIVE_LENGTH = 1.27e-6
#: Longest sarcomere length with active force (no filament overlap), m.
SARCOMERE_MAX_ACTIVE_LENGTH = 4.24e-6


class ForceLengthShape(Enum):
    """Shape of the CE force--length curve."""

    GAUSSIAN = "gaussian"
    PARABOLA = "parabola"


def force_length_gaussian(fiber_length, fiber_width):
    """Gaussian CE force--length curve of gait2d.

    ``F1 = exp(-((Lce - 1) / W)^2)``

    Parameters
    ----------
    fiber_length : CasADi expression
        CE length normalised by ``Lceopt`` (dimensionless).
    fiber_width : CasADi expression
        Width ``W`` (dimensionless, relative to ``Lceopt``).
    """
    return ca.exp(-(((fiber_length - 1) / fiber_width) ** 2))


def force_length_parabola(fiber_length, fiber_width):
    """Parabolic CE force--length curve of Gerritsen et al. (1996).

    ``F1 = 1 - ((Lce - 1) / W)^2`` for ``|Lce - 1| < W``, else 0: active force only
    between ``1 - W`` and ``1 + W`` (van den Bogert et al. 1998, Fig. 1).
    """
    return ca.fmax(0, 1 - ((fiber_length - 1) / fiber_width) ** 2)


def force_length(fiber_length, fiber_width, shape: ForceLengthShape = ForceLengthShape.GAUSSIAN):
    """CE force--length curve of the chosen ``shape``.

    Both shapes have value 1 and curvature ``-2/W^2`` at ``Lce = 1``.
    """
    if shape is ForceLengthShape.GAUSSIAN:
        return force_length_gaussian(fiber_length, fiber_width)
    if shape is ForceLengthShape.PARABOLA:
        return force_length_parabola(fiber_length, fiber_width)
    raise ValueError(f"unknown force-length shape {shape!r}")


def sarcomere_width(
    min_active_length: float = SARCOMERE_MIN_ACTIVE_LENGTH,
    max_active_length: float = SARCOMERE_MAX_ACTIVE_LENGTH,
    optimal_length: float = SARCOMERE_OPTIMAL_LENGTH,
) -> float:
    """Force--length width from the sarcomere's active range.

    ``W = (L_max - L_min) / (2 L_opt)``: half the active range relative to the
    optimal length.  The defaults (1.27, 4.24, 2.76 um; van den Bogert et al. 1998)
    give 0.538, the paper's 0.54.
    """
    if not min_active_length < optimal_length < max_active_length:
        raise ValueError("need min_active_length < optimal_length < max_active_length")
    return (max_active_length - min_active_length) / (2.0 * optimal_length)
