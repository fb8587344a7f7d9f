"""Tests of smoother.field: IGRF-14 against published test values, a second implementation, and frames."""

from __future__ import annotations

import datetime as dt
from pathlib import Path

import numpy as np
import pytest

from smoother import field, frames
from smoother.times import add_seconds, parse_utc

DATA = Path(__file__).parent / "data"
three_tenths_nT = 0.3
one_nT = 1.0
two_tenths_nT = 0.2
tiny_nT = 1e-6

#: WGS-84 semi-major axis, km, and first eccentricity squared (NIMA TR8350.2), for the geodetic test.
WGS84_A_KM = 6378.137
WGS84_E2 = 6.69437999014e-3


def decimal_year_to_utc(year: np.ndarray) -> np.ndarray:
    """UTC ``datetime64[ns]`` of decimal years (fraction of that calendar year's length)."""
    whole = np.floor(year).astype(int)
    start = (whole - 1970).astype("datetime64[Y]").astype("datetime64[ns]")
    length_ns = ((whole - 1969).astype("datetime64[Y]").astype("datetime64[ns]") - start).astype(np.int64)
    return start + np.round((year - whole) * length_ns).astype("timedelta64[ns]")


def geodetic_to_itrf_km(lat_deg, lon_deg, h_km):
    """Earth-fixed position and local (north, east, down) unit vectors of a WGS-84 geodetic point."""
    lat, lon = np.radians(lat_deg), np.radians(lon_deg)
    n_km = WGS84_A_KM / np.sqrt(1.0 - WGS84_E2 * np.sin(lat) ** 2)
    r = np.array([
        (n_km + h_km) * np.cos(lat) * np.cos(lon),
        (n_km + h_km) * np.cos(lat) * np.sin(lon),
        (n_km * (1.0 - WGS84_E2) + h_km) * np.sin(lat),
    ])
    north = np.array([-np.sin(lat) * np.cos(lon), -np.sin(lat) * np.sin(lon), np.cos(lat)])
    east = np.array([-np.sin(lon), np.cos(lon), 0.0])
    down = -np.array([np.cos(lat) * np.cos(lon), np.cos(lat) * np.sin(lon), np.sin(lat)])
    return r, north, east, down


def test_published_igrf14_geocentric_values():
    # tests/data/igrf14_test_geocentric.txt: values of the IAGA Fortran igrf14syn (see its header).
    # igrf14syn interpolates linearly in decimal year, ppigrf (and this module) in time: up to
    # ~0.16 nT apart; SatelliteToolbox's own test uses 0.3 nT.
    d = np.loadtxt(DATA / "igrf14_test_geocentric.txt")
    d = d[d[:, 0] <= 2030.0]
    assert len(d) > 50
    b_radial, b_south, b_east = field.igrf_spherical_nT(decimal_year_to_utc(d[:, 0]), d[:, 1], d[:, 2], d[:, 3])
    np.testing.assert_allclose(-b_south, d[:, 4], rtol=0, atol=three_tenths_nT)
    np.testing.assert_allclose(b_east, d[:, 5], rtol=0, atol=three_tenths_nT)
    np.testing.assert_allclose(-b_radial, d[:, 6], rtol=0, atol=three_tenths_nT)


def test_agrees_with_pyigrf14_at_many_points():
    calculate = pytest.importorskip("pyIGRF14.calculate")
    rng = np.random.default_rng(14)
    n = 60
    year = rng.uniform(1990.0, 2029.9, n)
    r_km = rng.uniform(6500.0, 7500.0, n)
    colat_deg = rng.uniform(1.0, 179.0, n)
    lon_deg = rng.uniform(-180.0, 180.0, n)
    b_radial, b_south, b_east = field.igrf_spherical_nT(decimal_year_to_utc(year), r_km, colat_deg, lon_deg)
    for i in range(n):
        # itype 2: geocentric input (radius km, latitude) and geocentric (north, east, down) output.
        x, y, z, _ = calculate.igrf12syn(year[i], 2, r_km[i], 90.0 - colat_deg[i], lon_deg[i])
        np.testing.assert_allclose([-b_south[i], b_east[i], -b_radial[i]], [x, y, z], rtol=0, atol=one_nT)


def test_equals_ppigrf_diagonal():
    ppigrf = pytest.importorskip("ppigrf")
    t = add_seconds(parse_utc("2024-02-22T22:25:00Z"), np.array([0.0, 3.7e7, -2.0e8]))
    r_km, colat_deg, lon_deg = np.array([6900.0, 6371.2, 7200.0]), np.array([12.0, 95.0, 170.0]), np.array([5.0, -120.0, 60.0])
    ours = field.igrf_spherical_nT(t, r_km, colat_deg, lon_deg)
    dates = [dt.datetime(1970, 1, 1) + dt.timedelta(microseconds=int(x) // 1000) for x in t.astype(np.int64)]
    theirs = ppigrf.igrf_gc(r_km, colat_deg, lon_deg, dates)
    for a, b in zip(ours, theirs):
        np.testing.assert_allclose(a, np.diagonal(b), rtol=0, atol=tiny_nT)


def test_toolchain_check_value_bergen():
    # toolchain-notes.md: "60.39 N, 5.32 E", h = 0, 2024-02-22, computed by ppigrf and pyigrf14:
    # X 14990.2, Y 617.7, Z 49140.7 nT (given to 0.1 nT). The point is ppigrf's example point
    # 60.39299 N, 5.32415 E (Bergen) rounded in the notes: at 60.39 N, 5.32 E the field differs by 1.4 nT.
    r, north, east, down = geodetic_to_itrf_km(60.39299, 5.32415, 0.0)
    b = field.igrf_itrf_nT(np.array(["2024-02-22T00:00:00"], "datetime64[ns]"), r[None, :])[0]
    np.testing.assert_allclose([b @ north, b @ east, b @ down], [14990.2, 617.7, 49140.7], rtol=0, atol=two_tenths_nT)


def test_gcrf_field_is_the_itrf_field_rotated():
    rng = np.random.default_rng(7)
    t = add_seconds(parse_utc("2024-02-22T22:25:00Z"), np.sort(rng.uniform(0.0, 86400.0, 500)))
    r_gcrf_km = rng.normal(size=(500, 3))
    r_gcrf_km *= rng.uniform(6600.0, 7300.0, (500, 1)) / np.linalg.norm(r_gcrf_km, axis=1, keepdims=True)
    b_gcrf = field.igrf_gcrf_nT(t, r_gcrf_km)
    m = frames.gcrf_to_itrf(t)
    r_itrf_km = np.einsum("nij,nj->ni", m, r_gcrf_km)
    b_itrf = field.igrf_itrf_nT(t, r_itrf_km)
    np.testing.assert_allclose(np.linalg.norm(b_gcrf, axis=1), np.linalg.norm(b_itrf, axis=1), rtol=1e-12)
    np.testing.assert_allclose(np.einsum("nij,nj->ni", m, b_gcrf), b_itrf, rtol=0, atol=tiny_nT)
    # Physics: a dipole-like field of 18,000-52,000 nT at 200-900 km altitude.
    f = np.linalg.norm(b_gcrf, axis=1)
    assert f.min() > 15000.0 and f.max() < 60000.0


def test_chunking_does_not_change_results(monkeypatch):
    rng = np.random.default_rng(3)
    t = add_seconds(parse_utc("2024-02-22T22:25:00Z"), np.arange(50.0))
    r_km = 7000.0 * rng.normal(size=(50, 3)) / 1.8
    whole = field.igrf_itrf_nT(t, r_km)
    monkeypatch.setattr(field, "CHUNK_POINTS", 7)
    np.testing.assert_array_equal(field.igrf_itrf_nT(t, r_km), whole)


def test_outside_igrf14_years_raises():
    with pytest.raises(ValueError, match=r"IGRF-14 covers 1900-01-01T00:00:00.000Z .. 2030-01-01T00:00:00.000Z"):
        field.igrf_itrf_nT(np.array(["2031-01-01"], "datetime64[ns]"), np.array([[7000.0, 0.0, 0.0]]))
    with pytest.raises(ValueError, match=r"expected r_gcrf_km of shape \(1, 3\)"):
        field.igrf_gcrf_nT(np.array(["2024-01-01"], "datetime64[ns]"), np.zeros((2, 3)))
