"""Small CasADi functions compiled to C and loaded back (``ca.external``), cached on disk.

An NLP assembled from elements (:mod:`myocal.numerics.structured`) evaluates one small SX function
per element, thousands of times per Ipopt iteration.  CasADi's virtual machine interprets them;
the same function compiled by the system C compiler runs 2-4 times faster (a Hill step's Hessian,
mapped over 15 000 steps: 27 ms interpreted, 7 ms compiled), and compiling an element takes a
tenth of a second.  The library is keyed by the hash of its generated source, the compiler, its
flags and CasADi's version, so it is built once per element type and reused by every later run.

Without a C compiler, with ``MYOCAL_COMPILE=0``, or if the build fails (with a warning), the
function is returned as it is: the results are the same to round-off, only slower.  The cache
lives in ``$MYOCAL_CACHE`` (default ``$XDG_CACHE_HOME/myocal``, else ``~/.cache/myocal``); a
library is written under a temporary name and renamed, so concurrent processes never load a
half-written one.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
import warnings
from functools import cache
from pathlib import Path

import casadi as ca

#: environment variable: "0" evaluates with CasADi's virtual machine (no compiler needed)
SWITCH = "MYOCAL_COMPILE"
FLAGS = ("-O2", "-fPIC", "-shared")


def cache_dir() -> Path:
    """Where compiled libraries are kept."""
    root = os.environ.get("MYOCAL_CACHE")
    if not root:
        root = os.path.join(os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache"),
                            "myocal")
    return Path(root) / "compiled"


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
    """Whether :func:`compiled` compiles (a C compiler is found and ``MYOCAL_COMPILE`` is not "0")."""
    return os.environ.get(SWITCH, "1").strip() != "0" and _found_compiler() is not None


def _source(fn: ca.Function) -> bytes:
    with tempfile.TemporaryDirectory(prefix="myocal_cg_") as tmp:
        gen = ca.CodeGenerator(f"{fn.name()}.c", {"with_header": False})
        gen.add(fn)
        gen.generate(tmp + os.sep)
        return Path(tmp, f"{fn.name()}.c").read_bytes()


def _build(source: bytes, library: Path, cc: str) -> None:
    library.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="myocal_cc_", dir=library.parent) as tmp:
        src = Path(tmp, "element.c")
        src.write_bytes(source)
        out = Path(tmp, library.name)
        result = subprocess.run([cc, *FLAGS, str(src), "-o", str(out)], capture_output=True, text=True)
        if result.returncode != 0:
            raise RuntimeError(f"{cc} exited {result.returncode}: {(result.stderr or result.stdout).strip()[:500]}")
        os.replace(out, library)


def compiled(fn: ca.Function) -> ca.Function:
    """``fn`` (an SX function) compiled to C, or ``fn`` itself where that is off or impossible."""
    if not enabled():
        return fn
    cc = _found_compiler()
    try:
        source = _source(fn)
        key = hashlib.sha256(b"\0".join([source, cc.encode(), " ".join(FLAGS).encode(),
                                         ca.CasadiMeta.version().encode()])).hexdigest()[:20]
        library = cache_dir() / f"{fn.name()}_{key}.so"
        if not library.is_file():
            _build(source, library, cc)
        return ca.external(fn.name(), str(library))
    except (OSError, RuntimeError) as exc:
        warnings.warn(f"could not compile {fn.name()} ({exc}); it is evaluated by CasADi's virtual machine instead",
                      RuntimeWarning, stacklevel=2)
        return fn


__all__ = ["compiled", "compiler", "enabled", "cache_dir", "SWITCH"]
