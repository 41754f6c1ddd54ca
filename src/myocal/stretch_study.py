"""The stretch study: calibrate Hill, DM and Hill + titin on some trials, predict others, report.

This repeats the seed paper's comparison on the Herzog & Leonard (2002) recordings: each
model is calibrated on the calibration trials (3 mm/s) with :func:`myocal.stretch_fit.fit`,
then predicts the prediction trials (9 mm/s) with its parameters fixed.  The Hill model
with the titin-like element (:mod:`myocal.muscle.titin`, a declared history effect) is
the loop's "after": the error of Hill vs Hill + titin is reported on both sets.  A model
whose calibration does not converge is reported as such and predicts nothing.
"""

from __future__ import annotations

import json
import time
from pathlib import Path


from .errors import InputError
from .fileio import atomic_write_json, atomic_write_text
from .stretch import STEP, Trial
from .stretch_fit import (StretchModel, error_table, errors, fit, free_parameters, model_label, pooled_errors,
                          trial_phases, write_fit)

#: the models of the study: (kind, effect)
STUDY_MODELS = (("hill", None), ("dm", None), ("hill", "titin"))


def _stretch_window(trial: Trial):
    phases = trial_phases(trial)
    during = trial.time_s[phases["during_stretch"]]
    if during.size == 0:
        return None
    return float(during[0] - 0.4), float(during[-1] + 1.2)


def _reusable(folder: Path, kind: str, effect, calibration: list[Trial]):
    """A converged fit in ``folder/params.json`` of the same model on the same calibration files, or None."""
    path = folder / "params.json"
    if not path.is_file():
        return None
    try:
        doc = json.loads(path.read_text())
        model = StretchModel.from_json(path)
    except (ValueError, InputError):
        return None
    same = (doc.get("model") == kind and doc.get("effect") == effect and doc.get("fit", {}).get("success")
            and doc.get("trials") == {t.name: str(t.path) for t in calibration} and model.step_s == STEP)
    return (model, doc["fit"]) if same else None


def run_study(calibration: list[Trial], prediction: list[Trial], out: Path, models=STUDY_MODELS,
              max_iter: int = 1000, verbose: bool = False, reuse: bool = False) -> dict:
    """Fit every model on ``calibration``, predict ``prediction``; write ``out/study.json``, report and figures.

    ``reuse``: take a model's calibration from ``out/<model>/params.json`` when that file holds a
    converged fit of the same model on the same calibration files (written by an earlier study
    or by ``myocal stretch fit --out out/<model>``) instead of fitting again.
    """
    from . import plots

    t0 = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    doc = {"calibration_trials": {t.name: str(t.path) for t in calibration},
           "prediction_trials": {t.name: str(t.path) for t in prediction}, "models": {}}
    forces = {}  # label -> trial name -> force
    fitted, fitted_cost = {}, {}
    for kind, effect in models:
        starts = [None]
        if effect is not None and (kind, None) in fitted:
            # a second start, used if the default one ends worse than the model without the
            # effect: the calibrated model without it (the fits then differ only by the effect)
            base = fitted[(kind, None)]
            starts.append(StretchModel(kind, {**base.parameters, **{
                n: v[0] for n, v in free_parameters(kind, effect).items() if n not in base.parameters}},
                base.short_length_m, effect))
        folder = kind + (f"_{effect}" if effect else "")
        previous = _reusable(out / folder, kind, effect, calibration) if reuse else None
        if previous is not None:
            model, info = previous
            info = {**info, "reused_from": str(out / folder / "params.json")}
        else:
            results = [fit(kind, calibration, effect=effect, max_iter=max_iter, verbose=verbose)]
            base_cost = fitted_cost.get((kind, None))
            if len(starts) > 1 and (not results[0][1]["success"] or results[0][1]["cost"] > base_cost):
                # the model with the effect contains the one without: it must not end worse
                results.append(fit(kind, calibration, effect=effect, start=starts[1], max_iter=max_iter,
                                   verbose=verbose))
            converged = [r for r in results if r[1]["success"]]
            model, info = min(converged or results, key=lambda r: r[1]["cost"])
            info = {**info, "starts": [{"start": "default" if i == 0 else "without the effect's optimum",
                                        "status": r[1]["status"], "cost": r[1]["cost"]}
                                       for i, r in enumerate(results)]}
        label = model_label(model)
        entry = {"fit": info}
        if not info["success"]:
            entry["converged"] = False
            doc["models"][label] = entry
            continue
        fitted[(kind, effect)] = model
        fitted_cost[(kind, effect)] = info["cost"]
        write_fit(out / folder, model, info, calibration)
        entry.update({"converged": True, "params": f"{folder}/params.json", "short_length_m": model.short_length_m,
                      "parameters": model.parameters})
        forces[label] = {}
        for role, trials in (("calibration", calibration), ("prediction", prediction)):
            pairs = []
            entry[role] = {}
            for trial in trials:
                force = model.simulate(trial)
                forces[label][trial.name] = force
                entry[role][trial.name] = errors(trial, force)
                pairs.append((trial, force))
            entry[f"{role}_pooled"] = pooled_errors(pairs) if pairs else None
        doc["models"][label] = entry
    if "hill" in forces and "hill+titin" in forces:
        doc["history_effect"] = {
            role: {"without_N": doc["models"]["hill"][f"{role}_pooled"]["rms_N"],
                   "with_N": doc["models"]["hill+titin"][f"{role}_pooled"]["rms_N"],
                   "without_percent_of_peak": doc["models"]["hill"][f"{role}_pooled"]["rms_percent_of_peak"],
                   "with_percent_of_peak": doc["models"]["hill+titin"][f"{role}_pooled"]["rms_percent_of_peak"]}
            for role in ("calibration", "prediction") if doc["models"]["hill"][f"{role}_pooled"]}
    # figures: measured vs every converged model, whole trials and the stretches (Fig. 2-like)
    for role, trials in (("calibration", calibration), ("prediction", prediction)):
        if not trials:
            continue
        plots.stretch_trials(out / f"{role}_trials.png", [(t.name, t.time_s, t.force_N,
                                                            {lab: f[t.name] for lab, f in forces.items()})
                                                           for t in trials])
        panels = [(t.name, t.time_s, t.force_N, {lab: f[t.name] for lab, f in forces.items()}, _stretch_window(t))
                  for t in trials if _stretch_window(t) is not None]
        if panels:
            plots.stretch_transients(out / f"{role}_stretches.png", panels,
                                     f"{role}: measured and simulated force around the stretch")
    doc["wall_time_s"] = time.perf_counter() - t0
    atomic_write_text(out / "report.md", _report(doc))
    atomic_write_json(out / "study.json", doc)
    return doc


def _report(doc: dict) -> str:
    lines = ["# Stretch study: Hill vs distribution-moment model, and a history effect", "",
             "Calibration trials: " + ", ".join(doc["calibration_trials"]) + ".",
             "Prediction trials (parameters fixed): " + (", ".join(doc["prediction_trials"]) or "none") + ".", "",
             "## Calibration", "", "| model | Ipopt status | iterations | time (s) | cost | parameters at a bound |",
             "|---|---|---|---|---|---|"]
    for label, m in doc["models"].items():
        f = m["fit"]
        lines.append(f"| {label} | {f['status']} | {f['iterations']} | {f['wall_time_s']:.0f} | {f['cost']:.3g} | "
                     f"{', '.join(f.get('at_bound', [])) or '-'} |")
    failed = [label for label, m in doc["models"].items() if not m["converged"]]
    if failed:
        lines += ["", f"Not converged (no parameters, no predictions): {', '.join(failed)}."]
    lines += ["", "## Errors (pooled over trials; % of the mean peak force)", "",
              "| model | calibration RMS (N) | % | prediction RMS (N) | % |", "|---|---|---|---|---|"]
    for label, m in doc["models"].items():
        if not m["converged"]:
            continue
        c, p = m["calibration_pooled"], m.get("prediction_pooled")
        lines.append(f"| {label} | {c['rms_N']:.2f} | {c['rms_percent_of_peak']:.1f} | "
                     + (f"{p['rms_N']:.2f} | {p['rms_percent_of_peak']:.1f} |" if p else "- | - |"))
    if "history_effect" in doc:
        lines += ["", "## History effect (titin-like element) before/after", ""]
        for role, h in doc["history_effect"].items():
            lines.append(f"- {role}: Hill {h['without_N']:.2f} N ({h['without_percent_of_peak']:.1f} %) -> "
                         f"Hill + titin {h['with_N']:.2f} N ({h['with_percent_of_peak']:.1f} %)")
    for role in ("calibration", "prediction"):
        per_model = {label: m[role] for label, m in doc["models"].items() if m["converged"] and m.get(role)}
        if per_model:
            lines += ["", f"## Per trial and phase: {role}", ""] + error_table(per_model)
            lines += ["", f"![{role} stretches]({role}_stretches.png)", "", f"![{role} trials]({role}_trials.png)"]
    return "\n".join(lines) + "\n"


__all__ = ["run_study", "STUDY_MODELS"]
