"""Tests of smoother.ekf: Jacobians from the one physics, convergence, the RTS pass, consistency.

Synthetic arcs come from `smoother.simulator` with every defect off (noise on):
the filter's model is then the truth's, so convergence and NEES are tests of
the filter, not of the tuning.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from scipy.stats import chi2

from smoother import attitude as att
from smoother import dynamics as dyn
from smoother.arc import Arc
from smoother.ekf import B, M, N_ERR, TH, W, difference, ekf_functions, inject, run_ekf
from smoother.environment import environment_at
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
    """The Arc of a simulation, built as `pipeline.build_arc` does (environment splined from a 10-s grid)."""
    t = sim.t_s
    env = environment_at(sim.tle, sim.epoch0, np.arange(np.floor(t[0]) - 10.0, np.ceil(t[-1]) + 11.0, 10.0))

    def env_at(tt):
        e = env.interpolate(np.asarray(tt, dtype=float))
        return e.b_gcrf_nT, e.r_gcrf_km

    b, r = env_at(t)
    return Arc(sim.epoch0, np.asarray(t, float), sim.axis.astype(int), sim.value.astype(float), b, r, env_at,
               sigma=sim.case["measurement"]["sigma"])


@pytest.fixture(scope="module")
def clean_run():
    sim = simulate(CLEAN.replace(run={"duration_s": 900.0}))
    arc = arc_from_simulation(sim)
    rng = np.random.default_rng(3)
    v = rng.standard_normal(3)
    q0 = att.multiply(att.from_rotvec(np.radians(3.0) * v / np.linalg.norm(v)), sim.q[0])  # a 3-deg seed
    seed = SimpleNamespace(x0=np.concatenate([q0, sim.omega_body_rad_s[0] + np.radians(0.02)]),
                           m_body_Am2=np.zeros(3), c=K_TRUE * (sim.bias_nT[0] + 100.0), t0_s=float(arc.t_s[0]))
    # process noise small but not zero (the truth has none): the filter should trust the dynamics
    s = EkfSettings(sigma_torque_Nm=1e-9, sigma_dipole_Am2=1e-6, sigma_bias_nT=0.01)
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
    x_next, phi, gam = (a.full() for a in fn.predict(x, dt, b0, b1, r0, r1))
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
    est = run_ekf(arc, INERTIA, EkfSettings(), K_TRUE, seed=seed)
    assert not est.history.used[200]
    assert est.history.used.sum() == arc.n - 1
