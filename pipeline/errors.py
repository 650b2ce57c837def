"""Exceptions that reach users: each names the file (when there is one) and the problem."""

from __future__ import annotations


class Uw360Error(Exception):
    """Base class for errors uw360 reports to users."""


class CalibrationError(Uw360Error, ValueError):
    """A camera, housing or rig description is invalid (bad model, parameter count, range, ...)."""


class FormatError(Uw360Error, ValueError):
    """A file could not be read or written: it names the file and what is wrong in it."""

    def __init__(self, path, problem: str):
        self.path = str(path) if path is not None else None
        self.problem = problem
        where = f"{self.path}: " if self.path else ""
        super().__init__(f"{where}{problem}")
