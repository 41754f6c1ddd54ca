"""Ipopt options given by a user, checked before any work is done.

Ipopt (Waechter & Biegler 2006, Math Program 106:25-57) rejects unknown options and invalid
values only when a solver is created, and writes its explanation to the C-level standard
output.  :func:`ipopt_option_error` creates a solver for a one-variable problem with the
options, captures that output, and returns the explanation (or None if the options are valid).
"""

from __future__ import annotations

import os
import sys
import tempfile

import casadi as ca


def _captured_stdout(action):
    """Run ``action()``; return its result (or exception) and what C code wrote to file descriptor 1."""
    sys.stdout.flush()
    saved = os.dup(1)
    with tempfile.TemporaryFile(mode="w+b") as capture:
        os.dup2(capture.fileno(), 1)
        try:
            result = action()
        except RuntimeError as exc:
            result = exc
        finally:
            os.dup2(saved, 1)
            os.close(saved)
        capture.seek(0)
        return result, capture.read().decode("utf-8", "replace")


def _one_error(key, value) -> str | None:
    if isinstance(value, bool) or not isinstance(value, (int, float, str)):
        return f"{key} = {value!r}: expected a number or a string"
    x = ca.SX.sym("x")

    def create():
        return ca.nlpsol("check", "ipopt", {"x": x, "f": x * x},
                         {"ipopt": {key: value, "print_level": 0, "sb": "yes"}, "print_time": False})

    result, printed = _captured_stdout(create)
    if not isinstance(result, RuntimeError):
        return None
    said = [line.strip() for line in printed.splitlines() if line.strip().startswith("Setting:")]
    if said:
        return f"{key} = {value!r}: " + said[0].replace(" Check the option documentation.", "")
    reason = str(result).strip().splitlines()[-1].split(": ", 1)[-1]
    if "is_int" in str(result) or "is_double" in str(result) or "type mismatch" in reason:
        reason = "wrong type (e.g. text where Ipopt expects a number)"
    return f"{key} = {value!r}: {reason}"


def ipopt_option_error(options: dict) -> str | None:
    """Why Ipopt rejects ``options`` (the first offending one), or None if it accepts them."""
    for key, value in options.items():
        error = _one_error(key, value)
        if error is not None:
            return error
    return None


__all__ = ["ipopt_option_error"]
