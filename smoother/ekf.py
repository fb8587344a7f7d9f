"""Multiplicative extended Kalman filter, its Rauch-Tung-Striebel smoother and a bank of them.

The published filter (reference/seed-method.md, method 2) in error-state
form.  Conventions: `smoother.attitude` (scalar-last quaternion, body from
GCRF, ``A(p ⊗ q) = A(p) A(q)``); physics: `smoother.dynamics`.

Nominal state: ``x = [q (4), ω (3) rad/s, m (3) A·m², ΔB (3) nT, extra]``.
Error state: ``δx = [θ (3) rad, δω (3), δm (3), δΔB (3), δextra]`` with the
truth ``q_true = q(θ) ⊗ q`` (so the quaternion stays unit: θ is folded into
q after each update and reset to zero), the rest additive.  The
`Estimate`'s attitude error is ``q_est = q(θ_e) ⊗ q_true``, ``θ_e = −θ``:
same covariance.  The optional blocks (`Layout`) are a dipole rate ṁ
(A m²/s), a dipole per solar-panel face (3 per face, A m²) and the
unmodelled field δB (3, nT, GCRF).

Model: ``J ω' + ω × Jω = m_tot × B + T_gg + T_dist``, ``m_tot = m +
Σ_f d_f max(0, n_f · A(q) ŝ) lit`` (the faces' term only with panels: a
solar-cell current loop's dipole follows the cosine of the Sun's incidence
on its face, zero in the Earth's shadow); ``m`` a random walk (or, with a
rate state, an integrated one), ``ΔB`` a random walk, ``d_f`` slow random
walks, ``δB`` first-order Gauss-Markov, ``T_dist`` white.  One scalar
reading a time, ``y = k ((A(q) (B + δB))[axis] + ΔB[axis]) + v``, ``k``
given (calibrated).

The Jacobians are not typed in: the transition ``Φ`` over one step is the
CasADi Jacobian, with respect to the error state at zero, of
``dynamics.rk4_step`` applied to the perturbed state and mapped back to an
error state about the propagated nominal; ``H`` the Jacobian of
``dynamics.reading`` at the perturbed state.  Both are one SX `Function`
each (`ekf_functions`), called once per step / reading.

Process noise over a step ``h`` (densities of `EkfSettings`):
``Q = Γ (σ_τ²/h) Γᵀ + ½ (Φ D Φᵀ + D)``, ``Γ = ∂x_{k+1}/∂τ`` the Jacobian of
the same RK4 step with respect to a torque held over it (a white torque of
density σ_τ has impulse variance σ_τ² h), ``D`` the random-walk densities
squared times h (trapezoidal: for the integrated walk it gives h³/2 where
the exact value is h³/3); the Gauss-Markov field gets its exact
``σ² (1 − e^{−2h/τ})``.

The covariance reset after folding θ into q is taken as the identity
(neglecting ``I − ½[θ×]``, second order in the update).  The RTS pass is in
`rts_smooth`; its treatment of the multiplicative error is described there.

Starts (`run_ekf`): a DE seed (`smoother.seed`) and/or a bank of blind
hypotheses (`blind_hypotheses`: the attitude-independent body field fixes
two attitude angles and the rate; the roll about the field is sampled), run
side by side over a burn-in and picked by their innovation likelihood.  With
``dipole_model = "auto"`` the walk, quiet and panel models are run over the
whole arc from the chosen start and the likeliest kept (`filter_model`).
Measurements behind every default: docs/design/ekf.md.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, replace
from functools import lru_cache

import casadi as ca
import numpy as np
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

from . import attitude as att
from . import dynamics as dyn
from .arc import Arc, noise_sigma_from_data
from .calibration import ScaleCalibration, autocorrelation_time, body_field, calibrate_scale
from .constants import NT_PER_T
from .results import Estimate, ParameterSeries
from .settings import EkfSettings
from .dynamics import panel_dipole
from .sun import sun_and_light

__all__ = ["run_ekf", "rts_smooth", "filter_forward", "ekf_functions", "EkfFunctions", "FilterHistory",
           "FilterModel", "Hypothesis", "Layout", "SeedPrior", "blind_hypotheses", "seed_hypothesis",
           "seed_prior", "filter_model", "filter_bank", "panel_dipole", "log_likelihood", "N_ERR", "SEED_SIGMA",
           "BLIND_SIGMA", "IDENTITY_SIGMA", "GATE_SIGMA", "TUNED_SETTINGS", "StepGrid", "step_grid",
           "calibrate_scale"]

N_NOM = 13
N_ERR = 12
TH, W, M, B = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12)

#: Initial 1-sigma about a DE seed: attitude rad, rate rad/s, dipole A m^2, bias nT.  Measured: the seed's
#: errors in the right basin on the varied arcs of docs/design/ekf.md are 1.3-3.9 deg, 0.01-0.02 deg/s,
#: 0.003-0.015 A m^2 and 50-180 nT; its own Gauss-Newton covariance (`seed_prior`) is no better a prior
#: (overconfident where its constant-dipole model is wrong, 10+ deg about the field where it is not).
SEED_SIGMA = {"att_rad": 0.1, "rate_rad_s": math.radians(0.1), "dipole_Am2": 0.02, "bias_nT": 300.0}
#: Initial 1-sigma of a blind hypothesis (`blind_hypotheses`): across the field direction, rate floor,
#: dipole (a 6U cubesat's residual dipole is ~0.01-0.05 A m^2), and the bias drift away from the arc mean.
BLIND_SIGMA = {"att_perp_rad": math.radians(2.0), "rate_floor_rad_s": math.radians(0.02), "dipole_Am2": 0.03,
               "bias_drift_nT": 100.0}
#: Largest rate a blind start's fit may step to, rad/s: its residuals are differences of unit vectors, bounded,
#: so where no rate fits (a rate the body-field samples alias) Levenberg-Marquardt can wander to any rate;
#: 30 deg/s turns the field 90 deg between two samples of one axis at the flight cadence (3 s).
BLIND_MAX_RATE_RAD_S = math.radians(30.0)
#: Initial 1-sigma of the published blind start (identity, zero rate; ``start_bank = "off"``).  1 rad is as
#: large as a small-angle error state can honestly mean; a true error near 180 deg is outside it.
IDENTITY_SIGMA = {"att_rad": 1.0, "rate_rad_s": math.radians(2.0), "dipole_Am2": 0.05, "bias_nT": 500.0}
#: Innovation gate, in sigmas of the innovation: a reading beyond it is not used (outliers).
GATE_SIGMA = 6.0
#: After this many consecutive gated readings the gate opens (a filter lost must be allowed to re-acquire).
GATE_MAX_CONSECUTIVE = 5
#: The published-model densities (torque 1e-7 N m/sqrt(Hz), dipole 3e-4 A m^2/sqrt(s), bias 5 nT/sqrt(s)):
#: now the `EkfSettings` defaults; kept under this name for the benchmarks.
TUNED_SETTINGS = EkfSettings(sigma_torque_Nm=1e-7, sigma_dipole_Am2=3e-4, sigma_bias_nT=5.0, dipole_model="walk",
                             start_bank="off")
#: Log-likelihood margin (nats) by which a blind start must beat the seed to replace it: a likelihood
#: ratio of e^10, far beyond the scatter between starts that reached the same basin (measured 1-20 nats over
#: 300 s; a wrong basin loses by hundreds).
START_LL_MARGIN = 10.0
#: Window (readings) of the windowed NIS mean used in the diagnostics.
NIS_WINDOW = 100


# --------------------------------------------------------------------------- the CasADi functions


@dataclass(frozen=True)
class EkfFunctions:
    """CasADi functions of the filter (SX inside, one call per step / reading).

    - ``predict(x (n+1), dt, b0, b1, r0, r1, sun (3), lit, decay) -> (x_next (n+1), Φ (n x n), Γ (n x 3))``:
      one RK4 step of the nominal (q renormalised; m advanced by its rate, ΔB and the faces held, δB
      multiplied by ``decay``), its error-state transition and its torque Jacobian; ``sun`` the Sun's
      unit vector (GCRF) and ``lit`` the illumination at the step's start (panels only)
    - ``measure(x (n+1), b_gcrf_nT (3), axis_onehot (3), k) -> (h, H (1 x n))``: the modelled reading
      (sensor units) and its error-state Jacobian
    """

    predict: ca.Function
    measure: ca.Function


def _perturbed_q(theta, q):
    """``q(θ) ⊗ q`` to first order in θ (``q(θ) ≈ [θ/2, 1]``; `attitude.rotate` normalises)."""
    return att.multiply(ca.vertcat(0.5 * theta, 1.0), q)


@dataclass(frozen=True)
class Layout:
    """Where each block sits in the error state (12 + optional blocks); the nominal has q (4) for θ (3).

    Always ``θ`` 0:3, ``δω`` 3:6, ``δm`` 6:9, ``δΔB`` 9:12; then, when present, the dipole
    rate ``δṁ`` (A m²/s), the face dipoles (3 per face, A m², in the order of the normals)
    and the unmodelled field ``δB`` (nT, GCRF).
    """

    dipole_rate: bool = False
    n_faces: int = 0
    field_error: bool = False

    @property
    def n_err(self) -> int:
        return N_ERR + 3 * (int(self.dipole_rate) + self.n_faces + int(self.field_error))

    @property
    def n_nom(self) -> int:
        return self.n_err + 1

    def _next(self, which: str) -> slice | None:
        pos = N_ERR
        for name, on, size in (("mdot", self.dipole_rate, 3), ("faces", self.n_faces > 0, 3 * self.n_faces),
                               ("field", self.field_error, 3)):
            if name == which:
                return slice(pos, pos + size) if on else None
            pos += size if on else 0
        raise KeyError(which)

    @property
    def mdot(self) -> slice | None:
        return self._next("mdot")

    @property
    def faces(self) -> slice | None:
        return self._next("faces")

    @property
    def field(self) -> slice | None:
        return self._next("field")

    def nominal(self, sl: slice) -> slice:
        """The nominal-state slice of an error-state block after θ (q has one more component)."""
        return slice(sl.start + 1, sl.stop + 1)


def ekf_functions(inertia: dyn.Inertia, panel_normals_body=(), layout: Layout | None = None) -> EkfFunctions:
    """Build the predict and measure functions from `dynamics.rk4_step` and `dynamics.reading`."""
    normals = np.asarray(panel_normals_body, dtype=float).reshape(-1, 3)
    layout = layout or Layout(n_faces=len(normals))
    if layout.n_faces != len(normals):
        raise ValueError(f"expected {layout.n_faces} face normals for the layout, got {len(normals)}")
    return _ekf_functions_cached(tuple(np.asarray(inertia.J, dtype=float).ravel()), tuple(normals.ravel()), layout)


@lru_cache(maxsize=16)
def _ekf_functions_cached(j_flat: tuple, normals_flat: tuple, layout: Layout) -> EkfFunctions:
    inertia = dyn.Inertia(np.array(j_flat).reshape(3, 3))
    normals = np.array(normals_flat, dtype=float).reshape(-1, 3)
    L = layout
    n_nom, n_err = L.n_nom, L.n_err
    x = ca.SX.sym("x", n_nom)
    dx = ca.SX.sym("dx", n_err)
    tau = ca.SX.sym("tau_body_Nm", 3)
    dt = ca.SX.sym("dt_s")
    b0, b1 = ca.SX.sym("b0_gcrf_nT", 3), ca.SX.sym("b1_gcrf_nT", 3)
    r0, r1 = ca.SX.sym("r0_gcrf_km", 3), ca.SX.sym("r1_gcrf_km", 3)
    sun = ca.SX.sym("sun_gcrf", 3)
    lit = ca.SX.sym("lit")
    decay = ca.SX.sym("field_decay")       # exp(-dt / tau) of the Gauss-Markov field error
    zero3 = ca.DM.zeros(3)

    def split_nominal(xx, ee):
        """Blocks of the nominal xx perturbed by the error ee (ee = 0: the nominal itself)."""
        blocks = {"q": _perturbed_q(ee[TH], xx[0:4]), "w": xx[4:7] + ee[W], "m": xx[7:10] + ee[M],
                  "bias": xx[10:13] + ee[B]}
        for name in ("mdot", "faces", "field"):
            sl = getattr(L, name)
            blocks[name] = None if sl is None else xx[L.nominal(sl)] + ee[sl]
        return blocks

    def advance(blk, torque):
        """One step: attitude and rate by RK4 under the dipole at mid-step (the faces' at the step's start)."""
        m_mid = blk["m"] + (0.5 * dt * blk["mdot"] if blk["mdot"] is not None else 0.0)
        if blk["faces"] is not None:
            m_mid = m_mid + panel_dipole(blk["q"], sun, lit, blk["faces"], normals)
        x7 = dyn.rk4_step(ca.vertcat(blk["q"], blk["w"]), dt, m_mid, b0, b1, r0, r1, torque, inertia)
        m_next = blk["m"] + (dt * blk["mdot"] if blk["mdot"] is not None else 0.0)
        return x7, m_next, blk["bias"]

    x7n, mn, bn = advance(split_nominal(x, ca.DM.zeros(n_err)), zero3)
    pert = split_nominal(x, dx)
    x7p, mp, bp = advance(pert, tau)
    # back to an error state about the propagated nominal: θ' from q_p' ⊗ q_n'^-1 (norms cancel in the ratio)
    dq = att.multiply(x7p[0:4], att.conjugate(x7n[0:4]))
    rest = dx[N_ERR:n_err]
    if L.field is not None:
        fs = slice(L.field.start - N_ERR, L.field.stop - N_ERR)
        rest = ca.vertcat(rest[0:fs.start], decay * rest[fs], rest[fs.stop:])
    err_next = ca.vertcat(2.0 * dq[0:3] / dq[3], x7p[4:7] - x7n[4:7], mp - mn, bp - bn, rest)
    zero_in = [ca.DM.zeros(n_err), ca.DM.zeros(3)]
    phi, gam = ca.substitute([ca.jacobian(err_next, dx), ca.jacobian(err_next, tau)], [dx, tau], zero_in)
    qn = x7n[0:4] / ca.norm_2(x7n[0:4])
    tail = x[13:n_nom]
    if L.field is not None:
        fn_ = L.nominal(L.field)
        tail = ca.vertcat(x[13:fn_.start], decay * x[fn_], x[fn_.stop:n_nom])
    x_next = ca.vertcat(qn, x7n[4:7], mn, bn, tail)
    predict = ca.Function("ekf_predict", [x, dt, b0, b1, r0, r1, sun, lit, decay], [x_next, phi, gam],
                          ["x", "dt", "b0", "b1", "r0", "r1", "sun", "lit", "decay"], ["x_next", "Phi", "Gamma"])

    sel = ca.SX.sym("axis_onehot", 3)
    k = ca.SX.sym("k")
    if L.field is not None:
        db_n, db_p = x[L.nominal(L.field)], x[L.nominal(L.field)] + dx[L.field]
    else:
        db_n = db_p = 0.0
    h_pert = dyn.reading(_perturbed_q(dx[TH], x[0:4]), b0 + db_p, sel, k, x[10:13] + dx[B])
    H = ca.substitute(ca.jacobian(h_pert, dx), dx, ca.DM.zeros(n_err))
    h = dyn.reading(x[0:4], b0 + db_n, sel, k, x[10:13])
    measure = ca.Function("ekf_measure", [x, b0, sel, k], [h, H], ["x", "b", "axis_onehot", "k"], ["h", "H"])
    return EkfFunctions(predict=predict, measure=measure)


# --------------------------------------------------------------------------- state helpers


def inject(x: np.ndarray, dx: np.ndarray) -> np.ndarray:
    """Nominal (13 + 3F,) ⊕ error (12 + 3F,): ``q ← q(θ) ⊗ q`` (exact rotation vector), the rest added."""
    out = x.copy()
    out[0:4] = att.multiply(att.from_rotvec(dx[TH]), x[0:4])
    out[0:4] /= np.linalg.norm(out[0:4])
    out[4:] += dx[3:]
    return out


def difference(x: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Error (12 + 3F,) of x about ref: ``θ`` with ``q_x = q(θ) ⊗ q_ref``, the rest subtracted."""
    d = np.empty(len(x) - 1)
    d[TH] = att.error_rotvec(x[0:4], ref[0:4])
    d[3:] = x[4:] - ref[4:]
    return d


@dataclass
class FilterHistory:
    """What the forward pass stored, for the smoother and the diagnostics.  N readings, n error states.

    ``x_pred``/``x_filt`` (N, n+1) nominal before/after each reading's update;
    ``P_pred``/``P_filt`` (N, n, n); ``Phi`` (N, n, n) the transition from
    reading i−1 to i (identity at the first reading); ``innovation`` (N,) sensor
    units, ``innovation_var`` (N,), ``nis`` (N,) = innovation² / variance,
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

    @staticmethod
    def concatenate(parts: list["FilterHistory"]) -> "FilterHistory":
        """One history from consecutive pieces (same state size)."""
        return FilterHistory(**{f: np.concatenate([getattr(p, f) for p in parts])
                                for f in FilterHistory.__dataclass_fields__})


# --------------------------------------------------------------------------- the model of one filter


@dataclass(frozen=True)
class FilterModel:
    """Everything one filter needs beyond its start: state layout, face normals, noises.

    ``name``; ``layout``; ``normals`` (F, 3) unit, body; ``sigma_torque_Nm`` (N m/√Hz),
    ``sigma_dipole_Am2`` (A m²/√s), ``sigma_dipole_accel`` (A m²/s^1.5, the dipole rate's
    driving noise), ``sigma_bias_nT`` (nT/√s), ``sigma_faces_Am2`` (A m²/√s) random-walk
    densities; ``prior_faces_Am2``, ``prior_dipole_rate`` the initial sigmas of the extra
    blocks; ``field_nT`` (per-axis 1-sigma) and ``field_tau_s`` of the Gauss-Markov field.
    """

    name: str
    layout: Layout
    normals: np.ndarray
    sigma_torque_Nm: float
    sigma_dipole_Am2: float
    sigma_dipole_accel: float
    sigma_bias_nT: float
    sigma_faces_Am2: float
    prior_faces_Am2: float
    prior_dipole_rate: float
    field_nT: float
    field_tau_s: float

    def rates(self) -> np.ndarray:
        """Random-walk densities squared per error state (n,), the diagonal of D / h."""
        L = self.layout
        d = np.zeros(L.n_err)
        d[M] = self.sigma_dipole_Am2 ** 2
        d[B] = self.sigma_bias_nT ** 2
        if L.mdot is not None:
            d[L.mdot] = self.sigma_dipole_accel ** 2
        if L.faces is not None:
            d[L.faces] = self.sigma_faces_Am2 ** 2
        return d

    def extend(self, x0: np.ndarray, P0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A base start (13,), (12, 12) extended with this model's extra blocks (zero mean, their priors)."""
        L = self.layout
        sd = np.zeros(L.n_err)
        for sl, s in ((L.mdot, self.prior_dipole_rate), (L.faces, self.prior_faces_Am2), (L.field, self.field_nT)):
            if sl is not None:
                sd[sl] = s
        x = np.concatenate([x0[:N_NOM], np.zeros(L.n_err - N_ERR)])
        P = np.diag(sd ** 2)
        P[:N_ERR, :N_ERR] = P0[:N_ERR, :N_ERR]
        return x, P


def filter_model(settings: EkfSettings, kind: str = "walk") -> FilterModel:
    """The filter of ``kind``: "walk" the published random-walk dipole; "quiet" the same with every density
    times ``settings.quiet_factor`` (a magnetically clean, thermally stable spacecraft); "panels" face
    dipoles and a smoothly drifting rest."""
    field_on = settings.field_error_nT > 0
    field_sd = settings.field_error_nT / math.sqrt(3.0)
    if kind == "walk":
        return FilterModel("walk", Layout(field_error=field_on), np.zeros((0, 3)), settings.sigma_torque_Nm,
                           settings.sigma_dipole_Am2, 0.0, settings.sigma_bias_nT, 0.0, 0.0, 0.0, field_sd,
                           settings.field_error_correlation_s)
    if kind == "quiet":
        f = settings.quiet_factor
        return replace(filter_model(settings, "walk"), name="quiet", sigma_torque_Nm=f * settings.sigma_torque_Nm,
                       sigma_dipole_Am2=f * settings.sigma_dipole_Am2, sigma_bias_nT=f * settings.sigma_bias_nT)
    if kind == "panels":
        normals = dyn.unit_normals(settings.panel_normals_body)
        return FilterModel("panels", Layout(dipole_rate=settings.panels_sigma_dipole_accel > 0,
                                            n_faces=len(normals), field_error=field_on),
                           normals, settings.sigma_torque_Nm, settings.panels_sigma_dipole_Am2,
                           settings.panels_sigma_dipole_accel, settings.sigma_bias_nT, settings.sigma_panel_walk_Am2,
                           settings.sigma_panel_Am2, settings.panels_sigma_dipole_rate0, field_sd,
                           settings.field_error_correlation_s)
    raise ValueError(f"expected a filter kind 'walk', 'quiet' or 'panels', got {kind!r}")


#: The process models ``dipole_model = "auto"`` compares.
AUTO_MODELS = ("walk", "quiet", "panels")


def _models(settings: EkfSettings, kinds: tuple[str, ...] | None = None) -> list[FilterModel]:
    """The models to run (``kinds``, else the settings'): the first also runs the start bank."""
    if kinds is None:
        kinds = AUTO_MODELS if settings.dipole_model == "auto" else (settings.dipole_model,)
    return [filter_model(settings, kind) for kind in kinds]


# --------------------------------------------------------------------------- environment on the step grid


@dataclass(frozen=True)
class StepGrid:
    """Prediction steps through every reading, at most ``max_step_s`` long.

    ``t_s`` (S+1,), ``b_gcrf_nT`` (S+1, 3), ``r_gcrf_km`` (S+1, 3), ``sun_gcrf`` (S+1, 3) unit,
    ``lit`` (S+1,) at the boundaries; ``at`` (N,) the boundary index of each reading.
    """

    t_s: np.ndarray
    b_gcrf_nT: np.ndarray
    r_gcrf_km: np.ndarray
    sun_gcrf: np.ndarray
    lit: np.ndarray
    at: np.ndarray


def step_grid(arc: Arc, max_step_s: float) -> StepGrid:
    """The `StepGrid` of an arc (one `env_at` call for the boundaries inside gaps)."""
    t = arc.t_s
    dts = np.diff(t)
    nsub = np.maximum(1, np.ceil(dts / max_step_s - 1e-9).astype(int))
    nsub[dts <= 0] = 1
    at = np.concatenate([[0], np.cumsum(nsub)])
    grid = np.empty(at[-1] + 1)
    grid[at] = t
    b = np.empty((len(grid), 3))
    r = np.empty((len(grid), 3))
    b[at], r[at] = arc.b_gcrf_nT, arc.r_gcrf_km
    inner = np.ones(len(grid), dtype=bool)
    inner[at] = False
    for i in np.flatnonzero(nsub > 1):
        grid[at[i]:at[i + 1] + 1] = np.linspace(t[i], t[i + 1], nsub[i] + 1)
    if inner.any():
        b[inner], r[inner] = arc.env_at(grid[inner])
    sun, lit = sun_and_light(arc.epoch0, grid, r)
    return StepGrid(grid, b, r, sun, lit, at)


# --------------------------------------------------------------------------- the forward pass


def _filter_inputs(arc: Arc, model: "FilterModel", grid: "StepGrid", sigma_meas: float):
    """What `filter_forward` and `filter_bank` read: the layout, the readings, the grid, the noise levels
    (R per reading: sigma_meas² over the reading's weight², `Arc.weights`)."""
    L = model.layout
    return (L, L.n_err, np.asarray(arc.y, dtype=float), arc.onehot(), arc.b_gcrf_nT, grid.t_s, grid.b_gcrf_nT,
            grid.r_gcrf_km, grid.sun_gcrf, grid.lit, grid.at, (sigma_meas / arc.weights()) ** 2,
            model.sigma_torque_Nm ** 2,
            model.rates(), model.field_nT ** 2 if L.field is not None else 0.0, GATE_SIGMA ** 2,
            np.eye(L.n_err))


#: Grid steps per call of the accumulated filter (`_filter_chunk`): one CasADi call runs this many.
FILTER_CHUNK = 256


@lru_cache(maxsize=16)
def _filter_chunk(j_flat: tuple, normals_flat: tuple, layout: Layout, n_chunk: int) -> ca.Function:
    """``FILTER_CHUNK`` grid steps of the filter as one CasADi call: predict over each step, then update
    with the step's reading when it has one (``flag``), with the gate and the Joseph form of
    `filter_forward`'s arithmetic.  Accumulated (x, P, rejected run); per step also the prediction,
    its transition, the innovation, its variance, NIS and whether the reading was used."""
    fn = _ekf_functions_cached(j_flat, normals_flat, layout)
    n = layout.n_err
    sym = ca.MX.sym
    x, P, rej = sym("x", n + 1), sym("P", n, n), sym("rej")
    h, b0, b1, r0, r1 = sym("h"), sym("b0", 3), sym("b1", 3), sym("r0", 3), sym("r1", 3)
    sun, lit, bg, sel, y, flag = sym("sun", 3), sym("lit"), sym("bg", 3), sym("sel", 3), sym("y"), sym("flag")
    k, R, var_tau, d_rate, var_f, gate2, tau_f = (sym("k"), sym("R"), sym("var_tau"), sym("d_rate", n),
                                                  sym("var_f"), sym("gate2"), sym("tau_f"))
    decay = ca.exp(-h / tau_f)
    xn, phi, gam = fn.predict(x, h, b0, b1, r0, r1, sun, lit, decay)
    dh = d_rate * h
    Q = (var_tau / ca.fmax(h, 1e-300)) * ca.mtimes(gam, gam.T) + 0.5 * (ca.mtimes(phi * ca.repmat(dh.T, n, 1), phi.T)
                                                                       + ca.diag(dh))
    if layout.field is not None:
        f = layout.field
        E = ca.DM.zeros(n, n)
        E[f, f] = ca.DM.eye(3)
        Q = Q + E * var_f * (1.0 - decay * decay)
    Pp = ca.mtimes([phi, P, phi.T]) + Q
    Pp = 0.5 * (Pp + Pp.T)
    hx, H = fn.measure(xn, bg, sel, k)
    nu = y - hx
    PH = ca.mtimes(Pp, H.T)
    S = ca.mtimes(H, PH) + R
    d2 = nu * nu / S
    use = flag * ca.logic_or(d2 <= gate2, rej >= GATE_MAX_CONSECUTIVE)
    K = PH / S
    dx = K * (nu * use)
    th = dx[TH]
    ang = ca.norm_2(th)
    sinc = ca.if_else(ang > 1e-8, ca.sin(0.5 * ang) / ca.fmax(ang, 1e-300), 0.5 - ang * ang / 48.0)
    q_new = att.multiply(ca.vertcat(sinc * th, ca.cos(0.5 * ang)), xn[0:4])
    x_new = ca.vertcat(q_new / ca.norm_2(q_new), xn[4:] + dx[3:])
    # the Joseph form (I - K H) P (I - K H)ᵀ + R K Kᵀ, expanded: P - K (PH)ᵀ - PH Kᵀ + S K Kᵀ (S = H P Hᵀ + R)
    KPH = ca.mtimes(K, PH.T)
    Pn = Pp - KPH - KPH.T + S * ca.mtimes(K, K.T)
    P_new = ca.if_else(use, 0.5 * (Pn + Pn.T), Pp)
    rej_new = ca.if_else(flag, ca.if_else(use, 0.0, rej + 1.0), rej)
    step = ca.Function("ekf_step", [x, P, rej, h, b0, b1, r0, r1, sun, lit, bg, sel, y, flag, k, R, var_tau, d_rate,
                                    var_f, gate2, tau_f],
                       [ca.densify(v) for v in (x_new, P_new, rej_new, xn, Pp, phi, nu, S, d2, use)])
    return step.mapaccum("ekf_chunk", n_chunk, 3)


@lru_cache(maxsize=16)
def _chunk_buffer(j_flat: tuple, normals_flat: tuple, layout: Layout, n_chunk: int):
    """`_filter_chunk` bound once to its own Fortran-ordered numpy arrays: (evaluate, inputs, outputs, buffer,
    lock).

    Evaluated through a CasADi FunctionBuffer (no conversion of the three n x n
    matrices per step, which cost more than the evaluation).  One buffer per
    chunk function, bound once and refilled by each call: a second buffer of the
    same function read the first one's inputs (measured with casadi 3.8.2), so a
    run holds the buffer's lock (the next window's warm start runs in a helper
    thread, `windows._beside`).  The buffer is returned so that the cache keeps it alive.
    """
    chunk = _filter_chunk(j_flat, normals_flat, layout, n_chunk)
    n, N = layout.n_err, n_chunk
    rows_in = [n + 1, n, 1, 1, 3, 3, 3, 3, 3, 1, 3, 3, 1, 1, 1, 1, 1, n, 1, 1, 1]
    args = [np.zeros((n + 1, 1), order="F"), np.zeros((n, n), order="F"), np.zeros((1, 1), order="F")]
    args += [np.zeros((r, N), order="F") for r in rows_in[3:]]
    shapes = [(n + 1, N), (n, n * N), (1, N), (n + 1, N), (n, n * N), (n, n * N)] + [(1, N)] * 4
    res = [np.zeros(sh, order="F") for sh in shapes]
    buf, trigger = chunk.buffer()
    for i, v in enumerate(args):           # a Fortran-ordered array's transpose is C-contiguous: same memory
        buf.set_arg(i, memoryview(v.T))
    for i, v in enumerate(res):
        buf.set_res(i, memoryview(v.T))
    return trigger, args, res, buf, threading.Lock()


def filter_forward(arc: Arc, inertia: dyn.Inertia, model: FilterModel, k: float, x0: np.ndarray, P0: np.ndarray,
                   sigma_meas: float, grid: StepGrid, start: int = 0, stop: int | None = None,
                   progress=None, covariances: bool = True) -> FilterHistory:
    """Run one filter over readings ``start .. stop−1``.

    ``x0``, ``P0`` the state at reading ``start`` before its update when ``start == 0``,
    else the posterior at reading ``start − 1`` (so a history can be continued from its
    last row: ``filter_forward(..., h.x_filt[-1], h.P_filt[-1], start=stop_before)``).
    The grid steps run in calls of `FILTER_CHUNK` (`_filter_chunk`); a step without a
    reading only predicts.  A diverged filter's history is NaN from the reading it diverged at.
    ``covariances=False``: the history's P_pred, P_filt and Phi are left empty
    (shape (N, 0, 0)), for a caller that needs only the states (a window's warm start).
    """
    stop = arc.n if stop is None else stop
    n_read = stop - start
    L, n_err, y, onehot, bg, tg, b, r, sun, lit, at, R, var_tau, d_rate, var_f, gate2, eye = \
        _filter_inputs(arc, model, grid, sigma_meas)
    n_cov = n_err if covariances else 0
    hist = FilterHistory(
        x_pred=np.empty((n_read, len(x0))), P_pred=np.empty((n_read, n_cov, n_cov)),
        x_filt=np.empty((n_read, len(x0))), P_filt=np.empty((n_read, n_cov, n_cov)),
        Phi=np.empty((n_read, n_cov, n_cov)), innovation=np.empty(n_read), innovation_var=np.empty(n_read),
        nis=np.empty(n_read), used=np.zeros(n_read, dtype=bool))
    if n_read <= 0:
        return hist
    # the steps: from boundary j0 (reading start's, or the one after reading start-1's) to reading stop-1's;
    # the first step of a fresh start has length zero (an update only)
    j0 = at[start] if start == 0 else at[start - 1] + 1
    j1 = at[stop - 1]
    steps = np.arange(j0, j1 + 1)
    prev_b = np.maximum(steps - 1, 0)
    hs = np.where(steps > 0, tg[steps] - tg[prev_b], 0.0)
    if start == 0:
        hs[0] = 0.0
    hs = np.maximum(hs, 0.0)
    reading_at = np.full(len(tg), -1)
    reading_at[at] = np.arange(len(at))
    ridx = reading_at[steps]
    flag = ((ridx >= start) & (ridx < stop)).astype(float)
    ri = np.clip(ridx, 0, len(y) - 1)
    fields = {"h": hs, "b0": b[prev_b], "b1": b[steps], "r0": r[prev_b], "r1": r[steps], "sun": sun[prev_b],
              "lit": lit[prev_b], "bg": bg[ri], "sel": onehot[ri], "y": y[ri], "flag": flag, "R": R[ri]}
    N = FILTER_CHUNK
    trigger, args, res, _, lock = _chunk_buffer(tuple(np.asarray(inertia.J, dtype=float).ravel()),
                                       tuple(np.asarray(model.normals).ravel()), L, N)
    with lock:
        names = ("h", "b0", "b1", "r0", "r1", "sun", "lit", "bg", "sel", "y", "flag")
        args[0][:, 0] = x0
        args[1][:] = P0
        args[2][:] = 0.0
        # the step function's constant inputs (R, input 15, is per step: set with each chunk below)
        for i, c in ((14, k), (16, var_tau), (18, var_f), (19, gate2), (20, model.field_tau_s)):
            args[i][:] = float(c)
        args[17][:] = np.asarray(d_rate, float)[:, None]
        xs_f, Ps_f, xs_p, Ps_p, phis, nus, Ss, d2s, uses = [], [], [], [], [], [], [], [], []
        n_steps = len(steps)

        def blocks(v, m):                                      # (n, n N) -> (m, n, n)
            return v.reshape(n_err, n_err, N, order="F")[:, :, :m].transpose(2, 0, 1).copy()

        for c0 in range(0, n_steps, FILTER_CHUNK):
            sl = slice(c0, min(c0 + FILTER_CHUNK, n_steps))
            m = sl.stop - sl.start
            for v, nm in zip(args[3:3 + len(names)], names):
                f = fields[nm][sl]
                v[:, :m] = f.T if f.ndim == 2 else f[None, :]
                # padding: zero-length steps without a reading (the state passes unchanged)
                v[:, m:] = v[:, m - 1:m] if nm in ("b0", "b1", "r0", "r1", "sun", "bg", "sel") else 0.0
            args[15][0, :m] = fields["R"][sl]
            args[15][0, m:] = args[15][0, m - 1]
            trigger()
            xa, Pa, ra, xp, Pp, ph, nu, S, d2, use = res
            xs_f.append(xa[:, :m].T.copy()), xs_p.append(xp[:, :m].T.copy())
            if covariances:
                Ps_f.append(blocks(Pa, m)), Ps_p.append(blocks(Pp, m)), phis.append(blocks(ph, m))
            nus.append(nu[0, :m].copy()), Ss.append(S[0, :m].copy()), d2s.append(d2[0, :m].copy())
            uses.append(use[0, :m].copy())
            args[0][:, 0] = xa[:, m - 1]
            args[1][:] = Pa[:, n_err * (m - 1):n_err * m]
            args[2][0, 0] = ra[0, m - 1]
            if progress is not None:
                progress("ekf", start + int(np.sum(flag[:sl.stop])), arc.n)
    xf, xp, nu, S, d2, use = (np.concatenate(v) for v in (xs_f, xs_p, nus, Ss, d2s, uses))
    rows = np.flatnonzero(flag > 0)                        # the steps that end on readings start .. stop-1
    hist.x_pred[:], hist.x_filt[:] = xp[rows], xf[rows]
    hist.innovation[:], hist.innovation_var[:], hist.nis[:] = nu[rows], S[rows], d2[rows]
    hist.used[:] = use[rows] > 0.5
    if covariances:
        Pf, Pp, ph = (np.concatenate(v) for v in (Ps_f, Ps_p, phis))
        hist.P_pred[:], hist.P_filt[:] = Pp[rows], Pf[rows]
        # the transition from reading i-1 to i: its step's, or the product of its steps' across a gap
        firsts = np.concatenate([[0], rows[:-1] + 1])
        hist.Phi[:] = ph[rows]
        for row in np.flatnonzero(rows > firsts):
            T = ph[firsts[row]]
            for jj in range(firsts[row] + 1, rows[row] + 1):
                T = ph[jj] @ T
            hist.Phi[row] = T
        if start == 0:
            hist.Phi[0] = eye
    bad = ~(np.all(np.isfinite(hist.x_filt), axis=1) & np.all(np.isfinite(hist.P_filt), axis=(1, 2)))
    if bad.any():                                          # diverged: the rest is NaN
        i = int(np.argmax(bad))
        for f in ("x_pred", "P_pred", "x_filt", "P_filt", "Phi", "innovation", "innovation_var", "nis"):
            getattr(hist, f)[i:] = np.nan
        hist.used[i:] = False
    return hist


def filter_bank(arc: Arc, inertia: dyn.Inertia, model: FilterModel, k: float, x0: np.ndarray, P0: np.ndarray,
                sigma_meas: float, grid: StepGrid, stop: int) -> list[FilterHistory]:
    """`filter_forward` of many starts at once over readings ``0 .. stop−1``: one history per start.

    ``x0`` (K, n+1), ``P0`` (K, n, n).  The same arithmetic as `filter_forward` (the CasADi
    functions mapped over the K members, the covariance algebra batched), so member j's
    history equals ``filter_forward(..., x0[j], P0[j], grid, 0, stop)`` to rounding.
    """
    fn = ekf_functions(inertia, model.normals, model.layout)
    K = len(x0)
    predict, measure = fn.predict.map(K), fn.measure.map(K)
    L, n_err, y, onehot, bg, tg, b, r, sun, lit, at, R, var_tau, d_rate, var_f, gate2, eye = \
        _filter_inputs(arc, model, grid, sigma_meas)
    H_ = [FilterHistory(x_pred=np.empty((stop, x0.shape[1])), P_pred=np.empty((stop, n_err, n_err)),
                        x_filt=np.empty((stop, x0.shape[1])), P_filt=np.empty((stop, n_err, n_err)),
                        Phi=np.empty((stop, n_err, n_err)), innovation=np.empty(stop), innovation_var=np.empty(stop),
                        nis=np.empty(stop), used=np.zeros(stop, dtype=bool)) for _ in range(K)]
    x, P = np.array(x0, dtype=float), np.array(P0, dtype=float)
    rejected = np.zeros(K, dtype=int)
    # a member that diverges overflows on its way to inf and NaN, which the loop detects and freezes
    with np.errstate(over="ignore", invalid="ignore"):
        for i in range(stop):
            Phi_tot = np.broadcast_to(eye, (K, n_err, n_err)).copy()
            if i > 0:
                for j in range(at[i - 1], at[i]):
                    h = tg[j + 1] - tg[j]
                    if h <= 0:
                        continue
                    decay = math.exp(-h / model.field_tau_s)
                    xn, phi, gam = predict(x.T, h, b[j], b[j + 1], r[j], r[j + 1], sun[j], lit[j], decay)
                    phi = phi.full().reshape(n_err, K, n_err).transpose(1, 0, 2)
                    gam = gam.full().reshape(n_err, K, 3).transpose(1, 0, 2)
                    D = np.diag(d_rate * h)
                    Q = (var_tau / h) * gam @ gam.transpose(0, 2, 1) + 0.5 * (phi @ D @ phi.transpose(0, 2, 1) + D)
                    if var_f:
                        Q[:, L.field, L.field] += np.eye(3) * var_f * (1.0 - decay * decay)
                    P = phi @ P @ phi.transpose(0, 2, 1) + Q
                    P = 0.5 * (P + P.transpose(0, 2, 1))
                    x = xn.full().T.copy()
                    Phi_tot = phi @ Phi_tot
            for m in range(K):
                H_[m].x_pred[i], H_[m].P_pred[i], H_[m].Phi[i] = x[m], P[m], Phi_tot[m]
            hx, Hx = measure(x.T, bg[i], onehot[i], k)
            Hm = Hx.full().reshape(K, n_err)
            nu = y[i] - hx.full().ravel()
            PH = np.einsum("kij,kj->ki", P, Hm)
            S = np.einsum("ki,ki->k", Hm, PH) + R[i]
            d2 = nu * nu / S
            use = (d2 <= gate2) | (rejected >= GATE_MAX_CONSECUTIVE)
            Kg = PH / S[:, None]
            dx = Kg * (nu * use)[:, None]
            q_new = np.asarray(att.multiply(att.from_rotvec(dx[:, TH]), x[:, 0:4]))
            x[:, 0:4] = q_new / np.linalg.norm(q_new, axis=1, keepdims=True)
            x[:, 4:] += dx[:, 3:]
            IKH = eye[None] - Kg[:, :, None] * Hm[:, None, :]
            P_new = IKH @ P @ IKH.transpose(0, 2, 1) + R[i] * Kg[:, :, None] * Kg[:, None, :]
            P = np.where(use[:, None, None], 0.5 * (P_new + P_new.transpose(0, 2, 1)), P)
            rejected = np.where(use, 0, rejected + 1)
            for m in range(K):
                H_[m].innovation[i], H_[m].innovation_var[i], H_[m].nis[i] = nu[m], S[m], d2[m]
                H_[m].used[i] = use[m]
                H_[m].x_filt[i], H_[m].P_filt[i] = x[m], P[m]
            bad = ~(np.all(np.isfinite(x), axis=1) & np.all(np.isfinite(P), axis=(1, 2)))
            if bad.any():   # a diverged member: freeze it at a harmless state, its likelihood is −inf
                for m in np.flatnonzero(bad):
                    H_[m].innovation_var[i:] = np.nan
                x[bad], P[bad] = x0[bad], P0[bad]
    return H_


def rts_smooth(hist: FilterHistory) -> tuple[np.ndarray, np.ndarray]:
    """Rauch-Tung-Striebel backward pass over a stored forward pass: (x_s (N, n+1), P_s (N, n, n)).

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


# --------------------------------------------------------------------------- starts: the seed and the blind bank


@dataclass(frozen=True)
class Hypothesis:
    """One start of the filter: ``label``, ``x0`` (13,) nominal at the first reading, ``P0`` (12, 12)."""

    label: str
    x0: np.ndarray
    P0: np.ndarray


def seed_hypothesis(seed, arc: Arc, inertia: dyn.Inertia, k: float) -> Hypothesis:
    """The start of a DE seed (`smoother.seed.SeedResult`: ``x0`` at ``t0_s``, ``m_body_Am2``, offsets ``c``).

    Brought to the first reading with the same physics if ``t0_s`` differs; bias ``c/k``;
    covariance `SEED_SIGMA` (why not the seed's own: `seed_prior` and docs/design/ekf.md).
    """
    t0 = arc.t_s[0]
    x7 = np.asarray(seed.x0, dtype=float).copy()
    m = np.asarray(seed.m_body_Am2, dtype=float)
    if abs(seed.t0_s - t0) > 1e-9:
        n = max(1, int(math.ceil(abs(t0 - seed.t0_s) / 1.0)))
        ts = np.linspace(seed.t0_s, t0, n + 1)
        b, r = arc.env_at(ts)
        for j in range(n):
            x7 = dyn.rk4_step(x7, ts[j + 1] - ts[j], m, b[j], b[j + 1], r[j], r[j + 1], np.zeros(3), inertia)
            x7[:4] /= np.linalg.norm(x7[:4])
    sig = SEED_SIGMA
    P0 = np.diag(np.repeat([sig["att_rad"] ** 2, sig["rate_rad_s"] ** 2, sig["dipole_Am2"] ** 2,
                            sig["bias_nT"] ** 2], 3))
    return Hypothesis("seed", np.concatenate([x7, m, np.asarray(seed.c, dtype=float) / k]), P0)


@dataclass(frozen=True)
class SeedPrior:
    """A seed's own least-squares covariance mapped to the filter's error state at its ``t0_s``.

    ``x0`` (13,) (q, ω rad/s, m A m², ΔB nT for the filter's k); ``P0`` (12, 12);
    ``residual_rms`` (sensor units) and ``correlation_readings`` of the fit's residuals;
    ``n_readings`` of the sub-arc ``covered_s`` long.
    """

    t0_s: float
    x0: np.ndarray
    P0: np.ndarray
    residual_rms: float
    correlation_readings: float
    n_readings: int
    covered_s: float


def seed_prior(seed, arc: Arc, inertia: dyn.Inertia, k: float, sigma_meas: float,
               step_s: float | None = None) -> SeedPrior:
    """Gauss-Newton covariance of a DE seed on its own sub-arc, as a candidate prior for the filter.

    The seed (`smoother.seed.SeedResult`) fitted ``z = [rotation vector, ω deg/s, m]``
    and, in closed form, ``k`` and ``c`` to the readings of its first ``covered_s``.
    The covariance of ``(z, c, k)`` is ``s² τ (JᵀJ)⁻¹`` at the seed's solution: J the
    central-difference Jacobian of its residuals (propagated with `seed.propagate`),
    s² the residual variance (at least the noise's), τ their integrated
    autocorrelation time; ``k`` is marginalised (the filter has its own) and the rest
    mapped to θ, ω (rad/s), m and ΔB = c/k.  Measured (docs/design/ekf.md): in the right
    basin its attitude NEES is 0.7-18, and its sigma about the field 1-11 deg, so the
    filter does not use it as its prior (`SEED_SIGMA` does better); kept as a diagnostic
    of how much a seed's sub-arc knows.
    """
    from . import seed as seedmod
    from .settings import SeedSettings

    step = step_s if step_s is not None else SeedSettings().step_s
    t0 = float(seed.t0_s)
    sub = arc.slice(t0, t0 + float(seed.covered_s))
    prop = seedmod.step_grid(sub, step)
    q0 = np.asarray(seed.x0[:4], dtype=float)
    rv = att.to_rotvec(q0)
    z0 = np.concatenate([rv, np.degrees(seed.x0[4:7]), np.asarray(seed.m_body_Am2, dtype=float)])
    h = np.array([1e-5] * 3 + [1e-4] * 3 + [1e-5] * 3)
    zz = np.vstack([z0, z0 + np.diag(h), z0 - np.diag(h)])
    x_all, m_all = seedmod.decode(zz)
    x_all[:, :4] = np.vstack([q0] + [att.from_rotvec(v) for v in zz[1:, :3]])   # no folding near |θ| = π
    b = seedmod.body_field_at_readings(seedmod.propagate(x_all, prop, m_all, inertia), prop, sub)   # (19, n)
    oh = sub.onehot()
    k_s, c_s = float(seed.k), np.asarray(seed.c, dtype=float)
    r = sub.y - k_s * b[0] - oh @ c_s
    J = np.empty((sub.n, 13))
    J[:, :9] = -k_s * (b[1:10] - b[10:19]).T / (2.0 * h)
    J[:, 9:12] = -oh
    J[:, 12] = -b[0]
    s2 = max(float(r @ r) / max(sub.n - 13, 1), sigma_meas ** 2)
    tau = autocorrelation_time(r)
    cov = (s2 * tau * np.linalg.pinv(J.T @ J))[:12, :12]
    G = np.zeros((N_ERR, 12))
    for j in range(3):       # θ (q = q(θ) ⊗ q0) per unit of the rotation vector
        d = np.zeros(3)
        d[j] = 1e-6
        G[TH, j] = (att.error_rotvec(att.from_rotvec(rv + d), q0)
                    - att.error_rotvec(att.from_rotvec(rv - d), q0)) / 2e-6
    G[W, 3:6] = np.eye(3) * math.pi / 180.0
    G[M, 6:9] = np.eye(3)
    G[B, 9:12] = np.eye(3) / k
    P0 = G @ cov @ G.T
    c = (oh.T @ (sub.y - k * b[0])) / np.maximum(oh.sum(0), 1)     # offsets re-solved at the filter's k
    x0 = np.concatenate([q0, seed.x0[4:7], seed.m_body_Am2, c / k])
    return SeedPrior(t0_s=t0, x0=x0, P0=0.5 * (P0 + P0.T), residual_rms=float(np.sqrt(np.mean(r * r))),
                     correlation_readings=tau, n_readings=int(sub.n), covered_s=float(seed.covered_s))


def blind_hypotheses(arc: Arc, calibration: ScaleCalibration, k: float, inertia: dyn.Inertia, settings: EkfSettings,
                     sigma_meas: float | None = None) -> list[Hypothesis]:
    """Starts that need no seed: the attitude about the first measured field direction, sampled.

    From the attitude-independent calibration the body-frame field ``b(t)`` is known
    (`calibration.body_field`).  At its first instant t_c, ``A b̂_gcrf = b̂_body`` fixes the
    attitude up to a roll α about the field; ``settings.roll_hypotheses`` rolls are taken,
    equally spaced.  For each, the body rate is fitted to the field's motion in the body
    over the first ``settings.rate_window_s``: ω(t_c) minimising
    ``Σ |b̂_body(t) − A(q(t)) b̂_gcrf(t)|²`` with q(t), ω(t) propagated by `dynamics.rk4_step`
    (no dipole: its torque turns the rate by up to ``σ_m |B| T / J_min`` over the window T,
    which is added to the rate's variance), by
    Levenberg-Marquardt from ``ω⊥ = −b̂ × db̂/dt`` plus a ladder of values along the field
    (the component the field's direction alone does not show), the best kept.  Its 1-sigma
    comes from the fit.  Covariance: roll half the spacing, 2 deg across the field
    (`BLIND_SIGMA`), the calibration's bias sigma widened by its drift allowance.
    Returned best fit first; each at the first reading.
    """
    bf = body_field(arc, calibration, sigma_meas)
    t0 = arc.t_s[0]
    win = bf.t_s <= bf.t_s[0] + settings.rate_window_s
    if win.sum() < 6:
        win = np.arange(len(bf.t_s)) < 6
    tw, bb, bg = bf.t_s[win], bf.b_body_nT[win], bf.b_gcrf_nT[win]
    rw = arc.r_gcrf_km[np.clip(np.searchsorted(arc.t_s, tw), 0, arc.n - 1)]
    ub = bb / np.linalg.norm(bb, axis=1, keepdims=True)
    ug = bg / np.linalg.norm(bg, axis=1, keepdims=True)
    # the rolls: q_c with A(q_c) ûg = ûb, rotated about ûb (a body vector: left-multiplied)
    r_align, _ = Rotation.align_vectors(ub[:1], ug[:1])      # body from GCRF: maps ûg onto ûb
    q_align = att.from_scipy(r_align)
    n_roll = int(settings.roll_hypotheses)
    alphas = 2.0 * math.pi * np.arange(n_roll) / n_roll
    q_c = np.asarray(att.multiply(att.from_rotvec(alphas[:, None] * ub[0][None, :]),
                                  np.broadcast_to(q_align, (n_roll, 4))))
    j = min(3, len(tw) - 1)
    w_perp = -np.cross(ub[0], (ub[j] - ub[0]) / max(tw[j] - tw[0], 1e-9))

    step = dyn.casadi_model(inertia).step            # the RK4 step of `dynamics`, one call per batch

    def residuals(w_: np.ndarray, q_: np.ndarray) -> np.ndarray:      # (P, 3) -> (P, 3 n)
        x = np.concatenate([q_, w_], axis=1)
        f = step.map(len(x))
        zero = np.zeros((3, len(x)))
        out = np.empty((len(x), len(tw), 3))
        out[:, 0] = ub[0] - np.asarray(att.rotate(x[:, :4], ug[0]))
        xt = x.T
        for i in range(1, len(tw)):
            # steps no longer than the filter's (the vectors lie further apart where the calibration
            # dropped readings); field and position linear over the interval
            n_sub = max(1, math.ceil((tw[i] - tw[i - 1]) / settings.max_step_s - 1e-9))
            h = (tw[i] - tw[i - 1]) / n_sub
            for sub in range(n_sub):
                u0, u1 = sub / n_sub, (sub + 1) / n_sub
                xt = f(xt, h, zero, (1 - u0) * bg[i - 1] + u0 * bg[i], (1 - u1) * bg[i - 1] + u1 * bg[i],
                       (1 - u0) * rw[i - 1] + u0 * rw[i], (1 - u1) * rw[i - 1] + u1 * rw[i], zero).full()
            xt[:4] /= np.linalg.norm(xt[:4], axis=0, keepdims=True)
            out[:, i] = ub[i] - np.asarray(att.rotate(xt[:4].T, ug[i]))
        return out.reshape(len(x), -1)

    def fit(w: np.ndarray, q_: np.ndarray, iterations: int):
        """Levenberg-Marquardt on the rates of many starts at once: (w, cost, covariance)."""
        w = w.copy()
        lam = np.full(len(w), 1e-3)
        res = residuals(w, q_)
        cost = np.sum(res * res, axis=1)
        hstep = 1e-6
        JtJ = np.tile(np.eye(3), (len(w), 1, 1))
        for _ in range(iterations):
            pert = np.concatenate([w + hstep * np.eye(3)[a] for a in range(3)])
            rp = residuals(pert, np.tile(q_, (3, 1))).reshape(3, len(w), -1)
            J = np.moveaxis((rp - res[None]) / hstep, 0, -1)          # (P, 3n, 3)
            JtJ = np.einsum("pni,pnj->pij", J, J)
            A = JtJ + lam[:, None, None] * np.eye(3) * np.maximum(np.einsum("pii->pi", JtJ), 1e-12)[:, :, None]
            dw = -np.linalg.solve(A, np.einsum("pni,pn->pi", J, res)[..., None])[..., 0]
            res_new = residuals(w + dw, q_)
            cost_new = np.sum(res_new * res_new, axis=1)
            with np.errstate(invalid="ignore"):
                ok = (cost_new < cost) & (np.linalg.norm(w + dw, axis=1) <= BLIND_MAX_RATE_RAD_S)
            w[ok], res[ok], cost[ok] = w[ok] + dw[ok], res_new[ok], cost_new[ok]
            lam = np.where(ok, lam * 0.3, lam * 10.0)
        s2 = cost / max(res.shape[1] - 3, 1)
        return w, cost, s2[:, None, None] * np.linalg.pinv(JtJ)

    # the rate hardly depends on the roll (only through the field's slow turn in GCRF and the
    # gravity gradient): the ladder along the field is searched at the first roll, then each
    # roll refines the best rung
    along = np.radians(np.arange(-4.0, 4.01, 1.0))
    w_l, cost_l, _ = fit(w_perp[None, :] + along[:, None] * ub[0][None, :], np.repeat(q_c[:1], len(along), 0), 10)
    w_best, cost_best, cov_best = fit(np.tile(w_l[np.argmin(cost_l)], (n_roll, 1)), q_c, 4)
    # back to the first reading with the fitted rate (kinematics only: t_c − t0 is a few seconds)
    q0 = np.asarray(att.multiply(att.from_rotvec(-w_best * (tw[0] - t0)), q_c))
    s = BLIND_SIGMA
    # the unmodelled dipole turns the rate over the window by up to σ_m |B| T / J_min
    j_min = float(np.min(np.linalg.eigvalsh(inertia.J)))
    rate_floor = s["dipole_Am2"] * float(np.mean(np.linalg.norm(bg, axis=1))) / NT_PER_T \
        * (tw[-1] - tw[0]) / j_min
    roll_sd = math.pi / n_roll
    u = ub[0]
    P_att = roll_sd ** 2 * np.outer(u, u) + s["att_perp_rad"] ** 2 * (np.eye(3) - np.outer(u, u))
    bias = calibration.offsets / k
    sd_bias = np.sqrt(np.asarray(calibration.sigma_bias_nT) ** 2 + s["bias_drift_nT"] ** 2)
    out = []
    for i in np.argsort(cost_best):
        P0 = np.zeros((N_ERR, N_ERR))
        P0[TH, TH] = P_att
        P0[W, W] = cov_best[i] + np.eye(3) * max(rate_floor, s["rate_floor_rad_s"]) ** 2
        P0[M, M] = np.eye(3) * s["dipole_Am2"] ** 2
        P0[B, B] = np.diag(sd_bias ** 2)
        x0 = np.concatenate([q0[i] / np.linalg.norm(q0[i]), w_best[i], np.zeros(3), bias])
        out.append(Hypothesis(f"roll{math.degrees(alphas[i]):.0f}", x0, P0))
    return out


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


def log_likelihood(hist: FilterHistory, start: int = 0) -> float:
    """Gaussian log-likelihood of the innovations from row ``start``, ``−½ Σ (ν²/S + ln 2πS)``.

    A gated reading counts as 6 sigma; a non-finite filter scores −inf.
    """
    nis = np.where(hist.used, hist.nis, GATE_SIGMA ** 2)[start:]
    v = hist.innovation_var[start:]
    out = float(-0.5 * np.sum(nis + np.log(2.0 * np.pi * v)))
    return out if math.isfinite(out) else -math.inf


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


# --------------------------------------------------------------------------- the bank and the entry point


def _burn_in_stop(arc: Arc, burn_in_s: float) -> int:
    return int(min(arc.n, max(2, np.searchsorted(arc.t_s, arc.t_s[0] + burn_in_s, side="right"))))


def run_ekf(arc: Arc, inertia: dyn.Inertia, settings: EkfSettings, k, seed=None, rts: bool = False,
            progress=None, calibration: ScaleCalibration | None = None,
            models: tuple[str, ...] | None = None) -> Estimate:
    """Estimate the attitude over an arc with the multiplicative EKF (and, with ``rts``, the RTS smoother).

    ``k`` the scale (sensor units per nT), a float or a `ScaleCalibration`
    (then its ``sigma_k`` is reported and its offsets start the blind hypotheses).
    ``seed`` a `smoother.seed.SeedResult` (state, dipole and offsets ``c`` at
    ``t0_s``; bias ``c/k``) or None.

    Starts: with ``settings.start_bank = "auto"`` the candidates are the seed (if
    any) and the `blind_hypotheses`; each runs over the first ``burn_in_s`` and the
    one whose innovations are likeliest over the burn-in's second half
    (`log_likelihood`) goes on; the seed keeps its place unless beaten by more than
    `START_LL_MARGIN`.  A seed that fits its sub-arc in the wrong basin (the DE's
    120 s do not always tell them apart) loses to a blind roll once the dynamics
    have had time to show it.  With
    ``"off"`` a seeded run is the seed alone and a blind one starts at the identity
    with zero rate (the published filter's gamble).  Models: with ``dipole_model =
    "auto"`` the walk, quiet and panel filters (or the ``models`` named) all run over
    the whole arc from the chosen start and the likeliest is returned.  Both choices use the data they are
    scored on (as the seed does), so the returned filter is causal given its start
    and its model, not in the choice of them.

    Returns an `Estimate` (method ``ekf`` or ``ekf-rts``) at every reading:
    filtered (posterior) or smoothed state, the 3x3 attitude-error covariance,
    rate sigmas, bias and the total dipole (with the faces' part) as time series
    (a knot every ~10 s), residuals ``y − ŷ`` of that state, and in ``stats`` the
    NIS summary (`nis_summary`), the innovations' RMS, the log-likelihoods of the
    starts and models tried, the wall time and the filter's settings.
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
    if calibration is None and (seed is None or settings.start_bank == "auto"):
        calibration = calibrate_scale(arc, sigma_meas)
    grid = step_grid(arc, settings.max_step_s)
    models = _models(settings, models)

    # -- the start
    hyps: list[Hypothesis] = []
    if seed is not None:
        hyps.append(seed_hypothesis(seed, arc, inertia, k))
    if settings.start_bank == "auto":
        hyps += blind_hypotheses(arc, calibration, k, inertia, settings, sigma_meas)
    elif seed is None:
        s = IDENTITY_SIGMA
        P0 = np.diag(np.repeat([s["att_rad"] ** 2, s["rate_rad_s"] ** 2, s["dipole_Am2"] ** 2, s["bias_nT"] ** 2], 3))
        hyps.append(Hypothesis("identity", np.concatenate([[0, 0, 0, 1.0], np.zeros(6), calibration.offsets / k]),
                               P0))
    base = models[0]
    stop = _burn_in_stop(arc, settings.burn_in_s)
    start_ll = {}
    burn = None
    if len(hyps) > 1:
        starts = [base.extend(h.x0, h.P0) for h in hyps]
        bank = filter_bank(arc, inertia, base, k, np.stack([s_[0] for s_ in starts]),
                           np.stack([s_[1] for s_ in starts]), sigma_meas, grid, stop)
        scored = []
        for h, hist_h in zip(hyps, bank):
            # scored on the second half of the burn-in: starts that reached the same basin differ
            # there by noise, while the first half mostly measures how wide their priors were
            start_ll[h.label] = log_likelihood(hist_h, start=stop // 2)
            scored.append((start_ll[h.label], h, hist_h))
        top = max(r[0] for r in scored)
        # the seed keeps its place unless a blind start explains the data clearly better
        tied = [r for r in scored if r[0] >= top - START_LL_MARGIN and r[1].label == "seed"]
        _, chosen, burn = tied[0] if tied else max(scored, key=lambda r: r[0])
    else:
        chosen = hyps[0]
    wall_start = time.perf_counter() - wall0

    # -- the model(s), over the whole arc from the chosen start
    runs = []
    for mdl in models:
        x0, P0 = mdl.extend(chosen.x0, chosen.P0)
        if burn is not None and mdl is base:
            rest = filter_forward(arc, inertia, mdl, k, burn.x_filt[-1], burn.P_filt[-1], sigma_meas, grid, stop,
                                  None, progress) if stop < arc.n else None
            hist = burn if rest is None else FilterHistory.concatenate([burn, rest])
        else:
            hist = filter_forward(arc, inertia, mdl, k, x0, P0, sigma_meas, grid, progress=progress)
        runs.append((log_likelihood(hist), mdl, hist))
    ll, model, hist = max(runs, key=lambda r: r[0])
    wall_filter = time.perf_counter() - wall0
    finite = bool(np.all(np.isfinite(hist.x_filt)))
    xs, Ps = rts_smooth(hist) if rts and finite else (hist.x_filt, hist.P_filt)
    wall_total = time.perf_counter() - wall0

    q = att.continuous_sign(xs[:, 0:4])
    yhat = dyn.reading(q, arc.b_gcrf_nT + (xs[:, model.layout.nominal(model.layout.field)]
                                           if model.layout.field is not None else 0.0),
                       arc.onehot(), k, xs[:, 10:13])
    sd = np.sqrt(np.maximum(np.diagonal(Ps, axis1=1, axis2=2), 0.0))
    dipole = xs[:, 7:10].copy()
    if model.layout.faces is not None:
        at = grid.at
        dipole += panel_dipole(q, grid.sun_gcrf[at], grid.lit[at], xs[:, model.layout.nominal(model.layout.faces)],
                               model.normals)
    summary = _finite_or_none(nis_summary(hist.nis, hist.used))
    status, success = _status(xs, summary)
    innov_used = hist.innovation[hist.used]
    stats = {
        "wall_s": wall_total, "wall_start_s": wall_start, "wall_filter_s": wall_filter,
        "wall_smoother_s": wall_total - wall_filter,
        "readings": int(arc.n), "init": "seed" if seed is not None else "blind", "start": chosen.label,
        "start_log_likelihood": start_ll, "burn_in_readings": int(stop) if start_ll else 0,
        "model": model.name, "model_log_likelihood": {r[1].name: r[0] for r in runs},
        "innovation_rms": float(np.sqrt(np.mean(innov_used ** 2))) if len(innov_used) else None,
        "gated": int((~hist.used).sum()), "log_likelihood": ll,
        **summary,
        "settings": {"sigma_torque_Nm": settings.sigma_torque_Nm, "sigma_dipole_Am2": model.sigma_dipole_Am2,
                     "sigma_dipole_accel": model.sigma_dipole_accel, "sigma_bias_nT": settings.sigma_bias_nT,
                     "field_error_nT": settings.field_error_nT, "max_step_s": settings.max_step_s,
                     "dipole_model": settings.dipole_model, "start_bank": settings.start_bank,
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
        dipole_Am2=_series(arc.t_s, dipole, sd[:, M]),
        residual=np.asarray(arc.y, dtype=float) - yhat, sigma_meas=sigma_meas,
        status=status, success=success, stats=stats)
    est.history = hist  # the forward pass, for diagnostics and benchmarks (not part of the Estimate's fields)
    est.model = model
    return est
