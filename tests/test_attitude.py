"""Tests of smoother.attitude: the one quaternion / attitude-matrix convention of interface.md.

Authorities: interface.md's formula for A(Λ) (written out again here, independently of the
module); Shuster's product convention A(p ⊗ q) = A(p) A(q) (Markley & Crassidis 2014,
eq. 2.82a); scipy.spatial.transform.Rotation (scalar-last quaternions, active rotations)
and scipy.linalg.expm for the rotation-vector exponential.  Invariants (orthonormality,
unit norm, sign insensitivity) are property tests drawn with hypothesis.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.linalg import expm
from scipy.spatial.transform import Rotation

from smoother import attitude as att

# All identities below are exact in real arithmetic; the tolerances are a few hundred ulps of
# O(1) quantities (double precision, eps = 2.2e-16), i.e. "equal to rounding".
float_noise = 1e-12
PROPS = settings(max_examples=50, deadline=None)

_unit_interval = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False)


def _normalised(c):
    c = np.asarray(c, dtype=float)
    return c / np.linalg.norm(c)


# Quaternions: 4-vectors drawn in the unit cube, kept away from zero norm, then normalised.
quaternions = (
    st.tuples(_unit_interval, _unit_interval, _unit_interval, _unit_interval)
    .filter(lambda c: np.linalg.norm(c) > 0.1)
    .map(_normalised)
)
vectors = st.tuples(*[st.floats(-10.0, 10.0, allow_nan=False)] * 3).map(np.array)
# Rates up to 1 rad/s (57 deg/s), far above any passive cubesat.
rates = st.tuples(*[_unit_interval] * 3).map(lambda c: np.array(c) / np.sqrt(3.0))
# Rotation vectors strictly inside the ball |θ| < π, where θ <-> rotation is one to one.
rotvecs = (
    st.tuples(*[st.floats(-1.0, 1.0, allow_nan=False)] * 3)
    .filter(lambda c: 1e-6 < np.linalg.norm(c) < 1.0)
    .map(lambda c: 0.99 * np.pi * np.array(c))
)


def skew(v):
    """[v×], the matrix with [v×] w = v × w."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def a_interface(lam):
    """interface.md, written out: A = (q0² − q·q) E + 2 q qᵀ − 2 q0 [q×], Λ = (q1, q2, q3, q0)."""
    q, q0 = np.asarray(lam[:3]), lam[3]
    return (q0 * q0 - q @ q) * np.eye(3) + 2.0 * np.outer(q, q) - 2.0 * q0 * skew(q)


IDENTITY = np.array([0.0, 0.0, 0.0, 1.0])


# --- A(Λ) --------------------------------------------------------------------------------


@PROPS
@given(quaternions)
def test_attitude_matrix_is_interface_formula(q):
    # The convention users rely on (interface.md): A written out by hand here.
    np.testing.assert_allclose(att.attitude_matrix(q), a_interface(q), rtol=0, atol=float_noise)


@PROPS
@given(quaternions)
def test_attitude_matrix_is_proper_orthonormal_and_sign_blind(q):
    a = att.attitude_matrix(q)
    np.testing.assert_allclose(a @ a.T, np.eye(3), rtol=0, atol=float_noise)
    assert abs(np.linalg.det(a) - 1.0) < float_noise  # a rotation, not a reflection
    np.testing.assert_allclose(att.attitude_matrix(-q), a, rtol=0, atol=float_noise)  # Λ and −Λ: same attitude


def test_attitude_matrix_hand_case():
    # 90° about z, scalar last: Λ = (0, 0, sin 45°, cos 45°).  In this convention (A maps GCRF
    # into body, A = exp(−[θ×])) a body turned +90° about z sees GCRF x along body −y.
    q = np.array([0.0, 0.0, np.sqrt(0.5), np.sqrt(0.5)])
    np.testing.assert_allclose(att.rotate(q, [1.0, 0.0, 0.0]), [0.0, -1.0, 0.0], atol=float_noise)
    np.testing.assert_allclose(att.rotate(q, [0.0, 1.0, 0.0]), [1.0, 0.0, 0.0], atol=float_noise)


def test_attitude_matrix_batches():
    # Components on the last axis, leading batch shape kept (module docstring).
    rng = np.random.default_rng(0)
    q = rng.normal(size=(2, 5, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    a = att.attitude_matrix(q)
    assert a.shape == (2, 5, 3, 3)
    for idx in np.ndindex(2, 5):
        np.testing.assert_allclose(a[idx], a_interface(q[idx]), atol=float_noise)


# --- products ----------------------------------------------------------------------------


@PROPS
@given(quaternions, quaternions)
def test_product_composes_attitude_matrices(p, q):
    # Shuster's convention (Markley & Crassidis 2014, eq. 2.82a): A(p ⊗ q) = A(p) A(q).
    np.testing.assert_allclose(a_interface(att.multiply(p, q)), a_interface(p) @ a_interface(q),
                               rtol=0, atol=float_noise)


@PROPS
@given(quaternions, quaternions, quaternions)
def test_product_is_associative(p, q, r):
    np.testing.assert_allclose(att.multiply(att.multiply(p, q), r), att.multiply(p, att.multiply(q, r)),
                               rtol=0, atol=float_noise)


@PROPS
@given(quaternions)
def test_conjugate_is_inverse(q):
    np.testing.assert_allclose(att.multiply(q, att.conjugate(q)), IDENTITY, rtol=0, atol=float_noise)
    np.testing.assert_allclose(att.multiply(att.conjugate(q), q), IDENTITY, rtol=0, atol=float_noise)
    np.testing.assert_allclose(att.multiply(IDENTITY, q), q, rtol=0, atol=float_noise)


@PROPS
@given(quaternions, vectors)
def test_rotate_is_matrix_product_and_conjugate_undoes_it(q, v):
    scale = 1.0 + np.linalg.norm(v)
    np.testing.assert_allclose(att.rotate(q, v), a_interface(q) @ v, rtol=0, atol=scale * float_noise)
    np.testing.assert_allclose(att.rotate_inverse(q, att.rotate(q, v)), v, rtol=0, atol=scale * float_noise)
    np.testing.assert_allclose(att.rotate(att.conjugate(q), att.rotate(q, v)), v, rtol=0, atol=scale * float_noise)
    # A rotation keeps lengths.
    assert abs(np.linalg.norm(att.rotate(q, v)) - np.linalg.norm(v)) < scale * float_noise


@PROPS
@given(quaternions, vectors, st.floats(0.05, 20.0))
def test_rotate_normalises_non_unit_quaternion(q, v, s):
    # rotate() must give a rotation even off the unit sphere (an NLP node's drifting q).
    scale = 1.0 + np.linalg.norm(v)
    np.testing.assert_allclose(att.rotate(s * q, v), a_interface(q) @ v, rtol=0, atol=scale * float_noise)


def test_normalize_gives_unit_norm():
    q = att.normalize(np.array([1.0, 2.0, -2.0, 4.0]))
    np.testing.assert_allclose(q, np.array([1.0, 2.0, -2.0, 4.0]) / 5.0, atol=float_noise)


# --- scipy consistency ------------------------------------------------------------------


@PROPS
@given(quaternions)
def test_matches_scipy_transposed(q):
    # Module docstring: Λ is scipy's (x, y, z, w) of the body -> GCRF rotation, so A = R^T.
    np.testing.assert_allclose(att.attitude_matrix(q), Rotation.from_quat(q).as_matrix().T,
                               rtol=0, atol=float_noise)


@PROPS
@given(quaternions, vectors)
def test_scipy_round_trip(q, v):
    r = att.to_scipy(q)
    scale = 1.0 + np.linalg.norm(v)
    np.testing.assert_allclose(r.apply(v), att.rotate(q, v), rtol=0, atol=scale * float_noise)  # R v_gcrf = v_body
    q2 = att.from_scipy(r)
    # Same attitude (q up to sign), and the round trip returns a unit quaternion.
    np.testing.assert_allclose(abs(q2 @ q), 1.0, rtol=0, atol=float_noise)
    np.testing.assert_allclose(att.attitude_matrix(q2), att.attitude_matrix(q), rtol=0, atol=float_noise)


@PROPS
@given(rotvecs)
def test_rotvec_round_trip_and_exponential(theta):
    q = att.from_rotvec(theta)
    assert abs(np.linalg.norm(q) - 1.0) < float_noise
    # θ -> Λ = (sin(|θ|/2) θ̂, cos(|θ|/2)) (module docstring).
    n = np.linalg.norm(theta)
    np.testing.assert_allclose(q, np.r_[np.sin(n / 2) * theta / n, np.cos(n / 2)], atol=float_noise)
    np.testing.assert_allclose(att.to_rotvec(q), theta, rtol=0, atol=1e-9)
    # A(from_rotvec(θ)) = exp(−[θ×]), with scipy.linalg.expm as the authority.
    np.testing.assert_allclose(a_interface(q), expm(-skew(theta)), rtol=0, atol=1e-11)


# --- kinematics --------------------------------------------------------------------------


@PROPS
@given(quaternions, rates)
def test_derivative_gives_dA_dt_equal_minus_omega_cross_A(q, w):
    # A' = −[ω×] A (module docstring; Markley & Crassidis 2014 eq. 3.21 in this convention),
    # checked by a central finite difference of A along q ± h q̇.  Off the unit sphere the
    # hand formula scales by |q|² = 1 + O(h²), which the central difference cancels to O(h²).
    qdot = att.derivative(q, w)
    h = 1e-5
    fd = (a_interface(q + h * qdot) - a_interface(q - h * qdot)) / (2.0 * h)
    # Truncation ~ h² |ω|³ (third derivative of A), rounding ~ eps / h.
    tol = 10.0 * (h * h * (1.0 + np.linalg.norm(w) ** 3) + 2.2e-16 / h)
    np.testing.assert_allclose(fd, -skew(w) @ a_interface(q), rtol=0, atol=tol)
    # The module's own matrix function along the same path (rotate normalises).
    fd2 = (att.attitude_matrix(q + h * qdot) - att.attitude_matrix(q - h * qdot)) / (2.0 * h)
    np.testing.assert_allclose(fd2, -skew(w) @ a_interface(q), rtol=0, atol=tol)


@PROPS
@given(quaternions, rates)
def test_derivative_is_tangent_to_unit_sphere(q, w):
    # d|q|²/dt = 2 q·q̇ = 0: the kinematics keep the norm to first order.
    assert abs(q @ att.derivative(q, w)) < float_noise
    # and it is ½ [ω; 0] ⊗ Λ (module docstring).
    np.testing.assert_allclose(att.derivative(q, w), 0.5 * att.multiply(np.r_[w, 0.0], q), atol=float_noise)


# --- error metrics -----------------------------------------------------------------------


@PROPS
@given(quaternions, quaternions)
def test_error_angle_symmetric_and_sign_blind(p, q):
    e = att.error_angle_rad(p, q)
    assert 0.0 <= e <= np.pi + float_noise
    assert abs(e - att.error_angle_rad(q, p)) < 1e-9
    assert abs(e - att.error_angle_rad(-p, q)) < 1e-9
    assert att.error_angle_rad(q, q) < 1e-7  # arctan2 of a rounding-level vector part
    assert att.error_angle_rad(q, -q) < 1e-7
    # The angle between attitudes is the angle of A(p) A(q)ᵀ: arccos((tr − 1)/2).
    c = (np.trace(a_interface(p) @ a_interface(q).T) - 1.0) / 2.0
    assert abs(e - np.arccos(np.clip(c, -1.0, 1.0))) < 1e-6  # arccos loses precision near 0, π


@PROPS
@given(quaternions, rotvecs)
def test_error_angle_and_rotvec_recover_theta(q, theta):
    # Module docstring: q_est = q(θ) ⊗ q_true  ⇒  error_rotvec = θ and error_angle = |θ| (|θ| < π).
    q_est = att.multiply(att.from_rotvec(theta), q)
    assert abs(att.error_angle_rad(q_est, q) - np.linalg.norm(theta)) < 1e-9
    np.testing.assert_allclose(att.error_rotvec(q_est, q), theta, rtol=0, atol=1e-9)
    np.testing.assert_allclose(att.error_rotvec(-q_est, q), theta, rtol=0, atol=1e-9)


def test_error_angle_batches():
    rng = np.random.default_rng(1)
    theta = rng.uniform(-1.0, 1.0, size=(6, 3))
    q = rng.normal(size=(6, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    q_est = att.multiply(att.from_rotvec(theta), q)
    np.testing.assert_allclose(att.error_angle_rad(q_est, q), np.linalg.norm(theta, axis=-1), atol=1e-9)
    np.testing.assert_allclose(att.error_rotvec(q_est, q), theta, atol=1e-9)


@PROPS
@given(quaternions, rates, st.lists(st.booleans(), min_size=40, max_size=40))
def test_continuous_sign_removes_flips(q0, w, flips):
    # A smooth series (a slow spin, 0.1 rad a sample at most), with random sign flips.
    n = len(flips)
    series = np.array([att.multiply(att.from_rotvec(0.1 * k * w), q0) for k in range(n)])
    flipped = series * np.where(flips, -1.0, 1.0)[:, None]
    out = att.continuous_sign(flipped)
    # Same attitudes, consecutive samples close, and one global sign relative to the original.
    assert np.all(np.sum(out[1:] * out[:-1], axis=-1) > 0.0)
    sign = np.sign(out[0] @ series[0])
    np.testing.assert_allclose(out, sign * series, rtol=0, atol=float_noise)
    assert np.array_equal(np.asarray(flipped), np.array(series * np.where(flips, -1.0, 1.0)[:, None]))  # input untouched


# --- numpy vs CasADi: the same code runs on symbols ---------------------------------------


def _casadi_fn(name, f, *sizes):
    syms = [ca.SX.sym(f"a{i}", n) for i, n in enumerate(sizes)]
    return ca.Function(name, syms, [f(*syms)])


_MULTIPLY = _casadi_fn("multiply", att.multiply, 4, 4)
_ROTATE = _casadi_fn("rotate", att.rotate, 4, 3)
_ROTATE_INV = _casadi_fn("rotate_inverse", att.rotate_inverse, 4, 3)
_DERIVATIVE = _casadi_fn("derivative", att.derivative, 4, 3)
_NORMALIZE = _casadi_fn("normalize", att.normalize, 4)


@PROPS
@given(quaternions, quaternions, vectors, rates, st.floats(0.5, 2.0))
def test_casadi_matches_numpy(p, q, v, w, s):
    def val(f, *a):
        return np.asarray(f(*a)).ravel()

    scale = 1.0 + np.linalg.norm(v)
    np.testing.assert_allclose(val(_MULTIPLY, p, q), att.multiply(p, q), rtol=0, atol=float_noise)
    np.testing.assert_allclose(val(_ROTATE, s * q, v), att.rotate(s * q, v), rtol=0, atol=scale * float_noise)
    np.testing.assert_allclose(val(_ROTATE_INV, q, v), att.rotate_inverse(q, v), rtol=0, atol=scale * float_noise)
    np.testing.assert_allclose(val(_DERIVATIVE, q, w), att.derivative(q, w), rtol=0, atol=float_noise)
    np.testing.assert_allclose(val(_NORMALIZE, s * q), q, rtol=0, atol=float_noise)


def test_is_symbolic():
    assert att.is_symbolic(ca.SX.sym("x")) and att.is_symbolic(ca.MX.sym("x")) and att.is_symbolic(ca.DM(1.0))
    assert not att.is_symbolic(np.zeros(3)) and not att.is_symbolic(1.0)
