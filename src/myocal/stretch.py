"""Constant-velocity stretch experiments (Herzog & Leonard 2002, cat soleus): trials and simulation.

A trial CSV has the columns ``time_s,length_change_mm,force_N`` (length change relative to the
short position).  The muscle--tendon length is ``L_short + length_change``; ``L_short`` (the
absolute length at the short position) is unknown and is a model parameter.  The recorded
force is used only to detect the stimulation's on/off times and to score a simulation.

Every model is an implicit state equation ``f(x, xdot, u, p; L_mt) = 0`` (the Hill model,
the Hill model with the titin-like element, the DM model; :class:`Dynamics`) and is
integrated with the implicit (backward) Euler method: ``f(x_k, (x_k - x_{k-1})/h, u_k) = 0``,
each step solved by Newton's method inside CasADi (``rootfinder``) and the steps chained
with ``mapaccum``.  The calibration (:mod:`myocal.stretch_fit`) imposes the very same
discrete equations as constraints, so a fitted model simulates exactly as it was fitted.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import casadi as ca
import numpy as np

from .errors import InputError
from .fileio import read_user_text
from .errors import ConvergenceError
from .muscle import crossbridge, hill, titin

TRIAL_COLUMNS = ("time_s", "length_change_mm", "force_N")

#: Cut-off of the zero-phase low-pass filter applied to the recorded length before it drives
#: a model, Hz.  The Herzog & Leonard length signals carry sample-to-sample noise of ~0.04 mm
#: at 100 Hz, i.e. a velocity noise of ~5 mm/s, more than the 3 mm/s stretch itself; a model
#: driven by it sees that noise through its force--velocity relation (and the DM model's
#: sliding velocity).  At 10 Hz the velocity noise is ~0.5 mm/s and a ramp's corners are
#: rounded over ~30 ms.
LENGTH_CUTOFF_HZ = 10.0


@dataclass
class Trial:
    name: str
    path: Path
    time_s: np.ndarray
    length_change_m: np.ndarray
    force_N: np.ndarray
    stim_on_s: float
    stim_off_s: float
    #: low-pass cut-off applied to the length before it drives a model (None: use it as given)
    length_cutoff_hz: float | None = LENGTH_CUTOFF_HZ

    def stimulation(self, t):
        return ((t >= self.stim_on_s) & (t < self.stim_off_s)).astype(float)


def detect_stimulation(time_s, force_N, path="trial", length_m=None) -> tuple[float, float]:
    """On/off times of the stimulation from the recorded force.

    On: the sample before the force first rises above rest by a threshold (4 standard
    deviations of the resting noise, at least 1 % of the contraction's rise).  Off: the
    sample before the force first falls by the same threshold below the level it held
    0.5 .. 0.2 s before its steepest fall.  (The models' activation dynamics supply the
    delays; a simulated trial's times are recovered to a sample or two, a test.)  A trial whose force never rises clearly above rest, or
    rises only slowly while the muscle is being stretched (a passive stretch), has
    no stimulation and is rejected.
    """
    f = np.convolve(force_N, np.ones(5) / 5, mode="same")
    n0 = max(3, int(np.searchsorted(time_s, time_s[0] + 0.5)))  # the first half second: at rest
    rest = float(np.median(force_N[:n0]))
    peak_i = int(np.argmax(f))
    rise = f[peak_i] - rest
    if rise < 0.5 * max(abs(rest), 1e-3) or rise < 1e-3:
        raise InputError(path, f"no stimulation found: the force never rises clearly above its resting value "
                               f"({rest:.3g} N; peak {f[peak_i]:.3g} N)")
    slope = np.gradient(f, time_s)
    slope[:5] = slope[-5:] = 0.0  # the smoothing window runs off the ends there
    # Stimulation shows as the steepest rise of the force, at constant length; a passive
    # stretch raises the force slowly and only while the length changes.
    i_up = int(np.argmax(slope))
    window = slice(i_up, min(f.size, i_up + int(0.3 / max(np.median(np.diff(time_s)), 1e-6)) + 1))
    local_rise = float(np.max(f[window]) - rest)
    if length_m is not None:
        lw = np.convolve(length_m, np.ones(9) / 9, mode="same")[window]
        if abs(lw[-1] - lw[0]) > 3e-4 or slope[i_up] * 0.5 < 0.5 * local_rise or local_rise < 0.3 * rise:
            raise InputError(path, "no stimulation found: the force rises only slowly or with the length change "
                                   "(a passive stretch?); give the stimulation times explicitly if it was stimulated")
    # thresholds above the noise: 4 sd of the resting force's sample-to-sample noise, at least 1 % of the rise
    noise = float(np.std(np.diff(force_N[:n0])) / np.sqrt(2))
    threshold = max(4 * noise, 0.01 * local_rise)
    on_i = int(np.argmax(force_N > rest + threshold))
    end = f.size - 2
    if length_m is not None:
        jumps = np.flatnonzero(np.abs(np.diff(length_m)) > 2e-3)  # a recording restarted in the file
        jumps = jumps[jumps > peak_i]
        if jumps.size:
            end = int(jumps[0]) - 2
    after = slice(peak_i, max(end, peak_i + 1))
    fall_i = peak_i + int(np.argmin(slope[after]))
    dt = float(np.median(np.diff(time_s)))
    lo = max(on_i + 1, fall_i - int(round(0.5 / dt)))
    hi = max(lo + 1, fall_i - int(round(0.2 / dt)))
    level = float(np.median(force_N[lo:hi]))  # the force held before the fall
    below = np.flatnonzero(force_N[hi:fall_i + 1] < level - threshold)
    off_i = hi + int(below[0]) if below.size else fall_i
    if off_i <= on_i:
        raise InputError(path, "no stimulation found: could not locate the end of the contraction")
    return float(time_s[max(on_i - 1, 0)]), float(time_s[off_i - 1])


def load_trial(path, stim_on_s=None, stim_off_s=None) -> Trial:
    """Read and validate a trial CSV (errors name the file, line and column)."""
    path = Path(path)
    text = read_user_text(path, "trial file")
    rows = list(csv.reader(text.splitlines()))
    if not rows:
        raise InputError(path, f"empty file; expected the header {','.join(TRIAL_COLUMNS)}")
    header = [h.strip() for h in rows[0]]
    missing = [c for c in TRIAL_COLUMNS if c not in header]
    if missing:
        raise InputError(path, f"missing column(s) {', '.join(missing)}; expected {','.join(TRIAL_COLUMNS)}", line=1)
    index = [header.index(c) for c in TRIAL_COLUMNS]
    values = []
    for line, row in enumerate(rows[1:], start=2):
        if not row or not any(c.strip() for c in row):
            continue
        if len(row) != len(header):
            raise InputError(path, f"expected {len(header)} fields, found {len(row)}", line=line)
        vals = []
        for name, i in zip(TRIAL_COLUMNS, index):
            try:
                v = float(row[i])
            except ValueError:
                raise InputError(path, f"{name}: expected a number, found {row[i]!r}", line=line, column=i + 1) from None
            if not math.isfinite(v):
                raise InputError(path, f"{name}: expected a finite number, found {row[i]!r}", line=line, column=i + 1)
            vals.append(v)
        if values and vals[0] <= values[-1][0]:
            raise InputError(path, f"time_s must increase: {vals[0]} after {values[-1][0]}", line=line, column=index[0] + 1)
        values.append(vals)
    if len(values) < 10:
        raise InputError(path, f"only {len(values)} samples; expected a recording")
    data = np.array(values)
    # Some files continue with further recordings after the first (the length jumps back):
    # keep the first recording only.
    jumps = np.flatnonzero(np.abs(np.diff(data[:, 1])) > 2.0)
    if jumps.size:
        data = data[:jumps[0] + 1]
    t, dl, force = data[:, 0], data[:, 1] * 1e-3, data[:, 2]
    if stim_on_s is None or stim_off_s is None:
        stim_on_s, stim_off_s = detect_stimulation(t, force, path, dl)
    return Trial(path.stem, path, t, dl, force, float(stim_on_s), float(stim_off_s))


# ---------------------------------------------------------------------------
# models and simulation
# ---------------------------------------------------------------------------

#: Integration step, s: the recordings are at 100 Hz and the force transient at the start
#: of a fast stretch lasts ~20 ms; the calibration uses the same step.
STEP = 0.005

#: history-dependent effects a stretch model can declare (``--effect``)
EFFECTS = {"titin": "a titin-like parallel element that engages on activation (myocal.muscle.titin)"}


@dataclass(frozen=True)
class Dynamics:
    """One stretch model: its implicit state equation, parameters, state bounds and rest state."""

    kind: str  #: "hill" or "dm"
    effect: str | None
    parameter_names: tuple
    function: ca.Function  #: (x, xdot, u, p, lm) -> (f, force)
    #: Bounds of the states in the calibration NLP: wide where the equations decide (a state
    #: at rest sits at 0, and Ipopt would push it off a bound there), physical where the
    #: equations need them (the DM moments Q0 and Q2 of a population are not negative).
    state_lower: tuple
    state_upper: tuple
    algebraic_rows: tuple  #: rows of ``f`` that are force balances (the others are ODEs)

    @property
    def n_states(self) -> int:
        return len(self.state_lower)

    def rest_constraints(self, x, p, lm):
        """Equations of the resting state (no stimulation, nothing moving) at length ``lm``."""
        f = self.function(x, ca.DM.zeros(self.n_states), 0.0, p, lm)[0]
        if self.kind == "dm":  # no attached bridges: the moments themselves vanish
            return ca.vertcat(f[0], x[1:4], f[4])
        return f

    def rest_state(self, p, lm: float) -> np.ndarray:
        """The resting state at muscle--tendon length ``lm`` (m), solved with a bracket."""
        from scipy.optimize import brentq

        p = np.asarray(p, dtype=float)
        if self.kind == "dm":
            fun = self.function

            def residual(lmus):
                return float(fun(ca.DM([0, 0, 0, 0, lmus]), ca.DM.zeros(5), 0.0, p, lm)[0][4])

            return np.array([0.0, 0.0, 0.0, 0.0, brentq(residual, 1e-4, lm - 1e-6, xtol=1e-14)])
        from .equilibrium import solve_isometric

        eq = solve_isometric(hill.isometric_function(), [0.0], [lm], p[:hill.N_HILL_PARAMETERS])
        lce = float(eq.fiber_length[0])
        return np.array([0.0, lce] + [0.0] * (self.n_states - 2))  # titin: unloaded

    def parameter_vector(self, parameters: dict) -> np.ndarray:
        missing = [n for n in self.parameter_names if n not in parameters]
        if missing:
            raise InputError("parameters", f"{self.kind} model{' + ' + self.effect if self.effect else ''} "
                                           f"lacks parameter(s) {', '.join(missing)}")
        return np.array([float(parameters[n]) for n in self.parameter_names])


@lru_cache(maxsize=None)
def dynamics(kind: str, effect: str | None = None) -> Dynamics:
    """The :class:`Dynamics` of ``kind`` ("hill" or "dm") with an optional declared ``effect``.

    Cached: every simulation and fit asks for it, and building the CasADi functions is not free.
    """
    if effect is not None and effect not in EFFECTS:
        raise InputError("--effect", f"unknown effect {effect!r}; expected one of {', '.join(EFFECTS)}")
    if kind == "hill":
        if effect == "titin":
            return Dynamics("hill", "titin", hill.HILL_PARAMETERS + titin.TITIN_PARAMETERS,
                            titin.hill_titin_function(), (-0.5, 0.2, -0.5), (1.5, 3.0, 3.0), (1,))
        return Dynamics("hill", None, hill.HILL_PARAMETERS, hill.state_function(), (-0.5, 0.2), (1.5, 3.0), (1,))
    if kind == "dm":
        if effect is not None:
            raise InputError("--effect", f"effect {effect!r} is defined for the Hill model only")
        return Dynamics("dm", None, crossbridge.DM_PARAMETERS, crossbridge.dm_function(),
                        (-0.5, -0.1 * crossbridge.GHOST, -2.0, -0.1 * crossbridge.GHOST, 0.002),
                        (1.5, 3.0, 3.0, 5.0, 0.3), (4,))
    raise InputError("--model", f"unknown model {kind!r}; expected hill or dm")


def backward_euler_residual(model: Dynamics, step: float) -> ca.Function:
    """``(x_next, x, u, lm, p) -> (residual, force)`` of one backward-Euler step."""
    nx, n_p = model.n_states, len(model.parameter_names)
    x_next, x = ca.SX.sym("x_next", nx), ca.SX.sym("x", nx)
    u, lm, p = ca.SX.sym("u"), ca.SX.sym("lm"), ca.SX.sym("p", n_p)
    f, force = model.function(x_next, (x_next - x) / step, u, p, lm)
    return ca.Function("backward_euler", [x_next, x, u, lm, p], [f, force],
                       ["x_next", "x", "u", "lm", "p"], ["residual", "force"])


def stepper(model: Dynamics, step: float = STEP, line_search: bool = False) -> ca.Function:
    """One backward-Euler step ``(x, guess, u, lm, p) -> (x_next, force, residual)``.

    Newton's method from ``guess`` (with ``line_search``: SUNDIALS KINSOL's globalised
    Newton, slower, for the steps plain Newton fails on); ``residual`` is what is left of the
    step's equations, so a caller can tell a failed solve from a converged one.
    """
    step_residual = backward_euler_residual(model, step)
    nx, n_p = model.n_states, len(model.parameter_names)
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


def filtered_length(trial: Trial) -> np.ndarray:
    """The trial's length change (m), low-pass filtered forward and backward (2nd-order Butterworth
    twice) at ``trial.length_cutoff_hz`` (unfiltered if that is None or above the Nyquist frequency)."""
    from scipy.signal import butter, filtfilt

    cutoff_hz = trial.length_cutoff_hz
    fs = 1.0 / float(np.median(np.diff(trial.time_s)))
    if cutoff_hz is None or cutoff_hz >= 0.5 * fs or trial.time_s.size < 16:
        return trial.length_change_m
    b, a = butter(2, cutoff_hz / (0.5 * fs))
    return filtfilt(b, a, trial.length_change_m, method="gust")


def simulation_grid(trial: Trial, step: float = STEP):
    """Time grid of a simulation (from the trial's first sample, step ``step``), length change, stimulation.

    The length change is the recorded one after :func:`filtered_length`.
    """
    n = int(np.floor((trial.time_s[-1] - trial.time_s[0]) / step + 1e-9))
    t = trial.time_s[0] + step * np.arange(n + 1)
    return t, np.interp(t, trial.time_s, filtered_length(trial)), trial.stimulation(t)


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


#: largest residual of a step's equations accepted as converged (1/s and Fmax units)
STEP_TOLERANCE = 1e-8


def simulate(model: Dynamics, p, trial: Trial, short_length_m: float, step: float = STEP,
             states: bool = False):
    """Force (N) of ``model`` with parameters ``p`` at the trial's time points.

    With ``states=True`` returns ``(force, t_grid, states_grid, force_grid)``: also the
    simulation grid, the states on it (n_states x grid) and the force on it.

    Steps are chained with ``mapaccum``, each Newton solve starting from the previous state.
    Where that fails (in the DM model, the first active step after rest: the stimulation
    jumps and the bridges' stiffness couples to the tendon), the step is solved again with a
    line-search Newton, and if that fails too, from a start integrated in 20 and then 200
    sub-steps; in every case the equations solved are the backward-Euler equations of step
    ``step``, so the discrete trajectory is the one the calibration constrains.  Raises
    :class:`ConvergenceError` if nothing converges.
    """
    t, dl, u = simulation_grid(trial, step)
    lm = short_length_m + dl
    p = np.asarray(p, dtype=float)
    x0 = model.rest_state(p, lm[0])
    n = t.size - 1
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
            raise ConvergenceError(f"{model.kind} simulation of {trial.name}: the backward-Euler step at "
                                   f"t = {t[k + 1]:.3f} s did not converge; the parameters may be outside "
                                   f"the model's range")
        xs[:, k], forces[k] = x_next, f_next
        x = x_next
        k += 1
    f0 = float(model.function(x0, np.zeros(model.n_states), 0.0, p, lm[0])[1])
    force = np.concatenate([[f0], forces])
    out = np.interp(trial.time_s, t, force)
    if states:
        return out, t, np.hstack([x0[:, None], xs]), force
    return out


def simulate_hill(trial: Trial, params: hill.HillParameters, short_length_m: float, step=STEP):
    """Force (N) of the Hill model at the trial's time points."""
    return simulate(dynamics("hill"), params.to_vector(), trial, short_length_m, step)


def simulate_dm(trial: Trial, params: crossbridge.DMParameters, short_length_m: float, step=STEP):
    """Force (N) of the DM model at the trial's time points."""
    return simulate(dynamics("dm"), params.to_vector(), trial, short_length_m, step)


__all__ = ["Trial", "load_trial", "detect_stimulation", "Dynamics", "dynamics", "simulate", "simulate_hill",
           "simulate_dm", "EFFECTS", "STEP"]
