"""Tests of smoother.sun: the Sun's position against the Astronomical Almanac's formula, and the shadow."""

from __future__ import annotations

import erfa
import numpy as np
import pytest

from smoother import sun
from smoother.constants import AU_KM, R_EARTH_KM, R_SUN_KM
from smoother.times import add_seconds, julian_date_tt, julian_date_utc, parse_utc

#: Stated precision of the Astronomical Almanac's low-precision solar coordinates (1950-2050), deg.
AA_PRECISION_DEG = 0.01
#: Annual aberration (constant of aberration 20.49552 arcsec, IAU 1976): in the AA formula, not in sun.py.
ABERRATION_DEG = 20.49552 / 3600.0
#: Precision of the AA formula for the distance (three terms of a series in the anomaly), AU.
AA_DISTANCE_AU = 2e-4
one_cm_km = 1e-5


def almanac_sun(t_utc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit vector (mean equator and equinox of date) and distance (AU) of the Sun.

    The Astronomical Almanac's "low-precision formulas for the Sun's coordinates"
    (section C, e.g. AA 2024 p. C5), n days from J2000.0.
    """
    jd1, jd2 = julian_date_utc(t_utc)
    n = jd1 + jd2 - 2451545.0
    mean_longitude = np.radians(280.460 + 0.9856474 * n)
    g = np.radians(357.528 + 0.9856003 * n)
    ecliptic_longitude = mean_longitude + np.radians(1.915) * np.sin(g) + np.radians(0.020) * np.sin(2 * g)
    obliquity = np.radians(23.439 - 0.0000004 * n)
    direction = np.stack(
        [
            np.cos(ecliptic_longitude),
            np.cos(obliquity) * np.sin(ecliptic_longitude),
            np.sin(obliquity) * np.sin(ecliptic_longitude),
        ],
        axis=1,
    )
    distance_au = 1.00014 - 0.01671 * np.cos(g) - 0.00014 * np.cos(2 * g)
    return direction, distance_au


def test_sun_against_astronomical_almanac_formula():
    rng = np.random.default_rng(2024)
    t = add_seconds(parse_utc("2000-01-01T12:00:00Z"), rng.uniform(0.0, 26 * 365.25 * 86400.0, 300))
    s_gcrf_km = sun.sun_position_gcrf_km(t)
    # The AA formula is in the mean equator and equinox of date: precess GCRF there
    # (erfa.bp06: frame bias and IAU 2006 precession); without it they differ by up to 0.4 deg.
    _, _, bias_precession = erfa.bp06(*julian_date_tt(t))
    s_mod_km = np.einsum("nij,nj->ni", bias_precession, s_gcrf_km)
    u = s_mod_km / np.linalg.norm(s_mod_km, axis=1, keepdims=True)
    expected, distance_au = almanac_sun(t)
    angle_deg = np.degrees(np.arccos(np.clip(np.sum(u * expected, axis=1), -1.0, 1.0)))
    assert angle_deg.max() < AA_PRECISION_DEG + ABERRATION_DEG  # measured 0.011 deg
    np.testing.assert_allclose(np.linalg.norm(s_gcrf_km, axis=1) / AU_KM, distance_au, rtol=0, atol=AA_DISTANCE_AU)


def test_direction_is_unit_and_interpolation_matches_epv00():
    rng = np.random.default_rng(5)
    t = add_seconds(parse_utc("2024-02-22T00:00:00Z"), np.sort(rng.uniform(0.0, 3 * 86400.0, 400)))
    np.testing.assert_allclose(np.linalg.norm(sun.sun_direction_gcrf(t), axis=1), 1.0, atol=1e-15)
    np.testing.assert_allclose(sun.sun_position_gcrf_km(t), sun.sun_position_direct_gcrf_km(t), rtol=0, atol=one_cm_km)
    # Sparse epochs years apart take only their own nodes.
    far = np.array(["1990-01-01", "2024-06-01T13:17"], "datetime64[ns]")
    np.testing.assert_allclose(sun.sun_position_gcrf_km(far), sun.sun_position_direct_gcrf_km(far), atol=one_cm_km)


def test_perihelion_distance():
    # Perihelion 2024 January 3 00:39 UT at 0.9833 AU (Astronomical Almanac 2024 / USNO "Earth's seasons").
    s = sun.sun_position_gcrf_km(np.array(["2024-01-03T00:39"], "datetime64[ns]"))
    assert np.linalg.norm(s) / AU_KM == pytest.approx(0.98331, abs=2e-5)


SUN_KM = np.array([AU_KM, 0.0, 0.0])


def test_umbra_sunlit_and_penumbra():
    r_km = np.array([
        [-7000.0, 0.0, 0.0],  # behind the Earth on the anti-Sun line
        [7000.0, 0.0, 0.0],  # between the Earth and the Sun
        [0.0, 7000.0, 0.0],  # beside the Earth
    ])
    fraction = sun.eclipse_fraction(r_km, SUN_KM)
    np.testing.assert_array_equal(fraction, [1.0, 0.0, 0.0])
    np.testing.assert_array_equal(sun.in_eclipse(r_km, SUN_KM), [True, False, False])


def test_penumbra_is_graded_and_half_at_the_limb():
    # Walk across the shadow edge at x = -7000 km: the fraction rises monotonically from 0 to 1
    # over the penumbra, whose width is ~ 2 * 7000 km * R_SUN/AU ~ 65 km.
    y_km = np.linspace(R_EARTH_KM - 100.0, R_EARTH_KM + 100.0, 2001)[::-1]
    r_km = np.stack([np.full_like(y_km, -7000.0), y_km, np.zeros_like(y_km)], axis=1)
    fraction = sun.eclipse_fraction(r_km, SUN_KM)
    assert fraction[0] == 0.0 and fraction[-1] == 1.0
    assert np.all(np.diff(fraction) >= 0.0)
    partial = (fraction > 0.0) & (fraction < 1.0)
    width_km = np.ptp(y_km[partial])
    expected_width_km = 2 * 7000.0 * R_SUN_KM / AU_KM  # cones' half-angle difference, small-angle
    assert width_km == pytest.approx(expected_width_km, rel=0.05)
    # With the Sun's centre on the Earth's limb, half of the Sun's disk is hidden (the limb's
    # curvature over a 0.27-deg disk shifts that by < 1 %).
    d_km = 7000.0
    b = np.arcsin(R_EARTH_KM / d_km)  # apparent radius of the Earth seen from the satellite
    r = np.array([[d_km, 0.0, 0.0]])
    to_sun = np.array([-np.cos(b), np.sin(b), 0.0])  # at angle b from the Earth's centre
    assert sun.eclipse_fraction(r, r[0] + AU_KM * to_sun)[0] == pytest.approx(0.5, abs=0.01)


def test_annular_beyond_the_umbra_cone():
    # The umbra ends ~1.38 million km behind the Earth (R_E * AU / (R_SUN - R_E)); beyond it the
    # Earth covers only (b/a)^2 of the Sun's disk.
    apex_km = R_EARTH_KM * AU_KM / (R_SUN_KM - R_EARTH_KM)
    r_km = np.array([[-0.9 * apex_km, 0.0, 0.0], [-2.0 * apex_km, 0.0, 0.0]])
    fraction = sun.eclipse_fraction(r_km, SUN_KM)
    assert fraction[0] == 1.0
    a = np.arcsin(R_SUN_KM / (AU_KM + 2.0 * apex_km))
    b = np.arcsin(R_EARTH_KM / (2.0 * apex_km))
    assert fraction[1] == pytest.approx((b / a) ** 2, rel=1e-12)
    assert 0.2 < fraction[1] < 0.3
