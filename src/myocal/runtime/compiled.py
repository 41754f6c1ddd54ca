"""Small CasADi functions compiled to C and loaded back (``ca.external``), cached on disk.

An NLP assembled from elements (:mod:`myocal.numerics.structured`) evaluates one small SX function
per element, thousands of times per Ipopt iteration.  CasADi's virtual machine interprets them;
the same function compiled by the system C compiler runs 2-4 times faster (a Hill step's Hessian,
mapped over 15 000 steps: 27 ms interpreted, 7 ms compiled), and compiling an element takes a
tenth of a second.  The library is keyed by the hash of its generated source, the compiler, its
flags, the machine's architecture and CasADi's version, so it is built once per element type and
reused by every later run.  It is compiled without fused multiply-adds, so it rounds exactly as the
virtual machine does: the same numbers, to the last bit.

Without a C compiler, with ``MYOCAL_COMPILE=0``, or once a build has failed in this process (one
warning), the function is returned as it is: the same results, slower.  The cache lives in
``$MYOCAL_CACHE`` (default ``$XDG_CACHE_HOME/myocal``, else ``~/.cache/myocal``); a library is
built and loaded under a temporary name, then renamed, so no process ever loads a half-written one,
and a cached library that no longer loads is built again.
"""

from __future__ import annotations

import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import warnings
from functools import cache
from pathlib import Path

import casadi as ca

#: environment variable: "0" evaluates with CasADi's virtual machine (no compiler needed)
SWITCH = "MYOCAL_COMPILE"
#: no fused multiply-add contraction: the compiled code rounds exactly as CasADi's virtual machine
#: (GCC contracts ``a*b + c`` by default wherever the target has FMA instructions)
FLAGS = ("-O2", "-ffp-contract=off", "-fPIC", "-shared")
#: seconds one compilation may take before it counts as failed
TIMEOUT_S = 300
#: set after a failed build: the rest of the process evaluates interpreted, with one warning
_FAILED: list = []


class CompileWarning(RuntimeWarning):
    """Element functions are not compiled (no usable cache, or a failed build): this process evaluates
    them by CasADi's virtual machine, with the same numbers, slower."""


def _give_up(reason: str) -> None:
    _FAILED.append(reason)
    warnings.warn(f"{reason}; element functions are evaluated by CasADi's virtual machine instead (the same "
                  "numbers, slower)", CompileWarning, stacklevel=3)


def usable() -> bool:
    """Whether :func:`compiled` will compile: :func:`enabled`, and the cache folder can be created and
    written (otherwise one :class:`CompileWarning`, and the rest of the process stays interpreted).  A
    caller about to fork workers checks it first, so that they do not each warn."""
    if not enabled():
        return False
    folder = cache_dir()
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as exc:
        _give_up(f"the compile cache {folder} cannot be written ({exc.strerror or exc}; set MYOCAL_CACHE to a "
                 "writable folder, or MYOCAL_COMPILE=0)")
        return False
    return True


def cache_dir() -> Path:
    """Where compiled libraries are kept: ``$MYOCAL_CACHE``, else ``$XDG_CACHE_HOME/myocal``, else
    ``~/.cache/myocal`` (relative settings are ignored, as the XDG specification says; without a home
    directory, a folder of this user's in the temporary directory)."""
    for root in (os.environ.get("MYOCAL_CACHE"), _joined(os.environ.get("XDG_CACHE_HOME"), "myocal"),
                 _joined(os.path.expanduser("~"), ".cache", "myocal")):
        if root and os.path.isabs(root):
            return Path(root) / "compiled"
    return Path(tempfile.gettempdir()) / f"myocal-{os.getuid() if hasattr(os, 'getuid') else 'user'}" / "compiled"


def _joined(root: str | None, *parts: str) -> str | None:
    return os.path.join(root, *parts) if root else None


def compiler() -> str | None:
    """The system C compiler's command (cc, gcc or clang, the first found), or None."""
    for cc in ("cc", "gcc", "clang"):
        if shutil.which(cc):
            return cc
    return None


@cache
def _found_compiler() -> str | None:
    return compiler()


def enabled() -> bool:
    """Whether :func:`compiled` compiles (a C compiler is found, ``MYOCAL_COMPILE`` is not "0", and no
    build has failed in this process)."""
    return os.environ.get(SWITCH, "1").strip() != "0" and not _FAILED and _found_compiler() is not None


def _source(fn: ca.Function) -> bytes:
    with tempfile.TemporaryDirectory(prefix="myocal_cg_") as tmp:
        gen = ca.CodeGenerator(f"{fn.name()}.c", {"with_header": False})
        gen.add(fn)
        gen.generate(tmp + os.sep)
        return Path(tmp, f"{fn.name()}.c").read_bytes()


def _build(source: bytes, library: Path, cc: str, name: str) -> ca.Function:
    """Compile ``source`` to ``library``: built and loaded under a temporary name first, so that only a
    library that loads is ever put in place (atomically)."""
    library.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="myocal_cc_", dir=library.parent) as tmp:
        src = Path(tmp, "element.c")
        src.write_bytes(source)
        out = Path(tmp, library.name)
        try:
            result = subprocess.run([cc, *FLAGS, str(src), "-o", str(out)], capture_output=True, text=True,
                                    errors="replace", timeout=TIMEOUT_S)
        except subprocess.TimeoutExpired:
            raise RuntimeError(f"{cc} took more than {TIMEOUT_S} s") from None
        if result.returncode != 0:
            raise RuntimeError(f"{cc} exited {result.returncode}: {(result.stderr or result.stdout).strip()[:500]}")
        ca.external(name, str(out))  # loads, or raises before anything is in place
        with open(out, "rb") as f:
            os.fsync(f.fileno())
        os.replace(out, library)
    return ca.external(name, str(library))


def compiled(fn: ca.Function) -> ca.Function:
    """``fn`` (an SX function) compiled to C, or ``fn`` itself where that is off or impossible."""
    if not usable():
        return fn
    cc = _found_compiler()
    try:
        source = _source(fn)
        key = hashlib.sha256(b"\0".join([source, cc.encode(), " ".join(FLAGS).encode(), platform.machine().encode(),
                                         ca.CasadiMeta.version().encode()])).hexdigest()[:20]
        library = cache_dir() / f"{fn.name()}_{key}.so"
        if library.is_file():
            try:
                return ca.external(fn.name(), str(library))
            except RuntimeError:  # damaged (or not this machine's): built again below
                library.unlink(missing_ok=True)
        return _build(source, library, cc, fn.name())
    except (OSError, RuntimeError) as exc:
        _give_up(f"could not compile {fn.name()} ({exc})")
        return fn


__all__ = ["compiled", "compiler", "enabled", "usable", "cache_dir", "CompileWarning", "SWITCH"]
