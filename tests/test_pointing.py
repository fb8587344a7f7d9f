"""Detector pointing: geometry by hand, sigmas against Monte Carlo, the count fit on synthetic counts, reading counts."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from smoother import attitude as att
from smoother.errors import CaseError
from smoother.pointing import (
    POINTING_HEADER,
    fit_counts,
    pointing,
    pointing_from_quaternions,
    pointing_sigmas_deg,
    read_counts,
    read_pointing_csv,
    write_pointing_csv,
)
from smoother.times import add_seconds

EPOCH = np.datetime64("2024-02-22T22:25:00", "ns")
ONE_ARCSEC_DEG = 1.0 / 3600.0
FLARE_TLE = ("1 57192U 23091AC  24053.89236111  .00006122  00000-0  41742-3 0  9996",
             "2 57192  97.6293 107.1596 0019494 152.5039 140.0857 15.06449074 36131")
Z = np.array([0.0, 0.0, 1.0])


def test_identity_attitude_axis_and_sun_angle_by_hand():
    # body z with the identity attitude is GCRF z; the Sun along GCRF x is 90 deg away
    n = 3
    q = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))
    sun = np.tile([1.0, 0.0, 0.0], (n, 1))
    p = pointing_from_quaternions(EPOCH, np.arange(n, dtype=float), q, Z, np.zeros((n, 3, 3)), sun, np.zeros(n))
    np.testing.assert_allclose(p.det_gcrf, np.tile(Z, (n, 1)), atol=1e-15)
    np.testing.assert_allclose(p.sun_angle_deg, 90.0, atol=1e-12)
    np.testing.assert_allclose(p.sigma_det_deg, 0.0)
    # a 30 deg rotation of the body about GCRF y tilts body z towards +x (the body-to-GCRF rotation is
    # +30 deg about y): the angle to the Sun falls to 60 deg
    q30 = att.from_rotvec(np.tile([0.0, np.deg2rad(30.0), 0.0], (n, 1)))
    p30 = pointing_from_quaternions(EPOCH, np.arange(n, dtype=float), q30, Z, np.zeros((n, 3, 3)), sun,
                                    np.zeros(n))
    np.testing.assert_allclose(p30.det_gcrf[0], [0.5, 0.0, np.sqrt(3) / 2], atol=1e-12)
    np.testing.assert_allclose(p30.sun_angle_deg, 60.0, atol=ONE_ARCSEC_DEG)


def test_sigma_formulas_by_hand():
    # P = diag(a, b, c) rad², d = z: direction variance a + b; Sun along x: n = z × x = y -> b
    P = np.diag([1e-4, 4e-4, 9e-4])[None]
    sd, ss = pointing_sigmas_deg(P, Z, np.array([[1.0, 0.0, 0.0]]))
    assert sd[0] == pytest.approx(np.degrees(np.sqrt(5e-4)))
    assert ss[0] == pytest.approx(np.degrees(np.sqrt(4e-4)))
    # the Sun on the boresight: the angle's sigma falls back to the whole perpendicular error
    _, s0 = pointing_sigmas_deg(P, Z, Z[None])
    assert s0[0] == pytest.approx(sd[0])


def test_sigmas_match_monte_carlo_of_attitude_errors():
    rng = np.random.default_rng(7)
    # a correlated covariance of ~1 deg, body axes
    L = np.deg2rad(np.array([[1.0, 0.0, 0.0], [0.4, 0.7, 0.0], [-0.3, 0.5, 1.2]]))
    P = L @ L.T
    q_true = att.from_rotvec(np.array([0.4, -1.1, 0.6]))
    d = np.array([0.3, -0.2, 0.93])
    d /= np.linalg.norm(d)
    sun = np.array([0.6, 0.7, -0.2])
    sun /= np.linalg.norm(sun)
    p = pointing_from_quaternions(EPOCH, np.zeros(1), q_true[None], d, P[None], sun[None], np.zeros(1))
    n = 40000
    theta = rng.standard_normal((n, 3)) @ L.T   # θ ~ N(0, P), body axes
    q_est = att.multiply(att.from_rotvec(theta), np.broadcast_to(q_true, (n, 4)))  # q_est = q(θ) ⊗ q_true
    det = np.asarray(att.rotate_inverse(q_est, np.broadcast_to(d, (n, 3))))
    det_err = np.degrees(np.arccos(np.clip(det @ p.det_gcrf[0], -1, 1)))
    ang = np.degrees(np.arccos(np.clip(det @ sun, -1, 1)))
    # 40,000 samples: the sample RMS/std is good to ~0.5 %; first-order formulas to ~1 % at 1 deg
    assert np.sqrt(np.mean(det_err ** 2)) == pytest.approx(p.sigma_det_deg[0], rel=0.02)
    assert np.std(ang) == pytest.approx(p.sigma_sun_angle_deg[0], rel=0.02)
    assert np.mean(ang) == pytest.approx(p.sun_angle_deg[0], abs=0.05)


def test_pointing_of_an_estimate_uses_the_real_sun_and_shadow():
    from smoother.orbit import parse_tle
    from smoother.sun import sun_direction_gcrf

    n = 30
    t_s = np.arange(n) * 60.0
    q = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))
    est = SimpleNamespace(epoch0=EPOCH, t_s=t_s, q=q, cov_att_rad2=np.broadcast_to(np.eye(3) * 1e-4, (n, 3, 3)))
    case = SimpleNamespace(detector_axis_body=Z, tle=parse_tle(*FLARE_TLE), path=None)
    p = pointing(case, est)
    s = sun_direction_gcrf(add_seconds(EPOCH, t_s))
    # geocentric vs satellite-to-Sun directions differ by the parallax, < 7000 km / 1 AU = 2.7e-3 deg
    np.testing.assert_allclose(p.sun_angle_deg, np.degrees(np.arccos(s[:, 2])), atol=3e-3)
    assert np.all((p.eclipse >= 0) & (p.eclipse <= 1))
    np.testing.assert_allclose(p.sigma_det_deg, np.degrees(np.sqrt(2e-4)))
    with pytest.raises(CaseError, match="detector"):
        pointing(SimpleNamespace(detector_axis_body=None, tle=None, path=None), est)


def test_write_and_read_pointing_csv(tmp_path):
    n = 5
    q = att.from_rotvec(np.outer(np.arange(n) * 0.01, [0.0, 1.0, 0.0]))
    p = pointing_from_quaternions(EPOCH, np.arange(n, dtype=float), q, Z, np.broadcast_to(np.eye(3) * 1e-4, (n, 3, 3)),
                                  np.tile([1.0, 0.0, 0.0], (n, 1)), np.linspace(0, 1, n))
    path = write_pointing_csv(tmp_path / "pointing.csv", p)
    assert path.read_text().splitlines()[0] == ",".join(POINTING_HEADER)
    back = read_pointing_csv(path)
    np.testing.assert_allclose(back.det_gcrf, p.det_gcrf, atol=1e-9)
    np.testing.assert_allclose(back.sun_angle_deg, p.sun_angle_deg, atol=1e-6)
    np.testing.assert_allclose(back.eclipse, p.eclipse, atol=1e-6)
    assert back.t_utc[0] == EPOCH


# --------------------------------------------------------------------------- count fit

def _spinning_case(tilt_deg=(0.0, 0.0), n=3600, seed=1):
    """A body spinning at 1.5 deg/s about a body axis 11 deg from the boresight (z), Sun 45 deg from the spin
    axis, and Poisson counts of a flare (Gaussian rise 120 s, exponential decay 900 s, peak 2000/s at 540 s)
    seen by the boresight tilted by ``tilt_deg`` about the fit's own tilt axes."""
    from smoother.pointing import _perp_axes

    t = np.arange(n, dtype=float)
    w = np.array([0.2, 0.0, 1.0]) / np.hypot(0.2, 1.0)
    rate = np.deg2rad(1.5)
    q0 = att.from_rotvec(np.array([0.3, -0.2, 0.1]))

    def q_at(tt):
        return att.multiply(att.from_rotvec(np.outer(rate * tt, w)), np.broadcast_to(q0, (len(tt), 4)))

    h = np.asarray(att.rotate_inverse(q0, w))
    perp = np.cross(h, [1.0, 0.0, 0.0])
    perp /= np.linalg.norm(perp)
    sun = np.tile(np.cos(np.pi / 4) * h + np.sin(np.pi / 4) * perp, (n, 1))
    p = pointing_from_quaternions(EPOCH, t, q_at(t), Z, np.broadcast_to(np.eye(3) * 1e-4, (n, 3, 3)), sun,
                                  np.zeros(n))
    axes = _perp_axes(Z)
    rv = np.deg2rad(tilt_deg[0]) * axes[0] + np.deg2rad(tilt_deg[1]) * axes[1]
    d_true = np.asarray(att.rotate_inverse(att.from_rotvec(rv), Z))
    tc = t + 0.5   # counts in 1-s bins starting at t, evaluated at the bin centre
    cosang = np.asarray(att.rotate_inverse(q_at(tc), np.broadcast_to(d_true, (n, 3)))) @ sun[0]
    d = tc - 540.0
    prof = np.where(d < 0, np.exp(-0.5 * (np.minimum(d, 0) / 120.0) ** 2), np.exp(-np.maximum(d, 0) / 900.0))
    counts = np.random.default_rng(seed).poisson(20.0 + 2000.0 * prof * np.maximum(cosang, 0.0))
    return p, add_seconds(EPOCH, t), counts


def test_fit_counts_recovers_a_known_tilt():
    p, t, c = _spinning_case(tilt_deg=(3.0, -2.0))
    f = fit_counts(p, t, c)
    # bright flare, 22 deg of angle modulation: the statistical sigma is < 0.1 deg
    assert f.sigma_offset_deg < 0.2
    np.testing.assert_allclose(f.tilt_deg, [3.0, -2.0], atol=0.3)
    assert f.offset_deg == pytest.approx(np.hypot(3.0, 2.0), abs=0.3)
    assert f.chi2_best < f.chi2_nominal
    assert f.chi2_best / f.dof == pytest.approx(1.0, abs=0.1)
    assert f.correlation_best > f.correlation > 0.5


def test_fit_counts_near_zero_without_tilt():
    p, t, c = _spinning_case()
    f = fit_counts(p, t, c)
    assert f.offset_deg < max(0.3, 4 * f.sigma_offset_deg)
    assert f.correlation > 0.8
    assert f.template["rise_s"] == pytest.approx(120.0, rel=0.1)
    assert f.template["decay_s"] == pytest.approx(900.0, rel=0.1)
    assert not f.notes


def test_fit_counts_drops_bins_in_attitude_gaps():
    p, t, c = _spinning_case()
    keep = (p.t_s < 1000) | (p.t_s > 1100)
    from dataclasses import replace

    pg = replace(p, t_s=p.t_s[keep], q=p.q[keep], det_gcrf=p.det_gcrf[keep], sigma_det_deg=p.sigma_det_deg[keep],
                 sun_gcrf=p.sun_gcrf[keep], sun_angle_deg=p.sun_angle_deg[keep],
                 sigma_sun_angle_deg=p.sigma_sun_angle_deg[keep], eclipse=p.eclipse[keep])
    f = fit_counts(pg, t, c, max_tilt_deg=2.0)
    tf = (f.t_utc - EPOCH).astype(np.int64) / 1e9
    assert not np.any((tf > 1001) & (tf < 1098))
    assert len(f.counts) < len(c) - 90


# --------------------------------------------------------------------------- counts file

def test_read_counts_round_trip(tmp_path):
    path = tmp_path / "counts.csv"
    path.write_text("time_utc,counts,extra\n2024-02-22T22:25:00.000Z,14,a\n2024-02-22T22:25:01Z,23,b\n")
    c = read_counts(path)
    np.testing.assert_array_equal(c.counts, [14, 23])
    assert c.t_utc[1] - c.t_utc[0] == np.timedelta64(1, "s")


@pytest.mark.parametrize("body, line, words", [
    ("time_utc,counts\n2024-02-22T22:25:00Z,14\n2024-02-22T22:25:01Z,abc\n", 3, "expected a number"),
    ("time_utc,counts\n2024-02-22T22:25:00Z,14\n2024-02-22T22:25:01Z,-3\n", 3, ">= 0"),
    ("time_utc,counts\n2024-02-22T22:25:00Z,14\n2024-02-22T22:25:00Z,15\n", 3, "duplicate time"),
    ("time_utc,counts\n2024-02-22T22:25:00Z,14\nyesterday,15\n", 3, "bad time"),
    ("time,counts\n2024-02-22T22:25:00Z,14\n", 1, "wrong header"),
    ("time_utc,counts\n2024-02-22T22:25:00Z\n", 2, "too few columns"),
])
def test_read_counts_errors_name_file_and_line(tmp_path, body, line, words):
    path = tmp_path / "counts.csv"
    path.write_text(body)
    with pytest.raises(CaseError) as err:
        read_counts(path)
    assert err.value.line == line
    assert err.value.path == path
    assert str(err.value).startswith(f"{path}:{line}:")
    assert words in str(err.value)


def test_read_counts_missing_file(tmp_path):
    with pytest.raises(CaseError, match="counts file not found"):
        read_counts(tmp_path / "nope.csv")
