"""The width / SEE-slack identification: myocal's NLP against the baseline a user would write.

Baseline: scipy.optimize.least_squares over the same free parameters and the same weighted
residuals, every equilibrium found by a nested scalar root finder (brentq) and the Jacobian
by finite differences.  Both run here, in the same process, on the shipped problem; the bench
prints wall times, final costs and the ratio.  Then it shows how myocal's wall time grows
with the number of subjects (generated replicas) and with points per task.
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.optimize import brentq, least_squares

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))

from numpy_hill import isometric_residual  # noqa: E402

from myocal.body.leg import TASKS, ModelOptions, load_leg  # noqa: E402
from myocal.isometric.identification import assemble, resolve, solve  # noqa: E402
from myocal.muscle.hill import HILL_PARAMETERS  # noqa: E402
from myocal.isometric.problem import load_problem  # noqa: E402
from myocal.isometric.synth import SyntheticSubject, posture_grid, write_synthetic_subject  # noqa: E402

IDX = {n: HILL_PARAMETERS.index(n) for n in HILL_PARAMETERS}


def baseline(asm, max_nfev=None):
    """least_squares with nested brentq equilibria and a 2-point finite-difference Jacobian."""
    pair_a, pair_lm = asm.pair_a, asm.pair_lm

    def equilibria(z):
        P = np.asarray(asm.parameter_fn(z))
        lce = np.empty(pair_a.size)
        for k in range(pair_a.size):
            p = P[:, k]
            args = (pair_a[k], pair_lm[k], p[IDX["max_isometric_force"]], p[IDX["optimal_fiber_length"]],
                    p[IDX["fiber_width"]], p[IDX["tendon_slack_length"]], p[IDX["pee_slack_length"]],
                    p[IDX["pee_stiffness"]], p[IDX["tendon_strain_at_max_force"]])
            lce[k] = brentq(lambda L: isometric_residual(L, *args)[0], -10.0, 10.0, xtol=1e-12)
        return lce

    def residuals(z):
        return np.asarray(asm.error_fn(np.concatenate([z, equilibria(z)]))).ravel()

    z0 = asm.x0[:asm.n_free]
    t0 = time.perf_counter()
    sol = least_squares(residuals, z0, bounds=(asm.lbx[:asm.n_free], asm.ubx[:asm.n_free]), jac="2-point",
                        method="trf", xtol=1e-10, ftol=1e-10, gtol=1e-10, max_nfev=max_nfev)
    return time.perf_counter() - t0, float(sol.cost), sol.nfev, sol.status


def growth(tmp: Path):
    leg = load_leg()
    options = ModelOptions(parallel_elastic=False)
    print("\nmyocal wall time vs number of subjects (generated replicas, 5 points per sweep):")
    base = None
    for n in (1, 2, 4, 8, 16):
        folder = tmp / f"n{n}"
        rng = np.random.default_rng(n)
        postures = {t: posture_grid(t, 5) for t in TASKS}
        for k in range(n):
            write_synthetic_subject(folder, leg, SyntheticSubject(f"s{k}", 1.6 + 0.02 * k, 70.0,
                                                                  0.7 + 0.04 * k, 2.0), options, postures, rng)
        spec = load_problem(ROOT / "problems" / "width_slack.toml")
        r = solve(resolve(spec, [folder]), verbose=False)
        base = base or r.wall_time_s
        pts = sum(len(s.data) for s in r.ident.subjects)
        print(f"  {n:2d} subjects, {pts:5d} points: {r.wall_time_s:6.2f} s  ({r.wall_time_s / base:5.1f}x), "
              f"{r.iterations} iterations, {r.status}")
    print("\nmyocal wall time vs points per sweep (4 subjects):")
    base = None
    for points in (3, 7, 15, 31):
        folder = tmp / f"p{points}"
        rng = np.random.default_rng(points)
        postures = {t: posture_grid(t, points) for t in TASKS}
        for k in range(4):
            write_synthetic_subject(folder, leg, SyntheticSubject(f"s{k}", 1.6 + 0.05 * k, 70.0, 0.8, 2.0),
                                    options, postures, rng)
        r = solve(resolve(load_problem(ROOT / "problems" / "width_slack.toml"), [folder]), verbose=False)
        base = base or r.wall_time_s
        pts = sum(len(s.data) for s in r.ident.subjects)
        print(f"  {points:2d} per sweep, {pts:5d} points: {r.wall_time_s:6.2f} s  ({r.wall_time_s / base:5.1f}x), "
              f"{r.iterations} iterations")


def main():
    from dataclasses import replace

    spec = load_problem(ROOT / "problems" / "width_slack.toml")
    ident = resolve(spec)
    single = replace(ident, spec=replace(spec, starts=1))
    solve(single, verbose=False)  # warm-up: imports, Ipopt plugin load
    one = solve(single, verbose=False)
    multi = solve(ident, verbose=False)
    asm = assemble(ident)
    print(f"width/SEE-slack fit, shipped problem: {len(ident.free)} parameters, "
          f"{sum(len(s.data) for s in ident.subjects)} points, {asm.n_lce} equilibria")
    print(f"  myocal, declared start only          : {one.wall_time_s:8.2f} s, cost {one.cost:.8g}, "
          f"{one.status}, {one.iterations} iterations")
    print(f"  myocal, {spec.starts} starts (as the problem says) : {multi.wall_time_s:8.2f} s, cost {multi.cost:.8g}, "
          f"{multi.n_starts_at_best} of {spec.starts} starts at the best cost")
    print("  baseline (least_squares + brentq + FD) from the declared start: running (several minutes)...", flush=True)
    t_base, cost_base, nfev, status = baseline(asm)
    print(f"  baseline                             : {t_base:8.2f} s, cost {cost_base:.8g}, "
          f"least_squares status {status}, {nfev} residual evaluations")
    print(f"  ratio baseline / myocal single start : {t_base / one.wall_time_s:.0f}x "
          f"(cost myocal/baseline {one.cost / cost_base:.4f})")
    print(f"  ratio baseline / myocal multistart   : {t_base / multi.wall_time_s:.0f}x "
          f"(cost myocal/baseline {multi.cost / cost_base:.4f})")
    with tempfile.TemporaryDirectory() as tmp:
        growth(Path(tmp))


if __name__ == "__main__":
    main()
