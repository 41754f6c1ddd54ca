"""Many small independent jobs on a Dask cluster (:mod:`dask.distributed`): a ``LocalCluster`` of
single-threaded worker processes by default, or any scheduler by address.  ``myocal cohort`` fits its
subjects here; the jobs and what they compute are the caller's.
"""

from __future__ import annotations

import threading

from ..errors import InputError
from .parallel import available_workers

#: the most jobs one Dask task runs
MAX_CHUNK = 8


def _ignore_sigint():
    """Ignore SIGINT (in the main thread only; elsewhere nothing changes); the previous handler."""
    import signal

    if threading.current_thread() is not threading.main_thread():
        return None
    return signal.signal(signal.SIGINT, signal.SIG_IGN)


def _restore_sigint(previous) -> None:
    import signal

    if previous is not None:
        signal.signal(signal.SIGINT, previous)


#: seconds to reach a scheduler, and to wait for its first worker
CONNECT_TIMEOUT_S, WORKER_TIMEOUT_S = 30.0, 60.0


def connect(address: str):
    """A client of the Dask scheduler at ``address`` with at least one worker, or a clear InputError."""
    from dask.distributed import Client
    from distributed.comm import parse_address
    from distributed.comm.addressing import parse_host_port
    from distributed.comm.registry import backends

    expected = "expected an address like tcp://HOST:8786 (printed by `dask scheduler`)"
    if not address.strip():
        raise InputError("--scheduler", f"is empty; {expected}")
    try:
        scheme, location = parse_address(address, strict=False)
        if scheme not in backends:
            raise ValueError(f"unknown scheme {scheme!r}")
        parse_host_port(location)
    except (ValueError, TypeError) as exc:
        raise InputError("--scheduler", f"{address!r} is not a Dask scheduler address ({exc}); {expected}") from None
    outcome = {}

    def connect():  # in a thread: a server that is not Dask's can hold a handshake forever
        try:
            outcome["client"] = Client(address, timeout=f"{CONNECT_TIMEOUT_S / 2:g}s")
        except BaseException as exc:  # anything a foreign server's answer provokes
            outcome["error"] = exc

    thread = threading.Thread(target=connect, daemon=True)
    thread.start()
    thread.join(CONNECT_TIMEOUT_S)
    if thread.is_alive() or "error" in outcome:
        why = f"no answer in {CONNECT_TIMEOUT_S:g} s" if thread.is_alive() else \
            f"{type(outcome['error']).__name__}: {outcome['error']}"
        raise InputError("--scheduler", f"no Dask scheduler answers at {address} ({why}); start one with "
                                        "`dask scheduler` and workers with `dask worker ADDRESS --nthreads 1`")
    client = outcome["client"]
    try:
        client.wait_for_workers(1, timeout=WORKER_TIMEOUT_S)
    except (TimeoutError, OSError) as exc:
        client.close()
        raise InputError("--scheduler", f"the scheduler at {address} has no workers (waited {WORKER_TIMEOUT_S:g} s: "
                                        f"{exc}); start some with `dask worker {address} --nthreads 1`") from None
    return client


class DaskRunner:
    """Runs a function over many jobs on a Dask cluster (local unless a scheduler is given)."""

    def __init__(self, workers: int | None = None, scheduler: str | None = None):
        import logging

        from dask.distributed import Client, LocalCluster

        self.cluster = None
        self._shared = None
        if scheduler is not None:
            self.client = connect(scheduler)
        else:
            n = workers or available_workers()
            # Ctrl-C reaches the whole process group: the worker processes inherit an ignored SIGINT and
            # leave it to this one, which closes them (instead of each printing its tracebacks)
            previous = _ignore_sigint()
            try:
                # one single-threaded process per core: Ipopt and MUMPS are serial, the GIL would serialise threads
                self.cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                                            dashboard_address="127.0.0.1:0", silence_logs=logging.ERROR,
                                            env={"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1",
                                                 "MKL_NUM_THREADS": "1"})
            finally:
                _restore_sigint(previous)
            self.client = Client(self.cluster)
        self.n_workers = max(len(self.client.scheduler_info().get("workers", {})), 1)

    def map(self, function, shared, jobs, on_result, failed, max_chunk: int = MAX_CHUNK) -> None:
        """``function(shared, chunk)`` (a list of results, one per job of ``chunk``) over ``jobs`` in
        chunks; ``on_result(result)`` as each arrives (in any order).  ``shared`` is sent to every worker
        once and kept there while it is the same object; a chunk whose task raised (a worker that died)
        gives ``failed(job, exception)`` for each of its jobs."""
        from dask.distributed import as_completed

        if not jobs:
            return
        if self._shared is None or self._shared[0] is not shared:
            # sent once to every worker and kept for all rounds (a re-scatter of the same data would
            # share its key with the one being released: "lost dependencies")
            self._shared = (shared, self.client.scatter(shared, broadcast=True, hash=False))
        scattered = self._shared[1]
        # a few jobs per task: each task costs the scheduler and this process (which shares the cores
        # with the workers) a few ms, against tens of ms for a job; 4 tasks per worker at least, for balance
        size = max(1, min(max_chunk, len(jobs) // (4 * self.n_workers)))
        chunks = [jobs[k:k + size] for k in range(0, len(jobs), size)]
        futures = {self.client.submit(function, scattered, chunk, pure=False): chunk for chunk in chunks}
        for future in as_completed(futures):
            chunk = futures[future]
            try:
                results = future.result()
            except Exception as exc:  # a worker that died (KilledWorker) or an unexpected error in it
                results = [failed(job, exc) for job in chunk]
            for result in results:
                on_result(result)

    def close(self):
        self.client.close()
        if self.cluster is not None:
            self.cluster.close()
        # distributed keeps an offload thread alive after the client is gone; a process with other
        # threads runs myocal's forked solves serially (forking a threaded process is unsafe), so a
        # later fit in the same Python session would lose its parallel starts: replace the executor
        # with a fresh one (its thread starts only if Dask is used again)
        try:
            from concurrent.futures import ThreadPoolExecutor

            import distributed.utils as dask_utils

            old, dask_utils._offload_executor = dask_utils._offload_executor, ThreadPoolExecutor(
                max_workers=1, thread_name_prefix="Dask-Offload")
            old.shutdown(wait=True)
        except (ImportError, AttributeError):
            pass


__all__ = ["CONNECT_TIMEOUT_S", "MAX_CHUNK", "WORKER_TIMEOUT_S", "DaskRunner", "connect"]
