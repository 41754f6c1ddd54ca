"""The identification as a careful scipy user would write it: the baseline of ``bench_fit.py``.

``scipy.optimize.least_squares`` (trust-region reflective, bounds) over the free parameters
alone, the same weighted residuals as myocal's NLP; every residual evaluation first finds
all isometric equilibria at once with a vectorised bracketing root finder
(``scipy.optimize.elementwise.find_root``, Chandrupatla's method: Brent's vectorised
cousin) on plain numpy muscle equations, and the Jacobian comes from 2-point finite
differences.  One start, from the problem's declared start.  myocal never uses this.
"""

from __future__ import annotations

import time

import numpy as np
from scipy.optimize import elementwise, least_squares

from myocal.muscle.hill import HILL_PARAMETERS

K1 = 0.01  #: linear stiffness of the SEE and PEE below slack (Fmax per m / per Lceopt), as gait2d
IDX = {n: HILL_PARAMETERS.index(n) for n in HILL_PARAMETERS}


def residual(lce, a, lm, lceopt, width, slack, umax, pee_slack, pee_stiffness, parallel_elastic: bool = False):
    """Isometric force balance F_SEE - (a F1 + F_PEE) in Fmax, elementwise over pairs (no pennation)."""
    x = lm - lce * lceopt - slack
    fsee = K1 * x + np.where(x > 0, x * x / (umax * slack) ** 2, 0.0)
    f1 = np.exp(-(((lce - 1.0) / width) ** 2))
    out = fsee - a * f1
    if parallel_elastic:
        y = lce - pee_slack
        out = out - (K1 * y + np.where(y > 0, pee_stiffness * y * y, 0.0))
    return out


def equilibria(P, a, lm, parallel_elastic: bool) -> np.ndarray:
    """Every pair's CE length (Lceopt) from the bracket [-10, 10], to 1e-13."""
    args = (a, lm) + tuple(P[IDX[n]] for n in ("optimal_fiber_length", "fiber_width", "tendon_slack_length",
                                                "tendon_strain_at_max_force", "pee_slack_length", "pee_stiffness"))
    res = elementwise.find_root(lambda lce, *args: residual(lce, *args, parallel_elastic=parallel_elastic),
                                (np.full(a.size, -10.0), np.full(a.size, 10.0)), args=args,
                                tolerances={"xatol": 1e-13, "xrtol": 1e-13})
    if not np.all(res.success):
        raise RuntimeError(f"{np.count_nonzero(~res.success)} equilibria not found")
    return res.x


def fit(asm, parallel_elastic: bool):
    """Wall time, final cost (0.5 sum of squared weighted errors), residual evaluations, status."""
    def errors(z):
        lce = equilibria(np.asarray(asm.parameter_fn(z)), asm.pair_a, asm.pair_lm, parallel_elastic)
        return np.asarray(asm.error_fn(np.concatenate([z, lce]))).ravel()

    t0 = time.perf_counter()
    sol = least_squares(errors, asm.x0[:asm.n_free], bounds=(asm.lbx[:asm.n_free], asm.ubx[:asm.n_free]),
                        jac="2-point", method="trf", xtol=1e-10, ftol=1e-10, gtol=1e-10)
    return time.perf_counter() - t0, float(sol.cost), int(sol.nfev), int(sol.status)
