"""A case: the ``case.toml`` a user writes, read and checked into a `Case`.

The file format is interface.md, "A case"; conventions (UTC, GCRF, body axes,
scalar-last quaternion, units in key names) are there and in
`smoother.attitude`.  Paths in a case file are relative to its folder.

Every mistake is reported as one `CaseError` (or `SettingsError` /
`TleError`) naming the file and, where it can be found, the line:
TOML syntax, a missing or unknown key (with the nearest known key
suggested), a wrong type, a value out of range or not among the choices, a
number written with its unit ("20 s": the unit is in the key name), an arc
whose start is not before its stop, an inertia tensor that is not a physical
one, a malformed TLE.

Layout::

    name, telemetry                        required
    [orbit]       tle (2 strings, required), tle_note (optional provenance)
    [spacecraft]  inertia_kg_m2 (required: 3 principal moments or a 3x3 tensor),
                  detector_axis_body (optional 3-vector, normalised here),
                  panel_normals_body (optional: the outward normals of the faces whose solar-cell
                  currents make a dipole, for [smoother] and [ekf] alike unless either sets its own)
    [measurement] sigma (optional, > 0, sensor units)
    [arc]         start, stop (optional UTC: ISO strings or TOML datetimes)
    [detector]    counts (optional path of a detector count-rate file)
    [truth]       free-form, never validated (evaluation only)
    [smoother] [seed] [ekf] [windows] ...   estimator settings: `smoother.settings.TABLES`

The generic pieces (`read_toml`, `check_keys`, `check_value`,
`settings_from_table`, `find_key_line`) validate any TOML table against a
settings dataclass; the simulator reuses them for its spec files.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import difflib
import math
import re
import tomllib
import types
import typing
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import CaseError, SettingsError
from .fileio import read_text
from .settings import TABLES

__all__ = [
    "Case",
    "load_case",
    "read_toml",
    "find_key_line",
    "check_keys",
    "check_value",
    "settings_from_table",
    "unit_of_key",
]

# --------------------------------------------------------------------------- TOML and line finding

_TOML_AT = re.compile(r"\s*\(at line (\d+), column (\d+)\)\s*$")
_TOML_END = re.compile(r"\s*\(at end of document\)\s*$")
_HEADER = re.compile(r"""^\s*\[\[?\s*([A-Za-z0-9_"'][A-Za-z0-9_\-."' ]*?)\s*\]\]?\s*(#.*)?$""")


def read_toml(path: str | Path, what: str = "case file") -> tuple[dict, str]:
    """Read a TOML file -> (data, text); a syntax error becomes a CaseError at its line."""
    path = Path(path)
    text = read_text(path, what, f"{what} is not UTF-8 text")
    try:
        return tomllib.loads(text), text
    except tomllib.TOMLDecodeError as exc:
        msg = str(exc)
        line = None
        m = _TOML_AT.search(msg)
        if m:
            line, col = int(m.group(1)), int(m.group(2))
            msg = f"{msg[: m.start()]} (column {col})"
        elif _TOML_END.search(msg):
            line = max(1, len(text.splitlines()))
            msg = f"{msg[: _TOML_END.search(msg).start()]} (at the end of the file)"
        raise CaseError(path, f"TOML syntax error: {msg}", line) from None


def _table_name(key: str) -> str:
    return ".".join(p.strip().strip('"').strip("'") for p in key.split("."))


def find_key_line(text: str | None, table: str | None, key: str | None = None) -> int | None:
    """Best-effort file line (1-based) of ``key`` in ``[table]`` (None: top level) of a TOML text.

    ``key`` None gives the line of the table header.  Dotted keys
    (``smoother.dipole = ...`` at the top level) are found too.  Returns
    None when not found (e.g. inside an inline table).
    """
    if text is None:
        return None
    current: str | None = None
    header_line = None
    key_re = None
    if key is not None:
        k = re.escape(key)
        key_re = re.compile(rf"""^\s*(?:["']?{k}["']?)\s*=""")
        dotted = re.compile(rf"""^\s*["']?{re.escape(table)}["']?\s*\.\s*["']?{k}["']?\s*=""") if table else None
    for n, line in enumerate(text.splitlines(), start=1):
        m = _HEADER.match(line)
        if m:
            current = _table_name(m.group(1))
            if table is not None and current == table and header_line is None:
                header_line = n
                if key is None:
                    return n
            continue
        if key_re is None:
            continue
        if current == table and key_re.match(line):
            return n
        if current is None and table and dotted is not None and dotted.match(line):
            return n
    return header_line


def _where(table: str | None) -> str:
    return "at the top level" if table is None else f"in [{table}]"


def check_keys(table: dict, allowed, path, text: str | None = None, table_name: str | None = None,
               error=CaseError) -> None:
    """Raise ``error`` for the first key of ``table`` not in ``allowed``, suggesting the nearest one.

    ``table_name`` names the TOML table (None: the top level) in the message
    and to find the line.
    """
    allowed = list(allowed)
    for key in table:
        if key in allowed:
            continue
        close = difflib.get_close_matches(key, allowed, n=1, cutoff=0.6)
        hint = f"did you mean '{close[0]}'?" if close else \
            ("known keys: " + ", ".join(allowed) if allowed else "this table takes no keys")
        line = find_key_line(text, table_name, key)
        what = "key"
        if isinstance(table[key], dict):
            what = "table"
            line = line or find_key_line(text, key if table_name is None else f"{table_name}.{key}")
        raise error(path, f"unknown {what} '{key}' {_where(table_name)}; {hint}", line)


# --------------------------------------------------------------------------- values

#: Unit suffixes of key names, longest first: suffix -> unit as written in messages.
_UNIT_SUFFIXES = (
    ("_Am2_per_s", "A m^2/s"), ("_nT_per_s", "nT/s"), ("_deg_s", "deg/s"), ("_rad_s", "rad/s"),
    ("_kg_m2", "kg m^2"), ("_Am2", "A m^2"), ("_nT", "nT"), ("_Nm", "N m"), ("_dps", "deg/s"),
    ("_deg", "deg"), ("_rad", "rad"), ("_km", "km"), ("_m", "m"), ("_days", "days"), ("_s", "s"),
)

_NUMBER_WITH_TEXT = re.compile(r"^\s*[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?\s*(\S.*)?$")


def unit_of_key(key: str) -> str | None:
    """The unit a key name carries (``shooting_interval_s`` -> ``s``), or None."""
    for suffix, unit in _UNIT_SUFFIXES:
        if key.endswith(suffix):
            return unit
    return None


def _type_name(value) -> str:
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, int):
        return "an integer"
    if isinstance(value, float):
        return "a number"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, list):
        return "a list"
    if isinstance(value, dict):
        return "a table"
    if isinstance(value, (_dt.datetime, _dt.date, _dt.time)):
        return "a date/time"
    return type(value).__name__


def _string_for_number(key: str, value: str, expected: str, lab: str) -> str:
    """The message for a string where a number is expected (the unit-in-string mistake)."""
    m = _NUMBER_WITH_TEXT.match(value)
    if m and m.group(3):
        base = re.sub(r"(\[\d+\])+$", "", key)
        unit = unit_of_key(base)
        number = value[: m.start(3)].strip()
        unit_txt = f" ({unit})" if unit else ""
        fix = f"write {key} = {number}" if base == key else f"write {number} without quotes or unit"
        return (f"{lab} takes a plain number: the unit is in the key name{unit_txt}; "
                f"got the string {value!r}; {fix}")
    if m:
        return f"{lab}: expected {expected}, got the string {value!r}; write it without quotes"
    return f"{lab}: expected {expected}, got the string {value!r}"


def _label(key: str, where: str | None) -> str:
    return f"'{key}'" if where is None else f"'{key}' {where}"


def _number(key: str, value, integer: bool, where: str | None = None) -> float | int:
    expected = "an integer" if integer else "a number"
    lab = _label(key, where)
    if isinstance(value, str):
        raise ValueError(_string_for_number(key, value, expected, lab))
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"{lab}: expected {expected}, got {_type_name(value)} ({value!r})")
    if integer and not isinstance(value, int):
        raise ValueError(f"{lab}: expected an integer, got {value!r}")
    if isinstance(value, float) and math.isnan(value):
        raise ValueError(f"{lab}: expected {expected}, got nan")
    return value if integer else float(value)


def _resolve(tp):
    """(base, args, optional) of a type annotation."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        rest = [a for a in args if a is not type(None)]
        if len(rest) == 1:
            base, inner, _ = _resolve(rest[0])
            return base, inner, True
    return (origin or tp), args, False


def check_value(key: str, value, tp, meta: dict | None = None, where: str | None = None):
    """Check and convert one TOML value against a type annotation and field metadata.

    ``tp``: ``bool``, ``int`` (integers only), ``float`` (integers accepted,
    nan refused, ±inf allowed subject to the bounds), ``str``, ``X | None``,
    ``tuple[float, ...]``/``tuple[float, float, float]``/``list[float]``
    (returned as a tuple / list).  ``meta`` may hold ``choices``, ``minimum``,
    ``exclusive_minimum``, ``maximum``, ``exclusive_maximum``.  Raises
    ValueError with a one-line message naming ``key`` (and ``where``, e.g.
    ``"in [smoother]"``); the caller adds the file and line.
    """
    meta = meta or {}
    lab = _label(key, where)
    base, args, _ = _resolve(tp)
    if base is bool:
        if not isinstance(value, bool):
            raise ValueError(f"{lab}: expected true or false, got {_type_name(value)} ({value!r})")
        out = value
    elif base is int or base is float:
        out = _number(key, value, integer=base is int, where=where)
    elif base is str:
        if not isinstance(value, str):
            raise ValueError(f"{lab}: expected a string, got {_type_name(value)} ({value!r})")
        out = value
    elif base in (tuple, list):
        if not isinstance(value, list):
            raise ValueError(f"{lab}: expected a list, got {_type_name(value)} ({value!r})")
        if base is tuple and args and args[-1] is not Ellipsis and len(value) != len(args):
            raise ValueError(f"{lab}: expected a list of {len(args)} values, got {len(value)}")
        per_item = base is tuple and args and args[-1] is not Ellipsis
        items = []
        for i, v in enumerate(value):
            inner = args[i] if per_item else (args[0] if args else object)
            items.append(v if inner is object else check_value(f"{key}[{i}]", v, inner, where=where))
        out = tuple(items) if base is tuple else items
    else:
        out = value
    choices = meta.get("choices")
    if choices is not None and out not in choices:
        close = difflib.get_close_matches(str(out), [str(c) for c in choices], n=1)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        raise ValueError(f"{lab}: expected one of {', '.join(repr(c) for c in choices)}, got {out!r}{hint}")
    if isinstance(out, (int, float)) and not isinstance(out, bool):
        lo, hi = meta.get("minimum"), meta.get("maximum")
        if lo is not None:
            bad = out <= lo if meta.get("exclusive_minimum") else out < lo
            if bad:
                op = ">" if meta.get("exclusive_minimum") else ">="
                raise ValueError(f"{lab}: expected a value {op} {lo:g}, got {out!r}")
        if hi is not None:
            bad = out >= hi if meta.get("exclusive_maximum") else out > hi
            if bad:
                op = "<" if meta.get("exclusive_maximum") else "<="
                raise ValueError(f"{lab}: expected a value {op} {hi:g}, got {out!r}")
    return out


def _hints(cls) -> dict:
    try:
        return typing.get_type_hints(cls)
    except Exception:  # an annotation that cannot be evaluated: fall back to the text
        names = {"float": float, "int": int, "str": str, "bool": bool}
        return {f.name: names.get(str(f.type).split("|")[0].strip(), object) for f in dataclasses.fields(cls)}


def _table_of(cls) -> str | None:
    for name, c in TABLES.items():
        if c is cls:
            return name
    return None


def settings_from_table(cls, table: dict | None, path, text: str | None = None, name: str | None = None):
    """Validate a TOML table against a settings dataclass and build the instance.

    ``cls`` a dataclass whose fields carry ``metadata`` with ``doc`` and
    optionally ``choices``, ``minimum``, ``exclusive_minimum``, ``maximum``,
    ``exclusive_maximum``; absent keys take the field defaults.  ``name`` is
    the TOML table name used in messages and to find lines (default: its
    name in `smoother.settings.TABLES`, None meaning the top level).
    ``path``/``text`` locate errors.  Raises `SettingsError` for an unknown
    key (nearest known key suggested), a wrong type (ints only for int
    fields; int or float for float fields; a bool is not a number), a
    number given with its unit, or a value out of range or choices.
    """
    table = {} if table is None else table
    if name is None:
        name = _table_of(cls)
    if not isinstance(table, dict):
        raise SettingsError(path, f"[{name}] must be a table, got {_type_name(table)}",
                            find_key_line(text, None, name))
    flds = {f.name: f for f in dataclasses.fields(cls) if f.init}
    check_keys(table, flds, path, text, name, error=SettingsError)
    hints = _hints(cls)
    kwargs = {}
    for key, value in table.items():
        try:
            kwargs[key] = check_value(key, value, hints.get(key, object), dict(flds[key].metadata), _where(name))
        except ValueError as exc:
            raise SettingsError(path, str(exc), find_key_line(text, name, key)) from None
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:  # a __post_init__ check of the dataclass
        raise SettingsError(path, f"{_where(name)}: {exc}", find_key_line(text, name)) from None


# --------------------------------------------------------------------------- the case

_TOP_KEYS = ("name", "telemetry", "orbit", "spacecraft", "measurement", "arc", "detector", "truth")
_SUB_KEYS = {
    "orbit": ("tle", "tle_note"),
    "spacecraft": ("inertia_kg_m2", "detector_axis_body", "panel_normals_body"),
    "measurement": ("sigma",),
    "arc": ("start", "stop"),
    "detector": ("counts",),
}


@dataclass(frozen=True, eq=False)
class Case:
    """A checked case file.

    - ``path`` the case.toml; ``name``; ``telemetry_path`` resolved against
      the case folder; ``tle_line1``/``tle_line2`` and ``tle`` (the parsed
      `smoother.orbit.Tle`); ``tle_note`` optional provenance text
    - ``inertia_kg_m2`` (3, 3) symmetric positive definite, body axes
    - ``detector_axis_body`` (3,) unit vector or None
    - ``sigma`` 1-sigma reading noise (sensor units) or None (estimated)
    - ``arc_start``/``arc_stop`` UTC ``datetime64[ns]`` or None (all the data)
    - ``counts_path`` a detector count file or None
    - ``settings`` table name -> settings instance, for every table in
      `smoother.settings.TABLES` (defaults when the table is absent)
    - ``truth`` the free-form ``[truth]`` table (evaluation only); ``raw`` the whole TOML
    """

    path: Path
    name: str
    telemetry_path: Path
    tle_line1: str
    tle_line2: str
    inertia_kg_m2: np.ndarray
    detector_axis_body: np.ndarray | None
    sigma: float | None
    arc_start: np.datetime64 | None
    arc_stop: np.datetime64 | None
    counts_path: Path | None
    settings: dict
    truth: dict
    raw: dict
    tle: object = None
    tle_note: str | None = None
    text: str | None = dataclasses.field(default=None, repr=False)

    @property
    def folder(self) -> Path:
        """The folder of the case file (paths in it are relative to it)."""
        return self.path.parent

    def load_telemetry(self, min_per_axis: int = 0):
        """Read the telemetry and keep the arc (`Telemetry.select`); epoch0 = arc start if given.

        An arc with fewer than ``min_per_axis`` readings of an axis is refused, naming the telemetry file
        (or the case's [arc], when it made the arc that short).
        """
        from .telemetry import read_telemetry

        tel = read_telemetry(self.telemetry_path)
        where, line = self.telemetry_path, None
        if self.arc_start is not None or self.arc_stop is not None:
            where, line = self.path, find_key_line(self.text, "arc")
            tel = tel.select(self.arc_start, self.arc_stop, where=where, where_line=line)
        counts = tel.counts_per_axis()
        if min(counts) < min_per_axis:
            raise CaseError(where, f"the arc holds {counts[0]} readings of x, {counts[1]} of y and {counts[2]} of z: "
                                   f"at least {min_per_axis} of each axis are needed (the scale's calibration, "
                                   f"and the attitude about all three axes)", line)
        return tel

    def load_counts(self):
        """The detector counts file the case names (`pointing.read_counts`, checked line by line), else None."""
        if self.counts_path is None:
            return None
        from .pointing import read_counts

        return read_counts(self.counts_path)


def _require(table: dict, key: str, path, text, table_name: str | None):
    if key not in table:
        where = "at the top level" if table_name is None else f"in [{table_name}]"
        line = find_key_line(text, table_name) if table_name else None
        raise CaseError(path, f"missing required key '{key}' {where}", line)
    return table[key]


def _sub(raw: dict, name: str, path, text, required: bool = False) -> dict:
    if name not in raw:
        if required:
            raise CaseError(path, f"missing required table [{name}]")
        return {}
    t = raw[name]
    if not isinstance(t, dict):
        raise CaseError(path, f"'{name}' must be a table [{name}], got {_type_name(t)}",
                        find_key_line(text, None, name))
    check_keys(t, _SUB_KEYS[name], path, text, name)
    return t


def _utc(value, key: str, path, line) -> np.datetime64:
    from .times import parse_utc

    if isinstance(value, _dt.datetime):
        if value.tzinfo is not None:
            value = value.astimezone(_dt.timezone.utc).replace(tzinfo=None)
        return np.datetime64(value.isoformat(), "ns")
    if isinstance(value, str):
        try:
            return parse_utc(value)
        except ValueError as exc:
            raise CaseError(path, f"'{key}' in [arc]: {exc}", line) from None
    raise CaseError(path, f"'{key}' in [arc]: expected a UTC time like \"2024-02-22T22:25:00Z\", "
                          f"got {_type_name(value)} ({value!r})", line)


def _vector(value, key: str, n: int, path, line, table: str = "spacecraft") -> np.ndarray:
    try:
        items = check_value(key, value, list[float], where=f"in [{table}]")
    except ValueError as exc:
        raise CaseError(path, str(exc), line) from None
    if len(items) != n:
        raise CaseError(path, f"'{key}' in [{table}]: expected {n} numbers, got {len(items)}", line)
    arr = np.array(items, dtype=float)
    if not np.isfinite(arr).all():
        raise CaseError(path, f"'{key}' in [{table}]: expected finite numbers, got {items}", line)
    return arr


def _inertia(value, path, line) -> np.ndarray:
    key = "inertia_kg_m2"
    form = "3 principal moments [Ixx, Iyy, Izz] or a 3x3 tensor [[...], [...], [...]]"
    if isinstance(value, list) and len(value) == 3 and all(isinstance(r, list) for r in value):
        inertia = np.vstack([_vector(r, f"{key}[{i}]", 3, path, line) for i, r in enumerate(value)])
    elif isinstance(value, list) and len(value) == 3:
        inertia = np.diag(_vector(value, key, 3, path, line))
    else:
        raise CaseError(path, f"'{key}' in [spacecraft]: expected {form}, got {value!r}", line)
    scale = np.abs(inertia).max()
    if scale == 0:
        raise CaseError(path, f"'{key}' in [spacecraft]: the inertia is zero", line)
    if np.abs(inertia - inertia.T).max() > 1e-9 * scale:
        raise CaseError(path, f"'{key}' in [spacecraft]: the tensor is not symmetric: {inertia.tolist()}", line)
    inertia = 0.5 * (inertia + inertia.T)
    moments = np.linalg.eigvalsh(inertia)
    if moments.min() <= 0:
        raise CaseError(path, f"'{key}' in [spacecraft]: not positive definite: principal moments "
                              f"{', '.join(f'{m:.6g}' for m in moments)} kg m^2; all must be > 0", line)
    a, b, c = moments  # ascending
    if c > (a + b) * (1 + 1e-9):
        raise CaseError(path, f"'{key}' in [spacecraft]: principal moments {a:.6g}, {b:.6g}, {c:.6g} kg m^2 "
                              "violate the triangle inequality (largest <= sum of the other two): "
                              "no rigid body has this inertia", line)
    return inertia


def _relpath(folder: Path, value, key: str, table: str | None, path, text, what: str) -> Path:
    line = find_key_line(text, table, key)
    if not isinstance(value, str) or not value.strip():
        raise CaseError(path, f"'{key}' {_where(table)}: expected a file name (a string), "
                              f"got {_type_name(value)} ({value!r})", line)
    p = Path(value)
    p = p if p.is_absolute() else folder / p
    if not p.is_file():
        raise CaseError(path, f"{what} '{value}' not found (looked for {p})", line)
    return p


def load_case(path: str | Path, check_tle: bool = True) -> Case:
    """Read and check a case file (a ``case.toml``, or a folder holding one) into a `Case`.

    ``check_tle`` parses the TLE with `smoother.orbit.parse_tle` (checksums,
    layout, SGP4 initialisation) and stores it in ``Case.tle``.  The
    telemetry file must exist but is not read here (`Case.load_telemetry`).
    """
    path = Path(path)
    if path.is_dir():
        path = path / "case.toml"
    raw, text = read_toml(path)
    check_keys(raw, _TOP_KEYS + tuple(TABLES), path, text, None)

    name = _require(raw, "name", path, text, None)
    if not isinstance(name, str) or not name.strip():
        raise CaseError(path, f"'name': expected a non-empty string, got {name!r}", find_key_line(text, None, "name"))
    telemetry = _relpath(path.parent, _require(raw, "telemetry", path, text, None), "telemetry", None,
                         path, text, "telemetry file")

    orbit = _sub(raw, "orbit", path, text, required=True)
    tle = _require(orbit, "tle", path, text, "orbit")
    tle_line = find_key_line(text, "orbit", "tle")
    if not (isinstance(tle, list) and len(tle) == 2 and all(isinstance(s, str) for s in tle)):
        raise CaseError(path, "'tle' in [orbit]: expected a list of the 2 TLE lines as strings, "
                              f"got {_type_name(tle)} ({tle!r})"[:300], tle_line)
    note = orbit.get("tle_note")
    if note is not None and not isinstance(note, str):
        raise CaseError(path, f"'tle_note' in [orbit]: expected a string, got {_type_name(note)}",
                        find_key_line(text, "orbit", "tle_note"))
    parsed_tle = None
    if check_tle:
        from .orbit import parse_tle  # lazy: orbit pulls in sgp4 and the frames

        line1 = tle_line
        if text is not None and tle[0].strip():
            for n, s in enumerate(text.splitlines(), start=1):
                if tle[0].strip() in s:
                    line1 = n
                    break
        parsed_tle = parse_tle(tle[0], tle[1], path=path, line=line1)

    craft = _sub(raw, "spacecraft", path, text, required=True)
    inertia = _inertia(_require(craft, "inertia_kg_m2", path, text, "spacecraft"), path,
                       find_key_line(text, "spacecraft", "inertia_kg_m2"))
    axis = None
    if "detector_axis_body" in craft:
        line = find_key_line(text, "spacecraft", "detector_axis_body")
        axis = _vector(craft["detector_axis_body"], "detector_axis_body", 3, path, line)
        norm = float(np.linalg.norm(axis))
        if norm < 1e-12:
            raise CaseError(path, "'detector_axis_body' in [spacecraft]: expected a non-zero direction, "
                                  f"got {axis.tolist()}", line)
        axis = axis / norm

    meas = _sub(raw, "measurement", path, text)
    sigma = None
    if "sigma" in meas:
        try:
            sigma = check_value("sigma", meas["sigma"], float, {"minimum": 0.0, "exclusive_minimum": True},
                                "in [measurement]")
        except ValueError as exc:
            raise CaseError(path, str(exc), find_key_line(text, "measurement", "sigma")) from None
        if not math.isfinite(sigma):
            raise CaseError(path, f"'sigma' in [measurement]: expected a finite number, got {sigma}",
                            find_key_line(text, "measurement", "sigma"))

    arc = _sub(raw, "arc", path, text)
    start = stop = None
    if "start" in arc:
        start = _utc(arc["start"], "start", path, find_key_line(text, "arc", "start"))
    if "stop" in arc:
        stop = _utc(arc["stop"], "stop", path, find_key_line(text, "arc", "stop"))
    if start is not None and stop is not None and not start < stop:
        from .times import format_utc

        raise CaseError(path, f"[arc] start {format_utc(start)} must be before stop {format_utc(stop)}",
                        find_key_line(text, "arc", "stop"))

    detector = _sub(raw, "detector", path, text)
    counts = None
    if "counts" in detector:
        counts = _relpath(path.parent, detector["counts"], "counts", "detector", path, text, "counts file")

    truth = raw.get("truth", {})
    if not isinstance(truth, dict):
        raise CaseError(path, f"'truth' must be a table [truth], got {_type_name(truth)}",
                        find_key_line(text, None, "truth"))

    tables = {tname: raw.get(tname) for tname in TABLES}
    if "panel_normals_body" in craft:
        # a property of the spacecraft: one list for the smoother's panels model and the filter's
        line = find_key_line(text, "spacecraft", "panel_normals_body")
        normals = settings_from_table(TABLES["smoother"], {"panel_normals_body": craft["panel_normals_body"]},
                                      path, text, "spacecraft").panel_normals_body
        try:
            from .dynamics import unit_normals

            unit_normals(normals)
        except ValueError as exc:
            raise CaseError(path, f"'panel_normals_body' in [spacecraft]: {exc}", line) from None
        for tname in ("smoother", "ekf"):
            own = tables[tname]
            if own is None or (isinstance(own, dict) and "panel_normals_body" not in own):
                tables[tname] = {**(own or {}), "panel_normals_body": [list(n) for n in normals]}
    settings = {tname: settings_from_table(cls, tables[tname], path, text, tname) for tname, cls in TABLES.items()}
    return Case(path=path, name=name, telemetry_path=telemetry, tle_line1=tle[0], tle_line2=tle[1],
                inertia_kg_m2=inertia, detector_axis_body=axis, sigma=sigma, arc_start=start, arc_stop=stop,
                counts_path=counts, settings=settings, truth=truth, raw=raw, tle=parsed_tle, tle_note=note,
                text=text)
