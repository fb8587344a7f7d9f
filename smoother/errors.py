"""Error classes: each carries the data a user needs to fix the problem.

Every error a user can cause (a bad file, a bad setting) derives from
`SmootherError`; the CLI prints `str(error)` as one line and exits non-zero.
Messages say what was expected next to what arrived.
"""

from __future__ import annotations

from pathlib import Path


class SmootherError(Exception):
    """Base of all errors the CLI reports as one line without a traceback."""

    exit_code = 2


class CaseError(SmootherError):
    """A problem in a user's file: names the file, the line where known, and the problem."""

    def __init__(self, path: str | Path | None, problem: str, line: int | None = None):
        self.path = None if path is None else Path(path)
        self.problem = problem
        self.line = line
        super().__init__(self._format())

    def _format(self) -> str:
        where = "<input>" if self.path is None else str(self.path)
        if self.line is not None:
            where = f"{where}:{self.line}"
        return f"{where}: {self.problem}"


class SettingsError(CaseError):
    """A setting with a wrong name, type, unit or value."""


class TleError(CaseError):
    """A two-line element set that is malformed, fails its checksum, or is too far from the data."""


class SolverError(SmootherError):
    """A solver that failed; carries the status so the caller can record it."""

    exit_code = 3

    def __init__(self, message: str, status: str = "failed"):
        self.status = status
        super().__init__(message)
