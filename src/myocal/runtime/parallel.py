"""Independent solves in parallel worker processes: multistart starts, cross-validation folds, refits.

Workers are forked from the calling process, so they inherit every CasADi function and
Ipopt solver already built there (nothing is pickled but the index, the result and the stages
a job hands over with :func:`partial`) and run exactly the computation the caller would have
run: results are identical to a serial run, in the same order.  Inside a worker, inside any
daemonic process, and in a process that runs other Python threads (forking those is unsafe),
calls run serially.  Only on Linux: elsewhere ``fork`` is missing (Windows) or unsafe after
threads have started (macOS), and everything runs serially.

The machinery is deliberately small and has no locks: the job indices wait in a pipe that
the workers read four bytes at a time (Linux reads of a pipe are atomic with respect to
each other), and every worker sends its results back through a pipe of its own.  A worker
that dies (killed, out of memory, a crash in native code) therefore cannot leave anything
locked; it ends the map with :class:`WorkerError`.  (``multiprocessing.Pool`` was used
before and hung about one run in fifteen when a worker died: its ``terminate`` waits for a
queue lock that an idle worker holds while it blocks.)  An exception raised by a job
reaches the caller (as a ``RuntimeError`` naming it when it cannot be sent between
processes).  Workers ignore Ctrl-C (the caller stops them) and die with the caller.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import pickle
import select
import signal
import struct
import sys
import threading
import time

_IN_WORKER = False
_DEFAULT_WORKERS: int | None = None
_TOKEN = struct.Struct("<I")
_FRAME = struct.Struct("<Q")
_PIPE_TOKENS = 1000  # 4 000 bytes of indices: within one page, the smallest pipe buffer Linux gives
#: ``.sink``: where :func:`partial` sends this thread's running job's stages (None: outside a job that
#: wants them); per thread, since a process with threads maps serially in each of them
_PARTIAL = threading.local()


def _sink():
    return getattr(_PARTIAL, "sink", None)


def _set_sink(sink) -> None:
    _PARTIAL.sink = sink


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


def runs_in_parallel(workers: int | None = None) -> bool:
    """Whether :func:`parallel_map` with ``workers`` (default: :func:`default_workers`) would use worker
    processes here, rather than run its jobs one after the other in this process."""
    return (default_workers() if workers is None else int(workers)) > 1 and not _serial()


def _serial() -> bool:
    return (_IN_WORKER or not sys.platform.startswith("linux") or mp.current_process().daemon
            or threading.active_count() > 1)


def _mark_worker() -> None:
    global _IN_WORKER
    _IN_WORKER = True
    # Ctrl-C reaches the whole process group: the caller stops the workers, they stay quiet; and
    # SIGTERM (the caller stopping them) kills, whatever handler the caller had installed
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    try:  # die with the caller, however it ends (Linux: PR_SET_PDEATHSIG)
        import ctypes

        ctypes.CDLL(None).prctl(1, signal.SIGTERM)
    except (OSError, AttributeError):
        pass


def _message(index: int, ok: bool, value) -> bytes:
    """One result frame: its length, then the pickled ``(index, ok, value, finished_at)``."""
    try:
        body = pickle.dumps((index, ok, value, time.perf_counter()), protocol=pickle.HIGHEST_PROTOCOL)
        if not ok:
            pickle.loads(body)  # an exception that pickles but cannot be rebuilt
    except Exception as exc:
        what = f"{type(value).__name__}: {value}" if not ok else f"the result of job {index} cannot be sent back ({exc})"
        body = pickle.dumps((index, False, RuntimeError(what), time.perf_counter()))
    return _FRAME.pack(len(body)) + body


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view):]


def _partial_message(index: int, value) -> bytes:
    """An intermediate result frame (``ok`` None); a value that cannot travel raises in the job."""
    body = pickle.dumps((index, None, value, time.perf_counter()), protocol=pickle.HIGHEST_PROTOCOL)
    return _FRAME.pack(len(body)) + body


def partial(value) -> None:
    """Inside job ``i`` of :func:`parallel_map`: hand ``value`` to the caller's ``on_partial(i, value)``
    now, before the job ends (a stage of a long job, kept even if a later stage fails).  Elsewhere, or
    when the caller passed no ``on_partial``, it does nothing."""
    sink = _sink()
    if sink is not None:
        sink(value)


def _worker(job, n: int, block: int, tasks: int, results: int, wants_partial: bool) -> None:
    """Take blocks of job indices from ``tasks`` until it is empty, send each result to ``results``."""
    _mark_worker()
    _set_sink(None)  # never the caller's: a job's stages go to its own map's caller or nowhere
    while True:
        token = os.read(tasks, _TOKEN.size)
        if len(token) < _TOKEN.size:
            return
        first = _TOKEN.unpack(token)[0] * block
        for i in range(first, min(first + block, n)):
            _set_sink((lambda value, i=i: _write_all(results, _partial_message(i, value))) if wants_partial else None)
            try:
                frame = _message(i, True, job(i))
            except BaseException as exc:
                frame = _message(i, False, exc)
            finally:
                _set_sink(None)
            _write_all(results, frame)


#: An Ipopt start still running at this multiple of its wall-time limit is killed (the stretch study's
#: starts, the isometric fit's random starts): Ipopt checks ``max_wall_time`` only between iterations, and a
#: grinding start's single iteration (MUMPS factorisations) can take minutes; a start that ends its
#: iteration by then is left to Ipopt's own limit
HARD_LIMIT_FACTOR = 1.5
#: the status recorded for a start killed at that limit (it has no cost and no iteration count)
KILLED = "Killed_At_Hard_Time_Limit"


class DeadlineExceeded(RuntimeError):
    """:func:`call_with_deadline`: the call was still running at its deadline and was killed."""


def can_enforce_deadline() -> bool:
    """Whether :func:`call_with_deadline` can kill a call here (a fork is safe: Linux, no other threads)."""
    return sys.platform.startswith("linux") and threading.active_count() == 1


def call_with_deadline(deadline_s: float, function, *args, **kwargs):
    """``function(*args, **kwargs)`` in a forked child process that is killed if it still runs after
    ``deadline_s`` seconds of wall time: a hard limit for a computation that cannot stop itself (Ipopt
    checks its own ``max_wall_time`` only between iterations, and one MUMPS factorisation can take
    minutes).  Returns the result or raises the function's exception, as a direct call would (the
    child inherits everything built here, and only the result is sent back, pickled); raises
    :class:`DeadlineExceeded` at the deadline, :class:`WorkerError` if the child died otherwise.  What
    the call builds in memory stays in the child.  Where a fork is unsafe (:func:`can_enforce_deadline`)
    the function runs here, without the limit."""
    if not can_enforce_deadline():
        return function(*args, **kwargs)
    read, write = os.pipe()
    sys.stdout.flush()
    sys.stderr.flush()
    pid = os.fork()
    if pid == 0:  # the child: compute, send, leave without running the parent's exit handlers
        os.close(read)
        try:
            try:
                import ctypes

                ctypes.CDLL(None).prctl(1, signal.SIGKILL)  # die with the caller (PR_SET_PDEATHSIG)
            except (OSError, AttributeError):
                pass
            try:
                frame = _message(0, True, function(*args, **kwargs))
            except BaseException as exc:
                frame = _message(0, False, exc)
            _write_all(write, frame)
            sys.stdout.flush()
            sys.stderr.flush()
        finally:
            os._exit(0)
    os.close(write)
    buffer, end = bytearray(), time.monotonic() + deadline_s
    killed = complete = False
    try:
        while not complete:
            left = end - time.monotonic()
            if left <= 0:
                killed = True
                break
            ready, _, _ = select.select([read], [], [], min(left, 1.0))
            if ready:
                chunk = os.read(read, 1 << 16)
                complete = not chunk
                buffer += chunk
    finally:  # at the deadline, on Ctrl-C or any error here: the child goes too
        os.close(read)
        if not complete:
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        _, status = os.waitpid(pid, 0)
    if killed:
        raise DeadlineExceeded(f"still running after {deadline_s:g} s; killed")
    if len(buffer) < _FRAME.size or len(buffer) < _FRAME.size + _FRAME.unpack_from(buffer)[0]:
        raise WorkerError(f"the call ended without its result ({_describe(status)})")
    _, ok, value, _ = pickle.loads(bytes(buffer[_FRAME.size:]))
    if not ok:
        raise value
    return value


def _describe(status: int) -> str:
    if os.WIFSIGNALED(status):
        signum = os.WTERMSIG(status)
        return f"killed by signal {signum} ({signal.Signals(signum).name})"
    return f"exit code {os.waitstatus_to_exitcode(status)}"


def parallel_map(job, n: int, workers: int | None = None, meanwhile=None, timing: dict | None = None,
                 on_result=None, on_partial=None) -> list:
    """``[job(0), ..., job(n - 1)]``, computed by up to ``workers`` forked processes (default: the cores).

    ``job`` may be any callable (a closure over solvers and data); its results must pickle.
    ``meanwhile()`` runs in this process while the workers compute (after the jobs when
    they run serially): work the caller needs next that does not depend on the results.
    ``timing["finished"]`` is set to the ``time.perf_counter()`` when the last job ended.
    ``on_result(i, value)`` runs in this process as each result arrives (a progress bar), and
    ``on_partial(i, value)`` as each intermediate result that job ``i`` sends with :func:`partial`
    arrives (always before that job's own result; when a job fails, the stages of jobs still running
    in other workers are not waited for).
    """
    workers = min(default_workers() if workers is None else int(workers), n)
    timing = {} if timing is None else timing
    if not runs_in_parallel(workers):
        results = []
        outer = _sink()  # a serial map inside a job: the job's own partial() must still reach its caller

        def stage(i, value):
            inner = _sink()
            _set_sink(outer)  # on_partial runs as the caller would: its partial() goes to the caller's caller
            try:
                on_partial(i, value)
            finally:
                _set_sink(inner)

        try:
            for i in range(n):
                _set_sink((lambda value, i=i: stage(i, value)) if on_partial is not None else None)
                results.append(job(i))
                _set_sink(outer)
                if on_result is not None:
                    on_result(i, results[-1])
        finally:
            _set_sink(outer)
        timing["finished"] = time.perf_counter()
        if meanwhile is not None:
            meanwhile()
        return results

    block = -(-n // _PIPE_TOKENS)  # indices per token, so that every token fits in the pipe at once
    tasks_read, tasks_write = os.pipe()
    _write_all(tasks_write, b"".join(_TOKEN.pack(k) for k in range(-(-n // block))))
    os.close(tasks_write)  # an empty pipe now reads as the end: no more work
    for stream in (sys.stdout, sys.stderr):  # or the children would print the caller's buffers again
        try:
            stream.flush()
        except (AttributeError, ValueError, OSError):
            pass
    children: dict[int, int] = {}  # result pipe -> pid
    try:
        for _ in range(workers):
            read_end, write_end = os.pipe()
            try:
                pid = os.fork()
            except OSError:
                os.close(read_end)
                os.close(write_end)
                raise
            if pid == 0:  # the worker: never returns into the caller's code
                code = 0
                try:
                    os.close(read_end)
                    for fd in children:
                        os.close(fd)
                    _worker(job, n, block, tasks_read, write_end, on_partial is not None)
                except BaseException:
                    code = 1
                finally:
                    os._exit(code)
            os.close(write_end)
            children[read_end] = pid
        os.close(tasks_read)
        tasks_read = -1
        if meanwhile is not None:
            meanwhile()
        return _collect(children, n, timing, on_result, on_partial)
    finally:
        if tasks_read >= 0:
            os.close(tasks_read)
        for fd, pid in children.items():
            try:
                os.kill(pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
            try:
                os.waitpid(pid, 0)
            except ChildProcessError:
                pass
            try:
                os.close(fd)
            except OSError:
                pass
        children.clear()


def _collect(children: dict[int, int], n: int, timing: dict, on_result=None, on_partial=None) -> list:
    """Read every worker's frames until all pipes end; the results in index order."""
    results: dict[int, object] = {}
    buffers = {fd: bytearray() for fd in children}
    open_fds = set(children)
    poller = select.poll()  # not select(): it fails on descriptors above 1023
    for fd in open_fds:
        poller.register(fd, select.POLLIN | select.POLLHUP | select.POLLERR)
    while open_fds:
        ready = [fd for fd, _ in poller.poll()]
        for fd in ready:
            chunk = os.read(fd, 1 << 20)
            if chunk:
                buffers[fd] += chunk
                before = set(results)
                partials: list = []
                try:
                    _unpack(buffers[fd], results, timing, partials)
                finally:  # what arrived before a failed job's error is still handed over
                    for i, value in partials if on_partial is not None else ():
                        on_partial(i, value)
                    if on_result is not None:
                        for i in sorted(set(results) - before):
                            on_result(i, results[i])
                continue
            open_fds.discard(fd)
            poller.unregister(fd)
            pid = children.pop(fd)
            os.close(fd)
            _, status = os.waitpid(pid, 0)
            if buffers[fd]:
                raise WorkerError(f"worker process {pid} sent half a result ({_describe(status)})")
            if status != 0:
                raise WorkerError(f"worker process {pid} ended without its result ({_describe(status)}: "
                                  "killed, out of memory, or a crash in native code)")
    missing = [i for i in range(n) if i not in results]
    if missing:
        raise WorkerError(f"jobs {missing} returned no result")
    return [results[i] for i in range(n)]


def _unpack(buffer: bytearray, results: dict, timing: dict, partials: list) -> None:
    while len(buffer) >= _FRAME.size:
        size = _FRAME.unpack_from(buffer)[0]
        if len(buffer) < _FRAME.size + size:
            return
        index, ok, value, finished = pickle.loads(bytes(buffer[_FRAME.size:_FRAME.size + size]))
        del buffer[:_FRAME.size + size]
        if ok is None:
            partials.append((index, value))
            continue
        if not ok:
            raise value
        results[index] = value
        timing["finished"] = max(timing.get("finished", finished), finished)


__all__ = ["available_workers", "default_workers", "set_default_workers", "parallel_map", "partial", "WorkerError"]
