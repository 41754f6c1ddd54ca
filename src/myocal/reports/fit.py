"""Outputs of ``myocal fit``: fit.json, report.md, figures, the resolved problem."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .. import __version__
from ..body.leg import ALL_TASKS, ANGLE_COLUMNS, PASSIVE_TASKS, load_leg
from ..fileio import atomic_write_json, atomic_write_text, clear_failure_record, failure_folder, read_user_json, result_folder, process_command
from ..isometric.solve import FitResult, operating_summary, result_warnings
from ..isometric.moments import hip_extension_map
from ..isometric.subjects import subject_digest, sweeps
from ..isometric.problem import STRENGTH_SCALE, resolved_toml
from ..isometric.uncertainty import CHI2_95, combination_text
from ..runtime.parallel import parallel_map
from ..muscle.hill import HILL_PARAMETER_UNITS
from . import plots
from .html import Summary, listing, write_report

from ..body.parameter_sets import JSON_KEYS, leg_from_fit  # noqa: F401  (leg_from_fit: re-exported)
from .tables import Table, fmt, json_number


def json_key(name: str) -> str:
    return JSON_KEYS.get(name, name)


def unit_of(parameter) -> str:
    if parameter.effect:
        return parameter.unit
    return "1" if parameter.name == STRENGTH_SCALE else HILL_PARAMETER_UNITS[parameter.name]


def _muscles_dict(result: FitResult) -> dict:
    """Per muscle: the shared fitted (or fixed) values, the published width and slack, what was fitted."""
    published = load_leg()
    fitted_names = sorted({e.parameter.name for e in result.estimates
                           if e.parameter.name != STRENGTH_SCALE and e.parameter.effect is None})
    muscles = {}
    for m in result.ident.leg.muscles:
        entry = {}
        for name in sorted(set(fitted_names) | {"fiber_width", "tendon_slack_length"}):
            shared = [e for e in result.estimates if e.parameter.name == name and e.parameter.muscle == m.name
                      and e.parameter.subject is None]
            if shared or not any(e.parameter.name == name and e.parameter.muscle == m.name for e in result.estimates):
                entry[json_key(name)] = result.value(name, m.name)
        if m.name in published.muscle_names:
            pub = published.muscles[published.index(m.name)].parameters
            entry["published"] = {json_key(n): getattr(pub, n) for n in ("fiber_width", "tendon_slack_length")}
        entry["fitted"] = [json_key(e.parameter.name) for e in result.estimates
                           if e.parameter.muscle == m.name and e.parameter.subject is None and e.parameter.effect is None]
        muscles[m.name] = entry
    return muscles


def _subjects_dict(result: FitResult) -> dict:
    """Per subject: strength scale, RMS per task (fitted, start, % of the task's peak), files, own parameters."""
    subjects = {}
    for s_index, subject in enumerate(result.ident.subjects):
        tasks = subject.data.task_set
        per_task = {t.value: json_number(result.rms_Nm(s_index, t)) for t in tasks}
        start_task = {t.value: json_number(result.rms_Nm(s_index, t, start=True)) for t in tasks}
        peak = {t.value: float(np.abs(subject.data.select(t).moment_Nm).max()) for t in tasks}
        passive = passive_sweep_errors(result, s_index)
        entry = {
            "strength_scale": result.value(STRENGTH_SCALE, None, subject.id),
            "rms_Nm": {**per_task, "all": json_number(result.rms_Nm(s_index))},
            "rms_percent_of_peak": {t: json_number(100 * v / peak[t]) if v is not None and peak[t] > 0 else None
                                    for t, v in per_task.items()},
            "start_rms_Nm": {**start_task, "all": json_number(result.rms_Nm(s_index, start=True))},
            "height_m": subject.height_m,
            "body_mass_kg": subject.body_mass_kg,
            "folder": str(subject.path),
            "data_file": str(subject.path / "isometric.csv") if any(not t.passive for t in tasks) else None,
            "data_sha256": subject_digest(subject),
        }
        if passive:
            entry["passive_file"] = str(subject.path / "passive.csv")
            entry["passive_sweeps"] = passive
        own = [e for e in result.estimates if e.parameter.subject == subject.id and e.parameter.muscle
               and e.parameter.effect is None]
        for e in own:
            entry.setdefault("muscles", {}).setdefault(e.parameter.muscle, {})[json_key(e.parameter.name)] = e.value
        subjects[subject.id] = entry
    return subjects


def _prior_dict(e) -> dict | None:
    f = e.parameter
    if not f.has_prior:
        return None
    ratio = None if e.standard_error is None else e.standard_error / f.prior_sd
    shift = (e.value - f.prior_mean) / f.prior_sd
    # if the prior is right, value - mean has variance sd^2 - posterior sd^2 (linear-Gaussian), not sd^2
    conflict_z = shift / np.sqrt(max(1 - ratio ** 2, 1e-12)) if ratio is not None and ratio < 1 else shift
    return {"mean": f.prior_mean, "sd": f.prior_sd, "source": f.prior_source,
            "shift_in_prior_sd": shift,
            "posterior_sd_over_prior_sd": json_number(ratio),
            # a posterior SD above half the prior's: the data add little precision, the prior holds it
            "held_by_prior": None if ratio is None else bool(ratio > 0.5),
            "conflict_z": float(conflict_z),
            # the estimate lies further from the prior mean than a right prior would put it (|z| > 2)
            "prior_data_conflict": bool(abs(conflict_z) > 2)}


def _profile_dict(e) -> dict | None:
    pr = e.profile
    if pr is None:
        return None
    return {"values": pr.values, "delta_chi2": pr.delta_chi2, "threshold": pr.threshold,
            "open_reasons": pr.open_reasons, "jumps": pr.jumps,
            "solves": pr.solves,
            "failed_solves": pr.failed_solves, "lower_cost_found": pr.lower_cost_found}


def _parameters_list(result: FitResult) -> list[dict]:
    out = []
    for e in result.estimates:
        entry = {
            "label": e.parameter.label, "name": e.parameter.name, "muscle": e.parameter.muscle,
            "subject": e.parameter.subject, "effect": e.parameter.effect, "unit": unit_of(e.parameter),
            "value": e.value, "start": e.parameter.start, "lower": json_number(e.parameter.lower),
            "upper": json_number(e.parameter.upper), "scale": e.parameter.scale, "standard_error": json_number(e.standard_error),
            "at_bound": e.at_bound, "reason": e.reason}
        entry.update({k: (json_number(v) if k.startswith("ci95") else v) for k, v in e.interval().items()})
        entry["prior"] = _prior_dict(e)
        entry["profile"] = _profile_dict(e)
        out.append(entry)
    return out


def noise_dict(result: FitResult) -> dict:
    """What the standard errors and intervals assume about the noise, and how the residual compares."""
    spec, info = result.ident.spec, result.information
    if info is None:
        return {"source": None}
    chi2_per_dof = info.chi2 / info.dof if info.dof > 0 else None
    doc = {"source": "declared" if spec.noise_declared else "residual",
           "noise_sd_Nm": spec.noise_sd_Nm, "noise_sd_relative": spec.noise_sd_relative,
           "weighting": spec.weighting, "residual_sd_weighted": json_number(np.sqrt(info.chi2 / info.dof))
           if info.dof > 0 else None, "dof": info.dof, "noise_sd_weighted": json_number(np.sqrt(info.noise_variance))}
    if spec.noise_declared:
        doc["chi2_per_dof"] = json_number(chi2_per_dof)
        c = float("nan") if chi2_per_dof is None else chi2_per_dof
        if c > 2:
            verdict = ("The residual is larger than the declared noise: the model misses something the data show, "
                       "and intervals from the declared noise are too narrow.")
        elif c < 0.5:
            verdict = ("The residual is smaller than the declared noise: the declared SD overstates the scatter of "
                       "these data (a between-subject SD declared for a group-mean curve, say), and the intervals "
                       "are those of a new subject from the population rather than of this curve: conservative.")
        else:
            verdict = "The residual is about as large as the declared noise."
        doc["statement"] = f"Intervals use the declared noise (chi-square per degree of freedom {c:.2f}). {verdict}"
    else:
        doc["statement"] = (
            "No noise was declared: standard errors and intervals take the weighted residual as the noise. "
            "On smooth curves without measurement noise (group-mean polynomials such as the shipped "
            "Anderson et al. 2007 subjects) the residual is model misfit, not noise, and the intervals describe "
            "how far a parameter may move before the misfit grows by that much, not a sampling uncertainty; "
            "declare [objective] noise_sd_Nm or noise_sd_relative (e.g. the between-subject SD of the source) "
            "for intervals of a population.")
    return doc


def _identifiability_dict(result: FitResult) -> dict:
    info = result.information
    doc = {
        "identifiable": result.identifiable,
        "at_bound": [e.parameter.label for e in result.estimates if e.at_bound],
        "method": "Gauss-Newton covariance s^2 (J^T J)^-1 of the interior parameters, J the total derivative "
                  "of the weighted moment errors (equilibria eliminated by the implicit function theorem); "
                  "identifiability from the eigenvectors of the scaled Fisher information J_z^T J_z / s^2 "
                  "(z = value / scale): a direction with an eigenvalue below 1e-8 of the largest is not "
                  "identifiable; priors add (scale / sd)^2 to the diagonal",
        "residual_sd_weighted": json_number(result.noise_sd_weighted),
    }
    if info is not None:
        doc["condition_number"] = json_number(info.condition_number)
        doc["insensitive"] = list(info.insensitive)
        doc["directions"] = [{**d, "text": combination_text(d["combination"]),
                              "separating_data": separating_data(result, d["combination"])}
                             for d in info.directions]
    return doc


def separating_data(result: FitResult, combination: dict) -> str:
    """In words: which measurements would tell the parameters of a direction apart."""
    ident = result.ident
    free = {f.label: f for f in ident.free}
    params = [free[label] for label in combination if label in free]
    muscles = sorted({f.muscle for f in params if f.muscle}, key=ident.leg.muscle_names.index)
    subjects = sorted({f.subject for f in params if f.subject})
    ranges = ident.joint_ranges()
    joints = ("hip", "knee", "ankle")

    def crossed(m):
        muscle = ident.leg.muscles[ident.leg.index(m)]
        return [joints[i] for i in range(3) if muscle.spans(i)]

    def measured(j):
        lo, hi = np.degrees(ranges[j])
        return f"{j} {lo:.0f} to {hi:.0f} deg"

    info = result.information
    if info is not None and params and all(f.label in info.insensitive for f in params):
        return (f"the data are insensitive to these parameters ({', '.join(muscles) or 'their muscles'} "
                f"{'carries' if len(muscles) == 1 else 'carry'} almost no force "
                "at the fitted values): data where those muscles work near their optimal length, or the profile "
                "likelihood (`--profile`), which shows the cost at other values, tell more")
    if not muscles:
        return ("these parameters change the moments alike; data from other tasks or subjects would separate them")
    spanned = sorted({j for m in muscles for j in crossed(m)}, key=joints.index)
    common = sorted(set.intersection(*(set(crossed(m)) for m in muscles)), key=joints.index) if muscles else []
    passive_element = all(f.name.startswith("pee_") for f in params)
    text = []
    if len(params) == 1:
        f = params[0]
        text.append(f"the moments barely change with {f.label} over the measured postures: "
                    + ("passive moments further towards the ends of the range, where its fibres are stretched, "
                       "would determine it" if passive_element else
                       f"moments over a wider range of {' and '.join(spanned)} angles would determine it"))
    elif passive_element and len(muscles) == 1:
        text.append(f"{muscles[0]}'s passive-element parameters trade against each other: passive moments further "
                    f"towards the ends of the {' and '.join(spanned)} range, where its fibres are stretched more, "
                    "would separate them")
    elif len(muscles) == 1:
        m = muscles[0]
        text.append(f"{m}'s parameters trade against each other over the measured postures "
                    f"({', '.join(measured(j) for j in spanned)}): moments over a wider range of "
                    f"{' and '.join(spanned)} angles, where its fibres work further from their optimal length, "
                    "would separate them")
    elif common:
        text.append(f"{', '.join(muscles)} act together at the {' and '.join(common)}: postures that lengthen one "
                    "of them but not the others (a bi-articular muscle's other joint moved, e.g. knee moments at "
                    "several hip angles) would separate them")
    else:
        text.append(f"{', '.join(muscles)} cross different joints ({', '.join(spanned)}) and trade against each "
                    "other only through what they share (the subjects' strength scales): tasks that load them in "
                    "other proportions would separate them")
    if subjects:
        text.append(f"the strength of {', '.join(subjects)} takes part: a task of those subjects that loads the "
                    "muscles differently would separate strength from the muscle parameters")
    return "; ".join(text)


def calibration_dict(spec) -> dict | None:
    """When the problem's parameter set is a fit.json (a calibration applied to new subjects): that fit's
    own errors, to set beside the new subjects'."""
    path = Path(spec.parameter_set)
    if path.suffix.lower() != ".json" or not path.is_file():
        return None
    doc = read_user_json(path, "fit.json")
    per_task: dict[str, list] = {}
    for s in (doc.get("subjects") or {}).values():
        for task, v in (s.get("rms_Nm") or {}).items():
            if task != "all" and isinstance(v, (int, float)):
                per_task.setdefault(task, []).append(float(v))
    return {"fit_file": str(path), "problem": doc.get("problem"), "rms_Nm": doc.get("rms_Nm"),
            "subjects": list((doc.get("subjects") or {}).keys()),
            "rms_per_task_Nm": {t: float(np.sqrt(np.mean(np.square(v)))) for t, v in per_task.items()}}


def fit_dict(result: FitResult, resolved_name: str = "problem_resolved.toml", command: str | None = None) -> dict:
    """The content of ``fit.json``."""
    spec, leg = result.ident.spec, result.ident.leg
    constraints, operating = operating_summary(result)
    muscles = _muscles_dict(result)
    for name, entry in operating.items():
        muscles.setdefault(name, {}).update(entry)
    return {
        "myocal_version": __version__,
        "command": command if command is not None else process_command(),
        "problem": spec.name,
        "problem_file": str(spec.path),
        "resolved_problem": resolved_name,
        "success": bool(result.success),
        "status": result.status,
        "iterations": result.iterations,
        "wall_time_s": result.wall_time_s,
        "cost": result.cost,
        "model": {"parameter_set": spec.parameter_set, "force_length": spec.options.force_length.value,
                  "parallel_elastic": spec.options.parallel_elastic, "reference_height_m": leg.height_m,
                  "source": leg.source, "fixed_from_morphology": list(spec.from_morphology)},
        "rms_Nm": json_number(result.rms_Nm()),
        "start_rms_Nm": json_number(result.rms_Nm(start=True)),
        "muscles": muscles,
        "constraints": constraints,
        "subjects": _subjects_dict(result),
        "parameters": _parameters_list(result),
        "correlation": {"labels": result.correlation_labels,
                        "matrix": [[json_number(v) for v in row] for row in np.asarray(result.correlation)]},
        "identifiability": _identifiability_dict(result),
        "noise": noise_dict(result),
        "priors": None if result.prior_stage is None and not any(e.parameter.has_prior for e in result.estimates)
        else {"prior_free_stage": result.prior_stage,
              "method": "MAP: Gaussian priors as penalties 0.5 s^2 ((value - mean) / sd)^2 on the cost; with an "
                        "undeclared noise s^2 comes from a first, prior-free fit (prior_free_stage)"},
        "calibration": calibration_dict(spec),
        "equilibrium_mismatch_Nm": json_number(result.equilibrium_mismatch_Nm),
        "multistart": {"starts": starts_json(result.starts), "best_start": result.best_start,
                       "starts_at_best_cost": result.n_starts_at_best},
        # measured on this machine (the pace of the declared start), so apart from "multistart"
        "random_start_limits": result.random_start_limits,
        "ipopt_options": result.ipopt_options,
        "warnings": [w for s in result.ident.subjects for w in s.warnings] + list(leg.warnings)
        + result_warnings(result),
    }


def starts_json(starts: list) -> list:
    """A multistart's records as JSON holds them: a start whose cost Ipopt left NaN or infinite has none."""
    return [{**s, "cost": json_number(s.get("cost"))} for s in starts]


def _inputs(result: FitResult) -> list:
    return _inputs_of(result.ident)


def _inputs_of(ident) -> list:
    return ident.spec.input_paths() + [s.path for s in ident.subjects]


def write_failure(out: Path, result: FitResult, command: str | None = None) -> Path:
    """A failed fit: a folder that holds only ``failure.json``; ``out`` itself, or beside it where ``out``
    holds earlier results, which a failure does not replace (:func:`~myocal.fileio.failure_folder`)."""
    return write_failure_record(out, result.ident, result.status, result.iterations, result.wall_time_s,
                                result.starts, command)


def write_failure_record(out: Path, ident, status: str, iterations, wall_time_s, starts, command: str | None = None,
                         message: str = "the identification did not converge; no parameters are reported") -> Path:
    """:func:`write_failure` from its parts: also for a fit that ended without a result to hold them (every
    start without an equilibrium, or killed: :class:`~myocal.errors.ConvergenceError` with its ``starts``).
    ``starts``: every start's record (fit.json's ``multistart.starts``), or None."""
    out = failure_folder(out)
    with result_folder(out, "fit", _inputs_of(ident)) as tmp:
        atomic_write_json(tmp / "failure.json", {
            "myocal_version": __version__, "command": command if command is not None else process_command(),
            "success": False, "status": status, "iterations": iterations, "wall_time_s": wall_time_s,
            "problem_file": str(ident.spec.path), "message": message,
            **({"starts": starts_json(starts)} if starts is not None else {}),
            "warnings": [w for s in ident.subjects for w in s.warnings]})
    return Path(out) / "failure.json"


#: Which figures a fit report draws: ``default`` the one a reader looks at first (fast),
#: ``all`` also per-subject curves, residuals, hip-knee maps and the widths.
FIGURE_SETS = ("default", "all", "none")


def write_fit(out: Path, result: FitResult, figures: str = "default", command: str | None = None) -> dict:
    """``fit.json``, ``report.md``, figures and ``problem_resolved.toml``, written as one unit."""
    if figures not in FIGURE_SETS:
        raise ValueError(f"figures must be one of {FIGURE_SETS}, not {figures!r}")
    ident = result.ident
    with result_folder(out, "fit", _inputs(result)) as tmp:
        atomic_write_text(tmp / "problem_resolved.toml", resolved_toml(ident.spec, [s.path for s in ident.subjects]))
        doc = fit_dict(result, command=command)
        doc["figures"] = [] if figures == "none" else _figures(tmp, result, doc, everything=figures == "all")
        atomic_write_json(tmp / "fit.json", doc)
        write_report(tmp, report_markdown(doc, result), fit_summary(doc), doc["warnings"], _inputs(result),
                     command=doc["command"], result_files=["fit.json", "problem_resolved.toml"] + doc["figures"])
    clear_failure_record(out)
    return doc


def _interval_note(p: dict) -> str:
    if p.get("at_bound"):
        return f"at its {p['at_bound']} bound"
    if p.get("reason"):
        return p["reason"].split(":")[0]
    if p.get("open_at"):
        return f"interval open at {p['open_at']}"
    return ""


def parameter_rows(parameters: list[dict]) -> list[list[str]]:
    """Summary rows ``parameter, value, 95 % interval, note`` of a result's parameter list."""
    rows = []
    for p in parameters:
        # as the Markdown's table: a missing end of an interval that has a method is open (a bound or a flat profile)
        lo, hi, method = p.get("ci95_lower"), p.get("ci95_upper"), p.get("ci_method")
        ci = (f"{'open' if lo is None else fmt(lo, '.4g')} .. {'open' if hi is None else fmt(hi, '.4g')}"
              if method else "-")
        rows.append([p["label"], fmt(p["value"], '.4g') + (f" {p['unit']}" if p.get("unit") and not p["unit"].startswith("1") else ""),
                     ci, _interval_note(p)])
    return rows


def fit_summary(doc: dict) -> Summary:
    """The top of report.html: what was fitted on what, Ipopt's status, error per subject and task, parameters."""
    subjects = doc["subjects"]
    tasks = [t.value for t in ALL_TASKS if any(t.value in s["rms_Nm"] for s in subjects.values())]
    shown = list(subjects.items())[:12]
    error = Table("RMS error per subject and task (N m)", ["subject"] + tasks + ["all"],
                  [[sid] + [fmt(s["rms_Nm"].get(t), ".1f") for t in tasks] + [fmt(s["rms_Nm"]["all"], ".1f")]
                   for sid, s in shown],
                  note=f"{len(subjects) - len(shown)} more subjects in the table below" if len(subjects) > len(shown)
                  else "")
    params = Table("Parameters with 95 % intervals", ["parameter", "value", "95 % interval", "note"],
                   parameter_rows(doc["parameters"]),
                   note=f"intervals: {doc['parameters'][0]['ci_method'] if doc['parameters'] else '-'}; "
                        f"noise: {doc['noise']['source']}" if doc.get("noise") else "")
    ok = doc["success"]
    model = doc["model"]
    facts = [("problem", f"{doc['problem']} ({doc['problem_file']})"),
             ("fitted", f"{len(doc['parameters'])} free parameters: "
                        + ", ".join(sorted({p['name'] for p in doc['parameters']}))),
             ("on", f"{len(subjects)} subjects: {listing(subjects)}"),
             ("model", f"parameter set {model['parameter_set']}, force-length {model['force_length']}, "
                       f"PEE {'on' if model['parallel_elastic'] else 'off'}"),
             ("RMS error", f"{doc['rms_Nm']:.2f} N m (start {doc['start_rms_Nm']:.2f} N m)"),
             ("starts", f"{len(doc['multistart']['starts'])}; {doc['multistart']['starts_at_best_cost']} reached the "
                        "best cost"),
             ("identifiable", "yes" if doc["identifiability"].get("identifiable") else
              "no: see 'Estimates, intervals and identifiability'")]
    status = "ok" if ok and not doc["warnings"] else ("warning" if ok else "failed")
    return Summary(title=f"Fit {doc['problem']}",
                   status_text=f"{'converged' if ok else 'NOT converged'}: {doc['status']}, {doc['iterations']} "
                               f"Ipopt iterations over {len(doc['multistart']['starts'])} starts, "
                               f"{doc['wall_time_s']:.2f} s",
                   status=status, facts=facts, tables=[error, params])


def _task_points(result: FitResult, s_index: int, subject, task):
    """Angles (deg, of the task's joint) of a subject's task and their indices into the result's point arrays."""
    of_task = np.array([t is task for t in subject.data.tasks])
    return (subject.data.angles_deg[of_task, task.joint_index],
            np.flatnonzero(result.point_subject == s_index)[of_task])


def _passive(out: Path, result: FitResult) -> str:
    """The passive sweeps of every subject: measured (markers) and fitted (lines), a colour per sweep."""
    curves = {t: [] for t in PASSIVE_TASKS}
    names = ("hip", "knee", "ankle")
    for s_index, subject in enumerate(result.ident.subjects):
        offset = int(np.flatnonzero(result.point_subject == s_index)[0])
        for task in (t for t in subject.data.task_set if t.passive):
            for k, sweep in enumerate(sweeps(subject, task)):
                others = [c for c in range(3) if c != task.joint_index]
                held = ", ".join(f"{names[c]} {subject.data.angles_deg[sweep[0], c]:g}" for c in others)
                label = f"{subject.id}: {held}" if len(result.ident.subjects) > 1 else held
                angle = subject.data.angles_deg[sweep, task.joint_index]
                curves[task] += [dict(angle_deg=angle, moment_Nm=result.measured_Nm[offset + sweep], kind="measured",
                                      label=f"_{label}", color=k),
                                 dict(angle_deg=angle, moment_Nm=result.predicted_Nm[offset + sweep], kind="model",
                                      label=f"{task.joint} sweep, {label}", color=k)]
    plots.passive_sweeps(out / "passive.png", curves, title="passive moments: measured (markers) and fitted (lines)")
    return "passive.png"


def passive_sweep_errors(result: FitResult, s_index: int) -> list[dict]:
    """RMS error of every passive sweep of a subject (moving joint, the other joints' angles)."""
    subject = result.ident.subjects[s_index]
    offset = int(np.flatnonzero(result.point_subject == s_index)[0])
    out = []
    for task in (t for t in subject.data.task_set if t.passive):
        for sweep in sweeps(subject, task):
            err = result.predicted_Nm[offset + sweep] - result.measured_Nm[offset + sweep]
            held = {c: float(subject.data.angles_deg[sweep[0], i]) for i, c in enumerate(ANGLE_COLUMNS)
                    if i != task.joint_index}
            out.append({"moving_joint": task.joint, **held, "points": int(sweep.size),
                        "rms_Nm": float(np.sqrt(np.mean(err ** 2))), "max_abs_error_Nm": float(np.abs(err).max())})
    return out


def _overview(out: Path, result: FitResult) -> str:
    """All subjects in one six-panel figure: measured (markers) and fitted (lines), a colour per subject."""
    curves = {t: [] for t in ALL_TASKS}
    for s_index, subject in enumerate(result.ident.subjects):
        for task in subject.data.task_set:
            angle, idx = _task_points(result, s_index, subject, task)
            curves[task] += [
                dict(angle_deg=angle, moment_Nm=result.measured_Nm[idx], kind="measured",
                     label=f"_{subject.id} measured", color=s_index),  # "_": no legend entry
                dict(angle_deg=angle, moment_Nm=result.predicted_Nm[idx], kind="model",
                     label=subject.id, color=s_index)]
    plots.moment_angle_curves(out / "moments.png", curves, title="measured (markers) and fitted (lines)", dpi=80)
    return "moments.png"


def _profiles(out: Path, result: FitResult) -> str:
    panels = [{"label": e.parameter.label, "unit": unit_of(e.parameter), "values": e.profile.values,
               "delta_chi2": e.profile.delta_chi2, "estimate": e.value, "ci95_lower": e.profile.ci95_lower,
               "ci95_upper": e.profile.ci95_upper} for e in result.estimates if e.profile is not None]
    thresholds = [e.profile.threshold for e in result.estimates if e.profile is not None]
    plots.profile_likelihoods(out / "profiles.png", panels, thresholds[0] if thresholds else CHI2_95)
    return "profiles.png"


def _estimates(out: Path, doc: dict) -> str | None:
    """Fitted muscle parameters against their published values, with their intervals."""
    rows = []
    for p in doc["parameters"]:
        pub = doc["muscles"].get(p["muscle"] or "", {}).get("published", {}).get(json_key(p["name"]))
        if pub and p["effect"] is None and p["subject"] is None:
            rows.append(dict(label=p["label"], value=p["value"], published=pub, lower=p["ci95_lower"],
                             upper=p["ci95_upper"]))
    if not rows:
        return None
    plots.estimates_vs_published(out / "estimates.png", rows,
                                 title="fitted muscle parameters against the published set")
    return "estimates.png"


def residual_panels(result: FitResult, errors=None) -> dict:
    """Per task the data points' two most varied joint angles and their residuals, pooled over subjects
    (``errors``: other residuals than the fit's, e.g. held-out ones)."""
    err = result.predicted_Nm - result.measured_Nm if errors is None else np.asarray(errors)
    angles, tasks, residual = [], [], []
    for s_index, subject in enumerate(result.ident.subjects):
        idx = np.flatnonzero(result.point_subject == s_index)
        angles.append(subject.data.angles_deg)
        tasks += list(subject.data.tasks)
        residual.append(err[idx])
    index = np.concatenate([np.full(len(s.data.tasks), k) for k, s in enumerate(result.ident.subjects)])
    return plots.posture_panels(np.vstack(angles), tasks, np.concatenate(residual), index,
                                [s.id for s in result.ident.subjects])


def _figures(out: Path, result: FitResult, doc: dict, everything: bool = False) -> list[str]:
    """Draw the report's figures into ``out``, each in a worker process (matplotlib is single-threaded and
    each figure is independent: on 2 cores the default pair takes the time of the larger one)."""
    jobs = _figure_jobs(out, result, doc, everything)
    names = parallel_map(lambda i: jobs[i](), len(jobs))
    return [n for n in names if n]


def _figure_jobs(out: Path, result: FitResult, doc: dict, everything: bool) -> list:
    """One callable per figure, each drawing it and returning its file name (or None: nothing to draw)."""
    ident = result.ident
    present = {t for s in ident.subjects for t in s.data.task_set}
    jobs = [lambda: _overview(out, result)] if any(not t.passive for t in present) else []
    jobs.append(lambda: _estimates(out, doc))
    if any(t.passive for t in present):
        jobs.append(lambda: _passive(out, result))
    if any(e.profile is not None for e in result.estimates):
        jobs.append(lambda: _profiles(out, result))
    if not everything:
        return jobs
    residual_curves = {t: [] for t in ALL_TASKS}
    for s_index, subject in enumerate(ident.subjects):
        curves = {t: [] for t in ALL_TASKS}
        for task in subject.data.task_set:
            angle, idx = _task_points(result, s_index, subject, task)
            curves[task] += [
                dict(angle_deg=angle, moment_Nm=result.measured_Nm[idx], kind="measured", label="measured", color=0),
                dict(angle_deg=angle, moment_Nm=result.start_predicted_Nm[idx], kind="model", label="start",
                     color=7, ls="--"),
                dict(angle_deg=angle, moment_Nm=result.predicted_Nm[idx], kind="model", label="fitted", color=3),
            ]
            residual_curves[task].append(dict(angle_deg=angle, moment_Nm=result.predicted_Nm[idx] -
                                              result.measured_Nm[idx], kind="model", label=subject.id, color=s_index))
        jobs.append(plots.deferred(plots.moment_angle_curves, out, f"moments_{subject.id}.png", curves,
                                   title=f"{subject.id}: measured, start and fitted"))
    jobs.append(plots.deferred(plots.moment_angle_curves, out, "residuals.png", residual_curves,
                               title="residual (fitted - measured), N m"))
    jobs.append(plots.deferred(plots.residual_postures, out, "residual_postures.png", residual_panels(result),
                               title="residual over the postures, every subject (fitted - measured)"))
    options = ident.spec.options
    fitted = result.fitted_leg()
    for label, leg in (("start", ident.leg), ("fitted", fitted)):
        for muscle in (None, "hamstrings"):
            jobs.append(_map_drawing(out, leg, options, label, muscle))
    published = load_leg()
    jobs.append(plots.deferred(plots.width_comparison, out, "widths.png", fitted.muscle_names,
                               [m.parameters.fiber_width for m in ident.leg.muscles],
                               [m.parameters.fiber_width for m in fitted.muscles],
                               [published.muscles[published.index(n)].parameters.fiber_width
                                for n in fitted.muscle_names]))
    return jobs


def _map_drawing(out: Path, leg, options, label: str, muscle):
    def draw():
        H, K, M = hip_extension_map(leg, options, muscle=muscle)
        name = f"hip_extension_map_{label}{'_hamstrings' if muscle else ''}.png"
        plots.hip_knee_map(out / name, H, K, M, title=f"hip extension moment{' of the hamstrings' if muscle else ''}, "
                                                      f"{label} (1.80 m, strength 1)")
        return name
    return draw


def report_markdown(doc: dict, result: FitResult) -> str:
    L = [f"# Fit `{doc['problem']}`", ""]
    L += [f"- problem file: `{doc['problem_file']}` (resolved copy: `{doc['resolved_problem']}`)",
          f"- model: parameter set `{doc['model']['parameter_set']}`, force-length {doc['model']['force_length']}, "
          f"PEE {'on' if doc['model']['parallel_elastic'] else 'off'}",
          f"- Ipopt: **{doc['status']}** after {doc['iterations']} iterations (the starts that ended; a killed one counts none), {doc['wall_time_s']:.2f} s; "
          f"cost {doc['cost']:.6g}",
          f"- RMS error {doc['rms_Nm']:.2f} N m (start {doc['start_rms_Nm']:.2f} N m)",
          f"- NLP vs forward-solved moments at the optimum: {doc['equilibrium_mismatch_Nm']:.1e} N m",
          f"- starts: {len(doc['multistart']['starts'])}; best from start {doc['multistart']['best_start']}; "
          f"{doc['multistart']['starts_at_best_cost']} converged start(s) reached the best cost "
          "(the NLP is not convex: fewer means less certainty that this is the global optimum)", ""]
    L += Table("", ["start", "status", "cost", "iterations"],
               [[s["start"], s["status"], fmt(s["cost"], ".6g"), fmt(s["iterations"], ".0f")]
                for s in doc["multistart"]["starts"]]).markdown()
    L += [""]
    L += ["## Error per subject and task", "",
          "RMS in N m, fitted (start), and as % of the task's peak measured moment.", ""]
    present = {t for s in result.ident.subjects for t in s.data.task_set}
    tasks = [t.value for t in ALL_TASKS if t in present]
    rows = []
    for sid, s in doc["subjects"].items():
        cells = []
        for t in tasks:
            v, v0, pct = s["rms_Nm"].get(t), s["start_rms_Nm"].get(t), s["rms_percent_of_peak"].get(t)
            cells.append("-" if v is None else f"{v:.1f} ({v0:.1f}) {pct:.0f}%")
        rows.append([sid, f"{s['strength_scale']:.3f}", *cells, f"{s['rms_Nm']['all']:.1f}"])
    L += Table("", ["subject", "strength", *tasks, "all"], rows).markdown()
    sweeps_rows = [(sid, sw) for sid, s in doc["subjects"].items() for sw in s.get("passive_sweeps", [])]
    if sweeps_rows:
        L += ["", "## Passive sweeps", "", "RMS and largest error per sweep (the moving joint swept, the others held).",
              ""]
        rows = []
        for sid, sw in sweeps_rows:
            held = ", ".join(f"{k.replace('_deg', '')} {v:g}" for k, v in sw.items() if k.endswith("_deg"))
            rows.append([sid, sw["moving_joint"], held, sw["points"], f"{sw['rms_Nm']:.2f}",
                         f"{sw['max_abs_error_Nm']:.2f}"])
        L += Table("", ["subject", "moving joint", "held at (deg)", "points", "RMS (N m)", "max error (N m)"],
                   rows).markdown()
    cal = doc.get("calibration")
    if cal:
        same = sorted(set(cal["subjects"]) & set(doc["subjects"]))
        seen = ("here they meet subjects that fit did not see" if not same else
                f"note: {', '.join(same)} {'is' if len(same) == 1 else 'are'} among the calibration's own subjects, "
                "so this is not a validation on unseen data for them")
        L += ["", "## The calibration on new subjects", "",
              f"The muscle parameters come from the fit `{cal['fit_file']}` (problem `{cal['problem']}`, subjects "
              f"{', '.join(cal['subjects'])}); {seen}. RMS per task in N m, the subjects of this fit beside the "
              "calibration's own subjects:", ""]
        rows = []
        for t in tasks:
            new = [s["rms_Nm"].get(t) for s in doc["subjects"].values() if s["rms_Nm"].get(t) is not None]
            own = cal["rms_per_task_Nm"].get(t)
            if new or own is not None:
                rows.append([t, fmt(float(np.sqrt(np.mean(np.square(new)))) if new else None, ".2f"), fmt(own, ".2f")])
        rows.append(["all", f"{doc['rms_Nm']:.2f}", fmt(cal["rms_Nm"], ".2f")])
        L += Table("", ["task", "new subjects", "calibration's subjects"], rows).markdown()
    fitted_keys = sorted({k for m in doc["muscles"].values() for k in m["fitted"]},
                         key=lambda k: list(JSON_KEYS.values()).index(k) if k in JSON_KEYS.values() else -1)
    if fitted_keys:
        header = ["muscle"]
        for k in fitted_keys:
            header.append(k)
            if k in ("width", "tendon_slack_length_m"):
                header.append(f"published {k}")
        rows = []
        for name, m in doc["muscles"].items():
            cells = [name]
            for k in fitted_keys:
                cells.append(fmt(m.get(k) if k in m["fitted"] else None, ".4g"))
                if k in ("width", "tendon_slack_length_m"):
                    cells.append(fmt(m.get("published", {}).get(k), ".4g"))
            rows.append(cells)
        L += ["", "## Fitted muscle parameters (shared by the subjects)", ""] + Table("", header, rows).markdown()
    L += _operating_section(doc)
    L += _uncertainty_section(doc, result)
    if doc.get("figures"):
        L += ["", "## Figures", ""] + [f"![{f}]({f})" for f in doc["figures"]]
    return "\n".join(L) + "\n"


def _operating_section(doc: dict) -> list[str]:
    """Where each muscle works: its fibre lengths at its active data points against the declared range, the
    pairs held at each end of it, and the largest PEE force."""
    c = doc["constraints"]
    rng = c["active_fiber_length"]
    L = ["", "## Operating range", "",
         ("Every (data point, muscle) pair is held in the declared range, on the stable branch of its force balance: "
          f"active fibres {rng[0]:g}..{rng[1]:g} Lceopt" if rng else "No operating range declared (\"none\"): the "
          "fit may extrapolate, and its warnings say where")
         + (f", passive ones at most {c['passive_fiber_length'][1]:g} Lceopt" if c["passive_fiber_length"] else "")
         + (f", PEE force at most {c['max_passive_force']:g} Fmax" if c["max_passive_force"] is not None else "")
         + ". Pairs at an end of the range are where the data push the muscle out of it.", ""]
    rows = []
    for name, m in doc["muscles"].items():
        at = c.get("at_bound", {}).get(name, {})
        lengths = m.get("fiber_length_at_data")
        rows.append([name, "-" if lengths is None else f"{lengths[0]:.2f} .. {lengths[1]:.2f}",
                     f"{at.get('lower', 0)} / {at.get('upper', 0)}", f"{m.get('passive_force_max_fmax', 0.0):.2f}"])
    return L + Table("", ["muscle", "active fibre length at the data (Lceopt)", "pairs at the lower / upper end",
                          "largest PEE force (Fmax)"], rows).markdown()


def _uncertainty_section(doc: dict, result: FitResult) -> list[str]:
    noise, ident = doc["noise"], doc["identifiability"]
    profiled = any(p["ci_method"] == "profile_likelihood" for p in doc["parameters"])
    L = ["", "## Estimates, intervals and identifiability", ""]
    if noise.get("statement"):
        L += [f"**Noise.** {noise['statement']}", ""]
    threshold = next((p["profile"]["threshold"] for p in doc["parameters"] if p["profile"]), CHI2_95)
    L += ["95 % intervals: " + ("profile likelihood (`--profile`: each parameter fixed on a sequence of values, "
                                f"the rest re-fitted; the interval where 2 dC / s^2 < {threshold:.3f}: the chi-square "
                                "quantile with a declared noise, F(1, dof) with one estimated from the residual)."
                                if profiled else
                                "Wald, value +- 1.96 SE (Gauss-Newton); `myocal fit --profile` computes profile "
                                "likelihood intervals, which follow a non-quadratic cost and stop at bounds."),
          "An open end (`open`) means the profile reached a bound (or stayed flat) before the cost rose enough: "
          "the data do not limit the parameter on that side.", ""]
    rows = []
    for p in doc["parameters"]:
        lo = "-inf" if p["lower"] is None else f"{p['lower']:.4g}"
        hi = "inf" if p["upper"] is None else f"{p['upper']:.4g}"
        left = "open" if p["ci95_lower"] is None and p["ci_method"] else fmt(p["ci95_lower"], '.4g')
        right = "open" if p["ci95_upper"] is None and p["ci_method"] else fmt(p["ci95_upper"], '.4g')
        interval = f"{left} .. {right}" if p["ci_method"] else "-"
        note = p["reason"] or ""
        if p["profile"] and p["profile"]["jumps"]:
            note += (f" the profile jumps across the threshold at its {' and '.join(p['profile']['jumps'])} end (a "
                     "wall or another basin): that end is where the jump is, not a smooth crossing.")
        if p["profile"] and p["profile"]["lower_cost_found"] is not None:
            note += f" the profile met a lower cost (d chi2 {p['profile']['lower_cost_found']:.2f}): not the global optimum"
        rows.append([p["label"], p["unit"], f"{p['value']:.5g}", fmt(p["standard_error"], ".3g"), interval,
                     p["ci_method"] or "-", f"{p['start']:.4g}", f"{lo}..{hi}", note.strip()])
    L += Table("", ["parameter", "unit", "value", "SE", "95 % interval", "method", "start", "bounds", "note"],
               rows).markdown()
    cond = ident.get("condition_number")
    L += ["", f"Identifiable (scaled Fisher information of full rank): **{ident['identifiable']}**"
          + (f"; condition number {cond:.3g}." if cond is not None else ".")]
    if ident.get("insensitive"):
        L += ["", "The data are insensitive to " + ", ".join(f"`{x}`" for x in ident["insensitive"])
              + " (the moments do not change with it at the fitted values, e.g. a muscle that carries almost no "
                "force there)."]
    if ident.get("directions"):
        L += ["", "Weakest directions of the information (eigenvalue relative to the largest; below 1e-8: not "
                  "identifiable), and which data would separate them:", ""]
        for d in ident["directions"]:
            kind = "not identifiable" if not d["identifiable"] else "poorly determined"
            L.append(f"- {kind} ({d['relative_eigenvalue']:.1e}): `{d['text']}`. {d['separating_data'][:1].upper() + d['separating_data'][1:]}.")
    if doc.get("priors"):
        L += ["", "### Priors (MAP estimation)", ""]
        stage = doc["priors"]["prior_free_stage"]
        if stage:
            L += [f"The noise that weighs the priors comes from a prior-free first fit (weighted residual SD "
                  f"{stage['noise_sd_weighted']:.4g}, cost {stage['cost']:.6g}).", ""]
        L += ["A posterior SD above half the prior SD means the data add little precision: the prior holds the "
              "parameter; a shift of more than two prior SDs means the data disagree with the prior (a conflict: "
              "the data moved it, however wide its posterior).", ""]
        rows = []
        for p in doc["parameters"]:
            pr = p["prior"]
            if pr is None:
                continue
            if pr["prior_data_conflict"]:  # the data moved it far: whatever the posterior SD, not the prior's doing
                held = "data, in conflict with the prior"
            else:
                held = "- (at a bound)" if pr["held_by_prior"] is None else ("prior" if pr["held_by_prior"] else "data")
            rows.append([p["label"], f"{pr['mean']:.4g}", f"{pr['sd']:.3g}", pr["source"], f"{p['value']:.4g}",
                         fmt(p["standard_error"], ".3g"), f"{pr['shift_in_prior_sd']:+.2f}", held])
        L += Table("", ["parameter", "prior mean", "prior SD", "source", "posterior", "posterior SD",
                        "shift (prior SDs)", "held by"], rows).markdown()
    labels = result.correlation_labels
    strong = [(labels[i], labels[j], result.correlation[i, j]) for i in range(len(labels))
              for j in range(i + 1, len(labels)) if abs(result.correlation[i, j]) > 0.9]
    if strong:
        L += ["", "Strongly correlated pairs (|r| > 0.9):", ""]
        L += [f"- {a} / {b}: {r:+.3f}" for a, b, r in strong]
    return L


__all__ = ["fit_dict", "write_fit", "write_failure", "write_failure_record", "leg_from_fit", "JSON_KEYS", "json_key"]
