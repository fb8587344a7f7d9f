"""smoother: attitude reconstruction of a small satellite from single-axis magnetometer telemetry.

A case (``case.toml`` + ``telemetry.csv``, see interface.md) is read into a
`Case` and a `Telemetry`; estimators produce an `Estimate`, which
`smoother.outputs` writes as ``attitude.csv``, ``params.json`` and a CCSDS
AEM.  Conventions (UTC, GCRF, body axes, scalar-last quaternion body from
GCRF) are written once in `smoother.attitude`.

This package namespace re-exports the light, data-level names only; the
estimators (CasADi, SGP4, IGRF) live in their modules and are imported where
they are used, so ``import smoother`` stays fast.
"""

__version__ = "0.1.0"

from .case import Case, check_keys, check_value, load_case, read_toml, settings_from_table
from .errors import CaseError, SettingsError, SmootherError, SolverError, TleError
from .fileio import atomic_write
from .outputs import (
    AttitudeTrack,
    params_dict,
    read_attitude_csv,
    write_aem,
    write_attitude_csv,
    write_params_json,
)
from .results import Estimate, ParameterSeries
from .settings import TABLES, EkfSettings, SeedSettings, SmootherSettings, WindowSettings
from .telemetry import Telemetry, Truth, read_telemetry, read_truth, write_telemetry, write_truth
from .times import format_utc, parse_utc

__all__ = [
    "__version__",
    # errors
    "SmootherError", "CaseError", "SettingsError", "TleError", "SolverError",
    # a case and its files
    "Case", "load_case", "read_toml", "check_keys", "check_value", "settings_from_table",
    "Telemetry", "read_telemetry", "write_telemetry", "Truth", "read_truth", "write_truth",
    # settings and results
    "TABLES", "SmootherSettings", "SeedSettings", "EkfSettings", "WindowSettings",
    "Estimate", "ParameterSeries",
    # outputs
    "write_attitude_csv", "read_attitude_csv", "AttitudeTrack", "params_dict", "write_params_json", "write_aem",
    "atomic_write",
    # time
    "parse_utc", "format_utc",
]
