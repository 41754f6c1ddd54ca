"""A plain numpy/Python implementation of the isometric Hill force balance.

This is the baseline "a user would otherwise write" for the benchmarks; myocal
itself never uses it.  Same equations as :mod:`myocal.muscle` (gait2d; Gaussian
force--length, no pennation).
"""

from __future__ import annotations

import math

import numpy as np

K1 = 0.01


def isometric_residual(lce, a, lm, fmax, lceopt, width, slack, pee_slack, kpee, umax, pee=False):
    """Scalar force balance F_SEE - (a F1 + F_PEE) in Fmax, and the muscle force in N."""
    x = lm - lce * lceopt - slack
    ksee = 1.0 / (umax * slack) ** 2
    fsee = K1 * x + (ksee * x * x if x > 0 else 0.0)
    f1 = math.exp(-(((lce - 1.0) / width) ** 2))
    fpee = 0.0
    if pee:
        y = lce - pee_slack
        fpee = K1 * y + (kpee * y * y if y > 0 else 0.0)
    return fsee - a * f1 - fpee, fmax * fsee


def isometric_residual_vec(lce, a, lm, P):
    """Vectorised residual and its derivative for the C-vs-numpy benchmark (PEE on)."""
    fmax, lceopt, width, slack, pee_slack, kpee, umax = P
    x = lm - lce * lceopt - slack
    ksee = 1.0 / (umax * slack) ** 2
    pos = x > 0
    fsee = K1 * x + np.where(pos, ksee * x * x, 0.0)
    dfsee = -lceopt * (K1 + np.where(pos, 2 * ksee * x, 0.0))
    u = (lce - 1.0) / width
    f1 = np.exp(-u * u)
    df1 = -2 * u / width * f1
    y = lce - pee_slack
    ypos = y > 0
    fpee = K1 * y + np.where(ypos, kpee * y * y, 0.0)
    dfpee = K1 + np.where(ypos, 2 * kpee * y, 0.0)
    return fsee - a * f1 - fpee, dfsee - a * df1 - dfpee
