"""Declared populations (``myocal synth --population POP.toml``): per parameter a mean and an SD.

A population file draws each generated subject's own parameter values, so the cohort
calibration can be tested against a known truth::

    [population]
    name = "default"
    description = "..."
    parameter_set = "published"     # means default to its values (optional; else synth's --params)

    [parameters.strength_scale]
    mean = 0.85                     # arithmetic mean and SD of the value in the population
    sd = 0.15

    [parameters.tendon_slack_length]
    muscles = "all"                 # or a list; one draw per muscle
    relative_sd = 0.05              # SD = 0.05 x mean; mean = the parameter set's value

Positive parameters (every Hill parameter that must stay positive, and the strength scale)
are log-normal with that mean and SD: ``sigma^2 = ln(1 + (sd / mean)^2)``,
``mu = ln(mean) - sigma^2 / 2``; the others are normal.  Draws are independent.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path


from ..body.parameter_sets import BUILTIN_PARAMETER_SETS
from ..errors import InputError
from ..fileio import finite_number, read_user_toml
from .problem import FREE_PARAMETER_NAMES, STRENGTH_SCALE, is_positive, line_of, physical_limits


#: the population ``myocal synth --n-subjects N`` draws from without ``--population``
DEFAULT_POPULATION = Path(__file__).parent / "data" / "default_population.toml"


@dataclass(frozen=True)
class PopulationParameter:
    """One parameter's distribution in a population (of one muscle; ``muscle`` None for the strength scale)."""

    name: str
    muscle: str | None
    mean: float  #: arithmetic mean of the value
    sd: float  #: arithmetic SD of the value

    @property
    def log_normal(self) -> bool:
        return is_positive(self.name)

    @property
    def label(self) -> str:
        return f"{self.name}[{self.muscle}]" if self.muscle else self.name

    @property
    def log_mean(self) -> float:
        """``mu`` of ``ln value`` (log-normal parameters)."""
        return math.log(self.mean) - 0.5 * self.log_sd ** 2

    @property
    def log_sd(self) -> float:
        """``sigma`` of ``ln value`` (log-normal parameters)."""
        return math.sqrt(math.log1p((self.sd / self.mean) ** 2))

    def draw(self, rng) -> float:
        """One value; ValueError if it falls outside the parameter's physical range (an SD too wide)."""
        if self.sd == 0:
            return self.mean
        if self.log_normal:
            value = float(math.exp(self.log_mean + self.log_sd * rng.standard_normal()))
        else:
            value = float(self.mean + self.sd * rng.standard_normal())
        limits = physical_limits(self.name)
        if limits is not None and not limits[0] <= value <= limits[1]:
            raise ValueError(f"{self.label}: a draw of {value:g} falls outside its physical range {limits[0]:g}.."
                             f"{limits[1]:g}; the SD {self.sd:g} is too wide for the mean {self.mean:g}")
        return value


@dataclass(frozen=True)
class Population:
    path: Path
    name: str
    description: str
    parameter_set: str | None
    parameters: tuple[PopulationParameter, ...]

    def draw(self, rng) -> dict:
        """One subject's values, by label, in the file's order."""
        return {p.label: p.draw(rng) for p in self.parameters}


_KEYS = {"muscles", "mean", "sd", "relative_sd"}


def load_population(path, leg_for=None) -> Population:
    """Read a population file; ``leg_for(name)`` gives the parameter set the means default to.

    Errors name the file and the line of the offending key.
    """
    path = Path(path)
    doc, text = read_user_toml(path, "population file")

    def fail(message, key=None, section=None):
        raise InputError(path, message, line=line_of(text, key, section) if key else None)

    for section in doc:
        if section not in ("population", "parameters"):
            fail(f"unknown section [{section}]; expected [population] and [parameters.NAME] tables", section)
    head = doc.get("population", {})
    if not isinstance(head, dict):
        fail("[population] must be a table", "population")
    for key in head:
        if key not in ("name", "description", "parameter_set"):
            fail(f"unknown key {key!r} in [population]; expected name, description, parameter_set", key, "population")
        if not isinstance(head[key], str):
            fail(f"[population] {key} must be a string", key, "population")
    parameter_set = head.get("parameter_set")
    if parameter_set is not None and not isinstance(parameter_set, str):
        fail("[population] parameter_set must be a name (published, theoretical) or a leg file", "parameter_set",
             "population")
    if parameter_set is not None and parameter_set not in BUILTIN_PARAMETER_SETS:
        beside = (Path(path).parent / parameter_set).resolve()
        if beside.is_file():  # a leg file named relative to the population file, as a problem's is
            parameter_set = str(beside)
    tables = doc.get("parameters", {})
    if not isinstance(tables, dict) or not tables:
        fail("a population needs at least one [parameters.NAME] table with mean and sd")
    leg = None
    out = []
    for name, entry in tables.items():
        section = f"parameters.{name}"
        if name not in FREE_PARAMETER_NAMES:
            fail(f"unknown parameter {name!r}; expected one of {', '.join(FREE_PARAMETER_NAMES)}", name)
        if not isinstance(entry, dict):
            fail(f"[{section}] must be a table", name)
        for key in entry:
            if key not in _KEYS:
                fail(f"unknown key {key!r} in [{section}]; expected one of {', '.join(sorted(_KEYS))}", key, section)
        if ("sd" in entry) == ("relative_sd" in entry):
            fail(f"[{section}] needs exactly one of sd and relative_sd", name)
        for key in ("mean", "sd", "relative_sd"):
            v = entry.get(key)
            if v is not None and not finite_number(v):
                fail(f"[{section}] {key} must be a finite number, not {v!r}", key, section)
        if entry.get("sd", 0) < 0 or entry.get("relative_sd", 0) < 0:
            fail(f"[{section}] an SD cannot be negative", "sd" if "sd" in entry else "relative_sd", section)
        if name == STRENGTH_SCALE:
            if "muscles" in entry:
                fail(f"[{section}] the strength scale is one per subject: no muscles", "muscles", section)
            if "mean" not in entry:
                fail(f"[{section}] needs a mean (the parameter set has no strength scale; 1 = as published)",
                     name)
            muscles = [None]
        else:
            if leg is None:
                if leg_for is None:
                    fail(f"[{section}] needs the parameter set of the muscles")
                try:
                    leg = leg_for(parameter_set)
                except InputError as exc:
                    fail(f"parameter_set {parameter_set!r}: {exc}", "parameter_set", "population")
            m = entry.get("muscles", "all")
            muscles = list(leg.muscle_names) if m == "all" else m
            if not isinstance(muscles, list) or not muscles or not all(isinstance(x, str) for x in muscles):
                fail(f"[{section}] muscles must be \"all\" or a list of muscle names", "muscles", section)
            for x in muscles:
                if x not in leg.muscle_names:
                    fail(f"[{section}] unknown muscle {x!r}; the leg has {', '.join(leg.muscle_names)}", "muscles",
                         section)
            if len(set(muscles)) != len(muscles):
                fail(f"[{section}] a muscle is listed twice", "muscles", section)
            if "mean" in entry and len(muscles) > 1:
                fail(f"[{section}] one mean for {len(muscles)} muscles: leave mean out (each muscle's own value "
                     "from the parameter set) or give one table per muscle list", "mean", section)
        for muscle in muscles:
            mean = entry["mean"] if "mean" in entry else getattr(leg.muscles[leg.index(muscle)].parameters, name)
            sd = entry["sd"] if "sd" in entry else entry["relative_sd"] * abs(mean)
            if is_positive(name) and mean <= 0:
                fail(f"[{section}] mean {mean:g} of a positive parameter (log-normal) must be positive", "mean",
                     section)
            limits = physical_limits(name)
            if limits is not None and not limits[0] <= mean <= limits[1]:
                fail(f"[{section}] mean {mean:g}{f' ({muscle})' if muscle else ''} lies outside the physical range "
                     f"{limits[0]:g}..{limits[1]:g} of {name}", "mean" if "mean" in entry else name, section)
            if sd > 2 * abs(mean) and is_positive(name):
                fail(f"[{section}] SD {sd:g} is more than twice the mean {mean:g}: no population of muscles is that "
                     "spread (did you mean a relative_sd?)", "sd" if "sd" in entry else "relative_sd", section)
            out.append(PopulationParameter(name, muscle, float(mean), float(sd)))
    labels = [p.label for p in out]
    if len(set(labels)) != len(labels):
        fail("a parameter is declared twice")
    return Population(path.resolve(), str(head.get("name", path.stem)), str(head.get("description", "")),
                      parameter_set, tuple(out))


def subjects_from(population: Population, n: int, rng, noise_sd_Nm: float):
    """``n`` generated subjects (height 1.6-1.9 m, BMI 25) and each one's drawn values, by label
    (InputError naming the population file when a draw leaves a parameter's physical range)."""
    from .synth import SyntheticSubject

    digits = max(2, len(str(n - 1)))
    out = []
    for k in range(n):
        height = round(float(rng.uniform(1.6, 1.9)), 3)
        try:
            values = population.draw(rng)
        except ValueError as exc:
            raise InputError(population.path, str(exc)) from None
        out.append((SyntheticSubject(f"synth{k:0{digits}d}", height, round(25 * height ** 2, 1),
                                     float(values.pop(STRENGTH_SCALE, 1.0)), noise_sd_Nm), values))
    return out


__all__ = ["Population", "PopulationParameter", "load_population", "subjects_from", "DEFAULT_POPULATION"]
