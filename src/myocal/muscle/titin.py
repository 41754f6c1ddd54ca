"""A history-dependent parallel element that engages on activation (titin-like), for the Hill model.

After an active stretch, muscle force stays above the isometric force at the same length
(residual force enhancement) and the passive force after deactivation stays raised
(Herzog & Leonard 2002, J Exp Biol 205:1275-1283).  Titin models explain both by a spring
that binds (to actin, or stiffens with calcium) when the muscle is activated, so that a
stretch of the active muscle loads it (e.g. Rode, Siebert & Blickhan 2009, J Theor Biol
259:350-360; Herzog 2014, Am J Physiol Cell Physiol 306:C1-C7).

Here the element is reduced to one extra state, its stretch ``S`` (in Lceopt): the fibre's
lengthening while active, taken back by active shortening and lost slowly once inactive,

    dS/dt = a Vce+ - a Vce- S / (S + S_ref) - (1 - a) S / T_release
    F_titin = k_titin S                                                  [Fmax]

with ``Vce+ = (Vce + sqrt(Vce^2 + eps^2)) / 2`` and ``Vce- = Vce+ - Vce`` the lengthening and
shortening parts of the fibre velocity (smoothed over :data:`VELOCITY_WIDTH`), and
:data:`STRETCH_REFERENCE` keeping ``S`` from going negative.  In an isometric contraction
the fibre shortens while active (against the tendon) and lengthens back while it
deactivates, so the element takes only a trace; an active stretch loads it, it keeps its load
while the muscle stays active (force enhancement) and loses it with ``T_release`` after
deactivation (the raised passive force).  The force is linear in ``S``: in the recordings the
enhancement grows less than proportionally with the stretch (about 1.9, 3.2, 4.1 N after 3, 6,
9 mm at 3 mm/s).  Two parameters are added, ``titin_stiffness`` (Fmax per Lceopt) and
``titin_release_time`` (s).  A passive stretch does not load it.
"""

from __future__ import annotations

import casadi as ca

from . import hill, pennation
from .model import MuscleModel, Parameter, State, register, state_function

#: parameters appended to the Hill model's by this element (no physical default: fitted)
PARAMETERS = (
    Parameter("titin_stiffness", "Fmax/Lceopt", None, False, None, "k_titin", limits=(0.0, 1e3)),
    Parameter("titin_release_time", "s", None, True, None, "T_release", limits=(0.0, 1e4)),
)
TITIN_PARAMETERS = tuple(p.name for p in PARAMETERS)
#: smoothing of the split of the fibre velocity into lengthening and shortening, Lceopt/s
VELOCITY_WIDTH = 1e-4
#: stretch below which active shortening stops unloading the element, Lceopt
STRETCH_REFERENCE = 1e-3


def stretch_rate(stretch, fiber_velocity, active_state, release_time):
    """``dS/dt`` (Lceopt/s) of the element's stretch ``S`` (see the module docstring)."""
    lengthening = 0.5 * (fiber_velocity + ca.sqrt(fiber_velocity**2 + VELOCITY_WIDTH**2))
    shortening = lengthening - fiber_velocity
    return (active_state * lengthening
            - active_state * shortening * stretch / (ca.fabs(stretch) + STRETCH_REFERENCE)
            - (1 - active_state) * stretch / release_time)


def titin_force(stretch, stiffness):
    """``F_titin = k S`` in Fmax."""
    return stiffness * stretch


def hill_titin_state_equation(x, xdot, u, p, muscle_tendon_length, shape):
    """Hill state equation with the titin-like element in parallel with the CE.

    ``x = [a, Lce, S]``, ``p`` = :data:`HILL_PARAMETERS` followed by :data:`TITIN_PARAMETERS`.
    Residuals: the Hill model's two (the force balance gains ``- cos(phi) F_titin``) and
    ``dS/dt - stretch_rate``.  Returns the residual (3 x 1) and the force (N).
    """
    n = hill.N_HILL_PARAMETERS
    f, force = hill.state_equation(x[:2], xdot[:2], u, p[:n], muscle_tendon_length, shape)
    pn = hill.unpack(p[:n])
    stiffness, release_time = p[n], p[n + 1]
    cos_phi = pennation.pennation_cosine(x[1], pn["optimal_pennation_angle"])
    balance = f[1] - cos_phi * titin_force(x[2], stiffness)
    rate = xdot[2] - stretch_rate(x[2], xdot[1], x[0], release_time)
    return ca.vertcat(f[0], balance, rate), force


def hill_titin_function(shape=hill.ForceLengthShape.GAUSSIAN, name="hill_titin_muscle") -> ca.Function:
    """:func:`hill_titin_state_equation` as a ``ca.Function`` ``(x, xdot, u, p, lm) -> (f, force)``."""
    return state_function(name, 3, hill.N_HILL_PARAMETERS + len(TITIN_PARAMETERS),
                          lambda x, xdot, u, p, lm: hill_titin_state_equation(x, xdot, u, p, lm, shape))


#: The Hill model with the titin-like element: a declared history effect of the Hill family.
MODEL = register(MuscleModel(
    "hill+titin", "hill", "titin", "a titin-like parallel element that engages on activation",
    hill.PARAMETERS + PARAMETERS,
    hill.STATES + (State("titin_stretch", "1 (Lceopt)", -0.5, 3.0, rest=0.0, rest_by_equation=True),),
    lambda x, xdot, u, p, lm: hill_titin_state_equation(x, xdot, u, p, lm, hill.ForceLengthShape.GAUSSIAN)))
