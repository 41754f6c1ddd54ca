"""Calibration of a stretch model through the simulation of trials: one Ipopt NLP.

Direct collocation with the integrator's own equations: every trial's states on the
simulation grid (step :data:`myocal.stretch.simulation.STEP`) are decision variables, and the
backward-Euler equations ``f(x_k, (x_k - x_{k-1})/h, u_k, p; L_mt,k) = 0`` of
:func:`myocal.numerics.integration.backward_euler_residual` are equality constraints (the ODE
rows scaled by ``h``), as are the resting-state equations at the first node.  The objective is
each trial's mean squared force error at its recorded samples (the grid force interpolated
linearly, as the simulator reports it) relative to its peak force, summed over trials.  The
model parameters and the absolute length of the short position are the remaining variables
(scaled by their start values).  Derivatives are exact, including the Hessian of the
Lagrangian: formed once per element type (a step, the rest state) and assembled
(:mod:`myocal.numerics.structured`), which takes a second where CasADi's colouring of the whole
graph took most of a minute.  Because the constraints are exactly the simulator's steps, the
calibrated model simulates (:func:`myocal.stretch.simulation.simulate`) the trajectory that
was fitted; :func:`fit` checks this and reports the largest difference.

The short length is parametrised as its muscle part, ``L_short - SEE slack``, where the model
has a ``tendon_slack_length``: the absolute length and the tendon slack length are otherwise
almost perfectly correlated (only the tendon's stiffness tells them apart).

Which parameters are free, their starts and bounds, is data: a table per model
(``myocal/stretch/data/cat_soleus.toml`` for the shipped models, or any mapping
``name -> (start, lower, upper)`` passed as ``free``).
"""

from __future__ import annotations

import time
import tomllib
import warnings
from importlib import resources

import casadi as ca
import numpy as np
from scipy import sparse

from ..errors import ConvergenceError, InputError
from ..muscle.model import MuscleModel, model_for
from ..numerics.integration import backward_euler_residual, rest_state
from ..numerics.ipopt import ipopt_defaults
from ..numerics.structured import ElementGroup, StructuredNLP
from ..runtime.progress import ipopt_progress, progress
from .simulation import STEP, StretchModel, simulation_grid
from .trials import Trial

#: the table of starts and bounds of the shipped models (cat soleus, Herzog & Leonard 2002)
CAT_SOLEUS = "data/cat_soleus.toml"
SLACK = "tendon_slack_length"


def free_table(model: MuscleModel) -> dict:
    """Free parameters of ``model`` in the cat soleus calibration: name -> (start, lower, upper)."""
    text = resources.files("myocal.stretch").joinpath(CAT_SOLEUS).read_text(encoding="utf-8")
    table = tomllib.loads(text).get(model.name)
    if table is None:
        raise InputError(CAT_SOLEUS, f"no starts and bounds for the {model.name} model; pass free=... "
                                     "(name -> (start, lower, upper))")
    return {name: tuple(float(v) for v in values) for name, values in table.items()}


def free_parameters(kind: str, element: str | None = None) -> dict:
    """Default free parameters of a model (with its element): name -> (start, lower, upper)."""
    return free_table(_model(kind, element))


def default_parameters(kind: str, element: str | None = None) -> dict:
    """All parameters of a model at their start values (physical defaults, then the table's starts)."""
    model = _model(kind, element)
    return _start_values(model, free_table(model))


def element_start(base: StretchModel, element: str) -> StretchModel:
    """The start of a calibration of ``base``'s model with ``element`` at the optimum of ``base`` (a
    calibration without it): ``base``'s parameters and short length, the element's own parameters
    at their table starts.  The nested model's optimum is the natural start of the larger one: on the
    shipped trials it takes the Hill + titin calibration to the same optimum in a fraction of the
    iterations of its default start (``bench/bench_stretch.py``)."""
    if base.element is not None:
        raise InputError("start", f"the start must be a calibration without an element, not one with {base.element!r}")
    extra = {n: v[0] for n, v in free_parameters(base.kind, element).items() if n not in base.parameters}
    return StretchModel(base.kind, {**base.parameters, **extra}, base.short_length_m, element)


def guessed_short_length(model: MuscleModel, values: dict) -> float:
    """The muscle--tendon length of the short position guessed from the parameters: a slightly stretched
    tendon and a fibre a little below its optimum."""
    if SLACK not in values or "optimal_fiber_length" not in values:
        raise InputError("start", f"the {model.name} model has no tendon_slack_length and optimal_fiber_length "
                                  "to guess the short length from: give a start model (short_length_m)")
    return values[SLACK] * 1.02 + values["optimal_fiber_length"] * 0.95


#: a seeded start draws each free parameter log-uniformly within this factor of its table start (inside its
#: bounds): far enough to leave the default start's basin where the NLP has several optima, near enough to
#: stay among physiological values (a rate constant drawn over its whole 5..2000 range mostly lands where no
#: trial's force can be simulated)
START_SPREAD = 2.0


def _renamed_effect(element: str | None, effect: str | None) -> str | None:
    if effect is None:
        return element
    warnings.warn("fit(..., effect=) is now fit(..., element=) (0.3); the old name goes in 0.4", DeprecationWarning,
                  stacklevel=3)
    if element is not None and element != effect:
        raise ValueError(f"element={element!r} and effect={effect!r} (its old name) disagree")
    return effect


def effect_start(base: StretchModel, effect: str) -> StretchModel:
    """0.2's name of :func:`element_start` (kept for one release, with a DeprecationWarning)."""
    warnings.warn("effect_start is now element_start (0.3); the old name goes in 0.4", DeprecationWarning, stacklevel=2)
    return element_start(base, effect)


def seeded_start(kind: str, element: str | None, seed: int, free: dict | None = None) -> StretchModel:
    """Start ``seed`` of a calibration: 0 is the table's start; ``seed`` >= 1 draws every free parameter
    log-uniformly within :data:`START_SPREAD` of its table start and its bounds (numpy's default generator
    seeded with ``seed``: the same starts on every machine), the short length guessed from the drawn
    parameters (:func:`guessed_short_length`)."""
    model = _model(kind, element)
    free = dict(free) if free is not None else free_table(model)
    values = _start_values(model, free)
    if seed:
        rng = np.random.default_rng(seed)
        for name, (start, lower, upper) in free.items():
            if start > 0:
                lo, hi = max(lower, start / START_SPREAD), min(upper, start * START_SPREAD)
                values[name] = float(np.exp(rng.uniform(np.log(lo), np.log(hi)))) if lo > 0 else start
    return StretchModel(kind, values, guessed_short_length(model, values), element)


def _model(kind: str, element: str | None) -> MuscleModel:
    try:
        return model_for(kind, element)
    except KeyError as exc:
        raise InputError("--model", exc.args[0]) from None


def _start_values(model: MuscleModel, free: dict, start: dict | None = None) -> dict:
    """Every parameter's start: the physical default, overridden by the table's start, then by ``start``."""
    unknown = [n for n in free if n not in model.parameter_names]
    if unknown:
        raise InputError("free parameters", f"the {model.name} model has no parameter(s) {', '.join(unknown)}")
    for name, bounds in free.items():
        if len(bounds) != 3 or not bounds[1] <= bounds[0] <= bounds[2]:
            raise InputError("free parameters", f"{name}: expected (start, lower, upper) with lower <= start <= upper, "
                                                f"got {bounds}")
        parameter = model.parameter(name)
        if parameter.positive and not bounds[1] > 0:
            raise InputError("free parameters", f"{name} must stay positive: its lower bound is {bounds[1]}")
        if parameter.limits is not None and (bounds[1] < parameter.limits[0] or bounds[2] > parameter.limits[1]):
            raise InputError("free parameters", f"{name}: bounds {bounds[1]:g}..{bounds[2]:g} reach outside its "
                                                f"physical range {parameter.limits[0]:g}..{parameter.limits[1]:g}")
    values = {**model.defaults(), **{n: v[0] for n, v in free.items()}, **(start or {})}
    missing = [n for n in model.parameter_names if n not in values]
    if missing:
        raise InputError("free parameters", f"the {model.name} model's {', '.join(missing)} have no physical "
                                            "default: give them a start")
    return {n: values[n] for n in model.parameter_names}


def _restricted(free: dict, names, model: MuscleModel) -> dict:
    unknown = [n for n in names if n not in free]
    if unknown:
        raise InputError("--free", f"unknown {model.name} parameter(s) {', '.join(unknown)}; expected some of "
                                   f"{', '.join(free)}")
    keep = set(names) | ({SLACK} if SLACK in free else set())
    return {n: free[n] for n in free if n in keep}


def _interpolation(grid, times):
    """Indices ``j`` and weights ``w`` with ``value(t) = (1 - w) v[j] + w v[j + 1]`` (``np.interp``'s clamping)."""
    j = np.clip(np.searchsorted(grid, times, side="right") - 1, 0, grid.size - 2)
    weight = np.clip((times - grid[j]) / (grid[j + 1] - grid[j]), 0.0, 1.0)
    return j, weight


def state_scales(model: MuscleModel, guesses) -> np.ndarray:
    """Per state, the scale of its NLP variable: 1, or in a family of :data:`SCALED_FAMILIES` its largest
    magnitude over the start trajectories ``guesses`` (n_states x nodes each), at least
    :data:`STATE_SCALE_FLOOR` of its bounds' span."""
    if model.family not in SCALED_FAMILIES:
        return np.ones(model.n_states)
    largest = np.max(np.abs(np.hstack([np.asarray(g, float) for g in guesses])), axis=1)
    return np.maximum(largest, STATE_SCALE_FLOOR * (model.state_upper - model.state_lower))


#: Model families whose states the calibration scales by their magnitude on the start (:func:`state_scales`).
#: DM: its states differ by an order of magnitude (a fibre length of 0.04 m beside moments Q of 0.3-0.7),
#: and on the shipped trials more seeded starts converge scaled than unscaled or with only the fibre
#: length scaled.  Not Hill: its states are normalised already (activation, fibre length in optimal
#: lengths); scaled, Hill reaches the same optimum, but Hill + titin from Hill's optimum (its titin
#: stretch scaled up five-fold) no longer converges.  The measurements are in bench/README.md.
SCALED_FAMILIES = ("dm",)
#: smallest state scale, as a fraction of the state's bounds' span (a state that stays at 0 on the start)
STATE_SCALE_FLOOR = 0.01


def _elements(model: MuscleModel, step: float, parameters, scale: np.ndarray):
    """The NLP's two element types as SX functions of their local variables and data.

    ``parameters(z)`` and ``parameters.short(z)`` give the model's parameter vector and the short length
    from the scaled free variables ``z``; the states are ``scale`` times their NLP variables
    (:func:`state_scales`).  A step: ``y = (x_k, x_{k-1}, z)``, ``d = (u_k, length change_k)``, its
    backward-Euler equations (ODE rows scaled by ``h`` / the state's scale, so that a row is the change
    of its scaled variable over the step) and the force at node ``k``; the rest: ``y = (x_0, z)``,
    ``d = (length change_0)``, the resting-state equations and the resting force.
    """
    nx = model.n_states
    S = ca.DM(scale)
    row_scale = ca.DM([1.0 if r in model.algebraic_rows else step / scale[r] for r in range(nx)])
    one_step = backward_euler_residual(model, step)
    y = ca.SX.sym("y", 2 * nx + parameters.n_z)
    d = ca.SX.sym("d", 2)
    z = y[2 * nx:]
    residual, force = one_step(y[:nx] * S, y[nx:2 * nx] * S, d[0], parameters.short(z) + d[1], parameters(z))
    rows = residual * row_scale
    if model.state_inequalities is not None:  # rows >= 0 after the equations' rows (see :func:`_row_bounds`)
        rows = ca.vertcat(rows, model.state_inequalities(y[:nx] * S))
    step_element = ca.Function("collocation_step", [y, d], [rows, force])
    y0 = ca.SX.sym("y0", nx + parameters.n_z)
    d0 = ca.SX.sym("d0", 1)
    z0 = y0[nx:]
    x0 = y0[:nx] * S
    lm0 = parameters.short(z0) + d0[0]
    rest_force = model.function()(x0, ca.DM.zeros(nx), 0.0, parameters(z0), lm0)[1]
    rest_rows = ca.DM([1.0 if s.rest is None or s.rest_by_equation else 1.0 / scale[i]
                       for i, s in enumerate(model.states)])
    rest_element = ca.Function("rest_state", [y0, d0], [model.rest_equations(x0, parameters(z0), lm0) * rest_rows,
                                                         rest_force])
    return step_element, rest_element


class _Parameters:
    """The model's parameter vector and the short length as functions of the scaled free variables."""

    def __init__(self, model: MuscleModel, names: list, base: dict, scale: np.ndarray, relative: bool):
        self.model, self.names, self.base, self.scale, self.relative = model, names, base, scale, relative
        self.n_z = len(names) + 1

    def __call__(self, z):
        theta = z * ca.DM(self.scale)
        return ca.vertcat(*[theta[self.names.index(n)] if n in self.names else self.base[n]
                            for n in self.model.parameter_names])

    def short(self, z):
        theta = z * ca.DM(self.scale)
        return theta[-1] + (theta[self.names.index(SLACK)] if self.relative else 0.0)


def _collocation(model: MuscleModel, trials: list[Trial], parameters: _Parameters, start: StretchModel,
                 step: float, z_bounds, z_start):
    """The calibration NLP (:class:`~myocal.numerics.structured.StructuredNLP`), its bounds and start,
    and where each trial's grid forces sit among its outputs."""
    nx, nz = model.n_states, parameters.n_z
    guesses = []
    for trial in trials:
        dl = simulation_grid(trial, step)[1]
        try:
            guess = start.simulate(trial, states=True)[2]
        except ConvergenceError:
            guess = np.tile(rest_state(model, start.vector(), start.short_length_m + dl[0])[:, None], (1, dl.size))
        guesses.append(np.clip(guess, model.state_lower[:, None], model.state_upper[:, None]))
    scale = state_scales(model, guesses)
    step_element, rest_element = _elements(model, step, parameters, scale)
    lbw, ubw, w0 = [list(z_bounds[0])], [list(z_bounds[1])], [list(z_start)]
    step_vars, step_data, rest_vars, rest_data = [], [], [], []
    rows, cols, values, b, weights, grids = [], [], [], [], [], []
    offset, n_steps, n_samples = nz, 0, 0
    z_index = np.arange(nz)
    for t, trial in enumerate(trials):
        tg, dl, u = simulation_grid(trial, step)
        n = tg.size - 1
        lbw.append(np.tile(model.state_lower / scale, n + 1))
        ubw.append(np.tile(model.state_upper / scale, n + 1))
        w0.append((guesses[t] / scale[:, None]).T.ravel())
        node = offset + nx * np.arange(n + 1)[None, :] + np.arange(nx)[:, None]  # nx x (n + 1)
        rest_vars.append(np.concatenate([node[:, 0], z_index]))
        rest_data.append([dl[0]])
        step_vars.append(np.vstack([node[:, 1:], node[:, :-1], np.repeat(z_index[:, None], n, axis=1)]))
        step_data.append(np.vstack([u[1:], dl[1:]]))
        # the grid force's output index: the rest force of trial t, then its steps in the step group
        grids.append((t, n_steps, n))
        # the model force at the recorded samples: linear interpolation on the grid, as in simulate()
        j, weight = _interpolation(tg, trial.time_s)
        peak = float(np.max(trial.force_N))
        sample = n_samples + np.arange(trial.time_s.size)
        for nodes, share in ((j, 1 - weight), (j + 1, weight)):
            rows.append(sample)
            cols.append((nodes, t, n_steps))  # an output index once the number of trials is known
            values.append(share / peak)
        b.append(trial.force_N / peak)
        weights.append(np.full(trial.time_s.size, 1.0 / trial.time_s.size))
        offset += nx * (n + 1)
        n_steps += n
        n_samples += trial.time_s.size
    n_trials = len(trials)

    def output_index(nodes, t, first_step):
        return np.where(nodes == 0, t, n_trials + first_step + nodes - 1)

    A = sparse.csr_matrix((np.concatenate(values), (np.concatenate(rows),
                                                     np.concatenate([output_index(*c) for c in cols]))),
                          shape=(n_samples, n_trials + n_steps))
    groups = [ElementGroup(rest_element, np.array(rest_vars).T, np.array(rest_data).T),
              ElementGroup(step_element, np.hstack(step_vars), np.hstack(step_data))]
    nlp = StructuredNLP(offset, groups, A, np.concatenate(b), np.concatenate(weights))
    where = [np.concatenate([[t], n_trials + first + np.arange(n)]) for t, first, n in grids]
    return nlp, np.concatenate(lbw), np.concatenate(ubw), np.concatenate(w0), where, _row_bounds(model, groups)


def _row_bounds(model: MuscleModel, groups) -> tuple[np.ndarray, np.ndarray]:
    """``lbg, ubg`` of the NLP's rows (element by element, group by group): the equations = 0, a step's
    :attr:`~myocal.muscle.model.MuscleModel.state_inequalities` rows (after its equations) >= 0."""
    lower, upper = [], []
    for group in groups:
        upper_rows = np.zeros(group.n_constraints)
        upper_rows[model.n_states:] = np.inf  # only a step element has rows beyond its equations
        lower.append(np.zeros(group.n_constraints * group.count))
        upper.append(np.tile(upper_rows, group.count))
    return np.concatenate(lower), np.concatenate(upper)


CONVERGED = ("Solve_Succeeded", "Solved_To_Acceptable_Level")
#: the calibration NLP's formulation, recorded in every fit (``fit.formulation``): 2 added the models'
#: state inequalities (DM's closure variance) and DM's state scaling; a study reuses (``--reuse``) only
#: fits of the same formulation
FORMULATION = 2


def fit(kind: str, trials: list[Trial], element: str | None = None, start: StretchModel | None = None,
        max_iter: int = 500, verbose: bool = False, step: float = STEP, free_names=None,
        free: dict | None = None, max_wall_time_s: float | None = None, effect: str | None = None
        ) -> tuple[StretchModel, dict]:
    """Calibrate the model ``kind`` (a family such as "hill" or "dm", with an optional ``element``) on ``trials``.

    ``effect`` is 0.2's name of ``element`` (kept for one release, with a DeprecationWarning).

    ``free``: the free parameters, name -> (start, lower, upper) (default: the model's table in
    :data:`CAT_SOLEUS`); ``free_names`` restricts them (the tendon slack length stays free, the
    short position being expressed relative to it).  ``max_iter`` and ``max_wall_time_s`` (Ipopt's
    ``max_wall_time``; none by default) cap the solve: a fit that reaches either is not converged, and
    the record says which limit it met (``limits``).  Returns the model and a record (Ipopt
    status, iterations, cost, time, the check that the simulator reproduces the fitted forces).
    The caller must not use a model whose record says ``success: False``.
    """
    t0 = time.perf_counter()
    element = _renamed_effect(element, effect)
    model = _model(kind, element)
    free = dict(free) if free is not None else free_table(model)
    # start values of every parameter from the whole table, even those that --free then fixes
    base = _start_values(model, free, start.parameters if start is not None else None)
    if free_names is not None:
        free = _restricted(free, free_names, model)
    names = list(free)
    relative = SLACK in names
    short0 = start.short_length_m if start is not None else guessed_short_length(model, base)
    offset0 = short0 - (base[SLACK] if relative else 0.0)
    scale = np.array([abs(base[n]) if base[n] != 0 else 1.0 for n in names] + [offset0])
    parameters = _Parameters(model, names, base, scale, relative)
    start_model = StretchModel(model.family, base, short0, model.element, step)
    z_bounds = ([free[n][1] / s for n, s in zip(names, scale)] + [0.2],
                [free[n][2] / s for n, s in zip(names, scale)] + [5.0])
    z_start = [base[n] / s for n, s in zip(names, scale)] + [1.0]
    nlp, lbw, ubw, w0, where, (lbg, ubg) = _collocation(model, trials, parameters, start_model, step, z_bounds,
                                                        z_start)
    options = {**ipopt_defaults(f"stretch:{model.family}"), "max_iter": max_iter}
    if max_wall_time_s is not None:
        options["max_wall_time"] = float(max_wall_time_s)
    with progress(0 if verbose else max_iter, f"{model.name} calibration", "iteration") as bar:
        solver = nlp.nlpsol("stretch_fit", {"print_time": False, **ipopt_progress(bar, nlp.n, nlp.n_constraints, 0),
                                            "ipopt": {**options, "print_level": 5 if verbose else 0}})
        sol = solver(x0=w0, lbx=lbw, ubx=ubw, lbg=lbg, ubg=ubg)
    stats = solver.stats()
    zsol = np.asarray(sol["x"]).ravel()[:len(names) + 1] * scale
    params = {**base, **{name: float(zsol[i]) for i, name in enumerate(names)}}
    fitted = StretchModel(model.family, params, float(zsol[-1] + (params[SLACK] if relative else 0.0)),
                          model.element, step)
    info = {"status": stats["return_status"], "success": stats["return_status"] in CONVERGED,
            "iterations": stats["iter_count"], "cost": float(sol["f"]), "wall_time_s": None,
            "free": names + ["short_length_m"],
            "method": f"direct collocation on the backward-Euler grid (step {step} s), exact Hessian",
            "n_variables": nlp.n, "n_constraints": nlp.n_constraints,
            "limits": {"max_iter": max_iter, "max_wall_time_s": max_wall_time_s}, "formulation": FORMULATION,
            "ipopt_options": {k: v for k, v in options.items() if k != "sb"},
            "at_bound": [n for i, n in enumerate(names) if min(zsol[i] - free[n][1], free[n][2] - zsol[i])
                         <= 1e-4 * (free[n][2] - free[n][1])]}
    if info["success"]:
        # the simulator must reproduce the forces the NLP fitted (same discrete equations)
        outputs = np.asarray(nlp.outputs(sol["x"])).ravel()
        nlp_forces = np.concatenate([outputs[index] for index in where])
        sim_forces = np.concatenate([fitted.simulate(trial, states=True)[3] for trial in trials])
        info["simulation_minus_fit_max_N"] = float(np.max(np.abs(sim_forces - nlp_forces)))
    info["warnings"] = step_warnings(params, step)
    info["wall_time_s"] = time.perf_counter() - t0
    return fitted, info


#: the integration step should resolve the fastest time constant a calibration fits: at most this fraction
#: of it (backward Euler's error in a first-order lag is about step / (2 tau) of the change)
STEP_PER_TIME_CONSTANT = 0.5


def step_warnings(params: dict, step: float) -> list[dict]:
    """A warning where the step is too long for a fitted time constant (activation, deactivation, titin
    release): backward Euler then smears the response it is fitted to, and the fitted constant absorbs the
    discretisation (it describes the grid, not the muscle)."""
    out = []
    for name in ("activation_time", "deactivation_time", "titin_release_time"):
        tau = params.get(name)
        if isinstance(tau, (int, float)) and tau > 0 and step > STEP_PER_TIME_CONSTANT * tau:
            out.append({"code": "step_too_long", "file": "--step", "message":
                        f"the integration step {step:g} s is {step / tau:.2g} x the fitted {name} ({tau:.3g} s): "
                        f"the grid cannot resolve it (at most {STEP_PER_TIME_CONSTANT:g} x); the fitted value "
                        "describes the discretisation; use a smaller --step"})
    return out


__all__ = ["fit", "free_table", "free_parameters", "default_parameters", "element_start", "CAT_SOLEUS"]
