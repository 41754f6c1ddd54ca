"""Check a compiled library against Python: the C equilibrium and state equation on a wide grid.

``myocal codegen --verify`` runs :func:`verify` after building.  For every muscle of the leg
(so for every pennation angle the leg has) the grid spans muscle--tendon lengths from a short
belly (0.2 Lceopt beyond the SEE slack length) to a long one (1.9 Lceopt), which includes a slack
tendon, and activations from 0 to 1.  At each point:

* the isometric equilibrium is solved by the C driver and by
  :func:`myocal.numerics.equilibrium.solve_isometric`; failures of either are counted and the
  fibre lengths of the points both solve are compared (in Lceopt);
* the generated state equation ``myocal_muscle`` and the symbolic one are evaluated at the
  equilibrium state with random rates, excitation and velocity and compared (force-balance rows
  in Fmax, activation rows in 1/s).

Both solvers stop at ``|g| <= 1e-12 Fmax``; with a slack tendon and ``a = 0`` the residual's
slope is only ~0.01 Fmax per Lceopt, so fibre lengths can honestly differ by ~1e-10 Lceopt:
:data:`LCE_TOLERANCE` is 1e-9.
"""

from __future__ import annotations

import numpy as np

from ..body.leg import Leg, ModelOptions
from ..muscle import hill
from ..numerics.equilibrium import solve_isometric
from .codegen import CompiledModel

#: largest accepted difference of C and Python equilibrium fibre lengths, Lceopt
LCE_TOLERANCE = 1e-9
#: largest accepted difference of the state equation residuals (Fmax; 1/s for activation rows)
F_TOLERANCE = 1e-9
#: belly lengths beyond the SEE slack length of the grid, Lceopt, and activations
BELLY_RANGE = (0.2, 1.9)
N_LENGTHS = 35
ACTIVATIONS = np.linspace(0.0, 1.0, 6)


def grid(leg: Leg, belly_range=BELLY_RANGE) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Parameter rows (N, n_p), activations, muscle--tendon lengths and muscle index of every point."""
    rows, a, lm, which = [], [], [], []
    belly = np.linspace(*belly_range, N_LENGTHS)
    for k, m in enumerate(leg.muscles):
        p = m.parameters
        for act in ACTIVATIONS:
            lengths = p.tendon_slack_length + belly * p.optimal_fiber_length
            rows += [p.to_vector()] * lengths.size
            a += [act] * lengths.size
            lm += list(lengths)
            which += [k] * lengths.size
    return np.array(rows), np.array(a), np.array(lm), np.array(which)


def verify(out, leg: Leg, options: ModelOptions = ModelOptions(), seed: int = 0, belly_range=BELLY_RANGE) -> dict:
    """Compare the library built in ``out`` with Python; the returned dict is ``verify.json``.

    ``belly_range`` (Lceopt beyond the SEE slack length) may reach below 0: with pennation some of
    those points have no equilibrium at all; both solvers must then fail on the same points
    (``failure_mismatch``)."""
    compiled = CompiledModel(out)
    P, a, lm, which = grid(leg, belly_range)
    lce_c, _, _, code = compiled.equilibria(P, a, lm)
    python = solve_isometric(hill.isometric_function(options.force_length, options.parallel_elastic), a, lm, P.T)
    c_ok = code >= 0
    failures_c = int(np.count_nonzero(~c_ok))
    both = c_ok & python.converged
    diff_lce = np.abs(lce_c[both] - python.fiber_length[both])

    rng = np.random.default_rng(seed)
    n = int(both.sum())
    diff_f, diff_force = _state_equation_differences(compiled, options, rng, a, lce_c, P, lm, both) if n else \
        (np.array([]), np.array([]))
    doc = {
        "points": int(lm.size),
        "failures_c": int(failures_c),
        "failures_python": int(python.n_failed),
        "failure_mismatch": int(np.count_nonzero(c_ok != python.converged)),

        "max_abs_diff_lce_norm": float(diff_lce.max()) if diff_lce.size else None,
        "max_abs_diff_f": float(diff_f.max()) if diff_f.size else None,
        "max_abs_diff_force_N": float(diff_force.max()) if diff_force.size else None,
        "tolerances": {"lce_norm": LCE_TOLERANCE, "f": F_TOLERANCE},
        "pennation_angles_rad": sorted({float(m.parameters.optimal_pennation_angle) for m in leg.muscles}),
        "muscles": {m.name: {"optimal_pennation_angle_rad": float(m.parameters.optimal_pennation_angle),
                             "failures_c": int(np.count_nonzero(~c_ok[which == k])),
                             "failures_python": int(np.count_nonzero(~python.converged[which == k]))}
                    for k, m in enumerate(leg.muscles)},
        "grid": {"belly_range_Lceopt_beyond_slack": list(belly_range), "lengths_per_muscle": N_LENGTHS,
                 "activations": [float(v) for v in ACTIVATIONS]},
        "library": compiled.library.name,
    }
    doc["passed"] = bool(doc["failures_c"] == 0 and doc["failures_python"] == 0 and doc["max_abs_diff_lce_norm"]
                         is not None and doc["max_abs_diff_lce_norm"] <= LCE_TOLERANCE
                         and doc["max_abs_diff_f"] <= F_TOLERANCE)
    return doc


def _state_equation_differences(compiled, options, rng, a, lce, P, lm, both):
    """|f_C - f_Python| and |force_C - force_Python| at the equilibria with random rates and excitation."""
    n = int(both.sum())
    x = np.vstack([a[both], lce[both]])
    xdot = np.vstack([rng.normal(size=n), rng.uniform(-10.0, 10.0, n)])
    args = dict(x=x, xdot=xdot, u=rng.uniform(size=(1, n)), p=P[both].T, lm=lm[both][None, :])
    f_py = hill.state_function(options.force_length, options.parallel_elastic).map(n)(**args)
    f_c = compiled.function("myocal_muscle").map(n)(**args)
    return (np.abs(np.asarray(f_c["f"]) - np.asarray(f_py["f"])),
            np.abs(np.asarray(f_c["force"]) - np.asarray(f_py["force"])))


__all__ = ["verify", "grid", "LCE_TOLERANCE", "F_TOLERANCE"]
