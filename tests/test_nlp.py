"""The multiple-shooting NLP (smoother.nlp): cost at truth, derivatives against finite differences and
CasADi's own, the solves (Hessians, warm starts, the objective-change stop), the field error and the panels
model, steps, slots and the kernel; the covariance is `test_covariance`'s.

The arcs come from the project's simulator (smoother.simulator) through the
same path a user's case takes (case.toml -> pipeline.build_arc).
"""

from __future__ import annotations

import dataclasses

import casadi as ca
import numpy as np
import pytest

from smoother import attitude as att
from smoother import covariance
from smoother import dynamics as dyn
from smoother import nlp
from smoother.case import load_case
from smoother.errors import SettingsError
from smoother.pipeline import build_arc
from smoother.settings import SmootherSettings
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
    step = nlp.with_step_for(settings, np.hstack([truth.q, truth.omega_body_rad_s])).max_step_s
    return nlp.make_layout(arc.t_s, settings.shooting_interval_s, step)


def _truth_initial(arc, truth, layout, model, k=0.0431, bias=(-12463.0, -9492.0, -10948.0),
                   m=(0.02, -0.01, 0.015)):
    idx = np.searchsorted(truth.t_s, layout.node_t_s - 1e-6)
    assert np.allclose(truth.t_s[idx], layout.node_t_s), "nodes must fall on truth rows"
    x = np.concatenate([truth.q[idx], truth.omega_body_rad_s[idx]], axis=1)
    return nlp.Initial(x_nodes=x, k=k, c_knots=k * np.array([bias] * len(model.bias_knots_s)),
                       m_knots=np.array([m] * len(model.dipole_knots_s)))


def drifting_bias_arcs(tmp_path) -> dict:
    """A model-consistent 10-min arc and the same with a drifting bias (100 nT in three sinusoids of 5-15 min):
    name -> (case, arc, truth); readings 0..600 s, so the nodes fall on truth rows."""
    consistent = SPEC.format(duration=601.0)
    drifting = consistent.replace(
        "[bias_drift]\nenabled = false",
        "[bias_drift]\nenabled = true\nmodel = \"sinusoids\"\namplitude_nT = 100.0\nn_terms = 3\n"
        "period_min_s = 300.0\nperiod_max_s = 900.0\nthermal_nT = 0.0")
    assert drifting != consistent
    out = {}
    for name, spec in {"consistent": consistent, "drifting": drifting}.items():
        (tmp_path / name).mkdir()
        (tmp_path / name / "spec.toml").write_text(spec)
        simulate_spec(tmp_path / name / "spec.toml", tmp_path / name / "case")
        case = load_case(tmp_path / name / "case" / "case.toml")
        out[name] = case, build_arc(case), read_truth(tmp_path / name / "case" / "truth.csv")
    return out


def test_cost_at_truth_equals_independent_residual_sum(short_case):
    case, arc, truth = short_case
    arc = arc.slice(0.0, 580.0)                  # 29 intervals of exactly 20 s: every node is a truth row
    settings = SmootherSettings(robust="l2", dipole="constant")
    layout = _layout(arc, truth, settings)
    model = nlp.make_model(settings, arc.t_s[0], arc.t_s[-1], "constant")
    prob = nlp.get_problem(dyn.Inertia(case.inertia_kg_m2), layout, model, settings)
    init = _truth_initial(arc, truth, layout, model)
    p = nlp._parameters(prob, arc, layout, model, settings, 1.0, init.k, nlp.Prior())
    w = nlp._pack(prob, init, init.k, model, layout.M)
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
    # each reading weighted by its own noise (timing jitter, `arc.with_jitter`): the same sum, term by term weighted
    weight = np.random.default_rng(3).uniform(0.2, 1.0, arc.n)
    p_w = nlp._parameters(prob, dataclasses.replace(arc, weight=weight), layout, model, settings, 1.0, init.k,
                          nlp.Prior())
    E_w = np.array(prob.residual_fn(w, p_w)[1]).ravel()
    assert np.sum(E_w ** 2) == pytest.approx(np.sum((weight * (arc.y - y_model)) ** 2), rel=1e-5)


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
    model = nlp.make_model(settings, sub.t_s[0], sub.t_s[-1], settings.dipole)
    assert (len(model.dipole_knots_s) > 2 and len(model.bias_knots_s) > 2) == knotted
    prob = nlp.get_problem(dyn.Inertia(case.inertia_kg_m2), layout, model, settings, lifted_residuals=lifted)
    init = _truth_initial(sub, truth, layout, model)
    if panels:
        init.d_faces = 0.01 * np.random.default_rng(2).standard_normal((model.n_faces, 3))
    assert (model.n_field == 5) == field
    if field:
        init.f_knots = 20.0 * np.random.default_rng(3).standard_normal((model.n_field, 3))
    p = nlp._parameters(prob, sub, layout, model, settings, 1.0, init.k, nlp.Prior())
    w = nlp._pack(prob, init, init.k, model, layout.M) + 1e-3 * np.random.default_rng(0).standard_normal(prob.n_w)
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
    model = nlp.make_model(settings, sub.t_s[0], sub.t_s[-1], settings.dipole)
    prob = nlp.get_problem(dyn.Inertia(case.inertia_kg_m2), layout, model, settings, lifted_residuals=lifted)
    sym = prob.symbols["nlp"]
    x, pv = sym["x"], sym["p"]
    init = _truth_initial(sub, truth, layout, model)
    p = nlp._parameters(prob, sub, layout, model, settings, 1.0, init.k, nlp.Prior())
    w = nlp._pack(prob, init, init.k, model, layout.M)
    rng = np.random.default_rng(4)
    xv = np.array(prob.expand_fn(w, p)).ravel() + 1e-3 * rng.standard_normal(x.shape[0])
    jac_g = prob.solver.get_function("nlp_jac_g")
    ad = ca.Function("ad", [x, pv], [ca.jacobian(sym["g"], x), sym["g"]])
    J_ad, g_ad = (np.array(v) for v in ad(xv, p))
    g_h, J_h = (np.array(v) for v in jac_g(xv, p))
    np.testing.assert_allclose(g_h, g_ad, rtol=0, atol=1e-12)
    np.testing.assert_allclose(J_h, J_ad, rtol=1e-9, atol=1e-9 * np.abs(J_ad).max())
    # asked again at the same point (as IPOPT does once a solve), the intervals' Jacobians are the kept ones
    hits = prob.symbols["last_call"].hits
    np.testing.assert_array_equal(np.array(jac_g(xv, p)[1]), J_h)
    assert prob.symbols["last_call"].hits == hits + 1
    if not lifted:
        # the objective's gradient, from the same intervals' Jacobians
        grad_ad = ca.Function("ad_grad", [x, pv], [sym["f"], ca.gradient(sym["f"], x)])
        f_ad, gr_ad = (np.array(v) for v in grad_ad(xv, p))
        grad_f = prob.solver.get_function("nlp_grad_f")
        assert grad_f.sparsity_out(1).is_dense()          # IPOPT takes the output's nonzeros as the gradient
        f_h, gr_h = (np.array(v) for v in grad_f(xv, p))
        np.testing.assert_allclose(f_h, f_ad, rtol=1e-12)
        np.testing.assert_allclose(gr_h, gr_ad, rtol=1e-9, atol=1e-9 * np.abs(gr_ad).max())
        # the Gauss-Newton Hessian: JᵀWJ of the stacked residuals E, whose Jacobian is CasADi's, with the
        # readings' rows weighed as IRLS weighs them (`nlp.irls_row_scale`): W = 2a / (1 + a), where
        # a = sqrt(1 + (r/δ)²) = 1 + e²/(2δ²) from the kernel root e itself; 1 on the priors' rows
        E_fn = ca.Function("ad_E", [x, pv], [ca.jacobian(prob.symbols["E"], x), prob.symbols["E"]])
        J_E, E = (np.array(v) for v in E_fn(xv, p))
        n_read = layout.M * layout.S
        a = 1.0 + E.ravel()[:n_read] ** 2 / (2.0 * settings.huber_threshold ** 2)
        W = np.ones(len(E))
        W[:n_read] = 2.0 * a / (1.0 + a)
        assert W.max() > 1.01                    # the perturbed start holds readings beyond the threshold
        hess = prob.solver.get_function("nlp_hess_l")
        last = prob.symbols["last_call"]
        hits = last.hits
        H = np.array(hess(xv, p, 1.0, np.zeros(jac_g.size1_out(0))))
        assert last.hits == hits + 1             # the intervals' Jacobians of jac_g's evaluation at xv, reused
        np.testing.assert_allclose(H, np.triu(J_E.T @ (W[:, None] * J_E)), rtol=1e-9, atol=1e-9 * np.abs(H).max())
        # at another point the Hessian is that point's, not the kept evaluation's
        xv2 = xv + 1e-3 * rng.standard_normal(x.shape[0])
        J_E2, E2 = (np.array(v) for v in E_fn(xv2, p))
        a2 = 1.0 + E2.ravel()[:n_read] ** 2 / (2.0 * settings.huber_threshold ** 2)
        W[:n_read] = 2.0 * a2 / (1.0 + a2)
        H2 = np.array(hess(xv2, p, 1.0, np.zeros(jac_g.size1_out(0))))
        assert last.hits == hits + 1
        np.testing.assert_allclose(H2, np.triu(J_E2.T @ (W[:, None] * J_E2)), rtol=1e-9,
                                   atol=1e-9 * np.abs(H2).max())
        assert np.abs(H2 - H).max() > 1e-6 * np.abs(H).max()


def _knotted_400s(short_case, perturbation, seed):
    """The first 400 s with linear bias and dipole at 100-s knots, started from the truth with the node
    states perturbed by ``perturbation`` (Gaussian, per component): arc, inertia, settings, layout, model, init."""
    case, arc, truth = short_case
    arc = arc.slice(0.0, 400.0)
    settings = SmootherSettings(dipole="linear", dipole_knot_s=100.0, bias="linear", bias_knot_s=100.0)
    layout = _layout(arc, truth, settings)
    model = nlp.make_model(settings, arc.t_s[0], arc.t_s[-1], "linear")
    init = _truth_initial(arc, truth, layout, model)
    init.x_nodes = init.x_nodes + perturbation * np.random.default_rng(seed).standard_normal(init.x_nodes.shape)
    return arc, dyn.Inertia(case.inertia_kg_m2), settings, layout, model, init


def test_the_exact_hessian_with_the_huber_kernel_takes_irls_curvature_and_converges(short_case, monkeypatch):
    """``hessian = exact`` with the pseudo-Huber kernel: IPOPT's Hessian is CasADi's exact Hessian of the
    Lagrangian with each reading's kernel curvature ρ''(r) = a⁻³ raised to IRLS's ρ'(r)/r = 1/a, i.e. plus
    Σ 2(a − 1)/a ∇e ∇eᵀ in the kernel root e (ψ'(r)² = (1 + a)/(2a²), a = 1 + e²/(2δ²)); and it solves the
    knotted 400-s arc from a start whose readings lie beyond the threshold, where the plain exact Hessian hit
    its iteration limit with the cost rising 167 -> 1e5, to the Gauss-Newton solve's optimum."""
    arc, inertia, settings, layout, model, init = _knotted_400s(short_case, 1e-3, seed=5)
    exact = dataclasses.replace(settings, hessian="exact")
    monkeypatch.setattr(nlp, "_SOLVERS", {})
    prob = nlp.get_problem(inertia, layout, model, exact)
    sym = prob.symbols["nlp"]
    x, pv = sym["x"], sym["p"]
    p = nlp._parameters(prob, arc, layout, model, exact, 1.0, init.k, nlp.Prior())
    rng = np.random.default_rng(8)
    xv = np.array(prob.expand_fn(nlp._pack(prob, init, init.k, model, layout.M), p)).ravel()
    lam = rng.standard_normal(sym["g"].shape[0])
    H = np.array(ca.densify(prob.solver.get_function("nlp_hess_l")(xv, p, 1.0, lam)))
    lag = sym["f"] + ca.dot(ca.DM(lam), sym["g"])
    H_exact = np.array(ca.densify(ca.Function("h", [x, pv], [ca.triu(ca.hessian(lag, x)[0])])(xv, p)))
    J_E, E = (np.array(ca.densify(v)) for v in
              ca.Function("e", [x, pv], [ca.jacobian(prob.symbols["E"], x), prob.symbols["E"]])(xv, p))
    n_read = layout.M * layout.S
    e = E.ravel()[:n_read]
    a = 1.0 + e ** 2 / (2.0 * settings.huber_threshold ** 2)
    assert a.max() > 1.5                          # readings well beyond the threshold at this start
    J_e = J_E[:n_read]
    expected = H_exact + np.triu(J_e.T @ ((2.0 * (a - 1.0) / a)[:, None] * J_e))
    np.testing.assert_allclose(H, expected, rtol=1e-8, atol=1e-8 * np.abs(expected).max())
    gn = nlp.solve(arc, inertia, settings, model, init, 1.0, layout=layout)
    ex = nlp.solve(arc, inertia, exact, model, init, 1.0, layout=layout)
    assert ex.success and gn.success
    assert ex.cost == pytest.approx(gn.cost, rel=1e-8)
    d = np.sqrt(np.diag(covariance.covariance(gn)))
    assert np.max(np.abs(ex.w_opt - gn.w_opt) / d) < 1e-3


def test_a_warm_solve_with_lifted_residuals_finds_the_same_solution(short_case):
    """The warm-start formulation (the readings' residuals lifted into the unknowns, `_build`) reaches the
    same optimum as the plain one from the same near-truth start (the same unknowns and cost, the cost
    evaluated from the unknowns, not from the lifted residuals), and the same covariance."""
    arc, inertia, settings, layout, model, init = _knotted_400s(short_case, 1e-3, seed=5)
    plain = nlp.solve(arc, inertia, settings, model, init, 1.0, layout=layout)
    lifted = nlp.solve(arc, inertia, settings, model, init, 1.0, layout=layout, warm=True)
    assert plain.success and lifted.success
    assert lifted.problem is not plain.problem
    assert lifted.problem.solver.size1_in(0) == plain.problem.solver.size1_in(0) + layout.M * layout.S
    d = np.sqrt(np.diag(covariance.covariance(plain)))
    assert np.max(np.abs(lifted.w_opt - plain.w_opt) / d) < 1e-3
    assert lifted.cost == pytest.approx(plain.cost, rel=1e-8)
    np.testing.assert_allclose(np.sqrt(np.diag(covariance.covariance(lifted))), d, rtol=1e-5)


def test_the_objective_change_stop_ends_within_a_few_hundredths_of_a_sigma_of_the_optimum(short_case,
                                                                                          monkeypatch):
    """`OBJ_CHANGE_STOP`: a warm solve stops once an iteration changes ½χ² by less than 1e-3 (a step of
    ~0.045 posterior sigma); the answer is then that close to the optimum a tight solve polishes to 1e-6
    (every unknown within 0.05 of its sigma), reached in fewer iterations."""
    arc, inertia, settings, layout, model, init = _knotted_400s(short_case, 2e-2, seed=6)
    monkeypatch.setattr(nlp, "_SOLVERS", {})
    early = nlp.solve(arc, inertia, settings, model, init, 1.0, layout=layout, warm=True)
    monkeypatch.setattr(nlp, "_SOLVERS", {})
    monkeypatch.setattr(nlp, "OBJ_CHANGE_STOP", 0.0)
    tight = nlp.solve(arc, inertia, settings, model, init, 1.0, layout=layout, warm=True)
    assert early.success and tight.success
    assert early.status == "Solved_To_Acceptable_Level" and tight.status == "Solve_Succeeded"
    assert early.iterations < tight.iterations
    d = np.sqrt(np.diag(covariance.covariance(tight)))
    assert np.max(np.abs(early.w_opt - tight.w_opt) / d) < 0.05
    assert early.cost - tight.cost < 1e-3


def test_the_field_error_enters_the_readings_and_carries_its_gauss_markov_prior(short_case):
    """With ``field_error_nT`` the readings see the model field plus the field error interpolated at each
    interval's middle, and the prior terms are the Gauss-Markov process sampled at the knots."""
    case, arc, truth = short_case
    arc = arc.slice(0.0, 580.0)
    settings = SmootherSettings(robust="l2", dipole="constant", bias="constant", sigma_torque_Nm=0.0,
                                field_error_nT=30.0, field_error_correlation_s=200.0, field_error_knot_s=100.0)
    layout = _layout(arc, truth, settings)
    model = nlp.make_model(settings, arc.t_s[0], arc.t_s[-1], "constant")
    assert model.n_field == 7
    prob = nlp.get_problem(dyn.Inertia(case.inertia_kg_m2), layout, model, settings)
    init = _truth_initial(arc, truth, layout, model)
    f = 25.0 * np.random.default_rng(4).standard_normal((model.n_field, 3))
    init.f_knots = f
    p = nlp._parameters(prob, arc, layout, model, settings, 1.0, init.k, nlp.Prior())
    _, E = (np.array(v).ravel() for v in prob.residual_fn(nlp._pack(prob, init, init.k, model, layout.M), p))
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


@pytest.mark.parametrize("process", ["walk", "integrated"])
def test_the_offsets_carry_the_prior_of_their_process(short_case, process):
    """The bias knots' prior terms, after the readings: a walk's on each difference, sigma_bias_nT sqrt(h); an
    integrated walk's on the first interval's slope (the walk's, sigma_bias_nT / sqrt(h)) and on each change of
    slope between intervals h1, h2 (sigma_bias_accel_nT sqrt((h1 + h2) / 3)), all in sensor units (x k)."""
    case, arc, truth = short_case
    arc = arc.slice(0.0, 580.0)
    settings = SmootherSettings(robust="l2", dipole="constant", bias="linear", bias_knot_s=100.0,
                                bias_process=process, sigma_bias_nT=5.0, sigma_bias_accel_nT=0.05,
                                sigma_torque_Nm=0.0)
    layout = _layout(arc, truth, settings)
    model = nlp.make_model(settings, arc.t_s[0], arc.t_s[-1], "constant")
    nc = len(model.bias_knots_s)
    assert nc >= 4 and model.bias_integrated == (process == "integrated")
    prob = nlp.get_problem(dyn.Inertia(case.inertia_kg_m2), layout, model, settings)
    init = _truth_initial(arc, truth, layout, model)
    c = init.c_knots + init.k * 60.0 * np.random.default_rng(5).standard_normal((nc, 3))
    init.c_knots = c
    p = nlp._parameters(prob, arc, layout, model, settings, 1.0, init.k, nlp.Prior())
    _, E = (np.array(v).ravel() for v in prob.residual_fn(nlp._pack(prob, init, init.k, model, layout.M), p))
    h = np.diff(model.bias_knots_s)[:, None]                 # 580 s in spacings of 96.7 s
    slope = np.diff(c, axis=0) / h
    if process == "walk":
        prior = (np.diff(c, axis=0) / (5.0 * init.k * np.sqrt(h))).ravel()
    else:
        first = slope[0] / (5.0 * init.k / np.sqrt(h[0]))
        change = np.diff(slope, axis=0) / (0.05 * init.k * np.sqrt((h[:-1] + h[1:]) / 3.0))
        prior = np.concatenate([first, change.ravel()])
    n = layout.M * layout.S
    np.testing.assert_allclose(E[n:n + len(prior)], prior, rtol=1e-9)
    assert not np.any(E[n + len(prior):])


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
        model = nlp.make_model(settings, arc.t_s[0], arc.t_s[-1], "constant")
        sol = nlp.solve(arc, inertia, settings, model, _truth_initial(arc, truth, layout, model), 1.0,
                        layout=layout)
        assert sol.success, sol.status
        est = covariance.to_estimate(sol, arc, 1.0, "smoother", {})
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
        model = nlp.make_model(settings, sub.t_s[0], sub.t_s[-1], "constant")
        sol = nlp.solve(sub, inertia, settings, model, _truth_initial(sub, truth, layout, model), 1.0,
                        layout=layout)
        assert sol.success, sol.status
        out[span] = (covariance.to_estimate(sol, sub, 1.0, "smoother", {}), sub)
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
    layout = nlp.make_layout(t, 20.0, 6.0)
    assert layout.P == 4 and np.allclose(layout.step_s, np.diff(layout.node_t_s) / 4)
    has = layout.reading >= 0
    assert np.array_equal(np.sort(layout.reading[has]), np.arange(len(t)))
    np.testing.assert_allclose(layout.slot_t_s[has], t[layout.reading[has]], atol=1e-12)
    start = layout.node_t_s[:-1, None] + layout.step_s[:, None] * (layout.slot_step + layout.slot_frac)
    np.testing.assert_allclose(start, layout.slot_t_s, atol=1e-9)
    assert np.all(np.diff(layout.slot_t_s, axis=1) >= -1e-12)                      # in time order
    a, b = nlp.slot_coefficients(layout)
    ends = layout.node_t_s[:-1, None] + layout.step_s[:, None] * np.arange(layout.P + 1)   # (M, P+1)
    poly = np.polynomial.Polynomial([0.3, -1.2, 0.05, 2e-4])
    x, dx = poly(ends), poly.deriv()(ends)
    got = np.einsum("msp,mp->ms", a, x) + np.einsum("msp,mp->ms", b, dx)
    np.testing.assert_allclose(got, poly(layout.slot_t_s), rtol=1e-12, atol=1e-9)
    # the step bound: max_step_s, or max_step_deg of rotation at the fastest rate
    settings = SmootherSettings()
    assert nlp.integration_step(settings, np.radians(2.0)) == pytest.approx(settings.max_step_deg / 2.0)
    assert nlp.integration_step(settings, 1e-6) == settings.max_step_s
    states = np.zeros((3, 7))
    states[:, 4] = np.radians([0.5, 4.0, 1.0])
    assert nlp.with_step_for(settings, states).max_step_s == pytest.approx(settings.max_step_deg / 4.0)


def test_the_robust_kernel_is_accurate_and_smooth_at_tiny_residuals():
    """½ e² = δ² (sqrt(1 + (r/δ)²) − 1): e ≈ r and de/dr ≈ 1 near zero, where the direct form cancels to 0
    (a reading 4e-8 sigma from its prediction once gave e = 1e-150 and a derivative of 1e145)."""
    import casadi as ca

    r = ca.SX.sym("r")
    f = ca.Function("k", [r], [nlp._pseudo_huber_root(r, 3.0), ca.jacobian(nlp._pseudo_huber_root(r, 3.0), r)])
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


def test_the_irls_rows_weigh_each_reading_by_the_kernels_psi_over_r():
    """`irls_row_scale` s(r): a reading's Gauss-Newton weight (de/dr)² times s² is ψ(r)/r (ψ = dρ/dr,
    ρ = ½ e²), the weight of iteratively reweighted least squares, by finite differences of the kernel:
    1 for an inlier, (de/dr)² x 2 far beyond the threshold."""
    r = ca.SX.sym("r")
    delta = 3.0
    f = ca.Function("k", [r], [nlp._pseudo_huber_root(r, delta), nlp.irls_row_scale(r, delta)])
    for x in (-400.0, -12.0, -3.0, -0.2, 0.7, 3.0, 9.0, 60.0, 2000.0):
        h = 1e-5 * max(1.0, abs(x))
        e_p, e_m = float(f(x + h)[0]), float(f(x - h)[0])
        de = (e_p - e_m) / (2 * h)
        psi = (0.5 * e_p ** 2 - 0.5 * e_m ** 2) / (2 * h)
        s = float(f(x)[1])
        assert de ** 2 * s ** 2 == pytest.approx(psi / x, rel=1e-6)
    assert float(f(1e-3)[1]) == pytest.approx(1.0, abs=1e-6)
    assert float(f(1e6)[1]) == pytest.approx(np.sqrt(2.0), rel=1e-4)


def test_a_fit_with_invalid_numbers_is_the_worst_not_one_that_passes_every_limit():
    """IPOPT's Invalid_Number_Detected leaves NaN residuals: their chi-square must exceed any limit (a NaN
    compares false with every limit, so a NaN stage was never abandoned: global-convergence draw 15)."""
    assert nlp.robust_chi2(np.array([0.5, np.nan, 1.0]), 1.0) == float("inf")
    assert nlp.robust_chi2(np.array([0.5, np.inf]), 1.0) == float("inf")
    assert nlp.robust_chi2(np.array([1.0, -1.0, 100.0]), 1.0) == pytest.approx((1 + 1 + 25) / 3)
