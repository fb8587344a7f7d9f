"""The report: made from a tiny fake output folder (synthetic Estimates written by smoother.outputs), no solver run."""

from __future__ import annotations

import json

import numpy as np
import pytest

from smoother import attitude as att
from smoother.errors import SolverError
from smoother.outputs import write_attitude_csv, write_params_json
from smoother.results import Estimate, ParameterSeries
from smoother.telemetry import write_telemetry, write_truth
from smoother.times import add_seconds, format_utc

EPOCH = np.datetime64("2024-02-22T22:25:00", "ns")
TLE = ("1 57192U 23091AC  24053.89236111  .00006122  00000-0  41742-3 0  9996",
       "2 57192  97.6293 107.1596 0019494 152.5039 140.0857 15.06449074 36131")
N = 600
K = 0.0431
BIAS = np.array([-12463.0, -9492.0, -10948.0])


def _truth_q(t_s):
    """Spin at 1.5 deg/s about a body axis near z, that axis 40 deg from the Sun (the detector sees it)."""
    from scipy.spatial.transform import Rotation

    from smoother.sun import sun_direction_gcrf

    w = np.array([0.08, -0.05, 1.0])
    w /= np.linalg.norm(w)
    sun = sun_direction_gcrf(np.array([EPOCH]))[0]
    perp = np.cross(sun, [0.0, 0.0, 1.0])
    perp /= np.linalg.norm(perp)
    h = np.cos(np.deg2rad(40)) * sun + np.sin(np.deg2rad(40)) * perp
    # the quaternion is that of the rotation carrying body vectors into GCRF (smoother.attitude)
    q0 = Rotation.align_vectors([h], [w])[0].as_quat()
    return att.multiply(att.from_rotvec(np.outer(np.deg2rad(1.5) * t_s, w)), np.broadcast_to(q0, (len(t_s), 4)))


def _estimate(method, t_s, q_true, err_deg, sigma_deg, series=False, stats=None):
    n = len(t_s)
    rng = np.random.default_rng(len(method))
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    q = att.multiply(att.from_rotvec(axis * np.deg2rad(err_deg)[:, None]), q_true)
    cov = np.deg2rad(sigma_deg)[:, None, None] ** 2 / 3.0 * np.eye(3)
    if series:
        knots = t_s[::10]
        bias = ParameterSeries(knots, BIAS + rng.normal(0, 20, (len(knots), 3)), np.full((len(knots), 3), 30.0),
                               constant=False)
        dip = ParameterSeries(knots, np.tile([0.015, -0.01, 0.02], (len(knots), 1)),
                              np.full((len(knots), 3), 0.004), constant=False)
    else:
        bias = ParameterSeries(np.array([0.0]), BIAS[None] + 5.0, np.full((1, 3), 3.0))
        dip = ParameterSeries(np.array([0.0]), np.array([[0.015, -0.01, 0.02]]), np.full((1, 3), 0.002))
    return Estimate(method=method, epoch0=EPOCH, t_s=t_s, q=q,
                    omega_body_rad_s=np.tile(np.deg2rad([0.12, -0.08, 1.5]), (n, 1)), cov_att_rad2=cov,
                    sigma_omega_rad_s=np.full((n, 3), 1e-4), k=K, sigma_k=1e-5, bias_nT=bias, dipole_Am2=dip,
                    residual=rng.normal(0, 1.0, n), sigma_meas=1.0, status="Solve_Succeeded", success=True,
                    stats=stats or {"wall_s": 1.0})


@pytest.fixture
def fake_case(tmp_path):
    """A 600-s case (telemetry, truth, counts) and an out folder with smoother and ekf runs; ekf-rts missing."""
    folder = tmp_path / "case"
    folder.mkdir()
    t_s = np.arange(N, dtype=float)
    q_true = _truth_q(t_s)
    axis = np.arange(N) % 3
    rng = np.random.default_rng(3)
    write_telemetry(folder / "telemetry.csv", EPOCH, t_s, axis, rng.normal(-500, 300, N))
    write_truth(folder / "truth.csv", EPOCH, t_s, q_true, np.tile(np.deg2rad([0.12, -0.08, 1.5]), (N, 1)),
                BIAS, np.array([0.015, -0.01, 0.02]))
    counts = rng.poisson(20 + 500 * np.exp(-np.abs(t_s - 200) / 300))
    (folder / "counts.csv").write_text(
        "time_utc,counts\n" + "".join(f"{t},{c}\n" for t, c in zip(format_utc(add_seconds(EPOCH, t_s)), counts)))
    (folder / "case.toml").write_text(f"""name = "tiny"
telemetry = "telemetry.csv"
[orbit]
tle = ["{TLE[0]}", "{TLE[1]}"]
[spacecraft]
inertia_kg_m2 = [0.119, 0.084, 0.050]
detector_axis_body = [0.0, 0.0, 1.0]
[measurement]
sigma = 1.0
[detector]
counts = "counts.csv"
[truth]
k = {K}
""")
    out = tmp_path / "out"
    smoother_stats = {"total_wall_s": 12.5, "seed": {"cost_history": [5e6, 1e6, 2e5, 9e4, 9e4]},
                      "attempts": [{"candidate": 0, "status": "Solve_Succeeded", "stages": [
                          {"length_s": 150.0, "iterations": 20, "chi2": 3.0},
                          {"length_s": 300.0, "iterations": 15, "chi2": 1.5},
                          {"length_s": 600.0, "iterations": 9, "chi2": 1.05}]}],
                      "events": ["an event worth a note"], "warnings": ["a weakly observable arc"],
                      "observability": {"verdict": "weakly determined"}}
    est_s = _estimate("smoother", t_s, q_true, np.full(N, 0.3), np.full(N, 0.5), stats=smoother_stats)
    # a filter: 20 deg error at the start, converging in ~100 s
    err_f = 0.4 + 20.0 * np.exp(-t_s / 30.0)
    est_f = _estimate("ekf", t_s, q_true, err_f, 0.5 + 25.0 * np.exp(-t_s / 30.0), series=True)
    for est in (est_s, est_f):
        write_attitude_csv(out / est.method / "attitude.csv", est)
        write_params_json(out / est.method / "params.json", est, {"case": "tiny"})
    return folder / "case.toml", out, err_f


def _failing_runs(monkeypatch) -> list:
    """Make every method run fail as a diverged solve; returns the list of methods run, in order."""
    from smoother import pipeline

    calls = []

    def fake_run(case_path, method, out_dir, resume=False, quiet=False):
        calls.append(method)
        raise SolverError(f"{case_path}: {method} did not produce a trusted result: diverged", status="diverged")

    monkeypatch.setattr(pipeline, "run_case", fake_run)
    return calls


def test_make_report_from_files(fake_case, monkeypatch):
    from smoother.report import make_report

    case_file, out, err_f = fake_case
    calls = _failing_runs(monkeypatch)
    html = make_report(case_file, out)
    assert calls == ["ekf-rts"]          # only the missing method is run
    assert html == out / "report.html"
    text = html.read_text()
    assert text.startswith("<!DOCTYPE html>") and "data:image/png;base64," in text
    expected = {"fig_readings", "fig_residuals", "fig_cost", "fig_quaternion", "fig_rates", "fig_bias",
                "fig_dipole", "fig_errors", "fig_sun_angle", "fig_counts"}
    for name in expected:
        assert (out / f"{name}.png").stat().st_size > 10_000, name
        assert f"{name}.png" in text
    comp = json.loads((out / "comparison.json").read_text())
    assert set(comp["methods"]) == {"smoother", "ekf", "ekf-rts"}
    assert set(comp["figures"]) == {f"{n}.png" for n in expected}
    assert comp["has_truth"] and comp["has_counts"] and comp["k_true"] == K
    s, f, r = (comp["methods"][m] for m in ("smoother", "ekf", "ekf-rts"))
    for key in ("status", "success", "k", "sigma_k", "bias_nT", "sigma_bias_nT", "dipole_Am2", "sigma_dipole_Am2",
                "residual_rms", "att_err_rms_deg", "att_err_max_deg", "rate_err_rms_deg_s", "convergence_s",
                "wall_s", "count_fit"):
        assert key in s, key
    assert s["source"] == "files" and s["success"] is True
    assert s["att_err_rms_deg"] == pytest.approx(0.3, abs=1e-3)
    assert s["convergence_s"] == 0.0 and s["wall_s"] == 12.5
    # the filter's error falls below 2 deg when 20 exp(-t/30) < 1.6: t = 30 ln(12.5) = 75.8 s
    assert f["convergence_s"] == pytest.approx(np.ceil(30 * np.log(20 / 1.6)), abs=1.0)
    assert f["bias_nT"]["kind"] == "series"
    assert set(s["count_fit"]) >= {"correlation", "offset_deg", "sigma_offset_deg"}
    assert r["success"] is False and "diverged" in r["error"] and r["source"] == "missing"
    assert "diverged" in text and "an event worth a note" in text
    assert "warning: a weakly observable arc" in text and s["observability"] == "weakly determined"


def test_make_report_survives_no_results(tmp_path, fake_case, monkeypatch):
    from smoother import pipeline
    from smoother.report import make_report

    case_file, _, _ = fake_case

    def boom(*args, **kwargs):
        raise RuntimeError("solver exploded")

    monkeypatch.setattr(pipeline, "run_case", boom)
    html = make_report(case_file, tmp_path / "empty", methods=("smoother",))
    comp = json.loads((tmp_path / "empty" / "comparison.json").read_text())
    assert "RuntimeError: solver exploded" in comp["methods"]["smoother"]["error"]
    assert "solver exploded" in html.read_text()


def test_report_rerun_runs_every_method_again(fake_case, monkeypatch):
    """`smoother report CASE --rerun` (the README's main command) re-runs the methods whose results exist."""
    from smoother import cli

    case_file, out, _ = fake_case
    calls = _failing_runs(monkeypatch)
    assert cli.main(["report", str(case_file), "--out", str(out), "--rerun"]) == 0
    assert calls == ["smoother", "ekf", "ekf-rts"]
    calls.clear()
    assert cli.main(["report", str(case_file), "--out", str(out)]) == 0
    assert calls == ["ekf-rts"]                   # without it only the missing result is made
