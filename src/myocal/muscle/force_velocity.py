"""Contractile-element force--velocity relation of McLean, Su & van den Bogert (2003).

Velocities are in optimal CE lengths per second (``Lceopt/s``), negative in
shortening; the returned factor multiplies isometric force.

Source: McLean, Su & van den Bogert (2003) J Biomech Eng 125:864-874; gait2d
reference manual (van den Bogert 2010).
"""

from __future__ import annotations

import casadi as ca


def eccentric_constant(max_velocity, curvature, eccentric_force_max):
    """``c3 = Vmax A (gmax - 1) / (A + 1)``.

    With this constant the slope of the force--velocity curve is continuous at
    ``Vce = 0``, both branches having slope ``(A + 1) / (A Vmax)``.
    """
    return max_velocity * curvature * (eccentric_force_max - 1) / (curvature + 1)


def force_velocity_mclean2003(fiber_velocity, max_velocity, curvature=0.25, eccentric_force_max=1.5):
    """Force--velocity factor ``F2(Vce)`` including the eccentric branch.

    ``F2 = (Vmax + Vce) / (Vmax - Vce/A)`` for ``Vce < 0`` (Hill's hyperbola),
    ``F2 = (gmax Vce + c3) / (Vce + c3)`` for ``Vce >= 0``, with ``c3`` from
    :func:`eccentric_constant`.  ``F2(0) = 1``, ``F2(-Vmax) = 0`` and
    ``F2 -> gmax`` as ``Vce -> inf``.

    Parameters
    ----------
    fiber_velocity : Vce, Lceopt/s (negative = shortening).
    max_velocity : Vmax, Lceopt/s (10 in the gait2d manual, 12 in gait2dc_par.xls).
    curvature : A, Hill's curvature constant (0.25).
    eccentric_force_max : gmax, eccentric force asymptote in units of isometric force (1.5).
    """
    c3 = eccentric_constant(max_velocity, curvature, eccentric_force_max)
    shortening = (max_velocity + fiber_velocity) / (max_velocity - fiber_velocity / curvature)
    lengthening = (eccentric_force_max * fiber_velocity + c3) / (fiber_velocity + c3)
    return ca.if_else(fiber_velocity < 0, shortening, lengthening)


def damping_force(fiber_velocity, damping=0.001):
    """Linear CE damping ``b Vce`` (b = 0.001 Fmax per Lceopt/s, gait2d).

    Keeps the implicit state equation solvable for ``Vce`` at zero activation.
    """
    return damping * fiber_velocity
