"""A solution's uncertainty (smoother.covariance): the null-space covariance and the arrival step against
the dense KKT solution, the estimate's sigmas against the dense covariance, the null-space basis's exact
zeros, and the correlated-residual sandwich (its middle against the sum over reading pairs, its grid, its
widening where the model misses a drifting bias, outliers left out of it).

The arcs come from the project's simulator (smoother.simulator) through the same path a user's case takes
(case.toml -> pipeline.build_arc); the short case and its helpers are `test_nlp`'s.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from smoother import covariance
from smoother import dynamics as dyn
from smoother import nlp
from smoother.evaluate import errors
from smoother.settings import SmootherSettings
from smoother.sun import sun_and_light

from test_nlp import _knotted_400s, _layout, _truth_initial, drifting_bias_arcs, short_case  # noqa: F401  (a fixture)


def test_the_estimates_parameter_sigmas_are_those_of_the_dense_covariance(short_case):
    """`to_estimate` reads every parameter's sigma off the covariance's square root; the same numbers come
    from the dense covariance (`covariance`) by the textbook formulas: k, ΔB = c/k by the delta method on
    (k, c), the dipole knots, the faces, the field-error knots, the k-offset correlation."""
    case, arc, truth = short_case
    sub = arc.slice(0.0, 240.0)
    settings = SmootherSettings(dipole="linear", dipole_knot_s=80.0, bias="linear", bias_knot_s=80.0, panels="on",
                                field_error_nT=30.0, field_error_knot_s=60.0)
    layout = _layout(sub, truth, settings)
    model = nlp.make_model(settings, sub.t_s[0], sub.t_s[-1], "linear")
    init = _truth_initial(sub, truth, layout, model)
    sol = nlp.solve(sub, dyn.Inertia(case.inertia_kg_m2), settings, model, init, 1.0, layout=layout)
    assert sol.success and model.n_faces and model.n_field
    est = covariance.to_estimate(sol, sub, 1.0, "smoother", {})
    cov, ix = covariance.covariance(sol), sol.problem.index
    kref = sol.k / sol.w_opt[ix["k"]][0]
    ik, ic = ix["k"].start, np.arange(ix["C"].start, ix["C"].stop)
    assert est.sigma_k == pytest.approx(np.sqrt(cov[ik, ik]) * kref, rel=1e-9)
    sig_b = []
    for j, i in enumerate(ic):
        g = np.zeros(len(cov))
        g[i], g[ik] = nlp.C_SCALE / sol.k, -sol.c_knots.ravel()[j] * kref / sol.k ** 2
        sig_b.append(np.sqrt(g @ cov @ g))
    np.testing.assert_allclose(est.bias_nT.sigma.ravel(), sig_b, rtol=1e-9)
    sd = np.sqrt(np.diag(cov))
    assert est.stats["k_offset_correlation_max"] == pytest.approx(np.max(np.abs(cov[ik, ic]) / (sd[ik] * sd[ic])),
                                                                  rel=1e-9)
    iF = ix["F"]
    np.testing.assert_allclose(est.field_error_gcrf_nT.sigma.ravel(), np.sqrt(np.diag(cov[iF, iF])) * nlp.FE_SCALE_NT,
                               rtol=1e-9)
    iD = ix["D"]
    np.testing.assert_allclose(np.ravel(est.stats["panel_dipoles_Am2"]["sigma"]),
                               np.sqrt(np.diag(cov[iD, iD])) * nlp.M_SCALE_AM2, rtol=1e-9)
    # the whole dipole at a reading: the faces' cosines and the knots' hat weights on (D, Md), axis by axis
    q = est.q
    _, r = sub.env_at(est.t_s)
    sun, lit = sun_and_light(sub.epoch0, est.t_s, r)
    cosines = np.stack(dyn.panel_cosines(q, sun, lit, np.asarray(model.normals, float)), axis=-1)
    W = nlp.hat_weights(est.t_s, model.dipole_knots_s)
    for a in range(3):
        cols = np.concatenate([iD.start + 3 * np.arange(model.n_faces) + a,
                               ix["Md"].start + 3 * np.arange(W.shape[1]) + a])
        A = np.hstack([cosines, W]) * nlp.M_SCALE_AM2
        dense = np.sqrt(np.einsum("ri,ij,rj->r", A, cov[np.ix_(cols, cols)], A))
        np.testing.assert_allclose(est.dipole_Am2.sigma[:, a], dense, rtol=1e-8)


def test_null_space_covariance_and_arrival_step_equal_the_dense_kkt_solution(short_case):
    """The covariance (and the arrival cost's Gauss-Newton step) in the constraints' null space equal
    the constrained least-squares formulas solved directly: the dense KKT system [[JᵀJ, Gᵀ], [G, 0]]."""
    arc, inertia, settings, layout, model, init = _knotted_400s(short_case, 0.0, 0)
    assert model.torque
    sol = nlp.solve(arc, inertia, settings, model, init, 1.0, layout=layout)
    prob = sol.problem

    def kkt(p, rhs_top, rhs_bottom):
        J, G, _ = (m.toarray() for m in prob.linear_jacobians(sol.w_opt, p))
        n, m = J.shape[1], G.shape[0]
        K = np.block([[J.T @ J, G.T], [G, np.zeros((m, m))]])
        return np.linalg.solve(K, np.vstack([rhs_top, rhs_bottom]))[:n], J

    n = prob.n_w
    ref, _ = kkt(sol.p_val, np.eye(n), np.zeros((prob.n_g, n)))
    d = np.sqrt(np.diag(ref))
    assert np.max(np.abs(covariance.covariance(sol) - ref) / np.outer(d, d)) < 1e-6
    # the slots' attitude-error covariance and rate sigma: Jₛ C Jₛᵀ through the attitude-error map
    cov_att, sig_w = covariance.slot_covariances(sol, covariance.covariance_root(sol))
    Jx = prob.linear_jacobians(sol.w_opt, sol.p_val)[2].toarray()
    slots = np.flatnonzero((layout.reading >= 0).ravel())          # the readings in layout order
    xs = sol.x_slots.reshape(-1, 7)
    for i in (0, len(slots) // 3, len(slots) - 1):
        rows = Jx[slots[i] * 7:(slots[i] + 1) * 7]
        c = rows @ ref @ rows.T
        T = covariance._theta_map(xs[slots[i], :4])
        np.testing.assert_allclose(cov_att[i], T @ c[:4, :4] @ T.T, rtol=1e-6, atol=1e-9 * np.abs(c[:4, :4]).max())
        np.testing.assert_allclose(sig_w[i], np.sqrt(np.diag(c)[4:]), rtol=1e-6)
    # the arrival cost at 200 s: the readings from there on weigh nothing; one constrained GN step
    t_s = 200.0
    p = sol.p_val.copy()
    p[nlp._p_slice(prob, "w")][(layout.slot_t_s >= t_s - 1e-9).ravel()] = 0.0
    _, E = prob.residual_fn(sol.w_opt, p)
    g = np.asarray(prob.g_fn(sol.w_opt, p)).ravel()
    J = prob.linear_jacobians(sol.w_opt, p)[0].toarray()
    step, _ = kkt(p, -(J.T @ np.asarray(E).ravel())[:, None], -g[:, None])
    A = covariance._z0_map(sol, t_s)
    cov_ref, _ = kkt(p, A.T, np.zeros((prob.n_g, A.shape[0])))
    cov_ref = A @ cov_ref
    prior, cov = covariance.arrival_prior(sol, t_s)
    dz = np.sqrt(np.diag(cov_ref))
    assert np.max(np.abs(cov - cov_ref) / np.outer(dz, dz)) < 1e-6
    mean = A @ (sol.w_opt + step[:, 0])
    mean[:4] /= np.linalg.norm(mean[:4])
    assert np.max(np.abs(prior.mean - mean) / dz) < 1e-6


def test_the_null_space_basis_is_the_lu_solve_with_the_later_torques_exactly_zero(short_case):
    """Z by the nodes' recursion: the LU solve's basis to rounding, G Z = 0, a node's rows exactly zero on
    the torques of the intervals after it; the information by row blocks is the full product's."""
    arc, inertia, settings, layout, model, init = _knotted_400s(short_case, 0.0, 0)
    sol = nlp.solve(arc, inertia, settings, model, init, 1.0, layout=layout)
    prob = sol.problem
    J, G, _ = prob.linear_jacobians(sol.w_opt, sol.p_val)
    Z, lu, dep = covariance._reduced(prob, sol.w_opt, G)
    free = np.setdiff1d(np.arange(prob.n_w), dep)
    Z_lu = np.zeros_like(Z)
    Z_lu[free, np.arange(len(free))] = 1.0
    Z_lu[dep] = -lu.solve(sp.csc_matrix(G)[:, free].toarray())
    assert np.abs(Z - Z_lu).max() < 1e-12 * np.abs(Z).max()
    assert np.abs(G @ Z).max() < 1e-12 * np.abs(Z).max()
    ix, it = prob.index["X"], prob.index["T"]
    col = {w: c for c, w in enumerate(free)}
    for m in (1, layout.M // 2, layout.M - 1):          # node m: torques of intervals m, m + 1, ... not yet
        node = np.arange(ix.start + 7 * m, ix.start + 7 * m + 7)
        later = [col[w] for w in range(it.start + 3 * m, it.stop)]
        earlier = [col[w] for w in range(it.start, it.start + 3 * m)]
        assert np.all(Z[np.ix_(node, later)] == 0.0) and np.any(Z[np.ix_(node, earlier)] != 0.0)
    JZ = np.asarray(J @ Z)
    N = covariance._information(sp.csr_matrix(J), Z)
    assert np.abs(N - JZ.T @ JZ).max() < 1e-13 * np.abs(N).max()


def test_the_sandwich_middle_is_the_sum_over_reading_pairs():
    """`sandwich_middle`'s FFT correlations on the time grid give I + Bᵀ(Ω̂ − I)B of the definition, summed
    pair by pair: round-robin readings with a gap, a stretch of three axes at once, correlated residuals."""
    rng = np.random.default_rng(3)
    t = np.r_[np.arange(0.0, 120.0), np.arange(150.0, 200.0), np.repeat(np.arange(200.0, 230.0), 3)]
    axis = np.r_[np.arange(170) % 3, np.tile([0, 1, 2], 30)]
    e = np.convolve(rng.normal(size=len(t) + 9), np.ones(10) / np.sqrt(10.0), mode="valid")   # MA(9)
    B = rng.normal(size=(len(t), 4)) * 0.1
    L = 12
    g = np.round(t - t[0]).astype(int)
    lag = g[None, :] - g[:, None]
    gamma = {}
    for a in range(3):
        for b in range(3):
            for ell in range(-L, L + 1):
                pairs = (axis[:, None] == a) & (axis[None, :] == b) & (lag == ell)
                gamma[a, b, ell] = e @ pairs @ e / pairs.sum() if pairs.any() else 0.0
    omega = np.zeros((len(t), len(t)))
    for i in range(len(t)):
        for j in range(len(t)):
            if abs(lag[i, j]) <= L:
                omega[i, j] = (1.0 - abs(lag[i, j]) / (L + 1.0)) * gamma[axis[i], axis[j], lag[i, j]]
    expected = np.eye(4) + B.T @ (omega - np.eye(len(t))) @ B
    np.testing.assert_allclose(covariance.sandwich_middle(t, axis, e, B, float(L)), expected, atol=1e-10)


def test_correlated_residuals_widen_the_covariance_where_the_model_misses_a_drifting_bias(tmp_path):
    """A constant-bias fit of readings whose bias drifts (100 nT in sinusoids of 5-15 min) leaves residuals
    correlated over minutes: the sandwich widens the attitude sigma toward the errors the fit makes (NEES
    nearer 3); on the model-consistent arc it leaves it as it is."""
    settings = SmootherSettings(dipole="constant", bias="constant", sigma_torque_Nm=0.0, field_error_nT=0.0)
    figures = {}
    for name, (case, arc, truth) in drifting_bias_arcs(tmp_path).items():
        layout = _layout(arc, truth, settings)
        model = nlp.make_model(settings, arc.t_s[0], arc.t_s[-1], "constant")
        sol = nlp.solve(arc, dyn.Inertia(case.inertia_kg_m2), settings, model,
                        _truth_initial(arc, truth, layout, model), 1.0, layout=layout)
        assert sol.success, sol.status
        nees = {}
        for bandwidth in (0.0, 100.0):
            est = covariance.to_estimate(sol, arc, 1.0, "smoother", {}, bandwidth)
            nees[bandwidth] = errors(est, truth).nees_mean
        figures[name] = (nees, est.stats["covariance_widening"]["largest_variance_factor"])
    (nees_c, widest_c), (nees_d, widest_d) = figures["consistent"], figures["drifting"]
    assert widest_c < 1.1 and nees_c[100.0] == pytest.approx(nees_c[0.0], rel=0.05)
    assert widest_d > 3.0
    assert nees_d[0.0] > 6.0 and abs(np.log(nees_d[100.0] / 3.0)) < 0.5 * abs(np.log(nees_d[0.0] / 3.0))


def test_the_sandwich_grid_follows_each_axis_spacing_even_with_jittered_readings():
    """The grid step is a third of an axis's median spacing: 1 s for 1-Hz round-robin readings, 1/3 s for all
    three axes each second with millisecond jitter (the closest two readings, 1 ms apart, made a grid of 3.6
    million steps for an hour: 90 GB); white residuals on such readings leave the middle at the identity."""
    rng = np.random.default_rng(5)
    t_rr = np.arange(0.0, 3600.0)
    assert covariance.grid_step(t_rr, np.arange(3600) % 3) == pytest.approx(1.0)
    t = np.repeat(np.arange(0.0, 3600.0), 3) + rng.uniform(0.0, 0.005, 10800)
    axis = np.tile([0, 1, 2], 3600)
    order = np.argsort(t, kind="stable")
    t, axis = t[order], axis[order]
    assert covariance.grid_step(t, axis) == pytest.approx(1.0 / 3.0, rel=0.01)
    B = rng.normal(size=(len(t), 3)) / np.sqrt(len(t))
    M = covariance.sandwich_middle(t, axis, rng.normal(size=len(t)), B, 100.0)
    np.testing.assert_allclose(M, np.eye(3), atol=0.1)


def test_an_outlier_stays_out_of_the_sandwich():
    """The residuals' covariances are pooled over the arc, so one wild reading would stand in every reading's
    variance (a 600-s arc of the flare-sensitivity sweep: one reading 690 sigma off, robust root e² = 4161,
    widened every direction 20x); readings flagged as outliers leave the γ's, white residuals stay at I."""
    rng = np.random.default_rng(6)
    t = np.arange(0.0, 3600.0)
    axis = np.arange(3600) % 3
    e = rng.normal(size=3600)
    e[1000] = 100.0
    B = rng.normal(size=(3600, 3)) / np.sqrt(3600.0)
    assert np.linalg.eigvalsh(covariance.sandwich_middle(t, axis, e, B, 100.0)).max() > 2.5
    M = covariance.sandwich_middle(t, axis, e, B, 100.0, inlier=np.abs(e) <= 5.0)
    np.testing.assert_allclose(M, np.eye(3), atol=0.1)
