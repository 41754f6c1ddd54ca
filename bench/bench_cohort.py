"""Throughput of ``myocal cohort`` (issue 15): subjects per second with 1 and 2 Dask workers, and the
time per subject from 50 to 1 000 generated subjects.

The subjects come from ``myocal synth`` (problems/populations/strength_and_slack.toml, 2 N m noise, 7 points per sweep: 126
points each); the problem is ``problems/cohort.toml`` (8 shared widths from a 20-subject population
stage, 9 personal parameters per subject).  One personal round is timed (every subject fitted once
under the population stage's prior), after a warm-up that starts the workers, so the numbers are the
fits' own; the whole cohort (population stage, rounds until settled) is timed once at 200 subjects.

Targets: 2 workers >= 1.7 x the subjects per second of 1 worker on this 2-core machine; the time per
subject constant from 50 to 1 000 subjects (at 1 000 at most 1.3 x that at 50).  ``--max-subjects N`` caps the growth curve.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

from myocal.cli import main  # noqa: E402
from myocal.isometric.cohort import (failed_job, fit_subjects, initial_prior, run_cohort,  # noqa: E402
                                     run_population_stage, template)
from myocal.isometric.problem import load_problem  # noqa: E402
from myocal.runtime.cluster import DaskRunner  # noqa: E402
from myocal.isometric.subjects import load_subjects  # noqa: E402
from targets import report  # noqa: E402

TARGETS = []


def synth(folder: Path, n: int) -> Path:
    assert main(["synth", "--out", str(folder), "--n-subjects", str(n), "--seed", "1", "--noise-sd", "2",
                 "--population", str(ROOT / "problems" / "populations" / "strength_and_slack.toml")]) == 0
    return folder


def one_round(runner, tmpl, subjects, prior) -> float:
    records = []
    t0 = time.perf_counter()
    runner.map(fit_subjects, tmpl, [(s, prior, 0) for s in subjects], records.append, failed_job)
    elapsed = time.perf_counter() - t0
    failed = sum(r["status"] != "converged" for r in records)
    if failed:
        print(f"  ({failed} of {len(records)} subjects did not converge)")
    return elapsed


def main_bench(max_subjects: int) -> None:
    spec = load_problem(ROOT / "problems" / "cohort.toml")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        folder = synth(tmp / "s200", 200)
        subjects = load_subjects([folder])
        t0 = time.perf_counter()
        stage = run_population_stage(spec, subjects)
        stage["subject_paths"] = [str(s.path) for s in subjects if s.id in stage["subjects"]]
        print(f"population stage on {len(stage['subjects'])} subjects: {time.perf_counter() - t0:.1f} s")
        tmpl = template(spec, stage)
        prior = initial_prior(tmpl, spec.cohort.initial_spread)
        rate = {}
        for workers in (1, 2):
            runner = DaskRunner(workers)
            try:
                one_round(runner, tmpl, subjects[:4], prior)  # the workers started and warm
                elapsed = one_round(runner, tmpl, subjects, prior)
            finally:
                runner.close()
            rate[workers] = len(subjects) / elapsed
            print(f"{workers} worker(s): 200 subjects in {elapsed:.1f} s, {rate[workers]:.2f} subjects/s")
        ratio = rate[2] / rate[1]
        TARGETS.append(("2 workers vs 1 on 200 subjects", ">= 1.7x", f"{ratio:.2f}x ({rate[1]:.2f} -> "
                        f"{rate[2]:.2f} subjects/s)", ratio >= 1.7))

        t0 = time.perf_counter()
        result = run_cohort(spec, [folder], tmp / "cohort200", workers=2, quiet=True)
        whole = time.perf_counter() - t0
        print(f"whole cohort, 200 subjects, 2 workers: {whole:.1f} s, {result.population['rounds']} rounds, "
              f"settled {result.population['settled']}")

        per_subject = {}
        runner = DaskRunner(2)
        try:
            one_round(runner, tmpl, subjects[:4], prior)
            for n in (50, 200, 1000):
                if n > max_subjects:
                    break
                group = subjects if n == 200 else (subjects[:n] if n < 200 else load_subjects([synth(tmp / f"s{n}", n)]))
                elapsed = one_round(runner, tmpl, group, prior)
                per_subject[n] = elapsed / n
                print(f"{n:5d} subjects: one round {elapsed:.1f} s, {per_subject[n] * 1e3:.0f} ms per subject")
        finally:
            runner.close()
        # constant: no growth with the cohort's size (fixed overheads spread over more subjects may lower it)
        growth = per_subject[max(per_subject)] / per_subject[min(per_subject)]
        TARGETS.append((f"time per subject {min(per_subject)} -> {max(per_subject)} subjects", "no growth (<= 1.3x)",
                        ", ".join(f"{n}: {t * 1e3:.0f} ms" for n, t in per_subject.items()) + f"; {growth:.2f}x",
                        growth <= 1.3))
    print("\ntargets (issue 15)")
    for what, goal, measured, met in TARGETS:
        report("15", what, goal, measured, met)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--max-subjects", type=int, default=1000)
    main_bench(parser.parse_args().max_subjects)
    sys.exit(0)
