"""The stretch study: calibrate several models on some trials, predict others with the parameters fixed.

This repeats the comparison of van den Bogert, Gerritsen & Cole (1998, J Electromyogr Kinesiol
8:119-124; simulations of Cole et al. 1996, J Biomech) on the Herzog & Leonard (2002) recordings: each
model is calibrated on the calibration trials (3 mm/s) with :func:`myocal.stretch.calibration.fit`,
then predicts the prediction trials (9 mm/s) with its parameters fixed.  A model with a
declared history effect (Hill + the titin-like element, :mod:`myocal.muscle.titin`) is the
loop's "after" of the model without it: the error without and with it is reported on both
sets.  A model whose calibration does not converge is reported as such and predicts nothing.

The study computes; :mod:`myocal.reports.stretch` writes its files (and reads earlier fits for
``--reuse``).
"""

from __future__ import annotations

import time
from typing import Callable

from ..muscle.model import model_for
from ..runtime.parallel import HARD_LIMIT_FACTOR, KILLED, DeadlineExceeded, call_with_deadline
from .calibration import CONVERGED, FORMULATION, element_start, fit, seeded_start
from .metrics import pooled_errors, trial_errors
from .simulation import StretchModel
from .trials import Trial

#: the models of the study: (family, element)
STUDY_MODELS = (("hill", None), ("dm", None), ("hill", "titin"))


def _base(key: tuple, models) -> tuple | None:
    """The model without ``key``'s element, where it is in the study too."""
    base = (key[0], None)
    return base if key[1] is not None and base in models else None


# a start still running at HARD_LIMIT_FACTOR x its wall-time guard is killed (:func:`_fit`); its status is KILLED


def hard_limit(max_wall_time_s: float | None) -> float | None:
    """The hard per-start limit, s, for a wall-time guard of ``max_wall_time_s`` (None: none)."""
    return None if max_wall_time_s is None else HARD_LIMIT_FACTOR * max_wall_time_s


def _fit(kind: str, calibration, *, max_iter: int, verbose: bool, max_wall_time_s: float | None, element=None,
         start=None, then=None) -> tuple:
    """:func:`~myocal.stretch.calibration.fit`, killed at :func:`hard_limit` of its guard (in a forked
    child, :func:`~myocal.runtime.parallel.call_with_deadline`); ``then(model, info)`` runs in the same
    child (the start's scores: what the fit built is not lost).  Returns ``((model, info), then's result)``;
    a killed start is a failed fit (status :data:`KILLED`, no cost) of its start model."""
    def run():
        model, info = fit(kind, calibration, element=element, start=start, max_iter=max_iter, verbose=verbose,
                          max_wall_time_s=max_wall_time_s)
        return (model, info), (then(model, info) if then is not None else None)

    limit = hard_limit(max_wall_time_s)
    if limit is None:
        return run()
    t0 = time.perf_counter()
    try:
        return call_with_deadline(limit, run)
    except DeadlineExceeded:
        model = start if start is not None else seeded_start(kind, element, 0)
        info = {"status": KILLED, "success": False, "iterations": None, "cost": None,
                "wall_time_s": time.perf_counter() - t0, "formulation": FORMULATION, "at_bound": [],
                "limits": {"max_iter": max_iter, "max_wall_time_s": max_wall_time_s, "hard_limit_s": limit},
                "message": f"still inside an Ipopt iteration {limit:g} s after the start ({HARD_LIMIT_FACTOR:g} x "
                           f"its {max_wall_time_s:g} s guard): killed"}
        return (model, info), None


def _cost(result) -> float:
    """A start's cost for ranking (a killed start has none: last)."""
    cost = result[1]["cost"]
    return float("inf") if cost is None else cost


def _calibrate(key: tuple, base_fit, calibration, max_iter, verbose, max_wall_time_s=None) -> tuple:
    """The best converged calibration of ``key`` = (family, element) with an element, with every start's record.

    A model with an element starts from the optimum of the model without it (``base_fit``, when that
    converged; in the study, the base's start 0): the nested model's optimum is the natural start of the
    larger one, and on the shipped trials it takes the titin calibration to the same optimum in a fraction of
    the default start's iterations.  If
    that does not converge, or ends worse than the model without the element, the default start is
    tried too; without a converged base, the default start is the only one.
    """
    kind, element = key
    limits = {"max_iter": max_iter, "verbose": verbose, "max_wall_time_s": max_wall_time_s}
    results = []
    if base_fit is not None and base_fit[1]["success"]:
        warm = _fit(kind, calibration, element=element, start=element_start(base_fit[0], element), **limits)[0]
        results.append(("without the element's optimum", warm))
        if warm[1]["success"] and warm[1]["cost"] <= base_fit[1]["cost"]:
            return _with_starts(results)
    results.append(("default", _fit(kind, calibration, element=element, **limits)[0]))
    return _with_starts(results)


def _with_starts(results: list) -> tuple:
    """The best converged of ``(start, (model, info))`` (or the best failed one), with every start's record."""
    converged = [(start, r) for start, r in results if r[1]["success"]]
    start, (model, info) = min(converged or results, key=lambda r: _cost(r[1]))
    info = {**info, "start": start, "starts": [{"start": label, "status": r[1]["status"], "cost": r[1]["cost"]}
                                               for label, r in results]}
    return model, info


#: the most seeded starts per model without an element (:func:`myocal.stretch.calibration.seeded_start`;
#: start 0 is the table's).  A model takes :data:`AGREEING_STARTS` first, then :data:`WAVE_STARTS` more at a
#: time until that many converged starts agree on the best cost.  DM's calibration has several optima (costs 0.01718 and
#: 0.01738 seen on the shipped trials) and some starts do not converge (two of five seeds within 300
#: iterations), so it may take more
STUDY_STARTS = {"dm": 4, "hill": 2}
#: converged starts that must reach the same best cost before a model's starts end: two agreeing optima from
#: different starts are the evidence that the best one is not one start's accident
AGREEING_STARTS = 2
#: the starts a model whose converged starts do not yet agree takes in each later wave: a fixed number, not
#: the workers', so that which starts run (and the record) does not depend on the machine's cores; two, so
#: that on two cores the second one runs beside the first instead of after it (a DM start takes 30-240 s)
WAVE_STARTS = 2
#: Ipopt's iteration limit of each start of the study (a start that reaches it is reported, not converged):
#: the converged starts of the shipped trials took 49-177 iterations (DM), 159 (Hill), but a misfitting model
#: (Hill on trials with a history effect) takes more than 300; the wall-time guard bounds the time
STUDY_MAX_ITER = 1000
#: wall-time guard of each start, s (Ipopt's max_wall_time): a start whose iterations grind (MUMPS
#: refactorising a badly conditioned system, seconds per iteration) ends as not converged instead of holding
#: the study; converged starts of the shipped trials took 20-90 s, one that did not converge 144 iterations
#: in 330 s.  Only a grinding start meets it, so the study's decisions do not depend on the machine's speed
#: otherwise
STUDY_MAX_WALL_TIME_S = 180.0
#: two converged starts with costs within this relative difference reached the same optimum: the cost is
#: converged to Ipopt's acceptable level (objective change below 1e-6 relative over 10 iterations)
SAME_OPTIMUM_RTOL = 1e-4


def starts_summary(records: list, best_seed: int | None) -> dict:
    """``models.<label>.starts`` of study.json: every seeded start's record, the best cost, how many starts
    reached it (:data:`SAME_OPTIMUM_RTOL`), and the spread (min, max) over the converged starts of the
    calibration and prediction RMS and of the model's stretch peak per trial."""
    converged = [r for r in records if r["status"] in CONVERGED]
    out = {"n": len(records), "converged": len(converged), "best_seed": best_seed, "list": records}
    if not converged:
        return out
    best = min(r["cost"] for r in converged)
    out["best_cost"] = best
    out["at_best"] = sum(1 for r in converged if r["cost"] <= best + SAME_OPTIMUM_RTOL * abs(best))
    spread = {"cost": [min(r["cost"] for r in converged), max(r["cost"] for r in converged)]}
    for role in ("calibration_rms_N", "prediction_rms_N"):
        values = [r[role] for r in converged if r.get(role) is not None]
        if values:
            spread[role] = [min(values), max(values)]
    trials = sorted({t for r in converged for t in r.get("stretch_peak_model_N", {})})
    spread["stretch_peak_model_N"] = {t: [min(v), max(v)] for t in trials
                                      if (v := [r["stretch_peak_model_N"][t] for r in converged
                                                if t in r.get("stretch_peak_model_N", {})])}
    out["spread"] = spread
    return out


def _start_record(seed: int, info: dict, scores) -> dict:
    """One seeded start in ``models.<label>.starts.list``: its solve, and its errors where it converged."""
    record = {"seed": seed, "status": info["status"], "iterations": info["iterations"], "cost": info["cost"],
              "wall_time_s": info["wall_time_s"], "at_bound": info.get("at_bound", [])}
    if scores is not None:
        entry = scores[0]
        for role in ("calibration", "prediction"):
            pooled = entry.get(f"{role}_pooled")
            record[f"{role}_rms_N"] = pooled["rms_N"] if pooled else None
        record["stretch_peak_model_N"] = {name: e["stretch_peak"]["model_N"]
                                          for role in ("calibration", "prediction")
                                          for name, e in (entry.get(role) or {}).items() if e.get("stretch_peak")}
    return record


def _scores(model: StretchModel, calibration, prediction) -> tuple[dict, dict]:
    """Errors of ``model`` on both trial sets, and its forces by trial name."""
    entry, forces = {}, {}
    for role, trials in (("calibration", calibration), ("prediction", prediction)):
        pairs = []
        entry[role] = {}
        for trial in trials:
            force = model.simulate(trial)
            forces[trial.name] = force
            entry[role][trial.name] = trial_errors(trial, force)
            pairs.append((trial, force))
        entry[f"{role}_pooled"] = pooled_errors(pairs) if pairs else None
    return entry, forces


def _history_effect(models: dict) -> dict | None:
    """RMS without and with the first declared history effect whose base model is in the study."""
    for label, m in models.items():
        record = model_for(*m["model"])
        base = model_for(record.family).name
        if record.element and base in models and m["converged"] and models[base]["converged"]:
            without, with_ = models[base], m
            return {role: {"without_N": without[f"{role}_pooled"]["rms_N"], "with_N": with_[f"{role}_pooled"]["rms_N"],
                           "without_percent_of_peak": without[f"{role}_pooled"]["rms_percent_of_peak"],
                           "with_percent_of_peak": with_[f"{role}_pooled"]["rms_percent_of_peak"],
                           "without": base, "with": label}
                    for role in ("calibration", "prediction") if without[f"{role}_pooled"]}
    return None


def _jobs(todo: list, models, n_starts: dict) -> list[list]:
    """The study's work as jobs of steps ``(key, seed)``: every seeded start of a model without an element is
    a job; the models with an element follow their base's start 0 in its job (``seed`` None: started from
    it, :func:`_calibrate`), or make a job of their own where the base is not calibrated here.  The longest
    expected first."""
    jobs = []
    for key in (k for k in todo if k[1] is None):
        dependents = [(k, None) for k in todo if k[1] is not None and _base(k, models) == key]
        jobs += [[(key, seed)] + (dependents if seed == 0 else []) for seed in range(n_starts[key])]
    jobs += [[(k, None)] for k in todo if k[1] is not None and _base(k, models) not in todo]
    return sorted(jobs, key=lambda job: -sum(_expected_cost(key) for key, _ in job))


def _agreed(results: dict) -> bool:
    """Whether :data:`AGREEING_STARTS` converged starts reached the best converged cost (:data:`SAME_OPTIMUM_RTOL`)."""
    costs = [r[1]["cost"] for r, _ in results.values() if r[1]["success"]]
    return bool(costs) and sum(c <= min(costs) + SAME_OPTIMUM_RTOL * abs(min(costs)) for c in costs) >= AGREEING_STARTS


def _best_start(results: dict) -> tuple[int, tuple]:
    """The seed and ``(model, info)`` of the best converged start: the lowest seed among those within
    :data:`SAME_OPTIMUM_RTOL` of the lowest cost (which of several starts at one optimum is taken must not
    depend on the last digits of their costs), or the best failed one where none converged."""
    converged = [seed for seed, (r, _) in results.items() if r[1]["success"]]
    if not converged:
        seed = min(results, key=lambda k: (_cost(results[k][0]), k))
        return seed, results[seed][0]
    best = min(results[k][0][1]["cost"] for k in converged)
    seed = min(k for k in converged if results[k][0][1]["cost"] <= best + SAME_OPTIMUM_RTOL * abs(best))
    return seed, results[seed][0]


def run_study(calibration: list[Trial], prediction: list[Trial], models=STUDY_MODELS, max_iter: int = STUDY_MAX_ITER,
              verbose: bool = False, previous: Callable | None = None, on_fitted: Callable | None = None,
              workers: int | None = None, starts: dict | int | None = None,
              max_wall_time_s: float | None = STUDY_MAX_WALL_TIME_S):
    """Fit every model on ``calibration``, predict ``prediction``.

    Every model without an element is calibrated from up to ``starts`` seeded starts (per family, default
    :data:`STUDY_STARTS`; start 0 is the table's), until :data:`AGREEING_STARTS` converged ones agree on
    the best cost, each capped at ``max_iter`` Ipopt iterations (and ``max_wall_time_s`` seconds where
    given); the best converged start is the model, and
    ``models.<label>.starts`` records every start and the spread of the converged ones
    (:func:`starts_summary`).  A model with an element starts from its base's start-0 optimum
    (:func:`_calibrate`).  The starts run side by side (``workers``, default one per core; one after
    another when ``verbose`` shows Ipopt's output), the longest expected first, and each converged start
    is simulated on both trial sets in the worker that fitted it.  ``previous(kind, element)`` may return
    an earlier converged ``(model, info)`` to use instead of fitting; ``on_fitted(kind, element, model,
    info)`` is called in this process as soon as a model is decided (its starts done: the report writes
    the model's folder there, so an interrupted study keeps what it fitted).  Returns ``(doc, forces)``:
    the study record (``study.json`` without file names) and the forces of every converged model by
    label and trial name.  The record does not depend on ``workers``.
    """
    from ..runtime import compiled
    from ..runtime.parallel import parallel_map, partial
    from ..runtime.progress import progress

    t0 = time.perf_counter()
    models = tuple(models)
    doc = {"calibration_trials": {t.name: str(t.path) for t in calibration},
           "prediction_trials": {t.name: str(t.path) for t in prediction}, "models": {}}
    final: dict[tuple, tuple] = {}
    for key in models:
        earlier = previous(*key) if previous is not None else None
        if earlier is not None:
            final[key] = earlier

    def announce(key) -> None:
        if on_fitted is not None and final[key][1]["success"]:
            on_fitted(*key, *final[key])

    for key in models:  # the reused ones, in the study's order
        if key in final:
            announce(key)
    todo = [k for k in models if k not in final]
    per_family = STUDY_STARTS if starts is None else starts
    n_starts = {k: int(per_family.get(k[0], 1) if isinstance(per_family, dict) else per_family)
                for k in todo if k[1] is None}
    if any(n < 1 for n in n_starts.values()):
        raise ValueError(f"a model needs at least one start, got {n_starts}")
    jobs = _jobs(todo, models, {k: min(n, AGREEING_STARTS) for k, n in n_starts.items()})
    limits = {"max_iter": max_iter, "verbose": verbose, "max_wall_time_s": max_wall_time_s}
    scored: dict[tuple, tuple] = {}
    seeded: dict[tuple, dict] = {k: {} for k in n_starts}
    summaries: dict[tuple, dict] = {}

    def run_job(i):
        """A job's steps in turn, each sent as it is fitted (a model's folder is written even if a later
        step fails); a failure ends this job only and is returned, not raised, so that the other jobs run
        to their end whatever the number of workers."""
        done = {}
        try:
            for key, seed in jobs[i]:
                if seed is None:
                    result = _calibrate(key, done.get(_base(key, models), final.get(_base(key, models))),
                                        calibration, **limits)
                    scores = _scores(result[0], calibration, prediction) if result[1]["success"] else None
                else:
                    start = seeded_start(key[0], None, seed) if seed else None
                    (model, info), scores = _fit(
                        key[0], calibration, start=start, **limits,
                        then=lambda m, inf: _scores(m, calibration, prediction) if inf["success"] else None)
                    result = (model, {**info, "start": f"seed {seed}" if seed else "default"})
                    done[key] = result
                partial((key, seed, result, scores))
        except Exception as exc:  # noqa: BLE001 -- re-raised in the caller once every job has ended
            return exc
        return None

    def decide(key) -> None:
        """A model without an element, once its starts are in: the best one, and the record of all."""
        seed, final[key] = _best_start(seeded[key])
        if seeded[key][seed][1] is not None:
            scored[key] = seeded[key][seed][1]
        summaries[key] = starts_summary([_start_record(k, r[1], sc) for k, (r, sc) in sorted(seeded[key].items())],
                                        seed if final[key][1]["success"] else None)
        announce(key)

    def arrived(i, value):
        key, seed, result, scores = value
        bar.update(1)
        if seed is None:
            final[key] = result
            if scores is not None:
                scored[key] = scores
            announce(key)
        else:
            seeded[key][seed] = (result, scores)

    compiled.usable()  # an unusable compile cache is found (and reported) once, not by every worker
    failures = []
    with progress(0 if verbose else sum(n_starts.values()) + len(todo) - len(n_starts), "stretch calibrations",
                  "start") as bar:
        # in waves: each model's first AGREEING_STARTS starts (and the models with an element), then WAVE_STARTS
        # more of each model whose converged starts do not yet agree, until they do or its starts are spent
        while jobs:
            failures += parallel_map(run_job, len(jobs), workers=1 if verbose else workers, on_partial=arrived)
            if any(f is not None for f in failures):
                break
            jobs = []
            for key in n_starts:
                if key in final:
                    continue
                if _agreed(seeded[key]) or len(seeded[key]) >= n_starts[key]:
                    decide(key)
                else:
                    jobs += [[(key, seed)] for seed in range(len(seeded[key]),
                                                             min(len(seeded[key]) + WAVE_STARTS, n_starts[key]))]
    for key in seeded:  # a failed job's other starts: the model is what the starts that ran found
        if key not in final and seeded[key]:
            decide(key)
    for failure in failures:  # the first job's failure, in the jobs' order
        if failure is not None:
            raise failure
    reused = [k for k in models if k not in scored and final[k][1]["success"]]
    for key, scores in zip(reused, parallel_map(lambda i: _scores(final[reused[i]][0], calibration, prediction),
                                                len(reused), workers=1 if verbose else workers)):
        scored[key] = scores
    forces = {}
    for key in models:
        model, info = final[key]
        label = model_for(*key).name
        entry = {"model": list(key), "fit": info, "converged": bool(info["success"])}
        if key in summaries:
            entry["starts"] = summaries[key]
        doc["models"][label] = entry
        if key in scored:
            entry_scores, forces[label] = scored[key]
            entry.update({"short_length_m": model.short_length_m, "parameters": model.parameters, **entry_scores})
    history = _history_effect(doc["models"])
    if history is not None:
        doc["history_effect"] = history
    for entry in doc["models"].values():
        entry.pop("model")
    doc["limits"] = {"max_iter_per_start": max_iter, "max_wall_time_s_per_start": max_wall_time_s,
                     "hard_limit_s_per_start": hard_limit(max_wall_time_s),
                     "starts": {model_for(*k).name: n for k, n in n_starts.items()}, "agreeing_starts": AGREEING_STARTS,
                     "wave_starts": WAVE_STARTS}
    doc["wall_time_s"] = time.perf_counter() - t0
    return doc, forces


def _expected_cost(key: tuple) -> int:
    """A rough order of the calibrations' times (states per node x parameters), to start the longest first."""
    record = model_for(*key)
    return record.n_states * len(record.parameters)


__all__ = ["run_study", "starts_summary", "AGREEING_STARTS", "WAVE_STARTS", "STUDY_MODELS", "STUDY_STARTS", "STUDY_MAX_ITER", "STUDY_MAX_WALL_TIME_S"]
