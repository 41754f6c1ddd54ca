"""Isometric equilibrium throughput of the eight-muscle leg on a wide 10 000-posture grid.

Compares, in one run, myocal's batched safeguarded-Newton solver with a baseline of
scipy's brentq called point by point on the same CasADi residual.  Prints points/s,
failures and the ratio.  Run with ``make bench``.
"""

from __future__ import annotations

import time

import numpy as np
from scipy.optimize import brentq

from myocal.body.leg import Task, load_leg
from myocal.isometric.moments import equilibrium
from myocal.muscle import hill


def main(n_postures: int = 10_000, n_baseline: int = 300) -> None:
    leg = load_leg()
    rng = np.random.default_rng(1)
    # wide grid: hip -30..120, knee 0..140, ankle -50..40 deg
    q = np.radians(rng.uniform([-30, 0, -50], [120, 140, 40], (n_postures, 3)))
    a = leg.activations(Task.KNEE_FLEXION)

    equilibrium(leg, a, q[:10])  # warm-up (map construction)
    t0 = time.perf_counter()
    result = equilibrium(leg, a, q)
    batched = time.perf_counter() - t0
    n_points = result.fiber_length.size

    fn = hill.isometric_function()
    lm = leg.muscle_tendon_lengths(q[:n_baseline]).ravel()
    aa = np.tile(a, n_baseline)
    P = [m.parameters.to_vector() for m in leg.muscles] * n_baseline
    failures = 0
    t0 = time.perf_counter()
    for i in range(lm.size):
        g = lambda x: float(fn(x, aa[i], lm[i], P[i])[0])  # noqa: E731
        try:
            brentq(g, -20.0, 20.0, xtol=1e-14)
        except ValueError:
            failures += 1
    baseline = time.perf_counter() - t0

    rate = n_points / batched
    base_rate = lm.size / baseline
    print(f"isometric equilibrium, {n_postures} postures x 8 muscles = {n_points} points")
    print(f"  myocal batched Newton : {rate:12.0f} points/s  ({1e6 / rate:.2f} us/point), "
          f"failures {result.n_failed}, max |residual| {np.nanmax(np.abs(result.residual)):.1e} Fmax")
    print(f"  baseline scipy brentq : {base_rate:12.0f} points/s  ({1e6 / base_rate:.2f} us/point), "
          f"failures {failures} (on {lm.size} points)")
    print(f"  ratio batched / baseline: {rate / base_rate:.1f}x")


if __name__ == "__main__":
    main()
