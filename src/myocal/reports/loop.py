"""Outputs of ``myocal loop``: loop.json and report.md with figures."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .. import __version__
from ..body.leg import TASKS
from ..fileio import atomic_write_json, result_folder, process_command
from ..isometric import loop
from ..isometric.solve import result_warnings
from ..isometric.loop import LoopResult, task_rms
from ..runtime.parallel import parallel_map
from . import plots
from .fit import fit_dict, parameter_rows, residual_panels
from .html import Summary, listing, write_report
from .tables import Table, fmt, json_number


def _clean(obj):
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, (float, np.floating)):
        return json_number(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj


def loop_dict(result: LoopResult, command: str | None = None) -> dict:
    base, final = result.baseline, result.final
    final_fit = fit_dict(final, command=command)
    return _clean({
        "myocal_version": __version__,
        "command": command if command is not None else process_command(),
        "problem_file": str(base.ident.spec.path),
        "subjects": {s.id: str(s.path) for s in base.ident.subjects},
        "baseline": {"rms_Nm": base.rms_Nm(), "heldout_rms_Nm": result.baseline_cv["rms_Nm"],
                     "rms_per_task_Nm": task_rms(base), "heldout_rms_per_task_Nm": task_rms(base, result.baseline_cv["errors_Nm"]),
                     "status": base.status, "residual_analysis": result.baseline_analysis},
        "steps": result.steps,
        "score_tests": result.rankings,
        "aliased": result.aliased,
        "effects_added": result.effects_added,
        "rejected": result.rejected,
        "final": {"rms_Nm": final.rms_Nm(), "heldout_rms_Nm": result.final_cv["rms_Nm"],
                  "rms_per_task_Nm": task_rms(final),
                  "heldout_rms_per_task_Nm": task_rms(final, result.final_cv["errors_Nm"]),
                  "status": final.status, "success": final.success,
                  "parameters": final_fit["parameters"], "muscles": final_fit["muscles"],
                  "constraints": final_fit["constraints"],
                  "fiber_length_at_data": {m: e.get("fiber_length_at_data") for m, e in final_fit["muscles"].items()},
                  "strength_scale": {sid: s["strength_scale"] for sid, s in final_fit["subjects"].items()},
                  "residual_analysis": result.final_analysis},
        "method": {"score_alpha": loop.SCORE_ALPHA, "heldout_alpha": loop.HELDOUT_ALPHA, "folds": loop.FOLDS,
                   "heldout": f"leave-one-posture-out: every {loop.FOLDS}th point of each sweep held out in turn, "
                              "model refitted",
                   "acceptance": "score test p < alpha, refit converges to a lower cost with none of the effect's "
                                 "parameters at a bound, each with a finite 95 % interval and the model inside the "
                                 "physiological range, and held-out weighted squared errors fall (one-sided paired "
                                 "t-test p < heldout_alpha)"},
        "wall_time_s": result.wall_time_s,
        # the final model's own: a fit in the extrapolating range ("none") says where it carries force outside
        "warnings": [w for s in base.ident.subjects for w in s.warnings] + list(base.ident.leg.warnings)
        + result_warnings(final),
    })


def _residual_curves(fit, errors=None):
    err = fit.predicted_Nm - fit.measured_Nm if errors is None else errors
    curves = {t: [] for t in TASKS}
    for s_index, subject in enumerate(fit.ident.subjects):
        idx = np.flatnonzero(fit.point_subject == s_index)
        for task in subject.data.task_set:
            sel = np.array([t is task for t in subject.data.tasks])
            curves[task].append(dict(angle_deg=subject.data.angles_deg[sel, task.joint_index],
                                     moment_Nm=err[idx][sel], kind="measured", label=subject.id, color=s_index))
    return curves


def write_loop(out: Path, result: LoopResult, command: str | None = None) -> dict:
    """``loop.json``, ``report.md`` and the residual figures, written as one unit."""
    doc = loop_dict(result, command)
    ident = result.baseline.ident
    inputs = ident.spec.input_paths() + [s.path for s in ident.subjects]
    added = ', '.join(result.effects_added) or 'nothing'
    with result_folder(out, "loop", inputs) as tmp:
        # each figure in a worker process (matplotlib is single-threaded; the four are independent)
        jobs = [plots.deferred(plots.moment_angle_curves, tmp, "residual_before.png",
                               _residual_curves(result.baseline),
                               title="residual of the declared model (model - measured), N m"),
                plots.deferred(plots.moment_angle_curves, tmp, "residual_after.png", _residual_curves(result.final),
                               title=f"residual after adding {added}, N m"),
                plots.deferred(plots.residual_postures, tmp, "residual_postures_before.png",
                               residual_panels(result.baseline),
                               title="residual of the declared model over the postures (model - measured)"),
                plots.deferred(plots.residual_postures, tmp, "residual_postures_after.png",
                               residual_panels(result.final), title=f"residual after adding {added}")]
        doc["figures"] = parallel_map(lambda i: jobs[i](), len(jobs))
        atomic_write_json(tmp / "loop.json", doc)
        write_report(tmp, report(doc), loop_summary(doc), doc["warnings"], inputs, command=doc["command"],
                     result_files=["loop.json"] + doc["figures"])
    return doc


def _backward_outcome(text: str) -> str:
    """The backward pass's verdict on an added effect, in a table cell."""
    if text.startswith("removed"):
        return "removed"
    if "did not converge" in text:
        return "kept, removal untestable"
    return "kept, its removal raises the held-out error"


def loop_summary(doc: dict) -> Summary:
    """The top of the loop's report.html: what was added, the error before and after, the final parameters."""
    b, f = doc["baseline"], doc["final"]
    tasks = [t.value for t in TASKS if t.value in b["rms_per_task_Nm"]]
    error = Table("RMS error per task before and after (N m)", ["task", "before", "after", "held-out before",
                                                                "held-out after"],
                  [[t, fmt(b["rms_per_task_Nm"][t], ".2f"), fmt(f["rms_per_task_Nm"][t], ".2f"),
                    fmt(b["heldout_rms_per_task_Nm"][t], ".2f"), fmt(f["heldout_rms_per_task_Nm"][t], ".2f")]
                   for t in tasks] + [["all", fmt(b["rms_Nm"], ".2f"), fmt(f["rms_Nm"], ".2f"),
                                       fmt(b["heldout_rms_Nm"], ".2f"), fmt(f["heldout_rms_Nm"], ".2f")]])
    params = Table("Final parameters with 95 % intervals", ["parameter", "value", "95 % interval", "note"],
                   parameter_rows(f["parameters"]))
    added = ", ".join(doc["effects_added"]) or "none"
    tested = sorted({s["effect"] for s in doc["steps"]})
    facts = [("problem", doc["problem_file"]),
             ("on", f"{len(doc['subjects'])} subjects: {listing(doc['subjects'])}"),
             ("effects added", added),
             ("refitted with", ", ".join(tested) or "no candidate passed the score test"),
             ("RMS error", f"{b['rms_Nm']:.2f} -> {f['rms_Nm']:.2f} N m (held-out {b['heldout_rms_Nm']:.2f} -> "
                           f"{f['heldout_rms_Nm']:.2f} N m)"),
             ("what remains", "structure" if f["residual_analysis"]["pooled"]["structure"] else "consistent with noise"),
             ("wall time", f"{doc['wall_time_s']:.1f} s")]
    ok = bool(f.get("success", True))
    return Summary(title="Residual loop", status=("ok" if not doc["warnings"] else "warning") if ok else "failed",
                   status_text=f"final fit {'converged' if ok else 'NOT converged'} ({f['status']}); effects added: "
                               f"{added}", facts=facts, tables=[error, params])


def report(doc: dict) -> str:
    L = ["# Residual loop", "", f"Problem `{doc['problem_file']}`; subjects: {', '.join(doc['subjects'])}.", "",
         "## The residual before", ""]
    pooled = doc["baseline"]["residual_analysis"]["pooled"]
    L.append(f"Declared model: RMS {doc['baseline']['rms_Nm']:.2f} N m, held-out {doc['baseline']['heldout_rms_Nm']:.2f} N m. "
             f"Pooled runs-test z = {pooled['runs_z'] if pooled['runs_z'] is None else round(pooled['runs_z'], 2)} "
             "(strongly negative: residual signs cluster along the sweeps), median RMS / difference-based noise "
             f"= {pooled['median_rms_over_noise'] if pooled['median_rms_over_noise'] is None else round(pooled['median_rms_over_noise'], 2)}"
             f" -> {'structure' if pooled['structure'] else 'consistent with noise'}.")
    L += ["", "![residual before](residual_before.png)", "", "## Candidates and decisions", ""]
    for k, ranking in enumerate(doc["score_tests"]):
        L.append(f"Round {k + 1}, score tests (Lagrange multiplier, from the NLP sensitivities at the current optimum): "
                 + ", ".join(f"`{r['effect']}` p = {r['p_value']:.2g}" for r in ranking))
        L.append("")
    if doc.get("aliased"):
        L += ["Directions of candidates that the data cannot show (their sensitivity lies in the span of the free "
              "parameters': principal-angle cosine >= "
              f"{loop.ALIAS_COSINE}); they were left out of the score test, the rest was tested:", ""]
        seen = set()
        for a in doc["aliased"]:
            key = (a["effect"], tuple(sorted(a["direction"].items())), a["round"])  # names and loadings
            if key in seen:
                continue
            seen.add(key)
            direction = " ".join(f"{w:+.2f} {k}" for k, w in a["direction"].items())
            L.append(f"- round {a['round']}, `{a['effect']}`: `{direction}` (cosine {a['cosine']:.4f}) looks like a "
                     f"change of {', '.join(f'`{w}`' for w in a['with'])}: {a['hint']}.")
        L.append("")
    if doc["steps"]:
        header = ["effect", "accepted", "RMS before", "RMS after", "held-out before", "held-out after", "score p",
                  "held-out p"]
        backward = any(s["evidence"].get("backward_pass") for s in doc["steps"])
        rows = []
        for s in doc["steps"]:
            ev = s["evidence"]
            rows.append([s["effect"], "**yes**" if s["accepted"] else "no",
                         *(fmt(s[k], ".2f") for k in ("rms_before_Nm", "rms_after_Nm", "heldout_rms_before_Nm",
                                                      "heldout_rms_after_Nm")),
                         fmt(ev.get("score_p_value"), ".2g"), fmt(ev.get("heldout_p_value"), ".2g")]
                        + ([_backward_outcome(ev["backward_pass"]) if ev.get("backward_pass") else "-"] if backward else []))
        L += Table("", header + (["backward pass"] if backward else []), rows).markdown()
    else:
        L.append("No candidate passed the score test: nothing to add.")
    if doc.get("rejected"):
        L += ["", "Rejected although their refit lowered the cost (a finding must be defensible):", ""]
        L += [f"- round {r['round']}, `{r['effect']}`: {r['reason']}" for r in doc["rejected"]]
    L += ["", "## Which effect explained it, and why", ""]
    if doc["effects_added"]:
        for s in doc["steps"]:
            if s["accepted"] and s["effect"] in doc["effects_added"] and "backward_pass" not in s["evidence"]:
                ev = s["evidence"]
                L.append(f"- **{s['effect']}** ({ev['predicts']}): held-out RMS {s['heldout_rms_before_Nm']:.2f} -> "
                         f"{s['heldout_rms_after_Nm']:.2f} N m (paired t = {ev['heldout_paired_t']:.1f}); parameters "
                         + ", ".join(f"{k} = {v:.4g}" for k, v in ev.get("effect_parameters", {}).items()))
    else:
        L.append("Nothing: the residual is explained by none of the candidates better than noise would.")
    b, f = doc["baseline"], doc["final"]
    rows = [[t.value, *(fmt(v, ".2f") for v in (b["rms_per_task_Nm"][t.value], f["rms_per_task_Nm"][t.value],
                                                  b["heldout_rms_per_task_Nm"][t.value],
                                                  f["heldout_rms_per_task_Nm"][t.value]))]
            for t in TASKS if t.value in b["rms_per_task_Nm"]]
    rows.append(["all", *(fmt(v, ".2f") for v in (b["rms_Nm"], f["rms_Nm"], b["heldout_rms_Nm"], f["heldout_rms_Nm"]))])
    L += ["", "## Error per task before and after (N m)", ""]
    L += Table("", ["task", "RMS before", "RMS after", "held-out before", "held-out after"], rows).markdown()
    L += ["", "![residual after](residual_after.png)", "",
          "Over the postures (each point at its task's joint angle and the most varied other one):", "",
          "![residual over the postures, before](residual_postures_before.png)", "",
          "![residual over the postures, after](residual_postures_after.png)", "",
          "What remains: " + (f"structure (pooled runs z = {f['residual_analysis']['pooled']['runs_z']:.1f}; see the residual "
                              "analysis in loop.json)" if f["residual_analysis"]["pooled"]["structure"]
                              else "consistent with noise") + ".", "",
          f"Wall time {doc['wall_time_s']:.1f} s."]
    return "\n".join(L) + "\n"
