"""The batch smoother of one arc (smoother.smoother): recovery of the truth from no guess, the acceptance
test, re-seeds, the rigid, faces and turned checks, ambiguity, bad settings.

The arcs come from the project's simulator (smoother.simulator) through the
same path a user's case takes (case.toml -> pipeline.build_arc), or from the shipped sweeps' draws.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from smoother import attitude as att
from smoother import covariance
from smoother import dynamics as dyn
from smoother import nlp
from smoother import smoother as sm
from smoother.case import load_case
from smoother.errors import SettingsError
from smoother.pipeline import build_arc
from smoother.settings import SeedSettings, SmootherSettings
from smoother.simulator import simulate_spec
from smoother.telemetry import read_truth

from test_nlp import (SPEC, _layout, _truth_initial, drifting_bias_arcs, one_hundredth_deg,  # noqa: F401
                      short_case)  # noqa: F401  (a fixture)


def test_recovers_truth_on_a_short_model_consistent_arc(short_case):
    case, arc, truth = short_case
    settings = dataclasses.replace(SmootherSettings(), dipole="constant")
    est = sm.smooth(arc, dyn.Inertia(case.inertia_kg_m2), settings, SeedSettings())
    assert est.success, est.status
    idx = np.searchsorted(truth.t_s, est.t_s - 1e-6)
    err_deg = np.degrees(att.error_angle_rad(est.q, truth.q[idx]))
    assert np.sqrt(np.mean(err_deg ** 2)) < 5 * one_hundredth_deg
    # the error is within what the covariance claims (3 sigma of the RMS angle)
    assert np.sqrt(np.mean(err_deg ** 2)) < 3 * np.degrees(np.median(est.sigma_att_rad))
    assert est.k == pytest.approx(0.0431, abs=4 * est.sigma_k)
    assert np.all(np.abs(est.bias_nT.value[0] - [-12463.0, -9492.0, -10948.0]) < 4 * est.bias_nT.sigma[0] + 1.0)
    assert est.stats["chi2_per_reading"] == pytest.approx(1.0, abs=0.2)
    assert est.stats["model_choice"]["chosen"] == "rigid"        # nothing here for the random walks to explain
    # the continuation's rigid fit stayed white to the end: no random-walk solve, no rigid refit
    stages = est.stats["attempts"][-1]["stages"]
    assert stages[-1].get("model") == "rigid", stages
    assert "rigid_status" not in est.stats["model_choice"]
    assert [a.get("answer", False) for a in est.stats["attempts"]].count(True) == 1     # the report's solid line


def test_two_white_fits_far_apart_are_reported_as_an_ambiguous_answer():
    """A start rejected only for its iteration limit whose fit was as white as the answer's, 10 deg away, is
    reported (the answer would otherwise claim its local sigma); 2 deg away, or the answer itself, is not."""
    rng = np.random.default_rng(5)
    q = att.from_rotvec(rng.normal(size=(30, 3)))

    def turned(deg):
        axis = rng.normal(size=(30, 3))
        axis /= np.linalg.norm(axis, axis=1, keepdims=True)
        return att.multiply(att.from_rotvec(np.radians(deg) * axis), q)

    far = sm.distinct_white_fits([(0, turned(10.0), 1.02), (1, q, 1.01)], q)
    assert far is not None and far["candidate"] == 0 and far["rms_deg"] == pytest.approx(10.0, abs=1e-6)
    assert sm.distinct_white_fits([(0, turned(2.0), 1.02), (1, -q, 1.01)], q) is None   # -q: the same attitude
    assert sm.distinct_white_fits([], q) is None


def test_a_fit_that_repeats_a_failed_starts_is_known_by_its_node_attitudes():
    """Within `REPEAT_RMS_DEG` of a failed start's fit of the same span (either quaternion sign) is a repeat;
    1.5 deg away, another span, or no failed start, is not."""
    rng = np.random.default_rng(8)
    q = att.from_rotvec(rng.normal(size=(25, 3)))

    def turned(deg):
        axis = rng.normal(size=(25, 3))
        axis /= np.linalg.norm(axis, axis=1, keepdims=True)
        return att.multiply(att.from_rotvec(np.radians(deg) * axis), q)

    failed = sm.FailedFits()
    failed.record(240.0, q)
    assert failed.repeats(240.0, q) is None                  # the start under way has not failed
    failed.fail("seed candidate 0")
    hit = failed.repeats(240.0, -1.7 * turned(0.5))          # sign and norm do not matter
    assert hit["start"] == "seed candidate 0" and hit["rms_deg"] == pytest.approx(0.5, abs=1e-6)
    assert failed.repeats(240.0, turned(1.5)) is None
    assert failed.repeats(480.0, q) is None
    assert failed.repeats(240.0, q[:-1]) is None


def test_a_start_that_reaches_a_failed_starts_fit_is_abandoned_there(short_case):
    """The continuation from a start whose first stage lands on a failed start's fit stops after that stage;
    the record names the start it repeats.  The first run, with nothing failed yet, goes to the end."""
    case, arc, truth = short_case
    inertia = dyn.Inertia(case.inertia_kg_m2)
    settings = dataclasses.replace(SmootherSettings(), dipole="constant")
    sigma, _ = sm.reading_sigma(arc)
    x0 = np.concatenate([truth.q[0], truth.omega_body_rad_s[0]])
    start = nlp.Initial(x_nodes=x0[None], k=0.0431, c_knots=(0.0431 * truth.bias_nT[0])[None],
                        m_knots=truth.dipole_Am2[0][None])
    failed = sm.FailedFits()
    args = (arc, inertia, settings, start, float(arc.t_s[0]), 120.0, sigma, "constant")
    _, first = sm.continuation(*args, failed=failed)
    assert [s["length_s"] for s in first] == [240.0, 480.0, pytest.approx(arc.t_s[-1] - arc.t_s[0])]
    assert not any("repeats" in s or s.get("abandoned") for s in first)
    failed.fail("seed candidate 0")
    _, again = sm.continuation(*args, failed=failed)
    assert len(again) == 1 and again[0]["abandoned"], again
    assert again[0]["repeats"]["start"] == "seed candidate 0" and again[0]["repeats"]["rms_deg"] < 1e-6


def test_a_continuations_rigid_stages_hold_no_faces_whatever_the_panels_setting(short_case, monkeypatch):
    """With ``panels = "on"`` (a windowed run whose filter bank chose the faces, the faces check, a case that
    sets it) the rigid stages are the face-free rigid model an unresolved "auto" gives, and the faces join at
    the first stage that is not rigid.  Until 2026-12-24 they held 18 face dipoles on the first 240-960 s:
    holdout-combined draw 0's first window slid 30 deg at robust chi2/n 1.21, where "auto" found 0.17 deg."""
    case, arc, truth = short_case
    inertia = dyn.Inertia(case.inertia_kg_m2)
    sigma, _ = sm.reading_sigma(arc)
    x0 = np.concatenate([truth.q[0], truth.omega_body_rad_s[0]])
    start = nlp.Initial(x_nodes=x0[None], k=0.0431, c_knots=(0.0431 * truth.bias_nT[0])[None],
                        m_knots=truth.dipole_Am2[0][None])
    real_solve, faces = sm.solve, []

    def solve(sub, inertia, st, model, init, sigma, **kw):
        faces.append((round(sub.duration_s), model.torque, model.n_faces))
        return real_solve(sub, inertia, st, model, init, sigma, **kw)

    monkeypatch.setattr(sm, "solve", solve)
    settings = SmootherSettings(panels="on", rigid_stage_s=240.0, rigid_check=False)
    _, stages = sm.continuation(arc, inertia, settings, start, float(arc.t_s[0]), 120.0, sigma, "linear")
    assert stages[0].get("model") == "rigid" and all(s.get("model") != "rigid" for s in stages[1:]), stages
    assert faces[0] == (240, False, 0), faces                       # the rigid stage: no torque, no faces
    assert all(torque and n == 6 for _, torque, n in faces[1:]), faces   # the six faces after it


def test_a_rigid_stage_that_was_not_white_refutes_the_rigid_model():
    """Only a converged rigid stage above its white-noise limit 1 + 4 sqrt(2/n) refutes the rigid model."""
    def stage(L, n, chi2, model="rigid", status="Solve_Succeeded"):
        return {"length_s": L, "n_readings": n, "chi2_robust": chi2, "model": model, "status": status,
                "success": status in ("Solve_Succeeded", "Solved_To_Acceptable_Level")}

    assert sm.white_limit(960) == pytest.approx(1.0 + 4.0 * np.sqrt(2.0 / 960))
    walk = stage(1920, 1920, 1.0, model=None)
    white = [stage(240, 240, 1.2), stage(480, 480, 1.1), stage(960, 960, 1.05)]
    assert sm._rigid_refuted(white + [walk]) is None
    assert sm._rigid_refuted(white[:2] + [stage(960, 960, 3.0, status="Maximum_Iterations_Exceeded"), walk]) is None
    flare = [stage(240, 240, 0.958), stage(480, 480, 4.04), stage(960, 960, 3.72), walk]
    refuted = sm._rigid_refuted(flare)
    assert refuted["length_s"] == 960 and refuted["chi2_robust"] == 3.72
    # converged at IPOPT's acceptable level (its own, or the warm solves' `OBJ_CHANGE_STOP`) is converged
    flare[2] = stage(960, 960, 3.72, status="Solved_To_Acceptable_Level")
    assert sm._rigid_refuted(flare)["length_s"] == 960
    # rigid to the end (global-convergence draw 33: 1.77 at 480 s, white from 960 s): nothing refuted
    draw33 = [stage(240, 240, 0.967), stage(480, 480, 1.775), stage(960, 960, 1.009), stage(3599, 3599, 1.006)]
    assert sm._rigid_refuted(draw33) is None


def test_knot_spacing_longer_than_the_arc_is_an_error(short_case):
    case, arc, _ = short_case
    settings = dataclasses.replace(SmootherSettings(), dipole="linear", dipole_knot_s=5000.0)
    with pytest.raises(SettingsError, match="dipole_knot_s"):
        sm.smooth(arc, dyn.Inertia(case.inertia_kg_m2), settings, SeedSettings())


def test_the_rigid_check_keeps_the_random_walks_when_the_bias_drifts(tmp_path):
    """The rigid refit is kept on white residuals only: a 100-nT drifting bias keeps the flexible model."""
    settings = SmootherSettings(dipole="constant")
    chosen = {}
    for name, (case, arc, truth) in drifting_bias_arcs(tmp_path).items():
        inertia = dyn.Inertia(case.inertia_kg_m2)
        layout = _layout(arc, truth, settings)
        model = nlp.make_model(settings, arc.t_s[0], arc.t_s[-1], "constant")
        sol = nlp.solve(arc, inertia, settings, model, _truth_initial(arc, truth, layout, model), 1.0,
                        layout=layout)
        chi2r = sol.chi2_robust(1.0)
        kept, choice = sm._rigid_check(sm.Answer(sol, chi2r, 3), sm.Search(arc, inertia, 1.0, "constant"),
                                       settings)
        chosen[name] = choice["chosen"]
        assert choice["flexible_chi2_robust"] < choice["rigid_chi2_robust"] + 1e-9
        assert kept.attempt == 3                 # the rigid refit stands for the attempt it was made from
        # a rigid refit kept over the flexible fit is warned: its sigma leaves out what the walks would carry
        assert (sm.rigid_kept_warning(choice) is not None) == (choice["chosen"] == "rigid")
        assert (kept.solution is sol) == (choice["chosen"] == "flexible")
        assert kept.chi2_robust == pytest.approx(kept.solution.chi2_robust(1.0))
    assert chosen == {"consistent": "rigid", "drifting": "flexible"}


@pytest.mark.parametrize("line, dipole, expected", [
    ("panel_Am2 = 0.0", "panel_Am2 = 0.02", "panels"),
    ("variation_fraction = 0.0", "variation_fraction = 1.0\nvariation_period_s = 300.0", "walk"),
], ids=["face-dipoles", "fast-varying-dipole"])
def test_panels_auto_follows_the_filter_banks_likelihood(tmp_path, line, dipole, expected):
    """``panels = "auto"``: the faces where the dipole follows the Sun on the faces, the walk where it varies fast."""
    from smoother.seed import search

    spec = SPEC.format(duration=1801.0)
    assert line in spec
    (tmp_path / "spec.toml").write_text(spec.replace(line, dipole))
    simulate_spec(tmp_path / "spec.toml", tmp_path / "case")
    case = load_case(tmp_path / "case" / "case.toml")
    arc = build_arc(case)
    inertia = dyn.Inertia(case.inertia_kg_m2)
    sd = search(arc, inertia, SeedSettings())
    settings, record = sm.choose_panels(arc, inertia, SmootherSettings(panels="auto"), sd)
    assert record["chosen"] == expected, record
    assert settings.panels == ("on" if expected == "panels" else "off")


def test_a_white_rigid_fit_the_random_walks_beat_by_their_score_is_not_kept(tmp_path):
    """A 600-s point of cases/sweeps/flare-sensitivity.toml (noise 1, a ±50 % dipole, the face currents; its
    replicate 1): the rigid refit is white noise (robust chi2/n 0.992 under a limit of 1.23) and was kept,
    2.6-2.8 deg RMS off with a 0.2-0.35-deg sigma; the random walks fit 0.845 for ~18 more effective
    parameters, Akaike's score 603 against 656, 0.46 deg off with a 0.8-deg sigma."""
    from smoother.pipeline import estimate

    point = {"noise_sigma": 1.0, "arc_length_s": 600.0, "dipole_variation_fraction": 0.5}
    case, arc, truth = _sweep_case(tmp_path, "flare-sensitivity", lambda t: t.method == "smoother"
                                   and t.replicate == 1 and dict(t.values) == point)
    est = estimate(case, arc, "smoother")
    assert est.success, est.status
    choice = est.stats["model_choice"]
    assert choice["rigid_chi2_robust"] <= choice["limit"]                 # the goodness-of-fit test passed
    assert choice["flexible_score"] < choice["rigid_score"] and choice["chosen"] == "flexible"
    idx = np.searchsorted(truth.t_s, est.t_s - 1e-6)
    err = att.error_angle_rad(est.q, truth.q[idx])
    assert np.sqrt(np.mean(err ** 2)) < np.radians(1.0)
    assert np.mean((err / est.sigma_att_rad) ** 2) < 3.0                # the sigma holds the error


def _global_convergence_draw(tmp_path, draw, sweep="global-convergence"):
    """Draw ``draw`` of cases/sweeps/<sweep>.toml, written as the sweep writes it: (case, arc, truth)."""
    return _sweep_case(tmp_path, sweep, lambda t: t.draw == draw)


def _sweep_case(tmp_path, sweep, pick):
    """The first task of cases/sweeps/<sweep>.toml that ``pick`` accepts, written as the sweep writes it."""
    from pathlib import Path

    from smoother.simulator import simulate, write_case
    from smoother.sweep import estimator_case, load_sweep, tasks

    sweep_file = Path(__file__).resolve().parents[1] / "cases" / "sweeps" / f"{sweep}.toml"
    task = next(t for t in tasks(load_sweep(sweep_file)) if pick(t))
    sim = simulate(task.spec)
    sim.case = estimator_case(sim.case, task)
    write_case(sim, tmp_path / "case")
    case = load_case(tmp_path / "case" / "case.toml")
    return case, build_arc(case), read_truth(tmp_path / "case" / "truth.csv")


@pytest.mark.slow
def test_a_search_whose_candidates_are_one_wrong_valley_is_done_again(tmp_path, monkeypatch):
    """The first hour of the 6-h 12U arc of docs/design/specs/long-12u-6h.toml (1.35 deg/s, a ±50 % dipole).

    The DE search's ten polished candidates lie 97-125 deg from the truth along one valley of its 2-min
    sub-arc; every start reached the same 240-s fit and was abandoned at 1920 s, and the arc was rejected
    after nine starts.  Now the second start, reaching the first's 240-s fit, is dropped there and a longer
    search finds the truth's basin.  The two searches made on every arc since c97efaf avoid that valley here
    (the second stream's seed fits the sub-arc better, 0.904 against 1.01 sigma, and no start repeats another's
    fit), so the test makes one (`seed.SEARCH_STREAMS_ALWAYS` = 1) to reach the repeated fit.
    """
    from pathlib import Path

    from smoother import seed as seedmod

    monkeypatch.setattr(seedmod, "SEARCH_STREAMS_ALWAYS", 1)
    spec = Path(__file__).resolve().parents[1] / "docs" / "design" / "specs" / "long-12u-6h.toml"
    simulate_spec(spec, tmp_path / "case")
    case = load_case(tmp_path / "case" / "case.toml")
    arc, truth = build_arc(case), read_truth(tmp_path / "case" / "truth.csv")
    arc = arc.slice(arc.t_s[0], arc.t_s[0] + 3600.0)
    est = sm.smooth(arc, dyn.Inertia(case.inertia_kg_m2), case.settings["smoother"], case.settings["seed"])
    assert est.success, est.status
    repeats = [a["stages"][-1]["repeats"] for a in est.stats["attempts"] if "repeats" in a["stages"][-1]]
    assert repeats and repeats[0]["start"] == "seed candidate 0", est.stats["events"]
    # the seeds' starts (the answer's turned second opinions, asked for since 5060719 of an answer found
    # after failed starts, are attempts too, labelled "turned ...")
    assert len([a for a in est.stats["attempts"] if not str(a["candidate"]).startswith("turned")]) <= 4
    idx = np.searchsorted(truth.t_s, est.t_s - 1e-6)
    assert np.degrees(np.sqrt(np.mean(att.error_angle_rad(est.q, truth.q[idx]) ** 2))) < 0.3


@pytest.mark.slow
def test_a_rigid_stage_that_cannot_reach_its_span_falls_back_to_the_random_walks(tmp_path, monkeypatch):
    """Global-convergence draw 18 (|ω| 0.65 deg/s, 1 h, model-consistent): its 480-s rigid stage stalls.

    Before the fallback every seed candidate was abandoned there (robust chi2/n 20-880) and the arc
    rejected; with it the stage is re-solved with the random walks and the arc ends at the truth.  The second
    search made on every arc since c97efaf gives another start, from which no stage needs the fallback, so the
    test makes one (`seed.SEARCH_STREAMS_ALWAYS` = 1) to reach the stalling stage.
    """
    from smoother import seed as seedmod

    monkeypatch.setattr(seedmod, "SEARCH_STREAMS_ALWAYS", 1)
    case, arc, truth = _global_convergence_draw(tmp_path, 18)
    est = sm.smooth(arc, dyn.Inertia(case.inertia_kg_m2), case.settings["smoother"], case.settings["seed"])
    assert est.success, est.status
    stages = [s for a in est.stats["attempts"] for s in a["stages"]]
    assert any("rigid_fallback" in s for s in stages)
    idx = np.searchsorted(truth.t_s, est.t_s - 1e-6)
    assert np.degrees(np.sqrt(np.mean(att.error_angle_rad(est.q, truth.q[idx]) ** 2))) < 0.1


@pytest.mark.slow
def test_a_stage_that_loses_the_white_fit_of_the_last_is_rescued_from_the_filter(tmp_path):
    """The held-out 6-h sweep's 4U (J_z 0.018 kg m², 3 deg/s, all-axes sampling, 58 nT of unmodelled field), its
    first 5400 s: the 1920-s stage fits the noise (robust chi2/n 1.00) and the 3840-s stage grown from it by
    the open-loop propagation converged at 1.80, its attitude 100-180 deg off over 2400-4200 s, and the arc ended
    accepted 35 deg RMS off with a 0.4-deg sigma.  A successful stage that is not white after a white one is now
    rescued from the filter as a failed one is: the arc ends white, within 0.5 deg."""
    from pathlib import Path

    from smoother.simulator import simulate, write_case
    from smoother.sweep import estimator_case, load_sweep, tasks

    root = Path(__file__).resolve().parents[1]
    task = [t for t in tasks(load_sweep(root / "cases" / "sweeps" / "holdout-6h.toml")) if t.draw == 1][0]
    sim = simulate(task.spec)
    sim.case = estimator_case(sim.case, task)
    write_case(sim, tmp_path)
    text = (tmp_path / "case.toml").read_text()
    start = sim.epoch0.astype("datetime64[s]")
    arc_table = f'\n[arc]\nstart = "{start}Z"\nstop = "{start + np.timedelta64(5400, "s")}Z"\n'
    (tmp_path / "case.toml").write_text(text.replace('telemetry = "telemetry.csv"\n',
                                                     'telemetry = "telemetry.csv"\n' + arc_table, 1))
    case = load_case(tmp_path / "case.toml")
    arc, truth = build_arc(case), read_truth(tmp_path / "truth.csv")
    est = sm.smooth(arc, dyn.Inertia(case.inertia_kg_m2), case.settings["smoother"], case.settings["seed"])
    assert est.success, est.status
    rescued = [s for a in est.stats["attempts"] for s in a["stages"] if s.get("filter_rescue", {}).get("kept")]
    assert rescued and rescued[0]["filter_rescue"]["propagated_status"] == "Solve_Succeeded", rescued
    assert est.stats["chi2_robust"] < 1.1 and not any("asks for" in w for w in est.stats.get("warnings", []))
    idx = np.searchsorted(truth.t_s, est.t_s - 1e-6)
    assert np.degrees(np.sqrt(np.mean(att.error_angle_rad(est.q, truth.q[idx]) ** 2))) < 0.5


@pytest.mark.slow
def test_a_tumble_beyond_the_searchs_rate_bounds_is_reconstructed(tmp_path):
    """The shipped flare case's spacecraft, orbit and defects tumbling at 12.4 deg/s (6, -4, 9 a component,
    beyond the search's default 5 deg/s), its first 20 min: the search is made again with wider bounds, and
    the arc ends accepted within 0.3 deg RMS (the whole hour: 0.07 deg).  Until 08bfb7c every search failed,
    a zero-k candidate ended the run in a ZeroDivisionError, and the filter's blind starts in a LinAlgError."""
    from pathlib import Path

    from smoother.simulator import simulate_spec

    root = Path(__file__).resolve().parents[1]
    spec = (root / "cases" / "avion-2024-02-22-flare" / "spec.toml").read_text()
    fast = spec.replace("omega_deg_s = [0.12, -0.08, 1.5]", "omega_deg_s = [6.0, -4.0, 9.0]").replace(
        "duration_s = 3600.0", "duration_s = 1200.0")
    assert fast.count("6.0, -4.0, 9.0") == 1 and "duration_s = 1200.0" in fast
    (tmp_path / "spec.toml").write_text(fast)
    simulate_spec(tmp_path / "spec.toml", tmp_path / "case")
    case = load_case(tmp_path / "case" / "case.toml")
    arc, truth = build_arc(case), read_truth(tmp_path / "case" / "truth.csv")
    est = sm.smooth(arc, dyn.Inertia(case.inertia_kg_m2), case.settings["smoother"], case.settings["seed"])
    assert est.success, est.status
    # the search missed within the default bounds and was made again wider (after its other streams there)
    assert any(f"rates up to {r} deg/s" in e for e in est.stats["events"] for r in (10, 20)), est.stats["events"]
    idx = np.searchsorted(truth.t_s, est.t_s - 1e-6)
    assert np.degrees(np.sqrt(np.mean(att.error_angle_rad(est.q, truth.q[idx]) ** 2))) < 0.3


@pytest.mark.slow
def test_a_stage_the_propagation_led_astray_is_rescued_from_the_filter(monkeypatch):
    """The shipped flare case, its 1920-s stage (random walks) started from the 960-s stage's open-loop
    propagation and stopped unfinished (the propagated solve held to 2 iterations: Maximum_Iterations_Exceeded):
    started again from the filter run on from the 960-s stage it converges, is kept, and the arc ends where it
    ends without the failure (0.268 deg RMS).  Until the IRLS-weighted Hessian (8a340af) the flare case failed so
    by itself (60 iterations, robust chi2/n 2.4); since then it converges from the propagation, so the failure
    is made here."""
    from pathlib import Path

    case = load_case(Path(__file__).resolve().parents[1] / "cases" / "avion-2024-02-22-flare" / "case.toml")
    arc, truth = build_arc(case), read_truth(case.folder / "truth.csv")
    real_solve, calls = sm.solve, []

    def solve(sub, inertia, st, model, init, sigma, **kw):
        calls.append(round(sub.duration_s))
        if calls[-1] >= 1900 and calls.count(calls[-1]) == 1 and sub.duration_s < arc.duration_s - 1.0:
            st = dataclasses.replace(st, max_iter=2)             # the propagated start's solve, unfinished
        return real_solve(sub, inertia, st, model, init, sigma, **kw)

    monkeypatch.setattr(sm, "solve", solve)
    est = sm.smooth(arc, dyn.Inertia(case.inertia_kg_m2), case.settings["smoother"], case.settings["seed"])
    assert est.success, est.status
    rescued = [s for a in est.stats["attempts"] for s in a["stages"] if "filter_rescue" in s]
    assert rescued and rescued[0]["filter_rescue"]["kept"], rescued
    assert rescued[0]["filter_rescue"]["propagated_status"] == "Maximum_Iterations_Exceeded"
    assert rescued[0]["success"] and rescued[0]["chi2_robust"] < rescued[0]["filter_rescue"]["propagated_chi2_robust"]
    idx = np.searchsorted(truth.t_s, est.t_s - 1e-6)
    assert np.degrees(np.sqrt(np.mean(att.error_angle_rad(est.q, truth.q[idx]) ** 2))) < 0.3


@pytest.mark.slow
def test_the_last_stage_the_propagation_led_astray_is_rescued_from_the_filter(monkeypatch):
    """As the test above, for the continuation's last stage (the whole arc), rescued since 2026-12-24: the
    flare case's whole-arc solve from the 1920-s stage's propagation held to 2 iterations is started again
    from the filter, kept, and the arc ends at 0.268 deg RMS.  Found on varied-missions draw 22 (a 3U at
    2.3 deg/s): its 1920-s stage in the truth's basin (robust chi2/n 1.04, 2.3 deg RMS), the whole arc grown
    from it 85 deg off at 2.2 after 179 iterations, and the arc rejected after every re-seed; rescued, it is
    accepted at 1.03 in 10 iterations (2.6 deg RMS, warned weakly determined with a 1.4-deg sigma)."""
    from pathlib import Path

    case = load_case(Path(__file__).resolve().parents[1] / "cases" / "avion-2024-02-22-flare" / "case.toml")
    arc, truth = build_arc(case), read_truth(case.folder / "truth.csv")
    real_solve, calls = sm.solve, []

    def solve(sub, inertia, st, model, init, sigma, **kw):
        calls.append(round(sub.duration_s))
        if sub.duration_s >= arc.duration_s - 1.0 and calls.count(calls[-1]) == 1:
            st = dataclasses.replace(st, max_iter=2)             # the propagated start's solve, unfinished
        return real_solve(sub, inertia, st, model, init, sigma, **kw)

    monkeypatch.setattr(sm, "solve", solve)
    est = sm.smooth(arc, dyn.Inertia(case.inertia_kg_m2), case.settings["smoother"], case.settings["seed"])
    assert est.success, est.status
    last = est.stats["attempts"][0]["stages"][-1]
    assert last["length_s"] >= arc.duration_s - 1.0 and last["filter_rescue"]["kept"], last
    assert last["filter_rescue"]["propagated_status"] == "Maximum_Iterations_Exceeded"
    assert last["success"] and last["chi2_robust"] < last["filter_rescue"]["propagated_chi2_robust"]
    idx = np.searchsorted(truth.t_s, est.t_s - 1e-6)
    assert np.degrees(np.sqrt(np.mean(att.error_angle_rad(est.q, truth.q[idx]) ** 2))) < 0.3


@pytest.mark.slow
def test_a_weakly_determined_answer_gets_a_second_opinion(tmp_path):
    """Global-convergence draw 40 (|ω| 0.09 deg/s, 1 h, model-consistent): the first start's fit is weakly
    determined about the field (12 % of the readings above 1 deg about their weakest axis), so a second start
    is asked for, and the arc ends within 1 deg RMS of the truth (0.51 deg: its readings' limit, where a
    truth-initialised solve lands too), flagged ambiguous for the white fit ~120 deg away.  Draw 37
    (0.26 deg/s) was this test's case until the IRLS-weighted Hessian (8a340af): its first start now
    converges to the truth and is not weakly determined, so it asks for no second opinion."""
    case, arc, truth = _global_convergence_draw(tmp_path, 40)
    est = sm.smooth(arc, dyn.Inertia(case.inertia_kg_m2), case.settings["smoother"], case.settings["seed"])
    assert est.success, est.status
    seeds = [a for a in est.stats["attempts"] if isinstance(a["candidate"], int)]
    assert len(seeds) == 2
    assert any("weakly determined" in e and "one more start for a second opinion" in e for e in est.stats["events"])
    assert ("ambiguous" in est.status) == ("ambiguity" in est.stats)
    if "ambiguity" in est.stats:
        assert est.stats["ambiguity"]["rms_deg"] > 30
    idx = np.searchsorted(truth.t_s, est.t_s - 1e-6)
    assert np.degrees(np.sqrt(np.mean(att.error_angle_rad(est.q, truth.q[idx]) ** 2))) < 1.0


@pytest.mark.slow
def test_when_the_filter_bank_picks_the_walk_the_smoothers_fits_decide(tmp_path):
    """Draw 5 of cases/sweeps/varied-6u12u.toml (12U, 1.8 deg/s, panel dipoles, 30 % dipole variation): the
    filter bank's likelihood prefers the walk; the faces' continuation from the same seed scores lower
    (robust chi-square + 2 effective parameters) and is the answer, more accurate (0.065 deg with the walk)."""
    from smoother.pipeline import estimate

    case, arc, truth = _global_convergence_draw(tmp_path, 5, sweep="varied-6u12u")
    est = estimate(case, arc, "smoother")              # the BLAS on one thread, as the sweeps ran it
    assert est.success, est.status
    assert est.stats["panels_choice"]["chosen"] == "walk"
    fc = est.stats["faces_check"]
    assert fc["chosen"] == "panels" and fc["panels_score"] < fc["walk_score"] and est.stats["panels"] == "on"
    # the answer is the faces' fit, or a fit from its start turned about the field: the arc's first starts led
    # nowhere, so the faces' answer gets its second opinions (5060719; 8 attempts in the sweep of 2026-12-23)
    answer = [a["candidate"] for a in est.stats["attempts"] if a.get("answer")]
    assert answer == ["faces"] or (len(answer) == 1 and str(answer[0]).startswith("turned"))
    idx = np.searchsorted(truth.t_s, est.t_s - 1e-6)
    assert np.degrees(np.sqrt(np.mean(att.error_angle_rad(est.q, truth.q[idx]) ** 2))) < 0.06


def test_once_the_sensing_axes_are_calibrated_the_faces_model_is_fitted_again(tmp_path):
    """`smoother.adapt_faces`: the process model is chosen before the sensing axes are calibrated, on readings
    the one-k model cannot follow (a 3-h flare-spec arc under 1 % gains and 0.5 deg tilts chose the walk and
    ended 0.68 deg off, the faces model 0.23: docs/design/smoother.md).  On a 20-min arc whose sunlit faces
    carry 0.03 A m² each, the walk's truth-started answer (5.6 deg off) gives a faces fit that scores lower and
    is 0.43 deg off; `adapt_faces` keeps it where the axes were calibrated and the case's ``panels`` is
    "auto", and does nothing where they were not, where the case fixes the model, or where the faces fit
    worse (`faces_refit`'s rule: lower `fit_score` within ``chi2_accept``)."""
    (tmp_path / "spec.toml").write_text(SPEC.format(duration=1201.0).replace("panel_Am2 = 0.0", "panel_Am2 = 0.03"))
    simulate_spec(tmp_path / "spec.toml", tmp_path / "case")
    case = load_case(tmp_path / "case" / "case.toml")
    arc, truth = build_arc(case), read_truth(tmp_path / "case" / "truth.csv")
    inertia = dyn.Inertia(case.inertia_kg_m2)
    walk = SmootherSettings(panels="off")
    layout = _layout(arc, truth, walk)
    model = nlp.make_model(walk, arc.t_s[0], arc.t_s[-1], "linear")
    sol = nlp.solve(arc, inertia, walk, model, _truth_initial(arc, truth, layout, model), 1.0, layout=layout)
    assert sol.success and not sol.model.n_faces

    def rms_deg(s):
        has = s.layout.reading >= 0
        idx = np.searchsorted(truth.t_s, arc.t_s[s.layout.reading[has]] - 1e-6)
        return np.degrees(np.sqrt(np.mean(att.error_angle_rad(s.x_slots[has][:, :4], truth.q[idx]) ** 2)))

    found = sm.Found(solution=sol, chi2_robust=sol.chi2_robust(1.0), accepted=True,
                     stats={"events": [], "panels": "off", "sensing": {"adopted": True}})
    out = sm.adapt_faces(found, arc, inertia, SmootherSettings(panels="auto"), 1.0)
    rec = out.stats["faces_after_sensing"]
    assert rec["chosen"] == "panels" and rec["panels_score"] < rec["walk_score"] and out.stats["panels"] == "on"
    assert out.solution.model.n_faces and out.chi2_robust == rec["panels_chi2_robust"]
    assert rms_deg(out.solution) < 0.2 * rms_deg(sol)
    assert any(e.startswith("process model after the sensing calibration: panels") for e in out.stats["events"])
    uncalibrated = dataclasses.replace(found, stats=dict(found.stats, sensing={"adopted": False}))
    assert sm.adapt_faces(uncalibrated, arc, inertia, SmootherSettings(panels="auto"), 1.0) is uncalibrated
    assert sm.adapt_faces(found, arc, inertia, SmootherSettings(panels="off"), 1.0) is found
    # the rule's other side: the faces' fit kept out where it scores no better (chi2_accept below its fit)
    refused, record = sm.faces_refit(sol, arc, inertia, SmootherSettings(panels="off", chi2_accept=0.9), 1.0)
    assert refused is None and record["chosen"] == "walk" and record["panels_score"] == float("inf")


@pytest.mark.slow
def test_a_weakly_determined_answer_gets_second_opinions_turned_about_the_field(tmp_path):
    """Draw 12 of cases/sweeps/varied-missions.toml (3U at 0.21 deg/s), where the readings do not single out
    the attitude: the answer gets its second opinions, and the status and a warning say it is ambiguous.

    Which start wins is not stable across machines on this arc: on 2026-12-17 every seed candidate led 63 deg
    RMS off and the start turned 90 deg won (robust chi2/n 0.9610 against 0.9626), 2.8 deg from the truth; on
    2026-12-21 (the trees of 12-20 and 12-21 alike) the candidates led 10.3 deg RMS off with a 7.7-deg
    median sigma, the three turned starts stopped at IPOPT's iteration limit at 0.9628 against 0.9624, and the
    180-deg one, 116 deg away, made the status ambiguous; the commit that added this test (26bc019) gave 62.8
    deg with a 5.4-deg sigma that day, flagged ambiguous.  On 2026-12-24, with the faces check's rigid stages
    face-free (17d3031), the faces' fit (0.96104) beat the walk's and the start turned 90 deg reached it too:
    2.85 deg RMS with a 7.6-deg sigma (NEES 1.0), flagged weakly determined and not ambiguous (no other white
    fit far away: the 180-deg start stopped at its iteration limit).  Asserted is what held every time: the
    second opinions, and a status and warning that do not claim a confident answer; the answer's error against
    the truth (2.8, 10.3, 62.8, 2.85 deg) is the machine's and the code's."""
    from smoother.pipeline import estimate

    case, arc, _ = _global_convergence_draw(tmp_path, 12, sweep="varied-missions")
    est = estimate(case, arc, "smoother")              # the BLAS on one thread, as the sweeps ran it
    assert est.success, est.status
    turned = [a for a in est.stats["attempts"] if str(a["candidate"]).startswith("turned")]
    assert len(turned) == len(sm.TURNED_STARTS_DEG)
    if "ambiguous" in est.status:
        assert est.stats["ambiguity"]["rms_deg"] > 30
        assert any("do not single out this attitude" in w for w in est.stats["warnings"])
    else:
        assert "weakly determined" in est.status and np.median(np.degrees(est.sigma_att_rad)) > 3
        assert any("the attitude is weakly determined" in w for w in est.stats["warnings"])


@pytest.mark.slow
def test_an_answer_found_after_failed_starts_gets_second_opinions_turned_about_the_field(tmp_path):
    """Draw 17 of cases/sweeps/varied-missions.toml (3U at 0.64 deg/s, 2-count noise): the first start stops at
    IPOPT's iteration limit, the second repeats its fit, and a new search's start converges white and well
    determined 74 deg off (robust chi2/n 0.968), which 31444a3 accepted with a 0.62-deg sigma and a plain
    status.  Found after failed starts, the answer gets its turned second opinions; on 2026-12-22 the start turned
    180 deg fitted at 0.940 (the truth's own fit) and was the answer, 0.50 deg RMS off, flagged ambiguous by the
    white fit it replaced.  Since the last stage is rescued from the filter too (2026-12-24) the first start
    reaches the truth's fit itself (0.9407, its 1920-s and whole-arc stages from the filter), weakly determined,
    so a second start and the turned opinions run and all come back to it: 0.50 deg RMS, warned weakly
    determined.  Asserted: the opinions ran, and the result is within 2 deg of the truth or says it is
    ambiguous, never a confident wrong answer."""
    from smoother.pipeline import estimate

    case, arc, truth = _global_convergence_draw(tmp_path, 17, sweep="varied-missions")
    est = estimate(case, arc, "smoother")              # the BLAS on one thread, as the sweeps ran it
    assert est.success, est.status
    assert any("second opinions from its start turned" in e for e in est.stats["events"])
    turned = [a for a in est.stats["attempts"] if str(a["candidate"]).startswith("turned")]
    assert len(turned) == len(sm.TURNED_STARTS_DEG)
    idx = np.searchsorted(truth.t_s, est.t_s - 1e-6)
    rms = np.degrees(np.sqrt(np.mean(att.error_angle_rad(est.q, truth.q[idx]) ** 2)))
    assert rms < 2.0 or "ambiguous" in est.status, (rms, est.status)


def test_effective_parameters_count_the_free_unknowns_and_less_under_a_prior(short_case):
    """tr(H) of the readings: every free unknown once when no prior holds any (the 6 attitude and rate
    degrees of freedom of the first node, k, three offsets, three dipole components), fewer with the field
    error's Gauss-Markov prior on its knots; and Akaike's score is the robust chi-square plus twice that."""
    case, arc, truth = short_case
    arc = arc.slice(0.0, 300.0)
    inertia = dyn.Inertia(case.inertia_kg_m2)
    counts = []
    for fe in (0.0, 30.0):
        settings = SmootherSettings(robust="l2", dipole="constant", bias="constant", sigma_torque_Nm=0.0,
                                    panels="off", field_error_nT=fe, field_error_knot_s=60.0)
        layout = _layout(arc, truth, settings)
        model = nlp.make_model(settings, arc.t_s[0], arc.t_s[-1], "constant")
        sol = nlp.solve(arc, inertia, settings, model, _truth_initial(arc, truth, layout, model), 1.0, layout=layout)
        assert sol.success
        counts.append((sm.effective_parameters(sol), 13 + 3 * model.n_field))
        e = sol.e_raw[sol.layout.reading >= 0]
        assert sm.fit_score(sol, 1.0) == pytest.approx(np.sum(np.minimum(e * e, 25.0)) + 2 * counts[-1][0])
    assert counts[0][0] == pytest.approx(13.0, abs=1e-6)
    assert 13.0 < counts[1][0] < counts[1][1] - 1.0          # the field-error knots count, but less than one each


def test_a_turned_start_keeps_the_body_field_and_turns_about_it(short_case):
    """`turned_start`: the answer's first-node state turned by 90/180/270 deg about the body-frame field has
    the same body-frame field there (the first readings cannot tell them apart), differs from it by that
    angle, and keeps the rate, scale, offsets and dipole of the first knots."""
    from types import SimpleNamespace

    case, arc, truth = short_case
    x0 = np.concatenate([truth.q[0], truth.omega_body_rad_s[0]])
    c = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])
    m = np.array([[0.01, -0.02, 0.03], [0.0, 0.0, 0.0]])
    answer = SimpleNamespace(x_nodes=np.vstack([x0, x0]), layout=SimpleNamespace(node_t_s=arc.t_s[:2]), k=0.043,
                             c_knots=c, m_knots=m, model=SimpleNamespace(dipole="linear"))
    b_gcrf = arc.env_at(arc.t_s[:1])[0]
    b_body = att.rotate(truth.q[:1], b_gcrf)
    for angle in sm.TURNED_STARTS_DEG:
        start = sm.turned_start(answer, arc, angle)
        assert start.x_nodes.shape == (1, 7)
        assert np.allclose(att.rotate(start.x_nodes[:, :4], b_gcrf), b_body, rtol=0, atol=1e-9 * np.abs(b_body).max())
        turned = np.degrees(att.error_angle_rad(start.x_nodes[0, :4], truth.q[0]))
        assert turned == pytest.approx(min(angle, 360.0 - angle), abs=1e-9)
        assert np.array_equal(start.x_nodes[0, 4:], x0[4:]) and start.k == 0.043
        assert np.array_equal(start.c_knots, c[:1]) and np.array_equal(start.m_knots, m[:1])


def _truth_started_solution(short_case, stop_s: float, **settings):
    """The short case's first ``stop_s`` with a constant dipole and bias, solved from the truth."""
    case, arc, truth = short_case
    sub = arc.slice(0.0, stop_s)
    settings = SmootherSettings(dipole="constant", bias="constant", panels="off", **settings)
    layout = _layout(sub, truth, settings)
    model = nlp.make_model(settings, sub.t_s[0], sub.t_s[-1], "constant")
    sol = nlp.solve(sub, dyn.Inertia(case.inertia_kg_m2), settings, model, _truth_initial(sub, truth, layout, model),
                    1.0, layout=layout)
    assert sol.success
    return sub, settings, sol


def _field_solution(short_case, level=30.0):
    sub, settings, sol = _truth_started_solution(short_case, 240.0, field_error_nT=level, field_error_knot_s=60.0)
    assert sol.model.n_field
    return sub, settings, sol


def test_the_field_error_level_step_is_the_posteriors_second_moment(short_case):
    """One EM step of the field error's RMS magnitude: sqrt(mean over knots of |f̂|² + tr P_f), P_f from the
    dense covariance; on an arc without field error and a 30-nT prior it stays below the prior (the readings
    shrink it a little where they resolve it), so nothing is raised."""
    _, settings, sol = _field_solution(short_case)
    cov, iF = covariance.covariance(sol), sol.problem.index["F"]
    tr = np.diag(cov[iF, iF]).reshape(-1, 3).sum(axis=1) * nlp.FE_SCALE_NT ** 2
    expected = np.sqrt(np.mean(np.sum(sol.f_knots ** 2, axis=1) + tr))
    assert sm.field_error_level(sol) == pytest.approx(expected, rel=1e-9)
    assert 5.0 < sm.field_error_level(sol) <= 30.0 * 1.01
    found = sm.Found(solution=sol, chi2_robust=sol.chi2_robust(1.0), accepted=True, stats={"events": []})
    out = sm.adapt_field_error(found, settings, 1.0)
    assert out.solution is sol and "raised_to_nT" not in out.stats["field_error_level"]


def test_a_resolved_larger_field_error_raises_the_level_once_and_re_solves(short_case, monkeypatch):
    """Re-solving with the priors unchanged returns the same answer; when the EM step says more than 1.2x the
    level, the level is raised to it (at most 3x) and the arc re-solved, the field's sigma widening with it."""
    sub, settings, sol = _field_solution(short_case)
    same = sm.resolve_with_priors(sol, {"prior_f0": 1.0, "prior_f": 1.0}, 1.0)
    assert same.success and np.allclose(same.w_opt, sol.w_opt, atol=1e-6)
    for step, raised in ((50.0, 50.0), (400.0, 90.0)):
        monkeypatch.setattr(sm, "field_error_level", lambda s, step=step: step if s is sol else 0.0)
        found = sm.Found(solution=sol, chi2_robust=sol.chi2_robust(1.0), accepted=True,
                         stats={"events": [], "iterations": -1, "solve_s": 100.0})
        out = sm.adapt_field_error(found, settings, 1.0)
        rec = out.stats["field_error_level"]
        assert rec["raised_to_nT"] == pytest.approx(raised) and out.solution is not sol
        # the re-solve is the answer: its iterations are the run's, its time is added to the run's
        assert out.stats["iterations"] == out.solution.iterations >= 0
        assert out.stats["solve_s"] == pytest.approx(100.0 + out.solution.solve_s)
        assert "field error's level raised from 30" in out.stats["events"][-1]
        # a step beyond the cap is warned: a field that disturbed is rare, a fit that slid is not
        warned = [w for w in out.stats.get("warnings", []) if "asks for" in w]
        assert len(warned) == (step > sm.FIELD_LEVEL_MAX * settings.field_error_nT)
        before = covariance.to_estimate(sol, sub, 1.0, "smoother", {}).field_error_gcrf_nT.sigma
        after = covariance.to_estimate(out.solution, sub, 1.0, "smoother", {}).field_error_gcrf_nT.sigma
        assert np.all(after > before)
    # off: untouched
    found = sm.Found(solution=sol, chi2_robust=1.0, accepted=True, stats={"events": []})
    assert sm.adapt_field_error(found, dataclasses.replace(settings, adapt_field_error=False), 1.0) is found


def _torque_solution(short_case):
    sub, settings, sol = _truth_started_solution(short_case, 300.0, field_error_nT=0.0)
    assert sol.model.torque
    return sub, settings, sol


def test_the_log_evidence_is_the_laplace_approximation_of_the_constrained_fit(short_case):
    """`log_evidence` = -cost - log det(N)/2 with N the information in the free unknowns.  Checked against the
    dense KKT matrix K = [[JᵀJ, Gᵀ], [G, 0]] without the null-space code: |det K| = det(G_d)² det(N), G_d the
    constraints' columns of the dependent unknowns (the nodes after the first and the first quaternion's
    largest component)."""
    _, _, sol = _torque_solution(short_case)
    prob = sol.problem
    J, G, _ = (m.toarray() for m in prob.linear_jacobians(sol.w_opt, sol.p_val))
    m = G.shape[0]
    K = np.block([[J.T @ J, G.T], [G, np.zeros((m, m))]])
    ix = prob.index["X"]
    dep = np.r_[ix.start + int(np.argmax(np.abs(sol.w_opt[ix.start:ix.start + 4]))), np.arange(ix.start + 7, ix.stop)]
    logdet_n = np.linalg.slogdet(K)[1] - 2.0 * np.linalg.slogdet(G[:, dep])[1]
    _, E = prob.residual_fn(sol.w_opt, sol.p_val)
    expected = -0.5 * float(np.sum(np.square(np.asarray(E)))) - 0.5 * logdet_n
    assert sm.log_evidence(sol) == pytest.approx(expected, abs=1e-6 * abs(logdet_n))


def test_the_torque_density_is_raised_while_the_evidence_rises(short_case, monkeypatch):
    """`adapt_torque_level` re-solves at the density raised by each of TORQUE_FACTORS in turn and keeps each
    while the log evidence rises by TORQUE_EVIDENCE_MIN; on this arc (no torque in the truth) the real evidence
    prefers the case's density, so nothing is raised; with an evidence that peaks at 10x, 10x is kept, the
    re-solve is the answer and the torques' sigma widens; off: untouched."""
    sub, settings, sol = _torque_solution(short_case)
    found = sm.Found(solution=sol, chi2_robust=sol.chi2_robust(1.0), accepted=True,
                     stats={"events": [], "iterations": -1, "solve_s": 100.0})
    out = sm.adapt_torque_level(found, settings, 1.0)
    rec = out.stats["torque_level"]
    assert out.solution is sol and "raised_to_Nm" not in rec
    assert len(rec["tried"]) == 1 and rec["tried"][0]["log_evidence_gain"] < sm.TORQUE_EVIDENCE_MIN

    tau0 = float(sol.p_val[nlp._p_slice(sol.problem, "prior_tau")][0])

    def peaked(s):              # highest at 10x the case's density, 30 per decade on either side
        return -30.0 * abs(np.log10(float(s.p_val[nlp._p_slice(s.problem, "prior_tau")][0]) / tau0) - 1.0)

    monkeypatch.setattr(sm, "log_evidence", peaked)
    out = sm.adapt_torque_level(found, settings, 1.0)
    rec = out.stats["torque_level"]
    assert [t["density_Nm"] for t in rec["tried"]] == pytest.approx([settings.sigma_torque_Nm * f
                                                                     for f in sm.TORQUE_FACTORS])
    assert rec["raised_to_Nm"] == pytest.approx(10.0 * settings.sigma_torque_Nm) and out.solution is not sol
    assert float(out.solution.p_val[nlp._p_slice(sol.problem, "prior_tau")][0]) == pytest.approx(10.0 * tau0)
    assert out.stats["iterations"] == out.solution.iterations >= 0
    assert out.stats["solve_s"] == pytest.approx(100.0 + rec["solve_s"])
    assert "process torque's density raised from 2e-07 to 2e-06" in out.stats["events"][-1]
    iT = sol.problem.index["T"]
    widened = [np.sqrt(np.diag(covariance.covariance(s))[iT]) * float(s.p_val[nlp._p_slice(s.problem, "prior_tau")][0])
               for s in (sol, out.solution)]
    assert np.median(widened[1] / widened[0]) > 2.0
    # off: untouched
    assert sm.adapt_torque_level(found, dataclasses.replace(settings, adapt_torque=False), 1.0) is found
