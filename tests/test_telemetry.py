"""Telemetry and truth files: every bad-input kind gives a one-line CaseError at the right line."""

from __future__ import annotations


import numpy as np
import pytest

from smoother.errors import CaseError
from smoother.telemetry import (
    TRUTH_HEADER,
    Telemetry,
    read_telemetry,
    read_truth,
    write_telemetry,
    write_truth,
)
from smoother.times import format_utc

EPOCH = np.datetime64("2024-02-22T22:25:00", "ns")
GOOD = (
    "time_utc,axis,value\n"
    "2024-02-22T22:25:00.000Z,x,-1057\n"
    "2024-02-22T22:25:01.000Z,y,-412\n"
    "2024-02-22T22:25:02.000Z,z,-966\n"
)


def write(tmp_path, text: str | bytes, name: str = "telemetry.csv"):
    p = tmp_path / name
    if isinstance(text, bytes):
        p.write_bytes(text)
    else:
        p.write_text(text, newline="")
    return p


def error_of(path) -> CaseError:
    with pytest.raises(CaseError) as info:
        read_telemetry(path)
    err = info.value
    assert "\n" not in str(err)
    assert str(path) in str(err)
    return err


def test_reads_the_interface_example(tmp_path):
    tel = read_telemetry(write(tmp_path, GOOD))
    assert tel.epoch0 == EPOCH
    np.testing.assert_array_equal(tel.t_s, [0.0, 1.0, 2.0])
    np.testing.assert_array_equal(tel.axis, [0, 1, 2])
    assert tel.axis.dtype == np.int8
    np.testing.assert_array_equal(tel.value, [-1057, -412, -966])
    np.testing.assert_array_equal(tel.line, [2, 3, 4])
    np.testing.assert_array_equal(tel.onehot(), np.eye(3))


def test_crlf_extra_columns_upper_case_axis_and_blank_trailing_lines(tmp_path):
    text = ("time_utc,axis,value,temperature_C\r\n"
            "2024-02-22T22:25:00.000Z,X,-1057,20.1\r\n"
            "2024-02-22T22:25:01.000Z,y,-412.5,20.2\r\n"
            "\r\n\r\n")
    tel = read_telemetry(write(tmp_path, text))
    np.testing.assert_array_equal(tel.axis, [0, 1])
    np.testing.assert_array_equal(tel.value, [-1057, -412.5])


def test_quoted_fields_are_read_as_csv(tmp_path):
    # A CSV library's or a spreadsheet's quoting ("x", a quoted time, a quoted comma in a trailing column).
    text = ('"time_utc","axis","value","note"\n'
            '"2024-02-22T22:25:00.000Z","x",-1057,"a, b"\n'
            '2024-02-22T22:25:01.000Z, "Y", "-412",plain\n')
    tel = read_telemetry(write(tmp_path, text))
    np.testing.assert_array_equal(tel.t_s, [0.0, 1.0])
    np.testing.assert_array_equal(tel.axis, [0, 1])
    np.testing.assert_array_equal(tel.value, [-1057, -412])


def test_quoted_bad_axis_names_its_line(tmp_path):
    err = error_of(write(tmp_path, 'time_utc,axis,value\n2024-02-22T22:25:00.000Z,"w",1\n'))
    assert err.line == 2 and "unknown axis 'w'" in err.problem


def test_missing_file(tmp_path):
    err = error_of(tmp_path / "nope.csv")
    assert "not found" in err.problem and err.line is None


def test_empty_file(tmp_path):
    err = error_of(write(tmp_path, ""))
    assert "empty" in err.problem and "time_utc,axis,value" in err.problem


def test_header_only(tmp_path):
    err = error_of(write(tmp_path, "time_utc,axis,value\n"))
    assert err.line == 1 and "no data rows" in err.problem


def test_wrong_header_shows_expected_and_got(tmp_path):
    err = error_of(write(tmp_path, GOOD.replace("time_utc,axis,value", "time,axis,value")))
    assert err.line == 1
    assert "expected 'time_utc,axis,value'" in err.problem and "got 'time,axis,value'" in err.problem


def test_too_few_columns(tmp_path):
    err = error_of(write(tmp_path, GOOD.replace("2024-02-22T22:25:01.000Z,y,-412", "2024-02-22T22:25:01.000Z,y")))
    assert err.line == 3 and "too few columns" in err.problem


def test_blank_line_between_rows(tmp_path):
    err = error_of(write(tmp_path, GOOD.replace("-412\n", "-412\n\n")))
    assert err.line == 4 and "blank line" in err.problem


def test_bad_time(tmp_path):
    err = error_of(write(tmp_path, GOOD.replace("2024-02-22T22:25:01.000Z", "2024-02-22 25h")))
    assert err.line == 3 and "2024-02-22 25h" in err.problem


def test_impossible_time(tmp_path):
    err = error_of(write(tmp_path, GOOD.replace("2024-02-22T22:25:02.000Z", "2024-02-30T22:25:02.000Z")))
    assert err.line == 4


@pytest.mark.parametrize("bad", ["nan", "inf", "-Infinity"])
def test_non_finite_value(tmp_path, bad):
    err = error_of(write(tmp_path, GOOD.replace("-412", bad)))
    assert err.line == 3 and "finite" in err.problem


def test_non_numeric_value(tmp_path):
    err = error_of(write(tmp_path, GOOD.replace("-966", "12a")))
    assert err.line == 4 and "'12a'" in err.problem and "number" in err.problem


def test_unknown_axis(tmp_path):
    err = error_of(write(tmp_path, GOOD.replace(",y,", ",w,")))
    assert err.line == 3 and "'w'" in err.problem and "x, y or z" in err.problem


def test_unsorted_times(tmp_path):
    err = error_of(write(tmp_path, GOOD.replace("22:25:02.000Z", "22:24:59.000Z")))
    assert err.line == 4 and "increasing" in err.problem


def test_duplicate_times(tmp_path):
    err = error_of(write(tmp_path, GOOD.replace("22:25:02.000Z", "22:25:01.000Z")))
    assert err.line == 4 and "duplicate" in err.problem and "line 3" in err.problem


def test_not_utf8(tmp_path):
    err = error_of(write(tmp_path, GOOD.encode() + b"\xff\xfe,x,1\n"))
    assert err.line == 5


def test_select_rebases_on_the_arc_start(tmp_path):
    tel = read_telemetry(write(tmp_path, GOOD))
    arc = tel.select("2024-02-22T22:25:00.500Z", "2024-02-22T22:25:02Z")
    assert arc.epoch0 == np.datetime64("2024-02-22T22:25:00.500", "ns")
    np.testing.assert_allclose(arc.t_s, [0.5, 1.5])
    np.testing.assert_array_equal(arc.line, [3, 4])
    same = tel.select(None, "2024-02-22T22:25:01Z")
    assert same.epoch0 == tel.epoch0 and len(same) == 2
    with pytest.raises(CaseError, match="no readings in the arc"):
        tel.select("2024-02-23T00:00:00Z", None)


def test_gaps_and_counts():
    t = np.array([0.0, 1, 2, 3, 10, 11, 12, 40])
    tel = Telemetry(None, EPOCH, t, (np.arange(8) % 3).astype(np.int8), np.zeros(8), np.zeros(8, int))
    assert tel.gaps() == (2, 28.0)
    assert tel.counts_per_axis() == (3, 3, 2)


def test_86400_rows_round_trip_exactly(tmp_path):
    n = 86_400
    rng = np.random.default_rng(7)
    t_s = np.arange(n, dtype=float)
    t_s[1000:] += 37.0  # a gap
    t_s += 0.125
    axis = (np.arange(n) % 3).astype(np.int8)
    counts = rng.integers(-3000, 3000, n)
    p = tmp_path / "counts.csv"
    write_telemetry(p, EPOCH, t_s, axis, counts, integer=True)
    tel = read_telemetry(p)
    assert tel.epoch0 == EPOCH + np.timedelta64(125, "ms")
    np.testing.assert_array_equal(tel.t_s, t_s - 0.125)
    np.testing.assert_array_equal(tel.axis, axis)
    np.testing.assert_array_equal(tel.value, counts)
    # floats: the shortest repr reads back bit for bit
    values = rng.normal(0.0, 1000.0, n)
    write_telemetry(tmp_path / "floats.csv", EPOCH, t_s, "xyz" * (n // 3), values)
    back = read_telemetry(tmp_path / "floats.csv")
    np.testing.assert_array_equal(back.value, values)
    np.testing.assert_array_equal(format_utc(back.t_utc), format_utc(EPOCH + (t_s * 1e9).astype("timedelta64[ns]")))


def test_write_telemetry_format(tmp_path):
    p = write_telemetry(tmp_path / "t.csv", EPOCH, [0.0, 1.0], [0, 2], [-1057.4, 3.6], integer=True)
    assert p.read_text() == "time_utc,axis,value\n2024-02-22T22:25:00.000Z,x,-1057\n2024-02-22T22:25:01.000Z,z,4\n"
    assert [f.name for f in tmp_path.iterdir()] == ["t.csv"]  # no temporary left behind
    with pytest.raises(ValueError):
        write_telemetry(tmp_path / "t.csv", EPOCH, [0.0], [0], [np.nan])


def test_truth_round_trip(tmp_path):
    n = 50
    rng = np.random.default_rng(3)
    t_s = np.arange(n) * 1.0
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w = rng.normal(size=(n, 3)) * 0.01
    bias = rng.normal(size=(n, 3)) * 100
    dipole = np.array([1e-3, -2e-3, 5e-4])  # a constant broadcasts
    p = write_truth(tmp_path / "truth.csv", EPOCH, t_s, q, w, bias, dipole)
    assert p.read_text().splitlines()[0] == ",".join(TRUTH_HEADER)
    assert TRUTH_HEADER[5] == "wx_dps"
    tr = read_truth(p)
    assert tr.epoch0 == EPOCH
    np.testing.assert_array_equal(tr.t_s, t_s)
    np.testing.assert_array_equal(tr.q, q)
    np.testing.assert_allclose(tr.omega_body_rad_s, w, rtol=1e-15, atol=0)
    np.testing.assert_array_equal(tr.bias_nT, bias)
    np.testing.assert_array_equal(tr.dipole_Am2, np.broadcast_to(dipole, (n, 3)))
    later = read_truth(p, epoch0=EPOCH - np.timedelta64(10, "s"))
    np.testing.assert_array_equal(later.t_s, t_s + 10.0)


def test_truth_wrong_header(tmp_path):
    p = write(tmp_path, "time_utc,q1,q2,q3,q4\n", "truth.csv")
    with pytest.raises(CaseError, match="wrong header") as info:
        read_truth(p)
    assert info.value.line == 1
