"""Profile likelihood of a fitted identification: each parameter walked away from its optimum, the others
re-optimised (warm), until the cost rises by the chi-square 95 % threshold."""

from __future__ import annotations

import numpy as np

from ..runtime.parallel import parallel_map
from ..runtime.progress import progress
from .uncertainty import CHI2_95, Profile, profile_side
from .nlp import _solver, equilibrium_start
from .solve import FitResult, _ipopt_options, nlp_parameters


def profile_likelihood(result: FitResult, workers: int | None = None, max_steps: int = 14) -> list[Profile]:
    """The profile likelihood of every free parameter of ``result``; each estimate gets its ``profile``.

    Each parameter is fixed at a sequence of values walking away from the optimum on both
    sides (every other parameter and equilibrium re-optimised, warm-started from the
    previous value), until ``2 dC / s^2`` passes the 95 % chi-square quantile or a bound is
    reached (:func:`myocal.isometric.uncertainty.profile_side`).  The 2 x (free parameters)
    walks run in parallel worker processes.
    """
    ident, asm, info = result.ident, result.assembly, result.information
    if info is None or not np.isfinite(info.noise_variance):
        raise ValueError("profile_likelihood needs an analysed fit with a noise estimate")
    free, mask = ident.free, result.mask
    prior_variance = 1.0 if result.prior_stage is None else result.prior_stage["noise_sd_weighted"] ** 2
    p = np.concatenate([nlp_parameters(free, mask, prior_variance), asm.data])
    s2, best = info.noise_variance, result.cost
    threshold = CHI2_95
    if not ident.spec.noise_declared and info.dof > 0:
        from scipy import stats  # only here: its import costs the default fit 70 ms

        # s^2 estimated from the residual: the profile statistic follows F(1, dof), not chi-square(1)
        threshold = float(stats.f.ppf(0.95, 1, info.dof))
    # the interval ends need the cost to ~1e-4 of a chi-square unit, not the fit's tolerance (a
    # tolerance near machine precision ends warm solves with "search direction too small")
    tol = min(float(result.ipopt_options.get("tol", 1e-8)) * 1e4, 1e-8)
    solver = _solver(ident, asm, _ipopt_options(ident, {"tol": max(tol, 1e-10)}, False, warm=True))
    x_opt = result.x

    def walk(k):
        j, side = divmod(k, 2)
        bound = (asm.lbx if side == 0 else asm.ubx)[j]

        def solve_from(zj, x0):
            lbx, ubx, start = asm.lbx.copy(), asm.ubx.copy(), np.array(x0, float)
            lbx[j] = ubx[j] = start[j] = zj
            sol = solver(x0=start, lbx=lbx, ubx=ubx, lbg=asm.lbg, ubg=asm.ubg, p=p)
            ok = str(solver.stats().get("return_status")) in ("Solve_Succeeded", "Solved_To_Acceptable_Level")
            return ok, 2.0 * (float(sol["f"]) - best) / s2, np.asarray(sol["x"]).ravel()

        def solve_fixed(zj, x0):
            """The profile at ``zj``, warm from ``x0``; where the cost rises steeply (a warm start can fall
            into a worse basin, a false wall) also from the optimum and from the forward-solved equilibria
            of the optimum's other parameters, keeping the lowest cost."""
            ok, delta, x = solve_from(zj, x0)
            if ok and delta < threshold:
                return ok, delta, x
            z_alt = np.array(x_opt[:asm.n_free], float)
            z_alt[j] = zj
            alternatives = [x_opt, equilibrium_start(ident, asm, z_alt, projected=True)]
            for alt in alternatives:
                if alt is None:
                    continue
                ok_a, delta_a, x_a = solve_from(zj, alt)
                if ok_a and (not ok or delta_a < delta):
                    ok, delta, x = ok_a, delta_a, x_a
            if not ok or delta > 4 * threshold:
                # still a wall: the other parameters perturbed by 10 % (seeded), each from its equilibria
                rng = np.random.default_rng([j, int(abs(zj) * 1e6) % 2**31])
                for _ in range(3):
                    z_p = np.clip(z_alt * (1 + 0.1 * rng.standard_normal(z_alt.size)), asm.lbx[:asm.n_free],
                                  asm.ubx[:asm.n_free])
                    z_p[j] = zj
                    start = equilibrium_start(ident, asm, z_p, projected=True)
                    if start is None:
                        continue
                    ok_a, delta_a, x_a = solve_from(zj, start)
                    if ok_a and (not ok or delta_a < delta):
                        ok, delta, x = ok_a, delta_a, x_a
            return ok, delta, x

        se = result.estimates[j].standard_error
        z_opt = float(x_opt[j])
        step = se / free[j].scale if se else 0.05 * max(abs(z_opt), 1.0)
        step = float(np.clip(step, 1e-4 * max(abs(z_opt), 1.0), 0.5 * max(abs(z_opt), 1.0)))
        return profile_side(solve_fixed, z_opt, x_opt, float(bound), step, threshold, max_steps)

    with progress(2 * len(free), "profile walks", "walk") as bar:
        walks = parallel_map(walk, 2 * len(free), workers,
                             on_result=(lambda i, v: bar.update(1, parameter=free[i // 2].label)) if bar.shown
                             else None)
    profiles = []
    for j, f in enumerate(free):
        pr = Profile(f.label, threshold=threshold)
        points = {float(x_opt[j]): 0.0}
        for side, name in ((0, "lower"), (1, "upper")):
            walked, crossing, why, solves, failures, lowest = walks[2 * j + side]
            pr.solves += solves
            pr.failed_solves += failures
            points.update({float(z): float(d) for z, d in walked})
            if lowest < -0.01:
                pr.lower_cost_found = lowest if pr.lower_cost_found is None else min(pr.lower_cost_found, lowest)
            if why == "jump":
                pr.jumps.append(name)
            if crossing is None:
                pr.open_reasons[name] = why
            elif name == "lower":
                pr.ci95_lower = float(crossing * f.scale)
            else:
                pr.ci95_upper = float(crossing * f.scale)
        order = sorted(points)
        pr.values = [z * f.scale for z in order]
        pr.delta_chi2 = [points[z] for z in order]
        sides = list(pr.open_reasons)
        pr.open_at = None if not sides else sides[0] if len(sides) == 1 else "both"
        result.estimates[j].profile = pr
        if pr.lower_cost_found is not None and pr.ci95_lower is None and pr.ci95_upper is None \
                and result.estimates[j].reason is None:
            # no interval, and the walk met a lower cost: the fit is not at the optimum along this parameter
            result.estimates[j].reason = (f"its profile found a cost {-pr.lower_cost_found:.3g} chi-square units below "
                                          "the fit's: the multistart missed a better optimum along it (more [multistart] "
                                          "starts)")
        profiles.append(pr)
    return profiles
