"""Tests of smoother.orbit: TLE validation, TLE age, SGP4 in TEME and GCRF."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from smoother import frames, orbit
from smoother.errors import TleError
from smoother.times import add_seconds, parse_utc

DATA = Path(__file__).parent / "data"
one_mm_km = 1.0e-6
one_um_s_km_s = 1.0e-9

# SITRO-AIS-6 (NORAD 57192), same launch as Avion-Kaluga-650 (avion-kaluga-650.md).
L1 = "1 57192U 23091AC  24061.87562790  .00006122  00000-0  41742-3 0  9998"
L2 = "2 57192  97.6293 115.0895 0019494 125.2711 235.0344 15.06449074 37334"
FLARE = parse_utc("2024-02-22T22:25:00Z")


def with_checksum(line: str) -> str:
    return line[:68] + str(orbit.tle_checksum(line))


def read_verification():
    """Satellites of tests/data/sgp4_verification.txt: {satnum: (line1, line2, rows (K, 7))}."""
    sats, current = {}, None
    for text in (DATA / "sgp4_verification.txt").read_text().splitlines():
        if text.startswith("#") or not text.strip():
            continue
        if text.startswith("SAT "):
            current = text.split()[1]
            sats[current] = ([], [])
        elif text.startswith("TLE "):
            sats[current][0].append(text[4:])
        else:
            sats[current][1].append([float(x) for x in text.split()])
    return {k: (lines[0], lines[1], np.array(rows)) for k, (lines, rows) in sats.items()}


def test_parse_proxy_tle():
    tle = orbit.parse_tle(L1, L2)
    assert tle.satnum == 57192
    # epoch 24061.87562790: 2024 day 61 (1 March) + 0.87562790 d = 21:00:54.25056
    assert tle.epoch_utc == np.datetime64("2024-03-01T21:00:54.250560", "ns")
    assert tle == orbit.parse_tle(L1 + "\n", L2 + "  ")  # trailing blanks do not matter
    assert "satrec" not in repr(tle)


@pytest.mark.parametrize("satnum", ["00005", "06251", "28057"])
def test_sgp4_against_vallado_verification_vectors(satnum):
    # Vallado et al. 2006 (AIAA 2006-6753) tcppver.out; printed to 1e-8 km and 1e-9 km/s.
    line1, line2, rows = read_verification()[satnum]
    tle = orbit.parse_tle(line1, line2)
    t = tle.epoch_utc + np.round(rows[:, 0] * 60e9).astype("timedelta64[ns]")
    r_teme_km, v_teme_km_s = orbit.propagate_teme(tle, t)
    np.testing.assert_allclose(r_teme_km, rows[:, 1:4], rtol=0, atol=one_mm_km)
    np.testing.assert_allclose(v_teme_km_s, rows[:, 4:7], rtol=0, atol=one_um_s_km_s)


def test_propagate_gcrf_is_teme_rotated():
    tle = orbit.parse_tle(L1, L2)
    t = add_seconds(FLARE, np.arange(0.0, 6000.0, 60.0))
    r_gcrf_km, v_gcrf_km_s = orbit.propagate_gcrf(tle, t)
    r_teme_km, v_teme_km_s = orbit.propagate_teme(tle, t)
    m = frames.gcrf_to_teme(t)
    np.testing.assert_allclose(np.einsum("nij,nj->ni", m, r_gcrf_km), r_teme_km, atol=1e-9)
    np.testing.assert_allclose(np.einsum("nij,nj->ni", m, v_gcrf_km_s), v_teme_km_s, atol=1e-12)
    # Physics: ~547 km altitude, ~7.6 km/s, orbit normal at i = 97.63 deg to the TEME equator and
    # within the 0.34-deg TEME/GCRF rotation of it in GCRF.
    assert np.all(np.abs(np.linalg.norm(r_gcrf_km, axis=1) - 6925.0) < 30.0)
    assert np.all(np.abs(np.linalg.norm(v_gcrf_km_s, axis=1) - 7.59) < 0.05)
    h = np.cross(r_gcrf_km, v_gcrf_km_s)
    inclination_deg = np.degrees(np.arccos(h[:, 2] / np.linalg.norm(h, axis=1)))
    assert np.all(np.abs(inclination_deg - 97.63) < 0.4)


def test_sgp4_error_names_first_bad_epoch():
    # The proxy TLE with 100 times its drag term (B* 0.41742e-1): SGP4 reports decay (error 6)
    # within 60 days (measured: |r| 6693 km at 30 d, error at 60 d).
    draggy = with_checksum(L1[:54] + "41742-1" + L1[61:])
    tle = orbit.parse_tle(draggy, L2)
    t = tle.epoch_utc + np.array([0, 30, 60, 70], dtype="timedelta64[D]")
    with pytest.raises(TleError, match=r"SGP4 failed for satellite 57192 at 2024-04-30T21:00:54.250Z "
                                       r"\(epoch 2 of 4, 2 bad\): mrt is less than 1.0"):
        orbit.propagate_gcrf(tle, t)


def test_bad_checksum_names_expected_and_found():
    bad = L2[:68] + "7"
    with pytest.raises(TleError) as info:
        orbit.parse_tle(L1, bad, path="case.toml", line=12)
    assert str(info.value) == "case.toml:13: TLE line 2 checksum: expected 4, the line ends in 7"
    assert info.value.line == 13


def test_wrong_length():
    with pytest.raises(TleError, match=r"^case.toml:5: TLE line 1 length: expected 69 characters, got 68$"):
        orbit.parse_tle(L1[:-1], L2, path="case.toml", line=5)


def test_mismatched_satellite_numbers():
    other = with_checksum(L2[:2] + "57193" + L2[7:])
    with pytest.raises(TleError, match=r"satellite numbers differ: line 1 has '57192', line 2 has '57193'"):
        orbit.parse_tle(L1, other)


def test_line_order():
    with pytest.raises(TleError, match=r"wrong order: expected line 1 first"):
        orbit.parse_tle(L2, L1, path="x.tle", line=1)
    with pytest.raises(TleError, match=r"TLE line 2: expected it to start with '2 ', it starts with '3 '"):
        orbit.parse_tle(L1, "3" + L2[1:])


def test_layout_error_shows_column():
    broken = with_checksum(L2[:11] + "," + L2[12:])  # inclination "97,6293"
    with pytest.raises(TleError, match=r"TLE line 2 column 12: expected '.', found ','"):
        orbit.parse_tle(L1, broken)


def test_elements_sgp4_rejects():
    zero_mean_motion = with_checksum(L2[:52] + "00.00000000" + L2[63:])
    with pytest.raises(TleError, match=r"not accepted by SGP4.*nm is less than zero"):
        orbit.parse_tle(L1, zero_mean_motion)


def test_tle_age():
    tle = orbit.parse_tle(L1, L2)
    t = tle.epoch_utc + np.array([-2, 1], dtype="timedelta64[D]")
    assert orbit.tle_age_days(tle, t) == pytest.approx(2.0, abs=1e-12)
    epoch = tle.epoch_utc
    assert orbit.check_tle_age(tle, epoch - np.timedelta64(1, "D"), epoch) is None
    # The flare arc is 7.9 days before the proxy's epoch: a warning.
    warning = orbit.check_tle_age(tle, FLARE, FLARE + np.timedelta64(3600, "s"))
    assert "7.9 days" in warning and "3 days" in warning
    with pytest.raises(TleError, match=r"^c.toml: TLE epoch .* is 40.0 days .* at most 30 days \(warning beyond 3\)"):
        orbit.check_tle_age(tle, epoch + np.timedelta64(40, "D"), epoch + np.timedelta64(40, "D"), path="c.toml")
    assert orbit.check_tle_age(tle, FLARE, FLARE, warn_days=10.0) is None
