"""Problem files (``problems/*.toml``): everything a parameter identification needs.

A problem declares the model (parameter set, force--length shape, PEE on/off), the
subjects, which parameters are free (per muscle; shared by all subjects or per
subject) with their start values, bounds and scaling, which are fixed from
morphology (the hybrid approach), the objective weighting and Ipopt options::

    [problem]
    name = "width_slack"
    description = "..."

    [model]
    parameters = "theoretical"      # published | theoretical | path to a leg TOML
    force_length = "gaussian"       # gaussian | parabola
    parallel_elastic = false

    [subjects]
    folders = ["../subjects"]       # relative to this file

    [fixed]                         # a declaration, checked and recorded in fit.json (model.
    from_morphology = ["optimal_fiber_length", "max_isometric_force"]   # fixed_from_morphology):
                                    # these keep the parameter set's morphology-based values
                                    # (Lceopt = 2.76 um x n, Fmax = sigma x PCSA) and may not be
                                    # declared free; every parameter not listed under
                                    # [parameters] is fixed at the parameter set's value anyway

    [parameters.fiber_width]
    muscles = "all"                 # or a list of muscle names
    sharing = "shared"              # shared | per_subject | personal (myocal cohort: population prior)
    lower = 0.2
    upper = 3.0

    [parameters.tendon_slack_length]
    muscles = "all"
    relative_lower = 0.7            # bounds relative to the start value
    relative_upper = 1.3

    [parameters.strength_scale]     # one factor on every Fmax of a subject
    sharing = "per_subject"
    lower = 0.1
    upper = 5.0

    [objective]
    weighting = "task_peak"         # task_peak | none (no noise declared)
    # or declare the measurement noise: the errors are then divided by it (maximum
    # likelihood), and standard errors and intervals use it instead of the residual
    # noise_sd_Nm = 2.0             # one SD for every point, N m
    # noise_sd_relative = 0.05      # SD = 0.05 x the (subject, task) peak moment
    # noise_sd_from_data = true     # each point's moment_sd_Nm column of isometric.csv
                                    # (several given: added in quadrature)

    [parameters.fiber_width]        # a prior makes the fit a MAP estimate:
    prior = {mean = 0.5, sd = 0.2}  # a Gaussian penalty ((value - mean) / sd)^2 / 2; or
    # prior = {mean = 0.5, relative_sd = 0.3}
    # prior = "published"           # mean from the published parameter set (or "start":
    # prior_relative_sd = 0.3       # the start value), sd = prior_relative_sd x mean

    [constraints]                   # the physiological operating range (myocal.isometric.operating_range)
    active_fiber_length = [0.5, 1.8]   # Lce / Lceopt of every active (data point, muscle) pair
    passive_fiber_length = [0.5, 2.0]  # of every pair carrying passive force only
    max_passive_force = 1.0         # PEE force of any pair, Fmax; each may be "none" (extrapolate)

    [multistart]                    # the NLP is not convex: solve from several starts
    starts = 8                      # the declared start + 7 seeded random ones in the bounds
    seed = 0

    [ipopt]
    tol = 1e-10

    [cohort]                        # myocal cohort only (parameters with sharing = "personal")
    population_subjects = 30        # the population stage on a seeded sample (or a list of ids;
                                    # default: every subject)
    rounds = 10                     # hierarchical rounds re-estimating the population prior
    tolerance = 0.01                # settled: no population mean or SD moves > 0.01 x its SD
    initial_spread = 0.2            # population SD of the first round (log scale)

Values are in SI units at the parameter set's reference height (1.80 m for the
gait2dc leg); lengths are scaled to each subject's height.  Everything not listed
under ``[parameters]`` is fixed at the parameter set's value.  Errors name the
file and the line of the offending key.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from ..body.leg import Leg, ModelOptions
from ..errors import InputError
from ..fileio import finite_number, read_user_toml
from ..muscle import hill
from ..muscle.force_length import ForceLengthShape
from ..muscle.hill import HILL_PARAMETERS
from ..numerics.ipopt import ipopt_option_error
from .operating_range import OperatingRange

STRENGTH_SCALE = "strength_scale"
#: the values a strength scale (one factor on every Fmax of a subject, relative to the parameter set's
#: morphology) may take, in bounds, priors and populations alike: adults' strength relative to a
#: morphological model spans about 0.3..2, so beyond these only a slip is refused (a percentage for a
#: factor: 100; a scale of 0 is no muscle)
STRENGTH_SCALE_LIMITS = (0.05, 5.0)


def physical_limits(name: str) -> tuple[float, float] | None:
    """The physical range of a free parameter's values (None: any), the strength scale's included."""
    return STRENGTH_SCALE_LIMITS if name == STRENGTH_SCALE else hill.MODEL.parameter(name).limits

FREE_PARAMETER_NAMES = HILL_PARAMETERS + (STRENGTH_SCALE,)
WEIGHTINGS = ("task_peak", "none", "noise")  # "noise": implied by a declared noise
SHARINGS = ("shared", "per_subject", "personal")
_SECTIONS = {
    "problem": {"name", "description"},
    "model": {"parameters", "force_length", "parallel_elastic"},
    "subjects": {"folders"},
    "fixed": {"from_morphology"},
    "parameters": None,  # checked per parameter
    "objective": {"weighting", "noise_sd_Nm", "noise_sd_relative", "noise_sd_from_data"},
    "multistart": {"starts", "seed"},
    "cohort": {"population_subjects", "rounds", "tolerance", "initial_spread"},
    "constraints": {"active_fiber_length", "passive_fiber_length", "max_passive_force"},
    "ipopt": None,  # passed to Ipopt
}
_PARAMETER_KEYS = {"muscles", "sharing", "start", "lower", "upper", "relative_lower", "relative_upper", "scale",
                   "reference_subject", "prior", "prior_relative_sd"}
PRIOR_CENTRES = ("published", "start")


def is_positive(name: str) -> bool:
    """Must the parameter stay positive whatever the bounds say (the Hill record's ``positive``)?"""
    return name == STRENGTH_SCALE or hill.MODEL.parameter(name).positive


@dataclass(frozen=True)
class ParameterSpec:
    """A free parameter kind as declared in the problem file."""

    name: str
    muscles: tuple[str, ...]  #: empty for strength_scale
    #: "shared", "per_subject" (each subject its own, no prior) or "personal" (each subject its own; in
    #: ``myocal cohort`` with the population estimate and its spread as the prior, elsewhere as per_subject)
    sharing: str
    start: float | None  #: None: the parameter set's value
    lower: float | None
    upper: float | None
    relative_lower: float | None
    relative_upper: float | None
    scale: float | None  #: None: ``|start|`` (or 1 where start is 0)
    reference_subject: str | None = None
    #: None, or ``(centre, mean, sd, relative_sd)``: centre "value" (mean given), "published" or
    #: "start" (mean per muscle); exactly one of sd / relative_sd is set
    prior: tuple | None = None


@dataclass(frozen=True)
class CohortSettings:
    """The ``[cohort]`` table: how ``myocal cohort`` runs its population and personal stages."""

    #: None: every subject in the population stage; an int N: a seeded random sample of N of them
    #: (seed: ``[multistart] seed``); a tuple: those subject ids
    population_subjects: int | tuple | None = None
    rounds: int = 10  #: hierarchical rounds re-estimating the population prior (0: the first prior only)
    tolerance: float = 0.01  #: settled when no population mean or SD moves more than this x its SD
    #: the population SD of the first round: log-scale SD of positive parameters (about a relative
    #: SD), else a fraction of the population value
    initial_spread: float = 0.2


@dataclass
class ProblemSpec:
    """A validated problem file (subjects not yet loaded)."""

    path: Path
    name: str
    description: str
    parameter_set: str
    options: ModelOptions
    subject_folders: tuple[Path, ...]
    parameters: tuple[ParameterSpec, ...]
    from_morphology: tuple[str, ...]
    weighting: str
    ipopt: dict
    starts: int = 1
    seed: int = 0
    document: dict = field(repr=False, default_factory=dict)
    noise_sd_Nm: float | None = None  #: declared measurement noise, N m (None: estimated from the residual)
    noise_sd_relative: float | None = None  #: declared noise as a fraction of each (subject, task) peak
    noise_sd_from_data: bool = False  #: each point's moment_sd_Nm column of isometric.csv
    cohort: CohortSettings = field(default_factory=CohortSettings)
    #: the physiological operating range every pair is held in (``[constraints]``)
    constraints: OperatingRange = field(default_factory=OperatingRange)

    @property
    def noise_declared(self) -> bool:
        return self.noise_sd_Nm is not None or self.noise_sd_relative is not None or self.noise_sd_from_data

    def input_paths(self, subject_folders=None) -> list[Path]:
        """The files a run of this problem reads: itself, its (or the given) subject folders, a leg file;
        an output folder must not hold them nor lie inside them."""
        leg = [Path(self.parameter_set)] if Path(self.parameter_set).exists() else []
        return [self.path, *map(Path, subject_folders or self.subject_folders), *leg]


def line_of(text: str, key: str, section: str | None = None) -> int | None:
    """First line that defines ``key`` (inside ``[section]`` when given)."""
    in_section = section is None
    for i, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if line.startswith("["):
            header = line.strip("[] ")
            in_section = section is None or header == section or header.startswith(section + ".")
            if header == key or header.endswith("." + key):
                return i
            continue
        if in_section and (line.startswith(key + " ") or line.startswith(key + "=")):
            return i
    return None


#: largest relative prior SD accepted: beyond it a normal prior puts a sixth of its mass below zero
MAX_PRIOR_RELATIVE_SD = 1.0


class _Reader:
    """One problem file being read: its text and document, and errors that name its lines."""

    def __init__(self, path: Path):
        self.path = path
        self.doc, self.text = read_user_toml(path, "problem file")

    def fail(self, message, key=None, section=None):
        raise InputError(self.path, message, line=line_of(self.text, key, section) if key else None)

    def check_sections(self) -> None:
        for section, value in self.doc.items():
            if section not in _SECTIONS:
                self.fail(f"unknown section [{section}]; expected one of "
                          f"{', '.join('[' + s + ']' for s in _SECTIONS)}", section)
            if not isinstance(value, dict):
                self.fail(f"{section} must be a table", section)
            allowed = _SECTIONS[section]
            for key in value if allowed is not None else ():
                if key not in allowed:
                    self.fail(f"unknown key {key!r} in [{section}]; expected one of {', '.join(sorted(allowed))}",
                              key, section)

    def model(self) -> tuple[str, ModelOptions]:
        model = self.doc.get("model", {})
        parameter_set = model.get("parameters", "theoretical")
        if not isinstance(parameter_set, str):
            self.fail("model.parameters must be 'published', 'theoretical' or a path", "parameters", "model")
        if parameter_set not in ("published", "theoretical"):
            candidate = (self.path.parent / parameter_set).resolve()
            if not candidate.is_file():
                self.fail(f"model.parameters: no such leg file {candidate}", "parameters", "model")
            parameter_set = str(candidate)
        try:
            shape = ForceLengthShape(model.get("force_length", "gaussian"))
        except ValueError:
            self.fail(f"model.force_length must be one of {', '.join(s.value for s in ForceLengthShape)}",
                      "force_length", "model")
        pee = model.get("parallel_elastic", False)
        if not isinstance(pee, bool):
            self.fail("model.parallel_elastic must be true or false", "parallel_elastic", "model")
        if parameter_set not in ("published", "theoretical"):
            self._same_model_as_calibration(Path(parameter_set), shape, pee)
        return parameter_set, ModelOptions(shape, pee)

    def _same_model_as_calibration(self, fit_path: Path, shape, pee: bool) -> None:
        """A calibration (``parameters = "FIT.json"``) is a muscle model's parameters: its widths and slack
        lengths belong to the force-length shape and PEE setting they were fitted with; read under another
        they describe another muscle (a Gaussian width as a parabola's is a third narrower at half force)."""
        from ..fileio import read_user_json, read_user_toml

        if fit_path.suffix.lower() == ".json":
            fit = read_user_json(fit_path, "fit.json")
            model = fit.get("model") if isinstance(fit, dict) else None
        else:  # a leg file says so only when its parameters were fitted (`myocal params FIT.json --out`)
            model = read_user_toml(fit_path, "leg file")[0].get("model")
        if not isinstance(model, dict):
            return  # parameter_set() names what is wrong with it
        for key, mine, label in (("force_length", shape.value, "force-length shape"),
                                 ("parallel_elastic", pee, "parallel elastic element setting")):
            theirs = model.get(key)
            if theirs is not None and theirs != mine:
                shown = (lambda v: str(v).lower() if isinstance(v, bool) else repr(v))
                self.fail(f"[model] {key} = {shown(mine)}, but the calibration {fit_path.name} was fitted with "
                          f"{key} = {shown(theirs)}: its parameters belong to that {label} (under another they "
                          f"describe another muscle); declare {key} = {shown(theirs)}, or fit anew from "
                          + (f"its parameter set {model['parameter_set']!r}" if model.get("parameter_set") else
                             "the parameter set it was fitted on"), key if key in self.doc.get("model", {}) else
                          "parameters", "model")

    def _muscles(self, pname, entry, section) -> tuple[str, ...]:
        muscles = entry.get("muscles", "all" if pname != STRENGTH_SCALE else None)
        if pname == STRENGTH_SCALE:
            if muscles is not None:
                self.fail("strength_scale applies to all muscles of a subject; remove 'muscles'", "muscles", section)
            return ()
        if muscles == "all":
            return ("all",)
        if isinstance(muscles, list) and muscles and all(isinstance(m, str) for m in muscles):
            return tuple(muscles)
        self.fail(f"[{section}] muscles must be \"all\" or a list of muscle names", "muscles", section)

    def _numbers(self, entry, section) -> dict:
        numbers = {}
        for key in ("start", "lower", "upper", "relative_lower", "relative_upper", "scale"):
            value = entry.get(key)
            if value is not None and not finite_number(value):
                self.fail(f"[{section}] {key} must be a finite number", key, section)
            numbers[key] = None if value is None else float(value)
        if numbers["lower"] is not None and numbers["relative_lower"] is not None:
            self.fail(f"[{section}] give lower or relative_lower, not both", "relative_lower", section)
        if numbers["upper"] is not None and numbers["relative_upper"] is not None:
            self.fail(f"[{section}] give upper or relative_upper, not both", "relative_upper", section)
        if numbers["scale"] is not None and numbers["scale"] <= 0:
            self.fail(f"[{section}] scale must be positive", "scale", section)
        return numbers

    def parameter(self, pname, entry, morphology) -> ParameterSpec:
        section = f"parameters.{pname}"
        if pname not in FREE_PARAMETER_NAMES:
            self.fail(f"unknown parameter {pname!r}; expected one of {', '.join(FREE_PARAMETER_NAMES)}", pname)
        if not isinstance(entry, dict):
            self.fail(f"[{section}] must be a table", pname)
        if pname in morphology:
            self.fail(f"{pname} is both fixed from morphology and free", pname)
        for key in entry:
            if key not in _PARAMETER_KEYS:
                self.fail(f"unknown key {key!r} in [{section}]; expected one of {', '.join(sorted(_PARAMETER_KEYS))}",
                          key, section)
        muscles = self._muscles(pname, entry, section)
        sharing = entry.get("sharing", "per_subject" if pname == STRENGTH_SCALE else "shared")
        if sharing not in SHARINGS:
            self.fail(f"[{section}] sharing must be 'shared', 'per_subject' or 'personal'", "sharing", section)
        n = self._numbers(entry, section)
        ref = entry.get("reference_subject")
        if ref is not None and (pname != STRENGTH_SCALE or sharing != "per_subject"):
            self.fail("reference_subject is only for a per-subject strength_scale", "reference_subject", section)
        return ParameterSpec(pname, muscles, sharing, n["start"], n["lower"], n["upper"], n["relative_lower"],
                             n["relative_upper"], n["scale"], ref, self.prior(entry, section))

    def _positive_number(self, value, what, key, section, allow_zero=False) -> float:
        if not finite_number(value) or value < 0 or (value == 0 and not allow_zero):
            self.fail(f"[{section}] {what} must be a positive number, not {value!r}", key, section)
        return float(value)

    def prior(self, entry, section) -> tuple | None:
        prior, relative = entry.get("prior"), entry.get("prior_relative_sd")
        if prior is None:
            if relative is not None:
                self.fail(f"[{section}] prior_relative_sd without a prior; add prior = \"published\" or "
                          "\"start\"", "prior_relative_sd", section)
            return None
        if isinstance(prior, str):
            if prior not in PRIOR_CENTRES:
                self.fail(f"[{section}] prior must be \"published\", \"start\" or a table {{mean = ..., sd = ...}}, "
                          f"not {prior!r}", "prior", section)
            if relative is None:
                self.fail(f"[{section}] prior = {prior!r} needs prior_relative_sd (e.g. 0.3: an SD of 30 % of the "
                          "prior mean)", "prior", section)
            rel = self._positive_number(relative, "prior_relative_sd", "prior_relative_sd", section)
            if rel < 1e-9:
                self.fail(f"[{section}] a prior SD this small fixes the parameter; fix it instead", "prior_relative_sd",
                          section)
            self._informative(rel, "prior_relative_sd", section)
            return (prior, None, None, rel)
        if not isinstance(prior, dict):
            self.fail(f"[{section}] prior must be \"published\", \"start\" or a table {{mean = ..., sd = ...}}",
                      "prior", section)
        if relative is not None:
            self.fail(f"[{section}] prior_relative_sd goes with prior = \"published\" or \"start\"; in a prior "
                      "table write relative_sd", "prior_relative_sd", section)
        unknown = set(prior) - {"mean", "sd", "relative_sd"}
        if unknown:
            self.fail(f"[{section}] unknown key(s) {', '.join(sorted(unknown))} in prior; expected mean and sd "
                      "(or relative_sd)", "prior", section)
        mean = prior.get("mean")
        if not finite_number(mean):
            self.fail(f"[{section}] prior needs a finite mean", "prior", section)
        if ("sd" in prior) == ("relative_sd" in prior):
            self.fail(f"[{section}] prior needs exactly one of sd and relative_sd", "prior", section)
        sd = self._positive_number(prior["sd"], "prior sd", "prior", section) if "sd" in prior else None
        rel = (self._positive_number(prior["relative_sd"], "prior relative_sd", "prior", section)
               if "relative_sd" in prior else None)
        if (sd is not None and sd < 1e-9 * max(abs(mean), 1e-3)) or (rel is not None and rel < 1e-9):
            self.fail(f"[{section}] a prior SD this small fixes the parameter; fix it instead (leave it out of "
                      "[parameters])", "prior", section)
        if rel is not None and mean == 0:
            self.fail(f"[{section}] a relative prior SD needs a mean other than 0", "prior", section)
        if rel is not None:
            self._informative(rel, "prior relative_sd", section, key="prior")
        return ("value", float(mean), sd, rel)

    def _informative(self, rel: float, what: str, section: str, key: str = "prior_relative_sd") -> None:
        """A relative prior SD above :data:`MAX_PRIOR_RELATIVE_SD` spreads the prior over several times its
        mean (and over the sign): such a prior cannot inform the fit, and a 30 meant as 30 % is the usual
        slip."""
        if rel > MAX_PRIOR_RELATIVE_SD:
            self.fail(f"[{section}] {what} = {rel:g} is an SD of {rel:g} x the prior mean: a prior that wide "
                      f"carries no information (a fraction is meant: 0.3 = 30 %; at most {MAX_PRIOR_RELATIVE_SD:g}); "
                      "or leave the prior out", key, section)

    def objective(self) -> tuple[str, float | None, float | None]:
        objective = self.doc.get("objective", {})
        absolute, relative = objective.get("noise_sd_Nm"), objective.get("noise_sd_relative")
        if absolute is not None:
            absolute = self._positive_number(absolute, "noise_sd_Nm", "noise_sd_Nm", "objective")
            if absolute < 1e-6:
                self.fail(f"[objective] noise_sd_Nm = {absolute:g} N m is below any measurement's resolution "
                          "(1e-6 N m at least)", "noise_sd_Nm", "objective")
            if absolute > 1e4:
                self.fail(f"[objective] noise_sd_Nm = {absolute:g} N m is beyond any joint moment", "noise_sd_Nm",
                          "objective")
        if relative is not None:
            relative = self._positive_number(relative, "noise_sd_relative", "noise_sd_relative", "objective")
            if relative > 1:
                self.fail(f"[objective] noise_sd_relative = {relative:g} is a fraction of the task peak (0.05 = 5 %); "
                          "above 1 the noise exceeds the signal: did you mean a percentage?", "noise_sd_relative",
                          "objective")
            if relative < 1e-6:
                self.fail(f"[objective] noise_sd_relative = {relative:g} is below any measurement's resolution",
                          "noise_sd_relative", "objective")
        from_data = objective.get("noise_sd_from_data", False)
        if not isinstance(from_data, bool):
            self.fail("[objective] noise_sd_from_data must be true or false", "noise_sd_from_data", "objective")
        declared = absolute is not None or relative is not None or from_data
        weighting = objective.get("weighting", "noise" if declared else "task_peak")
        if weighting not in WEIGHTINGS:
            self.fail(f"objective.weighting must be one of {', '.join(WEIGHTINGS)}", "weighting", "objective")
        if declared and weighting != "noise":
            self.fail(f"[objective] with a declared noise the errors are divided by it; weighting = {weighting!r} "
                      "would contradict it (remove weighting, or the noise)", "weighting", "objective")
        if not declared and weighting == "noise":
            self.fail("[objective] weighting = \"noise\" needs noise_sd_Nm, noise_sd_relative or "
                      "noise_sd_from_data", "weighting", "objective")
        return weighting, absolute, relative, from_data

    def multistart(self) -> tuple[int, int]:
        multistart = self.doc.get("multistart", {})
        starts, seed = multistart.get("starts", 1), multistart.get("seed", 0)
        if isinstance(starts, bool) or not isinstance(starts, int) or not 1 <= starts <= 1000:
            self.fail("multistart.starts must be an integer from 1 to 1000", "starts", "multistart")
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            self.fail("multistart.seed must be a non-negative integer", "seed", "multistart")
        return starts, seed

    def constraints(self) -> OperatingRange:
        table = self.doc.get("constraints", {})
        default = OperatingRange()
        values = {}
        for key in ("active_fiber_length", "passive_fiber_length"):
            value = table.get(key, getattr(default, key))
            if value == "none":
                values[key] = None
                continue
            if not (isinstance(value, (list, tuple)) and len(value) == 2 and all(
                    finite_number(v) for v in value)
                    and 0 < value[0] < value[1]):
                self.fail(f"[constraints] {key} must be [LOW, HIGH] in Lceopt with 0 < LOW < HIGH (e.g. "
                          f"{list(getattr(default, key))}), or \"none\"; got {value!r}", key, "constraints")
            if not (0.05 <= value[0] <= 1.0 <= value[1] <= 4.0):
                self.fail(f"[constraints] {key} = {list(value)} must contain the optimal length 1 and lie within "
                          "0.05..4 Lceopt (no fibre works outside)", key, "constraints")
            values[key] = (float(value[0]), float(value[1]))
        force = table.get("max_passive_force", default.max_passive_force)
        if force == "none":
            values["max_passive_force"] = None
        else:
            if not finite_number(force) or not 0 < force <= 10:
                self.fail(f"[constraints] max_passive_force must be a number of Fmax in (0, 10], or \"none\"; "
                          f"got {force!r}", "max_passive_force", "constraints")
            values["max_passive_force"] = float(force)
        return OperatingRange(**values)

    def cohort(self) -> CohortSettings:
        table = self.doc.get("cohort", {})
        if not isinstance(table, dict):
            self.fail("[cohort] must be a table", "cohort")
        population = table.get("population_subjects")
        if population is not None:
            if isinstance(population, list):
                if len(population) < 2 or not all(isinstance(x, str) for x in population) or \
                        len(set(population)) != len(population):
                    self.fail("[cohort] population_subjects must be a number of subjects (2 or more) or a list of "
                              "2 or more distinct subject ids", "population_subjects", "cohort")
                population = tuple(population)
            elif isinstance(population, bool) or not isinstance(population, int) or population < 2:
                self.fail("[cohort] population_subjects must be a number of subjects (2 or more) or a list of "
                          "subject ids", "population_subjects", "cohort")
        rounds = table.get("rounds", 10)
        if isinstance(rounds, bool) or not isinstance(rounds, int) or not 0 <= rounds <= 100:
            self.fail("[cohort] rounds must be an integer from 0 to 100", "rounds", "cohort")
        tolerance = table.get("tolerance", 0.01)
        if isinstance(tolerance, bool) or not isinstance(tolerance, (int, float)) or not 0 < tolerance < 1:
            self.fail("[cohort] tolerance must be a number between 0 and 1 (a fraction of each population SD)",
                      "tolerance", "cohort")
        spread = table.get("initial_spread", 0.2)
        if isinstance(spread, bool) or not isinstance(spread, (int, float)) or not 1e-3 <= spread <= 5:
            self.fail("[cohort] initial_spread must be a number from 0.001 to 5 (0.2: a population SD of about "
                      "20 %)", "initial_spread", "cohort")
        return CohortSettings(population, rounds, float(tolerance), float(spread))


def load_problem(path) -> ProblemSpec:
    """Read and validate a problem file; raise :class:`InputError` naming file and line."""
    path = Path(path)
    r = _Reader(path)
    r.check_sections()
    doc = r.doc
    name = doc.get("problem", {}).get("name", path.stem)
    if not isinstance(name, str) or not name.replace("_", "").replace("-", "").isalnum():
        r.fail("problem name must be letters, digits, '_' or '-'", "name", "problem")
    parameter_set, options = r.model()
    folders = doc.get("subjects", {}).get("folders", [])
    if not isinstance(folders, list) or not all(isinstance(f, str) for f in folders):
        r.fail("subjects.folders must be a list of folder names", "folders", "subjects")
    morphology = tuple(doc.get("fixed", {}).get("from_morphology", []))
    for p in morphology:
        if p not in HILL_PARAMETERS:
            r.fail(f"fixed.from_morphology: unknown parameter {p!r}", "from_morphology", "fixed")
    specs = tuple(r.parameter(pname, entry, morphology) for pname, entry in doc.get("parameters", {}).items())
    weighting, noise_sd_Nm, noise_sd_relative, noise_sd_from_data = r.objective()
    starts, seed = r.multistart()
    ipopt = dict(doc.get("ipopt", {}))
    for key, value in ipopt.items():
        error = ipopt_option_error({key: value})
        if error is not None:
            r.fail(f"[ipopt] {error}", key, "ipopt")
    return ProblemSpec(path.resolve(), name, doc.get("problem", {}).get("description", ""), parameter_set, options,
                       tuple((path.parent / f).resolve() for f in folders), specs, morphology, weighting, ipopt,
                       starts, seed, doc, noise_sd_Nm, noise_sd_relative, noise_sd_from_data, r.cohort(),
                       r.constraints())


def validate_against_leg(spec: ProblemSpec, leg: Leg, subject_ids) -> None:
    """Checks that need the leg and the subjects: muscle names, reference subjects."""
    text = spec.path.read_text(encoding="utf-8")
    for p in spec.parameters:
        for m in p.muscles:
            if m != "all" and m not in leg.muscle_names:
                raise InputError(spec.path, f"[parameters.{p.name}] unknown muscle {m!r}; the leg has "
                                            f"{', '.join(leg.muscle_names)}",
                                 line=line_of(text, "muscles", f"parameters.{p.name}"))
        if p.reference_subject is not None and p.reference_subject not in subject_ids:
            raise InputError(spec.path, f"[parameters.{p.name}] reference_subject {p.reference_subject!r} is not "
                                        f"among the subjects ({', '.join(subject_ids)})",
                             line=line_of(text, "reference_subject", f"parameters.{p.name}"))


def resolved_toml(spec: ProblemSpec, subject_folders) -> str:
    """The problem as run: absolute subject folders, every default spelled out."""

    def value(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(value(x) for x in v) + "]"
        return repr(float(v)) if isinstance(v, float) else str(v)

    lines = [f"# Resolved from {spec.path}", "[problem]", f"name = {value(spec.name)}",
             f"description = {value(spec.description)}", "", "[model]",
             f"parameters = {value(spec.parameter_set)}", f"force_length = {value(spec.options.force_length.value)}",
             f"parallel_elastic = {value(spec.options.parallel_elastic)}", "", "[subjects]",
             f"folders = {value([str(Path(f).resolve()) for f in subject_folders])}", "", "[fixed]",
             f"from_morphology = {value(list(spec.from_morphology))}", ""]
    for p in spec.parameters:
        lines.append(f"[parameters.{p.name}]")
        if p.name != STRENGTH_SCALE:
            lines.append(f"muscles = {value('all' if p.muscles == ('all',) else list(p.muscles))}")
        lines.append(f"sharing = {value(p.sharing)}")
        for key in ("start", "lower", "upper", "relative_lower", "relative_upper", "scale", "reference_subject"):
            v = getattr(p, key)
            if v is not None:
                lines.append(f"{key} = {value(v)}")
        if p.prior is not None:
            centre, mean, sd, rel = p.prior
            if centre == "value":
                lines.append(f"prior = {{mean = {value(mean)}, " + (f"sd = {value(sd)}}}" if sd is not None
                                                                    else f"relative_sd = {value(rel)}}}"))
            else:
                lines += [f"prior = {value(centre)}", f"prior_relative_sd = {value(rel)}"]
        lines.append("")
    lines += ["[objective]", f"weighting = {value(spec.weighting)}"]
    lines += [f"{k} = {value(getattr(spec, k))}" for k in ("noise_sd_Nm", "noise_sd_relative")
              if getattr(spec, k) is not None]
    lines += ["noise_sd_from_data = true"] if spec.noise_sd_from_data else []
    c = spec.constraints
    lines += ["", "[constraints]"] + [f"{k} = {value('none' if v is None else list(v))}" for k, v in
                                      (("active_fiber_length", c.active_fiber_length),
                                       ("passive_fiber_length", c.passive_fiber_length))]
    lines += [f"max_passive_force = {value('none' if c.max_passive_force is None else c.max_passive_force)}"]
    lines += ["",
              "[multistart]", f"starts = {spec.starts}", f"seed = {spec.seed}", "", "[ipopt]"]
    lines += [f"{k} = {value(v)}" for k, v in spec.ipopt.items()]
    if "cohort" in spec.document:
        c = spec.cohort
        lines += ["", "[cohort]"] + ([f"population_subjects = {value(c.population_subjects)}"]
                                     if c.population_subjects is not None else [])
        lines += [f"rounds = {c.rounds}", f"tolerance = {value(c.tolerance)}",
                  f"initial_spread = {value(c.initial_spread)}"]
    return "\n".join(lines) + "\n"
