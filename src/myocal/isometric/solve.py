"""Solving an identification: the multistart (declared, seeded random and range-continuation starts), the
repairs of the equilibrium branch, and the result with its uncertainty and warnings.

After the solve, the Gauss--Newton approximation ``cov = s^2 (J^T J)^-1`` of the
parameter covariance uses the total derivative of the residuals with respect to the
parameters, the equilibrium lengths eliminated by the implicit function theorem
(``dLce/dtheta = -(dg/dLce)^-1 dg/dtheta``).  Parameters at a bound are left out
of it and flagged: the data do not determine them.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import casadi as ca
import numpy as np

from ..body.leg import Leg, Task
from ..errors import ConvergenceError, InputError
from ..muscle import hill
from ..muscle.hill import HILL_PARAMETERS
from ..numerics.ipopt import ipopt_defaults
from ..runtime.parallel import HARD_LIMIT_FACTOR, KILLED, DeadlineExceeded, call_with_deadline, parallel_map
from ..runtime.progress import progress
from . import operating_range
from .operating_range import OperatingRange
from .problem import STRENGTH_SCALE, line_of
from .subjects import Subject
from .uncertainty import Information, Profile, information
from .assembly import Assembly
from .nlp import _solver, compiled, equilibrium_start
from .resolution import FreeParameter, Identification




@dataclass
class ParameterEstimate:
    parameter: FreeParameter
    value: float
    standard_error: float | None  #: None when at a bound or not identifiable (``reason`` says which)
    at_bound: str | None  #: "lower", "upper" or None
    reason: str | None = None  #: why there is no standard error
    profile: Profile | None = None  #: the profile likelihood, when computed (``profile_likelihood``)

    def interval(self) -> dict:
        """The 95 % interval: from the profile when computed, else Wald (value +- 1.96 SE)."""
        if self.profile is not None:
            pr = self.profile
            return {"ci95_lower": pr.ci95_lower, "ci95_upper": pr.ci95_upper, "ci_method": "profile_likelihood",
                    "open_at": pr.open_at}
        if self.standard_error is not None:
            half = 1.959963984540054 * self.standard_error
            return {"ci95_lower": self.value - half, "ci95_upper": self.value + half, "ci_method": "wald",
                    "open_at": None}
        return {"ci95_lower": None, "ci95_upper": None, "ci_method": None, "open_at": self.at_bound}


@dataclass
class FitResult:
    """Outcome of one identification: status, estimates, errors, provenance."""

    ident: Identification
    success: bool
    status: str
    iterations: int
    wall_time_s: float
    cost: float
    estimates: list[ParameterEstimate]
    correlation: np.ndarray  #: among the interior (not at bound) parameters, in ``correlation_labels`` order
    correlation_labels: list[str]
    predicted_Nm: np.ndarray  #: at every data point (subjects in order)
    start_predicted_Nm: np.ndarray
    measured_Nm: np.ndarray
    point_subject: np.ndarray
    equilibrium_mismatch_Nm: float  #: NLP moments vs forward-solved moments at the fitted parameters
    noise_sd_weighted: float  #: SD of the weighted errors behind the standard errors (1: the declared noise)
    identifiable: bool
    information: Information | None = field(default=None, repr=False)  #: covariance analysis (None: skipped)
    prior_stage: dict | None = None  #: priors with an estimated noise: the prior-free first stage
    ipopt_options: dict = field(default_factory=dict)
    starts: list = field(default_factory=list)  #: status, cost, iterations of every start
    random_start_limits: dict | None = None  #: Ipopt's max_iter and max_wall_time of the seeded random starts
    best_start: int = 0
    x: np.ndarray | None = field(default=None, repr=False)  #: the solution [z; lce]
    assembly: Assembly | None = field(default=None, repr=False)
    mask: np.ndarray | None = field(default=None, repr=False)  #: points fitted (1) or held out (0)

    @property
    def n_starts_at_best(self) -> int:
        """How many converged starts reached the best cost (to 1e-6 relative)."""
        # with priors and an estimated noise the starts are prior-free: compare with that stage's best
        best = self.prior_stage["cost"] if self.prior_stage else self.cost
        return sum(1 for s in self.starts if s["status"] == "Solve_Succeeded" and s["cost"] is not None
                   and s["cost"] <= best * (1 + 1e-6) + 1e-12)

    def value(self, name: str, muscle: str | None = None, subject: str | None = None) -> float:
        """Fitted value (the parameter set's value where the parameter is not free)."""
        for e in self.estimates:
            p = e.parameter
            if p.name == name and p.muscle == muscle and p.subject in (subject, None):
                return e.value
        if name == STRENGTH_SCALE:
            return 1.0
        leg = self.ident.leg
        return getattr(leg.muscles[leg.index(muscle)].parameters, name)

    def fitted_leg(self, subject: Subject | None = None) -> Leg:
        """The leg with fitted parameters (of ``subject``, for per-subject ones) at the reference height."""
        leg = self.ident.leg
        sid = subject.id if subject is not None else None
        strength = self.value(STRENGTH_SCALE, None, sid) if subject is not None else 1.0
        muscles = []
        for m in leg.muscles:
            values = {n: self.value(n, m.name, sid) for n in HILL_PARAMETERS}
            values["max_isometric_force"] *= strength
            muscles.append(replace(m, parameters=replace(m.parameters, **values)))
        return replace(leg, muscles=tuple(muscles))

    def rms_Nm(self, subject_index: int | None = None, task: Task | None = None, start: bool = False) -> float:
        pred = self.start_predicted_Nm if start else self.predicted_Nm
        mask = np.ones(pred.size, bool)
        if subject_index is not None:
            mask &= self.point_subject == subject_index
            if task is not None:
                tasks = self.ident.subjects[subject_index].data.tasks
                mask[mask] = np.array([t is task for t in tasks])
        if not mask.any():
            return float("nan")
        return float(np.sqrt(np.mean((pred[mask] - self.measured_Nm[mask]) ** 2)))


def total_jacobian(asm: Assembly, x: np.ndarray, free, dense: bool = True) -> tuple:
    """Weighted errors and their total derivative with respect to the physical parameters.

    The equilibrium lengths are eliminated by the implicit function theorem:
    ``dLce/dz = -(dg/dLce)^-1 dg/dz`` with ``dg/dLce`` diagonal (each equilibrium
    depends only on its own CE length).  Every product is sparse (a point's errors depend on the
    shared parameters and its own subject's, an equilibrium on its muscle's): the dense
    ``dLce/dz`` of a 1 000-subject fit would be 165 000 x 1 016 numbers.  ``dense=False`` returns
    the derivative as a sparse CasADi matrix, ``dense=True`` as an array (the same numbers).
    """
    # sparse products in CasADi (not scipy.sparse: its import alone is 70 ms of `myocal fit`)
    Je, Jg = (fn(x) for fn in asm.jacobian_fns)
    nz = asm.n_free
    diag = np.array(ca.diag(Jg[:, nz:])).ravel()
    dl_dz = _divided(-Jg[:, :nz], diag, 0)
    J = Je[:, :nz] + ca.mtimes(Je[:, nz:], dl_dz)
    J = _divided(J, np.array([f.scale for f in free]), 1)
    return (np.array(J) if dense else J), np.asarray(asm.error_fn(x)).ravel()


def _divided(M: ca.DM, d: np.ndarray, axis: int) -> ca.DM:
    """The sparse ``M`` with every nonzero divided by ``d`` of its row (``axis`` 0) or column (1)."""
    index = np.asarray(M.sparsity().get_triplet()[axis], dtype=np.int64)
    return ca.DM(M.sparsity(), np.asarray(M.nonzeros()) / d[index]) if index.size else M


def start_points(ident: Identification, asm: Assembly):
    """The declared start, then ``starts - 1`` seeded random starts inside the bounds.

    Random parameters are uniform between finite bounds (log-normal around the start
    where a bound is infinite), the SEE slack lengths then moved to the nearest that can keep their
    muscles in the operating range (:func:`_nearest_feasible`); each start's equilibrium lengths come
    from the forward solver, moved into the range.  ``None`` marks a start without an
    equilibrium (skipped).
    """
    yield asm.x0 if asm.start_converged else None
    rng = np.random.default_rng(ident.spec.seed)
    intervals = slack_intervals(ident, asm)
    # a bounded fit's last start is the range continuation (:func:`_continuation`)
    continued = ident.spec.constraints.bounded and ident.spec.starts >= 2 and asm.start_converged
    for _ in range(ident.spec.starts - 1 - int(continued)):
        values = []
        for f in ident.free:
            if np.isfinite(f.lower) and np.isfinite(f.upper):
                values.append(rng.uniform(f.lower, f.upper))
            else:
                values.append(np.clip(f.start * np.exp(0.3 * rng.standard_normal()), f.lower, f.upper))
        z = np.array(values) / np.array([f.scale for f in ident.free])
        yield equilibrium_start(ident, asm, _nearest_feasible(ident, z, intervals), projected=True)
    if continued:
        yield CONTINUATION


def _nearest_feasible(ident: Identification, z: np.ndarray, intervals: dict) -> np.ndarray:
    """A random start with each free SEE slack length moved to the nearest one that can keep its muscle in
    the operating range (:func:`slack_intervals`; inside its bounds): a start whose equilibria the range
    does not cut off, so that Ipopt begins near the feasible set instead of restoring it."""
    z = np.array(z, float)
    for n in intervals.values():
        j = n["index"]
        if j is None:
            continue
        f = ident.free[j]
        lo, hi = max(n["low"], n["allowed"][0]), min(n["high"], n["allowed"][1])
        if lo <= hi:
            z[j] = float(np.clip(z[j] * f.scale / f.start, lo, hi)) * f.start / f.scale
    return z


#: Data points up to which Ipopt sees the objective as written.  The cost is a sum over the points and
#: grows with them while the equilibrium constraints do not, and Ipopt's tolerances and adaptive barrier
#: update are absolute: a shared fit of 1 000 generated subjects (90 000 points) ended in
#: Restoration_Failed after the barrier parameter had fallen to 1e-10 with the dual infeasibility
#: still at 1e2.  Beyond this many points the objective is scaled by ``OBJECTIVE_REFERENCE_POINTS /
#: points`` (Ipopt's ``obj_scaling_factor``; a problem's own [ipopt] setting wins), so that Ipopt
#: meets the problem of a fit of this size: the 1 000 subjects then converge in 17 iterations.  The
#: points counted are the declared ones (a cross-validation fold fits fewer with the same factor), and
#: Ipopt's ``tol`` then applies to the scaled problem: the unscaled cost is converged to ``tol / factor``.
OBJECTIVE_REFERENCE_POINTS = 2000


def _ipopt_options(ident: Identification, ipopt_options, verbose: bool, warm: bool) -> dict:
    options = ipopt_defaults("isometric")
    points = sum(len(s.data) for s in ident.subjects)
    if points > OBJECTIVE_REFERENCE_POINTS:
        options["obj_scaling_factor"] = OBJECTIVE_REFERENCE_POINTS / points
    if not verbose:
        options["print_level"] = 0
    options.update(ident.spec.ipopt)
    if warm:
        # A warm start near an optimum: do not push it away from active bounds (Ipopt's
        # default bound_push 1e-2 can move it into another basin of this non-convex NLP).
        options.update({"bound_push": 1e-9, "bound_frac": 1e-9, "mu_init": 1e-5})
    options.update(ipopt_options or {})
    return options


def nlp_parameters(free, mask: np.ndarray, noise_variance: float = 1.0, priors: bool = True) -> np.ndarray:
    """The NLP's parameter vector ``[mask; prior_weight; prior_mean_z]``.

    A prior ``N(mean, sd^2)`` on ``theta = scale z`` enters the cost (``0.5 sum e^2``, ``e``
    the weighted errors, of noise variance ``s^2``) as ``0.5 s^2 ((theta - mean) / sd)^2``,
    i.e. weight ``s scale / sd`` on ``z - mean / scale``: the cost divided by ``s^2`` is the
    negative log posterior.  A log-normal prior (``ln theta ~ N(mean, sd^2)``) has weight
    ``s / sd`` on ``ln z - (mean - ln scale)``.
    """
    s = float(np.sqrt(noise_variance))
    weight = [(s / f.prior_sd if f.prior_log else s * f.scale / f.prior_sd) if priors and f.has_prior else 0.0
              for f in free]
    mean = [(f.prior_mean - np.log(f.scale) if f.prior_log else f.prior_mean / f.scale) if f.has_prior else 0.0
            for f in free]
    return np.concatenate([np.asarray(mask, float), weight, mean])


#: stages of the range continuation start (:func:`_continuation`)
CONTINUATION_STAGES = 7
#: marks the continuation start among the start points
CONTINUATION = "continuation"


def _continuation(ident: Identification, asm: Assembly, p, options: dict) -> tuple:
    """The range continuation start: the extrapolating fit (no operating range) from the declared start, then
    the bounded NLP solved in :data:`CONTINUATION_STAGES` stages whose fibre-length bounds close from the
    extrapolating optimum's lengths onto the declared range (``1 - (1 - k/S)^2`` of the way at stage ``k``:
    long steps first, short ones near the end), each stage warm from the last.  The fit's random starts
    land in one of the bounded NLP's many local optima (which pairs sit at a bound); this path follows the
    unbounded optimum into the range.  ``(status, cost, iterations, x)`` of the last stage."""
    free = replace(ident, spec=replace(ident.spec, constraints=OperatingRange(None, None, None), starts=1))
    asm_free = compiled(free)
    unbounded = _solver(free, asm_free, options)
    sol = unbounded(x0=asm_free.x0, lbx=asm_free.lbx, ubx=asm_free.ubx, lbg=asm_free.lbg, ubg=asm_free.ubg, p=p)
    iterations = int(unbounded.stats().get("iter_count", 0))
    x, n = np.asarray(sol["x"]).ravel(), asm.n_free
    lower, upper = asm.lbx[n:], asm.ubx[n:]
    start_lower = np.minimum(lower, np.where(np.isfinite(lower), x[n:].min() - 1e-3, -np.inf))
    start_upper = np.maximum(upper, np.where(np.isfinite(upper), x[n:].max() + 1e-3, np.inf))
    # each stage starts near its optimum: warm-start options (no push off the bounds the last stage reached)
    solver = _solver(ident, asm, {**options, "bound_push": 1e-9, "bound_frac": 1e-9, "mu_init": 1e-5})
    status, cost = "not run", float("nan")
    for k in range(1, CONTINUATION_STAGES + 1):
        f = 1 - (1 - k / CONTINUATION_STAGES) ** 2
        lbx, ubx = asm.lbx.copy(), asm.ubx.copy()
        with np.errstate(invalid="ignore"):  # inf - inf where a side is free
            lbx[n:] = np.where(np.isfinite(lower), start_lower + f * (lower - start_lower), -np.inf)
            ubx[n:] = np.where(np.isfinite(upper), start_upper + f * (upper - start_upper), np.inf)
        x[n:] = np.clip(x[n:], lbx[n:], ubx[n:])
        sol = solver(x0=x, lbx=lbx, ubx=ubx, lbg=asm.lbg, ubg=asm.ubg, p=p)
        stats = solver.stats()
        x, cost = np.asarray(sol["x"]).ravel(), float(sol["f"])
        status, iterations = str(stats.get("return_status", "unknown")), iterations + int(stats.get("iter_count", 0))
    return status, cost, iterations, x


#: Ipopt's status of a solution to its acceptable tolerances only (acceptable_tol, for acceptable_iter
#: iterations): a result, with that status
ACCEPTABLE = "Solved_To_Acceptable_Level"
#: the statuses of a converged start
CONVERGED = ("Solve_Succeeded", ACCEPTABLE)


def _polished(ident: Identification, asm: Assembly, x, p, warm_options: dict, entry: dict):
    """A start that reached only the acceptable level, re-solved warm to Ipopt's full tolerance; the
    re-solve is kept if it converges fully at a cost no higher."""
    solver = _solver(ident, asm, warm_options)
    sol = solver(x0=x, lbx=asm.lbx, ubx=asm.ubx, lbg=asm.lbg, ubg=asm.ubg, p=p)
    stats = solver.stats()
    status, cost = str(stats.get("return_status", "unknown")), float(sol["f"])
    iterations = entry["iterations"] + int(stats.get("iter_count", 0))
    if status == "Solve_Succeeded" and cost <= entry["cost"] + 1e-9 * max(abs(entry["cost"]), 1.0):
        return np.asarray(sol["x"]).ravel(), {**entry, "status": status, "cost": cost, "iterations": iterations,
                                              "polished": "re-solved warm from the acceptable level"}
    return x, {**entry, "iterations": iterations}


def start_order(points: list, feasible: list) -> list:
    """The order in which the workers take the starts ``feasible`` (indices into ``points``): the longest
    first -- the range continuation, then the declared start (the problem's ``max_iter``), then the seeded
    random ones -- so that the last start to finish is a short one.  On the shipped fit the continuation
    takes as long as four random starts; taken last, it ran alone on one core for most of its time.  Only
    the order of the work: each start's record is its own, in the order of the record."""
    return sorted(feasible, key=lambda k: (not isinstance(points[k], str), k != 0, k))


def _run_starts(ident: Identification, asm: Assembly, solver, points, p, verbose: bool, workers=None,
                meanwhile=None, timing=None, options: dict | None = None):
    """Solve from every start (in parallel processes unless ``verbose``: Ipopt's tables would
    interleave); the record of each, the best ``(converged, entry, x)``, the converged ones by cost, and the
    Ipopt limits of the seeded random starts (:data:`RANDOM_START_SLOW_FACTOR`; None without such starts).  A start point
    :data:`CONTINUATION` is the range continuation (:func:`_continuation`)."""
    points = list(points)
    feasible = [k for k, x0 in enumerate(points) if x0 is not None]
    limit = random_start_limit(options or {})
    random_limits = None
    if options and any(k > 0 and not isinstance(points[k], str) for k in feasible):
        random_limits = {"max_iter": limit}
        if points[0] is not None:  # paced by the declared start; without one, Ipopt's own limits only
            random_limits["max_wall_time"] = random_start_wall_time(_pace(ident, asm, options, points[0], p), limit,
                                                                    options.get("max_wall_time"))
    random = _solver(ident, asm, {**options, **random_limits}) if random_limits else solver
    order = feasible if verbose else start_order(points, feasible)  # serially (verbose) in the record's order

    def one(i):
        k = order[i]
        if verbose and ident.spec.starts > 1:
            print(f"--- start {k + 1} of {ident.spec.starts} ---", flush=True)
        if isinstance(points[k], str):
            return _continuation(ident, asm, p, options or {})
        if k == 0 or random is solver:
            return solved_from(asm, solver, points[k], p)
        return random_start(asm, random, points[k], p, random_limits, verbose)

    best_cost = []

    def tick(i, value):
        if value[0] in CONVERGED:
            best_cost.append(value[1])
        bar.update(1, best=f"{min(best_cost):.6g}" if best_cost else "-")

    with progress(len(feasible) if len(feasible) > 1 and not verbose else 0, "starts", "start") as bar:
        solved = dict(zip(order, parallel_map(one, len(order), 1 if verbose else workers, meanwhile, timing,
                                                 on_result=tick if bar.shown else None)))
    starts, best = [], None
    for k in range(len(points)):
        if k not in solved:
            starts.append({"start": k, "status": "no equilibrium at the start point", "cost": None, "iterations": 0})
            continue
        status, cost, iterations, x = solved[k]
        entry = {"start": k, "status": status, "cost": cost, "iterations": iterations}  # killed: no cost, no iterations
        if isinstance(points[k], str):
            entry["method"] = "range continuation from the extrapolating fit"
        elif k > 0 and options:
            entry["max_iter"] = limit  # a seeded random start's own limit
        starts.append(entry)
        ok = status in CONVERGED
        # Prefer converged starts (to Ipopt's tol or its acceptable level); among them the lowest cost (the
        # NLP is not convex): an acceptable start better than every fully converged one is the result, with
        # its status, never dropped for a worse one
        if best is None or (ok and (not best[0] or entry["cost"] < best[1]["cost"])) or \
                (best[1]["cost"] is None and cost is not None):  # a killed start has no point to offer
            best = (ok, entry, x)
    if best is None:
        raise ConvergenceError("no start point had an isometric equilibrium", starts=starts)
    if best[1]["cost"] is None:
        raise ConvergenceError(f"every start with an isometric equilibrium was killed at its time limit ({KILLED})",
                               starts=starts)
    # the converged starts by cost: where the best one's equilibria are not the forward solver's, the next
    ranked = sorted(((entry, solved[entry["start"]][3]) for entry in starts
                     if entry["status"] in CONVERGED), key=lambda t: t[0]["cost"])
    return starts, best, ranked, random_limits


#: Ipopt's iteration limit of a seeded random start (the declared start and the range continuation keep the
#: problem's ``max_iter``): a random start that has not converged by then is in a region the declared start
#: does not lead to, and at ~1 s per iteration in MUMPS for a large shared fit it would hold the whole
#: multistart; on the shipped fit the random starts converge in 77-174 iterations.  Recorded per start
#: (``max_iter`` in fit.json's ``multistart.starts``).
RANDOM_START_MAX_ITER = 500


#: A seeded random start may take this many times the wall time of its iteration limit at the pace of the
#: declared start (:func:`random_start_wall_time`; the pace probe includes the solver's set-up, so it
#: overestimates an iteration, about 2x on 64 generated subjects).  Twice, because the probe runs alone and
#: the starts side by side: a loaded machine slows them, and an ordinary start must not meet the limit
#: (whether it does would depend on the machine's load; on the shipped fit the random starts take 0.3-0.5 s
#: against a 4 s limit).  A random start far from the data's optimum
#: can make the KKT system so indefinite that every iteration tries a dozen Hessian perturbations, each a
#: MUMPS factorisation whose workspace MUMPS keeps enlarging: on 64 generated subjects four of seven random
#: starts took 1-10 s per iteration from their 20th or so on (dual infeasibility 1e13, six workspace
#: reallocations), where the declared start converged in 71 iterations of 29 ms and the other random starts
#: in 80-129.  An iteration limit cannot stop such a start in time; a start that merely needs its ordinary
#: iterations does not meet this one.  Ipopt checks the limit between iterations, so a grinding start ends
#: within one of its (long) iterations after it.
RANDOM_START_SLOW_FACTOR = 2.0
#: Ipopt iterations of the pace probe (:func:`_pace`)
PACE_PROBE_ITERATIONS = 3


def solved_from(asm: Assembly, solver, x0, p) -> tuple:
    """``solver`` from ``x0``: ``(status, cost, iterations, x)``."""
    sol = solver(x0=x0, lbx=asm.lbx, ubx=asm.ubx, lbg=asm.lbg, ubg=asm.ubg, p=p)
    stats = solver.stats()
    return (str(stats.get("return_status", "unknown")), float(sol["f"]), int(stats.get("iter_count", -1)),
            np.asarray(sol["x"]).ravel())


def random_start(asm: Assembly, solver, x0, p, limits: dict, verbose: bool = False) -> tuple:
    """A seeded random start (:func:`solved_from`), killed at :data:`~myocal.runtime.parallel.HARD_LIMIT_FACTOR`
    x its ``max_wall_time`` if one of its iterations outlasts that by far (Ipopt checks it only between
    iterations): then ``(KILLED, None, None, None)``.  Not killed under ``verbose`` (Ipopt's table goes to this
    process's sys.stdout, which a forked child's would not reach) or without a wall-time limit."""
    if verbose or "max_wall_time" not in limits:
        return solved_from(asm, solver, x0, p)
    try:
        return call_with_deadline(HARD_LIMIT_FACTOR * limits["max_wall_time"], solved_from, asm, solver, x0, p)
    except DeadlineExceeded:
        return KILLED, None, None, None


def _pace(ident: Identification, asm: Assembly, options: dict, x0, p) -> float:
    """Seconds per Ipopt iteration of this NLP from an ordinary start: :data:`PACE_PROBE_ITERATIONS` iterations
    from ``x0`` (the declared start), its set-up (the first factorisation's analysis) included."""
    probe = _solver(ident, asm, {**options, "max_iter": PACE_PROBE_ITERATIONS, "print_level": 0})
    t0 = time.perf_counter()
    iterations = solved_from(asm, probe, x0, p)[2]
    return (time.perf_counter() - t0) / max(iterations, 1)


def random_start_wall_time(pace_s: float, iterations: int, limit_s=None) -> float:
    """The wall-time limit of a seeded random start: :data:`RANDOM_START_SLOW_FACTOR` x ``iterations`` at
    ``pace_s`` per iteration, rounded up to a power of two seconds (at least 1 s; the same limit, and the
    same solver, for fits whose pace differs a little) and no more than the problem's own ``limit_s``."""
    wall = 2.0 ** math.ceil(math.log2(max(RANDOM_START_SLOW_FACTOR * iterations * pace_s, 1.0)))
    return float(min(wall, limit_s)) if limit_s is not None else wall


def random_start_limit(options: dict) -> int:
    """The iteration limit of a seeded random start under ``options`` (:data:`RANDOM_START_MAX_ITER`, or
    the problem's own ``max_iter`` where that is lower)."""
    return int(min(options.get("max_iter", RANDOM_START_MAX_ITER), RANDOM_START_MAX_ITER))


def _scales(free) -> np.ndarray:
    return np.array([f.scale for f in free])


def _at_bounds(free, values) -> list:
    out = []
    for f, v in zip(free, values):
        span = (f.upper - f.lower) if np.isfinite(f.upper - f.lower) else max(abs(v), 1.0)
        tol = 1e-6 * span
        out.append("lower" if v - f.lower <= tol else "upper" if f.upper - v <= tol else None)
    return out


#: Points x free parameters up to which the analysis forms the dense Jacobian and its Gram matrix
#: with BLAS (16 MB); beyond, both stay sparse: the dense product grows with the cube of the subjects
#: of a shared fit (90 points and one strength each: 93 GFLOP at 1 000 subjects).
DENSE_JACOBIAN_LIMIT = 2_000_000


def _analysis(ident: Identification, asm: Assembly, x, mask, at_bound, noise_variance=None) -> Information:
    """Covariance, identifiability and noise at ``x`` (:func:`myocal.isometric.uncertainty.information`)."""
    dense = asm.measured.size * asm.n_free <= DENSE_JACOBIAN_LIMIT
    J, errors = total_jacobian(asm, x, ident.free, dense=dense)
    values = x[:asm.n_free] * _scales(ident.free)
    return information(J, errors, ident.free, mask, at_bound, ident.spec.noise_declared, noise_variance, values)


#: largest difference (Lceopt) of an NLP equilibrium and the forward solver's at the same parameters that
#: counts as the same root
BRANCH_TOLERANCE = 1e-6
#: warm re-solves from the forward solver's equilibria (:func:`_onto_forward_branch`)
BRANCH_REPAIRS = 3


def _onto_forward_branch(ident: Identification, asm: Assembly, x, p, warm_options: dict, entry: dict):
    """The optimum moved onto the forward solver's equilibria where the NLP's differ.

    A force balance can have two stable roots (a narrow force-length curve with a PEE: 1.087 and 1.225
    Lceopt for the gastrocnemius of the calibrated-PEE fit, with an unstable one between them that the
    stable-branch rows exclude).  The NLP may hold a pair on either; the forward solver, and every model
    made from the fit (moments, C code, OpenSim), takes the shortest (:mod:`myocal.numerics.equilibrium`).
    From the forward solver's equilibria at the NLP's parameters, the NLP is solved again (warm), at most
    :data:`BRANCH_REPAIRS` times, until both agree; ``entry`` records how often (``branch_repairs``).
    Where a re-solve fails, the last optimum stays (the fit then reports the mismatch)."""
    n = asm.n_free
    solver = _solver(ident, asm, warm_options)
    for k in range(1, BRANCH_REPAIRS + 1):
        forward = equilibrium_start(ident, asm, x[:n])
        if forward is None or np.max(np.abs(forward[n:] - x[n:])) <= BRANCH_TOLERANCE:
            break
        start = np.clip(forward, asm.lbx, asm.ubx)
        sol = solver(x0=start, lbx=asm.lbx, ubx=asm.ubx, lbg=asm.lbg, ubg=asm.ubg, p=p)
        stats = solver.stats()
        status = str(stats.get("return_status", "unknown"))
        if status not in CONVERGED:
            break
        x = np.asarray(sol["x"]).ravel()
        entry = {**entry, "status": status, "cost": float(sol["f"]), "iterations": entry["iterations"] + int(stats.get("iter_count", 0)),
                 "branch_repairs": k}
    return x, entry


def _on_forward_branch(ident: Identification, asm: Assembly, x) -> bool:
    """Whether every equilibrium of ``x`` is the forward solver's at its parameters."""
    n = asm.n_free
    forward = equilibrium_start(ident, asm, x[:n])
    return forward is not None and float(np.max(np.abs(forward[n:] - x[n:]), initial=0.0)) <= BRANCH_TOLERANCE


def _forward_mismatch(ident: Identification, asm: Assembly, z, predicted) -> float:
    """Largest difference of the NLP's moments and the forward-solved ones at the fitted parameters:
    a different equilibrium branch than the NLP's would show here (the model need not be unique)."""
    x_forward = equilibrium_start(ident, asm, z)
    if x_forward is None:
        return float("inf")
    forward = np.asarray(asm.moment_fn(x_forward)).ravel()
    return float(np.nanmax(np.abs(forward - predicted))) if np.isfinite(forward).all() else float("inf")


def solve(ident: Identification, ipopt_options: dict | None = None, verbose: bool = True,
          x0: np.ndarray | None = None, mask: np.ndarray | None = None, analyse: bool = True,
          workers: int | None = None, meanwhile=None, noise_variance: float | None = None) -> FitResult:
    """Solve the identification NLP (assembled once per ``ident``), then estimate the parameter uncertainty.

    ``x0`` (a warm start ``[z; lce]``) replaces the multistart; ``mask`` (0/1 per data
    point) fits only some points, for cross-validation; ``analyse=False`` skips the
    standard errors and the forward-model check (for the many refits of the loop).
    The starts run in up to ``workers`` processes (default: one per core); the result
    does not depend on it (unless a random start meets its wall-time limit, :data:`RANDOM_START_SLOW_FACTOR`,
    which an ordinary start does not).  ``meanwhile()`` is called while they run (see
    :func:`myocal.runtime.parallel.parallel_map`).  ``noise_variance``: the ``s^2`` of the
    weighted errors when the noise is not declared but known from elsewhere (a cohort's
    population stage): the priors then enter at once, with no prior-free first fit.
    """
    start_time = time.perf_counter()
    asm = compiled(ident)
    if x0 is None:
        unreachable = unreachable_ranges(ident, asm)
        if unreachable:
            text = ident.spec.path.read_text(encoding="utf-8-sig")
            raise InputError(ident.spec.path, "the physiological operating range cannot be reached within the declared "
                             "bounds: " + "; ".join(unreachable) + ". Widen the bounds, or declare another [constraints] range "
                             "(\"none\": the extrapolating fit)",
                             line=line_of(text, "tendon_slack_length", "parameters") or line_of(text, "constraints"))
    mask = np.ones(asm.measured.size) if mask is None else np.asarray(mask, dtype=float)
    options = _ipopt_options(ident, ipopt_options, verbose, warm=x0 is not None)
    solver = _solver(ident, asm, options)
    points = [x0] if x0 is not None else start_points(ident, asm)
    timing = {}
    free = ident.free
    declared, with_priors = ident.spec.noise_declared, any(f.has_prior for f in free)
    # with a declared noise the cost is already a chi-square: the priors enter at once; otherwise
    # the noise variance that weighs them comes from a first, prior-free fit
    known = noise_variance is not None and not declared
    p = np.concatenate([nlp_parameters(free, mask, noise_variance if known else 1.0, priors=declared or known),
                        asm.data])
    starts, (success, best_entry, x), ranked, random_limits = _run_starts(ident, asm, solver, points, p, verbose, workers,
                                                           meanwhile, timing, options)
    if best_entry["status"] == ACCEPTABLE:
        x, best_entry = _polished(ident, asm, x, p, _ipopt_options(ident, ipopt_options, verbose, warm=True),
                                  best_entry)
    # the time of the identification, not of the caller's ``meanwhile`` work
    waited = max(time.perf_counter() - timing.get("finished", time.perf_counter()), 0.0)
    prior_stage = None
    noise_variance = noise_variance if known else None
    if with_priors and not declared and not known:
        e = np.asarray(asm.error_fn(x)).ravel() * mask
        dof = int(np.count_nonzero(mask)) - sum(1 for b in _at_bounds(free, x[:asm.n_free] * _scales(free)) if b is None)
        noise_variance = float(e @ e / dof) if dof > 0 else 1.0
        prior_stage = {"status": best_entry["status"], "cost": best_entry["cost"],
                       "noise_sd_weighted": float(np.sqrt(noise_variance))}
        warm = _solver(ident, asm, _ipopt_options(ident, ipopt_options, verbose, warm=True))
        p = np.concatenate([nlp_parameters(free, mask, noise_variance), asm.data])
        sol = warm(x0=x, lbx=asm.lbx, ubx=asm.ubx, lbg=asm.lbg, ubg=asm.ubg, p=p)
        stats = warm.stats()
        x = np.asarray(sol["x"]).ravel()
        best_entry = {**best_entry, "status": str(stats.get("return_status", "unknown")), "cost": float(sol["f"]),
                      "iterations": best_entry["iterations"] + int(stats.get("iter_count", 0))}
        success = success and best_entry["status"] in CONVERGED
    if success and ident.spec.constraints.bounded:
        warm_options = _ipopt_options(ident, ipopt_options, verbose, warm=True)
        x, best_entry = _onto_forward_branch(ident, asm, x, p, warm_options, best_entry)
        if not _on_forward_branch(ident, asm, x) and prior_stage is None:
            # the optimum keeps a pair on another stable root than the forward solver's: the next converged
            # start whose optimum (moved onto the forward roots) is the forward model's is the result
            for entry, x_k in ranked:
                if entry["start"] == best_entry["start"]:
                    continue
                x_r, entry_r = _onto_forward_branch(ident, asm, x_k, p, warm_options, entry)
                if entry_r["status"] in CONVERGED and _on_forward_branch(ident, asm, x_r):
                    x, best_entry = x_r, {**entry_r, "chosen": "the best start whose equilibria are the forward "
                                                               "solver's (a lower one held a pair on another root)"}
                    break
        success = best_entry["status"] in CONVERGED
    z = x[:asm.n_free]
    values = z * _scales(free)
    predicted = np.asarray(asm.moment_fn(x)).ravel()
    at_bound = _at_bounds(free, values)
    info = _analysis(ident, asm, x, mask, at_bound, noise_variance) if analyse else None
    status = best_entry["status"]
    mismatch = _forward_mismatch(ident, asm, z, predicted) if analyse else float("nan")
    if analyse and success and mismatch > 1e-6 * max(1.0, np.abs(asm.measured).max()):
        # The NLP found a different equilibrium branch than the forward model: not a result.
        success, status = False, status + " (equilibrium mismatch with the forward model)"
    return FitResult(
        ident=ident, success=success, status=status, iterations=sum(s["iterations"] or 0 for s in starts),
        wall_time_s=time.perf_counter() - start_time - waited, cost=float(best_entry["cost"]),
        estimates=[ParameterEstimate(f, float(v), float(se) if info is not None and np.isfinite(se) else None, b,
                                     info.reasons[j] if info is not None else None)
                   for j, (f, v, b, se) in enumerate(zip(free, values, at_bound,
                                                          info.se if info is not None else [np.nan] * len(free)))],
        correlation=info.correlation if info else np.zeros((0, 0)), correlation_labels=info.labels if info else [],
        predicted_Nm=predicted, start_predicted_Nm=np.asarray(asm.moment_fn(asm.x0)).ravel(), measured_Nm=asm.measured,
        point_subject=asm.point_subject, equilibrium_mismatch_Nm=mismatch,
        noise_sd_weighted=float(np.sqrt(info.noise_variance)) if info else float("nan"),
        identifiable=info.identifiable if info else True, information=info, prior_stage=prior_stage,
        ipopt_options=options, starts=starts, best_start=best_entry["start"], x=x, assembly=asm, mask=mask,
        random_start_limits=random_limits)


def slack_intervals(ident: Identification, asm: Assembly) -> dict:
    """Per muscle, the SEE slack lengths that can keep its fibres in the declared operating range, as
    multiples ``(low, high)`` of the start value, with what the problem allows, ``allowed`` (the bounds of a
    free shared slack length as multiples of its start, or ``(1, 1)`` where it is fixed), its free
    parameter's index (None where fixed) and ``why`` (the conditions, in words).

    At each active pair ``Lce = (Lm - SEEslack (1 + e)) / Lceopt`` with the tendon strain ``e`` between 0 and
    ``umax sqrt(F)``, ``F`` the largest force along the fibre (the CE's 1 Fmax and the PEE's limit), so
    every pair in ``[LOW, HIGH]`` needs ``max (Lm - HIGH Lceopt) / ((1 + e_max) s) <= r <= min (Lm - LOW
    Lceopt) / s``; a passive pair at most ``HIGH_passive`` with its tendon carrying at most the PEE's limit
    needs ``r >= (Lm - HIGH_passive Lceopt) / ((1 + umax sqrt(F_passive)) s)``.  A necessary condition,
    evaluated where nothing else moves the lengths: muscles with a free optimal length or pennation, a
    per-subject slack length, and fits with effects are left out."""
    limits = ident.spec.constraints
    if not limits.bounded or ident.effects or asm.pair_active is None:
        return {}
    low, high = limits.active_fiber_length or (-np.inf, np.inf)
    z0 = np.array([f.start / f.scale for f in ident.free])
    a, lm, P = (np.asarray(v) for v in asm.pair_inputs_fn(z0))
    lm = lm.ravel()
    index = {n: HILL_PARAMETERS.index(n) for n in ("optimal_fiber_length", "tendon_slack_length",
                                                      "tendon_strain_at_max_force", "optimal_pennation_angle")}
    pee, passive = ident.spec.options.parallel_elastic, limits.max_passive_force
    # the largest force along a fibre, Fmax: the CE's 1 and the PEE's limit (none: unbounded)
    largest = 1.0 + (0.0 if not pee else passive if passive is not None else np.inf)
    umax = P[index["tendon_strain_at_max_force"]]
    stretch = 1 + umax * np.sqrt(largest)
    passive_high = limits.passive_fiber_length[1] if limits.passive_fiber_length is not None and pee \
        and passive is not None else None
    passive_stretch = 1 + umax * np.sqrt(passive if passive is not None else np.inf)
    L, slack = P[index["optimal_fiber_length"]], P[index["tendon_slack_length"]]
    out = {}
    for muscle in dict.fromkeys(asm.pair_muscle):
        own = [j for j, f in enumerate(ident.free) if f.muscle == muscle and f.effect is None]
        if any(ident.free[j].name in ("optimal_fiber_length", "optimal_pennation_angle") for j in own):
            continue
        mine = asm.pair_muscle == muscle
        free = [j for j in own if ident.free[j].name == "tendon_slack_length"]
        if np.any(P[index["optimal_pennation_angle"], mine] != 0) or any(ident.free[j].subject is not None
                                                                       for j in free):
            continue
        need_lo, need_hi, why = -np.inf, np.inf, []
        active = mine & asm.pair_active
        if active.any() and limits.active_fiber_length is not None:
            need_lo = float(np.max((lm[active] - high * L[active]) / (stretch[active] * slack[active])))
            need_hi = float(np.min((lm[active] - low * L[active]) / slack[active]))
            why.append(f"every active fibre within {low:g}..{high:g} Lceopt")
        inactive = mine & ~asm.pair_active
        if inactive.any() and passive_high is not None:
            need_lo = max(need_lo, float(np.max((lm[inactive] - passive_high * L[inactive])
                                                / (passive_stretch[inactive] * slack[inactive]))))
            why.append(f"every passive fibre at most {passive_high:g} Lceopt with at most {passive:g} Fmax")
        if not why:
            continue
        f = ident.free[free[0]] if free else None
        out[muscle] = {"low": need_lo, "high": need_hi, "why": " and ".join(why), "index": free[0] if free else None,
                       "allowed": (f.lower / f.start, f.upper / f.start) if f else (1.0, 1.0),
                       "start_m": f.start if f else float(slack[mine][0]),
                       "what": (f"its SEE slack length between {f.lower:.4g} and {f.upper:.4g} m" if f
                                else "its SEE slack length fixed")}
    return out


def unreachable_ranges(ident: Identification, asm: Assembly) -> list[str]:
    """Muscles whose declared operating range no parameter inside the problem's bounds can reach
    (:func:`slack_intervals`): why a bounded fit is infeasible, said before it is tried."""
    out = []
    for muscle, n in slack_intervals(ident, asm).items():
        if n["low"] > n["high"]:
            out.append(f"{muscle}: its muscle-tendon length varies over the data by more than its fibres can: no SEE "
                       f"slack length keeps {n['why']}")
        elif n["high"] < n["allowed"][0] or n["low"] > n["allowed"][1]:
            start = n["start_m"]
            needed = f"{n['low'] * start:.4g}..{n['high'] * start:.4g} m" if np.isfinite(n["high"]) else \
                f"at least {n['low'] * start:.4g} m"
            out.append(f"{muscle}: keeping {n['why']} needs a SEE slack length of {needed} at the reference height, "
                       f"outside {n['what']}")
    return out


def pair_state(result: "FitResult") -> dict | None:
    """At the fitted optimum, per (data point, muscle) pair: ``fiber_length`` (Lceopt), ``force`` (N),
    ``fmax`` (N), ``passive_force`` (PEE force, Fmax), ``muscle``, ``active``; None without pairs."""
    asm = result.assembly
    if asm is None or asm.pair_muscle is None or asm.n_lce == 0 or result.x is None:
        return None
    options = result.ident.spec.options
    fn = hill.isometric_function(options.force_length, options.parallel_elastic)
    z, lce = result.x[:asm.n_free], result.x[asm.n_free:]
    a, lm, P = (np.asarray(v) for v in asm.pair_inputs_fn(z))
    force = np.asarray(fn(lce[None, :], a, lm, P)[2]).ravel()
    if options.parallel_elastic:
        y, p = ca.SX.sym("lce"), ca.SX.sym("p", len(hill.HILL_PARAMETERS))
        pee = ca.Function("pee", [y, p], [hill.fiber_force(y, 0, 0, hill.unpack(p), options.force_length, True)])
        passive = np.asarray(pee.map(lce.size)(lce[None, :], P)).ravel()
    else:
        passive = np.zeros(lce.size)
    active = asm.pair_active if asm.pair_active is not None else np.asarray(asm.pair_a).ravel() > 0
    return {"fiber_length": lce, "force": force, "fmax": P[hill.HILL_PARAMETERS.index("max_isometric_force"), :],
            "passive_force": passive, "muscle": asm.pair_muscle, "active": np.asarray(active, dtype=bool)}


def fiber_length_warnings(result: "FitResult") -> list[dict]:
    """Warnings (``code``, ``message``, ``file``) for muscles whose fitted equilibria carry force outside the
    physiological range (:mod:`myocal.isometric.operating_range`'s defaults: 0.5..1.8 Lceopt active,
    0.5..2.0 passive): numbers a user should not trust, however well they fit.  A fit held in the default
    range has none; one declared ``"none"`` (or wider) says here where it extrapolates."""
    state = pair_state(result)
    return [] if state is None else operating_range.outside_warnings(state, str(result.ident.spec.path))


#: chi-square per degree of freedom outside which a declared noise and the residual disagree by more than
#: a factor sqrt(10) ~ 3 in SD (with hundreds of points its sampling spread is a few per cent)
NOISE_CONSISTENCY = (0.1, 10.0)


def result_warnings(result: "FitResult") -> list[dict]:
    """What the solve found that a reader must know beside the numbers: the problem's own warnings
    (:attr:`Identification.warnings`), a result that reached only Ipopt's acceptable level, a declared
    noise the residual contradicts (:data:`NOISE_CONSISTENCY`), and the fibre lengths outside the range
    (:func:`fiber_length_warnings`)."""
    ident, path = result.ident, str(result.ident.spec.path)
    out = list(ident.warnings)
    if result.status.startswith(ACCEPTABLE):
        out.append({"code": "acceptable_level", "file": path, "message":
                    f"the best start (start {result.best_start + 1}, cost {result.cost:.6g}) reached only Ipopt's "
                    "acceptable level: its optimality is Ipopt's acceptable_tol, not tol; a warm re-solve did not "
                    "tighten it (kept, as it is better than every start that converged fully)"})
    info = result.information
    if ident.spec.noise_declared and info is not None and info.dof > 0:
        c = info.chi2 / info.dof
        low, high = NOISE_CONSISTENCY
        if not low <= c <= high:
            why = ("the residual is larger than the declared noise: the model misses something, or the noise is "
                   "understated (a unit?); intervals from it are too narrow" if c > high else
                   "the residual is much smaller than the declared noise: the declared SD overstates these data's "
                   "scatter; intervals from it are too wide")
            out.append({"code": "declared_noise_inconsistent", "file": path, "message":
                        f"chi-square per degree of freedom {c:.3g} (expected about 1 with the declared noise, "
                        f"accepted {low:g}..{high:g}): {why}"})
    return out + fiber_length_warnings(result)


def operating_summary(result: "FitResult") -> tuple[dict, dict]:
    """fit.json's ``constraints`` (the declared range, and per muscle how many pairs sit at each end) and
    per muscle ``{fiber_length_at_data: [min, max] over its active pairs, passive_force_max_fmax}``."""
    limits = result.ident.spec.constraints
    state = pair_state(result)
    constraints = limits.as_dict()
    if state is None:
        return {**constraints, "at_bound": {}}, {}
    constraints["at_bound"] = operating_range.at_bounds(state["fiber_length"], state["active"], state["muscle"],
                                                        limits)
    return constraints, operating_range.per_muscle(state)


def solve_each(ident: Identification, runs: list[dict], workers: int | None = None, meanwhile=None) -> list[FitResult]:
    """``[solve(ident, verbose=False, **run) for run in runs]`` in parallel worker processes.

    Each run is a warm solve (its ``x0`` given; ``mask``, ``analyse``, ``ipopt_options``
    optional).  The NLP and its solvers are built here first, so the workers share them
    instead of each building its own.  ``meanwhile()`` runs in
    this process while the workers solve (:func:`~myocal.runtime.parallel.parallel_map`).
    """
    asm = compiled(ident)
    for run in runs:
        _solver(ident, asm, _ipopt_options(ident, run.get("ipopt_options"), False, warm=run.get("x0") is not None))

    def one(i):
        r = solve(ident, verbose=False, workers=1, **runs[i])
        r.ident = r.assembly = None  # the worker's copies; the caller has its own
        return r

    results = parallel_map(one, len(runs), workers, meanwhile=meanwhile)
    for r in results:
        r.ident, r.assembly = ident, asm
    return results
