"""Speed of the stretch calibrations (Hill, Hill + titin, DM) on the five 3 mm/s trials.

For each model: building the NLP (CasADi expands the mapped backward-Euler steps and forms
the exact Hessian of the Lagrangian), Ipopt's iterations, the whole calibration, and the
simulator check (the calibrated model simulated at the standard step reproduces the fitted
forces).  Targets of issue 12: Hill <= 20 s, Hill + titin <= 40 s, DM <= 60 s.  About a
quarter of an hour on this machine.  ``--max-iter N`` caps Ipopt (for a quick look at the
build/iteration split; the targets are then not judged).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import casadi as ca

ROOT = Path(__file__).resolve().parents[1]
TRIALS = [next((ROOT / "data" / "herzog_leonard2002").glob(f"trial{n}_*.csv")) for n in (43, 44, 45, 47, 50)]
MODELS = (("hill", None, 20.0), ("hill", "titin", 40.0), ("dm", None, 60.0))


def main(argv=None) -> None:
    from myocal.stretch import calibration
    from myocal.stretch.trials import load_trial

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--max-iter", type=int, default=1000)
    args = parser.parse_args(argv)
    trials = [load_trial(p) for p in TRIALS]
    builds = []
    original = ca.nlpsol

    def timed_nlpsol(*a, **k):  # the build: nlpsol forms every derivative function here
        t0 = time.perf_counter()
        solver = original(*a, **k)
        builds.append(time.perf_counter() - t0)
        return solver

    calibration.ca.nlpsol = timed_nlpsol
    rows = []
    try:
        for kind, effect, goal in MODELS:
            label = kind + (f" + {effect}" if effect else "")
            print(f"{label}: calibrating...", flush=True)
            t0 = time.perf_counter()
            model, info = calibration.fit(kind, trials, effect=effect, max_iter=args.max_iter)
            total = time.perf_counter() - t0
            rows.append((label, goal, total, builds[-1], info))
    finally:
        calibration.ca.nlpsol = original
    print(f"\nstretch calibrations, 5 trials at 3 mm/s ({sum(t.time_s.size for t in trials)} samples):")
    print("  model          variables  build s  iterations  Ipopt+checks s  total s  status                      "
          "sim - fit (N)")
    for label, goal, total, build, info in rows:
        check = info.get("simulation_minus_fit_max_N")
        print(f"  {label:13s}  {info['n_variables']:9d}  {build:7.1f}  {info['iterations']:10d}  "
              f"{total - build:14.1f}  {total:7.1f}  {info['status']:26s}  "
              f"{'-' if check is None else format(check, '.1e')}")
    if args.max_iter == 1000:
        print("\ntargets (issue 12):")
        for label, goal, total, _, _ in rows:
            print(f"  {'met    ' if total <= goal else 'NOT met'}  stretch calibration, {label:12s} <= {goal:4.0f} s   "
                  f"measured {total:.0f} s")


if __name__ == "__main__":
    sys.exit(main())
