"""Synthetic cases: a true motion, the magnetometer readings it gives, and the files of a case.

A *spec* (TOML, `load_spec`) describes an arc: orbit, spacecraft, initial
state, sensor, and the defects real data has (drifting bias, a residual dipole
that varies and follows the solar-panel currents, a disturbance torque, a
field the IGRF model does not capture, jitter, gaps, outliers, rounding).
`simulate` integrates the true motion and makes the readings;
`simulate_spec` (what ``smoother simulate SPEC --out CASEDIR`` calls) also
writes the case folder: ``case.toml``, ``telemetry.csv``, ``truth.csv`` and,
with a flare, ``counts.csv``.  Same spec and seed give the same bytes.

Conventions (quaternion scalar last, body from GCRF, rates in body axes,
units): `smoother.attitude` and interface.md.  The physics is that of
`smoother.dynamics`: the truth is integrated with ``dynamics.state_derivative``
(as a CasADi ``Function``) and the readings are ``dynamics.reading``.

The truth (what the estimators never see):

- field ``B_true = B_IGRF + δB``: δB a random internal potential field of
  degrees ``min_degree..max_degree`` (Earth-fixed) plus a slowly varying
  uniform external field, scaled to ``rms_nT`` along the arc;
- dipole ``m = m0 ⊙ (1 + f sin(2π t / P + φ)) + Σ_faces d_f max(0, n_f · A(q) s) (1 − eclipse)``,
  state dependent, so it is evaluated inside the ODE's right-hand side;
- bias ``ΔB(t) = ΔB0 + drift(t)`` (random sinusoids or Ornstein-Uhlenbeck,
  plus a thermal term following the lagged illumination);
- disturbance torque: an Ornstein-Uhlenbeck process on the input grid.

Time-only inputs of the ODE (field, position, Sun, illumination, torque,
time-varying dipole) are cubic splines through values on a grid of
``input_step_s``; the readings use the environment computed exactly at the
true sampling instants.  See docs/design/simulator.md for the accuracy of
both and the timings.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import casadi as ca
import numpy as np
from ppigrf import ppigrf as _ppigrf
from scipy.integrate import solve_ivp
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation
from sgp4.api import WGS72, Satrec
from sgp4.exporter import export_tle

from . import attitude as att
from . import dynamics as dyn
from .case import check_keys, find_key_line, read_toml, settings_from_table
from .constants import DAY_S, R_IGRF_KM
from .environment import Environment, environment_at
from .errors import CaseError, SettingsError
from .fileio import atomic_write
from .frames import gcrf_to_itrf
from .orbit import Tle, check_tle_age, parse_tle
from .telemetry import AXES, TRUTH_HEADER, seconds_since, write_telemetry, write_truth
from .times import add_seconds, format_utc, parse_utc

__all__ = [
    "Spec", "RunSpec", "OrbitSpec", "SpacecraftSpec", "InitialSpec", "SensorSpec", "BiasDriftSpec",
    "DipoleSpec", "DisturbanceSpec", "FieldErrorSpec", "MeasurementSpec", "FlareSpec", "DynamicsSpec",
    "SPEC_TABLES", "SimulationResult", "ReepochedTle", "load_spec", "spec_from_dict", "simulate",
    "simulate_spec", "reepoch_tle", "j2_secular_rates",
]

#: The same-launch proxy orbit (SITRO-AIS-6, NORAD 57192, epoch 2024-03-01); see reference/avion-kaluga-650.md.
PROXY_TLE = (
    "1 57192U 23091AC  24061.87562790  .00006122  00000-0  41742-3 0  9998",
    "2 57192  97.6293 115.0895 0019494 125.2711 235.0344 15.06449074 37334",
)
PROXY_NOTE = ("the same-launch proxy SITRO-AIS-6 (NORAD 57192) TLE of 2024-03-01; "
              "not Avion-Kaluga-650's own elements")


def _f(default, doc: str, choices: tuple | None = None, minimum: float | None = None,
       exclusive_minimum: bool = False, maximum: float | None = None):
    return field(default=default, metadata={"doc": doc, "choices": choices, "minimum": minimum,
                                            "exclusive_minimum": exclusive_minimum, "maximum": maximum})


def _vec(value, n: int, what: str) -> np.ndarray:
    a = np.asarray(value, dtype=float)
    if a.shape != (n,) or not np.isfinite(a).all():
        raise ValueError(f"'{what}': expected {n} finite numbers, got {list(value)!r}")
    return a


# --------------------------------------------------------------------------- the spec


def _check_utc(key: str, text: str) -> None:
    try:
        parse_utc(text)
    except ValueError as exc:
        raise ValueError(f"'{key}': {exc}") from None


@dataclass(frozen=True)
class RunSpec:
    """Top-level keys of a spec: the arc and the bookkeeping."""

    name: str = _f("synthetic", "case name written into case.toml")
    seed: int = _f(1, "seed of every random draw (numpy Generator); `--seed` overrides it", minimum=0)
    start: str = _f("2024-02-22T22:25:00Z", "UTC start of the arc (t = 0), ISO 8601")
    duration_s: float = _f(3600.0, "length of the arc, s", minimum=0.0, exclusive_minimum=True)
    input_step_s: float = _f(5.0, "grid spacing of the time-only ODE inputs (field, position, Sun, torque, "
                             "dipole), cubic splines between; see docs/design/simulator.md", minimum=0.0,
                             exclusive_minimum=True)
    chunk_s: float = _f(3600.0, "the integration restarts every chunk_s (bounds memory; no effect on accuracy)",
                        minimum=0.0, exclusive_minimum=True)
    truth_digits: int = _f(0, "significant digits of truth.csv numbers; 0 = shortest repr that reads back exactly",
                           minimum=0)

    def __post_init__(self):
        _check_utc("start", self.start)


@dataclass(frozen=True)
class OrbitSpec:
    """Table ``[orbit]``: the orbit, from a TLE re-epoched to just before the arc."""

    tle: tuple[str, str] = _f(PROXY_TLE, "the source two-line elements [line1, line2]")
    tle_note: str = _f(PROXY_NOTE, "provenance of the source TLE, carried into case.toml's tle_note")
    reepoch: bool = _f(True, "re-epoch the source elements to reepoch_lead_s before the arc by J2 secular rates "
                       "(`reepoch_tle`); false: use the TLE as it is (it must be within 30 days of the arc)")
    reepoch_lead_s: float = _f(3600.0, "how long before the arc start the re-epoched elements' epoch lies, s",
                               minimum=0.0)


@dataclass(frozen=True)
class SpacecraftSpec:
    """Table ``[spacecraft]``: mass properties and the detector, body axes."""

    inertia_kg_m2: tuple = _f((0.119, 0.084, 0.050), "3 principal moments or a 3x3 tensor, kg m^2")
    detector_axis_body: tuple[float, ...] = _f((), "detector boresight (3 numbers, normalised) or [] for none")

    def __post_init__(self):
        j = np.asarray(self.inertia_kg_m2, dtype=float)
        if j.shape not in ((3,), (3, 3)):
            raise ValueError(f"'inertia_kg_m2': expected 3 moments or a 3x3 tensor, got {self.inertia_kg_m2!r}")
        if self.detector_axis_body:
            d = _vec(self.detector_axis_body, 3, "detector_axis_body")
            if np.linalg.norm(d) == 0:
                raise ValueError("'detector_axis_body': expected a non-zero direction")


@dataclass(frozen=True)
class InitialSpec:
    """Table ``[initial]``: the state at t = 0."""

    q: tuple[float, float, float, float] = _f((0.0, 0.0, 0.0, 1.0), "attitude, body from GCRF, scalar last "
                                               "(normalised here)")
    omega_deg_s: tuple[float, float, float] = _f((0.3, 0.2, 1.5), "body rate relative to GCRF, body axes, deg/s")
    random: bool = _f(False, "draw q uniformly on SO(3) and ω with a uniform direction and |ω| uniform in "
                      "[0, max_rate_deg_s] instead")
    max_rate_deg_s: float = _f(2.0, "bound of |ω| when random, deg/s", minimum=0.0)

    def __post_init__(self):
        if np.linalg.norm(np.asarray(self.q, dtype=float)) == 0:
            raise ValueError("'q': expected a non-zero quaternion")


@dataclass(frozen=True)
class SensorSpec:
    """Table ``[sensor]``: the magnetometer, its sampling and its defects."""

    k: float = _f(0.0431, "scale, sensor units per nT", minimum=0.0, exclusive_minimum=True)
    bias_nT: tuple[float, float, float] = _f((-12463.0, -9492.0, -10948.0), "constant part of the bias ΔB, "
                                             "body axes, nT")
    noise_sigma: float = _f(1.0, "1-sigma Gaussian reading noise, sensor units", minimum=0.0)
    round_to_counts: bool = _f(True, "round the readings to integers (as flight data)")
    sampling: str = _f("round-robin", "round-robin: one axis a sample, x, y, z in turn; all-axes: three readings "
                       "an instant, stamped all_axes_spacing_s apart", choices=("round-robin", "all-axes"))
    rate_hz: float = _f(1.0, "samples (round-robin) or instants (all-axes) per second", minimum=0.0,
                        exclusive_minimum=True)
    first_axis: str = _f("x", "axis of the first round-robin sample", choices=("x", "y", "z"))
    all_axes_spacing_s: float = _f(0.001, "time-stamp spacing of the three readings of an all-axes instant "
                                   "(the telemetry format takes one reading per time stamp), s", minimum=0.001)
    jitter_s: float = _f(0.0, "1-sigma Gaussian offset of each true sampling instant from its recorded stamp, s",
                         minimum=0.0)
    clock_offset_s: float = _f(0.0, "constant offset true instant minus recorded stamp, s")
    gap_count: int = _f(0, "number of random telemetry gaps (placed uniformly, may overlap)", minimum=0)
    gap_length_s: float = _f(60.0, "length of each random gap, s", minimum=0.0)
    gap_spans_s: tuple[tuple[float, float], ...] = _f((), "explicit gaps [[start, stop], ...], s since the arc "
                                                      "start; samples with start <= t < stop are dropped")
    outlier_fraction: float = _f(0.0, "fraction of the readings that get an outlier", minimum=0.0, maximum=1.0)
    outlier_sigma: float = _f(100.0, "1-sigma of the Gaussian outlier added, sensor units", minimum=0.0)


@dataclass(frozen=True)
class SensingSpec:
    """Table ``[sensing]``: sensing axes that depart from the interface's model, a defect no estimator models.

    The interface's readings are ``k ((A B)[axis] + ΔB[axis])``: one scale for the three axes, each along
    its body axis.  An uncalibrated three-axis magnetometer has a gain of its own per axis and axes a little
    off orthogonal; here axis a reads ``k (1 + g_a) (s_a · A B) + k ΔB[a]``, g_a Gaussian of ``gain_error``
    and s_a the unit vector of body axis a tilted by small angles about the two other axes, each Gaussian
    of ``misalignment_deg`` (so the axes are no longer orthogonal).  Both zero by default: the readings are
    the interface's, and the case's files the same bytes as without the table.
    """

    gain_error: float = _f(0.0, "1-sigma of each axis's relative gain error g_a (axis a's scale k (1 + g_a))",
                           minimum=0.0)
    misalignment_deg: float = _f(0.0, "1-sigma of each of the two small tilt angles of each sensing axis off "
                                 "its body axis, deg", minimum=0.0)

    def matrix(self, rng: np.random.Generator) -> np.ndarray | None:
        """The sensing matrix (3, 3): row a is (1 + g_a) s_a; None when both defects are zero (no draw)."""
        if self.gain_error == 0.0 and self.misalignment_deg == 0.0:
            return None
        gains = 1.0 + self.gain_error * rng.standard_normal(3)
        tilts = np.deg2rad(self.misalignment_deg) * rng.standard_normal((3, 2))
        rows = np.eye(3)
        for a in range(3):
            others = [b for b in range(3) if b != a]
            rows[a, others] += tilts[a]
        return gains[:, None] * rows / np.linalg.norm(rows, axis=1, keepdims=True)


@dataclass(frozen=True)
class BiasDriftSpec:
    """Table ``[bias_drift]``: a slowly varying bias added to ``sensor.bias_nT``."""

    enabled: bool = _f(True, "switch")
    model: str = _f("sinusoids", "sinusoids: n_terms random sinusoids an axis, periods log-uniform in "
                    "[period_min_s, period_max_s], random phases; ou: Ornstein-Uhlenbeck with correlation_s",
                    choices=("sinusoids", "ou"))
    amplitude_nT: float = _f(100.0, "RMS of the random drift per axis, nT", minimum=0.0)
    n_terms: int = _f(3, "sinusoids per axis", minimum=1)
    period_min_s: float = _f(600.0, "shortest sinusoid period, s", minimum=0.0, exclusive_minimum=True)
    period_max_s: float = _f(3600.0, "longest sinusoid period, s", minimum=0.0, exclusive_minimum=True)
    correlation_s: float = _f(1200.0, "correlation time of the OU model, s", minimum=0.0, exclusive_minimum=True)
    thermal_nT: float = _f(50.0, "amplitude of the thermal term along a random body direction: "
                           "thermal_nT (2 T − 1), T the illumination lagged by thermal_lag_s, nT", minimum=0.0)
    thermal_lag_s: float = _f(900.0, "time constant of the thermal lag, s", minimum=0.0, exclusive_minimum=True)

    def __post_init__(self):
        if self.period_max_s < self.period_min_s:
            raise ValueError("period_max_s must be >= period_min_s")


@dataclass(frozen=True)
class DipoleSpec:
    """Table ``[dipole]``: the residual magnetic dipole, body axes."""

    enabled: bool = _f(True, "switch")
    constant_Am2: tuple[float, float, float] = _f((0.02, -0.015, 0.03), "constant part m0, A m^2")
    variation_fraction: float = _f(0.5, "relative amplitude f of the slow variation m0_i (1 + f sin(2π t/P + φ_i))",
                                   minimum=0.0)
    variation_period_s: float = _f(1200.0, "period P of the slow variation, s", minimum=0.0,
                                   exclusive_minimum=True)
    panel_Am2: float = _f(0.01, "magnitude of each face's panel dipole at normal incidence, A m^2 (random "
                          "directions) when panel_dipoles_Am2 is empty; 0 switches the panels off", minimum=0.0)
    panel_normals_body: tuple[tuple[float, float, float], ...] = _f(
        ((1.0, 0.0, 0.0), (-1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, -1.0, 0.0)),
        "outward normals of the sun-lit solar-panel faces (normalised), body axes")
    panel_dipoles_Am2: tuple[tuple[float, float, float], ...] = _f(
        (), "explicit dipole of each face at normal incidence, A m^2 (one per normal); [] = random")

    def __post_init__(self):
        if self.panel_dipoles_Am2 and len(self.panel_dipoles_Am2) != len(self.panel_normals_body):
            raise ValueError(f"panel_dipoles_Am2 has {len(self.panel_dipoles_Am2)} vectors, "
                             f"panel_normals_body {len(self.panel_normals_body)}: expected one per face")


@dataclass(frozen=True)
class DisturbanceSpec:
    """Table ``[disturbance]``: a smooth random torque (aerodynamic, solar pressure, anything unmodelled)."""

    enabled: bool = _f(True, "switch")
    sigma_Nm: float = _f(2e-8, "1-sigma of each body component, N m", minimum=0.0)
    correlation_s: float = _f(300.0, "correlation time of the Ornstein-Uhlenbeck process, s (keep it several "
                              "input_step_s)", minimum=0.0, exclusive_minimum=True)


@dataclass(frozen=True)
class FieldErrorSpec:
    """Table ``[field_error]``: the true field minus the IGRF model the estimators use."""

    enabled: bool = _f(True, "switch")
    rms_nT: float = _f(30.0, "RMS of |δB| along the arc (internal and external together), nT", minimum=0.0)
    min_degree: int = _f(5, "lowest degree of the random internal field", minimum=1)
    max_degree: int = _f(13, "highest degree of the random internal field", minimum=1)
    external_fraction: float = _f(0.3, "share of the mean square in the uniform external field", minimum=0.0,
                                  maximum=1.0)
    external_period_s: float = _f(10800.0, "period of the external field's variation, s", minimum=0.0,
                                  exclusive_minimum=True)

    def __post_init__(self):
        if self.max_degree < self.min_degree:
            raise ValueError("max_degree must be >= min_degree")


@dataclass(frozen=True)
class MeasurementSpec:
    """Table ``[measurement]``: what case.toml tells the estimators about the noise."""

    write_sigma: bool = _f(True, "write [measurement] sigma into case.toml (false: estimators estimate it)")
    sigma: float = _f(0.0, "the sigma to write; 0 = sqrt(noise_sigma^2 + 1/12 if rounded), sensor units",
                      minimum=0.0)


@dataclass(frozen=True)
class FlareSpec:
    """Table ``[flare]``: a synthetic solar-flare count rate of the detector (counts.csv)."""

    enabled: bool = _f(False, "switch (needs spacecraft.detector_axis_body)")
    peak_utc: str = _f("2024-02-22T22:34:00Z", "UTC of the flare's peak")
    peak_counts_per_s: float = _f(2000.0, "count rate at the peak, boresight on the Sun, sunlit", minimum=0.0)
    background_counts_per_s: float = _f(20.0, "background count rate", minimum=0.0)
    rise_s: float = _f(180.0, "Gaussian rise: profile exp(-((t - t_peak)/rise_s)^2 / 2) before the peak, s",
                       minimum=0.0, exclusive_minimum=True)
    decay_s: float = _f(900.0, "exponential decay exp(-(t - t_peak)/decay_s) after the peak, s", minimum=0.0,
                        exclusive_minimum=True)
    cadence_s: float = _f(1.0, "integration time of each count, s", minimum=0.001)
    file: str = _f("counts.csv", "file name of the counts in the case folder")

    def __post_init__(self):
        _check_utc("peak_utc", self.peak_utc)


@dataclass(frozen=True)
class DynamicsSpec:
    """Table ``[dynamics]``: the integration of the true motion."""

    gravity_gradient: bool = _f(True, "include the gravity-gradient torque (false only for conservation tests)")
    rtol: float = _f(1e-10, "relative tolerance of DOP853", minimum=0.0, exclusive_minimum=True)
    atol: float = _f(1e-12, "absolute tolerance of DOP853", minimum=0.0, exclusive_minimum=True)
    rhs: str = _f("casadi", "right-hand side: casadi (dynamics.state_derivative as an SX Function, fast) or "
                  "numpy (the same function on arrays)", choices=("casadi", "numpy"))


#: Spec table name -> dataclass (the top-level keys are `RunSpec`).
SPEC_TABLES: dict[str, type] = {
    "orbit": OrbitSpec, "spacecraft": SpacecraftSpec, "initial": InitialSpec, "sensor": SensorSpec,
    "sensing": SensingSpec, "bias_drift": BiasDriftSpec, "dipole": DipoleSpec, "disturbance": DisturbanceSpec,
    "field_error": FieldErrorSpec, "measurement": MeasurementSpec, "flare": FlareSpec, "dynamics": DynamicsSpec,
}


@dataclass(frozen=True)
class Spec:
    """A whole spec: the top-level `RunSpec` and one dataclass per table (defaults when absent)."""

    run: RunSpec = field(default_factory=RunSpec)
    orbit: OrbitSpec = field(default_factory=OrbitSpec)
    spacecraft: SpacecraftSpec = field(default_factory=SpacecraftSpec)
    initial: InitialSpec = field(default_factory=InitialSpec)
    sensor: SensorSpec = field(default_factory=SensorSpec)
    sensing: SensingSpec = field(default_factory=SensingSpec)
    bias_drift: BiasDriftSpec = field(default_factory=BiasDriftSpec)
    dipole: DipoleSpec = field(default_factory=DipoleSpec)
    disturbance: DisturbanceSpec = field(default_factory=DisturbanceSpec)
    field_error: FieldErrorSpec = field(default_factory=FieldErrorSpec)
    measurement: MeasurementSpec = field(default_factory=MeasurementSpec)
    flare: FlareSpec = field(default_factory=FlareSpec)
    dynamics: DynamicsSpec = field(default_factory=DynamicsSpec)

    def replace(self, **tables) -> "Spec":
        """A copy with some tables' fields changed: ``spec.replace(sensor={"jitter_s": 0.01}, run={...})``."""
        new = {name: dataclasses.replace(getattr(self, name), **changes) for name, changes in tables.items()}
        return dataclasses.replace(self, **new)


def _plain(value):
    """TOML datetimes -> ISO strings, so that a spec may write them unquoted."""
    if isinstance(value, _dt.datetime):
        if value.tzinfo is not None:
            value = value.astimezone(_dt.timezone.utc).replace(tzinfo=None)
        return value.isoformat() + "Z"
    return value


def spec_from_dict(raw: dict, path=None, text: str | None = None) -> Spec:
    """Validate a parsed spec (dict of the TOML) into a `Spec`; errors are one-line `SettingsError`s."""
    run_keys = [f.name for f in dataclasses.fields(RunSpec)]
    check_keys(raw, run_keys + list(SPEC_TABLES), path, text, None, error=SettingsError)
    top = {k: _plain(v) for k, v in raw.items() if k not in SPEC_TABLES}
    for k, v in top.items():
        if isinstance(v, dict):
            raise SettingsError(path, f"'{k}' at the top level: expected a value, got a table",
                                find_key_line(text, k))
    tables = {"run": settings_from_table(RunSpec, top, path, text, None)}
    for name, cls in SPEC_TABLES.items():
        t = raw.get(name)
        if t is not None and not isinstance(t, dict):
            raise SettingsError(path, f"'{name}' must be a table [{name}], got {t!r}", find_key_line(text, None, name))
        t = None if t is None else {k: _plain(v) for k, v in t.items()}
        tables[name] = settings_from_table(cls, t, path, text, name)
    spec = Spec(**tables)
    if spec.flare.enabled and not spec.spacecraft.detector_axis_body:
        raise SettingsError(path, "[flare] enabled needs detector_axis_body in [spacecraft]",
                            find_key_line(text, "flare", "enabled"))
    return spec


def load_spec(path: str | Path) -> Spec:
    """Read and validate a spec file (TOML) into a `Spec`."""
    raw, text = read_toml(path, what="spec file")
    return spec_from_dict(raw, Path(path), text)


# --------------------------------------------------------------------------- the orbit: re-epoched elements

#: J2 of SGP4's WGS-72 constants (python-sgp4 ``Satrec.j2``, Hoots & Roehrich 1980), dimensionless.
J2_WGS72 = 0.001082616
#: sqrt(mu / R^3) of WGS-72 in 1/min (python-sgp4 ``Satrec.xke``), with R = 6378.135 km.
XKE_WGS72_PER_MIN = 0.07436691613317342


@dataclass(frozen=True)
class J2Rates:
    """Secular J2 rates of the mean elements, deg/day: node, argument of perigee, mean anomaly (incl. n)."""

    raan_deg_day: float
    argp_deg_day: float
    mean_anomaly_deg_day: float
    mean_motion_brouwer_rev_day: float


def j2_secular_rates(no_kozai_rad_min: float, ecco: float, inclo_rad: float) -> J2Rates:
    """First-order secular J2 rates (Brouwer 1959; Vallado 2013 eq. 9-41) of TLE mean elements.

    The TLE mean motion (Kozai) is first converted to Brouwer's as SGP4
    does (Hoots & Roehrich 1980, Spacetrack Report #3); then with
    ``p = a (1 − e²)`` in Earth radii:
    ``Ω' = −3/2 J2 n cos i / p²``, ``ω' = 3/4 J2 n (5 cos² i − 1) / p²``,
    ``M' = n + 3/4 J2 n sqrt(1 − e²) (3 cos² i − 1) / p²``.
    """
    cosi = math.cos(inclo_rad)
    eta2 = 1.0 - ecco * ecco
    a1 = (XKE_WGS72_PER_MIN / no_kozai_rad_min) ** (2.0 / 3.0)
    d1 = 0.75 * J2_WGS72 * (3.0 * cosi * cosi - 1.0) / eta2 ** 1.5
    del1 = d1 / (a1 * a1)
    ao = a1 * (1.0 - del1 / 3.0 - del1 * del1 - 134.0 / 81.0 * del1 ** 3)
    n = no_kozai_rad_min / (1.0 + d1 / (ao * ao))
    a = (XKE_WGS72_PER_MIN / n) ** (2.0 / 3.0)
    p2 = (a * eta2) ** 2
    per_day = 1440.0 * 180.0 / math.pi
    raan = -1.5 * J2_WGS72 * n * cosi / p2
    argp = 0.75 * J2_WGS72 * n * (5.0 * cosi * cosi - 1.0) / p2
    mean = n + 0.75 * J2_WGS72 * n * math.sqrt(eta2) * (3.0 * cosi * cosi - 1.0) / p2
    return J2Rates(raan * per_day, argp * per_day, mean * per_day, n * 1440.0 / (2.0 * math.pi))


@dataclass(frozen=True)
class ReepochedTle:
    """A TLE moved to another epoch: the lines, the rates used and the elapsed days (new − old epoch)."""

    line1: str
    line2: str
    rates: J2Rates
    dt_days: float
    source_line1: str
    source_line2: str

    def note(self, source_note: str) -> str:
        """Provenance text for case.toml's ``tle_note``."""
        r = self.rates
        return (f"synthetic elements re-epoched by J2 secular rates over {self.dt_days:+.4f} days "
                f"(RAAN {r.raan_deg_day:+.6f} deg/day, argument of perigee {r.argp_deg_day:+.6f} deg/day, "
                f"mean anomaly {r.mean_anomaly_deg_day:.4f} deg/day; mean motion, eccentricity, inclination, "
                f"drag terms kept; drag's along-track drift not applied) from {source_note}")


def _tle_epoch_days(epoch_utc: np.datetime64) -> tuple[int, float]:
    """(two-digit year, day of year with fraction rounded to the TLE's 1e-8 day) of a UTC instant."""
    t = np.datetime64(epoch_utc, "ns")
    year = t.astype("datetime64[Y]")
    days = (t - year.astype("datetime64[ns]")).astype(np.int64) / (DAY_S * 1e9) + 1.0
    return int(year.astype(int) + 1970), round(days, 8)


def reepoch_tle(line1: str, line2: str, epoch_utc) -> ReepochedTle:
    """Move a TLE's mean elements to ``epoch_utc`` by the secular J2 rates of `j2_secular_rates`.

    Mean motion, eccentricity, inclination, B*, n-dot terms, satellite
    number, designator and element number are kept (so the semi-major axis
    is preserved); RAAN, argument of perigee and mean anomaly advance by
    rate x elapsed time (backwards for an earlier epoch), the revolution
    number by the whole revolutions elapsed.  Drag is not applied: the
    along-track phase of the result is synthetic anyway.  The epoch is
    rounded to the TLE's 1e-8 day and the elapsed time taken from the
    rounded epoch.  Returns the new lines with correct checksums.
    """
    src = Satrec.twoline2rv(line1, line2)
    year, days = _tle_epoch_days(parse_utc(epoch_utc) if isinstance(epoch_utc, str) else epoch_utc)
    jan0 = np.datetime64(f"{year}-01-01", "ns")
    epoch_ns = jan0 + np.round((days - 1.0) * DAY_S * 1e9).astype("timedelta64[ns]")
    jd_new = (epoch_ns - np.datetime64("1949-12-31T00:00", "ns")).astype(np.int64) / (DAY_S * 1e9)
    jd_old = src.jdsatepoch + src.jdsatepochF - 2433281.5
    dt_days = jd_new - jd_old
    rates = j2_secular_rates(src.no_kozai, src.ecco, src.inclo)
    two_pi = 2.0 * math.pi
    raan = (src.nodeo + math.radians(rates.raan_deg_day) * dt_days) % two_pi
    argp = (src.argpo + math.radians(rates.argp_deg_day) * dt_days) % two_pi
    m_total = src.mo + math.radians(rates.mean_anomaly_deg_day) * dt_days
    mo = m_total % two_pi
    revs = math.floor(m_total / two_pi)
    new = Satrec()
    new.sgp4init(WGS72, "i", src.satnum, jd_new, src.bstar, src.ndot, src.nddot, src.ecco, argp, src.inclo,
                 mo, src.no_kozai, raan)
    new.classification = src.classification
    new.intldesg = src.intldesg
    new.elnum = src.elnum
    new.ephtype = src.ephtype
    new.revnum = (src.revnum + revs) % 100000
    l1, l2 = export_tle(new)
    return ReepochedTle(l1, l2, rates, float(dt_days), line1, line2)


# --------------------------------------------------------------------------- random processes


#: Named random streams: each defect draws from its own, so switching one off leaves the others unchanged.
_STREAMS = ("initial", "noise", "jitter", "gaps", "outliers", "bias", "dipole", "disturbance", "field", "flare",
            "sensing")


def _rng(seed: int, stream: str) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), _STREAMS.index(stream)]))


def _ou(rng: np.random.Generator, n: int, dt_s: float, tau_s: float, sigma: float, dims: int = 3) -> np.ndarray:
    """Stationary Ornstein-Uhlenbeck samples (n, dims) on a uniform grid, exact discretisation."""
    a = math.exp(-dt_s / tau_s)
    w = rng.standard_normal((n, dims))
    out = np.empty((n, dims))
    out[0] = sigma * w[0]
    s = sigma * math.sqrt(1.0 - a * a)
    for i in range(1, n):
        out[i] = a * out[i - 1] + s * w[i]
    return out


def _lag(x: np.ndarray, dt_s: float, tau_s: float) -> np.ndarray:
    """First-order lag of a sampled signal x (n,) with time constant tau (exact for piecewise-constant input)."""
    a = math.exp(-dt_s / tau_s)
    out = np.empty_like(x)
    out[0] = x[0]
    for i in range(1, len(x)):
        out[i] = a * out[i - 1] + (1.0 - a) * x[i]
    return out


# --------------------------------------------------------------------------- the field error


def _sh_keys(n_min: int, n_max: int) -> list[tuple[int, int]]:
    return [(n, m) for n in range(n_min, n_max + 1) for m in range(n + 1)]


def _internal_field_itrf_nT(r_itrf_km: np.ndarray, keys, g: np.ndarray, h: np.ndarray) -> np.ndarray:
    """Internal potential field of Schmidt semi-normalised Gauss coefficients g, h (J,) at Earth-fixed r (N, 3).

    The synthesis of `smoother.field.igrf_spherical_nT` with other coefficients
    (ppigrf's Legendre functions, reference radius 6371.2 km); returns (N, 3) nT.
    """
    x, y, z = r_itrf_km.T
    r = np.sqrt(x * x + y * y + z * z)
    colat = np.arccos(np.clip(z / r, -1.0, 1.0))
    lon = np.arctan2(y, x)
    p, dp = _ppigrf.get_legendre(np.degrees(colat), keys)
    n = np.array([k[0] for k in keys], dtype=float)[None, :]
    m = np.array([k[1] for k in keys], dtype=float)[None, :]
    ratio = (R_IGRF_KM / r)[:, None] ** (n + 2)
    cm, sm = np.cos(m * lon[:, None]), np.sin(m * lon[:, None])
    gh = g * cm + h * sm
    b_r = np.sum(ratio * (n + 1) * p * gh, axis=1)
    b_th = -np.sum(ratio * dp * gh, axis=1)
    b_ph = -np.sum(ratio * m * p * (h * cm - g * sm), axis=1) / np.sin(colat)
    st, ct, sp, cp = np.sin(colat), np.cos(colat), np.sin(lon), np.cos(lon)
    return np.stack([b_r * st * cp + b_th * ct * cp - b_ph * sp,
                     b_r * st * sp + b_th * ct * sp + b_ph * cp,
                     b_r * ct - b_th * st], axis=1)


@dataclass(frozen=True)
class FieldError:
    """The unmodelled field δB: a random internal field (Earth-fixed) plus a uniform external one (GCRF).

    ``keys``/``g_nT``/``h_nT`` the internal Gauss coefficients (already scaled);
    external ``e0_nT`` (3,) + ``e1_nT`` (3,) sin(2π t / period + ``phase``).
    """

    epoch0: np.datetime64
    keys: tuple
    g_nT: np.ndarray
    h_nT: np.ndarray
    e0_nT: np.ndarray
    e1_nT: np.ndarray
    phase_rad: np.ndarray
    period_s: float

    def gcrf_nT(self, t_s: np.ndarray, r_gcrf_km: np.ndarray) -> np.ndarray:
        """δB (N, 3) nT, GCRF, at times t_s (N,) and positions r (N, 3) km, GCRF."""
        return self._internal(t_s, r_gcrf_km) + self._external(t_s)

    def _internal(self, t_s, r_gcrf_km):
        if not self.keys:
            return np.zeros((len(t_s), 3))
        m = gcrf_to_itrf(add_seconds(self.epoch0, t_s))
        b = _internal_field_itrf_nT(np.einsum("nij,nj->ni", m, r_gcrf_km), self.keys, self.g_nT, self.h_nT)
        return np.einsum("nji,nj->ni", m, b)

    def _external(self, t_s):
        w = 2.0 * math.pi / self.period_s
        return self.e0_nT + self.e1_nT * np.sin(w * np.asarray(t_s)[:, None] + self.phase_rad)


def make_field_error(spec: FieldErrorSpec, epoch0, rng: np.random.Generator, t_s: np.ndarray,
                     r_gcrf_km: np.ndarray) -> FieldError:
    """Draw δB and scale it so that RMS |δB| over the samples (t_s, r) equals ``rms_nT``.

    Internal coefficients have equal power per degree at the mean radius of
    the samples (a flat Lowes-Mauersberger spectrum at the orbit); the
    internal part carries (1 − external_fraction) of the sum of the two
    parts' mean squares; the sum is then scaled to ``rms_nT`` exactly.
    """
    keys = tuple(_sh_keys(spec.min_degree, spec.max_degree))
    r0 = float(np.mean(np.linalg.norm(r_gcrf_km, axis=1)))
    n = np.array([k[0] for k in keys], dtype=float)
    sd = 1.0 / np.sqrt((n + 1.0) * (2.0 * n + 1.0) * (R_IGRF_KM / r0) ** (2.0 * n + 4.0))
    g = rng.standard_normal(len(keys)) * sd
    h = rng.standard_normal(len(keys)) * sd * np.array([k[1] > 0 for k in keys])
    e0, e1 = rng.standard_normal(3), rng.standard_normal(3)
    phase = rng.uniform(0.0, 2.0 * math.pi, 3)
    f = spec.external_fraction if spec.rms_nT > 0 else 0.0
    raw = FieldError(np.datetime64(epoch0, "ns"), keys, g, h, e0, e1, phase, spec.external_period_s)
    rms_int = float(np.sqrt(np.mean(np.sum(raw._internal(t_s, r_gcrf_km) ** 2, axis=1))))
    rms_ext = float(np.sqrt(np.mean(np.sum(raw._external(t_s) ** 2, axis=1))))
    si = math.sqrt(1.0 - f) / rms_int if rms_int > 0 else 0.0
    se = math.sqrt(f) / rms_ext if rms_ext > 0 else 0.0
    unit = FieldError(raw.epoch0, keys, g * si, h * si, e0 * se, e1 * se, phase, spec.external_period_s)
    # the two parts are correlated over a finite arc: scale their sum to the RMS asked for
    total = float(np.sqrt(np.mean(np.sum(unit.gcrf_nT(t_s, r_gcrf_km) ** 2, axis=1))))
    c = spec.rms_nT / total if total > 0 else 0.0
    return FieldError(raw.epoch0, keys, unit.g_nT * c, unit.h_nT * c, unit.e0_nT * c, unit.e1_nT * c, phase,
                      spec.external_period_s)


# --------------------------------------------------------------------------- the dipole law


def _clip01(x):
    return ca.fmin(ca.fmax(x, 0.0), 1.0) if att.is_symbolic(x) else np.clip(x, 0.0, 1.0)


def _pos(x):
    return ca.fmax(x, 0.0) if att.is_symbolic(x) else np.maximum(x, 0.0)


def dipole_body_Am2(q, sun_gcrf, illumination, m_time_Am2, panel_normals: np.ndarray, panel_dipoles: np.ndarray):
    """Residual dipole (A m^2, body): ``m_time + Σ_f d_f max(0, n_f · A(q) s) clip(illumination, 0, 1)``.

    numpy (batch on the last axis) or CasADi.  ``panel_normals`` and
    ``panel_dipoles`` (F, 3) numeric, body axes; ``illumination`` = 1 − eclipse.
    """
    s = att.split(att.rotate(q, sun_gcrf), 3)
    lit = _clip01(illumination)
    m = list(att.split(m_time_Am2, 3))
    for nf, df in zip(panel_normals, panel_dipoles):
        c = _pos(sum(float(nf[i]) * s[i] for i in range(3))) * lit
        m = [m[i] + float(df[i]) * c for i in range(3)]
    return att.join(m)


# --------------------------------------------------------------------------- the result


@dataclass(eq=False)
class SimulationResult:
    """What `simulate` made.  Shapes: N readings (telemetry rows), M flare counts.

    - ``spec`` (seed resolved), ``epoch0`` UTC ``datetime64[ns]`` (the arc start), ``tle`` the TLE used
    - telemetry: ``t_s`` (N,) recorded stamps, s since epoch0; ``axis`` (N,) int 0/1/2; ``value`` (N,)
    - the true sampling instants ``t_true_s`` (N,); the noise-free reading ``value_clean`` (N,) (true field,
      true instant); the injected Gaussian ``noise`` (N,) and ``outlier`` (N,) (0 where none), sensor units:
      ``value = round?(value_clean + noise + outlier)``
    - truth at the recorded stamps: ``q`` (N, 4), ``omega_body_rad_s`` (N, 3), ``bias_nT`` (N, 3),
      ``dipole_Am2`` (N, 3); ``b_true_gcrf_nT`` (N, 3) the true field at the true instants
    - ``counts_t_s`` (M,), ``counts`` (M,) int, or None without a flare
    - ``case`` the case.toml content as a dict; ``stats`` realised numbers and timings (s); ``files`` written
    """

    spec: Spec
    epoch0: np.datetime64
    tle: Tle
    t_s: np.ndarray
    axis: np.ndarray
    value: np.ndarray
    t_true_s: np.ndarray
    value_clean: np.ndarray
    noise: np.ndarray
    outlier: np.ndarray
    q: np.ndarray
    omega_body_rad_s: np.ndarray
    bias_nT: np.ndarray
    dipole_Am2: np.ndarray
    b_true_gcrf_nT: np.ndarray
    counts_t_s: np.ndarray | None
    counts: np.ndarray | None
    case: dict
    stats: dict
    files: dict = field(default_factory=dict)

    def __repr__(self) -> str:
        where = f", files in {Path(next(iter(self.files.values()))).parent}" if self.files else ""
        return (f"SimulationResult({self.spec.run.name!r}, seed {self.spec.run.seed}, {len(self.t_s)} readings, "
                f"{self.stats.get('timings', {}).get('total_s', 0.0):.1f} s{where})")

    @property
    def onehot(self) -> np.ndarray:
        """(N, 3) selector of the sampled axis."""
        out = np.zeros((len(self.axis), 3))
        out[np.arange(len(self.axis)), self.axis] = 1.0
        return out

    @property
    def x(self) -> np.ndarray:
        """True states (N, 7) at the recorded stamps: q then ω (rad/s)."""
        return np.hstack([self.q, self.omega_body_rad_s])


# --------------------------------------------------------------------------- simulation pieces


def _schedule(sensor: SensorSpec, duration_s: float, rng_jit, rng_gaps):
    """Recorded stamps (ms-rounded), axes, true instants and the keep mask of every scheduled sample."""
    n_inst = int(math.floor(duration_s * sensor.rate_hz - 1e-9)) + 1
    base = np.arange(n_inst) / sensor.rate_hz
    if sensor.sampling == "round-robin":
        t = base
        axis = (AXES.index(sensor.first_axis) + np.arange(n_inst)) % 3
    else:
        t = (base[:, None] + sensor.all_axes_spacing_s * np.arange(3)[None, :]).ravel()
        axis = np.tile(np.arange(3), n_inst)
    t_ms = np.round(t * 1000.0).astype(np.int64)
    _, first = np.unique(t_ms, return_index=True)
    if len(first) != len(t_ms):
        raise CaseError(None, f"sampling at {sensor.rate_hz:g} Hz gives repeated millisecond time stamps")
    t_rec = t_ms / 1000.0
    jitter = rng_jit.standard_normal(len(t_rec)) * sensor.jitter_s
    t_true = t_rec + sensor.clock_offset_s + jitter
    keep = t_rec < duration_s
    spans = [tuple(s) for s in sensor.gap_spans_s]
    if sensor.gap_count:
        starts = rng_gaps.uniform(0.0, max(duration_s - sensor.gap_length_s, 0.0), sensor.gap_count)
        spans += [(float(s), float(s) + sensor.gap_length_s) for s in np.sort(starts)]
    for a, b in spans:
        keep &= ~((t_rec >= a) & (t_rec < b))
    return t_rec, axis.astype(np.int8), t_true, keep, spans


def _bias_drift_grid(spec: BiasDriftSpec, rng, grid_s: np.ndarray, illum_grid: np.ndarray, step_s: float):
    """Bias drift (M, 3) nT on the grid, and its realised description."""
    if not spec.enabled:
        return np.zeros((len(grid_s), 3)), {}
    info = {}
    if spec.model == "sinusoids":
        periods = np.exp(rng.uniform(math.log(spec.period_min_s), math.log(spec.period_max_s), (spec.n_terms, 3)))
        phases = rng.uniform(0.0, 2.0 * math.pi, (spec.n_terms, 3))
        amp = spec.amplitude_nT * math.sqrt(2.0 / spec.n_terms)
        drift = amp * np.sum(np.sin(2.0 * math.pi * grid_s[:, None, None] / periods + phases), axis=1)
        info["periods_s"] = periods.tolist()
    else:
        drift = _ou(rng, len(grid_s), step_s, spec.correlation_s, spec.amplitude_nT)
    u = rng.standard_normal(3)
    u /= np.linalg.norm(u)
    lagged = _lag(illum_grid, step_s, spec.thermal_lag_s)
    drift = drift + spec.thermal_nT * (2.0 * lagged - 1.0)[:, None] * u
    info["thermal_direction_body"] = u.tolist()
    return drift, info


def _dipole_setup(spec: DipoleSpec, rng, grid_s: np.ndarray):
    """(m_time on the grid (M, 3), panel normals (F, 3), panel dipoles (F, 3), info)."""
    if not spec.enabled:
        z = np.zeros((0, 3))
        return np.zeros((len(grid_s), 3)), z, z, {}
    m0 = np.asarray(spec.constant_Am2, dtype=float)
    phase = rng.uniform(0.0, 2.0 * math.pi, 3)
    m_time = m0 * (1.0 + spec.variation_fraction * np.sin(2.0 * math.pi * grid_s[:, None] / spec.variation_period_s
                                                         + phase))
    normals = np.asarray(spec.panel_normals_body, dtype=float).reshape(-1, 3)
    normals = normals / np.linalg.norm(normals, axis=1, keepdims=True)
    if spec.panel_dipoles_Am2:
        dipoles = np.asarray(spec.panel_dipoles_Am2, dtype=float).reshape(-1, 3)
    else:
        d = rng.standard_normal((len(normals), 3))
        dipoles = spec.panel_Am2 * d / np.linalg.norm(d, axis=1, keepdims=True)
    if spec.panel_Am2 == 0 and not spec.panel_dipoles_Am2:
        normals, dipoles = np.zeros((0, 3)), np.zeros((0, 3))
    info = {"variation_phase_rad": phase.tolist(), "panel_normals_body": normals.tolist(),
            "panel_dipoles_Am2": dipoles.tolist()}
    return m_time, normals, dipoles, info


def _initial_state(spec: InitialSpec, rng) -> np.ndarray:
    if spec.random:
        q = Rotation.random(random_state=rng).as_quat()
        d = rng.standard_normal(3)
        w = d / np.linalg.norm(d) * rng.uniform(0.0, spec.max_rate_deg_s)
        return np.concatenate([q, np.deg2rad(w)])
    q = np.asarray(spec.q, dtype=float)
    return np.concatenate([q / np.linalg.norm(q), np.deg2rad(np.asarray(spec.omega_deg_s, dtype=float))])


#: Columns of the ODE input vector u: field (GCRF, nT), position (GCRF, km), torque (body, N m),
#: Sun direction (GCRF), illumination (1 - eclipse), time-varying dipole (body, A m^2).
_U = {"b": slice(0, 3), "r": slice(3, 6), "tau": slice(6, 9), "sun": slice(9, 12), "illum": 12, "m": slice(13, 16)}
N_INPUT = 16

#: Scale of the position when gravity gradient is off: the torque falls as |r|^-3, i.e. by 1e-18.
_FAR = 1e6


def _rhs_function(inertia: dyn.Inertia, normals, dipoles, gravity_gradient: bool) -> ca.Function:
    """CasADi ``f(x (7), u (16)) -> x'`` from ``dynamics.state_derivative`` and `dipole_body_Am2`."""
    x = ca.SX.sym("x", dyn.N_STATE)
    u = ca.SX.sym("u", N_INPUT)
    m = dipole_body_Am2(x[:4], u[_U["sun"]], u[_U["illum"]], u[_U["m"]], normals, dipoles)
    r = u[_U["r"]] * (1.0 if gravity_gradient else _FAR)
    xdot = dyn.state_derivative(x, m, u[_U["b"]], r, u[_U["tau"]], inertia)
    return ca.Function("sim_rhs", [x, u], [xdot], ["x", "u"], ["xdot"])


def _rhs_numpy(inertia, normals, dipoles, gravity_gradient: bool):
    def f(x, u):
        m = dipole_body_Am2(x[:4], u[_U["sun"]], u[_U["illum"]], u[_U["m"]], normals, dipoles)
        r = u[_U["r"]] * (1.0 if gravity_gradient else _FAR)
        return dyn.state_derivative(x, m, u[_U["b"]], r, u[_U["tau"]], inertia)
    return f


def _integrate(f_xu, spline: CubicSpline, x0: np.ndarray, t_eval: np.ndarray, chunk_s: float,
               rtol: float, atol: float) -> tuple[np.ndarray, dict]:
    """States (len(t_eval), 7) at sorted unique ``t_eval`` from x0 at t = 0, DOP853 in chunks."""
    states = np.empty((len(t_eval), dyn.N_STATE))
    nfev = 0

    def rhs(t, x):
        return f_xu(x, spline(t))

    def run(t0, t1, x, sel):
        nonlocal nfev
        te = t_eval[sel]
        ends_at = te.size and te[-1] == t1
        te_all = te if ends_at else np.append(te, t1)
        sol = solve_ivp(rhs, (t0, t1), x, method="DOP853", t_eval=te_all, rtol=rtol, atol=atol)
        if not sol.success:
            raise RuntimeError(f"integration failed on [{t0:g}, {t1:g}] s: {sol.message}")
        nfev += sol.nfev
        states[sel] = sol.y[:, : te.size].T
        return sol.y[:, -1]

    at0 = t_eval == 0.0
    states[at0] = x0
    t_hi = float(t_eval.max()) if t_eval.size else 0.0
    x, t0 = x0.copy(), 0.0
    while t0 < t_hi:
        t1 = min(t0 + chunk_s, t_hi)
        x = run(t0, t1, x, np.flatnonzero((t_eval > t0) & (t_eval <= t1)))
        t0 = t1
    if t_eval.size and t_eval.min() < 0.0:  # jitter before the start: integrate backwards
        idx = np.flatnonzero(t_eval < 0.0)[::-1]
        te = t_eval[idx]
        sol = solve_ivp(rhs, (0.0, float(te[-1])), x0, method="DOP853", t_eval=te, rtol=rtol, atol=atol)
        if not sol.success:
            raise RuntimeError(f"backward integration failed: {sol.message}")
        nfev += sol.nfev
        states[idx] = sol.y.T
    return states, {"nfev": int(nfev)}


def _unique_index(t: np.ndarray):
    u, inv = np.unique(t, return_inverse=True)
    return u, inv


def _environment(tle: Tle, epoch0, t_s: np.ndarray) -> Environment:
    """`environment_at` for times in any order (returns rows in the order of t_s)."""
    u, inv = _unique_index(t_s)
    env = environment_at(tle, epoch0, u)
    return Environment(epoch0=env.epoch0, t_s=np.asarray(t_s, dtype=float), r_gcrf_km=env.r_gcrf_km[inv],
                       v_gcrf_km_s=env.v_gcrf_km_s[inv], b_gcrf_nT=env.b_gcrf_nT[inv],
                       sun_gcrf=env.sun_gcrf[inv], eclipse=env.eclipse[inv])


def _flare_profile(t_s: np.ndarray, spec: FlareSpec, t_peak_s: float) -> np.ndarray:
    d = t_s - t_peak_s
    return np.where(d < 0.0, np.exp(-0.5 * (np.minimum(d, 0.0) / spec.rise_s) ** 2),
                    np.exp(-np.maximum(d, 0.0) / spec.decay_s))


def _sigma_for_case(spec: Spec) -> float | None:
    if not spec.measurement.write_sigma:
        return None
    if spec.measurement.sigma > 0:
        return spec.measurement.sigma
    var = spec.sensor.noise_sigma ** 2 + (1.0 / 12.0 if spec.sensor.round_to_counts else 0.0)
    return math.sqrt(var) if var > 0 else None


# --------------------------------------------------------------------------- simulate


def simulate(spec: Spec, out_dir: str | Path | None = None) -> SimulationResult:
    """Integrate the true motion of ``spec``, make the readings, and (with ``out_dir``) write the case.

    Deterministic: every random draw comes from numpy Generators seeded with
    ``spec.run.seed`` (one stream per defect).
    """
    clock = time.perf_counter()
    timings = {}
    run = spec.run
    seed = run.seed
    epoch0 = parse_utc(run.start)
    duration = run.duration_s
    inertia = dyn.Inertia(np.asarray(spec.spacecraft.inertia_kg_m2, dtype=float))

    # orbit
    reep = None
    l1, l2 = spec.orbit.tle
    note = spec.orbit.tle_note
    if spec.orbit.reepoch:
        lead = np.round(spec.orbit.reepoch_lead_s * 1e9).astype("timedelta64[ns]")
        reep = reepoch_tle(l1, l2, np.datetime64(epoch0, "ns") - lead)
        l1, l2 = reep.line1, reep.line2
        note = reep.note(spec.orbit.tle_note)
    tle = parse_tle(l1, l2)
    check_tle_age(tle, epoch0, add_seconds(epoch0, duration))

    # sampling
    sensor = spec.sensor
    t_rec_all, axis_all, t_true_all, keep, gap_spans = _schedule(sensor, duration, _rng(seed, "jitter"),
                                                                 _rng(seed, "gaps"))
    noise_all = _rng(seed, "noise").standard_normal(len(t_rec_all)) * sensor.noise_sigma
    # stamps exactly as a reader of the files gets them back (whole ns / 1e9)
    t_rec = seconds_since(add_seconds(epoch0, t_rec_all[keep]), epoch0)
    axis = axis_all[keep]
    t_true = t_true_all[keep]
    noise = noise_all[keep]
    n = len(t_rec)
    if n == 0:
        raise CaseError(None, "the spec gives no readings (gaps cover the whole arc?)")
    flare = spec.flare
    t_counts = np.arange(0.0, duration, flare.cadence_s) if flare.enabled else np.zeros(0)
    # the count is integrated over its cadence: attitude at the interval's middle
    t_counts_mid = t_counts + 0.5 * flare.cadence_s

    # input grid
    h = run.input_step_s
    t_lo = min(0.0, float(t_true.min()))
    t_hi = max(duration, float(t_true.max()), float(t_counts_mid.max()) if t_counts.size else 0.0)
    grid = np.arange(math.floor(t_lo / h) - 3, math.ceil(t_hi / h) + 4) * h
    tick = time.perf_counter()
    env_grid = environment_at(tle, epoch0, grid)
    timings["environment_grid_s"] = time.perf_counter() - tick

    tick = time.perf_counter()
    fe = None
    db_grid = np.zeros((len(grid), 3))
    if spec.field_error.enabled and spec.field_error.rms_nT > 0:
        in_arc = (grid >= 0.0) & (grid <= duration)
        fe = make_field_error(spec.field_error, epoch0, _rng(seed, "field"), grid[in_arc],
                              env_grid.r_gcrf_km[in_arc])
        db_grid = fe.gcrf_nT(grid, env_grid.r_gcrf_km)
    timings["field_error_grid_s"] = time.perf_counter() - tick

    tau_grid = np.zeros((len(grid), 3))
    if spec.disturbance.enabled and spec.disturbance.sigma_Nm > 0:
        tau_grid = _ou(_rng(seed, "disturbance"), len(grid), h, spec.disturbance.correlation_s,
                       spec.disturbance.sigma_Nm)
    illum_grid = 1.0 - env_grid.eclipse
    m_time_grid, normals, dipoles, dipole_info = _dipole_setup(spec.dipole, _rng(seed, "dipole"), grid)
    drift_grid, drift_info = _bias_drift_grid(spec.bias_drift, _rng(seed, "bias"), grid, illum_grid, h)
    u_grid = np.hstack([env_grid.b_gcrf_nT + db_grid, env_grid.r_gcrf_km, tau_grid, env_grid.sun_gcrf,
                        illum_grid[:, None], m_time_grid])
    spline = CubicSpline(grid, u_grid, axis=0)
    drift_spline = CubicSpline(grid, drift_grid, axis=0)

    # integration
    x0 = _initial_state(spec.initial, _rng(seed, "initial"))
    dspec = spec.dynamics
    if dspec.rhs == "casadi":
        fun = _rhs_function(inertia, normals, dipoles, dspec.gravity_gradient)
        f_xu = lambda x, u: fun(x, u).full().ravel()  # noqa: E731
    else:
        f_xu = _rhs_numpy(inertia, normals, dipoles, dspec.gravity_gradient)
    t_eval, inv = _unique_index(np.concatenate([t_true, t_rec, t_counts_mid]))
    tick = time.perf_counter()
    states, istats = _integrate(f_xu, spline, x0, t_eval, run.chunk_s, dspec.rtol, dspec.atol)
    timings["integration_s"] = time.perf_counter() - tick
    x_true = states[inv[:n]]
    x_rec = states[inv[n:2 * n]]
    x_cnt = states[inv[2 * n:]]

    # readings at the true instants: the environment computed exactly there
    tick = time.perf_counter()
    env_true = _environment(tle, epoch0, t_true)
    b_true = env_true.b_gcrf_nT + (fe.gcrf_nT(t_true, env_true.r_gcrf_km) if fe is not None else 0.0)
    timings["environment_readings_s"] = time.perf_counter() - tick
    onehot = np.zeros((n, 3))
    onehot[np.arange(n), axis] = 1.0
    bias0 = np.asarray(sensor.bias_nT, dtype=float)
    bias_true = bias0 + drift_spline(t_true)
    sensing = spec.sensing.matrix(_rng(seed, "sensing"))
    if sensing is None:
        value_clean = np.asarray(dyn.reading(x_true[:, :4], b_true, onehot, sensor.k, bias_true), dtype=float)
    else:   # axis a's reading k ((1 + g_a) s_a · A B + ΔB[a]): the field along the tilted row, the bias as before
        value_clean = (np.asarray(dyn.reading(x_true[:, :4], b_true, sensing[axis], sensor.k, np.zeros(3)), dtype=float)
                       + sensor.k * bias_true[np.arange(n), axis])
    outlier = np.zeros(n)
    if sensor.outlier_fraction > 0:
        rng_o = _rng(seed, "outliers")
        n_out = int(round(sensor.outlier_fraction * n))
        idx = rng_o.choice(n, size=n_out, replace=False)
        outlier[idx] = rng_o.standard_normal(n_out) * sensor.outlier_sigma
    value = value_clean + noise + outlier
    if sensor.round_to_counts:
        value = np.rint(value)

    # truth at the recorded stamps
    q_rec = np.asarray(att.normalize(x_rec[:, :4]))
    u_rec = spline(t_rec)
    dipole_rec = np.asarray(dipole_body_Am2(q_rec, u_rec[:, _U["sun"]], u_rec[:, _U["illum"]], u_rec[:, _U["m"]],
                                            normals, dipoles), dtype=float)
    bias_rec = bias0 + drift_spline(t_rec)

    # flare counts
    counts = None
    if flare.enabled:
        u_c = spline(t_counts_mid)
        d_body = np.asarray(spec.spacecraft.detector_axis_body, dtype=float)
        d_body = d_body / np.linalg.norm(d_body)
        d_gcrf = np.asarray(att.rotate_inverse(x_cnt[:, :4], np.broadcast_to(d_body, (len(t_counts), 3))))
        cosang = np.einsum("ni,ni->n", d_gcrf, u_c[:, _U["sun"]]) / np.linalg.norm(d_gcrf, axis=1)
        t_peak = float(seconds_since(np.array([parse_utc(flare.peak_utc)]), epoch0)[0])
        rate = flare.background_counts_per_s + flare.peak_counts_per_s * _flare_profile(t_counts_mid, flare, t_peak) \
            * np.maximum(cosang, 0.0) * np.clip(u_c[:, _U["illum"]], 0.0, 1.0)
        counts = _rng(seed, "flare").poisson(rate * flare.cadence_s).astype(np.int64)

    stats = _stats(spec, x_true, x0, dipole_rec, bias_rec - bias0, db_grid, grid, duration, gap_spans, n, outlier,
                   istats, reep, fe)
    stats.update(dipole_info=dipole_info, bias_drift_info=drift_info)
    if sensing is not None:
        norms = np.linalg.norm(sensing, axis=1)
        stats["sensing_info"] = {
            "gains": norms.tolist(),
            "axes_body": (sensing / norms[:, None]).tolist(),
            "tilt_deg": np.rad2deg(np.arccos(np.clip(np.diag(sensing) / norms, -1.0, 1.0))).tolist(),
        }
    case = _case_dict(spec, tle, note, reep, x0, stats, counts is not None)
    timings["total_s"] = time.perf_counter() - clock
    stats["timings"] = timings
    res = SimulationResult(spec=spec, epoch0=np.datetime64(epoch0, "ns"), tle=tle, t_s=t_rec, axis=axis,
                           value=value, t_true_s=t_true, value_clean=value_clean, noise=noise, outlier=outlier,
                           q=q_rec, omega_body_rad_s=x_rec[:, 4:], bias_nT=bias_rec, dipole_Am2=dipole_rec,
                           b_true_gcrf_nT=b_true, counts_t_s=t_counts if counts is not None else None,
                           counts=counts, case=case, stats=stats)
    if out_dir is not None:
        write_case(res, out_dir)
    return res


def _stats(spec, x_true, x0, dipole, drift, db_grid, grid, duration, gaps, n, outlier, istats, reep, fe) -> dict:
    in_arc = (grid >= 0.0) & (grid <= duration)
    mag = np.linalg.norm(dipole, axis=1)
    w = np.rad2deg(np.linalg.norm(x_true[:, 4:], axis=1))
    out = {
        "readings": int(n),
        "initial_q": x0[:4].tolist(),
        "initial_omega_deg_s": np.rad2deg(x0[4:]).tolist(),
        "rate_deg_s_min_max": [float(w.min()), float(w.max())],
        "quaternion_norm_error_max": float(np.abs(np.linalg.norm(x_true[:, :4], axis=1) - 1.0).max()),
        "dipole_Am2_norm_min_mean_max": [float(mag.min()), float(mag.mean()), float(mag.max())],
        "bias_drift_nT_rms_per_axis": np.sqrt(np.mean(drift ** 2, axis=0)).tolist(),
        "bias_drift_nT_peak": float(np.abs(drift).max()),
        "field_error_nT_rms": float(np.sqrt(np.mean(np.sum(db_grid[in_arc] ** 2, axis=1)))),
        "gaps_s": [list(g) for g in gaps],
        "outliers": int(np.count_nonzero(outlier)),
        "nfev": istats["nfev"],
    }
    if reep is not None:
        out["reepoch_days"] = reep.dt_days
    return out


def _case_dict(spec: Spec, tle: Tle, note: str, reep, x0, stats, with_counts: bool) -> dict:
    """The content of case.toml (interface.md keys, then the free-form [truth])."""
    case = {"name": spec.run.name, "telemetry": "telemetry.csv",
            "orbit": {"tle": [tle.line1, tle.line2], "tle_note": note}}
    j = np.asarray(spec.spacecraft.inertia_kg_m2, dtype=float)
    craft = {"inertia_kg_m2": j.tolist()}
    if spec.spacecraft.detector_axis_body:
        d = np.asarray(spec.spacecraft.detector_axis_body, dtype=float)
        craft["detector_axis_body"] = (d / np.linalg.norm(d)).tolist()
    case["spacecraft"] = craft
    sigma = _sigma_for_case(spec)
    if sigma is not None:
        case["measurement"] = {"sigma": sigma}
    if with_counts:
        case["detector"] = {"counts": spec.flare.file}
    truth = {
        "note": "evaluation only: no estimator reads [truth] or truth.csv",
        "generator": "smoother.simulator",
        "seed": spec.run.seed,
        "k": spec.sensor.k,
        "noise_sigma": spec.sensor.noise_sigma,
        "bias_nT": list(spec.sensor.bias_nT),
        "q0": x0[:4].tolist(),
        "omega0_deg_s": np.rad2deg(x0[4:]).tolist(),
        "round_to_counts": spec.sensor.round_to_counts,
        "bias_drift": spec.bias_drift.enabled,
        "dipole": spec.dipole.enabled,
        "disturbance": spec.disturbance.enabled,
        "field_error": spec.field_error.enabled,
        "flare": spec.flare.enabled,
    }
    if reep is not None:
        truth["orbit"] = {"source_tle": [reep.source_line1, reep.source_line2], "reepoch_days": reep.dt_days,
                          "raan_rate_deg_day": reep.rates.raan_deg_day, "argp_rate_deg_day": reep.rates.argp_deg_day,
                          "mean_anomaly_rate_deg_day": reep.rates.mean_anomaly_deg_day}
    realised = {k: v for k, v in stats.items()
                if k not in ("timings", "dipole_info", "bias_drift_info", "sensing_info")}
    truth["realised"] = realised
    for name in ("sensor", "bias_drift", "dipole", "disturbance", "field_error", "flare", "dynamics"):
        truth[name] = _toml_ready(dataclasses.asdict(getattr(spec, name)))
    truth["dipole_realised"] = _toml_ready(stats.get("dipole_info", {}))
    truth["bias_drift_realised"] = _toml_ready(stats.get("bias_drift_info", {}))
    if "sensing_info" in stats:       # only with the defect: without it the case's files are as before
        truth["sensing"] = _toml_ready({**dataclasses.asdict(spec.sensing), **stats["sensing_info"]})
    case["truth"] = truth
    return case


def _toml_ready(obj):
    if isinstance(obj, dict):
        return {k: _toml_ready(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_toml_ready(v) for v in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


# --------------------------------------------------------------------------- writing


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        v = float(v)
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def toml_dumps(data: dict, _prefix: str = "") -> str:
    """Write a dict of plain values, lists and nested dicts as TOML (tables after the values)."""
    lines = []
    for k, v in data.items():
        if isinstance(v, dict):
            continue
        if k == "tle" and isinstance(v, list):  # one TLE line a row, as interface.md shows
            lines.append(f"{k} = [\n" + "".join(f"  {_toml_value(s)},\n" for s in v) + "]")
        else:
            lines.append(f"{k} = {_toml_value(v)}")
    out = "\n".join(lines) + ("\n" if lines else "")
    for k, v in data.items():
        if isinstance(v, dict):
            name = f"{_prefix}{k}"
            out += f"\n[{name}]\n" + toml_dumps(v, name + ".")
    return out


def _write_truth_digits(path, epoch0, t_s, q, omega_body_rad_s, bias_nT, dipole_Am2, digits: int) -> Path:
    data = np.hstack([q, np.rad2deg(omega_body_rad_s), bias_nT, dipole_Am2])
    times = format_utc(add_seconds(epoch0, t_s)).tolist()
    fmt = f"%.{digits}g"
    body = "".join(t + "," + ",".join(fmt % v for v in row) + "\n" for t, row in zip(times, data.tolist()))
    return atomic_write(path, ",".join(TRUTH_HEADER) + "\n" + body)


def write_case(res: SimulationResult, out_dir: str | Path) -> dict:
    """Write case.toml, telemetry.csv, truth.csv (and counts.csv) of a result into ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files = {}
    files["telemetry"] = write_telemetry(out / "telemetry.csv", res.epoch0, res.t_s, res.axis, res.value,
                                         integer=res.spec.sensor.round_to_counts)
    digits = res.spec.run.truth_digits
    args = (res.epoch0, res.t_s, res.q, res.omega_body_rad_s, res.bias_nT, res.dipole_Am2)
    files["truth"] = write_truth(out / "truth.csv", *args) if digits == 0 else \
        _write_truth_digits(out / "truth.csv", *args, digits)
    if res.counts is not None:
        times = format_utc(add_seconds(res.epoch0, res.counts_t_s)).tolist()
        body = "".join(f"{t},{c}\n" for t, c in zip(times, res.counts.tolist()))
        files["counts"] = atomic_write(out / res.spec.flare.file, "time_utc,counts\n" + body)
    header = (f"# Synthetic case made by smoother.simulator (seed {res.spec.run.seed}).\n"
              "# Regenerate with: smoother simulate spec.toml --out <this folder>\n")
    files["case"] = atomic_write(out / "case.toml", header + toml_dumps(res.case))
    res.files = {k: str(v) for k, v in files.items()}
    return res.files


def simulate_spec(spec_path: str | Path, out_dir: str | Path | None, seed: int | None = None) -> SimulationResult:
    """Load a spec, override its seed when given, simulate and write the case into ``out_dir``."""
    spec = load_spec(spec_path)
    if seed is not None:
        if seed < 0:
            raise SettingsError(spec_path, f"'--seed': expected an integer >= 0, got {seed}")
        spec = spec.replace(run={"seed": int(seed)})
    return simulate(spec, out_dir)
