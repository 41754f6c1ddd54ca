"""glibc's allocator tuned to keep freed memory in the heap (myocal.runtime.memory).

What it must do is observable in a process's resident memory: a large block written and freed
stays resident once :func:`keep_freed_memory` has run (the next factorisation reuses it), and is
returned to the system otherwise.  The setting is for the whole process, so each test runs in a
new one.  glibc on Linux only; elsewhere the function does nothing, and these tests are skipped.
"""

import os
import subprocess
import sys
import textwrap

import pytest

from myocal.runtime import memory

pytestmark = pytest.mark.skipif(memory._glibc() is None or not sys.platform.startswith("linux"),
                                reason="glibc's allocator (mallopt) on Linux only")

CHILD = """
    import os, sys
    sys.path[:0] = {path!r}
    import numpy as np
    from myocal.runtime import memory

    def held_mb():
        # resident memory still held after a 200 MB block is written and freed
        page = os.sysconf("SC_PAGE_SIZE")
        resident = lambda: int(open("/proc/self/statm").read().split()[1]) * page / 2 ** 20
        before = resident()
        block = np.ones(25_000_000)
        del block
        return resident() - before

"""


def _child(body: str, **env) -> str:
    code = textwrap.dedent(CHILD.format(path=sys.path)) + textwrap.dedent(body)
    environment = {k: v for k, v in os.environ.items() if k not in memory.USER_SETTINGS + (memory.SWITCH,)}
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env={**environment, **env})
    assert run.returncode == 0, run.stderr
    return run.stdout.split()


def test_a_freed_block_is_returned_by_default_and_stays_resident_once_tuned():
    before, tuned, kept, after, again = _child("""
        before = held_mb()
        print(before, memory.keep_freed_memory(), memory.kept(), held_mb(), memory.keep_freed_memory())
    """)
    assert float(before) < 50  # glibc's default: a block this large is unmapped when freed
    assert (tuned, kept, again) == ("True", "True", "True")
    assert float(after) > 150


@pytest.mark.parametrize("env", [{memory.SWITCH: "0"}, {memory.SWITCH: " False"}, {memory.SWITCH: "OFF"},
                                 {"MALLOC_ARENA_MAX": "2"},
                                 {"GLIBC_TUNABLES": "glibc.malloc.mmap_max=8"}])
def test_the_switch_and_the_users_own_settings_leave_the_allocator_alone(env):
    tuned, kept, held = _child("print(memory.keep_freed_memory(), memory.kept(), held_mb())", **env)
    assert (tuned, kept) == ("False", "False")
    if memory.SWITCH in env:
        assert float(held) < 50


def test_the_myocal_command_tunes_it_before_it_runs():
    # cli.run() tunes the allocator, then runs main() (replaced here by one that reports what it sees)
    code = textwrap.dedent(f"""
        import sys
        sys.path[:0] = {sys.path!r}
        from myocal import cli
        from myocal.runtime import memory
        cli.main = lambda: 10 + memory.kept()
        cli.run()
    """)
    environment = {k: v for k, v in os.environ.items() if k not in memory.USER_SETTINGS + (memory.SWITCH,)}
    assert subprocess.run([sys.executable, "-c", code], env=environment).returncode == 11


def test_a_switch_value_that_means_nothing_is_named_in_one_warning_line():
    code = textwrap.dedent(f"""
        import sys
        sys.path[:0] = {sys.path!r}
        from myocal import cli
        cli.main = lambda: 0
        cli.run()
    """)
    environment = {k: v for k, v in os.environ.items() if k not in memory.USER_SETTINGS}
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env={**environment, memory.SWITCH: "maybe"})
    assert run.returncode == 0
    assert run.stderr.splitlines() == ["myocal: warning: MYOCAL_KEEP_HEAP='maybe' is neither 0/false/off/no nor "
                                       "1/true/on/yes; freed memory is kept (the default)"]
    for value in ("0", "1", " Yes ", ""):
        quiet = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                               env={**environment, memory.SWITCH: value})
        assert quiet.stderr == "", value
