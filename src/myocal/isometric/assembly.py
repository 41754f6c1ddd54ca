"""Assembly of the identification NLP (simultaneous formulation).

Decision variables are the free parameters (scaled: value = scale x z) and every
equilibrium CE length (data point x muscle that carries force in that task); the
isometric force balance of each such muscle is an equality constraint, so there is
no nested root finding.  The objective is the weighted sum of squared moment
errors.  Its exact gradient, constraint Jacobian and Lagrangian Hessian are formed once per
(data point, muscle) pair type and chained through the cheap map from the fitted parameters to
each pair's inputs (:class:`~myocal.numerics.structured.LiftedElements`): linear in the number of
pairs, where CasADi's colouring of the whole graph grew with the square of the shared
parameters' reach (equal to CasADi's own derivatives to rounding; ``tests/test_identification.py``).
One-subject templates (:func:`bind`) serve the cohorts; :mod:`myocal.isometric.mapped` maps the
same expressions over many subjects.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from ..body.leg import Leg, Task
from ..errors import InputError
from ..muscle import hill
from ..muscle.hill import HILL_PARAMETERS
from ..numerics.equilibrium import solve_isometric
from ..numerics.structured import LiftedElements, held_hessian
from .effects import Context
from .problem import STRENGTH_SCALE
from .subjects import Subject
from .resolution import Identification, LENGTH_PARAMETERS, task_weights


@dataclass
class Assembly:
    """The NLP of an identification and what is needed to interpret its solution."""

    nlp: dict
    n_free: int
    n_lce: int
    lbx: np.ndarray
    ubx: np.ndarray
    x0: np.ndarray
    moment_fn: ca.Function  #: x -> predicted moments at every data point
    error_fn: ca.Function  #: x -> weighted errors
    constraint_fn: ca.Function  #: x -> equilibrium residuals
    parameter_fn: ca.Function  #: z -> (n_p, K) parameter matrix of the pairs
    point_subject: np.ndarray  #: subject index of each data point
    measured: np.ndarray
    weights: np.ndarray
    pair_a: np.ndarray
    pair_lm: np.ndarray
    start_converged: bool
    pair_inputs_fn: ca.Function = None  #: z -> (a, lm, P) of the pairs
    jacobian_fns: tuple = None  #: x -> (d errors/dx, d equilibria/dx), from the pairs' structure
    pair_muscle: np.ndarray = None  #: muscle name of each (data point, muscle) pair
    #: the data of a template's subject (:func:`bind`), appended to the NLP parameter; empty otherwise
    data: np.ndarray = field(default_factory=lambda: np.zeros(0))
    #: Ipopt solvers by options, created on first use; shared by the assemblies bound from one template
    solvers: dict = field(default_factory=dict)
    template: "Assembly | None" = None  #: the template this assembly was bound from
    structure: tuple | None = None  #: a template's :func:`structure_key`
    #: the NLP's gradient, constraint Jacobian and Lagrangian Hessian as nlpsol takes them (``grad_f``,
    #: ``jac_g``, ``hess_lag``), formed from its structure on first use
    derivatives: "_Derivatives | None" = None
    pair_active: np.ndarray = None  #: whether each pair's muscle is active in its task
    #: bounds of the NLP's constraint vector (force balances = 0, then the operating range's rows)
    lbg: np.ndarray | float = 0.0
    ubg: np.ndarray | float = 0.0
    nlp_g_fn: ca.Function = None  #: x -> the NLP's whole constraint vector


class _DataSymbols:
    """A template's subject data as symbols (:func:`assemble` with ``template=True``): the height
    factor, the postures, the measured moments and the weights of ``n`` points."""

    def __init__(self, n: int):
        self.factor = ca.SX.sym("height_factor")
        self.q = ca.SX.sym("q", n, 3)
        self.measured = ca.SX.sym("measured", n)
        self.weights = ca.SX.sym("weights", n)
        self.vector = ca.vertcat(self.factor, ca.vec(self.q), self.measured, self.weights)


def subject_data(ident: "Identification", subject: Subject) -> np.ndarray:
    """The numbers :class:`_DataSymbols` stand for, for ``subject`` (in the same order)."""
    data = subject.data
    return np.concatenate([[subject.height_m / ident.leg.height_m], data.postures_rad.ravel(order="F"),
                           data.moment_Nm, task_weights(subject, ident.spec.weighting, ident.spec)])


class _Symbols:
    """The NLP's parameter symbols: free parameters by (name, muscle, subject), effects' by name."""

    def __init__(self, ident: Identification):
        free = ident.free
        self.z = ca.SX.sym("z", len(free))
        self.theta = [f.scale * self.z[j] for j, f in enumerate(free)]
        self.lookup = {(f.name, f.muscle, f.subject): j for j, f in enumerate(free) if f.effect is None}
        self._effect = {(f.effect, f.name, f.subject): self.theta[j] for j, f in enumerate(free) if f.effect}
        self._effect_names = {e.name: [p.name for p in e.parameters(ident.leg)] for e in ident.effects}

    def effect(self, name: str, subject: str) -> dict:
        """The parameter symbols of effect ``name`` as seen by ``subject`` (its own where per subject)."""
        return {p: self._effect.get((name, p, subject), self._effect.get((name, p, None)))
                for p in self._effect_names[name]}

    def value(self, name, muscle, subject, default):
        """The symbol of a free parameter (per subject first, then shared), or ``default``."""
        j = self.lookup.get((name, muscle, subject), self.lookup.get((name, muscle, None)))
        return self.theta[j] if j is not None else default


@dataclass
class _Pairs:
    """The (data point, muscle) pairs carrying force, and what each data point's moment is made of."""

    columns: list = field(default_factory=list)  #: Hill parameter column of each pair
    a: list = field(default_factory=list)  #: activation of each pair
    lm: list = field(default_factory=list)  #: muscle-tendon length of each pair
    terms: list = field(default_factory=list)  #: (point, coefficient, pair or None): moment += c * force
    measured: list = field(default_factory=list)
    weights: list = field(default_factory=list)
    point_subject: list = field(default_factory=list)
    muscle: list = field(default_factory=list)  #: muscle name of each pair
    active: list = field(default_factory=list)  #: whether the pair's muscle is active in its task (an agonist)


def _muscle_columns(ident: Identification, sym: _Symbols, subject: Subject, factor=None) -> list:
    """The Hill parameter column (CasADi) of every muscle for ``subject``: free values, effects,
    lengths scaled to the subject's height, Fmax by its strength scale."""
    template = factor is not None
    factor = subject.height_m / ident.leg.height_m if factor is None else factor
    strength = sym.value(STRENGTH_SCALE, None, subject.id, 1.0)
    ranges = ident.joint_ranges()
    columns = []
    for muscle in ident.leg.muscles:
        base = muscle.parameters.to_vector()
        values = {n: sym.value(n, muscle.name, subject.id, base[k]) for k, n in enumerate(HILL_PARAMETERS)}
        ctx = Context(subject=None if template else subject, muscle=muscle.name, joint_ranges=ranges)
        for e in ident.effects:
            values = e.muscle_parameters(values, sym.effect(e.name, subject.id), ctx)
        for name in LENGTH_PARAMETERS:
            values[name] = values[name] * factor
        values["max_isometric_force"] = values["max_isometric_force"] * strength
        columns.append(ca.vertcat(*[values[n] for n in HILL_PARAMETERS]))
    return columns


def _add_subject(pairs: _Pairs, ident: Identification, sym: _Symbols, s_index: int, subject: Subject,
                 symbols: _DataSymbols | None = None) -> None:
    """Every data point of ``subject``: its force-carrying muscles as pairs, and its moment terms."""
    effects, ranges = ident.effects, ident.joint_ranges()
    # Inactive muscles carry force only through the PEE (or an effect that activates them);
    # otherwise their equilibrium force is exactly zero and they are left out.
    antagonists_act = ident.spec.options.parallel_elastic or any(e.activates_antagonists() for e in effects)
    columns = _muscle_columns(ident, sym, subject, symbols.factor if symbols is not None else None)
    # a template scales the reference paths by its symbolic height factor (every length x factor)
    scaled = ident.leg.scaled_to_height(subject.height_m) if symbols is None else ident.leg
    data = subject.data
    offset = len(pairs.measured)
    # The hooks are evaluated once per task, on a symbol for the measured posture, and the resulting
    # function is mapped over the task's points: the same expressions as point by point, built with
    # one Python pass per task instead of one per (point, muscle) pair.
    per_point = [None] * len(data)
    for task in dict.fromkeys(data.tasks):
        points = [i for i, t in enumerate(data.tasks) if t is task]
        measured_q = ca.SX.sym("q_measured", 3)
        outputs, muscles = _task_expressions(ident, sym, subject, task, scaled, measured_q, symbols,
                                             antagonists_act, ranges)
        # only the parameters the task's expressions use are inputs: a map copies its unmapped inputs to
        # every point, and all of z would make the build quadratic in the subjects (per-subject strengths)
        used = [v for v in ca.symvar(ca.vertcat(*outputs)) if not any(ca.is_equal(v, measured_q[k]) for k in range(3))]
        used = ca.vertcat(*used) if used else ca.SX(0, 1)
        Q = ca.DM(data.postures_rad[points].T) if symbols is None else symbols.q[points, :].T
        values = ca.Function("task", [measured_q, used], outputs).map(len(points))(Q, used)
        active = scaled.activations(task) > 0
        for j, i in enumerate(points):
            per_point[i] = ([v[0, j] for v in values], muscles, active)
    for i, (values, muscles, active) in enumerate(per_point):  # pairs in the order of the points
        for n, m in enumerate(muscles):
            a, lm, coefficient = values[1 + 3 * n:4 + 3 * n]
            pairs.columns.append(columns[m])
            pairs.muscle.append(scaled.muscles[m].name)
            pairs.active.append(bool(active[m]))
            pairs.a.append(a)
            pairs.lm.append(lm)
            pairs.terms.append((offset + i, coefficient, len(pairs.columns) - 1))
        pairs.terms.append((offset + i, values[0], None))
    pairs.measured.extend(data.moment_Nm)
    pairs.weights.extend(task_weights(subject, ident.spec.weighting, ident.spec))
    pairs.point_subject.extend([s_index] * len(data))


def _task_expressions(ident: Identification, sym: _Symbols, subject: Subject, task: Task, scaled: Leg, measured_q,
                      symbols, antagonists_act: bool, ranges: dict) -> tuple[list, list]:
    """What one data point of ``task`` at measured posture ``measured_q`` contributes, through every
    effect's hooks: ``[extra moment, then per force-carrying muscle: activation, muscle-tendon length,
    moment coefficient (moment arm x the task's sign)]``, and the indices of those muscles."""
    effects = ident.effects
    activations = scaled.activations(task)
    j_axis = task.joint_index
    # a template's hooks see no subject: its expressions must be every subject's, through the data alone
    who = None if symbols is not None else subject
    ctx = Context(subject=who, task=task, joint_ranges=ranges)
    q = measured_q
    for e in effects:
        q = e.true_posture(q, sym.effect(e.name, subject.id), ctx)
    extra = 0
    for e in effects:
        extra = extra + e.extra_moment(q, sym.effect(e.name, subject.id), ctx)
    outputs, muscles = [ca.SX(extra)], []
    for m, muscle in enumerate(scaled.muscles):
        agonist = activations[m] > 0
        if not muscle.spans(j_axis) or not (agonist or antagonists_act):
            continue
        mctx = Context(subject=who, task=task, muscle=muscle.name, agonist=agonist, joint_ranges=ranges, q=q)
        r0 = ca.DM(muscle.path.moment_arms)
        lm, r = muscle.path.symbolic(q)
        if symbols is not None:
            lm, r = symbols.factor * lm, symbols.factor * r
        a = activations[m]
        for e in effects:
            if e.changes_path():
                if muscle.path.polynomial is not None:
                    raise InputError(ident.spec.path, f"the {e.name} effect varies gait2d's constant moment arms; "
                                                      f"{muscle.name} has an anatomical (polynomial) path")
                L0 = muscle.path.muscle_tendon_length_neutral
                # a template's leg is at the reference height: its lengths scale with the height factor
                L0, R0 = (L0, r0) if symbols is None else (symbols.factor * L0, symbols.factor * r0)
                lm, r = e.path(L0, R0, q, sym.effect(e.name, subject.id), mctx)
            a = e.activation(a, sym.effect(e.name, subject.id), mctx)
        outputs += [ca.SX(a), ca.SX(lm), ca.SX(task.direction * r[j_axis])]
        muscles.append(m)
    if any(o.numel() != 1 for o in outputs):
        raise ValueError(f"{task.value}: an effect's hook gave a non-scalar activation, length or moment")
    return outputs, muscles


def _row(values) -> ca.SX:
    return ca.horzcat(*[v if isinstance(v, ca.SX) else ca.SX(v) for v in values])


class _Once:
    """A value made on first call and kept (shared by the assemblies bound from one template, which
    threads of one worker may use at once: made under a lock, once)."""

    def __init__(self, make):
        self._make, self._value, self._lock = make, None, threading.Lock()

    def __call__(self):
        if self._make is not None:
            with self._lock:
                if self._make is not None:
                    self._value, self._make = self._make(), None
        return self._value


class _Derivatives:
    """The NLP's derivatives for nlpsol, each formed on first use: ``first()`` the gradient and the
    constraint Jacobian, ``hessian()`` the Lagrangian Hessian (which a limited-memory solver never needs)."""

    def __init__(self, first, hessian):
        self.first, self.hessian = _Once(first), _Once(hessian)

    def for_solver(self, options: dict) -> dict:
        exact = str(options.get("hessian_approximation", "exact")).lower() != "limited-memory"
        return {**self.first(), **({"hess_lag": self.hessian()} if exact else {})}


def _pair_element(fn: ca.Function, rows: tuple, shape) -> ca.Function:
    """One (data point, muscle) pair, ``y = [lce, a, lm, p, c]`` -> (its constraint rows, its moment ``c F``).

    The rows (:meth:`~myocal.isometric.operating_range.OperatingRange.rows`): the force balance ``g``
    (imposed = 0), its slope ``dg/dLce`` (held <= 0: the stable branch) and the PEE force in Fmax (held
    below the declared limit)."""
    y = ca.SX.sym("y", 4 + len(HILL_PARAMETERS))
    residual, slope, force = fn(y[0], y[1], y[2], y[3:-1])
    values = {"force_balance": residual, "stable_branch": slope,
              "passive_force": ("passive_force" in rows) and hill.fiber_force(y[0], 0, 0, hill.unpack(y[3:-1]),
                                                                              shape, parallel_elastic=True)}
    return ca.Function("pair", [y], [ca.vertcat(*[values[r] for r in rows]), y[-1] * force])


def _nlp_derivatives(nlp: dict, pairs: LiftedElements, J_moment, error, w, mask, extra, prior, pair_point,
                     data: list, order: list) -> _Derivatives:
    """The NLP's gradient, constraint Jacobian and exact Lagrangian Hessian for Ipopt, formed from the
    pairs' structure (:class:`~myocal.numerics.structured.LiftedElements`) instead of by CasADi's
    colouring of the whole graph (which grows with the square of the shared parameters' reach).

    With ``e = w (M - measured)``, ``f = 0.5 sum (mask e)^2 + prior`` and ``gamma = mask^2 w e``:
    ``grad f = J_M' gamma + grad prior``;  ``H = sigma J_M' diag(mask^2 w^2) J_M + sum_k d2 (lam_k g_k +
    sigma gamma_i(k) c_k F_k) + sigma sum_i gamma_i d2 extra_i + sigma d2 prior``.  ``order``: the rows of
    the elements' constraints (element by element) as the NLP lists them (row block by row block)."""
    x, p = nlp["x"], nlp["p"]
    gamma = mask**2 * w * error

    def first():
        grad_f = ca.densify(ca.mtimes(J_moment.T, gamma) + ca.gradient(prior, x))  # Ipopt's interface reads it dense
        return {"grad_f": ca.Function("nlp_grad_f", [x, p], [nlp["f"], grad_f], ["x", "p"], ["f", "grad_f_x"]),
                "jac_g": ca.Function("nlp_jac_g", [x, p], [nlp["g"], pairs.J_c[order, :]], ["x", "p"],
                                     ["g", "jac_g_x"])}

    def hessian():
        lam_f, lam_g = ca.SX.sym("lam_f"), ca.SX.sym("lam_g", pairs.count * pairs.n_c)
        gn = ca.mtimes(J_moment.T, ca.mtimes(ca.diag(mask**2 * w**2), J_moment))
        mu = lam_f * gamma[pair_point.tolist()]
        # the multipliers element by element (n_c x count), as the elements' rows are
        lam = ca.reshape(lam_g, pairs.count, pairs.n_c).T
        H = (lam_f * gn + pairs.hessian(lam, mu.T) + held_hessian(x, extra, lam_f * gamma, data)
             + lam_f * ca.hessian(prior, x)[0])
        return ca.Function("nlp_hess_l", [x, p, lam_f, lam_g], [ca.triu(H)], ["x", "p", "lam_f", "lam_g"],
                           ["triu_hess_gamma_x_x"])

    return _Derivatives(first, hessian)


def assemble(ident: Identification, template: bool = False) -> Assembly:
    """Build the NLP: decision variables ``[z; lce]``; its parameter is ``[mask; prior_weight; prior_mean_z]``
    (:func:`nlp_parameters`): ``mask`` multiplies each point's error (1 = fit it, 0 = hold it out), and the
    prior terms add ``0.5 sum (prior_weight (u - prior_mean_z))^2`` with ``u = z``, or ``u = ln z`` for a
    log-normal prior (``prior_log``).

    ``template=True`` (one subject): the subject's data (height, postures, moments, weights) are
    symbols appended to the NLP parameter, so that the same NLP and its solvers serve every subject
    measured in the same tasks (:func:`bind`); the assembly returned is the one bound to this subject.
    Effects' hooks then see no subject (``Context.subject`` is None) and the identification's joint
    ranges (``Identification.ranges`` for a subject of a larger fit).
    """
    symbols = None
    if template:
        if len(ident.subjects) != 1:
            raise ValueError("a template NLP is built for one subject")
        symbols = _DataSymbols(len(ident.subjects[0].data))
    sym = _Symbols(ident)
    pairs = _Pairs()
    for s_index, subject in enumerate(ident.subjects):
        _add_subject(pairs, ident, sym, s_index, subject, symbols)
    n_points, K = len(pairs.measured), len(pairs.columns)
    lce = ca.SX.sym("lce", K)
    P, a_row, lm_row = ca.horzcat(*pairs.columns), _row(pairs.a), _row(pairs.lm)
    options, limits = ident.spec.options, ident.spec.constraints
    fn = hill.isometric_function(options.force_length, options.parallel_elastic)
    rows = limits.rows(options.parallel_elastic)
    x = ca.vertcat(sym.z, lce)
    # every pair's moment coefficient (its moment arm, with the task's sign) and each point's extra moment
    coefficient, extra, pair_point = [0] * K, [0] * n_points, np.zeros(K, dtype=np.int64)
    for i, c, k in pairs.terms:
        if k is None:
            extra[i] = extra[i] + c
        else:
            coefficient[k], pair_point[k] = c, i
    pairs_ = LiftedElements(x, ca.vertcat(lce.T, a_row, lm_row, P, _row(coefficient)),
                            _pair_element(fn, rows, options.force_length), [] if symbols is None else [symbols.vector])
    # the NLP's constraints row block by row block (all force balances first): the equilibria keep the
    # pairs' order, which the analysis' implicit function theorem reads
    order = [k * len(rows) + r for r in range(len(rows)) for k in range(K)]
    g = pairs_.c[order]
    balances = pairs_.c[order[:K]]
    to_points = ca.DM(ca.Sparsity.triplet(n_points, K, pair_point.tolist(), list(range(K))), 1.0)
    extra = ca.vertcat(*[m if isinstance(m, ca.SX) else ca.SX(m) for m in extra])
    moment = ca.mtimes(to_points, pairs_.q) + extra
    measured, weights = np.array(pairs.measured), np.array(pairs.weights)
    w = ca.DM(weights) if symbols is None else symbols.weights
    error = w * (moment - (measured if symbols is None else symbols.measured))
    mask = ca.SX.sym("mask", n_points)
    prior_weight, prior_mean = ca.SX.sym("prior_weight", len(ident.free)), ca.SX.sym("prior_mean", len(ident.free))
    # log-normal priors act on ln z (= ln value - ln scale); whether a parameter has one is structure
    u = ca.vertcat(*[ca.log(sym.z[j]) if f.prior_log else sym.z[j] for j, f in enumerate(ident.free)])
    data = [] if symbols is None else [symbols.vector]
    prior = 0.5 * ca.sumsqr(prior_weight * (u - prior_mean))
    nlp = {"x": x, "f": 0.5 * ca.sumsqr(mask * error) + prior, "g": g,
           "p": ca.vertcat(mask, prior_weight, prior_mean, *data)}
    J_moment = ca.mtimes(to_points, pairs_.J_q) + ca.jacobian(extra, x)
    J_error = ca.mtimes(ca.diag(w), J_moment)
    functions = {
        "moment_fn": ca.Function("moments", [x, *data], [moment]),
        "error_fn": ca.Function("errors", [x, *data], [error]),
        "constraint_fn": ca.Function("equilibria", [x, *data], [balances]),
        "nlp_g_fn": ca.Function("constraints", [x, *data], [g]),
        "parameter_fn": ca.Function("pair_parameters", [sym.z, *data], [P]),
        "pair_inputs_fn": ca.Function("pair_inputs", [sym.z, *data], [a_row, lm_row, P]),
        "jacobian_fns": (ca.Function("jerr", [x, *data], [J_error]),
                         ca.Function("jg", [x, *data], [pairs_.J_c[order[:K], :]])),
        # formed when a solver is first made (a score test needs only the analysis' Jacobians)
        "derivatives": _nlp_derivatives(nlp, pairs_, J_moment, error, w, mask, extra, prior, pair_point, data,
                                        order)}
    pair_active = np.array(pairs.active, dtype=bool)
    lbg, ubg = limits.constraint_bounds(pair_active, options.parallel_elastic)
    if symbols is not None:
        shell = Assembly(nlp=nlp, n_free=len(ident.free), n_lce=K, lbx=None, ubx=None, x0=None, measured=None,
                         weights=None, point_subject=None, pair_a=None, pair_lm=None, start_converged=False,
                         pair_muscle=np.array(pairs.muscle), pair_active=pair_active, lbg=lbg, ubg=ubg,
                         data=subject_data(ident, ident.subjects[0]),
                         structure=structure_key(ident), **functions)
        return bind(shell, ident)
    z0 = np.array([fr.start / fr.scale for fr in ident.free])
    a0, lm0, P0 = (np.asarray(v) for v in functions["pair_inputs_fn"](z0))
    eq = solve_isometric(fn, a0.ravel(), lm0.ravel(), P0)
    lbx, ubx = variable_bounds(ident, pair_active)
    return Assembly(
        nlp=nlp, n_free=len(ident.free), n_lce=K, lbx=lbx, ubx=ubx,
        x0=declared_start(z0, eq, lbx, ubx),
        point_subject=np.array(pairs.point_subject), measured=measured, weights=weights,
        pair_a=a0.ravel(), pair_lm=lm0.ravel(), start_converged=bool(eq.converged.all()),
        pair_muscle=np.array(pairs.muscle), pair_active=pair_active, lbg=lbg, ubg=ubg, **functions)


def variable_bounds(ident: Identification, pair_active: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``lbx, ubx`` of ``[z; lce]``: the free parameters' bounds (scaled) and each pair's operating range."""
    lo, hi = ident.spec.constraints.fiber_bounds(pair_active)
    return (np.concatenate([[fr.lower / fr.scale for fr in ident.free], lo]),
            np.concatenate([[fr.upper / fr.scale for fr in ident.free], hi]))


def _projected(fiber_length: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """Forward-solved start equilibria moved into their operating range (the nearest feasible length of
    each: Ipopt restores the force balance from there)."""
    return np.clip(fiber_length, lower, upper)


def declared_start(z0: np.ndarray, eq, lbx: np.ndarray, ubx: np.ndarray) -> np.ndarray:
    """``[z0; lce]`` of an assembly: the forward-solved equilibria (1 Lceopt where none was found) moved into
    their operating range."""
    n = len(z0)
    return np.concatenate([z0, _projected(np.where(eq.converged, eq.fiber_length, 1.0), lbx[n:], ubx[n:])])


class _Bound:
    """A template's function with the subject's data filled in: ``f(x) = template_f(x, data)``."""

    def __init__(self, function: ca.Function, data: np.ndarray):
        self.function, self.data = function, data

    def __call__(self, *args):
        return self.function(*args, self.data)


def bind(template: Assembly, ident: Identification) -> Assembly:
    """The assembly of ``ident`` (one subject, the template's tasks and free parameters) from a template
    built by ``assemble(..., template=True)``: the same NLP and solvers, the subject's data as its
    parameter, its own bounds and start."""
    if template.template is not None:
        template = template.template
    subject = ident.subjects[0]
    data = subject_data(ident, subject)
    if structure_key(ident) != template.structure:
        raise ValueError(f"subject {subject.id} was measured in other tasks (or has other free parameters) than "
                         "the template's")
    bound = {name: _Bound(getattr(template, name), data)
             for name in ("moment_fn", "error_fn", "constraint_fn", "parameter_fn", "pair_inputs_fn")}
    bound["nlp_g_fn"] = _Bound(template.nlp_g_fn, data)
    bound["jacobian_fns"] = tuple(_Bound(f, data) for f in template.jacobian_fns)
    z0 = np.array([fr.start / fr.scale for fr in ident.free])
    a0, lm0, P0 = (np.asarray(v) for v in bound["pair_inputs_fn"](z0))
    fn = hill.isometric_function(ident.spec.options.force_length, ident.spec.options.parallel_elastic)
    eq = solve_isometric(fn, a0.ravel(), lm0.ravel(), P0)
    lbx, ubx = variable_bounds(ident, template.pair_active)
    return Assembly(
        nlp=template.nlp, n_free=template.n_free, n_lce=template.n_lce, lbx=lbx, ubx=ubx,
        x0=declared_start(z0, eq, lbx, ubx),
        point_subject=np.zeros(len(subject.data), dtype=int), measured=np.asarray(subject.data.moment_Nm, float),
        weights=task_weights(subject, ident.spec.weighting, ident.spec), pair_a=a0.ravel(), pair_lm=lm0.ravel(),
        start_converged=bool(eq.converged.all()), pair_muscle=template.pair_muscle, data=data,
        pair_active=template.pair_active, lbg=template.lbg, ubg=template.ubg,
        solvers=template.solvers, template=template, derivatives=template.derivatives, **bound)


#: templates kept per process by :func:`compiled_from_template` (the oldest dropped beyond this)
MAX_TEMPLATES = 64


def structure_key(ident: Identification) -> tuple:
    """What a template NLP of a one-subject identification depends on besides the subject's data: the
    leg and model options, the tasks of its points in order, the free parameters' kind and scale, and
    the effects with the joint ranges their hooks see."""
    import hashlib

    subject = ident.subjects[0]
    leg = hashlib.sha256(repr((ident.leg, ident.spec.options, ident.spec.constraints)).encode()).hexdigest()
    effects = (tuple((type(e).__name__, e.name) for e in ident.effects), tuple(sorted(ident.joint_ranges().items()))) \
        if ident.effects else ()
    return (leg, tuple((type(t).__name__, t.value) for t in subject.data.tasks),
            tuple((f.effect, f.name, f.muscle, f.prior_log, f.scale) for f in ident.free), effects)
