"""The sliding-window smoother of long arcs: windows chained by an arrival cost, stitched, resumable.

A long arc is cut into *segments* at telemetry gaps longer than the dynamics
can bridge (``[windows] max_gap_s``); each segment into windows of
``length_s`` overlapping by ``overlap_s``, their starts a whole number of
shooting intervals apart so that every window starts on a node of the one
before.  Per segment:

1. the first window is found with no initial guess (`smoother.find_solution`:
   DE seed, continuation, acceptance), then re-solved on the window grid; with
   ``panels = "auto"`` one process model is chosen for every window on the first
   window's readings (`_process_model`; again once its sensing axes are calibrated,
   `adapt_window_faces`);
2. each next window is warm-started from the last (`nlp.initial_from`;
   its new span from the filter run on from the last window's end,
   `smoother.filter_track`, or in stages when that start fails) and carries the
   *filtered* arrival cost of the last at its start
   (`covariance.arrival_prior`: the information of the readings before the
   start only, so the overlap is not counted twice);
3. a window whose solve fails, whose robust chi-square jumps, or whose start
   disagrees with the prediction (arrival-cost residual beyond its chi-square
   99.9 % point) is re-seeded by the DE search; every such event is recorded.

Stitching: over each overlap the stitched history passes from the earlier
window's estimate to the later one's (slerp, with a smoothstep weight in time,
`blend_weight`), so attitude and rate are continuous; at each seam the two
windows' disagreement is recorded (at the overlap's middle, where a hard
switch would jump, and its largest over the overlap, against the 1-sigma
there).  k, ΔB and the dipole are joined into time series switching at the
overlaps' middles (the last window's k, which holds the whole segment's
information through the arrival costs, is the segment's k).

Every finished window is checkpointed atomically (``window-NNNN.npz``) under
the run's output folder; ``--resume`` reloads them, rebuilds the last
window's solution exactly from its saved decision and parameter vectors, and
goes on, giving the same result as an uninterrupted run.  Memory: only the
stitched readings and the last window are held.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.stats import chi2 as chi2_dist

from . import attitude as att
from . import covariance
from . import dynamics as dyn
from . import nlp
from . import sensing
from . import smoother as sm
from .arc import Arc
from .errors import SmootherError
from .evaluate import CHI2_3_95
from .results import Estimate, ParameterSeries
from .settings import SmootherSettings, WindowSettings

#: In the checkpoints' key: 4 since the arrival cost carries the offsets' rate (`nlp.Model.bias_integrated`), 3
#: since it carries the dipole's (`nlp.carries_slope`): a window's parameter vector holds a longer z0, so an
#: older checkpoint cannot be rebuilt and is not resumed.
CHECKPOINT_VERSION = 4


@dataclass(frozen=True)
class Window:
    """One planned window: readings in [start_s, stop_s]; its grid ends at ``grid_stop_s``."""

    segment: int
    index: int            # within the segment
    start_s: float
    stop_s: float
    grid_stop_s: float
    core_start_s: float   # the readings this window contributes: [core_start_s, core_stop_s)
    core_stop_s: float
    first: bool           # first window of its segment


def segments(t_s: np.ndarray, max_gap_s: float) -> list[tuple[int, int]]:
    """Index ranges [i0, i1) of the readings between gaps longer than ``max_gap_s``."""
    cut = np.nonzero(np.diff(t_s) > max_gap_s)[0] + 1
    edges = np.concatenate([[0], cut, [len(t_s)]])
    return [(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:]) if b > a]


def plan(t_s: np.ndarray, ws: WindowSettings, interval_s: float) -> list[Window]:
    """The windows of an arc: per segment, starts ``step`` apart (a multiple of the shooting interval).

    The last window of a segment ends at the segment's last reading and is
    between ``overlap_s`` and ``length_s`` long.
    """
    step = max(interval_s, np.floor((ws.length_s - ws.overlap_s) / interval_s + 1e-9) * interval_s)
    out = []
    for g, (i0, i1) in enumerate(segments(t_s, ws.max_gap_s)):
        s0, s1 = float(t_s[i0]), float(t_s[i1 - 1])
        span = s1 - s0
        n = 1 if span <= ws.length_s + ws.overlap_s else int(np.ceil((span - ws.length_s) / step - 1e-9)) + 1
        starts = [s0 + i * step for i in range(n)]
        stops = [min(a + ws.length_s, s1) if i < n - 1 else s1 for i, a in enumerate(starts)]
        seams = [(starts[i + 1] + stops[i]) / 2 for i in range(n - 1)]
        for i in range(n):
            length = stops[i] - starts[i]
            m = max(1, int(np.ceil(length / interval_s - 1e-9)))
            out.append(Window(segment=g, index=i, start_s=starts[i], stop_s=stops[i],
                              grid_stop_s=starts[i] + m * interval_s,
                              core_start_s=-np.inf if i == 0 else seams[i - 1],
                              core_stop_s=np.inf if i == n - 1 else seams[i], first=i == 0))
    return out


# --------------------------------------------------------------------------- checkpoints

def inputs_hash(arc: Arc, inertia: dyn.Inertia, settings: SmootherSettings, seed_settings,
                ws: WindowSettings) -> str:
    """A hash of everything a windowed run's result depends on (checkpoints are valid only for it)."""
    h = hashlib.sha256()
    for a in (arc.t_s, arc.axis, arc.y, arc.b_gcrf_nT, arc.r_gcrf_km, np.asarray(inertia.J)):
        h.update(np.ascontiguousarray(a).tobytes())
    h.update(repr((str(arc.epoch0), arc.sigma, settings, seed_settings, ws, CHECKPOINT_VERSION)).encode())
    return h.hexdigest()[:16]


def _atomic_bytes(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


@dataclass
class WindowResult:
    """What a finished window leaves behind: its readings' estimates, parameters, record and solution."""

    window: Window
    accepted: bool
    record: dict
    t_s: np.ndarray
    q: np.ndarray
    omega: np.ndarray
    cov_att: np.ndarray
    sigma_omega: np.ndarray
    residual: np.ndarray
    k: float
    sigma_k: float
    bias: ParameterSeries
    dipole: ParameterSeries
    field_error: ParameterSeries | None = None      # the field error, GCRF nT, when estimated
    # to rebuild the solution (warm start and arrival cost of the next window)
    w_opt: np.ndarray = field(repr=False, default=None)
    p_val: np.ndarray = field(repr=False, default=None)
    k_ref: float = 1.0
    model: nlp.Model | None = None
    solver_stats: dict = field(default_factory=dict)


def _series_arrays(prefix: str, s: ParameterSeries) -> dict:
    return {f"{prefix}_t": s.t_s, f"{prefix}_v": s.value, f"{prefix}_s": s.sigma,
            f"{prefix}_c": np.array(s.constant)}


def _series_from(z, prefix: str) -> ParameterSeries:
    return ParameterSeries(t_s=z[f"{prefix}_t"], value=z[f"{prefix}_v"], sigma=z[f"{prefix}_s"],
                           constant=bool(z[f"{prefix}_c"]))


def save_checkpoint(folder: Path, r: WindowResult, key: str) -> None:
    """Write one finished window atomically (a reader never sees half a checkpoint)."""
    meta = {"key": key, "version": CHECKPOINT_VERSION, "window": dataclasses.asdict(r.window),
            "accepted": r.accepted, "record": r.record, "k": r.k, "sigma_k": r.sigma_k, "k_ref": r.k_ref,
            "solver_stats": r.solver_stats,
            "model": None if r.model is None else {"dipole": r.model.dipole, "torque": r.model.torque,
                                                        "normals": [list(n) for n in r.model.normals],
                                                        "bias_integrated": r.model.bias_integrated}}
    arrays = {"t_s": r.t_s, "q": r.q, "omega": r.omega, "cov_att": r.cov_att, "sigma_omega": r.sigma_omega,
              "residual": r.residual, **_series_arrays("bias", r.bias), **_series_arrays("dipole", r.dipole),
              **(_series_arrays("field", r.field_error) if r.field_error is not None else {}),
              "meta": np.frombuffer(json.dumps(meta, default=float).encode(), dtype=np.uint8)}
    if r.w_opt is not None:
        arrays.update(w_opt=r.w_opt, p_val=r.p_val, dipole_knots=r.model.dipole_knots_s,
                      bias_knots=r.model.bias_knots_s, field_knots=r.model.field_knots_s)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    _atomic_bytes(folder / f"window-{_ordinal(r.window):04d}.npz", buf.getvalue())


def _ordinal(w: Window) -> int:
    return w.segment * 100000 + w.index


def load_checkpoints(folder: Path, key: str, windows: list[Window]) -> list[WindowResult]:
    """The consecutive finished windows of an earlier run with the same inputs, in plan order."""
    out = []
    for w in windows:
        path = folder / f"window-{_ordinal(w):04d}.npz"
        if not path.exists():
            break
        with np.load(path) as z:
            meta = json.loads(bytes(z["meta"]).decode())
            if meta.get("key") != key:
                raise SmootherError(f"{path}: checkpoint of other inputs (case, telemetry or settings changed); "
                                    f"delete {folder} or run without --resume")
            model = None
            w_opt = p_val = None
            if "w_opt" in z.files:
                model = nlp.Model(dipole=meta["model"]["dipole"], dipole_knots_s=z["dipole_knots"],
                                  bias_knots_s=z["bias_knots"], torque=meta["model"]["torque"],
                                  normals=tuple(tuple(n) for n in meta["model"].get("normals", ())),
                                  field_knots_s=z["field_knots"] if "field_knots" in z.files else np.zeros(0),
                                  bias_integrated=bool(meta["model"].get("bias_integrated", False)))
                w_opt, p_val = z["w_opt"], z["p_val"]
            out.append(WindowResult(window=Window(**meta["window"]), accepted=meta["accepted"],
                                    record=meta["record"], t_s=z["t_s"], q=z["q"], omega=z["omega"],
                                    cov_att=z["cov_att"], sigma_omega=z["sigma_omega"], residual=z["residual"],
                                    k=meta["k"], sigma_k=meta["sigma_k"], bias=_series_from(z, "bias"),
                                    dipole=_series_from(z, "dipole"),
                                    field_error=_series_from(z, "field") if "field_t" in z.files else None,
                                    w_opt=w_opt, p_val=p_val,
                                    k_ref=meta["k_ref"], model=model, solver_stats=meta["solver_stats"]))
    return out


# --------------------------------------------------------------------------- one window

def _layout(sub: Arc, w: Window, settings: SmootherSettings) -> nlp.Layout:
    return nlp.make_layout(sub.t_s, settings.shooting_interval_s, settings.max_step_s, t_start_s=w.start_s,
                           t_stop_s=w.grid_stop_s)


def _model(w: Window, settings: SmootherSettings, dipole: str) -> nlp.Model:
    return nlp.make_model(settings, w.start_s, w.grid_stop_s, dipole)


def rebuild_solution(r: WindowResult, arc: Arc, inertia: dyn.Inertia, settings: SmootherSettings,
                     sigma: float) -> nlp.Solution:
    """The `Solution` of a checkpointed window, recomputed exactly from its decision and parameter vectors."""
    w = r.window
    settings = dataclasses.replace(settings, max_step_s=r.record["max_step_s"])
    sub = arc.slice(w.start_s, w.stop_s)
    layout = _layout(sub, w, settings)
    prob = nlp.get_problem(inertia, layout, r.model, settings)
    st = r.solver_stats
    return nlp._unpack(prob, np.asarray(r.w_opt), np.asarray(r.p_val), layout, r.model, r.k_ref, sigma,
                       {"return_status": st["status"], "success": st["success"], "iter_count": st["iterations"]},
                       st["solve_s"])


def _result(w: Window, sol: nlp.Solution, sub: Arc, sigma: float, accepted: bool, record: dict) -> WindowResult:
    # the model's covariance: the sandwich for correlated residuals (`covariance.correlated_residuals_root`, single
    # arcs) costs ~N r² per window (0.9 s on a 1-h arc with r = 1114 free unknowns; scaled to a 5400-s window's
    # readings and unknowns, ~3 s each, ~55 s on the 24-h case: an estimate, not measured)
    # the sensing matrix's uncertainty, where the first window calibrated one (`sensing.consider_root`)
    est = covariance.to_estimate(sol, sub, sigma, "smoother", {}, extra_root=sensing.consider_root(sol, sub))
    return WindowResult(window=w, accepted=accepted, record=record, t_s=est.t_s, q=est.q,
                        omega=est.omega_body_rad_s, cov_att=est.cov_att_rad2, sigma_omega=est.sigma_omega_rad_s,
                        residual=est.residual, k=est.k, sigma_k=est.sigma_k, bias=est.bias_nT,
                        dipole=est.dipole_Am2, field_error=est.field_error_gcrf_nT, w_opt=sol.w_opt, p_val=sol.p_val,
                        k_ref=sol.k_ref, model=sol.model,
                        solver_stats={"status": sol.status, "success": sol.success,
                                      "iterations": sol.iterations, "solve_s": sol.solve_s})


def _from_scratch(sub: Arc, w: Window, inertia, settings, seed_settings, sigma, progress,
                  seed_result=None, found=None) -> tuple:
    """A window with no usable predecessor: DE seed and continuation, then re-solved on the window grid.

    The re-solve starts from the continuation's answer on the same readings, so it is a warm solve
    (`nlp.solve(..., warm=True)`: lifted residuals, the objective-change stop): 3 iterations
    instead of ~10 on the 24-h case's first window, 39 -> 34 s, the same answer to 1e-6 deg.
    ``found``: this window's `smoother.find_solution`, when already run (`_process_model`).
    """
    # the windows keep one model (the case's) so that arrival costs and seams compare like with like
    if found is None:
        found = sm.find_solution(sub, inertia, dataclasses.replace(settings, rigid_check=False), seed_settings,
                                 sigma, progress=progress, seed_result=seed_result)
    settings = nlp.with_step_for(settings, found.solution.x_nodes)
    layout = _layout(sub, w, settings)
    model = _model(w, settings, found.stats["dipole_model"])
    init = nlp.initial_from(found.solution, layout, model, sub, inertia, settings.max_step_s)
    # the search's continuation shapes are not needed again (a later re-seed builds what it needs): dropped
    # before the window's own problem is built, so the two are never held together.  Once per fresh start:
    # the trim that hands the memory back costs ~3 s (6 h in 128 s released after every window, 110 s without)
    found.solution.problem.strip()
    nlp.release_problems()
    sol = nlp.solve(sub, inertia, settings, model, init, sigma, layout=layout, warm=True)
    chi2r = sol.chi2_robust(sigma)
    accepted = found.accepted and chi2r <= settings.chi2_accept
    info = {"seed_s": found.stats["seed"]["wall_s"], "seed_widenings": found.stats["seed"]["widenings"],
            "seed_restarts": found.stats["seed"]["restarts"],
            "seed_attempts": len(found.stats["attempts"]),
            "seed_events": found.stats["events"], "max_step_s": settings.max_step_s}
    return sol, chi2r, accepted, info


def _arrival_chi2(sol: nlp.Solution, prior: nlp.Prior) -> tuple[float, int]:
    """The arrival-cost residual ‖R (z0 − mean)‖² of a solved window and its degrees of freedom."""
    A = covariance._z0_map(sol, float(sol.layout.node_t_s[0]))
    z = A @ sol.w_opt
    r = prior.sqrt_info @ (z - prior.mean)
    return float(r @ r), int(np.sum(np.any(prior.sqrt_info != 0, axis=1)))


def _stage_stops(solved_to_s: float, w: "Window", extend_s: float) -> list[float]:
    """Intermediate ends between what the last window solved and this window's end (doubling steps)."""
    stops, step = [], extend_s
    while solved_to_s + step < w.stop_s - 0.5 * extend_s:
        stops.append(solved_to_s + step)
        step *= 2.0
    return stops


def solve_window(arc: Arc, w: Window, prev: nlp.Solution | None, prev_chi2: float | None, inertia, settings,
                 seed_settings, sigma: float, progress=None, extend_s: float = 600.0, seed_result=None,
                 found=None, ahead: "Window | None" = None) -> tuple[nlp.Solution, WindowResult]:
    """Solve one window: warm-started with the arrival cost when a predecessor exists, else from scratch.

    ``seed_result``: the DE search of this window's readings, if already run (a fresh start uses it);
    ``found``: its `smoother.find_solution`, if already run.  ``ahead``: the next window, when it follows
    this one: its arrival cost (`covariance.arrival_prior`), after this window's covariances, and its filter's
    warm start (`smoother.filter_track`), in a second thread beside them (`_beside`), both kept on the
    solution.
    """
    base = settings
    t0 = time.perf_counter()
    sub = arc.slice(w.start_s, w.stop_s)
    record = {"segment": w.segment, "window": w.index, "start_s": w.start_s, "stop_s": w.stop_s,
              "n_readings": sub.n, "events": []}
    dipole = nlp.choose_model(settings, w.stop_s - w.start_s)
    if prev is None:
        sol, chi2r, accepted, info = _from_scratch(sub, w, inertia, settings, seed_settings, sigma, progress,
                                                   seed_result=seed_result, found=found)
        record.update(start="DE seed", **info)
    else:
        prior, _ = covariance.arrival_prior(prev, w.start_s)
        settings = _warm_settings(settings, prev)
        record["max_step_s"] = settings.max_step_s
        layout = _layout(sub, w, settings)
        model = _model(w, settings, dipole)

        def staged():
            cur, stages = prev, []
            for stop in _stage_stops(float(prev.layout.node_t_s[-1]), w, extend_s):
                part = arc.slice(w.start_s, stop)
                lay = nlp.make_layout(part.t_s, settings.shooting_interval_s, settings.max_step_s,
                                      t_start_s=w.start_s)
                mod = nlp.make_model(settings, w.start_s, float(part.t_s[-1]),
                                     nlp.stage_dipole(dipole, float(part.t_s[-1] - w.start_s), settings))
                st = dataclasses.replace(settings, max_iter=min(settings.stage_max_iter, settings.max_iter))
                cur = nlp.solve(part, inertia, st, mod, nlp.initial_from(cur, lay, mod, arc, inertia,
                                                                       settings.max_step_s),
                               sigma, prior=prior, layout=lay, warm=True)
                stages.append({"stop_s": float(stop), "status": cur.status, "iterations": cur.iterations})
            init = nlp.initial_from(cur, layout, model, arc, inertia, settings.max_step_s)
            return nlp.solve(sub, inertia, settings, model, init, sigma, prior=prior, layout=layout,
                             warm=True), stages

        def troubles(sol):
            chi2r = sol.chi2_robust(sigma)
            a2, dof = _arrival_chi2(sol, prior)
            trouble = []
            if not sol.success:
                trouble.append(f"solver status {sol.status}")
            if chi2r > settings.chi2_accept or (prev_chi2 is not None and chi2r > 3.0 * max(prev_chi2, 1.0)):
                trouble.append(f"robust chi2/n jumped to {chi2r:.3g} (previous window {prev_chi2:.3g})")
            if a2 > chi2_dist.ppf(0.999, dof):
                trouble.append(f"start disagrees with the previous window's prediction (arrival chi2 {a2:.3g} "
                               f"for {dof} dof)")
            return chi2r, a2, dof, trouble

        t_f = time.perf_counter()
        track = sm.filter_track(prev, arc, w.stop_s, inertia, settings, sigma)
        record["filter_s"] = time.perf_counter() - t_f
        if track is not None:
            init = nlp.initial_from(prev, layout, model, arc, inertia, settings.max_step_s, track=track)
            sol = nlp.solve(sub, inertia, settings, model, init, sigma, prior=prior, layout=layout, warm=True)
            record["warm"], record["stages"] = "filter", []
            chi2r, a2, dof, trouble = troubles(sol)
            if trouble:
                record["events"].append({"t_s": w.start_s, "kind": "staged",
                                         "detail": "; ".join(trouble) + " from the filter's warm start: "
                                                   "the window reached in stages"})
        if track is None or trouble:
            sol, record["stages"] = staged()
            record["warm"] = "stages"
            chi2r, a2, dof, trouble = troubles(sol)
        record.update(start="warm (previous window, arrival cost)", arrival_chi2=a2, arrival_dof=dof)
        accepted = not trouble
        if trouble:
            record["events"].append({"t_s": w.start_s, "kind": "re-seed",
                                     "detail": "; ".join(trouble) + ": re-seeded by the DE search"})
            sol2, chi2r2, acc2, info = _from_scratch(sub, w, inertia, settings, seed_settings, sigma, progress)
            if acc2 or chi2r2 < chi2r:
                sol, chi2r, accepted = sol2, chi2r2, acc2
                record.update(start="DE seed (re-seeded)", **info)
    record.update(status=sol.status, iterations=sol.iterations, chi2_robust=chi2r, chi2=sol.chi2,
                  accepted=bool(accepted), wall_s=time.perf_counter() - t0, dipole_model=sol.model.dipole)
    if not accepted:
        record["events"].append({"t_s": w.start_s, "kind": "rejected",
                                 "detail": f"window not accepted ({sol.status}, robust chi2/n {chi2r:.3g}); "
                                           f"its readings are left out of the output"})
    if accepted and ahead is not None:
        def estimate_and_arrival():
            r = _result(w, sol, sub, sigma, True, record)
            covariance.arrival_prior(sol, ahead.start_s)
            return r

        return sol, _beside(estimate_and_arrival, lambda: sm.filter_track(
            sol, arc, ahead.stop_s, inertia, _warm_settings(base, sol), sigma), sol)
    return sol, _result(w, sol, sub, sigma, bool(accepted), record)


def _warm_settings(settings: SmootherSettings, prev: nlp.Solution) -> SmootherSettings:
    """A warm window's settings: its integration step for the previous solution's rates, never longer than
    that solution's (a rate wandering about a threshold would otherwise change the problem's shape, a build
    and a cached problem more, from window to window)."""
    return nlp.with_step_for(dataclasses.replace(settings, max_step_s=min(
        settings.max_step_s, float(np.max(prev.layout.step_s)))), prev.x_nodes)


_HELPER: list = []


def _beside(main, other, sol: nlp.Solution):
    """``main()``, with ``other()`` run meanwhile in a second thread when `nlp.eval_threads` allows; returns
    main's result (other's is kept where it keeps it).

    Both read the solution's linearisation and covariance root, computed first (the two largest
    allocations are then not made at once: the 6-h run's peak 821 MiB with the root beside the arrival
    cost, 720 without the thread); they share nothing else, so the answers are those of running them
    one after the other.  Measured on the 24-h case: the rest of a window's estimate (its slots'
    covariances, ~0.3 s) and the next one's arrival cost (~0.24 s) in the main thread, the next one's
    filter warm start (~0.75 s) in the helper: numpy's, BLAS's and CasADi's work, which release the GIL.
    """
    if nlp.eval_threads() < 2:
        out = main()
        other()
        return out
    from concurrent.futures import ThreadPoolExecutor

    covariance.covariance_root(sol)
    if not _HELPER:
        _HELPER.append(ThreadPoolExecutor(max_workers=1, thread_name_prefix="smoother-window"))
    job = _HELPER[0].submit(other)
    try:
        out = main()
    finally:
        job.result()
    return out


# --------------------------------------------------------------------------- the run

def _core(r: WindowResult) -> np.ndarray:
    """The readings a window's parameters speak for: between the middles of its overlaps."""
    w = r.window
    return (r.t_s >= w.core_start_s) & (r.t_s < w.core_stop_s)


def _overlap(prev: WindowResult, cur: WindowResult) -> tuple[np.ndarray, np.ndarray]:
    """Indices into ``prev`` and ``cur`` of the readings both windows hold (the overlap), in time order."""
    i = np.nonzero(prev.t_s >= cur.t_s[0])[0]
    j = np.searchsorted(cur.t_s, prev.t_s[i])
    ok = (j < len(cur.t_s)) & (np.abs(cur.t_s[np.minimum(j, len(cur.t_s) - 1)] - prev.t_s[i]) < 1e-9)
    return i[ok], j[ok]


def blend_weight(t_s: np.ndarray, a: float, b: float) -> np.ndarray:
    """The later window's weight across an overlap [a, b]: smoothstep 3u² − 2u³ of u = (t − a)/(b − a).

    0 at the earlier window's side, 1 at the later one's, with zero slope at
    both ends, so the stitched attitude and rate are continuous.
    """
    u = np.clip((np.asarray(t_s, float) - a) / max(b - a, 1e-9), 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


def _blend(prev: WindowResult, cur: WindowResult, i: np.ndarray, j: np.ndarray) -> tuple:
    """The stitched estimate over an overlap: each window's, weighted from the earlier to the later.

    Attitude by slerp, rate and residual linearly (the residual to first
    order in the small difference); the covariance as the same mixture,
    (1−w)P₁ + wP₂, an upper bound of the blend's whatever the two windows'
    correlation (they share the overlap's readings, so it is not zero).
    """
    t = prev.t_s[i]
    w = blend_weight(t, t[0], t[-1])
    q1, q2 = prev.q[i], cur.q[j]
    q2 = q2 * np.where(np.sum(q1 * q2, axis=1) < 0, -1.0, 1.0)[:, None]
    rel = att.to_rotvec(att.multiply(q2, att.conjugate(q1)))        # q2 = exp(rel) q1
    q = att.multiply(att.from_rotvec(w[:, None] * rel), q1)
    def mix(a, b):
        wb = w.reshape((-1,) + (1,) * (a.ndim - 1))
        return a + wb * (b - a)

    return (t, q, mix(prev.omega[i], cur.omega[j]), mix(prev.cov_att[i], cur.cov_att[j]),
            mix(prev.sigma_omega[i], cur.sigma_omega[j]), mix(prev.residual[i], cur.residual[j]))


def _seam(prev: WindowResult, cur: WindowResult, i: np.ndarray, j: np.ndarray) -> dict:
    """How far the two windows disagree over their overlap, against the 1-sigma there.

    The stitched history blends them across the overlap (`_blend`), so it has
    no jump; ``jump_deg`` is the jump a hard switch at the overlap's middle
    would make (the two estimates' difference there), ``max_jump_deg`` the
    largest difference over the overlap.  The two differ by a random amount
    of variance about P_before − P_after (the later window knows all the
    earlier one knew, through its arrival cost, and more), so it is compared
    with the larger sigma.
    """
    d = np.degrees(att.error_angle_rad(cur.q[j], prev.q[i]))
    sig_prev = np.degrees(np.sqrt(np.trace(prev.cov_att[i], axis1=1, axis2=2)))
    sig_next = np.degrees(np.sqrt(np.trace(cur.cov_att[j], axis1=1, axis2=2)))
    sig = np.maximum(sig_prev, sig_next)
    m = int(np.argmin(np.abs(prev.t_s[i] - cur.window.core_start_s)))
    worst = int(np.argmax(d / np.maximum(sig, 1e-12)))
    return {"t_s": float(prev.t_s[i][m]), "jump_deg": float(d[m]), "sigma_before_deg": float(sig_prev[m]),
            "sigma_after_deg": float(sig_next[m]),
            "jump_over_sigma": float(d[m] / sig[m]) if sig[m] > 0 else float("inf"),
            "overlap_s": [float(prev.t_s[i][0]), float(prev.t_s[i][-1])], "max_jump_deg": float(np.max(d)),
            "max_jump_over_sigma": float(d[worst] / sig[worst]) if sig[worst] > 0 else float("inf"),
            "difference_chi2": _difference_chi2(att.error_rotvec(cur.q[j][m], prev.q[i][m]),
                                                prev.cov_att[i][m], cur.cov_att[j][m]),
            "difference_sigma_deg": float(np.sqrt(max(sig_prev[m] ** 2 - sig_next[m] ** 2, 0.0)))}


def _difference_chi2(theta: np.ndarray, P_before: np.ndarray, P_after: np.ndarray) -> float | None:
    """θᵀ (P_before − P_after)⁻¹ θ for the rotation θ (rad) from the earlier window's attitude to the later's.

    The later window holds what the earlier knew (its arrival cost: the
    earlier's readings before the overlap) and more, so, linearised and with
    both covariances right, the two estimates differ by θ of covariance
    P_before − P_after (Hausman 1978), and this is chi-square with 3 degrees
    of freedom: mean 3, above 7.81 at one seam in twenty.  A measure of the
    seam against the covariances that does not depend on how much the later
    window improved on the earlier (the jump over the larger sigma does: at
    P_after = P_before / 2, one seam in nine is beyond 1 sigma by chance).
    None when the difference of the covariances is not positive definite.
    """
    D = np.asarray(P_before, float) - np.asarray(P_after, float)
    lam = np.linalg.eigvalsh(0.5 * (D + D.T))
    if lam.min() <= 1e-9 * max(lam.max(), 1e-300):
        return None
    return float(theta @ np.linalg.solve(D, theta))


def _join_series(parts: list[tuple[ParameterSeries, float, float]]) -> ParameterSeries:
    """One piecewise-linear series from the windows' series, each restricted to its core span."""
    ts, vs, ss = [], [], []
    for s, a, b in parts:
        inside = (s.t_s > a) & (s.t_s < b)
        t = np.concatenate([[a], s.t_s[inside], [b]])
        ts.append(t)
        vs.append(s.at(t))
        ss.append(s.sigma_at(t))
    t = np.concatenate(ts)
    order = np.argsort(t, kind="stable")
    return ParameterSeries(t_s=t[order], value=np.concatenate(vs)[order], sigma=np.concatenate(ss)[order],
                           constant=False)


def adapt_window_field_level(w: Window, sol: nlp.Solution, r: WindowResult, arc: Arc, settings: SmootherSettings,
                             sigma: float) -> tuple:
    """The field error's level of the whole run from its first window, as a single arc raises it
    (`smoother.adapt_field_error`): one EM step from the window's answer; above the trigger the window is
    re-solved at the raised level, and every later window keeps it (its Gauss-Markov prior is the run's).
    Measured on a 2-h arc of a fast 12U (5.26 deg/s) under 52 nT of unmodelled field: docs/design/windows.md.
    Returns the window's (solution, result) and the settings for the rest of the run.
    """
    if not sm.adapts_field_level(sol, settings, r.accepted):
        return sol, r, settings
    t0 = time.perf_counter()
    alt, record, event = sm.raise_field_level(sol, settings, sigma)
    r = _first_window_adapted(w, r, arc, sigma, "field_error_level", "field error level", alt, record, event,
                              alt.iterations if alt is not None else 0)
    if alt is not None:
        sol, settings = alt, dataclasses.replace(settings, field_error_nT=record["raised_to_nT"])
    # and its time: the EM step, the re-solve and the result from it
    r.record["wall_s"] = r.record["wall_s"] + time.perf_counter() - t0
    return sol, r, settings


def _first_window_adapted(w: Window, r: WindowResult, arc: Arc, sigma: float, key: str, kind: str,
                          alt: nlp.Solution | None, record: dict, event: str | None, iterations: int) -> WindowResult:
    """The first window's result after one of its process levels was weighed: the record under ``key``, the
    event, and where the re-solve ``alt`` is kept, the window's result from it (its work counting the
    ``iterations`` of the re-solves too)."""
    r.record[key] = dict(record, kept=alt is not None)
    if event is not None:
        r.record["events"].append({"t_s": w.start_s, "kind": kind,
                                   "detail": event + ("; kept for every window" if alt is not None else "")})
    if alt is None:
        return r
    rec = dict(r.record, status=alt.status, chi2_robust=record["chi2_robust"], chi2=alt.chi2,
               iterations=r.record["iterations"] + iterations)
    return _result(w, alt, arc.slice(w.start_s, w.stop_s), sigma, True, rec)


def adapt_window_sensing(w: Window, sol: nlp.Solution, r: WindowResult, arc: Arc, settings: SmootherSettings,
                         sigma: float) -> tuple:
    """The sensing matrix of the whole run from its first window, as a single arc calibrates it
    (`smoother.adapt_sensing`): where the first window's readings ask for it, that window is re-solved with it
    (and accepted, if it was refused for want of it), and every later window's readings are read with it
    (`Arc.sensing_rows`), every window's covariance holding its uncertainty (`sensing.consider_root`).  Returns the window's
    (solution, result) and the run's arc, carrying the matrix where one was calibrated.
    """
    t0 = time.perf_counter()
    tried = sm.sensing_calibration(sol, r.record["chi2_robust"], r.accepted, arc.slice(w.start_s, w.stop_s),
                                   settings, sigma)
    if tried is None:
        return sol, r, arc
    alt, record = tried
    event = sm.sensing_event(record, r.accepted) if alt is not None else None
    if alt is not None:
        arc = sensing.calibrated_arc(arc, record)
    r = _first_window_adapted(w, r, arc, sigma, "sensing", "sensing", alt, record, event,
                              sum(s["iterations"] for s in record.get("steps", [])) if alt is not None else 0)
    r.record["wall_s"] = r.record["wall_s"] + time.perf_counter() - t0
    return (alt if alt is not None else sol), r, arc


def adapt_window_faces(w: Window, sol: nlp.Solution, r: WindowResult, arc: Arc, inertia: dyn.Inertia,
                       settings: SmootherSettings, panels_choice: dict, sigma: float) -> tuple:
    """The process model chosen again on the first window once its sensing axes are calibrated, as on a single
    arc (`smoother.adapt_faces`): where the faces model, fitted warm from the calibrated walk, fits better, that
    window's answer is the faces' and every later window uses them.  ``settings`` are the run's, resolved;
    ``panels_choice`` the choice's record.  Returns the window's (solution, result), the settings and the
    choice's record, which a resumed run reads (`smooth_windows`).
    """
    calibrated = bool((r.record.get("sensing") or {}).get("kept"))
    if not (r.accepted and sm.refits_faces(sol, settings, calibrated, w.grid_stop_s)):
        return sol, r, settings, panels_choice
    t0 = time.perf_counter()
    sub = arc.slice(w.start_s, w.stop_s)
    alt, record = sm.faces_refit(sol, sub, inertia, settings, sigma)
    panels_choice = dict(panels_choice or {}, after_sensing=record)
    event = sm.faces_refit_event(record)
    r.record["events"].append({"t_s": w.start_s, "kind": "process model",
                               "detail": event + ("; kept for every window" if alt is not None else "")})
    if alt is not None:
        rec = dict(r.record, status=alt.status, chi2_robust=record["panels_chi2_robust"], chi2=alt.chi2,
                   iterations=r.record["iterations"] + alt.iterations)
        r = _result(w, alt, sub, sigma, True, rec)
        sol, settings = alt, dataclasses.replace(settings, panels="on")
    r.record["wall_s"] = r.record["wall_s"] + time.perf_counter() - t0
    return sol, r, settings, panels_choice


def adapt_window_torque_level(w: Window, sol: nlp.Solution, r: WindowResult, arc: Arc, settings: SmootherSettings,
                              sigma: float) -> tuple:
    """The process torque's density of the whole run from its first window, as a single arc raises it
    (`smoother.adapt_torque_level`): where the first window's evidence asks for more, that window is re-solved
    at the raised density and every later window keeps it.  Returns the window's (solution, result) and the
    settings for the rest of the run.
    """
    if not sm.adapts_torque_level(sol, settings, r.accepted):
        return sol, r, settings
    t0 = time.perf_counter()
    alt, record, event = sm.raise_torque_level(sol, settings, sigma)
    r = _first_window_adapted(w, r, arc, sigma, "torque_level", "torque level", alt, record, event,
                              sum(t["iterations"] for t in record["tried"]))
    if alt is not None:
        sol, settings = alt, dataclasses.replace(settings, sigma_torque_Nm=record["raised_to_Nm"])
    r.record["wall_s"] = r.record["wall_s"] + time.perf_counter() - t0
    return sol, r, settings


def _process_model(first: Arc, inertia: dyn.Inertia, settings: SmootherSettings, seed_settings, sigma: float,
                   progress=None):
    """Resolve ``panels = "auto"`` for every window on the first window's readings.

    One process model for every window (arrival costs and seams compare like with like).  The filter
    bank's likelihood proposes (`smoother.choose_panels`); when it proposes the walk, the first window is
    solved with ``panels = "auto"`` and the case's ``rigid_check``, whose faces check lets the smoother's
    own fits decide, as on a single arc (`smoother.find_solution`; the bank chose wrongly on 2 of 10
    one-hour arcs of the varied-6u12u sweep; skipped, as there, when the rigid model fits the window to
    the noise: the walk stays), and that solve is the first window's fresh start.  Deterministic, so a
    resumed run would choose the same; it reads the choice from the first window's checkpoint instead.
    Returns the resolved settings, the choice's record, the first window's DE search and its
    `smoother.Found` (None when the bank chose the faces).
    """
    from .seed import search

    first_seed = search(first, inertia, seed_settings, progress=progress, sigma=sigma)
    resolved, record = sm.choose_panels(first, inertia, settings, first_seed)
    found = None
    if record["chosen"] == "walk":
        # with the case's rigid_check, as on a single arc: a first window whose readings the rigid model fits
        # to the noise holds nothing either process model must explain, and the faces check is skipped
        found = sm.find_solution(first, inertia, settings, seed_settings, sigma, progress=progress,
                                 seed_result=first_seed)
        faces = found.stats.get("faces_check")
        if faces is not None:
            record = dict(record, faces_check=faces)
            if faces["chosen"] == "panels":
                resolved = dataclasses.replace(settings, panels="on")
        elif (found.stats.get("model_choice") or {}).get("chosen") == "rigid":
            record = dict(record, faces_check={"chosen": "walk", "why": "the rigid model fits the first window "
                                                                      "to the noise"})
    return resolved, record, first_seed, found


def _window_progress(bar, window_number, n_windows: int):
    """The progress callback of the window being solved (`smoother.find_solution`'s protocol): what its fresh
    start is doing (the DE search's generations, every tenth; the polish; each continuation stage solved) on the
    bar's postfix, in `smoother.describe_progress`'s brief form, so that a first window or a re-seed that takes
    minutes is not a bar standing at its start (holdout-combined draw 1's first window had stood 47 min at 0 %)."""
    def show(*args):
        text = sm.describe_progress(*args, brief=True)
        if text is not None:
            bar.set_postfix_str(f"window {window_number()}/{n_windows}: {text}")
    return show


def smooth_windows(arc: Arc, inertia: dyn.Inertia, settings: SmootherSettings, seed_settings,
                   ws: WindowSettings, progress=None, checkpoint_dir: str | Path | None = None,
                   resume: bool = False) -> Estimate:
    """Reconstruct a long arc window by window (module docstring); progress bar unless ``progress`` is None."""
    from tqdm import tqdm

    t_all = time.perf_counter()
    nlp.hold_heap_threshold()
    sigma, sigma_source = sm.reading_sigma(arc)
    windows = plan(arc.t_s, ws, settings.shooting_interval_s)
    key = inputs_hash(arc, inertia, settings, seed_settings, ws)
    folder = Path(checkpoint_dir) if checkpoint_dir is not None else None
    done: list[WindowResult] = []
    if folder is not None:
        folder.mkdir(parents=True, exist_ok=True)
        if resume:
            done = load_checkpoints(folder, key, windows)
        else:
            for old in folder.glob("window-*.npz"):
                old.unlink()
    panels_choice = first_seed = first_found = None
    auto = settings.panels == "auto" and bool(windows)
    # what the run keeps: the stitched readings (cores), the records, and only the last window's solution
    cores, records, seams, bias_parts, dipole_parts, field_parts, k_rows = [], [], [], [], [], [], []
    bar = tqdm(total=round(arc.duration_s), unit="s", desc="smoother windows", disable=progress is None,
               file=sys.stderr, dynamic_ncols=True, mininterval=1.0)
    inner = _window_progress(bar, lambda: len(records) + 1, len(windows)) if progress is not None else None
    if auto and done and "process_model" in done[0].record:
        # chosen by the run that wrote the checkpoints (the same inputs, so the same choice)
        settings = dataclasses.replace(settings, panels=done[0].record["process_model"]["panels"])
        panels_choice = done[0].record["process_model"]["choice"]
    elif auto:
        settings, panels_choice, first_seed, first_found = _process_model(
            arc.slice(windows[0].start_s, windows[0].stop_s), inertia, settings, seed_settings, sigma,
            progress=inner)
    # the process levels raised by the run that wrote the checkpoints on its first window
    # (`adapt_window_field_level`, `adapt_window_torque_level`)
    for record_key, setting, value in (("field_error_level", "field_error_nT", "raised_to_nT"),
                                       ("torque_level", "sigma_torque_Nm", "raised_to_Nm")):
        raised = (done[0].record.get(record_key) or {}) if done else {}
        if raised.get("kept"):
            settings = dataclasses.replace(settings, **{setting: raised[value]})
    calibrated = (done[0].record.get("sensing") or {}) if done else {}
    if calibrated.get("kept"):          # the sensing matrix calibrated on the first window (`adapt_window_sensing`)
        arc = sensing.calibrated_arc(arc, calibrated)
    last: WindowResult | None = None
    prev_sol: nlp.Solution | None = None

    emitted_to = -np.inf          # the stitched history holds the last accepted window's readings before this

    def emit(r: WindowResult, stop_s: float = np.inf):
        """The readings of ``r`` from where the history stands to before ``stop_s``, unblended."""
        nonlocal emitted_to
        c = (r.t_s >= emitted_to) & (r.t_s < stop_s)
        if np.any(c):
            cores.append((r.t_s[c], r.q[c], r.omega[c], r.cov_att[c], r.sigma_omega[c], r.residual[c]))
        emitted_to = max(emitted_to, stop_s)

    def absorb(r: WindowResult):
        nonlocal last, emitted_to
        records.append(r.record)
        follows = last is not None and last.accepted and last.window.segment == r.window.segment
        if follows and r.accepted:
            i, j = _overlap(last, r)
            keep = last.t_s[i] >= emitted_to            # overlaps that touch share a reading: emitted once
            i, j = i[keep], j[keep]
            if len(i) >= 2:
                emit(last, stop_s=last.t_s[i[0]])
                cores.append(_blend(last, r, i, j))
                emitted_to = np.nextafter(last.t_s[i[-1]], np.inf)
                seams.append(_seam(last, r, i, j))
            else:
                emit(last, stop_s=r.t_s[0])
        elif last is not None and last.accepted:
            emit(last)                          # no blend with what follows: the rest of its readings
        if r.accepted:
            if not follows:
                emitted_to = -np.inf
            a = max(r.window.core_start_s, r.t_s[0])
            b = min(r.window.core_stop_s, r.t_s[-1])
            bias_parts.append((r.bias, a, b))
            dipole_parts.append((r.dipole, a, b))
            if r.field_error is not None:
                field_parts.append((r.field_error, a, b))
            k_rows.append({"segment": r.window.segment, "window": r.window.index, "t_s": float(0.5 * (a + b)),
                           "k": r.k, "sigma_k": r.sigma_k})
        last = r
        bar.update(round(min(r.window.core_stop_s, arc.t_s[-1]) - max(r.window.core_start_s, arc.t_s[0])))
        bar.set_postfix_str(f"window {len(records)}/{len(windows)}, chi2/n {r.record['chi2_robust']:.2f}")

    for r in done:
        absorb(r)
    if done:
        if done[-1].accepted and done[-1].w_opt is not None:
            prev_sol = rebuild_solution(done[-1], arc, inertia, settings, sigma)
    for n, w in enumerate(windows[len(done):], start=len(done)):
        pred = prev_sol if (not w.first and last is not None and last.accepted) else None
        prev_chi2 = last.record["chi2_robust"] if pred is not None else None
        # the next window's arrival cost and filter warm start with this one's estimate, when it follows (not
        # after the first window, whose field-level adaptation may replace its solution)
        follows = w is not windows[0] and n + 1 < len(windows) and not windows[n + 1].first
        sol, r = solve_window(arc, w, pred, prev_chi2, inertia, settings, seed_settings, sigma, progress=inner,
                              extend_s=ws.extend_s, seed_result=first_seed if w is windows[0] else None,
                              found=first_found if w is windows[0] else None,
                              ahead=windows[n + 1] if follows else None)
        if w is windows[0]:
            sol, r, arc = adapt_window_sensing(w, sol, r, arc, settings, sigma)
            if auto:
                sol, r, settings, panels_choice = adapt_window_faces(w, sol, r, arc, inertia, settings,
                                                                     panels_choice, sigma)
            sol, r, settings = adapt_window_field_level(w, sol, r, arc, settings, sigma)
            sol, r, settings = adapt_window_torque_level(w, sol, r, arc, settings, sigma)
            if auto:
                r.record["process_model"] = {"panels": settings.panels, "choice": panels_choice}
        first_found = None
        if w.first and w.segment > 0:
            r.record["events"].insert(0, {"t_s": w.start_s, "kind": "new segment",
                                          "detail": f"telemetry gap longer than {ws.max_gap_s:g} s before "
                                                    f"{w.start_s:.0f} s: a fresh start"})
        if folder is not None:
            save_checkpoint(folder, r, key)
        absorb(r)
        prev_sol = sol if r.accepted else None
        r.w_opt = r.p_val = None                 # the solution lives on in prev_sol only
    bar.close()
    if last is not None and last.accepted:
        emit(last)
    est = _stitch(arc, windows, cores, records, seams, bias_parts, dipole_parts, field_parts, k_rows, sigma,
                  sigma_source, t_all, len(done))
    est.stats["panels"] = settings.panels
    est.stats["panels_choice"] = panels_choice
    if records and "torque_level" in records[0]:
        est.stats["torque_level"] = records[0]["torque_level"]
    if records and "sensing" in records[0]:
        est.stats["sensing"] = records[0]["sensing"]
    if records and "field_error_level" in records[0]:
        est.stats["field_error_level"] = records[0]["field_error_level"]
        warning = sm.field_level_warning(records[0]["field_error_level"])
        if warning is not None:
            est.stats.setdefault("warnings", []).append(warning)
    return est


def _stitch(arc, windows, cores, records, seams, bias_parts, dipole_parts, field_parts, k_rows, sigma, sigma_source,
            t_all, n_resumed) -> Estimate:
    events = [dict(e, segment=r["segment"], window=r["window"]) for r in records for e in r["events"]]
    n_ok = sum(r["accepted"] for r in records)
    if not cores:
        raise SmootherError("no window of the arc was accepted: " + "; ".join(e["detail"] for e in events[-3:]))
    t, q, om, cov, sw, res = (np.concatenate(x) for x in zip(*cores))
    worst = max(seams, key=lambda s: s["jump_over_sigma"]) if seams else None
    chi2 = [s["difference_chi2"] for s in seams if s.get("difference_chi2") is not None]
    last_ok = k_rows[-1]
    stats = {
        "windows": records, "events": events, "seams": seams, "k_series": k_rows,
        "n_windows": len(windows), "n_windows_accepted": n_ok,
        "n_segments": len({w.segment for w in windows}),
        "largest_seam_jump_deg": max((s["jump_deg"] for s in seams), default=0.0),
        "largest_seam_jump_over_sigma": worst["jump_over_sigma"] if worst else 0.0,
        # the seams against the windows' covariances (`_difference_chi2`): chi-square of 3 dof each when right
        "seam_difference_chi2": {"n": len(chi2), "mean": float(np.mean(chi2)) if chi2 else None,
                                 "max": float(np.max(chi2)) if chi2 else None,
                                 "above_95": int(np.sum(np.asarray(chi2) > CHI2_3_95))},
        "sigma_meas_source": sigma_source, "n_readings": int(len(t)),
        # of the weighted residuals, as each window's acceptance test reads them (`nlp.robust_chi2`)
        "chi2_robust": nlp.robust_chi2(res * arc.weights_at(t), sigma),
        "iterations": int(sum(r["iterations"] for r in records)),
        "wall_s": time.perf_counter() - t_all, "resumed_windows": n_resumed,
        "seed": {"wall_s": float(sum(r.get("seed_s", 0.0) for r in records)),
                 "widenings": int(sum(r.get("seed_widenings", 0) for r in records)),
                 "restarts": int(sum(r.get("seed_restarts", 0) for r in records))},
    }
    success = n_ok == len(windows)
    status = "Solve_Succeeded (all windows accepted)" if success else \
        f"partial: {n_ok} of {len(windows)} windows accepted (the others' readings are left out)"
    return Estimate(method="smoother", epoch0=arc.epoch0, t_s=t, q=att.continuous_sign(q), omega_body_rad_s=om,
                    cov_att_rad2=cov, sigma_omega_rad_s=sw, k=last_ok["k"], sigma_k=last_ok["sigma_k"],
                    bias_nT=_join_series(bias_parts), dipole_Am2=_join_series(dipole_parts), residual=res,
                    sigma_meas=sigma, status=status, success=n_ok > 0, stats=stats,
                    field_error_gcrf_nT=_join_series(field_parts) if field_parts else None)
