"""Time: UTC instants as numpy ``datetime64[ns]``, seconds since an arc start inside the code.

Convention (interface.md): UTC, ISO 8601 in files (``2024-02-22T22:25:00.000Z``);
seconds since the arc start inside the code. Conversions to the astronomical
time scales go through ERFA (pyerfa), which carries its own leap-second table.
UT1 is taken equal to UTC: |UT1 - UTC| < 0.9 s, which rotates the Earth-fixed
frame by at most 14 arcsec; no IERS data is downloaded.
"""

from __future__ import annotations

import re

import erfa
import numpy as np

_ISO = re.compile(
    r"^(\d{4})-(\d{2})-(\d{2})[T ](\d{2}):(\d{2}):(\d{2}(?:\.\d+)?)(Z|[+-]00:?00)?$"
)


def parse_utc(text: str) -> np.datetime64:
    """Parse one ISO 8601 UTC time (``Z`` or no zone) into ``datetime64[ns]``.

    Raises ValueError with the text that arrived when it is not such a time.
    """
    s = text.strip()
    if not _ISO.match(s):
        raise ValueError(f"expected an ISO 8601 UTC time like 2024-02-22T22:25:00.000Z, got {text!r}")
    s = re.sub(r"(Z|[+-]00:?00)$", "", s).replace(" ", "T")
    try:
        return np.datetime64(s, "ns")
    except ValueError as exc:  # e.g. month 13
        raise ValueError(f"not a valid UTC time: {text!r}") from exc


def parse_utc_array(texts) -> np.ndarray:
    """Parse many ISO 8601 UTC strings quickly; raises ValueError naming the first bad index."""
    arr = np.asarray(texts, dtype=object)
    cleaned = np.array([str(t).strip().rstrip("Z").replace(" ", "T") for t in arr])
    try:
        return cleaned.astype("datetime64[ns]")
    except ValueError:
        for i, t in enumerate(arr):
            try:
                parse_utc(str(t))
            except ValueError as exc:
                raise ValueError(f"row {i}: {exc}") from None
        raise


def format_utc(t: np.datetime64 | np.ndarray) -> str | np.ndarray:
    """Format ``datetime64`` as ``YYYY-MM-DDTHH:MM:SS.sssZ`` (millisecond precision)."""
    ms = np.asarray(t).astype("datetime64[ms]")
    if ms.ndim == 0:
        return str(ms) + "Z"
    return np.char.add(np.datetime_as_string(ms, unit="ms"), "Z")


def seconds_since(t: np.ndarray, epoch0: np.datetime64) -> np.ndarray:
    """Seconds (float) from ``epoch0`` to each UTC instant in ``t``, correctly rounded.

    Dividing the nanoseconds by 1e9 (rather than multiplying by 1e-9) makes
    whole seconds exact, so a file's times read back bit for bit.
    """
    return (np.asarray(t, "datetime64[ns]") - np.datetime64(epoch0, "ns")).astype(np.int64) / 1e9


def add_seconds(epoch0: np.datetime64, t_s: np.ndarray) -> np.ndarray:
    """UTC instants ``epoch0 + t_s`` as ``datetime64[ns]`` (rounded to the nanosecond)."""
    return np.datetime64(epoch0, "ns") + np.round(np.asarray(t_s) * 1e9).astype("timedelta64[ns]")


def julian_date_utc(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two-part Julian date (jd1, jd2) of UTC instants, jd1 the midnight-based whole day."""
    t = np.atleast_1d(np.asarray(t, "datetime64[ns]"))
    day = t.astype("datetime64[D]")
    frac = (t - day).astype(np.int64) * 1e-9 / 86400.0
    jd1 = day.astype(np.int64).astype(float) + 2440587.5
    return jd1, frac


def julian_date_tt(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two-part Julian date in TT of UTC instants (ERFA's leap-second table)."""
    jd1, jd2 = julian_date_utc(t)
    tai1, tai2 = erfa.utctai(jd1, jd2)
    return erfa.taitt(tai1, tai2)


def decimal_year(t: np.ndarray) -> np.ndarray:
    """Decimal year of UTC instants, as used to interpolate IGRF coefficients."""
    t = np.atleast_1d(np.asarray(t, "datetime64[ns]"))
    years = t.astype("datetime64[Y]")
    start = years.astype("datetime64[ns]")
    length = ((years + 1).astype("datetime64[ns]") - start).astype(np.int64)
    return years.astype(np.int64) + 1970 + (t - start).astype(np.int64) / length
