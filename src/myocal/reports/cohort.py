"""The report of ``myocal cohort``: report.md and population.png beside cohort.csv and population.json."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .. import __version__
from ..body.leg import ALL_TASKS
from ..fileio import atomic_path, atomic_write_json, atomic_write_text, process_command
from ..isometric.hierarchical import parameter_label
from .html import Summary
from .html import write_report as write_pages
from .tables import Table, fmt


def _figure(path, result) -> bool:
    """A histogram of the personal estimates of every personal parameter, with the population density."""
    personal = [p for p in result.population["personal"] if p.get("median") is not None or p.get("mean") is not None]
    if not personal:
        return False
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(personal)
    cols = min(n, 3)
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.0 * rows), squeeze=False)
    for ax, p in zip(axes.ravel(), personal):
        values = np.array([r["parameters"][p["label"]]["value"] for r in result.records
                           if r["status"] == "converged" and p["label"] in r.get("parameters", {})])
        if values.size:
            ax.hist(values, bins=max(5, min(30, values.size // 3)), density=True, color="0.75", edgecolor="0.4",
                    label="personal estimates")
        lo, hi = (values.min(), values.max()) if values.size else (0.5 * p["mean"], 1.5 * p["mean"])
        span = hi - lo if hi > lo else abs(hi) * 0.2 + 1e-9
        x = np.linspace(lo - 0.3 * span, hi + 0.3 * span, 200)
        if p["scale"] == "log":
            xs = x[x > 0]
            mu, tau = p["log_mean"], p["log_sd"]
            ax.plot(xs, np.exp(-0.5 * ((np.log(xs) - mu) / tau) ** 2) / (xs * tau * math.sqrt(2 * math.pi)), "C0",
                    label="population (log-normal)")
            ax.axvspan(p["median_ci95_lower"], p["median_ci95_upper"], color="C0", alpha=0.15,
                       label="median, 95 % CI")
        else:
            mu, tau = p["mean"], p["sd"]
            ax.plot(x, np.exp(-0.5 * ((x - mu) / tau) ** 2) / (tau * math.sqrt(2 * math.pi)), "C0",
                    label="population (normal)")
            ax.axvspan(p["mean_ci95_lower"], p["mean_ci95_upper"], color="C0", alpha=0.15, label="mean, 95 % CI")
        ax.set_title(f"{p['label']}\nshrinkage {fmt(p['shrinkage'], '.2f')}", fontsize=9)
        ax.tick_params(labelsize=8)
    for ax in axes.ravel()[n:]:
        ax.axis("off")
    axes.ravel()[0].legend(fontsize=7)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=90, format="png")
    plt.close(fig)
    return True


def _settling(pop: dict) -> str:
    """``settled``, ``NOT settled``, or ``not re-estimated`` where the problem asked for no rounds."""
    if pop["settled"]:
        return "settled"
    return "not re-estimated ([cohort] rounds = 0)" if pop.get("rounds_allowed") == 0 else "NOT settled"


def write_report(out, result, command: str | None = None) -> None:
    """The cohort's result files beside the run's own (``state.json``, ``subjects/``): population.json,
    cohort.csv, report.md with its figure, report.html; each written whole."""
    command = command if command is not None else process_command()
    atomic_write_json(Path(out) / "population.json",
                      {"myocal_version": __version__, "command": command, **result.population})
    atomic_write_text(Path(out) / "cohort.csv", cohort_csv(result.template, result.subjects, result.records))
    pop, state = result.population, result.state
    stage = pop["population_stage"]
    records = result.records
    failed = [r for r in records if r["status"] != "converged"]
    drawn = _figure(out / "population.png", result)
    L = [f"# Cohort calibration: {state['problem']}", "",
         f"myocal {__version__}; command `{command}`; problem sha256 `{state['problem_sha256'][:16]}...`", "",
         f"- **{len(records)} subjects**, {len(failed)} not converged or failed.",
         f"- Population stage on {len(stage['subjects'])} subjects: {stage['status']}, {stage['iterations']} "
         f"iterations, {stage['wall_time_s']:.1f} s ({stage['n_starts_at_best']} starts at the best cost).",
         f"- Population prior **{_settling(pop)}** after {pop['rounds']} personal "
         f"rounds (tolerance {pop['tolerance_sd']:g} SD); method: {pop['method']}.",
         "- The personal intervals are conditional on the shared parameters of the population stage (their "
         "uncertainty is not propagated).", ""]
    warnings = pop.get("warnings", [])
    misfit = pop["subjects"].get("misfit", [])
    unsettled = _settling(pop) == "NOT settled"
    if warnings or misfit or unsettled:
        L += ["> **Warnings**", ">"]
        if unsettled:
            L.append(f"> - The population prior did not settle (last move {pop['history'][-1]['change_in_sd']:.3g} "
                     "SD): the numbers below are those of the last round, not a converged estimate.")
        L += [f"> - Population stage: {w['message']}" for w in warnings]
        if misfit:
            L.append(f"> - {len(misfit)} subjects misfit (squared errors above 4 noise variances per point), which "
                     "pulls the population: " + ", ".join(f"{m['subject']} ({m['chi2_per_point']:.1f})"
                                                          for m in misfit[:20]) + (" ..." if len(misfit) > 20 else ""))
        L.append("")
    if drawn:
        L += ["![personal estimates and the population](population.png)", ""]
    L += ["## Population (personal parameters)", "",
          "Positive parameters are log-normal: median and its 95 % interval, log-scale SD (about a relative SD); "
          "shrinkage 1 - SD(personal deviations) / population SD (near 0: each subject's data determine its value; "
          "near 1: the prior does).", ""]
    rows = []
    for p in pop["personal"]:
        if p.get("mean") is None:
            rows.append([p["label"], "-", "-", "-", "-", "-", "-", p.get("reason", "")])
            continue
        centre, lo, hi = ((p["median"], p["median_ci95_lower"], p["median_ci95_upper"]) if p["scale"] == "log"
                          else (p["mean"], p["mean_ci95_lower"], p["mean_ci95_upper"]))
        rows.append([p["label"], fmt(p["population_stage_value"], ".4g"), fmt(centre, ".4g"),
                     f"{fmt(lo, '.4g')} .. {fmt(hi, '.4g')}", fmt(p["sd"], ".4g"), fmt(p.get("log_sd"), ".3f"),
                     fmt(p["shrinkage"], ".2f"), f"{p['subjects_data_dominate']} of {p['subjects']}"])
    L += Table("Population (personal parameters)", ["parameter", "population stage", "median or mean", "95 % CI", "SD",
                                                    "log SD", "shrinkage", "subjects whose data dominate"],
               rows).markdown()
    L += ["", "## Shared parameters (population stage)", ""] + shared_table(pop).markdown()
    L += ["", "## Rounds", ""]
    L += Table("Rounds", ["round", "population moved (SD)", "next step halved", "not converged"],
               [[h["round"], fmt(h["change_in_sd"], ".3g"), "yes" if h.get("damped") else "", len(h["failed"])]
                for h in pop["history"]]).markdown()
    alone = [r["subject"] for r in records if r["status"] == "converged" and r.get("identifiable_from_data_alone")
             is False]
    L += ["", "## Subjects", "",
          f"Per subject values and intervals: `cohort.csv`; everything else: `subjects/<id>.json`. "
          f"{len(alone)} of {len(records)} subjects' data alone do not identify their personal parameters (the "
          "population prior does)" + (f": {', '.join(alone[:20])}{' ...' if len(alone) > 20 else ''}." if alone
                                      else ".")]
    if failed:
        L += ["", "Not converged or failed:", ""]
        L += [f"- `{r['subject']}`: {r['status']}: {r.get('reason')}" for r in failed[:50]]
    html_warnings = ([f"The population prior did not settle (last move {pop['history'][-1]['change_in_sd']:.3g} SD)"]
                     if unsettled else []) + [w["message"] for w in warnings]
    if misfit:
        html_warnings.append(f"{len(misfit)} subjects misfit (squared errors above 4 noise variances per point)")
    write_pages(out, "\n".join(L) + "\n", cohort_summary(result), html_warnings,
                 result.inputs or [state["problem"]], command=command,
                 result_files=["cohort.csv", "population.json", "state.json"] + (["population.png"] if drawn else []))


def shared_table(pop: dict) -> Table:
    """The population stage's shared parameters with their 95 % intervals (report.md; report.html shows
    the first 30 rows)."""
    return Table("Shared parameters (population stage)", ["parameter", "value", "95 % CI"],
                 [[p["label"], fmt(p["value"], ".4g"), f"{fmt(p.get('ci95_lower'), '.4g')} .. "
                   f"{fmt(p.get('ci95_upper'), '.4g')}"] for p in pop["shared"]])


def cohort_summary(result) -> Summary:
    """The top of the cohort's report.html: the population's personal and shared parameters, subjects' status."""
    pop, state = result.population, result.state
    records = result.records
    failed = [r for r in records if r["status"] != "converged"]
    stage = pop["population_stage"]
    personal = []
    for p in pop["personal"]:
        if p.get("mean") is None:
            personal.append([p["label"], "-", "-", "-", p.get("reason", "")])
            continue
        centre, lo, hi = ((p["median"], p["median_ci95_lower"], p["median_ci95_upper"]) if p["scale"] == "log"
                          else (p["mean"], p["mean_ci95_lower"], p["mean_ci95_upper"]))
        personal.append([p["label"], fmt(centre, '.4g'), f"{fmt(lo, '.4g')} .. {fmt(hi, '.4g')}",
                         fmt(p.get("log_sd") if p["scale"] == "log" else p["sd"], ".3g"), fmt(p["shrinkage"], ".2f")])
    shared = shared_table(pop).rows
    tables = [Table("Population of the personal parameters", ["parameter", "median or mean", "95 % CI",
                                                              "SD (log SD if log-normal)", "shrinkage"], personal)]
    if shared:
        tables.append(Table("Shared parameters (population stage)", ["parameter", "value", "95 % CI"], shared[:30],
                            note=f"{len(shared) - 30} more below" if len(shared) > 30 else ""))
    facts = [("problem", state["problem"]),
             ("subjects", f"{len(records)}; {len(failed)} not converged or failed"),
             ("population stage", f"{len(stage['subjects'])} subjects, {stage['status']}, {stage['iterations']} "
                                  f"iterations, {stage['wall_time_s']:.1f} s"),
             ("rounds", f"{pop['rounds']} (tolerance {pop['tolerance_sd']:g} SD)"),
             ("method", pop["method"])]
    settled = _settling(pop) != "NOT settled"
    return Summary(title=f"Cohort calibration: {Path(state['problem']).stem}", facts=facts, tables=tables,
                   status="failed" if not settled else ("warning" if failed or pop.get("warnings") else "ok"),
                   status_text=f"population prior {_settling(pop)} after {pop['rounds']} "
                               f"rounds; {len(records) - len(failed)} of {len(records)} subjects converged")


def cohort_csv(tmpl, subjects, records) -> str:
    """``subject, status``, per parameter ``<label>, <label>_ci95_lower, <label>_ci95_upper``, then
    ``rms_<task>_Nm``: one row per subject."""
    import csv
    import io

    labels = [parameter_label(f) for f in tmpl.personal] + [parameter_label(f) for f in tmpl.own]
    tasks = [t.value for t in ALL_TASKS if any(t in s.data.task_set for s in subjects)]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["subject", "status"] + [c for label in labels for c in (label, f"{label}_ci95_lower",
                                                                        f"{label}_ci95_upper")]
               + [f"rms_{t}_Nm" for t in tasks])

    def cell(v):
        return "" if v is None or (isinstance(v, float) and not math.isfinite(v)) else repr(float(v))

    for rec in records:
        row = [rec["subject"], rec["status"]]
        params = rec.get("parameters", {})
        for label in labels:
            p = params.get(label, {})
            row += [cell(p.get("value")), cell(p.get("ci95_lower")), cell(p.get("ci95_upper"))]
        row += [cell(rec.get("rms_Nm", {}).get(t)) for t in tasks]
        w.writerow(row)
    return buf.getvalue()
