"""Same decisions within the stated precision under rounding-level changes (issue 30, item 1).

A CPU of another make (its BLAS kernels, its libm) cannot be chosen here, so the sensitivity is tested
directly: the shipped fit (``problems/width_slack.toml``), the shipped loop and the Hill stretch
calibration are rerun

* with the measured data perturbed at 1e-12 relative (each moment, or force, times 1 + 1e-12 z, z
  standard normal, seeded), and
* with another MUMPS fill-reducing ordering (AMD, ``mumps_pivot_order = 0``, instead of QAMD),

and each rerun is compared with the reference run by :mod:`myocal.isometric.precision` (the same
decisions exactly; costs, parameters relative to their standard errors and moments within the stated
tolerances).  Prints one line per comparison and ``met`` / ``NOT met``; ``--skip-loop`` and
``--skip-stretch`` leave the long parts out.
"""

from __future__ import annotations

import argparse
import csv
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from targets import report

ROOT = Path(__file__).resolve().parents[1]
MYOCAL = [sys.executable, "-m", "myocal.cli"]
PERTURBATION = 1e-12
ORDERING = 0  # AMD; the shipped problems use 6 (QAMD)
TRIALS = ["trial43_isometric_short_3mmps.csv", "trial44_isometric_long_3mmps.csv", "trial45_active_stretch_3mmps.csv"]


def perturbed_subjects(source: Path, dest: Path, rng) -> Path:
    """A copy of the subject folders with every moment_Nm times (1 + 1e-12 z)."""
    shutil.copytree(source, dest)
    for data in sorted(dest.glob("*/*.csv")):
        rows = list(csv.reader(data.open(encoding="utf-8")))
        k = rows[0].index("moment_Nm")
        for r in rows[1:]:
            r[k] = repr(float(r[k]) * (1 + PERTURBATION * rng.standard_normal()))
        with data.open("w", newline="", encoding="utf-8") as fh:
            csv.writer(fh, lineterminator="\n").writerows(rows)
    return dest


def problem_copy(dest: Path, subjects: Path, ordering: int | None = None) -> Path:
    text = (ROOT / "problems" / "width_slack.toml").read_text(encoding="utf-8")
    text = text.replace('folders = ["../subjects"]', f'folders = ["{subjects}"]')
    if ordering is not None:
        text = text.replace("[ipopt]\n", f"[ipopt]\nmumps_pivot_order = {ordering}\n")
    dest.write_text(text, encoding="utf-8")
    return dest


def run(args, out: Path) -> tuple[float, Path]:
    t0 = time.perf_counter()
    proc = subprocess.run(MYOCAL + args + ["--out", str(out), "--quiet"], capture_output=True, text=True)
    if proc.returncode not in (0, 3):
        raise SystemExit(f"{' '.join(args)} failed ({proc.returncode}):\n{proc.stderr}")
    return time.perf_counter() - t0, out


def fit(problem: Path):
    """The fit of ``problem`` in this process: (wall time, fit.json's document, predicted moments)."""
    from myocal.isometric.identification import resolve, solve
    from myocal.isometric.problem import load_problem
    from myocal.reports.fit import fit_dict

    t0 = time.perf_counter()
    result = solve(resolve(load_problem(problem)), verbose=False)
    return time.perf_counter() - t0, fit_dict(result), [float(v) for v in result.predicted_Nm]


def main() -> int:
    from myocal.isometric.precision import fit_differences, loop_differences, moment_differences

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--skip-loop", action="store_true")
    parser.add_argument("--skip-stretch", action="store_true")
    options = parser.parse_args()
    rng = np.random.default_rng(20261222)
    results = []
    with tempfile.TemporaryDirectory(prefix="myocal-precision-") as tmp:
        tmp = Path(tmp)
        shipped = ROOT / "subjects"
        noisy = perturbed_subjects(shipped, tmp / "perturbed", rng)
        variants = {"reference": problem_copy(tmp / "reference.toml", shipped),
                    "data x (1 + 1e-12 z)": problem_copy(tmp / "perturbed.toml", noisy),
                    "MUMPS AMD ordering": problem_copy(tmp / "amd.toml", shipped, ORDERING)}
        fits = {name: fit(problem) for name, problem in variants.items()}
        ref = fits["reference"]
        print(f"fit (problems/width_slack.toml): reference cost {ref[1]['cost']:.10g}, RMS {ref[1]['rms_Nm']:.4f} N m, "
              f"{ref[0]:.1f} s")
        for name, (wall, doc, moments) in fits.items():
            if name == "reference":
                continue
            diff = fit_differences(ref[1], doc) + moment_differences(ref[2], moments)
            rel = abs(doc["cost"] - ref[1]["cost"]) / ref[1]["cost"]
            results.append((f"fit, {name}", not diff, f"cost relative {rel:.2g}, {wall:.1f} s" +
                            ("" if not diff else "; " + "; ".join(diff[:4]))))
        if not options.skip_loop:
            loops = {}
            for name, problem in variants.items():
                wall, out = run(["loop", str(problem)], tmp / f"loop_{len(loops)}")
                loops[name] = (wall, json.loads((out / "loop.json").read_text()))
            ref_loop = loops["reference"][1]
            print(f"loop: reference adds {ref_loop['effects_added']}, rejects "
                  f"{len(ref_loop.get('rejected') or [])}, RMS {ref_loop['baseline']['rms_Nm']:.3f} -> "
                  f"{ref_loop['final']['rms_Nm']:.3f} N m, {loops['reference'][0]:.1f} s")
            for name, (wall, doc) in loops.items():
                if name != "reference":
                    diff = loop_differences(ref_loop, doc)
                    results.append((f"loop, {name}", not diff, f"{wall:.1f} s" + ("" if not diff else "; " +
                                                                                   "; ".join(diff[:3]))))
        if not options.skip_stretch:
            results += stretch_precision(tmp, rng)
    print("\nsame decisions within the stated precision (myocal.isometric.precision):")
    for what, met, measured in results:
        report("30", f"same decisions: {what}", "within the stated precision", measured, met)
    return 0


def stretch_precision(tmp: Path, rng) -> list:
    """The Hill calibration on three 3 mm/s trials: reference, forces x (1 + 1e-12 z), AMD ordering."""
    from myocal.isometric.precision import COST_RTOL, VALUE_RTOL
    from myocal.numerics.ipopt import IPOPT_DEFAULTS
    from myocal.stretch import calibration
    from myocal.stretch.trials import load_trial

    source = ROOT / "data" / "herzog_leonard2002"
    trials = [load_trial(source / t) for t in TRIALS]
    perturbed = []
    for t in trials:
        copy = load_trial(source / t.path.name, t.stim_on_s, t.stim_off_s)
        copy.force_N = copy.force_N * (1 + PERTURBATION * rng.standard_normal(copy.force_N.size))
        perturbed.append(copy)
    runs = {}
    for name, data, ordering in (("reference", trials, None), ("forces x (1 + 1e-12 z)", perturbed, None),
                                 ("MUMPS AMD ordering", trials, ORDERING)):
        saved = dict(IPOPT_DEFAULTS["stretch"])
        if ordering is not None:
            IPOPT_DEFAULTS["stretch"]["mumps_pivot_order"] = ordering
        try:
            t0 = time.perf_counter()
            model, info = calibration.fit("hill", data)
            runs[name] = (time.perf_counter() - t0, model, info)
        finally:
            IPOPT_DEFAULTS["stretch"].clear()
            IPOPT_DEFAULTS["stretch"].update(saved)
    ref = runs["reference"]
    print(f"stretch Hill calibration: reference cost {ref[2]['cost']:.10g}, {ref[2]['iterations']} iterations, "
          f"{ref[0]:.1f} s")
    out = []
    for name, (wall, model, info) in runs.items():
        if name == "reference":
            continue
        diff = []
        if info["success"] != ref[2]["success"]:
            diff.append(f"success {info['success']} vs {ref[2]['success']}")
        rel = abs(info["cost"] - ref[2]["cost"]) / abs(ref[2]["cost"])
        if rel > COST_RTOL:
            diff.append(f"cost relative {rel:.2g}")
        a, b = ref[1].parameters, model.parameters
        moved = {k: abs(a[k] - b[k]) / max(abs(a[k]), 1e-300) for k in a if k in b}
        worst = max(moved, key=moved.get)
        # the stretch calibrations carry no standard errors: parameters agree relative to their values, as
        # loose as the flat valleys allow (a cost 1e-6 higher moves the PEE stiffness by percent)
        if moved[worst] > 1e3 * VALUE_RTOL:
            diff.append(f"{worst} moved {moved[worst]:.2g} relative")
        out.append((f"stretch Hill, {name}", not diff, f"cost relative {rel:.2g}, largest parameter change "
                    f"{worst} {moved[worst]:.2g}, {info['iterations']} iterations, {wall:.1f} s"
                    + ("" if not diff else "; " + "; ".join(diff))))
    return out


if __name__ == "__main__":
    sys.exit(main())
