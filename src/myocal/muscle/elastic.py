"""Parallel (PEE) and series (SEE) elastic elements of the Hill model.

Both are quadratic springs beyond their slack length with a small linear term
everywhere; the linear term keeps the implicit state equation solvable when an
element is slack.  Forces are in units of ``Fmax``.

Source: gait2d reference manual (van den Bogert 2010) and gait2d.c / gait2dc.c;
the linear stiffness 0.01 Fmax per metre is the code's value for both elements (the
manual's text says 10 Fmax/m; the code is authoritative: it is what the published gait2d
results were computed with).  For the PEE, whose elongation is in Lceopt, that is
``0.01 Lceopt`` Fmax per Lceopt (gait2dc.c, MuscleDynamics: ``k1 = 0.01 * m->Lceopt``); the
Hill model passes it so (:func:`myocal.muscle.hill.fiber_force`).
DAS3 variant of the PEE stiffness: das3mex.c (Chadwick et al.).
"""

from __future__ import annotations

import casadi as ca

#: Linear stiffness of both elastic elements, Fmax per metre (times Lceopt for the PEE's
#: normalised elongation).
SLACK_STIFFNESS = 0.01


def quadratic_spring(elongation, quadratic_stiffness, linear_stiffness=SLACK_STIFFNESS):
    """``F = k1 x + k x^2`` for ``x > 0`` and ``k1 x`` otherwise."""
    return linear_stiffness * elongation + quadratic_stiffness * ca.fmax(elongation, 0) ** 2


def parallel_elastic_force(
    fiber_length, pee_slack_length, pee_stiffness=1.0, linear_stiffness=SLACK_STIFFNESS
):
    """PEE force ``F_PEE(Lce)`` in units of Fmax.

    ``x = Lce - PEEslack`` (both normalised by Lceopt);
    ``F_PEE = k1 x + kPEE x^2`` for ``x > 0``, ``k1 x`` otherwise.

    Parameters
    ----------
    fiber_length : normalised CE length.
    pee_slack_length : PEE slack length normalised by Lceopt (1.2--1.4 in gait2dc).
    pee_stiffness : kPEE, Fmax per Lceopt^2 (1 in gait2dc).
    linear_stiffness : k1, Fmax per Lceopt (0.01 Fmax/m times Lceopt in m for gait2dc's PEE).
    """
    return quadratic_spring(fiber_length - pee_slack_length, pee_stiffness, linear_stiffness)


def pee_stiffness_das3(relative_force, fiber_width):
    """DAS3 PEE stiffness ``kPEE = krel / W^2``.

    ``krel`` is the PEE force (in Fmax) at an elongation of ``W`` optimal lengths.
    """
    return relative_force / fiber_width**2


def series_stiffness(tendon_slack_length, tendon_strain_at_max_force):
    """SEE quadratic stiffness ``kSEE = 1 / (umax SEEslack)^2`` in Fmax/m^2.

    Chosen so that the SEE carries Fmax at strain ``umax`` (0.04 in the gait2d
    manual, 0.05 in gait2dc_par.xls), neglecting the small linear term.
    """
    return 1.0 / (tendon_strain_at_max_force * tendon_slack_length) ** 2


def series_elastic_force(
    tendon_length, tendon_slack_length, tendon_strain_at_max_force=0.05, linear_stiffness=SLACK_STIFFNESS
):
    """SEE force ``F_SEE`` in units of Fmax.

    ``x = L_SEE - SEEslack`` (m); ``F_SEE = k1 x + kSEE x^2`` for ``x > 0``,
    ``k1 x`` otherwise, with ``kSEE`` from :func:`series_stiffness`.
    """
    k = series_stiffness(tendon_slack_length, tendon_strain_at_max_force)
    return quadratic_spring(tendon_length - tendon_slack_length, k, linear_stiffness)
