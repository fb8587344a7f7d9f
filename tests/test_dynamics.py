"""Tests of smoother.dynamics: torques, Euler's equations, RK4, the reading model, CasADi twins.

Authorities: the classical gravity-gradient torque 3μ/r³ r̂ × J r̂ and its potential
(Hughes, "Spacecraft Attitude Dynamics", 1986, §8.1; Markley & Crassidis 2014, §3.3.6.1),
with μ = 3.986004418e14 m³/s² (IERS Conventions 2010, table 1.1); the dipole torque m × B
(SI: A·m² × T = N·m); Euler's equations J ω' + ω × Jω = T; conservation of kinetic energy
and inertial angular momentum for a torque-free rigid body; interface.md's reading model.
Each is computed here independently of the module (plain numpy, np.cross, matrices).
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp
from scipy.spatial.transform import Rotation

from smoother import attitude as att
from smoother import dynamics as dyn

# IERS Conventions 2010 (TN 36), table 1.1, GM of the Earth (TT-compatible), m^3/s^2.
MU_IERS_M3_S2 = 3.986004418e14
NT_PER_T = 1.0e9
PROPS = settings(max_examples=50, deadline=None)

# The reference spacecraft of interface.md (diagonal, body = principal axes), kg m^2.
J_REF_DIAG = np.array([0.119, 0.084, 0.050])
# A low orbit (550 km altitude): gravity-gradient torque scale 3μ/r³ |J| ~ 3e-7 N m.
R_LEO_KM = 6378.137 + 550.0

_unit = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False)
quaternions = (
    st.tuples(_unit, _unit, _unit, _unit)
    .filter(lambda c: np.linalg.norm(c) > 0.1)
    .map(lambda c: np.asarray(c) / np.linalg.norm(c))
)
directions = st.tuples(_unit, _unit, _unit).filter(lambda c: np.linalg.norm(c) > 0.1).map(
    lambda c: np.asarray(c) / np.linalg.norm(c))
# Body rates up to ~0.2 rad/s (11 deg/s), the range of a tumbling cubesat.
rates = st.tuples(_unit, _unit, _unit).map(lambda c: 0.2 * np.asarray(c) / np.sqrt(3.0))


@st.composite
def inertias(draw):
    """A physical, full (non-diagonal) SPD inertia: R diag(J1, J2, J3) Rᵀ with the triangle
    inequalities J_i ≤ J_j + J_k of a real mass distribution."""
    j = np.array(draw(st.tuples(*[st.floats(0.02, 0.15)] * 3)))
    # enforce the triangle inequality by shrinking the largest if needed
    i = int(np.argmax(j))
    others = j.sum() - j[i]
    j[i] = min(j[i], 0.98 * others)
    r = Rotation.from_quat(draw(quaternions)).as_matrix()
    return r @ np.diag(j) @ r.T


def skew(v):
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def a_interface(lam):
    """interface.md: A = (q0² − q·q) E + 2 q qᵀ − 2 q0 [q×], scalar last, unit Λ."""
    lam = np.asarray(lam) / np.linalg.norm(lam)
    q, q0 = lam[:3], lam[3]
    return (q0 * q0 - q @ q) * np.eye(3) + 2.0 * np.outer(q, q) - 2.0 * q0 * skew(q)


def gg_torque_classical(q, r_gcrf_km, j):
    """3μ/r³ (r̂ × J r̂), r̂ in body axes, r in metres."""
    r_body_m = a_interface(q) @ np.asarray(r_gcrf_km) * 1e3
    r = np.linalg.norm(r_body_m)
    u = r_body_m / r
    return 3.0 * MU_IERS_M3_S2 / r ** 3 * np.cross(u, j @ u)


# --- Inertia -------------------------------------------------------------------------------


def test_inertia_accepts_diagonal_or_full():
    d = dyn.Inertia(J_REF_DIAG)
    np.testing.assert_array_equal(d.J, np.diag(J_REF_DIAG))
    np.testing.assert_allclose(d.J_inv, np.diag(1.0 / J_REF_DIAG), rtol=1e-14)
    f = dyn.Inertia(np.diag(J_REF_DIAG))
    np.testing.assert_array_equal(f.J, d.J)
    full = np.array([[0.12, 0.01, -0.005], [0.01, 0.09, 0.002], [-0.005, 0.002, 0.06]])
    g = dyn.Inertia(full.tolist())
    assert g.J.shape == (3, 3)
    np.testing.assert_allclose(g.J @ g.J_inv, np.eye(3), atol=1e-12)
    # Both spellings give the same dynamics.
    w, t = np.array([0.03, -0.05, 0.02]), np.array([1e-6, 0.0, -2e-6])
    np.testing.assert_array_equal(dyn.rate_derivative(w, t, d), dyn.rate_derivative(w, t, f))


# --- gravity gradient -----------------------------------------------------------------------


@PROPS
@given(quaternions, directions, inertias())
def test_gravity_gradient_is_classical_formula(q, rhat, j):
    r = R_LEO_KM * rhat
    ref = gg_torque_classical(q, r, j)
    scale = 3.0 * MU_IERS_M3_S2 / (R_LEO_KM * 1e3) ** 3 * np.linalg.norm(j)
    np.testing.assert_allclose(dyn.gravity_gradient_torque(q, r, dyn.Inertia(j)), ref, rtol=0, atol=1e-12 * scale)
    # and the potential is the classical attitude-dependent part 3μ/(2r³) r̂ᵀ J r̂.
    u = a_interface(q) @ rhat
    u_ref = 1.5 * MU_IERS_M3_S2 / (R_LEO_KM * 1e3) ** 3 * u @ j @ u
    assert abs(dyn.gravity_gradient_potential(q, r, dyn.Inertia(j)) - u_ref) < 1e-12 * scale


def test_gravity_gradient_hand_case():
    # Reference spacecraft with the local vertical at 45° between body x and z:
    # r̂ × J r̂ = (0, (Jx − Jz)/2, 0), so τ_y = 3μ/r³ (0.119 − 0.050)/2.
    rhat_body = np.array([1.0, 0.0, 1.0]) / np.sqrt(2.0)
    tau = dyn.gravity_gradient_torque(np.array([0.0, 0.0, 0.0, 1.0]), R_LEO_KM * rhat_body, dyn.Inertia(J_REF_DIAG))
    expected_y = 3.0 * MU_IERS_M3_S2 / (R_LEO_KM * 1e3) ** 3 * (0.119 - 0.050) / 2.0
    assert 1.2e-7 < expected_y < 1.3e-7  # 3μ/r³ = 3.6e-6 s⁻² at 550 km, times 0.0345 kg m²
    np.testing.assert_allclose(tau, [0.0, expected_y, 0.0], rtol=1e-12, atol=1e-22)


@PROPS
@given(quaternions, directions, inertias())
def test_gravity_gradient_torque_is_minus_gradient_of_potential(q, rhat, j):
    # Sign, derived: a body rotation by δθ (body axes) is q' = q(δθ) ⊗ q, so
    # A' = exp(−[δθ×]) A and r̂_b' = r̂_b − δθ × r̂_b = r̂_b + r̂_b × δθ.  With U = 3μ/(2r³) r̂ᵀJr̂,
    # dU = 3μ/r³ (J r̂)·(r̂ × δθ) = 3μ/r³ δθ·(J r̂ × r̂) = −τ·δθ, i.e. τ = −∂U/∂δθ:
    # the torque does work τ·δθ = −dU, as a conservative torque must.
    inertia = dyn.Inertia(j)
    r = R_LEO_KM * rhat
    h = 1e-4  # rad; U is smooth on the scale of 1 rad, so the O(h²) truncation is ~1e-8 relative
    grad = np.empty(3)
    for i in range(3):
        e = np.zeros(3)
        e[i] = h
        up = dyn.gravity_gradient_potential(att.multiply(att.from_rotvec(e), q), r, inertia)
        um = dyn.gravity_gradient_potential(att.multiply(att.from_rotvec(-e), q), r, inertia)
        grad[i] = (up - um) / (2.0 * h)
    scale = 3.0 * MU_IERS_M3_S2 / (R_LEO_KM * 1e3) ** 3 * np.linalg.norm(j)
    np.testing.assert_allclose(dyn.gravity_gradient_torque(q, r, inertia), -grad, rtol=0, atol=1e-6 * scale)


@PROPS
@given(quaternions, inertias(), st.integers(0, 2), st.sampled_from([-1.0, 1.0]))
def test_gravity_gradient_vanishes_along_principal_axis(q, j, k, sign):
    # r̂ along a principal axis: J r̂ ∥ r̂, so r̂ × J r̂ = 0 (an equilibrium of the torque).
    _, vecs = np.linalg.eigh(j)
    r_gcrf = a_interface(q).T @ (sign * R_LEO_KM * vecs[:, k])
    scale = 3.0 * MU_IERS_M3_S2 / (R_LEO_KM * 1e3) ** 3 * np.linalg.norm(j)
    np.testing.assert_allclose(dyn.gravity_gradient_torque(q, r_gcrf, dyn.Inertia(j)), 0.0, atol=1e-12 * scale)


# --- magnetic torque -------------------------------------------------------------------------


def test_magnetic_torque_hand_case():
    # m = ẑ 1 A m², B = x̂ 1e4 nT = 1e-5 T: m × B = ẑ × x̂ 1e-5 = ŷ 1e-5 N m.
    np.testing.assert_allclose(dyn.magnetic_torque(np.array([0.0, 0.0, 1.0]), np.array([1e4, 0.0, 0.0])),
                               [0.0, 1e-5, 0.0], rtol=0, atol=1e-20)


@PROPS
@given(st.tuples(*[st.floats(-1.0, 1.0)] * 3), st.tuples(*[st.floats(-6e4, 6e4)] * 3))
def test_magnetic_torque_is_m_cross_b_in_tesla(m, b):
    m, b = np.array(m), np.array(b)
    np.testing.assert_allclose(dyn.magnetic_torque(m, b), np.cross(m, b / NT_PER_T), rtol=0, atol=1e-18)


# --- Euler's equations -----------------------------------------------------------------------


@PROPS
@given(inertias(), rates, st.tuples(*[st.floats(-1e-5, 1e-5)] * 3))
def test_rate_derivative_satisfies_euler_equations(j, w, t):
    t = np.array(t)
    wdot = dyn.rate_derivative(w, t, dyn.Inertia(j))
    # J ω' + ω × Jω = T, residual relative to the size of the terms (|T| and |J| |ω|², not
    # |ω × Jω|, which can cancel to nothing while its rounding does not).
    scale = np.linalg.norm(t) + np.linalg.norm(j) * (w @ w) + 1e-30
    np.testing.assert_allclose(j @ wdot + np.cross(w, j @ w), t, rtol=0, atol=1e-12 * scale)


@PROPS
@given(inertias(), st.integers(0, 2), st.floats(-0.3, 0.3))
def test_torque_free_spin_about_principal_axis_is_equilibrium(j, k, s):
    _, vecs = np.linalg.eigh(j)
    w = s * vecs[:, k]
    wdot = dyn.rate_derivative(w, np.zeros(3), dyn.Inertia(j))
    # ω × Jω = s² λ v × v = 0, up to rounding of |ω|² |J| / min J.
    np.testing.assert_allclose(wdot, 0.0, atol=1e-12 * (s * s + 1e-30) * np.linalg.norm(j) / np.linalg.eigvalsh(j)[0])


def test_torque_free_spin_about_reference_axes_is_equilibrium():
    for k in range(3):
        w = np.zeros(3)
        w[k] = 0.1
        np.testing.assert_array_equal(dyn.rate_derivative(w, np.zeros(3), dyn.Inertia(J_REF_DIAG)), 0.0)


def test_torque_free_rk4_conserves_energy_and_momentum():
    # Torque free: zero field (no m × B) and a position 1e12 km away, where the gravity-gradient
    # torque 3μ/r³|J| ~ 1e-31 N m is nil.  Eight random bodies (full inertia), |ω| = 0.02 rad/s
    # (1.1 deg/s), 1 h in 1 s steps.  RK4's energy error grows like (ω dt)⁴ ω T; measured
    # ~7e-7 at |ω| = 0.1, so ~2e-10 here: 1e-9 relative leaves margin and still fails for a
    # first- or second-order scheme, or any spurious torque.
    rng = np.random.default_rng(20240222)
    rot = Rotation.random(random_state=rng).as_matrix()
    inertia = dyn.Inertia(rot @ np.diag(J_REF_DIAG) @ rot.T)
    n = 8
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w = rng.normal(size=(n, 3))
    w *= 0.02 / np.linalg.norm(w, axis=1, keepdims=True)
    x = np.concatenate([q, w], axis=1)
    zero = np.zeros((n, 3))
    far = np.broadcast_to([1e12, 0.0, 0.0], (n, 3))
    e0 = dyn.energy_J(x, inertia)
    h0 = dyn.angular_momentum_gcrf(x, inertia)
    # Independent checks of the diagnostics themselves.
    np.testing.assert_allclose(e0, 0.5 * np.einsum("ni,ij,nj->n", w, inertia.J, w), rtol=1e-14)
    np.testing.assert_allclose(h0[0], a_interface(q[0]).T @ inertia.J @ w[0], rtol=1e-13)
    hb0 = np.linalg.norm(np.einsum("ij,nj->ni", inertia.J, w), axis=1)
    for _ in range(3600):
        x = dyn.rk4_step(x, 1.0, zero, zero, zero, far, far, zero, inertia)
    assert np.max(np.abs(dyn.energy_J(x, inertia) / e0 - 1.0)) < 1e-9
    hb = np.linalg.norm(np.einsum("ij,nj->ni", inertia.J, x[:, 4:]), axis=1)
    assert np.max(np.abs(hb / hb0 - 1.0)) < 1e-9  # |H| in body axes
    # Inertial momentum constant: its direction too, which tests the kinematics as well.  This
    # one also carries RK4's attitude (phase) error, measured up to 2.6e-9 here, hence 1e-8;
    # a sign error in the kinematics or a missing A would give O(1).
    dh = np.linalg.norm(dyn.angular_momentum_gcrf(x, inertia) - h0, axis=1) / np.linalg.norm(h0, axis=1)
    assert np.max(dh) < 1e-8
    # The tumble really happened (not a trivial equilibrium): ω moved in body axes.
    assert np.min(np.linalg.norm(x[:, 4:] - w, axis=1)) > 1e-4


# --- the state equation as a whole ----------------------------------------------------------


def _random_inputs(rng, n=None):
    shape = () if n is None else (n,)
    q = rng.normal(size=shape + (4,))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    w = rng.uniform(-0.1, 0.1, size=shape + (3,))
    x = np.concatenate([q, w], axis=-1)
    m = rng.uniform(-0.05, 0.05, size=shape + (3,))
    b = rng.uniform(-4e4, 4e4, size=shape + (3,))
    rhat = rng.normal(size=shape + (3,))
    r = R_LEO_KM * rhat / np.linalg.norm(rhat, axis=-1, keepdims=True)
    tau = rng.uniform(-1e-7, 1e-7, size=shape + (3,))
    return x, m, b, r, tau


def test_state_derivative_is_the_physics():
    # x' = (½[ω;0]⊗Λ, J⁻¹(m × A B + T_gg + τ − ω × Jω)), written out here independently.
    rng = np.random.default_rng(1)
    rot = Rotation.random(random_state=rng).as_matrix()
    j = rot @ np.diag(J_REF_DIAG) @ rot.T
    inertia = dyn.Inertia(j)
    for _ in range(10):
        x, m, b, r, tau = _random_inputs(rng)
        q, w = x[:4], x[4:]
        torque = np.cross(m, a_interface(q) @ b / NT_PER_T) + gg_torque_classical(q, r, j) + tau
        wdot = np.linalg.solve(j, torque - np.cross(w, j @ w))
        qdot = 0.5 * np.r_[q[3] * w - np.cross(w, q[:3]), -w @ q[:3]]
        xd = dyn.state_derivative(x, m, b, r, tau, inertia)
        np.testing.assert_allclose(xd[:4], qdot, rtol=0, atol=1e-15)
        np.testing.assert_allclose(xd[4:], wdot, rtol=1e-10, atol=1e-15)


def test_state_derivative_batches():
    rng = np.random.default_rng(2)
    inertia = dyn.Inertia(J_REF_DIAG)
    args = _random_inputs(rng, 5)
    batch = dyn.state_derivative(*args, inertia)
    assert batch.shape == (5, 7)
    for i in range(5):
        np.testing.assert_allclose(batch[i], dyn.state_derivative(*[a[i] for a in args], inertia), rtol=1e-14, atol=1e-20)


@pytest.fixture(scope="module")
def full_model():
    rot = Rotation.from_rotvec([0.3, -0.7, 0.2]).as_matrix()
    inertia = dyn.Inertia(rot @ np.diag(J_REF_DIAG) @ rot.T)
    return inertia, dyn.casadi_model(inertia)


def test_casadi_rhs_and_step_match_numpy(full_model):
    inertia, model = full_model
    rng = np.random.default_rng(3)
    for _ in range(10):
        x, m, b0, r0, tau = _random_inputs(rng)
        _, _, b1, r1, _ = _random_inputs(rng)
        xd = dyn.state_derivative(x, m, b0, r0, tau, inertia)
        np.testing.assert_allclose(np.asarray(model.rhs(x, m, b0, r0, tau)).ravel(), xd, rtol=1e-12, atol=1e-18)
        dt = 10.0
        xn = dyn.rk4_step(x, dt, m, b0, b1, r0, r1, tau, inertia)
        np.testing.assert_allclose(np.asarray(model.step(x, dt, m, b0, b1, r0, r1, tau)).ravel(), xn,
                                   rtol=1e-12, atol=1e-15)


def test_casadi_jacobian_matches_finite_differences(full_model):
    # The EKF and the NLP use CasADi's exact Jacobian; check it against central differences of
    # the numpy state_derivative.  Step h = 1e-6 (q ~ 1, ω ~ 0.1 rad/s): truncation ~h² |f'''|,
    # rounding ~eps |f| / h ~ 2e-10; tolerance 1e-8 absolute + 1e-6 relative.
    import casadi as ca

    inertia, model = full_model
    xs = ca.SX.sym("x", 7)
    rng = np.random.default_rng(4)
    x, m, b, r, tau = _random_inputs(rng)
    jac_fn = ca.Function("rhs_jacobian", [xs], [ca.jacobian(model.rhs(xs, m, b, r, tau), xs)])
    jac = np.asarray(jac_fn(x))
    h = 1e-6
    fd = np.empty((7, 7))
    for i in range(7):
        e = np.zeros(7)
        e[i] = h
        fd[:, i] = (dyn.state_derivative(x + e, m, b, r, tau, inertia)
                    - dyn.state_derivative(x - e, m, b, r, tau, inertia)) / (2.0 * h)
    np.testing.assert_allclose(jac, fd, rtol=1e-6, atol=1e-8)
    # q̇ is ½ Ω(ω) Λ, so its ω-block is exact: ∂q̇/∂ω = ½ Ξ(Λ); a non-trivial block.
    assert np.linalg.norm(jac[:4, 4:]) > 0.1


def test_rk4_step_is_fourth_order_against_dop853():
    # One step, field and position linear over the step (as the docstring says), against
    # scipy's DOP853 at rtol 1e-13 on the same time-varying inputs.  The local error of RK4
    # is O(dt⁵): halving dt divides it by ~32.
    rng = np.random.default_rng(5)
    inertia = dyn.Inertia(J_REF_DIAG)
    x0, m, b0, r0, tau = _random_inputs(rng)
    x0[4:] = [0.3, -0.2, 0.25]  # a fast tumble, so the error is well above rounding
    m = np.array([0.5, -0.3, 0.4])  # a strong dipole, so the magnetic torque matters
    b1 = b0 + np.array([3e3, -2e3, 1e3])
    r1 = r0 + np.array([50.0, -30.0, 40.0])

    def errors(dt):
        def f(t, x):
            s = t / dt
            return dyn.state_derivative(x, m, b0 + s * (b1 - b0), r0 + s * (r1 - r0), tau, inertia)

        ref = solve_ivp(f, (0.0, dt), x0, method="DOP853", rtol=1e-13, atol=1e-15).y[:, -1]
        return np.linalg.norm(dyn.rk4_step(x0, dt, m, b0, b1, r0, r1, tau, inertia) - ref)

    e1, e2 = errors(2.0), errors(1.0)
    assert e1 > 1e-11  # measurable
    assert 20.0 < e1 / e2 < 45.0


# --- the reading model ----------------------------------------------------------------------


@PROPS
@given(quaternions, st.tuples(*[st.floats(-6e4, 6e4)] * 3), st.integers(0, 2), st.floats(0.01, 0.1),
       st.tuples(*[st.floats(-2e3, 2e3)] * 3))
def test_reading_is_interface_formula(q, b, axis, k, bias):
    # interface.md: y = k ((A(Λ) B_gcrf)[axis] + ΔB[axis]), written out with the hand A.
    b, bias = np.array(b), np.array(bias)
    onehot = np.eye(3)[axis]
    expected = k * ((a_interface(q) @ b)[axis] + bias[axis])
    y = dyn.reading(q, b, onehot, k, bias)
    assert abs(y - expected) < 1e-12 * k * (np.linalg.norm(b) + np.linalg.norm(bias) + 1.0)


def test_reading_batches_and_casadi_matches(full_model):
    _, model = full_model
    rng = np.random.default_rng(6)
    n = 12
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    b = rng.uniform(-4e4, 4e4, size=(n, 3))
    onehot = np.eye(3)[rng.integers(0, 3, size=n)]
    bias = np.array([120.0, -340.0, 55.0])
    k = 0.0431  # the seed's published scale, sensor units per nT (interface.md)
    y = dyn.reading(q, b, onehot, k, bias)
    assert y.shape == (n,)
    for i in range(n):
        axis = int(np.argmax(onehot[i]))
        assert abs(y[i] - k * ((a_interface(q[i]) @ b[i])[axis] + bias[axis])) < 1e-9
        y_ca = float(model.reading(q[i], b[i], onehot[i], k, bias))
        assert abs(y_ca - y[i]) < 1e-9
