"""The eight-muscle lower-extremity model of gait2d (van den Bogert): data, paths, CasADi functions.

Iliopsoas, glutei, hamstrings, rectus femoris, vasti, gastrocnemius, soleus and
tibialis anterior of the right leg; three joints (hip, knee, ankle); constant
moment arms.  Parameters come from a data file (``data/leg8_gait2dc.toml``).

Joint convention of myocal (files, plots, everything inside): hip flexion +,
knee flexion +, ankle dorsiflexion +, all zero in upright standing with the foot
flat.  gait2d measures the knee positive in *extension*, so its knee angle is
``-knee_flexion``; the loader turns gait2d moment arms ``d`` into myocal moment
arms ``r`` (``r_hip = d_hip``, ``r_knee = -d_knee``, ``r_ankle = d_ankle``), after
which, for joint angles ``q`` in rad,

    Lm(q) = L0 - r . q        and        M_j = r_j F      (N m, + in the joint's + direction)

(virtual work: ``M_j = -dLm/dq_j F``).  Source: gait2d reference manual (van den
Bogert 2010), section on the muscle paths.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from enum import Enum
from functools import lru_cache
from importlib import resources
from pathlib import Path

import casadi as ca
import numpy as np

from ..errors import InputError
from ..fileio import finite_number, read_user_toml
from ..muscle import hill
from ..muscle.force_length import ForceLengthShape
from ..muscle.hill import HILL_PARAMETERS, N_HILL_PARAMETERS, HillParameters

JOINTS = ("hip", "knee", "ankle")
#: Column names of joint angles in myocal files (degrees at the edges only).
ANGLE_COLUMNS = ("hip_flexion_deg", "knee_flexion_deg", "ankle_dorsiflexion_deg")
#: Geometry entries appended to each muscle's Hill parameters in the leg's ``p``.
PATH_PARAMETERS = ("muscle_tendon_length_neutral", "moment_arm_hip", "moment_arm_knee", "moment_arm_ankle")
#: Layout of one muscle's block of the leg parameter vector.
LEG_MUSCLE_PARAMETERS = HILL_PARAMETERS + PATH_PARAMETERS
N_LEG_MUSCLE_PARAMETERS = len(LEG_MUSCLE_PARAMETERS)


class _JointTask:
    """What a task (maximal isometric or passive sweep) derives from its joint."""

    @property
    def joint_index(self) -> int:
        return JOINTS.index(self.joint)

    @property
    def angle_column(self) -> str:
        return ANGLE_COLUMNS[self.joint_index]


class Task(_JointTask, Enum):
    """The six maximal isometric tasks; the value is the name used in files."""

    HIP_FLEXION = "hip_flexion"
    HIP_EXTENSION = "hip_extension"
    KNEE_FLEXION = "knee_flexion"
    KNEE_EXTENSION = "knee_extension"
    ANKLE_DORSIFLEXION = "ankle_dorsiflexion"
    ANKLE_PLANTARFLEXION = "ankle_plantarflexion"

    @property
    def joint(self) -> str:
        return self.value.split("_")[0]

    @property
    def direction(self) -> int:
        """+1 if the task's moment is positive in myocal's joint convention, else -1."""
        return 1 if self.value.endswith(("hip_flexion", "knee_flexion", "dorsiflexion")) else -1

    @property
    def passive(self) -> bool:
        return False


class PassiveTask(_JointTask, Enum):
    """Passive sweeps: one joint moved with every muscle relaxed (``passive.csv``).  The moment is
    positive in the moving joint's flexion / dorsiflexion direction (Silder et al. 2007's convention)."""

    HIP = "passive_hip"
    KNEE = "passive_knee"
    ANKLE = "passive_ankle"

    @property
    def joint(self) -> str:
        return self.value.split("_")[1]

    @property
    def direction(self) -> int:
        return 1

    @property
    def passive(self) -> bool:
        return True


TASKS = tuple(Task)
PASSIVE_TASKS = tuple(PassiveTask)
#: every kind of data point: the six maximal isometric tasks, then the passive sweeps
ALL_TASKS = TASKS + PASSIVE_TASKS


@dataclass(frozen=True)
class MusclePath:
    """A muscle path in myocal's joint convention: gait2d's constant moment arms, or a polynomial.

    Constant arms: ``Lm(q) = L0 - r . q``.  Polynomial (an anatomical path, e.g. fitted to an
    OpenSim model's wrapping paths by ``myocal osim import``): ``Lm(q) = sum_k c_k q_hip^i_k
    q_knee^j_k q_ankle^l_k`` over the terms ``(i, j, l, c)`` of :attr:`polynomial`, and the moment
    arms are ``r(q) = -dLm/dq`` (virtual work).  For a polynomial path ``muscle_tendon_length_neutral``
    and ``moment_arms`` are their values at ``q = 0`` (what decides a task's agonists).
    """

    muscle_tendon_length_neutral: float  #: L0, m: muscle--tendon length at q = 0
    moment_arms: tuple[float, float, float]  #: r (hip flexion, knee flexion, ankle dorsiflexion), m, at q = 0
    #: ``((i, j, l, c), ...)``: Lm = sum c q_hip^i q_knee^j q_ankle^l (m, q in rad); None: constant arms
    polynomial: tuple | None = None

    @classmethod
    def from_polynomial(cls, terms) -> "MusclePath":
        terms = tuple((int(i), int(j), int(k), float(c)) for i, j, k, c in terms)
        L0 = sum(t[3] for t in terms if t[:3] == (0, 0, 0))
        linear = [(1, 0, 0), (0, 1, 0), (0, 0, 1)]
        r0 = tuple(-sum(t[3] for t in terms if t[:3] == e) + 0.0 for e in linear)
        return cls(float(L0), r0, terms)

    def spans(self, joint_index: int) -> bool:
        if self.polynomial is None:
            return self.moment_arms[joint_index] != 0.0
        return any(t[joint_index] > 0 and t[3] != 0.0 for t in self.polynomial)

    def length(self, postures_rad) -> np.ndarray:
        """Muscle--tendon length (m) at (N, 3) joint angles (rad)."""
        q = np.atleast_2d(np.asarray(postures_rad, dtype=float))
        if self.polynomial is None:
            return self.muscle_tendon_length_neutral - q @ np.asarray(self.moment_arms)
        return sum(c * q[:, 0] ** i * q[:, 1] ** j * q[:, 2] ** k for i, j, k, c in self.polynomial)

    def arms(self, postures_rad) -> np.ndarray:
        """Moment arms (N, 3), m, at (N, 3) joint angles (rad): ``-dLm/dq``."""
        q = np.atleast_2d(np.asarray(postures_rad, dtype=float))
        if self.polynomial is None:
            return np.tile(np.asarray(self.moment_arms, dtype=float), (q.shape[0], 1))
        out = np.zeros_like(q)
        for i, j, k, c in self.polynomial:
            e = (i, j, k)
            for axis in range(3):
                if e[axis]:
                    d = list(e)
                    d[axis] -= 1
                    out[:, axis] -= c * e[axis] * q[:, 0] ** d[0] * q[:, 1] ** d[1] * q[:, 2] ** d[2]
        return out

    def symbolic(self, q, L0=None, r=None):
        """``(Lm, r)`` as CasADi expressions of the joint angles ``q`` (3); for constant arms from
        ``L0`` and ``r`` if given (entries of a parameter vector), else from this path."""
        if self.polynomial is None:
            L0 = self.muscle_tendon_length_neutral if L0 is None else L0
            r = ca.DM(self.moment_arms) if r is None else r
            return L0 - ca.dot(r, q), r
        length, arms = 0, [0, 0, 0]
        for i, j, k, c in self.polynomial:
            e = (i, j, k)
            length = length + c * q[0] ** i * q[1] ** j * q[2] ** k
            for axis in range(3):
                if e[axis]:
                    d = list(e)
                    d[axis] -= 1
                    arms[axis] = arms[axis] - c * e[axis] * q[0] ** d[0] * q[1] ** d[1] * q[2] ** d[2]
        return length, ca.vertcat(*arms)

    def scaled(self, factor: float) -> "MusclePath":
        """The path of a geometrically similar body ``factor`` times as tall (every length x factor)."""
        if self.polynomial is None:
            return MusclePath(self.muscle_tendon_length_neutral * factor, tuple(r * factor for r in self.moment_arms))
        return MusclePath.from_polynomial((i, j, k, c * factor) for i, j, k, c in self.polynomial)

    def to_vector(self) -> np.ndarray:
        return np.array([self.muscle_tendon_length_neutral, *self.moment_arms], dtype=float)


@dataclass(frozen=True)
class Muscle:
    name: str
    parameters: HillParameters
    path: MusclePath

    def spans(self, joint_index: int) -> bool:
        return self.path.spans(joint_index)


@dataclass(frozen=True)
class ModelOptions:
    """Structural choices of the leg model (variants, not parameters)."""

    force_length: ForceLengthShape = ForceLengthShape.GAUSSIAN
    parallel_elastic: bool = True


@dataclass(frozen=True)
class Leg:
    """A parameterised eight-muscle leg for one body height."""

    name: str
    muscles: tuple[Muscle, ...]
    reference_height_m: float
    height_m: float
    source: str
    #: warnings that travel with the parameters: a leg baked from a fit that extrapolates (its
    #: ``fiber_length_outside_range`` warnings, naming the fit), repeated by every command that uses it
    warnings: tuple = field(default=(), compare=False, repr=False)
    #: the model options its parameters were fitted with (a leg baked from a fit.json, or a leg TOML that
    #: says so): its widths and slack lengths belong to that force-length shape and PEE setting, and
    #: every command that uses the leg takes them (another one is refused); None: any
    options: ModelOptions | None = field(default=None, compare=False, repr=False)

    @property
    def muscle_names(self) -> tuple[str, ...]:
        return tuple(m.name for m in self.muscles)

    def index(self, muscle_name: str) -> int:
        try:
            return self.muscle_names.index(muscle_name)
        except ValueError:
            raise KeyError(f"unknown muscle {muscle_name!r}; the leg has {', '.join(self.muscle_names)}") from None

    def agonists(self, task: Task) -> tuple[int, ...]:
        """Indices of the muscles whose moment acts in the task's direction (none in a passive sweep)."""
        if task.passive:
            return ()
        j = task.joint_index
        return tuple(i for i, m in enumerate(self.muscles) if task.direction * m.path.moment_arms[j] > 0)

    def activations(self, task: Task) -> np.ndarray:
        """Maximal effort: agonists fully active, every other muscle inactive."""
        a = np.zeros(len(self.muscles))
        a[list(self.agonists(task))] = 1.0
        return a

    def parameter_vector(self) -> np.ndarray:
        """The leg's ``p``: per muscle, :data:`LEG_MUSCLE_PARAMETERS`, muscles in order."""
        return np.concatenate([np.concatenate([m.parameters.to_vector(), m.path.to_vector()]) for m in self.muscles])

    def with_muscle_parameters(self, **per_parameter: dict) -> "Leg":
        """A copy with Hill parameters replaced, e.g. ``fiber_width={"soleus": 1.0}``."""
        muscles = list(self.muscles)
        for parameter, values in per_parameter.items():
            if parameter not in HILL_PARAMETERS:
                raise KeyError(f"unknown muscle parameter {parameter!r}")
            for name, value in values.items():
                i = self.index(name)
                muscles[i] = replace(muscles[i], parameters=replace(muscles[i].parameters, **{parameter: float(value)}))
        return replace(self, muscles=tuple(muscles))

    def scaled_to_height(self, height_m: float) -> "Leg":
        """Scale every length (Lceopt, SEE slack, L0, moment arms) by height / reference height.

        Geometric similarity: the reference leg describes a subject of
        ``reference_height_m``; normalised quantities (widths, PEE slack) and forces
        are unchanged (strength is scaled separately, e.g. by the fit).
        """
        if not 0.5 <= height_m <= 2.5:
            raise ValueError(f"height {height_m} m is outside 0.5..2.5 m")
        factor = height_m / self.height_m
        muscles = []
        for m in self.muscles:
            p = replace(m.parameters,
                        optimal_fiber_length=m.parameters.optimal_fiber_length * factor,
                        tendon_slack_length=m.parameters.tendon_slack_length * factor)
            muscles.append(replace(m, parameters=p, path=m.path.scaled(factor)))
        return replace(self, muscles=tuple(muscles), height_m=height_m)

    def muscle_tendon_lengths(self, postures_rad) -> np.ndarray:
        """(N, 8) muscle--tendon lengths, m, at (N, 3) joint angles in rad."""
        q = np.atleast_2d(np.asarray(postures_rad, dtype=float))
        return np.stack([m.path.length(q) for m in self.muscles], axis=1)

    def moment_arm_matrix(self, postures_rad) -> np.ndarray:
        """(N, 8, 3) moment arms, m, at (N, 3) joint angles in rad."""
        q = np.atleast_2d(np.asarray(postures_rad, dtype=float))
        return np.stack([m.path.arms(q) for m in self.muscles], axis=1)

    def polynomial_paths(self) -> tuple | None:
        """The muscles' paths if any is a polynomial (what the leg's CasADi functions need), else None."""
        paths = tuple(m.path for m in self.muscles)
        return paths if any(p.polynomial is not None for p in paths) else None


def _default_leg_file():
    return resources.files("myocal.body").joinpath("data/leg8_gait2dc.toml")


def _number(label, where: str, key: str, value, positive: bool) -> float:
    if not finite_number(value):
        raise InputError(label, f"{where}: {key} must be a finite number, found {value!r}")
    if positive and not value > 0:
        raise InputError(label, f"{where}: {key} must be positive, found {value!r}")
    return float(value)


def _muscle(label, name: str, entry, common: dict, knee_sign: float) -> Muscle:
    """One muscle of a leg file: its Hill parameters (over ``[common]``) and its path."""
    if not isinstance(entry, dict):
        raise InputError(label, f"[muscles.{name}] must be a table")
    unknown = set(entry) - set(HILL_PARAMETERS) - set(PATH_PARAMETERS) - {"path_polynomial"}
    if unknown:
        raise InputError(label, f"muscle {name!r}: unknown keys {sorted(unknown)}; expected some of "
                                f"{list(HILL_PARAMETERS + PATH_PARAMETERS)}")
    values = {**common, **{k: v for k, v in entry.items() if k in HILL_PARAMETERS}}
    missing = [p.name for p in hill.PARAMETERS if p.default is None and p.name not in values]
    missing += [k for k in PATH_PARAMETERS if k not in entry]
    if missing:
        raise InputError(label, f"muscle {name!r}: missing {', '.join(missing)}")
    where = f"muscle {name!r}"
    for p in hill.PARAMETERS:
        error = p.problem(values[p.name]) if p.name in values else None
        if error is not None:
            raise InputError(label, f"{where}: {error}" + (" (it is in rad, not degrees)"
                                                           if p.name == "optimal_pennation_angle" else ""))
    parameters = HillParameters(**{p.name: float(values[p.name]) for p in hill.PARAMETERS if p.name in values})
    geometry = {k: _number(label, where, k, entry[k], k == "muscle_tendon_length_neutral") for k in PATH_PARAMETERS}
    for k, limit in (("muscle_tendon_length_neutral", 3.0), ("moment_arm_hip", 0.3), ("moment_arm_knee", 0.3),
                     ("moment_arm_ankle", 0.3)):
        if abs(geometry[k]) > limit:
            raise InputError(label, f"{where}: {k} = {geometry[k]:g} m is beyond {limit:g} m (human geometry, in m)")
    path = MusclePath(geometry["muscle_tendon_length_neutral"],
                      (geometry["moment_arm_hip"], knee_sign * geometry["moment_arm_knee"], geometry["moment_arm_ankle"]))
    if "path_polynomial" in entry:
        path = _polynomial_path(label, where, entry["path_polynomial"], knee_sign, path)
    return Muscle(name, parameters, path)


def _polynomial_path(label, where, terms, knee_sign: float, linear: MusclePath) -> MusclePath:
    """``path_polynomial = [[i, j, k, c], ...]`` of a leg file: checked, in myocal's convention, and
    consistent with the file's L0 and moment arms (its values at q = 0)."""
    if not isinstance(terms, list) or not terms or not all(
            isinstance(t, list) and len(t) == 4 and all(isinstance(e, int) and not isinstance(e, bool) and 0 <= e <= 6
                                                        for e in t[:3])
            and finite_number(t[3]) for t in terms):
        raise InputError(label, f"{where}: path_polynomial must be a list of [i, j, k, coefficient_m] (exponents of "
                                "hip, knee, ankle angle in rad, 0..6)")
    # a file in the gait2d convention measures the knee in extension: q_knee(gait2d) = -q_knee(myocal)
    path = MusclePath.from_polynomial((i, j, k, c * (knee_sign ** j)) for i, j, k, c in terms)
    if abs(path.muscle_tendon_length_neutral - linear.muscle_tendon_length_neutral) > 1e-9 or \
            max(abs(a - b) for a, b in zip(path.moment_arms, linear.moment_arms)) > 1e-9:
        raise InputError(label, f"{where}: path_polynomial at q = 0 (L0 {path.muscle_tendon_length_neutral:.6g} m, "
                                f"moment arms {', '.join(f'{v:.6g}' for v in path.moment_arms)} m) disagrees with "
                                "muscle_tendon_length_neutral and moment_arm_* (they must be its values at q = 0)")
    return path


def load_leg(path=None) -> Leg:
    """Load a leg parameter file (default: the gait2dc published set).

    Tables: ``[model]`` (``reference_height_m``, optional ``name``, ``source``,
    ``geometry_convention``), ``[common]`` (Hill parameters shared by all muscles, e.g.
    ``optimal_pennation_angle`` in rad) and ``[muscles.<name>]`` (Hill parameters and
    ``muscle_tendon_length_neutral``, ``moment_arm_hip``, ``moment_arm_knee``,
    ``moment_arm_ankle`` in m).  The geometry may be in the ``gait2d`` convention (knee
    positive in extension) or in ``myocal``'s; moment arms are converted on loading.
    """
    source = Path(path) if path is not None else _default_leg_file()
    label = str(source)
    doc, _ = read_user_toml(source, "leg file")
    for table in ("model", "muscles"):
        if not isinstance(doc.get(table), dict):
            raise InputError(label, f"missing table [{table}]")
    model, common, muscles_doc = doc["model"], doc.get("common", {}), doc["muscles"]
    unknown = set(common) - set(HILL_PARAMETERS)
    if not isinstance(common, dict) or unknown:
        raise InputError(label, f"[common]: unknown keys {sorted(unknown)}; expected Hill parameters "
                                f"{list(HILL_PARAMETERS)}")
    convention = model.get("geometry_convention", "myocal")
    if convention not in ("gait2d", "myocal"):
        raise InputError(label, f"geometry_convention must be 'gait2d' or 'myocal', got {convention!r}")
    if "reference_height_m" not in model:
        raise InputError(label, "[model] needs reference_height_m (the body height the geometry describes, m)")
    ref = _number(label, "[model]", "reference_height_m", model["reference_height_m"], True)
    if not 0.5 <= ref <= 2.5:
        raise InputError(label, f"[model] reference_height_m {ref} is outside 0.5..2.5 m")
    knee_sign = -1.0 if convention == "gait2d" else 1.0
    muscles = tuple(_muscle(label, name, entry, common, knee_sign) for name, entry in muscles_doc.items())
    if not muscles:
        raise InputError(label, "[muscles] is empty")
    leg = Leg(str(model.get("name", source.stem)), muscles, ref, ref, str(model.get("source", "")),
              warnings=_warnings(label, doc.get("warnings", [])), options=_declared_options(label, model))
    idle = [task.value for task in TASKS if not leg.agonists(task)]
    if idle:
        raise InputError(label, f"no muscle of the leg acts in {', '.join(idle)} (every task needs an agonist)")
    return leg


def _declared_options(label: str, model: dict) -> ModelOptions | None:
    """``[model] force_length`` and ``parallel_elastic`` of a leg file: the options its parameters were
    fitted with (both, or neither)."""
    declared = [k for k in ("force_length", "parallel_elastic") if k in model]
    if not declared:
        return None
    if len(declared) == 1:
        raise InputError(label, "[model] declares the options its parameters were fitted with: give both "
                                "force_length and parallel_elastic")
    try:
        shape = ForceLengthShape(model["force_length"])
    except ValueError:
        raise InputError(label, f"[model] force_length must be one of {', '.join(s.value for s in ForceLengthShape)}") \
            from None
    if not isinstance(model["parallel_elastic"], bool):
        raise InputError(label, "[model] parallel_elastic must be true or false")
    return ModelOptions(shape, model["parallel_elastic"])


def options_for(leg: Leg | None, force_length: str | None = None, parallel_elastic: bool | None = None,
                where: str = "--force-length/--pee") -> ModelOptions:
    """The model options to evaluate ``leg`` with: those its parameters were fitted with
    (:attr:`Leg.options`), where it has them (an explicit other choice is an InputError), else the
    choices given, else the defaults (Gaussian, PEE on)."""
    if leg is not None and leg.options is not None:
        mine = leg.options
        if (force_length is not None and force_length != mine.force_length.value) or \
                (parallel_elastic is not None and parallel_elastic != mine.parallel_elastic):
            raise InputError(where, f"the parameters of {leg.name} were fitted with force_length = "
                                    f"{mine.force_length.value!r} and the PEE {'on' if mine.parallel_elastic else 'off'}: "
                                    "under other options they describe another muscle (leave the options out)")
        return mine
    return ModelOptions(ForceLengthShape(force_length or "gaussian"),
                        True if parallel_elastic is None else parallel_elastic)


def _warnings(label: str, entries) -> tuple:
    """A leg file's ``[[warnings]]`` (``code``, ``message``, optional ``muscle``): what the fit it was baked
    from warned of, repeated by every command that uses the leg (:attr:`Leg.warnings`)."""
    if not isinstance(entries, list) or not all(isinstance(w, dict) and isinstance(w.get("code"), str)
                                                and isinstance(w.get("message"), str) for w in entries):
        raise InputError(label, "[[warnings]] must be tables with a code and a message (text)")
    return tuple({"code": w["code"], "file": label, "muscle": w.get("muscle"), "message": w["message"]}
                 for w in entries)


def leg_toml(leg: Leg, source: str, name: str | None = None) -> str:
    """``leg`` as a leg TOML file (myocal's geometry convention) that :func:`load_leg` reads back unchanged."""

    def number(v):
        return repr(float(v) + 0.0)  # + 0.0: no "-0.0"

    lines = [f"# {source}", "[model]", f'name = "{name or leg.name}"', 'geometry_convention = "myocal"',
             f"reference_height_m = {number(leg.height_m)}",  # the height its lengths describe
             'source = "' + source.replace("\\", "\\\\").replace('"', '\\"') + '"']
    if leg.options is not None:  # the options its parameters were fitted with travel with them
        lines += [f'force_length = "{leg.options.force_length.value}"',
                  f"parallel_elastic = {'true' if leg.options.parallel_elastic else 'false'}"]
    lines.append("")
    for m in leg.muscles:
        lines.append(f"[muscles.{m.name}]")
        lines += [f"{key} = {number(value)}" for key, value in m.parameters.as_dict().items()]
        lines.append(f"muscle_tendon_length_neutral = {number(m.path.muscle_tendon_length_neutral)}")
        lines += [f"moment_arm_{j} = {number(r)}" for j, r in zip(JOINTS, m.path.moment_arms)]
        if m.path.polynomial is not None:
            lines.append("# Lm = sum c q_hip^i q_knee^j q_ankle^k (m; q in rad, myocal's convention): [i, j, k, c]")
            lines.append("path_polynomial = [" + ", ".join(f"[{i}, {j}, {k}, {number(c)}]"
                                                          for i, j, k, c in m.path.polynomial) + "]")
        lines.append("")
    for w in leg.warnings:  # they travel with the parameters
        lines += ["[[warnings]]", f"code = {_toml_string(w['code'])}", f"message = {_toml_string(w['message'])}"]
        lines += [f"muscle = {_toml_string(w['muscle'])}"] if w.get("muscle") else []
        lines.append("")
    return "\n".join(lines)


def _toml_string(text: str) -> str:
    return '"' + str(text).replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'


# ---------------------------------------------------------------------------
# CasADi functions of the whole leg
# ---------------------------------------------------------------------------

def _muscle_blocks(p, n_muscles):
    return [p[i * N_LEG_MUSCLE_PARAMETERS:(i + 1) * N_LEG_MUSCLE_PARAMETERS] for i in range(n_muscles)]


def _path(block, q, path: MusclePath | None = None):
    L0 = block[N_HILL_PARAMETERS]
    r = block[N_HILL_PARAMETERS + 1:N_HILL_PARAMETERS + 4]
    if path is not None and path.polynomial is not None:
        return path.symbolic(q)  # an anatomical path: fixed geometry, not in the parameter vector
    return L0 - ca.dot(r, q), r


@lru_cache(maxsize=None)
def state_function(n_muscles: int = 8, options: ModelOptions = ModelOptions(), paths: tuple | None = None) -> ca.Function:
    """Implicit state equation of the whole leg, ``f(x, xdot, u, p, q) = 0``.

    ``x = [a_1..a_n, Lce_1..Lce_n]`` (normalised Lce), ``xdot`` its rate, ``u``
    (n) excitations, ``p`` the leg parameter vector (:meth:`Leg.parameter_vector`),
    ``q`` (3) joint angles in rad (myocal convention).  Outputs ``f`` (2n),
    ``force`` (n, N) and ``moment`` (3, N m: hip flexion, knee flexion, ankle
    dorsiflexion).
    """
    muscle = hill.state_function(options.force_length, options.parallel_elastic)
    x = ca.SX.sym("x", 2 * n_muscles)
    xdot = ca.SX.sym("xdot", 2 * n_muscles)
    u = ca.SX.sym("u", n_muscles)
    p = ca.SX.sym("p", N_LEG_MUSCLE_PARAMETERS * n_muscles)
    q = ca.SX.sym("q", 3)
    f_act, f_force, forces, moment = [], [], [], ca.SX.zeros(3)
    for i, block in enumerate(_muscle_blocks(p, n_muscles)):
        lm, r = _path(block, q, paths[i] if paths else None)
        f, force = muscle(ca.vertcat(x[i], x[n_muscles + i]), ca.vertcat(xdot[i], xdot[n_muscles + i]),
                          u[i], block[:N_HILL_PARAMETERS], lm)
        f_act.append(f[0])
        f_force.append(f[1])
        forces.append(force)
        moment += r * force
    return ca.Function("leg8_state", [x, xdot, u, p, q],
                       [ca.vertcat(*f_act, *f_force), ca.vertcat(*forces), moment],
                       ["x", "xdot", "u", "p", "q"], ["f", "force", "moment"])


@lru_cache(maxsize=None)
def isometric_function(n_muscles: int = 8, options: ModelOptions = ModelOptions(), paths: tuple | None = None) -> ca.Function:
    """Isometric force balance of the whole leg at given fibre lengths.

    Inputs ``lce`` (n, normalised), ``a`` (n), ``p`` (leg parameter vector), ``q``
    (3, rad).  Outputs ``residual`` (n, Fmax; zero at equilibrium), ``force`` (n, N)
    and ``moment`` (3, N m).  With the residuals as equality constraints and ``lce``
    as decision variables this is how the maximal isometric moment enters an NLP;
    ``.map(N)`` evaluates a whole data set in one call.
    """
    muscle = hill.isometric_function(options.force_length, options.parallel_elastic)
    lce = ca.SX.sym("lce", n_muscles)
    a = ca.SX.sym("a", n_muscles)
    p = ca.SX.sym("p", N_LEG_MUSCLE_PARAMETERS * n_muscles)
    q = ca.SX.sym("q", 3)
    residuals, forces, moment = [], [], ca.SX.zeros(3)
    for i, block in enumerate(_muscle_blocks(p, n_muscles)):
        lm, r = _path(block, q, paths[i] if paths else None)
        out = muscle(lce=lce[i], a=a[i], lm=lm, p=block[:N_HILL_PARAMETERS])
        residuals.append(out["residual"])
        forces.append(out["force"])
        moment += r * out["force"]
    return ca.Function("leg8_isometric", [lce, a, p, q],
                       [ca.vertcat(*residuals), ca.vertcat(*forces), moment],
                       ["lce", "a", "p", "q"], ["residual", "force", "moment"])
