"""Zahalak's distribution-moment (DM) cross-bridge model as CasADi expressions.

Huxley (1957) describes the fraction ``n(x, t)`` of attached cross-bridges at bond
displacement ``x`` (in units of ``h``, the maximal attachment distance)::

    dn/dt - u dn/dx = r f(x) - (f(x) + g(x)) n        (u > 0: shortening, h per s)

Zahalak (1981) follows only the moments ``Q_lambda = int x^lambda n dx``
(lambda = 0, 1, 2: stiffness, force, elastic energy) and closes them with a
Gaussian ``n = Q0 / (sqrt(2 pi) q) exp(-(x - p)^2 / (2 q^2))``, ``p = Q1/Q0``,
``q^2 = Q2/Q0 - p^2``::

    dQ0/dt = r alpha beta0 - phi0
    dQ1/dt = r alpha beta1 - phi1 - u Q0
    dQ2/dt = r alpha beta2 - phi2 - 2 u Q1

with ``beta_lambda = f1/(lambda + 2)`` and the analytic integrals
``phi_lambda = int x^lambda (f + g) n dx`` of :func:`phi_integrals`.  Rate
functions (Zahalak form): ``f = f1 x`` on [0, 1]; ``g = g2`` for x < 0, ``g1 x``
on [0, 1], ``g1 x + g3 (x - 1)`` beyond.

Sources: Huxley 1957 Prog Biophys Biophys Chem 7:255-318; Zahalak 1981 Math Biosci
55:89-114 (the moment equations and the Gaussian closure); Zahalak & Ma 1990 J Biomech
Eng 112:52-62 (activation and overlap).  The parameter values are those of
implementations (M. Pavol's modified Zahalak & Ma set), not of the primary papers, and
are presented as such.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from . import elastic
from .model import MuscleModel, Parameter, State, parameter_class, register, state_function

#: Guard of the closure where (almost) no bridges are attached.  A vanishing population has
#: no defined mean or spread (``p = Q1/Q0``, ``q^2 = Q2/Q0 - p^2`` become 0/0), and
#: round-off makes the moments mutually inconsistent.  :func:`guarded_phi_integrals` therefore
#: adds a "ghost" population of size ``GHOST`` with the moments of a uniform distribution
#: with the moments of the attachment distribution ``f1 x`` on [0, 1] (:data:`GHOST_MOMENTS`:
#: newly attached bridges have that shape, so the first steps after rest stay near it) before
#: closing, and subtracts the ghost's own rates after: exact zero at rest, smooth everywhere,
#: and a relative change of at most ~1e-3 in phi where bridges are attached (measured at
#: Q = (0.6, 0.35, 0.25), (0.3, 0.05, 0.09), (0.05, 0.04, 0.035): 1e-4, 1.2e-3, 3e-5).  That
#: is the price of a calibration that converges: the closure's curvature near rest grows as
#: 1/GHOST, and with GHOST = 1e-4 Ipopt needed Hessian regularisation ~1e8 and failed
#: (restoration) on generated trials that it fits in 16 iterations with 1e-3.
GHOST = 1e-3
GHOST_MOMENTS = (1.0, 2.0 / 3.0, 0.5)
#: fibre damping, Fmax per lm0/s (the Hill model's b, gait2d)
DAMPING = 0.001
#: smallest q^2 the closure works with (smooth maximum), against inconsistent moments
Q2_FLOOR = 1e-8


def _G(t):
    return 0.5 * (1 + ca.erf(t / np.sqrt(2.0)))


def _e(t):
    return ca.exp(-t * t / 2) / np.sqrt(2 * np.pi)


def gaussian_partial_moments(p, q, tau):
    """``J_lambda(tau) = int_{-inf}^{p + q tau} x^lambda N(x; p, q) dx`` for lambda = 0..3."""
    G, e = _G(tau), _e(tau)
    J0 = G
    J1 = p * G - q * e
    J2 = p**2 * G - 2 * p * q * e + q**2 * (G - tau * e)
    J3 = p**3 * G - 3 * p**2 * q * e + 3 * p * q**2 * (G - tau * e) - q**3 * (2 + tau**2) * e
    return [J0, J1, J2, J3]


def _smooth_max(value, floor):
    """``max(value, floor)`` smoothed over a band of width ~``floor``: ``(v + sqrt(v^2 + 4 floor^2)) / 2``.

    With ``A = (|v| + sqrt(v^2 + 4 floor^2)) / 2 >= floor`` this is ``A`` for ``v >= 0`` and
    ``floor^2 / A`` for ``v < 0``: the same number without cancellation, and both branches
    finite everywhere (CasADi's ``if_else`` evaluates both, and so do their derivatives).
    """
    big = 0.5 * (ca.fabs(value) + ca.sqrt(value * value + 4 * floor * floor))
    return ca.if_else(value >= 0, big, floor * floor / big)


def closure(Q0, Q1, Q2):
    """Gaussian closure: mean ``p = Q1/Q0`` and spread ``q = sqrt(Q2/Q0 - p^2)`` (q^2 floored smoothly)."""
    p = Q1 / Q0
    return p, ca.sqrt(_smooth_max(Q2 / Q0 - p**2, Q2_FLOOR))


def phi_integrals(Q0, Q1, Q2, f1, g1, g2, g3):
    """``phi_lambda = int x^lambda (f + g) n dx`` for lambda = 0, 1, 2 under the Gaussian closure.

    ::

        phi_l = Q0 [ g2 J_l(a) + (f1 + g1)(J_{l+1}(b) - J_{l+1}(a)) + g1 (m_{l+1} - J_{l+1}(b))
                     + g3 (m_{l+1} - J_{l+1}(b) - m_l + J_l(b)) ],   a = -p/q,   b = (1 - p)/q

    (Zahalak 1981).  Needs ``Q0 > 0``; the model uses :func:`guarded_phi_integrals`.
    """
    p, q = closure(Q0, Q1, Q2)
    a = -p / q
    b = (1 - p) / q
    Ja = gaussian_partial_moments(p, q, a)
    Jb = gaussian_partial_moments(p, q, b)
    m = [1, p, p**2 + q**2, p**3 + 3 * p * q**2]
    out = []
    for lam in range(3):
        out.append(Q0 * (g2 * Ja[lam] + (f1 + g1) * (Jb[lam + 1] - Ja[lam + 1]) + g1 * (m[lam + 1] - Jb[lam + 1])
                         + g3 * (m[lam + 1] - Jb[lam + 1] - m[lam] + Jb[lam])))
    return out


#: least variance ``q^2`` (h^2) of the attached bridges' displacement that a calibration's iterates may take
#: (:func:`closure_variance`).  Newly attached bridges have 1/18 = 0.056 (``f1 x`` on [0, 1]); the simulated
#: trials of the cat soleus calibration stay at 0.054-0.20 from every start; the closure's curvature grows
#: as 1/q^3 towards 0, where an unconstrained Ipopt iterate drove it (and then the Hessian regularisation
#: to 1e3 and the barrier parameter back up from 1e-11).  A floor of 1e-4 (q = 0.01 h) binds no trajectory
#: of the equations seen, and keeps the optimiser where the Gaussian closure means something.
VARIANCE_FLOOR = 1e-4


def closure_variance(x):
    """``q^2 - VARIANCE_FLOOR`` of the guarded closure (the ghost population added, as the equations see it)
    at the states ``x = [c, Q0, Q1, Q2, lm]``: >= 0 on every trajectory of the equations."""
    Q0, Q1, Q2 = (x[i] + GHOST * m for i, m in zip((1, 2, 3), GHOST_MOMENTS))
    return Q2 / Q0 - (Q1 / Q0) ** 2 - VARIANCE_FLOOR


def guarded_phi_integrals(Q0, Q1, Q2, f1, g1, g2, g3):
    """:func:`phi_integrals` with the ghost-population guard (see :data:`GHOST`): finite and exactly
    zero at ``Q = 0``, smooth for all moments an integrator or optimiser may try."""
    ghost = [GHOST * m for m in GHOST_MOMENTS]
    floor = 1e-3 * GHOST  # keeps Q0 + ghost positive even for (slightly) negative Q0
    with_ghost = phi_integrals(_smooth_max(Q0 + ghost[0], floor), Q1 + ghost[1], Q2 + ghost[2], f1, g1, g2, g3)
    ghost_alone = phi_integrals(_smooth_max(ghost[0], floor), ghost[1], ghost[2], f1, g1, g2, g3)
    return [w - g for w, g in zip(with_ghost, ghost_alone)]


def huxley_isometric_force(f1, g1):
    """Exact Huxley isometric steady state ``Q1 = f1 / (2 (f1 + g1))`` (r = alpha = 1)."""
    return f1 / (2 * (f1 + g1))


def overlap_factor(muscle_length, optimal_length):
    """Force--length (overlap) factor ``alpha = exp(-(2.727 ln(lm/lm0))^2)`` (Zahalak & Ma form)."""
    # guarded: an optimiser may try non-physical (non-positive) lengths
    return ca.exp(-((2.727 * ca.log(ca.fmax(muscle_length / optimal_length, 1e-3))) ** 2))


def activation_factor(c, mu):
    """``r = c^2 / (c^2 + mu c + mu^2)``: fraction of sites available from the calcium state ``c``."""
    return c**2 / (c**2 + mu * c + mu**2)


def calcium_rate(stimulation, c, activation_time, deactivation_time):
    """``dc/dt = (n - c)/tau_a`` when rising, ``(n - c)/tau_d`` when falling."""
    return ca.if_else(stimulation > c, (stimulation - c) / activation_time, (stimulation - c) / deactivation_time)


#: Parameters of a DM muscle in series with an elastic tendon (SI), in the order of ``p``.
#: Defaults: cat soleus lm0 (Scott & Loeb 1995), the rate constants of the modified Zahalak &
#: Ma set, a stiff tendon (strain 3.3 % at Fmax).
PARAMETERS = (
    Parameter("max_isometric_force", "N", 25.0, True, None, "Fmax (force at Q1 = Q1,iso)", limits=(0, 100000.0)),
    Parameter("optimal_fiber_length", "m", 0.038, True, None, "lm0", limits=(0, 1.0)),
    Parameter("sarcomere_length", "m", 2.4e-6, True, None, "s0 at lm0", limits=(0, 1e-05)),
    Parameter("attachment_range", "m", 27e-9, True, None, "h", limits=(0, 1e-06)),
    Parameter("f1", "1/s", 30.0, True, None, "attachment rate", limits=(0, 100000.0)),
    Parameter("g1", "1/s", 8.0, True, None, "detachment rate", limits=(0, 100000.0)),
    Parameter("g2", "1/s", 170.0, True, None, "detachment for x < 0", limits=(0, 100000.0)),
    Parameter("g3", "1/s", 30.0, True, None, "extra detachment for x > 1", limits=(0, 100000.0)),
    Parameter("activation_time", "s", 0.005, True, None, "tau_a", limits=(0, 1.0)),
    Parameter("deactivation_time", "s", 0.010, True, None, "tau_d", limits=(0, 2.0)),
    Parameter("mu", "1", 0.01, True, None, "calcium sensitivity of r(c)", limits=(0, 1.0)),
    Parameter("tendon_slack_length", "m", 0.10, True, None, "lt0", limits=(0, 2.0)),
    Parameter("tendon_strain_at_max_force", "1", 0.033, True, None, "kappa: tendon strain at Fmax", limits=(0, 0.5)),
    Parameter("pee_slack_length", "1 (lm0)", 1.0, False, None, "PEE slack, in lm0", limits=(0.5, 3.0)),
    Parameter("pee_stiffness", "Fmax/lm0^2", 1.0, False, None, "kPEE", limits=(0, 1000.0)),
)

DMParameters = parameter_class("DMParameters", PARAMETERS, __name__,
                               "Parameters of a DM muscle in series with an elastic tendon (SI; see PARAMETERS).")
DM_PARAMETERS = tuple(p.name for p in PARAMETERS)

#: States ``x = [c, Q0, Q1, Q2, lm]``.  The moments Q0 and Q2 of a population are not
#: negative (bounded just below 0, the ghost guard keeps the closure defined there).
STATES = (
    State("calcium", "1", -0.5, 1.5, rest=0.0, rest_by_equation=True),
    State("Q0", "1", -0.1 * GHOST, 3.0, rest=0.0),
    State("Q1", "1 (h)", -2.0, 3.0, rest=0.0),
    State("Q2", "1 (h^2)", -0.1 * GHOST, 5.0, rest=0.0),
    State("fiber_length", "m", 0.002, 0.3, rest=None, algebraic=True),
)


def dm_state_equation(x, xdot, stimulation, p, muscle_tendon_length):
    """Implicit state equation ``f(x, xdot, u, p; L_mt) = 0`` of a DM muscle in series with a tendon.

    ``x = [c, Q0, Q1, Q2, lm]`` (calcium state, moments, muscle length in m) and ``xdot`` its
    time derivative.  Residuals (the moment equations use the sliding velocity
    ``u = -K dlm/dt``, ``K = s0 / (2 lm0 h)``, half-sarcomere sliding)::

        f_0 = dc/dt - calcium_rate                       [1/s]
        f_1 = dQ0/dt - (r alpha beta0 - phi0)
        f_2 = dQ1/dt - (r alpha beta1 - phi1 - u Q0)
        f_3 = dQ2/dt - (r alpha beta2 - phi2 - 2 u Q1)
        f_4 = (F_t(L_mt - lm) - F_m - F_PEE - b Fmax (dlm/dt)/lm0) / Fmax      (force balance)

    with ``F_m = Fmax Q1 / Q1,iso`` (``Q1,iso`` = Huxley's ``f1 / (2 (f1 + g1))``; the
    Gaussian closure's own isometric Q1 lies ~5 % above it, so the isometric force at
    optimal length is ~1.05 Fmax), the tendon ``F_t = Fmax (0.01 x + x^2 / (kappa lt0)^2)``
    for ``x = lt - lt0 > 0`` (:func:`myocal.muscle.elastic.series_elastic_force`) and the PEE ``Fmax kPEE (lm/lm0 - PEEslack)^2``.  The force
    balance is algebraic (a DAE of index 1), like the Hill model's.  Returns the residual
    (5 x 1) and the muscle--tendon force (N).
    """
    c, Q0, Q1, Q2, fiber_length = (x[i] for i in range(5))
    P = {n: p[i] for i, n in enumerate(DM_PARAMETERS)}
    fmax, lm0 = P["max_isometric_force"], P["optimal_fiber_length"]
    q1_iso = huxley_isometric_force(P["f1"], P["g1"])
    r = activation_factor(ca.fmax(c, 0), P["mu"])
    alpha = overlap_factor(fiber_length, lm0)
    beta = [P["f1"] / (lam + 2) for lam in range(3)]
    phi = guarded_phi_integrals(Q0, Q1, Q2, P["f1"], P["g1"], P["g2"], P["g3"])
    K = P["sarcomere_length"] / (2 * lm0 * P["attachment_range"])
    u = -K * xdot[4]
    # the Hill model's SEE (gait2dc's quadratic spring with its small linear term)
    Ft = fmax * elastic.series_elastic_force(muscle_tendon_length - fiber_length, P["tendon_slack_length"],
                                             P["tendon_strain_at_max_force"])
    Fpee = fmax * P["pee_stiffness"] * ca.fmax(fiber_length / lm0 - P["pee_slack_length"], 0) ** 2
    Fm = fmax * Q1 / q1_iso
    # the same small fibre damping as the Hill model's (b = 0.001 Fmax per lm0/s, gait2d):
    # without it a resting muscle's length is pinned only by the slack tendon's 0.01 Fmax/m
    Fdamp = fmax * DAMPING * xdot[4] / lm0
    residual = ca.vertcat(xdot[0] - calcium_rate(stimulation, c, P["activation_time"], P["deactivation_time"]),
                          xdot[1] - (r * alpha * beta[0] - phi[0]),
                          xdot[2] - (r * alpha * beta[1] - phi[1] - u * Q0),
                          xdot[3] - (r * alpha * beta[2] - phi[2] - 2 * u * Q1),
                          (Ft - Fm - Fpee - Fdamp) / fmax)
    return residual, Ft


def dm_function(name="dm_muscle") -> ca.Function:
    """The implicit DM state equation as a named ``ca.Function`` with the Hill model's signature.

    Inputs ``x`` (5: c, Q0, Q1, Q2, lm in m), ``xdot`` (5), ``u`` (stimulation 0..1), ``p``
    (:data:`DM_PARAMETERS`), ``lm`` (muscle--tendon length, m); outputs ``f`` (5) and ``force`` (N).
    """
    return state_function(name, 5, len(DM_PARAMETERS), dm_state_equation)


#: Zahalak's distribution-moment model in series with an elastic tendon, as a registered record.
MODEL = register(MuscleModel(
    "dm", "dm", None, "Zahalak's distribution-moment cross-bridge model with an elastic tendon",
    PARAMETERS, STATES, dm_state_equation, closure_variance))
