"""The batch smoother: cost at truth, derivatives, recovery of a seeded truth, bad settings.

The arcs come from the project's simulator (smoother.simulator) through the
same path a user's case takes (case.toml -> pipeline.build_arc).
"""

from __future__ import annotations

import dataclasses
import shutil

import casadi as ca
import numpy as np
import pytest

from smoother import attitude as att
from smoother import dynamics as dyn
from smoother import smoother as sm
from smoother.case import load_case
from smoother.errors import SettingsError
from smoother.pipeline import build_arc
from smoother.settings import SeedSettings, SmootherSettings
from smoother.simulator import simulate_spec
from smoother.telemetry import read_truth

one_hundredth_deg = 0.01
SPEC = """
name = "test-short"
seed = 7
start = "2024-02-22T22:25:00Z"
duration_s = {duration}

[spacecraft]
inertia_kg_m2 = [0.119, 0.084, 0.050]

[initial]
q = [0.453, -0.648, 0.117, -0.602]
omega_deg_s = [0.46, 0.13, 0.42]

[sensor]
k = 0.0431
bias_nT = [-12463.0, -9492.0, -10948.0]
noise_sigma = 1.0
round_to_counts = false
jitter_s = 0.0
outlier_fraction = 0.0

[bias_drift]
enabled = false

[dipole]
enabled = true
constant_Am2 = [0.02, -0.01, 0.015]
variation_fraction = 0.0
panel_Am2 = 0.0

[disturbance]
enabled = false

[field_error]
enabled = false
"""


@pytest.fixture(scope="module")
def short_case(tmp_path_factory):
    """A model-consistent 10-min arc: constant dipole and bias, IGRF field, Gaussian noise of 1 count."""
    d = tmp_path_factory.mktemp("short")
    (d / "spec.toml").write_text(SPEC.format(duration=600.0))
    simulate_spec(d / "spec.toml", d / "case")
    case = load_case(d / "case" / "case.toml")
    return case, build_arc(case), read_truth(d / "case" / "truth.csv")


def _layout(arc, truth, settings):
    """The layout of an arc with the RK4 step the smoother would take at the truth's fastest rate."""
    step = sm.with_step_for(settings, np.hstack([truth.q, truth.omega_body_rad_s])).max_step_s
    return sm.make_layout(arc.t_s, settings.shooting_interval_s, step)


def _truth_initial(arc, truth, layout, model, k=0.0431, bias=(-12463.0, -9492.0, -10948.0),
                   m=(0.02, -0.01, 0.015)):
    idx = np.searchsorted(truth.t_s, layout.node_t_s - 1e-6)
    assert np.allclose(truth.t_s[idx], layout.node_t_s), "nodes must fall on truth rows"
    x = np.concatenate([truth.q[idx], truth.omega_body_rad_s[idx]], axis=1)
    return sm.Initial(x_nodes=x, k=k, c_knots=k * np.array([bias] * len(model.bias_knots_s)),
                      m_knots=np.array([m] * len(model.dipole_knots_s)))


def test_cost_at_truth_equals_independent_residual_sum(short_case):
    case, arc, truth = short_case
    arc = arc.slice(0.0, 580.0)                  # 29 intervals of exactly 20 s: every node is a truth row
    settings = SmootherSettings(robust="l2", dipole="constant")
    layout = _layout(arc, truth, settings)
    model = sm.make_model(settings, arc.t_s[0], arc.t_s[-1], "constant")
    prob = sm.get_problem(dyn.Inertia(case.inertia_kg_m2), layout, model, settings)
    init = _truth_initial(arc, truth, layout, model)
    p = sm._parameters(prob, arc, layout, model, settings, 1.0, init.k, sm.Prior())
    w = sm._pack(prob, init, init.k, model, layout.M)
    e_raw, E = (np.array(v).ravel() for v in prob.residual_fn(w, p))
    # independent: the interface's measurement model on the truth file's attitude
    idx = np.searchsorted(truth.t_s, arc.t_s - 1e-6)
    b_body = att.rotate(truth.q[idx], arc.b_gcrf_nT)
    y_model = 0.0431 * (b_body[np.arange(arc.n), arc.axis] + np.array([-12463.0, -9492.0, -10948.0])[arc.axis])
    independent = np.sum((arc.y - y_model) ** 2)
    nlp_sum = np.sum(E ** 2)                     # priors are off: E is the readings' (y - yhat)/sigma
    # the NLP propagates by RK4 from the truth nodes: 1e-4 counts of difference at most
    assert nlp_sum == pytest.approx(independent, rel=1e-5)
    has = layout.reading >= 0
    order = np.argsort(layout.reading[has])
    assert np.max(np.abs(e_raw.reshape(layout.M, layout.S)[has][order] - (arc.y - y_model))) < 1e-3


@pytest.mark.parametrize("knotted, panels, field, lifted",
                         [(False, False, False, False), (True, False, False, False), (True, True, False, False),
                          (True, False, True, False), (True, True, True, True)],
                         ids=["constant", "knotted-bias-and-dipole", "knotted-with-panel-faces",
                              "knotted-with-field-error", "all-with-lifted-residuals"])
def test_casadi_jacobians_match_finite_differences(short_case, knotted, panels, field, lifted):
    """Residual, constraint and slot-state Jacobians (chained through the lifted copies) against central differences."""
    case, arc, truth = short_case
    if knotted:
        settings = SmootherSettings(robust="huber", dipole="linear", dipole_knot_s=40.0, bias="linear",
                                    bias_knot_s=40.0, panels="on" if panels else "off",
                                    field_error_nT=30.0 if field else 0.0, field_error_knot_s=30.0)
    else:
        settings = SmootherSettings(robust="huber", dipole="constant", field_error_nT=0.0)
    sub = arc.slice(0.0, 120.0)                  # 6 intervals of 20 s
    layout = _layout(sub, truth, settings)
    model = sm.make_model(settings, sub.t_s[0], sub.t_s[-1], settings.dipole)
    assert (len(model.dipole_knots_s) > 2 and len(model.bias_knots_s) > 2) == knotted
    prob = sm.get_problem(dyn.Inertia(case.inertia_kg_m2), layout, model, settings, lifted_residuals=lifted)
    init = _truth_initial(sub, truth, layout, model)
    if panels:
        init.d_faces = 0.01 * np.random.default_rng(2).standard_normal((model.n_faces, 3))
    assert (model.n_field == 5) == field
    if field:
        init.f_knots = 20.0 * np.random.default_rng(3).standard_normal((model.n_field, 3))
    p = sm._parameters(prob, sub, layout, model, settings, 1.0, init.k, sm.Prior())
    w = sm._pack(prob, init, init.k, model, layout.M) + 1e-3 * np.random.default_rng(0).standard_normal(prob.n_w)
    J, G, Jx = (m.toarray() for m in prob.linear_jacobians(w, p))       # one derivative pass gives all three
    jacobians = {
        "E": (J, lambda v: np.array(prob.residual_fn(v, p)[1]).ravel()),
        "g": (G, lambda v: np.array(prob.g_fn(v, p)).ravel()),
        "xs": (Jx, lambda v: np.array(prob.slots_fn(v, p)).ravel(order="F")),
    }
    rng = np.random.default_rng(1)
    globals_ = np.arange(prob.index["k"].start, prob.index["Md"].stop)     # k, every offset and dipole knot
    faces = np.arange(prob.index["D"].start, prob.index["D"].stop)          # the face dipoles (panels)
    assert len(faces) == 18 * panels
    if panels:   # the arc is sunlit: the faces turn the body, so the readings depend on them
        assert np.all(np.abs(jacobians["E"][0][:, faces]).max(axis=0) > 1e-6)
    fe = np.arange(prob.index["F"].start, prob.index["F"].stop)             # the field-error knots
    assert len(fe) == 15 * field
    cols = np.concatenate([rng.choice(prob.index["X"].stop, size=8, replace=False), globals_, faces, fe])
    for name, (J, fun) in jacobians.items():
        for col in cols:
            h = 1e-6
            wp, wm = w.copy(), w.copy()
            wp[col] += h
            wm[col] -= h
            fd = (fun(wp) - fun(wm)) / (2 * h)
            assert np.allclose(J[:, col], fd, rtol=1e-4, atol=1e-5 * max(1.0, np.abs(fd).max())), (name, col)


@pytest.mark.parametrize("knotted, panels, field, lifted",
                         [(False, False, False, False), (True, True, True, False), (True, True, True, True)],
                         ids=["constant", "knotted-with-faces-and-field-error", "the-same-with-lifted-residuals"])
def test_the_solvers_derivatives_are_casadis_own(short_case, knotted, panels, field, lifted):
    """IPOPT's constraint Jacobian and Gauss-Newton Hessian, assembled from the intervals' own Jacobians
    (`_solver_derivatives`), equal CasADi's automatic derivatives of the NLP."""
    case, arc, truth = short_case
    settings = SmootherSettings(robust="huber", dipole="linear" if knotted else "constant", dipole_knot_s=40.0,
                                bias="linear" if knotted else "constant", bias_knot_s=40.0,
                                panels="on" if panels else "off", field_error_nT=30.0 if field else 0.0,
                                field_error_knot_s=30.0)
    sub = arc.slice(0.0, 120.0)
    layout = _layout(sub, truth, settings)
    model = sm.make_model(settings, sub.t_s[0], sub.t_s[-1], settings.dipole)
    prob = sm.get_problem(dyn.Inertia(case.inertia_kg_m2), layout, model, settings, lifted_residuals=lifted)
    nlp = prob.symbols["nlp"]
    x, pv = nlp["x"], nlp["p"]
    init = _truth_initial(sub, truth, layout, model)
    p = sm._parameters(prob, sub, layout, model, settings, 1.0, init.k, sm.Prior())
    w = sm._pack(prob, init, init.k, model, layout.M)
    rng = np.random.default_rng(4)
    xv = np.array(prob.expand_fn(w, p)).ravel() + 1e-3 * rng.standard_normal(x.shape[0])
    jac_g = prob.solver.get_function("nlp_jac_g")
    ad = ca.Function("ad", [x, pv], [ca.jacobian(nlp["g"], x), nlp["g"]])
    J_ad, g_ad = (np.array(v) for v in ad(xv, p))
    g_h, J_h = (np.array(v) for v in jac_g(xv, p))
    np.testing.assert_allclose(g_h, g_ad, rtol=0, atol=1e-12)
    np.testing.assert_allclose(J_h, J_ad, rtol=1e-9, atol=1e-9 * np.abs(J_ad).max())
    if not lifted:
        # the Gauss-Newton Hessian: JᵀJ of the stacked residuals E, whose Jacobian is CasADi's
        J_E = np.array(ca.Function("ad_E", [x, pv], [ca.jacobian(prob.symbols["E"], x)])(xv, p))
        H = np.array(prob.solver.get_function("nlp_hess_l")(xv, p, 1.0, np.zeros(jac_g.size1_out(0))))
        np.testing.assert_allclose(H, np.triu(J_E.T @ J_E), rtol=1e-9, atol=1e-9 * np.abs(H).max())


def _knotted_400s(short_case, perturbation, seed):
    """The first 400 s with linear bias and dipole at 100-s knots, started from the truth with the node
    states perturbed by ``perturbation`` (Gaussian, per component): arc, inertia, settings, layout, model, init."""
    case, arc, truth = short_case
    arc = arc.slice(0.0, 400.0)
    settings = SmootherSettings(dipole="linear", dipole_knot_s=100.0, bias="linear", bias_knot_s=100.0)
    layout = _layout(arc, truth, settings)
    model = sm.make_model(settings, arc.t_s[0], arc.t_s[-1], "linear")
    init = _truth_initial(arc, truth, layout, model)
    init.x_nodes = init.x_nodes + perturbation * np.random.default_rng(seed).standard_normal(init.x_nodes.shape)
    return arc, dyn.Inertia(case.inertia_kg_m2), settings, layout, model, init


def test_a_warm_solve_with_lifted_residuals_finds_the_same_solution(short_case):
    """The warm-start formulation (the readings' residuals lifted into the unknowns, `_build`) reaches the
    same optimum as the plain one from the same near-truth start (the same unknowns and cost, the cost
    evaluated from the unknowns, not from the lifted residuals), and the same covariance."""
    arc, inertia, settings, layout, model, init = _knotted_400s(short_case, 1e-3, seed=5)
    plain = sm.solve(arc, inertia, settings, model, init, 1.0, layout=layout)
    lifted = sm.solve(arc, inertia, settings, model, init, 1.0, layout=layout, warm=True)
    assert plain.success and lifted.success
    assert lifted.problem is not plain.problem
    assert lifted.problem.solver.size1_in(0) == plain.problem.solver.size1_in(0) + layout.M * layout.S
    d = np.sqrt(np.diag(sm.covariance(plain)))
    assert np.max(np.abs(lifted.w_opt - plain.w_opt) / d) < 1e-3
    assert lifted.cost == pytest.approx(plain.cost, rel=1e-8)
    np.testing.assert_allclose(np.sqrt(np.diag(sm.covariance(lifted))), d, rtol=1e-5)


def test_the_objective_change_stop_ends_within_a_few_hundredths_of_a_sigma_of_the_optimum(short_case,
                                                                                          monkeypatch):
    """`OBJ_CHANGE_STOP`: a warm solve stops once an iteration changes ½χ² by less than 1e-3 (a step of
    ~0.045 posterior sigma); the answer is then that close to the optimum a tight solve polishes to 1e-6
    (every unknown within 0.05 of its sigma), reached in fewer iterations."""
    arc, inertia, settings, layout, model, init = _knotted_400s(short_case, 2e-2, seed=6)
    monkeypatch.setattr(sm, "_SOLVERS", {})
    early = sm.solve(arc, inertia, settings, model, init, 1.0, layout=layout, warm=True)
    monkeypatch.setattr(sm, "_SOLVERS", {})
    monkeypatch.setattr(sm, "OBJ_CHANGE_STOP", 0.0)
    tight = sm.solve(arc, inertia, settings, model, init, 1.0, layout=layout, warm=True)
    assert early.success and tight.success
    assert early.status == "Solved_To_Acceptable_Level" and tight.status == "Solve_Succeeded"
    assert early.iterations < tight.iterations
    d = np.sqrt(np.diag(sm.covariance(tight)))
    assert np.max(np.abs(early.w_opt - tight.w_opt) / d) < 0.05
    assert early.cost - tight.cost < 1e-3


def test_the_estimates_parameter_sigmas_are_those_of_the_dense_covariance(short_case):
    """`to_estimate` reads every parameter's sigma off the covariance's square root; the same numbers come
    from the dense covariance (`covariance`) by the textbook formulas: k, ΔB = c/k by the delta method on
    (k, c), the dipole knots, the faces, the field-error knots, the k-offset correlation."""
    case, arc, truth = short_case
    sub = arc.slice(0.0, 240.0)
    settings = SmootherSettings(dipole="linear", dipole_knot_s=80.0, bias="linear", bias_knot_s=80.0, panels="on",
                                field_error_nT=30.0, field_error_knot_s=60.0)
    layout = _layout(sub, truth, settings)
    model = sm.make_model(settings, sub.t_s[0], sub.t_s[-1], "linear")
    init = _truth_initial(sub, truth, layout, model)
    sol = sm.solve(sub, dyn.Inertia(case.inertia_kg_m2), settings, model, init, 1.0, layout=layout)
    assert sol.success and model.n_faces and model.n_field
    est = sm.to_estimate(sol, sub, 1.0, "smoother", {})
    cov, ix = sm.covariance(sol), sol.problem.index
    kref = sol.k / sol.w_opt[ix["k"]][0]
    ik, ic = ix["k"].start, np.arange(ix["C"].start, ix["C"].stop)
    assert est.sigma_k == pytest.approx(np.sqrt(cov[ik, ik]) * kref, rel=1e-9)
    sig_b = []
    for j, i in enumerate(ic):
        g = np.zeros(len(cov))
        g[i], g[ik] = sm.C_SCALE / sol.k, -sol.c_knots.ravel()[j] * kref / sol.k ** 2
        sig_b.append(np.sqrt(g @ cov @ g))
    np.testing.assert_allclose(est.bias_nT.sigma.ravel(), sig_b, rtol=1e-9)
    sd = np.sqrt(np.diag(cov))
    assert est.stats["k_offset_correlation_max"] == pytest.approx(np.max(np.abs(cov[ik, ic]) / (sd[ik] * sd[ic])),
                                                                  rel=1e-9)
    iF = ix["F"]
    np.testing.assert_allclose(est.field_error_gcrf_nT.sigma.ravel(), np.sqrt(np.diag(cov[iF, iF])) * sm.FE_SCALE_NT,
                               rtol=1e-9)
    iD = ix["D"]
    np.testing.assert_allclose(np.ravel(est.stats["panel_dipoles_Am2"]["sigma"]),
                               np.sqrt(np.diag(cov[iD, iD])) * sm.M_SCALE_AM2, rtol=1e-9)
    # the whole dipole at a reading: the faces' cosines and the knots' hat weights on (D, Md), axis by axis
    q = est.q
    _, r = sub.env_at(est.t_s)
    sun, lit = sm.sun_and_light(sub.epoch0, est.t_s, r)
    cosines = np.stack(dyn.panel_cosines(q, sun, lit, np.asarray(model.normals, float)), axis=-1)
    W = sm.hat_weights(est.t_s, model.dipole_knots_s)
    for a in range(3):
        cols = np.concatenate([iD.start + 3 * np.arange(model.n_faces) + a,
                               ix["Md"].start + 3 * np.arange(W.shape[1]) + a])
        A = np.hstack([cosines, W]) * sm.M_SCALE_AM2
        dense = np.sqrt(np.einsum("ri,ij,rj->r", A, cov[np.ix_(cols, cols)], A))
        np.testing.assert_allclose(est.dipole_Am2.sigma[:, a], dense, rtol=1e-8)


def test_the_field_error_enters_the_readings_and_carries_its_gauss_markov_prior(short_case):
    """With ``field_error_nT`` the readings see the model field plus the field error interpolated at each
    interval's middle, and the prior terms are the Gauss-Markov process sampled at the knots."""
    case, arc, truth = short_case
    arc = arc.slice(0.0, 580.0)
    settings = SmootherSettings(robust="l2", dipole="constant", bias="constant", sigma_torque_Nm=0.0,
                                field_error_nT=30.0, field_error_correlation_s=200.0, field_error_knot_s=100.0)
    layout = _layout(arc, truth, settings)
    model = sm.make_model(settings, arc.t_s[0], arc.t_s[-1], "constant")
    assert model.n_field == 7
    prob = sm.get_problem(dyn.Inertia(case.inertia_kg_m2), layout, model, settings)
    init = _truth_initial(arc, truth, layout, model)
    f = 25.0 * np.random.default_rng(4).standard_normal((model.n_field, 3))
    init.f_knots = f
    p = sm._parameters(prob, arc, layout, model, settings, 1.0, init.k, sm.Prior())
    _, E = (np.array(v).ravel() for v in prob.residual_fn(sm._pack(prob, init, init.k, model, layout.M), p))
    # independent: the measurement model with the field error added in GCRF
    interval = np.clip(np.searchsorted(layout.node_t_s, arc.t_s, side="right") - 1, 0, layout.M - 1)
    mid = 0.5 * (layout.node_t_s[interval] + layout.node_t_s[interval + 1])
    db = np.stack([np.interp(mid, model.field_knots_s, f[:, a]) for a in range(3)], axis=1)
    idx = np.searchsorted(truth.t_s, arc.t_s - 1e-6)
    b_body = att.rotate(truth.q[idx], arc.b_gcrf_nT + db)
    y_model = 0.0431 * (b_body[np.arange(arc.n), arc.axis] + np.array([-12463.0, -9492.0, -10948.0])[arc.axis])
    n = layout.M * layout.S                      # the readings' block of E: every slot, padding zero
    assert np.sum(E[:n] ** 2) == pytest.approx(np.sum((arc.y - y_model) ** 2), rel=1e-5)
    sd = 30.0 / np.sqrt(3.0)
    phi = np.exp(-np.diff(model.field_knots_s) / 200.0)[:, None]           # 580 s in 6 spacings of 96.7 s
    prior = np.concatenate([f[0] / sd, ((f[1:] - phi * f[:-1]) / (sd * np.sqrt(1 - phi ** 2))).ravel()])
    # after the readings: the field error's terms (no other prior is on), then the (inactive) arrival cost
    np.testing.assert_allclose(E[n:n + len(prior)], prior, rtol=1e-9)
    assert not np.any(E[n + len(prior):])


def test_null_space_covariance_and_arrival_step_equal_the_dense_kkt_solution(short_case):
    """The covariance (and the arrival cost's Gauss-Newton step) in the constraints' null space equal
    the constrained least-squares formulas solved directly: the dense KKT system [[JᵀJ, Gᵀ], [G, 0]]."""
    case, arc, truth = short_case
    arc = arc.slice(0.0, 400.0)
    settings = SmootherSettings(dipole="linear", dipole_knot_s=100.0, bias="linear", bias_knot_s=100.0)
    layout = _layout(arc, truth, settings)
    model = sm.make_model(settings, arc.t_s[0], arc.t_s[-1], "linear")
    assert model.torque
    sol = sm.solve(arc, dyn.Inertia(case.inertia_kg_m2), settings, model,
                   _truth_initial(arc, truth, layout, model), 1.0, layout=layout)
    prob = sol.problem

    def kkt(p, rhs_top, rhs_bottom):
        J, G, _ = (m.toarray() for m in prob.linear_jacobians(sol.w_opt, p))
        n, m = J.shape[1], G.shape[0]
        K = np.block([[J.T @ J, G.T], [G, np.zeros((m, m))]])
        return np.linalg.solve(K, np.vstack([rhs_top, rhs_bottom]))[:n], J

    n = prob.n_w
    ref, _ = kkt(sol.p_val, np.eye(n), np.zeros((prob.n_g, n)))
    d = np.sqrt(np.diag(ref))
    assert np.max(np.abs(sm.covariance(sol) - ref) / np.outer(d, d)) < 1e-6
    # the slots' attitude-error covariance and rate sigma: Jₛ C Jₛᵀ through the attitude-error map
    cov_att, sig_w = sm.slot_covariances(sol, sm.covariance_root(sol))
    Jx = prob.linear_jacobians(sol.w_opt, sol.p_val)[2].toarray()
    slots = np.flatnonzero((layout.reading >= 0).ravel())          # the readings in layout order
    xs = sol.x_slots.reshape(-1, 7)
    for i in (0, len(slots) // 3, len(slots) - 1):
        rows = Jx[slots[i] * 7:(slots[i] + 1) * 7]
        c = rows @ ref @ rows.T
        T = sm._theta_map(xs[slots[i], :4])
        np.testing.assert_allclose(cov_att[i], T @ c[:4, :4] @ T.T, rtol=1e-6, atol=1e-9 * np.abs(c[:4, :4]).max())
        np.testing.assert_allclose(sig_w[i], np.sqrt(np.diag(c)[4:]), rtol=1e-6)
    # the arrival cost at 200 s: the readings from there on weigh nothing; one constrained GN step
    t_s = 200.0
    p = sol.p_val.copy()
    p[sm._p_slice(prob, "w")][(layout.slot_t_s >= t_s - 1e-9).ravel()] = 0.0
    _, E = prob.residual_fn(sol.w_opt, p)
    g = np.asarray(prob.g_fn(sol.w_opt, p)).ravel()
    J = prob.linear_jacobians(sol.w_opt, p)[0].toarray()
    step, _ = kkt(p, -(J.T @ np.asarray(E).ravel())[:, None], -g[:, None])
    A = sm._z0_map(sol, t_s)
    cov_ref, _ = kkt(p, A.T, np.zeros((prob.n_g, A.shape[0])))
    cov_ref = A @ cov_ref
    prior, cov = sm.arrival_prior(sol, t_s)
    dz = np.sqrt(np.diag(cov_ref))
    assert np.max(np.abs(cov - cov_ref) / np.outer(dz, dz)) < 1e-6
    mean = A @ (sol.w_opt + step[:, 0])
    mean[:4] /= np.linalg.norm(mean[:4])
    assert np.max(np.abs(prior.mean - mean) / dz) < 1e-6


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
    start = sm.Initial(x_nodes=x0[None], k=0.0431, c_knots=(0.0431 * truth.bias_nT[0])[None],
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


@pytest.mark.parametrize("key, value", [("shooting_interval_s", 0.0), ("shooting_interval_s", -5.0),
                                        ("max_step_s", 0.0)])
def test_non_positive_intervals_are_one_line_errors(tmp_path, short_case, key, value):
    case, _, _ = short_case
    text = case.path.read_text() + f"\n[smoother]\n{key} = {value}\n"
    bad = case.path.parent / "bad.toml"
    bad.write_text(text)
    with pytest.raises(SettingsError) as info:
        load_case(bad)
    msg = str(info.value)
    assert key in msg and "bad.toml" in msg and "\n" not in msg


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


def test_the_rigid_check_keeps_the_random_walks_when_the_bias_drifts(tmp_path):
    """The rigid refit is kept on white residuals only: a 100-nT drifting bias keeps the flexible model."""
    consistent = SPEC.format(duration=601.0)                  # readings 0..600 s: nodes on truth rows
    drifting = consistent.replace(
        "[bias_drift]\nenabled = false",
        "[bias_drift]\nenabled = true\nmodel = \"sinusoids\"\namplitude_nT = 100.0\nn_terms = 3\n"
        "period_min_s = 300.0\nperiod_max_s = 900.0\nthermal_nT = 0.0")
    assert drifting != consistent
    settings = SmootherSettings(dipole="constant")
    chosen = {}
    for name, spec in {"consistent": consistent, "drifting": drifting}.items():
        (tmp_path / name).mkdir()
        (tmp_path / name / "spec.toml").write_text(spec)
        simulate_spec(tmp_path / name / "spec.toml", tmp_path / name / "case")
        case = load_case(tmp_path / name / "case" / "case.toml")
        arc, truth = build_arc(case), read_truth(tmp_path / name / "case" / "truth.csv")
        inertia = dyn.Inertia(case.inertia_kg_m2)
        layout = _layout(arc, truth, settings)
        model = sm.make_model(settings, arc.t_s[0], arc.t_s[-1], "constant")
        sol = sm.solve(arc, inertia, settings, model, _truth_initial(arc, truth, layout, model), 1.0,
                       layout=layout)
        chi2r = sol.chi2_robust(1.0)
        _, _, choice = sm._rigid_check(sol, chi2r, arc, inertia, settings, 1.0)
        chosen[name] = choice["chosen"]
        assert choice["flexible_chi2_robust"] < choice["rigid_chi2_robust"] + 1e-9
    assert chosen == {"consistent": "rigid", "drifting": "flexible"}


def test_the_panels_model_follows_a_sunlit_face_dipole(tmp_path):
    """Truth with a dipole per sunlit face: the panels model fits it to the noise, the walk alone cannot.

    Truth-initialised solves of a 30-min sunlit arc (the simulator's face dipoles of 0.02 A m² scale
    turn the body; nothing else varies): with the faces the attitude error is that of a
    model-consistent arc and the whole dipole at the readings within 3 sigma of the truth's.
    (On 10 min the 21 dipole unknowns leave the attitude at ~1 deg, as its sigma says.)
    """
    spec = SPEC.format(duration=1801.0).replace("panel_Am2 = 0.0", "panel_Am2 = 0.02")
    (tmp_path / "spec.toml").write_text(spec)
    simulate_spec(tmp_path / "spec.toml", tmp_path / "case")
    case = load_case(tmp_path / "case" / "case.toml")
    arc, truth = build_arc(case), read_truth(tmp_path / "case" / "truth.csv")
    inertia = dyn.Inertia(case.inertia_kg_m2)
    idx = np.searchsorted(truth.t_s, arc.t_s - 1e-6)
    assert np.ptp(truth.dipole_Am2[idx], axis=0).max() > 0.01           # the faces do vary the dipole
    out = {}
    for panels in (False, True):
        settings = SmootherSettings(dipole="constant", bias="constant", sigma_torque_Nm=0.0,
                                    panels="on" if panels else "off")
        layout = _layout(arc, truth, settings)
        model = sm.make_model(settings, arc.t_s[0], arc.t_s[-1], "constant")
        sol = sm.solve(arc, inertia, settings, model, _truth_initial(arc, truth, layout, model), 1.0,
                       layout=layout)
        assert sol.success, sol.status
        est = sm.to_estimate(sol, arc, 1.0, "smoother", {})
        err = np.degrees(att.error_angle_rad(est.q, truth.q[np.searchsorted(truth.t_s, est.t_s - 1e-6)]))
        out[panels] = (np.sqrt(np.mean(err ** 2)), sol.chi2, est)
    rms_walk, chi2_walk, _ = out[False]
    rms_faces, chi2_faces, est = out[True]
    assert chi2_faces == pytest.approx(1.0, abs=0.1)
    assert chi2_walk > 2.0                                       # a constant dipole cannot follow the faces
    assert rms_faces < 5 * one_hundredth_deg and rms_faces < rms_walk / 10
    assert rms_faces < 3 * np.degrees(np.median(est.sigma_att_rad))
    m_err = est.dipole_Am2.at(est.t_s) - truth.dipole_Am2[np.searchsorted(truth.t_s, est.t_s - 1e-6)]
    assert np.mean(np.abs(m_err) < 3 * est.dipole_Am2.sigma + 1e-4) > 0.95
    faces = est.stats["panel_dipoles_Am2"]
    assert np.shape(faces["value"]) == (6, 3) and np.all(np.asarray(faces["sigma"]) > 0)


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
def test_a_search_whose_candidates_are_one_wrong_valley_is_done_again(tmp_path):
    """The first hour of the 6-h 12U arc of docs/design/specs/long-12u-6h.toml (1.35 deg/s, a ±50 % dipole).

    The DE search's ten polished candidates lie 97-125 deg from the truth along one valley of its 2-min
    sub-arc; every start reached the same 240-s fit and was abandoned at 1920 s, and the arc was rejected
    after nine starts.  Now the second start, reaching the first's 240-s fit, is dropped there and a longer
    search finds the truth's basin.
    """
    from pathlib import Path

    spec = Path(__file__).resolve().parents[1] / "docs" / "design" / "specs" / "long-12u-6h.toml"
    simulate_spec(spec, tmp_path / "case")
    case = load_case(tmp_path / "case" / "case.toml")
    arc, truth = build_arc(case), read_truth(tmp_path / "case" / "truth.csv")
    arc = arc.slice(arc.t_s[0], arc.t_s[0] + 3600.0)
    est = sm.smooth(arc, dyn.Inertia(case.inertia_kg_m2), case.settings["smoother"], case.settings["seed"])
    assert est.success, est.status
    repeats = [a["stages"][-1]["repeats"] for a in est.stats["attempts"] if "repeats" in a["stages"][-1]]
    assert repeats and repeats[0]["start"] == "seed candidate 0", est.stats["events"]
    assert len(est.stats["attempts"]) <= 4
    idx = np.searchsorted(truth.t_s, est.t_s - 1e-6)
    assert np.degrees(np.sqrt(np.mean(att.error_angle_rad(est.q, truth.q[idx]) ** 2))) < 0.3


@pytest.mark.slow
def test_a_rigid_stage_that_cannot_reach_its_span_falls_back_to_the_random_walks(tmp_path):
    """Global-convergence draw 18 (|ω| 0.65 deg/s, 1 h, model-consistent): its 480-s rigid stage stalls.

    Before the fallback every seed candidate was abandoned there (robust chi2/n 20-880) and the arc
    rejected; with it the stage is re-solved with the random walks and the arc ends at the truth.
    """
    case, arc, truth = _global_convergence_draw(tmp_path, 18)
    est = sm.smooth(arc, dyn.Inertia(case.inertia_kg_m2), case.settings["smoother"], case.settings["seed"])
    assert est.success, est.status
    stages = [s for a in est.stats["attempts"] for s in a["stages"]]
    assert any("rigid_fallback" in s for s in stages)
    idx = np.searchsorted(truth.t_s, est.t_s - 1e-6)
    assert np.degrees(np.sqrt(np.mean(att.error_angle_rad(est.q, truth.q[idx]) ** 2))) < 0.1


@pytest.mark.slow
def test_a_stage_the_propagation_led_astray_is_rescued_from_the_filter():
    """The shipped flare case: the 1920-s stage started from the 960-s stage's open-loop propagation ran
    to its iteration limit (60, robust chi2/n 2.4); started again from the filter run on from the 960-s
    stage it converges, and the arc ends where it ended before the rescue existed (0.268 deg RMS)."""
    from pathlib import Path

    case = load_case(Path(__file__).resolve().parents[1] / "cases" / "avion-2024-02-22-flare" / "case.toml")
    arc, truth = build_arc(case), read_truth(case.folder / "truth.csv")
    est = sm.smooth(arc, dyn.Inertia(case.inertia_kg_m2), case.settings["smoother"], case.settings["seed"])
    assert est.success, est.status
    rescued = [s for a in est.stats["attempts"] for s in a["stages"] if "filter_rescue" in s]
    assert rescued and rescued[0]["filter_rescue"]["kept"], rescued
    assert rescued[0]["filter_rescue"]["propagated_status"] == "Maximum_Iterations_Exceeded"
    assert rescued[0]["success"] and rescued[0]["chi2_robust"] < rescued[0]["filter_rescue"]["propagated_chi2_robust"]
    idx = np.searchsorted(truth.t_s, est.t_s - 1e-6)
    assert np.degrees(np.sqrt(np.mean(att.error_angle_rad(est.q, truth.q[idx]) ** 2))) < 0.3


@pytest.mark.slow
def test_a_weakly_determined_answer_gets_a_second_opinion(tmp_path):
    """Global-convergence draw 37 (|ω| 0.26 deg/s, 1 h, model-consistent): the first start's fit is weakly
    determined about the field, so a second start is asked for, and the arc ends at the truth.  The path
    follows the rounding of the numpy release (an ill-conditioned slow rotator): in the venv of 2026-12-16 the first
    start converged 75 deg off with the random walks at robust chi2/n 0.92 and the second fitted the rigid
    model to white noise at the truth, flagged ambiguous; with numpy 2.4.6 the first start is in the truth's
    basin (0.31 deg, the faces model), the second abandoned, no turned start white.  Either way: the second
    opinion, then within 0.5 deg, and an ambiguity flag only with a white fit far away."""
    case, arc, truth = _global_convergence_draw(tmp_path, 37)
    est = sm.smooth(arc, dyn.Inertia(case.inertia_kg_m2), case.settings["smoother"], case.settings["seed"])
    assert est.success, est.status
    seeds = [a for a in est.stats["attempts"] if isinstance(a["candidate"], int)]
    assert len(seeds) == 2
    assert any("second opinion" in e for e in est.stats["events"])
    assert ("ambiguous" in est.status) == ("ambiguity" in est.stats)
    if "ambiguity" in est.stats:
        assert est.stats["ambiguity"]["rms_deg"] > 30
    idx = np.searchsorted(truth.t_s, est.t_s - 1e-6)
    assert np.degrees(np.sqrt(np.mean(att.error_angle_rad(est.q, truth.q[idx]) ** 2))) < 0.5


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
    assert est.stats["attempts"][-1]["candidate"] == "faces"
    idx = np.searchsorted(truth.t_s, est.t_s - 1e-6)
    assert np.degrees(np.sqrt(np.mean(att.error_angle_rad(est.q, truth.q[idx]) ** 2))) < 0.06


@pytest.mark.slow
def test_a_weakly_determined_answer_gets_second_opinions_turned_about_the_field(tmp_path):
    """Draw 12 of cases/sweeps/varied-missions.toml (3U at 0.21 deg/s), where the readings do not single out
    the attitude: the answer gets its second opinions, and the status and a warning say it is ambiguous.

    Which start wins is not stable across machines on this arc: on 2026-12-17 every seed candidate led 63 deg
    RMS off and the start turned 90 deg won (robust chi2/n 0.9610 against 0.9626), 2.8 deg from the truth; on
    2026-12-21 (the trees of 12-20 and 12-21 alike) the candidates led 10.3 deg RMS off with a 7.7-deg
    median sigma, the three turned starts stopped at IPOPT's iteration limit at 0.9628 against 0.9624, and the
    180-deg one, 116 deg away, made the status ambiguous; the commit that added this test (26bc019) gave 62.8
    deg with a 5.4-deg sigma that day, flagged ambiguous.  Asserted is what held every time: the answer's error
    against the truth (2.8, 10.3, 62.8 deg) is the machine's."""
    from smoother.pipeline import estimate

    case, arc, _ = _global_convergence_draw(tmp_path, 12, sweep="varied-missions")
    est = estimate(case, arc, "smoother")              # the BLAS on one thread, as the sweeps ran it
    assert est.success, est.status
    turned = [a for a in est.stats["attempts"] if str(a["candidate"]).startswith("turned")]
    assert len(turned) == len(sm.TURNED_STARTS_DEG)
    assert "ambiguous" in est.status and est.stats["ambiguity"]["rms_deg"] > 30
    assert any("do not single out this attitude" in w for w in est.stats["warnings"])


@pytest.mark.slow
def test_an_answer_found_after_failed_starts_gets_second_opinions_turned_about_the_field(tmp_path):
    """Draw 17 of cases/sweeps/varied-missions.toml (3U at 0.64 deg/s, 2-count noise): the first start stops at
    IPOPT's iteration limit, the second repeats its fit, and a new search's start converges white and well
    determined 74 deg off (robust chi2/n 0.968), which 31444a3 accepted with a 0.62-deg sigma and a plain
    status.  Found after failed starts, the answer gets its turned second opinions; on 2026-12-22 the start turned
    180 deg fitted at 0.940 (the truth's own fit) and was the answer, 0.50 deg RMS off, flagged ambiguous by the
    white fit it replaced.  Asserted: the opinions ran, and the result is within 2 deg of the truth or says
    it is ambiguous, never a confident wrong answer."""
    from smoother.pipeline import estimate

    case, arc, truth = _global_convergence_draw(tmp_path, 17, sweep="varied-missions")
    est = estimate(case, arc, "smoother")              # the BLAS on one thread, as the sweeps ran it
    assert est.success, est.status
    assert any("that led nowhere" in e and "second opinions" in e for e in est.stats["events"])
    turned = [a for a in est.stats["attempts"] if str(a["candidate"]).startswith("turned")]
    assert len(turned) == len(sm.TURNED_STARTS_DEG)
    idx = np.searchsorted(truth.t_s, est.t_s - 1e-6)
    rms = np.degrees(np.sqrt(np.mean(att.error_angle_rad(est.q, truth.q[idx]) ** 2)))
    assert rms < 2.0 or "ambiguous" in est.status, (rms, est.status)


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


def test_a_short_arc_is_called_weakly_observable_about_the_field(short_case, monkeypatch):
    """200 s: the rotation about the field is barely determined (a 1-deg bound at 300 s in a quick study), and
    the tool says so; over 580 s it is pinned (0.04 deg at 600 s in the study) and no warning is given."""
    from smoother.observability import assess, qualified_status

    SHORT_SPAN = 200.0

    case, arc, truth = short_case
    inertia = dyn.Inertia(case.inertia_kg_m2)
    settings = SmootherSettings(robust="l2", dipole="constant", bias="constant", panels="off")
    out = {}
    for span in (SHORT_SPAN, 580.0):      # whole intervals of 20 s: every node is a truth row
        sub = arc.slice(arc.t_s[0], arc.t_s[0] + span)
        layout = _layout(sub, truth, settings)
        model = sm.make_model(settings, sub.t_s[0], sub.t_s[-1], "constant")
        sol = sm.solve(sub, inertia, settings, model, _truth_initial(sub, truth, layout, model), 1.0,
                       layout=layout)
        assert sol.success, sol.status
        out[span] = (sm.to_estimate(sol, sub, 1.0, "smoother", {}), sub)
    short, sub = out[SHORT_SPAN]
    obs = assess(short, sub)
    assert obs["verdict"] == "weakly determined" and obs["warning"], obs
    assert obs["warning"].endswith("a longer arc would pin them")
    assert obs["weak_axis_sigma_deg"]["median"] > 1.0
    assert obs["weak_axis_to_field_deg"] < 30.0          # the weak axis is the body field direction
    status = qualified_status("Solve_Succeeded", True, obs)
    assert status.startswith("Solve_Succeeded (weakly determined: median 1-sigma") and status.endswith("axis)")
    assert qualified_status("Solve_Succeeded", False, obs) == "Solve_Succeeded"
    assert short.stats["k_offset_correlation_max"] > 0.99 and "correlated" in obs["warning"]   # 0.997 measured
    # past LONG_ARC_S the arc's length is not the reason: the warning says what the sigma then is
    from smoother import observability

    monkeypatch.setattr(observability, "LONG_ARC_S", 100.0)
    long_obs = assess(short, sub)
    assert "carried only by the modelled torques" in long_obs["warning"], long_obs
    long_, sub = out[580.0]
    obs = assess(long_, sub)
    assert obs["verdict"] == "well determined" and obs["warning"] is None, obs
    assert obs["weak_axis_sigma_deg"]["median"] < 0.5
    assert qualified_status("Solve_Succeeded", True, obs) == "Solve_Succeeded"


def test_steps_and_slots_cover_every_reading_and_hermite_weights_are_exact_for_cubics():
    """The layout puts each reading in exactly one slot at its own time, steps of at most the bound, and the
    slots' Hermite weights reproduce a cubic from its values and slopes at the step ends (the claim behind
    reading the readings off the RK4 steps)."""
    t = np.concatenate([np.arange(0.0, 100.0), np.arange(150.0, 300.0, 0.7)])     # a 50-s gap, then 0.7 s
    layout = sm.make_layout(t, 20.0, 6.0)
    assert layout.P == 4 and np.allclose(layout.step_s, np.diff(layout.node_t_s) / 4)
    has = layout.reading >= 0
    assert np.array_equal(np.sort(layout.reading[has]), np.arange(len(t)))
    np.testing.assert_allclose(layout.slot_t_s[has], t[layout.reading[has]], atol=1e-12)
    start = layout.node_t_s[:-1, None] + layout.step_s[:, None] * (layout.slot_step + layout.slot_frac)
    np.testing.assert_allclose(start, layout.slot_t_s, atol=1e-9)
    assert np.all(np.diff(layout.slot_t_s, axis=1) >= -1e-12)                      # in time order
    a, b = sm.slot_coefficients(layout)
    ends = layout.node_t_s[:-1, None] + layout.step_s[:, None] * np.arange(layout.P + 1)   # (M, P+1)
    poly = np.polynomial.Polynomial([0.3, -1.2, 0.05, 2e-4])
    x, dx = poly(ends), poly.deriv()(ends)
    got = np.einsum("msp,mp->ms", a, x) + np.einsum("msp,mp->ms", b, dx)
    np.testing.assert_allclose(got, poly(layout.slot_t_s), rtol=1e-12, atol=1e-9)
    # the step bound: max_step_s, or max_step_deg of rotation at the fastest rate
    settings = SmootherSettings()
    assert sm.integration_step(settings, np.radians(2.0)) == pytest.approx(settings.max_step_deg / 2.0)
    assert sm.integration_step(settings, 1e-6) == settings.max_step_s
    states = np.zeros((3, 7))
    states[:, 4] = np.radians([0.5, 4.0, 1.0])
    assert sm.with_step_for(settings, states).max_step_s == pytest.approx(settings.max_step_deg / 4.0)


def test_the_robust_kernel_is_accurate_and_smooth_at_tiny_residuals():
    """½ e² = δ² (sqrt(1 + (r/δ)²) − 1): e ≈ r and de/dr ≈ 1 near zero, where the direct form cancels to 0
    (a reading 4e-8 sigma from its prediction once gave e = 1e-150 and a derivative of 1e145)."""
    import casadi as ca

    r = ca.SX.sym("r")
    f = ca.Function("k", [r], [sm._pseudo_huber_root(r, 3.0), ca.jacobian(sm._pseudo_huber_root(r, 3.0), r)])
    for x in (0.0, 4.25e-8, -1e-9, 1e-5):
        e, de = (float(v) for v in f(x))
        assert e == pytest.approx(x * (1 - x * x / 72.0), rel=1e-12, abs=1e-300)
        assert de == pytest.approx(1.0, rel=1e-9)
    for x in (-20.0, -1.0, 0.01, 2.5, 50.0):   # where the direct form is accurate
        direct = np.sign(x) * np.sqrt(2 * 9.0 * (np.sqrt(1 + (x / 3.0) ** 2) - 1))
        e, de = (float(v) for v in f(x))
        assert e == pytest.approx(direct, rel=1e-10)
        h = 1e-6 * max(1.0, abs(x))
        assert de == pytest.approx((float(f(x + h)[0]) - float(f(x - h)[0])) / (2 * h), rel=1e-6)


def test_a_fit_with_invalid_numbers_is_the_worst_not_one_that_passes_every_limit():
    """IPOPT's Invalid_Number_Detected leaves NaN residuals: their chi-square must exceed any limit (a NaN
    compares false with every limit, so a NaN stage was never abandoned: global-convergence draw 15)."""
    assert sm.robust_chi2(np.array([0.5, np.nan, 1.0]), 1.0) == float("inf")
    assert sm.robust_chi2(np.array([0.5, np.inf]), 1.0) == float("inf")
    assert sm.robust_chi2(np.array([1.0, -1.0, 100.0]), 1.0) == pytest.approx((1 + 1 + 25) / 3)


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
        model = sm.make_model(settings, arc.t_s[0], arc.t_s[-1], "constant")
        sol = sm.solve(arc, inertia, settings, model, _truth_initial(arc, truth, layout, model), 1.0, layout=layout)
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


def _field_solution(short_case, level=30.0):
    case, arc, truth = short_case
    sub = arc.slice(0.0, 240.0)
    settings = SmootherSettings(dipole="constant", bias="constant", panels="off", field_error_nT=level,
                                field_error_knot_s=60.0)
    layout = _layout(sub, truth, settings)
    model = sm.make_model(settings, sub.t_s[0], sub.t_s[-1], "constant")
    sol = sm.solve(sub, dyn.Inertia(case.inertia_kg_m2), settings, model, _truth_initial(sub, truth, layout, model),
                   1.0, layout=layout)
    assert sol.success and model.n_field
    return sub, settings, sol


def test_the_field_error_level_step_is_the_posteriors_second_moment(short_case):
    """One EM step of the field error's RMS magnitude: sqrt(mean over knots of |f̂|² + tr P_f), P_f from the
    dense covariance; on an arc without field error and a 30-nT prior it stays below the prior (the readings
    shrink it a little where they resolve it), so nothing is raised."""
    _, settings, sol = _field_solution(short_case)
    cov, iF = sm.covariance(sol), sol.problem.index["F"]
    tr = np.diag(cov[iF, iF]).reshape(-1, 3).sum(axis=1) * sm.FE_SCALE_NT ** 2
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
        before = sm.to_estimate(sol, sub, 1.0, "smoother", {}).field_error_gcrf_nT.sigma
        after = sm.to_estimate(out.solution, sub, 1.0, "smoother", {}).field_error_gcrf_nT.sigma
        assert np.all(after > before)
    # off: untouched
    found = sm.Found(solution=sol, chi2_robust=1.0, accepted=True, stats={"events": []})
    assert sm.adapt_field_error(found, dataclasses.replace(settings, adapt_field_error=False), 1.0) is found
