"""Global seed: a coarse differential-evolution search that needs no initial guess.

Searched (9 numbers): the initial attitude as a rotation vector (3, rad, inside
the ball of radius π), the initial body rate (3, deg/s) and a constant
residual dipole (3, A·m²).  The scale ``k`` and the offsets ``c = k·ΔB`` enter
the readings linearly, ``y_i = k·b_i + c[axis_i]`` with ``b_i = (A(q_i) B_i)[axis_i]``,
so for every candidate they are solved in closed form by linear least squares
(with ``k ≥ 0``) and the search stays nine-dimensional.  The whole population
is propagated at once: `smoother.dynamics.rk4_step` as one CasADi function mapped over the batch.

The published batch method (`de_batch`) is here too: DE over
``ξ = [Λ(t0), ω(t0), k, ΔB]`` on the whole arc with the published cost
``Φ(ξ) = Σ (y_i − ŷ_i)²`` and gravity-gradient torque only.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import tempfile
import threading
import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np
from scipy.optimize import differential_evolution

from . import attitude as att
from . import dynamics as dyn
from .arc import Arc, noise_sigma_from_data
from .settings import SeedSettings


@dataclass(frozen=True)
class Propagation:
    """A regular step grid through the readings of an arc, for fast batch propagation.

    ``t_s`` (S+1,) step boundaries, at most ``step_s`` apart; each reading lies
    in step ``left`` (N,) at fraction ``frac`` (N,) and is read off a cubic
    Hermite interpolation of the quaternion (its derivative from the
    kinematics at both ends), accurate to ~(ω h)^4 / 384: 2e-6 at 5 deg/s and
    2-s steps.  ``b_gcrf_nT``, ``r_gcrf_km`` (S+1, 3) environment at the boundaries.
    """

    t_s: np.ndarray
    left: np.ndarray
    frac: np.ndarray
    b_gcrf_nT: np.ndarray
    r_gcrf_km: np.ndarray


def step_grid(arc: Arc, step_s: float) -> Propagation:
    """The propagation grid of an arc: boundaries every ``step_s`` from its first reading to its last."""
    t0, t1 = arc.t_s[0], arc.t_s[-1]
    n = max(1, int(np.ceil((t1 - t0) / step_s - 1e-9)))
    grid = t0 + (t1 - t0) * np.arange(n + 1) / n
    b, r = arc.env_at(grid)
    left = np.clip(np.searchsorted(grid, arc.t_s, side="right") - 1, 0, n - 1)
    frac = (arc.t_s - grid[left]) / (grid[left + 1] - grid[left])
    return Propagation(t_s=grid, left=left, frac=frac, b_gcrf_nT=b, r_gcrf_km=r)


#: Propagators by (inertia, batch size, steps), least recently used dropped first.
_PROPAGATORS: dict = {}
_MAX_PROPAGATORS = 32
_PROPAGATORS_LOCK = threading.Lock()


def _propagator(inertia: dyn.Inertia, n: int, steps: int) -> ca.Function:
    """``steps`` RK4 steps of the model (`dynamics.rk4_step`, quaternion renormalised) for a batch of n states.

    One CasADi call for the whole propagation: the step accumulated over the
    grid (``mapaccum``, the dipole and disturbance torque carried along with
    the state) and mapped over the batch.  Inputs
    z (13, n) = (x, m, tau) per member, dt (1, steps), b0, b1, r0, r1
    (3, steps) the field and position at each step's ends, shared; output
    (13, steps n): the states after each step, member by member.  Measured on
    the DE search of a 120-s sub-arc (240 candidates, 2-s steps): the step as
    numpy operations cost ~10x more (per-operation overhead); one call per
    step 3.4 s of calls against 2.5 s; a map on two threads 4.6 s, slower
    than serial (docs/design/smoother.md).  The step itself is compiled when
    a compiler is at hand (`_step_function`).
    """
    key = (tuple(np.ravel(inertia.J)), int(n), int(steps))
    with _PROPAGATORS_LOCK:          # `in_threads` asks from several threads; build each shape once
        return _propagator_locked(key, inertia, n, steps)


#: The search's RK4 step per inertia, compiled or not (`_step_function`).
_STEPS: dict = {}
#: gcc flags of the compiled step: no contraction into fused multiply-adds, so that the compiled step
#: computes what CasADi's virtual machine computes, operation for operation (bit-identical states)
JIT_FLAGS = ("-O2", "-ffp-contract=off")


def jit_wanted() -> bool:
    """Whether the search's step is compiled: ``SMOOTHER_JIT`` (0/off/false/no: never), and a gcc on PATH."""
    if os.environ.get("SMOOTHER_JIT", "").strip().lower() in ("0", "off", "false", "no"):
        return False
    return shutil.which("gcc") is not None


def _step_function(inertia: dyn.Inertia) -> ca.Function:
    """One RK4 step of the model (`dynamics.rk4_step`, quaternion renormalised) on z = (x, m, tau).

    Compiled to C by CasADi's JIT (gcc, `JIT_FLAGS`) when `jit_wanted`, else run by CasADi's virtual
    machine.  Measured (2026-12-17, the DE search's 120-member batches over a 120-s sub-arc): 68 ms a
    propagation in the virtual machine, 14 ms compiled (20 ms with -O1, 19 with -O3), the same states to
    the last bit; 0.4 s to compile, once per inertia and process.  A failed compilation falls back to the
    virtual machine.
    """
    key = tuple(np.ravel(inertia.J))
    if key not in _STEPS:
        z = ca.SX.sym("z", 13)
        dt = ca.SX.sym("dt")
        b0, b1, r0, r1 = (ca.SX.sym(name, 3) for name in ("b0", "b1", "r0", "r1"))
        xn = dyn.rk4_step(z[:7], dt, z[7:10], b0, b1, r0, r1, z[10:13], inertia)
        zn = ca.vertcat(xn[:4] / ca.norm_2(xn[:4]), xn[4:], z[7:])
        args = [z, dt, b0, b1, r0, r1]
        f = _compiled("seed_step", args, [zn]) if jit_wanted() else None
        _STEPS[key] = (f, True) if f is not None else (ca.Function("seed_step", args, [zn]), False)
    return _STEPS[key][0]


def _compiled(name: str, args: list, outs: list) -> ca.Function | None:
    """The SX function compiled by CasADi's JIT (gcc, `JIT_FLAGS`, in the temp directory), None if that fails."""
    opts = {"jit": True, "compiler": "shell",
            "jit_options": {"flags": list(JIT_FLAGS), "verbose": False, "directory": tempfile.gettempdir() + os.sep}}
    try:
        return ca.Function(name, args, outs, opts)
    except RuntimeError:
        return None


def step_compiled(inertia: dyn.Inertia) -> bool:
    """Whether the search's step for this inertia runs compiled (`_step_function`)."""
    with _PROPAGATORS_LOCK:
        _step_function(inertia)
        return _STEPS[tuple(np.ravel(inertia.J))][1]


def _propagator_locked(key, inertia: dyn.Inertia, n: int, steps: int) -> ca.Function:
    f = _PROPAGATORS.pop(key, None)
    if f is None:
        f = _step_function(inertia).mapaccum("seed_propagation", int(steps))
        if n > 1:
            f = f.map("seed_propagation_batch", "serial", int(n), [1, 2, 3, 4, 5], [])
        while len(_PROPAGATORS) >= _MAX_PROPAGATORS:
            _PROPAGATORS.pop(next(iter(_PROPAGATORS)))
    _PROPAGATORS[key] = f
    return f


def propagate(x0: np.ndarray, prop: Propagation, m_body_Am2: np.ndarray, inertia: dyn.Inertia,
              tau_body_Nm: np.ndarray | None = None) -> np.ndarray:
    """States at every grid boundary for a batch of initial states.

    x0 (P, 7), m (P, 3) -> (S+1, P, 7); quaternions renormalised each step.
    """
    x = np.array(x0, dtype=float)
    batch = x.shape[:-1]
    x = x.reshape(-1, 7)
    n = len(x)
    m = np.broadcast_to(np.asarray(m_body_Am2, dtype=float), batch + (3,)).reshape(n, 3)
    tau = np.zeros((n, 3)) if tau_body_Nm is None else \
        np.broadcast_to(np.asarray(tau_body_Nm, dtype=float), batch + (3,)).reshape(n, 3)
    steps = len(prop.t_s) - 1
    out = np.empty((steps + 1, n, 7))
    out[0] = x
    if steps:
        f = _propagator(inertia, n, steps)
        b, r = prop.b_gcrf_nT, prop.r_gcrf_km
        z = f(np.hstack([x, m, tau]).T, np.diff(prop.t_s)[None], b[:-1].T, b[1:].T, r[:-1].T, r[1:].T)
        out[1:] = np.asarray(z).reshape(13, n, steps)[:7].transpose(2, 1, 0)
    return out.reshape((steps + 1,) + batch + (7,))


#: Fewest population members per thread worth a split (below it the threads' overhead wins).
_MIN_ROWS_PER_THREAD = 16
_POOL: dict = {}


def in_threads(fn, z: np.ndarray) -> np.ndarray:
    """``fn(z)`` of a batch z (P, ...) computed on row chunks in `nlp.eval_threads` threads.

    Every member of a batch is independent (a propagation, its projection,
    its cost), so the chunks give the same numbers as one call, in the same
    order: deterministic.  CasADi's propagation and numpy's array operations
    release the GIL; measured on the DE search of a 120-s sub-arc (340
    members): one propagation 64 ms serial, 43 ms on two threads.
    """
    from .nlp import eval_threads

    n = eval_threads()
    rows = len(z)
    n = min(n, rows // _MIN_ROWS_PER_THREAD)
    if n <= 1:
        return fn(z)
    pool = _POOL.get(n)
    if pool is None:
        from concurrent.futures import ThreadPoolExecutor

        pool = _POOL[n] = ThreadPoolExecutor(max_workers=n, thread_name_prefix="smoother-seed")
    parts = np.array_split(np.arange(rows), n)
    return np.concatenate(list(pool.map(lambda ix: fn(z[ix]), parts)), axis=0)


def quaternions_at_readings(states: np.ndarray, prop: Propagation) -> np.ndarray:
    """Cubic-Hermite quaternions at the readings from boundary states (S+1, P, 7) -> (N, P, 4)."""
    h = np.diff(prop.t_s)[prop.left][:, None, None]
    a, b = states[prop.left], states[prop.left + 1]
    qa, qb = a[..., :4], b[..., :4]
    da = att.derivative(qa, a[..., 4:]) * h
    db = att.derivative(qb, b[..., 4:]) * h
    h00, h10, h01, h11 = dyn.hermite_basis(prop.frac[:, None, None])
    q = h00 * qa + h10 * da + h01 * qb + h11 * db
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def body_field_at_readings(states: np.ndarray, prop: Propagation, arc: Arc) -> np.ndarray:
    """Model body-field component (nT) of each reading for a batch of trajectories: (P, N)."""
    q = quaternions_at_readings(states, prop)       # (N, P, 4)
    b = att.rotate(q, arc.b_gcrf_nT[:, None, :])    # (N, P, 3)
    return np.take_along_axis(b, arc.axis[:, None, None], axis=2)[..., 0].T


#: A reading that a candidate misses by more than this many noise scales is an outlier to the search's polish
#: and its fit test: it is left out of the candidate's k and offsets and counts as this many scales in its
#: cost (a truncated square).  The scale is the larger of the readings' sigma and the candidate's own residual
#: scale (1.4826 x the median absolute residual), so a smooth misfit (a wrong candidate's, its largest
#: residual within a few of its scales) keeps its least-squares cost, and a right candidate with a gross
#: outlier in its sub-arc is not pulled off by it (holdout-combined draw 15: the best of a 360-s sub-arc holding
#: readings 220 sigma off polished 0.5 deg from the truth at 12.3 sigma RMS, outlier-aware 0.3 deg at 1.25).
#: Ten, not fewer: at 5 a wrong candidate's polish of a model-consistent arc (global-convergence draw 40, a
#: 0.09-deg/s rotator whose candidates all fit their sub-arc at 1.005 sigma) truncated a reading on the way and
#: ended 1.4 deg elsewhere, which sent the run to another basin; at 10 its 24 candidates are the least-squares
#: ones to the last digit printed.  The outliers that wreck a least-squares seed are far beyond (the sweeps'
#: 67-455 sigma).
SEED_CLIP = 10.0
#: At most this fraction of a candidate's readings is truncated (the largest residuals): outliers are rare
#: (the sweeps' defects up to 3 %), and a wrong candidate that hid a larger part of its misfit that way fitted
#: the rest well (holdout-combined draw 7, with the search's own cost outlier-aware and no such bound: 2.1
#: sigma RMS 37 deg off).
SEED_CLIP_FRACTION = 0.05
#: Reweighting passes of the outlier-aware fit (the second changes k and the offsets by ~1e-3 of the first's).
SEED_CLIP_PASSES = 2


def _scale_offsets(b: np.ndarray, y: np.ndarray, axis: np.ndarray, weight: np.ndarray | None):
    """Least squares of ``y = k b + c[axis]`` per candidate (row of b, P x N) with the readings' weights
    ``weight`` (P x N; all 1 when None), k >= 0; -> k (P,), c (P, 3), residuals (P, N) of every reading."""
    masks = [axis == a for a in range(3)]
    if weight is None:
        nax = np.array([max(int(np.sum(mk)), 1) for mk in masks], dtype=float)
        # eliminate c per axis: c_a = mean_a(y - k b); then k from the centred data
        yb = np.broadcast_to(np.array([np.sum(y[mk]) for mk in masks]) / nax, (len(b), 3))  # (P, 3)
        bb = np.stack([np.sum(b[:, mk], axis=1) for mk in masks], axis=1) / nax             # (P, 3)
        w = 1.0
    else:
        w = weight
        nax = np.stack([np.maximum(np.sum(w[:, mk], axis=1), 1e-30) for mk in masks], axis=1)
        yb = np.stack([np.sum(w[:, mk] * y[mk][None, :], axis=1) for mk in masks], axis=1) / nax
        bb = np.stack([np.sum(w[:, mk] * b[:, mk], axis=1) for mk in masks], axis=1) / nax
    y_c = y[None, :] - yb[:, axis]                                                         # (P, N)
    b_c = b - bb[:, axis]                                                                  # (P, N)
    k = np.maximum(np.sum(w * b_c * y_c, axis=1) / np.maximum(np.sum(w * b_c * b_c, axis=1), 1e-30), 0.0)
    c = yb - k[:, None] * bb
    return k, c, y[None, :] - k[:, None] * b - c[:, axis]


def _clip_limits(res: np.ndarray, sigma: float) -> np.ndarray:
    """Each candidate's truncation (P, 1): `SEED_CLIP` noise scales, or higher where more than
    `SEED_CLIP_FRACTION` of its readings lie beyond (then the largest of them only)."""
    scale = np.maximum(sigma, 1.4826 * np.median(np.abs(res), axis=1))
    n = res.shape[1]
    n_cap = max(1, int(SEED_CLIP_FRACTION * n))
    if n_cap >= n:
        return np.full((len(res), 1), np.inf)
    kth = np.partition(np.abs(res), n - n_cap - 1, axis=1)[:, n - n_cap - 1]
    return np.maximum(SEED_CLIP * scale, kth)[:, None]


def _clipped_fit(b: np.ndarray, arc: Arc, sigma: float | None):
    """k (P,), c (P, 3) and the residuals (P, N).  Without ``sigma`` plain least squares.  With it
    outlier-aware and weighted as the smoother weighs the readings (`Arc.weights`: a reading whose value
    moves fast under timing jitter is noisier; holdout-combined draw 3, 0.09 s of jitter at 3.9 deg/s: the
    truth fits its sub-arc at 4.9 sigma RMS unweighted, 1.03 weighted): the weighted residuals, truncated at
    `_clip_limits` (their squares are the truncated squares of the cost) after `SEED_CLIP_PASSES` fits
    without the readings beyond."""
    if sigma is None:
        return _scale_offsets(b, arc.y, arc.axis, None)
    w = arc.weights()
    w2 = np.broadcast_to(w * w, b.shape)
    k, c, res = _scale_offsets(b, arc.y, arc.axis, None if arc.weight is None else w2)
    for n_pass in range(SEED_CLIP_PASSES + 1):
        r = res * w
        limit = _clip_limits(r, sigma)
        keep = np.abs(r) <= limit
        if n_pass == SEED_CLIP_PASSES or np.all(keep):
            return k, c, np.clip(r, -limit, limit)
        k, c, res = _scale_offsets(b, arc.y, arc.axis, w2 * keep)


def fit_scale_offsets(b: np.ndarray, arc: Arc, sigma: float | None = None) -> tuple[np.ndarray, np.ndarray,
                                                                                      np.ndarray]:
    """Linear least squares of ``y = k b + c[axis]`` for each candidate, with k >= 0.

    b (P, N) -> k (P,), c (P, 3) sensor units, residual sum of squares (P,).
    With the readings' ``sigma``, outlier-aware: the readings a candidate misses by more than `SEED_CLIP`
    noise scales are left out of its fit and count as that many in its sum (`_clipped_fit`).
    Each candidate's numbers are reduced along its own row only (no matrix
    products, whose blocking depends on P), so a batch split into chunks
    (`in_threads`) gives them to the last bit.
    """
    k, c, res = _clipped_fit(b, arc, sigma)
    return k, c, np.sum(res * res, axis=1)


@dataclass
class SeedResult:
    """Best candidate of the search.

    ``x0`` (7,) initial state at ``t0_s``; ``m_body_Am2`` (3,); ``k``; ``c`` (3,)
    offsets ``k·ΔB`` in sensor units; ``cost`` residual sum of squares; ``rms``
    residual RMS (sensor units); ``history`` best cost per generation;
    ``candidates`` (P, 9) the final population, best first, for re-seeding.
    """

    t0_s: float
    x0: np.ndarray
    m_body_Am2: np.ndarray
    k: float
    c: np.ndarray
    cost: float
    rms: float
    history: list = field(default_factory=list)
    candidates: np.ndarray | None = None
    wall_s: float = 0.0
    evaluations: int = 0
    covered_s: float = 0.0
    max_rate_deg_s: float = 0.0     # the rate bound of the search that found it (`search`)
    widenings: int = 0              # the searches `search` made with wider bounds, kept or not
    restarts: int = 0               # the searches `search` made with other random streams, kept or not
    notes: list = field(default_factory=list)      # what `search` did beyond one search, for the events

    @property
    def bias_nT(self) -> np.ndarray:
        return self.c / self.k if self.k > 0 else np.full(3, np.nan)


def decode(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Search vector(s) (..., 9) -> initial states (..., 7) and dipoles (..., 3)."""
    z = np.asarray(z, dtype=float)
    rotvec = z[..., 0:3]
    angle = np.linalg.norm(rotvec, axis=-1, keepdims=True)
    # fold the cube [-π, π]^3 onto the ball: directions beyond π are the same rotations
    rotvec = np.where(angle > np.pi, rotvec * (1.0 - 2.0 * np.pi / np.maximum(angle, 1e-12)), rotvec)
    q = att.from_rotvec(rotvec.reshape(-1, 3)).reshape(z.shape[:-1] + (4,))
    w = np.radians(z[..., 3:6])
    return np.concatenate([q, w], axis=-1), z[..., 6:9]


#: A polished seed candidate whose RMS on the sub-arc exceeds this many reading sigmas is not worth a solve
#: (right basins measured at 1.0-1.3 sigma, the flare case's defects included).
SEED_RMS_HOPELESS = 4.0
#: A search's best whose dipole has a component within this fraction of the bound presses against it.
DIPOLE_BOUND_MARGIN = 0.01
#: How many times `search` may double its rate bounds when nothing within them fits (5 -> 10 -> 20 deg/s).
RATE_WIDENINGS = 2
#: How many searches `search` makes at one rate bound, each with its own random stream, before it doubles the
#: bound.  The DE's population can converge into a wrong basin however large it is: holdout-combined draw 1
#: (a 12U at 4.8 deg/s, one axis every 6 s) on its 120-s sub-arc found the truth's basin with 3 of 12 random
#: streams, 125 deg off at 8.2 sigma with the others, with the population of 240 or of 960 alike; doubling
#: the bounds (all its rate components within 5 deg/s) only made the needle smaller.
SEARCH_STREAMS = 4
#: The random streams of one bound's searches: the seed plus this times 1, 2, ...
STREAM_STRIDE = 7919
#: How many searches `search` makes at the case's bounds on every arc, its own streams each, keeping the
#: one that fits its sub-arc best.  A wrong basin can fit a sparse sub-arc within `SEED_RMS_HOPELESS`, if
#: a little worse than the truth's: holdout-defects draw 2 (61 readings on 120 s, 2.5 % outliers) lands
#: 121.8 deg off at 0.60 sigma with the default stream, 0.9 deg off at 0.56 with each of the three others;
#: a longer sub-arc did not separate them better (240 s: two of four right).  A second stream costs one
#: more search (2-5 s) on every arc.
SEARCH_STREAMS_ALWAYS = 2


def rate_reach_deg_s(settings: SeedSettings) -> float:
    """The largest rate component `search` looks at, its bounds widened as far as they go, deg/s."""
    return float(settings.max_rate_deg_s) * 2.0 ** RATE_WIDENINGS


def search(arc: Arc, inertia: dyn.Inertia, settings: SeedSettings, progress=None,
           sigma: float | None = None, streams: int = SEARCH_STREAMS,
           always: int | None = None) -> SeedResult:
    """`search_once` with ``always`` random streams, the best fit kept; where even that does not fit the
    sub-arc, again with other streams and wider bounds.

    The first ``always`` searches (default `SEARCH_STREAMS_ALWAYS`, at most ``streams``) are made on every
    arc at the case's bounds, each with its own random stream, and the best fit of them is kept: a DE
    population converges into one basin, and on a sparse sub-arc a wrong one can fit nearly as well as the
    truth's.  A best candidate beyond `SEED_RMS_HOPELESS` reading sigmas RMS (``sigma``, default the arc's
    or the data's own; outliers count as `SEED_CLIP` sigmas) means the search missed the truth's basin or
    nothing within the bounds fits the sub-arc.  The search is then made again with other random streams, up
    to ``streams`` searches at the bound (default `SEARCH_STREAMS`), and then with the bounds doubled (up to
    `RATE_WIDENINGS` times), as many again at each: a tumble faster than the bounds allow (a 1-h arc at
    12 deg/s, 6, -4 and 9 a component: 577 sigma within the default 5 deg/s, 0.92 sigma and 0.24 deg from
    the truth within 10) is found the second way, a needle the first missed the first way.  A best that
    fits only with a component of its dipole at the bound (`_at_dipole_bound`: a wrong basin bent by more
    torque than the bound allows, as on holdout-defects draw 11 and varied-6u12u draw 5, 2.2-3.0 sigma
    120-178 deg off, where a third stream fits within it at 1.0-1.3 sigma in the truth's basin) does not
    end the search either: other streams at the case's bounds are searched until one fits with its dipole
    within the bound, and the better fit of all is kept (the 1-h bench arc's best at the bound, 1.71 sigma
    81 deg off, grows to the truth in the continuation; the third stream's within, 2.12 sigma 171 deg off,
    does not).  Beyond the first ``always``, the first search that fits is kept (at the case's bounds, the
    better one); when none does, the best of those at the case's bounds (a wider search's spurious fast
    fit is never kept).  The result's ``max_rate_deg_s`` is the
    bound of the search kept, its wall and evaluations count every search, ``widenings`` the searches at
    wider bounds, ``restarts`` those with other streams (the deliberate ones included), ``notes`` tell
    what was done beyond the deliberate streams, and which of those was kept when it was not the first.
    """
    sigma = float(sigma if sigma is not None else (arc.sigma or noise_sigma_from_data(arc)))
    streams = max(1, streams)
    always = min(max(1, SEARCH_STREAMS_ALWAYS if always is None else always), streams)
    sd = search_once(arc, inertia, settings, progress, sigma=sigma)
    wall, evals, notes, widenings, restarts = sd.wall_s, sd.evaluations, [], 0, 0
    best = sd
    fits = lambda r: r.rms <= SEED_RMS_HOPELESS * sigma                             # noqa: E731
    within = fits(sd) and not _at_dipole_bound(sd, settings)
    plan = [(level, stream) for level in range(RATE_WIDENINGS + 1) for stream in range(streams)][1:]
    for level, stream in plan:
        deliberate = level == 0 and stream < always
        if fits(best) and (within or level > 0) and not deliberate:
            break
        wide = dataclasses.replace(settings, max_rate_deg_s=settings.max_rate_deg_s * 2.0 ** level,
                                   seed=settings.seed + STREAM_STRIDE * stream)
        widenings, restarts = widenings + (level > 0), restarts + (stream > 0)
        if not deliberate:
            why = (f" only with its dipole at the bound ({settings.max_dipole_Am2:g} A m^2 a component)"
                   if fits(best) else "")
            notes.append(f"the search's best fits its {best.covered_s:.0f}-s sub-arc at {best.rms / sigma:.3g} "
                         f"sigma RMS{why}: searching again, rates up to {wide.max_rate_deg_s:g} deg/s a component"
                         + (f", random stream {stream + 1}" if stream else ""))
        other = search_once(arc, inertia, wide, progress, sigma=sigma)
        wall, evals = wall + other.wall_s, evals + other.evaluations
        within = within or (level == 0 and fits(other) and not _at_dipole_bound(other, settings))
        if deliberate:
            if other.rms < best.rms:
                notes.append(f"random stream {stream + 1} of the {always} made on every arc fits the "
                             f"{other.covered_s:.0f}-s sub-arc better than the first ({other.rms / sigma:.3g} "
                             f"against {best.rms / sigma:.3g} sigma RMS): kept")
                best = other
        elif fits(other) and (not fits(best) or other.rms < best.rms):
            best = other
            notes.append(f"that search fits it at {other.rms / sigma:.3g} sigma RMS: kept")
        elif fits(other):
            notes.append(f"that search fits it at {other.rms / sigma:.3g} sigma RMS, its dipole within the bound; "
                         f"the better fit before it kept")
        elif level == 0 and other.rms < best.rms:
            best = other
    return dataclasses.replace(best, wall_s=wall, evaluations=evals, notes=notes, widenings=widenings,
                               restarts=restarts)


def _at_dipole_bound(result: SeedResult, settings: SeedSettings) -> bool:
    """Whether the best candidate of a search presses a component of its dipole against the bound (within
    `DIPOLE_BOUND_MARGIN` of it: the polish's projected steps leave a pressed component a little inside,
    varied-6u12u draw 5's at 0.9988 of it)."""
    bound = settings.max_dipole_Am2
    return bound > 0 and bool(np.max(np.abs(result.m_body_Am2)) >= (1.0 - DIPOLE_BOUND_MARGIN) * bound)


def search_once(arc: Arc, inertia: dyn.Inertia, settings: SeedSettings, progress=None,
                sigma: float | None = None) -> SeedResult:
    """Find the basin of the truth with no initial guess, within the rate bounds of ``settings``.

    1. DE over attitude and rate (6-D, no dipole) on the first ``subarc_s``:
       short enough that the dipole torque has not yet acted much and the
       cost's local minima in rate are wide apart.
    2. The best ``candidates`` distinct members are polished together by
       batched Levenberg-Marquardt with the dipole freed (9-D, within
       ``max_dipole_Am2`` a component) on the same sub-arc, and returned best
       first.  Growing the arc is left to the
       multiple-shooting solver (`smoother.continuation`): single shooting
       lost the basin when the arc was doubled, multiple shooting did not.

    The polish and the fit of the best are outlier-aware with the readings' ``sigma`` (default the arc's or the
    data's own: `fit_scale_offsets`); the DE's cost is least squares (it ranks a population mostly far from the
    truth, and a bound on what outliers may hide let a wrong candidate through there: `SEED_CLIP_FRACTION`).
    """
    t_start = time.perf_counter()
    t0 = arc.t_s[0]
    sigma = float(sigma if sigma is not None else (arc.sigma or noise_sigma_from_data(arc)))
    sub = arc.slice(t0, t0 + settings.subarc_s)
    prop = step_grid(sub, settings.step_s)
    bounds = [(-np.pi, np.pi)] * 3 + [(-settings.max_rate_deg_s, settings.max_rate_deg_s)] * 3
    n_eval = 0

    def rss(z: np.ndarray) -> np.ndarray:
        x0, m = decode(np.concatenate([z, np.zeros((len(z), 3))], axis=1))
        states = propagate(x0, prop, m, inertia)
        return fit_scale_offsets(body_field_at_readings(states, prop, sub), sub)[2]

    def cost(zt: np.ndarray) -> np.ndarray:
        nonlocal n_eval
        z = np.atleast_2d(zt.T)
        n_eval += len(z)
        return in_threads(rss, z)

    history: list[float] = []

    def callback(intermediate_result):
        history.append(float(intermediate_result.fun))
        if progress is not None:
            progress("de", len(history), float(intermediate_result.fun))

    res = differential_evolution(
        cost, bounds, popsize=max(1, settings.population // len(bounds)), maxiter=settings.generations,
        tol=1e-10, mutation=(0.5, 1.0), recombination=0.9, seed=settings.seed,
        vectorized=True, updating="deferred", polish=False, init="sobol", callback=callback,
    )
    order = np.argsort(res.population_energies)
    pop = res.population[order]
    # distinct candidates: drop near-duplicates of better ones (in attitude and rate)
    keep: list[int] = []
    for i in range(len(pop)):
        if all(np.linalg.norm(pop[i] - pop[j]) > 0.05 for j in keep):
            keep.append(i)
        if len(keep) >= settings.candidates:
            break
    z = np.concatenate([pop[keep], np.zeros((len(keep), 3))], axis=1)
    z, c = polish(z, sub, prop, inertia, iterations=20, sigma=sigma, max_dipole_Am2=settings.max_dipole_Am2)
    n_eval += 21 * len(z) * 10
    order = np.argsort(c)
    z, c = _distinct_polished(z[order], c[order])
    if progress is not None:
        progress("polish", int(settings.subarc_s), float(c[0]))
    part, pr, L = sub, prop, settings.subarc_s
    x0, m = decode(z[0])
    states = propagate(x0[None], pr, m[None], inertia)
    k, cc, squares = fit_scale_offsets(body_field_at_readings(states, pr, part), part, sigma)
    return SeedResult(t0_s=float(t0), x0=x0, m_body_Am2=m, k=float(k[0]), c=cc[0], cost=float(squares[0]),
                      rms=float(np.sqrt(squares[0] / part.n)), history=history, candidates=z,
                      wall_s=time.perf_counter() - t_start, evaluations=n_eval, covered_s=float(L),
                      max_rate_deg_s=settings.max_rate_deg_s)


def _distinct_polished(z: np.ndarray, c: np.ndarray, angle_deg: float = 2.0,
                       rate_deg_s: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """Drop polished candidates (sorted best first) that landed in a better one's minimum.

    Distinct DE members often polish into the same local minimum; trying each
    of them again would spend every re-seed on one wrong basin.  Two
    candidates are the same when their initial attitudes differ by less than
    ``angle_deg`` and their rates by less than ``rate_deg_s`` per axis.
    """
    x0, _ = decode(z)
    keep: list[int] = []
    for i in range(len(z)):
        same = False
        for j in keep:
            dot = abs(float(np.dot(x0[i, :4], x0[j, :4])))
            angle = np.degrees(2.0 * np.arccos(min(1.0, dot)))
            if angle < angle_deg and np.max(np.abs(np.degrees(x0[i, 4:] - x0[j, 4:]))) < rate_deg_s:
                same = True
                break
        if not same:
            keep.append(i)
    return z[keep], c[keep]


def seed_from_candidate(z: np.ndarray, arc: Arc, inertia: dyn.Inertia, covered_s: float,
                        step_s: float, sigma: float | None = None) -> "SeedResult":
    """A SeedResult from one (polished) search vector, for re-seeding from the next candidate (its k, offsets
    and cost outlier-aware with the readings' ``sigma``, as the search's: `fit_scale_offsets`)."""
    part = arc.slice(arc.t_s[0], arc.t_s[0] + covered_s)
    pr = step_grid(part, step_s)
    x0, m = decode(z)
    states = propagate(x0[None], pr, m[None], inertia)
    k, cc, rss = fit_scale_offsets(body_field_at_readings(states, pr, part), part, sigma)
    return SeedResult(t0_s=float(arc.t_s[0]), x0=x0, m_body_Am2=m, k=float(k[0]), c=cc[0], cost=float(rss[0]),
                      rms=float(np.sqrt(rss[0] / part.n)), covered_s=covered_s)


def _residuals(z: np.ndarray, sub: Arc, prop: Propagation, inertia: dyn.Inertia,
               sigma: float | None = None) -> np.ndarray:
    """Variable-projection residuals (P, N) of search vectors z (P, 9): k and c eliminated (with ``sigma``
    outlier-aware, the outliers' residuals truncated: `_clipped_fit`)."""
    def one(zc: np.ndarray) -> np.ndarray:
        x0, m = decode(zc)
        b = body_field_at_readings(propagate(x0, prop, m, inertia), prop, sub)
        return _clipped_fit(b, sub, sigma)[2]

    return in_threads(one, np.atleast_2d(z))


def polish(z: np.ndarray, sub: Arc, prop: Propagation, inertia: dyn.Inertia, iterations: int = 25,
           fd_step: np.ndarray | None = None, sigma: float | None = None,
           max_dipole_Am2: float = np.inf) -> tuple[np.ndarray, np.ndarray]:
    """Batched Levenberg-Marquardt on the variable-projection residuals of many candidates at once.

    z (K, 9) -> (polished z (K, 9), residual sums of squares (K,)).  The
    Jacobian is a forward difference; all K x 10 trajectories are propagated
    in one vectorised call, so polishing 16 candidates costs about as much as
    one DE generation of 160.  Every step is projected onto the dipole's bound
    ``max_dipole_Am2`` per component, so that the sums are those of the
    candidates returned: a wrong basin can fit a short sub-arc with a dipole
    far beyond it (the 1-h bench arc: 1.1 sigma RMS 65 deg off, 32.5 once the
    dipole was clipped to the bound afterwards, the best of its search).
    """
    z = np.array(z, dtype=float)
    K, d = z.shape
    z[:, 6:9] = np.clip(z[:, 6:9], -max_dipole_Am2, max_dipole_Am2)
    h = np.array([1e-4] * 3 + [1e-3] * 3 + [1e-4] * (d - 6)) if fd_step is None else fd_step
    lam = np.full(K, 1e-2)
    r = _residuals(z, sub, prop, inertia, sigma)
    cost = np.sum(r * r, axis=1)
    for _ in range(iterations):
        pert = z[:, None, :] + np.eye(d)[None] * h[None, None, :]          # (K, d, d)
        rp = _residuals(pert.reshape(-1, d), sub, prop, inertia, sigma).reshape(K, d, -1)
        J = (rp - r[:, None, :]) / h[None, :, None]                         # (K, d, N)
        JtJ = J @ np.swapaxes(J, 1, 2)
        Jtr = J @ r[..., None]
        diag = np.einsum("kii->ki", JtJ)
        A = JtJ + lam[:, None, None] * (np.eye(d)[None] * np.maximum(diag, 1e-12)[:, :, None])
        delta = -np.linalg.solve(A, Jtr)[..., 0]
        z_new = z + delta
        z_new[:, 6:9] = np.clip(z_new[:, 6:9], -max_dipole_Am2, max_dipole_Am2)
        r_new = _residuals(z_new, sub, prop, inertia, sigma)
        cost_new = np.sum(r_new * r_new, axis=1)
        better = cost_new < cost
        z[better], r[better], cost[better] = z_new[better], r_new[better], cost_new[better]
        lam = np.where(better, lam * 0.3, lam * 10.0)
        if np.all(lam > 1e8):
            break
    return z, cost


def de_batch(arc: Arc, inertia: dyn.Inertia, settings: SeedSettings, progress=None,
             generations: int | None = None):
    """The published batch method: DE over ξ = [Λ(t0), ω(t0), k, ΔB] on the whole arc.

    Cost ``Φ(ξ) = Σ_i (y_i − k((A(Λ(t_i)) B_i)[axis_i] + ΔB[axis_i]))²`` with the
    motion under gravity gradient only (no dipole), as in the seed talk.  Here Λ
    is searched as a rotation vector, k in log10 over [1e-3, 1] sensor units per
    nT and ΔB over ±60,000 nT per axis.  Uncertainty: the Gauss-Newton
    covariance of ξ from a finite-difference Jacobian at the optimum, scaled
    by the residual variance, mapped to the attitude at every reading.
    """
    from .results import Estimate, ParameterSeries

    t_start = time.perf_counter()
    prop = step_grid(arc, settings.step_s)
    bounds = [(-np.pi, np.pi)] * 3 + [(-settings.max_rate_deg_s, settings.max_rate_deg_s)] * 3 \
        + [(-3.0, 0.0)] + [(-60000.0, 60000.0)] * 3

    def model(z: np.ndarray):
        z = np.atleast_2d(z)
        x0, _ = decode(np.concatenate([z[:, :6], np.zeros((len(z), 3))], axis=1))
        states = propagate(x0, prop, np.zeros((len(z), 3)), inertia)
        b = body_field_at_readings(states, prop, arc)
        k = 10.0 ** z[:, 6]
        return k[:, None] * (b + z[:, 7:10][:, arc.axis]), states

    history: list[float] = []

    def phi(z):
        yhat, _ = model(z)
        return np.sum((arc.y[None] - yhat) ** 2, axis=1)

    def cost(zt):
        return in_threads(phi, np.atleast_2d(zt.T))

    def callback(intermediate_result):
        history.append(float(intermediate_result.fun))
        if progress is not None:
            progress("de", len(history), float(intermediate_result.fun))

    res = differential_evolution(cost, bounds, popsize=max(1, settings.population // len(bounds)),
                                 maxiter=generations or 4 * settings.generations, tol=1e-10,
                                 mutation=(0.5, 1.0), recombination=0.9, seed=settings.seed, vectorized=True,
                                 updating="deferred", polish=False, init="sobol", callback=callback)
    z = res.x
    yhat, states = model(z)
    r = arc.y - yhat[0]
    # Gauss-Newton covariance of ξ by forward differences
    h = np.array([1e-5] * 3 + [1e-4] * 3 + [1e-6] + [1e-2] * 3)
    zp = z[None] + np.diag(h)
    yp, sp_ = model(zp)
    Jr = (yp - yhat) / h[:, None]                                    # (10, N)
    s2 = float(np.sum(r * r) / max(arc.n - 10, 1))
    cov = s2 * np.linalg.pinv(Jr @ Jr.T)
    q0 = quaternions_at_readings(states, prop)[:, 0]
    dq = (quaternions_at_readings(sp_, prop) - q0[:, None, :]) / h[None, :, None]   # (N, 10, 4)
    dtheta = 2.0 * np.stack([np.asarray(att.multiply(dq[:, i], att.conjugate(q0)))[:, :3]
                             for i in range(10)], axis=-1)          # (N, 3, 10)
    cov_att = dtheta @ cov @ np.swapaxes(dtheta, 1, 2)
    # rates at the readings: linear between boundary states
    st = states[:, 0]
    wr = st[prop.left, 4:] * (1 - prop.frac[:, None]) + st[prop.left + 1, 4:] * prop.frac[:, None]
    k = float(10.0 ** z[6])
    sig_k = float(k * np.log(10.0) * np.sqrt(cov[6, 6]))
    sig_b = np.sqrt(np.diag(cov)[7:10])
    zero = np.zeros((1, 3))
    return Estimate(
        method="de-batch", epoch0=arc.epoch0, t_s=arc.t_s.copy(), q=att.continuous_sign(q0),
        omega_body_rad_s=wr, cov_att_rad2=cov_att, sigma_omega_rad_s=np.full((arc.n, 3), np.nan),
        k=k, sigma_k=sig_k,
        bias_nT=ParameterSeries(t_s=arc.t_s[:1], value=z[None, 7:10], sigma=sig_b[None]),
        dipole_Am2=ParameterSeries(t_s=arc.t_s[:1], value=zero, sigma=zero),
        residual=r, sigma_meas=float(np.sqrt(s2)), status="de_finished", success=True,
        stats={"wall_s": time.perf_counter() - t_start, "generations": len(history), "cost_history": history,
               "evaluations": int(res.nfev), "cost": float(res.fun),
               "note": "published method: no dipole, gravity gradient only; sigma_meas is the post-fit RMS"},
    )
