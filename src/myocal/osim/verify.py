"""Maximal isometric moments of an exported model, by OpenSim and by myocal: ``myocal osim verify``.

On the subjects' posture grid, for each of the six tasks: the task's agonists at activation 1,
every other muscle at the lowest activation the OpenSim class accepts
(:data:`~myocal.osim.export.MIN_ACTIVATION`), and myocal evaluated at exactly the same
activations.  OpenSim equilibrates the muscles (``Model.equilibrateMuscles``) and the moment is
the sum of tendon force times moment arm about the task's joint; myocal solves its own
isometric equilibria.  A point where OpenSim's equilibrium fails is counted and left out of the
comparison.

Where the difference comes from is estimated point by point, to first order: each muscle's
force difference if only its curves differed, at myocal's equilibrium fibre length
(active: ``a Fmax |dFL|``, passive: ``Fmax |dFPE|``, tendon: the SEE force change that the
strain difference makes through the fibre's force--length slope), times its moment arm.  The
report states that estimate beside the measured difference.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..body.leg import TASKS, ModelOptions, isometric_function
from ..errors import InputError
from ..isometric.moments import equilibrium
from ..isometric.subjects import load_subjects
from . import run
from ..muscle.force_length import ForceLengthShape
from .export import MIN_ACTIVATION, export_source, load_export, myocal_active, params_identity

#: normalised fibre lengths within which the curve mappings are compared (export.py fits there)
FIBER_DOMAIN = (0.4, 1.8)


def _points(subject_dirs):
    """Every (task, posture) of the subjects' isometric data, each posture once per task."""
    subjects = load_subjects(subject_dirs)
    points = {t: [] for t in TASKS}
    for s in subjects:
        for task, q in zip(s.data.tasks, s.data.postures_rad):
            points[task].append(tuple(np.round(q, 12)))
    return {t: np.array(sorted(set(v))) for t, v in points.items() if v}, [s.id for s in subjects]


def _myocal_moments(leg, options, activations, postures):
    """myocal's moments (N, 3), forces (N, n) and fibre lengths at the given activations (N, n)."""
    n = len(leg.muscles)
    eq = equilibrium(leg, activations, postures, options)  # activations (N, n): one row per posture
    lce = eq.fiber_length.reshape(postures.shape[0], n)
    converged = eq.converged.reshape(postures.shape[0], n).all(axis=1)
    fn = isometric_function(n, options, leg.polynomial_paths())
    out = fn(lce.T, activations.T, np.repeat(leg.parameter_vector()[:, None], postures.shape[0], axis=1), postures.T)
    return np.asarray(out[2]).T, np.asarray(out[1]).T, lce, converged


def verify(model_path, params: str, subject_dirs, command: str = "") -> tuple[dict, list]:
    """Compare the exported model with myocal: the ``osim_verify.json`` record and, per task, the rows
    ``(task, postures, myocal moment, OpenSim moment, compared)`` for its figure."""
    model_path = Path(model_path)
    if not model_path.is_file():
        raise InputError(model_path, "no such OpenSim model (write it with `myocal osim export`)")
    exported = load_export(model_path)
    kind = exported["muscle_model"]
    given = params_identity(params)
    if given["params"] != exported["params"] or given["params_sha256"] != exported["params_sha256"]:
        raise InputError("--params", f"{params} is not what {model_path} was exported from ({exported['params']}"
                                     f"{', a different file content' if given['params'] == exported['params'] else ''})")
    options = ModelOptions(ForceLengthShape(exported["options"]["force_length"]),
                           bool(exported["options"]["parallel_elastic"]))
    source = export_source(params, exported.get("subject"), exported.get("body_mass_kg"), options)
    leg, options = source.leg, source.options
    mismatch = [m["muscle"] for m, leg_m in zip(exported["muscles"], leg.muscles) if m["muscle"] != leg_m.name]
    if mismatch or len(exported["muscles"]) != len(leg.muscles):
        raise InputError(model_path, f"the exported muscles do not match the leg of {params}")
    points, subject_ids = _points(subject_dirs)
    low = MIN_ACTIVATION[kind]
    tasks, postures, activations = [], [], []
    for task, qs in points.items():
        a = np.full(len(leg.muscles), low)
        a[list(leg.agonists(task))] = 1.0
        tasks += [task] * len(qs)
        postures.append(qs)
        activations.append(np.tile(a, (len(qs), 1)))
    postures, activations = np.vstack(postures), np.vstack(activations)
    response = run("moments", {"model": str(model_path.resolve()), "postures_rad": postures.tolist(),
                               "activations": activations.tolist(),
                               "coordinates": exported["coordinates"]["names"]})
    if response["muscles"] != [m.name for m in leg.muscles]:
        raise InputError(model_path, f"its muscles {response['muscles']} are not the leg's {list(leg.muscle_names)}")
    if set(response["classes"]) != {exported["opensim_class"]}:
        raise InputError(model_path, f"its muscles are {sorted(set(response['classes']))}, export.json says "
                                     f"{exported['opensim_class']}")
    forces_osim = np.array(response["tendon_force_N"], float)
    arms_osim = np.array(response["moment_arm_m"], float)  # (N, n, 3)
    moments_osim = np.einsum("ki,kij->kj", forces_osim, arms_osim)
    moments_my, forces_my, lce, converged = _myocal_moments(leg, options, activations, postures)
    failed = {f["point"] for f in response["failed"]}
    estimate = _first_order_estimate(exported, leg, options, activations, lce, postures)
    per_task, rows = {}, []
    for task in points:
        idx = np.array([k for k, t in enumerate(tasks) if t is task])
        j = task.joint_index
        ok = np.array([k not in failed and converged[k] for k in idx])
        my = task.direction * moments_my[idx, j]
        os_ = task.direction * moments_osim[idx, j]
        # points where myocal's own equilibrium failed (a slack pennated muscle) are left out like OpenSim's
        peak = float(np.max(np.abs(my[converged[idx]]))) if converged[idx].any() else 0.0
        diff = np.abs(os_ - my)[ok]
        est = np.nan_to_num(estimate[idx, j][ok], nan=np.inf)
        # points where a muscle that carries force sits at a fibre length outside 0.4..1.8 Lceopt in
        # myocal: there the classes' own limits (minimum fibre length, curve ends) take over
        loaded = forces_my[idx] > 0.01 * np.array([m.parameters.max_isometric_force for m in leg.muscles])
        spans = np.array([m.spans(j) for m in leg.muscles])
        outside = (((lce[idx] < FIBER_DOMAIN[0]) | (lce[idx] > FIBER_DOMAIN[1])) & loaded & spans).any(axis=1)
        inside = ~outside[ok]
        per_task[task.value] = {
            "points": int(idx.size), "compared": int(ok.sum()),
            "opensim_equilibrium_failures": int(sum(k in failed for k in idx)),
            "myocal_equilibrium_failures": int((~converged[idx]).sum()),
            "peak_moment_Nm": peak,
            "max_diff_Nm": float(diff.max()) if diff.size else None,
            "max_diff_pct_of_peak": float(100 * diff.max() / peak) if diff.size and peak > 0 else None,
            "rms_diff_Nm": float(np.sqrt(np.mean(diff ** 2))) if diff.size else None,
            "expected_max_diff_pct_of_peak": float(100 * est.max() / peak) if est.size and peak > 0
            and np.isfinite(est.max()) else None,
            "points_outside_fiber_domain": int(outside.sum()),
            "max_diff_pct_of_peak_in_domain": float(100 * diff[inside].max() / peak) if inside.any() and peak > 0
            else None,
        }
        rows.append((task, postures[idx], my, os_, ok))
    worst = max((v["max_diff_pct_of_peak"] or 0.0) for v in per_task.values())
    worst_in_domain = max((v["max_diff_pct_of_peak_in_domain"] or 0.0) for v in per_task.values())
    record = {"command": command, "model": str(model_path), "params": params, "muscle_model": kind,
              "opensim_class": exported["opensim_class"], "subjects": subject_ids,
              "activations": {"agonists": 1.0, "others": low,
                              "note": "myocal evaluated at exactly these activations"},
              "tasks": per_task, "max_diff_pct_of_peak": worst, "max_diff_pct_of_peak_in_domain": worst_in_domain,
              "opensim_equilibrium_failures": len(failed), "points": int(postures.shape[0]),
              "failed_points": response["failed"][:50],
              "explanation": "expected_max_diff_pct_of_peak: first-order effect of the curve mappings alone "
                             "(export.json residuals) at myocal's equilibria; points_outside_fiber_domain: points "
                             "where a loaded muscle spanning the joint has a myocal fibre length outside "
                             f"{FIBER_DOMAIN[0]}..{FIBER_DOMAIN[1]} Lceopt, where the classes' own limits "
                             "(minimum fibre length, curve ends) decide instead of the mapped curves"}
    record.update(verdict(record, str(model_path)))
    return record, rows


def verdict(record: dict, model: str) -> dict:
    """``passed``, ``problems`` and ``warnings`` of a verification record.

    Failed: no point compared at all (every equilibrium failed), or a task whose difference where every
    loaded fibre is inside the curves' domain exceeds the first-order effect of the export's curve
    mappings (``expected_max_diff_pct_of_peak``), the bound the classes are tested against.  Warned:
    OpenSim equilibria that failed (those points are not compared), tasks with no compared point."""
    tasks = record["tasks"]
    compared = sum(e["compared"] for e in tasks.values())
    problems, warnings = [], []
    if compared == 0:
        problems.append(f"no point was compared: every one of the {record['points']} OpenSim equilibria failed")
    for task, e in tasks.items():
        inside, bound = e.get("max_diff_pct_of_peak_in_domain"), e.get("expected_max_diff_pct_of_peak")
        if inside is not None and bound is not None and inside > bound:
            problems.append(f"{task}: {inside:.2f} % of the task's peak where every loaded fibre is in the "
                            f"curves' domain, above the {bound:.2f} % the curve mappings explain")
        if e["points"] and not e["compared"] and compared:
            warnings.append({"code": "osim_task_not_compared", "file": model, "message":
                             f"{task}: none of its {e['points']} points was compared (OpenSim's equilibrium failed "
                             "at each): the model is not verified there"})
    if record["opensim_equilibrium_failures"] and compared:
        warnings.append({"code": "osim_equilibrium_failures", "file": model, "message":
                         f"OpenSim's equilibrium failed at {record['opensim_equilibrium_failures']} of "
                         f"{record['points']} points (not compared): a simulation in OpenSim will fail there too "
                         "(narrow force-length curves or slack tendons at those postures)"})
    return {"passed": not problems, "problems": problems, "warnings": warnings}


def _first_order_estimate(exported, leg, options, activations, lce, postures):
    """(N, 3) first-order moment difference the curve mappings alone would make (see the module)."""
    est = np.zeros((lce.shape[0], 3))
    for i, (m, entry) in enumerate(zip(leg.muscles, exported["muscles"])):
        p = m.parameters
        active_residual = (entry["active_force_length"].get("residual_Fmax") or {}).get("max_abs_Fmax", 0.0)
        passive = entry["passive_force_length"].get("residual_Fmax") or {}
        tendon = entry["tendon_force_length"].get("residual") or {}
        d_strain = tendon.get("max_abs_strain", 0.0)
        # a strain error moves the fibre by d_strain * slack / Lceopt: through the active curve's slope
        slope = np.abs(np.gradient(myocal_active(np.linspace(0.3, 2.0, 341), p.fiber_width, options.force_length),
                                   np.linspace(0.3, 2.0, 341)))
        local = np.interp(lce[:, i], np.linspace(0.3, 2.0, 341), slope)
        dF = p.max_isometric_force * (activations[:, i] * (active_residual + local * d_strain * p.tendon_slack_length
                                                             / p.optimal_fiber_length)
                                      + passive.get("max_abs_Fmax", 0.0))
        est += dF[:, None] * np.abs(m.path.arms(postures))  # the arms at each posture (anatomical paths vary)
    return est


__all__ = ["verify"]
