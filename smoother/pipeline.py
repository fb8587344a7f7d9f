"""One run of one method on one case: read, estimate, write (what ``smoother run`` does).

Reads the case and its telemetry, builds the `Arc` (IGRF field and position
at every reading), runs the chosen method and writes ``attitude.csv``,
``params.json`` and ``attitude.aem`` (interface.md), plus ``pointing.csv`` when
the case names a detector axis.  A method whose result is not trusted still
writes ``params.json`` with its status, but no attitude files, and the run
exits non-zero (`SolverError`).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

from .arc import Arc
from .errors import SolverError

METHODS = ("smoother", "ekf", "ekf-rts", "de-batch")
#: How far past the last reading the environment is computed, s (the last window's grid ends on a
#: shooting node: the 24-h benchmark failed in its last window when it did not reach 86400 s).
ENV_MARGIN_S = 120.0


def build_arc(case, telemetry=None) -> Arc:
    """The arc of a case: its telemetry with the model field and position at each reading, and its sigma
    checked against the readings' scatter (`arc.checked_sigma`)."""
    from .arc import checked_sigma
    from .calibration import MIN_AXIS_READINGS

    tel = telemetry if telemetry is not None else case.load_telemetry(min_per_axis=MIN_AXIS_READINGS)
    return checked_sigma(arc_from(case.tle, tel.epoch0, tel.t_s, tel.axis, tel.value, case.sigma))


def arc_from(tle, epoch0, t_s, axis, value, sigma) -> Arc:
    """The Arc of readings (times t_s from epoch0, axis indices, values) with the model field and position at each.

    The environment is computed on a regular grid covering the readings, then splined: exact at the grid, far
    below a nT in between (see docs/design/environment.md); the grid runs ENV_MARGIN_S past the last reading,
    because the shooting grid of a window ends on a node, which may lie after it.
    """
    from .environment import environment_at

    t_s = np.asarray(t_s, float)
    span = float(t_s[-1] - t_s[0]) + ENV_MARGIN_S if len(t_s) else 0.0
    grid = np.linspace(t_s[0], t_s[0] + span, max(4, int(np.ceil(span / 10.0)) + 1))
    env = environment_at(tle, epoch0, grid)

    def env_at(t):
        e = env.interpolate(np.asarray(t, dtype=float))
        return e.b_gcrf_nT, e.r_gcrf_km

    b, r = env_at(t_s)
    return Arc(epoch0=epoch0, t_s=t_s, axis=np.asarray(axis, int), y=np.asarray(value, float), b_gcrf_nT=b,
               r_gcrf_km=r, env_at=env_at, sigma=sigma)


def _beyond_reach(case, arc: Arc) -> str:
    """What a failed run's message adds when the readings turn faster than the seed's search looks."""
    from .arc import spectral_rate_deg_s
    from .seed import rate_reach_deg_s

    spin, reach = spectral_rate_deg_s(arc), rate_reach_deg_s(case.settings["seed"])
    if spin is None or spin <= reach:
        return ""
    return (f"; the readings turn at ~{spin:.3g} deg/s and the seed's search looks at up to {reach:g} deg/s a "
            f"component ([seed] max_rate_deg_s, doubled twice where nothing fits)")


def _progress_printer(stream=None):
    """The progress lines' printer (`smoother.describe_progress`), to ``stream`` (default: ``sys.stderr`` as it is
    when a line is printed; bound at import it was whatever stream stood there then: a test's captured stream,
    closed since)."""
    from .smoother import describe_progress

    def show(*args):
        text = describe_progress(*args)
        if text is not None:
            print(f"  {text}", file=stream if stream is not None else sys.stderr, flush=True)
    return show


#: Threads of the BLAS libraries (numpy's, scipy's) while a method runs.  OpenBLAS sizes its reduction blocks
#: by its thread count, so the rounding, and on an ill-conditioned arc the answer, followed the machine: a
#: slow-rotating 6U of the varied missions ended 84 deg off with two threads and 90 deg off, another wrong
#: basin, with one (the sweeps' workers run one, as Dask sets it).  One thread is also faster here, where
#: CasADi evaluates the shooting intervals on the cores (`nlp.eval_threads`): the first 4 h of the
#: 24-h case 44 s against 47 s, the 1-h arc 9.4 s either way (docs/design/smoother.md).
BLAS_THREADS = 1


def blas_limited():
    """A context in which the BLAS libraries run on `BLAS_THREADS` threads (restored on leaving it)."""
    from threadpoolctl import threadpool_limits

    return threadpool_limits(limits=BLAS_THREADS, user_api="blas")


def estimate(case, arc: Arc, method: str, progress=None, checkpoint_dir=None, resume: bool = False):
    """Run one method on an arc; returns its `Estimate`, with its observability in ``stats``.

    An arc longer than one window (plus its overlap) goes to the sliding-window
    smoother, which checkpoints every window under ``checkpoint_dir`` (when
    given) and with ``resume`` continues from them.  Every method's result is
    assessed by `observability.assess` (``stats["observability"]``; a weakly
    determined result adds its sentence to ``stats["warnings"]``).

    Runs with the BLAS libraries on one thread (`BLAS_THREADS`): the answer
    then does not depend on the machine's core count, and it is faster.
    """
    from .observability import assess, qualified_status

    with blas_limited():
        est = _estimate(case, arc, method, progress, checkpoint_dir, resume)
    if arc.sigma_warning:
        est.stats.setdefault("warnings", []).insert(0, arc.sigma_warning)
    if arc.weight is not None and len(est.t_s):
        est.reading_weight = arc.weights_at(est.t_s)
        est.stats["timing_jitter_s"] = arc.jitter_s
    if len(est.t_s):
        obs = assess(est, arc)
        est.stats["observability"] = obs
        if obs["warning"]:
            est.stats.setdefault("warnings", []).append(obs["warning"])
        est.status = qualified_status(est.status, est.success, obs)
    return est


def _estimate(case, arc: Arc, method: str, progress=None, checkpoint_dir=None, resume: bool = False):
    from .dynamics import Inertia

    inertia = Inertia(case.inertia_kg_m2)
    s = case.settings
    if method == "smoother":
        from .smoother import smooth

        w = s["windows"]
        # longer than a window: the windowed path.  An arc shorter than a window is one solve whatever its
        # gaps: on the holdout-defects sweep it bridged gaps of 910 s at 1.1 deg/s and 666 s at 0.97 deg/s
        # more accurately than two segments from the search (0.39 and 0.38 deg RMS against 0.52 and 0.58,
        # docs/design/windows.md)
        if arc.duration_s > w.length_s + w.overlap_s:
            from .windows import smooth_windows

            return smooth_windows(arc, inertia, s["smoother"], s["seed"], w, progress=progress,
                                  checkpoint_dir=checkpoint_dir, resume=resume)
        return smooth(arc, inertia, s["smoother"], s["seed"], progress=progress)
    if method in ("ekf", "ekf-rts"):
        from . import ekf
        from .seed import search

        es = s["ekf"]
        seed_result = search(arc, inertia, s["seed"], progress=progress) if es.init == "seed" else None
        if es.scale == "smoother":
            from .smoother import smooth

            k = smooth(arc, inertia, s["smoother"], s["seed"], progress=progress).k
            k_source = "smoother"
        else:
            k = ekf.calibrate_scale(arc)[0]
            k_source = "attitude-independent calibration"
        est = ekf.run_ekf(arc, inertia, es, k, seed=seed_result, rts=method == "ekf-rts", progress=progress)
        est.stats["k_source"] = k_source
        return est
    if method == "de-batch":
        from .seed import de_batch

        return de_batch(arc, inertia, s["seed"], progress=progress)
    raise ValueError(f"unknown method {method!r}")


def run_case(case_path, method: str = "smoother", out_dir=None, resume: bool = False, quiet: bool = False):
    """``smoother run``: estimate and write the outputs; raises SolverError when not trusted."""
    from .case import load_case
    from .outputs import aem_object_id, write_aem, write_attitude_csv, write_params_json

    t0 = time.perf_counter()
    case = load_case(case_path)
    arc = build_arc(case)
    case.load_counts()          # checked before the run (its fit is the report's): a bad file fails now
    out = Path(out_dir) if out_dir is not None else case.folder / "out" / method
    out.mkdir(parents=True, exist_ok=True)
    progress = None if quiet else _progress_printer()
    if not quiet:
        print(f"smoother: {case.name}: {arc.n} readings over {arc.duration_s:.0f} s, method {method}",
              file=sys.stderr, flush=True)
    est = estimate(case, arc, method, progress=progress, checkpoint_dir=out / "checkpoints", resume=resume)
    est.stats["total_wall_s"] = time.perf_counter() - t0
    if not quiet:
        for w in est.stats.get("warnings") or []:
            print(f"smoother: warning: {case.path}: {w}", file=sys.stderr, flush=True)
    extra = {"case": case.name}
    write_params_json(out / "params.json", est, extra)
    if not est.success:
        raise SolverError(f"{case.path}: {method} did not produce a trusted result: {est.status}"
                          f"{_beyond_reach(case, arc)} (details in {out / 'params.json'})", status=est.status)
    write_attitude_csv(out / "attitude.csv", est)
    write_aem(out / "attitude.aem", est, object_name=case.name, object_id=aem_object_id(case.tle_line1))
    if case.detector_axis_body is not None:
        from .pointing import pointing, write_pointing_csv

        write_pointing_csv(out / "pointing.csv", pointing(case, est))
    if not quiet:
        from .results import OUTLIER_SIGMAS

        inliers = est.residual_inliers()
        wild = (f"; {inliers[0]:.3g} without the {inliers[1]} beyond {OUTLIER_SIGMAS:g} sigma"
                if inliers and inliers[1] else "")
        print(f"smoother: wrote {out} ({est.status}, residual RMS {est.residual_rms:.3g}{wild}, "
              f"{est.stats['total_wall_s']:.1f} s)", file=sys.stderr)
    return est
