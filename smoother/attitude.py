"""Attitude math in the one convention of interface.md; this module owns it.

Conventions (written here once; every other module points here):

- A quaternion is scalar last, ``Λ = (q1, q2, q3, q0)``, unit norm.
- ``A(Λ)`` maps GCRF components into body components, ``v_body = A(Λ) v_gcrf``,
  ``A = (q0² − q·q) E + 2 q qᵀ − 2 q0 [q×]``.  Numerically Λ is the same four
  numbers as scipy's ``Rotation.from_quat`` (x, y, z, w) of the rotation that
  carries body vectors into GCRF, so ``A(Λ) = Rotation.from_quat(Λ).as_matrix().T``.
- The product ``p ⊗ q`` composes so that ``A(p ⊗ q) = A(p) A(q)`` (Shuster's
  convention, as in Markley & Crassidis 2014, eq. 2.82a).
- Kinematics with ``ω`` the body rate relative to GCRF in body axes:
  ``Λ' = ½ [ω; 0] ⊗ Λ``, equivalent to ``A' = −[ω×] A``.
- A rotation vector ``θ`` (rad) gives ``Λ = (sin(|θ|/2) θ̂, cos(|θ|/2))``, whose
  ``A = exp(−[θ×])``.  Small attitude errors are ``δΛ = Λ_est ⊗ Λ_true⁻¹ ≈ (θ/2, 1)``.

Every function here runs on numpy arrays (components on the last axis, any
leading batch shape) and on CasADi column vectors (SX/MX/DM), so the simulator,
the EKF's Jacobians, the seed and the NLP all use the same code.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
from scipy.spatial.transform import Rotation

_CASADI = (ca.SX, ca.MX, ca.DM)


def is_symbolic(x) -> bool:
    """True for CasADi objects (SX, MX, DM), false for numpy arrays and scalars."""
    return isinstance(x, _CASADI)


def split(x, n: int):
    """Components of a vector: ``x[..., i]`` for numpy, ``x[i]`` for CasADi."""
    if is_symbolic(x):
        return [x[i] for i in range(n)]
    x = np.asarray(x)
    return [x[..., i] for i in range(n)]


def join(comps, like=None):
    """Inverse of `split`: a CasADi column (if any part is symbolic) or a numpy array."""
    if any(is_symbolic(c) for c in comps):
        return ca.vertcat(*comps)
    return np.stack(np.broadcast_arrays(*[np.asarray(c, dtype=float) for c in comps]), axis=-1)


def cross(a, b):
    """Cross product of two 3-vectors (component lists), as a component list."""
    a1, a2, a3 = a
    b1, b2, b3 = b
    return [a2 * b3 - a3 * b2, a3 * b1 - a1 * b3, a1 * b2 - a2 * b1]


def dot(a, b):
    """Dot product of two component lists."""
    return sum(x * y for x, y in zip(a, b))


def _sqrt(x):
    return ca.sqrt(x) if is_symbolic(x) else np.sqrt(x)


def normalize(q):
    """Unit quaternion (or vector) along ``q``."""
    c = split(q, 4)
    n = _sqrt(dot(c, c))
    return join([x / n for x in c])


def multiply(p, q):
    """Quaternion product ``p ⊗ q`` with ``A(p ⊗ q) = A(p) A(q)``; shapes (..., 4)."""
    p1, p2, p3, p0 = split(p, 4)
    q1, q2, q3, q0 = split(q, 4)
    pv, qv = [p1, p2, p3], [q1, q2, q3]
    pxq = cross(pv, qv)
    vec = [p0 * qv[i] + q0 * pv[i] - pxq[i] for i in range(3)]
    return join(vec + [p0 * q0 - dot(pv, qv)])


def conjugate(q):
    """Inverse of a unit quaternion: ``(−q, q0)``."""
    q1, q2, q3, q0 = split(q, 4)
    return join([-q1, -q2, -q3, q0])


def rotate(q, v_gcrf):
    """``A(q) v``: GCRF components of ``v`` into body components; q need not be unit.

    Shapes: q (..., 4), v (..., 3) broadcast; returns (..., 3).  The quaternion
    is normalised inside, so that an NLP node that drifts off the unit sphere
    still gives a rotation (see docs/design on the quaternion norm).
    """
    q1, q2, q3, q0 = split(q, 4)
    v = split(v_gcrf, 3)
    qv = [q1, q2, q3]
    n2 = q0 * q0 + dot(qv, qv)
    qdv = dot(qv, v)
    qxv = cross(qv, v)
    s = q0 * q0 - dot(qv, qv)
    return join([(s * v[i] + 2.0 * qv[i] * qdv - 2.0 * q0 * qxv[i]) / n2 for i in range(3)])


def rotate_inverse(q, v_body):
    """``A(q)ᵀ v``: body components of ``v`` into GCRF components."""
    return rotate(conjugate(q), v_body)


def attitude_matrix(q) -> np.ndarray:
    """``A(q)``, shape (..., 3, 3), for numpy inputs (unit q assumed)."""
    q = np.asarray(q, dtype=float)
    eye = np.broadcast_to(np.eye(3), q.shape[:-1] + (3, 3))
    cols = [rotate(q, eye[..., :, j]) for j in range(3)]
    return np.stack(cols, axis=-1)


def derivative(q, omega_body_rad_s):
    """Kinematics ``Λ' = ½ [ω; 0] ⊗ Λ``; q (..., 4), ω (..., 3) rad/s -> (..., 4) per second."""
    q1, q2, q3, q0 = split(q, 4)
    w = split(omega_body_rad_s, 3)
    qv = [q1, q2, q3]
    wxq = cross(w, qv)
    vec = [0.5 * (q0 * w[i] - wxq[i]) for i in range(3)]
    return join(vec + [-0.5 * dot(w, qv)])


def from_rotvec(theta_rad):
    """Quaternion of a rotation vector (rad), shape (..., 3) -> (..., 4); numpy only."""
    return Rotation.from_rotvec(np.asarray(theta_rad, dtype=float)).as_quat()


def to_rotvec(q) -> np.ndarray:
    """Rotation vector (rad) of a quaternion, the inverse of `from_rotvec`; numpy only."""
    return Rotation.from_quat(np.asarray(q, dtype=float)).as_rotvec()


def to_scipy(q_body_from_gcrf) -> Rotation:
    """The scipy Rotation whose matrix is ``A(q)``: ``R.apply(v_gcrf) == v_body``."""
    return Rotation.from_quat(np.asarray(q_body_from_gcrf, dtype=float)).inv()


def from_scipy(r_body_from_gcrf: Rotation) -> np.ndarray:
    """Inverse of `to_scipy`: the quaternion (scalar last) of a body-from-GCRF Rotation."""
    return r_body_from_gcrf.inv().as_quat()


def error_angle_rad(q_est, q_true) -> np.ndarray:
    """Angle (rad) of the rotation between two attitudes, insensitive to the sign of q."""
    d = np.asarray(multiply(q_est, conjugate(q_true)))
    vec = np.linalg.norm(d[..., :3], axis=-1)
    return 2.0 * np.arctan2(vec, np.abs(d[..., 3]))


def error_rotvec(q_est, q_true) -> np.ndarray:
    """Small-angle error vector θ (rad) with ``q_est = q(θ) ⊗ q_true``; shape (..., 3)."""
    d = np.asarray(multiply(q_est, conjugate(q_true)))
    d = d * np.where(d[..., 3:4] < 0, -1.0, 1.0)
    return to_rotvec(d)


def continuous_sign(q) -> np.ndarray:
    """Flip signs along a quaternion time series (N, 4) so consecutive samples stay close."""
    q = np.array(q, dtype=float)
    flips = np.sign(np.sum(q[1:] * q[:-1], axis=-1))
    flips[flips == 0] = 1.0
    q[1:] *= np.cumprod(flips)[:, None]
    return q
