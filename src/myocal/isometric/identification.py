"""Parameter identification as one Ipopt NLP (simultaneous formulation).

Decision variables are the free parameters (scaled: value = scale x z) and every
equilibrium CE length (data point x muscle that carries force in that task); the
isometric force balance of each such muscle is an equality constraint, so there is
no nested root finding.  The objective is the weighted sum of squared moment
errors.  Its exact gradient, constraint Jacobian and Lagrangian Hessian are formed once per
(data point, muscle) pair type and chained through the cheap map from the fitted parameters to
each pair's inputs (:class:`~myocal.numerics.structured.LiftedElements`): linear in the number of
pairs, where CasADi's colouring of the whole graph grew with the square of the shared
parameters' reach (equal to CasADi's own derivatives to rounding; ``tests/test_identification.py``).

After the solve, the Gauss--Newton approximation ``cov = s^2 (J^T J)^-1`` of the
parameter covariance uses the total derivative of the residuals with respect to the
parameters, the equilibrium lengths eliminated by the implicit function theorem
(``dLce/dtheta = -(dg/dLce)^-1 dg/dtheta``).  Parameters at a bound are left out
of it and flagged: the data do not determine them.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field, replace

import casadi as ca
import numpy as np

from ..body.leg import Leg, Task
from ..body.parameter_sets import parameter_set
from ..errors import ConvergenceError, InputError
from ..muscle import hill
from ..muscle.hill import HILL_PARAMETERS
from ..numerics.equilibrium import solve_isometric
from ..numerics.ipopt import single_threaded_blas
from ..numerics.parallel import parallel_map
from ..numerics.progress import progress
from ..numerics.structured import LiftedElements, held_hessian
from . import operating_range
from .operating_range import OperatingRange
from .effects import Context
from .problem import STRENGTH_SCALE, ProblemSpec, is_positive, line_of, validate_against_leg
from .subjects import Subject, load_subjects
from .uncertainty import CHI2_95, Information, Profile, information, profile_side

#: Parameters with the dimension of length: scaled with the subject's height.
LENGTH_PARAMETERS = ("optimal_fiber_length", "tendon_slack_length")
#: Ipopt options unless the problem says otherwise.
#: MUMPS with the QAMD ordering, which sets dense rows and columns (the shared parameters) aside: the
#: same iterates on the shipped fit, half the solve time at 256 subjects (11.7 s against 19.6 s)
DEFAULT_IPOPT = {"tol": 1e-10, "max_iter": 1000, "print_level": 5, "sb": "yes", "print_frequency_iter": 1,
                 "mumps_pivot_order": 6}


@dataclass(frozen=True)
class FreeParameter:
    """One decision variable of the NLP (physical value = scale x z)."""

    name: str  #: a Hill parameter or ``strength_scale``
    muscle: str | None
    subject: str | None  #: None: shared by all subjects
    start: float
    lower: float
    upper: float
    scale: float
    effect: str | None = None  #: the candidate effect this parameter belongs to
    unit: str = ""  #: unit of an effect parameter (muscle parameters: HILL_PARAMETER_UNITS)
    prior_mean: float | None = None  #: Gaussian prior (MAP estimation), physical units; None: no prior
    prior_sd: float | None = None
    prior_source: str | None = None  #: where the prior mean comes from ("published", "start", "declared", "population")
    #: a log-normal prior: ``prior_mean`` and ``prior_sd`` are the mean and SD of ``ln(value)``
    prior_log: bool = False

    @property
    def has_prior(self) -> bool:
        return self.prior_sd is not None

    def prior_precision_z(self, value: float) -> float:
        """The prior's Gauss--Newton information on ``z = value / scale``: ``(scale / sd)^2``, or for a
        log-normal prior ``(scale / (value sd))^2`` (the curvature of ``0.5 ((ln value - mean) / sd)^2``
        without its residual term)."""
        if not self.has_prior:
            return 0.0
        if self.prior_log:
            return (self.scale / (max(abs(value), 1e-300) * self.prior_sd)) ** 2
        return (self.scale / self.prior_sd) ** 2

    @property
    def label(self) -> str:
        if self.effect:
            return f"{self.effect}.{self.name}" + (f"[{self.subject}]" if self.subject else "")
        where = [w for w in (self.muscle, self.subject) if w]
        return f"{self.name}[{', '.join(where)}]" if where else self.name


@dataclass
class Identification:
    """A problem with its leg and subjects resolved, ready to be assembled and solved."""

    spec: ProblemSpec
    leg: Leg  #: the parameter set at the reference height: fixed values and start values
    subjects: list[Subject]
    free: list[FreeParameter]
    effects: list = field(default_factory=list)  #: candidate effects added to the model
    #: the joint ranges the effects' hooks see, per joint (lo, hi), rad; None: those of ``subjects``' data
    #: (a one-subject NLP of a larger fit sees the fit's: :mod:`myocal.isometric.mapped`)
    ranges: dict | None = None
    #: what resolving the problem found odd, for the terminal and the result (``{code, file, message}``)
    warnings: list = field(default_factory=list)
    #: the assembled NLP and its solvers, built once and reused by every solve of this
    #: identification (starts, folds, warm refits); a ``replace``d copy starts empty
    _cache: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def with_effect(self, effect, start_values: dict | None = None) -> "Identification":
        """A copy with ``effect`` added; its parameters start neutral; ``start_values`` by label.

        The same request returns the same object (and so its assembled NLP): the loop's
        score test and refit of a candidate share one build.
        """
        start_values = start_values or {}
        key = ("with_effect", type(effect), effect.name, tuple(sorted(start_values.items())))
        if key not in self._cache:
            self._cache[key] = self._extended(effect, start_values)
        return self._cache[key]

    def forget_extensions(self, keep=None) -> None:
        """Drop the remembered ``with_effect`` copies (and their NLPs), except ``keep``."""
        for key in [k for k, v in self._cache.items() if k[0] == "with_effect" and v is not keep]:
            del self._cache[key]

    def _extended(self, effect, start_values: dict) -> "Identification":
        free = []
        for f in self.free:
            v = start_values.get(f.label, f.start)
            free.append(replace(f, start=float(np.clip(v, f.lower, f.upper))))
        for ep in effect.parameters(self.leg):
            shared = f"{effect.name}.{ep.name}"
            for owner in ([s.id for s in self.subjects] if ep.per_subject else [None]):
                fp = FreeParameter(ep.name, ep.muscle, owner, ep.neutral, ep.lower, ep.upper, ep.scale, effect.name,
                                   ep.unit)
                # a per-subject parameter starts from its own value, else from the shared one
                start = start_values.get(fp.label, start_values.get(shared, ep.neutral))
                free.append(replace(fp, start=float(start)))
        return replace(self, free=free, effects=list(self.effects) + [effect])

    def joint_ranges(self) -> dict:
        """Per joint, the (min, max) joint angle over all data points, rad (or the ranges given)."""
        if self.ranges is not None:
            return dict(self.ranges)
        q = np.vstack([s.data.postures_rad for s in self.subjects])
        return {j: (float(q[:, i].min()), float(q[:, i].max())) for i, j in enumerate(("hip", "knee", "ankle"))}


def _muscles_of(spec_muscles, leg):
    return leg.muscle_names if spec_muscles == ("all",) else spec_muscles


def _bounds(spec: ProblemSpec, text: str, p, muscle, nominal: float) -> tuple[float, float, float]:
    """Start, lower and upper bound of one free parameter, checked against its physics."""
    where = f"[parameters.{p.name}]" + (f" ({muscle})" if muscle else "")
    start = p.start if p.start is not None else nominal
    positive = is_positive(p.name)
    lower = p.lower if p.lower is not None else (
        start * p.relative_lower if p.relative_lower is not None else (1e-3 * start if positive else -np.inf))
    upper = p.upper if p.upper is not None else (start * p.relative_upper if p.relative_upper is not None else np.inf)
    if positive and (start <= 0 or lower <= 0):
        raise InputError(spec.path, f"{where}: {p.name} must stay positive, but the start is {start:g} and the lower "
                                    f"bound {lower:g}; give a positive lower bound (e.g. {abs(start) * 0.1:g})",
                         line=line_of(text, p.name))
    if lower > upper:
        raise InputError(spec.path, f"{where}: the lower bound {lower:g} is above the upper bound {upper:g}",
                         line=line_of(text, p.name))
    if not lower < upper:
        raise InputError(spec.path, f"{where}: lower = upper = {lower:g} leaves nothing to fit; fix the parameter "
                                    "instead (leave it out of [parameters], or set it in the leg file)",
                         line=line_of(text, p.name))
    if not lower <= start <= upper and min(abs(start - lower), abs(start - upper)) <= 1e-6 * (upper - lower):
        # a value a fit left at its bound (Ipopt stops within ~1e-8 of it): the same bound
        start = min(max(start, lower), upper)
    if not lower <= start <= upper:
        raise InputError(spec.path, f"{where}: bounds {lower:g}..{upper:g} exclude the start value {start:g}",
                         line=line_of(text, p.name))
    if p.scale is not None and start != 0 and not 1e-3 <= p.scale / abs(start) <= 1e3:
        raise InputError(spec.path, f"{where}: scale = {p.scale:g} is {p.scale / abs(start):.2g} x the start value "
                                    f"{start:g}; the NLP's variable is value / scale, so a scale this far from the "
                                    "value makes Ipopt's steps and tolerances meaningless for it (give a scale within "
                                    "1e-3..1e3 x the value, or leave it out: the start value)",
                         line=line_of(text, "scale", f"parameters.{p.name}") or line_of(text, p.name))
    limits = (0.0, 100.0) if p.name == STRENGTH_SCALE else hill.MODEL.parameter(p.name).limits
    if limits is not None and (lower < limits[0] or upper > limits[1]):
        raise InputError(spec.path, f"{where}: bounds {lower:g}..{upper:g} reach outside the physical range "
                                    f"{limits[0]:g}..{limits[1]:g} of {p.name}", line=line_of(text, p.name))
    return float(start), float(lower), float(upper)


def _prior(spec: ProblemSpec, text: str, p, muscle, start: float, published: Leg) -> dict:
    """Prior mean, SD and source of one free parameter (empty without a prior)."""
    if p.prior is None:
        return {}
    centre, mean, sd, rel = p.prior
    line = line_of(text, "prior", f"parameters.{p.name}")
    where = f"[parameters.{p.name}]" + (f" ({muscle})" if muscle else "")
    if centre == "published":
        if muscle is None:
            raise InputError(spec.path, f"{where}: the published set has no {p.name}; give prior = {{mean = ..., "
                                        "sd = ...}", line=line)
        if muscle not in published.muscle_names:
            raise InputError(spec.path, f"{where}: the published set has no muscle {muscle!r} (it has "
                                        f"{', '.join(published.muscle_names)}); give prior = {{mean = ..., sd = ...}}",
                             line=line)
        mean = getattr(published.muscles[published.index(muscle)].parameters, p.name)
    elif centre == "start":
        mean = start
    sd = sd if sd is not None else rel * abs(mean)
    from .problem import MAX_PRIOR_RELATIVE_SD

    if mean != 0 and sd > MAX_PRIOR_RELATIVE_SD * abs(mean):
        raise InputError(spec.path, f"{where}: a prior SD of {sd:g} is {sd / abs(mean):.3g} x its mean {mean:g}: a "
                                    "prior that wide carries no information (or spreads over the sign); give an SD "
                                    f"of at most {MAX_PRIOR_RELATIVE_SD:g} x the mean, or leave the prior out",
                         line=line)
    if not sd > 0:
        raise InputError(spec.path, f"{where}: the prior mean is 0, so a relative prior SD is 0 too; give an absolute "
                                    "sd", line=line)
    limits = (0.0, 100.0) if p.name == STRENGTH_SCALE else hill.MODEL.parameter(p.name).limits
    if (is_positive(p.name) and mean <= 0) or (limits is not None and not limits[0] <= mean <= limits[1]):
        raise InputError(spec.path, f"{where}: prior mean {mean:g} lies outside the physical range of {p.name}"
                                    + (f" ({limits[0]:g}..{limits[1]:g})" if limits else " (it must be positive)"),
                         line=line)
    return {"prior_mean": float(mean), "prior_sd": float(sd), "prior_source": "declared" if centre == "value" else centre}


def resolve(spec: ProblemSpec, subject_paths=None) -> Identification:
    """Load the parameter set and subjects of ``spec`` and expand its free parameters."""
    _, leg = parameter_set(spec.parameter_set)
    published = parameter_set("published")[1] if any(p.prior and p.prior[0] == "published"
                                                      for p in spec.parameters) else None
    paths = subject_paths if subject_paths else spec.subject_folders
    if not paths:
        raise InputError(spec.path, "no subjects: give [subjects] folders or --subjects")
    subjects = load_subjects(paths)
    ids = [s.id for s in subjects]
    validate_against_leg(spec, leg, ids)
    text = spec.path.read_text(encoding="utf-8-sig")
    free: list[FreeParameter] = []
    for p in spec.parameters:
        owners = [None] if p.sharing == "shared" else [s for s in ids if s != p.reference_subject]
        muscles = [None] if p.name == STRENGTH_SCALE else list(_muscles_of(p.muscles, leg))
        for muscle in muscles:
            nominal = 1.0 if muscle is None else getattr(leg.muscles[leg.index(muscle)].parameters, p.name)
            start, lower, upper = _bounds(spec, text, p, muscle, nominal)
            scale = p.scale if p.scale is not None else (abs(start) if start != 0 else 1.0)
            prior = _prior(spec, text, p, muscle, start, published)
            if prior and not lower <= prior["prior_mean"] <= upper:
                raise InputError(spec.path, f"[parameters.{p.name}]" + (f" ({muscle})" if muscle else "")
                                 + f": prior mean {prior['prior_mean']:g} lies outside the bounds {lower:g}..{upper:g}; "
                                   "a prior the bounds exclude cannot be right", line=line_of(text, "prior",
                                                                                             f"parameters.{p.name}"))
            free += [FreeParameter(p.name, muscle, owner, start, lower, upper, float(scale), **prior) for owner in owners]
    labels = [f.label for f in free]
    if len(set(labels)) != len(labels):
        raise InputError(spec.path, "a parameter is declared free twice")
    n_points = sum(len(s.data) for s in subjects)
    passive = [s.id for s in subjects if any(t.passive for t in s.data.tasks)]
    if passive and not spec.options.parallel_elastic:
        raise InputError(spec.path, f"subjects {', '.join(passive)} have passive moments (passive.csv), which only "
                                    "the PEE can produce: set [model] parallel_elastic = true, or leave those "
                                    "subjects out", line=line_of(text, "parallel_elastic", "model"))
    if not free:
        raise InputError(spec.path, "no free parameters: nothing to identify (declare [parameters.NAME] tables, or "
                                    "use `myocal moments` to predict with fixed parameters)")
    if n_points <= len(free):
        raise InputError(spec.path, f"{len(free)} free parameters but only {n_points} data points: the fit would be "
                                    "determined by its bounds, not by the data; free fewer parameters or add data")
    ident = Identification(spec, leg, subjects, free)
    ident.warnings = declared_noise_warnings(ident, text) + duplicate_data_warnings(subjects)
    return ident


def duplicate_data_warnings(subjects) -> list[dict]:
    """Subjects whose data are the same numbers (a folder copied under another id): they would count the
    same measurements twice, and every standard error would be too small by sqrt(2)."""
    import hashlib

    seen, out = {}, []
    for s in subjects:
        d = s.data
        key = hashlib.sha256(b"".join([np.ascontiguousarray(d.angles_deg).tobytes(), d.moment_Nm.tobytes(),
                                       "".join(t.value for t in d.tasks).encode()])).hexdigest()
        if key in seen:
            out.append({"code": "duplicate_subject_data", "file": str(s.path), "message":
                        f"subject {s.id} has the same data as {seen[key]} (every angle and moment): the same "
                        "measurements would count twice (a copied folder?); leave one out"})
        else:
            seen[key] = s.id
    return out


#: a declared noise SD below this fraction of a (subject, task) peak moment is no measurement's: a unit slip
#: (kN m for N m gives 1e-5..1e-6); torque dynamometers resolve about 0.1-1 N m on peaks of 30-300 N m
MIN_NOISE_PER_PEAK = 1e-4
#: below this fraction it is a warning (``noise_below_resolution``): finer than a dynamometer resolves
WARN_NOISE_PER_PEAK = 1e-3
#: above this multiple of the largest task peak a declared noise SD is no measurement's either
MAX_NOISE_PER_PEAK = 10.0


def declared_noise_warnings(ident: Identification, text: str) -> list[dict]:
    """The declared noise SD against the data's own scale, before anything is solved.

    An SD below :data:`MIN_NOISE_PER_PEAK` of a (subject, task) peak, or above
    :data:`MAX_NOISE_PER_PEAK` times every subject's largest moment, is refused (an InputError at the
    declaring line); one below :data:`WARN_NOISE_PER_PEAK` is a warning (``noise_below_resolution``), and
    so is one above a task's peak (``noise_above_signal``: noise larger than the signal), since every
    interval then comes from a noise the data cannot show."""
    spec = ident.spec
    if not spec.noise_declared:
        return []
    key = ("noise_sd_Nm" if spec.noise_sd_Nm is not None else "noise_sd_relative" if spec.noise_sd_relative is not None
           else "noise_sd_from_data")
    line = line_of(text, key, "objective")
    low, above, smallest_over_largest = None, [], np.inf
    for subject in ident.subjects:
        sd, data = noise_sd_Nm(subject, spec), subject.data
        smallest_over_largest = min(smallest_over_largest, float(sd.min() / np.abs(data.moment_Nm).max()))
        for task in data.task_set:
            idx = np.array([t is task for t in data.tasks])
            peak = float(np.abs(data.moment_Nm[idx]).max())
            ratio = sd[idx] / peak
            k = int(np.argmin(ratio))
            if low is None or ratio[k] < low[0]:
                low = (float(ratio[k]), float(sd[idx][k]), peak, subject.id, task.value)
            if ratio.max() > 1:
                above.append(f"{subject.id} {task.value} (peak {peak:.3g} N m, SD up to {float(sd[idx].max()):.3g})")
    if low is not None and low[0] < MIN_NOISE_PER_PEAK:
        raise InputError(spec.path, f"[objective] {key}: a noise SD of {low[1]:.3g} N m is {low[0]:.2g} of the peak "
                         f"moment of {low[3]} {low[4]} ({low[2]:.4g} N m); a measured moment scatters by 0.1-20 % of "
                         f"its peak (at least {MIN_NOISE_PER_PEAK:g} x): a unit slip (kN m for N m)?", line=line)
    if smallest_over_largest > MAX_NOISE_PER_PEAK:
        raise InputError(spec.path, f"[objective] {key}: the declared noise SD is more than {MAX_NOISE_PER_PEAK:g} x "
                         "every subject's largest moment: no measurement scatters by that much (a unit slip, or "
                         "a variance for an SD?)", line=line)
    warnings = []
    if low is not None and low[0] < WARN_NOISE_PER_PEAK:
        warnings.append({"code": "noise_below_resolution", "file": str(spec.path), "message":
                         f"the declared noise ({key}) of {low[1]:.3g} N m is {low[0]:.2g} of the peak moment of "
                         f"{low[3]} {low[4]} ({low[2]:.4g} N m), finer than a dynamometer resolves (about "
                         f"{WARN_NOISE_PER_PEAK:g} of the peak): the intervals from it are too narrow unless it is right"})
    if not above:
        return warnings
    return warnings + [{"code": "noise_above_signal", "file": str(spec.path), "message":
             f"the declared noise ({key}) is larger than the peak moment of {len(above)} (subject, task) curve(s): "
             f"{'; '.join(above[:4])}{' ...' if len(above) > 4 else ''}; noise larger than the signal: the standard "
             "errors and intervals come from a scatter these data cannot show"}]


def noise_sd_Nm(subject: Subject, spec: ProblemSpec) -> np.ndarray:
    """The declared measurement noise SD of every data point of ``subject``, N m.

    ``sqrt(noise_sd_Nm^2 + (noise_sd_relative x peak)^2 + moment_sd_Nm^2)``, the peak being
    the largest measured moment of the point's (subject, task) and ``moment_sd_Nm`` the
    data file's column (with ``noise_sd_from_data``); zero where nothing is declared.
    """
    data = subject.data
    from_data = np.zeros(len(data))
    if spec.noise_sd_from_data:
        if data.moment_sd_Nm is None:
            name = "passive.csv" if all(t.passive for t in data.tasks) else "isometric.csv"
            raise InputError(subject.path / name, "the problem takes the noise from the data "
                             "([objective] noise_sd_from_data = true), but this file has no moment_sd_Nm column",
                             line=1)
        from_data = data.moment_sd_Nm
        if np.isnan(from_data).any():
            without = [t for t, sd in zip(data.tasks, from_data) if np.isnan(sd)]
            name = "passive.csv" if without[0].passive else "isometric.csv"
            raise InputError(subject.path / name, "the problem takes the noise from the data ([objective] "
                             "noise_sd_from_data = true), but this file has no moment_sd_Nm column", line=1)
    absolute = np.full(len(data), spec.noise_sd_Nm or 0.0)
    relative = np.zeros(len(data))
    if spec.noise_sd_relative:
        for task in data.task_set:
            idx = np.array([t is task for t in data.tasks])
            relative[idx] = spec.noise_sd_relative * max(np.abs(data.moment_Nm[idx]).max(), 1e-6)
    return np.sqrt(absolute ** 2 + relative ** 2 + from_data ** 2)


def task_weights(subject: Subject, weighting: str, spec: ProblemSpec | None = None) -> np.ndarray:
    """Per-point weights of the squared moment errors.

    ``task_peak``: each (subject, task) contributes the mean of its squared errors
    relative to its peak measured moment, so weak tasks count as much as strong ones.
    ``none``: plain errors in N m.  ``noise``: errors divided by the declared noise SD
    (:func:`noise_sd_Nm`), so the cost is half the chi-square of the fit.
    """
    data = subject.data
    w = np.ones(len(data))
    if weighting == "task_peak":
        for task in data.task_set:
            idx = np.array([t is task for t in data.tasks])
            peak = max(np.abs(data.moment_Nm[idx]).max(), 1e-6)
            w[idx] = 1.0 / (peak * np.sqrt(idx.sum()))
    elif weighting == "noise":
        w = 1.0 / noise_sd_Nm(subject, spec)
    return w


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


def compiled_from_template(ident: Identification, templates: dict) -> Assembly:
    """The assembly of a one-subject identification, bound from the template of its structure in
    ``templates`` (built from this subject and added when there is none): a cohort's workers build the NLP
    and its solvers once and reuse them for every subject measured the same way."""
    key = structure_key(ident)
    template = templates.get(key)
    asm = assemble(ident, template=True) if template is None else bind(template, ident)
    templates[key] = asm.template
    while len(templates) > MAX_TEMPLATES:
        templates.pop(next(iter(templates)))
    ident._cache.clear()
    ident._cache.update(assembly=asm, fingerprint=_fingerprint(ident))
    return asm


def _fingerprint(ident: Identification) -> tuple:
    """What the assembled NLP depends on: a change (the object mutated) rebuilds it."""
    spec = ident.spec
    ranges = None if ident.ranges is None else tuple(sorted(ident.ranges.items()))
    return (tuple(ident.free), tuple(id(e) for e in ident.effects), tuple(id(s) for s in ident.subjects), ranges,
            id(ident.leg), spec.options, spec.constraints, spec.weighting, spec.noise_sd_Nm, spec.noise_sd_relative,
            spec.noise_sd_from_data,
            repr(sorted(spec.ipopt.items())), spec.starts, spec.seed)


def compiled(ident: Identification) -> Assembly:
    """The identification's NLP, assembled on first use and kept with it (rebuilt if it was changed since)."""
    fingerprint, cache = _fingerprint(ident), ident._cache
    if "fingerprint" in cache and cache["fingerprint"] != fingerprint:
        cache.clear()  # changed since: its solvers and remembered extensions are stale too
    if cache.get("fingerprint") != fingerprint:
        from . import mapped  # (imports this module)

        cache["assembly"] = mapped.assemble_mapped(ident) if mapped.applies(ident) else assemble(ident)
        cache["fingerprint"] = fingerprint
    return cache["assembly"]


def _solver(ident: Identification, asm: Assembly, options: dict):
    """An Ipopt solver of the NLP for these options, created once per assembly (and so per
    identification, or per template for the assemblies bound from one)."""
    key = tuple(sorted((k, repr(v)) for k, v in options.items()))
    if key not in asm.solvers:
        single_threaded_blas()
        # every solver of the NLP (other Ipopt options: warm starts, a tighter tolerance) takes the
        # derivatives formed once from its structure; a limited-memory one takes no Hessian
        derivatives = asm.derivatives.for_solver(options)
        # no gradient of the Lagrangian in x and p: it serves only lam_p, which nothing here reads, and its
        # reverse sweep over the whole graph was most of the solver's creation (1.5 s of 1.7 s at 64 subjects)
        asm.solvers[key] = ca.nlpsol("identification", "ipopt", asm.nlp,
                                     {"ipopt": options, "print_time": False, "no_nlp_grad": True,
                                      "calc_lam_p": False, **derivatives})
    return asm.solvers[key]


def equilibrium_start(ident: Identification, asm: Assembly, z, projected: bool = False) -> np.ndarray | None:
    """``[z; lce]`` with every equilibrium solved by the forward solver, or None if one fails; ``projected``:
    each length moved into its operating range (a start for the NLP, no longer the forward model's)."""
    fn = hill.isometric_function(ident.spec.options.force_length, ident.spec.options.parallel_elastic)
    a, lm, P = (np.asarray(v) for v in asm.pair_inputs_fn(z))
    eq = solve_isometric(fn, a.ravel(), lm.ravel(), P)
    if not eq.converged.all():
        return None
    n = asm.n_free
    return np.concatenate([z, _projected(eq.fiber_length, asm.lbx[n:], asm.ubx[n:]) if projected else eq.fiber_length])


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
    options = dict(DEFAULT_IPOPT)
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


def _run_starts(ident: Identification, asm: Assembly, solver, points, p, verbose: bool, workers=None,
                meanwhile=None, timing=None, options: dict | None = None):
    """Solve from every start (in parallel processes unless ``verbose``: Ipopt's tables would
    interleave); the record of each, and the best ``(converged, entry, x)``.  A start point
    :data:`CONTINUATION` is the range continuation (:func:`_continuation`)."""
    points = list(points)
    feasible = [k for k, x0 in enumerate(points) if x0 is not None]

    def one(i):
        k = feasible[i]
        if verbose and ident.spec.starts > 1:
            print(f"--- start {k + 1} of {ident.spec.starts} ---", flush=True)
        if isinstance(points[k], str):
            return _continuation(ident, asm, p, options or {})
        sol = solver(x0=points[k], lbx=asm.lbx, ubx=asm.ubx, lbg=asm.lbg, ubg=asm.ubg, p=p)
        stats = solver.stats()
        return (str(stats.get("return_status", "unknown")), float(sol["f"]), int(stats.get("iter_count", -1)),
                np.asarray(sol["x"]).ravel())

    best_cost = []

    def tick(i, value):
        if value[0] in CONVERGED:
            best_cost.append(value[1])
        bar.update(1, best=f"{min(best_cost):.6g}" if best_cost else "-")

    with progress(len(feasible) if len(feasible) > 1 and not verbose else 0, "starts", "start") as bar:
        solved = dict(zip(feasible, parallel_map(one, len(feasible), 1 if verbose else workers, meanwhile, timing,
                                                 on_result=tick if bar.shown else None)))
    starts, best = [], None
    for k in range(len(points)):
        if k not in solved:
            starts.append({"start": k, "status": "no equilibrium at the start point", "cost": None, "iterations": 0})
            continue
        status, cost, iterations, x = solved[k]
        entry = {"start": k, "status": status, "cost": cost, "iterations": iterations}
        if isinstance(points[k], str):
            entry["method"] = "range continuation from the extrapolating fit"
        starts.append(entry)
        ok = status in CONVERGED
        # Prefer converged starts (to Ipopt's tol or its acceptable level); among them the lowest cost (the
        # NLP is not convex): an acceptable start better than every fully converged one is the result, with
        # its status, never dropped for a worse one
        if best is None or (ok and (not best[0] or entry["cost"] < best[1]["cost"])):
            best = (ok, entry, x)
    if best is None:
        raise ConvergenceError("no start point had an isometric equilibrium")
    # the converged starts by cost: where the best one's equilibria are not the forward solver's, the next
    ranked = sorted(((entry, solved[entry["start"]][3]) for entry in starts
                     if entry["status"] in CONVERGED), key=lambda t: t[0]["cost"])
    return starts, best, ranked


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
    does not depend on it.  ``meanwhile()`` is called while they run (see
    :func:`myocal.numerics.parallel.parallel_map`).  ``noise_variance``: the ``s^2`` of the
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
    starts, (success, best_entry, x), ranked = _run_starts(ident, asm, solver, points, p, verbose, workers,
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
        ident=ident, success=success, status=status, iterations=sum(s["iterations"] for s in starts),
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
        ipopt_options=options, starts=starts, best_start=best_entry["start"], x=x, assembly=asm, mask=mask)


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


def solve_each(ident: Identification, runs: list[dict], workers: int | None = None, meanwhile=None) -> list[FitResult]:
    """``[solve(ident, verbose=False, **run) for run in runs]`` in parallel worker processes.

    Each run is a warm solve (its ``x0`` given; ``mask``, ``analyse``, ``ipopt_options``
    optional).  The NLP and its solvers are built here first, so the workers share them
    instead of each building its own.  ``meanwhile()`` runs in
    this process while the workers solve (:func:`~myocal.numerics.parallel.parallel_map`).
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


__all__ = ["FreeParameter", "Identification", "resolve", "assemble", "compiled", "solve", "solve_each",
           "profile_likelihood", "nlp_parameters", "noise_sd_Nm", "FitResult"]
