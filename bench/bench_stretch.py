"""Speed of the stretch calibrations (Hill, Hill + titin, DM) on the five 3 mm/s trials.

For each model: building the NLP (states on the backward-Euler grid, the derivatives assembled per
element by :mod:`myocal.numerics.structured`), Ipopt's iterations and their cost, the whole
calibration, and the simulator check (the calibrated model simulated at the standard step
reproduces the fitted forces). A model with an element is timed twice: from its default start, and
from the optimum of the model without the element, as the study starts it
(:func:`myocal.stretch.study.run_study`). Baseline, measured in the same run: CasADi forming the
same NLP's derivatives itself (``nlpsol`` with ``expand``: its star colouring of the Hessian of the
Lagrangian), which is what the calibration did before, and the Hill calibration with its element
functions interpreted (``MYOCAL_COMPILE=0``), the baseline of compiling them, and Hill and DM as
they ran before the Hill family's watchdog option and the kept heap
(:mod:`myocal.runtime.memory`). Then the DM calibration as the study runs it: its seeded starts side by
side (:data:`myocal.stretch.study.STUDY_STARTS`), with the best cost and the spread of the converged ones.
Targets of issue 30: Hill <= 20 s, Hill + titin (from Hill's optimum) <= 40 s, DM with all its starts
<= 120 s, `make stretch` from nothing <= 4 min. About twenty minutes on this machine, baselines included.
``--max-iter N`` caps Ipopt (a quick look at the split; the targets are then not judged);
``--no-baseline`` skips CasADi's build, ``--no-study`` the study, ``--no-previous`` the
calibrations as before.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import casadi as ca
from targets import report

ROOT = Path(__file__).resolve().parents[1]
TRIALS = [next((ROOT / "data" / "herzog_leonard2002").glob(f"trial{n}_*.csv")) for n in (43, 44, 45, 47, 50)]
MODELS = (("hill", None, 20.0), ("hill", "titin", 40.0), ("dm", None, None))
#: targets of issue 30, s: DM with all its seeded starts, the study from nothing
DM_STARTS_TARGET_S, STUDY_TARGET_S = 120.0, 240.0


def _dm_starts(trials) -> dict:
    """The DM calibration as the study runs it: every seeded start, side by side on the cores."""
    from myocal.stretch.study import run_study

    print("dm: the study's seeded starts side by side...", flush=True)
    doc, _ = run_study(trials, [], models=(("dm", None),))
    return doc


def _study_from_nothing() -> float:
    """Wall time of `myocal stretch study` on the Makefile's trials, into a new folder with a new
    compile cache (what `make stretch` does once the venv exists)."""
    folder = ROOT / "data" / "herzog_leonard2002"
    calibration = [str(next(folder.glob(f"trial{n}_*.csv"))) for n in (43, 44, 45, 47, 50)]
    prediction = [str(next(folder.glob(f"trial{n}_*.csv"))) for n in (52, 53, 55, 57)]
    print("the study from nothing (myocal stretch study, 3 models, 9 trials)...", flush=True)
    with tempfile.TemporaryDirectory(prefix="myocal_bench_") as tmp:
        env = {**os.environ, "MYOCAL_CACHE": str(Path(tmp, "cache"))}
        t0 = time.perf_counter()
        subprocess.run([str(Path(sys.executable).parent / "myocal"), "stretch", "study", "--quiet",
                        "--out", str(Path(tmp, "study")), "--calibration", *calibration, "--prediction", *prediction],
                       check=True, env=env, stdout=subprocess.DEVNULL)
        return time.perf_counter() - t0


#: the calibrations as they ran before the Hill family's watchdog option and the kept heap, in a new
#: process whose allocator is left as glibc sets it (the setting cannot be undone in this one); each guarded
#: by this wall time, s (the 2026-12-24 run's process was still inside them after 17 min, and make bench hung)
AS_BEFORE_GUARD_S = 300.0
AS_BEFORE = """
import json, sys, time
AS_BEFORE_GUARD_S = %g
from myocal.numerics.ipopt import IPOPT_DEFAULTS
from myocal.stretch import calibration
from myocal.stretch.trials import load_trial
trials = [load_trial(p) for p in sys.argv[2:]]
IPOPT_DEFAULTS.pop("stretch:hill")
fitted = {}
for kind, element in (("hill", None), ("hill", "titin"), ("dm", None)):
    start = calibration.element_start(fitted["hill"], element) if element else None
    t0 = time.perf_counter()
    model, info = calibration.fit(kind, trials, element=element, start=start, max_iter=int(sys.argv[1]),
                                  max_wall_time_s=AS_BEFORE_GUARD_S)
    fitted.setdefault(kind, model)
    label = kind + (f" + {element}, from the {kind} optimum" if element else "")
    print(json.dumps([label, time.perf_counter() - t0, info["iterations"], info["cost"], info["status"]]), flush=True)
"""


def _as_before(max_iter: int) -> list:
    """(label, seconds, iterations, cost) of Hill, Hill + titin from its optimum and DM as they ran before."""
    print("hill, hill + titin, dm: calibrating as before (default watchdog, freed memory returned)...", flush=True)
    run = subprocess.run([sys.executable, "-c", AS_BEFORE % AS_BEFORE_GUARD_S, str(max_iter), *map(str, TRIALS)],
                         check=True,
                         capture_output=True, text=True, env={**os.environ, "MYOCAL_KEEP_HEAP": "0"})
    return [json.loads(line) for line in run.stdout.splitlines() if line.startswith("[")]


def main(argv=None) -> None:
    from myocal.numerics import structured
    from myocal.runtime import compiled, memory
    from myocal.stretch import calibration
    from myocal.stretch.trials import load_trial

    memory.keep_freed_memory()  # as the myocal command runs

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--max-iter", type=int, default=1000)
    parser.add_argument("--no-baseline", action="store_true")
    parser.add_argument("--no-study", action="store_true", help="skip the end-to-end study")
    parser.add_argument("--no-previous", action="store_true",
                        help="skip the calibrations as they ran before the Hill option and the kept heap")
    args = parser.parse_args(argv)
    trials = [load_trial(p) for p in TRIALS]
    built = []
    original_init = structured.StructuredNLP.__init__

    def timed_init(self, *a, **k):  # the build: every derivative function is formed here
        t0 = time.perf_counter()
        original_init(self, *a, **k)
        built.append((time.perf_counter() - t0, self))

    structured.StructuredNLP.__init__ = timed_init
    rows, fitted = [], {}
    try:
        for kind, element, goal in MODELS:
            label = kind + (f" + {element}" if element else "")
            print(f"{label}: calibrating...", flush=True)
            t0 = time.perf_counter()
            model, info = calibration.fit(kind, trials, element=element, max_iter=args.max_iter)
            total = time.perf_counter() - t0
            build, nlp = built[-1]
            baseline = None
            if not args.no_baseline:
                print(f"{label}: CasADi's own derivatives of the same NLP (baseline build)...", flush=True)
                t1 = time.perf_counter()
                ca.nlpsol("baseline", "ipopt", {"x": nlp.w, "f": nlp.f, "g": nlp.g},
                          {"expand": True, "print_time": False, "ipopt": {"print_level": 0}})
                baseline = time.perf_counter() - t1
            rows.append((label, goal, total, build, baseline, info))
            fitted[(kind, element)] = (model, info)
            del nlp
            built.clear()
            if element is not None and (kind, None) in fitted:
                # as the study starts it: from the optimum of the model without the element
                label += f", from the {kind} optimum"
                print(f"{label}: calibrating...", flush=True)
                t0 = time.perf_counter()
                _, info = calibration.fit(kind, trials, element=element, max_iter=args.max_iter,
                                          start=calibration.element_start(fitted[(kind, None)][0], element))
                total = time.perf_counter() - t0
                rows.append((label, goal, total, built[-1][0], None, info))
                built.clear()
        # baseline of the compiled elements (runtime.compiled): the Hill calibration interpreted by CasADi
        print("hill: calibrating with the element functions interpreted (MYOCAL_COMPILE=0)...", flush=True)
        previous = os.environ.get(compiled.SWITCH)
        os.environ[compiled.SWITCH] = "0"
        try:
            t0 = time.perf_counter()
            _, interpreted = calibration.fit("hill", trials, max_iter=args.max_iter)
            interpreted_s = time.perf_counter() - t0
        finally:
            if previous is None:
                os.environ.pop(compiled.SWITCH)
            else:
                os.environ[compiled.SWITCH] = previous
        built.clear()
    finally:
        structured.StructuredNLP.__init__ = original_init
    previous_rows = [] if args.no_previous else _as_before(args.max_iter)
    dm_study = _dm_starts(trials)
    study_s = None if args.no_study else _study_from_nothing()
    print(f"\nstretch calibrations, 5 trials at 3 mm/s ({sum(t.time_s.size for t in trials)} samples):")
    print("  model                                 variables  build s  CasADi build s  ratio  iterations  s/iteration  total s  status"
          "                      sim - fit (N)")
    for label, goal, total, build, baseline, info in rows:
        check = info.get("simulation_minus_fit_max_N")
        per = (total - build) / max(info["iterations"], 1)
        base = "-" if baseline is None else f"{baseline:14.1f}"
        ratio = "-" if baseline is None else f"{baseline / build:5.0f}x"
        print(f"  {label:36s}  {info['n_variables']:9d}  {build:7.2f}  {base:>14s}  {ratio:>5s}  "
              f"{info['iterations']:10d}  {per:11.3f}  {total:7.1f}  {info['status']:26s}  "
              f"{'-' if check is None else format(check, '.1e')}")
    hill = next(r for r in rows if r[0] == "hill")
    print(f"\n  hill, element functions interpreted: {interpreted_s:.1f} s ({interpreted['iterations']} iterations, "
          f"{(interpreted_s - hill[3]) / max(interpreted['iterations'], 1):.3f} s/iteration incl. build share); "
          f"compiled: {hill[2]:.1f} s, {interpreted_s / hill[2]:.2f}x faster, cost difference "
          f"{abs(interpreted['cost'] - hill[5]['cost']):.1e}")
    for label, seconds, iterations, cost, status in previous_rows:
        now = next(r for r in rows if r[0] == label)
        print(f"  {label} as before (Ipopt's default watchdog, freed memory returned to the system): {seconds:.1f} s, "
              f"{iterations} iterations, {status}; now {now[2]:.1f} s, {now[5]['iterations']} iterations: "
              f"{seconds / now[2]:.2f}x; cost difference {abs(cost - now[5]['cost']):.1e}")
    if study_s is not None:
        print(f"  `myocal stretch study` as `make stretch` runs it, from an empty output folder and compile cache: "
              f"{study_s:.1f} s")
    starts = dm_study["models"]["dm"]["starts"]
    print(f"\n  dm, {starts['n']} seeded starts side by side (at most {dm_study['limits']['max_iter_per_start']} "
          f"iterations and {dm_study['limits']['max_wall_time_s_per_start']:g} s each): {dm_study['wall_time_s']:.1f} s; "
          f"{starts['converged']} converged, {starts.get('at_best', 0)} at the best cost {starts.get('best_cost', float('nan')):.6g}")
    for r in starts["list"]:
        print(f"    start {r['seed']}: {r['status']:28s} {r['iterations']:4d} iterations  {r['wall_time_s']:6.1f} s  "
              f"cost {r['cost']:.6g}  calibration RMS {r.get('calibration_rms_N') or float('nan'):.3f} N")
    if "spread" in starts:
        print(f"    spread over the converged starts: cost {starts['spread']['cost']}, calibration RMS "
              f"{starts['spread'].get('calibration_rms_N')}")
    if args.max_iter == 1000:
        print("\ntargets (issue 30):")
        for label, goal, total, _, _, info in rows:
            if goal is not None and ("+" not in label or "from the" in label):  # titin as the study starts it
                report("30", f"stretch calibration, {label}", f"<= {goal:.0f} s",
                       f"{total:.0f} s ({info['iterations']} Ipopt iterations)", total <= goal)
        report("30", f"DM calibration, all {starts['n']} starts", f"<= {DM_STARTS_TARGET_S:.0f} s",
               f"{dm_study['wall_time_s']:.0f} s", dm_study["wall_time_s"] <= DM_STARTS_TARGET_S)
        if study_s is not None:
            report("30", "make stretch from nothing", f"<= {STUDY_TARGET_S:.0f} s",
                   f"{study_s:.0f} s (the study; the venv exists)", study_s <= STUDY_TARGET_S)


if __name__ == "__main__":
    sys.exit(main())
