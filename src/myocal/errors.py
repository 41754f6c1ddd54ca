"""Errors for a user's mistakes: they name the file, the place and what was expected."""

from __future__ import annotations


class InputError(Exception):
    """Bad input from a user's file or command line.

    Printed by the CLI as ``file:line:column: message`` without a traceback.
    """

    def __init__(self, path, message: str, line: int | None = None, column: int | None = None):
        self.path = str(path)
        self.message = message
        self.line = line
        self.column = column
        super().__init__(str(self))

    def __reduce__(self):  # rebuilt from its fields when it crosses a process boundary
        return (type(self), (self.path, self.message, self.line, self.column))

    def __str__(self) -> str:
        where = self.path
        if self.line is not None:
            where += f":{self.line}"
            if self.column is not None:
                where += f":{self.column}"
        return f"{where}: {self.message}"


class ConvergenceError(RuntimeError):
    """A solver did not converge; its output must not be presented as a result.  ``starts``: the record of
    every start that was tried, where there were several (a fit's multistart), for the failure record."""

    def __init__(self, message: str, starts: list | None = None):
        super().__init__(message)
        self.starts = starts


class BuildError(RuntimeError):
    """An external build step (the C compiler) failed; the message carries its output."""
