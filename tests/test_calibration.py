"""Tests of smoother.calibration: the attitude-independent scale and offsets."""

from __future__ import annotations

import numpy as np
import pytest

from smoother import attitude as att
from smoother.calibration import autocorrelation_time, body_field, calibrate_scale, clean_axis
from smoother.simulator import simulate
from test_ekf import CLEAN, arc_from_simulation

K_TRUE = 0.0431


@pytest.fixture(scope="module")
def clean_30min():
    """A model-consistent 30-min arc (noise 1 count): the simulation and its Arc."""
    sim = simulate(CLEAN.replace(run={"duration_s": 1800.0}))
    return sim, arc_from_simulation(sim)


@pytest.fixture(scope="module")
def fast_tumble():
    """The same arc tumbling at 12.4 deg/s (6, -4, 9 a component)."""
    return arc_from_simulation(simulate(CLEAN.replace(run={"duration_s": 1800.0},
                                                      initial={"omega_deg_s": [6.0, -4.0, 9.0]})))


def test_scale_recovered_within_its_sigma_on_a_model_consistent_arc(clean_30min):
    sim, arc = clean_30min
    cal = calibrate_scale(arc)
    k, sigma_k, bias = cal                      # unpacks as the brief's triple
    assert abs(k - K_TRUE) < 3.0 * sigma_k, (k, sigma_k)
    assert sigma_k < 1e-3 * K_TRUE              # 30 min of a ~40 % varying |B|: better than 0.1 %
    assert np.all(np.abs(bias - sim.bias_nT[0]) < 3.0 * cal.sigma_bias_nT + 1.0)
    assert cal.n_outliers <= 3                  # Gaussian noise: a 6-sigma test should drop almost nothing


def test_outliers_do_not_move_the_scale():
    spec = CLEAN.replace(run={"duration_s": 1800.0}, sensor={"outlier_fraction": 0.005, "outlier_sigma": 200.0})
    sim = simulate(spec)
    cal = calibrate_scale(arc_from_simulation(sim))
    assert abs(cal.k - K_TRUE) < 3.0 * cal.sigma_k + 1e-5


def test_clean_axis_drops_an_isolated_spike_only():
    t = np.arange(200) * 3.0
    y = 1000.0 * np.sin(2 * np.pi * t / 240.0) + np.random.default_rng(1).standard_normal(200)
    y[50] += 100.0
    keep = clean_axis(t, y, 1.0)
    assert not keep[50] and keep.sum() == 199


def test_a_fast_tumbles_curvature_is_not_taken_for_outliers_and_its_outliers_still_are(fast_tumble):
    """At 12.4 deg/s (6, -4, 9 a component) the cubic through the neighbours (3 s apart on an axis) misses the
    readings by 8-17 noise sigmas: judged against the noise, 33-58 % of them went as outliers, 64 of 1800
    instants were left for the vectors and k came out 0.3 % off.  Judged against the predictions' own spread
    the clean arc loses almost nothing, k is recovered, and outliers well beyond the curvature's misses are still
    dropped (200-sigma ones can pass there: the flare case's outliers, on a fast tumble, go to the Huber loss)."""
    arc = fast_tumble
    kept = [clean_axis(arc.t_s[arc.axis == a], arc.y[arc.axis == a], 1.0) for a in range(3)]
    assert all(k.mean() > 0.97 for k in kept), [k.mean() for k in kept]
    cal = calibrate_scale(arc)
    assert abs(cal.k - K_TRUE) < 3.0 * cal.sigma_k + 1e-5 and cal.sigma_k < 1e-3 * K_TRUE, (cal.k, cal.sigma_k)
    t, y = arc.t_s[arc.axis == 0], np.array(arc.y[arc.axis == 0], dtype=float)
    y[[100, 300]] += 1000.0                 # the threshold is now 6 x the spread: ~50-100 noise sigmas here
    keep = clean_axis(t, y, 1.0)
    assert not keep[100] and not keep[300] and keep.mean() > 0.97


def test_the_noise_estimated_from_the_data_is_the_noise_on_a_slow_arc_and_on_a_fast_tumble(clean_30min,
                                                                                             fast_tumble):
    """White noise of 1 count: the fourth differences give it on a slow arc; at 12.4 deg/s (6, -4, 9) the signal
    leaks into them (12.5 counts on the flare-like arc) and the eighth give it instead (the smallest kept)."""
    from smoother.arc import noise_sigma_from_data

    assert 0.92 < noise_sigma_from_data(clean_30min[1]) < 1.08
    assert 0.85 < noise_sigma_from_data(fast_tumble) < 1.25


def test_body_field_is_the_true_body_field_on_a_model_consistent_arc():
    sim = simulate(CLEAN.replace(run={"duration_s": 600.0}))
    arc = arc_from_simulation(sim)
    cal = calibrate_scale(arc)
    bf = body_field(arc, cal)
    idx = np.searchsorted(sim.t_s, bf.t_s)
    truth = np.asarray(att.rotate(sim.q[idx], bf.b_gcrf_nT))
    err = np.linalg.norm(bf.b_body_nT - truth, axis=1)
    # noise 1 count = 23 nT per reading, smoothed by the splines; the bias error of a 10-min
    # calibration (sigma_bias) comes on top: 3 sigma of both
    assert np.median(err) < 3.0 * (np.linalg.norm(cal.sigma_bias_nT) + 23.0)
    ang = np.degrees(np.arccos(np.clip(np.einsum("ni,ni->n", bf.b_body_nT, truth)
                                       / np.linalg.norm(bf.b_body_nT, axis=1) / np.linalg.norm(truth, axis=1), -1, 1)))
    assert np.median(ang) < 0.2      # the field direction to a tenth of a degree: what the blind start builds on


def test_autocorrelation_time_of_white_and_of_smoothed_noise():
    rng = np.random.default_rng(2)
    white = rng.standard_normal(20000)
    assert autocorrelation_time(white) < 1.2
    smooth = np.convolve(white, np.ones(10) / 10.0, mode="valid")   # a 10-sample moving average: tau = 10
    assert 7.0 < autocorrelation_time(smooth) < 13.0
