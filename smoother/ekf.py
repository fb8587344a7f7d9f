"""Multiplicative extended Kalman filter and its Rauch-Tung-Striebel smoother.

The published filter (reference/seed-method.md, method 2) in error-state
form.  Conventions: `smoother.attitude` (scalar-last quaternion, body from
GCRF, ``A(p ⊗ q) = A(p) A(q)``); physics: `smoother.dynamics`.

Nominal state (13): ``x = [q (4), ω (3) rad/s, m (3) A·m², ΔB (3) nT]``.
Error state (12): ``δx = [θ (3) rad, δω (3), δm (3), δΔB (3)]`` with the
truth ``q_true = q(θ) ⊗ q`` (so the quaternion stays unit: θ is folded into
q after each update and reset to zero), the rest additive.  The
`Estimate`'s attitude error is ``q_est = q(θ_e) ⊗ q_true``, ``θ_e = −θ``:
same covariance.

Model: ``J ω' + ω × Jω = m × B + T_gg + T_dist``; ``m`` and ``ΔB``
random walks; ``T_dist`` white.  One scalar reading a time,
``y = k ((A(q) B)[axis] + ΔB[axis]) + v``, ``k`` given (calibrated).

The Jacobians are not typed in: the transition ``Φ`` over one step is the
CasADi Jacobian, with respect to the error state at zero, of
``dynamics.rk4_step`` applied to the perturbed state and mapped back to an
error state about the propagated nominal; ``H`` the Jacobian of
``dynamics.reading`` at the perturbed state.  Both are one SX `Function`
each (`ekf_functions`), called once per step / reading.

Process noise over a step ``h`` (densities of `EkfSettings`):
``Q = Γ (σ_τ²/h) Γᵀ + ½ (Φ D Φᵀ + D)``, ``Γ = ∂x_{k+1}/∂τ`` the Jacobian of
the same RK4 step with respect to a torque held over it (a white torque of
density σ_τ has impulse variance σ_τ² h), ``D = diag(0, 0, σ_m² h, σ_b² h)``.

The covariance reset after folding θ into q is taken as the identity
(neglecting ``I − ½[θ×]``, second order in the update).  The RTS pass is in
`rts_smooth`; its treatment of the multiplicative error is described there.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from functools import lru_cache

import casadi as ca
import numpy as np
from scipy.stats import chi2

from . import attitude as att
from . import dynamics as dyn
from .arc import Arc, noise_sigma_from_data
from .calibration import ScaleCalibration, calibrate_scale
from .results import Estimate, ParameterSeries
from .settings import EkfSettings

__all__ = ["run_ekf", "rts_smooth", "ekf_functions", "EkfFunctions", "FilterHistory", "N_ERR",
           "SEED_SIGMA", "BLIND_SIGMA", "GATE_SIGMA", "TUNED_SETTINGS", "calibrate_scale"]

N_NOM = 13
N_ERR = 12
TH, W, M, B = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12)

#: Initial 1-sigma from the DE seed: attitude rad, rate rad/s, dipole A m^2, bias nT.  The seed fits 300 s;
#: a seed off by more than a few degrees is a wrong basin that no filter covariance makes right.
SEED_SIGMA = {"att_rad": 0.1, "rate_rad_s": math.radians(0.1), "dipole_Am2": 0.02, "bias_nT": 300.0}
#: Initial 1-sigma of a blind start (identity, zero rate).  1 rad is as large as a small-angle error state
#: can honestly mean; a true error near 180 deg is outside it, see run_ekf.
BLIND_SIGMA = {"att_rad": 1.0, "rate_rad_s": math.radians(2.0), "dipole_Am2": 0.05, "bias_nT": 500.0}
#: Innovation gate, in sigmas of the innovation: a reading beyond it is not used (outliers).
GATE_SIGMA = 6.0
#: After this many consecutive gated readings the gate opens (a filter lost must be allowed to re-acquire).
GATE_MAX_CONSECUTIVE = 5
#: Noise densities tuned on five simulated 1-h arcs (docs/design/ekf.md): torque 1e-7 N m/sqrt(Hz), dipole
#: 3e-4 A m^2/sqrt(s), bias 5 nT/sqrt(s).  Proposed as the EkfSettings defaults (settings.py is not this module's).
TUNED_SETTINGS = EkfSettings(sigma_torque_Nm=1e-7, sigma_dipole_Am2=3e-4, sigma_bias_nT=5.0)
#: Window (readings) of the windowed NIS mean used in the diagnostics.
NIS_WINDOW = 100


# --------------------------------------------------------------------------- the CasADi functions


@dataclass(frozen=True)
class EkfFunctions:
    """CasADi functions of the filter (SX inside, one call per step / reading).

    - ``predict(x (13), dt, b0, b1, r0, r1) -> (x_next (13), Φ (12x12), Γ (12x3))``: one RK4 step of
      the nominal (q renormalised; m, ΔB held), its error-state transition and its torque Jacobian
    - ``measure(x (13), b_gcrf_nT (3), axis_onehot (3), k) -> (h, H (1x12))``: the modelled reading
      (sensor units) and its error-state Jacobian
    """

    predict: ca.Function
    measure: ca.Function


def _perturbed_q(theta, q):
    """``q(θ) ⊗ q`` to first order in θ (``q(θ) ≈ [θ/2, 1]``; `attitude.rotate` normalises)."""
    return att.multiply(ca.vertcat(0.5 * theta, 1.0), q)


def ekf_functions(inertia: dyn.Inertia) -> EkfFunctions:
    """Build the predict and measure functions from `dynamics.rk4_step` and `dynamics.reading`."""
    return _ekf_functions_cached(tuple(np.asarray(inertia.J, dtype=float).ravel()))


@lru_cache(maxsize=8)
def _ekf_functions_cached(j_flat: tuple) -> EkfFunctions:
    inertia = dyn.Inertia(np.array(j_flat).reshape(3, 3))
    x = ca.SX.sym("x", N_NOM)
    dx = ca.SX.sym("dx", N_ERR)
    tau = ca.SX.sym("tau_body_Nm", 3)
    dt = ca.SX.sym("dt_s")
    b0, b1 = ca.SX.sym("b0_gcrf_nT", 3), ca.SX.sym("b1_gcrf_nT", 3)
    r0, r1 = ca.SX.sym("r0_gcrf_km", 3), ca.SX.sym("r1_gcrf_km", 3)
    q, w, m, bias = x[0:4], x[4:7], x[7:10], x[10:13]
    zero3 = ca.DM.zeros(3)

    nominal = dyn.rk4_step(ca.vertcat(q, w), dt, m, b0, b1, r0, r1, zero3, inertia)
    perturbed = dyn.rk4_step(ca.vertcat(_perturbed_q(dx[TH], q), w + dx[W]), dt, m + dx[M],
                             b0, b1, r0, r1, tau, inertia)
    # back to an error state about the propagated nominal: θ' from q_p' ⊗ q_n'^-1 (norms cancel in the ratio)
    dq = att.multiply(perturbed[0:4], att.conjugate(nominal[0:4]))
    err_next = ca.vertcat(2.0 * dq[0:3] / dq[3], perturbed[4:7] - nominal[4:7], dx[M], dx[B])
    zero_in = [ca.DM.zeros(N_ERR), ca.DM.zeros(3)]
    phi, gam = ca.substitute([ca.jacobian(err_next, dx), ca.jacobian(err_next, tau)], [dx, tau], zero_in)
    qn = nominal[0:4] / ca.norm_2(nominal[0:4])
    x_next = ca.vertcat(qn, nominal[4:7], m, bias)
    predict = ca.Function("ekf_predict", [x, dt, b0, b1, r0, r1], [x_next, phi, gam],
                          ["x", "dt", "b0", "b1", "r0", "r1"], ["x_next", "Phi", "Gamma"])

    sel = ca.SX.sym("axis_onehot", 3)
    k = ca.SX.sym("k")
    h_pert = dyn.reading(_perturbed_q(dx[TH], q), b0, sel, k, bias + dx[B])
    H = ca.substitute(ca.jacobian(h_pert, dx), dx, ca.DM.zeros(N_ERR))
    h = dyn.reading(q, b0, sel, k, bias)
    measure = ca.Function("ekf_measure", [x, b0, sel, k], [h, H], ["x", "b", "axis_onehot", "k"], ["h", "H"])
    return EkfFunctions(predict=predict, measure=measure)


# --------------------------------------------------------------------------- state helpers


def inject(x: np.ndarray, dx: np.ndarray) -> np.ndarray:
    """Nominal (13,) ⊕ error (12,): ``q ← q(θ) ⊗ q`` (exact rotation vector), the rest added."""
    out = x.copy()
    out[0:4] = att.multiply(att.from_rotvec(dx[TH]), x[0:4])
    out[0:4] /= np.linalg.norm(out[0:4])
    out[4:13] += dx[3:12]
    return out


def difference(x: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Error (12,) of x about ref (both (13,)): ``θ`` with ``q_x = q(θ) ⊗ q_ref``, the rest subtracted."""
    d = np.empty(N_ERR)
    d[TH] = att.error_rotvec(x[0:4], ref[0:4])
    d[3:12] = x[4:13] - ref[4:13]
    return d


@dataclass
class FilterHistory:
    """What the forward pass stored, for the smoother and the diagnostics.  N readings.

    ``x_pred``/``x_filt`` (N, 13) nominal before/after each reading's update;
    ``P_pred``/``P_filt`` (N, 12, 12); ``Phi`` (N, 12, 12) the transition from
    reading i−1 to i (identity at i = 0); ``innovation`` (N,) sensor units,
    ``innovation_var`` (N,), ``nis`` (N,) = innovation² / variance,
    ``used`` (N,) bool (false: gated out).
    """

    x_pred: np.ndarray
    P_pred: np.ndarray
    x_filt: np.ndarray
    P_filt: np.ndarray
    Phi: np.ndarray
    innovation: np.ndarray
    innovation_var: np.ndarray
    nis: np.ndarray
    used: np.ndarray


# --------------------------------------------------------------------------- the filter


def _initial_state(arc: Arc, inertia: dyn.Inertia, k: float, seed, bias0_nT) -> tuple[np.ndarray, np.ndarray]:
    t0 = arc.t_s[0]
    if seed is not None:
        sig = SEED_SIGMA
        x7 = np.asarray(seed.x0, dtype=float).copy()
        m = np.asarray(seed.m_body_Am2, dtype=float)
        bias = np.asarray(seed.c, dtype=float) / k
        if abs(seed.t0_s - t0) > 1e-9:  # bring the seed to the first reading with the same physics
            n = max(1, int(math.ceil(abs(t0 - seed.t0_s) / 1.0)))
            ts = np.linspace(seed.t0_s, t0, n + 1)
            b, r = arc.env_at(ts)
            for j in range(n):
                x7 = dyn.rk4_step(x7, ts[j + 1] - ts[j], m, b[j], b[j + 1], r[j], r[j + 1], np.zeros(3), inertia)
                x7[:4] /= np.linalg.norm(x7[:4])
    else:
        sig = BLIND_SIGMA
        x7 = np.array([0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
        m = np.zeros(3)
        bias = np.asarray(bias0_nT, dtype=float)
    x = np.concatenate([x7, m, bias])
    p_diag = np.repeat([sig["att_rad"] ** 2, sig["rate_rad_s"] ** 2, sig["dipole_Am2"] ** 2, sig["bias_nT"] ** 2], 3)
    return x, np.diag(p_diag)


def _substep_environment(arc: Arc, max_step_s: float):
    """Per interval i (reading i−1 -> i): the substep boundaries and their environment.

    Returns a list (N,) whose entry i is None (one step, use the readings' own
    environment) or (t (n+1,), b (n+1, 3), r (n+1, 3)); one `env_at` call for all gaps.
    """
    t = arc.t_s
    dts = np.diff(t)
    nsub = np.maximum(1, np.ceil(dts / max_step_s - 1e-9).astype(int))
    out = [None] * len(t)
    idx = np.flatnonzero(nsub > 1)
    if not len(idx):
        return out
    grids = [np.linspace(t[i], t[i + 1], nsub[i] + 1) for i in idx]
    inner = np.concatenate([g[1:-1] for g in grids])
    b_in, r_in = arc.env_at(inner)
    pos = 0
    for i, g in zip(idx, grids):
        n = len(g) - 2
        b = np.vstack([arc.b_gcrf_nT[i], b_in[pos:pos + n], arc.b_gcrf_nT[i + 1]])
        r = np.vstack([arc.r_gcrf_km[i], r_in[pos:pos + n], arc.r_gcrf_km[i + 1]])
        out[i + 1] = (g, b, r)
        pos += n
    return out


def filter_forward(arc: Arc, inertia: dyn.Inertia, settings: EkfSettings, k: float, x0: np.ndarray,
                   P0: np.ndarray, sigma_meas: float, progress=None) -> FilterHistory:
    """Run the filter over every reading of the arc from (x0, P0) at the first reading."""
    fn = ekf_functions(inertia)
    predict, measure = fn.predict, fn.measure
    n = arc.n
    t, y, onehot = arc.t_s, np.asarray(arc.y, dtype=float), arc.onehot()
    bg, rg = arc.b_gcrf_nT, arc.r_gcrf_km
    sub = _substep_environment(arc, settings.max_step_s)
    R = sigma_meas ** 2
    var_tau = settings.sigma_torque_Nm ** 2
    d_rate = np.zeros(N_ERR)
    d_rate[M] = settings.sigma_dipole_Am2 ** 2
    d_rate[B] = settings.sigma_bias_nT ** 2
    gate2 = GATE_SIGMA ** 2
    eye = np.eye(N_ERR)

    hist = FilterHistory(
        x_pred=np.empty((n, N_NOM)), P_pred=np.empty((n, N_ERR, N_ERR)), x_filt=np.empty((n, N_NOM)),
        P_filt=np.empty((n, N_ERR, N_ERR)), Phi=np.empty((n, N_ERR, N_ERR)), innovation=np.empty(n),
        innovation_var=np.empty(n), nis=np.empty(n), used=np.zeros(n, dtype=bool))
    x, P = np.array(x0, dtype=float), np.array(P0, dtype=float)
    rejected_run = 0

    def step(x, P, Phi_tot, h, b0, b1, r0, r1):
        xn, phi, gam = predict(x, h, b0, b1, r0, r1)
        phi, gam = phi.full(), gam.full()
        D = np.diag(d_rate * h)
        Q = (var_tau / h) * (gam @ gam.T) + 0.5 * (phi @ D @ phi.T + D)
        P = phi @ P @ phi.T + Q
        return xn.full().ravel(), 0.5 * (P + P.T), phi @ Phi_tot

    for i in range(n):
        Phi_tot = eye
        if i > 0:
            h = t[i] - t[i - 1]
            if sub[i] is None:
                if h > 0:
                    x, P, Phi_tot = step(x, P, eye, h, bg[i - 1], bg[i], rg[i - 1], rg[i])
            else:
                g, b, r = sub[i]
                for j in range(len(g) - 1):
                    x, P, Phi_tot = step(x, P, Phi_tot, g[j + 1] - g[j], b[j], b[j + 1], r[j], r[j + 1])
        hist.x_pred[i], hist.P_pred[i], hist.Phi[i] = x, P, Phi_tot

        hx, Hx = measure(x, bg[i], onehot[i], k)
        H = Hx.full().ravel()
        nu = y[i] - float(hx)
        PH = P @ H
        S = float(H @ PH) + R
        d2 = nu * nu / S
        hist.innovation[i], hist.innovation_var[i], hist.nis[i] = nu, S, d2
        if d2 <= gate2 or rejected_run >= GATE_MAX_CONSECUTIVE:
            K = PH / S
            x = inject(x, K * nu)
            IKH = eye - np.outer(K, H)
            P = IKH @ P @ IKH.T + R * np.outer(K, K)   # Joseph form: stays symmetric positive
            P = 0.5 * (P + P.T)
            hist.used[i] = True
            rejected_run = 0
        else:
            rejected_run += 1
        hist.x_filt[i], hist.P_filt[i] = x, P
        if progress is not None and (i % 500 == 0 or i == n - 1):
            progress("ekf", i + 1, n)
    return hist


def rts_smooth(hist: FilterHistory) -> tuple[np.ndarray, np.ndarray]:
    """Rauch-Tung-Striebel backward pass over a stored forward pass: (x_s (N, 13), P_s (N, 12, 12)).

    The smoothed state at reading i+1 is expressed as an error about that
    reading's *predicted* nominal, ``δ = x_s,i+1 ⊖ x_pred,i+1`` (θ from
    ``q_s = q(θ) ⊗ q_pred``, the exact rotation vector), carried back by the
    gain ``C = P_f,i Φᵀ P_pred,i+1⁻¹`` to an error about the *filtered*
    nominal at i and applied multiplicatively, ``q_s,i = q(C δ)_θ ⊗ q_f,i``.
    ``P_s,i = P_f,i + C (P_s,i+1 − P_pred,i+1) Cᵀ``.

    Approximation: each covariance is about its own nominal; re-referencing
    ``P_s,i+1`` from the smoothed nominal to the predicted one would multiply
    it by ``I − ½[δθ×]`` on the attitude block, neglected (δθ is the
    smoother's correction, below a degree once the filter has converged:
    a relative change below 1e-2 in the covariance).  Before convergence the
    linearisation about the filter's own (poor) nominal is the limitation,
    as for any EKF-based smoother.
    """
    n = len(hist.x_filt)
    xs = np.empty_like(hist.x_filt)
    Ps = np.empty_like(hist.P_filt)
    xs[-1], Ps[-1] = hist.x_filt[-1], hist.P_filt[-1]
    for i in range(n - 2, -1, -1):
        Pp, Pf, phi = hist.P_pred[i + 1], hist.P_filt[i], hist.Phi[i + 1]
        # C = Pf Φᵀ Pp⁻¹  <=>  Cᵀ = Pp⁻¹ Φ Pf  (Pp, Pf symmetric)
        try:
            C = np.linalg.solve(Pp, phi @ Pf).T
        except np.linalg.LinAlgError:
            C = (np.linalg.pinv(Pp) @ phi @ Pf).T
        delta = difference(xs[i + 1], hist.x_pred[i + 1])
        xs[i] = inject(hist.x_filt[i], C @ delta)
        P = Pf + C @ (Ps[i + 1] - Pp) @ C.T
        Ps[i] = 0.5 * (P + P.T)
    return xs, Ps


# --------------------------------------------------------------------------- diagnostics and the result


def nis_summary(nis: np.ndarray, used: np.ndarray, window: int = NIS_WINDOW) -> dict:
    """Consistency of the innovations: overall and windowed NIS means and their 95 % bands.

    A scalar innovation's NIS is χ²(1): mean 1, 95 % of readings below 3.84.  The
    mean of ``window`` of them lies in [χ²₀.₀₂₅(w), χ²₀.₉₇₅(w)] / w 95 % of the time.
    """
    v = nis[used]
    out = {"nis_mean": float(np.mean(v)) if len(v) else float("nan"),
           "nis_fraction_below_3.84": float(np.mean(v <= chi2.ppf(0.95, 1))) if len(v) else float("nan"),
           "gated_fraction": float(1.0 - np.mean(used)) if len(used) else 0.0,
           "nis_window": window}
    nw = len(v) // window
    if nw:
        means = v[: nw * window].reshape(nw, window).mean(axis=1)
        lo, hi = chi2.ppf([0.025, 0.975], window) / window
        out.update({"nis_window_band": [float(lo), float(hi)],
                    "nis_window_fraction_in_band": float(np.mean((means >= lo) & (means <= hi))),
                    "nis_last_quarter_mean": float(np.mean(v[-max(window, len(v) // 4):]))})
    else:
        out.update({"nis_window_band": None, "nis_window_fraction_in_band": float("nan"),
                    "nis_last_quarter_mean": out["nis_mean"]})
    return out


def _series(t: np.ndarray, value: np.ndarray, sigma: np.ndarray, every_s: float = 10.0) -> ParameterSeries:
    """A time series decimated to about one knot per ``every_s`` (first and last reading kept)."""
    if len(t) == 0:
        return ParameterSeries(np.zeros(1), np.zeros((1, 3)), np.zeros((1, 3)), constant=True)
    marks = np.arange(t[0], t[-1], every_s)
    idx = np.unique(np.concatenate([np.searchsorted(t, marks), [len(t) - 1]]))
    return ParameterSeries(t_s=t[idx].copy(), value=value[idx].copy(), sigma=sigma[idx].copy(), constant=False)


def _finite_or_none(d: dict) -> dict:
    """NaN/inf -> None, so that stats stay valid JSON (params.json is written with allow_nan=False)."""
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in d.items()}


def _status(x: np.ndarray, summary: dict) -> tuple[str, bool]:
    if not np.all(np.isfinite(x)):
        return "diverged", False
    last = summary["nis_last_quarter_mean"]
    if last is None or not np.isfinite(last) or last > 10.0 or summary["gated_fraction"] > 0.2:
        return "diverged", False
    if last > 3.0:
        return "inconsistent", False
    return "converged", True


def run_ekf(arc: Arc, inertia: dyn.Inertia, settings: EkfSettings, k, seed=None, rts: bool = False,
            progress=None, calibration: ScaleCalibration | None = None) -> Estimate:
    """Estimate the attitude over an arc with the multiplicative EKF (and, with ``rts``, the RTS smoother).

    ``k`` the scale (sensor units per nT), a float or a `ScaleCalibration`
    (then its ``sigma_k`` is reported and its bias starts a blind filter).
    ``seed`` a `smoother.seed.SeedResult` (state, dipole and offsets ``c`` at
    ``t0_s``; bias ``c/k``) or None for a blind start: identity attitude,
    zero rate and dipole, the calibration's bias, 1 rad of attitude sigma.
    A blind start is a gamble, not an initialisation: the error state is
    linearised about the nominal, and a true attitude 90-180 deg away is
    not "1 sigma" of anything; it converges when the innovations happen to
    pull the nominal into the basin (measured rates in docs/design/ekf.md).

    Returns an `Estimate` (method ``ekf`` or ``ekf-rts``) at every reading:
    filtered (posterior) or smoothed state, the 3x3 attitude-error covariance,
    rate sigmas, bias and dipole as time series (a knot every ~10 s), residuals
    ``y − ŷ`` of that state, and in ``stats`` the NIS summary (`nis_summary`),
    the innovations' RMS, the wall time and the filter's settings.
    """
    wall0 = time.perf_counter()
    if arc.n < 2:
        raise ValueError(f"expected an arc of at least 2 readings, got {arc.n}")
    sigma_k = 0.0
    if isinstance(k, ScaleCalibration):
        calibration, sigma_k, k = k, k.sigma_k, k.k
    k = float(k)
    if not (k > 0 and math.isfinite(k)):
        raise ValueError(f"expected a positive finite scale k, got {k!r}")
    sigma_meas = float(arc.sigma) if arc.sigma else noise_sigma_from_data(arc)
    bias0 = None
    if seed is None:
        if calibration is None:
            calibration = calibrate_scale(arc, sigma_meas)
        bias0 = calibration.bias_nT
        if calibration.k > 0:  # the calibration's offsets are k_cal ΔB: refer them to the k in use
            bias0 = calibration.offsets / k
    x0, P0 = _initial_state(arc, inertia, k, seed, bias0)

    hist = filter_forward(arc, inertia, settings, k, x0, P0, sigma_meas, progress)
    wall_filter = time.perf_counter() - wall0
    if rts:
        xs, Ps = rts_smooth(hist)
    else:
        xs, Ps = hist.x_filt, hist.P_filt
    wall_total = time.perf_counter() - wall0

    q = att.continuous_sign(xs[:, 0:4])
    yhat = dyn.reading(q, arc.b_gcrf_nT, arc.onehot(), k, xs[:, 10:13])
    sd = np.sqrt(np.maximum(np.diagonal(Ps, axis1=1, axis2=2), 0.0))
    summary = _finite_or_none(nis_summary(hist.nis, hist.used))
    status, success = _status(xs, summary)
    innov_used = hist.innovation[hist.used]
    stats = {
        "wall_s": wall_total, "wall_filter_s": wall_filter, "wall_smoother_s": wall_total - wall_filter,
        "readings": int(arc.n), "init": "seed" if seed is not None else "blind",
        "innovation_rms": float(np.sqrt(np.mean(innov_used ** 2))) if len(innov_used) else None,
        "gated": int((~hist.used).sum()),
        **summary,
        "settings": {"sigma_torque_Nm": settings.sigma_torque_Nm, "sigma_dipole_Am2": settings.sigma_dipole_Am2,
                     "sigma_bias_nT": settings.sigma_bias_nT, "max_step_s": settings.max_step_s,
                     "gate_sigma": GATE_SIGMA},
    }
    if calibration is not None:
        stats["calibration"] = {"k": calibration.k, "sigma_k": calibration.sigma_k,
                                "bias_nT": np.asarray(calibration.bias_nT).tolist()}
    est = Estimate(
        method="ekf-rts" if rts else "ekf", epoch0=arc.epoch0, t_s=np.asarray(arc.t_s, dtype=float).copy(),
        q=q, omega_body_rad_s=xs[:, 4:7].copy(), cov_att_rad2=Ps[:, TH, TH].copy(),
        sigma_omega_rad_s=sd[:, W].copy(), k=k, sigma_k=float(sigma_k),
        bias_nT=_series(arc.t_s, xs[:, 10:13], sd[:, B]),
        dipole_Am2=_series(arc.t_s, xs[:, 7:10], sd[:, M]),
        residual=np.asarray(arc.y, dtype=float) - yhat, sigma_meas=sigma_meas,
        status=status, success=success, stats=stats)
    est.history = hist  # the forward pass, for diagnostics and benchmarks (not part of the Estimate's fields)
    return est
