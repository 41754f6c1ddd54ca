"""Freed memory kept in the process for the next allocation, while large NLPs are solved.

MUMPS (Ipopt's linear solver) allocates its work arrays afresh for every factorisation.  glibc
serves blocks that large with ``mmap`` and returns them with ``munmap``, so every factorisation
pays page faults on fresh pages.  Measured with Ipopt's timing statistics on the shipped trials:
the DM stretch calibration spent 10 s of its 86 s in system time doing that, and took 76 s with
the memory kept; the shipped loop went from 20.6 / 20.1 / 21.7 s to 20.0 / 19.7 / 20.4 s (runs
alternated).  Where the memory comes from does not change the arithmetic: the iterates are the
same to the last digit.

Only glibc's allocator is tuned (``mallopt``: no ``mmap`` for large blocks, the heap trimmed only
beyond :data:`TRIM_THRESHOLD`); with another C library (macOS, Windows, musl) nothing changes,
nor with ``MYOCAL_KEEP_HEAP=0`` in the environment (:data:`SWITCH`).
"""

from __future__ import annotations

import contextlib
import functools
import os

#: glibc's mallopt parameters (malloc.h) and their defaults
_M_TRIM_THRESHOLD, _M_MMAP_MAX = -1, -4
_DEFAULT_TRIM_THRESHOLD, _DEFAULT_MMAP_MAX = 128 * 1024, 65536
#: free memory at the top of the heap beyond this is returned to the system even while kept (bytes)
TRIM_THRESHOLD = 1 << 30

#: the environment variable that turns it off ("0")
SWITCH = "MYOCAL_KEEP_HEAP"

_depth = 0  #: kept_heap blocks entered and not left (keep_freed_memory: one that is never left)


@functools.cache
def _glibc():
    """The C library if it is glibc (the one whose mallopt parameters are set here), else None."""
    try:
        import ctypes

        libc = ctypes.CDLL(None)
        libc.gnu_get_libc_version  # glibc only  # noqa: B018
        return libc
    except (AttributeError, OSError, ImportError):
        return None


def _enter() -> bool:
    global _depth
    libc = _glibc()
    if libc is None or os.environ.get(SWITCH, "").strip() == "0":
        return False
    if _depth == 0:
        libc.mallopt(_M_MMAP_MAX, 0)
        libc.mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD)
    _depth += 1
    return True


def _leave() -> None:
    global _depth
    _depth -= 1
    if _depth == 0:
        libc = _glibc()
        libc.mallopt(_M_MMAP_MAX, _DEFAULT_MMAP_MAX)
        libc.mallopt(_M_TRIM_THRESHOLD, _DEFAULT_TRIM_THRESHOLD)
        libc.malloc_trim(0)


@contextlib.contextmanager
def kept_heap():
    """Keep freed memory in the heap while the block runs; afterwards glibc's defaults are restored and
    the heap is trimmed (unless an enclosing block, or :func:`keep_freed_memory`, still keeps it)."""
    entered = _enter()
    try:
        yield
    finally:
        if entered:
            _leave()


def keep_freed_memory() -> bool:
    """Keep freed memory in the heap for the rest of the process (the ``myocal`` command, whose
    worker processes inherit it); True if the allocator is glibc's and so was tuned."""
    return _enter()


def kept() -> bool:
    """Whether freed memory is being kept now."""
    return _depth > 0


__all__ = ["kept_heap", "keep_freed_memory", "kept", "TRIM_THRESHOLD", "SWITCH"]
