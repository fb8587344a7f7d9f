"""Tests of smoother.ekf: Jacobians from the one physics, convergence, the RTS pass, consistency, the banks.

Synthetic arcs come from `smoother.simulator` with every defect off (noise on):
the filter's model is then the truth's, so convergence and NEES are tests of
the filter, not of the tuning.  The banks (blind starts, the walk/panels model
choice) are tested for picking the right member where the right member is known.
"""

from __future__ import annotations

import dataclasses

from types import SimpleNamespace

import numpy as np
import pytest
from scipy.stats import chi2

from smoother import attitude as att
from smoother import dynamics as dyn
from smoother.arc import Arc
from smoother.calibration import calibrate_scale
from smoother.ekf import (B, M, N_ERR, TH, W, Layout, blind_hypotheses, difference, ekf_functions,
                          filter_bank, filter_forward, filter_model, inject, log_likelihood, panel_dipole, run_ekf,
                          step_grid)
from smoother.pipeline import arc_from
from smoother.settings import EkfSettings
from smoother.simulator import Spec, simulate

INERTIA = dyn.Inertia(np.array([0.119, 0.084, 0.050]))
K_TRUE = 0.0431

#: Model-consistent arcs: every defect off, Gaussian noise of 1 count, no rounding.
CLEAN = Spec().replace(
    sensor={"round_to_counts": False},
    bias_drift={"enabled": False}, dipole={"enabled": False}, disturbance={"enabled": False},
    field_error={"enabled": False},
)


def arc_from_simulation(sim) -> Arc:
    """The Arc of a simulation, built as `pipeline.build_arc` builds a case's."""
    return arc_from(sim.tle, sim.epoch0, sim.t_s, sim.axis, sim.value, sim.case["measurement"]["sigma"])


@pytest.fixture(scope="module")
def clean_run():
    sim = simulate(CLEAN.replace(run={"duration_s": 900.0}))
    arc = arc_from_simulation(sim)
    rng = np.random.default_rng(3)
    v = rng.standard_normal(3)
    q0 = att.multiply(att.from_rotvec(np.radians(3.0) * v / np.linalg.norm(v)), sim.q[0])  # a 3-deg seed
    seed = SimpleNamespace(x0=np.concatenate([q0, sim.omega_body_rad_s[0] + np.radians(0.02)]),
                           m_body_Am2=np.zeros(3), c=K_TRUE * (sim.bias_nT[0] + 100.0), t0_s=float(arc.t_s[0]))
    # process noise small but not zero (the truth has none): the filter should trust the dynamics;
    # the seed alone and the published dipole model: this is the core filter under test
    s = EkfSettings(sigma_torque_Nm=1e-9, sigma_dipole_Am2=1e-6, sigma_bias_nT=0.01, start_bank="off",
                    dipole_model="walk")
    filt = run_ekf(arc, INERTIA, s, K_TRUE, seed=seed)
    smooth = run_ekf(arc, INERTIA, s, K_TRUE, seed=seed, rts=True)
    return sim, arc, filt, smooth


# --------------------------------------------------------------------------- Jacobians


def _random_state(rng):
    q = rng.standard_normal(4)
    q /= np.linalg.norm(q)
    w = np.radians(rng.uniform(-2.0, 2.0, 3))
    m = rng.uniform(-0.05, 0.05, 3)
    bias = rng.uniform(-12000.0, 12000.0, 3)
    return np.concatenate([q, w, m, bias])


def _env(rng):
    b0 = rng.standard_normal(3) * 30000.0
    u = rng.standard_normal(3)
    r0 = u / np.linalg.norm(u) * 6921.0
    return b0, b0 + rng.standard_normal(3) * 50.0, r0, r0 + rng.standard_normal(3) * 7.5


def test_transition_matches_finite_differences_of_the_numpy_rk4():
    rng = np.random.default_rng(11)
    x = _random_state(rng)
    b0, b1, r0, r1 = _env(rng)
    dt = 1.0
    fn = ekf_functions(INERTIA)
    sun = np.array([0.6, -0.48, 0.64])
    x_next, phi, gam = (a.full() for a in fn.predict(x, dt, b0, b1, r0, r1, sun, 1.0, 1.0))
    x_next = x_next.ravel()

    def propagate(dx, tau=np.zeros(3)):
        p = inject(x, dx)
        x7 = dyn.rk4_step(p[:7], dt, p[7:10], b0, b1, r0, r1, tau, INERTIA)
        out = p.copy()
        out[:7] = x7
        out[:4] /= np.linalg.norm(out[:4])
        return out

    # the nominal step is the numpy physics
    assert np.allclose(x_next, propagate(np.zeros(N_ERR)), atol=1e-12)
    # central differences: truncation ~ h² |x'''| and rounding ~ 1e-16 |x| / h; steps per block
    steps = np.repeat([1e-5, 1e-7, 1e-5, 1e-2], 3)
    fd = np.empty((N_ERR, N_ERR))
    for j in range(N_ERR):
        e = np.zeros(N_ERR)
        e[j] = steps[j]
        fd[:, j] = (difference(propagate(e), x_next) - difference(propagate(-e), x_next)) / (2 * steps[j])
    # truncation ~ h² ~ 1e-10, rounding ~ 1e-16 / h <= 1e-9 (δω step): 1e-8 absolute is physical
    assert np.allclose(phi, fd, rtol=1e-6, atol=1e-8)
    assert np.allclose(phi[TH, TH], fd[TH, TH], atol=1e-8)
    assert np.allclose(phi[W, W], fd[W, W], atol=1e-8)
    assert np.allclose(phi[W, M], fd[W, M], atol=1e-8)
    fd_tau = np.empty((N_ERR, 3))
    for j in range(3):
        e = np.zeros(3)
        e[j] = 1e-7   # N m: ~ the magnetic torque of 2.5e-3 A m^2
        fd_tau[:, j] = (difference(propagate(np.zeros(N_ERR), e), x_next)
                        - difference(propagate(np.zeros(N_ERR), -e), x_next)) / 2e-7
    assert np.allclose(gam, fd_tau, rtol=1e-5, atol=1e-6)
    # m and bias blocks are the identity (random walks)
    assert np.allclose(phi[M, M], np.eye(3)) and np.allclose(phi[B, B], np.eye(3))


def test_reading_jacobian_matches_finite_differences_of_dynamics_reading():
    rng = np.random.default_rng(12)
    fn = ekf_functions(INERTIA)
    for axis in range(3):
        x = _random_state(rng)
        b = rng.standard_normal(3) * 30000.0
        sel = np.eye(3)[axis]
        h, H = (a.full() for a in fn.measure(x, b, sel, K_TRUE))
        H = H.ravel()

        def read(dx):
            p = inject(x, dx)
            return dyn.reading(p[:4], b, sel, K_TRUE, p[10:13])

        assert h.item() == pytest.approx(float(read(np.zeros(N_ERR))), abs=1e-9)
        steps = np.repeat([1e-6, 1e-6, 1e-6, 1e-3], 3)
        fd = np.array([(read(np.eye(N_ERR)[j] * steps[j]) - read(-np.eye(N_ERR)[j] * steps[j])) / (2 * steps[j])
                       for j in range(N_ERR)])
        # |k B| ~ 1300 counts/rad: truncation |k B| h² / 6 ~ 2e-10 counts per rad of θ
        assert np.allclose(H, fd, rtol=1e-6, atol=1e-6)
        assert np.allclose(H[W], 0.0) and np.allclose(H[M], 0.0)
        assert np.allclose(H[B], K_TRUE * sel)


# --------------------------------------------------------------------------- filter and smoother


def test_filter_converges_and_rts_improves_on_it(clean_run):
    sim, arc, filt, smooth = clean_run
    assert filt.success and smooth.success, (filt.status, smooth.status)
    err_f = np.degrees(att.error_angle_rad(filt.q, sim.q))
    err_s = np.degrees(att.error_angle_rad(smooth.q, sim.q))
    late = arc.t_s > 300.0
    assert err_f[0] > 1.0                         # it did start off (3 deg)
    assert np.max(err_f[late]) < 1.0              # converged
    rms_f = np.sqrt(np.mean(err_f ** 2))
    rms_s = np.sqrt(np.mean(err_s ** 2))
    assert rms_s < 0.5 * rms_f
    # the smoother's covariance is never above the filter's
    assert np.all(smooth.sigma_att_rad <= filt.sigma_att_rad * (1 + 1e-6))


def test_quaternions_stay_unit(clean_run):
    _, _, filt, smooth = clean_run
    for est in (filt, smooth):
        assert np.allclose(np.linalg.norm(est.q, axis=1), 1.0, atol=1e-12)
        assert np.allclose(np.linalg.norm(est.history.x_pred[:, :4], axis=1), 1.0, atol=1e-12)


def test_smoothed_attitude_nees_is_inside_a_broad_chi_square_band(clean_run):
    sim, arc, _, smooth = clean_run
    e = att.error_rotvec(smooth.q, sim.q)
    nees = np.einsum("ni,nij,nj->n", e, np.linalg.inv(smooth.cov_att_rad2), e)
    # NEES is chi2(3) per sample but correlated along the arc: few independent samples; broad band
    assert 0.3 < np.mean(nees) < 10.0
    assert np.mean(nees < chi2.ppf(0.99, 3)) > 0.8


def test_innovations_are_consistent_and_reported(clean_run):
    _, arc, filt, _ = clean_run
    s = filt.stats
    assert 0.7 < s["nis_mean"] < 1.3           # model-consistent data: NIS ~ chi2(1)
    assert s["gated"] == 0
    assert filt.residual.shape == (arc.n,) and filt.cov_att_rad2.shape == (arc.n, 3, 3)
    assert not filt.bias_nT.constant and filt.bias_nT.value.shape[1] == 3
    assert filt.method == "ekf"


def test_an_outlier_is_gated_out():
    sim = simulate(CLEAN.replace(run={"duration_s": 300.0}))
    arc = arc_from_simulation(sim)
    y = arc.y.copy()
    y[200] += 200.0
    from dataclasses import replace
    arc = replace(arc, y=y)
    seed = SimpleNamespace(x0=np.concatenate([sim.q[0], sim.omega_body_rad_s[0]]), m_body_Am2=np.zeros(3),
                           c=K_TRUE * sim.bias_nT[0], t0_s=float(arc.t_s[0]))
    est = run_ekf(arc, INERTIA, EkfSettings(start_bank="off", dipole_model="walk"), K_TRUE, seed=seed)
    assert not est.history.used[200]
    assert est.history.used.sum() == arc.n - 1


# --------------------------------------------------------------------------- the optional state blocks

FACES = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]])


def test_extended_transition_and_reading_match_finite_differences_of_the_numpy_physics():
    """Dipole rate, face dipoles and the Gauss-Markov field: Φ and H against the numpy physics."""
    rng = np.random.default_rng(21)
    L = Layout(dipole_rate=True, n_faces=len(FACES), field_error=True)
    base = _random_state(rng)
    extra = np.concatenate([rng.uniform(-1e-4, 1e-4, 3), rng.uniform(-0.01, 0.01, 3 * len(FACES)),
                            rng.uniform(-30.0, 30.0, 3)])
    x = np.concatenate([base, extra])
    assert len(x) == L.n_nom == 13 + 3 + 12 + 3
    b0, b1, r0, r1 = _env(rng)
    sun = np.array([0.36, 0.8, -0.48])
    lit, dt, decay = 0.7, 1.0, float(np.exp(-1.0 / 300.0))
    fn = ekf_functions(INERTIA, FACES, L)
    x_next, phi, gam = (a.full() for a in fn.predict(x, dt, b0, b1, r0, r1, sun, lit, decay))
    x_next = x_next.ravel()
    mdot, faces, field = L.nominal(L.mdot), L.nominal(L.faces), L.nominal(L.field)

    def propagate(dx):
        p = inject(x, dx)
        m_mid = p[7:10] + 0.5 * dt * p[mdot] + panel_dipole(p[0:4], sun, lit, p[faces], FACES)
        x7 = dyn.rk4_step(p[:7], dt, m_mid, b0, b1, r0, r1, np.zeros(3), INERTIA)
        out = p.copy()
        out[:7] = x7
        out[:4] /= np.linalg.norm(out[:4])
        out[7:10] = p[7:10] + dt * p[mdot]
        out[field] = decay * p[field]
        return out

    assert np.allclose(x_next, propagate(np.zeros(L.n_err)), atol=1e-12)
    steps = np.concatenate([np.repeat([1e-5, 1e-7, 1e-5, 1e-2, 1e-7], 3), np.full(3 * len(FACES), 1e-5),
                            np.full(3, 1e-2)])
    fd = np.empty((L.n_err, L.n_err))
    for j in range(L.n_err):
        e = np.zeros(L.n_err)
        e[j] = steps[j]
        fd[:, j] = (difference(propagate(e), x_next) - difference(propagate(-e), x_next)) / (2 * steps[j])
    # as the base test: truncation ~ h² and rounding ~ 1e-16 / h; the faces' max(0, ·) is smooth here
    # (no face exactly at the terminator)
    assert np.allclose(phi, fd, rtol=1e-6, atol=1e-8)
    assert np.allclose(phi[L.field, L.field], decay * np.eye(3))
    assert np.allclose(phi[M, L.mdot], dt * np.eye(3))

    # the reading sees the field error: y = k ((A (B + δB))[axis] + ΔB[axis])
    for axis in range(3):
        sel = np.eye(3)[axis]
        h, H = (a.full() for a in fn.measure(x, b0, sel, K_TRUE))
        H = H.ravel()

        def read(dx):
            p = inject(x, dx)
            return dyn.reading(p[:4], b0 + p[field], sel, K_TRUE, p[10:13])

        assert h.item() == pytest.approx(float(read(np.zeros(L.n_err))), abs=1e-9)
        fdh = np.array([(read(np.eye(L.n_err)[j] * steps[j]) - read(-np.eye(L.n_err)[j] * steps[j]))
                        / (2 * steps[j]) for j in range(L.n_err)])
        assert np.allclose(H, fdh, rtol=1e-6, atol=1e-6)
        assert np.allclose(H[L.field], K_TRUE * att.attitude_matrix(x[:4])[axis])   # ∂/∂δB of k (A δB)[axis]


def test_panel_dipole_follows_the_sunlit_cosines_and_vanishes_in_shadow():
    q = np.array([0.0, 0.0, 0.0, 1.0])
    sun = np.array([0.6, 0.8, 0.0])                  # identity attitude: body = GCRF
    d = np.arange(12, dtype=float).reshape(4, 3) * 1e-3
    m = panel_dipole(q, sun, 1.0, d.ravel(), FACES)
    assert np.allclose(m, 0.6 * d[0] + 0.8 * d[2], rtol=0, atol=0.01 * np.abs(d).max())   # +x, +y lit; -x, -z not
    # exactly: the positive part smoothed over the terminator, (c + sqrt(c² + ε²)) / 2 (-z sits on it)
    eps = dyn.PANEL_TERMINATOR_WIDTH
    pos = [0.5 * (c + np.sqrt(c * c + eps * eps)) for c in (0.6, -0.6, 0.8, 0.0)]
    assert np.allclose(m, sum(p * di for p, di in zip(pos, d)), rtol=1e-12, atol=0)
    assert pos[3] == pytest.approx(eps / 2) and pos[1] < eps ** 2 / 2
    assert np.allclose(panel_dipole(q, sun, 0.0, d.ravel(), FACES), 0.0)


# --------------------------------------------------------------------------- banks


def test_the_batched_bank_is_the_single_filter_member_by_member(clean_run):
    sim, arc, _, _ = clean_run
    s = EkfSettings()
    model = filter_model(s, "walk")
    grid = step_grid(arc, s.max_step_s)
    rng = np.random.default_rng(5)
    x0 = []
    for deg in (2.0, 20.0):
        v = rng.standard_normal(3)
        q = att.multiply(att.from_rotvec(np.radians(deg) * v / np.linalg.norm(v)), sim.q[0])
        x0.append(np.concatenate([q, sim.omega_body_rad_s[0], np.zeros(3), sim.bias_nT[0]]))
    P0 = np.diag(np.repeat([0.1 ** 2, 1e-6, 1e-4, 100.0 ** 2], 3))
    bank = filter_bank(arc, INERTIA, model, K_TRUE, np.array(x0), np.array([P0, P0]), arc.sigma, grid, 200)
    for j in range(2):
        one = filter_forward(arc, INERTIA, model, K_TRUE, x0[j], P0, arc.sigma, grid, 0, 200)
        assert np.allclose(bank[j].x_filt, one.x_filt, atol=1e-9)
        assert np.allclose(bank[j].P_filt, one.P_filt, rtol=1e-8, atol=1e-14)
        assert log_likelihood(bank[j]) == pytest.approx(log_likelihood(one), abs=1e-6)


def test_the_chunked_filter_is_the_step_by_step_bank_across_a_gap_with_faces_and_field(clean_run):
    """`filter_forward` (chunks of grid steps in one CasADi call) against `filter_bank` (a Python loop per
    reading and step) with a 40-s gap, the faces and the field-error state: the same history and transitions."""
    sim, arc, _, _ = clean_run
    keep = np.ones(arc.n, dtype=bool)
    keep[300:340] = False
    arc = arc.mask(keep)
    s = EkfSettings(panel_normals_body=((1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0)), field_error_nT=20.0)
    model = filter_model(s, "panels")
    grid = step_grid(arc, s.max_step_s)
    x0, P0 = model.extend(np.concatenate([sim.q[0], sim.omega_body_rad_s[0], np.zeros(3), sim.bias_nT[0]]),
                          np.diag(np.repeat([0.05 ** 2, 1e-6, 1e-4, 100.0 ** 2], 3)))
    one = filter_forward(arc, INERTIA, model, K_TRUE, x0, P0, arc.sigma, grid, 0, 600)
    bank = filter_bank(arc, INERTIA, model, K_TRUE, x0[None], P0[None], arc.sigma, grid, 600)[0]
    assert np.allclose(one.x_filt, bank.x_filt, atol=1e-9)
    assert np.allclose(one.P_filt, bank.P_filt, rtol=1e-8, atol=1e-14)
    assert np.allclose(one.Phi, bank.Phi, rtol=1e-8, atol=1e-12)
    assert np.array_equal(one.used, bank.used)



def test_each_readings_weight_is_its_measurement_variance_in_both_filters(clean_run):
    """A reading weighted w (its own noise sigma / w, timing jitter: `arc.with_jitter`) enters the chunked filter
    and the bank with R = (sigma / w)²: the two agree, and the first innovation's variance is the unweighted
    one's plus sigma² (1/w² - 1) (its prediction is the start's, the same in both)."""
    sim, arc, _, _ = clean_run
    s = EkfSettings()
    model = filter_model(s, "walk")
    grid = step_grid(arc, s.max_step_s)
    x0, P0 = model.extend(np.concatenate([sim.q[0], sim.omega_body_rad_s[0], np.zeros(3), sim.bias_nT[0]]),
                          np.diag(np.repeat([0.05 ** 2, 1e-6, 1e-4, 100.0 ** 2], 3)))
    weighted = dataclasses.replace(arc, weight=np.random.default_rng(5).uniform(0.3, 1.0, arc.n))
    plain = filter_forward(arc, INERTIA, model, K_TRUE, x0, P0, arc.sigma, grid, 0, 300)
    one = filter_forward(weighted, INERTIA, model, K_TRUE, x0, P0, arc.sigma, grid, 0, 300)
    bank = filter_bank(weighted, INERTIA, model, K_TRUE, x0[None], P0[None], arc.sigma, grid, 300)[0]
    assert np.allclose(one.x_filt, bank.x_filt, atol=1e-9)
    assert np.allclose(one.P_filt, bank.P_filt, rtol=1e-8, atol=1e-14)
    assert one.innovation_var[0] - plain.innovation_var[0] == pytest.approx(
        arc.sigma ** 2 * (1.0 / weighted.weight[0] ** 2 - 1.0), rel=1e-9)
    assert np.max(np.abs(one.x_filt[-1] - plain.x_filt[-1])) > 1e-6

def test_a_continued_history_is_the_uninterrupted_one(clean_run):
    sim, arc, _, _ = clean_run
    s = EkfSettings()
    model, grid = filter_model(s, "walk"), step_grid(arc, s.max_step_s)
    x0 = np.concatenate([sim.q[0], sim.omega_body_rad_s[0], np.zeros(3), sim.bias_nT[0]])
    P0 = np.diag(np.repeat([0.01 ** 2, 1e-8, 1e-4, 100.0 ** 2], 3))
    whole = filter_forward(arc, INERTIA, model, K_TRUE, x0, P0, arc.sigma, grid, 0, 150)
    first = filter_forward(arc, INERTIA, model, K_TRUE, x0, P0, arc.sigma, grid, 0, 80)
    rest = filter_forward(arc, INERTIA, model, K_TRUE, first.x_filt[-1], first.P_filt[-1], arc.sigma, grid, 80, 150)
    assert np.allclose(np.concatenate([first.x_filt, rest.x_filt]), whole.x_filt, atol=1e-12)


def test_the_bank_prefers_the_start_in_the_right_basin(clean_run):
    """A start 90 deg off about the field (it fits the field direction just as well) loses on likelihood."""
    sim, arc, _, _ = clean_run
    s = EkfSettings()
    model, grid = filter_model(s, "walk"), step_grid(arc, s.max_step_s)
    b_body = np.asarray(att.rotate(sim.q[0], arc.b_gcrf_nT[0]))
    u = b_body / np.linalg.norm(b_body)
    P0 = np.diag(np.repeat([np.radians(10.0) ** 2, np.radians(0.05) ** 2, 0.02 ** 2, 100.0 ** 2], 3))
    starts = []
    for roll_deg in (4.0, 90.0):
        q = att.multiply(att.from_rotvec(np.radians(roll_deg) * u), sim.q[0])
        starts.append(np.concatenate([q, sim.omega_body_rad_s[0], np.zeros(3), sim.bias_nT[0] + 50.0]))
    bank = filter_bank(arc, INERTIA, model, K_TRUE, np.array(starts), np.array([P0, P0]), arc.sigma, grid, 400)
    ll = [log_likelihood(h, start=200) for h in bank]
    assert ll[0] > ll[1] + 10.0
    err = np.degrees(att.error_angle_rad(bank[0].x_filt[-1, :4], sim.q[399]))
    assert err < 1.0


def test_blind_hypotheses_bracket_the_truth(clean_run):
    sim, arc, _, _ = clean_run
    cal = calibrate_scale(arc)
    s = EkfSettings()
    hyps = blind_hypotheses(arc, cal, cal.k, INERTIA, s)
    assert len(hyps) == s.roll_hypotheses
    err = np.array([np.degrees(att.error_angle_rad(h.x0[:4], sim.q[0])) for h in hyps])
    # the field direction fixes two angles: the nearest roll is within half the spacing (plus a little)
    assert err.min() < 180.0 / s.roll_hypotheses + 2.0
    near = hyps[int(np.argmin(err))]
    dw = near.x0[4:7] - sim.omega_body_rad_s[0]
    assert np.degrees(np.linalg.norm(dw)) < 0.1
    assert np.all(np.abs(dw) < 4.0 * np.sqrt(np.diag(near.P0)[W]))      # inside its own sigma
    for h in hyps:
        assert np.allclose(np.linalg.norm(h.x0[:4]), 1.0) and np.all(np.linalg.eigvalsh(h.P0) > 0)


def test_blind_hypotheses_step_through_the_gaps_between_sparse_field_vectors(clean_run):
    """Where the first rate window holds too few body-field vectors the fit takes the first six, however far
    apart (here 5 within 6 s, then one after a 400-s gap); each interval is integrated in the filter's steps,
    not in one RK4 step across the gap (which gave NaN covariances and a LinAlgError at 12 deg/s).  The rate
    across such a gap is a guess (wrapped turns), the attitude about the first field direction still brackets."""
    sim, arc, _, _ = clean_run
    sparse = arc.mask((arc.t_s <= 7.0) | (arc.t_s >= 407.0))
    cal = calibrate_scale(arc)
    s = EkfSettings()
    hyps = blind_hypotheses(sparse, cal, cal.k, INERTIA, s)
    for h in hyps:
        assert np.all(np.isfinite(h.x0)) and np.all(np.isfinite(h.P0)) and np.all(np.linalg.eigvalsh(h.P0) > 0)
    err = np.array([np.degrees(att.error_angle_rad(h.x0[:4], sim.q[0])) for h in hyps])
    assert err.min() < 180.0 / s.roll_hypotheses + 2.0


@pytest.fixture(scope="module")
def blind_run():
    sim = simulate(CLEAN.replace(run={"duration_s": 900.0, "seed": 7}, initial={"random": True,
                                                                                 "max_rate_deg_s": 2.0}))
    arc = arc_from_simulation(sim)
    est = run_ekf(arc, INERTIA, EkfSettings(burn_in_s=400.0, dipole_model="walk"), calibrate_scale(arc))
    return sim, arc, est


def test_a_blind_start_converges_on_a_model_consistent_arc(blind_run):
    sim, arc, est = blind_run
    assert est.stats["start"].startswith("roll") and len(est.stats["start_log_likelihood"]) == 12
    err = np.degrees(att.error_angle_rad(est.q, sim.q))
    assert np.max(err[arc.t_s > 600.0]) < 1.0
    assert est.success


def test_the_seed_keeps_its_place_when_it_is_right(clean_run):
    sim, arc, _, _ = clean_run
    seed = SimpleNamespace(x0=np.concatenate([sim.q[0], sim.omega_body_rad_s[0]]), m_body_Am2=np.zeros(3),
                           c=K_TRUE * sim.bias_nT[0], t0_s=float(arc.t_s[0]))
    est = run_ekf(arc.slice(0.0, 400.0), INERTIA, EkfSettings(burn_in_s=300.0, dipole_model="walk"), K_TRUE,
                  seed=seed)
    assert est.stats["start"] == "seed"
    assert "seed" in est.stats["start_log_likelihood"] and len(est.stats["start_log_likelihood"]) == 13


def test_a_diverged_filter_is_reported_not_raised():
    sim = simulate(CLEAN.replace(run={"duration_s": 120.0}))
    arc = arc_from_simulation(sim)
    seed = SimpleNamespace(x0=np.concatenate([sim.q[0], [np.nan, 0.0, 0.0]]), m_body_Am2=np.zeros(3),
                           c=K_TRUE * sim.bias_nT[0], t0_s=float(arc.t_s[0]))
    est = run_ekf(arc, INERTIA, EkfSettings(start_bank="off", dipole_model="walk"), K_TRUE, seed=seed, rts=True)
    assert est.status == "diverged" and not est.success


@pytest.mark.slow
def test_auto_picks_the_panel_model_when_panel_currents_move_the_dipole():
    """1 h with sunlit panel dipoles (cube faces) and nothing else: the panel model is likelier and better."""
    spec = CLEAN.replace(run={"duration_s": 3600.0, "seed": 20240222},
                         initial={"q": (-0.1764, 0.7292, -0.6572, 0.0728), "omega_deg_s": (0.12, -0.08, 1.5)},
                         dipole={"enabled": True, "variation_fraction": 0.0, "panel_Am2": 0.01})
    sim = simulate(spec)
    arc = arc_from_simulation(sim)
    seed = SimpleNamespace(x0=np.concatenate([sim.q[0], sim.omega_body_rad_s[0]]), m_body_Am2=sim.dipole_Am2[0],
                           c=K_TRUE * sim.bias_nT[0], t0_s=float(arc.t_s[0]))
    est = run_ekf(arc, INERTIA, EkfSettings(start_bank="off"), K_TRUE, seed=seed)
    lls = est.stats["model_log_likelihood"]
    assert est.stats["model"] == "panels" and lls["panels"] > lls["walk"]
    walk = run_ekf(arc, INERTIA, EkfSettings(start_bank="off", dipole_model="walk"), K_TRUE, seed=seed)
    # each model the same as when it runs alone
    assert lls["walk"] == walk.stats["model_log_likelihood"]["walk"]
    late = arc.t_s > 300.0
    e = {n: np.sqrt(np.mean(np.degrees(att.error_angle_rad(r.q, sim.q))[late] ** 2)) for n, r in
         (("panels", est), ("walk", walk))}
    assert e["panels"] < e["walk"]
