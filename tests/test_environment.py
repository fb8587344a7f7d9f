"""Tests of smoother.environment: the assembled environment and its interpolation."""

from __future__ import annotations

import numpy as np
import pytest

from smoother import environment, field, orbit, sun
from smoother.times import add_seconds, parse_utc

# SITRO-AIS-6 (NORAD 57192), same-launch proxy for Avion-Kaluga-650 (avion-kaluga-650.md).
L1 = "1 57192U 23091AC  24061.87562790  .00006122  00000-0  41742-3 0  9998"
L2 = "2 57192  97.6293 115.0895 0019494 125.2711 235.0344 15.06449074 37334"
FLARE = parse_utc("2024-02-22T22:25:00Z")
five_mm_km = 5e-6
one_mm_s_km_s = 1e-6
one_hundredth_nT = 0.01


@pytest.fixture(scope="module")
def tle():
    return orbit.parse_tle(L1, L2)


@pytest.fixture(scope="module")
def env(tle):
    return environment.environment_at(tle, FLARE, np.arange(0.0, 6001.0, 10.0))


def test_pieces_agree_with_their_modules(tle, env):
    t = add_seconds(FLARE, env.t_s)
    r_km, v_km_s = orbit.propagate_gcrf(tle, t)
    np.testing.assert_array_equal(env.r_gcrf_km, r_km)
    np.testing.assert_array_equal(env.v_gcrf_km_s, v_km_s)
    np.testing.assert_allclose(env.b_gcrf_nT, field.igrf_gcrf_nT(t, r_km), rtol=0, atol=1e-9)
    np.testing.assert_allclose(env.sun_gcrf, sun.sun_direction_gcrf(t), atol=1e-15)
    np.testing.assert_allclose(env.eclipse, sun.eclipse_fraction(r_km, sun.sun_position_gcrf_km(t)), atol=1e-12)
    assert env.epoch0 == FLARE and env.t_s.shape == (601,)


def test_physics_of_the_arc(env):
    # A sun-synchronous 547-km orbit over 100 min: the satellite enters the shadow once per
    # revolution (a third of it or so in February), with short penumbra passages.
    assert 0.2 < np.mean(env.eclipse > 0.5) < 0.45
    assert np.all((env.eclipse >= 0.0) & (env.eclipse <= 1.0))
    # The shadow lies opposite the Sun: eclipsed points have r . sun < 0.
    r_dot_sun = np.einsum("ni,ni->n", env.r_gcrf_km, env.sun_gcrf)
    assert np.all(r_dot_sun[env.eclipse > 0.0] < 0.0)
    f_nT = np.linalg.norm(env.b_gcrf_nT, axis=1)
    assert 15000.0 < f_nT.min() and f_nT.max() < 55000.0


def test_interpolate_reproduces_a_direct_evaluation(tle, env):
    t_s = np.arange(5.0, 5995.0, 7.3)
    direct = environment.environment_at(tle, FLARE, t_s)
    inter = env.interpolate(t_s)
    np.testing.assert_allclose(inter.r_gcrf_km, direct.r_gcrf_km, rtol=0, atol=five_mm_km)  # measured 2.7 mm
    np.testing.assert_allclose(inter.v_gcrf_km_s, direct.v_gcrf_km_s, rtol=0, atol=one_mm_s_km_s)
    np.testing.assert_allclose(inter.b_gcrf_nT, direct.b_gcrf_nT, rtol=0, atol=one_hundredth_nT)
    np.testing.assert_allclose(inter.sun_gcrf, direct.sun_gcrf, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(inter.sun_gcrf, axis=1), 1.0, atol=1e-15)
    # The shadow edge takes ~8 s: linear interpolation of the fraction across 10-s samples errs there only.
    assert np.mean(np.abs(inter.eclipse - direct.eclipse) > 0.01) < 0.01


def test_interpolate_refuses_to_extrapolate(env):
    with pytest.raises(ValueError, match=r"expected times within \[0, 6000\] s"):
        env.interpolate(np.array([-1.0, 10.0]))


def test_bad_inputs(tle, env):
    with pytest.raises(ValueError, match="strictly increasing"):
        environment.environment_at(tle, FLARE, np.array([0.0, 0.0]))
    with pytest.raises(ValueError, match=r"expected b_gcrf_nT of shape \(601, 3\)"):
        environment.Environment(env.epoch0, env.t_s, env.r_gcrf_km, env.v_gcrf_km_s, env.b_gcrf_nT[:5], env.sun_gcrf, env.eclipse)
