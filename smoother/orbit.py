"""Orbit: two-line element sets, their validation, and SGP4 positions in GCRF.

Conventions (interface.md): times UTC ``datetime64[ns]``, inertial frame GCRF.
SGP4 (python-sgp4, Vallado's C++ code, WGS-72, "improved" mode) gives
positions in TEME; they are rotated to GCRF with ``smoother.frames``.

Velocities are rotated with the same matrix: the rotation rate of TEME
relative to GCRF (precession and nutation, < 1e-10 rad/s) is neglected, an
error below 1e-6 km/s (1 mm/s) at 7000 km.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from sgp4.api import SGP4_ERRORS, Satrec

from smoother.constants import DAY_S
from smoother.errors import TleError
from smoother.frames import gcrf_to_teme
from smoother.times import format_utc, julian_date_utc

#: Length of each TLE line, characters (NORAD/Space-Track TLE format; CelesTrak "NORAD Two-Line Element Set Format").
TLE_LINE_LENGTH = 69

#: Format templates of the two lines (from python-sgp4's ``sgp4/io.py``):
#: ``N`` a digit (or a blank in a right-justified field); the blanks and the
#: decimal points must sit exactly in these columns.
_TEMPLATES = {
    1: "1 NNNNNC NNNNNAAA NNNNN.NNNNNNNN +.NNNNNNNN +NNNNN-N +NNNNN-N N NNNNN",
    2: "2 NNNNN NNN.NNNN NNN.NNNN NNNNNNN NNN.NNNN NNN.NNNN NN.NNNNNNNNNNNNNN",
}

_UNIX_EPOCH_JD = 2440587.5


@dataclass(frozen=True)
class Tle:
    """A validated two-line element set and its initialised SGP4 record.

    Build it with ``parse_tle``. ``epoch_utc`` is the element epoch
    (``datetime64[ns]``, UTC); ``satrec`` is python-sgp4's ``Satrec``.
    """

    line1: str
    line2: str
    satnum: int
    epoch_utc: np.datetime64
    satrec: Satrec = field(compare=False, repr=False)


def tle_checksum(line: str) -> int:
    """Modulo-10 checksum of the first 68 characters: digits count their value, '-' counts 1."""
    total = sum(int(c) if c.isdigit() else (1 if c == "-" else 0) for c in line[:68])
    return total % 10


def _line_error(path, problem: str, line: int | None, which: int) -> TleError:
    return TleError(path, problem, None if line is None else line + which - 1)


def _check_line(text: str, which: int, path, line: int | None) -> str:
    """Check one line's number, length, layout and checksum; return it without trailing blanks."""
    s = text.rstrip()
    if len(s) != TLE_LINE_LENGTH:
        raise _line_error(
            path, f"TLE line {which} length: expected {TLE_LINE_LENGTH} characters, got {len(s)}", line, which
        )
    template = _TEMPLATES[which]
    for column, (want, got) in enumerate(zip(template, s), start=1):
        if want in " ." and got != want:
            raise _line_error(
                path,
                f"TLE line {which} column {column}: expected {want!r}, found {got!r} "
                f"(format {template!r})",
                line,
                which,
            )
    if not s[-1].isdigit():
        raise _line_error(path, f"TLE line {which} checksum: expected a digit at column 69, found {s[-1]!r}", line, which)
    expected = tle_checksum(s)
    if int(s[-1]) != expected:
        raise _line_error(
            path, f"TLE line {which} checksum: expected {expected}, the line ends in {s[-1]}", line, which
        )
    return s


def parse_tle(line1: str, line2: str, path: str | Path | None = None, line: int | None = None) -> Tle:
    """Validate a TLE and initialise SGP4 on it.

    ``path`` and ``line`` (the file line number of ``line1``; ``line2`` is
    taken to follow it) only locate errors. Checks, in order: the line
    numbers '1'/'2' (and the order), the length (69), the blanks and decimal
    points of the format, the modulo-10 checksum of each line, the satellite
    numbers of both lines, and that SGP4 initialises and propagates at the
    epoch without an error code. Raises ``TleError`` with a one-line message.
    """
    a, b = line1.strip(), line2.strip()
    if a[:2] == "2 " and b[:2] == "1 ":
        raise TleError(path, "TLE lines in the wrong order: expected line 1 first, got line 2 first", line)
    for which, s in ((1, a), (2, b)):
        if s[:2] != f"{which} ":
            raise _line_error(
                path, f"TLE line {which}: expected it to start with '{which} ', it starts with {s[:2]!r}", line, which
            )
    a = _check_line(line1.lstrip(), 1, path, line)
    b = _check_line(line2.lstrip(), 2, path, line)
    if a[2:7] != b[2:7]:
        raise _line_error(
            path, f"TLE satellite numbers differ: line 1 has {a[2:7].strip()!r}, line 2 has {b[2:7].strip()!r}", line, 2
        )
    try:
        satrec = Satrec.twoline2rv(a, b)
    except (ValueError, RuntimeError) as exc:  # malformed numbers inside the fields
        raise TleError(path, f"TLE not accepted by SGP4: {exc}", line) from None
    if satrec.error == 0:
        satrec.sgp4(satrec.jdsatepoch, satrec.jdsatepochF)
    if satrec.error != 0:
        message = SGP4_ERRORS.get(satrec.error, f"error code {satrec.error}")
        raise TleError(path, f"TLE not accepted by SGP4 at its epoch: {message}", line)
    whole_days = int(round(satrec.jdsatepoch - _UNIX_EPOCH_JD))
    epoch_ns = whole_days * 86_400 * 10**9 + int(round(satrec.jdsatepochF * 86_400e9))
    return Tle(
        line1=a,
        line2=b,
        satnum=int(satrec.satnum),
        epoch_utc=np.datetime64(epoch_ns, "ns"),
        satrec=satrec,
    )


def tle_age_days(tle: Tle, t_utc: np.ndarray) -> float:
    """Largest |t - epoch| over the UTC instants ``t_utc`` (any shape), days."""
    t = np.atleast_1d(np.asarray(t_utc, dtype="datetime64[ns]"))
    if t.size == 0:
        return 0.0
    dt_ns = (t - tle.epoch_utc).astype(np.int64)
    return float(np.abs(dt_ns).max() * 1e-9 / DAY_S)


def check_tle_age(
    tle: Tle,
    t_start: np.datetime64,
    t_stop: np.datetime64,
    path: str | Path | None = None,
    warn_days: float = 3.0,
    error_days: float = 30.0,
) -> str | None:
    """Judge how far the data span [t_start, t_stop] (UTC) lies from the TLE epoch.

    Returns None within ``warn_days``, a warning text beyond it; raises
    ``TleError`` beyond ``error_days`` (SGP4 errors grow by ~1-3 km a day for
    a low orbit, so beyond a month the orbit is not usable).
    """
    age = tle_age_days(tle, np.array([t_start, t_stop], dtype="datetime64[ns]"))
    span = f"{format_utc(np.datetime64(t_start, 'ns'))} .. {format_utc(np.datetime64(t_stop, 'ns'))}"
    epoch = format_utc(tle.epoch_utc)
    if age > error_days:
        raise TleError(
            path,
            f"TLE epoch {epoch} is {age:.1f} days from the data ({span}): "
            f"expected at most {error_days:g} days (warning beyond {warn_days:g})",
        )
    if age > warn_days:
        return (
            f"TLE epoch {epoch} is {age:.1f} days from the data ({span}), more than {warn_days:g} days: "
            f"expect SGP4 position errors of several km (an error beyond {error_days:g} days)"
        )
    return None


def propagate_teme(tle: Tle, t_utc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """SGP4 at UTC instants ``t_utc`` (N,): (r_teme_km (N, 3), v_teme_km_s (N, 3)).

    Raises ``TleError`` naming the first epoch with an SGP4 error code.
    """
    t = np.atleast_1d(np.asarray(t_utc, dtype="datetime64[ns]")).ravel()
    jd, fr = julian_date_utc(t)
    error, r_teme_km, v_teme_km_s = tle.satrec.sgp4_array(jd, fr)
    bad = np.flatnonzero(error)
    if bad.size:
        i = int(bad[0])
        message = SGP4_ERRORS.get(int(error[i]), f"error code {int(error[i])}")
        raise TleError(
            None,
            f"SGP4 failed for satellite {tle.satnum} at {format_utc(t[i])} "
            f"(epoch {i} of {t.size}, {bad.size} bad): {message}",
        )
    return np.asarray(r_teme_km), np.asarray(v_teme_km_s)


def propagate_gcrf(tle: Tle, t_utc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """SGP4 positions and velocities in GCRF at UTC instants ``t_utc`` (N,).

    Returns (r_gcrf_km (N, 3), v_gcrf_km_s (N, 3)). TEME -> GCRF by the
    transpose of ``frames.gcrf_to_teme``; the frame's rotation rate is
    neglected in the velocity (< 1 mm/s, see the module docstring).
    """
    t = np.atleast_1d(np.asarray(t_utc, dtype="datetime64[ns]")).ravel()
    return _propagate_gcrf_with(tle, t, gcrf_to_teme(t))


def _propagate_gcrf_with(tle: Tle, t: np.ndarray, m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``propagate_gcrf`` with the GCRF -> TEME matrices ``m`` (N, 3, 3) already computed."""
    r_teme_km, v_teme_km_s = propagate_teme(tle, t)
    r_gcrf_km = np.einsum("nji,nj->ni", m, r_teme_km)
    v_gcrf_km_s = np.einsum("nji,nj->ni", m, v_teme_km_s)
    return r_gcrf_km, v_gcrf_km_s
