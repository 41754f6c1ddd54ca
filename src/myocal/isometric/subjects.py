"""Subjects as data: ``subjects/<id>/subject.toml`` and ``subjects/<id>/isometric.csv``.

Format (a contract other tools rely on):

* ``subject.toml``: at least ``id`` (string, equal to the folder name),
  ``body_mass_kg``, ``height_m``, ``source``; optional ``sex``, ``age_group``,
  ``notes`` and an ``[assumptions]`` table (e.g. the posture of untested joints).
* ``isometric.csv``: header exactly
  ``task,hip_flexion_deg,knee_flexion_deg,ankle_dorsiflexion_deg,moment_Nm``, one
  measured point per row; ``task`` is one of the six task names of
  :class:`myocal.body.leg.Task`; ``moment_Nm`` is positive in the task's direction.
  An optional last column ``moment_sd_Nm`` gives each point's standard deviation (a
  measurement's, or a group curve's between-subject SD), used by problems that declare
  ``[objective] noise_sd_from_data = true``.
* ``passive.csv`` (optional; then ``isometric.csv`` is optional): passive joint moments with
  every muscle relaxed, header ``moving_joint,hip_flexion_deg,knee_flexion_deg,
  ankle_dorsiflexion_deg,moment_Nm`` (optionally ``moment_sd_Nm``); ``moving_joint`` is
  ``hip``, ``knee`` or ``ankle``; the moment is positive in the moving joint's flexion /
  dorsiflexion direction.  Its points enter every fit as the passive tasks
  ``passive_hip``, ``passive_knee``, ``passive_ankle`` (:class:`myocal.body.leg.PassiveTask`).

Loading validates everything and raises :class:`myocal.errors.InputError` naming
the file, line (and column) and what was expected.
"""

from __future__ import annotations

import csv
import difflib
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..body.leg import ALL_TASKS, ANGLE_COLUMNS, PASSIVE_TASKS, TASKS, Task
from ..errors import InputError
from ..fileio import atomic_write_text, parse_number, parse_user_toml, read_user_text

SUBJECT_FILE = "subject.toml"
ISOMETRIC_FILE = "isometric.csv"
ISOMETRIC_HEADER = ("task",) + ANGLE_COLUMNS + ("moment_Nm",)
SD_COLUMN = "moment_sd_Nm"  #: optional, after moment_Nm
PASSIVE_FILE = "passive.csv"
PASSIVE_HEADER = ("moving_joint",) + ANGLE_COLUMNS + ("moment_Nm",)
#: Physiological joint ranges accepted in data files, degrees (myocal convention).
ANGLE_LIMITS_DEG = {
    "hip_flexion_deg": (-40.0, 140.0),
    "knee_flexion_deg": (-15.0, 160.0),
    "ankle_dorsiflexion_deg": (-70.0, 50.0),
}
_TASK_NAMES = {t.value: t for t in TASKS}
_MOVING_JOINTS = {t.joint: t for t in PASSIVE_TASKS}

#: what a subject id (= its folder name) may be made of
SUBJECT_ID = re.compile(r"[^\W_][\w .+-]{0,99}")


@dataclass
class IsometricData:
    """Maximal isometric joint moments of one subject."""

    tasks: tuple[Task, ...]  #: task of each point
    angles_deg: np.ndarray  #: (N, 3) hip flexion, knee flexion, ankle dorsiflexion
    moment_Nm: np.ndarray  #: (N,) positive in the task's direction
    lines: tuple[int, ...] = ()  #: line of each point in its file
    moment_sd_Nm: np.ndarray | None = None  #: (N,) SD of each point, when the file gives one

    @property
    def postures_rad(self) -> np.ndarray:
        return np.radians(self.angles_deg)

    def select(self, task: Task) -> "IsometricData":
        idx = [i for i, t in enumerate(self.tasks) if t is task]
        return IsometricData(tuple(self.tasks[i] for i in idx), self.angles_deg[idx], self.moment_Nm[idx],
                             tuple(self.lines[i] for i in idx) if self.lines else (),
                             None if self.moment_sd_Nm is None else self.moment_sd_Nm[idx])

    @property
    def task_set(self) -> tuple[Task, ...]:
        """The tasks present: maximal isometric tasks first, then passive sweeps."""
        return tuple(t for t in ALL_TASKS if t in self.tasks)

    def joined(self, other: "IsometricData") -> "IsometricData":
        """This data followed by ``other`` (e.g. isometric.csv then passive.csv)."""
        if self.moment_sd_Nm is None and other.moment_sd_Nm is None:
            sd = None
        else:
            sd = np.concatenate([self.moment_sd_Nm if self.moment_sd_Nm is not None else np.full(len(self), np.nan),
                                 other.moment_sd_Nm if other.moment_sd_Nm is not None else np.full(len(other), np.nan)])
        return IsometricData(self.tasks + other.tasks, np.vstack([self.angles_deg, other.angles_deg]),
                             np.concatenate([self.moment_Nm, other.moment_Nm]), self.lines + other.lines, sd)

    def __len__(self) -> int:
        return len(self.tasks)


@dataclass
class Subject:
    id: str
    body_mass_kg: float
    height_m: float
    source: str
    data: IsometricData
    path: Path
    sex: str | None = None
    age_group: str | None = None
    assumptions: dict = field(default_factory=dict)
    extra: dict = field(default_factory=dict)
    #: suspicious but possible features of the data: ``{"code", "message", "file"}`` each
    warnings: list = field(default_factory=list)


#: Largest maximal isometric joint moment accepted, N m per kg of body mass.  Measured maximal
#: moments of adults stay below ~5 N m/kg (knee extension of trained men ~3.5-4 N m/kg; Anderson,
#: Madigan & Nussbaum 2007); twice that allows for the strongest subjects.
MAX_MOMENT_PER_KG = 10.0
#: Smallest peak moment of a subject accepted, N m per kg: below it the file is in another unit
#: (kN m) or not maximal efforts (the weakest task of frail adults stays above ~0.1 N m/kg).
MIN_PEAK_MOMENT_PER_KG = 0.05
#: Smallest peak of a passive-moment file accepted, N m per kg (Silder et al. 2007: about 0.9 N m/kg
#: at the hip's ends): below it the file is in kN m.
MIN_PEAK_PASSIVE_MOMENT_PER_KG = 0.01


def check_plausibility(data: IsometricData, body_mass_kg: float, path: Path) -> list[dict]:
    """Errors for numbers no human produces or that are in another unit; warnings for what is odd.

    Errors: a moment above :data:`MAX_MOMENT_PER_KG`; a subject whose largest moment is below
    :data:`MIN_PEAK_MOMENT_PER_KG` (kN m?); angles that all lie within +-3.2 while they vary
    (radians under ``_deg``).  Warning: a task whose moments are negative at more than half of its
    points (moments are positive in the task's direction: a sign convention?).
    """
    magnitude = np.abs(data.moment_Nm)
    if not magnitude.max() > 0:
        raise InputError(path, "every moment_Nm is 0: missing data?")
    if data.moment_sd_Nm is not None and np.nanmax(data.moment_sd_Nm) > MAX_MOMENT_PER_KG * body_mass_kg:
        k = int(np.nanargmax(data.moment_sd_Nm))
        raise InputError(path, f"moment_sd_Nm {data.moment_sd_Nm[k]:g} N m is larger than any joint moment "
                               f"({MAX_MOMENT_PER_KG:g} N m per kg): a unit or a typo?",
                         line=data.lines[k] if data.lines else None, column=6)
    worst = int(np.argmax(magnitude))
    if magnitude[worst] > MAX_MOMENT_PER_KG * body_mass_kg:
        raise InputError(path, f"moment_Nm {data.moment_Nm[worst]:g} N m is {magnitude[worst] / body_mass_kg:.3g} N m "
                               f"per kg of body mass ({body_mass_kg:g} kg); maximal joint moments stay below about "
                               f"{MAX_MOMENT_PER_KG:g} N m/kg: a unit or a typo?", line=data.lines[worst] if data.lines
                         else None, column=5)
    passive_only = all(t.passive for t in data.task_set)
    if passive_only and magnitude.max() < MIN_PEAK_PASSIVE_MOMENT_PER_KG * body_mass_kg:
        raise InputError(path, f"moment_Nm is at most {magnitude.max():.3g} N m ({magnitude.max() / body_mass_kg:.2g} "
                               f"N m/kg for {body_mass_kg:g} kg); passive moments at the ends of a joint's range reach "
                               "0.1-1 N m/kg: are the moments in kN m? (the column must be N m)")
    if magnitude.max() < MIN_PEAK_MOMENT_PER_KG * body_mass_kg and not passive_only:
        raise InputError(path, f"moment_Nm is at most {magnitude.max():.3g} N m ({magnitude.max() / body_mass_kg:.2g} "
                               f"N m/kg for {body_mass_kg:g} kg); maximal joint moments are 0.3-5 N m/kg: are the "
                               "moments in kN m? (the column must be N m)")
    angles = data.angles_deg
    varying = any(np.unique(angles[:, c]).size >= 3 for c in range(3))
    if varying and np.abs(angles).max() <= 3.2:
        raise InputError(path, f"all joint angles lie within {np.abs(angles).max():.3g} deg while they vary: the "
                               "_deg columns look like radians (multiply by 180/pi)")
    for task in data.task_set:
        m = np.abs(data.select(task).moment_Nm)
        if m.max() < 1e-3 * magnitude.max():
            raise InputError(path, f"every moment_Nm of {task.value} is (nearly) zero ({m.max():.3g} N m at most, "
                                   f"against {magnitude.max():.3g} N m elsewhere): missing data? leave the task out")
    warnings = []
    for task in data.task_set:
        if task.passive:
            warnings += _passive_sign(data, task, path)
            continue
        m = data.select(task).moment_Nm
        negative = int(np.count_nonzero(m < 0))
        if negative > m.size / 2:
            warnings.append({"code": "moment_sign", "file": str(path), "message":
                             f"moment_Nm of {task.value} is negative at {negative} of {m.size} points: sign "
                             "convention? (moments are positive in the task's direction)"})
    return warnings


def read_isometric_csv(path) -> IsometricData:
    """Read and validate an ``isometric.csv`` file."""
    return _read_points(path, ISOMETRIC_HEADER, _TASK_NAMES, "isometric data file")


#: the codes of the warnings a subject's data raise on loading (:attr:`Subject.warnings`)
DATA_WARNING_CODES = ("moment_sign", "passive_moment_sign", "subject_key")

#: joint angle column of each passive sweep's moving joint
_MOVING_COLUMN = {"passive_hip": 0, "passive_knee": 1, "passive_ankle": 2}
_ANGLE_NAME = {"passive_hip": "hip flexion", "passive_knee": "knee flexion", "passive_ankle": "ankle dorsiflexion"}


def _passive_sign(data: IsometricData, task, path: Path) -> list[dict]:
    """A passive moment resists the joint's deviation, so along a sweep it falls as the moving joint flexes
    (positive at the extended end, negative at the flexed one; Silder et al. 2007: Spearman rho -0.90 to
    -0.97 over their sweeps).  A sweep whose moment *rises* with the flexion angle has the opposite sign
    convention (extension positive), or another joint's angle in the moving joint's column."""
    from scipy.stats import spearmanr

    sweep = data.select(task)
    angle = sweep.angles_deg[:, _MOVING_COLUMN[task.value]]
    if sweep.moment_Nm.size < 5 or np.unique(angle).size < 3 or np.ptp(sweep.moment_Nm) == 0:
        return []
    rho = float(spearmanr(angle, sweep.moment_Nm)[0])
    if not rho > 0.5:
        return []
    return [{"code": "passive_moment_sign", "file": str(path), "message":
             f"the passive moment of {task.value} rises with the {_ANGLE_NAME[task.value]} angle (Spearman "
             f"rho {rho:.2f} over {sweep.moment_Nm.size} points): a passive moment resists the deviation and falls "
             "as the joint flexes; is it positive in the extension direction here? (passive.csv moments are "
             "positive in the flexion / dorsiflexion direction)"}]


def read_passive_csv(path) -> IsometricData:
    """Read and validate a ``passive.csv`` file (its points as passive tasks)."""
    return _read_points(path, PASSIVE_HEADER, _MOVING_JOINTS, "passive moment file")


def _read_points(path, header_names, kinds, what) -> IsometricData:
    path = Path(path)
    text = read_user_text(path, what)
    rows = [(i + 1, row) for i, row in enumerate(csv.reader(text.splitlines()))]
    rows = [(n, r) for n, r in rows if r and any(c.strip() for c in r) and not r[0].lstrip().startswith("#")]
    if not rows:
        raise InputError(path, f"empty file; expected the header {','.join(header_names)} and data rows")
    header_line, header = rows[0]
    header = [h.strip() for h in header]
    with_sd = bool(header) and header[-1] == SD_COLUMN
    if with_sd:
        header = header[:-1]
    missing = [c for c in header_names if c not in header]
    extra = [c for c in header if c not in header_names]
    if missing or extra or len(header) != len(header_names):
        parts = []
        if missing:
            parts.append(f"missing column(s) {', '.join(missing)}")
        if extra:
            parts.append(f"unexpected column(s) {', '.join(extra)}")
        if not parts:
            parts.append("duplicate column names")
        raise InputError(path, f"{'; '.join(parts)}; expected the header {','.join(header_names)} "
                               f"(optionally then {SD_COLUMN})", line=header_line)
    if tuple(header) != header_names:
        raise InputError(path, f"columns in the wrong order; expected {','.join(header_names)}", line=header_line)
    if len(rows) == 1:
        raise InputError(path, "no data rows after the header", line=header_line)

    tasks, angles, moments, lines, sds = [], [], [], [], []
    seen: dict[tuple, int] = {}
    columns = header_names + ((SD_COLUMN,) if with_sd else ())
    for line, row in rows[1:]:
        if len(row) != len(columns):
            raise InputError(path, f"expected {len(columns)} fields, found {len(row)}", line=line)
        name = row[0].strip()
        if name not in kinds:
            raise InputError(path, f"unknown {header_names[0].replace('_', ' ')} {name!r}; expected one of "
                                   f"{', '.join(kinds)}", line=line, column=1)
        values = []
        for col, (column, cell) in enumerate(zip(columns[1:], row[1:]), start=2):
            try:
                value = parse_number(cell)
            except ValueError:
                raise InputError(path, f"column {column}: expected a number, found {cell.strip()!r}",
                                 line=line, column=col) from None
            if not math.isfinite(value):
                raise InputError(path, f"column {column}: expected a finite number, found {cell.strip()!r}",
                                 line=line, column=col)
            if column in ANGLE_LIMITS_DEG:
                lo, hi = ANGLE_LIMITS_DEG[column]
                if not lo <= value <= hi:
                    raise InputError(path, f"column {column}: {value:g} deg is outside the physiological range "
                                           f"{lo:g}..{hi:g} deg", line=line, column=col)
            if column == SD_COLUMN and not value >= 1e-6:
                raise InputError(path, f"column {column}: a standard deviation must be positive (1e-6 N m at least), "
                                       f"found {value:g}", line=line, column=col)
            values.append(value)
        key = (name, *values[:3])
        if key in seen:
            raise InputError(path, f"duplicate point: {header_names[0].replace('_', ' ')} {name} at the same angles "
                                   f"as line {seen[key]}", line=line)
        seen[key] = line
        tasks.append(kinds[name])
        angles.append(values[:3])
        moments.append(values[3])
        sds.append(values[4] if with_sd else np.nan)
        lines.append(line)
    return IsometricData(tuple(tasks), np.array(angles, dtype=float), np.array(moments, dtype=float), tuple(lines),
                         np.array(sds, dtype=float) if with_sd else None)


def sweeps(subject: Subject, task) -> list[np.ndarray]:
    """Indices of the points of each sweep of ``task`` (the task's joint varied, the other joints fixed),
    sorted by the task's angle."""
    data = subject.data
    idx = np.array([i for i, t in enumerate(data.tasks) if t is task])
    if idx.size == 0:
        return []
    j = task.joint_index
    others = [c for c in range(3) if c != j]
    keys = {}
    for i in idx:
        keys.setdefault(tuple(np.round(data.angles_deg[i, others], 6)), []).append(i)
    return [np.array(sorted(v, key=lambda i: data.angles_deg[i, j])) for v in keys.values()]


def _toml_position(text: str, key: str) -> int | None:
    for i, line in enumerate(text.splitlines(), start=1):
        if line.strip().startswith(key):
            return i
    return None


def load_subject(folder) -> Subject:
    """Load and validate one subject folder."""
    folder = Path(folder)
    meta_path = folder / SUBJECT_FILE
    if not folder.is_dir():
        raise InputError(folder, "not a folder; expected a subject folder with subject.toml and isometric.csv")
    if not meta_path.is_file():
        raise InputError(meta_path, "missing; every subject folder needs subject.toml" + _misnamed(folder))
    text = read_user_text(meta_path, "subject file")
    meta = parse_user_toml(meta_path, text, "subject file")
    for key, kind in (("id", str), ("body_mass_kg", (int, float)), ("height_m", (int, float)), ("source", str)):
        if key not in meta:
            raise InputError(meta_path, f"missing required key {key!r}")
        if not isinstance(meta[key], kind) or isinstance(meta[key], bool):
            expected = "a string" if kind is str else "a number"
            raise InputError(meta_path, f"{key} must be {expected}, found {meta[key]!r}", line=_toml_position(text, key))
    if meta["id"] != folder.name:
        raise InputError(meta_path, f"id {meta['id']!r} differs from the folder name {folder.name!r}",
                         line=_toml_position(text, "id"))
    if not SUBJECT_ID.fullmatch(meta["id"]):
        # ids become CSV cells, JSON keys, file names and table cells of the reports
        raise InputError(meta_path, f"id {meta['id']!r}: expected letters, digits, spaces and _ . + - only, "
                                    "starting with a letter or digit", line=_toml_position(text, "id"))
    if not 20 <= meta["body_mass_kg"] <= 250:
        raise InputError(meta_path, f"body_mass_kg {meta['body_mass_kg']} is outside 20..250 kg",
                         line=_toml_position(text, "body_mass_kg"))
    if not 1.0 <= meta["height_m"] <= 2.3:
        raise InputError(meta_path, f"height_m {meta['height_m']} is outside 1.0..2.3 m",
                         line=_toml_position(text, "height_m"))
    assumptions = meta.get("assumptions", {})
    if not isinstance(assumptions, dict):
        raise InputError(meta_path, "assumptions must be a table", line=_toml_position(text, "assumptions"))
    has_active, has_passive = (folder / ISOMETRIC_FILE).is_file(), (folder / PASSIVE_FILE).is_file()
    if not has_active and not has_passive:
        raise InputError(folder / ISOMETRIC_FILE, f"missing; a subject needs {ISOMETRIC_FILE} (maximal isometric "
                                                  f"moments), {PASSIVE_FILE} (passive moments) or both")
    warnings, data = [], None
    if has_active:
        data = read_isometric_csv(folder / ISOMETRIC_FILE)
        warnings += check_plausibility(data, float(meta["body_mass_kg"]), folder / ISOMETRIC_FILE)
    if has_passive:
        passive = read_passive_csv(folder / PASSIVE_FILE)
        warnings += check_plausibility(passive, float(meta["body_mass_kg"]), folder / PASSIVE_FILE)
        data = passive if data is None else data.joined(passive)
    known = {"id", "body_mass_kg", "height_m", "source", "sex", "age_group", "assumptions"}
    for key in set(meta) - known:
        near = difflib.get_close_matches(key, sorted(known | {"notes"}), n=1, cutoff=0.75)
        if near and near[0] != key:
            warnings.append({"code": "subject_key", "file": str(meta_path), "message":
                             f"unknown key {key!r} is kept as extra information; did you mean {near[0]!r}?"})
    return Subject(meta["id"], float(meta["body_mass_kg"]), float(meta["height_m"]), meta["source"], data, folder,
                   meta.get("sex"), meta.get("age_group"), assumptions, {k: v for k, v in meta.items() if k not in known},
                   warnings)


def _misnamed(folder: Path) -> str:
    """A hint when a subject file is there under another spelling (``Subject.toml``)."""
    near = [c.name for c in folder.iterdir() if c.is_file() and c.name.lower() == SUBJECT_FILE and c.name != SUBJECT_FILE] \
        if folder.is_dir() else []
    return f" (found {near[0]}; the name is case-sensitive: {SUBJECT_FILE})" if near else ""


def subject_folders(paths) -> list[Path]:
    """Expand paths that are subject folders or folders of subject folders.

    In a folder of subject folders every sub-folder must be a subject (hidden ones, ``.name``,
    excepted): one without ``subject.toml`` is an error, never silently left out.
    """
    found: list[Path] = []
    for p in map(Path, paths):
        if (p / SUBJECT_FILE).is_file():
            found.append(p)
        elif p.is_dir():
            children = sorted(c for c in p.iterdir() if c.is_dir() and not c.name.startswith("."))
            if not children:
                raise InputError(p, f"is neither a subject folder (no {SUBJECT_FILE}{_misnamed(p)}) nor a folder "
                                    f"of subject folders (<id>/{SUBJECT_FILE} inside)")
            for c in children:
                if not (c / SUBJECT_FILE).is_file():
                    raise InputError(c / SUBJECT_FILE, "missing: every folder in a folder of subject folders must "
                                                       f"be a subject{_misnamed(c)}; move other folders elsewhere")
            found.extend(children)
        elif p.is_file():
            raise InputError(p, "is a file; expected a subject folder (holding subject.toml and isometric.csv) or "
                                "a folder of subject folders")
        else:
            raise InputError(p, "no such folder")
    return found


def load_subjects(paths) -> list[Subject]:
    """Load every subject found under ``paths``; ids must be unique."""
    subjects = [load_subject(f) for f in subject_folders(paths)]
    ids: dict[str, Path] = {}
    for s in subjects:
        if s.id in ids:
            raise InputError(s.path, f"subject id {s.id!r} also used by {ids[s.id]}")
        ids[s.id] = s.path
    return subjects


def write_passive_csv(path, tasks, angles_deg, moment_Nm) -> None:
    """Write passive points (:class:`myocal.body.leg.PassiveTask`) in the ``passive.csv`` format, atomically."""
    lines = [",".join(PASSIVE_HEADER)]
    for t, ang, m in zip(tasks, np.asarray(angles_deg), np.asarray(moment_Nm)):
        lines.append(f"{t.joint},{ang[0]:.6g},{ang[1]:.6g},{ang[2]:.6g},{m:.6f}")
    atomic_write_text(path, "\n".join(lines) + "\n")


def write_isometric_csv(path, tasks, angles_deg, moment_Nm, moment_sd_Nm=None) -> None:
    """Write points in the ``isometric.csv`` format (with the ``moment_sd_Nm`` column when given), atomically."""
    lines = [",".join(ISOMETRIC_HEADER + ((SD_COLUMN,) if moment_sd_Nm is not None else ()))]
    sds = np.asarray(moment_sd_Nm) if moment_sd_Nm is not None else [None] * len(tasks)
    for t, ang, m, sd in zip(tasks, np.asarray(angles_deg), np.asarray(moment_Nm), sds):
        name = t.value if isinstance(t, Task) else str(t)
        lines.append(f"{name},{ang[0]:.6g},{ang[1]:.6g},{ang[2]:.6g},{m:.6f}" + (f",{sd:.6f}" if sd is not None else ""))
    atomic_write_text(path, "\n".join(lines) + "\n")


def file_digest(paths) -> str:
    """sha256 of the names and bytes of ``paths``, in the order given."""
    import hashlib

    h = hashlib.sha256()
    for p in paths:
        h.update(Path(p).name.encode())
        h.update(Path(p).read_bytes())
    return h.hexdigest()


def subject_digest(subject: Subject) -> str:
    """sha256 of a subject's files (recorded in fit.json, checked by a resumed cohort and by ``design``: the
    same data)."""
    return file_digest(sorted(f for f in Path(subject.path).iterdir() if f.is_file() and not f.name.startswith(".")))
