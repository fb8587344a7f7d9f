"""Parameter sweeps and Monte Carlo studies: many synthetic arcs, every method, errors against truth.

A sweep file (TOML, `load_sweep`; the format is docs/sweeps.md) names a
base simulator spec and what to vary: ``[fixed]`` values for every arc, a
``[grid]`` (the Cartesian product of lists, first key slowest) and/or
``[monte_carlo]`` draws from distributions, ``seeds`` replicates per point and
the ``methods`` to run.  A parameter is a named key of `PARAMETERS`
(``noise_sigma``, ``tle_age_days``, ...) or any simulator-spec or estimator
setting written ``table.key`` (``sensor.outlier_fraction``,
``smoother.huber_threshold``).

One *run* is one (grid point, draw, replicate, method): simulate the arc,
give the estimator its view of it (`estimator_case`: the case.toml with the
settings of the point, and the inertia / TLE errors the simulator does not
make), estimate, evaluate against truth (`run_task`).  Every run is a row of
``results.csv``; a run that fails is a row with its error message.

Determinism: the simulation seed of an arc comes from the sweep ``seed``, the
draw and the replicate only, so every grid value and every method sees the
same true arc (common random numbers: the differences along a parameter are
its effect, not another noise draw).  Monte Carlo values come from a stream
per (draw, parameter name).  A run's ``key`` is a hash of its complete inputs
(the resolved spec, the resolved estimator settings, the estimator-side
errors, the method, the evaluation span): data only, no code objects, so the
same inputs give the same key on any machine.  An interrupted sweep run again
skips the keys already in its table; the final table is sorted in the
sweep's own order, so it is the same as an uninterrupted run's except for the
`VOLATILE_COLUMNS`.

Execution (`run_sweep`): a Dask ``LocalCluster`` with one single-threaded
worker process per core by default, an existing cluster with ``scheduler``,
or this process alone with ``workers=0``.  Rows are appended to the table as
runs finish (flushed and fsynced line by line); at the end the table is
rewritten sorted, and the summary, figures and page are written by
`smoother.sweep_report`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import difflib
import hashlib
import itertools
import json
import math
import os
import signal
import socket
import sys
import tempfile
import threading
import time
import traceback
import typing
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .case import check_keys, check_value, find_key_line, read_toml, settings_from_table
from .errors import SettingsError, SmootherError
from .settings import TABLES

__all__ = [
    "METHODS", "PARAMETERS", "Parameter", "Distribution", "Sweep", "Task", "VOLATILE_COLUMNS", "OUTCOMES",
    "load_sweep", "tasks", "run_sweep", "run_task", "estimator_case", "shift_along_track", "perturbed_inertia",
    "tle_along_track_error_km", "bias_drift_amplitude_nT",
]

METHODS = ("smoother", "ekf", "ekf-rts", "de-batch")

#: Along-track position error of a TLE at its epoch, km (~1 km for LEO near epoch: Kelso 2007, "Validation
#: of SGP4 and IS-GPS-200D against GPS precision ephemerides", AAS 07-127), and its growth, km/day: the
#: middle of the 1-3 km/day of drag-dominated LEO drift that `smoother.orbit.check_tle_age` works with.
#: Radial and cross-track errors grow an order of magnitude slower and are neglected.
TLE_ALONG_TRACK_AT_EPOCH_KM = 1.0
TLE_ALONG_TRACK_RATE_KM_PER_DAY = 2.0

#: Columns that differ between two runs of the same inputs (timings, where it ran).
VOLATILE_COLUMNS = ("wall_s", "sim_wall_s", "worker", "seed_s", "solve_s")

#: Columns of results.csv before and after the parameter columns (interface: add at the end only).
_HEAD_COLUMNS = ("key", "point", "draw", "replicate", "method", "sim_seed")
_TAIL_COLUMNS = (
    "outcome", "status", "error", "readings", "duration_s",
    "att_rms_deg", "att_p95_deg", "att_max_deg", "rate_rms_deg_s", "k_rel_err", "bias_rms_err_nT",
    "dipole_rms_err_Am2", "nees_mean", "nees_frac_95", "sigma_att_median_deg", "sigma_att_rms_deg",
    "converged_1deg", "residual_rms", "iterations", "wall_s", "sim_wall_s", "worker",
    # how the smoother got there: the DE seed's and the solves' wall time, the seed candidates started,
    # the continuation stages restarted from the filter (`smoother.continuation`), re-seeded windows,
    # the process model of the answer
    "seed_s", "solve_s", "attempts", "rescued_stages", "reseeds", "model",
    # what the method saw of its own answer: the robust chi2/n its acceptance test read, and the fraction of
    # readings above the observability verdict's limit about their weakest axis (`observability.assess`)
    "chi2_robust", "weak_fraction",
    # the DE searches made again with wider rate bounds because nothing within them fitted (`seed.search`)
    "seed_widenings",
    # the process torque's density the answer was solved at, N m/sqrt(Hz): the case's, or raised by the
    # readings' evidence (`smoother.adapt_torque_level`; a windowed run's from its first window)
    "torque_density_Nm",
    # the DE searches made with other random streams at the same bounds (`seed.search`: the second one made on
    # every arc, `SEARCH_STREAMS_ALWAYS`, counts)
    "seed_restarts",
    # the sensing axes' score test at the answer (chi-square of 8 dof for one k along the body axes) and
    # whether the answer was calibrated for them (`smoother.adapt_sensing`)
    "sensing_score", "sensing_calibrated",
)
#: Outcome of a run: a trusted estimate, an estimate its method did not trust, an exception in the
#: run (deterministic: a rerun gives it again), a run whose worker was lost (rerun on resume).
OUTCOMES = ("ok", "rejected", "error", "lost")

_TOP_KEYS = ("name", "description", "base", "seed", "seeds", "methods", "evaluate_after_s", "fixed", "grid",
             "monte_carlo")


# --------------------------------------------------------------------------- named parameters

@dataclass(frozen=True)
class Parameter:
    """A named quantity a sweep can vary: type, unit, bounds, and the spec/settings fields it sets.

    ``kind`` is ``float``, ``int``, ``str`` or ``"vector"`` (``length`` numbers);
    ``random`` names the directional distribution it takes in ``[monte_carlo]``
    besides the scalar ones; ``targets`` the ``table.key`` fields it writes
    (a sweep may not set them directly as well).
    """

    name: str
    doc: str
    unit: str
    kind: object = float
    minimum: float | None = None
    exclusive_minimum: bool = False
    maximum: float | None = None
    choices: tuple | None = None
    length: int = 0
    random: str | None = None
    targets: tuple[str, ...] = ()

    def check(self, value, where: str):
        """The value converted and checked; ValueError with a one-line message otherwise."""
        if self.kind == "vector":
            if self.random is not None and value == self.random:
                return value
            out = check_value(self.name, value, tuple[(float,) * self.length], where=where)
            if not all(math.isfinite(v) for v in out) or not any(out):
                raise ValueError(f"'{self.name}' {where}: expected {self.length} finite numbers, not all zero, "
                                 f"got {list(out)}")
            return out
        meta = {"minimum": self.minimum, "exclusive_minimum": self.exclusive_minimum, "maximum": self.maximum,
                "choices": self.choices}
        return check_value(self.name, value, self.kind, meta, where)


PARAMETERS: dict[str, Parameter] = {p.name: p for p in (
    Parameter("noise_sigma", "1-sigma Gaussian reading noise (case.toml's sigma follows it)", "sensor units",
              minimum=0.0, targets=("sensor.noise_sigma",)),
    Parameter("arc_length_s", "length of the simulated arc", "s", minimum=0.0, exclusive_minimum=True,
              targets=("run.duration_s",)),
    Parameter("dipole_magnitude_Am2", "magnitude of the constant part of the residual dipole, along the base "
              "spec's direction", "A m^2", minimum=0.0, targets=("dipole.constant_Am2",)),
    Parameter("dipole_variation_fraction", "relative amplitude of the dipole's slow variation", "1",
              minimum=0.0, targets=("dipole.variation_fraction",)),
    Parameter("bias_drift_rate_nT_per_s", "RMS rate of change of the random bias drift per axis (sets "
              "bias_drift.amplitude_nT; the thermal term stays as in the base)", "nT/s", minimum=0.0,
              targets=("bias_drift.amplitude_nT",)),
    Parameter("field_error_nT", "RMS of the field the IGRF model does not capture (0: none)", "nT",
              minimum=0.0, targets=("field_error.rms_nT", "field_error.enabled")),
    Parameter("inertia_error_percent", "every principal moment of the estimator's inertia off from the true "
              "one by this percentage, signs mixed and drawn per arc", "%", minimum=0.0, maximum=90.0),
    Parameter("tle_age_days", "age of the estimator's TLE: an along-track orbit error of "
              f"{TLE_ALONG_TRACK_AT_EPOCH_KM:g} km + {TLE_ALONG_TRACK_RATE_KM_PER_DAY:g} km/day x age, "
              "sign drawn per arc", "days", minimum=0.0, maximum=30.0),
    Parameter("sampling", "magnetometer sampling: one axis a second in turn, or all three axes at once",
              "", kind=str, choices=("round-robin", "all-axes"), targets=("sensor.sampling",)),
    Parameter("rate_deg_s", "initial angular rate |omega|, along rate_axis (default: the base spec's "
              "direction)", "deg/s", minimum=0.0, targets=("initial.omega_deg_s", "initial.random")),
    Parameter("rate_axis", "direction of the initial rate, body axes (3 numbers, normalised) or "
              "\"uniform-sphere\" in [monte_carlo]", "", kind="vector", length=3, random="uniform-sphere",
              targets=("initial.omega_deg_s", "initial.random")),
    Parameter("attitude", "initial attitude quaternion, body from GCRF, scalar last, or \"uniform-so3\" in "
              "[monte_carlo]", "", kind="vector", length=4, random="uniform-so3",
              targets=("initial.q", "initial.random")),
    Parameter("shooting_interval_s", "the smoother's shooting-node spacing", "s", minimum=0.0,
              exclusive_minimum=True, targets=("smoother.shooting_interval_s",)),
    Parameter("window_length_s", "the sliding-window smoother's window length", "s", minimum=0.0,
              exclusive_minimum=True, targets=("windows.length_s",)),
    Parameter("de_budget", "differential-evolution budget, candidate evaluations = population x generations "
              "(sets seed.generations for the seed's population)", "evaluations", kind=int, minimum=1,
              targets=("seed.generations",)),
)}


@dataclass(frozen=True)
class Distribution:
    """A Monte Carlo distribution: ``uniform``/``loguniform`` [lo, hi], ``normal`` [mean, sigma],
    ``integers`` [lo, hi] inclusive, ``choice`` [values], or a directional ``uniform-so3`` / ``uniform-sphere``."""

    kind: str
    args: tuple

    def draw(self, rng: np.random.Generator):
        """One value drawn from ``rng`` (a float, an int, a choice, or a tuple for the directional kinds)."""
        if self.kind == "uniform":
            return float(rng.uniform(*self.args))
        if self.kind == "loguniform":
            return float(math.exp(rng.uniform(math.log(self.args[0]), math.log(self.args[1]))))
        if self.kind == "normal":
            return float(rng.normal(*self.args))
        if self.kind == "integers":
            return int(rng.integers(self.args[0], self.args[1] + 1))
        if self.kind == "choice":
            return self.args[int(rng.integers(len(self.args)))]
        if self.kind == "uniform-so3":
            from scipy.spatial.transform import Rotation

            return tuple(float(v) for v in Rotation.random(random_state=rng).as_quat())
        if self.kind == "uniform-sphere":
            d = rng.standard_normal(3)
            return tuple(float(v) for v in d / np.linalg.norm(d))
        raise ValueError(f"unknown distribution {self.kind!r}")

    def describe(self) -> str:
        """A short text of the distribution, e.g. ``uniform [0, 3]``."""
        if self.kind in ("uniform-so3", "uniform-sphere"):
            return self.kind
        return f"{self.kind} [{', '.join(str(a) for a in self.args)}]"


_SCALAR_DISTRIBUTIONS = ("uniform", "loguniform", "normal", "integers", "choice")


# --------------------------------------------------------------------------- the sweep file

@dataclass(frozen=True)
class Sweep:
    """A checked sweep file.

    - ``path``, ``text`` the file; ``name``, ``description``
    - ``base_path`` and ``base`` the base `smoother.simulator.Spec`
    - ``seed`` the sweep seed, ``seeds`` replicates per point, ``methods``
    - ``evaluate_after_s`` errors counted from this long after the arc start, s
    - ``fixed`` ((name, value), ...), ``grid`` ((name, (values...)), ...) in file order
    - ``draws`` Monte Carlo draws per grid point (0: none), ``distributions`` ((name, `Distribution`), ...)
    """

    path: Path
    text: str
    name: str
    description: str
    base_path: Path
    base: object
    seed: int
    seeds: int
    methods: tuple[str, ...]
    evaluate_after_s: float
    fixed: tuple
    grid: tuple
    draws: int
    distributions: tuple

    @property
    def swept(self) -> tuple[str, ...]:
        """The names that vary between runs (the parameter columns of the table): grid, then Monte Carlo."""
        return tuple(n for n, _ in self.grid) + tuple(n for n, _ in self.distributions)

    @property
    def n_points(self) -> int:
        """Grid points (1 without a grid)."""
        return math.prod(len(v) for _, v in self.grid) if self.grid else 1

    @property
    def n_runs(self) -> int:
        """Rows of the table: points x draws x replicates x methods."""
        return self.n_points * max(self.draws, 1) * self.seeds * len(self.methods)

    def default_out(self) -> Path:
        """Where the sweep writes without ``--out``: ``out/<name>`` next to the sweep file."""
        return self.path.parent / "out" / self.name


def _dotted_fields() -> dict[str, tuple[str, str, object, dict]]:
    """``table.key`` -> (section, table, type, metadata) of every spec field and estimator setting."""
    from .simulator import SPEC_TABLES, RunSpec

    out = {}
    for section, tables in (("spec", {"run": RunSpec, **SPEC_TABLES}), ("settings", TABLES)):
        for table, cls in tables.items():
            hints = typing.get_type_hints(cls)
            for f in dataclasses.fields(cls):
                if f.init:
                    out[f"{table}.{f.name}"] = (section, table, hints.get(f.name, object), dict(f.metadata))
    del out["run.seed"]  # the sweep owns every arc's seed
    del out["run.name"]
    return out


def _flatten(table: dict) -> list[tuple[str, object]]:
    """(name, value) of a [fixed]/[grid]/[monte_carlo] table in file order.

    A nested table named after a spec or settings table (``[grid.sensor]``,
    or the TOML dotted key ``sensor.noise_sigma = [...]``) gives ``table.key``
    names; anything else (a value, a list, a distribution) is a leaf.
    """
    from .simulator import SPEC_TABLES

    tables = {"run", *SPEC_TABLES, *TABLES}
    out = []
    for k, v in table.items():
        if isinstance(v, dict) and k in tables:
            out += [(f"{k}.{sub}", sv) for sub, sv in v.items()]
        else:
            out.append((k, v))
    return out


def _is_distribution(v) -> bool:
    return isinstance(v, dict) and len(v) == 1


class _Reader:
    """Checks the values of a sweep file and raises `SettingsError` at the right line."""

    def __init__(self, path: Path, text: str):
        self.path, self.text = path, text
        self.fields = _dotted_fields()

    def fail(self, problem: str, table: str | None = None, key: str | None = None):
        line = find_key_line(self.text, table, key)
        if line is None and key and "." in key:
            head, _, tail = key.partition(".")
            line = find_key_line(self.text, f"{table}.{head}" if table else head, tail)
        raise SettingsError(self.path, problem, line)

    def known(self, name: str, table: str) -> None:
        if name in PARAMETERS or name in self.fields:
            return
        names = list(PARAMETERS) + list(self.fields)
        close = difflib.get_close_matches(name, names, n=1, cutoff=0.6)
        if name in ("run.seed", "run.name"):
            hint = "the sweep sets every arc's seed (from 'seed') and name itself"
        elif close:
            hint = f"did you mean '{close[0]}'?"
        else:
            hint = "expected a named parameter (" + ", ".join(PARAMETERS) + ") or a spec/settings field 'table.key'"
        self.fail(f"unknown parameter '{name}' in [{table}]; {hint}", table, name)

    def value(self, name: str, value, table: str):
        """One value of parameter ``name`` checked and converted (tuples for lists)."""
        where = f"in [{table}]"
        try:
            if name in PARAMETERS:
                p = PARAMETERS[name]
                if p.kind == "vector" and value == p.random:
                    raise ValueError(f"'{name}' {where}: \"{p.random}\" is a distribution: put it in "
                                     "[monte_carlo]")
                return p.check(value, where)
            _, _, tp, meta = self.fields[name]
            out = check_value(name, value, tp, meta, where)
            return _freeze(out)
        except ValueError as exc:
            self.fail(str(exc), table, name)

    def distribution(self, name: str, spec) -> Distribution:
        table = "monte_carlo"
        p = PARAMETERS.get(name)
        if p is not None and p.random is not None and spec == p.random:
            return Distribution(p.random, ())
        kinds = _SCALAR_DISTRIBUTIONS + ((p.random,) if p is not None and p.random else ())
        if not _is_distribution(spec):
            self.fail(f"'{name}' in [monte_carlo]: expected a distribution like {{uniform = [0.5, 2.0]}} "
                      f"(one of {', '.join(kinds)}), got {spec!r}", table, name)
        (kind, args), = spec.items()
        if kind not in _SCALAR_DISTRIBUTIONS:
            close = difflib.get_close_matches(kind, kinds, n=1)
            hint = f"; did you mean '{close[0]}'?" if close else ""
            self.fail(f"'{name}' in [monte_carlo]: unknown distribution '{kind}', expected one of "
                      f"{', '.join(kinds)}{hint}", table, name)
        if not isinstance(args, list) or (kind != "choice" and len(args) != 2) or not args:
            self.fail(f"'{name}' in [monte_carlo]: {kind} takes "
                      + ("a non-empty list of values" if kind == "choice" else "a list of 2 numbers")
                      + f", got {args!r}", table, name)
        if kind == "choice":
            return Distribution(kind, tuple(self.value(name, a, table) for a in args))
        try:
            lo, hi = (check_value(f"{name}.{kind}[{i}]", a, int if kind == "integers" else float,
                                  where="in [monte_carlo]") for i, a in enumerate(args))
        except ValueError as exc:
            self.fail(str(exc), table, name)
        if kind == "normal" and not hi > 0:
            self.fail(f"'{name}' in [monte_carlo]: normal [mean, sigma] needs sigma > 0, got {hi}", table, name)
        if kind != "normal" and not hi >= lo:
            self.fail(f"'{name}' in [monte_carlo]: {kind} [lo, hi] needs lo <= hi, got {args}", table, name)
        if kind == "loguniform" and not lo > 0:
            self.fail(f"'{name}' in [monte_carlo]: loguniform needs lo > 0, got {lo}", table, name)
        integer = (p.kind is int) if p is not None else (self.fields[name][2] is int)
        if integer and kind != "integers":
            self.fail(f"'{name}' in [monte_carlo]: an integer parameter takes {{integers = [lo, hi]}} or "
                      f"{{choice = [...]}}, got {kind}", table, name)
        return Distribution(kind, (lo, hi))


def _freeze(v):
    if isinstance(v, (list, tuple)):
        return tuple(_freeze(x) for x in v)
    return v


def load_sweep(path: str | Path) -> Sweep:
    """Read and check a sweep file into a `Sweep`; every mistake is a one-line `SettingsError`."""
    from .simulator import load_spec

    path = Path(path)
    raw, text = read_toml(path, what="sweep file")
    check_keys(raw, _TOP_KEYS, path, text, None, error=SettingsError)
    r = _Reader(path, text)

    def top(key, tp, default, meta=None):
        if key not in raw:
            return default
        try:
            return check_value(key, raw[key], tp, meta or {}, "at the top level")
        except ValueError as exc:
            r.fail(str(exc), None, key)

    if "base" not in raw:
        raise SettingsError(path, "missing required key 'base' at the top level: the simulator spec to vary "
                                  "(a path relative to the sweep file)")
    base_rel = top("base", str, None)
    base_path = Path(base_rel) if Path(base_rel).is_absolute() else path.parent / base_rel
    if not base_path.is_file():
        r.fail(f"'base': spec file '{base_rel}' not found (looked for {base_path})", None, "base")
    base = load_spec(base_path)
    name = top("name", str, path.stem)
    if not name.strip() or any(c in name for c in "/\\"):
        r.fail(f"'name': expected a non-empty name without slashes, got {name!r}", None, "name")
    methods = top("methods", list[str], ["smoother"])
    if not methods:
        r.fail("'methods': expected at least one of " + ", ".join(METHODS), None, "methods")
    for m in methods:
        try:
            check_value("methods", m, str, {"choices": METHODS}, "at the top level")
        except ValueError as exc:
            r.fail(str(exc).replace("expected one of", f"unknown method {m!r}: expected one of"), None, "methods")
    if len(set(methods)) != len(methods):
        r.fail(f"'methods': a method is named twice in {methods}", None, "methods")

    sections = {}
    for table in ("fixed", "grid", "monte_carlo"):
        t = raw.get(table, {})
        if not isinstance(t, dict):
            r.fail(f"'{table}' must be a table [{table}], got {t!r}", None, table)
        sections[table] = t
    mc = dict(sections["monte_carlo"])
    draws = 0
    if mc:
        if "n" not in mc:
            r.fail("missing required key 'n' in [monte_carlo]: the number of draws", "monte_carlo")
        try:
            draws = check_value("n", mc.pop("n"), int, {"minimum": 1}, "in [monte_carlo]")
        except ValueError as exc:
            r.fail(str(exc), "monte_carlo", "n")

    seen: dict[str, str] = {}
    fixed, grid, dists = [], [], []
    for table, items in (("fixed", _flatten(sections["fixed"])), ("grid", _flatten(sections["grid"])),
                         ("monte_carlo", _flatten(mc))):
        for pname, value in items:
            r.known(pname, table)
            if pname in seen:
                r.fail(f"'{pname}' is in both [{seen[pname]}] and [{table}]", table, pname)
            seen[pname] = table
            if table == "fixed":
                fixed.append((pname, r.value(pname, value, table)))
            elif table == "grid":
                if not isinstance(value, list) or not value:
                    r.fail(f"'{pname}' in [grid]: expected a non-empty list of values, got {value!r}", table, pname)
                values = tuple(r.value(pname, v, table) for v in value)
                if len(set(map(repr, values))) != len(values):
                    r.fail(f"'{pname}' in [grid]: a value is listed twice in {value}", table, pname)
                grid.append((pname, values))
            else:
                dists.append((pname, r.distribution(pname, value)))
    for pname, table in seen.items():  # a named parameter and the field it writes, both given
        for target in PARAMETERS[pname].targets if pname in PARAMETERS else ():
            if target in seen:
                r.fail(f"'{pname}' and '{target}' both set {target}: give one of them", table, pname)

    sweep = Sweep(path=path, text=text, name=name, description=top("description", str, ""), base_path=base_path,
                  base=base, seed=top("seed", int, 1, {"minimum": 0}), seeds=top("seeds", int, 1, {"minimum": 1}),
                  methods=tuple(methods), evaluate_after_s=top("evaluate_after_s", float, 0.0, {"minimum": 0.0}),
                  fixed=tuple(fixed), grid=tuple(grid), draws=draws, distributions=tuple(dists))
    return sweep


# --------------------------------------------------------------------------- resolving a point

@dataclass(frozen=True)
class Task:
    """One run: an arc of the sweep and a method, with everything the worker needs.

    ``index`` the run's place in the sweep's order; ``point``/``draw``/``replicate``
    its coordinates; ``values`` ((name, value), ...) of the swept parameters;
    ``spec`` the resolved `smoother.simulator.Spec` (seed included);
    ``settings`` {table: {key: value}} the estimator settings written into
    case.toml; ``inertia_est_kg_m2`` the estimator's inertia (3x3) or None;
    ``along_track_km`` the estimator's TLE error, km (0: none);
    ``evaluate_after_s``; ``key`` the hash of all of it.
    """

    key: str
    index: int
    point: int
    draw: int
    replicate: int
    method: str
    sim_seed: int
    values: tuple
    spec: object
    settings: dict
    inertia_est_kg_m2: tuple | None
    along_track_km: float
    tle_age_days: float | None
    evaluate_after_s: float

    def head(self) -> dict:
        """The identifying cells of the task's row."""
        row = {"key": self.key, "point": self.point, "draw": self.draw, "replicate": self.replicate,
               "method": self.method, "sim_seed": self.sim_seed}
        row.update(dict(self.values))
        return row


def _seed_sequence(*entropy: int) -> np.random.SeedSequence:
    return np.random.SeedSequence([int(e) for e in entropy])


def _name_id(name: str) -> int:
    return zlib.crc32(name.encode("utf-8"))


def bias_drift_amplitude_nT(rate_nT_per_s: float, period_min_s: float, period_max_s: float) -> float:
    """RMS drift amplitude per axis whose RMS rate is ``rate`` for sinusoids with log-uniform periods.

    A sinusoid of period P and RMS a has RMS rate a 2π/P; the simulator's
    terms share the RMS, so the expected mean-square rate is a² (2π)² E[1/P²]
    with ln P uniform on [ln Pmin, ln Pmax]:
    E[1/P²] = (Pmin⁻² − Pmax⁻²) / (2 ln(Pmax/Pmin)) (1/Pmin² when equal).
    """
    if period_max_s > period_min_s:
        mean_inv_p2 = (period_min_s ** -2 - period_max_s ** -2) / (2.0 * math.log(period_max_s / period_min_s))
    else:
        mean_inv_p2 = period_min_s ** -2
    return rate_nT_per_s / (2.0 * math.pi * math.sqrt(mean_inv_p2))


def tle_along_track_error_km(age_days: float, sign: float) -> float:
    """The along-track error (km, signed) of a TLE ``age_days`` old (`TLE_ALONG_TRACK_*`)."""
    return math.copysign(TLE_ALONG_TRACK_AT_EPOCH_KM + TLE_ALONG_TRACK_RATE_KM_PER_DAY * age_days, sign)


#: The mixed sign patterns of the inertia error; a common factor on all three moments only rescales the
#: torques, which the estimated dipole absorbs, so it is not tried.
_MIXED_SIGNS = tuple(s for s in itertools.product((1.0, -1.0), repeat=3) if len(set(s)) == 2)


def perturbed_inertia(inertia_kg_m2, percent: float, rng: np.random.Generator) -> np.ndarray:
    """The estimator's inertia (3, 3): each principal moment off by ±``percent`` %, signs mixed.

    The six mixed sign patterns are tried in an order drawn from ``rng``; the
    first that is a physical inertia (largest moment ≤ the sum of the others)
    is used.  Raises ValueError when none is.
    """
    j = np.asarray(inertia_kg_m2, dtype=float)
    j = np.diag(j) if j.shape == (3,) else j
    moments, axes = np.linalg.eigh(j)
    for i in rng.permutation(len(_MIXED_SIGNS)):
        m = moments * (1.0 + np.asarray(_MIXED_SIGNS[i]) * percent / 100.0)
        lo, mid, hi = np.sort(m)
        if lo > 0 and hi <= (lo + mid) * (1.0 + 1e-9):
            return axes @ np.diag(m) @ axes.T
    raise ValueError(f"no sign pattern of a {percent:g} % error on the principal moments "
                     f"{', '.join(f'{x:.4g}' for x in moments)} kg m^2 gives a physical inertia")


def _unit(v, what: str) -> np.ndarray:
    a = np.asarray(v, dtype=float)
    n = float(np.linalg.norm(a))
    if n == 0:
        raise ValueError(f"{what} is zero: no direction to scale")
    return a / n


def _resolve(sweep: Sweep, values: dict, sim_seed: int, draw: int, replicate: int):
    """(spec, settings overrides, inertia_est, along_track_km) of one arc of the sweep."""
    fields = _dotted_fields()
    spec_changes: dict[str, dict] = {}
    settings: dict[str, dict] = {}
    for name, v in values.items():
        if name in fields:
            section, table, _, _ = fields[name]
            (spec_changes if section == "spec" else settings).setdefault(table, {})[name.split(".", 1)[1]] = v
    run = spec_changes.pop("run", {})
    spec = sweep.base.replace(**spec_changes) if spec_changes else sweep.base
    run["seed"] = sim_seed
    changes: dict[str, dict] = {"run": run}

    def put(table, **kv):
        changes.setdefault(table, {}).update(kv)

    if "noise_sigma" in values:
        put("sensor", noise_sigma=values["noise_sigma"])
    if "arc_length_s" in values:
        put("run", duration_s=values["arc_length_s"])
    if "sampling" in values:
        put("sensor", sampling=values["sampling"])
    if "dipole_magnitude_Am2" in values:
        m0 = _unit(spec.dipole.constant_Am2, "the base spec's dipole.constant_Am2")
        put("dipole", enabled=True, constant_Am2=tuple(float(x) for x in values["dipole_magnitude_Am2"] * m0))
    if "dipole_variation_fraction" in values:
        put("dipole", variation_fraction=values["dipole_variation_fraction"])
    if "bias_drift_rate_nT_per_s" in values:
        bd = spec.bias_drift
        if bd.model != "sinusoids":
            raise ValueError("bias_drift_rate_nT_per_s needs [bias_drift] model = \"sinusoids\" (an "
                             "Ornstein-Uhlenbeck drift has no rate)")
        put("bias_drift", enabled=True, amplitude_nT=bias_drift_amplitude_nT(
            values["bias_drift_rate_nT_per_s"], bd.period_min_s, bd.period_max_s))
    if "field_error_nT" in values:
        put("field_error", enabled=values["field_error_nT"] > 0, rms_nT=values["field_error_nT"])
    if "attitude" in values:
        put("initial", q=tuple(values["attitude"]), random=False)
    if "rate_deg_s" in values or "rate_axis" in values:
        axis = values.get("rate_axis")
        axis = _unit(spec.initial.omega_deg_s if axis is None else axis, "the base spec's initial.omega_deg_s")
        rate = values.get("rate_deg_s", float(np.linalg.norm(spec.initial.omega_deg_s)))
        put("initial", omega_deg_s=tuple(float(x) for x in rate * axis), random=False)
    spec = spec.replace(**changes)

    if "shooting_interval_s" in values:
        settings.setdefault("smoother", {})["shooting_interval_s"] = values["shooting_interval_s"]
    if "window_length_s" in values:
        settings.setdefault("windows", {})["length_s"] = values["window_length_s"]
    if "de_budget" in values:
        population = settings.get("seed", {}).get("population", TABLES["seed"]().population)
        settings.setdefault("seed", {})["generations"] = max(1, round(values["de_budget"] / population))

    inertia_est = None
    if "inertia_error_percent" in values:
        rng = np.random.default_rng(_seed_sequence(sweep.seed, draw, replicate, _name_id("inertia")))
        inertia_est = perturbed_inertia(spec.spacecraft.inertia_kg_m2, values["inertia_error_percent"], rng)
    along_track_km = 0.0
    if "tle_age_days" in values:
        rng = np.random.default_rng(_seed_sequence(sweep.seed, draw, replicate, _name_id("tle")))
        along_track_km = tle_along_track_error_km(values["tle_age_days"], rng.choice((-1.0, 1.0)))
    return spec, settings, inertia_est, along_track_km


def _canonical(obj):
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return _canonical(dataclasses.asdict(obj))
    if isinstance(obj, dict):
        return {str(k): _canonical(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_canonical(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _canonical(obj.tolist())
    if isinstance(obj, (np.floating, np.integer)):
        return obj.item()
    return obj


def run_key(inputs: dict) -> str:
    """The key of a run: the first 16 hex digits of SHA-256 of its inputs as canonical JSON."""
    text = json.dumps(_canonical(inputs), sort_keys=True, separators=(",", ":"), allow_nan=True)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:16]


def _draw_values(sweep: Sweep, draw: int) -> dict:
    """The Monte Carlo values of one draw: one random stream per (draw, parameter name)."""
    out = {}
    r = _Reader(sweep.path, sweep.text)
    for name, dist in sweep.distributions:
        rng = np.random.default_rng(_seed_sequence(sweep.seed, 1 + draw, _name_id(name)))
        value = dist.draw(rng)
        try:
            out[name] = r.value(name, list(value) if isinstance(value, tuple) else value, "monte_carlo")
        except SettingsError as exc:
            raise SettingsError(sweep.path, f"{exc.problem} (draw {draw} of {dist.describe()}): bound the "
                                            "distribution to the parameter's range", exc.line) from None
    return out


def tasks(sweep: Sweep) -> list[Task]:
    """Every run of the sweep in its order: grid point (first key slowest), draw, replicate, method."""
    names = [n for n, _ in sweep.grid]
    grid_points = list(itertools.product(*(v for _, v in sweep.grid))) if sweep.grid else [()]
    draws = [_draw_values(sweep, d) for d in range(max(sweep.draws, 1))] if sweep.draws else [{}]
    fixed = dict(sweep.fixed)
    out = []
    for p, point in enumerate(grid_points):
        for d, drawn in enumerate(draws):
            for rep in range(sweep.seeds):
                sim_seed = int(_seed_sequence(sweep.seed, d, rep).generate_state(1)[0])
                values = {**fixed, **dict(zip(names, point)), **drawn}
                try:
                    spec, settings, inertia_est, along_km = _resolve(sweep, values, sim_seed, d, rep)
                    resolved = {t: dataclasses.asdict(settings_from_table(TABLES[t], dict(kv), sweep.path, None, t))
                                for t, kv in settings.items()}
                except (TypeError, ValueError) as exc:
                    shown = ", ".join(f"{k} = {_cell(v)}" for k, v in values.items())
                    raise SettingsError(sweep.path, f"point {p} ({shown}): {exc}") from None
                inertia_t = None if inertia_est is None else tuple(tuple(float(x) for x in row)
                                                                    for row in inertia_est)
                swept = tuple((n, values[n]) for n in sweep.swept)
                for method in sweep.methods:
                    inputs = {"spec": spec, "settings": resolved, "inertia_est_kg_m2": inertia_t,
                              "along_track_km": along_km, "method": method,
                              "evaluate_after_s": sweep.evaluate_after_s}
                    out.append(Task(key=run_key(inputs), index=len(out), point=p, draw=d, replicate=rep,
                                    method=method, sim_seed=sim_seed, values=swept, spec=spec, settings=settings,
                                    inertia_est_kg_m2=inertia_t, along_track_km=along_km,
                                    tle_age_days=values.get("tle_age_days"),
                                    evaluate_after_s=sweep.evaluate_after_s))
    return out


# --------------------------------------------------------------------------- one run (on a worker)

def shift_along_track(line1: str, line2: str, along_track_km: float) -> tuple[str, str]:
    """The TLE with its mean anomaly advanced so that the satellite is ``along_track_km`` ahead (signed).

    δM = δs / a (near-circular orbit); every other element, the epoch and the
    identifiers are kept.  The TLE's 1e-4 deg mean anomaly is ~12 m of track.
    """
    from sgp4.api import WGS72, Satrec
    from sgp4.exporter import export_tle

    src = Satrec.twoline2rv(line1, line2)
    dm = along_track_km / (src.a * src.radiusearthkm)
    new = Satrec()
    new.sgp4init(WGS72, "i", src.satnum, src.jdsatepoch - 2433281.5 + src.jdsatepochF, src.bstar, src.ndot,
                 src.nddot, src.ecco, src.argpo, src.inclo, (src.mo + dm) % (2.0 * math.pi), src.no_kozai,
                 src.nodeo)
    new.classification, new.intldesg, new.elnum = src.classification, src.intldesg, src.elnum
    new.ephtype, new.revnum = src.ephtype, src.revnum
    return export_tle(new)


def estimator_case(case: dict, task: Task) -> dict:
    """The case.toml content the estimator gets: the simulator's, with the point's settings and errors.

    The true inertia and TLE stay in ``[truth.sweep]`` (evaluation only).
    """
    out = {k: (dict(v) if isinstance(v, dict) else v) for k, v in case.items()}
    note = {}
    if task.inertia_est_kg_m2 is not None:
        note["inertia_kg_m2"] = out["spacecraft"]["inertia_kg_m2"]
        out["spacecraft"]["inertia_kg_m2"] = [list(r) for r in task.inertia_est_kg_m2]
    if task.along_track_km:
        line1, line2 = out["orbit"]["tle"]
        note["tle"] = [line1, line2]
        note["along_track_km"] = task.along_track_km
        out["orbit"]["tle"] = list(shift_along_track(line1, line2, task.along_track_km))
        out["orbit"]["tle_note"] = (f"sweep: the true elements with a {task.along_track_km:+.3f} km along-track "
                                    f"error (TLE age {task.tle_age_days:g} days); {out['orbit']['tle_note']}")
    if note:
        out["truth"] = {**out.get("truth", {}), "sweep": note}
    for table, kv in task.settings.items():
        out[table] = dict(kv)
    return out


def _one_line(exc: BaseException) -> str:
    """``Type: message (at file:line)`` of an exception, on one line, for the table."""
    text = " | ".join(s.strip() for s in str(exc).splitlines() if s.strip()) or type(exc).__name__
    if isinstance(exc, SmootherError):
        return text[:500]
    frames = traceback.extract_tb(exc.__traceback__)
    where = f" (at {Path(frames[-1].filename).name}:{frames[-1].lineno})" if frames else ""
    return f"{type(exc).__name__}: {text}"[:500] + where


def _solver_columns(stats: dict) -> dict:
    """The trailing columns on how a smoother run got its answer (empty for the filters)."""
    attempts = stats.get("attempts") or []
    stages = [st for a in attempts for st in a.get("stages", [])]
    windows = stats.get("windows") or []
    if not attempts and not windows:
        return {}
    return {"seed_s": stats.get("seed", {}).get("wall_s"), "solve_s": stats.get("solve_s"),
            "attempts": len(attempts) if attempts else None,
            "rescued_stages": sum(bool(st.get("filter_rescue", {}).get("kept")) for st in stages),
            "reseeds": sum(e.get("kind") == "re-seed" for e in stats.get("events", []) if isinstance(e, dict))
            if windows else None,
            "model": None if windows else _answer_model(stats),
            "seed_widenings": stats.get("seed", {}).get("widenings"),
            "torque_density_Nm": _torque_density(stats),
            "seed_restarts": stats.get("seed", {}).get("restarts"),
            "sensing_score": stats.get("sensing", {}).get("score"),
            "sensing_calibrated": bool(stats.get("sensing", {}).get("adopted")) if stats.get("sensing") else None}


def _torque_density(stats: dict) -> float | None:
    """The process torque's density of an answer whose level was weighed (`smoother.adapt_torque_level`)."""
    record = stats.get("torque_level")
    if not record:
        return None
    return record.get("raised_to_Nm", record["density_Nm"])


def _answer_model(stats: dict) -> str:
    """The process model of a batch answer: rigid (`smoother._rigid_check`'s choice), else panels or walk."""
    if (stats.get("model_choice") or {}).get("chosen") == "rigid":
        return "rigid"
    return "panels" if stats.get("panels") == "on" else "walk"


def run_task(task: Task) -> dict:
    """Simulate, estimate and evaluate one run; the row of the table (never raises for a failed run)."""
    from .case import load_case
    from .evaluate import errors
    from .pipeline import build_arc, estimate
    from .simulator import simulate, write_case
    from .telemetry import read_truth

    row = task.head()
    row["worker"] = f"{socket.gethostname()}:{os.getpid()}"
    try:
        with tempfile.TemporaryDirectory(prefix="smoother-sweep-") as tmp:
            tick = time.perf_counter()
            sim = simulate(task.spec)
            sim.case = estimator_case(sim.case, task)
            write_case(sim, tmp)
            row["sim_wall_s"] = time.perf_counter() - tick
            case = load_case(Path(tmp) / "case.toml")
            arc = build_arc(case)
            row.update(readings=len(arc.t_s), duration_s=arc.duration_s)
            tick = time.perf_counter()
            est = estimate(case, arc, task.method)
            row["wall_s"] = time.perf_counter() - tick
            row.update(outcome="ok" if est.success else "rejected", status=est.status,
                       residual_rms=est.residual_rms, iterations=est.stats.get("iterations"))
            row.update(_solver_columns(est.stats))
            row.update(chi2_robust=est.stats.get("chi2_robust"),
                       weak_fraction=(est.stats.get("observability") or {}).get("fraction_above_limit"))
            truth = read_truth(Path(tmp) / "truth.csv")
    except Exception as exc:  # a failed run is a row, never a crashed sweep
        row.update(outcome="error", error=_one_line(exc))
        return row
    try:
        row.update(errors(est, truth, case.truth.get("k"), task.evaluate_after_s).as_dict())
        sel = est.t_s >= est.t_s[0] + task.evaluate_after_s
        row["sigma_att_rms_deg"] = float(np.degrees(np.sqrt(np.mean(est.sigma_att_rad[sel] ** 2))))
    except Exception as exc:  # an estimate without a trajectory to compare, say
        row["error"] = f"evaluation: {_one_line(exc)}"
    return row


# --------------------------------------------------------------------------- the table

def _cell(v) -> str:
    """A value as a CSV cell: floats exactly (repr), booleans true/false, vectors space-separated."""
    if v is None:
        return ""
    if isinstance(v, (bool, np.bool_)):
        return "true" if v else "false"
    if isinstance(v, (float, np.floating)):
        return "nan" if math.isnan(v) else repr(float(v))
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (list, tuple, np.ndarray)):
        return " ".join(_cell(x) for x in v)
    return str(v)


class ResultsTable:
    """``results.csv``: one row per run, appended as runs finish, rewritten sorted at the end.

    Rows are written whole, one ``write`` a line, flushed and fsynced, so a
    killed sweep leaves at most one partial last line, which `open` drops.
    Rows whose key is not a run of this sweep (the sweep file changed) are moved
    to ``stale.csv``; rows of lost runs are dropped so that they run again.
    """

    def __init__(self, path: Path, columns: list[str]):
        self.path = Path(path)
        self.columns = list(columns)
        self._fh = None

    def _line(self, row: dict) -> str:
        import csv
        import io

        buf = io.StringIO()
        csv.writer(buf, lineterminator="\n").writerow([_cell(row.get(c)) for c in self.columns])
        return buf.getvalue()

    @staticmethod
    def read(path: Path) -> list[dict]:
        """The complete rows of a results file (str cells); a partial last line is ignored."""
        import csv
        import io

        path = Path(path)
        if not path.exists():
            return []
        text = path.read_text(encoding="utf-8")
        if text and not text.endswith("\n"):
            text = text[: text.rfind("\n") + 1]
        return list(csv.DictReader(io.StringIO(text)))

    def open(self, tasks_: list[Task]) -> set[str]:
        """Take over an earlier run's rows; return the keys already done.  Opens the file for appending."""
        from .fileio import atomic_write

        order = {t.key: t.index for t in tasks_}
        kept, stale, seen = [], [], set()
        for row in self.read(self.path):
            key = row.get("key", "")
            if key in order and key not in seen and row.get("outcome") in ("ok", "rejected", "error"):
                seen.add(key)
                kept.append(row)
            elif key not in order:
                stale.append(row)
        if stale:
            stale_path = self.path.with_name("stale.csv")
            old = self.read(stale_path)
            cols = list(dict.fromkeys([c for r in old + stale for c in r]))
            lines = [ResultsTable(stale_path, cols)._line(r) for r in old + stale]
            atomic_write(stale_path, ",".join(cols) + "\n" + "".join(lines))
            print(f"smoother: sweep: {len(stale)} rows of runs no longer in the sweep moved to {stale_path}",
                  file=sys.stderr)
        kept.sort(key=lambda r: order[r["key"]])
        atomic_write(self.path, ",".join(self.columns) + "\n" + "".join(self._line(r) for r in kept))
        self._fh = open(self.path, "a", encoding="utf-8", newline="")
        return seen

    def append(self, row: dict) -> None:
        """Write one row at the end of the file, durably."""
        self._fh.write(self._line(row))
        self._fh.flush()
        os.fsync(self._fh.fileno())

    def finish(self, tasks_: list[Task]) -> int:
        """Close the file and rewrite it in the sweep's order; returns the number of rows."""
        from .fileio import atomic_write

        if self._fh is not None:
            self._fh.close()
            self._fh = None
        order = {t.key: t.index for t in tasks_}
        rows = {}
        for row in self.read(self.path):
            if row.get("key") in order:
                rows.setdefault(row["key"], row)
        ordered = sorted(rows.values(), key=lambda r: order[r["key"]])
        atomic_write(self.path, ",".join(self.columns) + "\n" + "".join(self._line(r) for r in ordered))
        return len(ordered)

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None


def table_columns(sweep: Sweep) -> list[str]:
    """The columns of the sweep's results.csv: identity, swept parameters, outcome and errors."""
    return list(_HEAD_COLUMNS) + list(sweep.swept) + list(_TAIL_COLUMNS)


# --------------------------------------------------------------------------- running

def _cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def _lost_row(task: Task, exc: BaseException) -> dict:
    row = task.head()
    row.update(outcome="lost", error=f"the run did not come back from its worker: {_one_line(exc)}")
    return row


def _run_serial(pending: list[Task], record) -> None:
    for task in pending:
        record(run_task(task))


def _run_dask(pending: list[Task], record, scheduler: str | None, workers: int | None) -> None:
    """Run the tasks on Dask: a local cluster, or the scheduler at ``scheduler``."""
    import logging

    try:
        from distributed import Client, LocalCluster, as_completed
    except ImportError:
        raise SmootherError("smoother sweep needs dask.distributed: pip install 'dask[distributed]'") from None
    cluster = None
    if scheduler is None:
        n = workers or _cores()
        # the HTTP server on a free port: a fixed one (8787) collides with another cluster on the machine
        # each worker's NLP evaluations get its share of the cores (SMOOTHER_THREADS, smoother.nlp)
        threads = str(max(1, _cores() // n))
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=":0",
                               silence_logs=logging.ERROR, env={"SMOOTHER_THREADS": threads})
        client = Client(cluster)
    else:
        try:
            client = Client(scheduler, timeout="20s")
        except (OSError, TimeoutError, ValueError) as exc:
            raise SmootherError(f"cannot reach the Dask scheduler at {scheduler}: {_one_line(exc)}") from None
    futures = []
    try:
        by_key = {}
        for task in pending:
            fut = client.submit(run_task, task, key=f"smoother-sweep-{task.key}", pure=False)
            by_key[fut.key] = task
            futures.append(fut)
        for fut in as_completed(futures):
            try:
                row = fut.result()
            except Exception as exc:  # a worker that died, a cancelled future
                row = _lost_row(by_key[fut.key], exc)
            record(row)
            fut.release()
    finally:
        if scheduler is not None and futures:
            client.cancel(futures)  # do not leave the rest running on a shared cluster
        client.close()
        if cluster is not None:
            cluster.close()


@contextlib.contextmanager
def _terminate_as_interrupt():
    """SIGTERM (a batch system's kill, ``kill PID``) raises KeyboardInterrupt, so the cluster is shut down."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def run_sweep(path, out_dir=None, scheduler: str | None = None, workers: int | None = None,
              draws: int | None = None, progress: bool = True, report: bool = True) -> Path:
    """``smoother sweep``: run every run of a sweep not yet in its table; write table, summary, figures, page.

    ``out_dir`` default `Sweep.default_out`; ``scheduler`` the address of a Dask
    scheduler (default: a local cluster of ``workers`` processes, one per core
    when None); ``workers=0`` runs in this process without Dask; ``draws`` runs
    the first ``draws`` Monte Carlo draws instead of the file's ``n`` (a draw's
    values do not depend on ``n``, so a later run with more draws resumes).
    Returns the output folder.
    """
    from tqdm import tqdm

    from .fileio import atomic_write
    from .outputs import dumps_json, to_jsonable

    sweep = load_sweep(path)
    if workers is not None and workers < 0:
        raise SmootherError(f"'--workers': expected an integer >= 0, got {workers}")
    if draws is not None:
        if not sweep.draws:
            raise SmootherError(f"{sweep.path}: '--draws' needs a [monte_carlo] table in the sweep file")
        if draws < 1:
            raise SmootherError(f"'--draws': expected an integer >= 1, got {draws}")
        sweep = dataclasses.replace(sweep, draws=draws)
    out = Path(out_dir) if out_dir is not None else sweep.default_out()
    out.mkdir(parents=True, exist_ok=True)
    all_tasks = tasks(sweep)
    atomic_write(out / "sweep.json", dumps_json(to_jsonable(manifest(sweep, all_tasks))) + "\n")
    atomic_write(out / "sweep.toml", sweep.text)
    table = ResultsTable(out / "results.csv", table_columns(sweep))
    done = table.open(all_tasks)
    pending = [t for t in all_tasks if t.key not in done]
    where = "this process" if (workers == 0 and scheduler is None) else (
        f"the Dask scheduler at {scheduler}" if scheduler else f"a local Dask cluster of {workers or _cores()} workers")
    if scheduler is not None and workers:
        print("smoother: sweep: --workers is ignored with --scheduler (the cluster has its own workers)",
              file=sys.stderr)
    if progress:
        print(f"smoother: sweep {sweep.name}: {len(all_tasks)} runs, {len(done)} already in {table.path}, "
              f"{len(pending)} to run on {where}", file=sys.stderr)
    bar = tqdm(total=len(all_tasks), initial=len(done), unit="run", desc=sweep.name, disable=not progress,
               file=sys.stderr, dynamic_ncols=True)
    failed = 0

    def record(row: dict) -> None:
        nonlocal failed
        table.append(row)
        failed += row.get("outcome") in ("error", "lost")
        bar.update(1)
        if failed:
            bar.set_postfix(failed=failed)

    try:
        with _terminate_as_interrupt():
            if pending and workers == 0 and scheduler is None:
                _run_serial(pending, record)
            elif pending:
                _run_dask(pending, record, scheduler, workers)
    finally:
        bar.close()
        table.close()
    n = table.finish(all_tasks)
    if report:
        from .sweep_report import make_sweep_report

        make_sweep_report(out)
    if progress:
        print(f"smoother: sweep {sweep.name}: {n} rows in {table.path}" + (f", {failed} failed runs" if failed
                                                                            else ""), file=sys.stderr)
    return out


def manifest(sweep: Sweep, all_tasks: list[Task]) -> dict:
    """What the report needs to know of a sweep besides its table (``sweep.json``)."""
    def unit(name):
        if name in PARAMETERS:
            return PARAMETERS[name].unit
        from .case import unit_of_key

        return unit_of_key(name.split(".", 1)[1]) or ""

    params = [{"name": n, "section": "grid", "values": list(v), "unit": unit(n)} for n, v in sweep.grid]
    params += [{"name": n, "section": "monte_carlo", "distribution": d.describe(), "unit": unit(n)}
               for n, d in sweep.distributions]
    return {
        "name": sweep.name, "description": sweep.description, "sweep_file": str(sweep.path),
        "base": str(sweep.base_path), "seed": sweep.seed, "seeds": sweep.seeds, "methods": list(sweep.methods),
        "evaluate_after_s": sweep.evaluate_after_s, "fixed": {n: v for n, v in sweep.fixed},
        "parameters": params, "points": sweep.n_points, "draws": sweep.draws, "draws_in_file": _draws_in_file(sweep),
        "runs": len(all_tasks),
        "columns": table_columns(sweep), "volatile_columns": list(VOLATILE_COLUMNS),
    }



def _draws_in_file(sweep: Sweep) -> int:
    """The ``n`` of the file's [monte_carlo] (a run with ``--draws`` may do fewer), 0 without."""
    import tomllib

    return int(tomllib.loads(sweep.text).get("monte_carlo", {}).get("n", 0))
