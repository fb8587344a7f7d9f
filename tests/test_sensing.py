"""The sensing axes beyond one k (smoother.sensing): the design matrix against finite differences of the NLP's
residuals, the score test quiet on a model-consistent arc, and the calibration recovering the simulator's
sensing matrix (per-axis gains, tilted axes) with the attitude, through `smoother.adapt_sensing`.

The arcs are `test_nlp`'s short case, and the same spacecraft and orbit with the simulator's [sensing] defect.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from smoother import attitude as att
from smoother import covariance
from smoother import dynamics as dyn
from smoother import sensing
from smoother import smoother as sm
from smoother.case import load_case
from smoother.pipeline import build_arc
from smoother.settings import SeedSettings, SmootherSettings
from smoother.simulator import simulate_spec
from smoother.telemetry import read_truth

from test_nlp import SPEC, short_case  # noqa: F401  (a fixture)
from test_smoother import _truth_started_solution

#: The simulator's defect: 2 % of gain and 1 deg of tilt (1-sigma) on the short case's spacecraft and orbit.
SENSING = "\n[sensing]\ngain_error = 0.02\nmisalignment_deg = 1.0\n"


@pytest.fixture(scope="module")
def tilted_case(tmp_path_factory):
    d = tmp_path_factory.mktemp("tilted")
    (d / "spec.toml").write_text(SPEC.format(duration=600.0) + SENSING)
    simulate_spec(d / "spec.toml", d / "case")
    case = load_case(d / "case" / "case.toml")
    return case, build_arc(case), read_truth(d / "case" / "truth.csv")


def _errors_deg(sol, sub, truth) -> np.ndarray:
    """The attitude error (deg) of a solution at every reading of ``sub`` against the truth there."""
    has = sol.layout.reading >= 0
    t = sub.t_s[sol.layout.reading[has]]
    idx = np.searchsorted(truth.t_s, t - 1e-6)
    assert np.allclose(truth.t_s[idx], t)
    return np.degrees(att.error_angle_rad(sol.x_slots[has][:, :4], truth.q[idx]))


def test_matrix_and_the_axes_it_describes():
    one_deg = np.radians(1.0)
    delta = np.zeros(len(sensing.PARAMETERS))
    delta[sensing.PARAMETERS.index("T_yx")] = np.sin(one_deg)
    delta[sensing.PARAMETERS.index("T_yy-1")] = np.cos(one_deg) - 1.0
    delta[sensing.PARAMETERS.index("T_zz-1")] = 0.02
    T = sensing.matrix(delta)
    assert T[0, 0] == 1.0 and T[2, 2] == pytest.approx(1.02)
    d = sensing.describe(T)
    np.testing.assert_allclose(d["gains"], [1.0, 1.0, 1.02], rtol=1e-12)
    np.testing.assert_allclose(d["tilt_deg"], [0.0, 1.0, 0.0], atol=1e-9)
    assert d["non_orthogonality_deg"]["xy"] == pytest.approx(-1.0, abs=1e-9)     # x and y 89 deg apart
    assert d["non_orthogonality_deg"]["xz"] == pytest.approx(0.0, abs=1e-9)


def test_the_design_matrix_is_the_derivative_of_the_nlps_residuals(short_case):
    """D's columns against central differences of the NLP's residual vector E at the solution, its readings'
    rows of T moved by ±ε in each entry of δ (`sensing.with_sensing`, the unknowns held): the kernel's slope,
    the weights and the offsets' share included."""
    case, arc, truth = short_case
    sub, _, sol = _truth_started_solution((case, arc, truth), 300.0)
    D = sensing._design(sol, sub, robust=True)
    eps = 1e-6
    for c in range(len(sensing.PARAMETERS)):
        e = np.zeros(len(sensing.PARAMETERS))
        e[c] = eps
        E = []
        for sign in (1.0, -1.0):
            p, _ = sensing.with_sensing(sol, sub, sensing.matrix(sign * e), np.eye(3))
            E.append(np.asarray(sol.problem.residual_fn(sol.w_opt, p)[1]).ravel())
        fd = (E[0] - E[1]) / (2 * eps)
        assert np.abs(D[:, c]).max() > 1.0                    # a reading row moves by k |B| / sigma ~ 1e3
        np.testing.assert_allclose(D[:, c], fd, rtol=0, atol=1e-5 * np.abs(D[:, c]).max())


def test_the_score_is_quiet_on_a_model_consistent_arc(short_case):
    """Without a sensing error the score is chi-square with 8 dof: far below `SCORE_MIN`, below its 99.99 %
    point (31.8), and `adapt_sensing` leaves the answer as it was."""
    case, arc, truth = short_case
    sub, settings, sol = _truth_started_solution((case, arc, truth), 480.0)
    info = sensing.score(sol, sub)
    assert info["score"] < 31.8
    found = sm.Found(solution=sol, chi2_robust=sol.chi2_robust(1.0), accepted=True, stats={"events": []})
    same = sm.adapt_sensing(found, sub, settings, 1.0)
    assert same.solution is sol and not same.stats["sensing"].get("adopted")


def test_a_tilted_sensor_is_calibrated_and_its_attitude_follows(tilted_case):
    """The simulator's tilted, gained axes (2 % and 1 deg, 1-sigma) on an 8-min arc: `adapt_sensing` finds
    T = (truth's rows) / (its x axis's gain) within three of its sigmas, the fit and the attitude better than
    the one-k fit's, the attitude's sigma with T's share (`consider_columns`) honest against the truth, and
    an event says so; ``sensing = "off"`` does nothing.  (So short an arc tells T only to 1-3 %: the
    attitude is still ~1.7 deg off, where the one-k fit was 3.7 deg off and its sigma said 0.1.)"""
    case, arc, truth = tilted_case
    sub, settings, sol = _truth_started_solution((case, arc, truth), 480.0)
    before = _errors_deg(sol, sub, truth)
    found = sm.Found(solution=sol, chi2_robust=sol.chi2_robust(1.0), accepted=True, stats={"events": []})
    off = sm.adapt_sensing(found, sub, dataclasses.replace(settings, sensing="off"), 1.0)
    assert off is found
    out = sm.adapt_sensing(found, sub, settings, 1.0)
    rec = out.stats["sensing"]
    assert rec["adopted"] and rec["score"] > sensing.SCORE_MIN and out.accepted
    assert any("sensing axes calibrated" in e for e in out.stats["events"])
    s = case.truth["sensing"]
    T_true = np.asarray(s["gains"])[:, None] * np.asarray(s["axes_body"])
    T_true = T_true / T_true[0, 0]
    d_true = np.array([T_true[i, j] - (i == j) for i, j in sensing._ENTRIES])
    np.testing.assert_array_less(np.abs(np.asarray(rec["delta"]) - d_true), 3.0 * np.asarray(rec["sigma"]))
    assert out.chi2_robust < 0.9 * found.chi2_robust
    after = _errors_deg(out.solution, sub, truth)
    assert np.sqrt(np.mean(after ** 2)) < 0.6 * np.sqrt(np.mean(before ** 2))
    extra = sensing.consider_columns(out.solution, sub, np.asarray(rec["cov"]))
    est = covariance.to_estimate(out.solution, sub, 1.0, "smoother", {}, extra_root=extra)
    plain = covariance.to_estimate(out.solution, sub, 1.0, "smoother", {})
    sig = np.degrees(np.sqrt(np.trace(est.cov_att_rad2, axis1=1, axis2=2)))
    sig_plain = np.degrees(np.sqrt(np.trace(plain.cov_att_rad2, axis1=1, axis2=2)))
    assert np.median(sig) > 2.0 * np.median(sig_plain)      # T's uncertainty dominates on so short an arc
    assert np.mean((after / sig) ** 2) < 2.0          # the same readings in the same order; 1 is right


def test_a_refusal_the_sensing_axes_account_for_ends_the_reseeds_and_is_calibrated(tilted_case):
    """`smoother.smooth` on the tilted arc from no guess, with ``chi2_accept`` tightened below its one-k fit
    (1.1) so that the fit is refused as 1 deg of tilt refuses a 1-h arc: the calibration accounts for the
    refusal, no further start is made (`find_solution`), and the calibrated answer is accepted."""
    case, arc, truth = tilted_case
    settings = SmootherSettings(chi2_accept=1.05)
    est = sm.smooth(arc, dyn.Inertia(case.inertia_kg_m2), settings, SeedSettings(population=120, generations=40))
    events = est.stats["events"]
    assert est.success and len(est.stats["attempts"]) == 1
    assert any("the sensing axes account for it" in e and "no re-seed" in e for e in events)
    assert any("sensing axes calibrated" in e and "now accepted" in e for e in events)
    assert est.stats["sensing"]["adopted"] and est.stats["sensing"]["chi2_robust"] <= settings.chi2_accept


@pytest.mark.parametrize("way", ["sensing off", "score below SCORE_MIN"])
def test_a_refusal_the_sensing_axes_do_not_account_for_is_reseeded(tilted_case, monkeypatch, way):
    """The other side of the test above: where the calibration is not tried (``sensing = "off"``) or tried and
    not kept (its score below `SCORE_MIN`), a refused fit is re-seeded from the next start as before, and the
    arc ends refused with its status (806faa6 crashed here with a TypeError on the next start: the candidate
    counter was reused for the calibration's result; the one-k side of the sensing sweep found it)."""
    case, arc, truth = tilted_case
    settings = SmootherSettings(chi2_accept=1.05, max_reseeds=1, second_opinions=False)
    if way == "sensing off":
        settings = dataclasses.replace(settings, sensing="off")
    else:
        monkeypatch.setattr(sensing, "SCORE_MIN", 1e12)
    est = sm.smooth(arc, dyn.Inertia(case.inertia_kg_m2), settings, SeedSettings(population=120, generations=40))
    assert not est.success and est.status.startswith("rejected")
    assert len(est.stats["attempts"]) == 2
    assert any("re-seeding from the next candidate" in e for e in est.stats["events"])
    assert not any("the sensing axes account for it" in e for e in est.stats["events"])
