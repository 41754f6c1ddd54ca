"""Shared problem factories for the identification tests (rockit's tests/problems.py idea)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from myocal.body.leg import TASKS, ModelOptions, load_leg
from myocal.isometric.synth import SyntheticSubject, posture_grid, write_synthetic_subject

LEG_KEYS = ("max_isometric_force", "optimal_fiber_length", "fiber_width", "pee_slack_length", "tendon_slack_length")


def write_leg_file(path: Path, leg, widths=None, slack_factor=1.0) -> Path:
    """A leg TOML in myocal's convention (start values for a fit)."""
    lines = ["[model]", f'name = "{path.stem}"', 'geometry_convention = "myocal"',
             f"reference_height_m = {leg.reference_height_m}", 'source = "test"', ""]
    for m in leg.muscles:
        p = m.parameters
        lines.append(f"[muscles.{m.name}]")
        for key, value in p.as_dict().items():
            if key == "fiber_width" and widths is not None:
                value = widths
            if key == "tendon_slack_length":
                value = value * slack_factor
            lines.append(f"{key} = {value!r}")
        lines.append(f"muscle_tendon_length_neutral = {m.path.muscle_tendon_length_neutral!r}")
        for joint, r in zip(("hip", "knee", "ankle"), m.path.moment_arms):
            lines.append(f"moment_arm_{joint} = {r!r}")
        lines.append("")
    path.write_text("\n".join(lines))
    return path


def make_subjects(folder: Path, noise_sd=0.0, n_subjects=2, points=7, seed=0, leg=None, options=None):
    leg = leg or load_leg()
    options = options or ModelOptions(parallel_elastic=False)
    rng = np.random.default_rng(seed)
    sizes = [(1.80, 75.0, 1.0), (1.68, 62.0, 0.8), (1.90, 90.0, 1.15), (1.62, 58.0, 0.7)]
    postures = {t: posture_grid(t, points) for t in TASKS}
    for k in range(n_subjects):
        h, m, s = sizes[k % len(sizes)]
        write_synthetic_subject(folder, leg, SyntheticSubject(f"synth{k}", h, m, s, noise_sd), options, postures,
                                rng)
    return folder


#: The [constraints] of the problems below unless a test gives its own.  Their truth is the published
#: (gait2d) set, whose equilibria on these posture grids leave any physiological range (hamstrings
#: -0.37..1.41 Lceopt, rectus femoris 0.08..1.85, soleus 0.06..0.91): a fit bounded to 0.5..1.8 cannot
#: recover it, so these tests of the NLP itself fit the extrapolating model.
EXTRAPOLATING = """
[constraints]
active_fiber_length = "none"
passive_fiber_length = "none"
max_passive_force = "none"
"""


def write_loop_problem(path: Path, subjects: Path, parameters: str = "published", slack: bool = False,
                       constraints: str = EXTRAPOLATING) -> Path:
    """The loop tests' problem: widths free (and SEE slack lengths with ``slack``), a strength per subject."""
    text = f"""[model]
parameters = "{parameters}"
parallel_elastic = false
[subjects]
folders = ["{subjects}"]
[parameters.fiber_width]
lower = 0.2
upper = 3.0
[parameters.strength_scale]
lower = 0.1
upper = 5.0
"""
    if slack:
        text += "[parameters.tendon_slack_length]\nrelative_lower = 0.7\nrelative_upper = 1.3\n"
    path.write_text(text + constraints)
    return path


def write_problem(path: Path, parameters: str, subjects: Path, extra: str = "", scale_width=None,
                  scale_slack=None, pee=False, constraints: str = EXTRAPOLATING) -> Path:
    sw = f"scale = {scale_width}\n" if scale_width else ""
    ss = f"scale = {scale_slack}\n" if scale_slack else ""
    path.write_text(f"""
[problem]
name = "{path.stem}"
[model]
parameters = "{parameters}"
force_length = "gaussian"
parallel_elastic = {"true" if pee else "false"}
[subjects]
folders = ["{subjects}"]
[parameters.fiber_width]
muscles = "all"
lower = 0.2
upper = 3.0
{sw}
[parameters.tendon_slack_length]
muscles = "all"
relative_lower = 0.7
relative_upper = 1.3
{ss}
[parameters.strength_scale]
sharing = "per_subject"
lower = 0.1
upper = 5.0
{constraints}
[ipopt]
tol = 1e-12
{extra}
""")
    return path
