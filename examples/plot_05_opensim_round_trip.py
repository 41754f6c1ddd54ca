"""
An OpenSim round trip: export the leg, compute its moments in OpenSim, compare
==============================================================================

``export`` writes the eight-muscle leg as an OpenSim 4.6 model: a planar pelvis-thigh-shank-foot
with myocal's joint conventions, each muscle a ``Thelen2003Muscle`` (or DeGroote-Fregly, Millard)
whose curves are fitted to myocal's, on a path whose length polynomial reproduces myocal's
muscle-tendon lengths. ``verify`` computes the maximal isometric moments of the six tasks at the
shipped subjects' postures in OpenSim (``equilibrateMuscles``) and in myocal at the same
activations, and states the difference against what the curve mappings explain.

OpenSim cannot share a process with CasADi: every OpenSim call runs in a subprocess. Needs
``pip install 'myocal[opensim]'``. On the command line: ``myocal osim export`` and
``myocal osim verify``.
"""

import shutil
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

import myocal
from myocal.osim.export import export, export_source
from myocal.osim.verify import verify

ROOT = Path(myocal.__file__).resolve().parents[2]  # the clone (installed with pip -e): problems/, subjects/, data/
OUT = ROOT / "build" / "examples" / "opensim"
shutil.rmtree(OUT, ignore_errors=True)
OUT.mkdir(parents=True)

# %%
# Export the published parameter set with Thelen2003Muscle: export.json says how well each of
# OpenSim's curves can follow myocal's.
record = export(OUT, export_source("published"), "thelen")
for muscle in record["muscles"]:
    active = muscle["active_force_length"]
    error = (active.get("residual_Fmax") or {}).get("max_abs_Fmax")
    print(f"{muscle['muscle']:18s} active curve: {active['mapping']}"
          + ("" if error is None else f", largest error {error:.4f} Fmax"))

# %%
# Verify: both models at the same activations on the shipped subjects' postures.
result, rows = verify(OUT / "leg8.osim", "published", [ROOT / "subjects"])
print(f"{result['opensim_class']}: largest difference {result['max_diff_pct_of_peak']:.2f} % of a task's peak "
      f"({result['max_diff_pct_of_peak_in_domain']:.2f} % where every loaded fibre is within 0.4..1.8 Lceopt); "
      f"passed: {result['passed']}")

fig, ax = plt.subplots(figsize=(5.5, 5))
for task, _, mine, theirs, compared in rows:
    ok = np.asarray(compared, bool)
    ax.plot(np.asarray(mine)[ok], np.asarray(theirs)[ok], ".", ms=4, label=task)
top = max(float(np.max(np.asarray(r[2]))) for r in rows)
ax.plot([0, top], [0, top], "k-", lw=0.8)
ax.set(xlabel="myocal moment (N m)", ylabel="OpenSim moment (N m)", title="published leg, Thelen2003Muscle")
ax.legend(fontsize=7)
fig.tight_layout()
