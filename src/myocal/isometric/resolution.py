"""Resolution of an identification problem: its free parameters, their bounds and priors, the subjects and
their weights (:func:`resolve`), and the checks of the declared noise and of duplicated data.

The problem file says what is free (:mod:`myocal.isometric.problem`); this module turns it into
:class:`Identification`, the numbers the NLP is built from (:mod:`myocal.isometric.assembly`).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from ..body.leg import Leg
from ..body.parameter_sets import parameter_set
from ..errors import InputError
from .problem import STRENGTH_SCALE, ProblemSpec, is_positive, line_of, physical_limits, validate_against_leg
from .subjects import Subject, load_subjects


#: Parameters with the dimension of length: scaled with the subject's height.
LENGTH_PARAMETERS = ("optimal_fiber_length", "tendon_slack_length")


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
    limits = physical_limits(p.name)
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
    limits = physical_limits(p.name)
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
