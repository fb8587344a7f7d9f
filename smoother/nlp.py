"""The multiple-shooting NLP of one arc in CasADi, solved by IPOPT (its covariance: `covariance`).

Unknowns (all scaled to order one, see `_Scales`):

- node states ``x_j = (q_j, ω_j)`` every ``shooting_interval_s`` (q free in
  norm: the continuity constraints carry it from the first node, which alone
  gets ``|q_0| = 1``; the readings and gravity gradient normalise q inside);
- the scale ``k`` and the offsets ``c = k ΔB`` (sensor units) at bias knots;
- the residual dipole at dipole knots (none, constant, or piecewise linear);
- optionally a constant process-noise torque per interval with a Gaussian prior;
- optionally the field the IGRF misses, a Gauss-Markov vector in GCRF at
  field-error knots (``field_error_nT > 0``), added to the model field at the readings.

Each shooting interval is integrated by P equal RK4 steps (`dynamics.rk4_step`),
none longer than ``max_step_s`` nor turning the body more than ``max_step_deg``
at the fastest rate of the initial guess (`integration_step`); the states at
the readings, and at the step ends, are read off the steps by cubic Hermite
interpolation with the dynamics' derivatives at both ends (S slots per
interval, padded so all intervals have the same shape), and the readings are
`dynamics.reading` there.  With every slot's data a parameter, the NLP
depends only on ``(M, S, P, knots)`` and is built once per shape and reused
(across continuation stages, windows and sweeps: `_SOLVERS`).

Objective: ½‖E‖² with E the stacked residuals: readings ``(y − ŷ)/σ`` through a
pseudo-Huber square-root kernel when ``robust = huber``, the dipole's
random-walk priors between knots, the offsets' (a walk, or an integrated walk: a
prior on each change of slope, ``bias_process``), the torque prior, the field error's
Gauss-Markov prior and the arrival cost of a window.  The Hessian is
Gauss-Newton (``JᵀJ``) by default, exact on request.
"""

from __future__ import annotations

import dataclasses
import os
import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np
import scipy.sparse as sp

from . import dynamics as dyn
from .arc import Arc
from .errors import SmootherError
from .settings import SmootherSettings
from .sun import sun_and_light

W_SCALE_RAD_S = 0.01       # rate unknowns in units of 0.57 deg/s
C_SCALE = 100.0            # offsets k·ΔB in units of 100 sensor units
M_SCALE_AM2 = 0.01         # dipole unknowns in units of 0.01 A m^2
FE_SCALE_NT = 10.0         # field-error unknowns in units of 10 nT


@dataclass(frozen=True)
class Layout:
    """Step and slot layout of an arc: M shooting intervals of P RK4 steps and S slots.

    ``node_t_s`` (M+1,); ``step_s`` (M,) the length of each interval's P equal
    steps; ``slot_t_s`` (M, S) slot times, in order; ``reading`` (M, S) index
    of the reading at each slot or -1; ``slot_step`` (M, S) the step each slot
    lies in and ``slot_frac`` (M, S) its fraction of that step.  The slots are
    the readings and the step ends (the trajectory between readings, for warm
    starts), padded with copies of the interval's end.
    """

    node_t_s: np.ndarray
    step_s: np.ndarray
    slot_t_s: np.ndarray
    reading: np.ndarray
    slot_step: np.ndarray
    slot_frac: np.ndarray
    P: int

    @property
    def M(self) -> int:
        return self.slot_t_s.shape[0]

    @property
    def S(self) -> int:
        return self.slot_t_s.shape[1]


def _step_ends(node_t_s: np.ndarray, P: int) -> np.ndarray:
    """Times (M, P+1) of the ends of each interval's P equal steps, the interval's own nodes first and last."""
    ends = node_t_s[:-1, None] + np.diff(node_t_s)[:, None] * np.arange(P + 1)[None, :] / P
    ends[:, -1] = node_t_s[1:]
    return ends


def make_layout(t_s: np.ndarray, interval_s: float, max_step_s: float, t_start_s: float | None = None,
                t_stop_s: float | None = None) -> Layout:
    """Cut the span of the reading times ``t_s`` into shooting intervals, RK4 steps and slots."""
    t0 = float(t_s[0] if t_start_s is None else t_start_s)
    t1 = float(t_s[-1] if t_stop_s is None else t_stop_s)
    M = max(1, int(np.ceil((t1 - t0) / interval_s - 1e-9)))
    nodes = t0 + (t1 - t0) * np.arange(M + 1) / M
    P = max(1, int(np.ceil((t1 - t0) / M / max_step_s - 1e-9)))
    h = np.diff(nodes) / P
    ends = _step_ends(nodes, P)
    which = np.clip(np.searchsorted(nodes, t_s, side="right") - 1, 0, M - 1)
    rows = []
    for j in range(M):
        idx = np.nonzero(which == j)[0]
        ts = np.concatenate([t_s[idx], ends[j, 1:]])
        rs = np.concatenate([idx, -np.ones(P, dtype=int)])
        order = np.lexsort((rs < 0, ts))                 # by time, a reading before a step end at its time
        ts, rs = ts[order], rs[order]
        dup = np.concatenate([[False], (np.diff(ts) < 1e-9) & (rs[1:] < 0)])
        rows.append((ts[~dup], rs[~dup]))
    S = max(len(ts) for ts, _ in rows)
    st = np.repeat(nodes[1:, None], S, axis=1)
    rd = -np.ones((M, S), dtype=int)
    for j, (ts, rs) in enumerate(rows):
        st[j, :len(ts)], rd[j, :len(ts)] = ts, rs
    pos = (st - nodes[:-1, None]) / h[:, None]
    step = np.clip(np.floor(pos + 1e-9).astype(int), 0, P - 1)
    frac = np.clip(pos - step, 0.0, 1.0)
    return Layout(node_t_s=nodes, step_s=h, slot_t_s=st, reading=rd, slot_step=step, slot_frac=frac, P=P)


def slot_coefficients(layout: Layout) -> tuple[np.ndarray, np.ndarray]:
    """Hermite weights (M, S, P+1) of each slot's state on its interval's step-end states and their derivatives.

    A slot in step p at fraction s gets ``h00(s), h01(s)`` on the states at
    ends p and p+1 and ``h h10(s), h h11(s)`` on their derivatives
    (`dynamics.hermite_basis`).
    """
    M, S, P = layout.M, layout.S, layout.P
    h00, h10, h01, h11 = dyn.hermite_basis(layout.slot_frac)
    h = layout.step_s[:, None]
    a = np.zeros((M, S, P + 1))
    b = np.zeros((M, S, P + 1))
    jj, ss = np.meshgrid(np.arange(M), np.arange(S), indexing="ij")
    p = layout.slot_step
    a[jj, ss, p], a[jj, ss, p + 1] = h00, h01
    b[jj, ss, p], b[jj, ss, p + 1] = h * h10, h * h11
    return a, b


def integration_step(settings: SmootherSettings, rate_rad_s: float) -> float:
    """RK4 step bound: ``max_step_s``, and no more than ``max_step_deg`` of rotation at ``rate_rad_s``."""
    rate = max(float(rate_rad_s), 1e-12)
    return float(min(settings.max_step_s, np.radians(settings.max_step_deg) / rate))


def with_step_for(settings: SmootherSettings, x_traj: np.ndarray) -> SmootherSettings:
    """``settings`` with ``max_step_s`` cut to the `integration_step` of the fastest rate of states (N, 7)."""
    rate = float(np.max(np.linalg.norm(np.atleast_2d(x_traj)[:, 4:7], axis=1)))
    return dataclasses.replace(settings, max_step_s=integration_step(settings, rate))


def knot_times(t0_s: float, t1_s: float, spacing_s: float) -> np.ndarray:
    """Knots spanning [t0, t1] no more than ``spacing_s`` apart (at least two)."""
    n = max(1, int(np.ceil((t1_s - t0_s) / spacing_s - 1e-9)))
    return t0_s + (t1_s - t0_s) * np.arange(n + 1) / n


def hat_weights(t_s: np.ndarray, knots_s: np.ndarray) -> np.ndarray:
    """Linear-interpolation weights (len(t), len(knots)) of piecewise-linear functions."""
    W = np.zeros((len(t_s), len(knots_s)))
    if len(knots_s) == 1:
        W[:] = 1.0
        return W
    j = np.clip(np.searchsorted(knots_s, t_s, side="right") - 1, 0, len(knots_s) - 2)
    f = np.clip((t_s - knots_s[j]) / (knots_s[j + 1] - knots_s[j]), 0.0, 1.0)
    W[np.arange(len(t_s)), j] = 1.0 - f
    W[np.arange(len(t_s)), j + 1] = f
    return W


@dataclass(frozen=True)
class Model:
    """The parameter models of one solve: which knots exist, and the priors."""

    dipole: str                 # none | constant | linear
    dipole_knots_s: np.ndarray  # (nm,)
    bias_knots_s: np.ndarray    # (nc,)
    torque: bool
    normals: tuple = ()         # unit outward normals of the faces with a panel dipole (panels model), body axes
    field_knots_s: np.ndarray = field(default_factory=lambda: np.zeros(0))   # (nf,) field-error knots; none: off
    bias_integrated: bool = False   # the offsets an integrated random walk (a prior on their curvature), not a walk

    @property
    def n_faces(self) -> int:
        return len(self.normals)

    @property
    def n_field(self) -> int:
        return len(self.field_knots_s)


def dipole_densities(settings: SmootherSettings) -> tuple[float, float]:
    """The dipole's walk density (A m²/√s) and integrated-walk density (A m²/s^1.5, 0: none) of the settings.

    Without the faces the walk alone (``sigma_dipole_Am2``); with them
    (``panels = "on"``) the [ekf] panels model's slow walk plus a drifting rate; unresolved
    ``"auto"`` counts as the walk (`choose_panels` resolves it).
    """
    if settings.panels == "on":
        return settings.panels_sigma_dipole_Am2, settings.panels_sigma_dipole_accel
    return settings.sigma_dipole_Am2, 0.0


def _pseudo_huber_root(r, delta):
    """Square-root kernel: ½ e² = δ² (sqrt(1 + (r/δ)²) − 1), sign of r kept (Triggs et al. 2000).

    Written as e = r sqrt(2 / (1 + sqrt(1 + (r/δ)²))), the same function without the
    cancellation of sqrt(1 + u²) − 1: in the form sign(r) sqrt(2ρ) that difference
    rounds to zero for |r| < ~5e-8 δ, and a reading that close to its prediction
    got e = 1e-150 and a derivative of ~1e145 (seen once in 50 1-h arcs: a
    covariance of 1e-137 deg and an IPOPT stop at "acceptable level").
    """
    return r * ca.sqrt(2.0 / (1.0 + ca.sqrt(1.0 + (r / delta) ** 2)))


def irls_row_scale(r, delta):
    """The factor sqrt(2a / (1 + a)), a = sqrt(1 + (r/δ)²), from a row of `_pseudo_huber_root`'s Jacobian
    to the row iteratively reweighted least squares gives the reading.

    The Gauss-Newton Hessian of ½ e(r)² weighs a reading's row by e'(r)² = (1 + a) / (2a²); IRLS by
    ψ(r)/r = 1/a, the weight of the quadratic that majorises the kernel at r.  Both are 1 for an inlier;
    for |r| >> δ the root's weight is half of IRLS's, so that its step moves a residual by 2r where the
    kernel is linear: it flips the residual's sign instead of removing it.  Across a continuation stage's
    new span, tens of sigma off in the open-loop prediction, the solve then crept down the cost by
    ~15 % an iteration with full steps (the 24-h case's first window, 35 iterations of its 3840-s stage;
    with IRLS rows 10, docs/design/smoother.md).  Only the Hessian changes: the cost, its gradient, the
    optimum and the covariance (`linear_jacobians`, the root's Jacobian) are the same.
    """
    a = ca.sqrt(1.0 + (r / delta) ** 2)
    return ca.sqrt(2.0 * a / (1.0 + a))


@dataclass
class _Problem:
    """One built NLP (a shape) with its solver and helper functions.

    ``residual_fn``, ``slots_fn`` and ``g_fn`` take the unlifted unknowns w
    and the parameters; `linear_jacobians` gives their Jacobians with
    respect to w as scipy sparse matrices.
    """

    solver: ca.Function
    n_w: int
    n_g: int
    index: dict
    residual_fn: ca.Function
    slots_fn: ca.Function
    g_fn: ca.Function
    expand_fn: ca.Function
    pnames: list
    pshapes: list
    patterns: dict = field(default_factory=dict, repr=False)
    wshapes: dict = field(default_factory=dict, repr=False)
    symbols: dict = field(default_factory=dict, repr=False)
    cost_history: list = field(default_factory=list)
    build_s: float = 0.0
    _lazy: dict = field(default_factory=dict, repr=False)

    def linear_jacobians(self, w, p) -> tuple[sp.csr_matrix, sp.csc_matrix, sp.csr_matrix]:
        """J (of the stacked residuals E), G (of the continuity and norm constraints) and Jx (of the slot
        states, vec of (7, M S)) with respect to w: the covariances' linearisation.

        One derivative pass through the intervals gives all three: each interval's dense Jacobian block
        (`_make_interval_functions`, mapped), placed block-diagonally and chained through the inputs'
        dependence on the lifted unknowns, then through the copies (d wfull / d w).  Every derivative is
        CasADi's; what is assembled here is only where the blocks go.
        """
        if "linear" not in self._lazy:
            self._lazy["linear"] = _linear_parts(*self.symbols["lin"])
        L = self._lazy["linear"]
        wf = np.array(self.expand_fn(w, p)).ravel()[:L["n_lifted"]]    # w, its copies (no lifted residuals)
        ins = L["inputs"](wf, p)
        A = sp.csc_matrix(ins[-1].sparse())                # d (x0, m, tau, k, c, d, fe) per interval / d wfull
        vals, Jb = (np.array(v) for v in L["map"](*ins[:-1]))
        M, S, n_in = L["M"], L["S"], L["n_in"]
        n_out = 7 + 8 * S
        # block-diagonal: row m n_out + o holds interval m's output o against its inputs m n_in .. m n_in + n_in - 1
        cols = np.repeat(n_in * np.arange(M), n_out * n_in) + np.tile(np.arange(n_in), n_out * M)
        block = sp.csr_matrix((Jb.reshape(n_out, M, n_in).transpose(1, 0, 2).ravel(), cols,
                               np.arange(0, n_out * M * n_in + 1, n_in)), shape=(n_out * M, n_in * M))
        out = (block @ A).tocsr()                          # d (x_end, e, vec xs) per interval / d wfull
        first = n_out * np.arange(M)[:, None]
        x_end = vals[:7]
        e_raw = vals[7:7 + S]
        dg_dx, dg_dw, de_de, J_prior = (sp.csc_matrix(v.sparse()) for v in L["tail"](wf, p, x_end, e_raw))
        G = dg_dx @ out[(first + np.arange(7)).ravel()] + dg_dw
        J = sp.vstack([de_de @ out[(first + 7 + np.arange(S)).ravel()], J_prior])
        Jx = out[(first + 7 + S + np.arange(7 * S)).ravel()]
        D = sp.csc_matrix(L["expand"](w, p).sparse())
        return (J @ D).tocsr(), (G @ D).tocsc(), (Jx @ D).tocsr()

    def strip(self) -> None:
        """Drop the solver and the CasADi functions, keeping the layout attributes (n_w, index, ...).

        A solution that has handed on all that is read of it needs no more: a fresh
        window's continuation answer once its nodes start the window's own solve
        (`windows._from_scratch`), whose references would otherwise keep the
        continuation's problem alive while the window's is built.
        """
        self.solver = self.residual_fn = self.slots_fn = self.g_fn = self.expand_fn = None
        self.symbols, self._lazy = {}, {}


_SOLVERS: dict = {}
#: Built problems kept (least recently used dropped first): a sweep worker grew to 2 GB unbounded, and one
#: 1-h panels problem holds ~0.3 GB built plus ~0.2 GB after a solve and ~0.1 GB of covariance Jacobians
#: (measured 2026-12-16).  A window's warm stages use three shapes, a continuation five or six.
MAX_CACHED_PROBLEMS = 8


#: Interval functions by (inertia, S, P, normals): a continuation's stages share their slots and steps per
#: interval (a 1-h arc's five stages: two shapes), each ~0.13 s to build.
_INTERVALS: dict = {}


#: Positions of the differentiable inputs x0, m, tau, k, c, d, fe in an interval function's arguments
#: (`_make_interval_functions`; `_build` passes its per-interval expressions in the same order)
_DIFF_ARGS = (0, 1, 2, 3, 4, 14, 17)


def _interval_functions(inertia: dyn.Inertia, S: int, P: int, normals: tuple = (),
                        jacobian: str = "") -> tuple[ca.Function, ...]:
    """`_make_interval_functions`, built once per shape; with ``jacobian`` ("fit" or "slots") one of its
    Jacobian functions alone, built on first use (a shape's continuation stages never linearise; the
    SX Jacobian with the slots costs several times the fit and slot functions)."""
    key = (tuple(np.ravel(inertia.J)), int(S), int(P), tuple(normals), jacobian)
    if key not in _INTERVALS:
        while len(_INTERVALS) >= 4 * MAX_CACHED_PROBLEMS:
            _INTERVALS.pop(next(iter(_INTERVALS)))
        _INTERVALS[key] = _make_interval_functions(inertia, S, P, normals, jacobian)
    return _INTERVALS[key]


def _make_interval_functions(inertia: dyn.Inertia, S: int, P: int, normals: tuple = (),
                             jacobian: str = "") -> tuple[ca.Function, ...]:
    """One shooting interval: P RK4 steps from x0, and the states and residuals at its S slots.

    Inputs: x0 (7), m (3) A m², tau (3) N m, k, c (3) sensor units, h the
    step length s, b (3, P+1) nT and r (3, P+1) km at the step ends, bs (3, S)
    nT at the slots, onehot (3, S), y (S), w (S) reading weight 0/1, ca and cb
    (P+1, S) the slots' Hermite weights on the step-end states and on their
    derivatives (`slot_coefficients`), d (3F) face dipoles A m², sun (3, P+1)
    Sun unit vector GCRF and lit (P+1) illumination at the step ends (linear
    over a step; the faces' dipole is evaluated at every RK4 stage from its
    state), fe (3) nT the field error added to the model field at the slots
    (the readings only: 30 nT of it changes the torque by 1e-3 of itself).  A slot's state is read off the steps by cubic Hermite
    interpolation (error ~φ⁴/384 for a rotation φ per step), so the readings
    cost an interpolation each instead of an RK4 step each.
    Returns the fit function, outputs x_end (7) and e (S) raw residuals
    (y − ŷ)·w, and the slot function, output xs (7, S) slot states.  With
    ``jacobian`` instead the 1-tuple of a Jacobian function with respect to
    x0, m, tau, k, c, d, fe (built once per interval shape and shared by
    every problem of that shape, where a Jacobian of the whole NLP's graph
    was built anew for each): "slots", those outputs stacked (7 + 8 S) and
    their Jacobian (the covariances' linearisation,
    `_Problem.linear_jacobians`); "fit", x_end, e and their two Jacobians
    (7 and S rows: the solver's, `_solver_derivatives`).
    """
    x0 = ca.SX.sym("x0", 7)
    m = ca.SX.sym("m", 3)
    tau = ca.SX.sym("tau", 3)
    k = ca.SX.sym("k")
    c = ca.SX.sym("c", 3)
    h = ca.SX.sym("h")
    b = ca.SX.sym("b", 3, P + 1)
    r = ca.SX.sym("r", 3, P + 1)
    bs = ca.SX.sym("bs", 3, S)
    oh = ca.SX.sym("oh", 3, S)
    y = ca.SX.sym("y", S)
    w = ca.SX.sym("w", S)
    cx = ca.SX.sym("ca", P + 1, S)
    cf = ca.SX.sym("cb", P + 1, S)
    nf = len(normals)
    d = ca.SX.sym("d", 3 * nf)
    sun = ca.SX.sym("sun", 3, P + 1)
    lit = ca.SX.sym("lit", P + 1)
    fe = ca.SX.sym("fe", 3)
    x = x0
    xs_end, slopes = [x0], []

    def faces_over(p):
        """The faces' dipole over step p, Sun direction and illumination linear over the step (a penumbra
        lasts ~10 s): a function of the state and the step's fraction s."""
        def extra(xx, s):
            return dyn.panel_dipole(xx[:4], (1 - s) * sun[:, p] + s * sun[:, p + 1],
                                    (1 - s) * lit[p] + s * lit[p + 1], d, normals)
        return extra

    extra = None
    for p in range(P):
        extra = faces_over(p) if nf else None
        m_x = m + extra(x, 0.0) if nf else m
        k1 = dyn.state_derivative(x, m_x, b[:, p], r[:, p], tau, inertia)
        x = dyn.rk4_step(x, h, m, b[:, p], b[:, p + 1], r[:, p], r[:, p + 1], tau, inertia, k1=k1,
                         extra_dipole=extra)
        slopes.append(k1)
        xs_end.append(x)
    m_x = m + extra(x, 1.0) if nf else m
    slopes.append(dyn.state_derivative(x, m_x, b[:, P], r[:, P], tau, inertia))
    X = ca.horzcat(*xs_end)
    Fd = ca.horzcat(*slopes)
    xs = ca.mtimes(X, cx) + ca.mtimes(Fd, cf)                                    # (7, S)
    q = xs[:4, :]               # SX is elementwise: the fit function holds only these rows' expressions
    es = []
    for s in range(S):
        yhat = dyn.reading(q[:, s], bs[:, s] + fe, oh[:, s], k, ca.DM.zeros(3)) + ca.dot(oh[:, s], c)
        es.append(w[s] * (y[s] - yhat))
    args = [x0, m, tau, k, c, h, b, r, bs, oh, y, w, cx, cf, d, sun, lit, fe]
    din = ca.vertcat(*(args[i] for i in _DIFF_ARGS))
    e = ca.vertcat(*es)
    if jacobian == "slots":
        # the outputs (x_end, e, vec xs) and their Jacobian with respect to the differentiable inputs
        # (x0, m, tau, k, c, d, fe): one dense block per interval.  CasADi's own choice (forward: 7 + 8 S
        # rows against 20-38 inputs) took 0.6-0.8x the work of `_jacobians`' rows beside forward ones for xs
        outs = ca.vertcat(x, e, ca.vec(xs))
        return (ca.Function("interval_jac", args, [outs, ca.jacobian(outs, din)]),)
    if jacobian == "fit":
        return (ca.Function("interval_fit_jac", args, [x, e, *_jacobians(x, e, din)]),)
    fit = ca.Function("interval", args, [x, ca.vertcat(*es)])
    slots = ca.Function("interval_slots", args, [xs])
    return fit, slots


_FORWARD = {"allow_reverse": False}
_REVERSE = {"allow_forward": False}


def _jacobians(x_end, e, din) -> tuple:
    """The Jacobians of an interval's end state and residuals with respect to its differentiable inputs.

    Reverse mode for x_end (7 rows against 20 inputs, more with faces), and for e when it has fewer rows
    than there are inputs; CasADi's own choice took forward mode for both, ~1.6x the work with six faces.
    """
    return (ca.jacobian(x_end, din, _REVERSE),
            ca.jacobian(e, din, _REVERSE if e.shape[0] < din.shape[0] else _FORWARD))


def eval_threads() -> int:
    """Threads evaluating the shooting intervals: ``SMOOTHER_THREADS``, else min(2, cores).

    Measured on a 1-h arc on 2 cores: 2 threads cut the solve from 6.5 to
    4.5 s.  Sweeps running one worker process per core set it to 1.
    """
    v = os.environ.get("SMOOTHER_THREADS", "").strip()
    if v:
        try:
            return max(1, int(v))
        except ValueError:
            raise SmootherError(f"SMOOTHER_THREADS={v!r} is not a whole number") from None
    return max(1, min(2, os.cpu_count() or 1))


def _sparsity(shape: tuple[int, int], pattern) -> ca.Sparsity:
    rows, cols = pattern
    return ca.Sparsity.triplet(shape[0], shape[1], list(rows), list(cols))


def weight_patterns(layout: Layout, model: Model) -> dict:
    """Nonzero patterns (rows, cols) of the hat-weight matrices Wc, Wm (intervals x knots) and Wc0, Wm0.

    They are part of a problem's shape: with the weights structurally sparse,
    each interval's copy depends on its two bracketing knots only, and
    CasADi's colouring sees that (a symbolic dense weight matrix cost one
    Jacobian direction per knot).
    """
    mid = 0.5 * (layout.node_t_s[:-1] + layout.node_t_s[1:])
    out = {}
    for name, knots, t in (("Wc", model.bias_knots_s, mid), ("Wc0", model.bias_knots_s, layout.node_t_s[:1]),
                           ("Wm", model.dipole_knots_s, mid), ("Wm0", model.dipole_knots_s, layout.node_t_s[:1]),
                           ("Wf", model.field_knots_s, mid), ("Wf0", model.field_knots_s, layout.node_t_s[:1])):
        if (name.startswith("Wm") and model.dipole == "none") or (name.startswith("Wf") and not model.n_field):
            out[name] = ((0,), (0,))
            continue
        r, c = np.nonzero(hat_weights(t, knots))
        if name.endswith("0"):
            r, c = c, np.zeros_like(c)          # a column vector (knots, 1)
        out[name] = (tuple(int(x) for x in r), tuple(int(x) for x in c))
    return out


def _nonzeros(dense: np.ndarray, shape: tuple[int, int], pattern) -> np.ndarray:
    """The entries of ``dense`` at the pattern's nonzeros, in CasADi's (column-major) nonzero order."""
    sp_ = _sparsity(shape, pattern)
    rows, cols = sp_.get_triplet()
    d = np.asarray(dense, dtype=float).reshape(shape)
    return d[np.asarray(rows, dtype=int), np.asarray(cols, dtype=int)]


#: IPOPT's convergence tolerance (its scaled NLP error).  1e-8 until 2026-12-16: the last iterations only
#: polished the dual infeasibility (a window's objective is final to 8 digits from the 4th of 10, the steps
#: after 1e-6 are below 1e-6 of a prior sigma); 1e-6 gives the same 6-h windowed result to 2e-9 deg and the
#: same 1-h solution to 1e-9, 10-25 % faster (docs/design/smoother.md).
IPOPT_TOL = 1e-6
#: A warm-started solve (`solve(..., warm=True)`: a window from the last one, or a fresh window's
#: re-solve from the continuation's answer) also stops once one
#: iteration changes the objective ½χ² by less than this, with the constraints met to 1e-6 (scaled
#: units: 1e-4 deg of quaternion) and the dual infeasibility below 1 ("Solved_To_Acceptable_Level", a
#: success).  Reasoning: near the answer a Gauss-Newton step that lowers ½χ² by δ is about √(2δ)
#: posterior sigmas long, so 1e-3 is a step of ~0.045 sigma and the later steps shrink geometrically;
#: what IPOPT went on polishing was the dual infeasibility's linear tail (a window's ½χ² final to 7
#: digits from its 4th of 9 iterations).  In practice the constraint level binds as often as the
#: change: from starts 1e-4 to 3e-3 off on a 400-s arc any change limit up to 30 stopped at the same
#: iteration, 1e-4 sigma from the tight optimum.  Measured (docs/design/smoother.md): the windows'
#: solves 8-10 -> 4-5 iterations, the same answer to 1e-7 deg.  Not for the cold solves (the
#: continuation's stages): there it also stopped on a plateau mid-way (global-convergence draw 40's
#: 480-s stage) and changed the path.  IPOPT judges the change relative to max(1, |f|), so the build converts it with
#: the objective's size at the answer, about half the number of readings.
OBJ_CHANGE_STOP = 1e-3


def _linear_parts(shape: tuple, M: int, S: int, threads: int, wfull, pvec, args: list, continuity,
                  readings, E_prior, wvec, wfull_of_w) -> dict:
    """What `_Problem.linear_jacobians` evaluates: cheap to build (no derivative of the dynamics in it).

    ``inputs``: the intervals' arguments from (wfull, p) and the Jacobian of their differentiable
    ones, stacked per interval, with respect to wfull (linear: scalings and copies); ``tail``: the
    Jacobians of the constraints with respect to the intervals' end states and to wfull, of the
    residuals with respect to the raw residuals (the robust kernel), and of the priors; ``expand``:
    d wfull / d w (the copies).
    """
    interval_jac, = _interval_functions(*shape, jacobian="slots")
    n_in, d_inputs = _input_jacobian(args, wfull)
    return {
        "M": M, "S": S, "n_in": n_in, "n_lifted": int(wfull.shape[0]),
        "map": interval_jac.map(M, "thread", threads) if threads > 1 else interval_jac.map(M),
        "inputs": ca.Function("interval_inputs", [wfull, pvec], list(args) + [d_inputs]),
        "tail": _tail_function("linear_tail", M, S, wfull, pvec, continuity, readings, ca.jacobian(E_prior, wfull)),
        "expand": ca.Function("jac_expand", [wvec, pvec], [ca.jacobian(wfull_of_w, wvec)]),
    }


def _input_jacobian(args: list, wfull) -> tuple[int, ca.MX]:
    """The number of differentiable inputs per interval (x0, m, tau, k, c, d, fe) and the Jacobian of all
    of them, stacked interval by interval, with respect to wfull (linear: scalings and copies)."""
    diff = ca.vertcat(*(args[i] for i in _DIFF_ARGS))                   # (n_in, M)
    return int(diff.shape[0]), ca.jacobian(ca.vec(diff), wfull)


def _tail_function(name: str, M: int, S: int, wfull, pvec, continuity, readings, *extra) -> ca.Function:
    """(wfull, p, x_end (7, M), e_raw (S, M)) -> the Jacobians of the constraints with respect to the
    intervals' end states and (explicitly) to wfull, of the residuals with respect to the raw residuals (the
    robust kernel), then ``extra``: how the constraints and residuals are made of the intervals' outputs."""
    XE = ca.MX.sym("XE", 7, M)
    ER = ca.MX.sym("ER", S, M)
    g, e = continuity(XE), readings(ER)
    return ca.Function(name, [wfull, pvec, XE, ER], [ca.jacobian(g, XE), ca.jacobian(g, wfull), ca.jacobian(e, ER),
                                                      *extra])


def _block_diagonal(mapped: ca.MX, block: ca.Sparsity, M: int) -> ca.MX:
    """A mapped function's output (its M blocks of sparsity ``block`` side by side) as one block-diagonal
    matrix: both list the same nonzeros in the same (column-major) order."""
    return ca.MX(ca.diagcat(*[block] * M), mapped.nz[:])


def _solver_derivatives(shape: tuple, M: int, threads: int, wfull, pvec, args: list, continuity,
                        readings) -> dict:
    """The constraints' Jacobian and the readings' residual Jacobian with respect to wfull, for IPOPT.

    Assembled from each interval's own SX Jacobian (mapped) instead of CasADi's MX Jacobian through
    the map, which casadi 3.8 builds ~3x slower than 3.7 (1.7 s against 0.5 s on a 1-h arc, whatever its
    options; docs/design/smoother.md): d g / d wfull = d g / d x_end · blockdiag(d x_end / d in) · d in /
    d wfull + the explicit part, and alike for the readings.  Every derivative is still CasADi's; what is
    assembled here is only where the blocks go (as `_Problem.linear_jacobians` does numerically).
    Returns also the values g_core and e_read from the same interval evaluation.
    """
    fit_jac, = _interval_functions(*shape, jacobian="fit")
    mapped = fit_jac.map(M, "thread", threads) if threads > 1 else fit_jac.map(M)
    mapped = _LastCall("interval_fit_jac_last", mapped)
    x_end, e_raw, Jx, Je = mapped(*args)
    _, A = _input_jacobian(args, wfull)
    tail = _tail_function("solver_tail", M, int(e_raw.shape[0]), wfull, pvec, continuity, readings)
    dg_dx, dg_dw, de_de = tail(wfull, pvec, x_end, e_raw)
    Bx = _block_diagonal(Jx, fit_jac.sparsity_out(2), M)
    Be = _block_diagonal(Je, fit_jac.sparsity_out(3), M)
    return {"g_core": continuity(x_end), "e_read": readings(e_raw), "e_raw": e_raw,
            "G_core": ca.mtimes(dg_dx, ca.mtimes(Bx, A)) + dg_dw, "J_read": ca.mtimes(de_de, ca.mtimes(Be, A)),
            "last_call": mapped}


class _LastCall(ca.Callback):
    """A numeric function that keeps its last inputs and outputs and answers a repeated call from them.

    IPOPT asks for the objective's gradient, the constraints' Jacobian and the Gauss-Newton Hessian at the
    same point every iteration; all three are made of the intervals' Jacobians (`_solver_derivatives`),
    which cost most of an evaluation: shared through one of these, they are computed once a point.
    The lifted (warm) formulation's constraint Jacobian alone holds them, and IPOPT asks for it twice at
    one point of every solve (a window's 5 evaluations -> 4).  The inputs are compared exactly, so an
    answer is always the function's at the inputs given.
    """

    def __init__(self, name: str, f: ca.Function):
        ca.Callback.__init__(self)
        self.f, self.last_in, self.last_out, self.hits = f, None, None, 0
        self.construct(name, {})

    def get_n_in(self):
        return self.f.n_in()

    def get_n_out(self):
        return self.f.n_out()

    def get_sparsity_in(self, i):
        return self.f.sparsity_in(i)

    def get_sparsity_out(self, i):
        return self.f.sparsity_out(i)

    def eval(self, arg):
        ins = [np.array(a.nonzeros()) for a in arg]
        if self.last_in is not None and all(np.array_equal(a, b) for a, b in zip(ins, self.last_in)):
            self.hits += 1
            return self.last_out
        self.last_in, self.last_out = ins, self.f.call(list(arg))
        return self.last_out


def _build(inertia: dyn.Inertia, M: int, S: int, n_steps: int, nm: int, nc: int, torque: bool,
           settings: SmootherSettings, dipole_on: bool, threads: int = 1, patterns: dict | None = None,
           normals: tuple = (), nfe: int = 0, lifted_residuals: bool = False,
           bias_integrated: bool = False) -> _Problem:
    """Build the NLP of one shape; everything data-dependent is a parameter.

    The unknowns w = (X, k, C, Md, T) are *lifted* for the solver: each
    interval gets its own copy of k and of the offsets and dipole its hat
    weights give it, tied to w by linear equality constraints.  The
    intervals then depend on their own variables only, so the Jacobian and
    Gauss-Newton Hessian are block-structured and CasADi colours them with
    ~20 directions instead of one per global unknown (measured on a 1-h arc:
    jac_g 0.8 s -> see docs/design/smoother.md).  Every function of the
    solution (residuals, slots, Jacobians for the covariance) takes the
    unlifted w; the solver's vector is w followed by the copies.  The face
    dipoles D of the panels model (3 per face, constant over the arc) are
    not lifted: 3F dense columns cost 3F directions, as copies would.  The
    field-error knots Fe (3, nfe) are lifted like the offsets.
    """
    t0 = time.perf_counter()
    nf = len(normals)
    interval, interval_slots = _interval_functions(inertia, S, n_steps, normals)
    F = interval.map(M, "thread", threads) if threads > 1 else interval.map(M)
    F_slots = interval_slots.map(M)
    X = ca.MX.sym("X", 7, M + 1)
    ks = ca.MX.sym("k_s")
    C = ca.MX.sym("C", 3, nc)
    Md = ca.MX.sym("Md", 3, nm) if dipole_on else ca.MX(3, 0)
    Tq = ca.MX.sym("T", 3, M) if torque else ca.MX(3, 0)
    D = ca.MX.sym("D", 3 * nf)
    Fe = ca.MX.sym("Fe", 3, nfe) if nfe else ca.MX(3, 0)
    parts = [ca.vec(X), ks, ca.vec(C)] + ([ca.vec(Md)] if dipole_on else []) + ([ca.vec(Tq)] if torque else []) \
        + ([D] if nf else []) + ([ca.vec(Fe)] if nfe else [])
    wvec = ca.vertcat(*parts)
    # the per-interval copies (scaled like their originals)
    Kl = ca.MX.sym("K_l", 1, M)
    Cl = ca.MX.sym("C_l", 3, M)
    Ml = ca.MX.sym("M_l", 3, M) if dipole_on else ca.MX(3, 0)
    Fl = ca.MX.sym("F_l", 3, M) if nfe else ca.MX(3, 0)
    lifted = ca.vertcat(ca.vec(Kl), ca.vec(Cl), *([ca.vec(Ml)] if dipole_on else []),
                        *([ca.vec(Fl)] if nfe else []))
    wfull = ca.vertcat(wvec, lifted)
    slope0 = _carries_slope(nf, dipole_on, nm)
    nz = _z0_length(nf, bool(nfe), slope0, bias_integrated)      # the arrival cost's z0, `_z0_map`
    # parameters
    P = {
        "h": ca.MX.sym("h", 1, M), "b": ca.MX.sym("b", 3, (n_steps + 1) * M),
        "r": ca.MX.sym("r", 3, (n_steps + 1) * M), "bs": ca.MX.sym("bs", 3, S * M), "oh": ca.MX.sym("oh", 3, S * M),
        "y": ca.MX.sym("y", S, M), "w": ca.MX.sym("w", S, M),
        "ca": ca.MX.sym("ca", n_steps + 1, S * M), "cb": ca.MX.sym("cb", n_steps + 1, S * M),
        "Wc": ca.MX.sym("Wc", len(patterns["Wc"][0])), "Wm": ca.MX.sym("Wm", len(patterns["Wm"][0])),
        "Wf": ca.MX.sym("Wf", len(patterns["Wf"][0])), "Wf0": ca.MX.sym("Wf0", len(patterns["Wf0"][0])),
        "sigma": ca.MX.sym("sigma"), "k_ref": ca.MX.sym("k_ref"), "huber": ca.MX.sym("huber"),
        "prior_c": ca.MX.sym("prior_c", max(nc - 1, 0)), "slope_c": ca.MX.sym("slope_c", max(nc - 1, 0)),
        "prior_c2": ca.MX.sym("prior_c2", max(nc - 2, 0)), "prior_m": ca.MX.sym("prior_m", max(nm - 1, 0)),
        "slope_m": ca.MX.sym("slope_m", max(nm - 1, 0)), "prior_m2": ca.MX.sym("prior_m2", max(nm - 2, 0)),
        "prior_tau": ca.MX.sym("prior_tau"),
        # arrival cost (windows): prior mean and sqrt-information of z0 = (x(t0), k, c(t0), m(t0), faces, the
        # field error at t0, the dipole's first-interval rate: `z0_size`),
        # with the bias and dipole at t0 given by their knots' hat weights Wc0, Wm0
        "z0_mean": ca.MX.sym("z0_mean", nz), "z0_sqrt_info": ca.MX.sym("z0_sqrt_info", nz, nz),
        "Wc0": ca.MX.sym("Wc0", len(patterns["Wc0"][0])), "Wm0": ca.MX.sym("Wm0", len(patterns["Wm0"][0])),
        # panels model: Sun direction and illumination at the step ends, prior sigma of a face dipole
        "sun": ca.MX.sym("sun", 3, (n_steps + 1) * M if nf else 0),
        "lit": ca.MX.sym("lit", n_steps + 1 if nf else 0, M if nf else 0),
        "prior_panel": ca.MX.sym("prior_panel"),
        # field error: stationary sigma of a component at the first knot, then each knot's AR(1) coefficient
        # on the one before and the sigma of its innovation
        "prior_f0": ca.MX.sym("prior_f0"), "phi_f": ca.MX.sym("phi_f", max(nfe - 1, 0)),
        "prior_f": ca.MX.sym("prior_f", max(nfe - 1, 0)),
    }
    shapes = {"Wc": (M, nc), "Wm": (M, max(nm, 1)), "Wc0": (nc, 1), "Wm0": (max(nm, 1), 1), "Wf": (M, max(nfe, 1)),
              "Wf0": (max(nfe, 1), 1)}
    Wmat = {n: ca.MX(_sparsity(shapes[n], patterns[n]), P[n]) for n in shapes}
    pvec = ca.vertcat(*[ca.vec(v) for v in P.values()])
    k = P["k_ref"] * ks
    w_unscale = ca.diag(ca.DM([1, 1, 1, 1, W_SCALE_RAD_S, W_SCALE_RAD_S, W_SCALE_RAD_S]))
    Xphys = ca.mtimes(w_unscale, X)
    # what the copies must equal
    Kl_of_w = ca.repmat(ks, 1, M)
    Cl_of_w = ca.mtimes(C, Wmat["Wc"].T)                             # (3, M), scaled
    Ml_of_w = ca.mtimes(Md, Wmat["Wm"].T) if dipole_on else ca.MX(3, 0)
    Fl_of_w = ca.mtimes(Fe, Wmat["Wf"].T) if nfe else ca.MX(3, 0)
    lifted_of_w = ca.vertcat(ca.vec(Kl_of_w), ca.vec(Cl_of_w), *([ca.vec(Ml_of_w)] if dipole_on else []),
                             *([ca.vec(Fl_of_w)] if nfe else []))
    g_lift = lifted - lifted_of_w
    m_int = M_SCALE_AM2 * Ml if dipole_on else ca.MX.zeros(3, M)
    tau_int = Tq * P["prior_tau"] if torque else ca.MX.zeros(3, M)
    d_int = ca.repmat(M_SCALE_AM2 * D, 1, M) if nf else ca.MX(0, M)
    sun_int = P["sun"] if nf else ca.MX(3, (n_steps + 1) * M)
    lit_int = P["lit"] if nf else ca.MX(n_steps + 1, M)
    fe_int = FE_SCALE_NT * Fl if nfe else ca.MX.zeros(3, M)
    args = [Xphys[:, :M], m_int, tau_int, P["k_ref"] * Kl, C_SCALE * Cl, P["h"], P["b"], P["r"], P["bs"],
            P["oh"], P["y"], P["w"], P["ca"], P["cb"], d_int, sun_int, lit_int, fe_int]
    x_end, e_raw = F(*args)
    xs = F_slots(*args)

    def normalised(e_raw):                  # the readings' residuals in units of their sigma
        return ca.vec(e_raw) / P["sigma"]

    def readings(e_raw):
        r_norm = normalised(e_raw)
        return _pseudo_huber_root(r_norm, P["huber"]) if settings.robust == "huber" else r_norm

    g_norm = ca.sumsqr(X[:4, 0]) - 1.0

    def continuity(x_end):
        return ca.vertcat(ca.vec(ca.mtimes(ca.inv(w_unscale), x_end) - X[:, 1:]), g_norm)

    e_read = readings(e_raw)
    e_terms = [e_read]
    n_read = int(e_read.shape[0])
    if bias_integrated:
        # an integrated random walk: the first interval's slope with the walk's prior (prior_c[0]; none when an
        # arrival cost carries it), then each change of slope at a knot (prior_c2, `_parameters`)
        slopes_c = ca.diff(C, 1, 1) * ca.repmat(P["slope_c"].T, 3, 1)
        e_terms.append(slopes_c[:, 0] * C_SCALE / (P["prior_c"][0] * P["slope_c"][0]))
        e_terms.append(ca.vec(ca.diff(slopes_c, 1, 1)) * C_SCALE / ca.vec(ca.repmat(P["prior_c2"].T, 3, 1)))
    elif nc > 1:
        e_terms.append(ca.vec(ca.diff(C, 1, 1)) * C_SCALE / ca.vec(ca.repmat(P["prior_c"].T, 3, 1)))
    accel = dipole_densities(settings)[1] > 0
    if dipole_on and nm > 1 and not (accel and nm > 2):
        e_terms.append(ca.vec(ca.diff(Md, 1, 1)) * M_SCALE_AM2 / ca.vec(ca.repmat(P["prior_m"].T, 3, 1)))
    if dipole_on and nm > 2 and accel:
        # walk plus integrated random walk: each change of slope between consecutive knot spacings
        # (slope_m = 1/spacing); its prior sigma in prior_m2 holds both (`_parameters`)
        slopes = ca.diff(Md, 1, 1) * ca.repmat(P["slope_m"].T, 3, 1)
        e_terms.append(ca.vec(ca.diff(slopes, 1, 1)) * M_SCALE_AM2 / ca.vec(ca.repmat(P["prior_m2"].T, 3, 1)))
    if torque:
        e_terms.append(ca.vec(Tq))
    if nf:
        e_terms.append(D * M_SCALE_AM2 / P["prior_panel"])
    if nfe:
        e_terms.append(Fe[:, 0] * FE_SCALE_NT / P["prior_f0"])
    if nfe > 1:
        innov = Fe[:, 1:] - Fe[:, :-1] * ca.repmat(P["phi_f"].T, 3, 1)
        e_terms.append(ca.vec(innov) * FE_SCALE_NT / ca.vec(ca.repmat(P["prior_f"].T, 3, 1)))
    c0 = C_SCALE * ca.mtimes(C, Wmat["Wc0"])
    m0 = M_SCALE_AM2 * ca.mtimes(Md, Wmat["Wm0"]) if dipole_on else ca.MX.zeros(3, 1)
    f0 = [FE_SCALE_NT * ca.mtimes(Fe, Wmat["Wf0"])] if nfe else []
    s0 = [M_SCALE_AM2 * (Md[:, 1] - Md[:, 0]) * P["slope_m"][0]] if slope0 else []
    sc0 = [C_SCALE * slopes_c[:, 0]] if bias_integrated else []
    z0 = ca.vertcat(Xphys[:, 0], k, c0, m0, M_SCALE_AM2 * D, *f0, *s0, *sc0)
    e_terms.append(ca.mtimes(P["z0_sqrt_info"], z0 - P["z0_mean"]))
    E = ca.vertcat(*e_terms)
    E_prior = ca.vertcat(*e_terms[1:])
    g_core = continuity(x_end)
    if lifted_residuals:
        # the readings' residuals lifted too: R (one per slot) tied by R = e_read, the objective
        # ½|R|² + ½|E_prior|² with E_prior linear in w.  The Gauss-Newton Hessian is then I on R plus the
        # priors' constant JᵀJ, no derivative of the dynamics in it: an IPOPT iteration differentiates the
        # intervals once (jac_g) instead of twice (jac_g and the Hessian's J).  The same Gauss-Newton steps,
        # but IPOPT's filter also counts R's mismatch after a long step and cuts such steps short: for
        # warm starts only (docs/design/smoother.md)
        R = ca.MX.sym("R", n_read)
        x_nlp = ca.vertcat(wfull, R)
        f = 0.5 * ca.sumsqr(R) + 0.5 * ca.sumsqr(E_prior)
        g = ca.vertcat(g_core, g_lift, R - e_read)
    else:
        x_nlp = wfull
        f = 0.5 * ca.sumsqr(E)
        g = ca.vertcat(g_core, g_lift)
    nlp = {"x": x_nlp, "p": pvec, "f": f, "g": g}
    opts = {"ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": False, "ipopt.max_iter": settings.max_iter,
            "ipopt.tol": IPOPT_TOL, "ipopt.acceptable_tol": 1e-5, "ipopt.mu_strategy": "adaptive",
            "ipopt.linear_solver": "mumps", "error_on_fail": False,
            # a trial step that makes the dynamics NaN is IPOPT's to cut back (and a stage that ends so says
            # Invalid_Number_Detected in its record); CasADi's one-line warning per such evaluation only
            # cluttered the terminal (dozens on a light spacecraft's arc)
            "show_eval_warnings": False}
    if lifted_residuals:                      # a warm start near the answer: stop on the objective's change
        opts.update({"ipopt.acceptable_iter": 1, "ipopt.acceptable_tol": 1.0, "ipopt.acceptable_dual_inf_tol": 1.0,
                     "ipopt.acceptable_constr_viol_tol": 1e-6,
                     "ipopt.acceptable_obj_change_tol": OBJ_CHANGE_STOP / max(1.0, 0.5 * n_read)})
    J_prior = ca.jacobian(E_prior, wfull)          # constant: the priors are linear
    d = _solver_derivatives((inertia, S, n_steps, normals), M, threads, wfull, pvec, args, continuity, readings)
    if lifted_residuals:
        jac_g = ca.vertcat(ca.horzcat(d["G_core"], ca.MX(d["G_core"].shape[0], n_read)),
                           ca.horzcat(ca.jacobian(g_lift, wfull), ca.MX(int(g_lift.shape[0]), n_read)),
                           ca.horzcat(-d["J_read"], ca.MX.eye(n_read)))
        g_d = ca.vertcat(d["g_core"], g_lift, R - d["e_read"])
    else:
        jac_g = ca.vertcat(d["G_core"], ca.jacobian(g_lift, wfull))
        g_d = ca.vertcat(d["g_core"], g_lift)
        J = ca.vertcat(d["J_read"], J_prior)
        # the objective's gradient JᵀE from the same intervals' Jacobians (`_LastCall`: IPOPT asks for it at
        # each new point before the constraints' Jacobian and the Hessian), not CasADi's reverse sweep of f
        E_d = ca.vertcat(d["e_read"], E_prior)
        # (dense: IPOPT's interface copies the output's nonzeros as the whole gradient)
        opts["grad_f"] = ca.Function("nlp_grad_f", [x_nlp, pvec],
                                     [0.5 * ca.sumsqr(E_d), ca.densify(ca.mtimes(J.T, E_d))], ["x", "p"],
                                     ["f", "grad_f_x"])
    opts["jac_g"] = ca.Function("nlp_jac_g", [x_nlp, pvec], [g_d, jac_g], ["x", "p"], ["g", "jac_g_x"])
    if settings.hessian == "gauss-newton":
        sig = ca.MX.sym("lam_f")
        lam_g = ca.MX.sym("lam_g", g.shape[0])
        if lifted_residuals:
            H = ca.triu(sig * ca.diagcat(ca.mtimes(J_prior.T, J_prior), ca.MX.eye(n_read)))
        elif settings.robust == "huber":
            # the readings' rows weighed as IRLS weighs them, not as the kernel root's Gauss-Newton does
            # (`irls_row_scale`); the objective, its gradient and the optimum are the same
            s_rows = irls_row_scale(normalised(d["e_raw"]), P["huber"])
            Jw = ca.vertcat(ca.mtimes(ca.diag(s_rows), d["J_read"]), J_prior)
            H = ca.triu(sig * ca.mtimes(Jw.T, Jw))
        else:
            H = ca.triu(sig * ca.mtimes(J.T, J))
        opts["hess_lag"] = ca.Function("nlp_hess_l", [x_nlp, pvec, sig, lam_g], [H],
                                       ["x", "p", "lam_f", "lam_g"], ["triu_hess_gamma_x_x"])
    elif settings.robust == "huber" and not lifted_residuals:
        # the exact Hessian of the Lagrangian with the kernel's own curvature ρ''(r) = a⁻³ replaced by IRLS's
        # weight ρ'(r)/r = 1/a (a = sqrt(1 + (r/δ)²)): Newton's step on the quadratic that majorises the
        # kernel at the point, the dynamics' second derivatives kept.  ∇²(½ Σ w̄ r² + ½|E_prior|²) + ∇²(λᵀg)
        # with w̄ = 1/a at the point, held (an input, not differentiated).  With ρ'' the step trusts the
        # kernel's flat far part: from a start whose readings lay beyond δ IPOPT's cost rose 167 -> 1e5
        # and the solve hit its iteration limit (docs/design/smoother.md)
        sig = ca.MX.sym("lam_f")
        lam_g = ca.MX.sym("lam_g", g.shape[0])
        r_sym = normalised(e_raw)
        wbar = ca.MX.sym("wbar", r_sym.shape[0])
        surrogate = sig * (0.5 * ca.sumsqr(ca.sqrt(wbar) * r_sym) + 0.5 * ca.sumsqr(E_prior)) + ca.dot(lam_g, g)
        hess_held = ca.Function("nlp_hess_held", [x_nlp, pvec, wbar, sig, lam_g],
                                [ca.triu(ca.hessian(surrogate, x_nlp)[0])])
        irls = ca.Function("irls_weight", [x_nlp, pvec], [1.0 / ca.sqrt(1.0 + (r_sym / P["huber"]) ** 2)])
        opts["hess_lag"] = ca.Function("nlp_hess_l", [x_nlp, pvec, sig, lam_g],
                                       [hess_held(x_nlp, pvec, irls(x_nlp, pvec), sig, lam_g)],
                                       ["x", "p", "lam_f", "lam_g"], ["triu_hess_gamma_x_x"])
    history: list = []
    solver = ca.nlpsol("smoother", "ipopt", nlp, opts)
    index = {}
    o = 0
    for name, size in [("X", 7 * (M + 1)), ("k", 1), ("C", 3 * nc), ("Md", 3 * nm if dipole_on else 0),
                       ("T", 3 * M if torque else 0), ("D", 3 * nf), ("F", 3 * nfe)]:
        index[name] = slice(o, o + size)
        o += size
    # functions of the unlifted w: the copies substituted by what they equal
    core = ca.Function("core", [wfull, pvec], [ca.vec(e_raw), E, xs, g_core, e_read])
    wfull_of_w = ca.vertcat(wvec, lifted_of_w)
    e_u, E_u, xs_u, g_u, r_u = core(wfull_of_w, pvec)
    expand = ca.Function("expand", [wvec, pvec], [ca.vertcat(wfull_of_w, r_u) if lifted_residuals else wfull_of_w])
    prob = _Problem(
        solver=solver, n_w=int(wvec.shape[0]), n_g=int(g_core.shape[0]), index=index,
        residual_fn=ca.Function("residual", [wvec, pvec], [e_u, E_u]),
        slots_fn=ca.Function("slots", [wvec, pvec], [xs_u]),
        g_fn=ca.Function("g", [wvec, pvec], [g_u]),
        expand_fn=expand,
        pnames=list(P.keys()), pshapes=[P[n].shape for n in P], patterns=patterns, wshapes=shapes,
        # the linearisation's ingredients (`_Problem.linear_jacobians`): the intervals' shape, their inputs,
        # and how the constraints and the residuals are made of the intervals' outputs
        symbols={"lin": ((inertia, S, n_steps, normals), M, S, threads, wfull, pvec, args, continuity, readings,
                         E_prior, wvec, wfull_of_w),
                 "nlp": nlp, "E": E, "last_call": d["last_call"]},   # the Callback kept alive with its problem
        cost_history=history,
    )
    prob.build_s = time.perf_counter() - t0
    return prob


def get_problem(inertia: dyn.Inertia, layout: Layout, model: Model, settings: SmootherSettings,
                lifted_residuals: bool = False) -> _Problem:
    """The built NLP of this shape (and formulation, `_build`), from the cache or newly built."""
    dipole_on = model.dipole != "none"
    nm = len(model.dipole_knots_s) if dipole_on else 0
    threads = eval_threads()
    key = (tuple(np.ravel(inertia.J)), layout.M, layout.S, layout.P, nm, len(model.bias_knots_s), model.torque,
           settings.robust, settings.hessian, settings.max_iter, dipole_on, threads, model.normals,
           dipole_densities(settings)[1] > 0, model.n_field, lifted_residuals, model.bias_integrated)
    patterns = weight_patterns(layout, model)
    key = key + (tuple(sorted(patterns.items())),)
    if key in _SOLVERS:
        _SOLVERS[key] = _SOLVERS.pop(key)                 # most recently used last
    else:
        while len(_SOLVERS) >= MAX_CACHED_PROBLEMS:      # a long sweep meets many shapes: bound the memory
            _SOLVERS.pop(next(iter(_SOLVERS)))
        _SOLVERS[key] = _build(inertia, layout.M, layout.S, layout.P, nm, len(model.bias_knots_s), model.torque,
                               settings, dipole_on, threads=threads, patterns=patterns, normals=model.normals,
                               nfe=model.n_field, lifted_residuals=lifted_residuals,
                               bias_integrated=model.bias_integrated)
    return _SOLVERS[key]


#: Largest allocation (bytes) glibc serves from its heap in a long run; larger ones get pages of their own.
MMAP_THRESHOLD_BYTES = 128 * 1024


def _glibc_call(name: str, *args) -> bool:
    """Call glibc's allocator function ``name`` (``mallopt``, ``malloc_trim``); False when this is not glibc.

    Off glibc the freed memory is reused by the process instead of handed back: nothing to do.
    """
    try:
        import ctypes

        return bool(getattr(ctypes.CDLL("libc.so.6"), name)(*args))
    except (OSError, AttributeError):
        return False


def hold_heap_threshold() -> bool:
    """Keep glibc's mmap threshold at its starting `MMAP_THRESHOLD_BYTES` for the rest of the process.

    glibc raises the threshold each time a large block is freed (up to 32 MiB), after which the problems'
    large work arrays come from the heap, whose freed pages a long run cannot hand back between windows of
    its size; held, they are mapped and unmapped whole.  Returns whether it took (False off glibc).
    """
    return _glibc_call("mallopt", -3, MMAP_THRESHOLD_BYTES)          # -3: M_MMAP_THRESHOLD


def release_problems(keep=()) -> int:
    """Drop the built problems except those in ``keep`` and hand the freed memory back to the system.

    A long windowed run needs only its window's shape once the first window is
    found; the continuation's shapes would otherwise stay cached all day.  Freed
    CasADi/IPOPT memory stays in the C heap until ``malloc_trim`` (glibc; a 1-h
    run measured 676 -> 676 MiB after dropping its six problems, 211 MiB after
    the trim).  Returns the number of problems dropped.
    """
    import gc

    ids = {id(p) for p in keep}
    drop = [key for key, prob in _SOLVERS.items() if id(prob) not in ids]
    for key in drop:
        del _SOLVERS[key]
    gc.collect()
    _glibc_call("malloc_trim", 0)
    return len(drop)


#: Components of the arrival-cost vector z0 (physical units): state, k, offsets k·ΔB, dipole.
Z0_NAMES = ("q1", "q2", "q3", "q4", "wx", "wy", "wz", "k", "cx", "cy", "cz", "mx", "my", "mz")


@dataclass
class Prior:
    """Arrival cost of a window: a Gaussian prior on z0 = (q, ω at the first node, k, c(t0), m(t0)).

    ``mean`` (14,) physical units (rad/s, sensor units, A m²; order `Z0_NAMES`), followed by
    the face dipoles (3F, A m²) with the panels model, the field error (3, nT GCRF) with
    ``field_error_nT`` and the dipole's rate over the first knot interval (3, A m²/s) with the
    panels model's knotted dipole (`z0_size`, `carries_slope`); ``sqrt_info`` (n, n) a
    square root R of the information (RᵀR = P⁻¹,
    rank-deficient where a direction carries no information, e.g. the
    quaternion's norm).  Zero information switches the prior off.
    """

    mean: np.ndarray = field(default_factory=lambda: np.zeros(14))
    sqrt_info: np.ndarray = field(default_factory=lambda: np.zeros((14, 14)))

    @property
    def active(self) -> bool:
        return bool(np.any(self.sqrt_info))


@dataclass
class Initial:
    """A starting point: states at the node times (M+1, 7), k, c (3) offsets, dipole knots (nm, 3), faces (F, 3)."""

    x_nodes: np.ndarray
    k: float
    c_knots: np.ndarray
    m_knots: np.ndarray
    d_faces: np.ndarray | None = None       # None: zero
    f_knots: np.ndarray | None = None       # field error (nf, 3) nT at the field-error knots; None: zero


@dataclass
class Solution:
    """Raw result of one NLP solve, in physical units.

    ``x_nodes`` (M+1, 7); ``k``; ``c_knots`` (nc, 3) offsets k·ΔB (sensor
    units); ``m_knots`` (nm, 3) A m²; ``tau`` (M, 3) N m; ``x_slots`` (M, S, 7);
    ``e_raw`` (M, S) raw residuals at the slots; ``d_faces`` (F, 3) face dipoles
    A m² (panels model; F = 0 without); ``f_knots`` (nf, 3) the field error at its knots, nT GCRF
    (none without); ``chi2`` per reading; timings and IPOPT status.
    """

    layout: Layout
    model: Model
    x_nodes: np.ndarray
    k: float
    c_knots: np.ndarray
    m_knots: np.ndarray
    tau: np.ndarray
    x_slots: np.ndarray
    e_raw: np.ndarray
    status: str
    success: bool
    iterations: int
    chi2: float
    cost: float
    build_s: float
    solve_s: float
    w_opt: np.ndarray
    p_val: np.ndarray
    problem: _Problem = field(repr=False)
    d_faces: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    f_knots: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))     # field error at its knots, nT
    root: np.ndarray | None = field(default=None, repr=False)     # `covariance.covariance_root`, once computed
    linear: dict = field(default_factory=dict, repr=False)         # `covariance.linearisation`, once computed
    slot_cov: tuple | None = field(default=None, repr=False)       # `covariance.slot_covariances`, once computed
    arrivals: dict = field(default_factory=dict, repr=False)       # `covariance.arrival_prior` by node time
    tracks: dict = field(default_factory=dict, repr=False)         # `smoother.filter_track` by its inputs, once run

    @property
    def k_ref(self) -> float:
        """The scale k is solved for in units of (`_unpack`): k over its scaled unknown."""
        return float(self.k / self.w_opt[self.problem.index["k"]][0])

    @property
    def readings_residuals(self) -> np.ndarray:
        """The raw residuals of the slots that hold a reading, in layout order."""
        return self.e_raw[self.layout.reading >= 0]

    def chi2_robust(self, sigma: float) -> float:
        """`robust_chi2` of the readings' residuals."""
        return robust_chi2(self.readings_residuals, sigma)


def _parameters(prob: _Problem, arc: Arc, layout: Layout, model: Model, settings: SmootherSettings,
                sigma: float, k_ref: float, prior: Prior) -> np.ndarray:
    """Fill the NLP's parameter vector from the arc's data (order of `_build`'s P)."""
    M, S, P = layout.M, layout.S, layout.P
    ends_t = _step_ends(layout.node_t_s, P)
    b, r = arc.env_at(ends_t.ravel())
    has = layout.reading >= 0
    ridx = layout.reading[has]
    bs = np.zeros((M, S, 3))
    bs[has] = arc.b_gcrf_nT[ridx]
    if np.any(~has):
        bs[~has] = arc.env_at(layout.slot_t_s[~has])[0]
    oh = np.zeros((M, S, 3))
    oh[has] = arc.sensing_rows()[ridx]            # the axis's selector, or its row of the sensing matrix
    y = np.zeros((M, S))
    y[has] = arc.y[ridx]
    w = np.zeros((M, S))
    w[has] = arc.weights()[ridx]                 # 1, or sigma over the reading's own noise (`arc.with_jitter`)
    ca_, cb_ = slot_coefficients(layout)
    mid = 0.5 * (layout.node_t_s[:-1] + layout.node_t_s[1:])
    Wc = hat_weights(mid, model.bias_knots_s)
    Wm = hat_weights(mid, model.dipole_knots_s) if model.dipole != "none" else np.zeros((M, 1))
    dkc = np.diff(model.bias_knots_s)
    prior_c = settings.sigma_bias_nT * k_ref * np.sqrt(np.maximum(dkc, 1e-9)) if len(dkc) else np.zeros(0)
    slope_c = 1.0 / np.maximum(dkc, 1e-9) if len(dkc) else np.zeros(0)
    if len(dkc) > 1:
        # an integrated walk of density q: the change of slope between intervals h1, h2 has variance
        # q² (h1 + h2) / 3 (exact at equal spacing: the second difference's 2 q² h³ / 3 over h²)
        h1, h2 = np.maximum(dkc[:-1], 1e-9), np.maximum(dkc[1:], 1e-9)
        prior_c2 = settings.sigma_bias_accel_nT * k_ref * np.sqrt((h1 + h2) / 3.0)
    else:
        prior_c2 = np.zeros(0)
    dkm = np.diff(model.dipole_knots_s) if model.dipole == "linear" else np.zeros(0)
    walk, accel = dipole_densities(settings)
    prior_m = walk * np.sqrt(np.maximum(dkm, 1e-9)) if len(dkm) else np.zeros(0)
    if model.dipole != "none" and len(model.dipole_knots_s) > 1 and len(prior_m) == 0:
        prior_m = np.full(len(model.dipole_knots_s) - 1, 1.0)
    nm = len(model.dipole_knots_s) if model.dipole != "none" else 0
    slope_m = 1.0 / np.maximum(dkm, 1e-9) if len(dkm) else np.ones(max(nm - 1, 0))
    # the change of slope at a knot: the integrated walk's q² (h1 + h2)/2 plus the walk's σ² (1/h1 + 1/h2)
    # (consecutive changes of a walk's slope are correlated; the prior treats them as independent)
    if len(dkm) > 1:
        h1, h2 = np.maximum(dkm[:-1], 1e-9), np.maximum(dkm[1:], 1e-9)
        prior_m2 = np.sqrt(accel ** 2 * 0.5 * (h1 + h2) + walk ** 2 * (1.0 / h1 + 1.0 / h2))
    else:
        prior_m2 = np.ones(max(nm - 2, 0))
    tau_sigma = settings.sigma_torque_Nm / np.sqrt(settings.shooting_interval_s)
    nz = z0_size(model)
    z0_mean, z0_info = np.zeros(nz), np.zeros((nz, nz))
    # an arrival cost holds the earlier windows' information *with* their priors: the faces' prior and
    # the field error's stationary prior at the first knot are then not applied again
    n_prior = len(prior.mean) if prior.active else 0
    carried = {"faces": bool(model.n_faces) and n_prior >= _z0_length(model.n_faces, False, False),
               "field": bool(model.n_field) and n_prior >= _z0_length(model.n_faces, True, False),
               "slope": carries_slope(model) and n_prior == nz,
               "bias_slope": model.bias_integrated and n_prior == nz}
    if carried["slope"] and accel == 0.0 and len(prior_m):
        # the first interval's walk increment is in the carried slope's information already
        prior_m = np.concatenate([[OFF_SIGMA], prior_m[1:]])
    if carried["bias_slope"]:
        # the first interval's slope is the arrival cost's (its walk prior was the first window's)
        prior_c = np.concatenate([[OFF_SIGMA], prior_c[1:]])
    if prior.active:
        if len(prior.mean) not in (len(Z0_NAMES), _z0_length(model.n_faces, False, False), nz):
            raise ValueError(f"an arrival cost of {len(prior.mean)} components for a model with {nz}")
        z0_mean[:len(prior.mean)] = prior.mean       # a shorter prior leaves the faces and field error free
        z0_info[:len(prior.mean), :len(prior.mean)] = prior.sqrt_info
    if model.n_faces:
        sun, lit = sun_and_light(arc.epoch0, ends_t.ravel(), r)
        sun, lit = sun.T, lit.reshape(M, P + 1).T
    else:
        sun, lit = np.zeros((3, 0)), np.zeros((0, 0))
    vals = {
        "h": layout.step_s, "b": b.T, "r": r.T, "bs": bs.reshape(-1, 3).T, "oh": oh.reshape(-1, 3).T,
        "y": y.T, "w": w.T, "ca": ca_.reshape(-1, P + 1).T, "cb": cb_.reshape(-1, P + 1).T, "Wc": Wc, "Wm": Wm,
        "sigma": sigma, "k_ref": k_ref,
        "huber": settings.huber_threshold, "prior_c": prior_c, "slope_c": slope_c, "prior_c2": prior_c2,
        "prior_m": prior_m, "prior_tau": tau_sigma,
        "slope_m": slope_m, "prior_m2": prior_m2,
        "z0_mean": z0_mean, "z0_sqrt_info": z0_info,
        "Wc0": hat_weights(layout.node_t_s[:1], model.bias_knots_s)[0],
        "Wm0": (hat_weights(layout.node_t_s[:1], model.dipole_knots_s)[0] if model.dipole != "none"
                else np.zeros(1)),
        "sun": sun, "lit": lit, "prior_panel": settings.sigma_panel_Am2 if not carried["faces"] else OFF_SIGMA,
        "Wf": hat_weights(mid, model.field_knots_s) if model.n_field else np.zeros((M, 1)),
        "Wf0": hat_weights(layout.node_t_s[:1], model.field_knots_s)[0] if model.n_field else np.zeros(1),
        **_field_priors(model, settings, first_carried=carried["field"]),
    }
    for n in ("Wc", "Wm", "Wc0", "Wm0", "Wf", "Wf0"):
        vals[n] = _nonzeros(vals[n], prob.wshapes[n], prob.patterns[n])
    return np.concatenate([np.asarray(vals[n], dtype=float).ravel(order="F") for n in prob.pnames])


#: The prior sigma that switches a prior term off (its residual is then ~1e-300 of the unknown).
OFF_SIGMA = 1e300


def _field_priors(model: Model, settings: SmootherSettings, first_carried: bool = False) -> dict:
    """The field error's Gauss-Markov prior at its knots: f(t_j+1) = φ f(t_j) + u, φ = exp(−Δt/τ).

    Each component has the stationary sigma σ = field_error_nT/√3 (the
    setting is the vector's RMS magnitude, as in [ekf]) and its innovation
    u the sigma σ √(1 − φ²), so the knots are exactly the process sampled
    there; between knots the field error is interpolated linearly.  With
    ``first_carried`` an arrival cost holds the first knot (and the
    stationary prior through the earlier windows): its own prior is off.
    """
    sd = settings.field_error_nT / np.sqrt(3.0)
    dt = np.diff(model.field_knots_s)
    phi = np.exp(-dt / settings.field_error_correlation_s)
    return {"prior_f0": OFF_SIGMA if first_carried else max(sd, 1e-300), "phi_f": phi,
            "prior_f": np.maximum(sd * np.sqrt(1.0 - phi ** 2), 1e-300)}


def _pack(prob: _Problem, init: Initial, k_ref: float, model: Model, M: int) -> np.ndarray:
    """Initial guess in the scaled decision vector."""
    w0 = np.zeros(prob.n_w)
    xn = np.array(init.x_nodes, dtype=float)
    xn[:, 4:] /= W_SCALE_RAD_S
    w0[prob.index["X"]] = xn.ravel()
    w0[prob.index["k"]] = init.k / k_ref
    w0[prob.index["C"]] = (np.asarray(init.c_knots) / C_SCALE).ravel()
    if model.dipole != "none":
        w0[prob.index["Md"]] = (np.asarray(init.m_knots) / M_SCALE_AM2).ravel()
    if model.n_faces and init.d_faces is not None and len(init.d_faces) == model.n_faces:
        w0[prob.index["D"]] = (np.asarray(init.d_faces) / M_SCALE_AM2).ravel()
    if model.n_field and init.f_knots is not None and len(init.f_knots) == model.n_field:
        w0[prob.index["F"]] = (np.asarray(init.f_knots) / FE_SCALE_NT).ravel()
    return w0


def solve(arc: Arc, inertia: dyn.Inertia, settings: SmootherSettings, model: Model, init: Initial,
          sigma: float, prior: Prior | None = None, layout: Layout | None = None, warm: bool = False) -> Solution:
    """Solve the NLP of one arc from ``init`` (states at the layout's nodes).

    ``warm``: ``init`` is a previous solution's trajectory, near the answer (a window's warm start): the
    NLP with the readings' residuals lifted, a third faster per iteration (`_build`).
    """
    layout = layout or make_layout(arc.t_s, settings.shooting_interval_s,
                                   with_step_for(settings, init.x_nodes).max_step_s)
    prob = get_problem(inertia, layout, model, settings, lifted_residuals=warm)
    k_ref = float(init.k)
    prior = prior or Prior()
    p = _parameters(prob, arc, layout, model, settings, sigma, k_ref, prior)
    w0 = np.array(prob.expand_fn(_pack(prob, init, k_ref, model, layout.M), p)).ravel()
    return _run_solver(prob, w0, p, layout, model, k_ref, sigma)


def _run_solver(prob: _Problem, w0: np.ndarray, p: np.ndarray, layout: Layout, model: Model, k_ref: float,
                sigma: float) -> Solution:
    """IPOPT on ``prob`` from the solver's vector ``w0`` with parameters ``p`` (k bounded below), unpacked."""
    lbx = -np.inf * np.ones(len(w0))
    ubx = np.inf * np.ones(len(w0))
    lbx[prob.index["k"]] = 1e-3
    t0 = time.perf_counter()
    sol = prob.solver(x0=w0, p=p, lbg=0.0, ubg=0.0, lbx=lbx, ubx=ubx)
    solve_s = time.perf_counter() - t0
    stats = prob.solver.stats()
    w = np.array(sol["x"]).ravel()[:prob.n_w]
    return _unpack(prob, w, p, layout, model, k_ref, sigma, stats, solve_s)


def _unpack(prob, w, p, layout, model, k_ref, sigma, stats, solve_s) -> Solution:
    M, S = layout.M, layout.S
    xn = w[prob.index["X"]].reshape(M + 1, 7).copy()
    xn[:, 4:] *= W_SCALE_RAD_S
    k = float(w[prob.index["k"]][0] * k_ref)
    c = w[prob.index["C"]].reshape(-1, 3) * C_SCALE
    m = w[prob.index["Md"]].reshape(-1, 3) * M_SCALE_AM2 if model.dipole != "none" else np.zeros((1, 3))
    tau = w[prob.index["T"]].reshape(M, 3) if model.torque else np.zeros((M, 3))
    d_faces = w[prob.index["D"]].reshape(-1, 3) * M_SCALE_AM2
    f_knots = w[prob.index["F"]].reshape(-1, 3) * FE_SCALE_NT
    e_raw, E = prob.residual_fn(w, p)
    e_raw = np.array(e_raw).ravel().reshape(M, S)
    xs = np.array(prob.slots_fn(w, p)).reshape(7, M, S).transpose(1, 2, 0)
    n = int(np.sum(layout.reading >= 0))
    chi2 = float(np.sum((e_raw / sigma) ** 2) / max(n, 1))
    return Solution(layout=layout, model=model, x_nodes=xn, k=k, c_knots=c, m_knots=m, tau=tau * 1.0,
                    x_slots=xs, e_raw=e_raw, status=stats.get("return_status", "unknown"),
                    success=bool(stats.get("success", False)), iterations=int(stats.get("iter_count", -1)),
                    chi2=chi2, cost=float(0.5 * np.sum(np.square(np.array(E)))), build_s=prob.build_s,
                    solve_s=solve_s, w_opt=w, p_val=p, problem=prob, d_faces=d_faces, f_knots=f_knots)


def propagate_nodes(x_start: np.ndarray, t_start_s: float, node_t_s: np.ndarray, arc: Arc, m_body_Am2: np.ndarray,
                    inertia: dyn.Inertia, max_step_s: float) -> np.ndarray:
    """States at ``node_t_s`` by RK4 from ``x_start`` at ``t_start_s`` (initial guesses of new nodes)."""
    from .seed import Propagation, propagate

    grid = [t_start_s]
    for t in node_t_s:
        n = max(1, int(np.ceil((t - grid[-1]) / max_step_s - 1e-9)))
        grid.extend(grid[-1] + (t - grid[-1]) * np.arange(1, n + 1) / n)
    grid = np.array(grid)
    b, r = arc.env_at(grid)
    prop = Propagation(t_s=grid, left=np.zeros(0, int), frac=np.zeros(0), b_gcrf_nT=b, r_gcrf_km=r)
    states = propagate(np.asarray(x_start)[None], prop, np.asarray(m_body_Am2)[None], inertia)[:, 0]
    return states[np.searchsorted(grid, node_t_s - 1e-9)]


def choose_model(settings: SmootherSettings, duration_s: float, dipole: str | None = None) -> str:
    """The dipole model to fit: the case's choice, or for ``auto`` by the arc's length.

    A piecewise-linear dipole needs at least two knot spacings of data;
    shorter arcs get a constant dipole.
    """
    d = dipole or settings.dipole
    if d == "linear" and settings.dipole_knot_s >= duration_s:
        from .errors import SettingsError

        raise SettingsError(None, f"[smoother] dipole_knot_s = {settings.dipole_knot_s:g} s is not shorter than "
                            f"the arc ({duration_s:.0f} s): a piecewise-linear dipole needs at least two knots "
                            f"inside it; use dipole = \"constant\" or a shorter spacing")
    if d == "auto":
        return "linear" if duration_s >= 2 * settings.dipole_knot_s else "constant"
    return d


def stage_dipole(dipole: str, span_s: float, settings: SmootherSettings) -> str:
    """The dipole model a partial span fits: a piecewise-linear one only once it holds two knot spacings.

    A varying dipole fitted as a constant raises chi2 enough to get the right basin abandoned, so a
    stage switches to the final model as soon as it can hold it.
    """
    return dipole if (dipole != "linear" or span_s >= 2 * settings.dipole_knot_s) else "constant"


def make_model(settings: SmootherSettings, t0_s: float, t1_s: float, dipole: str) -> Model:
    """Knots of the dipole and bias models over [t0, t1], and the faces when ``panels = "on"``."""
    dk = knot_times(t0_s, t1_s, settings.dipole_knot_s) if dipole == "linear" else np.array([t0_s])
    long_enough = (t1_s - t0_s) >= 2 * settings.bias_knot_s
    bk = knot_times(t0_s, t1_s, settings.bias_knot_s) if settings.bias == "linear" and long_enough \
        else np.array([t0_s])
    # panels = "auto" is resolved by find_solution / smooth_windows (choose_panels); a model made
    # directly from unresolved settings is the walk model, as `dipole_densities` says
    normals = panel_normals(settings) if settings.panels == "on" else ()
    fk = knot_times(t0_s, t1_s, settings.field_error_knot_s) if settings.field_error_nT > 0 else np.zeros(0)
    return Model(dipole=dipole, dipole_knots_s=dk, bias_knots_s=bk, torque=settings.sigma_torque_Nm > 0,
                 normals=normals, field_knots_s=fk,
                 bias_integrated=settings.bias_process == "integrated" and len(bk) > 2)


def panel_normals(settings: SmootherSettings) -> tuple:
    """The faces' unit outward normals (body axes) of the panels model, from ``panel_normals_body``."""
    try:
        nrm = dyn.unit_normals(settings.panel_normals_body)
    except ValueError as e:
        from .errors import SettingsError

        raise SettingsError(None, f"[smoother] panel_normals_body: {e}") from None
    return tuple(tuple(float(v) for v in row) for row in nrm)


def _values_at(knots_s: np.ndarray, values: np.ndarray, t_s: np.ndarray) -> np.ndarray:
    return hat_weights(np.atleast_1d(t_s), knots_s) @ values


@dataclass(frozen=True)
class Track:
    """A trajectory to start later nodes from: states (N, 7), dipole (N, 3) A m² and offsets c (N, 3) at ``t_s``."""

    t_s: np.ndarray
    x: np.ndarray
    m: np.ndarray
    c: np.ndarray


def nodes_from_track(track: Track, node_t_s: np.ndarray, arc: Arc, inertia: dyn.Inertia,
                     max_step_s: float) -> np.ndarray:
    """States at ``node_t_s``: each propagated by RK4 (with the track's dipole) from the track's last row before it."""
    i = np.clip(np.searchsorted(track.t_s, node_t_s + 1e-9) - 1, 0, len(track.t_s) - 1)
    x = track.x[i].copy()
    t0 = track.t_s[i]
    dt = node_t_s - t0
    n = max(1, int(np.ceil(np.max(np.abs(dt)) / max_step_s - 1e-9)))
    h = dt / n
    zero = np.zeros_like(track.m[i])
    b0, r0 = arc.env_at(t0)
    for j in range(1, n + 1):
        b1, r1 = arc.env_at(t0 + j * h)
        x = dyn.rk4_step(x, h[:, None], track.m[i], b0, b1, r0, r1, zero, inertia)
        x[:, :4] /= np.linalg.norm(x[:, :4], axis=1, keepdims=True)
        b0, r0 = b1, r1
    return x


def initial_from(prev: Solution, layout: Layout, model: Model, arc: Arc, inertia: dyn.Inertia,
                 max_step_s: float, track: Track | None = None) -> Initial:
    """Warm start of a new layout from a previous solution (a shorter stage or the last window).

    Nodes inside the previous span take its state at the nearest slot.  Later
    nodes come from ``track`` when given (a filter run on from the previous
    solution's end: `filter_track`), else they are propagated from its
    last state with its last dipole.  k is kept; bias and dipole knots are
    interpolated inside the previous span, and beyond it taken from the track
    or held constant.
    """
    old_t = prev.layout.node_t_s
    inside = layout.node_t_s <= old_t[-1] + 1e-9
    xn = np.empty((layout.M + 1, 7))
    all_t = np.concatenate([old_t[:1], prev.layout.slot_t_s.ravel()])
    all_x = np.concatenate([prev.x_nodes[:1], prev.x_slots.reshape(-1, 7)])
    idx = np.clip(np.searchsorted(all_t, layout.node_t_s[inside] - 1e-9), 0, len(all_t) - 1)
    xn[inside] = all_x[idx]
    has_dipole = prev.model.dipole != "none"
    if np.any(~inside):
        if track is not None:
            xn[~inside] = nodes_from_track(track, layout.node_t_s[~inside], arc, inertia, max_step_s)
        else:
            m_end = _values_at(prev.model.dipole_knots_s, prev.m_knots, old_t[-1:])[0] if has_dipole else np.zeros(3)
            xn[~inside] = propagate_nodes(prev.x_slots[-1, -1], old_t[-1], layout.node_t_s[~inside], arc,
                                          m_end, inertia, max_step_s)
    c_k = _values_at(prev.model.bias_knots_s, prev.c_knots, model.bias_knots_s)
    m_k = (_values_at(prev.model.dipole_knots_s, prev.m_knots, model.dipole_knots_s) if has_dipole
           else np.zeros((len(model.dipole_knots_s), 3)))
    if track is not None:
        for knots, values, series in ((model.bias_knots_s, c_k, track.c), (model.dipole_knots_s, m_k, track.m)):
            late = knots > old_t[-1] + 1e-9
            if np.any(late) and len(values):
                j = np.clip(np.searchsorted(track.t_s, knots[late] - 1e-9), 0, len(track.t_s) - 1)
                values[late] = series[j]
    f_k = np.zeros((model.n_field, 3))
    if model.n_field and prev.model.n_field:            # inside the previous span; zero (its mean) beyond
        inside_f = model.field_knots_s <= prev.model.field_knots_s[-1] + 1e-9
        f_k[inside_f] = _values_at(prev.model.field_knots_s, prev.f_knots, model.field_knots_s[inside_f])
    return Initial(x_nodes=xn, k=prev.k, c_knots=c_k, m_knots=m_k, d_faces=prev.d_faces, f_knots=f_k)


def z0_size(model: Model) -> int:
    """Components of the arrival-cost vector z0: `Z0_NAMES`, the faces' 3F, the field error's 3 if on, the
    dipole's slope's 3 if carried (`carries_slope`), the offsets' slope's 3 if they are an integrated walk."""
    return _z0_length(model.n_faces, bool(model.n_field), carries_slope(model), model.bias_integrated)


def _z0_length(n_faces: int, field: bool, slope: bool, bias_slope: bool = False) -> int:
    """z0's length, in its order: `Z0_NAMES`, the faces' 3 each, the field error's 3, the dipole's slope's 3,
    the offsets' slope's 3."""
    return len(Z0_NAMES) + 3 * n_faces + (3 if field else 0) + (3 if slope else 0) + (3 if bias_slope else 0)


def carries_slope(model: Model) -> bool:
    """Whether z0 holds the dipole's slope over the first knot interval: the panels model's dipole is a walk
    plus an integrated walk, whose state at a time is the value *and* the rate; the arrival cost carried the
    value only, and each window learnt the rate again from its own readings."""
    return _carries_slope(model.n_faces, model.dipole != "none", len(model.dipole_knots_s))


def _carries_slope(n_faces: int, dipole_on: bool, n_knots: int) -> bool:
    return n_faces > 0 and dipole_on and n_knots > 2


def _p_slice(prob: _Problem, name: str) -> slice:
    o = 0
    for n, shape in zip(prob.pnames, prob.pshapes):
        size = int(np.prod(shape))
        if n == name:
            return slice(o, o + size)
        o += size
    raise KeyError(name)


def robust_chi2(e_raw: np.ndarray, sigma: float, clip: float = 5.0) -> float:
    """Chi-square per reading with each term clipped at ``clip²``, so a few outliers cannot fail a good fit.

    Infinite when a residual is not finite (IPOPT's ``Invalid_Number_Detected``): such a fit is the
    worst, not one whose NaN compares false with every limit.
    """
    r2 = (np.asarray(e_raw) / sigma) ** 2
    if not np.all(np.isfinite(r2)):
        return float("inf")
    return float(np.mean(np.minimum(r2, clip * clip)))
