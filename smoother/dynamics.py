"""Rigid-body attitude dynamics, written once for numpy and CasADi.

    J ω' + ω × Jω = m × B + T_gg + T_dist,       Λ' = ½ [ω; 0] ⊗ Λ

State ``x = (q1, q2, q3, q0, ωx, ωy, ωz)``: the quaternion of `attitude` (scalar
last, body from GCRF) and the body rate relative to GCRF in body axes, rad/s.
Inputs at an instant: the residual dipole ``m`` (A·m², body), the field
``B`` (nT, GCRF), the position ``r`` (km, GCRF) and a disturbance torque
(N·m, body).  Torques:

- magnetic ``m × B`` with B in tesla;
- gravity gradient ``3 μ / |r|³ · r̂_b × J r̂_b`` (point-mass Earth; J2 and the
  spacecraft's finite size neglected: both below 1e-3 of the term at 550 km).

Aerodynamic and solar-pressure torques are not modelled; they enter as the
disturbance torque (a random process in the simulator, a per-interval process
noise in the smoother).  The inertia tensor is a constant numeric 3x3 in body
axes, so its entries are folded into the expressions.

Every function accepts numpy arrays (components on the last axis, any batch
shape) or CasADi column vectors; `casadi_functions` wraps them as CasADi
``Function`` objects for the NLP and the EKF's Jacobians.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from . import attitude as att
from .constants import MU_EARTH_M3_S2, NT_PER_T

N_STATE = 7


def _matvec(m: np.ndarray, v):
    """Numeric 3x3 matrix times a component list, skipping zero entries."""
    out = []
    for i in range(3):
        terms = [m[i, j] * v[j] for j in range(3) if m[i, j] != 0.0]
        out.append(sum(terms[1:], terms[0]) if terms else 0.0 * v[0])
    return out


@dataclass(frozen=True)
class Inertia:
    """Inertia tensor ``J`` (kg·m², body axes) and its inverse."""

    J: np.ndarray

    def __post_init__(self):
        J = np.asarray(self.J, dtype=float)
        if J.shape == (3,):
            J = np.diag(J)
        object.__setattr__(self, "J", J)
        object.__setattr__(self, "J_inv", np.linalg.inv(J))


def gravity_gradient_torque(q, r_gcrf_km, inertia: Inertia):
    """Gravity-gradient torque (N·m, body) at attitude q and position r (km, GCRF)."""
    r_body = att.split(att.rotate(q, r_gcrf_km), 3)
    r2 = att.dot(r_body, r_body)
    r_m = r2 ** 0.5
    u = [c / r_m for c in r_body]
    coef = 3.0 * MU_EARTH_M3_S2 / (r_m * 1e3) ** 3
    t = att.cross(u, _matvec(inertia.J, u))
    return att.join([coef * c for c in t])


def gravity_gradient_potential(q, r_gcrf_km, inertia: Inertia):
    """Attitude-dependent part of the gravity-gradient potential (J), for tests: ``3μ/(2r³) r̂ᵀ J r̂``."""
    r_body = att.split(att.rotate(q, r_gcrf_km), 3)
    r_m = att.dot(r_body, r_body) ** 0.5
    u = [c / r_m for c in r_body]
    return 1.5 * MU_EARTH_M3_S2 / (r_m * 1e3) ** 3 * att.dot(u, _matvec(inertia.J, u))


def magnetic_torque(m_body_Am2, b_body_nT):
    """``m × B`` (N·m) for a dipole (A·m²) and a field (nT), both in body axes."""
    t = att.cross(att.split(m_body_Am2, 3), att.split(b_body_nT, 3))
    return att.join([c / NT_PER_T for c in t])


def rate_derivative(omega_body_rad_s, torque_body_Nm, inertia: Inertia):
    """Euler's equations: ``ω' = J⁻¹ (T − ω × Jω)`` (rad/s²)."""
    w = att.split(omega_body_rad_s, 3)
    t = att.split(torque_body_Nm, 3)
    wxJw = att.cross(w, _matvec(inertia.J, w))
    return att.join(_matvec(inertia.J_inv, [t[i] - wxJw[i] for i in range(3)]))


def state_derivative(x, m_body_Am2, b_gcrf_nT, r_gcrf_km, tau_body_Nm, inertia: Inertia):
    """``x'`` of the state x (..., 7) under the dipole, field, position and disturbance."""
    c = att.split(x, N_STATE)
    q = att.join(c[:4])
    w = att.join(c[4:])
    b_body = att.rotate(q, b_gcrf_nT)
    torque = [
        a + b + d
        for a, b, d in zip(
            att.split(magnetic_torque(m_body_Am2, b_body), 3),
            att.split(gravity_gradient_torque(q, r_gcrf_km, inertia), 3),
            att.split(tau_body_Nm, 3),
        )
    ]
    return att.join(att.split(att.derivative(q, w), 4) + att.split(rate_derivative(w, att.join(torque), inertia), 3))


def rk4_step(x, dt_s, m_body_Am2, b0_gcrf_nT, b1_gcrf_nT, r0_gcrf_km, r1_gcrf_km, tau_body_Nm, inertia: Inertia,
             k1=None, extra_dipole=None):
    """One classic Runge-Kutta step of length dt with field and position linear over the step.

    The dipole and disturbance torque are held constant over the step, apart
    from ``extra_dipole(x, s)`` (A·m², body), a dipole that depends on the
    state and on the fraction s of the step, evaluated at every stage (the
    smoother's sunlit faces, whose illumination changes through a penumbra).
    Works on batches (numpy) and symbols (CasADi) alike.  ``k1``: the
    derivative at ``x`` if the caller already has it (the smoother's Hermite
    interpolation to the readings uses it too).
    """
    bm = 0.5 * (b0_gcrf_nT + b1_gcrf_nT)
    rm = 0.5 * (r0_gcrf_km + r1_gcrf_km)

    def f(xx, b, r, s):
        m = m_body_Am2 if extra_dipole is None else m_body_Am2 + extra_dipole(xx, s)
        return state_derivative(xx, m, b, r, tau_body_Nm, inertia)

    if k1 is None:
        k1 = f(x, b0_gcrf_nT, r0_gcrf_km, 0.0)
    k2 = f(x + 0.5 * dt_s * k1, bm, rm, 0.5)
    k3 = f(x + 0.5 * dt_s * k2, bm, rm, 0.5)
    k4 = f(x + dt_s * k3, b1_gcrf_nT, r1_gcrf_km, 1.0)
    return x + dt_s / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def reading(q, b_gcrf_nT, axis_onehot, k, bias_body_nT):
    """Modelled reading ``k · ((A(q) B)[axis] + ΔB[axis])`` (sensor units).

    ``axis_onehot`` (..., 3) selects the sampled component, so the same
    expression serves one reading and a batch of readings.
    """
    b_body = att.split(att.rotate(q, b_gcrf_nT), 3)
    sel = att.split(axis_onehot, 3)
    bias = att.split(bias_body_nT, 3)
    return k * sum(sel[i] * (b_body[i] + bias[i]) for i in range(3))


def hermite_basis(s):
    """The cubic-Hermite basis (h00, h10, h01, h11) at fractions ``s`` of a step.

    ``x(s) = h00 x0 + h10 h x0' + h01 x1 + h11 h x1'`` on a step of length h,
    exact for cubics; its error on a rotation of angle φ per step is about
    φ⁴/384 (the seed's propagation and the smoother read the readings' states
    off their integrator steps with it).
    """
    s2 = s * s
    s3 = s2 * s
    return 2 * s3 - 3 * s2 + 1, s3 - 2 * s2 + s, -2 * s3 + 3 * s2, s3 - s2


def unit_normals(normals) -> np.ndarray:
    """Face normals (F, 3) scaled to unit length; ValueError when there are none or one is zero."""
    nrm = np.asarray(normals, dtype=float).reshape(-1, 3)
    lengths = np.linalg.norm(nrm, axis=1, keepdims=True)
    if len(nrm) == 0 or np.any(lengths == 0):
        raise ValueError(f"expected non-zero panel normals, got {normals!r}")
    return nrm / lengths


#: Width of the terminator in `panel_cosines`' smooth positive part (a cosine; ~0.6 deg of incidence).
PANEL_TERMINATOR_WIDTH = 0.01


def panel_cosines(q, sun_gcrf, lit, normals) -> list:
    """Illuminated cosine of each face, ``max(0, n_f · A(q) s) lit`` (F entries), numpy or CasADi.

    ``normals`` (F, 3) numeric unit normals, body axes.  The positive part is
    smoothed over the terminator, ``(c + sqrt(c² + ε²)) / 2`` with ε =
    `PANEL_TERMINATOR_WIDTH` (at most ε/2 from ``max(0, c)``, at grazing
    incidence, where cells give next to nothing anyway): with the faces'
    dipole evaluated inside the smoother's RK4 stages, the kink of ``max``
    tripled IPOPT's iterations (docs/design/smoother.md).
    """
    s_body = att.split(att.rotate(q, sun_gcrf), 3)
    symbolic = att.is_symbolic(s_body[0])
    root = ca.sqrt if symbolic else np.sqrt
    eps2 = PANEL_TERMINATOR_WIDTH ** 2
    out = []
    for nf in normals:
        c = sum(float(nf[i]) * s_body[i] for i in range(3))
        out.append(0.5 * (c + root(c * c + eps2)) * lit)
    return out


def panel_dipole(q, sun_gcrf, lit, panels, normals):
    """Dipole (A m^2, body) of the sunlit faces: ``Σ_f d_f max(0, n_f · A(q) s) lit``.

    ``panels`` the face dipoles stacked (..., 3F), ``normals`` (F, 3) numeric unit
    normals, body axes; numpy (batch on the last axis) or CasADi (`panel_cosines`).
    """
    if len(normals) == 0:
        raise ValueError("expected at least one face normal")
    cosines = panel_cosines(q, sun_gcrf, lit, normals)
    pan = att.split(panels, 3 * len(normals))
    out = [pan[i] * cosines[0] for i in range(3)]
    for f, c in enumerate(cosines[1:], start=1):
        out = [out[i] + pan[3 * f + i] * c for i in range(3)]
    return att.join(out) if att.is_symbolic(cosines[0]) else np.stack(out, axis=-1)


def energy_J(x, inertia: Inertia):
    """Rotational kinetic energy ``½ ωᵀ J ω`` (J) of states x (..., 7), numpy."""
    w = np.asarray(x)[..., 4:]
    return 0.5 * np.einsum("...i,ij,...j->...", w, inertia.J, w)


def angular_momentum_gcrf(x, inertia: Inertia):
    """Angular momentum ``A(q)ᵀ J ω`` (N·m·s, GCRF) of states x (..., 7), numpy."""
    x = np.asarray(x)
    h_body = np.einsum("ij,...j->...i", inertia.J, x[..., 4:])
    return att.rotate_inverse(x[..., :4], h_body)


@dataclass(frozen=True)
class CasadiModel:
    """The dynamics and the reading model as CasADi ``Function`` objects (SX inside).

    - ``rhs(x, m, b, r, tau) -> x'``
    - ``step(x, dt, m, b0, b1, r0, r1, tau) -> x_next`` (one RK4 step)
    - ``reading(q, b, axis_onehot, k, bias) -> y``
    """

    rhs: ca.Function
    step: ca.Function
    reading: ca.Function


def casadi_model(inertia: Inertia) -> CasadiModel:
    """Build the CasADi functions of the model for one inertia tensor."""
    x = ca.SX.sym("x", N_STATE)
    m = ca.SX.sym("m_body_Am2", 3)
    b0 = ca.SX.sym("b0_gcrf_nT", 3)
    b1 = ca.SX.sym("b1_gcrf_nT", 3)
    r0 = ca.SX.sym("r0_gcrf_km", 3)
    r1 = ca.SX.sym("r1_gcrf_km", 3)
    tau = ca.SX.sym("tau_body_Nm", 3)
    dt = ca.SX.sym("dt_s")
    rhs = ca.Function("rhs", [x, m, b0, r0, tau], [state_derivative(x, m, b0, r0, tau, inertia)],
                      ["x", "m", "b", "r", "tau"], ["xdot"])
    step = ca.Function("step", [x, dt, m, b0, b1, r0, r1, tau],
                       [rk4_step(x, dt, m, b0, b1, r0, r1, tau, inertia)],
                       ["x", "dt", "m", "b0", "b1", "r0", "r1", "tau"], ["x_next"])
    q = ca.SX.sym("q", 4)
    sel = ca.SX.sym("axis_onehot", 3)
    k = ca.SX.sym("k")
    bias = ca.SX.sym("bias_body_nT", 3)
    rd = ca.Function("reading", [q, b0, sel, k, bias], [reading(q, b0, sel, k, bias)],
                     ["q", "b", "axis_onehot", "k", "bias"], ["y"])
    return CasadiModel(rhs=rhs, step=step, reading=rd)
