"""Closing the loop: residual -> missing effect -> extended model -> error before and after.

``myocal loop`` fits the declared model, analyses what remains (structure or noise),
ranks the candidate effects of :mod:`myocal.isometric.effects` by a score (Lagrange
multiplier) test computed from the NLP's sensitivities at the current optimum,
refits the best few with the effect added, and accepts an effect only when it lowers
the error on data not used to fit it (leave-one-posture-out cross-validation: every
fourth point of each subject's task sweep held out in turn) by more than noise would
(one-sided paired test on the held-out squared errors).  It repeats until no
candidate helps.
"""

from __future__ import annotations

import time
import zlib
from dataclasses import dataclass, field, replace

import numpy as np
# the two tail probabilities the tests need (chi-square and Student's t survival functions, which
# scipy.stats calls): scipy.stats itself is 0.4 s of the loop's serial start-up
from scipy.special import chdtrc, stdtr

from ..body.leg import ALL_TASKS
from ..errors import ConvergenceError, InputError
from ..runtime.parallel import parallel_map, runs_in_parallel
from ..runtime.progress import progress
from .effects import CANDIDATES, Effect, make_effect
from .subjects import sweeps
from .nlp import _solver, compiled, equilibrium_start
from .resolution import Identification, resolve
from .solve import FitResult, _ipopt_options, fiber_length_warnings, solve, solve_each, total_jacobian

#: Significance of the score test that lets a candidate be refitted (6 candidates: ~Bonferroni 0.01).
SCORE_ALPHA = 1e-3
#: One-sided significance of the held-out improvement that accepts an effect.
HELDOUT_ALPHA = 0.005
FOLDS = 4
REFIT_TOP = 3


# ---------------------------------------------------------------------------
# residual analysis
# ---------------------------------------------------------------------------

def residual_analysis(result: FitResult) -> dict:
    """Structure or noise?  Runs, lag-1 autocorrelation and a difference-based noise level per task.

    Along each sweep (the task's joint varied, the others fixed) the residual of a
    correct model is noise: signs alternate at random (Wald--Wolfowitz runs test)
    and its RMS equals the noise level estimated from second differences of
    neighbouring points (which remove smooth structure).  Also reported: the
    correlation of the residual with the angles of the *other* joints, where
    bi-articular effects show.
    """
    out = {"subjects": {}, "pooled": {}}
    all_runs_z, all_ratio = [], []
    residual = result.predicted_Nm - result.measured_Nm
    for s_index, subject in enumerate(result.ident.subjects):
        offset = int(np.flatnonzero(result.point_subject == s_index)[0])
        per_task = {}
        for task in subject.data.task_set:
            task_sweeps = sweeps(subject, task)
            signs, d2, n_runs, n_pos, n_neg, lag = [], [], 0, 0, 0, []
            for sw in task_sweeps:
                r = residual[offset + sw]
                s = np.sign(r)
                s = s[s != 0]
                if s.size:
                    n_runs += 1 + int(np.count_nonzero(s[1:] != s[:-1]))
                    n_pos += int(np.count_nonzero(s > 0))
                    n_neg += int(np.count_nonzero(s < 0))
                if r.size >= 3:
                    d2.extend(np.diff(r, 2))
                if r.size >= 3 and np.std(r) > 0:
                    lag.append(float(np.corrcoef(r[:-1], r[1:])[0, 1]))
                signs.extend(s)
            n = n_pos + n_neg
            z = None
            if n_pos and n_neg and n > 2:
                mu = 2 * n_pos * n_neg / n + len(task_sweeps)
                var = 2 * n_pos * n_neg * (2 * n_pos * n_neg - n) / (n**2 * (n - 1))
                z = float((n_runs - mu) / np.sqrt(var)) if var > 0 else None
            idx = np.concatenate(task_sweeps) + offset if task_sweeps else np.array([], int)
            rms = float(np.sqrt(np.mean(residual[idx] ** 2))) if idx.size else None
            noise = float(np.sqrt(np.mean(np.square(d2)) / 6)) if d2 else None
            ratio = rms / noise if (rms is not None and noise) else None
            other = {}
            for c, name in enumerate(("hip_flexion_deg", "knee_flexion_deg", "ankle_dorsiflexion_deg")):
                if c == task.joint_index:
                    continue
                ang = subject.data.angles_deg[idx - offset, c]
                if np.ptp(ang) > 0 and np.std(residual[idx]) > 0:
                    other[name] = float(np.corrcoef(ang, residual[idx])[0, 1])
            per_task[task.value] = {"n": int(idx.size), "rms_Nm": rms, "runs_z": z,
                                    "lag1_autocorrelation": float(np.mean(lag)) if lag else None,
                                    "noise_sd_from_differences_Nm": noise, "rms_over_noise": ratio,
                                    "correlation_with_other_joints": other}
            if z is not None:
                all_runs_z.append(z)
            if ratio is not None:
                all_ratio.append(ratio)
        out["subjects"][subject.id] = per_task
    pooled_z = float(np.sum(all_runs_z) / np.sqrt(len(all_runs_z))) if all_runs_z else None
    out["pooled"] = {"runs_z": pooled_z, "median_rms_over_noise": float(np.median(all_ratio)) if all_ratio else None,
                     "structure": bool((pooled_z is not None and pooled_z < -3) or
                                       (all_ratio and np.median(all_ratio) > 2))}
    return out


# ---------------------------------------------------------------------------
# score test, refit, cross-validation
# ---------------------------------------------------------------------------

def _current_values(result: FitResult) -> dict:
    return {e.parameter.label: e.value for e in result.estimates}


def score_test(result: FitResult, effect) -> dict:
    """Lagrange-multiplier test of adding ``effect`` at its neutral values.

    ``LM = e^T J (J^T J)^-1 J^T e / s^2`` with ``J`` the total derivative of the
    weighted errors ``e`` with respect to the current interior parameters and the
    effect's score parameters (a parameter whose neutral value sits on a bound
    enters only if the cost decreases into the feasible side), ``s^2`` the residual
    variance of the current fit; ``LM ~ chi^2(df)`` if the effect is absent.
    """
    ident = result.ident.with_effect(effect, _current_values(result))
    asm = compiled(ident)
    z = np.array([f.start / f.scale for f in ident.free])
    x = equilibrium_start(ident, asm, z)
    if x is None:
        return {"effect": effect.name, "statistic": 0.0, "df": 0, "p_value": 1.0, "note": "no equilibrium"}
    J, e = total_jacobian(asm, x, ident.free)
    mask = result.mask if result.mask is not None else np.ones(e.size)
    J, e = J * mask[:, None], e * mask
    n_old = len(result.estimates)
    interior = [j for j, est in enumerate(result.estimates) if est.at_bound is None]
    score_params = {p.name: p for p in effect.parameters(result.ident.leg)}
    grad = J.T @ e
    chosen = []
    for j in range(n_old, len(ident.free)):
        f = ident.free[j]
        if not score_params[f.name].score:
            continue
        at_lower = f.start <= f.lower + 1e-12
        at_upper = f.start >= f.upper - 1e-12
        if (at_lower and grad[j] >= 0) or (at_upper and grad[j] <= 0):
            continue  # the cost would fall only outside the feasible side
        chosen.append(j)
    if not chosen:
        return {"effect": effect.name, "statistic": 0.0, "df": 0, "p_value": 1.0,
                "note": "no feasible descent direction"}
    scales = np.array([f.scale for f in ident.free])
    Jz = J * scales[None, :]
    labels = [f.label for f in ident.free]
    aliased, testable = aliasing(Jz[:, interior], Jz[:, chosen], [labels[j] for j in interior],
                                 [labels[j] for j in chosen])
    for a in aliased:
        a["effect"] = effect.name
        # the effect's own explanation where its usual partners mimic it, the general one otherwise
        slack = any(w.startswith("tendon_slack_length") for w in a["with"])
        a["hint"] = effect.aliasing_hint if slack or effect.aliasing_hint == Effect.aliasing_hint else \
            Effect.aliasing_hint
    if testable.shape[1] == 0:
        return {"effect": effect.name, "statistic": 0.0, "df": 0, "p_value": 1.0, "aliased": aliased,
                "note": "every direction of the effect is aliased with the free parameters: the data cannot show it"}
    # the score test of the directions that are not aliased: columns of the free parameters and an
    # orthonormal basis of the candidate's remaining sensitivities
    Jc = np.hstack([Jz[:, interior], testable])
    dof = max(int(mask.sum()) - len(interior), 1)
    spec = result.ident.spec
    if spec.noise_declared:
        s2 = 1.0
    elif result.prior_stage is not None:  # the noise that weighs the priors of a MAP fit
        s2 = result.prior_stage["noise_sd_weighted"] ** 2
    else:
        s2 = float(e @ e) / dof
    # a MAP fit: the priors are observations too (rows w (z - mean / scale)); without them the free
    # parameters' own gradient, which the priors balance at a MAP optimum, would count as a score
    prior_rows = [(i, j) for i, j in enumerate(interior) if ident.free[j].has_prior]
    e_all = e
    if prior_rows:
        z_now = np.array([f.start / f.scale for f in ident.free])
        rows = np.zeros((len(prior_rows), Jc.shape[1]))
        r = np.zeros(len(prior_rows))
        for k, (i, j) in enumerate(prior_rows):
            f = ident.free[j]
            if f.prior_log:  # rows w (ln z - (mean - ln scale)), d/dz = w / z
                w = np.sqrt(s2) / f.prior_sd
                rows[k, i] = w / z_now[j]
                r[k] = w * (np.log(z_now[j]) - (f.prior_mean - np.log(f.scale)))
            else:
                w = np.sqrt(s2) * f.scale / f.prior_sd
                rows[k, i] = w
                r[k] = w * (z_now[j] - f.prior_mean / f.scale)
        Jc, e_all = np.vstack([Jc, rows]), np.concatenate([e, r])
    g = Jc.T @ e_all
    try:
        statistic = float(g @ np.linalg.lstsq(Jc.T @ Jc, g, rcond=1e-12)[0] / s2)
    except np.linalg.LinAlgError:
        statistic = 0.0
    df = testable.shape[1]
    # (a statistic of zero can come out a few ulp below it, where chdtrc gives NaN: the survival is 1)
    return {"effect": effect.name, "statistic": statistic, "df": df, "p_value": float(chdtrc(df, max(statistic, 0.0))),
            "aliased": aliased}


#: A candidate's direction whose sensitivity has at least this cosine with the span of the free
#: parameters' sensitivities (principal angle below 8 deg) cannot be learnt from the data.
ALIAS_COSINE = 0.99


def _orthonormal(M: np.ndarray, rtol: float = 1e-10):
    """``(Q, V / S)``: an orthonormal basis of the columns of ``M`` and the map from its coordinates back
    to combinations of the columns (``M @ (V / S) = Q``)."""
    U, S, Vt = np.linalg.svd(M, full_matrices=False)
    keep = S > rtol * max(S.max(initial=0.0), 1e-300)
    return U[:, keep], Vt[keep].T / S[keep]


def aliasing(A: np.ndarray, B: np.ndarray, a_labels: list, b_labels: list, cosine: float = ALIAS_COSINE):
    """Directions of the candidate's parameters (columns of ``B``) whose sensitivities lie (nearly) in the span
    of the free parameters' (columns of ``A``): principal angles between the two column spaces.

    Returns ``(aliased, free_basis)``: per aliased direction its cosine, the candidate-parameter direction
    and the free-parameter combination that mimics it; and an orthonormal basis (in data space) of the
    candidate's remaining directions, which the score test then tests (Bjorck & Golub 1973, Math Comp
    27:579-594, for principal angles by SVD).
    """
    # Free-parameter directions that barely move the moments (singular value below 1e-4 of the largest,
    # in scaled units: the directions the fit itself calls non-identifiable) could mimic an effect only
    # by moving ten thousand times their scale; they do not count as spanning anything.
    QA, _ = _orthonormal(A, rtol=1e-4)  # 1e-8 in eigenvalue: the identifiability threshold
    QB, to_b = _orthonormal(B, rtol=1e-4)
    if QB.shape[1] == 0:
        return [], QB
    P, sigma, Rt = np.linalg.svd(QA.T @ QB, full_matrices=True) if QA.shape[1] else (None, np.zeros(0), np.eye(QB.shape[1]))
    sigma = np.concatenate([sigma, np.zeros(QB.shape[1] - sigma.size)])
    R = Rt.T
    aliased, remaining = [], []
    pinv_A = np.linalg.pinv(A, rcond=1e-4) if QA.shape[1] else None
    for k in range(QB.shape[1]):
        if sigma[k] < cosine:
            remaining.append(k)
            continue
        w = to_b @ R[:, k]
        w = w / np.linalg.norm(w)
        w = w if w[np.argmax(np.abs(w))] > 0 else -w
        mimic = pinv_A @ (QB @ R[:, k])
        mimic = mimic / max(np.linalg.norm(mimic), 1e-300)
        order = np.argsort(-np.abs(mimic))
        aliased.append({"cosine": float(min(sigma[k], 1.0)),
                        "direction": {b_labels[i]: round(float(w[i]), 4) for i in np.argsort(-np.abs(w))
                                      if abs(w[i]) >= 0.05},
                        "with": [a_labels[i] for i in order[:8] if abs(mimic[i]) >= 0.1]})
    return aliased, QB @ R[:, remaining]


#: Extra starts of a refit: the effect's parameters drawn inside their bounds (the rest warm).
EXTRA_STARTS = 4
#: Ipopt's iteration limit of a refit's drawn starts (the neutral start, warm from the current optimum,
#: keeps the problem's ``max_iter``).  A drawn start that has not converged by then is far from the optimum
#: the neutral start leads to, and it could only matter by converging below that one later: on the shipped
#: loop two thirds of the refits' iterations were drawn starts running to the problem's limit of 300 without
#: converging, while the converged ones took 26-163 (one, not the best, 299).  Recorded per start
#: (``evidence.refit_starts`` in loop.json).
REFIT_DRAWN_MAX_ITER = 150


def prepare_refit(result: FitResult, effect) -> None:
    """Build what :func:`refit_with` of ``effect`` will need (the NLP and its warm solver), kept with
    the extended identification: the loop does it for the next candidate while
    the workers solve this one's refits."""
    ident = result.ident.with_effect(effect, _current_values(result))
    asm = compiled(ident)
    options = _ipopt_options(ident, None, False, warm=True)
    _solver(ident, asm, options)
    _solver(ident, asm, {**options, **_drawn_limit(options)})


def _drawn_limit(options: dict) -> dict:
    """The Ipopt options that cap a refit's drawn start (:data:`REFIT_DRAWN_MAX_ITER`)."""
    return {"max_iter": min(int(options["max_iter"]), REFIT_DRAWN_MAX_ITER)}


def refit_with(result: FitResult, effect, seed: int = 0, meanwhile=None) -> FitResult | None:
    """The current model plus ``effect``, warm-started from the current optimum.

    The effect's parameters start at their neutral values and, because an effect
    may trade off against fitted muscle parameters (a non-convex landscape), also
    at :data:`EXTRA_STARTS` seeded random values inside their bounds (at most
    :data:`REFIT_DRAWN_MAX_ITER` iterations each; the first start with an equilibrium, normally the
    neutral one, keeps the problem's ``max_iter``); the best converged refit is kept, its ``starts``
    every start's record and ``best_start`` the index of the kept one among them.  None when no start
    has an equilibrium.  ``meanwhile()`` runs in this process while the refits are solved.
    """
    ident = result.ident.with_effect(effect, _current_values(result))
    asm = compiled(ident)
    z0 = np.array([f.start / f.scale for f in ident.free])
    rng = np.random.default_rng(seed)
    candidates = [z0]
    for _ in range(EXTRA_STARTS):
        z = z0.copy()
        for j, f in enumerate(ident.free):
            if f.effect == effect.name:
                z[j] = rng.uniform(f.lower, f.upper) / f.scale
        candidates.append(z)
    options = _ipopt_options(ident, None, False, warm=True)
    starts, runs, solved = [], [], []  # every start's record; the runs; their starts' indices
    for k, z in enumerate(candidates):
        entry = {"start": k, "from": "neutral" if k == 0 else f"drawn {k}"}
        x0 = equilibrium_start(ident, asm, z, projected=True)
        if x0 is None:
            starts.append({**entry, "status": "no equilibrium at the start point", "cost": None, "iterations": 0,
                           "max_iter": None})
            continue
        # the first start solved gets the full limit: the neutral one, or the first drawn where it has no equilibrium
        capped = _drawn_limit(options) if runs else {}
        runs.append({"x0": x0, **({"ipopt_options": capped} if capped else {})})
        solved.append(k)
        starts.append({**entry, "max_iter": int(capped.get("max_iter", options["max_iter"]))})
    if not runs:
        if meanwhile is not None:
            meanwhile()
        return None
    best = None
    for k, r in zip(solved, solve_each(ident, runs, meanwhile=meanwhile)):
        starts[k].update({"status": r.status, "cost": r.cost, "iterations": r.iterations})
        if best is None or (r.success and (not best[1].success or r.cost < best[1].cost)):
            best = (k, r)
    return replace(best[1], starts=starts, best_start=best[0])


def _subset(baseline: FitResult, effect_names, values: dict) -> Identification:
    """The declared model with ``effect_names`` added, its parameters starting at ``values`` (by label)."""
    ident = baseline.ident
    for name in effect_names:
        ident = ident.with_effect(make_effect(name), values)
    return ident


def _refit_subset(baseline: FitResult, effect_names, values: dict) -> FitResult | None:
    """The declared model with ``effect_names`` added, warm-started from ``values`` (by label)."""
    ident = _subset(baseline, effect_names, values)
    asm = compiled(ident)
    x0 = equilibrium_start(ident, asm, np.array([f.start / f.scale for f in ident.free]), projected=True)
    return None if x0 is None else solve(ident, verbose=False, x0=x0)


def folds_of(ident: Identification, k: int = FOLDS) -> np.ndarray:
    """Fold of every data point: within each sweep, every ``k``-th point by angle (leave-one-posture-out)."""
    fold = np.zeros(sum(len(s.data) for s in ident.subjects), dtype=int)
    offset = 0
    for subject in ident.subjects:
        for task in subject.data.task_set:
            for sw in sweeps(subject, task):
                fold[offset + sw] = (np.arange(sw.size) + zlib.crc32(f"{subject.id}/{task.value}".encode()) % k) % k
        offset += len(subject.data)
    return fold


def cross_validate(result: FitResult, k: int = FOLDS, meanwhile=None) -> dict:
    """Held-out errors of every point: refit without its fold (warm start), predict it.  ``meanwhile()``
    runs in this process while the folds are refitted."""
    fold = folds_of(result.ident, k)
    heldout = np.full(fold.size, np.nan)
    statuses = []
    refits = solve_each(result.ident, [{"x0": result.x, "mask": (fold != f).astype(float), "analyse": False}
                                       for f in range(k)], meanwhile=meanwhile)
    for f, r in enumerate(refits):
        statuses.append(r.status)
        heldout[fold == f] = (r.predicted_Nm - r.measured_Nm)[fold == f]
    weights = result.assembly.weights
    return {"errors_Nm": heldout, "weighted_errors": heldout * weights, "statuses": statuses,
            "converged": all(s == "Solve_Succeeded" for s in statuses),
            "rms_Nm": float(np.sqrt(np.nanmean(heldout**2)))}


def paired_improvement(before: dict, after: dict) -> dict:
    """One-sided paired t-test on the held-out weighted squared errors (before - after)."""
    d = before["weighted_errors"] ** 2 - after["weighted_errors"] ** 2
    d = d[np.isfinite(d)]
    mean, sd = float(np.mean(d)), float(np.std(d, ddof=1))
    t = mean / (sd / np.sqrt(d.size)) if sd > 0 else (np.inf if mean > 0 else 0.0)
    return {"mean_weighted_improvement": mean, "t": float(t), "n": int(d.size),
            "p_value": float(stdtr(d.size - 1, -t)) if np.isfinite(t) else 0.0}


# ---------------------------------------------------------------------------
# the loop
# ---------------------------------------------------------------------------

@dataclass
class LoopResult:
    baseline: FitResult
    final: FitResult
    baseline_cv: dict
    final_cv: dict
    baseline_analysis: dict
    final_analysis: dict
    steps: list = field(default_factory=list)
    rankings: list = field(default_factory=list)
    effects_added: list = field(default_factory=list)
    wall_time_s: float = 0.0
    aliased: list = field(default_factory=list)  #: aliased directions met in the score tests, with their round
    #: candidates whose refit lowered the cost but could not be defended (:func:`indefensible`):
    #: ``{effect, round, reason}``
    rejected: list = field(default_factory=list)


def check_subjects(ident: Identification) -> None:
    """The loop needs at least two tasks per subject and enough points per task to hold some out."""
    for s in ident.subjects:
        tasks = s.data.task_set
        if len(tasks) < 2:
            raise InputError(s.path / "isometric.csv", f"subject {s.id} has only the task "
                             f"{tasks[0].value if tasks else '(none)'}; the loop needs at least two tasks per subject "
                             "(strength and effects cannot be told apart otherwise)")
        for t in tasks:
            n = sum(1 for x in s.data.tasks if x is t)
            if n < FOLDS:
                raise InputError(s.path / "isometric.csv", f"subject {s.id}, task {t.value}: {n} points; the loop "
                                 f"needs at least {FOLDS} per task to hold points out")


def indefensible(result: FitResult, effect_name: str, current: FitResult | None = None) -> str | None:
    """Why the refit ``result`` cannot be defended as a finding about the effect ``effect_name`` (None: it
    can): a parameter of the effect at a bound (the data push it beyond what the effect allows), one
    without a finite 95 % interval (the data do not determine it), or a model that carries force outside
    the physiological operating range (:func:`~myocal.isometric.solve.fiber_length_warnings`) with
    a muscle that the ``current`` model kept inside, where the problem declares a range (one declared
    ``"none"`` asks for the extrapolating model, whose warnings say where it leaves the range)."""
    own = [e for e in result.estimates if e.parameter.effect == effect_name]
    # a parameter at the bound that is its neutral value (a deficit of 0) says that part of the effect is
    # absent, which is a finding; one at any other bound says the data ask for more than the effect allows
    neutral_value = {p.name: p.neutral for p in make_effect(effect_name).parameters(result.ident.leg)}
    neutral = {e.parameter.label for e in own
               if e.at_bound and neutral_value.get(e.parameter.name) == getattr(e.parameter, e.at_bound)}
    at_bound = [f"{e.parameter.label} = {e.value:.4g} at its {e.at_bound} bound" for e in own
                if e.at_bound and e.parameter.label not in neutral]
    if at_bound:
        return "refitted, " + "; ".join(at_bound[:4]) + (f" (and {len(at_bound) - 4} more)" if len(at_bound) > 4
                                                         else "") + ": the data ask for more than the effect allows"
    def finite(e) -> bool:
        ends = e.interval()["ci95_lower"], e.interval()["ci95_upper"]
        return all(v is not None and np.isfinite(v) for v in ends)

    open_ = [e.parameter.label for e in own if e.parameter.label not in neutral and not finite(e)]
    if open_:
        return (f"refitted, {', '.join(open_[:4])}{' ...' if len(open_) > 4 else ''} without a finite 95 % interval "
                "(" + (result.estimates[[e.parameter.label for e in result.estimates].index(open_[0])].reason
                       or "not determined by the data") + ")")
    if not result.ident.spec.constraints.bounded:
        return None  # the extrapolating model was asked for ("none"): its warnings say where it leaves the range
    before = {(w["code"], w["muscle"]) for w in fiber_length_warnings(current)} if current is not None else set()
    outside = [w for w in fiber_length_warnings(result) if (w["code"], w["muscle"]) not in before]
    if outside:
        return ("refitted, the model carries force outside the physiological range: "
                + "; ".join(w["muscle"] for w in outside))
    return None


def _try_candidate(current: FitResult, current_cv: dict, r: dict, log, meanwhile=None):
    """Refit with the candidate of score-test result ``r``: ``(passes, t, step entry, refit, its CV)``;
    ``meanwhile()`` runs while its refits are solved."""
    effect = make_effect(r["effect"])
    cand = refit_with(current, effect, meanwhile=meanwhile)
    if cand is None:
        entry = {"effect": effect.name, "accepted": False, "rms_before_Nm": current.rms_Nm(), "rms_after_Nm": None,
                 "heldout_rms_before_Nm": current_cv["rms_Nm"], "heldout_rms_after_Nm": current_cv["rms_Nm"],
                 "evidence": {"score_statistic": r["statistic"], "score_df": r["df"], "score_p_value": r["p_value"],
                              "refit_status": "no start of the refit had an equilibrium", "predicts": effect.predicts,
                              "note": "refit not possible: no start of it had an isometric equilibrium"}}
        log(f"  {effect.name}: no start of its refit had an equilibrium; not refitted")
        return False, -np.inf, entry, None, None
    entry = {"effect": effect.name, "accepted": False, "rms_before_Nm": current.rms_Nm(),
             "rms_after_Nm": cand.rms_Nm(), "heldout_rms_before_Nm": current_cv["rms_Nm"],
             "heldout_rms_after_Nm": None,
             "evidence": {"score_statistic": r["statistic"], "score_df": r["df"], "score_p_value": r["p_value"],
                          "refit_status": cand.status, "refit_starts": cand.starts,
                          "refit_best_start": cand.best_start, "predicts": effect.predicts}}
    why = indefensible(cand, effect.name, current) if cand.success and cand.cost < current.cost else None
    if why is not None:
        entry["heldout_rms_after_Nm"] = current_cv["rms_Nm"]
        entry["rejected_reason"] = why
        entry["evidence"]["note"] = "rejected: " + why
        entry["evidence"]["effect_parameters"] = {e.parameter.label.split(".", 1)[1]: e.value for e in cand.estimates
                                                  if e.parameter.effect == effect.name}
        trial = (False, -np.inf, entry, cand, None)
    elif cand.success and cand.cost < current.cost:
        cv = cross_validate(cand)
        test = paired_improvement(current_cv, cv)
        entry["heldout_rms_after_Nm"] = cv["rms_Nm"]
        entry["evidence"].update({"heldout_paired_t": test["t"], "heldout_p_value": test["p_value"],
                                  "heldout_points": test["n"], "folds_converged": cv["converged"],
                                  "effect_parameters": {e.parameter.label.split(".", 1)[1]: e.value
                                                        for e in cand.estimates
                                                        if e.parameter.effect == effect.name}})
        ok = cv["converged"] and test["p_value"] < HELDOUT_ALPHA and cv["rms_Nm"] < current_cv["rms_Nm"]
        trial = (ok, test["t"], entry, cand, cv)
    else:
        entry["heldout_rms_after_Nm"] = current_cv["rms_Nm"]
        entry["evidence"]["note"] = "refit did not converge to a lower cost"
        trial = (False, -np.inf, entry, cand, None)
    log(f"  {effect.name}: RMS {entry['rms_before_Nm']:.2f} -> {entry['rms_after_Nm']:.2f} N m, held-out "
        f"{entry['heldout_rms_before_Nm']:.2f} -> {entry['heldout_rms_after_Nm']:.2f} N m"
        + (f"; rejected: {why}" if why else ""))
    return trial


def _n_parameters(trial) -> int:
    """Free parameters the candidate of ``trial`` adds (per-subject ones counted per subject)."""
    return sum(1 for f in trial[3].ident.free if f.effect == trial[2]["effect"])


def _choose(trials, leg):
    """Among the candidates that pass, the one that explains the held-out data best -- unless one
    with fewer parameters is not significantly worse (parsimony: a flexible effect can mimic a
    simpler one, e.g. per-muscle optimal lengths an angle offset)."""
    passing = sorted((t for t in trials if t[0]), key=lambda t: t[4]["rms_Nm"])
    best = passing[0] if passing else None
    if best is not None:
        n_best = _n_parameters(best)
        for t in passing[1:]:
            n_t = _n_parameters(t)
            if n_t < n_best and paired_improvement(t[4], best[4])["p_value"] >= HELDOUT_ALPHA:
                t[2]["evidence"]["chosen_for_parsimony_over"] = best[2]["effect"]
                best, n_best = t, n_t
    return best


def _without(baseline: FitResult, added: list, name: str, values: dict):
    """The refit of the model without the added effect ``name`` (warm from ``values``) and its
    cross-validation (None when the refit failed): one job of the backward pass, in a worker."""
    reduced = _refit_subset(baseline, [n for n in added if n != name], values)
    reduced_cv = cross_validate(reduced) if reduced is not None and reduced.success else None
    if reduced is not None:
        reduced.ident = reduced.assembly = None  # the worker's copies: the caller rebuilds what it keeps
    return reduced, reduced_cv


def _backward_pass(baseline, current, current_cv, added, steps, log):
    """Greedy forward selection can take an effect early that later ones make redundant: drop each
    added effect whose removal does not raise the held-out error significantly.

    The effects are tested one after the other, and a removal changes the model the next ones are
    tested against.  Where worker processes run, the refits without each remaining effect (each with
    its cross-validation, one job) are therefore computed together on the assumption that none is
    removed, and again for those still to test after a removal: the same tests as one at a time.
    With as many cores as effects they take the time of the longest; a removal costs the refits
    computed ahead of it.
    """
    order, ahead = list(added), {}
    for k, name in enumerate(order):
        if len(added) < 2:
            break
        if name not in ahead:  # the refits without this effect (and, in parallel, each one after it)
            todo = [n for n in order[k:] if n in added] if runs_in_parallel() else [name]
            values = _current_values(current)
            ahead = dict(zip(todo, parallel_map(lambda i: _without(baseline, added, todo[i], values), len(todo))))
        keep = [n for n in added if n != name]
        reduced, reduced_cv = ahead.pop(name)
        if reduced is None or not reduced.success:
            log(f"  backward: without {name} the refit did not converge "
                f"({'no equilibrium at its start' if reduced is None else reduced.status}); {name} kept")
            steps.append({"effect": name, "accepted": False, "rms_before_Nm": current.rms_Nm(),
                          "rms_after_Nm": None, "heldout_rms_before_Nm": current_cv["rms_Nm"],
                          "heldout_rms_after_Nm": None,
                          "evidence": {"backward_pass": "kept: the model without it did not converge, so its "
                                                        "removal could not be tested"}})
            continue
        test = paired_improvement(reduced_cv, current_cv)
        log(f"  backward: without {name} held-out {reduced_cv['rms_Nm']:.2f} vs {current_cv['rms_Nm']:.2f} N m "
            f"(p = {test['p_value']:.2g})" + ("" if reduced_cv["converged"] else
                                             f"; a fold did not converge: its removal is untestable, {name} kept"))
        if reduced_cv["converged"] and test["p_value"] >= HELDOUT_ALPHA:
            steps.append({"effect": name, "accepted": False, "rms_before_Nm": current.rms_Nm(),
                          "rms_after_Nm": reduced.rms_Nm(), "heldout_rms_before_Nm": current_cv["rms_Nm"],
                          "heldout_rms_after_Nm": reduced_cv["rms_Nm"],
                          "evidence": {"backward_pass": f"removed: keeping it does not lower the held-out error "
                                                        f"significantly once {', '.join(keep)} are in the model",
                                       "heldout_paired_t": test["t"], "heldout_p_value": test["p_value"]}})
            added.remove(name)
            reduced.ident = _subset(baseline, keep, values)  # as the worker built it
            reduced.assembly = compiled(reduced.ident)
            current, current_cv, ahead = reduced, reduced_cv, {}  # the later tests are against this model
        else:  # recorded too: that the removal was tested is part of the evidence for keeping it
            steps.append({"effect": name, "accepted": False, "rms_before_Nm": current.rms_Nm(),
                          "rms_after_Nm": reduced.rms_Nm(), "heldout_rms_before_Nm": current_cv["rms_Nm"],
                          "heldout_rms_after_Nm": reduced_cv["rms_Nm"],
                          "evidence": {"backward_pass": "kept: without it the held-out error is significantly higher"
                                                        if reduced_cv["converged"] else
                                                        "kept: a fold of the model without it did not converge",
                                       "heldout_paired_t": test["t"], "heldout_p_value": test["p_value"]}})
    return current, current_cv


def _lead_test(current: FitResult, name: str, into: dict) -> None:
    """The score test of candidate ``name`` in this process, into ``into[name]``; when it passes, the
    solver of its refit too.  The NLP it builds is the one the refit of the round's first candidate
    needs next, which would otherwise be built while the workers wait."""
    into[name] = score_test(current, make_effect(name))
    if into[name]["p_value"] < SCORE_ALPHA:
        prepare_refit(current, make_effect(name))


def run_loop(spec, subject_paths=None, candidates=None, max_steps: int = 4, log=print) -> LoopResult:
    """Fit, analyse, add the best candidate effect while it lowers the held-out error; see the module."""
    start = time.perf_counter()
    ident = resolve(spec, subject_paths)
    check_subjects(ident)
    for w in (*(w for s in ident.subjects for w in s.warnings), *ident.leg.warnings, *ident.warnings):
        log(f"  warning: {w['file']}: {w['message']}")
    names = list(dict.fromkeys(candidates or CANDIDATES))  # each candidate once
    if ident.leg.polynomial_paths() is not None:
        # anatomical paths already vary their moment arms with the angles; an effect that varies gait2d's
        # constant arms has nothing to act on
        dropped = [n for n in names if make_effect(n).changes_path()]
        names = [n for n in names if n not in dropped]
        for n in dropped:
            log(f"  {n}: not a candidate on anatomical (polynomial) paths")
    log(f"loop: fitting the declared model ({len(ident.free)} parameters, {len(ident.subjects)} subjects)")
    current = solve(ident, verbose=False)
    if not current.success:
        raise ConvergenceError(f"the declared model did not converge ({current.status}); nothing to analyse")
    early = {}  # the lead candidate's score test, run ahead in this process (see _lead_test)
    baseline, current_cv = current, cross_validate(
        current, meanwhile=(lambda: _lead_test(current, names[0], early)) if names and max_steps > 0 else None)
    baseline_cv, baseline_analysis = current_cv, residual_analysis(current)
    steps, rankings, added, aliased, rejected = [], [], [], [], []
    for _ in range(max_steps):
        remaining = [n for n in names if n not in added]
        if not remaining:
            break
        # The score tests are independent: in worker processes (each builds its candidate's NLP there),
        # except the lead's (the candidate most likely refitted first: the best of the last round, if it
        # passed there), which this process runs meanwhile (in the first round: while the baseline's folds
        # were refitted)
        if rankings:
            best = next((r for r in rankings[-1] if r["effect"] in remaining), None)
            lead = best["effect"] if best is not None and best["p_value"] < SCORE_ALPHA else None
        else:
            lead = next(iter(early), None)  # tested while the baseline's folds were refitted
        others = [n for n in remaining if n != lead]
        tests = parallel_map(lambda i: score_test(current, make_effect(others[i])), len(others),
                             meanwhile=None if lead is None or lead in early else
                             lambda: _lead_test(current, lead, early))
        if lead is not None:
            tests.insert(remaining.index(lead), early.pop(lead))  # in the candidates' order: ties keep it
        ranked = sorted(tests, key=lambda r: r["p_value"])
        rankings.append(ranked)
        aliased += [{**a, "round": len(rankings)} for r in ranked for a in r.get("aliased", [])]
        for r in ranked:
            if r.get("aliased"):
                log(f"  {r['effect']}: {len(r['aliased'])} direction(s) aliased with "
                    f"{', '.join(sorted({w for a in r['aliased'] for w in a['with']})[:4])}...; tested the other "
                    f"{r['df']}")
        log("  score tests: " + ", ".join(f"{r['effect']} p={r['p_value']:.2g}" for r in ranked))
        passing = [r for r in ranked if r["p_value"] < SCORE_ALPHA]
        trials, best = [], None
        # the best REFIT_TOP candidates; where none of them can be accepted (a rejected refit, say), the next ones
        for batch in range(0, len(passing), REFIT_TOP):
            to_refit = passing[batch:batch + REFIT_TOP]
            with progress(len(to_refit), f"round {len(rankings)}: refits", "candidate") as bar:
                say = bar.write if bar.shown and log is print else log
                for k, r in enumerate(to_refit):
                    # the next candidate's NLP and solver are built while this one's refits are solved
                    after = to_refit[k + 1]["effect"] if k + 1 < len(to_refit) else None
                    prepare = None if after is None else (lambda name=after: prepare_refit(current, make_effect(name)))
                    trials.append(_try_candidate(current, current_cv, r, say, prepare))
                    bar.update(1, last=r["effect"], heldout_rms=f"{trials[-1][2]['heldout_rms_after_Nm']:.2f} N m")
            best = _choose(trials, current.ident.leg)
            if best is not None:
                break
        for _, _, entry, _, _ in trials:
            entry["accepted"] = best is not None and entry is best[2]
            steps.append(entry)
            if "rejected_reason" in entry:
                rejected.append({"effect": entry["effect"], "round": len(rankings), "reason": entry["rejected_reason"]})
        # the candidates not taken (and their NLPs) are not needed again
        current.ident.forget_extensions(keep=None if best is None else best[3].ident)
        if best is None:
            break
        _, _, entry, current, current_cv = best
        added.append(entry["effect"])
        log(f"  accepted {entry['effect']}")
    current, current_cv = _backward_pass(baseline, current, current_cv, added, steps, log)
    if added:
        # the final model gets the uncertainty analysis of a full fit, solved again from its optimum; should
        # that solve fail, the accepted refit stays the final model: it converged, and its analysis was made
        # with it.  (From the optimum of a one-candidate loop on the shipped subjects, 8 parameters at their
        # bounds, the warm solve ends Infeasible_Problem_Detected; from it clipped into the bounds, at its
        # iteration limit.)
        again = solve(current.ident, verbose=False, x0=current.x)
        if again.success:
            current = again
        else:
            log(f"  the final model's re-solve from its optimum ended {again.status}; the accepted refit is kept")
    return LoopResult(baseline, current, baseline_cv, current_cv, baseline_analysis, residual_analysis(current),
                      steps, rankings, added, time.perf_counter() - start, aliased, rejected)


def task_rms(result: FitResult, errors=None) -> dict:
    err = result.predicted_Nm - result.measured_Nm if errors is None else errors
    out = {}
    for task in ALL_TASKS:
        parts = []
        for s_index, subject in enumerate(result.ident.subjects):
            idx = np.flatnonzero(result.point_subject == s_index)
            sel = [i for i, t in zip(idx, subject.data.tasks) if t is task]
            parts.extend(err[sel])
        if parts:
            out[task.value] = float(np.sqrt(np.nanmean(np.square(parts))))
    return out
