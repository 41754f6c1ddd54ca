"""The ``myocal`` command line."""

from __future__ import annotations

import argparse
import os
import sys
import time
import warnings
from pathlib import Path

from . import __version__
from .errors import BuildError, ConvergenceError, InputError
from .fileio import check_output_folder, result_folder


def _add_model_options(parser):
    parser.add_argument("--force-length", choices=["gaussian", "parabola"], default=None,
                        help="CE force-length shape (default gaussian, as gait2d; parabola as the 1998 paper; a fit's "
                             "parameters use the fit's own)")
    parser.add_argument("--pee", choices=["on", "off"], default=None,
                        help="parallel elastic element on or off (default on; off reproduces the 1998 paper's Fig. 3a; "
                             "a fit's parameters use the fit's own)")


def _model_options(args, leg=None):
    """``--force-length`` / ``--pee``, or the options ``leg``'s parameters were fitted with
    (:func:`~myocal.body.leg.options_for`)."""
    from .body.leg import options_for

    return options_for(leg, args.force_length, None if args.pee is None else args.pee == "on")


def _check_candidates(names) -> None:
    from .isometric.effects import CANDIDATES

    unknown = [n for n in names or [] if n not in CANDIDATES]
    if unknown:
        raise InputError("--candidates", f"unknown effect(s) {', '.join(unknown)}; expected some of "
                                         f"{', '.join(CANDIDATES)}")


def _print_warnings(warnings) -> None:
    for w in warnings:
        print(f"myocal: warning: {w['file']}: {w['message']}", file=sys.stderr)


def _cmd_moments(args) -> int:
    from .reports.moments import run_moments

    summary = run_moments(args.params, args.subjects, Path(args.out),
                          (args.force_length, None if args.pee is None else args.pee == "on"), args.posture,
                          command=_command_line())
    _print_warnings(summary["warnings"])
    print(f"wrote {args.out}/report.md; open {args.out}/report.html")
    return 0


def _cmd_params(args) -> int:
    from .body.parameter_sets import parameter_set
    from .muscle.hill import HILL_PARAMETER_UNITS

    name, leg = parameter_set(args.params)
    _print_warnings(leg.warnings)
    if args.out is not None:
        from .body.leg import leg_toml, load_leg
        from .fileio import atomic_write_text

        out = Path(args.out)
        if out.suffix.lower() != ".toml":
            raise InputError(out, "--out names the leg TOML file to write (ending in .toml)")
        if Path(args.params).exists() and out.resolve() == Path(args.params).resolve():
            raise InputError(out, "--out would overwrite the parameter file it is made from")
        if out.is_dir() or not out.parent.is_dir():
            raise InputError(out, "--out must be a file in an existing folder")
        if out.exists() and not out.read_text(encoding="utf-8", errors="replace").startswith("# Written by myocal"):
            raise InputError(out, "exists and was not written by `myocal params`; refusing to overwrite it (choose "
                                  "another name or remove it)")
        source = f"Written by myocal {__version__} from parameter set {args.params}"
        if Path(args.params).suffix.lower() == ".json":
            from .fileio import read_user_json

            fit = read_user_json(Path(args.params), "fit.json")
            if not any(m.get("fitted") for m in (fit.get("muscles") or {}).values() if isinstance(m, dict)):
                print(f"myocal: warning: {args.params} fitted no shared muscle parameter: the leg written is its "
                      "parameter set unchanged (per-subject values are not baked)", file=sys.stderr)
            source += (f": the fit of problem {fit.get('problem')!r} ({fit.get('problem_file')}) to the subjects "
                       f"{', '.join(fit.get('subjects') or {})}, on the parameter set {leg.source}")
        elif leg.source:
            source += f" ({leg.source})"
        if leg.warnings:
            source += "; WARNING: " + " ".join(w["message"] for w in leg.warnings)
        text = leg_toml(leg, source, name=out.stem)
        atomic_write_text(out, text)
        load_leg(out)  # what was written reads back
        print(f"wrote {out}")
        return 0
    columns = ["max_isometric_force", "optimal_fiber_length", "fiber_width", "tendon_slack_length", "pee_slack_length"]
    print(f"# parameter set {name}: {leg.source} (height {leg.height_m} m)")
    print("muscle".ljust(18) + "".join(f"{c} ({HILL_PARAMETER_UNITS[c]})".rjust(34) for c in columns))
    for m in leg.muscles:
        print(m.name.ljust(18) + "".join(f"{getattr(m.parameters, c):34.4g}" for c in columns))
    return 0


def _parse_ipopt(text: str):
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError("expected KEY=VALUE, e.g. max_iter=50")
    for kind in (int, float):
        try:
            return key, kind(value)
        except ValueError:
            pass
    return key, value


def _kept(out: Path, failure: Path) -> str:
    """What a failed rerun says of the earlier results it did not replace."""
    return "" if failure.parent == Path(out) else f"; the earlier results in {out} are kept"


def _cmd_fit(args) -> int:
    import importlib

    from .isometric.identification import resolve, solve
    from .isometric.problem import load_problem
    from .numerics.ipopt import ipopt_option_error

    spec = load_problem(args.problem)
    out = check_output_folder(Path(args.out) if args.out is not None else Path("results") / spec.name,
                              spec.input_paths(args.subjects), "fit")
    error = ipopt_option_error(dict(args.ipopt or []))
    if error is not None:
        raise InputError("--ipopt", error)
    if args.ipopt:  # part of the problem from here on: problem_resolved.toml redoes this run
        import dataclasses

        spec = dataclasses.replace(spec, ipopt={**spec.ipopt, **dict(args.ipopt)})
    ident = resolve(spec, args.subjects)
    printed = [*(w for s in ident.subjects for w in s.warnings), *ident.leg.warnings, *ident.warnings]
    _print_warnings(printed)
    if not args.quiet:
        print(f"myocal fit {spec.name}: {len(ident.free)} free parameters, {len(ident.subjects)} subjects, "
              f"{sum(len(s.data) for s in ident.subjects)} data points, {spec.starts} starts", flush=True)
    # the report's plotting stack (matplotlib's import is a visible part of a small fit) loads while the
    # starts are solved
    started = time.perf_counter()
    try:
        result = solve(ident, None, verbose=args.verbose,
                       meanwhile=lambda: importlib.import_module("myocal.reports.fit"))
    except ConvergenceError as exc:  # no start gave a result to report: the record of the starts is the failure's
        from .reports.fit import write_failure_record

        path = write_failure_record(out, ident, str(exc), sum(s["iterations"] or 0 for s in exc.starts or []),
                                    time.perf_counter() - started, exc.starts, _command_line())
        print(f"myocal: FIT DID NOT CONVERGE: {exc}; no result written (see {path}{_kept(out, path)})",
              file=sys.stderr)
        return 3
    from .reports.fit import write_failure, write_fit

    if not result.success:
        path = write_failure(out, result, _command_line())
        print(f"myocal: FIT DID NOT CONVERGE: {result.status} after {result.iterations} iterations; "
              f"no result written (see {path}{_kept(out, path)})", file=sys.stderr)
        return 3
    if args.profile:
        from .isometric.identification import profile_likelihood

        started = time.perf_counter()
        profiles = profile_likelihood(result)
        print(f"profile likelihood: {len(profiles)} parameters, {sum(p.solves for p in profiles)} solves, "
              f"{time.perf_counter() - started:.1f} s", flush=True)
    doc = write_fit(out, result, figures=args.figures, command=_command_line())
    _print_warnings(w for w in doc["warnings"] if w not in printed)
    print(f"converged ({result.status}, {result.iterations} iterations, {result.wall_time_s:.2f} s): "
          f"RMS {doc['rms_Nm']:.2f} N m (start {doc['start_rms_Nm']:.2f}); wrote {out}/fit.json; open {out}/report.html")
    return 0


def _cmd_cohort(args) -> int:
    from .isometric.cohort import COHORT_KIND, run_cohort
    from .isometric.problem import load_problem

    spec = load_problem(args.problem)
    if args.out is not None and not args.out.strip():
        raise InputError("--out", "is empty; expected a folder")
    out = Path(args.out) if args.out is not None else Path("results") / f"{spec.name}_cohort"
    out = check_output_folder(out, spec.input_paths(args.subjects), COHORT_KIND)
    result = run_cohort(spec, args.subjects, out, workers=args.workers, scheduler=args.scheduler,
                        resume=args.resume, quiet=args.quiet, verbose=args.verbose)
    from .reports.cohort import write_report

    write_report(out, result, _command_line())
    from .isometric.subjects import DATA_WARNING_CODES

    pop = result.population
    _print_warnings(w for w in pop.get("warnings", []) if w.get("code") not in DATA_WARNING_CODES)  # those came first
    failed = pop["subjects"]["failed"]
    print(f"cohort {spec.name}: {len(result.records)} subjects, {len(failed)} not converged or failed; population "
          f"{'settled' if pop['settled'] else 'NOT settled'} after {pop['rounds']} rounds; wrote {out}/cohort.csv, "
          f"population.json; open {out}/report.html")
    if not pop["settled"] and spec.cohort.rounds > 0:
        print(f"myocal: NOT CONVERGED: the population prior did not settle in {spec.cohort.rounds} rounds (last move "
              f"{pop['history'][-1]['change_in_sd']:.3g} SD, tolerance {spec.cohort.tolerance:g}); the files say so; "
              "raise [cohort] rounds, or see report.md for subjects that misfit", file=sys.stderr)
        return 3
    return 0


def _cmd_compare(args) -> int:
    from .reports.compare import DEFAULT_PROBLEMS, run_compare

    problems = args.problems or [str(Path("problems") / f"{n}.toml") for n in DEFAULT_PROBLEMS]
    doc = run_compare(problems, args.subjects, Path(args.out), verbose=args.verbose, command=_command_line())
    for name, r in doc["problems"].items():
        rms = f"RMS {r['rms_Nm']:.2f} N m" if r["success"] else "NOT CONVERGED"
        print(f"{name:18s} {r['status']:28s} {rms}")
    _print_warnings(doc.get("warnings", []))  # each fit's, named by its problem
    print(f"wrote {args.out}/comparison.md; open {args.out}/report.html")
    return 0 if all(r["success"] for r in doc["problems"].values()) else 3


def _cmd_codegen(args) -> int:
    from .body.parameter_sets import parameter_set
    from .export.codegen import compiler, generate
    from .reports.fit import leg_from_fit

    leg = leg_from_fit(args.params) if args.params.endswith(".json") else parameter_set(args.params)[1]
    from dataclasses import replace

    from .body.parameter_sets import strength_warnings

    leg = replace(leg, warnings=tuple(leg.warnings) + tuple(strength_warnings(args.params)))
    _print_warnings(leg.warnings)
    if args.muscles and len(set(args.muscles)) != len(args.muscles):
        raise InputError("--muscles", "a muscle is named twice")
    for name in args.muscles or []:
        if name not in leg.muscle_names:
            raise InputError("--muscles", f"unknown muscle {name!r}; expected some of {', '.join(leg.muscle_names)}")
    if args.verify and args.no_build:
        raise InputError("--verify", "needs the library: drop --no-build")
    if args.verify and compiler() is None:
        raise InputError("--verify", "no C compiler found (tried cc, gcc, clang): cannot build the library to "
                                     "verify; install one (e.g. apt-get install gcc make)")
    out = Path(args.out)
    inputs = [args.params] if Path(args.params).exists() else []
    # sources, library and verification are built aside and renamed into place together
    with result_folder(out, "codegen", inputs) as tmp:
        generated = generate(tmp, leg, _model_options(args, leg), args.muscles)
        status = 0 if args.no_build else _build_and_verify(tmp, leg, args)
    print(f"wrote {len(generated.functions)} generated functions to {out}/myocal_model.c (documented in myocal.h)")
    return status


def _build_and_verify(out: Path, leg, args) -> int:
    from .export.codegen import build, compiler

    if compiler() is None:
        print("no C compiler found: sources written, library not built", file=sys.stderr)
        return 0
    result = build(out)
    if "warning" in result.stderr:
        print(result.stderr, file=sys.stderr)
    print(f"built {args.out}/libmyocal_model.so and {args.out}/example")
    return _verify(out, leg, args) if args.verify else 0


def _verify(out: Path, leg, args) -> int:
    from .export.verify import verify
    from .fileio import atomic_write_json

    doc = verify(out, leg, _model_options(args, leg))
    atomic_write_json(out / "verify.json", doc)
    def number(v):
        return "n/a" if v is None else f"{v:.2g}"

    print(f"verify: {doc['points']} points, pennation angles {doc['pennation_angles_rad']} rad; failures C "
          f"{doc['failures_c']}, Python {doc['failures_python']}; max |lce_C - lce_Python| "
          f"{number(doc['max_abs_diff_lce_norm'])} Lceopt, max |f_C - f_Python| {number(doc['max_abs_diff_f'])}; "
          f"wrote {args.out}/verify.json")
    if not doc["passed"]:
        why = ("the solvers fail on some points" if doc["failures_c"] or doc["failures_python"]
               else "the compiled model does not agree with Python")
        print(f"myocal: VERIFICATION FAILED: {why} (see verify.json)", file=sys.stderr)
        return 3
    return 0


def _quiet_log(line: str) -> None:
    """--quiet: of the loop's log, only the warnings (to standard error)."""
    if line.lstrip().startswith("warning:"):
        print(f"myocal: {line.strip()}", file=sys.stderr)


def _cmd_loop(args) -> int:
    from .isometric.loop import run_loop
    from .isometric.problem import load_problem
    from .reports.loop import write_loop

    spec = load_problem(args.problem)
    out = check_output_folder(Path(args.out) if args.out is not None else Path("results") / f"{spec.name}_loop",
                              spec.input_paths(args.subjects), "loop")
    _check_candidates(args.candidates)
    result = run_loop(spec, args.subjects, args.candidates, log=_quiet_log if args.quiet else print)
    doc = write_loop(out, result, _command_line())
    print(f"effects added: {', '.join(doc['effects_added']) or 'none'}; RMS {doc['baseline']['rms_Nm']:.2f} -> "
          f"{doc['final']['rms_Nm']:.2f} N m, held-out {doc['baseline']['heldout_rms_Nm']:.2f} -> "
          f"{doc['final']['heldout_rms_Nm']:.2f} N m; wrote {out}/loop.json; open {out}/report.html")
    return 0


def _cmd_design(args) -> int:
    from .body.leg import TASKS
    from .isometric.design import design
    from .isometric.identification import resolve
    from .isometric.problem import load_problem
    from .reports.design import write_design
    import numpy as np

    spec = load_problem(args.problem)
    fit = Path(args.fit)
    if not fit.is_file():
        raise InputError(fit, "no such fit result (give the fit.json of `myocal fit` on this problem)")
    inputs = spec.input_paths(args.subjects) + [fit]
    out = check_output_folder(Path(args.out) if args.out is not None else Path("results") / f"{spec.name}_design",
                              inputs, "design")
    names = {t.value: t for t in TASKS}
    tasks = None
    if args.tasks:
        unknown = [t for t in args.tasks if t not in names]
        if unknown:
            raise InputError("--tasks", f"unknown task(s) {', '.join(unknown)}; expected some of {', '.join(names)}")
        tasks = [names[t] for t in dict.fromkeys(args.tasks)]  # each once, in the order given
    ident = resolve(spec, args.subjects)
    d = design(ident, fit, args.points, tasks)
    _print_warnings(d.warnings)
    write_design(out, d, spec.path, fit.resolve(), [s.id for s in ident.subjects], inputs, _command_line())
    shrunk = [b / a for a, b in zip(d.ci95_halfwidth_today, d.ci95_halfwidth_with_design) if a > 0]
    print(f"design: {len(d.points)} postures of {d.candidates} candidates (D-optimal, greedy); predicted 95 % "
          f"half-widths shrink to {100 * float(np.median(shrunk)) if shrunk else float('nan'):.0f} % of today's "
          f"(median); wrote {out}/design.csv and design.json")
    return 0


def _cmd_synth(args) -> int:
    import numpy as np

    from .body.leg import TASKS
    from .body.parameter_sets import parameter_set
    from .isometric.effects import CANDIDATES, planted_values
    from .isometric.population import DEFAULT_POPULATION, load_population, subjects_from
    from .isometric.synth import posture_grid, write_with_effects

    population = load_population(args.population or DEFAULT_POPULATION,
                                 lambda name: parameter_set(name or args.params or "published")[1])
    if population.parameter_set is not None and args.params is not None and population.parameter_set != args.params:
        raise InputError(population.path, f"the population is of parameter set {population.parameter_set!r}, but "
                                          f"--params says {args.params!r}; give one of them")
    name, leg = parameter_set(population.parameter_set or args.params or "published")
    effects = {}
    for item in args.effect or []:
        effect, _, mag = item.partition("=")
        if effect not in CANDIDATES:
            raise InputError("--effect", f"unknown effect {effect!r}; expected one of {', '.join(CANDIDATES)}")
        try:
            magnitude = float(mag) if mag else 1.0
        except ValueError:
            raise InputError("--effect", f"{item}: expected NAME=MAGNITUDE with a number, e.g. {effect}=1.5") from None
        if effect in effects:
            raise InputError("--effect", f"{effect} is given twice")
        if not 0 <= magnitude <= 100:
            raise InputError("--effect", f"{item}: the magnitude must be a number from 0 to 100 (1 = typical)")
        try:
            effects[effect] = planted_values(effect, magnitude, leg, strict=True)
        except ValueError as exc:
            raise InputError("--effect", f"{item}: {exc}") from None
    rng = np.random.default_rng(args.seed)
    drawn = subjects_from(population, args.n_subjects, rng, args.noise_sd)
    subjects = []
    for s, values in drawn:
        s.parameters = {(p.name, p.muscle): values[p.label] for p in population.parameters if p.muscle is not None}
        subjects.append(s)
    if args.points < 2:
        raise InputError("--points", f"{args.points} point per sweep is no sweep: every point of a task would be at "
                                     "one angle of its joint; give 2 at least (7 by default)")
    if args.points == 2:
        print("myocal: warning: --points 2: each sweep is two angles, a line; the force-length curvature (the "
              "widths) shows only through the other joints' grid", file=sys.stderr)
    postures = {t: posture_grid(t, args.points) for t in TASKS}
    provenance = (f"seed {args.seed}; population {population.name} ({population.path.name})"
                  + (f"; parameters {population.parameter_set or args.params}"
                     if (population.parameter_set or args.params) not in (None, "published", "theoretical") else ""))
    # in chunks: one NLP of every subject grows superlinearly (a thousand subjects)
    chunk = 50
    with result_folder(args.out, "synth") as tmp:
        written = []
        for k in range(0, len(subjects), chunk):
            try:
                written += write_with_effects(tmp, leg, subjects[k:k + chunk], _model_options(args, leg), postures,
                                              effects, rng, provenance=provenance)
            except RuntimeError as exc:  # no equilibrium: parameters no muscle has
                raise InputError(population.path, f"{exc} (a subject drawn from this population); check its means "
                                                  "and SDs") from None
        _write_truth(tmp / "population_truth.csv", population, subjects)
    print(f"wrote {len(written)} subjects to {args.out} (population {population.name}; planted: "
          f"{', '.join(effects) or 'nothing'}); their true values in {args.out}/population_truth.csv")
    return 0


def _write_truth(path, population, subjects) -> None:
    """One row per generated subject with its drawn values (the truth a cohort calibration is checked against)."""
    from .fileio import atomic_write_text

    labels = ["strength_scale"] + [p.label for p in population.parameters if p.muscle is not None]
    lines = ["subject,height_m," + ",".join(labels)]
    for s in subjects:
        truth = s.truth
        lines.append(f"{s.id},{s.height_m!r}," + ",".join(repr(float(truth[k])) for k in labels))
    atomic_write_text(path, "\n".join(lines) + "\n")


def _stimulation(args):
    """Stimulation on/off times from ``--stimulation ON OFF`` (s), or (None, None): detect from the force."""
    if args.stimulation is None:
        return None, None
    on, off = args.stimulation
    if not off > on:
        raise InputError("--stimulation", f"expected ON < OFF (s), got {on} {off}")
    return on, off


def _cmd_stretch_fit(args) -> int:
    from .reports.stretch import write_failure, write_fit
    from .stretch.calibration import fit
    from .stretch.trials import load_trial

    if args.old_effect is not None:
        if args.element not in (None, args.old_effect):
            raise InputError("--effect", f"--element {args.element} and --effect {args.old_effect} (its old name) "
                                         "disagree; give --element only")
        print(f"myocal: warning: stretch fit --effect is now --element (the titin-like element is part of the muscle "
              f"model; --effect is myocal synth's loop effects); --effect goes in 0.4: use --element "
              f"{args.old_effect}", file=sys.stderr)
        args.element = args.old_effect

    out = check_output_folder(Path(args.out), list(args.trials) + ([args.start] if args.start else []), "stretch-fit")
    if len(set(map(str, args.trials))) != len(args.trials):
        raise InputError("--trials", "a trial is given twice")
    if args.free and len(set(args.free)) != len(args.free):
        raise InputError("--free", "a parameter is named twice")
    start = _stretch_start(args) if args.start else None
    trials = [load_trial(f, *_stimulation(args)) for f in args.trials]
    _print_warnings(w for t in trials for w in t.warnings)
    model, info = fit(args.model, trials, element=args.element, max_iter=args.max_iter, verbose=args.verbose,
                      step=args.step, free_names=args.free, start=start, max_wall_time_s=args.max_time)
    if start is not None:
        info["start_from"] = str(args.start)
    if not info["success"]:
        path = write_failure(out, info, trials, _command_line())
        print(f"myocal: STRETCH FIT DID NOT CONVERGE: {info['status']} after {info['iterations']} iterations; "
              f"no parameters written (see {path}{_kept(out, path)})", file=sys.stderr)
        return 3
    doc = write_fit(out, model, info, trials, _command_line())
    _print_warnings(info.get("warnings") or [])
    pooled = doc["pooled_errors"]
    print(f"converged ({info['status']}, {info['iterations']} iterations, {info['wall_time_s']:.1f} s): pooled RMS "
          f"{pooled['rms_N']:.2f} N ({pooled['rms_percent_of_peak']:.1f} % of peak)"
          + (f"; at a bound: {', '.join(info['at_bound'])}" if info.get("at_bound") else ""))
    for name, e in doc["errors"].items():
        print(f"{name}: RMS {e['rms_N']:.2f} N ({e['rms_percent_of_peak']:.1f} % of peak)")
    print(f"wrote {out}/params.json; open {out}/report.html")
    return 0


def _stretch_start(args):
    """``stretch fit --start``: the start model from an earlier params.json (same model, or without the element)."""
    from .reports.stretch import read_params
    from .stretch.calibration import element_start

    earlier = read_params(args.start)
    if earlier.kind != args.model or earlier.element not in (None, args.element):
        label = earlier.kind + (f" + {earlier.element}" if earlier.element else "")
        wanted = args.model + (f" + {args.element}" if args.element else "")
        raise InputError(args.start, f"a {label} calibration cannot start a {wanted} one; expected the {wanted} "
                                     f"model{' or the ' + args.model + ' model without ' + args.element if args.element else ''}")
    return element_start(earlier, args.element) if earlier.element != args.element else earlier


def _cmd_stretch_study(args) -> int:
    from .muscle.model import registered
    from .reports.stretch import write_study
    from .stretch.trials import load_trial

    calibration = [load_trial(f, *_stimulation(args)) for f in args.calibration]
    prediction = [load_trial(f, *_stimulation(args)) for f in args.prediction or []]
    _print_warnings(w for t in calibration + prediction for w in t.warnings)
    models = tuple((registered()[label].family, registered()[label].element) for label in args.models)
    doc = write_study(calibration, prediction, Path(args.out), models=models, max_iter=args.max_iter,
                      verbose=args.verbose, reuse=args.reuse, starts=args.starts, max_wall_time_s=args.max_time,
                      command=_command_line())
    for label, m in doc["models"].items():
        if not m["converged"]:
            print(f"{label}: CALIBRATION DID NOT CONVERGE ({m['fit']['status']}); no predictions")
            continue
        c, p = m["calibration_pooled"], m.get("prediction_pooled")
        print(f"{label}: calibration RMS {c['rms_N']:.2f} N ({c['rms_percent_of_peak']:.1f} %)"
              + (f", prediction RMS {p['rms_N']:.2f} N ({p['rms_percent_of_peak']:.1f} %)" if p else ""))
    print(f"wrote {args.out}/study.json; open {args.out}/report.html")
    return 0 if all(m["converged"] for m in doc["models"].values()) else 3


PREDICTION_HEADER = "time_s,force_N"


def _check_prediction_file(out: Path, inputs) -> None:
    """``stretch predict --out``: never an input, never a file that is not an earlier prediction."""
    if not str(out).strip():
        raise InputError("--out", "is empty; expected the path of the prediction CSV")
    for parent in out.parents:
        if parent.exists() and not parent.is_dir():
            raise InputError(out, f"cannot be created: {parent} is a file, not a folder")
    for path in inputs:
        if out.exists() and Path(path).exists() and out.resolve() == Path(path).resolve():
            raise InputError(out, f"is an input ({path}); give another --out")
    if out.is_dir():
        raise InputError(out, "is a folder; expected the path of the prediction CSV")
    if out.exists():
        try:
            first = out.read_text(encoding="utf-8").split("\n", 1)[0].strip()
        except (OSError, UnicodeDecodeError):
            first = ""
        if first != PREDICTION_HEADER:
            raise InputError(out, f"exists and is not a myocal prediction (its first line is not {PREDICTION_HEADER}); "
                                  "choose another --out")
    parent = out.parent if str(out.parent) else Path(".")
    if parent.exists() and not os.access(parent, os.W_OK):
        raise InputError(out, f"cannot be written: {parent} is not writable")


def _cmd_stretch_predict(args) -> int:
    from .fileio import atomic_write_text
    from .reports.stretch import read_params
    from .stretch.metrics import trial_errors
    from .stretch.trials import load_trial

    _check_prediction_file(Path(args.out), [args.params, args.trial])
    model = read_params(args.params)
    trial = load_trial(args.trial, *_stimulation(args))
    _print_warnings(trial.warnings)
    force = model.simulate(trial)
    lines = [PREDICTION_HEADER] + [f"{t:.6g},{f:.6f}" for t, f in zip(trial.time_s, force)]
    atomic_write_text(Path(args.out), "\n".join(lines) + "\n")
    e = trial_errors(trial, force)
    print(f"{trial.name}: RMS {e['rms_N']:.2f} N ({e['rms_percent_of_peak']:.1f} % of peak); wrote {args.out}")
    return 0


def _positive(kind, upper=None):
    """An argparse type: a positive number of ``kind`` (at most ``upper``)."""
    def parse(text):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a {'whole ' if kind is int else ''}number, got {text!r}") from None
        if not value > 0 or (upper is not None and value > upper):
            raise argparse.ArgumentTypeError(f"expected a number in (0, {upper}]" if upper else
                                             f"expected a positive number, got {text}")
        return value
    return parse


def _in_range(kind, lower, upper):
    """An argparse type: a number of ``kind`` from ``lower`` to ``upper`` (as subject files are checked)."""
    def parse(text):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        if not lower <= value <= upper:
            raise argparse.ArgumentTypeError(f"expected a number from {lower:g} to {upper:g}, got {text}")
        return value
    return parse


def _non_negative(text: str, upper: float = 100.0) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not 0 <= value <= upper:
        raise argparse.ArgumentTypeError(f"expected a number from 0 to {upper:g}, got {text}")
    return value


def _non_negative_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 0, got {text}")
    return value


def _step(text: str) -> float:
    value = _positive(float, 0.1)(text)
    if value < 1e-4:
        raise argparse.ArgumentTypeError(f"expected a step from 0.0001 to 0.1 s, got {text}")
    return value


def _parse_posture(text: str):
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError("expected three numbers: hip,knee,ankle in degrees") from None
    if len(values) != 3:
        raise argparse.ArgumentTypeError("expected three numbers: hip,knee,ankle in degrees")
    from .isometric.subjects import ANGLE_LIMITS_DEG

    for value, (column, (lo, hi)) in zip(values, ANGLE_LIMITS_DEG.items()):
        if not lo <= value <= hi:
            raise argparse.ArgumentTypeError(f"{column.replace('_deg', '')} {value:g} deg is outside the "
                                             f"physiological range {lo:g}..{hi:g} deg")
    return values


def _add_moments(sub) -> None:
    p = sub.add_parser("moments", help="predict and plot maximal isometric moment-angle curves of the six tasks",
                       description="Predict the maximal isometric moments of the six tasks (hip, knee, ankle; "
                                   "flexion and extension) for one or more parameter sets, plot the moment-angle "
                                   "curves with measured subject data overlaid, and a hip x knee map of the hip "
                                   "extension moment (van den Bogert et al. 1998, Fig. 3).")
    p.add_argument("--params", nargs="+", default=["published", "theoretical"], metavar="SET",
                   help="parameter sets: 'published' (gait2dc), 'theoretical' (all widths 0.54) or leg TOML files "
                        "(default: published theoretical)")
    p.add_argument("--subjects", nargs="*", default=[], metavar="DIR",
                   help="subject folders, or folders of subject folders, to overlay and score")
    p.add_argument("--out", default="results/moments", help="output folder (default results/moments)")
    p.add_argument("--posture", type=_parse_posture, default=[0.0, 0.0, 0.0], metavar="HIP,KNEE,ANKLE",
                   help="posture of the untested joints for curves without subjects, deg (default 0,0,0)")
    _add_model_options(p)
    p.set_defaults(func=_cmd_moments)


def _add_workers_option(p) -> None:
    p.add_argument("--workers", type=_positive(int, 256), default=None, metavar="N",
                   help="worker processes for independent solves (starts, folds, refits, a study's models; default: "
                        "one per core); results do not depend on it. They run one after another while Ipopt's "
                        "output is shown, so that its tables stay readable")


def _add_verbosity(p, verbose: str | None) -> None:
    """``--quiet`` (only warnings, errors and the summary; no progress bars) and, where the command runs
    Ipopt, ``--verbose`` (Ipopt's iteration tables), mutually exclusive."""
    talk = p.add_mutually_exclusive_group()
    if verbose:
        talk.add_argument("--verbose", action="store_true", help=verbose)
    talk.add_argument("--quiet", action="store_true", help="only warnings, errors and the summary (no progress bars)")


def _add_fit(sub) -> None:
    p = sub.add_parser("fit", help="identify muscle parameters from isometric joint moments (one Ipopt NLP)",
                       description="Fit the free parameters of a problem file to the maximal isometric moments "
                                   "of its subjects as one Ipopt NLP with equilibrium fibre lengths as decision "
                                   "variables. Writes fit.json, report.md, figures and the resolved problem; a fit "
                                   "that does not converge exits with status 3 and writes only failure.json.")
    p.add_argument("problem", help="problem file (problems/*.toml)")
    p.add_argument("--subjects", nargs="+", metavar="DIR",
                   help="subject folders or folders of subject folders (overrides the problem's list)")
    p.add_argument("--out", help="output folder (default results/<problem name>/)")
    p.add_argument("--ipopt", action="append", type=_parse_ipopt, metavar="KEY=VALUE",
                   help="override an Ipopt option, e.g. --ipopt max_iter=50 (repeatable)")
    _add_verbosity(p, "Ipopt's iteration tables of every start (the starts then run one after another)")
    _add_workers_option(p)
    p.add_argument("--figures", choices=("default", "all", "none"), default="default",
                   help="default: one overview of measured and fitted moments (fast); all: also per-subject "
                        "curves, residuals, hip-knee maps and widths; none: no figures")
    p.add_argument("--profile", action="store_true",
                   help="95%% confidence intervals of every free parameter from its profile likelihood (each "
                        "parameter fixed on a sequence of values and the rest re-fitted; tens of warm solves per "
                        "parameter, in parallel); without it the intervals are Wald intervals from the "
                        "Gauss-Newton standard errors")
    p.set_defaults(func=_cmd_fit)


def _add_cohort(sub) -> None:
    p = sub.add_parser("cohort", help="calibrate every subject of a cohort, with the population as prior (Dask)",
                       description="Cohort calibration: the population stage (the problem's shared fit, on every "
                                   "subject or on [cohort] population_subjects), then every subject fitted on its own "
                                   "with the population estimate and spread as the prior of its parameters marked "
                                   "sharing = \"personal\" (log-normal for positive ones), the population prior "
                                   "re-estimated from the personal fits for up to [cohort] rounds. Subjects run on "
                                   "Dask: a local cluster with one worker process per core, or an existing "
                                   "scheduler. Writes subjects/<id>.json as each subject finishes, then cohort.csv, "
                                   "population.json and report.md.")
    p.add_argument("problem", help="problem file with personal parameters (problems/cohort.toml)")
    p.add_argument("--subjects", nargs="+", metavar="DIR",
                   help="subject folders or folders of subject folders (overrides the problem's list)")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--workers", type=_positive(int, 256), default=None, metavar="N",
                       help="worker processes of the local Dask cluster (default: one per core)")
    where.add_argument("--scheduler", metavar="ADDRESS",
                       help="an existing Dask scheduler, e.g. tcp://10.0.0.5:8786 (start one with `dask scheduler`, "
                            "its workers with `dask worker tcp://10.0.0.5:8786 --nthreads 1`; myocal must be "
                            "installed where they run)")
    p.add_argument("--out", help="output folder (default results/<problem name>_cohort/)")
    p.add_argument("--resume", action="store_true",
                   help="continue a killed run in --out: subjects already fitted in the current round are kept")
    _add_verbosity(p, "Ipopt's tables of the population stage")
    p.set_defaults(func=_cmd_cohort)


def _add_compare(sub) -> None:
    p = sub.add_parser("compare", help="run several problem files in turn and tabulate error and parameters",
                       description="Run problem files one after another (default: the four hybrid calibrations "
                                   "theoretical, width_slack, lceopt_slack, phenomenological in problems/) and "
                                   "write comparison.md/.json with the error per task and the fitted parameters.")
    p.add_argument("problems", nargs="*", help="problem files (default: the four hybrid calibrations)")
    p.add_argument("--subjects", nargs="+", metavar="DIR", help="override the problems' subjects")
    p.add_argument("--out", default="results/compare", help="output folder (default results/compare)")
    _add_verbosity(p, "Ipopt's iteration tables of every problem's starts")
    p.set_defaults(func=_cmd_compare)


def _add_codegen(sub) -> None:
    p = sub.add_parser("codegen", help="export the state equation, Jacobians and equilibrium as C code",
                       description="Generate C code (CasADi code generator) for the implicit state equation "
                                   "f(x, xdot, u, p) = 0 of one muscle and of the eight-muscle leg, with Jacobians "
                                   "with respect to x, xdot, u and p, parameters as inputs or baked in, plus the "
                                   "isometric equilibrium; write a documented header, a Makefile and an example "
                                   "program, and compile them. Nothing is written outside --out. With --verify, "
                                   "compare the compiled equilibrium and state equation with Python on a wide grid "
                                   "(verify.json; exit status 3 on any failure or disagreement).")
    group = p.add_mutually_exclusive_group()
    group.add_argument("--muscles", nargs="+", metavar="NAME",
                       help="also generate single-muscle functions with these muscles' parameters baked in")
    group.add_argument("--model", choices=["leg8"], default="leg8", help="the whole-leg model (default leg8)")
    p.add_argument("--params", default="published",
                   help="parameters to bake in: published, theoretical, a leg TOML or a fit.json (default published)")
    p.add_argument("--out", default="build/c", help="output folder (default build/c)")
    p.add_argument("--no-build", action="store_true", help="write the sources only")
    p.add_argument("--verify", action="store_true",
                   help="after building, compare C and Python on a wide grid; write verify.json")
    _add_model_options(p)
    p.set_defaults(func=_cmd_codegen)


def _add_loop(sub) -> None:
    p = sub.add_parser("loop", help="fit, analyse the residual, add the missing effect, refit; report before/after",
                       description="Close the loop: fit the declared model, test whether the residual is structure "
                                   "or noise, rank the candidate effects (score test from the NLP's sensitivities), "
                                   "refit the best few and accept an effect only if it lowers the held-out error "
                                   "(leave-one-posture-out) by more than noise would; repeat until nothing helps. "
                                   "Writes loop.json and report.md.")
    p.add_argument("problem", help="problem file (problems/*.toml)")
    p.add_argument("--subjects", nargs="+", metavar="DIR", help="override the problem's subjects")
    p.add_argument("--out", help="output folder (default results/<problem name>_loop/)")
    p.add_argument("--candidates", nargs="+", metavar="EFFECT", help="restrict the candidate effects (listed "
                                                                       "below)")
    p.epilog_from = _candidate_list
    _add_workers_option(p)
    _add_verbosity(p, None)
    p.set_defaults(func=_cmd_loop)


def _add_design(sub) -> None:
    p = sub.add_parser("design", help="propose the postures that most shrink the parameter uncertainty",
                       description="Experiment design: from a fit of a problem, choose the N postures (task and "
                                   "hip, knee, ankle angles within each task's reachable range), each measured on "
                                   "every subject, that maximise the determinant of the Fisher information of the "
                                   "free parameters at the fitted values (D-optimal, greedy). Writes design.csv "
                                   "(task,hip_flexion_deg,knee_flexion_deg,ankle_dorsiflexion_deg) and design.json "
                                   "(predicted 95 % half-widths per parameter with today's data and with the "
                                   "design).")
    p.add_argument("problem", help="problem file (problems/*.toml)")
    p.add_argument("--fit", required=True, metavar="FIT.json", help="fit.json of `myocal fit` on this problem")
    p.add_argument("--points", required=True, type=_positive(int, 10000), metavar="N", help="postures to propose")
    p.add_argument("--tasks", nargs="+", metavar="TASK", help="restrict the design to these tasks")
    p.add_argument("--subjects", nargs="+", metavar="DIR", help="override the problem's subjects")
    p.add_argument("--out", help="output folder (default results/<problem name>_design/)")
    p.set_defaults(func=_cmd_design)


def _add_synth(sub) -> None:
    p = sub.add_parser("synth", help="generate subject folders from a parameter set, planted effects and noise",
                       description="Write synthetic subjects in the subject format from a known parameter set plus "
                                   "planted effects (--effect NAME[=MAGNITUDE], magnitude 1 = typical) and noise.")
    p.add_argument("--out", required=True, help="folder to write subject folders into")
    p.add_argument("--params", default=None, help="true parameter set (default: the population's, else published)")
    p.add_argument("--effect", action="append", metavar="NAME[=MAGNITUDE]", help="plant an effect (repeatable)")
    p.add_argument("--noise-sd", type=_non_negative, default=2.0,
                   help="noise standard deviation, N m, 0 to 100 (default 2)")
    p.add_argument("--n-subjects", type=_positive(int, 1000), default=3, help="number of subjects (default 3)")
    p.add_argument("--points", type=_in_range(int, 1, 200), default=7,
                   help="points per sweep, 2 to 200 (default 7; with 2 a sweep is a line and shows no curvature)")
    p.add_argument("--seed", type=_non_negative_int, default=0)
    p.add_argument("--population", metavar="POP.toml", default=None,
                   help="draw each subject's parameters from this population (per parameter a mean and an SD; "
                        "log-normal for positive ones; e.g. problems/populations/strength_and_slack.toml); default: "
                        "myocal's default test population (strength scale 0.85 +- 0.15, muscle parameters as --params)")
    _add_model_options(p)
    p.set_defaults(func=_cmd_synth, pee="off")


def _add_stimulation_option(q) -> None:
    q.add_argument("--stimulation", nargs=2, type=float, metavar=("ON_S", "OFF_S"),
                   help="stimulation on and off times (s) of every trial (default: detected from the force)")


def _add_stretch_fit_options(q, max_iter: int = 1000, max_time: float | None = None, per: str = "fit") -> None:
    """Options shared by ``stretch fit`` and ``stretch study``."""
    q.add_argument("--max-iter", type=_positive(int, 100000), default=max_iter,
                   help=f"Ipopt iteration limit per {per} (default {max_iter}); one that reaches it is not converged")
    q.add_argument("--max-time", type=_positive(float, 86400.0), default=max_time, metavar="SECONDS",
                   help=f"wall-time guard per {per} (Ipopt's max_wall_time; default {max_time or 'none'}): one that "
                        "reaches it is not converged; where it is reached, the result depends on the machine's speed")
    _add_verbosity(q, "Ipopt's iteration tables (by default a progress bar on a terminal)")
    _add_stimulation_option(q)


def _add_stretch(sub) -> None:
    from .muscle.model import registered
    from .stretch.simulation import STEP
    from .stretch.study import STUDY_MAX_ITER, STUDY_MAX_WALL_TIME_S, STUDY_STARTS

    models = registered()
    families = sorted({m.family for m in models.values()})
    elements = {m.element: m.description for m in models.values() if m.element}
    p = sub.add_parser("stretch", help="stretch experiments: calibrate Hill or DM models on trials, predict others",
                       description="Constant-velocity stretch experiments (Herzog & Leonard 2002 format: "
                                   "time_s,length_change_mm,force_N).")
    ssub = p.add_subparsers(dest="stretch_command", metavar="ACTION", required=True)
    q = ssub.add_parser("fit", help="calibrate a model through the simulation of trials (Ipopt, direct collocation)")
    q.add_argument("--model", choices=families, required=True)
    q.add_argument("--element", choices=sorted(elements), default=None,
                   help="an element added to the model: " + "; ".join(f"{k}: {v}" for k, v in elements.items()))
    # 0.2's name of --element, which --effect of myocal synth (a loop effect) made ambiguous; goes in 0.4
    q.add_argument("--effect", choices=sorted(elements), default=None, dest="old_effect", help=argparse.SUPPRESS)
    q.add_argument("--trials", nargs="+", required=True, metavar="FILE")
    q.add_argument("--out", required=True, help="output folder: params.json, report.md, trials.png")
    q.add_argument("--step", type=_step, default=STEP, help=f"integration step, s, 0.0001 to 0.1 (default {STEP})")
    q.add_argument("--free", nargs="+", metavar="PARAM",
                   help="free parameters (default all of the model's; SEE slack is always free)")
    q.add_argument("--start", metavar="PARAMS.json",
                   help="start from an earlier calibration's params.json: of the same model, or of the model "
                        "without --element (the element's parameters then at their table starts). From the model "
                        "without the element this is how the stretch study starts it: the nested model's optimum "
                        "is the natural start of the larger one (bench/README.md has the iterations)")
    _add_stretch_fit_options(q)
    q.set_defaults(func=_cmd_stretch_fit)
    q = ssub.add_parser("study", help="calibrate Hill, DM and Hill + titin on some trials and predict others")
    q.add_argument("--calibration", nargs="+", required=True, metavar="FILE", help="trials to calibrate on")
    q.add_argument("--prediction", nargs="*", metavar="FILE", help="trials to predict with the parameters fixed")
    q.add_argument("--out", required=True, help="output folder: study.json, report.md, figures, one folder per model")
    q.add_argument("--models", nargs="+", choices=list(models), default=["hill", "dm", "hill+titin"],
                   help="models of the study (default hill dm hill+titin; a model with an element starts from the "
                        "optimum of the model without it when that is in the study, and from its default start too "
                        "if that fails or ends worse)")
    q.add_argument("--reuse", action="store_true",
                   help="take converged fits of the same model and calibration files from OUT/<model>/params.json")
    q.add_argument("--starts", type=_positive(int, 1000), default=None, metavar="N",
                   help="seeded starts of each model without an element (default: "
                        + ", ".join(f"{k} {v}" for k, v in STUDY_STARTS.items()) + "; start 0 is the table's): "
                        "the best converged one is the model, the report gives the spread of all")
    _add_stretch_fit_options(q, STUDY_MAX_ITER, STUDY_MAX_WALL_TIME_S, "start")
    _add_workers_option(q)
    q.set_defaults(func=_cmd_stretch_study)
    q = ssub.add_parser("predict", help="simulate a trial with calibrated parameters")
    q.add_argument("--params", required=True, help="params.json of a stretch fit")
    q.add_argument("--trial", required=True, help="trial CSV")
    q.add_argument("--out", required=True, help="output CSV with columns time_s,force_N")
    _add_stimulation_option(q)
    q.set_defaults(func=_cmd_stretch_predict)


#: the arguments of the running command (main's argv), for the provenance of what it writes
_ARGV: list = []


def _command_line() -> str:
    return "myocal " + " ".join(_ARGV)


def _cmd_osim_export(args) -> int:
    from .osim.export import export, export_source

    if (args.pee is not None or args.force_length is not None) and Path(args.params).suffix.lower() == ".json":
        raise InputError("--pee/--force-length", "a fit.json states its own model options; these apply to a "
                                                 "parameter set or leg TOML only")
    options = (args.force_length, None if args.pee is None else args.pee == "on")
    check_output_folder(args.out, [args.params] if Path(args.params).exists() else [], "osim")
    source = export_source(args.params, args.subject, args.body_mass_kg, options)
    _print_warnings(source.leg.warnings)
    record = export(args.out, source, args.muscle_model, _command_line())
    _print_warnings(w for w in record["warnings"] if w not in source.leg.warnings)
    worst = max((m["active_force_length"].get("residual_Fmax") or {}).get("max_abs_Fmax", 0.0)
                for m in record["muscles"])
    print(f"osim export: {record['opensim_class']} leg at {record['height_m']:.2f} m"
          f"{' (' + args.subject + ', strength x' + format(record['strength_scale'], '.3f') + ')' if args.subject else ''}; "
          f"largest active force-length mapping error {worst:.3f} Fmax; wrote {args.out}/leg8.osim and export.json")
    return 0


def _cmd_osim_verify(args) -> int:
    from .osim.verify import verify
    from .reports.osim import write_verify

    check_output_folder(args.out, [], "osim")
    subjects = args.subjects
    if not subjects:
        if Path(args.params).suffix.lower() != ".json":
            raise InputError("--subjects", "give the subject folders whose postures to compare on (a fit.json "
                                           "names its own)")
        from .fileio import read_user_json

        doc = read_user_json(Path(args.params), "fit.json")
        subjects = [v["folder"] for v in (doc.get("subjects") or {}).values() if isinstance(v, dict) and "folder" in v]
        if not subjects:
            raise InputError(args.params, "names no subject folders; give --subjects")
    record, rows = verify(args.model, args.params, subjects, _command_line())
    write_verify(args.out, record, rows)
    _print_warnings(record["warnings"])
    compared = sum(e["compared"] for e in record["tasks"].values())
    largest = (f"largest difference {record['max_diff_pct_of_peak']:.2f} % of a task's peak "
               f"({record['max_diff_pct_of_peak_in_domain']:.2f} % where every loaded fibre is within 0.4..1.8 Lceopt)"
               if compared else "nothing compared")
    print(f"osim verify: {record['opensim_class']} vs myocal on {compared} of {record['points']} points: {largest}; "
          f"OpenSim equilibrium failures {record['opensim_equilibrium_failures']}; wrote {args.out}/osim_verify.json")
    if not record["passed"]:
        print("myocal: OPENSIM VERIFICATION FAILED: " + "; ".join(record["problems"]), file=sys.stderr)
        return 3
    return 0


def _cmd_osim_import(args) -> int:
    from .body.parameter_sets import parameter_set
    from .osim.importer import import_model, parse_coordinates, parse_groups

    _, base = parameter_set(args.base)
    groups = parse_groups(args.muscles, base.muscle_names)
    record = import_model(args.model, groups, parse_coordinates(args.coordinates), args.out, args.height_m,
                          args.base, _command_line(), args.path_order, args.paths_only)
    worst = max(m["path"]["length_fit_max_abs_m"] for m in record["muscles"])
    arm = max(max(m["path"]["moment_arm_max_abs_error_m"].values()) for m in record["muscles"])
    kind = "constant moment arms" if args.path_order == 1 else f"polynomial paths of degree {args.path_order}"
    print(f"osim import: {len(record['muscles'])} leg muscles from {len(sum(groups.values(), []))} OpenSim muscles; "
          f"{kind}: length error up to {1000 * worst:.1f} mm, moment arm error up to {100 * arm:.1f} cm "
          f"(see {Path(args.out).with_suffix('.import.json')}); wrote {args.out}")
    return 0


def _add_osim(sub) -> None:
    from .osim.export import MUSCLE_MODELS

    p = sub.add_parser("osim", help="OpenSim: export the leg as a .osim model, verify it against myocal",
                       description="OpenSim interface (needs the opensim package: pip install 'myocal[opensim]'); "
                                   "OpenSim runs in a subprocess.")
    osub = p.add_subparsers(dest="osim_command", metavar="ACTION", required=True)
    q = osub.add_parser("export", help="write the eight-muscle leg as DIR/leg8.osim with DIR/export.json")
    q.add_argument("--params", required=True, help="published, theoretical, a leg TOML file or a fit.json")
    q.add_argument("--subject", help="scale to this subject of the fit.json (height) with its strength scale")
    q.add_argument("--muscle-model", choices=MUSCLE_MODELS, default="dgf",
                   help="OpenSim muscle class: dgf (DeGrooteFregly2016Muscle, default), millard "
                        "(Millard2012EquilibriumMuscle), thelen (Thelen2003Muscle)")
    q.add_argument("--body-mass-kg", type=_in_range(float, 20.0, 250.0), default=None,
                   help="body mass for the segments (default the subject's, else 75 kg)")
    q.add_argument("--pee", choices=("on", "off"), help="parameter sets only: PEE on (default) or off")
    q.add_argument("--force-length", choices=("gaussian", "parabola"), help="parameter sets only (default gaussian)")
    q.add_argument("--out", required=True, help="output folder: leg8.osim, export.json")
    q.set_defaults(func=_cmd_osim_export)
    q = osub.add_parser("verify", help="maximal isometric moments by OpenSim and by myocal at the same activations")
    q.add_argument("model", help="DIR/leg8.osim written by `myocal osim export` (its export.json beside it)")
    q.add_argument("--params", required=True, help="the parameters it was exported from")
    q.add_argument("--subjects", nargs="+", metavar="DIR", help="subject folders whose postures to compare on "
                                                                "(default: those of a fit.json)")
    q.add_argument("--out", required=True, help="output folder (usually the export's): osim_verify.json and .png")
    q.set_defaults(func=_cmd_osim_verify)
    q = osub.add_parser("import", help="read an OpenSim model's muscles into a leg parameter file (LEG.toml)")
    q.add_argument("model", help="the .osim file")
    q.add_argument("--muscles", nargs="+", required=True, metavar="NAME=OSIM[,OSIM...]",
                   help="leg muscle = the OpenSim muscle(s) that form it, e.g. vasti=vasint_r,vaslat_r,vasmed_r")
    q.add_argument("--coordinates", nargs="+", metavar="JOINT=NAME",
                   help="the model's hip, knee and ankle coordinates (default hip=hip_flexion_r knee=knee_angle_r "
                        "ankle=ankle_angle_r; NAME=-COORD if it is minus myocal's flexion/dorsiflexion)")
    q.add_argument("--height-m", type=_positive(float, 2.5), required=True,
                   help="body height of the subject the model describes, m (the leg's reference height)")
    q.add_argument("--base", default="published",
                   help="parameter set for what OpenSim has no value for (force-velocity, damping) and for the "
                        "muscles not named (default published)")
    q.add_argument("--path-order", type=_positive(int, 6), default=1,
                   help="1: gait2d's constant moment arms (default); N > 1: anatomical paths, the muscle-tendon length "
                        "a polynomial of degree N of the joint angles, its derivatives the moment arms")
    q.add_argument("--paths-only", action="store_true",
                   help="import the paths only: the muscles keep the --base set's parameters (a problem's start, "
                        "e.g. theoretical, on the model's anatomy)")
    q.add_argument("--out", required=True, metavar="LEG.toml", help="leg TOML file to write (and LEG.import.json)")
    q.set_defaults(func=_cmd_osim_import)


def _add_params(sub) -> None:
    p = sub.add_parser("params", help="print (or write as a leg TOML) a parameter set of the eight-muscle leg",
                       description="Print the muscle parameters of a parameter set, or write them as a leg TOML "
                                   "file with --out.")
    p.add_argument("params", nargs="?", default="published",
                   help="published, theoretical, a leg TOML file or a fit.json (its fitted shared muscle values)")
    p.add_argument("--out", metavar="LEG.toml", help="write the set as a leg TOML file (e.g. a fit's calibration, "
                                                     "for [model] parameters of a problem) instead of printing it")
    p.set_defaults(func=_cmd_params)


class _Parser(argparse.ArgumentParser):
    """An argument parser whose epilog can be made when its help is shown (``epilog_from``): a list that
    needs a heavy import (the candidate effects import CasADi) then costs the other commands nothing."""

    epilog_from = None

    def format_help(self) -> str:
        if self.epilog_from is not None:
            self.epilog = self.epilog_from()
        return super().format_help()


def _candidate_list() -> str:
    from .isometric.effects import CANDIDATES

    return f"candidate effects (--candidates): {', '.join(CANDIDATES)}"


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="myocal",
        description="Build, calibrate and check Hill-type and cross-bridge models of muscle (CasADi, exact "
                    "derivatives).")
    parser.add_argument("--version", action="version", version=f"myocal {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for add in (_add_moments, _add_fit, _add_cohort, _add_compare, _add_codegen, _add_loop, _add_design, _add_synth,
                _add_stretch, _add_params, _add_osim):
        add(sub)
    return parser


def main(argv=None) -> int:
    global _ARGV
    _ARGV = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "command", None):
        parser.print_help()
        return 2
    from .runtime.parallel import set_default_workers

    from .runtime import progress as terminal

    previous_workers = set_default_workers(getattr(args, "workers", None))
    terminal.configure(quiet=getattr(args, "quiet", False))
    previous_show = warnings.showwarning

    def show(message, category, filename, lineno, file=None, line=None):
        if category.__name__ == "CompileWarning":  # (by name: the CLI does not import CasADi to start)
            print(f"myocal: warning: {message}", file=sys.stderr)
        else:
            previous_show(message, category, filename, lineno, file, line)

    warnings.showwarning = show
    try:
        code = args.func(args)
    except BrokenPipeError:  # the reader of stdout went away (`| head`): the work is done, stop quietly
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1
    except InputError as exc:
        print(f"myocal: error: {exc}", file=sys.stderr)
        return 2
    except ConvergenceError as exc:
        print(f"myocal: NOT CONVERGED: {exc}", file=sys.stderr)
        return 3
    except BuildError as exc:
        print(f"myocal: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("myocal: interrupted; results of the unfinished step were not written", file=sys.stderr)
        return 130
    finally:
        from .fileio import release_output_locks

        release_output_locks()
        warnings.showwarning = previous_show
        set_default_workers(previous_workers)
        terminal.configure(quiet=False)
    return code


def run() -> None:
    """The ``myocal`` command: :func:`main`, then exit without tearing the interpreter down.

    Everything is written and closed when main returns; what is left is freeing CasADi's expression
    graphs node by node (seconds after a large fit), which no one waits for.  Under a profiler or a tracer (coverage), which write their results at exit, it exits
    normally.  Library callers use :func:`main`, which returns.  The
    command keeps freed memory in its heap (:func:`myocal.runtime.memory.keep_freed_memory`: no page
    faults for MUMPS's work arrays, which it allocates afresh for every factorisation)."""
    from .runtime import memory

    problem = memory.switch_problem()
    if problem is not None:
        print(f"myocal: warning: {problem}", file=sys.stderr)
    memory.keep_freed_memory()
    code = main()
    if sys.getprofile() is not None or sys.gettrace() is not None:
        sys.exit(code)
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (AttributeError, ValueError, OSError):
            pass
    os._exit(code)


if __name__ == "__main__":
    run()
