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

Sources: Huxley 1957; Zahalak 1981 Math Biosci 55:89-114; Zahalak & Ma 1990 J Biomech
Eng 112:52-62; ``shared/reference/crossbridge.md`` (equations, test values).  The
parameter values are those of implementations (M. Pavol's modified Zahalak & Ma set),
not of the primary papers, and are presented as such.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

import casadi as ca
import numpy as np

#: Smallest Q0 and q^2 the closure works with: guards against 0/0 without changing
#: the physics where bridges are attached (Q0 >> 1e-9, q^2 >> 1e-8 in use).
Q0_FLOOR = 1e-9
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


def closure(Q0, Q1, Q2):
    """Gaussian closure ``(Q0, p, q)`` with the numerical guards."""
    Q0g = ca.fmax(Q0, Q0_FLOOR)
    p = Q1 / Q0g
    q = ca.sqrt(ca.fmax(Q2 / Q0g - p**2, Q2_FLOOR))
    return Q0g, p, q


def phi_integrals(Q0, Q1, Q2, f1, g1, g2, g3):
    """``phi_lambda = int x^lambda (f + g) n dx`` for lambda = 0, 1, 2 under the Gaussian closure.

    ``phi_l = Q0 [ g2 J_l(a) + (f1 + g1)(J_{l+1}(b) - J_{l+1}(a)) + g1 (m_{l+1} - J_{l+1}(b))
                   + g3 (m_{l+1} - J_{l+1}(b) - m_l + J_l(b)) ]``, ``a = -p/q``, ``b = (1 - p)/q``.
    """
    Q0g, p, q = closure(Q0, Q1, Q2)
    a = -p / q
    b = (1 - p) / q
    Ja = gaussian_partial_moments(p, q, a)
    Jb = gaussian_partial_moments(p, q, b)
    m = [1, p, p**2 + q**2, p**3 + 3 * p * q**2]
    out = []
    for lam in range(3):
        out.append(Q0g * (g2 * Ja[lam] + (f1 + g1) * (Jb[lam + 1] - Ja[lam + 1]) + g1 * (m[lam + 1] - Jb[lam + 1])
                          + g3 * (m[lam + 1] - Jb[lam + 1] - m[lam] + Jb[lam])))
    return out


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


@dataclass(frozen=True)
class DMParameters:
    """Parameters of a DM muscle in series with an elastic tendon (SI)."""

    max_isometric_force: float = 25.0  #: Fmax, N (force at Q1 = Q1,iso)
    optimal_fiber_length: float = 0.038  #: lm0, m (cat soleus, Scott & Loeb 1995)
    sarcomere_length: float = 2.4e-6  #: s0 at lm0, m
    attachment_range: float = 27e-9  #: h, m
    f1: float = 30.0  #: attachment rate, 1/s
    g1: float = 8.0  #: detachment rate, 1/s
    g2: float = 170.0  #: detachment for x < 0, 1/s
    g3: float = 30.0  #: extra detachment for x > 1, 1/s
    activation_time: float = 0.005  #: tau_a, s
    deactivation_time: float = 0.010  #: tau_d, s
    mu: float = 0.01  #: calcium sensitivity of r(c)
    tendon_slack_length: float = 0.10  #: lt0, m
    tendon_strain_at_max_force: float = 0.033  #: kappa: tendon strain at Fmax
    pee_slack_length: float = 1.0  #: in lm0
    pee_stiffness: float = 1.0  #: Fmax per lm0^2

    def to_vector(self):
        return np.array([getattr(self, n) for n in DM_PARAMETERS], dtype=float)

    @classmethod
    def from_vector(cls, v):
        return cls(**dict(zip(DM_PARAMETERS, map(float, np.asarray(v).ravel()))))

    def as_dict(self):
        return asdict(self)


DM_PARAMETERS = tuple(f.name for f in fields(DMParameters))


def dm_rates(x, stimulation, muscle_tendon_length, muscle_tendon_velocity, p, stabilisation=200.0):
    """State derivative of a DM muscle in series with a tendon, and the force (N).

    ``x = [c, Q0, Q1, Q2, lm]``.  The muscle length ``lm`` follows from the force balance
    ``F_t(L_mt - lm) = F_m + F_PEE``; differentiating it gives the muscle velocity, with
    a stabilisation term that pulls the balance back to zero (Baumgarte), so the model
    is an ODE in the moments and ``lm``.
    """
    c, Q0, Q1, Q2, lm = (x[i] for i in range(5))
    P = {n: p[i] for i, n in enumerate(DM_PARAMETERS)}
    fmax, lm0 = P["max_isometric_force"], P["optimal_fiber_length"]
    q1_iso = huxley_isometric_force(P["f1"], P["g1"])
    r = activation_factor(ca.fmax(c, 0), P["mu"])
    alpha = overlap_factor(lm, lm0)
    beta = [P["f1"] / (lam + 2) for lam in range(3)]
    phi = phi_integrals(Q0, Q1, Q2, P["f1"], P["g1"], P["g2"], P["g3"])
    K = P["sarcomere_length"] / (2 * lm0 * P["attachment_range"])  # u = -K dlm/dt
    lt = muscle_tendon_length - lm
    slack = P["tendon_slack_length"]
    k_t = 1 / (P["tendon_strain_at_max_force"] * slack) ** 2
    xt = lt - slack
    Ft = fmax * (0.01 * xt + k_t * ca.fmax(xt, 0) ** 2)
    dFt = fmax * (0.01 + 2 * k_t * ca.fmax(xt, 0))
    y = lm / lm0 - P["pee_slack_length"]
    Fpee = fmax * P["pee_stiffness"] * ca.fmax(y, 0) ** 2
    dFpee = fmax * P["pee_stiffness"] * 2 * ca.fmax(y, 0) / lm0
    Fm = fmax * Q1 / q1_iso
    production1 = r * alpha * beta[1] - phi[1]
    numerator = dFt * muscle_tendon_velocity - fmax / q1_iso * production1 + stabilisation * (Ft - Fm - Fpee)
    v = numerator / (dFt + fmax / q1_iso * K * ca.fmax(Q0, 0) + dFpee)
    u = -K * v
    rates = ca.vertcat(calcium_rate(stimulation, c, P["activation_time"], P["deactivation_time"]),
                       r * alpha * beta[0] - phi[0],
                       production1 - u * Q0,
                       r * alpha * beta[2] - phi[2] - 2 * u * Q1,
                       v)
    return rates, Ft


def dm_function(name="dm_muscle") -> ca.Function:
    """``(x, stim, lmt, vmt, p) -> (xdot, force)`` as a named ``ca.Function``."""
    x = ca.SX.sym("x", 5)
    stim = ca.SX.sym("stim")
    lmt = ca.SX.sym("lmt")
    vmt = ca.SX.sym("vmt")
    p = ca.SX.sym("p", len(DM_PARAMETERS))
    rates, force = dm_rates(x, stim, lmt, vmt, p)
    return ca.Function(name, [x, stim, lmt, vmt, p], [rates, force], ["x", "stim", "lmt", "vmt", "p"],
                       ["xdot", "force"])
