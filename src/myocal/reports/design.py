"""Outputs of ``myocal design``: design.csv (the postures), design.json (predicted intervals), report.md."""

from __future__ import annotations

import math
from pathlib import Path

from .. import __version__
from ..body.leg import ANGLE_COLUMNS
from ..fileio import atomic_write_json, atomic_write_text, result_folder, process_command
from ..isometric.design import REACHABLE_DEG, Design
from .html import Summary, write_report
from .tables import Table, fmt, json_number

DESIGN_HEADER = ("task",) + ANGLE_COLUMNS


def design_dict(d: Design, problem: Path, fit: Path, subjects: list, command: str | None = None) -> dict:
    return {
        "myocal_version": __version__,
        "command": command if command is not None else process_command(),
        "problem_file": str(problem),
        "fit_file": str(fit),
        "subjects": subjects,
        "criterion": "D-optimal (maximal log det of the Fisher information at the fitted parameters), greedy; "
                     "each point measured on every subject",
        "noise": d.noise,
        "candidates": d.candidates,
        "reachable_deg": REACHABLE_DEG,
        "identifiable_today": d.identifiable_today,
        "warnings": d.warnings,
        "log_det_gain": d.log_det_gain,
        "points": [{"task": t.value, **{c: float(q[i]) for i, c in enumerate(ANGLE_COLUMNS)}, "log_det_gain": g}
                   for (t, q), g in zip(d.points, d.gains)],
        "parameters": [{"label": label, "at_bound_in_fit": label in d.at_bound,
                        "ci95_halfwidth_today": json_number(a), "ci95_halfwidth_with_design": json_number(b),
                        "ci95_width_today": json_number(2 * a), "ci95_width_with_design": json_number(2 * b),
                        "ratio": json_number(b / a) if math.isfinite(a) and math.isfinite(b) and a > 0 else None}
                       for label, a, b in zip(d.labels, d.ci95_halfwidth_today, d.ci95_halfwidth_with_design)],
    }


def _width_row(p: dict) -> list[str]:
    """One parameter's row of the half-width table (report.md and report.html alike)."""
    if p["at_bound_in_fit"]:
        return [p["label"], "at a bound in the fit (held there)", "-", "-"]
    today = "not identifiable" if p["ci95_halfwidth_today"] is None else fmt(p["ci95_halfwidth_today"], ".3g")
    after = "still not identifiable" if p["ci95_halfwidth_with_design"] is None else \
        fmt(p["ci95_halfwidth_with_design"], ".3g")
    return [p["label"], today, after, fmt(p["ratio"], ".2f")]


def write_design(out: Path, d: Design, problem: Path, fit: Path, subjects: list, inputs: list,
                 command: str | None = None) -> dict:
    doc = design_dict(d, problem, fit, subjects, command)
    with result_folder(out, "design", inputs) as tmp:
        lines = [",".join(DESIGN_HEADER)] + [f"{t.value}," + ",".join(f"{v:g}" for v in q) for t, q in d.points]
        atomic_write_text(tmp / "design.csv", "\n".join(lines) + "\n")
        atomic_write_json(tmp / "design.json", doc)
        L = ["# Experiment design", "", f"Problem `{problem}`, fit `{fit}`; {doc['criterion']}.",
             f"Noise: {d.noise}. {d.candidates} candidate postures.", ""]
        L += Table("Proposed postures", ["#", "task", "hip flexion (deg)", "knee flexion (deg)",
                                         "ankle dorsiflexion (deg)", "log det gain"],
                   [[k + 1, p["task"], fmt(p["hip_flexion_deg"], "g"), fmt(p["knee_flexion_deg"], "g"),
                     fmt(p["ankle_dorsiflexion_deg"], "g"), fmt(p["log_det_gain"], ".3g")]
                    for k, p in enumerate(doc["points"])]).markdown()
        widths = Table("Predicted 95 % half-widths", ["parameter", "today", "with design", "ratio"],
                       [_width_row(p) for p in doc["parameters"]])
        L += ["", "Predicted 95 % half-widths (linearised at the fit) with today's data and with the design added:",
              ""] + widths.markdown()
        summary = Summary(title="Experiment design", status_text=f"{len(doc['points'])} postures proposed",
                          facts=[("problem", str(problem)), ("fit", str(fit)), ("criterion", doc["criterion"]),
                                 ("noise", str(d.noise)), ("candidates", str(d.candidates))],
                          tables=[widths])
        write_report(tmp, "\n".join(L) + "\n", summary, [], inputs, command=doc["command"],
                     result_files=["design.csv", "design.json"])
    return doc


__all__ = ["write_design", "design_dict", "DESIGN_HEADER"]
