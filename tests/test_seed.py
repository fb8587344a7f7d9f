"""The DE seed (smoother.seed): distinct polished candidates, the batch propagation, threads and the
compiled step giving the same states to the last bit.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from smoother import attitude as att
from smoother import dynamics as dyn

from test_nlp import short_case  # noqa: F401  (a fixture)


def test_polished_seed_candidates_in_one_minimum_count_once():
    """Re-seeds must not be spent on candidates that polished into the same basin."""
    from smoother.seed import _distinct_polished

    base = np.array([0.3, -0.2, 0.1, 0.5, 0.2, -0.4, 0.0, 0.0, 0.0])
    near = base + np.array([1e-3, 0, 0, 0.01, 0, 0, 0.05, 0, 0])          # 0.06 deg, 0.01 deg/s: the same
    turned = base + np.array([0.2, 0, 0, 0, 0, 0, 0, 0, 0])               # ~11 deg off: another minimum
    spun = base + np.array([0, 0, 0, 0.3, 0, 0, 0, 0, 0])                 # 0.3 deg/s off: another minimum
    z, c = _distinct_polished(np.stack([base, near, turned, spun]), np.array([1.0, 1.1, 2.0, 3.0]))
    assert np.allclose(c, [1.0, 2.0, 3.0])
    assert np.allclose(z[1], turned) and np.allclose(z[2], spun)


def test_the_seeds_batch_propagation_is_the_one_physics(short_case):
    """`seed.propagate` (one CasADi call: the RK4 step accumulated and mapped) equals `dynamics.rk4_step` on
    numpy, renormalised each step."""
    from smoother import seed as sd

    case, arc, truth = short_case
    inertia = dyn.Inertia(case.inertia_kg_m2)
    prop = sd.step_grid(arc.slice(arc.t_s[0], arc.t_s[0] + 60.0), 2.0)
    rng = np.random.default_rng(3)
    x0 = np.concatenate([att.from_rotvec(rng.normal(size=(5, 3))), np.radians(rng.normal(size=(5, 3)))], axis=1)
    m = 0.05 * rng.normal(size=(5, 3))
    tau = 1e-7 * rng.normal(size=(5, 3))
    got = sd.propagate(x0, prop, m, inertia, tau)
    x = x0.copy()
    for s in range(len(prop.t_s) - 1):
        x = dyn.rk4_step(x, prop.t_s[s + 1] - prop.t_s[s], m, prop.b_gcrf_nT[s], prop.b_gcrf_nT[s + 1],
                         prop.r_gcrf_km[s], prop.r_gcrf_km[s + 1], tau, inertia)
        x[:, :4] /= np.linalg.norm(x[:, :4], axis=1, keepdims=True)
        assert np.allclose(got[s + 1], x, rtol=0, atol=1e-12)
    # one state alone (the re-seeds' path) gives the same as inside a batch
    assert np.allclose(sd.propagate(x0[2:3], prop, m[2:3], inertia, tau[2:3])[:, 0], got[:, 2], rtol=0, atol=1e-13)


def test_the_seeds_cost_split_over_threads_is_the_same_to_the_last_bit(short_case, monkeypatch):
    """The DE population's cost evaluated in chunks on threads (`seed.in_threads`) equals one call exactly,
    for every thread count: the run is the same whether a sweep runs it on one thread or `smoother run` on
    two (a matrix product over the batch, whose blocking depends on its size, broke this by 1e-13)."""
    from smoother import seed as sd

    case, arc, _ = short_case
    inertia = dyn.Inertia(case.inertia_kg_m2)
    sub = arc.slice(arc.t_s[0], arc.t_s[0] + 120.0)
    prop = sd.step_grid(sub, 2.0)
    rng = np.random.default_rng(4)
    z = np.hstack([rng.uniform(-1.0, 1.0, (101, 6)), 0.02 * rng.normal(size=(101, 3))])
    got = {}
    for n in ("1", "2", "3"):
        monkeypatch.setenv("SMOOTHER_THREADS", n)
        got[n] = sd._residuals(z, sub, prop, inertia)
    assert np.array_equal(got["1"], got["2"]) and np.array_equal(got["1"], got["3"])
    # and the chunks are those of a candidate alone
    assert np.array_equal(sd._residuals(z[57:58], sub, prop, inertia)[0], got["1"][57])


def test_the_seeds_compiled_step_gives_the_virtual_machines_states_to_the_last_bit(short_case, monkeypatch):
    """With a compiler at hand the search's RK4 step is compiled (`seed._step_function`); its states equal
    CasADi's virtual machine's exactly, so the search takes the same path on a machine without gcc
    (or with ``SMOOTHER_JIT=0``)."""
    from smoother import seed as sd

    case, arc, _ = short_case
    inertia = dyn.Inertia(case.inertia_kg_m2)
    prop = sd.step_grid(arc.slice(arc.t_s[0], arc.t_s[0] + 120.0), 2.0)
    rng = np.random.default_rng(5)
    x0 = np.concatenate([att.from_rotvec(rng.normal(size=(7, 3))), np.radians(3 * rng.normal(size=(7, 3)))], axis=1)
    m = 0.05 * rng.normal(size=(7, 3))
    got = {}
    for jit in ("1", "0"):
        monkeypatch.setenv("SMOOTHER_JIT", jit)
        monkeypatch.setattr(sd, "_STEPS", {})
        monkeypatch.setattr(sd, "_PROPAGATORS", {})
        got[jit] = sd.propagate(x0, prop, m, inertia)
        assert sd.step_compiled(inertia) == (jit == "1" and shutil.which("gcc") is not None)
    assert np.array_equal(got["1"], got["0"])


def test_a_tumble_beyond_the_rate_bounds_is_found_by_a_wider_search_and_others_are_searched_as_before(tmp_path):
    """At 12 deg/s (6, -4, 9 a component) nothing within the default 5 deg/s a component fits the sub-arc;
    `search` tries other random streams at them (`SEARCH_STREAMS` searches in all), then doubles the bounds
    and finds the truth's basin.  The flare case, whose first search's best fits its sub-arc better than
    the second stream's (`SEARCH_STREAMS_ALWAYS`), keeps the first, the same as `search_once`'s to the last
    bit.  (The tests' 0.64-deg/s short case is not: its
    first stream's best fits at 3.2 sigma, 116 deg off, and the second stream's at 1.0.)"""
    from smoother.case import load_case
    from smoother.pipeline import build_arc
    from smoother.seed import SEARCH_STREAMS, SEED_RMS_HOPELESS, search, search_once
    from smoother.settings import SeedSettings
    from smoother.simulator import simulate_spec
    from smoother.telemetry import read_truth
    from test_nlp import SPEC

    (tmp_path / "spec.toml").write_text(SPEC.format(duration=300.0).replace(
        "omega_deg_s = [0.46, 0.13, 0.42]", "omega_deg_s = [6.0, -4.0, 9.0]"))
    simulate_spec(tmp_path / "spec.toml", tmp_path / "case")
    case = load_case(tmp_path / "case" / "case.toml")
    arc, truth = build_arc(case), read_truth(tmp_path / "case" / "truth.csv")
    inertia, settings = dyn.Inertia(case.inertia_kg_m2), SeedSettings()
    narrow = search_once(arc, inertia, settings)
    assert narrow.rms > SEED_RMS_HOPELESS * 1.0
    found = search(arc, inertia, settings, sigma=1.0)
    assert found.max_rate_deg_s in (10.0, 20.0) and found.rms < 1.5 and found.notes[-1].endswith("kept")
    assert found.restarts >= SEARCH_STREAMS - 1 and 1 <= found.widenings <= 2 * SEARCH_STREAMS
    assert sum("searching again" in n and "random stream" in n for n in found.notes) == found.restarts - 1
    assert found.wall_s > narrow.wall_s and found.evaluations > narrow.evaluations
    i = int(np.searchsorted(truth.t_s, found.t0_s - 1e-6))
    assert np.degrees(att.error_angle_rad(found.x0[:4], truth.q[i])) < 2.0
    assert np.degrees(np.linalg.norm(found.x0[4:] - truth.omega_body_rad_s[i])) < 0.1

    flare = load_case(Path(__file__).resolve().parents[1] / "cases" / "avion-2024-02-22-flare" / "case.toml")
    arc, inertia = build_arc(flare), dyn.Inertia(flare.inertia_kg_m2)
    plain, once = search(arc, inertia, settings, sigma=1.0), search_once(arc, inertia, settings)
    assert once.rms < 1.5 and plain.notes == [] and plain.widenings == 0 and plain.restarts == 1
    assert plain.max_rate_deg_s == settings.max_rate_deg_s
    np.testing.assert_array_equal(plain.x0, once.x0)
    np.testing.assert_array_equal(plain.candidates, once.candidates)


def test_a_search_that_missed_the_needle_searches_again_with_other_streams_at_the_same_bounds(tmp_path):
    """Holdout-combined draw 1 (a 12U at 4.8 deg/s, all rate components within the default 5 deg/s, one axis
    every 6 s): the first search's population converged 125 deg off at 8.2 sigma; widening the bounds made
    the needle smaller (the seed of 18 searches took 2805 s).  `search` tries other random streams at the
    same bounds first; one of them finds the truth's basin, and nothing is widened."""
    from smoother.seed import SEED_RMS_HOPELESS, search, search_once
    from smoother.settings import SeedSettings
    from test_smoother import _sweep_case

    case, arc, truth = _sweep_case(tmp_path, "holdout-combined", lambda t: t.draw == 1 and t.replicate == 0)
    inertia, settings, sigma = dyn.Inertia(case.inertia_kg_m2), SeedSettings(), 2.0
    first = search_once(arc, inertia, settings, sigma=sigma)
    assert first.rms > SEED_RMS_HOPELESS * sigma
    assert np.degrees(att.error_angle_rad(first.x0[:4], truth.q[0])) > 90.0
    found = search(arc, inertia, settings, sigma=sigma)
    assert found.widenings == 0 and found.restarts >= 1 and found.max_rate_deg_s == settings.max_rate_deg_s
    assert found.rms < 1.5 * sigma and found.notes[-1].endswith("kept")
    assert np.degrees(att.error_angle_rad(found.x0[:4], truth.q[0])) < 2.0
    assert np.degrees(np.linalg.norm(found.x0[4:] - truth.omega_body_rad_s[0])) < 0.1


def test_a_wrong_basin_that_fits_a_sparse_sub_arc_loses_to_the_second_stream_made_on_every_arc(tmp_path):
    """Holdout-defects draw 2 (round-robin at 0.5 Hz: 61 readings on the 120-s sub-arc, 2.5 % outliers):
    the default stream's search lands 122 deg off, yet fits the sub-arc within `SEED_RMS_HOPELESS` (0.60
    sigma); the truth's basin fits it a little better (0.56).  `search` always makes a second stream at the
    case's bounds and keeps the better fit, with a note saying so; nothing is widened."""
    from smoother.seed import SEED_RMS_HOPELESS, search, search_once
    from smoother.settings import SeedSettings
    from test_smoother import _sweep_case

    case, arc, truth = _sweep_case(tmp_path, "holdout-defects", lambda t: t.draw == 2 and t.replicate == 0)
    inertia, settings = dyn.Inertia(case.inertia_kg_m2), SeedSettings()
    first = search_once(arc, inertia, settings)
    assert first.rms < SEED_RMS_HOPELESS * arc.sigma
    assert np.degrees(att.error_angle_rad(first.x0[:4], truth.q[0])) > 90.0
    found = search(arc, inertia, settings)
    assert found.widenings == 0 and found.restarts == 1 and found.rms < first.rms
    assert len(found.notes) == 1 and "random stream 2" in found.notes[0] and found.notes[0].endswith("kept")
    assert np.degrees(att.error_angle_rad(found.x0[:4], truth.q[0])) < 2.0
    plain = search(arc, inertia, settings, always=1)
    np.testing.assert_array_equal(plain.x0, first.x0)


def test_the_outlier_aware_fit_leaves_a_smooth_misfit_alone_and_takes_a_gross_outlier_out():
    """`seed.fit_scale_offsets` with the readings' sigma: a right candidate with one reading 300 sigma off
    fits the others as if it were not there and counts it as `SEED_CLIP` sigmas; a wrong candidate's smooth
    misfit keeps its least-squares sum to the last bit; and no more than `SEED_CLIP_FRACTION` of a
    candidate's readings is ever truncated."""
    import dataclasses

    from smoother.arc import Arc
    from smoother.seed import SEED_CLIP, SEED_CLIP_FRACTION, _clipped_fit, fit_scale_offsets

    rng = np.random.default_rng(11)
    n, sigma = 240, 2.0
    t = np.arange(n) * 0.5
    axis = np.arange(n) % 3
    b_true = 30000.0 * np.sin(2 * np.pi * t / 90.0 + axis)
    y = 0.04 * b_true + np.array([5.0, -3.0, 8.0])[axis] + sigma * rng.normal(size=n)
    arc = Arc(epoch0=np.datetime64("2024-01-01T00:00:00"), t_s=t, axis=axis, y=y, b_gcrf_nT=np.zeros((n, 3)),
              r_gcrf_km=np.zeros((n, 3)), env_at=None)
    clean = fit_scale_offsets(b_true[None], arc, sigma)
    assert clean[2][0] == fit_scale_offsets(b_true[None], arc)[2][0]        # nothing beyond: least squares
    y_bad = y.copy()
    y_bad[77] += 300 * sigma
    bad = dataclasses.replace(arc, y=y_bad)
    plain, robust = fit_scale_offsets(b_true[None], bad), fit_scale_offsets(b_true[None], bad, sigma)
    assert np.sqrt(plain[2][0] / n) > 15 * sigma
    assert np.sqrt(robust[2][0] / n) < 1.3 * sigma
    assert abs(robust[0][0] - clean[0][0]) < 1e-4 and np.allclose(robust[1], clean[1], atol=0.5)
    res = _clipped_fit(b_true[None], bad, sigma)[2][0]
    assert abs(res[77]) == pytest.approx(SEED_CLIP * max(sigma, 1.4826 * np.median(np.abs(res))), rel=0.05)
    wrong = (30000.0 * np.sin(2 * np.pi * t / 70.0 + 2 * axis))[None]        # a smooth misfit
    assert fit_scale_offsets(wrong, arc, sigma)[2][0] == fit_scale_offsets(wrong, arc)[2][0]
    spiky = b_true.copy()
    spiky[::4] += 20000.0                                                     # a quarter of the readings off
    res = _clipped_fit(spiky[None], arc, sigma)[2][0]
    plain_res = _clipped_fit(spiky[None], arc, None)[2][0]
    assert np.sum(np.abs(res) < np.abs(plain_res) - 1e-9) <= int(SEED_CLIP_FRACTION * n) + 1


def test_the_searchs_candidates_are_ranked_by_their_own_fits_within_the_dipole_bound(short_case):
    """The polish frees the dipole; a wrong basin can fit the 2-min sub-arc only with a dipole far beyond the
    search's bound (the 1-h bench arc: 1.1 sigma RMS 65 deg off, 32.5 sigma once clipped to the bound after
    the polish, yet ranked first by its unclipped fit).  Every step of the polish is projected onto the bound,
    so the candidates returned lie within it, best first by their own fits, the first's being the result's."""
    from smoother import seed as sd
    from smoother.settings import SeedSettings

    case, arc, _ = short_case
    inertia, settings = dyn.Inertia(case.inertia_kg_m2), SeedSettings()
    found = sd.search_once(arc, inertia, settings, sigma=1.0)
    sub = arc.slice(arc.t_s[0], arc.t_s[0] + settings.subarc_s)
    r = sd._residuals(found.candidates, sub, sd.step_grid(sub, settings.step_s), inertia, 1.0)
    sums = np.sum(r * r, axis=1)
    assert np.all(np.abs(found.candidates[:, 6:9]) <= settings.max_dipole_Am2)
    assert np.all(np.diff(sums) >= -1e-9 * sums[1:]), sums
    assert np.isclose(found.rms, np.sqrt(sums[0] / sub.n), rtol=1e-9)


def test_a_best_fit_that_presses_the_dipole_bound_does_not_end_the_search(tmp_path):
    """Holdout-defects draw 11 (a 1-h arc at 1.39 deg/s, all axes at 2 Hz, outliers of 408 sigma): both
    streams made on every arc land 120-135 deg off, fitting the 120-s sub-arc within `SEED_RMS_HOPELESS`
    only with a dipole component at the search's bound (a wrong basin bent by more torque than the bound
    allows); `search` makes a third stream, which fits with its dipole within the bound in the truth's
    basin, and keeps it."""
    from smoother.seed import SEED_RMS_HOPELESS, _at_dipole_bound, noise_sigma_from_data, search
    from test_smoother import _sweep_case

    case, arc, truth = _sweep_case(tmp_path, "holdout-defects", lambda t: t.draw == 11 and t.replicate == 0)
    inertia, settings = dyn.Inertia(case.inertia_kg_m2), case.settings["seed"]
    pair = search(arc, inertia, settings, streams=2)
    assert pair.rms < SEED_RMS_HOPELESS * noise_sigma_from_data(arc) and _at_dipole_bound(pair, settings)
    assert np.degrees(att.error_angle_rad(pair.x0[:4], truth.q[0])) > 90.0
    found = search(arc, inertia, settings)
    assert found.restarts == 2 and found.widenings == 0 and not _at_dipole_bound(found, settings)
    assert "only with its dipole at the bound" in found.notes[0] and found.notes[-1].endswith("kept")
    assert np.degrees(att.error_angle_rad(found.x0[:4], truth.q[0])) < 5.0
