"""Forward predictions of maximal isometric moments for parameter sets and subjects."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .architecture import theoretical_leg
from .errors import ConvergenceError, InputError
from .leg import Leg, ModelOptions, Task, isometric_moments, load_leg

#: Range over which each joint's moment--angle curve is drawn, deg (myocal convention).
CURVE_RANGE_DEG = {"hip": (-30.0, 120.0), "knee": (0.0, 120.0), "ankle": (-40.0, 30.0)}
BUILTIN_PARAMETER_SETS = ("published", "theoretical")


def parameter_set(name_or_path: str) -> tuple[str, Leg]:
    """``published`` (gait2dc), ``theoretical`` (widths 0.54) or a leg TOML file."""
    if name_or_path == "published":
        return "published", load_leg()
    if name_or_path == "theoretical":
        return "theoretical", theoretical_leg(load_leg())
    from pathlib import Path

    path = Path(name_or_path)
    if not path.is_file():
        raise InputError(path, f"no such parameter file; expected {' or '.join(BUILTIN_PARAMETER_SETS)} or a leg TOML file")
    return path.stem, load_leg(path)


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
        moment = task.direction * leg.muscles[i].path.moment_arms[task.joint_index] * prediction.force_N[:, i]
    return H, K, moment.reshape(H.shape)


def muscle_moment_at(leg: Leg, task: Task, muscle: str, posture_deg, options: ModelOptions) -> float:
    """Moment (N m, task direction) contributed by one muscle during a maximal ``task`` effort."""
    prediction = isometric_moments(leg, task, np.radians(np.atleast_2d(posture_deg)), options)
    i = leg.index(muscle)
    r = leg.muscles[i].path.moment_arms[task.joint_index]
    return float(task.direction * r * prediction.force_N[0, i])


__all__ = ["parameter_set", "predict_subject", "task_curve", "hip_extension_map", "muscle_moment_at"]
