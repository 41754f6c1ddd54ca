"""Independent solves in parallel worker processes: multistart starts, cross-validation folds, refits.

Workers are forked from the calling process, so they inherit every CasADi function and
Ipopt solver already built there (nothing is pickled but the index and the result) and
run exactly the computation the caller would have run: results are identical to a serial
run, in the same order.  Inside a worker, nested calls run serially (a worker does not
fork again).  Only on Linux: elsewhere ``fork`` is missing (Windows) or unsafe after
threads have started (macOS), and everything runs serially.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import sys

_JOB = None
_IN_WORKER = False
_DEFAULT_WORKERS: int | None = None


def available_workers() -> int:
    """Cores this process may use (affinity-aware)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def set_default_workers(workers: int | None) -> None:
    """Worker processes of every later :func:`parallel_map` that does not name its own (None: the cores)."""
    global _DEFAULT_WORKERS
    if workers is not None and (not isinstance(workers, int) or workers < 1):
        raise ValueError(f"workers must be a positive integer, not {workers!r}")
    _DEFAULT_WORKERS = workers


def default_workers() -> int:
    return _DEFAULT_WORKERS if _DEFAULT_WORKERS is not None else available_workers()


def _mark_worker() -> None:
    global _IN_WORKER
    _IN_WORKER = True
    # Ctrl-C reaches the whole process group: the caller stops the pool, workers stay quiet
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _run(i):
    return _JOB(i)


def parallel_map(job, n: int, workers: int | None = None, meanwhile=None) -> list:
    """``[job(0), ..., job(n - 1)]``, computed by up to ``workers`` forked processes (default: the cores).

    ``job`` may be any callable (a closure over solvers and data); its results must pickle.
    ``meanwhile()`` runs in this process while the workers compute (after the jobs when
    they run serially): work the caller needs next that does not depend on the results.
    """
    workers = default_workers() if workers is None else int(workers)
    workers = min(workers, n)
    if workers <= 1 or _IN_WORKER or not sys.platform.startswith("linux"):
        results = [job(i) for i in range(n)]
        if meanwhile is not None:
            meanwhile()
        return results
    global _JOB
    previous, _JOB = _JOB, job
    try:
        with mp.get_context("fork").Pool(workers, initializer=_mark_worker) as pool:
            pending = pool.map_async(_run, range(n), chunksize=1)
            if meanwhile is not None:
                meanwhile()
            return pending.get()
    finally:
        _JOB = previous


__all__ = ["available_workers", "default_workers", "set_default_workers", "parallel_map"]
