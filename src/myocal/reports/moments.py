"""``myocal moments``: curves, hip x knee maps, predictions and a report for parameter sets."""

from __future__ import annotations

import csv
import io
import time
from pathlib import Path

import numpy as np

from .. import __version__
from ..body.leg import TASKS, options_for
from ..body.parameter_sets import parameter_set, strength_warnings
from ..errors import InputError
from ..fileio import atomic_write_json, atomic_write_text, result_folder, process_command
from ..isometric.moments import hip_extension_map, muscle_moment_at, predict_subject, task_curve
from ..isometric.subjects import load_subjects
from . import plots
from .html import Summary, write_report
from .tables import Table, fmt

#: Posture where the 1998 paper's Fig. 3 claim is checked: neutral hip, straight knee.
NEUTRAL_DEG = (0.0, 0.0, 0.0)


def run_moments(param_sets, subject_paths, out: Path, choices=(None, None), posture_deg=(0.0, 0.0, 0.0),
                command: str | None = None) -> dict:
    """Curves, maps, ``predictions.csv``, ``summary.json`` and ``report.md`` in ``out``, written as one unit.

    ``choices``: the force-length shape and PEE setting asked for (None: each set's own where its
    parameters were fitted with one, :func:`~myocal.body.leg.options_for`, else Gaussian with the PEE)."""
    sets = [parameter_set(p) for p in param_sets]
    names = [name for name, _ in sets]
    if len(set(names)) != len(names):
        raise InputError("--params", f"two parameter sets have one name ({', '.join(names)}): their figures and rows "
                                     "would overwrite each other; give them files of different names")
    options = {name: options_for(leg, *choices) for name, leg in sets}  # a mismatch fails before any work
    with result_folder(out, "moments", list(subject_paths or []) + [p for p in param_sets if Path(p).exists()]) as tmp:
        return _write_moments(param_sets, sets, subject_paths, tmp, options, posture_deg, command)


def _strength_warnings(param_sets, subjects) -> list[dict]:
    return [w for path in param_sets for w in strength_warnings(path)] if subjects else []


def _write_moments(param_sets, sets, subject_paths, out: Path, options: dict, posture_deg, command=None) -> dict:
    start = time.perf_counter()
    subjects = load_subjects(subject_paths) if subject_paths else []
    first = next(iter(options.values()))
    summary = {
        "myocal_version": __version__,
        "command": command if command is not None else process_command(),
        "options": {"force_length": first.force_length.value, "parallel_elastic": first.parallel_elastic},
        "parameter_sets": {name: leg.source for name, leg in sets},
        "parameter_set_options": {name: {"force_length": o.force_length.value, "parallel_elastic": o.parallel_elastic}
                                  for name, o in options.items()},
        "subjects": {s.id: {"folder": str(s.path), "source": s.source} for s in subjects},
        "rms_Nm": {},
        "warnings": [w for _, leg in sets for w in leg.warnings] + _strength_warnings(param_sets, subjects),
        "hamstrings_hip_extension_at_neutral_Nm": {},
        "figures": [],
    }
    rows = []
    for k, (name, leg) in enumerate(sets):
        set_options = options[name]
        curves = {t: [] for t in TASKS}
        rms = {}
        for j, subject in enumerate(subjects):
            pred = predict_subject(leg, subject, set_options)
            rms[subject.id] = {"all": pred.rms_Nm(), **{t.value: pred.rms_Nm(t) for t in subject.data.task_set}}
            for task in subject.data.task_set:
                idx = np.array([t is task for t in pred.tasks])
                angle = pred.angles_deg[idx, task.joint_index]
                curves[task].append(dict(angle_deg=angle, moment_Nm=pred.measured_Nm[idx], kind="measured",
                                         label=f"{subject.id} measured", color=j))
                curves[task].append(dict(angle_deg=angle, moment_Nm=pred.predicted_Nm[idx], kind="model",
                                         label=f"{subject.id} {name}", color=j))
            for i in range(len(pred.tasks)):
                rows.append([name, subject.id, pred.tasks[i].value, *pred.angles_deg[i],
                             pred.measured_Nm[i], pred.predicted_Nm[i]])
        if not subjects:
            for task in TASKS:
                angle, moment = task_curve(leg, task, posture_deg, set_options)
                curves[task].append(dict(angle_deg=angle, moment_Nm=moment, kind="model", label=name, color=k))
        summary["rms_Nm"][name] = rms
        fig = f"moments_{name}.png"
        plots.moment_angle_curves(out / fig, curves, title=f"{name} parameters ({set_options.force_length.value}, "
                                                              f"PEE {'on' if set_options.parallel_elastic else 'off'})")
        H, K, M = hip_extension_map(leg, set_options)
        mapfig = f"hip_extension_map_{name}.png"
        plots.hip_knee_map(out / mapfig, H, K, M, title=f"hip extension moment, {name} (ankle 0 deg)")
        H, K, M = hip_extension_map(leg, set_options, muscle="hamstrings")
        hamfig = f"hamstrings_hip_extension_map_{name}.png"
        plots.hip_knee_map(out / hamfig, H, K, M, title=f"hamstrings' hip extension moment, {name}",
                           label="hamstrings hip extension moment (N m)")
        summary["figures"] += [fig, mapfig, hamfig]
        summary["hamstrings_hip_extension_at_neutral_Nm"][name] = muscle_moment_at(
            leg, TASKS[1], "hamstrings", NEUTRAL_DEG, set_options)
    if rows:
        buf = io.StringIO()
        writer = csv.writer(buf, lineterminator="\n")
        writer.writerow(["parameter_set", "subject", "task", "hip_flexion_deg", "knee_flexion_deg",
                         "ankle_dorsiflexion_deg", "measured_moment_Nm", "predicted_moment_Nm"])
        for r in rows:
            writer.writerow(r[:3] + [f"{v:.6g}" for v in r[3:]])
        atomic_write_text(out / "predictions.csv", buf.getvalue())
    summary["wall_time_s"] = time.perf_counter() - start
    warnings = [w for s in subjects for w in s.warnings]
    atomic_write_json(out / "summary.json", summary)
    inputs = list(subject_paths or []) + [p for p in param_sets if Path(p).exists()]
    write_report(out, _report(summary, subjects), _summary(summary, warnings), warnings, inputs,
                 command=summary["command"], result_files=["summary.json"] + (["predictions.csv"] if rows else []) + summary["figures"])
    return summary


def _summary(summary: dict, warnings=()) -> Summary:
    sets = list(summary["parameter_sets"])
    tasks = [t.value for t in TASKS]
    rows = [[name, sid, fmt(r["all"], ".1f")] + [fmt(r.get(t), ".1f") for t in tasks]
            for name, per_subject in summary["rms_Nm"].items() for sid, r in per_subject.items()]
    tables = [Table("RMS error against the subjects' data (N m)", ["set", "subject", "all"] + tasks, rows[:24],
                    note=f"{len(rows) - 24} more rows below" if len(rows) > 24 else "")] if rows else []
    facts = [("parameter sets", "; ".join(f"{n}: {src}" for n, src in summary["parameter_sets"].items())),
             ("model", f"force-length {summary['options']['force_length']}, "
                       f"PEE {'on' if summary['options']['parallel_elastic'] else 'off'}"),
             ("subjects", ", ".join(summary["subjects"]) or "none (curves at the posture given)"),
             ("hamstrings' hip extension at neutral", "; ".join(
                 f"{n}: {v:.1f} N m" for n, v in summary["hamstrings_hip_extension_at_neutral_Nm"].items()))]
    return Summary(title="Maximal isometric moments", status="warning" if warnings else "ok", status_text=f"predicted by {len(sets)} parameter set"
                   f"{'s' if len(sets) != 1 else ''}" + (f" against {len(summary['subjects'])} subjects"
                                                        if summary["subjects"] else ""),
                   facts=facts, tables=tables)


def _report(summary: dict, subjects) -> str:
    lines = ["# Maximal isometric moments", "",
             f"myocal {summary['myocal_version']}; force-length {summary['options']['force_length']}, "
             f"PEE {'on' if summary['options']['parallel_elastic'] else 'off'}.", "",
             "Parameter sets:", ""]
    lines += [f"- **{name}**: {src}" for name, src in summary["parameter_sets"].items()]
    if subjects:
        lines += ["", "Subjects (group-mean fits to measured data, see each subject.toml):", ""]
        lines += [f"- `{s.id}`: {s.source}" for s in subjects]
        lines += ["", "## RMS error, N m (model vs subject data)", ""]
        tasks = [t.value for t in TASKS]
        lines += Table("RMS error (N m)", ["set", "subject", "all", *tasks],
                       [[name, sid, fmt(r["all"], ".1f"), *(fmt(r.get(t), ".1f") for t in tasks)]
                        for name, per_subject in summary["rms_Nm"].items() for sid, r in per_subject.items()]).markdown()
    lines += ["", "## Hamstrings at the neutral posture", "",
              "Hip extension moment of the hamstrings in a maximal hip extension effort at hip 0, knee 0, "
              "ankle 0 deg (van den Bogert et al. 1998: with morphology-based widths the hamstrings produce "
              "almost none near neutral):", ""]
    lines += [f"- {name}: {v:.1f} N m" for name, v in summary["hamstrings_hip_extension_at_neutral_Nm"].items()]
    lines += ["", "## Figures", ""] + [f"![{f}]({f})" for f in summary["figures"]]
    lines += ["", f"Wall time {summary['wall_time_s']:.1f} s."]
    return "\n".join(lines) + "\n"
