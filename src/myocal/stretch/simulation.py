"""Simulation of a stretch trial with any registered muscle model.

The trial's (low-pass filtered) length change drives the muscle--tendon length
``L_short + length_change`` and its stimulation times the excitation (0 or 1); the model's
implicit state equation is integrated with backward Euler (:mod:`myocal.numerics.integration`)
on a grid of step :data:`STEP` from the trial's first sample, and the force is interpolated
linearly to the recorded samples.  The calibration (:mod:`myocal.stretch.calibration`)
imposes the very same discrete equations as constraints, so a fitted model simulates exactly
as it was fitted.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from ..errors import ConvergenceError, InputError
from ..muscle import crossbridge, hill
from ..muscle.model import MuscleModel, model_for
from ..numerics.integration import integrate
from .trials import Trial, filtered_length

#: Integration step, s: the recordings are at 100 Hz and the force transient at the start
#: of a fast stretch lasts ~20 ms; the calibration uses the same step.
STEP = 0.005


def simulation_grid(trial: Trial, step: float = STEP):
    """Time grid of a simulation (from the trial's first sample, step ``step``), length change, stimulation.

    The length change is the recorded one after :func:`~myocal.stretch.trials.filtered_length`.
    """
    n = int(np.floor((trial.time_s[-1] - trial.time_s[0]) / step + 1e-9))
    t = trial.time_s[0] + step * np.arange(n + 1)
    return t, np.interp(t, trial.time_s, filtered_length(trial)), trial.stimulation(t)


def simulate(model: MuscleModel, p, trial: Trial, short_length_m: float, step: float = STEP,
             states: bool = False):
    """Force (N) of ``model`` with parameters ``p`` at the trial's time points.

    With ``states=True`` returns ``(force, t_grid, states_grid, force_grid)``: also the
    simulation grid, the states on it (n_states x grid) and the force on it.  Raises
    :class:`ConvergenceError` if a step does not converge.
    """
    t, dl, u = simulation_grid(trial, step)
    try:
        x, force = integrate(model, p, u, short_length_m + dl, step)
    except ConvergenceError as exc:
        raise ConvergenceError(f"{trial.name}: {exc}") from None
    out = np.interp(trial.time_s, t, force)
    return (out, t, x, force) if states else out


def simulate_hill(trial: Trial, params, short_length_m: float, step=STEP):
    """Force (N) of the Hill model (``params``: :class:`~myocal.muscle.hill.HillParameters`)."""
    return simulate(hill.MODEL, params.to_vector(), trial, short_length_m, step)


def simulate_dm(trial: Trial, params, short_length_m: float, step=STEP):
    """Force (N) of the DM model (``params``: :class:`~myocal.muscle.crossbridge.DMParameters`)."""
    return simulate(crossbridge.MODEL, params.to_vector(), trial, short_length_m, step)


@dataclass
class StretchModel:
    """A calibrated (or candidate) stretch model: which model, its parameters, the short length."""

    kind: str  #: the model family as in files: ``hill``, ``dm`` (:attr:`MuscleModel.family`)
    parameters: dict  #: every model parameter (physical, SI), by name
    short_length_m: float  #: absolute muscle--tendon length at the short position
    element: str | None = None  #: an element added to the family's model (e.g. "titin"); ``effect`` before 0.3
    step_s: float = STEP  #: integration step the model was calibrated with

    @property
    def effect(self) -> str | None:
        """The 0.2 name of :attr:`element` (kept for one release; it goes in 0.4)."""
        warnings.warn("StretchModel.effect is now StretchModel.element (0.3); the old name goes in 0.4",
                      DeprecationWarning, stacklevel=2)
        return self.element

    @property
    def model(self) -> MuscleModel:
        try:
            return model_for(self.kind, self.element)
        except KeyError as exc:
            raise InputError("model", exc.args[0]) from None

    @property
    def label(self) -> str:
        return self.model.name

    def vector(self) -> np.ndarray:
        try:
            return self.model.parameter_vector(self.parameters)
        except KeyError as exc:
            raise InputError("parameters", exc.args[0]) from None

    def simulate(self, trial: Trial, states: bool = False):
        """Force (N) at the trial's time points (see :func:`simulate`)."""
        return simulate(self.model, self.vector(), trial, self.short_length_m, self.step_s, states)


def model_label(model: StretchModel) -> str:
    return model.label


__all__ = ["STEP", "simulation_grid", "simulate", "simulate_hill", "simulate_dm", "StretchModel", "model_label"]
