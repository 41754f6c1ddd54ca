"""Uncertainty of identified parameters: Fisher information, identifiability, profile likelihood.

Numerics only (no muscle physics).  With the weighted errors ``e(theta)`` of an
identification (divided by the declared noise SD, or with a noise variance ``s^2``
estimated from the residual), the cost is ``C = 0.5 sum e^2`` plus, for parameters with a
Gaussian prior, ``0.5 s^2 sum ((theta - mean) / sd)^2``.

* **Fisher information** of the data, in the NLP's scaled variables ``z = theta / scale``
  (so that every parameter counts relative to its own size): ``F = J_z^T J_z / s^2``, ``J_z``
  the total derivative of ``e`` (equilibria eliminated by the implicit function theorem).
  A prior adds ``(scale / sd)^2`` on its diagonal (a log-normal prior on ``ln theta``:
  ``(scale / (theta sd))^2``); the covariance is ``F^-1`` (Gauss-Newton,
  Bates & Watts 1988, ch. 2; with priors the Laplace approximation of the posterior).
* **Identifiability**: eigenvectors of the data's ``F`` whose eigenvalue is below
  ``NONIDENTIFIABLE * max eigenvalue`` are combinations of parameters that the data do
  not determine (their loadings name them, largest first).  A parameter loaded on such a
  direction has no standard error; the others get theirs from ``F`` restricted to the
  determined directions.
* **Profile likelihood** (Venzon & Moolgavkar 1988; Raue et al. 2009,
  doi:10.1093/bioinformatics/btp358): each parameter is fixed on a sequence of values
  (warm-started Ipopt solves, every other parameter and every equilibrium re-optimised),
  and its 95 % interval is where ``2 (C_profile - C_min) / s^2`` stays below the chi-square
  quantile ``3.841`` (one degree of freedom; with ``s^2`` estimated from the residual, the
  F(1, dof) quantile).  A profile that reaches a bound, or stays
  flat, leaves the interval open on that side.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

#: chi-square 0.95 quantile, one degree of freedom (scipy.stats.chi2.ppf(0.95, 1))
CHI2_95 = 3.841458820694124
#: an information eigenvalue below this fraction of the largest: a direction the data do not determine
NONIDENTIFIABLE = 1e-8
#: below this fraction (but above NONIDENTIFIABLE): determined, but poorly (reported, SEs still given)
POORLY_DETERMINED = 1e-5
#: loadings smaller than this are left out of a direction's combination
SMALL_LOADING = 0.05
#: eigenvalues below FLOOR_FACTOR x (parameters) x machine epsilon x the largest cannot be told from 0
FLOOR_FACTOR = 10.0
#: at that floor a parameter stays determined if the bounds let the flat subspace shift it by less than
#: this fraction of its standard error (the shipped fit: the soleus reaches the insensitive gastrocnemius
#: pair's flat directions by 1e-7, which the bounds turn into a shift 1e-4 of its SE)
BOX_SHIFT = 0.1


@dataclass
class Information:
    """The covariance analysis at an optimum (all arrays over the free parameters)."""

    se: np.ndarray  #: physical units, priors included (the posterior SD); nan where none (bound, non-identifiable)
    reasons: list  #: why a parameter has no standard error (None where it has one)
    correlation: np.ndarray
    labels: list  #: of the correlation matrix
    identifiable: bool  #: the data alone determine every interior parameter
    condition_number: float  #: of the data's scaled information (interior parameters)
    directions: list  #: [{eigenvalue, relative_eigenvalue, identifiable, combination}], weakest first
    noise_variance: float  #: s^2 of the weighted errors (1 when the noise is declared)
    dof: int
    chi2: float  #: sum of the squared weighted errors (no prior terms)
    insensitive: list = field(default_factory=list)  #: labels whose own information is below NONIDENTIFIABLE


def combination_text(combination: dict) -> str:
    """``{"a": 0.71, "b": -0.70}`` -> ``"0.71 a - 0.70 b"``."""
    text = ""
    for k, (label, w) in enumerate(combination.items()):
        sign = ("-" if w < 0 else "") if k == 0 else (" - " if w < 0 else " + ")
        text += f"{sign}{abs(w):.2f} {label}"
    return text


def _direction(vector: np.ndarray, labels: list) -> dict:
    order = np.argsort(-np.abs(vector))
    if vector[order[0]] < 0:  # a definite sign: the largest loading positive
        vector = -vector
    return {labels[i]: round(float(vector[i]), 4) for i in order if abs(vector[i]) >= SMALL_LOADING}


def _gram(J, mask: np.ndarray, scale: np.ndarray, interior: list) -> np.ndarray:
    """``Jz' Jz`` of the interior columns of ``Jz = diag(mask) J diag(scale)``; ``J`` an array, or a
    sparse CasADi matrix (a large shared fit), whose product then stays sparse."""
    if isinstance(J, np.ndarray):
        Jz = (J * mask[:, None]) * scale[None, :]
        return Jz[:, interior].T @ Jz[:, interior]
    import casadi as ca

    Jz = ca.mtimes(ca.mtimes(ca.diag(ca.DM(mask)), J[:, interior]), ca.diag(ca.DM(scale[interior])))
    return np.array(ca.mtimes(Jz.T, Jz))


def information(J, errors: np.ndarray, free, mask: np.ndarray, at_bound: list,
                noise_declared: bool, noise_variance: float | None = None, values=None) -> Information:
    """The Gauss-Newton covariance, identifiability and noise of a solution.

    ``J``: d(weighted errors)/d(physical parameters) (an array, or a sparse CasADi matrix);
    ``errors``: the weighted errors.
    ``noise_variance``: the ``s^2`` to use when the noise is not declared (default: the
    residual's, ``sum e^2 / (points - interior parameters)``).  ``values``: the physical
    parameter values (needed by log-normal priors, whose information depends on the value).
    """
    n = len(free)
    scale = np.array([f.scale for f in free])
    e = errors * mask
    interior = [j for j, b in enumerate(at_bound) if b is None]
    dof = int(np.count_nonzero(mask)) - len(interior)
    chi2 = float(e @ e)
    if noise_declared:
        s2 = 1.0
    elif noise_variance is not None:
        s2 = float(noise_variance)
    else:
        s2 = chi2 / dof if dof > 0 else float("nan")
    se = np.full(n, np.nan)
    reasons = [f"at its {b} bound: the data push beyond it" if b else None for b in at_bound]
    result = Information(se, reasons, np.zeros((0, 0)), [], True, float("nan"), [], s2, dof, chi2)
    if not interior or not np.isfinite(s2) or s2 <= 0:
        return result
    labels = [free[j].label for j in interior]
    Fd = _gram(J, mask, scale, interior) / s2
    if not np.isfinite(Fd).all():
        for j in interior:
            reasons[j] = "no standard error: the information matrix is not finite (a noise SD near 0?)"
        result.identifiable = False
        return result
    lam, V = np.linalg.eigh(Fd)
    top = max(lam.max(), 1e-300)
    result.condition_number = float(top / lam.min()) if lam.min() > 0 else float("inf")
    null = lam <= NONIDENTIFIABLE * top
    result.identifiable = not null.any()
    for k in np.argsort(lam):
        if lam[k] > POORLY_DETERMINED * top:
            break
        result.directions.append({"eigenvalue": float(lam[k]), "relative_eigenvalue": float(lam[k] / top),
                                  "identifiable": bool(not null[k]), "combination": _direction(V[:, k], labels)})
    diag = np.diag(Fd) / top
    result.insensitive = [labels[i] for i in range(len(labels)) if diag[i] <= NONIDENTIFIABLE]
    prior_info = np.array([free[j].prior_precision_z(values[j] if values is not None else free[j].scale)
                           for j in interior])
    # Data directions that no prior reaches stay undetermined (a prior on one parameter of a
    # direction determines it).
    F = Fd + np.diag(prior_info)
    lamF, VF = np.linalg.eigh(F)
    # undetermined relative to the data's largest eigenvalue, not F's: a tight prior on one parameter
    # (a huge diagonal entry) must not make the others look undetermined beside it
    topF = top
    good = lamF > NONIDENTIFIABLE * topF
    cov_z = (VF[:, good] / lamF[good]) @ VF[:, good].T
    # the variance an undetermined direction would add, against the determined part: a small loading
    # on a nearly-null direction can still dominate (its eigenvalue is tiny)
    retained = ((VF[:, good] ** 2) / lamF[good]).sum(axis=1)
    # Directions whose eigenvalue can be resolved in floating point: the variance they would add.
    floor = FLOOR_FACTOR * len(interior) * np.finfo(float).eps * topF
    weak, flat = ~good & (lamF >= floor), ~good & (lamF < floor)
    dropped = ((VF[:, weak] ** 2) / lamF[weak]).sum(axis=1)
    if flat.any():
        # Directions at the floor (no information at all): the variance is unbounded, but the parameter
        # can only move as far as the bounds let the flat subspace move. Its shift is at most its reach
        # into that subspace (the projection's length, independent of how the eigenvectors of a degenerate
        # null space are rotated) times the length of the box (scaled units); a shift far below its
        # standard error leaves it determined, with that standard error holding the flat combination
        # at its fitted value (the profile likelihood, --profile, follows the bounds exactly).
        reach = np.sqrt((VF[:, flat] ** 2).sum(axis=1))
        width = np.array([(free[j].upper - free[j].lower) / free[j].scale for j in interior])
        box = float(np.linalg.norm(width)) if np.all(np.isfinite(width)) else np.inf
        moves = reach * box >= BOX_SHIFT * np.sqrt(retained)
        dropped = np.where(moves, np.inf, dropped)
    undetermined = np.where(dropped > 0.01 * retained, 1.0, 0.0)
    # a parameter the data are insensitive to on its own (a muscle that carries no force at
    # the fitted values, say) spans null directions with any partner: name it as such
    sensitivity = np.diag(Fd) / max(np.diag(Fd).max(), 1e-300)
    with_se = []
    for i, j in enumerate(interior):
        if undetermined[i] > 1e-4 and sensitivity[i] <= NONIDENTIFIABLE and not free[j].has_prior:
            reasons[j] = ("not identifiable: the data are insensitive to it (the moments do not change with it at "
                          "the fitted values)")
            continue
        if undetermined[i] > 1e-4:
            k = int(np.argmax(np.abs(VF[i, ~good])))
            direction = _direction(VF[:, ~good][:, k], labels)
            combo = combination_text(direction)
            reasons[j] = f"not identifiable: the data do not determine {combo}"
            if labels[i] not in direction:
                # a small loading on a direction of (nearly) no information is still an unbounded variance
                reasons[j] += f" (its own weight in that direction: {abs(VF[i, ~good][k]):.2g})"
            continue
        se[j] = free[j].scale * float(np.sqrt(max(cov_z[i, i], 0.0)))
        with_se.append(i)
    if with_se:
        c = cov_z[np.ix_(with_se, with_se)]
        d = np.sqrt(np.clip(np.diag(c), 1e-300, None))
        result.correlation = c / np.outer(d, d)
        result.labels = [labels[i] for i in with_se]
    return result


# ---------------------------------------------------------------------------------------------
# profile likelihood


@dataclass
class Profile:
    """The profile of one parameter: the values tried and the cost rise in chi-square units."""

    label: str
    values: list = field(default_factory=list)  #: physical units, sorted
    delta_chi2: list = field(default_factory=list)  #: 2 (C - C_min) / s^2 at each value
    ci95_lower: float | None = None
    ci95_upper: float | None = None
    open_at: str | None = None  #: "lower", "upper", "both" or None
    open_reasons: dict = field(default_factory=dict)  #: side -> why it is open
    solves: int = 0
    failed_solves: int = 0
    jumps: list = field(default_factory=list)  #: sides whose end lies at an unresolved jump of the profile
    threshold: float = CHI2_95  #: the rise of 2 dC / s^2 that bounds the interval
    lower_cost_found: float | None = None  #: a cost below the optimum's met on the way (a better optimum)


def _crossing(v0, d0, v1, d1, threshold):
    """Where the cost rise reaches ``threshold`` between (v0, d0) and (v1, d1), interpolated in
    the signed root sqrt(delta) (nearly linear in the parameter for a near-quadratic profile)."""
    r0, r1, rt = np.sqrt(max(d0, 0.0)), np.sqrt(max(d1, 0.0)), np.sqrt(threshold)
    if r1 <= r0:
        return v1
    return float(v0 + (v1 - v0) * (rt - r0) / (r1 - r0))


def _bracket(solve_fixed, inner, outer, threshold, points, max_solves: int = 5):
    """Narrow ``inner`` (below the threshold, with its solution) and ``outer`` (above) to the crossing.

    Regula falsi in the signed root ``sqrt(delta)`` (exact for a quadratic profile), kept
    at least a tenth of the bracket away from its ends so that a jump in the profile (the
    warm start lost its basin, a steep wall) is bisected instead of trusted.  Every trial
    starts from the inner solution.
    """
    (z_in, d_in, x_in), (z_out, d_out) = inner, outer
    solves = failures = 0
    for _ in range(max_solves):
        width = z_out - z_in
        trial = _crossing(z_in, d_in, z_out, d_out, threshold)
        trial = float(np.clip(trial, z_in + 0.1 * width, z_out - 0.1 * width)) if width > 0 else \
            float(np.clip(trial, z_out - 0.1 * width, z_in + 0.1 * width))
        ok, d, x = solve_fixed(trial, x_in)
        solves += 1
        if not ok:
            failures += 1
            break
        points.append((trial, d))
        if d < threshold:
            z_in, d_in, x_in = trial, d, x
        else:
            z_out, d_out = trial, d
        if abs(d - threshold) < 0.05 * threshold:
            return trial, solves, failures, False
    # still a jump across the threshold: the end lies somewhere in [z_in, z_out], at the jump
    jumped = bool(d_out > 4 * threshold and abs(z_out - z_in) > 1e-6 * max(abs(z_in), 1.0))
    return _crossing(z_in, d_in, z_out, d_out, threshold), solves, failures, jumped


def profile_side(solve_fixed, z_opt: float, x_opt, z_bound: float, step: float, threshold: float,
                 max_steps: int = 14):
    """Walk from the optimum toward ``z_bound`` (scaled units) until the cost rise passes ``threshold``.

    ``solve_fixed(z, x0) -> (ok, delta_chi2, x)``.  Returns the points ``[(z, delta)]`` walked,
    the crossing (None if not reached), why it is open (or "jump": reached, but across a jump of
    the profile that bisection did not resolve), the number of solves and failures, and the lowest
    cost rise met (negative: a better optimum than the fit's).
    """
    direction = np.sign(z_bound - z_opt) if np.isfinite(z_bound) else (1.0 if z_bound > 0 else -1.0)
    points, x, z, delta, h = [], x_opt, z_opt, 0.0, step
    solves = failures = 0
    lowest = 0.0
    for _ in range(max_steps):
        if np.isfinite(z_bound) and abs(z_bound - z) <= 1e-12 * max(1.0, abs(z)):
            return points, None, "bound", solves, failures, lowest
        z_next = z + direction * h
        if np.isfinite(z_bound) and (z_next - z_bound) * direction > 0:
            z_next = z_bound
        ok, d_next, x_next = solve_fixed(z_next, x)
        solves += 1
        if not ok:
            failures += 1
            h /= 4
            if h < 1e-6 * max(abs(z_opt), 1.0):
                return points, None, "solver", solves, failures, lowest
            continue
        lowest = min(lowest, d_next)
        points.append((z_next, d_next))
        if d_next >= threshold:
            crossing, extra, failed, jumped = _bracket(solve_fixed, (z, delta, x), (z_next, d_next), threshold, points)
            return (points, crossing, "jump" if jumped else None, solves + extra, failures + failed,
                    min(lowest, *(d for _, d in points)))
        # aim the next step at the threshold (quadratic extrapolation in the signed root), within 4x
        if d_next > 1e-12:
            aim = abs(z_next - z_opt) * (np.sqrt(threshold / d_next) - 1.0)
            h = float(np.clip(1.2 * aim, 0.5 * h, 4.0 * h))
        else:
            h *= 4
        z, delta, x = z_next, d_next, x_next
    return points, None, "flat", solves, failures, lowest


__all__ = ["CHI2_95", "NONIDENTIFIABLE", "Information", "information", "Profile", "profile_side",
           "combination_text"]
