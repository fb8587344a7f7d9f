"""Tests of smoother.arc: the readings' noise estimated from their own differences, and the case's sigma
checked against it."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from smoother.arc import _divided_differences, checked_sigma, noise_estimates, noise_sigma_from_data
from smoother.simulator import simulate
from test_ekf import CLEAN, arc_from_simulation


def test_divided_differences_are_the_scaled_differences_at_even_spacing_and_cancel_polynomials_at_any():
    rng = np.random.default_rng(4)
    y = rng.standard_normal(40)
    t = 3.0 * np.arange(40) + 7.0
    for order in (4, 6, 8):
        classic = np.diff(y, order) / math.sqrt(math.comb(2 * order, order))
        assert np.allclose(np.abs(_divided_differences(t, y, order)), np.abs(classic), rtol=1e-9, atol=1e-12)
    t = np.cumsum(rng.integers(1, 4, 60)).astype(float)           # spacings of 1, 2 and 3 s
    poly = np.polyval(rng.standard_normal(6), (t - t.mean()) / 30.0) * 1e3
    assert np.max(np.abs(_divided_differences(t, poly, 6))) < 1e-6          # degree 5 < order 6: cancelled
    noise = rng.standard_normal((4000, 7))                                   # unit gain at any spacing
    tt = np.sort(rng.uniform(0.0, 20.0, 7))
    gain = np.std([_divided_differences(tt, row, 6)[0] for row in noise])
    assert abs(gain - 1.0) < 0.05


@pytest.fixture(scope="module")
def all_axes_30min():
    """A model-consistent 30-min arc (noise 1 count) read on all three axes each second."""
    return simulate(CLEAN.replace(run={"duration_s": 1800.0}, sensor={"sampling": "all-axes"}))


def test_the_noise_of_readings_of_a_randomly_chosen_axis(all_axes_30min):
    """One reading a second, its axis drawn at random: the same axis is read 1, 2, 3, ... s apart.  Plain
    differences over those uneven steps leaked the signal (5.0 counts for a noise of 1.04 on a flare-like arc);
    divided differences cancel it."""
    sim = all_axes_30min
    rng = np.random.default_rng(5)
    arc = arc_from_simulation(sim)
    instant = np.round(arc.t_s).astype(int)
    pick = rng.integers(0, 3, instant.max() + 1)
    keep = arc.axis == pick[instant]
    arc = arc.mask(keep)
    assert 0.9 < noise_sigma_from_data(arc) < 1.12
    assert checked_sigma(arc).sigma == arc.sigma


def test_a_case_sigma_below_the_readings_scatter_is_replaced_and_said(all_axes_30min):
    """Readings of 1-count noise stated as 0.6: every order of differences says 1, so the arc is weighted by the
    readings' own estimate, with a warning; a stated sigma within 1.3x below the scatter or 2x above it stays
    unremarked; one beyond 2x above it stays too, with a warning (lenient chi-square test, pessimistic sigma)."""
    from smoother.smoother import reading_sigma

    arc = arc_from_simulation(all_axes_30min)
    low = checked_sigma(replace(arc, sigma=0.6))
    assert 0.92 < low.sigma < 1.08 and "scatter" in low.sigma_warning and "0.6" in low.sigma_warning
    assert low.sigma_stated == 0.6 and "the case's was below" in reading_sigma(low)[1]
    for stated in (0.85, 1.0, 1.9):
        kept = checked_sigma(replace(arc, sigma=stated))
        assert kept.sigma == stated and kept.sigma_warning is None and kept.sigma_stated is None
    high = checked_sigma(replace(arc, sigma=3.0))
    assert high.sigma == 3.0 and high.sigma_stated is None and "pessimistic" in high.sigma_warning
    assert reading_sigma(high) == (3.0, "case")
    assert checked_sigma(replace(arc, sigma=None)).sigma is None


def test_a_fast_tumbles_leak_is_not_taken_for_a_contradicted_sigma():
    """At 19.7 deg/s (10, -8, 15) every order leaks the signal (the smallest estimate ~11 counts for a noise of
    1), but the low orders far more than the high: not noise, so the case's sigma stays."""
    sim = simulate(CLEAN.replace(run={"duration_s": 600.0}, initial={"omega_deg_s": [10.0, -8.0, 15.0]}))
    arc = arc_from_simulation(sim)
    est = noise_estimates(arc)
    assert min(est.values()) > 1.3 * arc.sigma and max(est.values()) > 1.25 * min(est.values())
    assert checked_sigma(arc).sigma == arc.sigma


@pytest.mark.parametrize("jitter_s", [0.0, 0.05, 0.1])
def test_timing_jitter_is_estimated_from_the_readings_and_each_reading_weighted_by_its_own_noise(tmp_path, jitter_s):
    """Timing jitter of RMS τ adds τ² ẏ² to a reading changing at ẏ (a flare-like arc at 1.5 deg/s, 15 min,
    1 count of noise): `arc.jitter_estimate` reads τ from the readings alone within 20 %, and
    `pipeline.build_arc` weights each reading by σ / sqrt(σ² + τ² ẏ²), the case's sigma kept, and says so;
    without jitter its estimate stays below the share and the likelihood ratio that are weighted for
    (`JITTER_SHARE`, `JITTER_LR`) and the arc is as before.  (Weighted alike by the readings' scatter, the smoother once rejected the right answer of such an
    arc after re-seeding for 6 min, robust chi2/n 2.04.)"""
    from smoother.arc import JITTER_LR, JITTER_SHARE, jitter_estimate, reading_rates
    from smoother.case import load_case
    from smoother.pipeline import build_arc
    from smoother.simulator import write_case

    sim = simulate(CLEAN.replace(run={"duration_s": 900.0}, sensor={"jitter_s": jitter_s}))
    write_case(sim, tmp_path)
    arc = build_arc(load_case(tmp_path / "case.toml"))
    white, tau, rms_rate, lr = jitter_estimate(arc)
    assert arc.sigma == load_case(tmp_path / "case.toml").sigma and abs(white / arc.sigma - 1.0) < 0.15
    if jitter_s == 0.0:
        assert (tau * rms_rate) ** 2 < JITTER_SHARE * white ** 2 and lr < 0.5 * JITTER_LR
        assert arc.weight is None and arc.jitter_s is None and arc.sigma_warning is None
        return
    assert abs(tau / jitter_s - 1.0) < 0.2 and arc.jitter_s == tau and lr > 2 * JITTER_LR
    rates = reading_rates(arc)
    ok = np.isfinite(rates)
    np.testing.assert_allclose(arc.weight[ok], arc.sigma / np.sqrt(arc.sigma ** 2 + (tau * rates[ok]) ** 2))
    assert arc.weight.max() <= 1.0 and arc.weight.min() < 0.5
    assert "ms of timing jitter" in arc.sigma_warning and "the case's sigma 1 kept" in arc.sigma_warning
    # a case that gives no sigma: the white noise estimated beside the jitter is the arc's, and said so
    from smoother.arc import with_jitter
    from smoother.smoother import reading_sigma

    untold = with_jitter(replace(arc, sigma=None, weight=None, jitter_s=None, sigma_warning=None))
    assert untold.sigma is None and untold.sigma_white == pytest.approx(white, rel=0.05)
    assert reading_sigma(untold) == (untold.sigma_white, "estimated beside the timing jitter from the data's 6th "
                                     "differences")
    half = arc.slice(0.0, 450.0)                 # a window's arc carries its readings' weights
    np.testing.assert_array_equal(half.weight, arc.weight[arc.t_s <= 450.0])


def test_the_rate_of_each_reading_is_the_slope_of_its_local_cubic():
    """`reading_rates`: exact for a cubic in time on each axis, NaN within the half-window of an end or a gap."""
    from smoother.arc import RATE_HALF_WINDOW, Arc, reading_rates

    t = np.arange(300.0)
    t = t[(t < 100) | (t >= 160)]                             # a 60-s gap
    axis = np.arange(len(t)) % 3
    c = np.array([[2.0, -0.3, 1e-3, -2e-6], [-5.0, 0.2, -4e-4, 1e-6], [1.0, 0.05, 2e-4, 3e-7]])
    y = np.array([c[a] @ [1.0, tt, tt * tt, tt ** 3] for tt, a in zip(t, axis)])
    slope = np.array([c[a] @ [0.0, 1.0, 2 * tt, 3 * tt * tt] for tt, a in zip(t, axis)])
    arc = Arc(epoch0=np.datetime64("2024-01-01T00:00:00"), t_s=t, axis=axis, y=y, b_gcrf_nT=np.zeros((len(t), 3)),
              r_gcrf_km=np.zeros((len(t), 3)), env_at=None)
    r = reading_rates(arc)
    ok = np.isfinite(r)
    np.testing.assert_allclose(r[ok], slope[ok], rtol=1e-7, atol=1e-9)
    for a in range(3):
        idx = np.flatnonzero(axis == a)
        assert np.all(np.isnan(r[idx[:RATE_HALF_WINDOW]])) and np.all(np.isnan(r[idx[-RATE_HALF_WINDOW:]]))
    near_gap = (t > 100 - 3 * RATE_HALF_WINDOW) & (t < 160 + 3 * RATE_HALF_WINDOW - 3)
    assert np.all(np.isnan(r[near_gap])) and ok.sum() > 180


@pytest.mark.parametrize("omega, rate", [([0.3, 0.2, 1.5], 1.54), ([6.0, -4.0, 9.0], 12.4),
                                         ([14.0, -12.0, 22.0], 28.7)])
def test_the_rotation_rate_the_readings_show(omega, rate):
    """The strongest frequency of an axis' readings, as a rate, within 12 % of the truth's |ω|, up to 28.7 deg/s
    (the axis read every 3 s: its Nyquist rate 60 deg/s)."""
    from smoother.arc import spectral_rate_deg_s

    arc = arc_from_simulation(simulate(CLEAN.replace(run={"duration_s": 900.0}, initial={"omega_deg_s": omega})))
    assert abs(spectral_rate_deg_s(arc) / rate - 1.0) < 0.12


def test_a_failed_run_says_when_the_readings_turn_beyond_the_seeds_search():
    from types import SimpleNamespace

    from smoother.pipeline import _beyond_reach
    from smoother.settings import SeedSettings

    case = SimpleNamespace(settings={"seed": SeedSettings()})
    fast = arc_from_simulation(simulate(CLEAN.replace(run={"duration_s": 600.0},
                                                      initial={"omega_deg_s": [14.0, -12.0, 22.0]})))
    assert "the seed's search looks at up to 20 deg/s a component" in _beyond_reach(case, fast)
    slow = arc_from_simulation(simulate(CLEAN.replace(run={"duration_s": 600.0})))
    assert _beyond_reach(case, slow) == ""
