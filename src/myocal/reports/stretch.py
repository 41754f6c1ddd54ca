"""Result files of the stretch work: ``params.json`` (a calibrated model) and ``study.json``, with reports.

``params.json`` (written by ``myocal stretch fit`` and the study, read by ``stretch predict`` and
``study --reuse``)::

    {"model": "hill" | "dm" | ..., "element": null | "titin", "short_length_m": ..., "step_s": ...,
     "parameters": {<record parameter name>: value, ...}, "fit": {...}, "trials": {...},
     "errors": {...}, "pooled_errors": {...}}

``model`` is the family of a registered muscle model (:mod:`myocal.muscle.model`) and the
parameter keys are that record's names.
"""

from __future__ import annotations

import json
from pathlib import Path

from .. import __version__
from ..errors import InputError
from ..fileio import (atomic_write_json, process_command, clear_failure_record, commit_item, failure_folder, open_growing_folder, read_user_json,
                      result_folder)
from ..muscle.model import model_for
from ..stretch.calibration import FORMULATION, START_SPREAD
from ..stretch.metrics import PHASES, pooled_errors, trial_errors
from ..stretch.simulation import STEP, StretchModel
from ..stretch.study import SAME_OPTIMUM_RTOL, STUDY_MAX_ITER, STUDY_MAX_WALL_TIME_S, STUDY_MODELS, run_study
from ..stretch.trials import Trial, trial_phases
from . import plots
from .html import Summary, write_report
from .tables import Table, cell, fmt

PARAMS_FILE = "params.json"
#: the top-level keys of a params.json (the model's, then what a fit adds)
PARAMS_KEYS = {"model", "element", "short_length_m", "step_s", "parameters", "myocal_version", "command", "fit",
               "trials", "errors", "pooled_errors", "warnings",
               "effect"}  # 0.2's name of "element", still read


def params_dict(model: StretchModel) -> dict:
    return {"model": model.kind, "element": model.element, "short_length_m": model.short_length_m,
            "step_s": model.step_s, "parameters": model.parameters}


def read_params(path) -> StretchModel:
    """The model of a ``params.json``; an :class:`InputError` naming the file if it is not one."""
    path = Path(path)
    doc = read_user_json(path, "parameter file")
    if not isinstance(doc, dict) or not isinstance(doc.get("model"), str) or not isinstance(doc.get("parameters"), dict) \
            or "short_length_m" not in doc:
        raise InputError(path, "not a myocal stretch params.json (expected 'model', 'parameters' and 'short_length_m')")
    unknown = sorted(set(doc) - PARAMS_KEYS)
    if unknown:
        raise InputError(path, f"unknown key(s) {', '.join(unknown)}; a params.json has {', '.join(sorted(PARAMS_KEYS))}")
    # "effect": the key's name in files of myocal 0.2
    if "element" in doc and "effect" in doc and doc["element"] != doc["effect"]:
        raise InputError(path, f"element {doc['element']!r} and effect {doc['effect']!r} (its 0.2 name) disagree; "
                               "keep element only")
    element, step, short = doc.get("element", doc.get("effect")), doc.get("step_s", STEP), doc["short_length_m"]
    if element is not None and not isinstance(element, str):
        raise InputError(path, f"element must be a name or null, found {element!r}")
    for key, value, lower, upper in (("step_s", step, 1e-4, 0.1), ("short_length_m", short, 1e-6, 10.0)):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not lower <= value <= upper:
            raise InputError(path, f"{key} must be a number from {lower:g} to {upper:g}, found {value!r}")
    fit = doc.get("fit")
    if isinstance(fit, dict) and fit.get("success") is False:
        raise InputError(path, "the calibration did not converge (fit.success is false); refusing its parameters")
    try:
        model_for(doc["model"], element)
        model = StretchModel(doc["model"], dict(doc["parameters"]), float(short), element, float(step))
        model.vector()
    except KeyError as exc:
        raise InputError(path, exc.args[0]) from None
    except (TypeError, ValueError) as exc:
        raise InputError(path, f"invalid value: {exc}") from None
    except InputError as exc:
        raise InputError(path, exc.message) from None
    return model


def _start_text(info: dict) -> str:
    """Where a calibration started (``fit.start_from``: a params.json; ``fit.start``: a study's choice)."""
    if info.get("start_from"):
        return f"the calibration in {info['start_from']}"
    if info.get("start") in ("without the element's optimum", "without the effect's optimum"):  # 0.3, 0.2
        return "the optimum of the model without the element (calibrated in the same study)"
    if str(info.get("start", "")).startswith("seed "):
        return (f"{info['start']} of the study's seeded starts (every free parameter drawn within a factor "
                f"{START_SPREAD:g} of the model's table)")
    return "the default (the starts of the model's table)"


def write_fit(out: Path, model: StretchModel, info: dict, trials: list[Trial], command: str | None = None) -> dict:
    """Write ``out/params.json`` (parameters, fit record, errors per trial), ``report.md`` and ``trials.png``
    as one unit."""
    with result_folder(out, "stretch-fit", [t.path for t in trials]) as tmp:
        doc = _write_fit(tmp, model, info, trials, command)
    clear_failure_record(out)
    return doc


def _write_fit(out: Path, model: StretchModel, info: dict, trials: list[Trial], command: str | None = None) -> dict:
    per_trial, curves = {}, []
    for trial in trials:
        force = model.simulate(trial)
        per_trial[trial.name] = trial_errors(trial, force)
        curves.append((trial, force))
    label = model.label
    command = command if command is not None else process_command()
    doc = {**params_dict(model), "myocal_version": __version__, "command": command, "fit": info,
           "trials": {t.name: str(t.path) for t in trials}, "errors": per_trial,
           "pooled_errors": pooled_errors(curves),
           "warnings": [w for t in trials for w in t.warnings] + list(info.get("warnings") or [])}
    plots.stretch_trials(out / "trials.png", [(t.name, t.time_s, t.force_N, {label: f}) for t, f in curves])
    lines = [f"# Stretch fit: {label} model", "", f"Ipopt: {info['status']}, {info['iterations']} iterations, "
             f"{info['wall_time_s']:.1f} s; {info['method']}.", "", f"Start: {_start_text(info)}.", "",
             f"Simulating the calibrated model reproduces the fitted forces to "
             f"{info.get('simulation_minus_fit_max_N', float('nan')):.2g} N.", ""]
    if info.get("at_bound"):
        lines += [f"At a bound (the data push beyond the allowed range): {', '.join(info['at_bound'])}.", ""]
    units = {p.name: p.unit for p in model.model.parameters}
    table = Table("Parameters", ["parameter", "value", "unit"],
                  [[k, fmt(v, ".5g"), units.get(k, "")] for k, v in model.parameters.items()]
                  + [["short_length_m", fmt(model.short_length_m, ".5g"), "m"]])
    lines += error_table({label: per_trial}) + ["", "![trials](trials.png)", ""] + table.markdown()
    lines += ["", f"Trials: {', '.join(str(t.path) for t in trials)}."]
    atomic_write_json(out / PARAMS_FILE, doc)
    pooled = doc["pooled_errors"]
    facts = [("model", label), ("method", str(info["method"])), ("start", _start_text(info)),
             ("on", f"{len(trials)} trials: " + ", ".join(t.name for t in trials)),
             ("RMS error (pooled)", f"{pooled['rms_N']:.2f} N ({pooled['rms_percent_of_peak']:.1f} % of peak)"),
             ("simulation vs fit", f"{info.get('simulation_minus_fit_max_N', float('nan')):.2g} N"),
             ("at a bound", ", ".join(info.get("at_bound", [])) or "none")]
    errors = Table("RMS error per trial", ["trial", "RMS (N)", "% of peak"],
                   [[n, fmt(e["rms_N"], ".2f"), fmt(e["rms_percent_of_peak"], ".1f")] for n, e in per_trial.items()])
    summary = Summary(title=f"Stretch fit: {label} model", facts=facts, tables=[errors, table],
                      status="warning" if doc["warnings"] or info.get("at_bound") else "ok",
                      status_text=f"converged: {info['status']}, {info['iterations']} iterations, "
                                  f"{info['wall_time_s']:.1f} s")
    write_report(out, "\n".join(lines) + "\n", summary, doc["warnings"], [t.path for t in trials], command=command,
                 result_files=[PARAMS_FILE, "trials.png"])
    return doc


def write_failure(out: Path, info: dict, trials=(), command: str | None = None) -> Path:
    """A calibration that did not converge: a folder that holds only ``failure.json`` (nothing stale):
    ``out``, or beside it where ``out`` holds earlier results (:func:`~myocal.fileio.failure_folder`)."""
    out = failure_folder(out)
    with result_folder(out, "stretch-fit", [t.path for t in trials]) as tmp:
        atomic_write_json(tmp / "failure.json", {"myocal_version": __version__,
                                                 "command": command if command is not None else process_command(),
                                                 "success": False, **info,
                                                 "warnings": [w for t in trials for w in t.warnings]})
    return Path(out) / "failure.json"


def error_table(per_model: dict) -> list[str]:
    """Markdown rows: per model and trial, RMS (N, % of peak), RMS per phase (N), peaks (N)."""
    rows = []
    for label, per_trial in per_model.items():
        for name, e in per_trial.items():
            ph, sp = e["phases"], e.get("stretch_peak") or {}
            rows.append([label, name, fmt(e["rms_N"], ".2f"), fmt(e["rms_percent_of_peak"], ".1f"),
                         *(fmt(ph.get(k), ".2f") for k in PHASES),
                         fmt(sp.get("measured_N"), ".2f"), fmt(sp.get("model_N"), ".2f")])
    return Table("Errors per trial", ["model", "trial", "RMS (N)", "% of peak", "before stretch", "during",
                                      "after stretch", "after deactivation", "stretch peak measured", "model"],
                 rows).markdown()


def _range(values, spec: str) -> str:
    low, high = values
    return f"{low:{spec}}" if f"{low:{spec}}" == f"{high:{spec}}" else f"{low:{spec}}..{high:{spec}}"


#: the columns of the seeded starts' table (report.md and report.html)
STARTS_COLUMNS = ["model", "start", "Ipopt status", "iterations", "time (s)", "cost", "calibration RMS (N)",
                  "prediction RMS (N)"]


def starts_rows(seeded: dict) -> list[list[str]]:
    """Per model and seeded start (``seeded``: label -> ``models.<label>.starts``), the cells of
    :data:`STARTS_COLUMNS`: its Ipopt status, iterations, time, cost and errors."""
    return [[label, str(r["seed"]) + (" (best)" if r["seed"] == st.get("best_seed") else ""), r["status"],
             fmt(r["iterations"], ".0f"), fmt(r["wall_time_s"], ".0f"), fmt(r["cost"], ".6g"),
             fmt(r.get("calibration_rms_N"), ".2f"), fmt(r.get("prediction_rms_N"), ".2f")]
            for label, st in seeded.items() for r in st["list"]]


def starts_table(seeded: dict) -> Table:
    """The seeded starts' table (:func:`starts_rows`), for report.md and report.html alike."""
    return Table("Seeded starts", STARTS_COLUMNS, starts_rows(seeded))


def _folder(kind: str, element) -> str:
    return model_for(kind, element).name.replace("+", "_")


def reusable(folder: Path, kind: str, element, calibration: list[Trial]):
    """A converged fit in ``folder/params.json`` of the same model on the same calibration files, of the same
    NLP formulation (:data:`~myocal.stretch.calibration.FORMULATION`), written by this myocal version (another version's physics may differ: 0.2 changed the PEE's linear term), or None."""
    path = folder / PARAMS_FILE
    if not path.is_file():
        return None
    try:
        doc = json.loads(path.read_text())
        model = read_params(path)
    except (ValueError, InputError):
        return None
    if not isinstance(doc.get("fit"), dict):
        return None
    same = (doc.get("myocal_version") == __version__ and doc.get("model") == kind and doc.get("element") == element
            and doc.get("fit", {}).get("success") and doc.get("fit", {}).get("formulation") == FORMULATION
            and doc.get("trials") == {t.name: str(t.path) for t in calibration} and model.step_s == STEP)
    return (model, {**doc["fit"], "reused_from": str(path)}) if same else None


def _stretch_window(trial: Trial):
    phases = trial_phases(trial)
    during = trial.time_s[phases["during_stretch"]]
    if during.size == 0:
        return None
    return float(during[0] - 0.4), float(during[-1] + 1.2)


def _study_figures(out: Path, calibration, prediction, forces) -> None:
    """Measured vs every converged model: whole trials and the stretches (Fig. 2-like)."""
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


def write_study(calibration: list[Trial], prediction: list[Trial], out: Path, models=STUDY_MODELS,
                max_iter: int = STUDY_MAX_ITER, verbose: bool = False, reuse: bool = False, workers: int | None = None,
                starts: dict | int | None = None, max_wall_time_s: float | None = STUDY_MAX_WALL_TIME_S,
                command: str | None = None) -> dict:
    """Run the study (:func:`myocal.stretch.study.run_study`); write ``out/study.json``, report and figures,
    and each converged model's ``out/<model>/params.json`` as soon as it is calibrated.

    ``reuse``: take a model's calibration from ``out/<model>/params.json`` when that file holds a
    converged fit of the same model on the same calibration files (written by an earlier study
    or by ``myocal stretch fit --out out/<model>``) instead of fitting again.  ``workers``: worker
    processes of the calibrations (default one per core; the study's record does not depend on it).
    """
    out = open_growing_folder(out, "stretch-study", [t.path for t in calibration + prediction])

    def previous(kind, element):
        return reusable(out / _folder(kind, element), kind, element, calibration) if reuse else None

    def on_fitted(kind, element, model, info):
        # each model's folder is complete or absent: built aside, renamed, then listed in the marker
        write_fit(out / _folder(kind, element), model, info, calibration, command)
        commit_item(out, _folder(kind, element))

    doc, forces = run_study(calibration, prediction, models, max_iter, verbose, previous, on_fitted, workers,
                            starts, max_wall_time_s)
    command = command if command is not None else process_command()
    doc = {"myocal_version": __version__, "command": command, **doc}  # as every result file
    doc["warnings"] = [w for t in calibration + prediction for w in t.warnings]
    for label, entry in doc["models"].items():
        if entry["converged"]:
            entry["params"] = f"{label.replace('+', '_')}/{PARAMS_FILE}"
    _study_figures(out, calibration, prediction, forces)
    write_report(out, study_markdown(doc), study_summary(doc), doc["warnings"],
                 [t.path for t in calibration + prediction], command=command, result_files=["study.json"])
    atomic_write_json(out / "study.json", doc)
    commit_item(out, "study.json")
    return doc


def study_summary(doc: dict) -> Summary:
    """The top of the study's report.html: each model's calibration status and errors."""
    rows = []
    for label, m in doc["models"].items():
        c, p = m.get("calibration_pooled"), m.get("prediction_pooled")
        rows.append([label, m["fit"]["status"], fmt(c["rms_N"], ".2f") if c and m["converged"] else "-",
                     fmt(c["rms_percent_of_peak"], ".1f") if c and m["converged"] else "-",
                     fmt(p["rms_N"], ".2f") if p and m["converged"] else "-",
                     fmt(p["rms_percent_of_peak"], ".1f") if p and m["converged"] else "-"])
    failed = [label for label, m in doc["models"].items() if not m["converged"]]
    facts = [("calibration trials", ", ".join(doc["calibration_trials"])),
             ("prediction trials (parameters fixed)", ", ".join(doc["prediction_trials"]) or "none")]
    for role, h in doc.get("history_effect", {}).items():
        facts.append((f"history effect, {role}", f"{h['without']} {h['without_N']:.2f} N -> {h['with']} "
                                                 f"{h['with_N']:.2f} N"))
    table = Table("Errors pooled over trials", ["model", "Ipopt status", "calibration RMS (N)", "%",
                                                "prediction RMS (N)", "%"], rows)
    starts = starts_table({label: m["starts"] for label, m in doc["models"].items() if m.get("starts")})
    tables = [table] + ([starts] if starts.rows else [])
    n = len(doc["models"])
    return Summary(title="Stretch study", facts=facts, tables=tables,
                   status="failed" if failed else ("warning" if doc["warnings"] else "ok"),
                   status_text=f"{n - len(failed)} of {n} models calibrated"
                               + (f" (NOT converged: {', '.join(failed)})" if failed else ""))


def study_markdown(doc: dict) -> str:
    lines = ["# Stretch study: Hill vs distribution-moment model, and a history effect", "",
             "Calibration trials: " + ", ".join(doc["calibration_trials"]) + ".",
             "Prediction trials (parameters fixed): " + (", ".join(doc["prediction_trials"]) or "none") + ".", "",
             "## Calibration", ""]
    # a killed start has no iterations and no cost: fmt shows them as "-"
    lines += Table("Calibration", ["model", "Ipopt status", "iterations", "time (s)", "cost", "parameters at a bound"],
                   [[label, m["fit"]["status"], fmt(m["fit"].get("iterations"), ".0f"), fmt(m["fit"].get("wall_time_s"), ".0f"),
                     fmt(m["fit"].get("cost"), ".3g"), ", ".join(m["fit"].get("at_bound", [])) or "-"]
                    for label, m in doc["models"].items()]).markdown()
    failed = [label for label, m in doc["models"].items() if not m["converged"]]
    if failed:
        lines += ["", f"Not converged (no parameters, no predictions): {', '.join(failed)}."]
    limits = doc.get("limits", {})
    seeded = {label: m["starts"] for label, m in doc["models"].items() if m.get("starts")}
    if seeded:
        cap = f"at most {limits.get('max_iter_per_start')} Ipopt iterations" + (
            f" and {limits['max_wall_time_s_per_start']:g} s" if limits.get("max_wall_time_s_per_start") else "") + (
            f" (killed at {limits['hard_limit_s_per_start']:g} s if still inside an iteration)"
            if limits.get("hard_limit_s_per_start") else "")
        lines += ["", "## Starts", "", f"Each model without an element is calibrated from seeded starts (start 0: the "
                  f"table's; the others draw every free parameter within a factor {START_SPREAD:g} of it), each {cap}, until "
                  f"{limits.get('agreeing_starts')} converged starts agree on the best cost (the starts after the first "
                  f"{limits.get('agreeing_starts')} come {limits.get('wave_starts', 1)} at a time) or the model's starts "
                  f"({', '.join(f'{k} {v}' for k, v in limits.get('starts', {}).items())}) are spent. The start at the best "
                  "converged cost (the lowest seed among those at it) is the model; the spread over the converged "
                  "starts says how unique it is.", ""]
        lines += starts_table(seeded).markdown()
        for label, st in seeded.items():
            sp = st.get("spread")
            if not sp:
                lines += ["", f"- {label}: no start converged (of {st['n']})."]
                continue
            text = (f"{label}: {st['converged']} of {st['n']} starts converged, {st['at_best']} at the best cost "
                    f"{st['best_cost']:.6g} (within {SAME_OPTIMUM_RTOL:g} relative); cost {_range(sp['cost'], '.4g')}")
            for role, name in (("calibration_rms_N", "calibration RMS"), ("prediction_rms_N", "prediction RMS")):
                if role in sp:
                    text += f", {name} {_range(sp[role], '.2f')} N"
            peaks = sp.get("stretch_peak_model_N", {})
            if peaks:
                text += "; stretch peak per trial (N): " + ", ".join(f"{cell(t)} {_range(v, '.2f')}"
                                                                      for t, v in peaks.items())
            lines += ["", f"- {text}."]
    lines += ["", "## Errors (pooled over trials; % of the mean peak force)", ""]
    pooled = [(label, m["calibration_pooled"], m.get("prediction_pooled") or {})
              for label, m in doc["models"].items() if m["converged"]]
    lines += Table("Errors (pooled)", ["model", "calibration RMS (N)", "%", "prediction RMS (N)", "%"],
                   [[label, fmt(c["rms_N"], ".2f"), fmt(c["rms_percent_of_peak"], ".1f"), fmt(p.get("rms_N"), ".2f"),
                     fmt(p.get("rms_percent_of_peak"), ".1f")] for label, c, p in pooled]).markdown() if pooled else \
        ["No model converged: no errors to show."]
    if "history_effect" in doc:
        lines += ["", "## History effect before/after", ""]
        for role, h in doc["history_effect"].items():
            lines.append(f"- {role}: {h['without']} {h['without_N']:.2f} N ({h['without_percent_of_peak']:.1f} %) -> "
                         f"{h['with']} {h['with_N']:.2f} N ({h['with_percent_of_peak']:.1f} %)")
    for role in ("calibration", "prediction"):
        per_model = {label: m[role] for label, m in doc["models"].items() if m["converged"] and m.get(role)}
        if per_model:
            lines += ["", f"## Per trial and phase: {role}", ""] + error_table(per_model)
            lines += ["", f"![{role} stretches]({role}_stretches.png)", "", f"![{role} trials]({role}_trials.png)"]
    return "\n".join(lines) + "\n"


__all__ = ["read_params", "write_fit", "write_failure", "write_study", "params_dict", "error_table",
           "study_markdown", "reusable"]
