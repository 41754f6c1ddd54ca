"""The three-element Hill muscle model in implicit form ``f(x, xdot, u, p; Lm) = 0``.

States ``x = [a, Lce]``: active state (0..1) and CE (fibre) length normalised by
``Lceopt``.  ``xdot = [da/dt, Vce]`` with ``Vce`` in Lceopt/s (negative =
shortening).  ``u`` is the neural excitation, ``Lm`` the muscle--tendon length (m)
and ``p`` the parameter vector laid out as :data:`HILL_PARAMETERS`.

Residuals::

    f_0 = da/dt - (u - a)(c1 u + c2)                                   [1/s]
    f_1 = F_SEE(Lm - Lce Lceopt cos(phi)) - cos(phi) (a F1(Lce) F2(Vce) + b Vce + F_PEE(Lce))   [Fmax]

Muscle force (along the tendon) is ``Fmax F_SEE``.

Sources: van den Bogert et al. (2011) Procedia IUTAM 2:297-316 (implicit
formulation); gait2d reference manual (van den Bogert 2010); McLean et al. (2003).
"""

from __future__ import annotations

import casadi as ca
from . import activation, elastic, force_length, force_velocity, pennation
from .force_length import ForceLengthShape
from .model import MuscleModel, Parameter, State, parameter_class, register
from .model import state_function as model_function


_LCEOPT = "1 (Lceopt)"

#: The Hill model's parameters, in the order of ``p``.  Defaults are the gait2dc_par.xls
#: common values (A 0.25, gmax 1.5, Vmax 12, umax 0.05, kPEE 1, Tact 10 ms, Tdeact 30 ms;
#: BioMAC-Sim-Toolbox) and the gait2d damping b = 0.001; Fmax, Lceopt, width and SEE slack
#: differ between muscles and have none.
PARAMETERS = (
    Parameter("max_isometric_force", "N", None, True, "max_isometric_force_N", "Fmax", limits=(0, 100000.0)),
    Parameter("optimal_fiber_length", "m", None, True, "optimal_fiber_length_m", "Lceopt", limits=(0, 1.0)),
    Parameter("fiber_width", _LCEOPT, None, True, "width", "W, force-length width relative to Lceopt", limits=(0, 5.0)),
    Parameter("tendon_slack_length", "m", None, True, "tendon_slack_length_m", "SEEslack", limits=(0, 2.0)),
    Parameter("pee_slack_length", _LCEOPT, 1.2, False, None, "PEEslack, in Lceopt", limits=(0.5, 3.0)),
    Parameter("pee_stiffness", "Fmax/Lceopt^2", 1.0, False, "pee_stiffness_Fmax_per_Lceopt2", "kPEE", limits=(0, 1000.0)),
    Parameter("tendon_strain_at_max_force", "1", 0.05, True, None, "umax, SEE strain at Fmax", limits=(0, 0.5)),
    Parameter("max_contraction_velocity", "Lceopt/s", 12.0, True, "max_contraction_velocity_Lceopt_per_s", "Vmax", limits=(0, 100.0)),
    Parameter("force_velocity_curvature", "1", 0.25, False, None, "A, Hill's curvature constant", limits=(0, 10.0)),
    Parameter("eccentric_force_max", "1 (isometric force)", 1.5, False, None,
              "gmax, eccentric asymptote in isometric forces", limits=(1.0, 10.0)),
    Parameter("damping", "Fmax s/Lceopt", 0.001, False, "damping_Fmax_s_per_Lceopt", "b, Fmax per Lceopt/s", limits=(0, 1.0)),
    Parameter("activation_time", "s", 0.01, True, "activation_time_s", "Tact", limits=(0, 1.0)),
    Parameter("deactivation_time", "s", 0.03, True, "deactivation_time_s", "Tdeact", limits=(0, 2.0)),
    Parameter("optimal_pennation_angle", "rad", 0.0, False, "optimal_pennation_angle_rad",
              "phi0, pennation at Lce = 1", limits=(0, 1.2)),
)

#: Parameters of one Hill-type muscle (a frozen dataclass generated from :data:`PARAMETERS`).
HillParameters = parameter_class("HillParameters", PARAMETERS, __name__,
                                 "Parameters of one Hill-type muscle, SI units unless stated (see PARAMETERS).")

#: Names of the entries of a muscle's parameter vector ``p``, in order.
HILL_PARAMETERS: tuple[str, ...] = tuple(p.name for p in PARAMETERS)

#: Unit of each parameter, for headers, reports and generated C documentation.
HILL_PARAMETER_UNITS: dict[str, str] = {p.name: p.unit for p in PARAMETERS}

N_HILL_PARAMETERS = len(HILL_PARAMETERS)

#: The states ``x = [a, Lce]``: bounds for an optimiser are wide where the equations decide
#: (a state at rest sits at 0, and Ipopt would push it off a bound there).
STATES = (
    State("active_state", "1", -0.5, 1.5, rest=0.0, rest_by_equation=True),
    State("fiber_length", _LCEOPT, 0.2, 3.0, rest=None, algebraic=True),
)


def unpack(p) -> dict:
    """Split a CasADi parameter vector into named entries of :data:`HILL_PARAMETERS`."""
    return {name: p[i] for i, name in enumerate(HILL_PARAMETERS)}


def contractile_force(fiber_length, fiber_velocity, active_state, p, shape: ForceLengthShape):
    """Active CE force ``a F1(Lce) F2(Vce)`` in Fmax (``p`` unpacked)."""
    f1 = force_length.force_length(fiber_length, p["fiber_width"], shape)
    f2 = force_velocity.force_velocity_mclean2003(
        fiber_velocity,
        p["max_contraction_velocity"],
        p["force_velocity_curvature"],
        p["eccentric_force_max"],
    )
    return active_state * f1 * f2


def fiber_force(fiber_length, fiber_velocity, active_state, p, shape, parallel_elastic=True,
                linear_stiffness=elastic.SLACK_STIFFNESS):
    """Total force along the fibre: CE + damping + PEE, in Fmax (``p`` unpacked).

    ``linear_stiffness`` is in Fmax per metre, as for the SEE: in the PEE's normalised length
    (Lceopt) it is ``linear_stiffness * Lceopt`` Fmax per Lceopt (gait2dc.c, MuscleDynamics:
    ``k1 = 0.01 * m->Lceopt; // stiffness of the linear term is 0.01 Fmax/meter``).
    """
    total = contractile_force(fiber_length, fiber_velocity, active_state, p, shape)
    total = total + force_velocity.damping_force(fiber_velocity, p["damping"])
    if parallel_elastic:
        total = total + elastic.parallel_elastic_force(
            fiber_length, p["pee_slack_length"], p["pee_stiffness"], linear_stiffness * p["optimal_fiber_length"]
        )
    return total


def tendon_force(muscle_tendon_length, fiber_length, p, linear_stiffness=elastic.SLACK_STIFFNESS):
    """SEE force ``F_SEE`` in Fmax for the given Lm (m) and normalised Lce (``p`` unpacked)."""
    cos_phi = pennation.pennation_cosine(fiber_length, p["optimal_pennation_angle"])
    tendon_length = muscle_tendon_length - fiber_length * p["optimal_fiber_length"] * cos_phi
    return elastic.series_elastic_force(
        tendon_length, p["tendon_slack_length"], p["tendon_strain_at_max_force"], linear_stiffness
    )


def force_balance(muscle_tendon_length, fiber_length, fiber_velocity, active_state, p, shape,
                  parallel_elastic=True, linear_stiffness=elastic.SLACK_STIFFNESS):
    """Force-balance residual ``F_SEE - cos(phi) (a F1 F2 + b Vce + F_PEE)`` in Fmax."""
    cos_phi = pennation.pennation_cosine(fiber_length, p["optimal_pennation_angle"])
    along_fiber = fiber_force(fiber_length, fiber_velocity, active_state, p, shape,
                              parallel_elastic, linear_stiffness)
    return tendon_force(muscle_tendon_length, fiber_length, p, linear_stiffness) - cos_phi * along_fiber


def state_equation(x, xdot, u, p, muscle_tendon_length, shape=ForceLengthShape.GAUSSIAN,
                   parallel_elastic=True, linear_stiffness=elastic.SLACK_STIFFNESS):
    """Implicit state equation residual ``f(x, xdot, u, p; Lm)`` (2 x 1) and muscle force (N)."""
    a, lce = x[0], x[1]
    adot, vce = xdot[0], xdot[1]
    pn = unpack(p)
    f_activation = adot - activation.activation_rate(u, a, pn["activation_time"], pn["deactivation_time"])
    f_force = force_balance(muscle_tendon_length, lce, vce, a, pn, shape, parallel_elastic, linear_stiffness)
    force = pn["max_isometric_force"] * tendon_force(muscle_tendon_length, lce, pn, linear_stiffness)
    return ca.vertcat(f_activation, f_force), force


def state_function(shape=ForceLengthShape.GAUSSIAN, parallel_elastic=True,
                   linear_stiffness=elastic.SLACK_STIFFNESS, name="hill_muscle") -> ca.Function:
    """The implicit state equation of one muscle as a named ``ca.Function``.

    Inputs ``x`` (2: a, Lce/Lceopt), ``xdot`` (2: da/dt 1/s, Vce Lceopt/s), ``u``
    (1: excitation), ``p`` (:data:`HILL_PARAMETERS`), ``lm`` (muscle--tendon
    length, m).  Outputs ``f`` (2: residuals, 1/s and Fmax) and ``force`` (N).
    """
    return model_function(name, 2, N_HILL_PARAMETERS, lambda x, xdot, u, p, lm: state_equation(
        x, xdot, u, p, lm, shape, parallel_elastic, linear_stiffness))


def isometric_function(shape=ForceLengthShape.GAUSSIAN, parallel_elastic=True,
                       linear_stiffness=elastic.SLACK_STIFFNESS, name="hill_isometric") -> ca.Function:
    """Isometric force balance (``Vce = 0``) and its derivative with respect to Lce.

    Inputs ``lce`` (normalised), ``a``, ``lm`` (m), ``p``; outputs ``residual``
    (Fmax), ``dresidual_dlce`` (Fmax per Lceopt) and ``force`` (N).  This is what
    the equilibrium solver and the identification NLP's constraints use.
    """
    lce = ca.SX.sym("lce")
    a = ca.SX.sym("a")
    lm = ca.SX.sym("lm")
    p = ca.SX.sym("p", N_HILL_PARAMETERS)
    pn = unpack(p)
    residual = force_balance(lm, lce, 0, a, pn, shape, parallel_elastic, linear_stiffness)
    force = pn["max_isometric_force"] * tendon_force(lm, lce, pn, linear_stiffness)
    return ca.Function(name, [lce, a, lm, p], [residual, ca.jacobian(residual, lce), force],
                       ["lce", "a", "lm", "p"], ["residual", "dresidual_dlce", "force"])


#: The three-element Hill model (Gaussian force-length, PEE on) as a registered record.
MODEL = register(MuscleModel(
    "hill", "hill", None, "three-element Hill model (gait2d; McLean et al. 2003 force-velocity)",
    PARAMETERS, STATES, lambda x, xdot, u, p, lm: state_equation(x, xdot, u, p, lm)))
