"""Independent solves in parallel worker processes: multistart starts, cross-validation folds, refits.

Workers are forked from the calling process, so they inherit every CasADi function and
Ipopt solver already built there (nothing is pickled but the index and the result) and
run exactly the computation the caller would have run: results are identical to a serial
run, in the same order.  Inside a worker, or inside any daemonic process, nested calls run
serially.  Only on Linux: elsewhere ``fork`` is missing (Windows) or unsafe after threads
have started (macOS), and everything runs serially.

A worker that dies (killed, out of memory, a crash in native code) ends the map with
:class:`WorkerError` instead of a hang; an exception raised by a job reaches the caller
(as a ``RuntimeError`` naming it when it cannot be sent between processes).  Workers
ignore Ctrl-C (the caller stops them) and die with the caller.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import pickle
import signal
import sys
import time

_JOB = None
_IN_WORKER = False
_DEFAULT_WORKERS: int | None = None


class WorkerError(RuntimeError):
    """A worker process ended without returning its result."""


def available_workers() -> int:
    """Cores this process may use (affinity-aware)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def set_default_workers(workers: int | None) -> int | None:
    """Worker processes of every later :func:`parallel_map` that does not name its own (None: the
    cores); returns the previous setting."""
    global _DEFAULT_WORKERS
    if workers is not None and (not isinstance(workers, int) or workers < 1):
        raise ValueError(f"workers must be a positive integer, not {workers!r}")
    previous, _DEFAULT_WORKERS = _DEFAULT_WORKERS, workers
    return previous


def default_workers() -> int:
    return _DEFAULT_WORKERS if _DEFAULT_WORKERS is not None else available_workers()


def _mark_worker() -> None:
    global _IN_WORKER
    _IN_WORKER = True
    # Ctrl-C reaches the whole process group: the caller stops the pool, workers stay quiet
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:  # die with the caller, however it ends (Linux: PR_SET_PDEATHSIG)
        import ctypes

        ctypes.CDLL(None).prctl(1, signal.SIGTERM)
    except (OSError, AttributeError):
        pass


def _run(i):
    try:
        return _JOB(i)
    except BaseException as exc:
        try:
            pickle.loads(pickle.dumps(exc))
        except Exception:
            raise RuntimeError(f"{type(exc).__name__}: {exc}") from None
        raise


def _serial() -> bool:
    return _IN_WORKER or mp.current_process().daemon or not sys.platform.startswith("linux")


def parallel_map(job, n: int, workers: int | None = None, meanwhile=None, timing: dict | None = None) -> list:
    """``[job(0), ..., job(n - 1)]``, computed by up to ``workers`` forked processes (default: the cores).

    ``job`` may be any callable (a closure over solvers and data); its results must pickle.
    ``meanwhile()`` runs in this process while the workers compute (after the jobs when
    they run serially): work the caller needs next that does not depend on the results.
    ``timing["finished"]`` is set to the ``time.perf_counter()`` when the last job ended.
    """
    workers = default_workers() if workers is None else int(workers)
    workers = min(workers, n)
    timing = {} if timing is None else timing
    if workers <= 1 or _serial():
        results = [job(i) for i in range(n)]
        timing["finished"] = time.perf_counter()
        if meanwhile is not None:
            meanwhile()
        return results
    global _JOB
    previous, _JOB = _JOB, job
    try:
        # a multiprocessing Pool: it takes every job at once (no feeding by a parent thread that
        # ``meanwhile`` would compete with); the pool's context exit terminates the workers
        with mp.get_context("fork").Pool(workers, initializer=_mark_worker) as pool:
            first = list(pool._pool)
            pending = pool.map_async(_run, range(n), chunksize=1,
                                     callback=lambda _: timing.__setitem__("finished", time.perf_counter()))
            if meanwhile is not None:
                meanwhile()
            while not pending.ready():
                pending.wait(0.05)
                # the pool would silently replace a dead worker and wait forever for its job
                if any(w.exitcode is not None for w in first) and not pending.ready():
                    raise WorkerError("a worker process ended without a result (killed, out of memory, or a "
                                      "crash in native code)")
            return pending.get()
    finally:
        _JOB = previous


__all__ = ["available_workers", "default_workers", "set_default_workers", "parallel_map", "WorkerError"]
