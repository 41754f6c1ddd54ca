"""``myocal compare``: run several problem files in turn and tabulate what each costs and buys.

The shipped set (``problems/theoretical.toml``, ``width_slack.toml``, ``lceopt_slack.toml``,
``phenomenological.toml``) is the 1998 paper's closing advice as runnable calibrations:
theoretical model, hybrid model, fibres-in-series alternative, fully phenomenological fit.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..body.leg import TASKS
from .. import __version__
from ..fileio import atomic_write_json, process_command, result_folder
from ..errors import InputError
from ..isometric.identification import resolve, solve
from ..isometric.problem import load_problem
from . import plots
from .fit import json_key, write_failure, write_fit
from .html import Summary, write_report
from .tables import Table, fmt

DEFAULT_PROBLEMS = ("theoretical", "width_slack", "lceopt_slack", "phenomenological")
TABLE_PARAMETERS = ("fiber_width", "optimal_fiber_length", "tendon_slack_length", "max_isometric_force")


def _task_rms(result, task):
    errs = []
    for s_index, subject in enumerate(result.ident.subjects):
        mask = result.point_subject == s_index
        idx = np.array([t is task for t in subject.data.tasks])
        errs.append((result.predicted_Nm[mask] - result.measured_Nm[mask])[idx])
    e = np.concatenate(errs) if errs else np.array([])
    return float(np.sqrt(np.mean(e**2))) if e.size else None


def run_compare(problem_paths, subject_paths, out: Path, verbose: bool = False, command: str | None = None) -> dict:
    """Every problem's fit in ``out/<problem>/`` and the comparison tables, written as one unit."""
    specs = [load_problem(path) for path in problem_paths]  # every file checked before the first fit
    names = [s.name for s in specs]
    if len(set(names)) != len(names):
        raise InputError(specs[0].path, f"two problems share a name ({', '.join(names)}); each gets a folder by name")
    idents = [resolve(spec, subject_paths) for spec in specs]
    inputs = [p for spec, ident in zip(specs, idents) for p in spec.input_paths() + [s.path for s in ident.subjects]]
    with result_folder(out, "compare", inputs + list(subject_paths or [])) as tmp:
        return _write_compare(idents, tmp, verbose, inputs + list(subject_paths or []), command)


def _write_compare(idents, out: Path, verbose: bool, inputs=(), command: str | None = None) -> dict:
    command = command if command is not None else process_command()
    rows, warnings = {}, []
    for ident in idents:
        spec = ident.spec
        result = solve(ident, verbose=verbose)
        folder = out / spec.name
        entry = {"problem_file": str(spec.path), "description": spec.description, "success": result.success,
                 "status": result.status, "iterations": result.iterations, "wall_time_s": result.wall_time_s,
                 "n_free": len(ident.free)}
        if not result.success:
            write_failure(folder, result, command=command)
            rows[spec.name] = entry
            continue
        fit_doc = write_fit(folder, result, command=command)
        warnings += [{**w, "message": f"{spec.name}: {w['message']}"} for w in fit_doc["warnings"]]
        entry["rms_Nm"] = result.rms_Nm()
        entry["rms_per_task_Nm"] = {t.value: _task_rms(result, t) for t in TASKS}
        entry["at_bound"] = [e.parameter.label for e in result.estimates if e.at_bound]
        entry["muscles"] = {m.name: {json_key(p): result.value(p, m.name) for p in TABLE_PARAMETERS}
                            for m in ident.leg.muscles}
        rows[spec.name] = entry
    subject_sets = {ident.spec.name: sorted(s.id for s in ident.subjects) for ident in idents}
    if len({tuple(v) for v in subject_sets.values()}) > 1:
        warnings.append({"code": "different_subjects", "file": str(idents[0].spec.path), "message":
                         "the problems are fitted to different subjects ("
                         + "; ".join(f"{n}: {len(v)}" for n, v in subject_sets.items())
                         + "): their errors are not comparable side by side (give --subjects for one set)"})
    doc = {"myocal_version": __version__, "command": command, "problems": rows, "warnings": warnings}
    atomic_write_json(out / "comparison.json", doc)
    figures = []
    if any(r["success"] for r in rows.values()):
        plots.task_errors(out / "errors.png", {n: r["rms_per_task_Nm"] for n, r in rows.items() if r["success"]},
                          title="RMS error per task of each calibration")
        figures.append("errors.png")
    write_report(out, comparison_markdown(doc, figures), compare_summary(doc), warnings, inputs,
                 markdown_name="comparison.md", command=command, result_files=["comparison.json"] + figures)
    return doc


def _rms_table(doc: dict) -> Table:
    """RMS error per task of every calibration (``-`` where it did not converge), for both reports."""
    tasks = [t.value for t in TASKS]
    return Table("RMS error per task (N m)", ["problem", "free", "status", "all"] + tasks,
                 [[n, str(r["n_free"]), r["status"],
                   fmt(r.get("rms_Nm") if r["success"] else None, ".1f")]
                  + [fmt(r.get("rms_per_task_Nm", {}).get(t) if r["success"] else None, ".1f") for t in tasks]
                  for n, r in doc["problems"].items()])


def compare_summary(doc: dict) -> Summary:
    rows = doc["problems"]
    ok = [n for n, r in rows.items() if r["success"]]
    failed = [n for n in rows if n not in ok]
    table = _rms_table(doc)
    best = min(ok, key=lambda n: rows[n]["rms_Nm"]) if ok else None
    facts = [("calibrations", ", ".join(rows)),
             ("converged", f"{len(ok)} of {len(rows)}" + (f" (NOT converged: {', '.join(failed)})" if failed else "")),
             ("lowest error", f"{best}: {rows[best]['rms_Nm']:.2f} N m with {rows[best]['n_free']} free parameters"
              if best else "-"),
             ("at a bound", "; ".join(f"{n}: {len(rows[n]['at_bound'])}" for n in ok) or "-")]
    return Summary(title="Hybrid calibrations compared", facts=facts, tables=[table],
                   status="failed" if failed else ("warning" if doc["warnings"] else "ok"),
                   status_text=f"{len(ok)} of {len(rows)} calibrations converged")


def comparison_markdown(doc: dict, figures=()) -> str:
    rows = doc["problems"]
    L = ["# Hybrid calibrations compared", "",
         "RMS error (N m) over all subjects per task; `-` where the fit did not converge (no result).", ""]
    L += _rms_table(doc).markdown()
    L += ["", "## Parameters per calibration", ""]
    for key, label in (("width", "width (Lceopt)"), ("optimal_fiber_length_m", "Lceopt (m)"),
                       ("tendon_slack_length_m", "SEE slack (m)"), ("max_isometric_force_N", "Fmax (N)")):
        ok = [n for n, r in rows.items() if r["success"]]
        if not ok:
            break
        muscles = list(rows[ok[0]]["muscles"])
        L += [f"### {label}", ""]
        L += Table(label, ["muscle", *ok], [[m, *(fmt(rows[n]["muscles"][m][key], ".4g") for n in ok)]
                                            for m in muscles]).markdown()
        L.append("")
    L += ["Parameters at a bound (not determined by the data):", ""]
    L += [f"- {n}: {', '.join(r.get('at_bound', [])) or 'none'}" for n, r in rows.items() if r["success"]]
    L += [""] + [f"![{f}]({f})" for f in figures]
    L += ["", "Each problem's own report is in its subfolder: "
          + ", ".join(f"[{n}]({n}/report.html)" for n, r in rows.items() if r["success"]) + "."]
    return "\n".join(L) + "\n"
