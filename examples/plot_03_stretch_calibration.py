"""
A stretch calibration: the Hill model on the cat soleus of Herzog & Leonard (2002)
==================================================================================

Active stretches of a cat soleus at 3 mm/s (Herzog & Leonard 2002, J Biomech 35:1183; the
data and their provenance are in ``data/herzog_leonard2002/``) calibrate the three-element Hill
model: its parameters and every state of a backward-Euler collocation are decision variables of
one Ipopt NLP, the state equation ``f(x, xdot, u) = 0`` its equality constraints. The
calibrated model then *predicts* the 9 mm/s stretches it has not seen; the force enhancement
after stretch, which a Hill model cannot hold, shows in the prediction's error.

``myocal stretch fit --model hill`` does one calibration on the command line, and
``myocal stretch study`` compares Hill, the Zahalak distribution-moment model and Hill + titin
with seeded starts (``make stretch``, a few minutes).
"""

from pathlib import Path

import matplotlib.pyplot as plt

import myocal
from myocal.stretch.calibration import fit
from myocal.stretch.metrics import trial_errors
from myocal.stretch.trials import load_trial

ROOT = Path(myocal.__file__).resolve().parents[2]  # the clone (installed with pip -e): problems/, subjects/, data/
DATA = ROOT / "data" / "herzog_leonard2002"

# %%
# The calibration trials: the two isometric references and three active stretches at 3 mm/s
# (stimulation on and off detected from the force); the predictions: the 9 mm/s ones.
calibration = [load_trial(f) for n in (43, 44, 45, 47, 50) for f in DATA.glob(f"trial{n}_*.csv")]
prediction = [load_trial(f) for n in (52, 53, 55, 57) for f in DATA.glob(f"trial{n}_*.csv")]

model, record = fit("hill", calibration)
print(f"{record['status']} after {record['iterations']} iterations, {record['wall_time_s']:.0f} s")
if not record["success"]:
    raise SystemExit("the calibration did not converge: no model to show")
for name, value in sorted(model.parameters.items()):
    print(f"{name:32s} {value:.4g}")

# %%
# Measured and simulated forces; the simulation is the forward model (backward Euler of the same
# state equation), not the NLP's states.
fig, axes = plt.subplots(2, 4, figsize=(12, 5), sharey=True)
for ax, trial in zip(axes.flat, calibration[2:] + prediction):
    force = model.simulate(trial)
    errors = trial_errors(trial, force)
    used = "calibration" if trial in calibration else "prediction"
    ax.plot(trial.time_s, trial.force_N, color="0.6", lw=1, label="measured")
    ax.plot(trial.time_s, force, color="C0", lw=1.2, label="Hill")
    ax.set_title(f"{trial.name} ({used})\nRMS {errors['rms_N']:.1f} N", fontsize=8)
    ax.set_xlabel("time (s)")
for ax in axes[:, 0]:
    ax.set_ylabel("force (N)")
axes[1, -1].axis("off")
axes[0, 0].legend(fontsize=7)
fig.tight_layout()
