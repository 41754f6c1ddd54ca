"""Small file helpers: nothing is half-written (temp file in the same folder, then rename)."""

from __future__ import annotations

import json
import os
import tempfile
from contextlib import contextmanager
from pathlib import Path


@contextmanager
def atomic_path(path):
    """Yield a temporary path next to ``path``; rename it to ``path`` on success."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=path.suffix or ".tmp", dir=path.parent)
    os.close(fd)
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
        return path.read_text(encoding="utf-8")
    except OSError as exc:
        raise InputError(path, f"cannot read {what}: {exc.strerror}") from None
    except UnicodeDecodeError:
        raise InputError(path, f"{what} is not UTF-8 text") from None
