"""``myocal compare``: run several problem files in turn and tabulate what each costs and buys.

The shipped set (``problems/theoretical.toml``, ``width_slack.toml``, ``lceopt_slack.toml``,
``phenomenological.toml``) is the 1998 paper's closing advice as runnable calibrations:
theoretical model, hybrid model, fibres-in-series alternative, fully phenomenological fit.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..body.leg import TASKS
from ..fileio import atomic_write_json, atomic_write_text, result_folder
from ..errors import InputError
from ..isometric.identification import resolve, solve
from ..isometric.problem import load_problem
from .fit import json_key, write_failure, write_fit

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


def run_compare(problem_paths, subject_paths, out: Path, verbose: bool = False) -> dict:
    """Every problem's fit in ``out/<problem>/`` and the comparison tables, written as one unit."""
    specs = [load_problem(path) for path in problem_paths]  # every file checked before the first fit
    names = [s.name for s in specs]
    if len(set(names)) != len(names):
        raise InputError(specs[0].path, f"two problems share a name ({', '.join(names)}); each gets a folder by name")
    idents = [resolve(spec, subject_paths) for spec in specs]
    inputs = [p for spec, ident in zip(specs, idents) for p in spec.input_paths() + [s.path for s in ident.subjects]]
    with result_folder(out, "compare", inputs + list(subject_paths or [])) as tmp:
        return _write_compare(idents, tmp, verbose)


def _write_compare(idents, out: Path, verbose: bool) -> dict:
    rows = {}
    for ident in idents:
        spec = ident.spec
        result = solve(ident, verbose=verbose)
        folder = out / spec.name
        entry = {"problem_file": str(spec.path), "description": spec.description, "success": result.success,
                 "status": result.status, "iterations": result.iterations, "wall_time_s": result.wall_time_s,
                 "n_free": len(ident.free)}
        if not result.success:
            write_failure(folder, result)
            rows[spec.name] = entry
            continue
        write_fit(folder, result)
        entry["rms_Nm"] = result.rms_Nm()
        entry["rms_per_task_Nm"] = {t.value: _task_rms(result, t) for t in TASKS}
        entry["at_bound"] = [e.parameter.label for e in result.estimates if e.at_bound]
        entry["muscles"] = {m.name: {json_key(p): result.value(p, m.name) for p in TABLE_PARAMETERS}
                            for m in ident.leg.muscles}
        rows[spec.name] = entry
    doc = {"problems": rows}
    atomic_write_json(out / "comparison.json", doc)
    atomic_write_text(out / "comparison.md", comparison_markdown(doc))
    return doc


def comparison_markdown(doc: dict) -> str:
    rows = doc["problems"]
    tasks = [t.value for t in TASKS]
    L = ["# Hybrid calibrations compared", "",
         "RMS error (N m) over all subjects per task; `-` where the fit did not converge (no result).", "",
         "| problem | free | status | all | " + " | ".join(tasks) + " |", "|---|---|---|---|" + "---|" * len(tasks)]
    for name, r in rows.items():
        if r["success"]:
            cells = " | ".join(f"{r['rms_per_task_Nm'][t]:.1f}" for t in tasks)
            L.append(f"| {name} | {r['n_free']} | {r['status']} | {r['rms_Nm']:.1f} | {cells} |")
        else:
            L.append(f"| {name} | {r['n_free']} | **{r['status']}** | - | " + " | ".join("-" for _ in tasks) + " |")
    L += ["", "## Parameters per calibration", ""]
    for key, label in (("width", "width (Lceopt)"), ("optimal_fiber_length_m", "Lceopt (m)"),
                       ("tendon_slack_length_m", "SEE slack (m)"), ("max_isometric_force_N", "Fmax (N)")):
        ok = [n for n, r in rows.items() if r["success"]]
        if not ok:
            break
        muscles = list(rows[ok[0]]["muscles"])
        L += [f"### {label}", "", "| muscle | " + " | ".join(ok) + " |", "|---|" + "---|" * len(ok)]
        for m in muscles:
            L.append(f"| {m} | " + " | ".join(f"{rows[n]['muscles'][m][key]:.4g}" for n in ok) + " |")
        L.append("")
    L += ["Parameters at a bound (not determined by the data):", ""]
    L += [f"- {n}: {', '.join(r.get('at_bound', [])) or 'none'}" for n, r in rows.items() if r["success"]]
    L += ["", "Each problem's own report is in its subfolder."]
    return "\n".join(L) + "\n"
