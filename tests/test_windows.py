"""The sliding-window smoother: the plan, the arrival cost against the batch solution, stitching, resume.

The central check (issue: "a wrong arrival cost makes a moving-horizon
estimator worse than a Kalman filter"): on a model-consistent arc, windows
chained by `covariance.arrival_prior` end with exactly the batch solution of the
whole span (the last window holds all the information), and every earlier
window differs from the batch solution by less than its own 1-sigma.
"""

from __future__ import annotations

import dataclasses
import json
import shutil

import numpy as np
import pytest

from smoother import attitude as att
from smoother import covariance
from smoother import dynamics as dyn
from smoother import nlp
from smoother import smoother as sm
from smoother import windows as wn
from smoother.case import load_case
from smoother.errors import SmootherError
from smoother.evaluate import errors
from smoother.pipeline import build_arc
from smoother.settings import SeedSettings, SmootherSettings, WindowSettings
from smoother.simulator import simulate_spec
from smoother.telemetry import read_truth
from test_nlp import SPEC, _truth_initial

INTERVAL_S = 20.0


@pytest.fixture(scope="module")
def arc_20min(tmp_path_factory):
    """A model-consistent 20-min arc whose readings (0..1200 s) end on a shooting node."""
    d = tmp_path_factory.mktemp("windows")
    (d / "spec.toml").write_text(SPEC.format(duration=1201.0))
    simulate_spec(d / "spec.toml", d / "case")
    case = load_case(d / "case" / "case.toml")
    return case, build_arc(case), read_truth(d / "case" / "truth.csv")


def test_plan_covers_the_arc_with_aligned_windows_and_disjoint_cores():
    t = np.concatenate([np.arange(0.0, 5000.0), np.arange(6000.0, 8000.0)])   # a 1000-s gap
    ws = WindowSettings(length_s=1800.0, overlap_s=600.0, max_gap_s=600.0)
    plan = wn.plan(t, ws, INTERVAL_S)
    assert {w.segment for w in plan} == {0, 1}
    for g in (0, 1):
        seg = [w for w in plan if w.segment == g]
        inside = t[(t >= seg[0].start_s) & (t <= seg[-1].stop_s)]
        assert seg[0].first and not any(w.first for w in seg[1:])
        assert seg[0].start_s == inside[0] and seg[-1].stop_s == inside[-1]
        for a, b in zip(seg[:-1], seg[1:]):
            assert (b.start_s - a.start_s) % INTERVAL_S == 0          # starts on a node of the window before
            assert a.stop_s - b.start_s == pytest.approx(ws.overlap_s)
            assert a.core_stop_s == b.core_start_s                    # cores partition the segment
        for w in seg:
            if len(seg) > 1:
                assert ws.overlap_s < w.stop_s - w.start_s <= ws.length_s
            else:                                                      # a short segment is one window
                assert w.stop_s - w.start_s <= ws.length_s + ws.overlap_s
            assert w.grid_stop_s >= w.stop_s and (w.grid_stop_s - w.start_s) % INTERVAL_S == 0


def test_sqrt_information_is_a_pseudo_inverse_factor():
    rng = np.random.default_rng(3)
    A = rng.normal(size=(14, 13)) * np.logspace(-6, 1, 14)[:, None]      # rank 13, wildly scaled
    cov = A @ A.T
    R = covariance.sqrt_information(cov)
    assert R.shape == (14, 14) and np.sum(np.any(R != 0, axis=1)) == 13
    # on the range of cov, RᵀR inverts it
    x = A @ rng.normal(size=13)
    np.testing.assert_allclose(cov @ (R.T @ R) @ x, x, rtol=1e-6, atol=1e-9 * np.linalg.norm(x))


def _chain(arc, truth, inertia, settings, ws, dipole="constant"):
    """Windows from a truth-initialised first window, each next one with the arrival cost; and the batch."""
    plan = wn.plan(arc.t_s, ws, INTERVAL_S)
    settings = nlp.with_step_for(settings, np.hstack([truth.q, truth.omega_body_rad_s]))
    results, prev = [], None
    for w in plan:
        sub = arc.slice(w.start_s, w.stop_s)
        layout, model = wn._layout(sub, w, settings), wn._model(w, settings, dipole)
        if prev is None:
            sol = nlp.solve(sub, inertia, settings, model, _truth_initial(sub, truth, layout, model), 1.0,
                            layout=layout)
        else:
            prior, _ = covariance.arrival_prior(prev, w.start_s)
            init = nlp.initial_from(prev, layout, model, arc, inertia, settings.max_step_s)
            sol = nlp.solve(sub, inertia, settings, model, init, 1.0, prior=prior, layout=layout)
        assert sol.success, sol.status
        results.append(wn._result(w, sol, sub, 1.0, True, {}))
        prev = sol
    layout = nlp.make_layout(arc.t_s, INTERVAL_S, settings.max_step_s)
    model = nlp.make_model(settings, arc.t_s[0], arc.t_s[-1], dipole)
    batch = nlp.solve(arc, inertia, settings, model, _truth_initial(arc, truth, layout, model), 1.0, layout=layout)
    return results, covariance.to_estimate(batch, arc, 1.0, "smoother", {}), batch, prev


@pytest.mark.parametrize("panels", ["off", "on"], ids=["walk", "with-panel-faces"])
def test_arrival_cost_chain_ends_at_the_batch_solution(arc_20min, panels):
    case, arc, truth = arc_20min
    settings = SmootherSettings(dipole="constant", bias="constant", sigma_torque_Nm=0.0, panels=panels)
    ws = WindowSettings(length_s=600.0, overlap_s=300.0)
    results, eb, batch, last_sol = _chain(arc, truth, dyn.Inertia(case.inertia_kg_m2), settings, ws)
    assert len(results) == 3
    last = results[-1]
    # the last window holds all the information: its parameters are the batch's
    assert last.k == pytest.approx(batch.k, abs=0.05 * eb.sigma_k)
    if panels == "off":
        np.testing.assert_allclose(last.dipole.value[0], batch.m_knots[0], atol=0.05 * eb.dipole_Am2.sigma[0].max())
    else:   # the faces ride in the arrival cost too (their prior applied once, in the first window): the
        # last window's are the batch's within a small fraction of a sigma (measured 0.013 median, 0.039 max;
        # 0.10 and 0.17 while every window applied the prior again)
        sig_faces = np.asarray(eb.stats["panel_dipoles_Am2"]["sigma"])
        assert np.all(np.abs(last_sol.d_faces - batch.d_faces) < 0.08 * sig_faces)
        idx = np.searchsorted(eb.t_s, last.t_s - 1e-6)
        assert np.all(np.abs(last.dipole.value - eb.dipole_Am2.value[idx]) < 0.25 * eb.dipole_Am2.sigma[idx])
    for r in results:
        core = wn._core(r)
        idx = np.searchsorted(eb.t_s, r.t_s[core] - 1e-6)
        diff = att.error_angle_rad(r.q[core], eb.q[idx])
        sig_w = np.sqrt(np.trace(r.cov_att[core], axis1=1, axis2=2))
        # less data than the batch: the difference has variance P_window - P_batch < P_window
        assert np.sqrt(np.mean(diff ** 2)) < np.sqrt(np.mean(sig_w ** 2)), r.window
        assert np.all(sig_w >= 0.9 * eb.sigma_att_rad[idx])            # never more confident than the batch
    core = wn._core(last)
    idx = np.searchsorted(eb.t_s, last.t_s[core] - 1e-6)
    assert np.max(att.error_angle_rad(last.q[core], eb.q[idx]) / eb.sigma_att_rad[idx]) < 0.1


@pytest.mark.parametrize("panels", ["off", "on"], ids=["walk", "with-panel-faces"])
def test_the_filter_run_on_from_a_window_tracks_the_truth_and_warm_starts_the_next(arc_20min, panels):
    """`filter_track`: the filter from the last node with the solution's covariance follows the truth over
    the next window's new readings, and the next window's solve from it lands in a few iterations."""
    case, arc, truth = arc_20min
    inertia = dyn.Inertia(case.inertia_kg_m2)
    settings = nlp.with_step_for(SmootherSettings(dipole="constant", bias="constant", panels=panels),
                                 np.hstack([truth.q, truth.omega_body_rad_s]))
    plan = wn.plan(arc.t_s, WindowSettings(length_s=600.0, overlap_s=300.0), INTERVAL_S)
    w0, w1 = plan[0], plan[1]
    sub = arc.slice(w0.start_s, w0.stop_s)
    layout, model = wn._layout(sub, w0, settings), wn._model(w0, settings, "constant")
    sol = nlp.solve(sub, inertia, settings, model, _truth_initial(sub, truth, layout, model), 1.0, layout=layout)
    track = sm.filter_track(sol, arc, w1.stop_s, inertia, settings, 1.0)
    # kept on the solution by its inputs (the next window's is run beside this one's covariances)
    assert sm.filter_track(sol, arc, w1.stop_s, inertia, settings, 1.0) is track
    other = sm.filter_track(sol, arc, w1.stop_s, inertia, dataclasses.replace(settings, sigma_bias_nT=1.0), 1.0)
    assert other is not track and not np.array_equal(other.c, track.c)
    t_e = sol.layout.node_t_s[-1]
    assert track.t_s[0] == pytest.approx(t_e) and track.t_s[-1] == pytest.approx(w1.stop_s)
    # it starts where the solution ends, with its covariance: within the solution's sigma there (after the
    # first update), and follows the truth within three of them (the faces are barely seen in 10 min: ~1 deg)
    sig_end = np.sqrt(np.trace(covariance.to_estimate(sol, sub, 1.0, "smoother", {}).cov_att_rad2[-1]))
    assert att.error_angle_rad(track.x[0, :4], sol.x_nodes[-1, :4]) < sig_end
    idx = np.searchsorted(truth.t_s, track.t_s - 1e-6)
    err = att.error_angle_rad(track.x[:, :4], truth.q[idx])
    assert np.max(err) < 3.0 * sig_end, (np.degrees(np.max(err)), np.degrees(sig_end))
    bias_err = np.abs(track.c / sol.k - np.array([-12463.0, -9492.0, -10948.0]))
    assert np.max(bias_err) < 60.0, np.max(bias_err, axis=0)     # the filter lets it walk (5 nT/√s)
    sub1 = arc.slice(w1.start_s, w1.stop_s)
    lay1, mod1 = wn._layout(sub1, w1, settings), wn._model(w1, settings, "constant")
    prior, _ = covariance.arrival_prior(sol, w1.start_s)
    init = nlp.initial_from(sol, lay1, mod1, arc, inertia, settings.max_step_s, track=track)
    sol1 = nlp.solve(sub1, inertia, settings, mod1, init, 1.0, prior=prior, layout=lay1)
    assert sol1.success and sol1.iterations <= 15, (sol1.status, sol1.iterations)


def test_a_smoothed_prior_would_be_overconfident(arc_20min):
    """The arrival cost is the filtered estimate: looser than the previous window's smoothed one."""
    case, arc, truth = arc_20min
    settings = SmootherSettings(dipole="constant", bias="constant", sigma_torque_Nm=0.0)
    ws = WindowSettings(length_s=600.0, overlap_s=300.0)
    w = wn.plan(arc.t_s, ws, INTERVAL_S)[0]
    sub = arc.slice(w.start_s, w.stop_s)
    layout, model = wn._layout(sub, w, settings), wn._model(w, settings, "constant")
    sol = nlp.solve(sub, dyn.Inertia(case.inertia_kg_m2), settings, model, _truth_initial(sub, truth, layout, model),
                    1.0, layout=layout)
    t_next = w.start_s + ws.length_s - ws.overlap_s
    _, cov_f = covariance.arrival_prior(sol, t_next)
    A = covariance._z0_map(sol, t_next)
    cov_s = A @ covariance.covariance(sol) @ A.T
    # k and the dipole: the filtered variance (readings before t_next only) exceeds the smoothed one
    assert cov_f[7, 7] > 2.0 * cov_s[7, 7]
    assert np.all(np.diag(cov_f)[11:] > np.diag(cov_s)[11:])


@pytest.fixture(scope="module")
def windowed_run(arc_20min, tmp_path_factory):
    case, arc, truth = arc_20min
    folder = tmp_path_factory.mktemp("checkpoints")
    settings = SmootherSettings(dipole="constant", bias="constant", sigma_torque_Nm=0.0)
    seed = SeedSettings(population=120, generations=40)
    ws = WindowSettings(length_s=600.0, overlap_s=300.0)
    inertia = dyn.Inertia(case.inertia_kg_m2)
    est = wn.smooth_windows(arc, inertia, settings, seed, ws, checkpoint_dir=folder)
    return est, folder, (arc, inertia, settings, seed, ws), truth


def test_windowed_run_is_accurate_continuous_and_covers_every_reading(windowed_run):
    est, folder, (arc, *_), truth = windowed_run
    assert est.success and est.stats["n_windows"] == 3 == est.stats["n_windows_accepted"]
    np.testing.assert_array_equal(est.t_s, arc.t_s)
    idx = np.searchsorted(truth.t_s, est.t_s - 1e-6)
    err = att.error_angle_rad(est.q, truth.q[idx])
    assert np.degrees(np.sqrt(np.mean(err ** 2))) < 0.1
    assert len(est.stats["seams"]) == 2
    for s in est.stats["seams"]:
        assert s["jump_over_sigma"] < 1.0 and s["max_jump_over_sigma"] < 1.0
        assert s["difference_chi2"] is not None and 0.0 <= s["difference_chi2"] < 16.3      # chi2(3) 99.9 %
    assert est.stats["seam_difference_chi2"]["n"] == 2
    # no jump in the stitched history: each step between readings is the rotation the rate makes (a hard
    # switch between the windows would add their difference at the seam)
    step = np.degrees(att.error_angle_rad(est.q[1:], est.q[:-1]))
    mean_rate = 0.5 * (est.omega_body_rad_s[1:] + est.omega_body_rad_s[:-1])
    turn = np.degrees(np.linalg.norm(mean_rate, axis=1) * np.diff(est.t_s))
    smallest = min(s["jump_deg"] for s in est.stats["seams"])
    assert np.max(np.abs(step - turn)) < 0.2 * smallest, (np.max(np.abs(step - turn)), smallest)
    assert len(list(folder.glob("window-*.npz"))) == 3


def test_resume_after_a_lost_window_gives_the_same_result(windowed_run, tmp_path):
    est, folder, args, _ = windowed_run
    copy = tmp_path / "ck"
    shutil.copytree(folder, copy)
    sorted(copy.glob("window-*.npz"))[-1].unlink()          # killed while the last window was being solved
    again = wn.smooth_windows(*args, checkpoint_dir=copy, resume=True)
    assert again.stats["resumed_windows"] == 2
    np.testing.assert_array_equal(again.q, est.q)
    np.testing.assert_array_equal(again.cov_att_rad2, est.cov_att_rad2)
    assert again.k == est.k
    np.testing.assert_array_equal(again.dipole_Am2.value, est.dipole_Am2.value)


def test_resume_refuses_checkpoints_of_other_inputs(windowed_run, tmp_path):
    est, folder, (arc, inertia, settings, seed, ws), _ = windowed_run
    copy = tmp_path / "ck"
    shutil.copytree(folder, copy)
    other = SmootherSettings(dipole="constant", bias="constant", sigma_torque_Nm=0.0, huber_threshold=4.0)
    with pytest.raises(SmootherError, match="checkpoint of other inputs"):
        wn.smooth_windows(arc, inertia, other, seed, ws, checkpoint_dir=copy, resume=True)


def test_the_report_of_a_windowed_run_shows_windows_seams_and_events(windowed_run, arc_20min, tmp_path):
    from smoother.outputs import write_attitude_csv, write_params_json
    from smoother.report import make_report

    est, *_ = windowed_run
    case, *_ = arc_20min
    out = tmp_path / "report"
    write_params_json(out / "smoother" / "params.json", est)
    write_attitude_csv(out / "smoother" / "attitude.csv", est)
    html = make_report(case.path, out, methods=("smoother",))
    assert (out / "fig_windows.png").stat().st_size > 10_000
    assert "fig_windows" in html.read_text()
    # the field error the windows estimated (the default), joined over the day like the bias, with sigma
    params = json.loads((out / "smoother" / "params.json").read_text())
    fe, sfe = params["field_error_gcrf_nT"], params["sigma_field_error_gcrf_nT"]
    assert fe["t_s"][0] == pytest.approx(0.0) and fe["t_s"][-1] == pytest.approx(1200.0)
    assert np.all(np.asarray(sfe["value"]) > 0) and np.all(np.asarray(sfe["value"]) < 30.0 / np.sqrt(3) + 1e-9)
    assert (out / "fig_field_error.png").stat().st_size > 10_000 and "fig_field_error" in html.read_text()


@pytest.mark.slow
def test_smoother_run_killed_with_sigkill_resumes_to_the_uninterrupted_result(arc_20min, tmp_path):
    """The real thing: `smoother run` in a process, SIGKILL once a window is on disk, `--resume`."""
    import os
    import signal
    import subprocess
    import sys
    import time

    case, *_ = arc_20min
    folder = tmp_path / "case"
    shutil.copytree(case.path.parent, folder)
    with open(folder / "case.toml", "a", encoding="utf-8") as f:
        f.write('\n[smoother]\ndipole = "constant"\nbias = "constant"\nsigma_torque_Nm = 0.0\n'
                '[seed]\npopulation = 120\ngenerations = 40\n[windows]\nlength_s = 600.0\noverlap_s = 300.0\n')
    cmd = [sys.executable, "-m", "smoother", "run", str(folder / "case.toml")]
    subprocess.run(cmd + ["--out", str(tmp_path / "whole")], check=True, capture_output=True)
    killed = tmp_path / "killed"
    proc = subprocess.Popen(cmd + ["--out", str(killed)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 600
    while not list((killed / "checkpoints").glob("window-*.npz")) and time.monotonic() < deadline:
        time.sleep(0.2)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    n_before = len(list((killed / "checkpoints").glob("window-*.npz")))
    assert 1 <= n_before < 3 and not (killed / "attitude.csv").exists()
    subprocess.run(cmd + ["--out", str(killed), "--resume"], check=True, capture_output=True)
    assert (killed / "attitude.csv").read_bytes() == (tmp_path / "whole" / "attitude.csv").read_bytes()
    import json

    stats = json.loads((killed / "params.json").read_text())["stats"]
    assert stats["resumed_windows"] == n_before


def test_the_environment_reaches_past_the_last_reading_to_the_next_shooting_node(arc_20min):
    """The last window's grid ends on a node after the last reading (the 24-h case ends at 86399 s)."""
    from smoother.pipeline import ENV_MARGIN_S

    _, arc, _ = arc_20min
    short = arc.slice(arc.t_s[0], arc.t_s[-1] - 11.0)          # ends between nodes
    plan = wn.plan(short.t_s, WindowSettings(length_s=600.0, overlap_s=300.0), INTERVAL_S)
    assert plan[-1].grid_stop_s > short.t_s[-1]
    assert plan[-1].grid_stop_s - short.t_s[-1] < ENV_MARGIN_S
    b, r = arc.env_at(np.array([arc.t_s[-1] + INTERVAL_S]))
    assert np.all(np.isfinite(b)) and np.all(np.isfinite(r))


def test_a_windowed_run_chooses_its_process_model_once_and_keeps_it(arc_20min, tmp_path, monkeypatch):
    """``panels = "auto"`` in a windowed run: one choice on the first window, recorded, and every window fits it."""
    case, arc, truth = arc_20min
    settings = SmootherSettings(dipole="constant", bias="constant", sigma_torque_Nm=0.0, panels="auto")
    seed = SeedSettings(population=120, generations=40)
    ws = WindowSettings(length_s=600.0, overlap_s=300.0)
    inertia = dyn.Inertia(case.inertia_kg_m2)
    est = wn.smooth_windows(arc, inertia, settings, seed, ws, checkpoint_dir=tmp_path / "ck")
    choice = est.stats["panels_choice"]
    assert choice["chosen"] in ("walk", "panels") and set(choice["log_likelihood"]) == {"walk", "panels"}
    assert est.stats["panels"] == ("on" if choice["chosen"] == "panels" else "off")
    assert est.success and est.stats["n_windows_accepted"] == 3
    # the checkpoints carry the chosen model: resuming rebuilds the same shapes
    normals = set()
    for path in sorted((tmp_path / "ck").glob("window-*.npz")):
        with np.load(path) as z:
            normals.add(len(json.loads(bytes(z["meta"]).decode())["model"]["normals"]))
    assert normals == {6 if choice["chosen"] == "panels" else 0}
    # a resumed run takes the choice from the first window's checkpoint instead of making it again
    assert est.stats["windows"][0]["process_model"] == {"panels": est.stats["panels"], "choice": choice}
    sorted((tmp_path / "ck").glob("window-*.npz"))[-1].unlink()

    def not_again(*args, **kwargs):
        raise AssertionError("the process model was chosen again on resume")

    monkeypatch.setattr(wn, "_process_model", not_again)
    again = wn.smooth_windows(arc, inertia, settings, seed, ws, checkpoint_dir=tmp_path / "ck", resume=True)
    assert again.stats["resumed_windows"] == 2 and again.stats["panels_choice"] == choice
    np.testing.assert_array_equal(again.q, est.q)


@pytest.mark.parametrize("faces", [None, "walk", "panels", "rigid"])
def test_a_windowed_run_lets_the_smoothers_fits_check_the_banks_walk(monkeypatch, faces):
    """When the filter bank proposes the walk, the first window's own faces check decides, and its solve is reused;
    a first window the rigid model fits to the noise (no faces check, as on a single arc) keeps the walk."""
    calls = []
    found = sm.Found(solution=None, chi2_robust=1.0, accepted=True,
                     stats={"faces_check": None if faces in (None, "rigid") else
                            {"chosen": faces, "walk_score": 2.0, "panels_score": 1.0},
                            "model_choice": {"chosen": "rigid" if faces == "rigid" else "flexible"}})

    def fake_find(arc, inertia, settings, seed_settings, sigma, progress=None, seed_result=None):
        calls.append((settings.panels, settings.rigid_check, seed_result))
        return found

    monkeypatch.setattr(sm, "choose_panels", lambda arc, inertia, s, sd: (
        dataclasses.replace(s, panels="off"), {"chosen": "walk", "log_likelihood": {"walk": 1.0, "panels": 0.0}}))
    monkeypatch.setattr(sm, "find_solution", fake_find)
    monkeypatch.setattr("smoother.seed.search", lambda arc, inertia, s, progress=None, sigma=None: "the search")
    settings, record, first_seed, first_found = wn._process_model("first", None, SmootherSettings(panels="auto"),
                                                                  SeedSettings(), 1.0)
    # the case's rigid_check (default on) reaches the first window's search, as on a single arc
    assert calls == [("auto", True, "the search")] and first_seed == "the search" and first_found is found
    assert settings.panels == ("on" if faces == "panels" else "off")
    assert record["chosen"] == "walk"
    if faces == "rigid":
        assert record["faces_check"]["chosen"] == "walk" and "rigid" in record["faces_check"]["why"]
    else:
        assert record.get("faces_check") == found.stats["faces_check"]
    # the bank's faces are not checked: no solve
    calls.clear()
    monkeypatch.setattr(sm, "choose_panels", lambda arc, inertia, s, sd: (
        dataclasses.replace(s, panels="on"), {"chosen": "panels", "log_likelihood": {"walk": 0.0, "panels": 1.0}}))
    settings, record, _, first_found = wn._process_model("first", None, SmootherSettings(panels="auto"),
                                                         SeedSettings(), 1.0)
    assert calls == [] and first_found is None and settings.panels == "on"


def test_a_windowed_run_raises_the_field_errors_level_on_its_first_window_and_keeps_it(arc_20min, tmp_path,
                                                                                        monkeypatch):
    """`windows.adapt_window_field_level`: where the first window's EM step of the field error's level is above
    the trigger (here made so: the arc has no field error), that window is re-solved at the raised level,
    every later window keeps it, and a resumed run restores it from the first window's checkpoint."""
    case, arc, truth = arc_20min
    settings = SmootherSettings(dipole="constant", bias="constant", sigma_torque_Nm=0.0)
    seed = SeedSettings(population=120, generations=40)
    ws = WindowSettings(length_s=600.0, overlap_s=300.0)
    inertia = dyn.Inertia(case.inertia_kg_m2)
    steps, seen = [], []
    monkeypatch.setattr(sm, "field_error_level", lambda sol: steps.append(sol) or 2.0 * settings.field_error_nT)
    solve = wn.solve_window

    def spy(arc_, w, prev, prev_chi2, inertia_, settings_, *args, **kwargs):
        seen.append((w.start_s, settings_.field_error_nT))
        return solve(arc_, w, prev, prev_chi2, inertia_, settings_, *args, **kwargs)

    monkeypatch.setattr(wn, "solve_window", spy)
    adapt, before = wn.adapt_window_field_level, []

    def adapt_spy(w, sol, r, *args):
        before.append(r.record["iterations"])
        return adapt(w, sol, r, *args)

    monkeypatch.setattr(wn, "adapt_window_field_level", adapt_spy)
    est = wn.smooth_windows(arc, inertia, settings, seed, ws, checkpoint_dir=tmp_path / "ck")
    level = 2.0 * settings.field_error_nT
    assert est.success and est.stats["n_windows_accepted"] == 3
    assert len(steps) == 1                                              # one step, on the first window
    assert [lv for _, lv in seen] == [settings.field_error_nT, level, level]
    record = est.stats["field_error_level"]
    assert record["kept"] and record["raised_to_nT"] == level and record["em_step_nT"] == level
    # the window's work counts the re-solve's iterations too
    assert est.stats["windows"][0]["iterations"] == before[0] + record["iterations"] and record["iterations"] >= 1
    assert any(e["kind"] == "field error level" for e in est.stats["windows"][0]["events"])
    assert not est.stats.get("warnings")                                # raised within the cap: no warning
    idx = np.searchsorted(truth.t_s, est.t_s - 1e-6)
    assert np.degrees(np.sqrt(np.mean(att.error_angle_rad(est.q, truth.q[idx]) ** 2))) < 0.1
    # resumed after the last window was lost: the level comes from the first window's checkpoint
    sorted((tmp_path / "ck").glob("window-*.npz"))[-1].unlink()
    seen.clear()
    again = wn.smooth_windows(arc, inertia, settings, seed, ws, checkpoint_dir=tmp_path / "ck", resume=True)
    assert again.stats["resumed_windows"] == 2 and [lv for _, lv in seen] == [level] and len(steps) == 1
    np.testing.assert_array_equal(again.q, est.q)


def test_a_windowed_run_raises_the_torque_density_on_its_first_window_and_keeps_it(arc_20min, tmp_path,
                                                                                   monkeypatch):
    """`windows.adapt_window_torque_level`: where the first window's evidence asks for a larger process torque
    (here made so: an evidence that peaks at 10x the case's density), that window is re-solved at it, every
    later window keeps it, and a resumed run restores it from the first window's checkpoint."""
    case, arc, truth = arc_20min
    settings = SmootherSettings(dipole="constant", bias="constant", field_error_nT=0.0)
    seed = SeedSettings(population=120, generations=40)
    ws = WindowSettings(length_s=600.0, overlap_s=300.0)
    inertia = dyn.Inertia(case.inertia_kg_m2)
    tau0 = settings.sigma_torque_Nm / np.sqrt(settings.shooting_interval_s)
    evaluated, seen = [], []

    def peaked(sol):
        evaluated.append(sol)
        tau = float(sol.p_val[nlp._p_slice(sol.problem, "prior_tau")][0])
        return -30.0 * abs(np.log10(tau / tau0) - 1.0)

    monkeypatch.setattr(sm, "log_evidence", peaked)
    solve = wn.solve_window

    def spy(arc_, w, prev, prev_chi2, inertia_, settings_, *args, **kwargs):
        seen.append(settings_.sigma_torque_Nm)
        return solve(arc_, w, prev, prev_chi2, inertia_, settings_, *args, **kwargs)

    monkeypatch.setattr(wn, "solve_window", spy)
    est = wn.smooth_windows(arc, inertia, settings, seed, ws, checkpoint_dir=tmp_path / "ck")
    raised = 10.0 * settings.sigma_torque_Nm
    assert est.success and est.stats["n_windows_accepted"] == 3
    assert len(evaluated) == 1 + len(sm.TORQUE_FACTORS)                 # the first window's answer and its tries
    assert seen == pytest.approx([settings.sigma_torque_Nm, raised, raised])
    record = est.stats["torque_level"]
    assert record["kept"] and record["raised_to_Nm"] == pytest.approx(raised)
    assert any(e["kind"] == "torque level" for e in est.stats["windows"][0]["events"])
    # the answer looser (10x the torque's freedom on 10-min windows) and its sigma with it
    idx = np.searchsorted(truth.t_s, est.t_s - 1e-6)
    err = np.degrees(att.error_angle_rad(est.q, truth.q[idx]))
    sig = np.degrees(np.sqrt(np.trace(est.cov_att_rad2, axis1=1, axis2=2)))
    assert np.sqrt(np.mean(err ** 2)) < 1.0 and np.median(err / sig) < 2.0
    sorted((tmp_path / "ck").glob("window-*.npz"))[-1].unlink()
    seen.clear()
    again = wn.smooth_windows(arc, inertia, settings, seed, ws, checkpoint_dir=tmp_path / "ck", resume=True)
    assert again.stats["resumed_windows"] == 2 and seen == pytest.approx([raised])
    assert len(evaluated) == 1 + len(sm.TORQUE_FACTORS)
    np.testing.assert_array_equal(again.q, est.q)


def test_the_seams_difference_chi_square_has_three_degrees_of_freedom_when_the_covariances_are_right():
    """Nested estimates: the later knows what the earlier knew (a) and more, the earlier errs by a + b, the later
    by a; their difference b has covariance P_before - P_after, and the statistic is chi-square(3)."""
    rng = np.random.default_rng(7)
    L = rng.standard_normal((3, 3))
    P_after = 1e-6 * (L @ L.T + np.eye(3))
    C = rng.standard_normal((3, 3))
    extra = 1e-6 * (C @ C.T + 0.5 * np.eye(3))
    P_before = P_after + extra
    b = rng.multivariate_normal(np.zeros(3), extra, size=4000)
    chi2 = np.array([wn._difference_chi2(x, P_before, P_after) for x in b])
    assert abs(chi2.mean() - 3.0) < 0.2 and abs(np.mean(chi2 > 7.815) - 0.05) < 0.015
    assert wn._difference_chi2(b[0], P_after, P_before) is None       # not a refinement: no statistic


def test_the_arrival_cost_carries_the_dipoles_rate_of_the_panels_models_integrated_walk(arc_20min):
    """With the faces the dipole is a walk plus an integrated walk: its state at a time is its value and its
    rate.  Carried without the rate, each window learnt it again from its own readings, and the chain's last
    window missed the batch's dipole by up to 0.67 sigma and its attitude by 0.13 (the 24-h case's seams were
    ~1.5x further apart than their covariances said); with it, 0.10 and 0.035 (measured)."""
    case, arc, truth = arc_20min
    settings = SmootherSettings(dipole="linear", bias="constant", sigma_torque_Nm=0.0, panels="on")
    ws = WindowSettings(length_s=600.0, overlap_s=300.0)
    results, eb, batch, _ = _chain(arc, truth, dyn.Inertia(case.inertia_kg_m2), settings, ws, dipole="linear")
    assert nlp.carries_slope(batch.model) and len(batch.m_knots) > 2
    last = results[-1]
    idx = np.searchsorted(eb.t_s, last.t_s - 1e-6)
    dm = np.abs(last.dipole.value - eb.dipole_Am2.value[idx]) / eb.dipole_Am2.sigma[idx]
    da = np.degrees(att.error_angle_rad(last.q, eb.q[idx]))
    sa = np.degrees(np.sqrt(np.trace(eb.cov_att_rad2[idx], axis1=1, axis2=2)))
    assert dm.max() < 0.25 and np.max(da / sa) < 0.07, (dm.max(), np.max(da / sa))


def test_the_arrival_cost_carries_the_offsets_rate_of_their_integrated_walk(arc_20min, tmp_path):
    """The offsets as an integrated walk (the default ``bias_process``): their state at a time is their value
    and their rate, both carried into the next window, whose first interval then has no slope prior of its own.
    The chain's last window holds the batch's offsets within 0.003 sigma and its attitude within 0.004 (measured;
    with the rate's rows of the arrival cost zeroed, 0.27 and 0.12); a checkpoint keeps the model's process, so
    a resumed window is rebuilt as it was."""
    case, arc, truth = arc_20min
    settings = SmootherSettings(dipole="constant", bias="linear", bias_knot_s=60.0, sigma_torque_Nm=0.0,
                                bias_process="integrated")
    ws = WindowSettings(length_s=600.0, overlap_s=300.0)
    results, eb, batch, last_sol = _chain(arc, truth, dyn.Inertia(case.inertia_kg_m2), settings, ws)
    walk = dataclasses.replace(batch.model, bias_integrated=False)
    assert batch.model.bias_integrated and nlp.z0_size(batch.model) == nlp.z0_size(walk) + 3
    last = results[-1]
    kn = np.searchsorted(eb.bias_nT.t_s, last.bias.t_s - 1e-6)        # the window's knots are the batch's
    np.testing.assert_allclose(eb.bias_nT.t_s[kn], last.bias.t_s)
    db = np.abs(last.bias.value - eb.bias_nT.value[kn]) / eb.bias_nT.sigma[kn]
    idx = np.searchsorted(eb.t_s, last.t_s - 1e-6)
    da = np.degrees(att.error_angle_rad(last.q, eb.q[idx]))
    sa = np.degrees(np.sqrt(np.trace(eb.cov_att_rad2[idx], axis1=1, axis2=2)))
    assert db.max() < 0.05 and np.max(da / sa) < 0.03, (db.max(), np.max(da / sa))
    wn.save_checkpoint(tmp_path, last, "key")
    back = wn.load_checkpoints(tmp_path, "key", [last.window])[0]
    assert back.model.bias_integrated and np.array_equal(back.model.bias_knots_s, last.model.bias_knots_s)


def test_a_windowed_runs_chi_square_weighs_jittered_readings_as_its_windows_do(tmp_path):
    """On readings weighted for their timing jitter (`arc.with_jitter`) the stitched run's robust chi2/n is
    that of the weighted residuals, as each window's acceptance test reads them, not of the raw ones (which
    jitter lifts: the estimate's residuals are the readings' own)."""
    from smoother.case import load_case as load
    from smoother.simulator import simulate, write_case
    from test_ekf import CLEAN

    write_case(simulate(CLEAN.replace(run={"duration_s": 1200.0}, sensor={"jitter_s": 0.1})), tmp_path)
    case = load(tmp_path / "case.toml")
    arc = build_arc(case)
    assert arc.weight is not None
    est = wn.smooth_windows(arc, dyn.Inertia(case.inertia_kg_m2),
                            SmootherSettings(dipole="constant", bias="constant", sigma_torque_Nm=0.0),
                            SeedSettings(population=120, generations=40), WindowSettings(length_s=600.0, overlap_s=300.0))
    weighted = nlp.robust_chi2(est.residual * arc.weights_at(est.t_s), est.sigma_meas)
    assert est.stats["chi2_robust"] == weighted < 1.3
    assert nlp.robust_chi2(est.residual, est.sigma_meas) > 1.5 * weighted


def test_the_window_being_solved_shows_its_seed_and_stages_on_the_bar():
    """`windows._window_progress`: a fresh start's DE generations (every tenth), its polish and each
    continuation stage reach the bar's postfix with the window's number, so a first window that takes minutes
    is not a bar standing at 0 %; other calls are ignored."""
    from smoother.windows import _window_progress

    shown = []
    bar = type("Bar", (), {"set_postfix_str": lambda self, s: shown.append(s)})()
    n = [0]
    show = _window_progress(bar, lambda: n[0] + 1, 3)
    show("de", 7, 1.0)
    show("de", 10, 2.5)
    show("polish", 120, 1.5)
    n[0] = 1
    show({"length_s": 480.0, "chi2": 1.02, "status": "Solve_Succeeded", "iterations": 12})
    show({"other": 1})
    assert shown == ["window 1/3: seed: DE generation 10", "window 1/3: seed: polished on 120 s",
                     "window 2/3: 480 s solved, chi2/n 1.02"]


def test_a_windowed_run_calibrates_the_sensing_axes_on_its_first_window_and_reads_every_later_one_with_them(
        tmp_path, monkeypatch):
    """`windows.adapt_window_sensing`: on a 20-min arc of axes with gains of their own (the simulator's
    [sensing], 1 % an axis), the first window's score calls for the sensing matrix, that window is re-solved
    with it, every later window's readings are read with it (its arc carries it), the run fits the readings as
    white noise and its attitude beats the one-k run's, every window's sigma holding the matrix's uncertainty
    (without it, NEES 200: the later windows' sigma 0.25 deg against errors of 1.4); a resumed run restores the
    matrix from the first window's checkpoint and gives the same answer."""
    (tmp_path / "spec.toml").write_text(SPEC.format(duration=1201.0)
                                        + "\n[sensing]\ngain_error = 0.01\n")
    simulate_spec(tmp_path / "spec.toml", tmp_path / "case")
    case = load_case(tmp_path / "case" / "case.toml")
    arc, truth = build_arc(case), read_truth(tmp_path / "case" / "truth.csv")
    settings = SmootherSettings(dipole="constant", bias="constant", sigma_torque_Nm=0.0)
    seed = SeedSettings(population=120, generations=40)
    ws = WindowSettings(length_s=600.0, overlap_s=300.0)
    inertia = dyn.Inertia(case.inertia_kg_m2)
    seen = []
    solve = wn.solve_window

    def spy(arc_, w, *args, **kwargs):
        seen.append(None if arc_.sensing is None else np.array(arc_.sensing))
        return solve(arc_, w, *args, **kwargs)

    monkeypatch.setattr(wn, "solve_window", spy)
    est = wn.smooth_windows(arc, inertia, settings, seed, ws, checkpoint_dir=tmp_path / "ck")
    record = est.stats["sensing"]
    assert est.success and est.stats["n_windows_accepted"] == 3 and record["kept"] and record["adopted"]
    assert seen[0] is None and all(np.array_equal(T, record["matrix"]) for T in seen[1:]) and len(seen) == 3
    assert any(e["kind"] == "sensing" for e in est.stats["windows"][0]["events"])
    assert all(w["chi2_robust"] < 1.2 for w in est.stats["windows"])

    def rms_deg(e):
        idx = np.searchsorted(truth.t_s, e.t_s - 1e-6)
        return np.degrees(np.sqrt(np.mean(att.error_angle_rad(e.q, truth.q[idx]) ** 2)))

    seen.clear()
    one_k = wn.smooth_windows(arc, inertia, dataclasses.replace(settings, sensing="off"), seed, ws)
    assert rms_deg(est) < 0.7 * rms_deg(one_k) and all(T is None for T in seen)
    assert errors(est, truth).nees_mean < 6.0            # 3 for 3 dof: 2.0 measured
    sorted((tmp_path / "ck").glob("window-*.npz"))[-1].unlink()
    seen.clear()
    again = wn.smooth_windows(arc, inertia, settings, seed, ws, checkpoint_dir=tmp_path / "ck", resume=True)
    assert again.stats["resumed_windows"] == 2 and len(seen) == 1 and np.array_equal(seen[0], record["matrix"])
    np.testing.assert_array_equal(again.q, est.q)
