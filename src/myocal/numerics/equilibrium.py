"""Robust numerical solution of the isometric Hill-model equilibrium: the one specification.

For given active state ``a`` and muscle--tendon length ``Lm`` the isometric
equilibrium is the CE length at which the force balance ``g(Lce) = F_SEE -
cos(phi)(a F1 + F_PEE) = 0`` holds (``Vce = 0``).  ``g`` is continuous, tends to
``+inf`` for short and ``-inf`` for long fibres (the small linear stiffness of
the slack elements sees to that, also with a slack tendon and ``a = 0``), so a
sign-changing bracket always exists for a parallel-fibred muscle.  The solver
finds that bracket and then runs a vectorised, bracket-safeguarded Newton
iteration (Newton steps that leave the bracket are replaced by bisection), so it
converges from any start for every point of a batch.

The specification, shared with the generated C driver (``myocal/export/c/myocal_equilibrium.c``,
whose constants come from this module through the generated header):

1. start where the tendon would carry the activation's force: belly length
   ``(Lm - SEEslack (1 + umax sqrt(a))) / Lceopt``, turned into a fibre length
   ``sqrt(belly+^2 + sin^2 phi0)`` for a pennated muscle;
2. bracket ``[start - w, start + w]`` with ``w =`` :data:`BRACKET_HALF_WIDTH`, the lower end
   never below :data:`LOWEST_FIBER_FACTOR` ``sin(phi0)`` (a fibre cannot be shorter than the
   muscle's thickness: there ``cos(phi) = 0``); ``w`` doubles (at most :data:`BRACKET_DOUBLINGS`
   times) at an end where the residual has the wrong sign.  Where the lower end is at
   ``sin(phi0)`` with ``g <= 0`` (a pennated muscle shorter than its SEE slack length) and the
   upper end has ``g > 0``, the upper end becomes the lower one: the root sought is the
   force-producing one with ``dg/dLce < 0`` (the other crossing, near ``sin(phi0)``, is a fibre
   standing almost across the line of action); where both ends are negative, the first
   crossing from ``g > 0`` to ``g < 0`` on :data:`SCAN_INTERVALS` equal intervals between them
   is the bracket;
3. Newton--Raphson safeguarded by bisection (Numerical Recipes' rtsafe): bisect when Newton
   leaves the bracket or would not halve the step before last; stop at ``|g| <=``
   :data:`TOLERANCE` (Fmax) or when the bracket has collapsed to round-off, at most
   :data:`MAX_ITERATIONS` iterations; converged if ``|g| <=`` :data:`ACCEPTED_RESIDUAL`.

Several equilibria: with the parabolic force-length curve (no active force beyond 1 +- W) the
force balance can have three roots (on the active curve, where the fibre leaves it, on the slack
part).  From the start above, the bracket and rtsafe give the shortest root at which ``g`` falls
through zero (``dg/dLce < 0``), the force-producing one (``tests/test_hill.py`` checks every such
case of the shipped leg).

This module is numerics: it evaluates the ``hill_isometric`` Function of
:mod:`myocal.muscle.hill` and never defines physics of its own.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from ..muscle.hill import HILL_PARAMETERS

#: half width of the first bracket around the start, Lceopt
BRACKET_HALF_WIDTH = 0.25
#: how often the bracket's half width may double before a point counts as unbracketed
BRACKET_DOUBLINGS = 60
#: shortest fibre tried, as a multiple of sin(phi0) (cos(phi) vanishes at sin(phi0))
LOWEST_FIBER_FACTOR = 1.0 + 1e-12
#: residual at which the iteration stops, Fmax
TOLERANCE = 1e-12
#: largest residual of a solution reported as converged, Fmax
ACCEPTED_RESIDUAL = 1e-10
#: iteration limit of the safeguarded Newton phase
MAX_ITERATIONS = 200
#: intervals of the scan for the force-producing root where the bracket's lower end is stuck at
#: sin(phi0) with g <= 0 and its upper end has g < 0 too
SCAN_INTERVALS = 32

_I_LCEOPT = HILL_PARAMETERS.index("optimal_fiber_length")
_I_SLACK = HILL_PARAMETERS.index("tendon_slack_length")
_I_PHI0 = HILL_PARAMETERS.index("optimal_pennation_angle")
_I_UMAX = HILL_PARAMETERS.index("tendon_strain_at_max_force")


@dataclass
class EquilibriumResult:
    """Isometric equilibria of a batch of muscle states."""

    fiber_length: np.ndarray  #: normalised CE length at equilibrium (nan where none exists)
    force: np.ndarray  #: muscle force, N
    residual: np.ndarray  #: force-balance residual at the solution, Fmax
    converged: np.ndarray  #: bool per point
    iterations: int  #: Newton/bisection iterations used for the whole batch

    @property
    def n_failed(self) -> int:
        return int(np.count_nonzero(~self.converged))


class _BatchEvaluator:
    """Evaluate the mapped residual Function through CasADi's zero-copy buffer.

    Converting numpy arrays to ``DM`` costs more than evaluating the residual
    itself, so inputs and outputs are bound once as memoryviews and only the
    fibre lengths are overwritten between calls.
    """

    def __init__(self, fn: ca.Function, a, lm, P):
        n = lm.size
        self._fn = fn
        self._mapped = fn.map(n)
        self._lce = np.zeros(n)
        self._a = np.ascontiguousarray(a, dtype=float)
        self._lm = np.ascontiguousarray(lm, dtype=float)
        self._P = np.ascontiguousarray(P.T, dtype=float).ravel()  # column-major (n_p, N)
        self._out = [np.zeros(n) for _ in range(3)]
        self._buffer, self._eval = self._mapped.buffer()
        for i, arg in enumerate((self._lce, self._a, self._lm, self._P)):
            self._buffer.set_arg(i, memoryview(arg))
        for i, res in enumerate(self._out):
            self._buffer.set_res(i, memoryview(res))

    def __call__(self, lce):
        np.copyto(self._lce, lce)
        self._eval()
        return tuple(out.copy() for out in self._out)

    def subset(self, index, lce):
        """Evaluate only the points ``index`` (cheaper once most points have converged)."""
        P = self._P.reshape(-1, len(HILL_PARAMETERS)).T[:, index]
        out = self._fn(lce[None, :], self._a[index][None, :], self._lm[index][None, :], P)
        return tuple(np.asarray(o).ravel() for o in out)


def start_and_lowest(a, lm, P) -> tuple[np.ndarray, np.ndarray]:
    """Step 1 of the specification: the start and the shortest fibre tried (``-inf`` if unpennated).

    Start where the tendon would carry about the activation's force (F_SEE = a at strain
    umax sqrt(a)): close to the root for a taut tendon, and the slack point for a = 0.  The
    bracket makes the start's quality a matter of speed only.
    """
    lceopt, slack, phi0, umax = P[_I_LCEOPT], P[_I_SLACK], P[_I_PHI0], P[_I_UMAX]
    sin_phi0 = np.sin(phi0)
    belly = (lm - slack * (1 + umax * np.sqrt(np.clip(a, 0, 1)))) / lceopt
    start = np.where(sin_phi0 > 0, np.sqrt(np.maximum(belly, 0.0) ** 2 + sin_phi0**2), belly)
    lowest = np.where(sin_phi0 > 0, sin_phi0 * LOWEST_FIBER_FACTOR, -np.inf)
    return start, lowest


def _bracket(evaluate, start, lowest):
    """Step 2: ``lo, hi`` with ``g(lo) > 0 > g(hi)``, and which points have one."""
    lo = np.maximum(start - BRACKET_HALF_WIDTH, lowest)
    hi = start + BRACKET_HALF_WIDTH
    g_lo, _, _ = evaluate(lo)
    g_hi, _, _ = evaluate(hi)
    step = np.full(start.shape, BRACKET_HALF_WIDTH)
    for _ in range(BRACKET_DOUBLINGS):
        # a pennated fibre at its shortest with g <= 0 (a muscle-tendon length below the SEE slack
        # length): the force-producing root lies beyond a point where g > 0, so that point is ``lo``
        stuck = (g_lo <= 0) & (lo <= lowest) & (g_hi > 0)
        lo, g_lo = np.where(stuck, hi, lo), np.where(stuck, g_hi, g_lo)
        need_lo = (g_lo <= 0) & (lo > lowest)
        need_hi = g_hi >= 0
        if not (need_lo.any() or need_hi.any()):
            break
        step = step * 2
        lo = np.where(need_lo, np.maximum(start - step, lowest), lo)
        hi = np.where(need_hi, start + step, hi)
        g_lo, _, _ = evaluate(lo)
        g_hi, _, _ = evaluate(hi)
    bracketed = (g_lo > 0) & (g_hi < 0) & np.isfinite(g_lo) & np.isfinite(g_hi)
    for i in np.flatnonzero(~bracketed & (lo <= lowest) & (g_lo <= 0) & (g_hi < 0)):
        found = _scan(evaluate, i, lowest[i], hi[i])
        if found is not None:
            lo[i], hi[i] = found
            bracketed[i] = True
    return np.where(bracketed, lo, np.nan), np.where(bracketed, hi, np.nan), bracketed


def _scan(evaluate, i: int, lowest: float, hi: float):
    """Both ends negative, the lower one at sin(phi0): the first crossing from g > 0 to g < 0 on
    :data:`SCAN_INTERVALS` equal intervals of ``[lowest, hi]``, or None (no equilibrium)."""
    x = lowest + (hi - lowest) * np.arange(SCAN_INTERVALS + 1) / SCAN_INTERVALS
    g = np.array([evaluate.subset(np.array([i]), np.array([v]))[0][0] for v in x])
    for k in range(1, SCAN_INTERVALS):
        if g[k] > 0 and g[k + 1] < 0:
            return x[k], x[k + 1]
    return None


def _rtsafe(evaluate, x, lo, hi, done, tol, max_iter):
    """Step 3: Newton-Raphson safeguarded by bisection (Numerical Recipes' rtsafe) on every point
    not ``done``: bisect when Newton leaves the bracket or would not halve the step before last,
    e.g. on the nearly flat residual of a slack tendon.  Returns the iterates and the count."""
    iterations = 0
    previous_step = hi - lo
    for iterations in range(1, max_iter + 1):
        active = ~done
        index = np.flatnonzero(active)
        if index.size < 0.2 * x.size:
            g, slope = np.full(x.shape, np.nan), np.full(x.shape, np.nan)
            g[index], slope[index], _ = evaluate.subset(index, x[index])
        else:
            g, slope, _ = evaluate(np.where(active, x, 1.0))
        done = done | (active & (np.abs(g) <= tol))
        active = ~done
        if not active.any():
            break
        lo = np.where(active & (g > 0), x, lo)
        hi = np.where(active & (g < 0), x, hi)
        with np.errstate(divide="ignore", invalid="ignore"):
            newton = x - g / slope
        slow = np.abs(2 * g) > np.abs(previous_step * slope)
        use_newton = (newton > lo) & (newton < hi) & np.isfinite(newton) & ~slow
        new_x = np.where(use_newton, newton, (lo + hi) / 2)
        previous_step = np.where(active, np.abs(new_x - x), previous_step)
        x = np.where(active, new_x, x)
        done = done | (active & (hi - lo <= 4 * np.finfo(float).eps * np.maximum(1.0, np.abs(x))))
    return x, iterations


def solve_isometric(fn: ca.Function, activation, muscle_tendon_length, parameters,
                    tol: float = TOLERANCE, max_iter: int = MAX_ITERATIONS) -> EquilibriumResult:
    """Solve ``g(Lce; a, Lm, p) = 0`` for every point of a batch (the specification above).

    Parameters
    ----------
    fn : the ``hill_isometric`` Function (:func:`myocal.muscle.hill.isometric_function`).
    activation : (N,) active states.
    muscle_tendon_length : (N,) muscle--tendon lengths, m.
    parameters : (n_p,) or (n_p, N) Hill parameter vectors (columns = points).
    tol : absolute residual tolerance in Fmax.
    max_iter : iteration limit of the safeguarded Newton phase.
    """
    lm = np.atleast_1d(np.asarray(muscle_tendon_length, dtype=float))
    a = np.broadcast_to(np.asarray(activation, dtype=float), lm.shape).copy()
    P = np.asarray(parameters, dtype=float)
    if P.ndim == 1:
        P = np.repeat(P[:, None], lm.size, axis=1)
    if P.shape != (len(HILL_PARAMETERS), lm.size):
        raise ValueError(f"parameters must be ({len(HILL_PARAMETERS)}, {lm.size}), got {P.shape}")
    start, lowest = start_and_lowest(a, lm, P)
    evaluate = _BatchEvaluator(fn, a, lm, P)
    lo, hi, bracketed = _bracket(evaluate, start, lowest)
    x = np.where(bracketed, np.clip(start, lo, hi), np.nan)
    x, iterations = _rtsafe(evaluate, x, lo, hi, ~bracketed, tol, max_iter)
    residual, _, force = evaluate(np.where(bracketed, x, 1.0))
    residual = np.where(bracketed, residual, np.nan)
    force = np.where(bracketed, force, np.nan)
    converged = bracketed & (np.abs(residual) <= max(tol, ACCEPTED_RESIDUAL))
    return EquilibriumResult(np.where(bracketed, x, np.nan), force, residual, converged, iterations)
