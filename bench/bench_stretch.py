"""Speed of the stretch calibrations (Hill, Hill + titin, DM) on the five 3 mm/s trials.

For each model: building the NLP (states on the backward-Euler grid, the derivatives assembled
per element by :mod:`myocal.numerics.structured`), Ipopt's iterations and their cost, the
whole calibration, and the simulator check (the calibrated model simulated at the standard
step reproduces the fitted forces).  Baseline, measured in the same run: CasADi forming the
same NLP's derivatives itself (``nlpsol`` with ``expand``: its star colouring of the Hessian
of the Lagrangian), which is what the calibration did before.  Targets of issue 12: Hill <= 20
s, Hill + titin <= 40 s, DM <= 60 s.  About ten minutes on this machine.  ``--max-iter N`` caps
Ipopt (a quick look at the split; the targets are then not judged); ``--no-baseline`` skips
CasADi's build.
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
    from myocal.numerics import structured
    from myocal.stretch import calibration
    from myocal.stretch.trials import load_trial

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--max-iter", type=int, default=1000)
    parser.add_argument("--no-baseline", action="store_true")
    args = parser.parse_args(argv)
    trials = [load_trial(p) for p in TRIALS]
    built = []
    original_init = structured.StructuredNLP.__init__

    def timed_init(self, *a, **k):  # the build: every derivative function is formed here
        t0 = time.perf_counter()
        original_init(self, *a, **k)
        built.append((time.perf_counter() - t0, self))

    structured.StructuredNLP.__init__ = timed_init
    rows = []
    try:
        for kind, effect, goal in MODELS:
            label = kind + (f" + {effect}" if effect else "")
            print(f"{label}: calibrating...", flush=True)
            t0 = time.perf_counter()
            model, info = calibration.fit(kind, trials, effect=effect, max_iter=args.max_iter)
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
            del nlp
            built.clear()
    finally:
        structured.StructuredNLP.__init__ = original_init
    print(f"\nstretch calibrations, 5 trials at 3 mm/s ({sum(t.time_s.size for t in trials)} samples):")
    print("  model          variables  build s  CasADi build s  ratio  iterations  s/iteration  total s  status"
          "                      sim - fit (N)")
    for label, goal, total, build, baseline, info in rows:
        check = info.get("simulation_minus_fit_max_N")
        per = (total - build) / max(info["iterations"], 1)
        base = "-" if baseline is None else f"{baseline:14.1f}"
        ratio = "-" if baseline is None else f"{baseline / build:5.0f}x"
        print(f"  {label:13s}  {info['n_variables']:9d}  {build:7.2f}  {base:>14s}  {ratio:>5s}  "
              f"{info['iterations']:10d}  {per:11.3f}  {total:7.1f}  {info['status']:26s}  "
              f"{'-' if check is None else format(check, '.1e')}")
    if args.max_iter == 1000:
        print("\ntargets (issue 12):")
        for label, goal, total, _, _, info in rows:
            print(f"  {'met    ' if total <= goal else 'NOT met'}  stretch calibration, {label:12s} <= {goal:4.0f} s   "
                  f"measured {total:.0f} s ({info['iterations']} Ipopt iterations)")


if __name__ == "__main__":
    sys.exit(main())
