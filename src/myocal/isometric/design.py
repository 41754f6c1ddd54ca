"""Experiment design: the postures that would most shrink the parameter uncertainty.

Given a problem, its subjects and a fit, every candidate posture (a task, and the three
joint angles within the task's reachable range) is scored by the information that
measuring it on every subject would add about the free parameters, evaluated at the
fitted values: ``F = F_data + sum_candidates G^T G``, with ``G`` the sensitivities
d(moment)/d(z) of that posture for each subject divided by the noise SD expected there
(``z = parameter / scale``).  The design is D-optimal (it maximises ``log det F``, i.e.
minimises the volume of the confidence ellipsoid; Atkinson, Donev & Tobias 2007,
*Optimum Experimental Designs*, ch. 9-11), chosen greedily one posture at a time with
the matrix determinant lemma ``log det(F + G^T G) = log det F + log det(I + G F^-1 G^T)``.
Numerics only: the sensitivities come from the identification NLP itself.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from ..body.leg import ANGLE_COLUMNS, TASKS, Task
from ..body.parameter_sets import fit_warnings
from ..errors import InputError
from ..fileio import finite_number, read_user_json
from .nlp import compiled, equilibrium_start
from .resolution import Identification, noise_sd_Nm
from .solve import total_jacobian
from .subjects import IsometricData, subject_digest

#: Range of each joint a dynamometer can hold it at in a maximal isometric effort, deg.
REACHABLE_DEG = {"hip": (-20.0, 90.0), "knee": (0.0, 110.0), "ankle": (-30.0, 25.0)}
#: Postures of the other joints offered for each task's joint, deg.
OTHER_DEG = {"hip": {"knee_flexion_deg": (0.0, 45.0, 90.0), "ankle_dorsiflexion_deg": (0.0,)},
             "knee": {"hip_flexion_deg": (0.0, 45.0, 90.0), "ankle_dorsiflexion_deg": (0.0,)},
             "ankle": {"hip_flexion_deg": (0.0, 45.0, 90.0), "knee_flexion_deg": (0.0, 45.0, 90.0)}}
STEP_DEG = 10.0
_Z95 = 1.959963984540054


def candidate_postures(tasks=None, step_deg: float = STEP_DEG) -> list[tuple[Task, np.ndarray]]:
    """Every (task, posture in deg) of the candidate grid: the task's joint every ``step_deg`` over its
    reachable range, the other joints on :data:`OTHER_DEG`."""
    out = []
    for task in tasks or TASKS:
        joint = task.value.split("_")[0]
        lo, hi = REACHABLE_DEG[joint]
        sweep = np.arange(lo, hi + 1e-9, step_deg)
        others = OTHER_DEG[joint]
        names = list(others)
        grids = np.meshgrid(sweep, *[np.asarray(others[n], float) for n in names], indexing="ij")
        columns = {task.angle_column: grids[0].ravel(), **{n: g.ravel() for n, g in zip(names, grids[1:])}}
        for row in np.column_stack([columns[c] for c in ANGLE_COLUMNS]):
            out.append((task, row))
    return out


def fitted_values(fit_path: Path, ident: Identification, doc: dict | None = None) -> dict:
    """The fitted value of every free parameter of ``ident`` from a fit.json, by label; the fit must be a
    converged fit of the same model and free parameters."""
    doc = read_user_json(fit_path, "fit result") if doc is None else doc
    try:
        labels = [p["label"] for p in doc["parameters"]]
        values = {p["label"]: p["value"] for p in doc["parameters"]}
    except (KeyError, TypeError):
        raise InputError(fit_path, "not a fit.json: expected a 'parameters' list with 'label' and 'value'") from None
    if len(labels) != len(values):
        raise InputError(fit_path, "a parameter label appears twice in 'parameters'")
    if doc.get("success") is not True:
        raise InputError(fit_path, "the fit did not converge (success is not true); design from a converged fit")
    missing = [f.label for f in ident.free if f.label not in values]
    extra = sorted(set(values) - {f.label for f in ident.free})
    if missing or extra:
        what = (f"no value for {', '.join(missing[:5])}{' ...' if len(missing) > 5 else ''}" if missing else
                f"other free parameters ({', '.join(extra[:5])}{' ...' if len(extra) > 5 else ''})")
        raise InputError(fit_path, f"the fit has {what}: it is not a fit of this problem")
    model = doc.get("model") if isinstance(doc.get("model"), dict) else {}
    spec = ident.spec
    for key, mine in (("force_length", spec.options.force_length.value),
                      ("parallel_elastic", spec.options.parallel_elastic)):
        if model.get(key) != mine:
            raise InputError(fit_path, f"the fit's model has {key} = {model.get(key)!r}, the problem {mine!r}: it is "
                                       "not a fit of this problem")
    for f in ident.free:
        v = values[f.label]
        if not finite_number(v):
            raise InputError(fit_path, f"parameter {f.label}: expected a finite number, found {v!r}")
        slack = 1e-6 * max(1.0, abs(f.lower), abs(f.upper))  # Ipopt relaxes bounds by 1e-8 relative
        if not f.lower - slack <= v <= f.upper + slack:
            raise InputError(fit_path, f"parameter {f.label} = {v:g} lies outside the problem's bounds "
                                       f"{f.lower:g}..{f.upper:g}")
    return {f.label: float(values[f.label]) for f in ident.free}


def _at(ident: Identification, values: dict) -> tuple[Identification, np.ndarray]:
    """``ident`` with its starts at ``values`` and the NLP point ``[z; lce]`` there."""
    free = [replace(f, start=float(np.clip(values[f.label], f.lower, f.upper))) for f in ident.free]
    moved = replace(ident, free=free)
    asm = compiled(moved)
    x = equilibrium_start(moved, asm, np.array([f.start / f.scale for f in free]))
    if x is None:
        raise ValueError("no isometric equilibrium at the fitted parameters")
    return moved, x


def _sensitivities(ident: Identification, values: dict, postures) -> np.ndarray:
    """d(moment)/d(z) of every candidate posture for every subject: (subjects, candidates, free)."""
    spec = replace(ident.spec, weighting="none", noise_sd_Nm=None, noise_sd_relative=None, noise_sd_from_data=False)
    tasks = tuple(t for t, _ in postures)
    angles = np.array([q for _, q in postures])
    subjects = [replace(s, data=IsometricData(tasks, angles, np.ones(len(tasks)))) for s in ident.subjects]
    probe, x = _at(replace(ident, spec=spec, subjects=subjects), values)
    J, _ = total_jacobian(compiled(probe), x, probe.free)  # weights 1: d moment / d parameter
    J = J * np.array([f.scale for f in probe.free])[None, :]
    return J.reshape(len(subjects), len(postures), -1)


def _subject_rms(fit_path: Path, doc: dict, ident: Identification) -> dict:
    """Per subject, the fit's RMS per task (N m), checked: the noise of new points where none is declared."""
    subjects = doc.get("subjects")
    if ident.spec.noise_declared:
        return {}
    if not isinstance(subjects, dict):
        raise InputError(fit_path, "no 'subjects' table: the fit's residual per subject is needed as the noise of "
                                   "new points (or declare the noise in the problem)")
    out = {}
    for s in ident.subjects:
        entry = subjects.get(s.id)
        rms = entry.get("rms_Nm") if isinstance(entry, dict) else None
        if not isinstance(rms, dict) or not all(v is None or (finite_number(v) and v >= 0) for v in rms.values()):
            raise InputError(fit_path, f"subjects.{s.id}.rms_Nm: expected a table of RMS errors in N m per task")
        out[s.id] = rms
    return out


def _task_noise(ident: Identification, subject, fit_doc_rms: dict) -> tuple[dict, float]:
    """The noise SD of each of a subject's tasks and of the subject overall, N m: the declared noise
    of its points (RMS over the task's points); with no noise declared, the fit's RMS residual."""
    if ident.spec.noise_declared:
        own = noise_sd_Nm(subject, ident.spec)
        return ({t: float(np.sqrt(np.mean(own[[x is t for x in subject.data.tasks]] ** 2)))
                 for t in subject.data.task_set}, float(np.sqrt(np.mean(own ** 2))))
    rms = fit_doc_rms.get(subject.id, {})
    return {t: rms[t.value] for t in subject.data.task_set if rms.get(t.value)}, rms.get("all") or 1.0


def _expected_noise(ident: Identification, fit_doc_rms: dict, postures) -> np.ndarray:
    """The noise SD expected at each candidate for each subject, N m (:func:`_task_noise`; a task the
    subject was not measured in: the subject's overall value)."""
    sd = np.zeros((len(ident.subjects), len(postures)))
    for i, s in enumerate(ident.subjects):
        per_task, overall = _task_noise(ident, s, fit_doc_rms)
        sd[i] = [per_task.get(task, overall) for task, _ in postures]
    return sd


@dataclass
class Design:
    points: list  #: (task, posture deg) chosen, in the order chosen
    labels: list
    ci95_halfwidth_today: np.ndarray  #: physical units; nan where not identifiable today
    ci95_halfwidth_with_design: np.ndarray
    log_det_gain: float
    candidates: int
    noise: str
    identifiable_today: bool
    gains: list = field(default_factory=list)  #: log det gain of each chosen point
    at_bound: list = field(default_factory=list)  #: parameters at a bound in the fit: held there
    #: the fit's warnings that travel with its parameters (a fit that extrapolates)
    warnings: list = field(default_factory=list)


def _information_today(ident: Identification, values: dict, rms: dict) -> tuple[np.ndarray, str]:
    """The data's Fisher information at the fitted values in z units (priors included), and what it assumes.

    With a declared noise the NLP's errors are already divided by it.  Without, every point's
    sensitivity in N m is divided by the fit's RMS residual of its subject and task: the same
    noise model as the candidates' (:func:`_expected_noise`)."""
    if ident.spec.noise_declared:
        moved, x = _at(ident, values)
        J, _ = total_jacobian(compiled(moved), x, moved.free)
        sd, noise = 1.0, "declared in the problem"
    else:
        spec = replace(ident.spec, weighting="none")
        moved, x = _at(replace(ident, spec=spec), values)
        J, _ = total_jacobian(compiled(moved), x, moved.free)  # d moment / d parameter, N m
        sd = np.concatenate([[per_task.get(t, overall) for t in s.data.tasks]
                             for s in ident.subjects
                             for per_task, overall in [_task_noise(ident, s, rms)]])[:, None]
        noise = "the fit's RMS residual of each subject and task (no noise declared)"
    Jz = J * np.array([f.scale for f in moved.free])[None, :] / sd
    F = Jz.T @ Jz
    F += np.diag([f.prior_precision_z(f.start) for f in moved.free])
    return F, noise


def same_data(fit_path: Path, doc: dict, ident: Identification) -> None:
    """Refuse a fit made on other data than ``ident``'s subjects: a design computes the information of the
    data measured so far from the fit's parameters and residuals, which describe the fit's own subjects
    (fit.json records each subject's ``data_sha256``)."""
    recorded = doc.get("subjects") if isinstance(doc.get("subjects"), dict) else {}
    missing = [s.id for s in ident.subjects if s.id not in recorded]
    if missing:
        raise InputError(fit_path, f"was fitted on the subjects {', '.join(recorded) or '(none)'}, not on "
                                   f"{', '.join(missing)}: a design needs the fit of these subjects' data (give their "
                                   "fit, or --subjects the fit's own)")
    noise = doc.get("noise") if isinstance(doc.get("noise"), dict) else {}
    spec = ident.spec
    for key, mine in (("weighting", spec.weighting), ("noise_sd_Nm", spec.noise_sd_Nm),
                      ("noise_sd_relative", spec.noise_sd_relative)):
        if key in noise and noise[key] != mine:
            raise InputError(fit_path, f"was fitted with {key} = {noise[key]!r}, but {spec.path.name} declares "
                                       f"{mine!r}: the design weighs the data as the fit did; give the problem the "
                                       "fit was made with (its problem_resolved.toml)")
    fitted_priors = {q.get("label") for q in doc.get("parameters") or () if isinstance(q, dict) and q.get("prior")}
    declared_priors = {f.label for f in ident.free if f.has_prior}
    if fitted_priors != declared_priors:
        raise InputError(fit_path, f"was fitted with priors on {len(fitted_priors)} parameters, but "
                                   f"{spec.path.name} declares them on {len(declared_priors)}: priors are part of the "
                                   "information a design adds to; give the problem the fit was made with")
    changed = [s.id for s in ident.subjects if isinstance(recorded[s.id], dict)
               and recorded[s.id].get("data_sha256") not in (None, subject_digest(s))]
    if changed:
        raise InputError(fit_path, f"was fitted on other data of {', '.join(changed)} than the files given (their "
                                   "sha256 differ from the fit's data_sha256): refit these data first, or give "
                                   "--subjects the fit's own")


def design(ident: Identification, fit_path: Path, n_points: int, tasks=None) -> Design:
    """The ``n_points`` postures (each measured on every subject) that maximise ``log det F``, greedily."""
    if n_points < 1:
        raise InputError("--points", "the design needs at least one point")
    doc = read_user_json(fit_path, "fit result")
    same_data(fit_path, doc, ident)
    values = fitted_values(fit_path, ident, doc)
    if not any(not t.passive for s in ident.subjects for t in s.data.tasks):
        raise InputError(ident.spec.path, "the design proposes maximal isometric postures, but these subjects have "
                                          "passive data only")
    rms = _subject_rms(fit_path, doc, ident)
    # new postures only: a data file holds each (task, posture) once
    measured = {(t, tuple(np.round(q, 6))) for s in ident.subjects for t, q in zip(s.data.tasks, s.data.angles_deg)}
    postures = [(t, q) for t, q in candidate_postures(tasks) if (t, tuple(np.round(q, 6))) not in measured]
    if n_points > len(postures):
        raise InputError("--points", f"only {len(postures)} new candidate postures for {n_points} points")
    G = _sensitivities(ident, values, postures) / _expected_noise(ident, rms, postures)[:, :, None]
    F, noise = _information_today(ident, values, rms)
    # parameters at a bound in the fit are held there, as in the fit's own standard errors
    at_bound = {p.get("label") for p in doc["parameters"] if isinstance(p, dict) and p.get("at_bound")}
    keep = np.array([f.label not in at_bound for f in ident.free])
    F, G = F[np.ix_(keep, keep)], G[:, :, keep]
    p = F.shape[0]
    scales = np.array([f.scale for f in ident.free])[keep]
    lam, V = np.linalg.eigh(F)
    null = lam <= 1e-8 * lam.max()
    identifiable = not null.any()
    # today's covariance on the determined directions; a parameter loaded on an undetermined one has none
    cov_today = (V[:, ~null] / lam[~null]) @ V[:, ~null].T
    undetermined = (V[:, null] ** 2).sum(axis=1) > 1e-4
    # a ridge far below any determined direction keeps the greedy steps defined when F is singular
    ridge = 1e-9 * max(np.trace(F) / p, 1e-300)
    Fk = F + ridge * np.eye(p)
    chosen, gains = [], []
    available = np.ones(len(postures), bool)
    for _ in range(n_points):
        Finv = np.linalg.inv(Fk)
        best, best_gain = -1, -np.inf
        for k in np.flatnonzero(available):
            Gk = G[:, k, :]
            gain = np.linalg.slogdet(np.eye(Gk.shape[0]) + Gk @ Finv @ Gk.T)[1]
            if gain > best_gain:
                best, best_gain = k, gain
        chosen.append(best)
        gains.append(float(best_gain))
        available[best] = False
        Fk = Fk + G[:, best, :].T @ G[:, best, :]
    # what the design still leaves undetermined (the ridge aside)
    lam_a, V_a = np.linalg.eigh(Fk - ridge * np.eye(p))
    null_a = lam_a <= 1e-8 * lam_a.max()
    undetermined_after = (V_a[:, null_a] ** 2).sum(axis=1) > 1e-4
    cov_after = np.linalg.inv(Fk)

    def half(values):
        out = np.full(len(ident.free), np.nan)
        out[keep] = values
        return out

    width = lambda cov: _Z95 * np.sqrt(np.clip(np.diag(cov), 0, None)) * scales  # noqa: E731
    return Design(points=[postures[k] for k in chosen], labels=[f.label for f in ident.free],
                  ci95_halfwidth_today=half(np.where(undetermined, np.nan, width(cov_today))),
                  ci95_halfwidth_with_design=half(np.where(undetermined_after, np.nan, width(cov_after))),
                  log_det_gain=float(sum(gains)),
                  at_bound=sorted(at_bound),
                  candidates=len(postures), noise=noise, identifiable_today=identifiable, gains=gains,
                  warnings=list(fit_warnings(Path(fit_path), doc)) + list(ident.warnings))


__all__ = ["design", "Design", "candidate_postures", "fitted_values", "REACHABLE_DEG"]
