"""Synthetic subjects: isometric data generated from a known parameter set.

Used by tests, benchmarks and ``myocal synth``: the data are written in the subject
format (``subject.toml`` + ``isometric.csv``) so that every tool reads them exactly
as it reads measured data.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..body.leg import ALL_TASKS, ANGLE_COLUMNS, Leg, ModelOptions, Task
from ..fileio import atomic_write_text, result_folder
from .effects import make_effect
from .assembly import assemble
from .nlp import equilibrium_start
from .resolution import FreeParameter, Identification
from .problem import ProblemSpec
from .subjects import IsometricData, Subject, write_isometric_csv, write_passive_csv

#: Default sweep of each joint, deg, and the postures of the other joints that make
#: bi-articular muscles identifiable (hip tasks at several knee angles, etc.).
DEFAULT_SWEEP_DEG = {"hip": (-20.0, 60.0), "knee": (0.0, 100.0), "ankle": (-30.0, 25.0)}
DEFAULT_OTHER_DEG = {
    "hip": {"knee_flexion_deg": (0.0, 45.0, 90.0), "ankle_dorsiflexion_deg": (0.0,)},
    "knee": {"hip_flexion_deg": (0.0, 45.0, 90.0), "ankle_dorsiflexion_deg": (0.0,)},
    "ankle": {"hip_flexion_deg": (0.0,), "knee_flexion_deg": (0.0, 45.0, 90.0)},
}


def posture_grid(task: Task, points_per_sweep: int = 9, sweep_deg=None, other_deg=None) -> np.ndarray:
    """(N, 3) postures in deg: the task's joint swept, the other joints on a small grid."""
    joint = task.value.split("_")[0]
    lo, hi = (sweep_deg or DEFAULT_SWEEP_DEG)[joint]
    others = (other_deg or DEFAULT_OTHER_DEG)[joint]
    sweep = np.linspace(lo, hi, points_per_sweep)
    names = list(others)
    grids = np.meshgrid(sweep, *[np.asarray(others[n], dtype=float) for n in names], indexing="ij")
    columns = {task.angle_column: grids[0].ravel()}
    for n, g in zip(names, grids[1:]):
        columns[n] = g.ravel()
    return np.column_stack([columns[c] for c in ANGLE_COLUMNS])


def physiological_truth(leg: Leg, points_per_sweep: int = 7, span: float = 0.7, centre: float = 1.1,
                        sweep_deg=None, other_deg=None) -> Leg:
    """A truth for generated data that a physiological fit can recover: ``leg`` with each muscle's optimal
    CE length and SEE slack length moved so that, fully active at every agonist posture of the grid
    (:func:`posture_grid`), its fibre stays inside the default operating range
    (:mod:`myocal.isometric.operating_range`).

    The gait2d leg's constant moment arms sweep the muscle-tendon length of a bi-articular muscle over more
    than its optimal length on this grid (hamstrings 0.19 m, 1.85 Lceopt), so its published values put
    fibres at negative lengths there (hamstrings -0.37..1.41 Lceopt).  Here ``Lceopt = max(Lceopt, span of
    Lm / span)`` and ``SEEslack (1 + umax) = mid-range Lm - centre Lceopt`` (a stiff tendon near Fmax),
    which puts every active fibre of the grid near ``centre +- span / 2`` (0.75..1.45 Lceopt for the
    defaults; a margin for the between-subject spread of a generated cohort).  Widths, Fmax and paths stay as
    given.  A truth for generated data, not a measured set.
    """
    lengths: dict = {m.name: [] for m in leg.muscles}
    for task in ALL_TASKS:
        if task.passive:
            continue
        q = np.radians(posture_grid(task, points_per_sweep, sweep_deg, other_deg))
        lm = leg.muscle_tendon_lengths(q)
        active = leg.activations(task)
        for i, m in enumerate(leg.muscles):
            if active[i] > 0 and m.spans(task.joint_index):
                lengths[m.name].append(lm[:, i])
    optimal, slack = {}, {}
    for m in leg.muscles:
        if not lengths[m.name]:
            continue
        lm = np.concatenate(lengths[m.name])
        p = m.parameters
        optimal[m.name] = max(p.optimal_fiber_length, float(np.ptp(lm)) / span)
        slack[m.name] = (float(lm.min() + lm.max()) / 2 - centre * optimal[m.name]) / (1 + p.tendon_strain_at_max_force)
    return leg.with_muscle_parameters(optimal_fiber_length=optimal, tendon_slack_length=slack)


@dataclass
class SyntheticSubject:
    id: str
    height_m: float
    body_mass_kg: float
    strength_scale: float = 1.0
    noise_sd_Nm: float = 0.0
    #: the subject's own Hill parameter values at the reference height, ``(name, muscle) -> value``
    #: (drawn from a population); the others are the parameter set's
    parameters: dict = field(default_factory=dict)

    @property
    def truth(self) -> dict:
        """The subject's true values by label (``strength_scale``, ``tendon_slack_length[soleus]``)."""
        return {"strength_scale": self.strength_scale,
                **{f"{name}[{muscle}]": v for (name, muscle), v in self.parameters.items()}}


def random_subjects(n: int, rng, noise_sd_Nm: float = 0.0) -> list[SyntheticSubject]:
    """``n`` generated subjects: height uniform in 1.6-1.9 m, body mass 25 kg/m^2 x height^2,
    strength scale uniform in 0.6-1.1 (ids ``synth00``, ``synth01``, ...)."""
    digits = max(2, len(str(n - 1)))
    subjects = []
    for k in range(n):
        height = float(rng.uniform(1.6, 1.9))
        subjects.append(SyntheticSubject(f"synth{k:0{digits}d}", round(height, 3), round(25 * height**2, 1),
                                         round(float(rng.uniform(0.6, 1.1)), 3), noise_sd_Nm))
    return subjects


def write_synthetic_subject(folder, leg: Leg, subject: SyntheticSubject, options: ModelOptions, postures_deg: dict,
                            rng=None, provenance: str = "") -> Path:
    """Write one generated subject (no planted effect) in the subject format."""
    return write_with_effects(folder, leg, [subject], options, postures_deg, {}, rng, provenance)[0]


def write_with_effects(folder, leg: Leg, subjects: list[SyntheticSubject], options: ModelOptions, postures_deg: dict,
                       effects: dict, rng=None, provenance: str = "") -> list[Path]:
    """Generated subjects with planted effects, computed through the identification model itself.

    ``postures_deg`` maps tasks (maximal isometric ones, written to isometric.csv, and passive
    sweeps, :class:`myocal.body.leg.PassiveTask`, written to passive.csv; those need the PEE on)
    to (N, 3) postures.  ``effects`` maps effect names to parameter values (see
    :func:`myocal.isometric.effects.planted_values`).  The moments are those of the same NLP
    model the loop fits (one code path), at the true parameters, plus noise.
    """
    rng = rng or np.random.default_rng(0)
    folder = Path(folder)
    in_memory = []
    for s in subjects:
        tasks, angles = [], []
        for task in ALL_TASKS:
            if task in postures_deg:
                q = np.atleast_2d(np.asarray(postures_deg[task], dtype=float))
                tasks += [task] * len(q)
                angles.append(q)
        angles = np.vstack(angles)
        in_memory.append(Subject(s.id, s.body_mass_kg, s.height_m, "synthetic",
                                 IsometricData(tuple(tasks), angles, np.zeros(len(tasks))), folder / s.id))
    spec = ProblemSpec(Path("synthetic.toml"), "synthetic", "", "published", options, (), (), (), "none", {})
    # strength scales and the subjects' own values as free parameters fixed at the truth (start = truth)
    free = [FreeParameter("strength_scale", None, s.id, s.strength_scale, 0.0, 10.0, 1.0) for s in subjects]
    free += [FreeParameter(name, muscle, s.id, v, -np.inf, np.inf, abs(v) or 1.0)
             for s in subjects for (name, muscle), v in s.parameters.items()]
    ident = Identification(spec, leg, in_memory, free)
    for name, values in effects.items():
        effect = make_effect(name)
        ident = ident.with_effect(effect, {f"{name}.{k}": v for k, v in values.items()})
    asm = assemble(ident)
    x = equilibrium_start(ident, asm, np.array([f.start / f.scale for f in ident.free]))
    if x is None:
        raise RuntimeError("no isometric equilibrium for the planted model")
    moments = np.asarray(asm.moment_fn(x)).ravel()
    written = []
    offset = 0
    for s, subj in zip(subjects, in_memory):
        n = len(subj.data)
        m = moments[offset:offset + n] + s.noise_sd_Nm * rng.standard_normal(n)
        offset += n
        out = folder / s.id
        planted = "; ".join(f"{k}: " + ", ".join(f"{p} = {v:.6g}" for p, v in vals.items())
                            for k, vals in effects.items()) or "none"
        toml = "\n".join([
            "# Generated by myocal.isometric.synth; do not edit by hand.",
            f'id = "{s.id}"', f"body_mass_kg = {s.body_mass_kg}", f"height_m = {s.height_m}",
            f'source = "synthetic: myocal synth from parameter set {leg.name}{"; " + provenance if provenance else ""}"',
            "", "[assumptions]",
            f'generated = "strength_scale {s.strength_scale}, noise sd {s.noise_sd_Nm} N m, force-length '
            f'{options.force_length.value}, PEE {"on" if options.parallel_elastic else "off"}"',
            f'planted_effects = "{planted}"',
        ]) + "\n"
        if s.parameters:
            toml += ("\n# the true values this subject was generated with (reference height; lengths scale with "
                     "height_m)\n[truth]\n" + "\n".join(f'"{k}" = {v!r}' for k, v in s.truth.items()) + "\n")
        with result_folder(out, "synthetic-subject") as tmp:  # a subject folder is complete or absent
            atomic_write_text(tmp / "subject.toml", toml)
            active = np.array([not t.passive for t in subj.data.tasks])
            if active.any():
                write_isometric_csv(tmp / "isometric.csv", [t for t in subj.data.tasks if not t.passive],
                                    subj.data.angles_deg[active], m[active])
            if not active.all():
                write_passive_csv(tmp / "passive.csv", [t for t in subj.data.tasks if t.passive],
                                  subj.data.angles_deg[~active], m[~active])
        written.append(out)
    return written
