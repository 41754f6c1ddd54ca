"""Coverage of the 95 % intervals on generated data with a known truth and a declared noise.

50 replicates (``--replicates``): two generated subjects of the published model (PEE off,
random height and strength, 7 postures per task, Gaussian noise of 2 N m), fitted from the
theoretical start (widths 0.54) with the noise declared (``noise_sd_Nm = 2``), 4 starts;
widths and SEE slack lengths shared, a strength scale per subject (18 parameters).  For
each interval method (profile likelihood, Wald from the Gauss-Newton SE) the share of the
intervals that contain the true value, overall and per parameter kind.  Target (issue 13):
profile intervals cover the truth in >= 90 % (nominal 95 %).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from myocal.body.leg import TASKS, ModelOptions
from myocal.body.parameter_sets import parameter_set
from myocal.isometric.identification import profile_likelihood, resolve, solve
from myocal.isometric.problem import load_problem
from myocal.isometric.synth import posture_grid, random_subjects, write_with_effects
from targets import report

PROBLEM = """[problem]
name = "coverage"
[model]
parameters = "theoretical"
force_length = "gaussian"
parallel_elastic = false
[subjects]
folders = ["{subjects}"]
[parameters.fiber_width]
muscles = "all"
lower = 0.2
upper = 3.0
[parameters.tendon_slack_length]
muscles = "all"
relative_lower = 0.7
relative_upper = 1.3
[parameters.strength_scale]
sharing = "per_subject"
lower = 0.1
upper = 5.0
[objective]
noise_sd_Nm = {noise}
[multistart]
starts = 4
seed = 0
[ipopt]
tol = 1e-10
max_iter = 500
# the truth is the published (gait2d) set, whose equilibria on synth's postures leave any physiological
# range: the coverage of the intervals is judged on the extrapolating fit that can recover it
[constraints]
active_fiber_length = "none"
passive_fiber_length = "none"
max_passive_force = "none"
"""


def replicate(root: Path, k: int, noise: float, leg) -> tuple[list, object]:
    rng = np.random.default_rng(1000 + k)
    subjects = random_subjects(2, rng, noise_sd_Nm=noise)
    folder = root / f"rep{k}"
    postures = {t: posture_grid(t, 7) for t in TASKS}
    write_with_effects(folder, leg, subjects, ModelOptions(parallel_elastic=False), postures, {}, rng, "coverage bench")
    problem = root / f"rep{k}.toml"
    problem.write_text(PROBLEM.format(subjects=folder, noise=noise))
    truth = {"strength_scale": {s.id: s.strength_scale for s in subjects}}
    result = solve(resolve(load_problem(problem)), verbose=False)
    return truth, result


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--replicates", type=int, default=50)
    parser.add_argument("--noise", type=float, default=2.0, help="noise SD, N m (declared and added)")
    args = parser.parse_args(argv)
    _, leg = parameter_set("published")
    counts = {}  # (method, kind) -> [covered, total]
    failed, t0 = 0, time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(args.replicates):
            truth, result = replicate(Path(tmp), k, args.noise, leg)
            if not result.success:
                failed += 1
                print(f"replicate {k}: {result.status} (left out)")
                continue
            wald = {e.parameter.label: e.interval() for e in result.estimates}
            profile_likelihood(result)
            for e in result.estimates:
                p = e.parameter
                true = (truth["strength_scale"][p.subject] if p.name == "strength_scale"
                        else getattr(leg.muscles[leg.index(p.muscle)].parameters, p.name))
                for method, iv in (("profile", e.interval()), ("wald", wald[p.label])):
                    lo = -np.inf if iv["ci95_lower"] is None else iv["ci95_lower"]
                    hi = np.inf if iv["ci95_upper"] is None else iv["ci95_upper"]
                    if iv["ci_method"] is None:  # no interval at all (no SE): counts as not covering
                        lo, hi = np.nan, np.nan
                    for kind in (p.name, "all"):
                        c = counts.setdefault((method, kind), [0, 0])
                        c[0] += bool(lo <= true <= hi)
                        c[1] += 1
            done = k + 1
            cov = counts[("profile", "all")]
            print(f"replicate {done}/{args.replicates}: profile coverage so far {cov[0]}/{cov[1]} "
                  f"({time.perf_counter() - t0:.0f} s)", flush=True)
    print(f"\n{args.replicates} replicates ({failed} not converged, left out), noise {args.noise} N m declared")
    print(f"{'method':8s} {'parameter':22s} {'covered':>8s} {'of':>5s} {'share':>6s}")
    for (method, kind), (c, n) in sorted(counts.items()):
        print(f"{method:8s} {kind:22s} {c:8d} {n:5d} {c / n:6.3f}")
    c, n = counts[("profile", "all")]
    met = c / n >= 0.90
    print("\ntarget (issue 13):")
    # measured and reported, not failed: make bench goes on to its other targets
    report("13", "profile intervals cover the truth", ">= 90 %", f"{c / n:.3f} of {n}", met)
    return 0


if __name__ == "__main__":
    sys.exit(main())
