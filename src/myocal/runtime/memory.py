"""Freed memory kept in the process for the next allocation: glibc's allocator tuned for MUMPS.

MUMPS (Ipopt's linear solver) allocates its work arrays afresh for every factorisation.  glibc
serves blocks that large with ``mmap`` and returns them with ``munmap``, so every factorisation
pays page faults on fresh pages.  Measured with Ipopt's timing statistics on the shipped trials:
the DM stretch calibration spent 10 s of its 86 s in system time doing that, and took 76 s with
the memory kept (82 -> 76 s, and 98 -> 83 s on a slower day, each against the same run's baseline,
which also has Ipopt's default options for Hill).  The shipped loop's small NLPs gain little: 3 %
in one comparison of alternated runs, within the noise in two benchmarks (0.96x, 1.03x).  Where the
memory comes from does not change the arithmetic: the iterates are the same to the last digit.

:func:`keep_freed_memory` tunes glibc's allocator (``mallopt``: no ``mmap`` for large blocks, the
heap trimmed only beyond :data:`TRIM_THRESHOLD`) for the rest of the process. The ``myocal``
command calls it when it starts (its worker processes inherit it); a library caller may call it
too. It is for the whole process because glibc cannot be put back as it was: any ``mallopt`` of
these parameters also ends glibc's self-adjusting mmap threshold for good, so a tuning undone after
one solve would leave the allocator worse than before it. Nothing is changed with another C library
(macOS, Windows, musl), with ``MYOCAL_KEEP_HEAP=0`` (or ``false``, ``off``, ``no``:
:data:`SWITCH`), or when the user has tuned glibc's allocator already (one of :data:`USER_SETTINGS`
set, or ``glibc.malloc`` tunables in ``GLIBC_TUNABLES``). Blocks freed by threads other than the
main one may still be unmapped (glibc serves large blocks of a thread's arena with ``mmap``
regardless); the solves here run in the main thread of each process.
"""

from __future__ import annotations

import functools
import os

#: glibc's mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD, _M_MMAP_MAX = -1, -4
#: free memory at the top of the heap beyond this is still returned to the system (bytes)
TRIM_THRESHOLD = 1 << 30
#: the environment variable that turns it off ("0", "false", "off" or "no", in any case)
SWITCH = "MYOCAL_KEEP_HEAP"
_OFF = ("0", "false", "off", "no")
_ON = ("", "1", "true", "on", "yes")
#: environment variables by which a user tunes glibc's allocator (then left as the user set it)
USER_SETTINGS = ("MALLOC_MMAP_MAX_", "MALLOC_TRIM_THRESHOLD_", "MALLOC_MMAP_THRESHOLD_", "MALLOC_TOP_PAD_",
                 "MALLOC_ARENA_MAX", "MALLOC_PERTURB_")

_tuned = False  #: whether keep_freed_memory has tuned the allocator in this process


@functools.cache
def _glibc():
    """The C library if it is glibc (the one whose mallopt parameters are set here), else None."""
    try:
        import ctypes

        libc = ctypes.CDLL(None)
        libc.gnu_get_libc_version  # glibc only  # noqa: B018
        return libc
    except Exception:  # not glibc (AttributeError), Windows (CDLL(None) is a TypeError there), no ctypes
        return None


def _user_tuned() -> bool:
    return any(os.environ.get(name) for name in USER_SETTINGS) or \
        "glibc.malloc" in os.environ.get("GLIBC_TUNABLES", "")


def keep_freed_memory() -> bool:
    """Keep freed memory in the heap for the rest of the process; True if the allocator is (now) tuned.
    Calling it again does nothing more."""
    global _tuned
    if _tuned:
        return True
    libc = _glibc()
    if libc is None or os.environ.get(SWITCH, "").strip().lower() in _OFF or _user_tuned():
        return False
    if libc.mallopt(_M_MMAP_MAX, 0) != 1 or libc.mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD) != 1:
        return False  # (mallopt returns 1 on success)
    _tuned = True
    return True


def kept() -> bool:
    """Whether :func:`keep_freed_memory` has tuned glibc's allocator in this process."""
    return _tuned


def switch_problem() -> str | None:
    """What is wrong with the value of :data:`SWITCH`, or None (unset, or one of the values it takes)."""
    value = os.environ.get(SWITCH)
    if value is None or value.strip().lower() in _ON + _OFF:
        return None
    return f"{SWITCH}={value!r} is neither 0/false/off/no nor 1/true/on/yes; freed memory is kept (the default)"


__all__ = ["keep_freed_memory", "kept", "switch_problem", "TRIM_THRESHOLD", "SWITCH", "USER_SETTINGS"]
