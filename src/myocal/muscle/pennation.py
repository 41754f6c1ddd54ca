"""Constant-volume (constant-thickness) pennation model.

The muscle keeps its thickness ``h = Lceopt sin(phi0)`` as fibres change
length, so ``sin(phi) = sin(phi0) / Lce`` (``Lce`` normalised by ``Lceopt``).  The
fibre's projection on the line of action is ``Lce cos(phi)`` and its force is
transmitted with the factor ``cos(phi)``.  With ``phi0 = 0`` the model reduces
to a parallel-fibred muscle.

Source: van den Bogert, Gerritsen & Cole (1998): pennation in a constant-volume
model can widen the muscle-level force--length curve by at most about 40 %;
Zajac (1989) Crit Rev Biomed Eng 17:359-411 for the planar constant-thickness model.
"""

from __future__ import annotations

import casadi as ca


def pennation_cosine(fiber_length, optimal_pennation_angle):
    """``cos(phi) = sqrt(1 - (sin(phi0) / Lce)^2)``; defined for ``Lce > sin(phi0)``."""
    return ca.sqrt(1 - (ca.sin(optimal_pennation_angle) / fiber_length) ** 2)


def belly_length(fiber_length, optimal_pennation_angle):
    """Projection of the fibre on the line of action, ``Lce cos(phi)`` (in Lceopt)."""
    return fiber_length * pennation_cosine(fiber_length, optimal_pennation_angle)


def fiber_length_from_belly(belly, optimal_pennation_angle):
    """Inverse of :func:`belly_length`: ``Lce = sqrt(belly^2 + sin(phi0)^2)``."""
    return ca.sqrt(belly**2 + ca.sin(optimal_pennation_angle) ** 2)
