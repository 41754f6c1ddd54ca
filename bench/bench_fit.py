"""Speed of the identification, the fit command, its report, the loop, and growth with subjects.

Every target of issues 12 and 30 is measured here, in this run, against a baseline measured in the
same run where there is one:

- the identification itself (resolve + NLP build + the problem's 8 starts + the post-solve
  checks) on the shipped subjects and on a generated 4-subject set, against the scipy
  baseline of ``baseline_scipy.py`` (least_squares + vectorised root finding + 2-point
  finite differences, one start from the declared start);
- ``myocal fit`` end to end (a new process, report included), the default report figures,
  ``myocal loop`` on the shipped subjects (three runs, alternating with the same command with freed
  memory returned to the system, ``MYOCAL_KEEP_HEAP=0``: the baseline of ``myocal.runtime.memory``);
- time per subject from 4 to 1 000 generated subjects (shared widths and slacks, one
  strength per subject, 90 points each): NLP build and one solve from the declared start.

``--quick`` skips the baselines and stops the growth curve at 64 subjects;
``--max-subjects N`` caps the growth curve.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))

import baseline_scipy  # noqa: E402
from targets import report  # noqa: E402

from myocal.body.leg import TASKS, ModelOptions  # noqa: E402
from myocal.body.parameter_sets import parameter_set  # noqa: E402
from myocal.isometric.nlp import _solver, compiled  # noqa: E402
from myocal.isometric.operating_range import OperatingRange  # noqa: E402
from myocal.isometric.resolution import resolve  # noqa: E402
from myocal.isometric.solve import _ipopt_options, solve  # noqa: E402
from myocal.isometric.problem import load_problem  # noqa: E402
from myocal.isometric.synth import posture_grid, random_subjects, write_with_effects  # noqa: E402

PROBLEM = ROOT / "problems" / "width_slack.toml"
MYOCAL = str(Path(sys.executable).with_name("myocal"))
TARGETS = []  #: (issue, what, target text, measured text, met)


def target(what: str, goal: str, measured: str, met: bool, issue: str = "30") -> None:
    TARGETS.append((issue, what, goal, measured, met))


def median_time(action, repeats: int = 3) -> tuple[float, object]:
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = action()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def synthetic(folder: Path, n: int, seed: int = 0, points: int = 5) -> Path:
    """``n`` generated subjects of the published model (PEE off), in the subject format: strength scale
    uniform 0.6-1.1 (``random_subjects``), every other parameter the published one."""
    _, leg = parameter_set("published")
    rng = np.random.default_rng(seed)
    subjects = random_subjects(n, rng, noise_sd_Nm=2.0)
    postures = {t: posture_grid(t, points) for t in TASKS}
    write_with_effects(folder, leg, subjects, ModelOptions(parallel_elastic=False), postures, {}, rng, "bench")
    return folder


def generated_problem():
    """The shipped problem for generated data: its extrapolating fit (``[constraints] none``).  synth's posture
    grid moves the rectus femoris and the hamstrings over more muscle-tendon length than their fibres can
    cover inside 0.5..1.8 Lceopt, so the physiological range cannot be reached there (``myocal fit`` says so
    and stops); the scipy baseline has no range either."""
    return replace(load_problem(PROBLEM), constraints=OperatingRange(None, None, None))


def identification(subjects=None, quick: bool = False, label: str = "") -> None:
    """myocal's identification (fresh each time: the build is included) against the scipy baseline."""
    spec = generated_problem() if subjects else load_problem(PROBLEM)
    paths = [subjects] if subjects else None
    t_myocal, result = median_time(lambda: solve(resolve(spec, paths), verbose=False))
    one = solve(resolve(replace(spec, starts=1), paths), verbose=False)
    points = sum(len(s.data) for s in result.ident.subjects)
    print(f"\n{label}: {len(result.ident.free)} parameters, {points} points, {result.assembly.n_lce} equilibria")
    print(f"  myocal, {spec.starts} starts, build and checks included : {t_myocal:8.2f} s, cost {result.cost:.10g} "
          f"({result.status}, {result.iterations} iterations, {result.n_starts_at_best} starts at the best cost)")
    print(f"  myocal, declared start only                   : {one.wall_time_s:8.2f} s, cost {one.cost:.10g}")
    if quick:
        return
    print("  baseline (least_squares + find_root + 2-point FD), declared start: running...", flush=True)
    t_base, cost, nfev, status = baseline_scipy.fit(compiled(one.ident), one.ident.spec.options.parallel_elastic)
    print(f"  baseline                                      : {t_base:8.2f} s, cost {cost:.10g} "
          f"(least_squares status {status}, {nfev} residual evaluations without the Jacobian's)")
    ratio = t_base / t_myocal
    print(f"  ratio baseline (1 start) / myocal ({spec.starts} starts): {ratio:.1f}x; cost myocal / baseline "
          f"{result.cost / cost:.4f}; one start each: {t_base / one.wall_time_s:.1f}x")
    target(f"identification, {label}", ">= 20x the scipy baseline", f"{ratio:.1f}x ({t_myocal:.2f} s vs {t_base:.1f} s)",
           ratio >= 20)


def fit_command(out: Path) -> None:
    args = [MYOCAL, "fit", str(PROBLEM), "--quiet", "--out", str(out / "fit")]
    subprocess.run(args, check=True, capture_output=True)  # warm the file cache
    t, _ = median_time(lambda: subprocess.run(args, check=True, capture_output=True), 5)
    print(f"\n`myocal fit problems/width_slack.toml --quiet` end to end (new process, report): {t:.2f} s (median of 5)")
    target("myocal fit end to end", "<= 1.5 s wall", f"{t:.2f} s", t <= 1.5)

    from myocal.reports import fit as fit_report

    result = solve(resolve(load_problem(PROBLEM)), verbose=False)
    doc = fit_report.fit_dict(result)
    fit_report._figures(out, result, doc)  # import and font cache
    t_default, default = median_time(lambda: fit_report._figures(out, result, doc))
    t_all, names = median_time(lambda: fit_report._figures(out, result, doc, everything=True), 1)
    print(f"report figures (each in a worker process): default {t_default:.2f} s ({len(default)} figures), "
          f"--figures all {t_all:.2f} s ({len(names)} figures)")
    target("default fit report figures", "<= 0.5 s", f"{t_default:.2f} s", t_default <= 0.5, issue="12")


def _without_times(value):
    """A result file's content without its timings (which differ from run to run) and its command line
    (which names the output folder)."""
    if isinstance(value, dict):
        return {k: _without_times(v) for k, v in value.items() if "time" not in k and k != "command"}
    if isinstance(value, list):
        return [_without_times(v) for v in value]
    return value


def loop_command(out: Path, runs: int = 3) -> None:
    """``myocal loop`` on the shipped subjects, ``runs`` times, alternating with the same command with
    freed memory returned to the system (``MYOCAL_KEEP_HEAP=0``, the baseline of
    :mod:`myocal.runtime.memory`): medians, and whether loop.json is the same."""
    times = {"kept": [], "returned": []}
    documents = {}
    for _ in range(runs):
        for label, keep in (("kept", "1"), ("returned", "0")):
            folder = out / f"loop_{label}"
            t0 = time.perf_counter()
            run = subprocess.run([MYOCAL, "loop", str(PROBLEM), "--out", str(folder)], check=True,
                                 capture_output=True, text=True, env={**os.environ, "MYOCAL_KEEP_HEAP": keep})
            times[label].append(time.perf_counter() - t0)
            documents[label] = _without_times(json.loads((folder / "loop.json").read_text()))
    t, before = statistics.median(times["kept"]), statistics.median(times["returned"])
    print(f"\n`myocal loop problems/width_slack.toml` on the shipped subjects: {t:.1f} s (median of {runs}; "
          f"{', '.join(f'{v:.1f}' for v in times['kept'])} s)")
    print("  " + run.stdout.strip().splitlines()[-1])
    print(f"  with freed memory returned to the system (MYOCAL_KEEP_HEAP=0): {before:.1f} s (median; "
          f"{', '.join(f'{v:.1f}' for v in times['returned'])} s): {before / t:.2f}x; loop.json "
          f"{'identical' if documents['kept'] == documents['returned'] else 'DIFFERENT'} apart from timings")
    target("myocal loop, shipped subjects", "<= 10 s wall", f"{t:.1f} s", t <= 10.0)


def growth(tmp: Path, sizes) -> None:
    """Time per subject: NLP build (assemble + Ipopt solver) and one solve from the declared start.

    Ipopt's adaptive barrier update is used here (``mu_strategy = adaptive``): with the default
    monotone update the declared start of 64 generated subjects already drifts into an
    ill-conditioned region (MUMPS reallocating, hundreds of iterations).
    """
    spec = replace(generated_problem(), starts=1, ipopt={"tol": 1e-10, "max_iter": 300, "mu_strategy": "adaptive"})
    from myocal.isometric import mapped

    print("\ngrowth with subjects (generated, 90 points each; build = assemble + Ipopt solver; one start; NLP: "
          f"one graph of every pair below {mapped.MAPPED_MIN_SUBJECTS} subjects, a template mapped over them from there):")
    print("  subjects  NLP       equilibria   build s  solve s  iterations  status              s/subject  vs 4")
    base = None
    rows = []

    def one(n, folder):
        t0 = time.perf_counter()
        ident = resolve(spec, [folder])
        asm = compiled(ident)
        _solver(ident, asm, _ipopt_options(ident, None, False, False))
        t_build = time.perf_counter() - t0
        r = solve(ident, verbose=False, workers=1)
        kind = "mapped" if mapped.applies(ident) else "expanded"
        return kind, asm.n_lce, t_build, r, (t_build + r.wall_time_s) / n

    for n in sizes:
        folder = synthetic(tmp / f"n{n}", n)
        kind, equilibria, t_build, r, per = one(n, folder)
        base = base or per
        rows.append((n, per / base))
        print(f"  {n:8d}  {kind:8s}  {equilibria:10d}  {t_build:8.2f}  {r.wall_time_s:7.2f}  {r.iterations:10d}  "
              f"{r.status:18s}  {per:9.4f}  {per / base:4.1f}x", flush=True)
    # the smallest set built mapped too (below MAPPED_MIN_SUBJECTS it is not, by default): the mapped build's
    # own curve, whose fixed cost (one template) weighs most at the fewest subjects
    smallest, minimum = sizes[0], mapped.MAPPED_MIN_SUBJECTS
    mapped.MAPPED_MIN_SUBJECTS = 1
    try:
        kind, equilibria, t_build, r, per = one(smallest, tmp / f"n{smallest}")
    finally:
        mapped.MAPPED_MIN_SUBJECTS = minimum
    print(f"  {smallest:8d}  {kind:8s}  {equilibria:10d}  {t_build:8.2f}  {r.wall_time_s:7.2f}  {r.iterations:10d}  "
          f"{r.status:18s}  {per:9.4f}  {per / base:4.1f}x  (built mapped)", flush=True)
    worst = max(ratio for _, ratio in rows)
    target("time per subject, 4 -> %d subjects" % sizes[-1], "constant (ratio ~1)", f"up to {worst:.1f}x the 4-subject "
           "time per subject", worst <= 1.25)


def starts_at(folder: Path, n: int) -> None:
    """The problem's starts (declared, seeded random) on ``n`` generated subjects, each timed alone in this
    process: issue 30 asks that no start take over 10x the declared start's time.  The extrapolating
    formulation (:func:`generated_problem`) has no range-continuation start: that one is timed on the
    shipped subjects by ``identification``."""
    from myocal.isometric.solve import (_pace, nlp_parameters, random_start, random_start_limit, random_start_wall_time,
                                        solved_from, start_points)

    spec = generated_problem()
    ident = resolve(spec, [folder])
    asm = compiled(ident)
    options = _ipopt_options(ident, None, False, False)
    p = np.concatenate([nlp_parameters(ident.free, np.ones(asm.measured.size)), asm.data])
    points = list(start_points(ident, asm))
    limit = random_start_limit(options)
    # the random starts' limits as the fit sets them (solve._run_starts): the declared start's pace
    wall = random_start_wall_time(_pace(ident, asm, options, next(x for x in points if x is not None), p), limit,
                                  options.get("max_wall_time"))
    declared = _solver(ident, asm, options)
    limits = {"max_iter": limit, "max_wall_time": wall}
    drawn = _solver(ident, asm, {**options, **limits})
    print(f"\n{spec.starts} starts of problems/width_slack.toml (extrapolating) on {n} generated subjects, each alone "
          f"(random starts: at most {limit} iterations and {wall:g} s):")
    rows = []
    for k, x0 in enumerate(points):
        if x0 is None:
            print(f"  start {k}: no equilibrium at its start point")
            continue
        t0 = time.perf_counter()
        # as the fit runs them: a random start is killed at HARD_LIMIT_FACTOR x its wall time
        status, _, iterations, _ = solved_from(asm, declared, x0, p) if k == 0 else random_start(asm, drawn, x0, p, limits)
        rows.append((k, time.perf_counter() - t0))
        print(f"  start {k}: {rows[-1][1]:7.2f} s  {'-' if iterations is None else iterations:>5} iterations  {status}", flush=True)
    base = next((t for k, t in rows if k == 0), None)
    if base is None:
        target(f"{spec.starts} starts at {n} subjects", "no start > 10x the declared one",
               "the declared start has no equilibrium", False)
        return
    worst = max(t for _, t in rows) / base
    target(f"{spec.starts} starts at {n} subjects", "no start > 10x the declared one",
           f"up to {worst:.1f}x ({base:.2f} s declared)", worst <= 10)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="no baselines; growth curve up to 64 subjects")
    parser.add_argument("--max-subjects", type=int, default=1000)
    args = parser.parse_args(argv)
    sizes = [n for n in (4, 16, 64, 256, 1000) if n <= (64 if args.quick else args.max_subjects)]
    solve(resolve(replace(load_problem(PROBLEM), starts=1)), verbose=False)  # imports, Ipopt plugin
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        identification(quick=args.quick, label="shipped subjects (problems/width_slack.toml)")
        # issue 30: generated data of 700+ points (the size of a 4-subject study measured on a finer grid)
        identification(synthetic(tmp / "generated4", 4, seed=4, points=10), quick=args.quick,
                       label="generated 4-subject set, 720 points (published model, 2 N m noise)")
        fit_command(tmp)
        loop_command(tmp)
        growth(tmp, sizes)
        if 64 in sizes:
            starts_at(tmp / "n64", 64)
    print("\ntargets (issues 12 and 30):")
    for issue, what, goal, measured, met in TARGETS:
        report(issue, what, goal, measured, met)


if __name__ == "__main__":
    main()
