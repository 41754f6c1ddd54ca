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
from .calibration import effect_start, fit
from .metrics import pooled_errors, trial_errors
from .simulation import StretchModel
from .trials import Trial

#: the models of the study: (family, effect)
STUDY_MODELS = (("hill", None), ("dm", None), ("hill", "titin"))


def _base(key: tuple, models) -> tuple | None:
    """The model without ``key``'s effect, where it is in the study too."""
    base = (key[0], None)
    return base if key[1] is not None and base in models else None


def _calibrate(key: tuple, base_fit, calibration, max_iter, verbose) -> tuple:
    """The best converged calibration of ``key`` = (family, effect), with every start's record.

    A model with an effect starts from the optimum of the model without it (``base_fit``, when that
    converged): the nested model's optimum is the natural start of the larger one, and it takes the
    titin calibration a quarter of the iterations of the default start, to the same optimum.  If
    that does not converge, or ends worse than the model without the effect, the default start is
    tried too; a model without an effect (or without a converged base) takes the default start.
    """
    kind, effect = key
    results = []
    if base_fit is not None and base_fit[1]["success"]:
        warm = fit(kind, calibration, effect=effect, start=effect_start(base_fit[0], effect), max_iter=max_iter,
                   verbose=verbose)
        results.append(("without the effect's optimum", warm))
        if warm[1]["success"] and warm[1]["cost"] <= base_fit[1]["cost"]:
            return _with_starts(results)
    results.append(("default", fit(kind, calibration, effect=effect, max_iter=max_iter, verbose=verbose)))
    return _with_starts(results)


def _with_starts(results: list) -> tuple:
    """The best converged of ``(start, (model, info))`` (or the best failed one), with every start's record."""
    converged = [(start, r) for start, r in results if r[1]["success"]]
    start, (model, info) = min(converged or results, key=lambda r: r[1][1]["cost"])
    info = {**info, "start": start, "starts": [{"start": label, "status": r[1]["status"], "cost": r[1]["cost"]}
                                               for label, r in results]}
    return model, info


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
        if record.effect and base in models and m["converged"] and models[base]["converged"]:
            without, with_ = models[base], m
            return {role: {"without_N": without[f"{role}_pooled"]["rms_N"], "with_N": with_[f"{role}_pooled"]["rms_N"],
                           "without_percent_of_peak": without[f"{role}_pooled"]["rms_percent_of_peak"],
                           "with_percent_of_peak": with_[f"{role}_pooled"]["rms_percent_of_peak"],
                           "without": base, "with": label}
                    for role in ("calibration", "prediction") if without[f"{role}_pooled"]}
    return None


def run_study(calibration: list[Trial], prediction: list[Trial], models=STUDY_MODELS, max_iter: int = 1000,
              verbose: bool = False, previous: Callable | None = None, on_fitted: Callable | None = None,
              workers: int | None = None):
    """Fit every model on ``calibration``, predict ``prediction``.

    The models of one family are calibrated in turn in one worker process, the model without an
    effect first and each model with an effect from its optimum (:func:`_calibrate`); the families
    run side by side (``workers``, default one per core; one after another when ``verbose`` shows
    Ipopt's output), the longest expected first.  Each converged model is simulated on both trial
    sets in the worker that fitted it.  ``previous(kind, effect)`` may return an earlier converged
    ``(model, info)`` to use instead of fitting; ``on_fitted(kind, effect, model, info)`` is called in
    this process as soon as a model's converged calibration arrives (the report writes the model's
    folder there, so an interrupted study keeps what it fitted).  Returns ``(doc, forces)``: the
    study record (``study.json`` without file names) and the forces of every converged model by
    label and trial name.  The record does not depend on ``workers``.
    """
    from ..numerics import compiled
    from ..numerics.parallel import parallel_map, partial
    from ..numerics.progress import progress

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
    chains: dict[str, list] = {}  # per family: the model without an effect first
    for key in sorted(todo, key=lambda k: k[1] is not None):
        chains.setdefault(key[0], []).append(key)
    chains = sorted(chains.values(), key=lambda chain: sum(map(_expected_cost, chain)), reverse=True)
    scored: dict[tuple, tuple] = {}

    def calibrate_chain(i):
        """A family's models in turn, each sent as it is fitted (its folder is written even if a later
        model of the family fails); a failure ends this family only and is returned, not raised, so
        that the other families run to their end whatever the number of workers."""
        done = {}
        try:
            for key in chains[i]:
                base = _base(key, models)
                model, info = _calibrate(key, done.get(base, final.get(base)), calibration, max_iter, verbose)
                done[key] = (model, info)
                partial((key, (model, info), _scores(model, calibration, prediction) if info["success"] else None))
        except Exception as exc:  # noqa: BLE001 -- re-raised in the caller once every family has ended
            return exc
        return None

    compiled.usable()  # an unusable compile cache is found (and reported) once, not by every worker
    with progress(0 if verbose else len(todo), "stretch calibrations", "model") as bar:
        def arrived(i, value):
            key, result, scores = value
            final[key] = result
            if scores is not None:
                scored[key] = scores
            announce(key)
            bar.update(1)

        failures = parallel_map(calibrate_chain, len(chains), workers=1 if verbose else workers, on_partial=arrived)
    for failure in failures:  # the first family's failure, in the families' order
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
        doc["models"][label] = entry
        if key in scored:
            entry_scores, forces[label] = scored[key]
            entry.update({"short_length_m": model.short_length_m, "parameters": model.parameters, **entry_scores})
    history = _history_effect(doc["models"])
    if history is not None:
        doc["history_effect"] = history
    for entry in doc["models"].values():
        entry.pop("model")
    doc["wall_time_s"] = time.perf_counter() - t0
    return doc, forces


def _expected_cost(key: tuple) -> int:
    """A rough order of the calibrations' times (states per node x parameters), to start the longest first."""
    record = model_for(*key)
    return record.n_states * len(record.parameters)


__all__ = ["run_study", "STUDY_MODELS"]
