"""Constant-velocity stretch experiments (Herzog & Leonard 2002, cat soleus): trials and simulation.

A trial CSV has the columns ``time_s,length_change_mm,force_N`` (length change relative to the
short position).  The muscle--tendon length is ``L_short + length_change``; ``L_short`` (the
absolute length at the short position) is unknown and is a model parameter.  The recorded
force is used only to detect the stimulation's on/off times and to score a simulation.

Both models are integrated with the implicit (backward) Euler method, each step solved by
Newton's method inside CasADi (``rootfinder``) and the steps chained with ``mapaccum``: the
Hill model's state equation is implicit (``f(x, xdot, u) = 0``) and both models are stiff.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

from .errors import InputError
from .fileio import read_user_text
from .muscle import hill
from .muscle.crossbridge import DMParameters, dm_rates
from .muscle.force_length import ForceLengthShape
from .muscle.hill import HILL_PARAMETERS, HillParameters

TRIAL_COLUMNS = ("time_s", "length_change_mm", "force_N")


@dataclass
class Trial:
    name: str
    path: Path
    time_s: np.ndarray
    length_change_m: np.ndarray
    force_N: np.ndarray
    stim_on_s: float
    stim_off_s: float

    def stimulation(self, t):
        return ((t >= self.stim_on_s) & (t < self.stim_off_s)).astype(float)


def detect_stimulation(time_s, force_N, path="trial", length_m=None) -> tuple[float, float]:
    """On/off times of the stimulation from the recorded force.

    On: the first sample 10 % of the way from the resting force to the peak (minus
    one sample). Off: the start of the steepest fall of the (5-sample smoothed)
    force after the peak.  A trial whose force never rises clearly above rest, or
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
    on_i = int(np.argmax(f > rest + 0.1 * local_rise))
    end = f.size - 2
    if length_m is not None:
        jumps = np.flatnonzero(np.abs(np.diff(length_m)) > 2e-3)  # a recording restarted in the file
        jumps = jumps[jumps > peak_i]
        if jumps.size:
            end = int(jumps[0]) - 2
    after = slice(peak_i, max(end, peak_i + 1))
    off_i = peak_i + int(np.argmin(slope[after]))
    # back up to where the fall starts
    while off_i > peak_i and slope[off_i - 1] < 0.25 * slope[off_i]:
        off_i -= 1
    if off_i <= on_i:
        raise InputError(path, "no stimulation found: could not locate the end of the contraction")
    return float(time_s[max(on_i - 1, 0)]), float(time_s[off_i])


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
    on, off = detect_stimulation(t, force, path, dl) if stim_on_s is None or stim_off_s is None else (stim_on_s, stim_off_s)
    return Trial(path.stem, path, t, dl, force, float(on if stim_on_s is None else stim_on_s),
                 float(off if stim_off_s is None else stim_off_s))


# ---------------------------------------------------------------------------
# simulation
# ---------------------------------------------------------------------------

#: Integration step, s (the recordings are at 100 Hz; the force transient lasts ~20 ms).
STEP = 0.002


def _grid(trial: Trial, step=STEP):
    t = np.arange(trial.time_s[0], trial.time_s[-1] + 1e-12, step)
    lengths = np.interp(t, trial.time_s, trial.length_change_m)
    return t, lengths


def hill_stepper(shape=ForceLengthShape.GAUSSIAN, step=STEP) -> ca.Function:
    """One backward-Euler step of the implicit Hill state equation, as a Function of (x, u, lm, p)."""
    f = hill.state_function(shape, True)
    x = ca.SX.sym("x", 2)
    xdot = ca.SX.sym("xdot", 2)
    u = ca.SX.sym("u")
    lm = ca.SX.sym("lm")
    p = ca.SX.sym("p", len(HILL_PARAMETERS))
    residual = f(x + step * xdot, xdot, u, p, lm)[0]
    G = ca.Function("G", [xdot, x, u, lm, p], [residual])
    solve = ca.rootfinder("hill_step_solve", "newton", G, {"abstol": 1e-12, "max_iter": 50, "error_on_fail": False})
    X = ca.MX.sym("x", 2)
    U, LM, PP = ca.MX.sym("u"), ca.MX.sym("lm"), ca.MX.sym("p", len(HILL_PARAMETERS))
    XD = solve(ca.MX.zeros(2), X, U, LM, PP)
    x_next = X + step * XD
    force = f(x_next, XD, U, PP, LM)[1]
    return ca.Function("hill_step", [X, U, LM, PP], [x_next, force], ["x", "u", "lm", "p"], ["x_next", "force"])


def dm_stepper(step=STEP) -> ca.Function:
    """One backward-Euler step of the DM model, as a Function of (x, stim, lmt, vmt, p)."""
    n_p = len(DMParameters().to_vector())
    x = ca.SX.sym("x", 5)
    xdot = ca.SX.sym("xdot", 5)
    stim, lmt, vmt = ca.SX.sym("stim"), ca.SX.sym("lmt"), ca.SX.sym("vmt")
    p = ca.SX.sym("p", n_p)
    rates, _ = dm_rates(x + step * xdot, stim, lmt, vmt, p)
    G = ca.Function("G", [xdot, x, stim, lmt, vmt, p], [xdot - rates])
    solve = ca.rootfinder("dm_step_solve", "newton", G, {"abstol": 1e-10, "max_iter": 50, "error_on_fail": False})
    X = ca.MX.sym("x", 5)
    S, L, V, P = ca.MX.sym("stim"), ca.MX.sym("lmt"), ca.MX.sym("vmt"), ca.MX.sym("p", n_p)
    XD = solve(ca.MX.zeros(5), X, S, L, V, P)
    x_next = X + step * XD
    _, force = dm_rates(x_next, S, L, V, P)
    return ca.Function("dm_step", [X, S, L, V, P], [x_next, force], ["x", "stim", "lmt", "vmt", "p"],
                       ["x_next", "force"])


def simulate_hill(trial: Trial, params: HillParameters, short_length_m: float, step=STEP,
                  shape=ForceLengthShape.GAUSSIAN):
    """Force (N) of the Hill model at the trial's time points."""
    from .equilibrium import solve_isometric

    t, dl = _grid(trial, step)
    lm = short_length_m + dl
    u = trial.stimulation(t)
    eq = solve_isometric(hill.isometric_function(shape, True), [0.0], [lm[0]], params.to_vector())
    x0 = np.array([0.0, eq.fiber_length[0]])
    sim = hill_stepper(shape, step).mapaccum(t.size - 1)
    xs, forces = sim(x0, u[None, 1:], lm[None, 1:], params.to_vector())
    force = np.concatenate([[eq.force[0]], np.asarray(forces).ravel()])
    return np.interp(trial.time_s, t, force)


def simulate_dm(trial: Trial, params: DMParameters, short_length_m: float, step=STEP):
    """Force (N) of the DM model at the trial's time points."""
    t, dl = _grid(trial, step)
    lmt = short_length_m + dl
    vmt = np.gradient(lmt, t)
    stim = trial.stimulation(t)
    p = params.to_vector()
    # resting state: no bridges; muscle length where the tendon balances the PEE
    lm_rest = _dm_rest_length(params, lmt[0])
    x0 = np.array([0.0, 0.0, 0.0, 0.0, lm_rest])
    sim = dm_stepper(step).mapaccum(t.size - 1)
    xs, forces = sim(x0, stim[None, 1:], lmt[None, 1:], vmt[None, 1:], p)
    _, f0 = dm_rates(ca.DM(x0), 0.0, lmt[0], 0.0, ca.DM(p))
    force = np.concatenate([[float(f0)], np.asarray(forces).ravel()])
    return np.interp(trial.time_s, t, force)


def _dm_rest_length(params: DMParameters, lmt: float) -> float:
    from scipy.optimize import brentq

    def balance(lm):
        _, ft = dm_rates(ca.DM([0, 0, 0, 0, lm]), 0.0, lmt, 0.0, ca.DM(params.to_vector()))
        y = max(lm / params.optimal_fiber_length - params.pee_slack_length, 0.0)
        return float(ft) - params.max_isometric_force * params.pee_stiffness * y * y

    return brentq(balance, 1e-4, lmt - 1e-6)


__all__ = ["Trial", "load_trial", "detect_stimulation", "simulate_hill", "simulate_dm"]
