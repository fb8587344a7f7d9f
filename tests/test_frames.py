"""Tests of smoother.frames: GCRF -> TEME and GCRF -> Earth-fixed rotations."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from smoother import frames
from smoother.times import add_seconds, parse_utc

ARCSEC_RAD = np.pi / (180.0 * 3600.0)
one_cm_km = 1.0e-5
two_cm_km = 2.0e-5
two_hundredths_mm_s_km_s = 2.0e-8
one_microarcsec_rad = 1.0e-6 * ARCSEC_RAD
one_mas_rad = 1.0e-3 * ARCSEC_RAD

# Vallado, Crawford, Hujsak & Kelso 2006, "Revisiting Spacetrack Report #3", AIAA 2006-6753,
# worked example (also Vallado 2013, example 3-15 / table 3-6): 2004-04-06 07:51:28.386009 UTC,
# IAU-2006/2000 reduction. UT1 - UTC = -0.4399619 s, x_p = -0.140682", y_p = 0.333309".
VALLADO_T = "2004-04-06T07:51:28.386009Z"
VALLADO_UT1_MINUS_UTC_S = -0.4399619
VALLADO_R_TEME_KM = np.array([5094.18016210, 6127.64465950, 6380.34453270])
VALLADO_V_TEME_KM_S = np.array([-4.7461314870, 0.7858180410, 5.5319312880])
VALLADO_R_GCRF_KM = np.array([5102.50895290, 6123.01139910, 6378.13693380])
VALLADO_V_GCRF_KM_S = np.array([-4.7432201610, 0.7905364950, 5.5337557240])
VALLADO_R_ITRF_KM = np.array([-1033.4793830, 7901.2952754, 6380.3565958])
VALLADO_POLAR_MOTION_RAD = np.hypot(-0.140682, 0.333309) * ARCSEC_RAD


def rotation_angle_rad(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle of the rotation a @ b.T, (N,), from its skew part (accurate for tiny angles)."""
    e = np.einsum("nij,nkj->nik", a, b)
    w = 0.5 * np.stack([e[:, 2, 1] - e[:, 1, 2], e[:, 0, 2] - e[:, 2, 0], e[:, 1, 0] - e[:, 0, 1]], axis=1)
    return np.arcsin(np.clip(np.linalg.norm(w, axis=1), 0.0, 1.0))


def test_teme_to_gcrf_matches_vallado_2006_example():
    m = frames.gcrf_to_teme(parse_utc(VALLADO_T))[0]
    # Vallado's values include the celestial-pole offsets (dpsi = -0.052", deps = -0.004"),
    # which frames neglects: ~0.05" * 10,000 km = 2.5 mm, so 2 cm is a generous physical bound.
    np.testing.assert_allclose(m.T @ VALLADO_R_TEME_KM, VALLADO_R_GCRF_KM, rtol=0, atol=two_cm_km)
    np.testing.assert_allclose(m.T @ VALLADO_V_TEME_KM_S, VALLADO_V_GCRF_KM_S, rtol=0, atol=two_hundredths_mm_s_km_s)


def test_gcrf_to_itrf_matches_vallado_within_polar_motion():
    # Feed UT1 as the time (the module takes UT1 = UTC); what is left is polar motion.
    t_ut1 = add_seconds(parse_utc(VALLADO_T), np.array([VALLADO_UT1_MINUS_UTC_S]))
    r_itrf_km = frames.gcrf_to_itrf(t_ut1)[0] @ VALLADO_R_GCRF_KM
    polar_motion_km = VALLADO_POLAR_MOTION_RAD * np.linalg.norm(VALLADO_R_GCRF_KM)  # 17.9 m
    error_km = np.linalg.norm(r_itrf_km - VALLADO_R_ITRF_KM)
    assert error_km < polar_motion_km + 1e-3
    # ... and not UT1 = UTC: that costs 0.44 s of Earth rotation, ~0.26 km here.
    r_utc_km = frames.gcrf_to_itrf(parse_utc(VALLADO_T))[0] @ VALLADO_R_GCRF_KM
    assert 0.2 < np.linalg.norm(r_utc_km - VALLADO_R_ITRF_KM) < 0.3


def test_rotation_on_flare_day_is_a_third_of_a_degree():
    # toolchain-notes.md: TEME -> GCRF is a 0.337 deg rotation on 2024-02-22 (precession since J2000).
    m = frames.gcrf_to_teme(parse_utc("2024-02-22T22:25:00Z"))
    angle_deg = np.degrees(np.arccos((np.trace(m[0]) - 1.0) / 2.0))
    assert angle_deg == pytest.approx(0.337, abs=0.001)


def test_interpolated_matches_direct_erfa():
    rng = np.random.default_rng(20240222)
    for day in ("2024-02-22", "2016-12-31", "2026-06-01"):  # 2016-12-31 spans a leap second
        t = add_seconds(parse_utc(day + "T00:00:00Z"), np.sort(rng.uniform(0.0, 1.5 * 86400.0, 300)))
        err = rotation_angle_rad(frames.gcrf_to_teme(t), frames.gcrf_to_teme_direct(t))
        assert err.max() < one_microarcsec_rad * 0.1  # measured 2e-8 arcsec


def test_teme_agrees_with_skyfield():
    skyfield_sgp4lib = pytest.importorskip("skyfield.sgp4lib")
    from skyfield.api import load

    ts = load.timescale(builtin=True)
    t_utc = add_seconds(parse_utc("2024-02-22T22:25:00Z"), np.array([0.0, 3600.0, 86400.0 * 30]))
    seconds = t_utc.astype("datetime64[ns]").astype(np.int64) * 1e-9
    sky_t = ts.utc(1970, 1, 1, 0, 0, seconds)
    # skyfield: TEME.rotation_at(t) maps GCRS -> TEME; its UT1 comes from its bundled IERS table,
    # which moves only the TEME -> ITRS part, not this one.
    r_sky = np.moveaxis(skyfield_sgp4lib.TEME.rotation_at(sky_t), -1, 0)
    err = rotation_angle_rad(frames.gcrf_to_teme(t_utc), r_sky)
    assert err.max() < one_mas_rad


def test_itrf_is_teme_turned_by_gmst():
    t = add_seconds(parse_utc("2024-02-22T22:25:00Z"), np.arange(0.0, 7200.0, 600.0))
    expected = frames.rot_z(frames.gmst82_rad(t)) @ frames.gcrf_to_teme(t)
    np.testing.assert_allclose(frames.gcrf_to_itrf(t), expected, atol=1e-15)
    # The Earth turns once a sidereal day (86164.0905 s, IERS): after it, the frame is back within 1 arcsec.
    t2 = add_seconds(parse_utc("2024-02-22T22:25:00Z"), np.array([0.0, 86164.0905]))
    m = frames.gcrf_to_itrf(t2)
    assert rotation_angle_rad(m[:1], m[1:])[0] < ARCSEC_RAD


@settings(max_examples=30, deadline=None)
@given(st.floats(min_value=-8.0e8, max_value=1.8e8), st.integers(min_value=1, max_value=5))
def test_rotations_are_proper_orthonormal(offset_s, n):
    t = add_seconds(parse_utc("2010-01-01T00:00:00Z"), offset_s + 17.3 * np.arange(n))
    for m in (frames.gcrf_to_teme(t), frames.gcrf_to_itrf(t)):
        assert m.shape == (n, 3, 3)
        np.testing.assert_allclose(m @ np.swapaxes(m, 1, 2), np.broadcast_to(np.eye(3), m.shape), atol=1e-14)
        np.testing.assert_allclose(np.linalg.det(m), 1.0, atol=1e-14)
