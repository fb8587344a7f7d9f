"""What a run writes (interface.md, "What a run writes"): attitude.csv, params.json, attitude.aem.

Conventions: `smoother.attitude` (quaternion scalar last, body from GCRF;
rates in body axes, deg/s in files).  Every file is written atomically
(`smoother.fileio.atomic_write`).  The writers only format an `Estimate`;
they compute nothing but unit conversions and the quaternion sign continuity.

- ``attitude.csv``: ``time_utc,q1,q2,q3,q0,wx_dps,wy_dps,wz_dps,sigma_att_deg``
  then ``sigma_wx_dps,sigma_wy_dps,sigma_wz_dps,residual`` (sensor units).
- ``params.json``: keys in a fixed order (see `params_dict`); numpy values
  made JSON-native, non-finite numbers written as null.
- ``attitude.aem``: CCSDS AEM 2.0 (CCSDS 504.0-B-2) in KVN, quaternions
  ``epoch Q1 Q2 Q3 QC`` (scalar last), REF_FRAME_A = GCRF, REF_FRAME_B =
  SC_BODY_1, direction A -> B: ``v_body = A(q) v_gcrf``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import CaseError
from .fileio import atomic_write, check_increasing, parse_float_columns, parse_times_column, read_csv_rows
from .results import Estimate, ParameterSeries
from .times import add_seconds, format_utc, parse_utc

ATTITUDE_HEADER = ["time_utc", "q1", "q2", "q3", "q0", "wx_dps", "wy_dps", "wz_dps", "sigma_att_deg"]
ATTITUDE_EXTRA = ["sigma_wx_dps", "sigma_wy_dps", "sigma_wz_dps", "residual"]

__all__ = [
    "ATTITUDE_HEADER", "ATTITUDE_EXTRA", "AttitudeTrack", "write_attitude_csv", "read_attitude_csv",
    "params_dict", "write_params_json", "dumps_json", "to_jsonable",
    "write_aem", "read_aem_quaternions", "aem_object_id", "atomic_write",
]


def _continuous(q: np.ndarray) -> np.ndarray:
    from .attitude import continuous_sign  # lazy: attitude imports casadi

    q = np.asarray(q, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return continuous_sign(q) if len(q) > 1 else q


# --------------------------------------------------------------------------- attitude.csv

def write_attitude_csv(path: str | Path, est: Estimate, extra: bool = True) -> Path:
    """Write ``attitude.csv`` of an estimate, one row per ``est.t_s``, atomically.

    The quaternion is normalised and its sign made continuous along the arc;
    rates and their sigmas in deg/s; ``sigma_att_deg`` = sqrt(trace of the
    attitude-error covariance).  ``extra`` appends the rate sigmas and the
    reading residual (sensor units).
    """
    t_s = np.asarray(est.t_s, dtype=float)
    n = len(t_s)
    q = _continuous(est.q)
    w = np.rad2deg(np.asarray(est.omega_body_rad_s, dtype=float))
    sig = np.rad2deg(np.asarray(est.sigma_att_rad, dtype=float)).reshape(n, 1)
    cols, fmt, header = [q, w, sig], ["%.12f"] * 4 + ["%.9f"] * 3 + ["%.6g"], list(ATTITUDE_HEADER)
    if extra:
        sw = np.rad2deg(np.broadcast_to(np.asarray(est.sigma_omega_rad_s, dtype=float), (n, 3)))
        res = np.broadcast_to(np.asarray(est.residual, dtype=float), (n,)).reshape(n, 1)
        cols += [sw, res]
        fmt += ["%.6g"] * 3 + ["%.6g"]
        header += ATTITUDE_EXTRA
    data = np.hstack(cols)
    row_fmt = "%s," + ",".join(fmt) + "\n"
    times = format_utc(add_seconds(est.epoch0, t_s)).tolist()
    body = "".join(row_fmt % (t, *row) for t, row in zip(times, data.tolist()))
    return atomic_write(path, ",".join(header) + "\n" + body)


@dataclass(frozen=True, eq=False)
class AttitudeTrack:
    """An ``attitude.csv`` read back.

    ``epoch0`` the first row's UTC time (or the one asked for); shapes (N,)
    ``t_s`` s since ``epoch0``; ``q`` (N, 4) body from GCRF, scalar last;
    ``omega_body_rad_s`` (N, 3); ``sigma_att_deg`` (N,); when the file has
    them, ``sigma_omega_rad_s`` (N, 3) and ``residual`` (N,), else None;
    ``columns`` every further numeric column by name.
    """

    path: Path
    epoch0: np.datetime64
    t_s: np.ndarray
    q: np.ndarray
    omega_body_rad_s: np.ndarray
    sigma_att_deg: np.ndarray
    sigma_omega_rad_s: np.ndarray | None
    residual: np.ndarray | None
    columns: dict

    @property
    def t_utc(self) -> np.ndarray:
        """UTC instants of the rows, ``datetime64[ns]`` (N,)."""
        return add_seconds(self.epoch0, self.t_s)


def read_attitude_csv(path: str | Path, epoch0=None) -> AttitudeTrack:
    """Read an ``attitude.csv`` (for reports and tests); CaseError with the line of a problem."""
    from .telemetry import seconds_since

    path = Path(path)
    csv = read_csv_rows(path, ATTITUDE_HEADER, what="attitude file")
    t = parse_times_column(csv, 0)
    extra_names = csv.header[len(ATTITUDE_HEADER):]
    ncol = min(len(r) for r in csv.rows)
    x = parse_float_columns(csv, list(range(1, len(ATTITUDE_HEADER))))
    check_increasing(csv, t)
    columns = {}
    if ncol >= len(csv.header):
        for j, name in enumerate(extra_names, start=len(ATTITUDE_HEADER)):
            try:
                columns[name] = np.array(csv.column(j), dtype=float)
            except ValueError:
                continue  # a non-numeric extra column is kept out of `columns`
    e0 = t[0] if epoch0 is None else (parse_utc(epoch0) if isinstance(epoch0, str) else np.datetime64(epoch0, "ns"))
    sw = None
    if all(c in columns for c in ATTITUDE_EXTRA[:3]):
        sw = np.deg2rad(np.stack([columns[c] for c in ATTITUDE_EXTRA[:3]], axis=-1))
    return AttitudeTrack(path, e0, seconds_since(t, e0), x[:, 0:4], np.deg2rad(x[:, 4:7]), x[:, 7],
                         sw, columns.get("residual"), columns)


# --------------------------------------------------------------------------- params.json

def to_jsonable(obj):
    """Convert numpy scalars/arrays, datetimes, paths, dataclasses, tuples to JSON-native values.

    Non-finite floats become None (JSON has no nan); dict keys become strings;
    unknown objects their ``str``.
    """
    if obj is None or isinstance(obj, (bool, str)):
        return obj
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        f = float(obj)
        return f if math.isfinite(f) else None
    if isinstance(obj, np.datetime64):
        return str(format_utc(obj))
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind == "M":
            return [str(s) for s in np.atleast_1d(format_utc(obj)).tolist()] if obj.ndim else str(format_utc(obj))
        return to_jsonable(obj.tolist())
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    return str(obj)


def _series(p: ParameterSeries, epoch0, which: str):
    arr = np.asarray(p.value if which == "value" else p.sigma, dtype=float).reshape(-1, 3)
    if p.constant or len(arr) == 1:
        return arr[0].tolist()
    t_s = np.asarray(p.t_s, dtype=float)
    return {"t_utc": format_utc(add_seconds(epoch0, t_s)).tolist(), "t_s": t_s.tolist(), "value": arr.tolist()}


def params_dict(est: Estimate, extra: dict | None = None) -> dict:
    """The content of ``params.json`` in its fixed key order.

    ``method, epoch0_utc, k, sigma_k, bias_nT, sigma_bias_nT, dipole_Am2,
    sigma_dipole_Am2, residual_rms`` (sensor units), ``residual_rms_nT``
    (residual_rms / |k|), ``sigma_meas, n_readings, status, success, stats``.
    A constant bias/dipole is 3 values; a time series is
    ``{"t_utc": [...], "t_s": [...], "value": [[x, y, z], ...]}`` (sigmas alike).
    ``extra`` keys follow at the end (a key already present is replaced in place).
    """
    rms = est.residual_rms if len(np.atleast_1d(est.residual)) else float("nan")
    k = float(est.k)
    out = {
        "method": est.method,
        "epoch0_utc": str(format_utc(est.epoch0)),
        "k": k,
        "sigma_k": est.sigma_k,
        "bias_nT": _series(est.bias_nT, est.epoch0, "value"),
        "sigma_bias_nT": _series(est.bias_nT, est.epoch0, "sigma"),
        "dipole_Am2": _series(est.dipole_Am2, est.epoch0, "value"),
        "sigma_dipole_Am2": _series(est.dipole_Am2, est.epoch0, "sigma"),
        "residual_rms": rms,
        "residual_rms_nT": rms / abs(k) if k != 0 else None,
        "sigma_meas": est.sigma_meas,
        "n_readings": int(len(np.atleast_1d(est.t_s))),
        "status": est.status,
        "success": bool(est.success),
        "stats": est.stats,
    }
    inliers = est.residual_inliers()
    if inliers is not None:       # optional keys (interface.md: added, never changed): the RMS without wild readings
        out["residual_rms_inliers"], out["n_residual_outliers"] = inliers
    if est.field_error_gcrf_nT is not None:       # optional keys (interface.md: added, never changed)
        out["field_error_gcrf_nT"] = _series(est.field_error_gcrf_nT, est.epoch0, "value")
        out["sigma_field_error_gcrf_nT"] = _series(est.field_error_gcrf_nT, est.epoch0, "sigma")
    sensing = est.stats.get("sensing") or {}
    if sensing.get("adopted"):      # optional keys: the sensing axes calibrated (`smoother.adapt_sensing`)
        from .sensing import PARAMETERS, describe
        out["sensing_matrix"] = sensing["matrix"]
        out["sigma_sensing"] = dict(zip(PARAMETERS, sensing["sigma"]))
        out["sensing_axes"] = describe(sensing["matrix"])
    if extra:
        out.update(extra)
    return to_jsonable(out)


def write_params_json(path: str | Path, est: Estimate, extra: dict | None = None) -> Path:
    """Write ``params.json`` (`params_dict`, indented, key order fixed) atomically."""
    return atomic_write(path, dumps_json(params_dict(est, extra)) + "\n")


def dumps_json(obj, indent: int = 2, _level: int = 0) -> str:
    """JSON text of a JSON-native object: indented, but a list of scalars on one line."""
    pad, inner = " " * (indent * _level), " " * (indent * (_level + 1))
    if isinstance(obj, dict):
        if not obj:
            return "{}"
        items = [f"{inner}{json.dumps(str(k), ensure_ascii=False)}: {dumps_json(v, indent, _level + 1)}"
                 for k, v in obj.items()]
        return "{\n" + ",\n".join(items) + "\n" + pad + "}"
    if isinstance(obj, list) and any(isinstance(v, (list, dict)) for v in obj):
        items = [inner + dumps_json(v, indent, _level + 1) for v in obj]
        return "[\n" + ",\n".join(items) + "\n" + pad + "]"
    return json.dumps(obj, allow_nan=False, ensure_ascii=False)


# --------------------------------------------------------------------------- CCSDS AEM

def aem_object_id(tle_line1: str) -> str:
    """The international designator of a TLE line 1 as an AEM OBJECT_ID (``23001A`` -> ``2023-001A``).

    Falls back to the NORAD catalogue number when the designator field is blank.
    """
    d = tle_line1[9:17].strip()
    if len(d) >= 5 and d[:5].isdigit():
        yy = int(d[:2])
        return f"{1900 + yy if yy >= 57 else 2000 + yy}-{d[2:]}"
    return tle_line1[2:7].strip()


def _creation_date(creation_date) -> str:
    if creation_date is None:
        sde = os.environ.get("SOURCE_DATE_EPOCH")
        if sde and sde.strip().isdigit():
            t = np.datetime64(int(sde.strip()), "s")
        else:
            t = np.datetime64("now", "ms")
    elif isinstance(creation_date, str):
        t = parse_utc(creation_date)
    else:
        t = np.datetime64(creation_date, "ns")
    return str(format_utc(t))[:-1]


def _kvn_value(key: str, value: str) -> str:
    value = " ".join(str(value).split())
    if not value:
        raise ValueError(f"AEM {key} must not be empty")
    return value


def write_aem(path: str | Path, est: Estimate, object_name: str, object_id: str,
              creation_date=None, comments: list[str] | None = None) -> Path:
    """Write the attitude as a CCSDS AEM 2.0 KVN file (quaternion, scalar last), atomically.

    REF_FRAME_A = GCRF, REF_FRAME_B = SC_BODY_1, direction A -> B: each
    quaternion rotates GCRF components into body components (``v_body =
    A(q) v_gcrf``, smoother.attitude), written ``epoch Q1 Q2 Q3 QC``; times
    UTC at millisecond precision.  ``creation_date`` (datetime64 or ISO
    string) defaults to ``SOURCE_DATE_EPOCH`` (seconds since 1970, the
    reproducible-builds convention) when that variable is set, else the
    current time: set either to make the file byte-for-byte reproducible.
    ``comments`` are added as COMMENT lines of the metadata.
    """
    t_s = np.asarray(est.t_s, dtype=float)
    if len(t_s) == 0:
        raise ValueError("an AEM needs at least one attitude")
    q = _continuous(est.q)
    epochs = [s[:-1] for s in format_utc(add_seconds(est.epoch0, t_s)).tolist()]
    lines = [
        "CCSDS_AEM_VERS = 2.0",
        f"CREATION_DATE = {_creation_date(creation_date)}",
        "ORIGINATOR = smoother",
        "",
        "META_START",
        "COMMENT attitude reconstructed by smoother from single-axis magnetometer telemetry",
        f"COMMENT method: {_kvn_value('method', est.method)}",
        "COMMENT direction A -> B: the quaternion rotates GCRF components into body components,",
        "COMMENT v_body = A(q) v_gcrf; quaternion scalar last: Q1 Q2 Q3 QC (QC the scalar part)",
        *[f"COMMENT {_kvn_value('COMMENT', c)}" for c in (comments or [])],
        f"OBJECT_NAME = {_kvn_value('OBJECT_NAME', object_name)}",
        f"OBJECT_ID = {_kvn_value('OBJECT_ID', object_id)}",
        "REF_FRAME_A = GCRF",
        "REF_FRAME_B = SC_BODY_1",
        "TIME_SYSTEM = UTC",
        f"START_TIME = {epochs[0]}",
        f"STOP_TIME = {epochs[-1]}",
        "ATTITUDE_TYPE = QUATERNION",
        "META_STOP",
        "",
        "DATA_START",
    ]
    body = [f"{e} {a:.12f} {b:.12f} {c:.12f} {d:.12f}" for e, (a, b, c, d) in zip(epochs, q.tolist())]
    text = "\n".join(lines + body + ["DATA_STOP", ""])
    return atomic_write(path, text)


def read_aem_quaternions(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Epochs (``datetime64[ns]``, N) and quaternions (N, 4, scalar last) of an AEM this module wrote.

    A minimal reader for tests and reports, not a general AEM parser.
    """
    path = Path(path)
    text = path.read_text(encoding="utf-8")
    lines = text.splitlines()
    try:
        i0, i1 = lines.index("DATA_START"), lines.index("DATA_STOP")
    except ValueError:
        raise CaseError(path, "not an AEM: DATA_START/DATA_STOP missing") from None
    rows = [s.split() for s in lines[i0 + 1:i1] if s.strip() and not s.startswith("COMMENT")]
    t = np.array([parse_utc(r[0]) for r in rows], dtype="datetime64[ns]")
    return t, np.array([[float(v) for v in r[1:5]] for r in rows])
