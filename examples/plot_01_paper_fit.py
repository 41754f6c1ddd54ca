"""
The paper's fit: fibre widths and SEE slack lengths from isometric moments
==========================================================================

The hybrid calibration of van den Bogert, Gerritsen & Cole (1998): the optimal fibre lengths
(2.76 um x sarcomeres) and maximal forces (sigma_max x PCSA) of the eight muscles stay at their
morphological values, and the force-length *width* and SEE *slack length* of every muscle are
fitted, with one strength scale per subject, to the maximal isometric moments of six tasks.
The fit is one Ipopt NLP whose equilibrium fibre lengths are decision variables (the force
balance of every data point and muscle is an equality constraint), held in the physiological
operating range of ``[constraints]``.

The problem is data: ``problems/width_slack.toml`` (its format: :doc:`/formats/problem`).
``myocal fit problems/width_slack.toml`` does the same on the command line (``make demo``).
"""

from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

import myocal
from myocal.body.leg import TASKS
from myocal.isometric.identification import resolve, solve
from myocal.isometric.problem import load_problem
from myocal.reports.fit import write_fit

ROOT = Path(myocal.__file__).resolve().parents[2]  # the clone (installed with pip -e): problems/, subjects/, data/

# %%
# Resolve the problem (free parameters, bounds, the shipped subjects' data) and solve it from
# its 8 starts; the result says how it ended, whatever that was.
identification = resolve(load_problem(ROOT / "problems" / "width_slack.toml"))
print(f"{len(identification.free)} free parameters, {len(identification.subjects)} subjects, "
      f"{sum(len(s.data) for s in identification.subjects)} data points")
result = solve(identification, verbose=False)  # verbose=True prints Ipopt's iterations
print(f"{result.status} after {result.iterations} iterations; {result.n_starts_at_best} of "
      f"{len(result.starts)} starts reached the best cost {result.cost:.4f}")
print(f"RMS {result.rms_Nm():.1f} N m (from the declared start: {result.rms_Nm(start=True):.1f} N m)")

# %%
# The fitted parameters, beside the published set (van den Bogert's gait2dc), with their
# Gauss-Newton standard errors; ``at_bound`` parameters get none.
for estimate in result.estimates:
    p = estimate.parameter
    if p.muscle is None:
        continue
    se = f"SE {estimate.standard_error:.3g}" if estimate.standard_error is not None else \
        f"at its {estimate.at_bound} bound" if estimate.at_bound else estimate.reason
    print(f"{p.name:20s} {p.muscle:18s} {estimate.value:7.3f}  ({se})")

# %%
# Measured against fitted moments, every subject and task: the hybrid's fixed morphology
# cannot follow hip flexion (measured peaks 1.5x what the model's muscles can give, relative to
# the other tasks), so its points lie below the line.
fig, ax = plt.subplots(figsize=(5.5, 5))
tasks = [t for s in identification.subjects for t in s.data.tasks]
for task in TASKS:
    mask = np.array([t is task for t in tasks])
    ax.plot(result.measured_Nm[mask], result.predicted_Nm[mask], ".", ms=3, label=task.value.replace("_", " "))
peak = float(result.measured_Nm.max())
ax.plot([0, peak], [0, peak], "k-", lw=0.8)
ax.set(xlabel="measured moment (N m)", ylabel="fitted moment (N m)", title="width + SEE slack fit")
ax.legend(fontsize=7)
fig.tight_layout()

# %%
# The same result as ``myocal fit`` writes it: fit.json (its keys: :doc:`/formats/results`),
# report.md and report.html, into a folder of ``build/``.
doc = write_fit(ROOT / "build" / "examples" / "paper_fit", result, figures="none")
print(sorted(doc)[:8], "...")
