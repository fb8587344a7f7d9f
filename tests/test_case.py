"""case.toml: a good case loads with defaults; every mistake is one line naming the file and line."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pytest

from smoother.case import (
    Case,
    check_keys,
    check_value,
    find_key_line,
    load_case,
    read_toml,
    settings_from_table,
    unit_of_key,
)
from smoother.errors import CaseError, SettingsError, TleError
from smoother.settings import TABLES, SmootherSettings

# A TLE made for these tests with sgp4.exporter.export_tle from elements set
# with Satrec.sgp4init (epoch 2024-02-22T12:00Z, 97.5 deg, 15.2 rev/day);
# its checksums are valid.
TLE1 = "1 99999U 23001A   24053.50000000  .00000000  00000-0  28000-3 0  9993"
TLE2 = "2 99999  97.5000  45.0000 0012000  90.0000 120.0000 15.20000000 12340"

CASE = f'''name = "test-case"
telemetry = "telemetry.csv"

[orbit]
tle = [
  "{TLE1}",
  "{TLE2}",
]

[spacecraft]
inertia_kg_m2 = [0.119, 0.084, 0.050]
'''

TELEMETRY = ("time_utc,axis,value\n" + "".join(
    f"2024-02-22T22:25:{i:02d}.000Z,{'xyz'[i % 3]},{100 + i}\n" for i in range(30)))


def make_case(tmp_path, text: str = CASE, telemetry: str = TELEMETRY):
    (tmp_path / "telemetry.csv").write_text(telemetry)
    p = tmp_path / "case.toml"
    p.write_text(text)
    return p


def line_of(text: str, needle: str) -> int:
    """1-based line of the first line containing ``needle``."""
    return next(i for i, s in enumerate(text.splitlines(), start=1) if needle in s)


def case_error(p, cls=CaseError) -> CaseError:
    with pytest.raises(cls) as info:
        load_case(p)
    err = info.value
    assert "\n" not in str(err)
    assert str(err).startswith(str(p))
    return err


# --------------------------------------------------------------------------- good cases

def test_minimal_case_loads_with_every_default(tmp_path):
    p = make_case(tmp_path)
    case = load_case(p)
    assert isinstance(case, Case)
    assert case.name == "test-case" and case.path == p
    assert case.telemetry_path == tmp_path / "telemetry.csv"
    np.testing.assert_array_equal(case.inertia_kg_m2, np.diag([0.119, 0.084, 0.050]))
    assert case.detector_axis_body is None and case.sigma is None
    assert case.arc_start is None and case.arc_stop is None and case.counts_path is None
    assert set(case.settings) == set(TABLES)
    for name, cls in TABLES.items():
        assert case.settings[name] == cls()
    assert case.truth == {}
    assert case.tle.epoch_utc == np.datetime64("2024-02-22T12:00:00", "ns")
    assert len(case.load_telemetry()) == 30
    assert load_case(tmp_path).name == "test-case"  # the folder works too


def test_full_case(tmp_path):
    (tmp_path / "counts.csv").write_text("time_utc,counts\n")
    text = CASE.replace('[0.119, 0.084, 0.050]', '[[0.119, 0.001, 0.0], [0.001, 0.084, 0.0], [0.0, 0.0, 0.050]]') + '''
detector_axis_body = [0.0, 0.0, 2.0]

[measurement]
sigma = 1

[arc]
start = "2024-02-22T22:25:05Z"
stop = 2024-02-22T22:25:20Z

[detector]
counts = "counts.csv"

[smoother]
shooting_interval_s = 10
dipole = "linear"
max_iter = 50

[truth]
k = 0.0431
anything = { goes = "here" }
'''
    text = text.replace('tle = [', 'tle_note = "made for the tests"\ntle = [')
    case = load_case(make_case(tmp_path, text))
    assert case.inertia_kg_m2[0, 1] == 0.001
    np.testing.assert_array_equal(case.detector_axis_body, [0.0, 0.0, 1.0])
    assert case.sigma == 1.0 and isinstance(case.sigma, float)
    assert case.arc_start == np.datetime64("2024-02-22T22:25:05", "ns")
    assert case.arc_stop == np.datetime64("2024-02-22T22:25:20", "ns")
    assert case.counts_path == tmp_path / "counts.csv"
    s = case.settings["smoother"]
    assert s.shooting_interval_s == 10.0 and isinstance(s.shooting_interval_s, float)
    assert s.dipole == "linear" and s.max_iter == 50
    assert case.truth["anything"] == {"goes": "here"}
    assert case.tle_note == "made for the tests"
    tel = case.load_telemetry()
    assert tel.epoch0 == case.arc_start and len(tel) == 16 and tel.t_s[0] == 0.0


# --------------------------------------------------------------------------- bad cases

def test_missing_case_file(tmp_path):
    err = case_error(tmp_path / "case.toml")
    assert "not found" in err.problem


def test_toml_syntax_error_names_the_line(tmp_path):
    text = CASE.replace("[spacecraft]", "[spacecraft]\nmass_kg 3.0")
    err = case_error(make_case(tmp_path, text))
    assert err.line == line_of(text, "mass_kg 3.0")
    assert "TOML syntax error" in err.problem


def test_case_file_not_utf8_names_the_line_of_the_bad_byte(tmp_path):
    p = make_case(tmp_path)
    p.write_bytes(CASE.replace('"test-case"', '"test-case"\n# caf\xe9').encode("latin-1"))
    err = case_error(p)
    assert err.line == 2 and "not UTF-8" in err.problem


def test_missing_required_key(tmp_path):
    err = case_error(make_case(tmp_path, CASE.replace('name = "test-case"\n', "")))
    assert "missing required key 'name'" in err.problem
    text = CASE.replace("inertia_kg_m2 = [0.119, 0.084, 0.050]", "")
    err = case_error(make_case(tmp_path, text))
    assert "'inertia_kg_m2'" in err.problem and err.line == line_of(text, "[spacecraft]")
    err = case_error(make_case(tmp_path, CASE.split("[orbit]")[0] + "[spacecraft]\ninertia_kg_m2 = [1, 1, 1]\n"))
    assert "[orbit]" in err.problem


def test_unknown_top_level_key_suggests(tmp_path):
    text = CASE.replace('telemetry = "telemetry.csv"', 'telemetry = "telemetry.csv"\ntelemtry_note = "x"')
    err = case_error(make_case(tmp_path, text))
    assert "unknown key 'telemtry_note' at the top level" in err.problem
    assert err.line == line_of(text, "telemtry_note")


def test_unknown_table_suggests(tmp_path):
    text = CASE + "\n[smoothr]\ndipole = 'none'\n"
    err = case_error(make_case(tmp_path, text))
    assert "unknown table 'smoothr'" in err.problem and "did you mean 'smoother'?" in err.problem
    assert err.line == line_of(text, "[smoothr]")


def test_unknown_key_in_a_settings_table_suggests(tmp_path):
    text = CASE + "\n[smoother]\ndipole = 'none'\nshooting_intervl_s = 20\n"
    err = case_error(make_case(tmp_path, text), SettingsError)
    assert err.problem == ("unknown key 'shooting_intervl_s' in [smoother]; "
                           "did you mean 'shooting_interval_s'?")
    assert err.line == line_of(text, "shooting_intervl_s")


def test_unknown_key_in_spacecraft(tmp_path):
    text = CASE + "detector_axis = [0, 0, 1]\n"
    err = case_error(make_case(tmp_path, text))
    assert "in [spacecraft]; did you mean 'detector_axis_body'?" in err.problem
    assert err.line == line_of(text, "detector_axis =")


@pytest.mark.parametrize("value, expected", [
    ('"fast"', "expected a number, got the string 'fast'"),
    ("true", "expected a number, got a boolean"),
    ('"20"', "without quotes"),
])
def test_wrong_type(tmp_path, value, expected):
    text = CASE + f"\n[smoother]\nshooting_interval_s = {value}\n"
    err = case_error(make_case(tmp_path, text), SettingsError)
    assert expected in err.problem and "'shooting_interval_s'" in err.problem
    assert err.line == line_of(text, "shooting_interval_s")


def test_float_for_an_integer_field(tmp_path):
    text = CASE + "\n[smoother]\nmax_iter = 20.5\n"
    err = case_error(make_case(tmp_path, text), SettingsError)
    assert "expected an integer, got 20.5" in err.problem


def test_out_of_range_value(tmp_path):
    text = CASE + "\n[seed]\npopulation = 3\n"
    err = case_error(make_case(tmp_path, text), SettingsError)
    assert "'population' in [seed]: expected a value >= 10, got 3" in err.problem
    assert err.line == line_of(text, "population")
    text = CASE + "\n[smoother]\nshooting_interval_s = 0\n"
    err = case_error(make_case(tmp_path, text), SettingsError)
    assert "expected a value > 0" in err.problem


def test_value_not_among_the_choices(tmp_path):
    text = CASE + "\n[smoother]\ndipole = 'linearr'\n"
    err = case_error(make_case(tmp_path, text), SettingsError)
    assert "expected one of 'auto', 'none', 'constant', 'linear'" in err.problem
    assert "did you mean 'linear'?" in err.problem


def test_unit_in_a_string(tmp_path):
    text = CASE + '\n[smoother]\nshooting_interval_s = "20 s"\n'
    err = case_error(make_case(tmp_path, text), SettingsError)
    assert "unit is in the key name (s)" in err.problem
    assert "write shooting_interval_s = 20" in err.problem
    assert err.line == line_of(text, "shooting_interval_s")
    text = CASE.replace("[0.119, 0.084, 0.050]", '["0.119 kg m2", 0.084, 0.050]')
    err = case_error(make_case(tmp_path, text))
    assert "unit is in the key name (kg m^2)" in err.problem


def test_arc_start_not_before_stop(tmp_path):
    text = CASE + '\n[arc]\nstart = "2024-02-22T23:00:00Z"\nstop = "2024-02-22T22:00:00Z"\n'
    err = case_error(make_case(tmp_path, text))
    assert "must be before stop" in err.problem and err.line == line_of(text, "stop =")
    text = CASE + '\n[arc]\nstart = "2024-02-22T23:00:00Z"\nstop = "2024-02-22T23:00:00Z"\n'
    assert "must be before stop" in case_error(make_case(tmp_path, text)).problem


def test_bad_arc_time(tmp_path):
    text = CASE + '\n[arc]\nstart = "yesterday"\n'
    err = case_error(make_case(tmp_path, text))
    assert "'start' in [arc]" in err.problem and "yesterday" in err.problem and err.line == line_of(text, "start")


def test_arc_outside_the_telemetry(tmp_path):
    text = CASE + '\n[arc]\nstart = "2024-02-23T00:00:00Z"\n'
    case = load_case(make_case(tmp_path, text))
    with pytest.raises(CaseError, match="no readings in the arc") as info:
        case.load_telemetry()
    assert info.value.path == case.path and info.value.line == line_of(text, "[arc]")


def test_an_arc_too_short_for_its_unknowns(tmp_path):
    """Fewer than ``min_per_axis`` readings of an axis (`pipeline.build_arc` asks for the calibration's
    `MIN_AXIS_READINGS`): refused naming the file, or the case's [arc] when it made the arc that short."""
    case = load_case(make_case(tmp_path))
    assert case.load_telemetry(min_per_axis=10).counts_per_axis() == (10, 10, 10)
    text = CASE + '\n[arc]\nstop = "2024-02-22T22:25:20Z"\n'                  # 21 readings: 7 of x
    case = load_case(make_case(tmp_path, text))
    assert case.load_telemetry().counts_per_axis() == (7, 7, 7)
    with pytest.raises(CaseError, match="holds 7 readings of x, 7 of y and 7 of z: at least 8") as info:
        case.load_telemetry(min_per_axis=8)
    assert info.value.path == case.path and info.value.line == line_of(text, "[arc]")
    short = "".join(TELEMETRY.splitlines(keepends=True)[:13])                  # 12 readings
    case = load_case(make_case(tmp_path, CASE, short))
    with pytest.raises(CaseError, match="holds 4 readings of x") as info:
        case.load_telemetry(min_per_axis=8)
    assert info.value.path == case.telemetry_path and "\n" not in str(info.value)


@pytest.mark.parametrize("inertia, expected", [
    ("[0.1, -0.2, 0.3]", "not positive definite"),
    ("[0.1, 0.1, 0.0]", "not positive definite"),
    ("[0.1, 0.1, 0.3]", "triangle inequality"),
    ("[[0.1, 0.01, 0], [0.0, 0.1, 0], [0, 0, 0.1]]", "not symmetric"),
    ("[0.1, 0.2]", "expected 3 principal moments"),
    ("[0.1, true, 0.1]", "got a boolean"),
])
def test_unphysical_inertia(tmp_path, inertia, expected):
    text = CASE.replace("[0.119, 0.084, 0.050]", inertia)
    err = case_error(make_case(tmp_path, text))
    assert expected in err.problem and err.line == line_of(text, "inertia_kg_m2")


def test_zero_detector_axis(tmp_path):
    text = CASE + "detector_axis_body = [0, 0, 0]\n"
    err = case_error(make_case(tmp_path, text))
    assert "non-zero" in err.problem and err.line == line_of(text, "detector_axis_body")


def test_bad_sigma(tmp_path):
    text = CASE + "\n[measurement]\nsigma = -1.0\n"
    err = case_error(make_case(tmp_path, text))
    assert "'sigma' in [measurement]: expected a value > 0" in err.problem and err.line == line_of(text, "sigma")


def test_missing_telemetry_file(tmp_path):
    text = CASE.replace('"telemetry.csv"', '"elsewhere.csv"')
    err = case_error(make_case(tmp_path, text))
    assert "telemetry file 'elsewhere.csv' not found" in err.problem and err.line == 2


def test_tle_not_two_strings(tmp_path):
    text = CASE.replace(f'  "{TLE2}",\n', "")
    err = case_error(make_case(tmp_path, text))
    assert "list of the 2 TLE lines" in err.problem and err.line == line_of(text, "tle = [")


def test_tle_checksum_error_names_its_line(tmp_path):
    bad2 = TLE2[:-1] + "9"
    text = CASE.replace(TLE2, bad2)
    err = case_error(make_case(tmp_path, text), TleError)
    assert "checksum" in err.problem and err.line == line_of(text, bad2)


def test_truth_is_not_validated(tmp_path):
    case = load_case(make_case(tmp_path, CASE + "\n[truth]\nk = 'whatever'\nnested = {a = [1, 2]}\n"))
    assert case.truth["k"] == "whatever"


# --------------------------------------------------------------------------- the generic pieces

@dataclass(frozen=True)
class _Spec:
    duration_s: float = field(default=3600.0, metadata={"doc": "length, s", "minimum": 0.0,
                                                        "exclusive_minimum": True})
    noise: bool = field(default=False, metadata={"doc": "add noise"})
    dipole_Am2: tuple[float, float, float] = field(default=(0.0, 0.0, 0.0), metadata={"doc": "dipole, A m^2"})
    fraction: float = field(default=0.5, metadata={"doc": "a fraction", "minimum": 0.0, "maximum": 1.0})
    label: str | None = field(default=None, metadata={"doc": "optional"})


def test_settings_from_table_is_generic(tmp_path):
    text = "[spec]\nduration_s = 60\nnoise = true\ndipole_Am2 = [0.01, 0, -0.02]\nlabel = 'x'\n"
    p = tmp_path / "spec.toml"
    p.write_text(text)
    data, text = read_toml(p)
    spec = settings_from_table(_Spec, data["spec"], p, text, "spec")
    assert spec == _Spec(60.0, True, (0.01, 0.0, -0.02), 0.5, "x")
    with pytest.raises(SettingsError, match=r"expected a list of 3 values, got 2") as info:
        settings_from_table(_Spec, {"dipole_Am2": [1.0, 2.0]}, p, text, "spec")
    assert info.value.line == 4
    with pytest.raises(SettingsError, match=r"expected a value <= 1, got 2.0"):
        settings_from_table(_Spec, {"fraction": 2.0}, p, None, "spec")
    with pytest.raises(SettingsError, match=r"expected true or false"):
        settings_from_table(_Spec, {"noise": 1}, p, None, "spec")
    assert settings_from_table(SmootherSettings, None, p) == SmootherSettings()


def test_check_value_and_keys():
    assert check_value("n", 3, int) == 3
    assert check_value("x", 3, float) == 3.0 and isinstance(check_value("x", 3, float), float)
    with pytest.raises(ValueError, match="got nan"):
        check_value("x", float("nan"), float)
    with pytest.raises(CaseError, match="did you mean 'alpha'"):
        check_keys({"alpah": 1}, ["alpha", "beta"], "f.toml")
    with pytest.raises(CaseError, match="known keys: alpha, beta"):
        check_keys({"zzz": 1}, ["alpha", "beta"], "f.toml")


def test_find_key_line():
    text = 'a = 1\n[t]\nb = 2\n[u]\nb = 3\n[v.w]\nc = 4\n'
    assert find_key_line(text, None, "a") == 1
    assert find_key_line(text, "t", "b") == 3
    assert find_key_line(text, "u", "b") == 5
    assert find_key_line(text, "u") == 4
    assert find_key_line(text, "v.w", "c") == 7
    assert find_key_line(text, "u", "zz") == 4  # not found: the table's header
    assert find_key_line("smoother.dipole = 'x'\n", "smoother", "dipole") == 1


def test_unit_of_key():
    assert unit_of_key("shooting_interval_s") == "s"
    assert unit_of_key("max_rate_deg_s") == "deg/s"
    assert unit_of_key("sigma_dipole_Am2") == "A m^2"
    assert unit_of_key("sigma_bias_nT") == "nT"
    assert unit_of_key("robust") is None


def test_the_spacecrafts_panel_normals_serve_both_estimators_unless_one_sets_its_own(tmp_path):
    text = CASE + 'panel_normals_body = [[0.0, 0.0, 2.0], [0.0, 0.0, -1.0]]\n\n[ekf]\npanel_normals_body = [[1.0, 0.0, 0.0]]\n'
    case = load_case(make_case(tmp_path, text))
    assert case.settings["smoother"].panel_normals_body == ((0.0, 0.0, 2.0), (0.0, 0.0, -1.0))
    assert case.settings["ekf"].panel_normals_body == ((1.0, 0.0, 0.0),)
    # without them each table keeps its default
    plain = load_case(make_case(tmp_path, CASE))
    assert plain.settings["smoother"].panel_normals_body == plain.settings["ekf"].panel_normals_body
    assert len(plain.settings["smoother"].panel_normals_body) == 6


@pytest.mark.parametrize("value, expected", [
    ("[[0.0, 0.0, 0.0]]", "non-zero panel normals"),
    ("[[1.0, 0.0]]", "panel_normals_body"),
    ('"z"', "panel_normals_body"),
])
def test_bad_panel_normals_in_spacecraft_name_the_line(tmp_path, value, expected):
    text = CASE + f"panel_normals_body = {value}\n"
    p = make_case(tmp_path, text)
    err = case_error(p, (CaseError, SettingsError))
    assert expected in str(err) and err.line == line_of(text, "panel_normals_body"), str(err)
    assert "[spacecraft]" in str(err)
