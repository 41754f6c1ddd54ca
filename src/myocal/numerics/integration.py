"""Implicit (backward) Euler integration of any muscle model, and its resting state.

Every model is an implicit state equation ``f(x, xdot, u, p; L_mt) = 0``
(:class:`myocal.muscle.model.MuscleModel`); a step of size ``h`` solves
``f(x_k, (x_k - x_{k-1})/h, u_k, p; L_mt,k) = 0`` for ``x_k`` by Newton's method inside CasADi
(``rootfinder``), and the steps are chained with ``mapaccum``.  The backward Euler method is
L-stable, which the stiff DM moment equations and the algebraic force balances (index-1 DAE)
need (Hairer & Wanner 1996, Solving ODEs II, ch. IV.3 and VI.1).  A calibration that imposes
:func:`backward_euler_residual` as its constraints fits exactly the trajectory this module
simulates.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from ..errors import ConvergenceError
from ..muscle.model import MuscleModel

#: largest residual of a step's equations accepted as converged (1/s and Fmax units)
STEP_TOLERANCE = 1e-8
#: points on which the resting force balance is scanned for a sign change
REST_SCAN_POINTS = 64


def rest_state(model: MuscleModel, p, lm: float) -> np.ndarray:
    """The resting state at muscle--tendon length ``lm`` (m): every state at its declared rest
    value, the remaining one (:attr:`MuscleModel.rest_index`) from the resting force balance,
    found by a scan of its bounds for a sign change and Brent's method inside it."""
    from scipy.optimize import brentq  # lazy: scipy.optimize costs 0.3 s to import
    p = np.asarray(p, dtype=float)
    x = np.array([0.0 if s.rest is None else s.rest for s in model.states])
    i, row = model.rest_index, model.balance_row
    fn = model.function()
    lower, upper = model.states[i].lower, model.states[i].upper
    scan = np.linspace(lower, upper, REST_SCAN_POINTS)
    X = np.repeat(x[:, None], scan.size, axis=1)
    X[i] = scan
    g = np.asarray(fn.map(scan.size)(X, np.zeros_like(X), 0.0, p, lm)[0])[row]
    change = np.flatnonzero(np.isfinite(g[:-1]) & np.isfinite(g[1:]) & (np.sign(g[:-1]) != np.sign(g[1:])))
    if change.size == 0:
        raise ConvergenceError(f"{model.name}: no resting equilibrium of {model.states[i].name} between "
                               f"{lower:g} and {upper:g} at muscle-tendon length {lm:.6g} m")

    def balance(value):
        xi = x.copy()
        xi[i] = value
        return float(fn(xi, np.zeros_like(xi), 0.0, p, lm)[0][row])

    k = int(change[0])
    x[i] = brentq(balance, scan[k], scan[k + 1], xtol=1e-14, rtol=4 * np.finfo(float).eps)
    return x


def backward_euler_residual(model: MuscleModel, step: float) -> ca.Function:
    """``(x_next, x, u, lm, p) -> (residual, force)`` of one backward-Euler step."""
    nx, n_p = model.n_states, len(model.parameters)
    x_next, x = ca.SX.sym("x_next", nx), ca.SX.sym("x", nx)
    u, lm, p = ca.SX.sym("u"), ca.SX.sym("lm"), ca.SX.sym("p", n_p)
    f, force = model.function()(x_next, (x_next - x) / step, u, p, lm)
    return ca.Function("backward_euler", [x_next, x, u, lm, p], [f, force],
                       ["x_next", "x", "u", "lm", "p"], ["residual", "force"])


def stepper(model: MuscleModel, step: float, line_search: bool = False) -> ca.Function:
    """One backward-Euler step ``(x, guess, u, lm, p) -> (x_next, force, residual)``.

    Newton's method from ``guess`` (with ``line_search``: SUNDIALS KINSOL's globalised
    Newton, slower, for the steps plain Newton fails on); ``residual`` is what is left of the
    step's equations, so a caller can tell a failed solve from a converged one.
    """
    step_residual = backward_euler_residual(model, step)
    nx, n_p = model.n_states, len(model.parameters)
    xn = ca.SX.sym("x_next", nx)
    x, u, lm, p = ca.SX.sym("x", nx), ca.SX.sym("u"), ca.SX.sym("lm"), ca.SX.sym("p", n_p)
    G = ca.Function("G", [xn, x, u, lm, p], [step_residual(xn, x, u, lm, p)[0]])
    if line_search:
        solve = ca.rootfinder("step_solve", "kinsol", G, {"abstol": 1e-12, "max_iter": 200, "strategy": "linesearch",
                                                            "error_on_fail": False, "disable_internal_warnings": True})
    else:
        # LU: the default QR solve stalls on Jacobians with denormal entries (a calcium state
        # decayed to 1e-160 after deactivation)
        solve = ca.rootfinder("step_solve", "newton", G, {"abstol": 1e-12, "max_iter": 60, "error_on_fail": False,
                                                          "linear_solver": "lapacklu"})
    X, GUESS, U, LM, P = (ca.MX.sym(n, k) for n, k in (("x", nx), ("guess", nx), ("u", 1), ("lm", 1), ("p", n_p)))
    X_next = solve(GUESS, X, U, LM, P)
    residual, force = step_residual(X_next, X, U, LM, P)
    return ca.Function("step", [X, GUESS, U, LM, P], [X_next, force, residual], ["x", "guess", "u", "lm", "p"],
                       ["x_next", "force", "residual"])


def _chain(one: ca.Function, n: int) -> ca.Function:
    """``n`` steps of ``one`` chained, each Newton solve starting from the previous state."""
    X, U, LM, P = (ca.MX.sym(s, k) for s, k in (("x", one.size1_in(0)), ("u", 1), ("lm", 1), ("p", one.size1_in(4))))
    return ca.Function("from_previous", [X, U, LM, P], one(X, X, U, LM, P)).mapaccum(n)


def _careful_step(model, careful, x, u_next, lm_now, lm_next, p, step):
    """A step plain Newton failed on: line-search Newton from ``x``, then from sub-stepped starts."""
    def attempt(guess):
        x_next, f_next, r_next = careful(x, guess, u_next, lm_next, p)
        worst = float(np.max(np.abs(np.asarray(r_next))))
        return (np.asarray(x_next).ravel(), float(f_next)) if np.isfinite(worst) and worst <= STEP_TOLERANCE else None

    result = attempt(x)
    for n_sub in (20, 200):
        if result is not None:
            break
        fine = stepper(model, step / n_sub, line_search=True)
        guess = np.asarray(x, dtype=float)
        for j in range(n_sub):
            guess = np.asarray(fine(guess, guess, u_next, lm_now + (lm_next - lm_now) * (j + 1) / n_sub, p)[0]).ravel()
        if np.all(np.isfinite(guess)):
            result = attempt(guess)
    return (None, None) if result is None else result


def integrate(model: MuscleModel, p, excitation, muscle_tendon_length, step: float):
    """States (n_states x N) and force (N) on a grid of ``N`` nodes spaced ``step`` apart.

    ``excitation`` and ``muscle_tendon_length`` (m) are given at the nodes; the first node is
    the resting state at the first length.  Steps are chained with ``mapaccum``, each Newton
    solve starting from the previous state.  Where that fails (in the DM model, the first active
    step after rest: the stimulation jumps and the bridges' stiffness couples to the tendon),
    the step is solved again with a line-search Newton, and if that fails too, from a start
    integrated in 20 and then 200 sub-steps; in every case the equations solved are the
    backward-Euler equations of step ``step``, so the trajectory is the one a calibration on
    the same grid constrains.  Raises :class:`ConvergenceError` naming the node that failed.
    """
    u = np.asarray(excitation, dtype=float)
    lm = np.asarray(muscle_tendon_length, dtype=float)
    p = np.asarray(p, dtype=float)
    x0 = rest_state(model, p, lm[0])
    n = lm.size - 1
    one = stepper(model, step)
    careful = stepper(model, step, line_search=True)
    xs, forces = np.zeros((model.n_states, n)), np.zeros(n)
    k, x = 0, x0
    while k < n:
        xk, fk, rk = _chain(one, n - k)(x, u[None, k + 1:], lm[None, k + 1:], p)
        rk = np.abs(np.asarray(rk))
        bad = np.flatnonzero(~np.isfinite(rk).all(axis=0) | (rk.max(axis=0) > STEP_TOLERANCE))
        good = n - k if bad.size == 0 else int(bad[0])
        xs[:, k:k + good] = np.asarray(xk)[:, :good]
        forces[k:k + good] = np.asarray(fk).ravel()[:good]
        k += good
        if k == n:
            break
        x = x0 if k == 0 else xs[:, k - 1]
        x_next, f_next = _careful_step(model, careful, x, u[k + 1], lm[k], lm[k + 1], p, step)
        if x_next is None:
            raise ConvergenceError(f"{model.name} simulation: the backward-Euler step to node {k + 1} "
                                   f"(t = {(k + 1) * step:.3f} s) did not converge; the parameters may be outside "
                                   f"the model's range")
        xs[:, k], forces[k] = x_next, f_next
        x = x_next
        k += 1
    f0 = float(model.function()(x0, np.zeros(model.n_states), 0.0, p, lm[0])[1])
    return np.hstack([x0[:, None], xs]), np.concatenate([[f0], forces])


__all__ = ["rest_state", "backward_euler_residual", "stepper", "integrate", "STEP_TOLERANCE"]
