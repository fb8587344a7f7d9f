"""Telemetry (one magnetometer component a row) and a synthetic case's truth: read, check, write.

File formats: interface.md, "Telemetry" and "A synthetic case also has
truth.csv".  Conventions (time, frames, quaternion, units): `smoother.attitude`
and interface.md.  Inside the code times are seconds (float) since ``epoch0``,
a UTC ``datetime64[ns]``.

Reading is strict and reports the file line of the first problem
(`CaseError`): a wrong header, too few columns, a bad time, a value that is not
a finite number, an axis other than x, y, z (accepted in either case), times
out of order or repeated.  Further columns, CRLF line ends and blank trailing
lines are accepted.  Parsing is vectorised: 86,400 rows take well under 1 s.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import CaseError
from .fileio import atomic_write, check_increasing, parse_float_columns, parse_times_column, read_csv_rows
from .times import add_seconds, format_utc, parse_utc, seconds_since  # noqa: F401 (re-exported)


#: Axis labels in files, in index order (0, 1, 2 = body x, y, z).
AXES = ("x", "y", "z")
TELEMETRY_HEADER = ["time_utc", "axis", "value"]
TRUTH_HEADER = ["time_utc", "q1", "q2", "q3", "q0", "wx_dps", "wy_dps", "wz_dps",
                "bias_x_nT", "bias_y_nT", "bias_z_nT", "dipole_x_Am2", "dipole_y_Am2", "dipole_z_Am2"]


def _as_utc(t) -> np.datetime64:
    return parse_utc(t) if isinstance(t, str) else np.datetime64(t, "ns")


@dataclass(frozen=True, eq=False)
class Telemetry:
    """Readings of one magnetometer component each, in time order.

    ``path`` the file read (None when built in code); ``epoch0`` UTC
    ``datetime64[ns]``, the origin of ``t_s``; shapes (N,): ``t_s`` float
    seconds since ``epoch0`` (strictly increasing), ``axis`` int8 (0, 1, 2 for
    body x, y, z), ``value`` float sensor units, ``line`` int the file line of
    each reading (0 when not from a file).
    """

    path: Path | None
    epoch0: np.datetime64
    t_s: np.ndarray
    axis: np.ndarray
    value: np.ndarray
    line: np.ndarray

    def __len__(self) -> int:
        return len(self.t_s)

    @property
    def t_utc(self) -> np.ndarray:
        """UTC instants of the readings, ``datetime64[ns]`` (N,)."""
        return add_seconds(self.epoch0, self.t_s)

    @property
    def start_utc(self) -> np.datetime64:
        """Time of the first reading."""
        return add_seconds(self.epoch0, self.t_s[0])

    @property
    def stop_utc(self) -> np.datetime64:
        """Time of the last reading."""
        return add_seconds(self.epoch0, self.t_s[-1])

    def select(self, start_utc=None, stop_utc=None, where: Path | str | None = None,
               where_line: int | None = None) -> "Telemetry":
        """The readings with ``start_utc <= t <= stop_utc`` (either bound may be None).

        The result's ``epoch0`` is ``start_utc`` when given (so ``t_s`` counts
        from the arc start, which need not be a reading), else this telemetry's
        ``epoch0`` is kept.  Bounds are ``datetime64`` or ISO strings.  An empty
        selection raises `CaseError` naming ``where`` (default: the telemetry
        file) and ``where_line``.
        """
        t = self.t_utc
        keep = np.ones(len(t), dtype=bool)
        epoch0 = self.epoch0
        if start_utc is not None:
            epoch0 = _as_utc(start_utc)
            keep &= t >= epoch0
        if stop_utc is not None:
            keep &= t <= _as_utc(stop_utc)
        if not keep.any():
            span = f"{format_utc(t[0])} .. {format_utc(t[-1])}" if len(t) else "no readings"
            lo = "-" if start_utc is None else format_utc(_as_utc(start_utc))
            hi = "-" if stop_utc is None else format_utc(_as_utc(stop_utc))
            raise CaseError(where if where is not None else self.path,
                            f"no readings in the arc {lo} .. {hi}; the telemetry spans {span}", where_line)
        return Telemetry(self.path, epoch0, seconds_since(t[keep], epoch0), self.axis[keep],
                         self.value[keep], self.line[keep])

    def onehot(self) -> np.ndarray:
        """(N, 3) float selector: row i is 1 in column ``axis[i]``, 0 elsewhere."""
        out = np.zeros((len(self.axis), 3))
        out[np.arange(len(self.axis)), self.axis] = 1.0
        return out

    def counts_per_axis(self) -> tuple[int, int, int]:
        """Number of readings of x, y and z."""
        c = np.bincount(self.axis.astype(np.intp), minlength=3)
        return int(c[0]), int(c[1]), int(c[2])

    def gaps(self, factor: float = 1.5) -> tuple[int, float]:
        """(count, longest) of spacings longer than ``factor`` x the median spacing; longest in s (0 if none)."""
        if len(self.t_s) < 2:
            return 0, 0.0
        dt = np.diff(self.t_s)
        big = dt > factor * np.median(dt)
        return int(big.sum()), float(dt[big].max()) if big.any() else 0.0


def read_telemetry(path: str | Path) -> Telemetry:
    """Read and check a telemetry CSV (interface.md); ``epoch0`` is the first reading's time.

    Raises `CaseError` with the file line of the first problem.
    """
    path = Path(path)
    csv = read_csv_rows(path, TELEMETRY_HEADER, what="telemetry file")
    t = parse_times_column(csv, 0)
    labels = [r[1].strip().lower() for r in csv.rows]
    codes = np.array([_AXIS_CODE.get(a, -1) for a in labels], dtype=np.int8)
    if (codes < 0).any():
        i = int(np.argmax(codes < 0))
        raise CaseError(path, f"unknown axis '{csv.rows[i][1].strip()}': expected x, y or z "
                              "(either case)", int(csv.line[i]))
    value = parse_float_columns(csv, [2])[:, 0]
    check_increasing(csv, t)
    return Telemetry(path, t[0], seconds_since(t, t[0]), codes, value, csv.line)


_AXIS_CODE = {a: i for i, a in enumerate(AXES)}


def _axis_labels(axis) -> list[str]:
    axis = np.asarray(axis)
    if axis.dtype.kind in "iu":
        if axis.size and (axis.min() < 0 or axis.max() > 2):
            raise ValueError("axis codes must be 0, 1 or 2")
        return [AXES[a] for a in axis.tolist()]
    labels = [str(a).strip().lower() for a in axis.tolist()]
    if any(a not in _AXIS_CODE for a in labels):
        raise ValueError("axis labels must be x, y or z")
    return labels


def write_telemetry(path: str | Path, epoch0, t_s, axis, value, integer: bool = False) -> Path:
    """Write a telemetry CSV in the interface format, atomically.

    ``t_s`` (N,) seconds since ``epoch0`` (written at millisecond precision);
    ``axis`` (N,) codes 0/1/2 or labels x/y/z; ``value`` (N,) sensor units,
    rounded to the nearest integer when ``integer`` (as flight data), else
    written with the shortest repr that reads back exactly.
    """
    t_s = np.asarray(t_s, dtype=float)
    value = np.asarray(value, dtype=float)
    labels = _axis_labels(axis)
    if not (len(t_s) == len(labels) == len(value)):
        raise ValueError("t_s, axis and value must have the same length")
    if not np.isfinite(value).all():
        raise ValueError("telemetry values must be finite")
    times = format_utc(add_seconds(epoch0, t_s)).tolist()
    vals = [str(int(v)) for v in np.rint(value).astype(np.int64).tolist()] if integer else \
        [repr(v) for v in value.tolist()]
    body = "".join(f"{t},{a},{v}\n" for t, a, v in zip(times, labels, vals))
    return atomic_write(path, ",".join(TELEMETRY_HEADER) + "\n" + body)


@dataclass(frozen=True, eq=False)
class Truth:
    """The true state of a synthetic case, one row per telemetry row (evaluation only).

    ``epoch0`` UTC origin of ``t_s`` (N,) s; ``q`` (N, 4) body-from-GCRF,
    scalar last; ``omega_body_rad_s`` (N, 3) (the file holds deg/s);
    ``bias_nT`` (N, 3) and ``dipole_Am2`` (N, 3) in body axes.
    """

    path: Path | None
    epoch0: np.datetime64
    t_s: np.ndarray
    q: np.ndarray
    omega_body_rad_s: np.ndarray
    bias_nT: np.ndarray
    dipole_Am2: np.ndarray

    @property
    def t_utc(self) -> np.ndarray:
        """UTC instants of the rows, ``datetime64[ns]`` (N,)."""
        return add_seconds(self.epoch0, self.t_s)


def read_truth(path: str | Path, epoch0=None) -> Truth:
    """Read a ``truth.csv``; ``t_s`` counts from ``epoch0`` (default: the first row's time)."""
    path = Path(path)
    csv = read_csv_rows(path, TRUTH_HEADER, what="truth file")
    t = parse_times_column(csv, 0)
    x = parse_float_columns(csv, list(range(1, 14)))
    check_increasing(csv, t)
    e0 = t[0] if epoch0 is None else _as_utc(epoch0)
    return Truth(path, e0, seconds_since(t, e0), x[:, 0:4], np.deg2rad(x[:, 4:7]), x[:, 7:10], x[:, 10:13])


def write_truth(path: str | Path, epoch0, t_s, q, omega_body_rad_s, bias_nT, dipole_Am2) -> Path:
    """Write a ``truth.csv`` (interface header, rates converted to deg/s, full-precision floats), atomically.

    Shapes: ``t_s`` (N,), ``q`` (N, 4), the others (N, 3) or (3,) for a constant.
    """
    t_s = np.asarray(t_s, dtype=float)
    n = len(t_s)
    cols = [np.broadcast_to(np.asarray(a, dtype=float), (n, w)) for a, w in
            ((q, 4), (np.rad2deg(np.asarray(omega_body_rad_s, dtype=float)), 3), (bias_nT, 3), (dipole_Am2, 3))]
    data = np.hstack(cols).tolist()
    times = format_utc(add_seconds(epoch0, t_s)).tolist()
    body = "".join(t + "," + ",".join(map(repr, row)) + "\n" for t, row in zip(times, data))
    return atomic_write(path, ",".join(TRUTH_HEADER) + "\n" + body)
