"""Freed memory kept in the heap while large NLPs are solved (myocal.numerics.memory).

What it must do is observable in the process's resident memory: a large block freed inside
``kept_heap`` stays resident (the next factorisation reuses it), and is returned once the block is
left.  glibc only; elsewhere the functions do nothing, and these tests are skipped.
"""

import subprocess
import sys
import textwrap

import numpy as np
import pytest

from myocal.numerics import memory

glibc = pytest.mark.skipif(memory._glibc() is None or not sys.platform.startswith("linux"),
                           reason="glibc's allocator (mallopt) on Linux only")


def _resident_mb() -> float:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * 4096 / 2 ** 20


def _freed_block_stays_mb() -> float:
    """Resident memory still held after a 200 MB block is written and freed."""
    before = _resident_mb()
    block = np.ones(25_000_000)
    del block
    return _resident_mb() - before


@glibc
def test_a_freed_block_stays_resident_inside_kept_heap_and_is_returned_after():
    assert _freed_block_stays_mb() < 50  # glibc's default: a block this large is unmapped when freed
    with memory.kept_heap():
        assert memory.kept()
        assert _freed_block_stays_mb() > 150
        with memory.kept_heap():  # nested: leaving the inner block keeps the memory
            pass
        assert memory.kept()
    assert not memory.kept()
    assert _freed_block_stays_mb() < 50


@glibc
def test_keep_freed_memory_lasts_for_the_process_through_kept_heap_blocks():
    # in a child process: the setting is for the rest of the process (what the myocal command does)
    code = textwrap.dedent(f"""
        import sys
        sys.path[:0] = {sys.path!r}
        import numpy as np
        from myocal.numerics import memory
        def resident():
            return int(open("/proc/self/statm").read().split()[1]) * 4096 / 2 ** 20
        assert memory.keep_freed_memory()
        with memory.kept_heap():
            pass
        assert memory.kept()
        before = resident()
        block = np.ones(25_000_000)
        del block
        print(resident() - before)
    """)
    held = float(subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True).stdout)
    assert held > 150


@glibc
def test_myocal_keep_heap_0_turns_it_off(monkeypatch):
    monkeypatch.setenv(memory.SWITCH, "0")
    with memory.kept_heap():
        assert not memory.kept()
        assert _freed_block_stays_mb() < 50
    assert not memory.keep_freed_memory()
    assert not memory.kept()
