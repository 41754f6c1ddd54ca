"""Small file helpers: nothing is half-written (a temporary file or folder beside the target, then a
rename), and myocal writes only into folders that are new, empty or its own."""

from __future__ import annotations

import atexit
import json
import math
import os
import re
import shutil
import sys
import tempfile
import tomllib
from contextlib import contextmanager
from pathlib import Path


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextmanager
def atomic_path(path):
    """Yield a temporary path next to ``path``; rename it to ``path`` on success."""
    from .errors import InputError

    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=path.suffix or ".tmp", dir=path.parent)
    except OSError as exc:  # an unwritable or vanished folder is the user's to fix, not a traceback
        raise InputError(path, f"cannot be written: {exc.strerror} (in {path.parent})") from None
    os.close(fd)
    os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes it private; results are ordinary files
    try:
        yield Path(tmp)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_text(path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


def atomic_write_json(path, obj) -> None:
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=False, allow_nan=False) + "\n")


def read_user_json(path, what: str = "file"):
    """The JSON document of a user's file, or an :class:`~myocal.errors.InputError` naming the file
    (and the line and column of a syntax error)."""
    from .errors import InputError

    try:
        return json.loads(read_user_text(path, what))
    except json.JSONDecodeError as exc:
        raise InputError(path, f"{what} is not valid JSON: {exc.msg}", line=exc.lineno, column=exc.colno) from None


def read_user_text(path, what: str = "file") -> str:
    """Text of a user's file, or an :class:`~myocal.errors.InputError` naming it."""
    from .errors import InputError

    path = Path(path)
    try:
        # utf-8-sig: spreadsheet programs write "CSV UTF-8" with a byte-order mark
        return path.read_text(encoding="utf-8-sig")
    except IsADirectoryError:
        raise InputError(path, f"is a folder; expected a {what}") from None
    except OSError as exc:
        raise InputError(path, f"cannot read {what}: {exc.strerror}") from None
    except UnicodeDecodeError:
        raise InputError(path, f"{what} is not UTF-8 text") from None


_TOML_WHERE = re.compile(r"\s*\(at line (\d+), column (\d+)\)\s*$")


def parse_user_toml(path, text: str, what: str = "file") -> dict:
    """The TOML document ``text`` of a user's file; a syntax error names its line and column."""
    from .errors import InputError

    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        message = str(exc)
        where = _TOML_WHERE.search(message)
        if where:
            raise InputError(path, f"{what} is not valid TOML: {message[:where.start()]}", line=int(where.group(1)),
                             column=int(where.group(2))) from None
        raise InputError(path, f"{what} is not valid TOML: {message}") from None


def read_user_toml(path, what: str = "file") -> tuple[dict, str]:
    """``(document, text)`` of a user's TOML file (errors as :func:`parse_user_toml`)."""
    text = read_user_text(path, what)
    return parse_user_toml(path, text, what), text


_NUMBER = re.compile(r"^\s*[+-]?((\d+\.?\d*|\.\d+)([eE][+-]?\d+)?|nan|inf|infinity)\s*$", re.IGNORECASE)


def finite_number(value) -> bool:
    """Whether a value read from a user's file (TOML, JSON) is a finite real number: an int or a float, not a
    bool, finite as a float.  A TOML integer may have more digits than a float can hold (``math.isfinite``
    and numpy's ``isfinite`` raise on it instead of answering): such a value is not finite."""
    import numpy as np  # numpy's scalars are numbers too (a value computed rather than read)

    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
        return False
    try:
        return math.isfinite(float(value))
    except OverflowError:
        return False


def parse_number(cell: str) -> float:
    """A decimal number as written in a CSV cell (``nan`` and ``inf`` pass, for the caller's finiteness
    check to name); ValueError for anything else, e.g. ``1_129.55``, which Python's ``float`` takes."""
    if not _NUMBER.match(cell):
        raise ValueError(cell)
    return float(cell)


# ---------------------------------------------------------------------------
# output folders: written as a unit, only where myocal may write
# ---------------------------------------------------------------------------

#: marker file of a folder myocal wrote (JSON: version, kind, the items complete so far)
MARKER = ".myocal"
#: result files by which folders of earlier myocal versions (before the marker) are recognised
LEGACY_RESULT_FILES = ("fit.json", "failure.json", "loop.json", "study.json", "params.json", "summary.json",
                       "comparison.json", "myocal_codegen.json")
#: first line of a subject.toml that ``myocal synth`` wrote
SYNTH_SIGNATURE = "# Generated by myocal"


#: names of the files myocal writes into result folders (figures are ``*.png``)
RESULT_NAMES = set(LEGACY_RESULT_FILES) | {
    MARKER, "report.md", "problem_resolved.toml", "predictions.csv", "comparison.md", "verify.json",
    "myocal_model.c", "myocal_model.h", "myocal.h", "myocal_equilibrium.c", "example.c", "Makefile",
    "libmyocal_model.so", "example", "subject.toml", "isometric.csv", "passive.csv", "trials.png", "design.csv",
    "design.json", "report.html", "leg8.osim", "export.json", "osim_verify.json", "state.json", "cohort.csv", "population.json", "population_truth.csv"}
#: a folder of per-item JSON results (a cohort's subjects/), recognised by its marker's kind
JSON_ITEM_KINDS = ("cohort-subjects",)


def _is_synthetic_subject(folder: Path) -> bool:
    try:
        return (folder / "subject.toml").read_text(encoding="utf-8").startswith(SYNTH_SIGNATURE)
    except OSError:
        return False


def _foreign(folder: Path) -> list[str]:
    """Entries of ``folder`` that myocal did not write: files not named like its results, sub-folders that
    are not themselves myocal result folders (recursively), subject folders it did not generate."""
    if (folder / "subject.toml").exists() and not _is_synthetic_subject(folder):
        return ["subject.toml"]
    out = []
    items = _kind(folder) in JSON_ITEM_KINDS
    for entry in folder.iterdir():
        if entry.is_dir():
            if _foreign(entry) or not (_has_result(entry) or _is_synthetic_subject(entry)):
                out.append(entry.name + "/")
        elif entry.name not in RESULT_NAMES and entry.suffix != ".png" and not (items and _is_item(entry)) \
                and not _is_own_temporary(entry.name, items):
            out.append(entry.name)
    return sorted(out)


def _is_item(path: Path) -> bool:
    """A per-item result (a JSON object naming itself by the file's stem, ``{"subject": "<stem>", ...}``)."""
    if path.suffix != ".json":
        return False
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError):
        return False
    return isinstance(doc, dict) and doc.get("subject") == path.stem


def _is_own_temporary(name: str, items: bool) -> bool:
    """A temporary file of :func:`atomic_path` (``.<result name>.<random><suffix>``) a kill left behind,
    or the lock of a folder being written inside this one."""
    rest = name[1:]
    return name.startswith(".") and (any(rest.startswith(r + ".") for r in RESULT_NAMES) or ".png." in rest
                                     or (items and ".json." in rest) or name.endswith(LOCK_SUFFIX))


def _has_result(folder: Path) -> bool:
    return (folder / MARKER).is_file() or any((folder / f).is_file() for f in LEGACY_RESULT_FILES)


def is_myocal_folder(folder) -> bool:
    """Does ``folder`` hold myocal results only (the marker or the result files of an earlier version, or
    subjects that ``myocal synth`` generated; nothing that myocal does not write)?"""
    folder = Path(folder)
    subjects = [c for c in folder.iterdir() if c.is_dir()]
    marked = _has_result(folder) or _is_synthetic_subject(folder) or (
        bool(subjects) and all(_is_synthetic_subject(c) for c in subjects))
    return marked and not _foreign(folder)


def _writable_ancestor(path: Path) -> Path:
    p = path.resolve()
    while not p.exists():
        p = p.parent
    return p


def _kind(folder: Path) -> str | None:
    try:
        return json.loads((folder / MARKER).read_text(encoding="utf-8")).get("kind")
    except (OSError, ValueError, AttributeError):
        return None


# ---------------------------------------------------------------------------
# one writer per output folder
# ---------------------------------------------------------------------------

#: the lock beside an output folder ``<parent>/.<name>.lock`` (JSON: pid, host, started, command)
LOCK_SUFFIX = ".lock"
#: an empty lock older than this (s) is the remains of a run killed while it wrote the lock
_EMPTY_LOCK_AGE_S = 30.0
#: locks this process holds: resolved output folder -> lock file
_HELD: dict[Path, Path] = {}


def lock_path(out) -> Path:
    out = Path(os.path.abspath(out))
    return out.parent / f".{out.name}{LOCK_SUFFIX}"


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, another user's
        return True
    return True


def _lock_owner(path: Path) -> dict | None:
    """The owner recorded in a lock, or None where the lock is stale (its process is gone on this host,
    or it is an empty lock left by a kill while it was written)."""
    import socket
    import time

    try:
        text = path.read_text(encoding="utf-8")
        age = time.time() - path.stat().st_mtime
    except FileNotFoundError:
        return None
    except OSError:
        return {"pid": "?", "host": "?", "started": "?"}
    try:
        owner = json.loads(text)
    except ValueError:
        return None if age > _EMPTY_LOCK_AGE_S else {"pid": "?", "host": "?", "started": "(being written)"}
    if not isinstance(owner, dict):
        return None
    if owner.get("host") == socket.gethostname() and isinstance(owner.get("pid"), int) \
            and (owner["pid"] == os.getpid() or not _pid_alive(owner["pid"])):
        return None  # our own from an earlier call that was not released, or its process died
    return owner


def acquire_output_lock(out) -> bool:
    """Take the lock of output folder ``out`` for this process; True if newly taken, False if it already
    holds it.  A lock of a live run (on this host, or any run on another host) is an
    :class:`~myocal.errors.InputError` naming its owner; a stale one is taken over."""
    import socket
    import time

    from .errors import InputError

    key = Path(os.path.abspath(out))
    if key in _HELD:
        return False
    path = lock_path(key)
    path.parent.mkdir(parents=True, exist_ok=True)
    record = json.dumps({"pid": os.getpid(), "host": socket.gethostname(),
                         "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "command": sys.argv[:8]})
    for _ in range(3):
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            owner = _lock_owner(path)
            if owner is not None:
                raise InputError(out, f"is being written by another myocal run (pid {owner.get('pid')} on host "
                                      f"{owner.get('host')}, since {owner.get('started')}); wait for it to end or "
                                      f"choose another --out (if that run is gone, delete {path})") from None
            try:
                os.unlink(path)
            except FileNotFoundError:
                pass
            continue
        except OSError as exc:
            raise InputError(out, f"cannot be written: no lock can be made in {path.parent} ({exc.strerror})") \
                from None
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(record)
        _HELD[key] = path
        _remove_leftovers(key)
        return True
    raise InputError(out, f"its lock {path} keeps changing; another run is starting: try again")


def release_output_lock(out) -> None:
    path = _HELD.pop(Path(os.path.abspath(out)), None)
    if path is not None:
        try:
            os.unlink(path)
        except OSError:
            pass


def release_output_locks() -> None:
    """Release every lock this process holds (the CLI at the end of a command; at exit)."""
    for key in list(_HELD):
        release_output_lock(key)


atexit.register(release_output_locks)


def _leftover_pattern(name: str) -> re.Pattern:
    """Sibling folders that :func:`result_folder` makes (``.<name>.<8 random>.tmp|.old``)."""
    return re.compile(rf"^\.{re.escape(name)}\.[a-z0-9_]{{8}}\.(tmp|old)$")


def _remove_leftovers(out: Path) -> list[str]:
    """Remove the temporary siblings of ``out`` that a killed run left (called with the lock held, so no
    live run owns them)."""
    pattern, removed = _leftover_pattern(out.name), []
    try:
        entries = list(out.parent.iterdir())
    except OSError:
        return removed
    for entry in entries:
        if pattern.match(entry.name) and entry.is_dir() and not entry.is_symlink():
            shutil.rmtree(entry, ignore_errors=True)
            removed.append(entry.name)
    return removed


def check_output_folder(out, inputs=(), kind: str | None = None) -> Path:
    """Refuse ``out`` unless it is new, empty or holds myocal results only (of the same ``kind``, where
    the marker says), no input lies inside it nor it inside an input folder, its parent can be written
    and no other run writes it (:func:`acquire_output_lock`).  Call it before any long computation, so
    that a bad ``--out`` fails first.  A symbolic link is followed: the folder returned is its target,
    where the results are written (the link stays)."""
    from .errors import InputError

    out = Path(out)
    if not str(out).strip():
        raise InputError("--out", "is empty; expected a folder")
    if out.is_symlink():
        out = Path(os.path.realpath(out))
    resolved = out.resolve()
    for path in inputs:
        p = Path(path).resolve()
        if p == resolved or resolved in p.parents:
            raise InputError(out, f"contains the input {path}; writing the results there would replace it")
        if p.is_dir() and p in resolved.parents:
            raise InputError(out, f"lies inside the input folder {path}; results there would become part of the "
                                  "input (choose a folder outside it)")
    if out.exists() and not out.is_dir():
        raise InputError(out, "is a file; expected an output folder (new, empty, or holding myocal results)")
    if out.is_dir() and any(out.iterdir()):
        if not is_myocal_folder(out):
            sample = _foreign(out)[:3] or sorted(p.name for p in out.iterdir())[:3]
            raise InputError(out, f"holds files that are not myocal results ({', '.join(sample)}); myocal replaces "
                                  "only new or empty folders or folders of its own results: choose another --out "
                                  "or move those files")
        existing = _kind(out)
        if kind is not None and existing is not None and existing != kind:
            raise InputError(out, f"holds the results of another kind ({existing}); choose another --out for "
                                  f"these ({kind}) or delete that folder")
    base = _writable_ancestor(out)
    if not base.is_dir():
        raise InputError(out, f"cannot be created: {base} is a file, not a folder")
    try:  # os.access says yes to root even on read-only or virtual file systems: try it
        os.rmdir(tempfile.mkdtemp(prefix=".myocal-probe.", dir=base))
    except OSError as exc:
        raise InputError(out, f"cannot be written: no folder can be made in {base} ({exc.strerror}; a read-only "
                              "or virtual file system?)") from None
    acquire_output_lock(out)
    return out


def _marker(kind: str, complete=None) -> str:
    from . import __version__

    return json.dumps({"myocal_version": __version__, "kind": kind, "complete": list(complete or [])}, indent=2) + "\n"


def _swap_into_place(tmp: Path, out: Path) -> None:
    """Rename the finished folder ``tmp`` to ``out``, replacing what was there."""
    if out.exists():
        old = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".old", dir=out.parent))
        os.rmdir(old)
        os.rename(out, old)
        os.rename(tmp, out)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.rename(tmp, out)


@contextmanager
def result_folder(out, kind: str, inputs=()):
    """Yield a temporary sibling folder of ``out``; when the block ends without error, mark it as
    myocal's and rename it to ``out`` (replacing an earlier result set as a whole).  On an error or
    Ctrl-C the temporary folder is removed and ``out`` is left as it was."""
    held = Path(os.path.abspath(out)) in _HELD or Path(os.path.realpath(out)) in _HELD
    out = check_output_folder(out, inputs, kind)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent))
        os.chmod(tmp, 0o777 & ~_umask())
        try:
            yield tmp
            (tmp / MARKER).write_text(_marker(kind), encoding="utf-8")
            _swap_into_place(tmp, out)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
    finally:
        if not held:  # taken here: released here (a command's own lock lasts to its end)
            release_output_lock(out)


def holds_results(out) -> bool:
    """Does ``out`` hold results other than a failure record (which a failed rerun must not replace)?"""
    out = Path(out)
    return out.is_dir() and any(e.name not in (MARKER, "failure.json") and not e.name.startswith(".")
                                for e in out.iterdir())


def clear_failure_record(out) -> None:
    """After a successful run into ``out``: remove the failure record of an earlier failed rerun beside it
    (``<out>.failed`` holding only ``failure.json``), which no longer describes ``out``."""
    out = Path(os.path.realpath(out))
    failed = out.with_name(out.name + ".failed")
    if failed.is_dir() and not failed.is_symlink() and {e.name for e in failed.iterdir()} <= {MARKER, "failure.json"}:
        shutil.rmtree(failed, ignore_errors=True)


def failure_folder(out) -> Path:
    """Where a failed run writes its ``failure.json``: ``out`` itself, unless ``out`` holds earlier results,
    which are kept; then the sibling ``<out>.failed``."""
    out = Path(os.path.realpath(out)) if Path(out).is_symlink() else Path(out)
    return out.with_name(out.name + ".failed") if holds_results(out) else out


def open_growing_folder(out, kind: str, inputs=()) -> Path:
    """A folder that gains items over time (a study's models, a verification beside an export): checked
    like :func:`result_folder`, created with its marker; add items with :func:`commit_item`."""
    out = check_output_folder(out, inputs, kind)
    out.mkdir(parents=True, exist_ok=True)
    if not (out / MARKER).is_file():
        atomic_write_text(out / MARKER, _marker(kind))
    return out


def commit_item(folder: Path, name: str) -> None:
    """Record ``name`` as complete in the folder's marker (atomically)."""
    try:
        doc = json.loads((folder / MARKER).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        doc = {"kind": "unknown", "complete": []}
    complete = [c for c in doc.get("complete", []) if c != name] + [name]
    atomic_write_text(folder / MARKER, _marker(doc.get("kind", "unknown"), complete))


def process_command() -> str:
    """The command line a result records when its writer is given none: this process's own
    (``python script.py ...`` for a script that calls the writers; the command line passes its own)."""
    program = Path(sys.argv[0]).name if sys.argv and sys.argv[0] else "python"
    return " ".join([program, *sys.argv[1:]])

