"""
Closing the loop: an effect nobody declared, found in the residual
==================================================================

Generated data from a known truth, with an effect planted that the declared model lacks: the
activation deficit of voluntary contractions (the central activation ratio falls below 1 at
some joints), here at the ankle only. ``run_loop`` fits the declared model, analyses its
residual, ranks the candidate effects by a score test from the NLP's sensitivities, refits the
best ones and accepts one only if it lowers the *held-out* error and can be defended (no
parameter at a bound, finite intervals, fibres in the operating range). It is told nothing of
what was planted.

``myocal synth --effect activation_deficit`` and ``myocal loop`` do the same on the command line.
"""

from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

import myocal
from myocal.body.leg import TASKS, ModelOptions, load_leg
from myocal.isometric.effects import planted_values
from myocal.isometric.loop import run_loop
from myocal.isometric.problem import load_problem
from myocal.isometric.synth import SyntheticSubject, posture_grid, write_with_effects

ROOT = Path(myocal.__file__).resolve().parents[2]  # the clone (installed with pip -e): problems/, subjects/, data/
OUT = ROOT / "build" / "examples" / "loop_planted_effect"
OUT.mkdir(parents=True, exist_ok=True)

# %%
# The truth: the theoretical leg with SEE slack lengths that keep every fibre in the physiological
# range on the posture grid (shipped: ``problems/legs/leg8_synthetic_physiological.toml``), two
# subjects of different size and strength, 2 N m of noise, and an ankle activation deficit.
truth_file = ROOT / "problems" / "legs" / "leg8_synthetic_physiological.toml"
truth = load_leg(truth_file)
planted = planted_values("activation_deficit", 3.0, truth)  # 3 x its typical size
planted.update({k: 0.0 for k in planted if not k.startswith("ankle_deficit")})
print("planted:", {k: round(v, 3) for k, v in planted.items() if v})
subjects = [SyntheticSubject("s1", 1.80, 75.0, 1.0, 2.0), SyntheticSubject("s2", 1.66, 60.0, 0.8, 2.0)]
write_with_effects(OUT / "subjects", truth, subjects, ModelOptions(parallel_elastic=False),
                   {task: posture_grid(task, 7) for task in TASKS}, {"activation_deficit": planted},
                   np.random.default_rng(4))

# %%
# The declared model: widths free, a strength scale per subject, the physiological range held
# (the default ``[constraints]``). Problems are data, so the example writes one.
problem = OUT / "problem.toml"
problem.write_text(f"""[problem]
name = "planted_deficit"
[model]
parameters = "{truth_file}"
parallel_elastic = false
[subjects]
folders = ["{OUT / 'subjects'}"]
[parameters.fiber_width]
lower = 0.2
upper = 3.0
[parameters.strength_scale]
lower = 0.1
upper = 5.0
""")
result = run_loop(load_problem(problem), max_steps=2, log=lambda line: None)

# %%
# What the loop did, step by step: the score test's ranking, the refits, the decision.
for step in result.steps:
    after = step["heldout_rms_after_Nm"]
    print(f"{step['effect']:22s} {'accepted' if step['accepted'] else 'not accepted':12s} held-out RMS "
          f"{step['heldout_rms_before_Nm']:.2f} -> " + ("(no refit)" if after is None else f"{after:.2f} N m"))
for rejected in result.rejected:
    print(f"rejected {rejected['effect']}: {rejected['reason']}")
print("effects added:", result.effects_added or "none")
print(f"RMS {result.baseline.rms_Nm():.2f} -> {result.final.rms_Nm():.2f} N m")
recovered = {e.parameter.label: e for e in result.final.estimates if e.parameter.effect}
for label, estimate in recovered.items():
    se = f" +- {1.96 * estimate.standard_error:.3f}" if estimate.standard_error is not None else ""
    print(f"{label}: {estimate.value:.3f}{se}")

# %%
# The residual of the ankle tasks along the ankle angle, before and after: the declared model
# leaves a structured residual where the deficit acts, the final one leaves noise.
fig, axes = plt.subplots(1, 2, figsize=(9, 3.5), sharey=True)
for ax, fit, title in ((axes[0], result.baseline, "declared model"), (axes[1], result.final, "after the loop")):
    residual = fit.measured_Nm - fit.predicted_Nm
    offset = 0
    for subject in fit.ident.subjects:
        n = len(subject.data)
        for task in (TASKS[4], TASKS[5]):
            mask = np.array([t is task for t in subject.data.tasks])
            ax.plot(subject.data.angles_deg[mask, 2], residual[offset:offset + n][mask], ".", ms=3,
                    label=f"{subject.id} {task.value.replace('_', ' ')}")
        offset += n
    ax.axhline(0, color="k", lw=0.8)
    ax.set(title=title, xlabel="ankle dorsiflexion (deg)")
axes[0].set_ylabel("measured - fitted (N m)")
axes[1].legend(fontsize=7)
fig.tight_layout()
