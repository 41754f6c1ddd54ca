"""A history-dependent parallel element that engages on activation (titin-like), for the Hill model.

After an active stretch, muscle force stays above the isometric force at the same length
(residual force enhancement) and the passive force after deactivation stays raised
(Herzog & Leonard 2002, J Exp Biol 205:1275-1283).  Titin models explain both by a spring
that binds (to actin, or stiffens with calcium) when the muscle is activated, so that
stretch beyond the length where it engaged loads it (e.g. Rode, Siebert & Blickhan 2009,
J Theor Biol 259:350-360; Herzog 2014, Am J Physiol Cell Physiol 306:C1-C7).

Here the element is reduced to one extra state, the engagement length ``Le`` (in Lceopt):

    dLe/dt = (1 - a) (Lce - Le) / T_release         (it follows the fibre while inactive)
    F_titin = k_titin max(Lce - Le, 0)^2             [Fmax]

While the muscle is active (``a`` ~ 1) ``Le`` is held where the fibre was at activation, so
a stretch loads the spring; after deactivation it lets go with the time constant
``T_release`` (the slowly decaying passive force after deactivation).  A muscle held at
constant length (isometric) never loads it.  Only two parameters, ``titin_stiffness``
(Fmax per Lceopt^2) and ``titin_release_time`` (s), are added.
"""

from __future__ import annotations

import casadi as ca

from . import hill, pennation

#: parameters appended to :data:`myocal.muscle.hill.HILL_PARAMETERS` by this element
TITIN_PARAMETERS = ("titin_stiffness", "titin_release_time")


def engagement_rate(fiber_length, engagement_length, active_state, release_time):
    """``dLe/dt = (1 - a)(Lce - Le) / T_release`` (Lceopt/s)."""
    return (1 - active_state) * (fiber_length - engagement_length) / release_time


def titin_force(fiber_length, engagement_length, stiffness):
    """``F_titin = k max(Lce - Le, 0)^2`` in Fmax (C1 at engagement)."""
    return stiffness * ca.fmax(fiber_length - engagement_length, 0) ** 2


def hill_titin_state_equation(x, xdot, u, p, muscle_tendon_length, shape):
    """Hill state equation with the titin-like element in parallel with the CE.

    ``x = [a, Lce, Le]``, ``p`` = :data:`HILL_PARAMETERS` followed by :data:`TITIN_PARAMETERS`.
    Residuals: the Hill model's two (the force balance gains ``- cos(phi) F_titin``) and
    ``dLe/dt - engagement_rate``.  Returns the residual (3 x 1) and the force (N).
    """
    n = hill.N_HILL_PARAMETERS
    f, force = hill.state_equation(x[:2], xdot[:2], u, p[:n], muscle_tendon_length, shape)
    pn = hill.unpack(p[:n])
    stiffness, release_time = p[n], p[n + 1]
    cos_phi = pennation.pennation_cosine(x[1], pn["optimal_pennation_angle"])
    balance = f[1] - cos_phi * titin_force(x[1], x[2], stiffness)
    rate = xdot[2] - engagement_rate(x[1], x[2], x[0], release_time)
    return ca.vertcat(f[0], balance, rate), force


def hill_titin_function(shape=hill.ForceLengthShape.GAUSSIAN, name="hill_titin_muscle") -> ca.Function:
    """:func:`hill_titin_state_equation` as a ``ca.Function`` ``(x, xdot, u, p, lm) -> (f, force)``."""
    x = ca.SX.sym("x", 3)
    xdot = ca.SX.sym("xdot", 3)
    u = ca.SX.sym("u")
    p = ca.SX.sym("p", hill.N_HILL_PARAMETERS + len(TITIN_PARAMETERS))
    lm = ca.SX.sym("lm")
    f, force = hill_titin_state_equation(x, xdot, u, p, lm, shape)
    return ca.Function(name, [x, xdot, u, p, lm], [f, force], ["x", "xdot", "u", "p", "lm"], ["f", "force"])
