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
from .calibration import fit, free_parameters
from .metrics import pooled_errors, trial_errors
from .simulation import StretchModel
from .trials import Trial

#: the models of the study: (family, effect)
STUDY_MODELS = (("hill", None), ("dm", None), ("hill", "titin"))


def _calibrate(kind, effect, calibration, without_effect, max_iter, verbose):
    """The best converged fit of ``kind`` + ``effect``; a model with an effect must not end worse than
    the same model without it, so it is refitted from that model's optimum if it does."""
    results = [fit(kind, calibration, effect=effect, max_iter=max_iter, verbose=verbose)]
    if effect is not None and without_effect is not None:
        base, base_info = without_effect
        if not results[0][1]["success"] or results[0][1]["cost"] > base_info["cost"]:
            extra = {n: v[0] for n, v in free_parameters(kind, effect).items() if n not in base.parameters}
            start = StretchModel(kind, {**base.parameters, **extra}, base.short_length_m, effect)
            results.append(fit(kind, calibration, effect=effect, start=start, max_iter=max_iter, verbose=verbose))
    converged = [r for r in results if r[1]["success"]]
    model, info = min(converged or results, key=lambda r: r[1]["cost"])
    info = {**info, "starts": [{"start": "default" if i == 0 else "without the effect's optimum",
                                "status": r[1]["status"], "cost": r[1]["cost"]} for i, r in enumerate(results)]}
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
              verbose: bool = False, previous: Callable | None = None, on_fitted: Callable | None = None):
    """Fit every model on ``calibration``, predict ``prediction``.

    ``previous(kind, effect)`` may return an earlier converged ``(model, info)`` to use instead of
    fitting; ``on_fitted(kind, effect, model, info)`` is called after each converged calibration
    (the report writes the model's folder there, so an interrupted study keeps what it fitted).
    Returns ``(doc, forces)``: the study record (``study.json`` without file names) and the
    forces of every converged model by label and trial name.
    """
    t0 = time.perf_counter()
    doc = {"calibration_trials": {t.name: str(t.path) for t in calibration},
           "prediction_trials": {t.name: str(t.path) for t in prediction}, "models": {}}
    forces, fitted = {}, {}
    for kind, effect in models:
        label = model_for(kind, effect).name
        earlier = previous(kind, effect) if previous is not None else None
        if earlier is not None:
            model, info = earlier
        else:
            model, info = _calibrate(kind, effect, calibration, fitted.get((kind, None)), max_iter, verbose)
        entry = {"model": [kind, effect], "fit": info, "converged": bool(info["success"])}
        doc["models"][label] = entry
        if not info["success"]:
            continue
        fitted[(kind, effect)] = (model, info)
        if on_fitted is not None:
            on_fitted(kind, effect, model, info)
        scores, forces[label] = _scores(model, calibration, prediction)
        entry.update({"short_length_m": model.short_length_m, "parameters": model.parameters, **scores})
    history = _history_effect(doc["models"])
    if history is not None:
        doc["history_effect"] = history
    for entry in doc["models"].values():
        entry.pop("model")
    doc["wall_time_s"] = time.perf_counter() - t0
    return doc, forces


__all__ = ["run_study", "STUDY_MODELS"]
