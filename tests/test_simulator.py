"""Tests of smoother.simulator: the spec, the re-epoched orbit, the truth motion, the readings, the files."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest

from smoother import attitude as att
from smoother import dynamics as dyn
from smoother.case import load_case
from smoother.environment import environment_at
from smoother.errors import CaseError
from smoother.orbit import parse_tle, propagate_teme
from smoother.simulator import (PROXY_TLE, Spec, j2_secular_rates, load_spec, reepoch_tle, simulate,
                                simulate_spec)
from smoother.telemetry import read_telemetry, read_truth
from smoother.times import parse_utc

CASES = Path(__file__).resolve().parent.parent / "cases"

#: A short clean arc: every defect off (noise stays on).
CLEAN = Spec().replace(
    run={"duration_s": 300.0},
    sensor={"round_to_counts": False},
    bias_drift={"enabled": False}, dipole={"enabled": False}, disturbance={"enabled": False},
    field_error={"enabled": False},
)


# --------------------------------------------------------------------------- orbit


def test_reepoch_keeps_the_orbit_and_follows_sgp4_for_a_day():
    src = parse_tle(*PROXY_TLE)
    epoch = src.epoch_utc - np.timedelta64(86400, "s")
    re = reepoch_tle(*PROXY_TLE, epoch)
    new = parse_tle(re.line1, re.line2)  # checksums and layout checked there
    s, n = src.satrec, new.satrec
    assert new.satnum == 57192
    assert abs(new.epoch_utc - epoch) < np.timedelta64(1, "ms")  # TLE epochs carry 1e-8 day
    assert n.no_kozai == pytest.approx(s.no_kozai, rel=1e-9)  # semi-major axis preserved
    assert (n.ecco, n.inclo) == pytest.approx((s.ecco, s.inclo), abs=1e-7)
    assert math.degrees(n.nodeo) == pytest.approx(math.degrees(s.nodeo) - re.rates.raan_deg_day, abs=1e-4)
    # SGP4 of the original one day back vs the re-epoched elements at their epoch: drag and J4 only
    r_new, _ = propagate_teme(new, np.array([new.epoch_utc]))
    r_old, _ = propagate_teme(src, np.array([new.epoch_utc]))
    assert np.linalg.norm(r_new - r_old) < 2.0  # km


def test_j2_rates_match_sgp4_secular_rates():
    s = parse_tle(*PROXY_TLE).satrec
    r = j2_secular_rates(s.no_kozai, s.ecco, s.inclo)
    per_day = 1440.0 * 180.0 / math.pi
    # SGP4's rates add J4 and second-order J2 terms: agreement to 1 % is the physics, not a tolerance game
    assert r.raan_deg_day == pytest.approx(s.nodedot * per_day, rel=1e-2)
    assert r.argp_deg_day == pytest.approx(s.argpdot * per_day, rel=1e-2)
    assert r.mean_anomaly_deg_day == pytest.approx(s.mdot * per_day, rel=1e-6)
    assert r.raan_deg_day == pytest.approx(0.9856, abs=0.01)  # sun-synchronous


def test_reepoch_far_back_has_a_valid_tle_near_the_arc():
    res = simulate(CLEAN.replace(run={"start": "2023-09-30T10:00:00Z", "duration_s": 60.0}))
    assert res.tle.satnum == 57192
    assert abs(res.tle.epoch_utc - parse_utc("2023-09-30T09:00:00Z")) < np.timedelta64(1, "ms")
    assert "re-epoched by J2 secular rates" in res.case["orbit"]["tle_note"]
    assert "not Avion-Kaluga-650's own elements" in res.case["orbit"]["tle_note"]


# --------------------------------------------------------------------------- the readings


def test_readings_recomputed_from_the_files_leave_exactly_the_noise(tmp_path):
    spec = CLEAN.replace(bias_drift={"enabled": True}, dipole={"enabled": True})  # both enter truth.csv
    res = simulate(spec, tmp_path)
    tel = read_telemetry(tmp_path / "telemetry.csv")
    truth = read_truth(tmp_path / "truth.csv", epoch0=res.epoch0)
    case = load_case(tmp_path / "case.toml")
    env = environment_at(case.tle, res.epoch0, truth.t_s)
    model = dyn.reading(truth.q, env.b_gcrf_nT, tel.onehot(), case.truth["k"], truth.bias_nT)
    residual = tel.value - model
    np.testing.assert_allclose(residual, res.noise, rtol=0, atol=1e-9 * np.abs(tel.value).max())
    assert np.std(res.noise) == pytest.approx(1.0, rel=0.15)
    assert np.ptp(truth.bias_nT[:, 0]) > 1.0  # the drift is really there


def test_sensing_axes_read_along_their_tilted_gained_rows_and_off_leave_the_files_as_they_were(tmp_path):
    """[sensing]: axis a reads k ((1 + g_a) s_a · A B + ΔB[a]), the rows written to case.toml's [truth.sensing];
    recomputed from the files the readings leave exactly the noise.  Zeros draw nothing: the same bytes."""
    spec = CLEAN.replace(sensing={"gain_error": 0.02, "misalignment_deg": 1.0})
    res = simulate(spec, tmp_path / "on")
    tel = read_telemetry(tmp_path / "on" / "telemetry.csv")
    truth = read_truth(tmp_path / "on" / "truth.csv", epoch0=res.epoch0)
    case = load_case(tmp_path / "on" / "case.toml")
    sensing = case.truth["sensing"]
    T = np.asarray(sensing["gains"])[:, None] * np.asarray(sensing["axes_body"])
    assert np.allclose(np.linalg.norm(sensing["axes_body"], axis=1), 1.0)
    tilt = np.degrees(np.arccos(np.diag(np.asarray(sensing["axes_body"]))))
    np.testing.assert_allclose(tilt, sensing["tilt_deg"], rtol=1e-9)
    assert 0.1 < np.max(tilt) < 5.0 and 0.001 < np.max(np.abs(np.asarray(sensing["gains"]) - 1.0)) < 0.1
    env = environment_at(case.tle, res.epoch0, truth.t_s)
    b_body = np.asarray(att.rotate(truth.q, env.b_gcrf_nT))
    ax = tel.axis
    model = case.truth["k"] * (np.einsum("nj,nj->n", T[ax], b_body) + truth.bias_nT[np.arange(len(ax)), ax])
    np.testing.assert_allclose(tel.value - model, res.noise, rtol=0, atol=1e-9 * np.abs(tel.value).max())
    plain = simulate(CLEAN, tmp_path / "plain")
    assert np.abs(res.value_clean - plain.value_clean).max() > 10.0 * case.truth["noise_sigma"]
    simulate(CLEAN.replace(sensing={"gain_error": 0.0, "misalignment_deg": 0.0}), tmp_path / "zero")
    assert _bytes(tmp_path / "zero") == _bytes(tmp_path / "plain")
    assert "sensing" not in load_case(tmp_path / "plain" / "case.toml").truth


def test_field_error_reaches_the_readings_with_its_rms():
    spec = CLEAN.replace(field_error={"enabled": True, "rms_nT": 30.0})
    res = simulate(spec)
    env = environment_at(res.tle, res.epoch0, res.t_true_s)
    db = res.b_true_gcrf_nT - env.b_gcrf_nT
    assert res.stats["field_error_nT_rms"] == pytest.approx(30.0, rel=1e-9)
    assert np.sqrt(np.mean(np.sum(db ** 2, axis=1))) == pytest.approx(30.0, rel=0.02)
    clean = simulate(CLEAN)
    assert np.abs(res.value_clean - clean.value_clean).max() > 0.3  # ~k x 30 nT


def test_outliers_and_rounding():
    res = simulate(CLEAN.replace(sensor={"outlier_fraction": 0.01, "outlier_sigma": 200.0, "round_to_counts": True}))
    assert np.count_nonzero(res.outlier) == 3
    assert np.all(res.value == np.rint(res.value))
    assert np.abs(res.value - (res.value_clean + res.noise + res.outlier)).max() <= 0.5


def test_round_robin_pattern_and_gaps():
    spec = CLEAN.replace(sensor={"gap_spans_s": ((100.0, 130.0),), "gap_count": 2, "gap_length_s": 20.0,
                                 "first_axis": "y"})
    res = simulate(spec)
    t = res.t_s
    assert np.all(t == np.round(t))  # 1 Hz stamps on whole seconds
    np.testing.assert_array_equal(res.axis, (1 + t.astype(int)) % 3)  # y, z, x, ... through the gaps
    assert not np.any((t >= 100.0) & (t < 130.0))
    dropped = 300 - len(t)
    assert 30 < dropped <= 70
    assert len(res.stats["gaps_s"]) == 3


def test_all_axes_sampling():
    res = simulate(CLEAN.replace(run={"duration_s": 10.0}, sensor={"sampling": "all-axes", "rate_hz": 0.5}))
    assert len(res.t_s) == 15
    np.testing.assert_array_equal(res.axis, np.tile([0, 1, 2], 5))
    np.testing.assert_allclose(res.t_s[:6], [0.0, 0.001, 0.002, 2.0, 2.001, 2.002])


def test_jitter_moves_the_true_instant_and_the_reading_with_it():
    res = simulate(CLEAN.replace(sensor={"jitter_s": 0.05}))
    dt = res.t_true_s - res.t_s
    assert np.std(dt) == pytest.approx(0.05, rel=0.15)
    # the clean reading minus the model at the recorded stamp ~ dy/dt * (t_true - t_rec)
    env = environment_at(res.tle, res.epoch0, res.t_s)
    oh = res.onehot
    bias = res.bias_nT
    k = res.spec.sensor.k
    y_rec = dyn.reading(res.q, env.b_gcrf_nT, oh, k, bias)
    y_next = dyn.reading(np.roll(res.q, -1, 0), np.roll(env.b_gcrf_nT, -1, 0), oh, k, bias)
    y_prev = dyn.reading(np.roll(res.q, 1, 0), np.roll(env.b_gcrf_nT, 1, 0), oh, k, bias)
    dydt = (y_next - y_prev) / 2.0
    inner = slice(1, -1)
    moved = (res.value_clean - y_rec)[inner]
    predicted = (dydt * dt)[inner]
    assert np.corrcoef(moved, predicted)[0, 1] > 0.99
    assert np.abs(moved - predicted).max() < 0.05 * np.abs(predicted).max() + 1e-3


# --------------------------------------------------------------------------- the integrator


def test_torque_free_motion_conserves_energy_and_momentum():
    spec = CLEAN.replace(run={"duration_s": 3600.0}, initial={"omega_deg_s": (1.0, -0.8, 2.0)},
                         dynamics={"gravity_gradient": False})
    res = simulate(spec)
    inertia = dyn.Inertia(np.array([0.119, 0.084, 0.050]))
    x = res.x
    e = dyn.energy_J(x, inertia)
    h = dyn.angular_momentum_gcrf(x, inertia)
    assert np.abs(e / e[0] - 1.0).max() < 1e-9
    assert np.linalg.norm(h - h[0], axis=1).max() / np.linalg.norm(h[0]) < 1e-9
    assert np.ptp(x[:, 4]) > 0.1 * np.abs(x[:, 4]).max()  # ω really moves in body axes (not trivial)


def test_casadi_and_numpy_right_hand_sides_agree():
    spec = Spec().replace(run={"duration_s": 120.0})
    a = simulate(spec)
    b = simulate(spec.replace(dynamics={"rhs": "numpy"}))
    assert att.error_angle_rad(a.q, b.q).max() < 1e-7


# --------------------------------------------------------------------------- determinism and the files


def _bytes(folder: Path) -> dict:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def test_same_seed_same_bytes_other_seed_other_bytes(tmp_path):
    spec = Spec().replace(run={"duration_s": 120.0}, spacecraft={"detector_axis_body": (0.0, 0.0, 1.0)},
                          sensor={"gap_count": 1, "gap_length_s": 10.0, "jitter_s": 0.01, "outlier_fraction": 0.02},
                          flare={"enabled": True, "peak_utc": "2024-02-22T22:26:00Z"})
    simulate(spec, tmp_path / "a")
    simulate(spec, tmp_path / "b")
    simulate(spec.replace(run={"seed": 2}), tmp_path / "c")
    a, b, c = _bytes(tmp_path / "a"), _bytes(tmp_path / "b"), _bytes(tmp_path / "c")
    assert set(a) == {"case.toml", "telemetry.csv", "truth.csv", "counts.csv"}
    assert a == b
    assert all(a[name] != c[name] for name in a)
    case = load_case(tmp_path / "a")
    assert case.counts_path.name == "counts.csv"
    assert case.sigma == pytest.approx(math.sqrt(1.0 + 1.0 / 12.0))
    assert a["counts.csv"].startswith(b"time_utc,counts\n")


def _numbers_and_text(path: Path) -> tuple[list[str], np.ndarray]:
    """A file's text with every number taken out, and the numbers."""
    number = re.compile(r"(?<![\w.:-])-?\d+\.\d+(?:[eE][-+]?\d+)?|(?<![\w.:-])-?\d+[eE][-+]?\d+")
    text = path.read_text()
    return number.split(text), np.array([float(x) for x in number.findall(text)])


def test_shipped_short_case_regenerates(tmp_path):
    # The readings (whole counts) regenerate bit for bit; the truth and the realised statistics to the
    # rounding of the numpy/scipy release installed (numpy 2.4.6 moved the last digit of a few truth values
    # against the release the case was made with: 1.5e-14 at most)
    folder = CASES / "avion-2023-09-30"
    simulate_spec(folder / "spec.toml", tmp_path)
    assert (tmp_path / "telemetry.csv").read_bytes() == (folder / "telemetry.csv").read_bytes()
    for name in ("case.toml", "truth.csv"):
        text_new, numbers_new = _numbers_and_text(tmp_path / name)
        text_old, numbers_old = _numbers_and_text(folder / name)
        assert text_new == text_old, name
        np.testing.assert_allclose(numbers_new, numbers_old, rtol=1e-11, atol=1e-13, err_msg=name)


def test_shipped_short_case_carries_the_published_truth():
    case = load_case(CASES / "avion-2023-09-30")
    assert case.truth["k"] == 0.0431
    assert case.truth["bias_nT"] == [-12463.0, -9492.0, -10948.0]
    q = np.array([0.453, -0.648, 0.117, -0.602])
    np.testing.assert_allclose(case.truth["q0"], q / np.linalg.norm(q), rtol=1e-12)
    tel = read_telemetry(case.telemetry_path)
    assert len(tel) == 900 and tel.counts_per_axis() == (300, 300, 300)


@pytest.mark.slow
@pytest.mark.parametrize("name, compared_s", [("avion-2024-02-22-flare", 3600.0), ("avion-24h", 3600.0)])
def test_shipped_long_cases_regenerate(tmp_path, name, compared_s):
    """The shipped long cases from their specs, as far as floating-point rounding lets them be compared.

    The motion under the dipole torque is chaotic: a last-bit difference (another numpy/scipy release:
    numpy 2.4.6 against the releases the files were made with) grows tenfold every ~2000 s, 3.5e-7 in the
    quaternion after 1 h, O(1) after 4-5 h of the 24-h case.  So: bit for bit within one environment
    (`test_same_seed_same_bytes_other_seed_other_bytes`), and here the truth within 1e-5 and the readings
    within one count (at most 0.2 % of them) over the first ``compared_s``, the times and axes exactly,
    the count-rate file bit for bit, and case.toml but for the statistics of the whole realised motion.
    """
    folder = CASES / name
    simulate_spec(folder / "spec.toml", tmp_path)
    new, old = read_truth(tmp_path / "truth.csv"), read_truth(folder / "truth.csv")
    keep = old.t_s <= compared_s
    assert np.array_equal(new.t_s, old.t_s)
    for what in ("q", "omega_body_rad_s", "bias_nT", "dipole_Am2"):
        scale = np.abs(getattr(old, what)[keep]).max()
        np.testing.assert_allclose(getattr(new, what)[keep], getattr(old, what)[keep], rtol=0,
                                   atol=1e-5 * max(scale, 1e-12), err_msg=what)
    rows_new = [line.split(",") for line in (tmp_path / "telemetry.csv").read_text().splitlines()]
    rows_old = [line.split(",") for line in (folder / "telemetry.csv").read_text().splitlines()]
    assert len(rows_new) == len(rows_old) and rows_new[0] == rows_old[0]
    assert [r[:2] for r in rows_new] == [r[:2] for r in rows_old]
    n = 1 + int(np.sum(keep))
    diff = np.array([float(a[2]) - float(b[2]) for a, b in zip(rows_new[1:n], rows_old[1:n])])
    assert np.abs(diff).max() <= 1.0 and np.mean(diff != 0) <= 0.002
    if (folder / "counts.csv").exists():
        assert (tmp_path / "counts.csv").read_bytes() == (folder / "counts.csv").read_bytes()
    _assert_same_case_toml(tmp_path / "case.toml", folder / "case.toml", skip=_REALISED_MOTION)


#: case.toml's figures of the whole realised motion, which follow the chaotic trajectory past the first hour.
_REALISED_MOTION = frozenset({"rate_deg_s_min_max", "quaternion_norm_error_max", "dipole_Am2_norm_min_mean_max",
                              "nfev"})


def _assert_same_case_toml(new: Path, old: Path, skip: frozenset) -> None:
    """The same tables, keys and values (floats to 1e-9, relative) but for the keys ``skip``."""
    import tomllib

    def compare(a, b, where):
        if isinstance(b, dict):
            assert isinstance(a, dict) and set(a) == set(b), where
            for key in b:
                if key not in skip:
                    compare(a[key], b[key], f"{where}.{key}")
        elif isinstance(b, list):
            assert isinstance(a, list) and len(a) == len(b), where
            for i, (x, y) in enumerate(zip(a, b)):
                compare(x, y, f"{where}[{i}]")
        elif isinstance(b, float):
            assert a == pytest.approx(b, rel=1e-9, abs=1e-12), where
        else:
            assert a == b, where

    compare(tomllib.loads(new.read_text()), tomllib.loads(old.read_text()), old.name)


# --------------------------------------------------------------------------- spec validation


def _spec_error(tmp_path, text: str) -> str:
    path = tmp_path / "spec.toml"
    path.write_text(text)
    with pytest.raises(CaseError) as info:
        load_spec(path)
    msg = str(info.value)
    assert "\n" not in msg
    assert msg.startswith(str(path))
    return msg


def test_spec_unknown_key_suggests(tmp_path):
    msg = _spec_error(tmp_path, 'name = "x"\n[sensor]\nnoise_sigm = 1.0\n')
    assert "noise_sigm" in msg and "did you mean 'noise_sigma'" in msg and ":3:" in msg


def test_spec_unknown_table_suggests(tmp_path):
    msg = _spec_error(tmp_path, '[sensr]\nk = 0.04\n')
    assert "did you mean 'sensor'" in msg


def test_spec_wrong_types(tmp_path):
    assert "rate_hz" in _spec_error(tmp_path, '[sensor]\nrate_hz = "1 Hz"\n')
    assert "expected true or false" in _spec_error(tmp_path, '[dipole]\nenabled = 1\n')
    assert "round-robin" in _spec_error(tmp_path, '[sensor]\nsampling = "round robin"\n')
    assert "start" in _spec_error(tmp_path, 'start = "yesterday"\n')
    assert "detector_axis_body" in _spec_error(tmp_path, '[flare]\nenabled = true\n')


def test_spec_defaults_and_seed_override(tmp_path):
    path = tmp_path / "spec.toml"
    path.write_text('name = "x"\nseed = 5\nstart = 2024-02-22T22:25:00Z\nduration_s = 30\n')
    spec = load_spec(path)
    assert spec.run.seed == 5 and spec.run.start == "2024-02-22T22:25:00Z"
    assert spec.dipole.enabled and spec.field_error.enabled  # a default spec is a realistic case
    res = simulate_spec(path, None, seed=7)
    assert res.spec.run.seed == 7 and res.case["truth"]["seed"] == 7
