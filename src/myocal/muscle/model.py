"""What a muscle model is, declared once: the :class:`MuscleModel` record and the registry.

A model is an implicit state equation ``f(x, xdot, u, p; L_mt) = 0`` (van den Bogert et al.
2011, Procedia IUTAM 2:297-316) together with everything a tool needs to use it without
knowing its physics:

* its parameters (:class:`Parameter`: name, unit, positivity, physical default, the key that
  result files use for it), in the order of the vector ``p``;
* its states (:class:`State`: name, unit, bounds for an optimiser, value at rest, whether its
  row of ``f`` is an algebraic force balance or an ODE), in the order of ``x``;
* the state equation itself, as a function of CasADi symbols.

Simulation, calibration, the JSON files and the command line read the record; adding a
model is one module that defines one and calls :func:`register`.  Values that belong to one
experiment (the starts and bounds of a calibration on cat soleus, a human leg's parameter
set) are data tables that name the record's parameters, not part of the record.

Physics only: nothing here solves, reads a file or prints.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field, make_dataclass
from typing import Callable

import casadi as ca
import numpy as np

from ..fileio import finite_number


@dataclass(frozen=True)
class Parameter:
    """One entry of a model's parameter vector ``p``."""

    name: str  #: field-standard name, e.g. ``tendon_slack_length``
    unit: str  #: SI unit, or the normalisation (``1 (Lceopt)``)
    default: float | None = None  #: physical default; None: must be given (no value fits all muscles)
    positive: bool = False  #: must stay > 0 whatever bounds a user declares
    key: str | None = None  #: key in fit.json / loop.json (unit in the name); None: ``name``
    description: str = ""
    #: physically meaningful values, inclusive (None: any); a value outside is refused wherever it enters
    limits: tuple[float, float] | None = None

    def problem(self, value) -> str | None:
        """Why ``value`` is not a valid value of this parameter, or None."""
        if not finite_number(value):
            return f"{self.name} must be a finite number ({self.unit}), found {value!r}"
        if self.positive and not value > 0:
            return f"{self.name} must be positive ({self.unit}), found {value!r}"
        if self.limits is not None and not self.limits[0] <= value <= self.limits[1]:
            return (f"{self.name} = {value!r} is outside its physical range {self.limits[0]:g}..{self.limits[1]:g} "
                    f"({self.unit})")
        return None

    @property
    def json_key(self) -> str:
        return self.key or self.name


@dataclass(frozen=True)
class State:
    """One entry of a model's state vector ``x``."""

    name: str
    unit: str
    lower: float  #: bounds of the state in an optimisation (wide where the equations decide)
    upper: float
    rest: float | None  #: value at rest (no stimulation, nothing moving); None: set by the force balance
    algebraic: bool = False  #: its row of ``f`` is a force balance (algebraic), not an ODE
    #: at rest, impose ``rest`` through the state's own row of ``f`` (which, with no excitation and
    #: nothing moving, vanishes only there: e.g. activation decaying to 0) rather than ``x = rest``
    #: directly (for states whose row is degenerate at rest, such as the DM moments)
    rest_by_equation: bool = False


@dataclass(frozen=True)
class MuscleModel:
    """A muscle model: parameters, states and the implicit state equation.

    ``state_equation(x, xdot, u, p, lm)`` maps CasADi column vectors (states, their rates,
    the excitation, the parameters in :attr:`parameter_names` order, the muscle--tendon
    length in m) to ``(f, force)``: the residual (one row per state) and the force along
    the tendon (N).  Exactly one state has ``rest=None``; at rest it is set by the
    algebraic row of ``f`` (the resting force balance), every other state by its ``rest``.
    """

    name: str  #: registry key, e.g. ``hill``, ``hill+titin``, ``dm``
    family: str  #: the base model as named in files and on the command line (``hill``, ``dm``)
    #: an element added to the family's model (``titin``: a titin-like parallel element, whose engagement on
    #: activation gives the history effect of stretch), or None; named ``effect`` before 0.3
    element: str | None
    description: str
    parameters: tuple[Parameter, ...]
    states: tuple[State, ...]
    state_equation: Callable = field(repr=False, compare=False)
    #: ``state_inequalities(x)``: expressions that are >= 0 at every state the equations can reach from
    #: rest (None: no such rows).  An optimiser, whose iterates are not trajectories, is held to them where
    #: the equations lose their meaning outside (the DM closure at a negative variance)
    state_inequalities: Callable | None = field(default=None, repr=False, compare=False)

    @property
    def effect(self) -> str | None:
        """The 0.2 name of :attr:`element` (kept for one release; it goes in 0.4)."""
        warnings.warn("MuscleModel.effect is now MuscleModel.element (0.3); the old name goes in 0.4",
                      DeprecationWarning, stacklevel=2)
        return self.element

    def __post_init__(self):
        names = self.parameter_names
        if len(set(names)) != len(names):
            raise ValueError(f"{self.name}: a parameter is declared twice")
        free = [s.name for s in self.states if s.rest is None]
        if len(free) != 1:
            raise ValueError(f"{self.name}: exactly one state must be set by the resting force balance, got {free}")
        if not any(s.algebraic for s in self.states):
            raise ValueError(f"{self.name}: no algebraic (force-balance) row")

    @property
    def parameter_names(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.parameters)

    @property
    def n_states(self) -> int:
        return len(self.states)

    @property
    def state_lower(self) -> np.ndarray:
        return np.array([s.lower for s in self.states])

    @property
    def state_upper(self) -> np.ndarray:
        return np.array([s.upper for s in self.states])

    @property
    def algebraic_rows(self) -> tuple[int, ...]:
        return tuple(i for i, s in enumerate(self.states) if s.algebraic)

    @property
    def rest_index(self) -> int:
        """The state the resting force balance decides."""
        return next(i for i, s in enumerate(self.states) if s.rest is None)

    @property
    def balance_row(self) -> int:
        """The algebraic row that decides :attr:`rest_index` at rest (the first force balance)."""
        return self.algebraic_rows[0]

    def parameter(self, name: str) -> Parameter:
        for p in self.parameters:
            if p.name == name:
                return p
        raise KeyError(f"{self.name} model has no parameter {name!r}; it has {', '.join(self.parameter_names)}")

    def function(self) -> ca.Function:
        """The state equation as the named ``ca.Function`` ``(x, xdot, u, p, lm) -> (f, force)``."""
        return _function(self)

    def rest_equations(self, x, p, lm):
        """Equations of the resting state at muscle--tendon length ``lm``: with nothing moving and no
        excitation, the force balance for the state it decides, each other state at its rest value
        (through its own row of ``f`` where :attr:`State.rest_by_equation`)."""
        f = self.function()(x, ca.DM.zeros(self.n_states), 0.0, p, lm)[0]
        return ca.vertcat(*[f[self.balance_row] if s.rest is None else f[i] if s.rest_by_equation
                            else x[i] - s.rest for i, s in enumerate(self.states)])

    def parameter_vector(self, values: dict) -> np.ndarray:
        """``p`` from a name -> value mapping; parameters with a default may be left out.  Every value
        must be a finite number, and positive where the parameter is (KeyError naming it otherwise)."""
        unknown = sorted(set(values) - set(self.parameter_names))
        if unknown:
            raise KeyError(f"{self.name} model has no parameter(s) {', '.join(unknown)}")
        missing = [p.name for p in self.parameters if p.name not in values and p.default is None]
        if missing:
            raise KeyError(f"{self.name} model lacks parameter(s) {', '.join(missing)} (no physical default)")
        vector = []
        for p in self.parameters:
            v = values.get(p.name, p.default)
            error = p.problem(v)
            if error is not None:
                raise KeyError(f"{self.name} model: {error}")
            vector.append(float(v))
        return np.array(vector)

    def defaults(self) -> dict:
        """Parameters that have a physical default, name -> value."""
        return {p.name: p.default for p in self.parameters if p.default is not None}


#: built once per record (by identity): every simulation and fit asks, and CasADi construction is not free
_FUNCTIONS: dict[int, tuple[MuscleModel, ca.Function]] = {}


def state_function(name: str, n_states: int, n_parameters: int, equation) -> ca.Function:
    """``equation(x, xdot, u, p, lm) -> (f, force)`` as the named ``ca.Function`` with the one signature
    every muscle model shares: inputs ``x``, ``xdot`` (``n_states`` each), ``u`` (1), ``p``
    (``n_parameters``), ``lm`` (1, m); outputs ``f`` (one row per state) and ``force`` (1, N).  The
    simulation, the calibrations and the C export all take this form (SX, so it can be expanded and
    code-generated)."""
    x, xdot = ca.SX.sym("x", n_states), ca.SX.sym("xdot", n_states)
    u, p, lm = ca.SX.sym("u"), ca.SX.sym("p", n_parameters), ca.SX.sym("lm")
    f, force = equation(x, xdot, u, p, lm)
    if f.shape != (n_states, 1) or force.shape != (1, 1):
        raise ValueError(f"{name}: the state equation must return f with one row per state ({n_states}) and a "
                         f"scalar force; got {f.shape} and {force.shape}")
    return ca.Function(name, [x, xdot, u, p, lm], [f, force], ["x", "xdot", "u", "p", "lm"], ["f", "force"])


def _function(model: MuscleModel) -> ca.Function:
    cached = _FUNCTIONS.get(id(model))
    if cached is None or cached[0] is not model:
        cached = (model, state_function(f"{model.name.replace('+', '_')}_muscle", model.n_states,
                                        len(model.parameters), model.state_equation))
        _FUNCTIONS[id(model)] = cached
    return cached[1]


_REGISTRY: dict[str, MuscleModel] = {}


def register(model: MuscleModel) -> MuscleModel:
    """Make ``model`` known to simulation, calibration, result files and the command line."""
    existing = _REGISTRY.get(model.name)
    if existing is not None and existing is not model:
        raise ValueError(f"a muscle model named {model.name!r} is already registered")
    for other in _REGISTRY.values():
        if other is not model and (other.family, other.element) == (model.family, model.element):
            raise ValueError(f"{other.name!r} is already the {model.family} model"
                             + (f" with element {model.element!r}" if model.element else "")
                             + "; files name a model by family and element, so each pair must be unique")
    model.function()  # checks the state equation's shape now, not in a user's first simulation
    _REGISTRY[model.name] = model
    return model


def unregister(name: str) -> None:
    model = _REGISTRY.pop(name, None)
    if model is not None:
        _FUNCTIONS.pop(id(model), None)


def registered() -> dict[str, MuscleModel]:
    """Every registered model by name (the shipped ones are registered by importing :mod:`myocal.muscle`)."""
    return dict(_REGISTRY)


def model_for(family: str, element: str | None = None) -> MuscleModel:
    """The registered model of ``family`` with the declared history ``element`` (or without)."""
    for m in _REGISTRY.values():
        if m.family == family and m.element == element:
            return m
    families = sorted({m.family for m in _REGISTRY.values()})
    if family not in families:
        raise KeyError(f"unknown model {family!r}; expected one of {', '.join(families)}")
    elements = sorted(m.element for m in _REGISTRY.values() if m.family == family and m.element)
    raise KeyError(f"element {element!r} is not defined for the {family} model"
                   + (f"; it has {', '.join(elements)}" if elements else ""))


def parameter_class(name: str, parameters: tuple[Parameter, ...], module: str, doc: str = ""):
    """A frozen dataclass with one field per parameter (required ones first, in ``p`` order),
    ``to_vector()``, ``from_vector()`` and ``as_dict()``: typed values of a model's parameters."""
    seen_default = False
    fields_ = []
    for p in parameters:
        if p.default is None:
            if seen_default:
                raise ValueError(f"{name}: parameters without default must come first ({p.name})")
            fields_.append((p.name, float))
        else:
            seen_default = True
            fields_.append((p.name, float, field(default=float(p.default))))
    names = tuple(p.name for p in parameters)

    def to_vector(self) -> np.ndarray:
        return np.array([getattr(self, n) for n in names], dtype=float)

    def from_vector(cls, vector):
        values = np.asarray(vector, dtype=float).ravel()
        if values.size != len(names):
            raise ValueError(f"expected {len(names)} parameters, got {values.size}")
        return cls(**dict(zip(names, map(float, values))))

    def as_dict(self) -> dict:
        return {n: getattr(self, n) for n in names}

    cls = make_dataclass(name, fields_, frozen=True, namespace={
        "to_vector": to_vector, "from_vector": classmethod(from_vector), "as_dict": as_dict,
        "__doc__": doc or f"Parameters of the {name} model (SI)."})
    cls.__module__ = module  # where it is bound, so that it pickles (worker processes)
    return cls


__all__ = ["Parameter", "State", "MuscleModel", "register", "unregister", "registered", "model_for",
           "parameter_class"]
