"""Forward model of maximal isometric joint moments: equilibria of the leg at given postures.

Every muscle's isometric equilibrium is solved by :func:`myocal.numerics.equilibrium.solve_isometric`
(bracketed, safeguarded Newton); the moments follow from the leg's isometric function.
Subjects are predicted with the leg scaled to their height.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..body.leg import Leg, ModelOptions, Task, isometric_function
from ..errors import ConvergenceError
from ..muscle import hill
from ..numerics.equilibrium import EquilibriumResult, solve_isometric

#: Range over which each joint's moment--angle curve is drawn, deg (myocal convention).
CURVE_RANGE_DEG = {"hip": (-30.0, 120.0), "knee": (0.0, 120.0), "ankle": (-40.0, 30.0)}


@dataclass
class MomentPrediction:
    """Maximal isometric moments of one task at a batch of postures."""

    task: Task
    postures_rad: np.ndarray  #: (N, 3)
    moment_Nm: np.ndarray  #: (N,), positive in the task's direction
    fiber_length: np.ndarray  #: (N, n) normalised CE lengths at equilibrium
    force_N: np.ndarray  #: (N, n) muscle forces
    converged: np.ndarray  #: (N,) every muscle's equilibrium solved


def equilibrium(leg: Leg, activations, postures_rad, options: ModelOptions = ModelOptions()) -> EquilibriumResult:
    """Isometric equilibria of all muscles at (N, 3) postures; arrays are (N, n) flattened row-major."""
    q = np.atleast_2d(np.asarray(postures_rad, dtype=float))
    n = len(leg.muscles)
    lm = leg.muscle_tendon_lengths(q).ravel()
    a = np.broadcast_to(np.asarray(activations, dtype=float), (q.shape[0], n)).ravel()
    P = np.tile(np.stack([m.parameters.to_vector() for m in leg.muscles], axis=1), (1, q.shape[0]))
    fn = hill.isometric_function(options.force_length, options.parallel_elastic)
    return solve_isometric(fn, a, lm, P)


def isometric_moments(leg: Leg, task: Task, postures_rad, options: ModelOptions = ModelOptions()) -> MomentPrediction:
    """Maximal isometric moment of ``task`` at each posture (agonists a = 1, others a = 0)."""
    q = np.atleast_2d(np.asarray(postures_rad, dtype=float))
    n = len(leg.muscles)
    a = leg.activations(task)
    eq = equilibrium(leg, a, q, options)
    lce = eq.fiber_length.reshape(q.shape[0], n)
    fn = isometric_function(n, options, leg.polynomial_paths())
    out = fn(lce.T, np.repeat(a[:, None], q.shape[0], axis=1),
             np.repeat(leg.parameter_vector()[:, None], q.shape[0], axis=1), q.T)
    moment = task.direction * np.asarray(out[2])[task.joint_index, :]
    converged = eq.converged.reshape(q.shape[0], n).all(axis=1)
    return MomentPrediction(task, q, moment, lce, np.asarray(out[1]).T, converged)


def checked_moments(leg: Leg, task: Task, postures_rad, options: ModelOptions) -> np.ndarray:
    """Moments, raising :class:`ConvergenceError` if any equilibrium failed."""
    prediction = isometric_moments(leg, task, postures_rad, options)
    if not prediction.converged.all():
        bad = np.flatnonzero(~prediction.converged)
        raise ConvergenceError(f"isometric equilibrium failed at {bad.size} of {len(prediction.converged)} "
                               f"postures for {task.value} (first: {np.degrees(prediction.postures_rad[bad[0]])} deg)")
    return prediction.moment_Nm


@dataclass
class SubjectPrediction:
    subject_id: str
    tasks: tuple[Task, ...]
    angles_deg: np.ndarray
    measured_Nm: np.ndarray
    predicted_Nm: np.ndarray

    def rms_Nm(self, task: Task | None = None) -> float:
        mask = np.ones(len(self.tasks), bool) if task is None else np.array([t is task for t in self.tasks])
        if not mask.any():
            return float("nan")
        return float(np.sqrt(np.mean((self.predicted_Nm[mask] - self.measured_Nm[mask]) ** 2)))


def predict_subject(leg: Leg, subject, options: ModelOptions) -> SubjectPrediction:
    """Predict every data point of ``subject`` with ``leg`` scaled to the subject's height."""
    scaled = leg.scaled_to_height(subject.height_m)
    data = subject.data
    predicted = np.full(len(data), np.nan)
    for task in data.task_set:
        idx = np.array([t is task for t in data.tasks])
        predicted[idx] = checked_moments(scaled, task, data.postures_rad[idx], options)
    return SubjectPrediction(subject.id, data.tasks, data.angles_deg, data.moment_Nm, predicted)


def task_curve(leg: Leg, task: Task, other_joints_deg, options: ModelOptions, n: int = 61):
    """Moment--angle curve of ``task``: its joint swept over :data:`CURVE_RANGE_DEG`."""
    lo, hi = CURVE_RANGE_DEG[task.value.split("_")[0]]
    angles = np.linspace(lo, hi, n)
    postures = np.tile(np.asarray(other_joints_deg, dtype=float), (n, 1))
    postures[:, task.joint_index] = angles
    return angles, checked_moments(leg, task, np.radians(postures), options)


def hip_extension_map(leg: Leg, options: ModelOptions, hip_deg=(-20.0, 100.0), knee_deg=(0.0, 120.0),
                      ankle_deg: float = 0.0, n: int = 41, muscle: str | None = None):
    """Hip extension moment on a hip x knee grid (van den Bogert et al. 1998, Fig. 3).

    With ``muscle`` given, only that muscle's contribution (e.g. the hamstrings).
    Returns the hip and knee grids (deg) and the moment (N m).
    """
    hip = np.linspace(*hip_deg, n)
    knee = np.linspace(*knee_deg, n)
    H, K = np.meshgrid(hip, knee)
    postures = np.radians(np.column_stack([H.ravel(), K.ravel(), np.full(H.size, ankle_deg)]))
    task = Task.HIP_EXTENSION
    prediction = isometric_moments(leg, task, postures, options)
    if not prediction.converged.all():
        raise ConvergenceError("isometric equilibrium failed on the hip x knee grid")
    if muscle is None:
        moment = prediction.moment_Nm
    else:
        i = leg.index(muscle)
        arms = leg.muscles[i].path.arms(prediction.postures_rad)[:, task.joint_index]
        moment = task.direction * arms * prediction.force_N[:, i]
    return H, K, moment.reshape(H.shape)


def muscle_moment_at(leg: Leg, task: Task, muscle: str, posture_deg, options: ModelOptions) -> float:
    """Moment (N m, task direction) contributed by one muscle during a maximal ``task`` effort."""
    prediction = isometric_moments(leg, task, np.radians(np.atleast_2d(posture_deg)), options)
    i = leg.index(muscle)
    r = leg.muscles[i].path.arms(prediction.postures_rad)[0, task.joint_index]
    return float(task.direction * r * prediction.force_N[0, i])


__all__ = ["MomentPrediction", "equilibrium", "isometric_moments", "checked_moments", "predict_subject",
           "task_curve", "hip_extension_map", "muscle_moment_at", "SubjectPrediction"]
