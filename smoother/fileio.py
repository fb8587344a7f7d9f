"""File plumbing shared by the readers and writers: atomic writes and a strict CSV reader.

Every file `smoother` writes goes through `atomic_write`: a temporary file in
the destination folder, flushed, then `os.replace`d over the target, so that a
reader (or a crashed run) never sees half a file.

`read_csv_rows` is the one CSV reader behind telemetry, truth and attitude
files: it reports the *file line number* of every problem through
`CaseError(path, problem, line)`.  The files it reads are comma-separated
numbers and ISO times, so a line is split on commas; quoted fields (a CSV
library's or a spreadsheet's `"x"`), CRLF line ends, a UTF-8 byte-order mark
and blank trailing lines are accepted.
"""

from __future__ import annotations

import csv
import os
import re
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import CaseError
from .times import _ISO, parse_utc

_ZONE = re.compile(r"(Z|[+-]00:?00)$")


def atomic_write(path: str | Path, data: str | bytes) -> Path:
    """Write ``data`` (text as UTF-8, or bytes) to ``path`` atomically; return the path.

    The parent folder is created when missing.  Text is written with ``\\n``
    line ends on every platform.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = data.encode("utf-8") if isinstance(data, str) else bytes(data)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(payload)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    return path


@dataclass(frozen=True)
class CsvRows:
    """The data rows of a CSV file, split into fields.

    ``header`` the stripped column names; ``rows`` one list of (unstripped)
    fields per data row; ``line`` (N,) int the file line number (1-based) of
    each row.
    """

    path: Path
    header: list[str]
    rows: list[list[str]]
    line: np.ndarray

    def column(self, j: int) -> list[str]:
        """Field ``j`` of every row (the rows were checked to have it)."""
        return [r[j] for r in self.rows]


def read_text(path: Path, what: str, not_utf8: str) -> str:
    """The text of a file (UTF-8, a byte-order mark dropped); `CaseError` when it is missing, a folder,
    unreadable, or not UTF-8 (``not_utf8`` is then the message, at the line of the first bad byte)."""
    if not path.exists():
        raise CaseError(path, f"{what} not found")
    if path.is_dir():
        raise CaseError(path, f"{what} expected, found a folder")
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise CaseError(path, f"cannot read {what}: {exc.strerror or exc}") from None
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise CaseError(path, not_utf8, raw[: exc.start].count(b"\n") + 1) from None


def read_csv_rows(path: str | Path, expected: list[str], what: str = "file",
                  exact: bool = False) -> CsvRows:
    """Read a header row and data rows; the header must start with the ``expected`` names.

    ``exact`` requires the header to be exactly ``expected`` (no further
    columns).  Raises `CaseError` for a missing, unreadable or empty file, a
    header-only file, a wrong header (expected and got shown), a blank line
    between rows, or a row with fewer than ``len(expected)`` fields.
    """
    path = Path(path)
    text = read_text(path, what, f"not UTF-8 text ({what} must be a plain CSV file)")
    lines = text.replace("\r\n", "\n").replace("\r", "\n").split("\n")
    while lines and not lines[-1].strip():
        lines.pop()
    want = ",".join(expected)
    if not lines:
        raise CaseError(path, f"{what} is empty: expected a header row '{want}' and one row per line")
    # Quoted fields (`"x"`, a spreadsheet's or a CSV library's quoting) are read by the csv module; plain
    # ones by split, several times quicker on a day of telemetry and the same fields.
    if '"' in text:
        def split(rows):
            return list(csv.reader(rows, skipinitialspace=True))
    else:
        def split(rows):
            return [r.split(",") for r in rows]
    header = [h.strip() for h in split(lines[:1])[0]]
    ok = header == expected if exact else header[: len(expected)] == expected
    if not ok:
        tail = "" if exact else " (further columns may follow)"
        raise CaseError(path, f"wrong header: expected '{want}'{tail}, got '{lines[0].strip()}'", 1)
    if len(lines) == 1:
        raise CaseError(path, f"{what} has a header but no data rows", 1)
    body = lines[1:]
    rows = split(body)
    n_min = len(expected)
    short = [i for i, r in enumerate(rows) if len(r) < n_min] if min(map(len, rows)) < n_min else []
    if short:
        i = short[0]
        if not body[i].strip():
            raise CaseError(path, "blank line between data rows", i + 2)
        raise CaseError(path, f"too few columns: expected at least {n_min} ({want}), "
                              f"got {len(rows[i])}: '{body[i].strip()}'", i + 2)
    return CsvRows(path, header, rows, np.arange(2, len(rows) + 2))


def parse_times_column(csv: CsvRows, j: int = 0) -> np.ndarray:
    """Column ``j`` of ISO 8601 UTC times -> ``datetime64[ns]`` (N,); CaseError at the first bad line."""
    col = [s.strip() for s in csv.column(j)]
    bad = [i for i, s in enumerate(col) if _ISO.match(s) is None]
    if not bad:
        cleaned = [_ZONE.sub("", s).replace(" ", "T") for s in col]
        try:
            return np.array(cleaned).astype("datetime64[ns]")
        except ValueError:
            bad = list(range(len(col)))  # locate the first invalid one below
    for i in bad:
        try:
            parse_utc(col[i])
        except ValueError as exc:
            raise CaseError(csv.path, f"bad time in column '{csv.header[j]}': {exc}", int(csv.line[i])) from None
    raise AssertionError("unreachable")  # pragma: no cover


def parse_float_columns(csv: CsvRows, cols: list[int]) -> np.ndarray:
    """Columns ``cols`` as finite floats -> (N, len(cols)); CaseError at the first bad line."""
    fields = [[r[j] for j in cols] for r in csv.rows]
    try:
        values = np.array(fields).astype(float)
    except ValueError:
        values = None
    if values is not None:
        finite = np.isfinite(values)
        if finite.all():
            return values.reshape(len(fields), len(cols))
        i, k = np.argwhere(~finite)[0]
        raise CaseError(csv.path, f"column '{csv.header[cols[k]]}': expected a finite number, "
                                  f"got '{fields[i][k].strip()}'", int(csv.line[i]))
    for i, row in enumerate(fields):
        for k, s in enumerate(row):
            try:
                float(s)
            except ValueError:
                raise CaseError(csv.path, f"column '{csv.header[cols[k]]}': expected a number, "
                                          f"got '{s.strip()}'", int(csv.line[i])) from None
    raise AssertionError("unreachable")  # pragma: no cover


def check_increasing(csv: CsvRows, t: np.ndarray) -> None:
    """Raise CaseError at the first line whose time is not after the previous row's time."""
    d = np.diff(t.astype(np.int64))
    if d.size and d.min() <= 0:
        i = int(np.argmax(d <= 0))
        line, prev = int(csv.line[i + 1]), int(csv.line[i])
        t_here, t_prev = csv.rows[i + 1][0].strip(), csv.rows[i][0].strip()
        if d[i] == 0:
            raise CaseError(csv.path, f"duplicate time {t_here} (also on line {prev}): "
                                      "one reading per time expected", line)
        raise CaseError(csv.path, f"times not in increasing order: {t_here} comes after {t_prev} "
                                  f"(line {prev})", line)
