"""
The C export, used from C
=========================

``generate`` writes the state equation of every muscle and of the leg as CasADi-generated C
(with Jacobians), the isometric equilibrium driver (a hand-written C file that follows
``myocal.numerics.equilibrium``'s specification) and ``myocal.h``, which documents every
argument's layout and units; ``build`` compiles ``libmyocal_model.so``. A C program of our
own then computes the maximal knee extension moment over the knee's range, and we compare it
with the Python model point by point.

``myocal codegen --out build/c --verify`` does the same from the command line, and checks C
against Python on a wide grid of lengths and activations.
"""

import shutil
import subprocess
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

import myocal
from myocal.body.leg import Task, load_leg
from myocal.export.codegen import build, compiler, generate
from myocal.isometric.moments import isometric_moments

ROOT = Path(myocal.__file__).resolve().parents[2]  # the clone (installed with pip -e): problems/, subjects/, data/
OUT = ROOT / "build" / "examples" / "c_export"
shutil.rmtree(OUT, ignore_errors=True)
if compiler() is None:
    raise SystemExit("this example needs a C compiler (cc, gcc or clang) and make")

# %%
# Generate and compile the published leg (PEE on, Gaussian force-length: the default options).
leg = load_leg()
generated = generate(OUT, leg)
build(OUT)
print(f"{len(generated.functions)} functions; header excerpt:")
print("\n".join(line for line in (OUT / "myocal.h").read_text().splitlines() if "myocal_leg8_isometric" in line))

# %%
# Our own C program: the knee extensors fully active (the activations of the task), hip at 0
# and ankle at 0 rad, the knee from 0 to 100 degrees of flexion.
activation = leg.activations(Task.KNEE_EXTENSION)
(OUT / "knee_extension.c").write_text(f"""
#include <stdio.h>
#include "myocal_model.h"
#include "myocal.h"
int main(void) {{
  double a[8] = {{{", ".join(f"{v:.1f}" for v in activation)}}};
  double q[3], lce[8], force[8], moment[3];
  for (int k = 0; k <= 20; ++k) {{
    q[0] = 0.0; q[1] = k * 5.0 * 3.141592653589793 / 180.0; q[2] = 0.0;
    if (myocal_leg8_isometric(MYOCAL_LEG8_PARAMETERS, q, a, lce, force, moment) != 0) return 1;
    printf("%.17g %.17g\\n", q[1], -moment[1]);   /* knee extension is negative knee moment */
  }}
  return 0;
}}
""")
subprocess.run([compiler(), "-O2", "-o", str(OUT / "knee_extension"), str(OUT / "knee_extension.c"),
                f"-L{OUT}", "-lmyocal_model", "-lm", f"-Wl,-rpath,{OUT}"], check=True, cwd=OUT)
rows = subprocess.run([str(OUT / "knee_extension")], capture_output=True, text=True, check=True).stdout
from_c = np.array([[float(v) for v in line.split()] for line in rows.splitlines()])

# %%
# The same moments from Python; C and Python follow one specification, so they agree to rounding.
postures = np.column_stack([np.zeros(len(from_c)), from_c[:, 0], np.zeros(len(from_c))])
from_python = isometric_moments(leg, Task.KNEE_EXTENSION, postures).moment_Nm
difference = np.max(np.abs(from_c[:, 1] - from_python))
print(f"largest difference C - Python: {difference:.2e} N m (of a {from_python.max():.0f} N m peak)")
assert difference < 1e-6 * from_python.max()

fig, ax = plt.subplots(figsize=(5.5, 3.8))
ax.plot(np.degrees(from_c[:, 0]), from_c[:, 1], "o", ms=4, label="C (libmyocal_model.so)")
ax.plot(np.degrees(postures[:, 1]), from_python, "-", label="Python")
ax.set(xlabel="knee flexion (deg)", ylabel="knee extension moment (N m)", title="maximal knee extension")
ax.legend()
fig.tight_layout()
