"""Build the four shipped subjects from Anderson, Madigan & Nussbaum (2007), Table 3.

Run from the repository root:  python scripts/build_anderson2007_subjects.py [--out subjects]

Each subject is one of the four groups (male/female x 18-25/55-65).  For each of the six
tasks the isometric maximal moment ``T = C1 m g h cos(C2 (theta - C3)) + T_P(theta)`` is
evaluated on a 5-degree grid over the tested range of the task's joint; the other joints sit
at a declared posture.  Everything that is not in the source (body size, the posture of the
untested joints, the angle range) is an assumption written into each subject.toml.

The ``moment_sd_Nm`` column is the between-subject SD of the group's curve at each angle,
propagated to first order from the coefficient SDs of Table 3 (``anderson2007_table3_sd.csv``)
as if the coefficients were independent (the paper gives no covariances):
``sd_T^2 = sum_c (dT/dc)^2 sd_c^2`` over C1, C2, C3, B1, k1, B2, k2.
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import numpy as np

from myocal.fileio import atomic_write_text
from myocal.body.leg import ANGLE_COLUMNS, Task
from myocal.isometric.subjects import write_isometric_csv

ROOT = Path(__file__).resolve().parents[1]
TABLE = ROOT / "data" / "anderson2007" / "anderson2007_table3_mean.csv"
SD_TABLE = ROOT / "data" / "anderson2007" / "anderson2007_table3_sd.csv"
GRAVITY = 9.81

# Not reported in our source; assumed: approximate US adult means by sex and age
# (NHANES 2007-2010, Fryar, Gu & Ogden 2012, Vital Health Stat 11(252)).
BODY_SIZE = {
    ("male", "18-25"): (1.77, 78.0),
    ("female", "18-25"): (1.63, 64.0),
    ("male", "55-65"): (1.76, 88.0),
    ("female", "55-65"): (1.62, 76.0),
}

# Tested angle range of each joint, deg.  The ranges of one implementation of the model
# (hip -0.5..1.3, knee 0..1.8, ankle -0.6..0.5 rad) on a 5-degree grid, except that the hip
# stops at 45 deg: beyond it the published passive term of the 18-25 male group grows to
# implausible values (about 1000 N m at 74 deg), i.e. it is used outside its fitted range.
ANGLE_RANGE_DEG = {"hip": (-25.0, 45.0), "knee": (0.0, 100.0), "ankle": (-30.0, 25.0)}

# Posture of the joints that are not tested, deg (hip flexion, knee flexion, ankle dorsiflexion):
# typical dynamometer set-ups, assumed: hip tests supine with the knee straight, knee tests
# seated with the hip flexed 80 deg, ankle tests supine with the knee straight.
OTHER_JOINTS_DEG = {
    "hip": {"knee_flexion_deg": 0.0, "ankle_dorsiflexion_deg": 0.0},
    "knee": {"hip_flexion_deg": 80.0, "ankle_dorsiflexion_deg": 0.0},
    "ankle": {"hip_flexion_deg": 0.0, "knee_flexion_deg": 0.0},
}


def isometric_moment(row: dict, theta_rad: np.ndarray, mass: float, height: float) -> np.ndarray:
    c1, c2, c3 = (float(row[k]) for k in ("C1_norm", "C2_per_rad", "C3_rad"))
    b1, k1, b2, k2 = (float(row[k]) for k in ("B1_Nm", "k1_per_rad", "B2_Nm", "k2_per_rad"))
    active = c1 * mass * GRAVITY * height * np.cos(c2 * (theta_rad - c3))
    passive = b1 * np.exp(k1 * theta_rad) + b2 * np.exp(k2 * theta_rad)
    return active + passive


def between_subject_sd(row: dict, sd: dict, theta_rad: np.ndarray, mass: float, height: float) -> np.ndarray:
    """First-order SD of ``isometric_moment`` from independent coefficient SDs."""
    c1, c2, c3 = (float(row[k]) for k in ("C1_norm", "C2_per_rad", "C3_rad"))
    b1, k1, b2, k2 = (float(row[k]) for k in ("B1_Nm", "k1_per_rad", "B2_Nm", "k2_per_rad"))
    w = mass * GRAVITY * height
    phase = c2 * (theta_rad - c3)
    derivatives = {
        "C1_norm": w * np.cos(phase),
        "C2_per_rad": -c1 * w * np.sin(phase) * (theta_rad - c3),
        "C3_rad": c1 * w * np.sin(phase) * c2,
        "B1_Nm": np.exp(k1 * theta_rad),
        "k1_per_rad": b1 * theta_rad * np.exp(k1 * theta_rad),
        "B2_Nm": np.exp(k2 * theta_rad),
        "k2_per_rad": b2 * theta_rad * np.exp(k2 * theta_rad),
    }
    return np.sqrt(sum((d * float(sd[k])) ** 2 for k, d in derivatives.items()))


def subject_toml(sid, sex, age, height, mass, joints_used) -> str:
    lines = [
        "# Built by scripts/build_anderson2007_subjects.py; do not edit by hand.",
        f'id = "{sid}"',
        f"body_mass_kg = {mass}",
        f"height_m = {height}",
        f'sex = "{sex}"',
        f'age_group = "{age}"',
        'source = "Anderson, Madigan & Nussbaum 2007, J Biomech 40:3105-3113, Table 3 (group-mean '
        'coefficients, transcribed in rbdl addons/muscle/Millard2016TorqueMuscle.cc, commit e3880f56)"',
        'data_kind = "group-mean fit to measured maximal voluntary isometric moments, not raw measurements"',
        'moment_model = "T = C1 m g h cos(C2 (theta - C3)) + B1 exp(k1 theta) + B2 exp(k2 theta) (active + passive, omega = 0)"',
        "",
        "[assumptions]",
        'body_size = "height and mass not reported in our source; assumed approximate US adult means '
        'for sex and age (NHANES 2007-2010, Fryar et al. 2012)"',
        'angle_ranges_deg = "hip -25..45, knee 0..100, ankle -30..25 on a 5-degree grid; the hip stops '
        'at 45 deg because the published 18-25 male passive term is implausible beyond it"',
    ]
    for joint, posture in OTHER_JOINTS_DEG.items():
        desc = ", ".join(f"{k} = {v:g}" for k, v in posture.items())
        lines.append(f'{joint}_tests_other_joints = "{desc} (assumed typical dynamometer set-up; not reported)"')
    lines.append('velocity = "isometric (omega = 0): the velocity factor is 1"')
    lines.append('moment_sd_Nm = "between-subject SD of the group curve, first-order propagation of the Table 3 '
                 'coefficient SDs assumed independent (no covariances published)"')
    return "\n".join(lines) + "\n"


def build(out: Path) -> list[Path]:
    with TABLE.open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    with SD_TABLE.open(newline="") as fh:
        sd_rows = list(csv.DictReader(fh))
    written = []
    for (sex, age), (height, mass) in BODY_SIZE.items():
        sid = f"anderson2007_{sex}_{age.replace('-', '_')}"
        tasks, angles, moments, sds = [], [], [], []
        for task in Task:
            row = next(r for r in rows if r["task"] == task.value and r["sex"] == sex and r["age_group"] == age)
            sd_row = next(r for r in sd_rows if r["task"] == task.value and r["sex"] == sex and r["age_group"] == age)
            joint = task.value.split("_")[0]
            lo, hi = ANGLE_RANGE_DEG[joint]
            grid = np.arange(lo, hi + 1e-9, 5.0)
            m = isometric_moment(row, np.radians(grid), mass, height)
            sds.extend(between_subject_sd(row, sd_row, np.radians(grid), mass, height))
            for g, value in zip(grid, m):
                posture = dict(OTHER_JOINTS_DEG[joint])
                posture[task.angle_column] = float(g)
                tasks.append(task)
                angles.append([posture[c] for c in ANGLE_COLUMNS])
                moments.append(value)
        folder = out / sid
        folder.mkdir(parents=True, exist_ok=True)
        atomic_write_text(folder / "subject.toml", subject_toml(sid, sex, age, height, mass, None))
        write_isometric_csv(folder / "isometric.csv", tasks, angles, moments, sds)
        written.append(folder)
    return written


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "subjects", help="folder to write subject folders into")
    args = parser.parse_args(argv)
    for folder in build(args.out):
        print(f"wrote {folder}")


if __name__ == "__main__":
    main()
