"""Parallel solves: the same numbers as serial ones, in the same order, and built once."""

import os
import pickle
import sys
import threading
from pathlib import Path
from dataclasses import replace

import numpy as np
import pytest

from fitting import make_subjects, write_leg_file, write_problem
from myocal.body.leg import load_leg
from myocal.cli import main
from myocal.isometric.effects import make_effect
from myocal.isometric.identification import compiled, resolve, solve, solve_each
from myocal.isometric.problem import load_problem
from myocal.runtime import parallel
from myocal.errors import InputError
from myocal.runtime.parallel import WorkerError, parallel_map, partial, set_default_workers

PUBLISHED = load_leg()
ROOT = Path(__file__).resolve().parents[1]
linux = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="worker processes are forked on Linux only")


@linux
def test_parallel_map_keeps_the_order_and_equals_the_serial_map():
    def job(i):
        return i * i, os.getpid()

    # a thread left behind by an earlier test (Playwright's, say) would make every map serial
    assert threading.active_count() == 1, f"threads still running: {threading.enumerate()}"
    out = parallel_map(job, 7, workers=2)
    assert [v for v, _ in out] == [i * i for i in range(7)]
    assert any(pid != os.getpid() for _, pid in out)  # it really ran elsewhere
    assert [v for v, _ in parallel_map(job, 7, workers=1)] == [v for v, _ in out]
    assert parallel_map(job, 0, workers=2) == []


@pytest.mark.parametrize("workers", [1, 2])
def test_partial_results_arrive_in_order_before_their_job_ends(workers):
    def job(i):
        partial(("stage 1", i, os.getpid()))
        parallel_map(lambda k: partial("from a nested map without on_partial: dropped"), 2, workers=2)
        partial(("stage 2", i, os.getpid()))  # the job's own sink is back after the nested map
        return i

    seen, caller = [], os.getpid()

    def record(i, v):
        assert os.getpid() == caller, "on_partial ran in a worker"  # (the nested map's children have no sink)
        seen.append((i, v[:2], v[2]))

    assert parallel_map(job, 3, workers=workers, on_partial=record,
                        on_result=lambda i, v: seen.append((i, "done", None))) == [0, 1, 2]
    for i in range(3):
        assert [what for j, what, _ in seen if j == i] == [("stage 1", i), ("stage 2", i), "done"]
    assert all(pid != os.getpid() for _, what, pid in seen if what != "done") == (workers == 2)
    assert parallel_map(lambda i: partial("nobody listens") or i, 2, workers=workers) == [0, 1]
    partial("outside any map: nothing happens")


@pytest.mark.parametrize("workers", [1, 2])
def test_a_failed_jobs_earlier_stages_reach_the_caller(workers):
    def job(i):
        if i == 1:
            partial("stage before the failure")
            raise ValueError("job 1 failed after its stage")
        return i

    seen = []
    with pytest.raises(ValueError, match="job 1 failed"):
        parallel_map(job, 2, workers=workers, on_partial=lambda i, v: seen.append((i, v)))
    assert seen == [(1, "stage before the failure")]


def test_a_stage_handed_on_from_a_nested_map_reaches_the_outer_caller():
    # the inner map's on_partial passes its stages up with partial(): no recursion into itself
    def outer_job(i):
        parallel_map(lambda k: partial(("inner", k)), 2, workers=1, on_partial=lambda k, v: partial(v))
        return i

    seen = []
    parallel_map(outer_job, 1, workers=1, on_partial=lambda i, v: seen.append(v))
    assert seen == [("inner", 0), ("inner", 1)]


def test_a_worker_runs_nested_maps_serially_and_errors_reach_the_caller():
    def nested(i):
        return sum(parallel_map(lambda j: i + j, 3, workers=2))

    assert parallel_map(nested, 4, workers=2) == [3 * i + 3 for i in range(4)]

    def failing(i):
        if i == 2:
            raise ValueError("start 2 broke")
        return i

    with pytest.raises(ValueError, match="start 2 broke"):
        parallel_map(failing, 4, workers=2)


def test_a_dead_worker_or_an_exception_that_cannot_travel_ends_the_map_with_an_error():
    def dies(i):
        if i == 1:
            os._exit(3)
        return i

    with pytest.raises(WorkerError):
        parallel_map(dies, 3, workers=2)

    class Unpicklable(Exception):
        def __init__(self, a, b):
            super().__init__(a)

    def odd(i):
        if i == 1:
            raise Unpicklable("no way back", 2)
        return i

    with pytest.raises(RuntimeError, match="Unpicklable: no way back"):
        parallel_map(odd, 3, workers=2)
    error = InputError("/x.toml", "expected a number", line=3, column=7)
    assert str(pickle.loads(pickle.dumps(error))) == str(error)


def test_meanwhile_runs_once_in_the_caller():
    calls = []
    assert parallel_map(lambda i: i, 3, workers=2, meanwhile=lambda: calls.append(os.getpid())) == [0, 1, 2]
    assert calls == [os.getpid()]


def test_default_workers_are_validated_and_restored():
    with pytest.raises(ValueError):
        set_default_workers(0)
    previous = set_default_workers(1)
    try:
        assert parallel.default_workers() == 1
    finally:
        set_default_workers(previous)
    assert parallel.default_workers() == parallel.available_workers()


@pytest.fixture(scope="module")
def problem(tmp_path_factory):
    root = tmp_path_factory.mktemp("parallel")
    subjects = make_subjects(root / "subjects", noise_sd=2.0, seed=3)
    start = write_leg_file(root / "start.toml", PUBLISHED, widths=0.54, slack_factor=1.04)
    return write_problem(root / "p.toml", start, subjects, extra="max_iter = 200\n[multistart]\nstarts = 4\nseed = 1")


def test_multistart_in_workers_gives_exactly_the_serial_result(problem):
    spec = load_problem(problem)
    serial = solve(resolve(spec), verbose=False, workers=1)
    ident = resolve(spec)
    parallel_result = solve(ident, verbose=False, workers=2)
    assert len(serial.starts) == 4 and serial.starts == parallel_result.starts
    np.testing.assert_array_equal(serial.x, parallel_result.x)
    assert serial.cost == parallel_result.cost
    # the NLP is kept with the identification and reused by the next solve
    assert compiled(ident) is parallel_result.assembly
    again = solve(ident, verbose=False, x0=parallel_result.x)
    assert again.assembly is parallel_result.assembly


def test_solve_each_equals_one_solve_after_another(problem):
    ident = resolve(load_problem(problem))
    base = solve(ident, verbose=False)
    rng = np.random.default_rng(0)
    masks = [(rng.uniform(size=base.measured_Nm.size) > 0.25).astype(float) for _ in range(3)]
    runs = [{"x0": base.x, "mask": m, "analyse": False} for m in masks]
    together = solve_each(ident, runs, workers=2)
    for run, r in zip(runs, together):
        alone = solve(ident, verbose=False, **run)
        assert r.ident is ident and r.assembly is compiled(ident)
        assert r.status == alone.status
        np.testing.assert_array_equal(r.x, alone.x)


def test_a_changed_identification_is_assembled_again(problem):
    ident = resolve(load_problem(problem))
    first = solve(ident, verbose=False)
    j = next(k for k, e in enumerate(first.estimates) if e.parameter.name == "fiber_width")
    value = first.estimates[j].value
    ident.free[j] = replace(ident.free[j], upper=0.9 * value)
    again = solve(ident, verbose=False)
    assert again.assembly is not first.assembly
    assert again.estimates[j].value <= 0.9 * value * (1 + 1e-7)  # Ipopt relaxes bounds by 1e-8
    assert again.estimates[j].at_bound == "upper"


def test_the_same_extension_is_built_once(problem):
    ident = resolve(load_problem(problem))
    values = {f.label: f.start for f in ident.free}
    a = ident.with_effect(make_effect("angle_offset"), values)
    assert ident.with_effect(make_effect("angle_offset"), dict(values)) is a
    assert ident.with_effect(make_effect("angle_offset"), {**values, ident.free[0].label: 0.7}) is not a
    assert ident.with_effect(make_effect("coactivation"), values) is not a


def test_fit_workers_option_does_not_change_fit_json(problem, tmp_path):
    import json

    docs = []
    for workers in ("1", "2"):
        out = tmp_path / f"w{workers}"
        assert main(["fit", str(problem), "--out", str(out), "--quiet", "--workers", workers, "--figures", "none"]) == 0
        doc = json.loads((out / "fit.json").read_text())
        docs.append({k: doc[k] for k in ("cost", "parameters", "multistart", "rms_Nm")})
    assert docs[0] == docs[1]
    with pytest.raises(SystemExit):
        main(["fit", str(problem), "--out", str(tmp_path / "bad"), "--workers", "0"])


@linux
def test_many_small_jobs_arrive_in_blocks_and_in_order():
    # more jobs than index tokens the pipe holds: indices travel in blocks
    n = 3 * parallel._PIPE_TOKENS + 5
    out = parallel_map(lambda i: (i, os.getpid()), n, workers=2)
    assert [i for i, _ in out] == list(range(n))
    assert len({pid for _, pid in out} - {os.getpid()}) >= 1


@linux
def test_a_process_with_other_threads_maps_serially():
    import threading

    release = threading.Event()
    helper = threading.Thread(target=release.wait)
    helper.start()
    try:
        assert {pid for pid in parallel_map(lambda i: os.getpid(), 4, workers=2)} == {os.getpid()}
    finally:
        release.set()
        helper.join()
    assert os.getpid() not in parallel_map(lambda i: os.getpid(), 2, workers=2)


_OPENBLAS = os.path.join(os.path.dirname(__import__("casadi").__file__), "libcasadi-tp-openblas.so.0")


@pytest.mark.skipif(not os.path.exists(_OPENBLAS), reason="this CasADi build has no bundled OpenBLAS")
@pytest.mark.parametrize("env,threads", [({}, 1), ({"OPENBLAS_NUM_THREADS": "2"}, 2), ({"OMP_NUM_THREADS": "2"}, 2)])
def test_mumps_blas_runs_on_one_thread_unless_the_user_says_otherwise(env, threads):
    """Solves already run one process per core: creating an identification solver gives CasADi's OpenBLAS
    (MUMPS's) one thread; numpy's BLAS is another library, left alone; a thread count the user sets is kept
    (OpenBLAS caps it at the cores this process may use)."""
    import subprocess

    code = ("import ctypes, casadi\n"
            "from myocal.isometric.identification import compiled, resolve\n"
            "from myocal.isometric.nlp import _solver\n"
            "from myocal.isometric.solve import _ipopt_options\n"
            "from myocal.isometric.problem import load_problem\n"
            f"ident = resolve(load_problem({str(ROOT / 'problems' / 'width_slack.toml')!r}))\n"
            "_solver(ident, compiled(ident), _ipopt_options(ident, None, False, False))\n"
            f"print(ctypes.CDLL({_OPENBLAS!r}).openblas_get_num_threads())")
    clean = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_NUM_THREADS", "GOTO_NUM_THREADS",
                                                              "OMP_NUM_THREADS")}
    out = subprocess.run([sys.executable, "-c", code], env={**clean, **env}, capture_output=True, text=True, check=True)
    assert int(out.stdout.strip()) == min(threads, len(os.sched_getaffinity(0)))
