"""The report of a case's runs: figures, a comparison table and ``comparison.json``, from files only.

``smoother report CASE --out DIR`` reads, for every method, what
``smoother run`` wrote in ``DIR/<method>/`` (``attitude.csv``,
``params.json``, ``pointing.csv``; interface.md, "What a run writes"), and the
case's own files (telemetry, ``truth.csv`` and the detector counts when
there).  A method whose outputs are missing (or every method, with
``rerun``) is run first through `smoother.pipeline.run_case`; a method that
fails is recorded with its status and the report goes on.  Nothing here
touches an estimator's internals: the figures are drawn from files.

Written into ``DIR``: ``report.html`` (self-contained: every figure embedded
as base64 PNG, so the page can be mailed on its own), the same figures as
``fig_*.png`` next to it (for slides and papers), and ``comparison.json``
(one entry per method: status, parameters with 1-sigma, residual RMS,
errors against the truth, convergence time, count-fit figures, wall time).

Time axes are minutes (hours beyond 3 h) since the arc start, which the axis
label gives in UTC.  Each method has one colour everywhere (`METHOD_COLORS`);
the truth is black.  Long arcs are decimated for drawing only (every figure
says nothing finer than a screen pixel anyway); tables use every row.
Conventions of the quantities: `smoother.attitude`.
"""

from __future__ import annotations

import base64
import html
import json
import os
import sys
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .outputs import dumps_json, to_jsonable
from .fileio import atomic_write
from .results import OUTLIER_SIGMAS

__all__ = ["make_report", "METHOD_COLORS", "MethodResult", "CONVERGED_DEG", "DEFAULT_METHODS"]

DEFAULT_METHODS = ("smoother", "ekf", "ekf-rts")

#: One colour per method, the same in every figure (colour-blind-safe Okabe-Ito hues).
METHOD_COLORS = {
    "smoother": "#0072B2",   # blue
    "ekf": "#D55E00",        # vermillion
    "ekf-rts": "#009E73",    # bluish green
    "de-batch": "#CC79A7",   # reddish purple
}
_EXTRA_COLORS = ("#E69F00", "#56B4E9", "#999999", "#F0E442")
TRUTH_COLOR = "black"

#: The attitude error below which a method counts as converged (deg): the
#: published EKF's validation suggested ~2 deg accuracy.
CONVERGED_DEG = 2.0
#: At most this many points per drawn series (decimation for long arcs).
MAX_PLOT_POINTS = 4000
_AXES = ("x", "y", "z")


def _color(method: str) -> str:
    if method in METHOD_COLORS:
        return METHOD_COLORS[method]
    return _EXTRA_COLORS[sum(map(ord, method)) % len(_EXTRA_COLORS)]


# --------------------------------------------------------------------------- collecting results

@dataclass
class MethodResult:
    """What the report knows of one method: its files read back, or why there are none.

    ``source`` is ``"files"`` (read from an earlier run), ``"run"`` (run now)
    or ``"missing"``; ``error`` the one-line reason of a failure; ``track``
    the `AttitudeTrack`, ``params`` the params.json dict, ``pointing`` a
    `smoother.pointing.Pointing` (geometry along the attitude),
    ``pointing_file`` the ``pointing.csv`` read back (its sigmas use the full
    covariance), ``count_fit`` a `CountFit`; ``errors`` (attitude error deg
    (N,), rate error deg/s (N,)) against the truth; ``summary`` the row of
    the table.
    """

    method: str
    folder: Path
    source: str = "missing"
    error: str | None = None
    track: object = None
    params: dict | None = None
    pointing: object = None
    pointing_file: object = None
    count_fit: object = None
    errors: tuple | None = None
    summary: dict = field(default_factory=dict)

    @property
    def status(self) -> str:
        if self.params is not None and self.params.get("status"):
            return str(self.params["status"])
        return "failed" if self.error else "missing"

    @property
    def ok(self) -> bool:
        return self.track is not None


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    return f"{type(exc).__name__}: {text}" if not isinstance(exc, _smoother_errors()) else text


def _smoother_errors():
    from .errors import SmootherError

    return (SmootherError,)


def _collect(case_file: Path, case, folder: Path, method: str, rerun: bool, epoch0) -> MethodResult:
    from .outputs import read_attitude_csv

    r = MethodResult(method=method, folder=folder)
    have = (folder / "attitude.csv").exists() and (folder / "params.json").exists()
    if not have and (folder / "params.json").exists():
        # a run that was not trusted writes params.json only: that is a recorded result, not a missing one
        try:
            have = json.loads((folder / "params.json").read_text(encoding="utf-8")).get("success") is False
        except (OSError, ValueError):
            have = False
    if rerun or not have:
        from .pipeline import run_case

        try:
            print(f"report: running {method} on {case.name} into {folder}", file=sys.stderr, flush=True)
            run_case(case_file, method, folder, quiet=False)
            r.source = "run"
        except Exception as exc:  # a failed method is recorded; the report goes on
            r.error = _one_line(exc)
            if not isinstance(exc, _smoother_errors()):
                print("".join(traceback.format_exception_only(type(exc), exc)).strip(), file=sys.stderr)
            print(f"report: {method} failed: {r.error}", file=sys.stderr, flush=True)
    else:
        r.source = "files"
    if (folder / "params.json").exists():
        try:
            r.params = json.loads((folder / "params.json").read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            r.error = r.error or f"params.json unreadable: {exc}"
    if r.params is not None and r.params.get("success") is False and r.error is None:
        r.error = f"not trusted: {r.params.get('status')}"
    # run_case writes params.json before attitude.csv: an older attitude.csv is left from an earlier run
    stale = (folder / "params.json").exists() and not _newer(folder / "attitude.csv", folder / "params.json")
    if (folder / "attitude.csv").exists() and not stale:
        try:
            r.track = read_attitude_csv(folder / "attitude.csv", epoch0=epoch0)
        except Exception as exc:
            r.error = r.error or f"attitude.csv unreadable: {_one_line(exc)}"
    if r.track is not None and (folder / "pointing.csv").exists():
        from .pointing import read_pointing_csv

        try:
            r.pointing_file = read_pointing_csv(folder / "pointing.csv")
        except Exception as exc:
            r.error = r.error or f"pointing.csv unreadable: {_one_line(exc)}"
    return r


def _newer(a: Path, b: Path) -> bool:
    """True when ``a`` was written with or after ``b`` (an attitude.csv of the same run as its params.json)."""
    try:
        return a.stat().st_mtime >= b.stat().st_mtime - 1.0
    except OSError:
        return False


# --------------------------------------------------------------------------- small helpers

def _stride(n: int, max_points: int = MAX_PLOT_POINTS) -> slice:
    return slice(None, None, max(1, int(np.ceil(n / max_points))))


def _time_scale(span_s: float) -> tuple[float, str]:
    return (3600.0, "h") if span_s > 3 * 3600 else (60.0, "min")


def _series(params: dict, key: str, epoch0, n_default_t: np.ndarray):
    """A bias/dipole entry of params.json -> (t_s (M,), value (M, 3), sigma (M, 3), constant)."""
    from .times import parse_utc_array, seconds_since

    v, s = params.get(key), params.get("sigma_" + key)
    if v is None:
        return None
    if isinstance(v, dict):
        t = seconds_since(parse_utc_array(v["t_utc"]), epoch0) if "t_utc" in v else np.asarray(v["t_s"], float)
        val = np.asarray(v["value"], dtype=float).reshape(-1, 3)
        sig = np.asarray(s["value"], dtype=float).reshape(-1, 3) if isinstance(s, dict) else np.full_like(val, np.nan)
        return t, val, sig, False
    val = np.asarray([np.nan if x is None else x for x in v], dtype=float).reshape(1, 3)
    sig = np.asarray([np.nan if x is None else x for x in (s or [None] * 3)], dtype=float).reshape(1, 3)
    return np.array([n_default_t[0], n_default_t[-1]]), np.repeat(val, 2, 0), np.repeat(sig, 2, 0), True


def _float(x):
    try:
        f = float(x)
    except (TypeError, ValueError):
        return None
    return f if np.isfinite(f) else None


def _convergence_s(t_s: np.ndarray, err_deg: np.ndarray, threshold: float = CONVERGED_DEG):
    """First time (s since the start) after which the error stays below ``threshold``; None if it never does."""
    above = np.flatnonzero(~(err_deg < threshold))
    if len(above) == 0:
        return 0.0
    if above[-1] == len(err_deg) - 1:
        return None
    return float(t_s[above[-1] + 1] - t_s[0])


# --------------------------------------------------------------------------- the report

@dataclass
class _Context:
    case: object
    out: Path
    epoch0: np.datetime64
    t_tel_s: np.ndarray
    axis: np.ndarray
    value: np.ndarray
    results: list
    truth: object = None
    counts: object = None
    span_s: float = 0.0
    figures: list = field(default_factory=list)   # (name, title, caption, png bytes)

    @property
    def tscale(self):
        return _time_scale(self.span_s)

    def tlabel(self) -> str:
        from .times import format_utc

        unit = self.tscale[1]
        start = str(format_utc(self.epoch0)).replace("T", " ").replace(".000Z", "").rstrip("Z")
        return f"time since {start} UTC ({unit})"

    def tx(self, t_s: np.ndarray) -> np.ndarray:
        return np.asarray(t_s, dtype=float) / self.tscale[0]


def make_report(case_path, out_dir=None, methods=DEFAULT_METHODS, rerun: bool = False) -> Path:
    """Write ``report.html``, ``fig_*.png`` and ``comparison.json`` for a case's runs; return the HTML path.

    ``case_path`` a ``case.toml`` or its folder; ``out_dir`` the folder that
    holds (or will hold) one sub-folder per method (default: the case's
    ``out/``, where ``smoother run`` writes by default); ``methods`` the methods
    to compare; ``rerun`` runs every method again instead of reading its files.
    """
    from .case import load_case

    t_start = time.perf_counter()
    case_file = Path(case_path)
    if case_file.is_dir():
        case_file = case_file / "case.toml"
    case = load_case(case_file)
    tel = case.load_telemetry()
    counts = case.load_counts()         # a bad file is the user's to mend: fails before the runs
    out = Path(out_dir) if out_dir is not None else case.folder / "out"
    out.mkdir(parents=True, exist_ok=True)
    epoch0 = tel.epoch0
    results = [_collect(case_file, case, out / m, m, rerun, epoch0) for m in methods]
    ctx = _Context(case=case, out=out, epoch0=epoch0, t_tel_s=np.asarray(tel.t_s, float),
                   axis=np.asarray(tel.axis, int), value=np.asarray(tel.value, float), results=results,
                   span_s=float(tel.t_s[-1] - tel.t_s[0]) if len(tel.t_s) else 0.0, counts=counts)
    truth_path = case.folder / "truth.csv"
    if truth_path.exists():
        from .telemetry import read_truth

        try:
            ctx.truth = read_truth(truth_path, epoch0=epoch0)
        except Exception as exc:
            print(f"report: truth.csv not used: {_one_line(exc)}", file=sys.stderr)
    for r in results:
        _analyse(ctx, r)

    for fig_fn in (_fig_readings, _fig_residuals, _fig_cost, _fig_attitude, _fig_rates, _fig_bias, _fig_dipole,
                   _fig_field_error, _fig_errors, _fig_windows, _fig_sun, _fig_counts):
        try:
            fig_fn(ctx)
        except Exception as exc:  # one broken figure must not lose the rest of the report
            print(f"report: figure {fig_fn.__name__[5:]} failed: {_one_line(exc)}", file=sys.stderr)
            if os.environ.get("SMOOTHER_DEBUG"):
                traceback.print_exc()

    comparison = {
        "case": case.name,
        "case_file": str(case_file),
        "out_dir": str(out),
        "epoch0_utc": epoch0,
        "duration_s": ctx.span_s,
        "n_readings": int(len(ctx.t_tel_s)),
        "has_truth": ctx.truth is not None,
        "has_counts": ctx.counts is not None,
        "k_true": _float(case.truth.get("k")) if isinstance(case.truth, dict) else None,
        "converged_threshold_deg": CONVERGED_DEG,
        "methods": {r.method: r.summary for r in results},
        "figures": [f"{name}.png" for name, *_ in ctx.figures],
        "report_wall_s": time.perf_counter() - t_start,
    }
    atomic_write(out / "comparison.json", dumps_json(to_jsonable(comparison)) + "\n")
    html_path = atomic_write(out / "report.html", _html(ctx, comparison))
    return html_path


# --------------------------------------------------------------------------- per-method analysis

def _truth_index(ctx: _Context, t_s: np.ndarray):
    t_truth = ctx.truth.t_s
    idx = np.clip(np.searchsorted(t_truth, t_s - 1e-6), 0, len(t_truth) - 1)
    ok = np.abs(t_truth[idx] - t_s) <= 1e-3
    return idx, ok


def _tel_index(ctx: _Context, t_s: np.ndarray):
    idx = np.clip(np.searchsorted(ctx.t_tel_s, t_s - 1e-6), 0, max(len(ctx.t_tel_s) - 1, 0))
    ok = np.abs(ctx.t_tel_s[idx] - t_s) <= 1e-3
    return idx, ok


def _analyse(ctx: _Context, r: MethodResult) -> None:
    from . import attitude as att

    p = r.params or {}
    stats = p.get("stats") or {}
    s = {
        "status": r.status,
        "success": bool(p.get("success")) if r.params is not None else False,
        "source": r.source,
        "error": r.error,
        "folder": str(r.folder),
        "k": _float(p.get("k")), "sigma_k": _float(p.get("sigma_k")),
        "bias_nT": p.get("bias_nT"), "sigma_bias_nT": p.get("sigma_bias_nT"),
        "dipole_Am2": p.get("dipole_Am2"), "sigma_dipole_Am2": p.get("sigma_dipole_Am2"),
        "residual_rms": _float(p.get("residual_rms")), "residual_rms_nT": _float(p.get("residual_rms_nT")),
        "residual_rms_inliers": _float(p.get("residual_rms_inliers")),
        "n_residual_outliers": p.get("n_residual_outliers"),
        "sigma_meas": _float(p.get("sigma_meas")),
        "wall_s": _float(stats.get("total_wall_s", stats.get("wall_s"))),
        "events": list(stats.get("events") or []),
        "warnings": list(stats.get("warnings") or []),
        "observability": (stats.get("observability") or {}).get("verdict"),
    }
    for key in ("bias_nT", "dipole_Am2"):
        v = p.get(key)
        if isinstance(v, dict):  # a time series: keep the table short, the figures have it all
            val = np.asarray(v.get("value"), dtype=float).reshape(-1, 3)
            sig = p.get("sigma_" + key)
            sv = np.asarray(sig["value"], dtype=float).reshape(-1, 3) if isinstance(sig, dict) else None
            s[key] = {"kind": "series", "n": int(len(val)), "mean": val.mean(0).tolist(),
                      "min": val.min(0).tolist(), "max": val.max(0).tolist()}
            s["sigma_" + key] = {"median": np.median(sv, 0).tolist()} if sv is not None else None
    tr = r.track
    if tr is not None:
        s["n_rows"] = int(len(tr.t_s))
        s["sigma_att_median_deg"] = float(np.median(tr.sigma_att_deg))
        if tr.residual is not None:
            s["residual_rms_file"] = float(np.sqrt(np.mean(tr.residual ** 2)))
        if ctx.truth is not None:
            idx, ok = _truth_index(ctx, tr.t_s)
            if ok.any():
                e = np.full(len(tr.t_s), np.nan)
                e[ok] = np.degrees(att.error_angle_rad(tr.q[ok], ctx.truth.q[idx[ok]]))
                de = np.full(len(tr.t_s), np.nan)
                de[ok] = np.degrees(np.linalg.norm(tr.omega_body_rad_s[ok] - ctx.truth.omega_body_rad_s[idx[ok]],
                                                   axis=1))
                r.errors = (e, de)
                s["att_err_rms_deg"] = float(np.sqrt(np.nanmean(e ** 2)))
                s["att_err_max_deg"] = float(np.nanmax(e))
                s["att_err_median_deg"] = float(np.nanmedian(e))
                s["rate_err_rms_deg_s"] = float(np.sqrt(np.nanmean(de ** 2)))
                s["convergence_s"] = _convergence_s(tr.t_s[ok], e[ok])
                conv = s["convergence_s"]
                if conv is not None:
                    after = ok & (tr.t_s >= tr.t_s[0] + conv)
                    s["att_err_rms_after_convergence_deg"] = float(np.sqrt(np.mean(e[after] ** 2))) \
                        if after.any() else None
                # fraction of rows whose error lies inside the reported 1-sigma (RMS angle): ~0.6-0.7 if honest
                s["frac_err_below_sigma"] = float(np.mean(e[ok] <= tr.sigma_att_deg[ok]))
        if ctx.case.detector_axis_body is not None:
            try:
                from .pointing import pointing_from_attitude

                r.pointing = pointing_from_attitude(ctx.case, tr)
            except Exception as exc:
                s["pointing_error"] = _one_line(exc)
        if r.pointing is not None and ctx.counts is not None:
            try:
                from .pointing import fit_counts

                r.count_fit = fit_counts(r.pointing, ctx.counts.t_utc, ctx.counts.counts)
                s["count_fit"] = r.count_fit.summary()
            except Exception as exc:
                s["count_fit"] = {"error": _one_line(exc)}
    r.summary = s


# --------------------------------------------------------------------------- figures

def _new_figure(nrows=1, ncols=1, height=3.0, width=11.0, sharex=True, **kw):
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height * nrows), layout="constrained")
    axs = fig.subplots(nrows, ncols, sharex=sharex, squeeze=False, **kw)
    return fig, axs


def _save(ctx: _Context, fig, name: str, title: str, caption: str) -> None:
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    png = buf.getvalue()
    atomic_write(ctx.out / f"{name}.png", png)
    ctx.figures.append((name, title, caption, png))


def _ok(ctx: _Context):
    return [r for r in ctx.results if r.ok]


def _no_data(ax, text: str) -> None:
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, color="0.4")


def _fig_readings(ctx: _Context) -> None:
    """Measured readings vs each method's predicted readings, per axis (the published field plot)."""
    fig, axs = _new_figure(3, 2, height=2.4, width=13.0, sharex="col", gridspec_kw={"width_ratios": [3, 1]})
    zoom_s = min(300.0, ctx.span_s)
    t_first = ctx.t_tel_s[0] if len(ctx.t_tel_s) else 0.0
    for a in range(3):
        ax, axz = axs[a, 0], axs[a, 1]
        m = ctx.axis == a
        sl = _stride(int(m.sum()))
        ax.plot(ctx.tx(ctx.t_tel_s[m])[sl], ctx.value[m][sl], ".", ms=2.0, color="0.55", label="measured",
                zorder=1)
        mz = m & (ctx.t_tel_s <= t_first + zoom_s)
        axz.plot(ctx.t_tel_s[mz] - t_first, ctx.value[mz], "o", ms=4.0, mfc="none", color="0.45", label="measured",
                 zorder=1)
        for r in _ok(ctx):
            if r.track.residual is None:
                continue
            idx, ok = _tel_index(ctx, r.track.t_s)
            sel = ok & (ctx.axis[idx] == a)
            pred = ctx.value[idx[sel]] - r.track.residual[sel]
            tt = r.track.t_s[sel]
            # break the line across telemetry gaps
            gap = np.flatnonzero(np.diff(tt) > 10.0)
            tt_p, pr_p = np.insert(tt, gap + 1, np.nan), np.insert(pred, gap + 1, np.nan)
            s2 = _stride(len(tt_p))
            ax.plot(ctx.tx(tt_p)[s2], pr_p[s2], "-", lw=0.9, color=_color(r.method), label=f"{r.method} predicted",
                    zorder=2)
            z = tt_p <= t_first + zoom_s
            axz.plot(tt_p[z] - t_first, pr_p[z], "-", lw=1.0, color=_color(r.method), zorder=2)
        ax.set_ylabel(f"reading {_AXES[a]} (sensor units)")
        ax.grid(alpha=0.3)
        axz.grid(alpha=0.3)
    axs[0, 0].legend(loc="upper right", fontsize=8, ncol=4)
    axs[0, 1].set_title(f"the first {zoom_s:.0f} s", fontsize=9)
    axs[-1, 0].set_xlabel(ctx.tlabel())
    axs[-1, 1].set_xlabel("s since the first reading")
    fig.suptitle("Magnetometer readings: measured (grey dots) and predicted by each method", fontsize=11)
    _save(ctx, fig, "fig_readings", "Magnetometer readings",
          "One component is measured each second (x, y, z in turn). Predicted = measured − residual "
          "(the residual column of attitude.csv), i.e. k (A(q) B_model + ΔB) of each method's solution.")


def _fig_residuals(ctx: _Context) -> None:
    fig, axs = _new_figure(1, 2, height=3.4, sharex=False, gridspec_kw={"width_ratios": [3, 1]})
    ax, axh = axs[0, 0], axs[0, 1]
    res_all = []
    for r in _ok(ctx):
        if r.track.residual is not None:
            res_all.append(r.track.residual)
    if not res_all:
        _no_data(ax, "no residuals in attitude.csv")
        _save(ctx, fig, "fig_residuals", "Residuals", "No method wrote residuals.")
        return
    lim = max(5.0, float(np.nanpercentile(np.abs(np.concatenate(res_all)), 99.5)) * 1.2)
    bins = np.linspace(-lim, lim, 61)
    for r in _ok(ctx):
        res = r.track.residual
        if res is None:
            continue
        sl = _stride(len(res))
        mad = 1.4826 * float(np.median(np.abs(res - np.median(res))))
        ax.plot(ctx.tx(r.track.t_s)[sl], res[sl], ".", ms=1.5, color=_color(r.method), alpha=0.6,
                label=f"{r.method}: RMS {np.sqrt(np.mean(res ** 2)):.3g}, robust σ (1.48 MAD) {mad:.3g}")
        axh.hist(np.clip(res, -lim, lim), bins=bins, histtype="step", lw=1.4, color=_color(r.method),
                 orientation="horizontal", label=r.method)
    sig = [_float((r.params or {}).get("sigma_meas")) for r in _ok(ctx)]
    sig = [s for s in sig if s]
    if sig:
        for a in (ax, axh):
            a.axhline(sig[0], color="0.3", ls=":", lw=1)
            a.axhline(-sig[0], color="0.3", ls=":", lw=1)
    ax.set_ylim(-lim, lim)
    axh.set_ylim(-lim, lim)
    n_out = sum(int(np.sum(np.abs(x) > lim)) for x in res_all)
    ax.set_ylabel("measured − predicted (units)")
    ax.set_xlabel(ctx.tlabel())
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right", fontsize=8, markerscale=5)
    axh.set_xscale("log")
    axh.set_xlabel("readings per bin")
    axh.grid(alpha=0.3)
    axh.set_title(f"histogram ({n_out} beyond ±{lim:.3g} clipped)", fontsize=9)
    fig.suptitle("Reading residuals (dotted: ±1-sigma reading noise used by the solver)", fontsize=11)
    _save(ctx, fig, "fig_residuals", "Residuals",
          "Measured minus predicted readings. Structure in time (not white noise) shows unmodelled "
          "field, bias drift or attitude errors; isolated large points are telemetry outliers.")


def _fig_cost(ctx: _Context) -> None:
    fig, axs = _new_figure(1, 2, height=4.2, sharex=False)
    ax, ax2 = axs[0, 0], axs[0, 1]
    any_de = any_stage = False
    for r in ctx.results:
        st = (r.params or {}).get("stats") or {}
        hist = (st.get("seed") or {}).get("cost_history") or st.get("cost_history")
        if hist:
            h = np.asarray([np.nan if v is None else v for v in hist], dtype=float)
            ax.semilogy(np.arange(1, len(h) + 1), h, "-", color=_color(r.method), lw=1.5,
                        label=f"{r.method}: DE seed")
            any_de = True
        attempts = st.get("attempts") or []
        for j, a in enumerate(attempts):
            stages = a.get("stages") or []
            if not stages:
                continue
            L = np.array([_float(g.get("length_s")) or np.nan for g in stages])
            c2 = np.array([_float(g.get("chi2")) or np.nan for g in stages])
            answer = a.get("answer", j == len(attempts) - 1)        # records before 2026-12-17: the last
            ls = "-" if answer else "--"
            mk = "os^Dv<>"[j % 7]
            ax2.loglog(L, c2, mk + ls, color=_color(r.method), lw=1.3, ms=7 - j % 3, mfc="none" if j else None,
                       label=f"{r.method}: attempt {a.get('candidate', '?')} ({a.get('status', '')})"
                             + (", the answer" if answer and len(attempts) > 1 else ""))
            for x, y, g in zip(L, c2, stages):
                if np.isfinite(x) and np.isfinite(y):
                    fr = g.get("filter_rescue") or {}
                    text = f"{g.get('iterations', '?')} it" if not fr.get("kept") else \
                        f"{fr.get('propagated_iterations', '?')} + {g.get('iterations', '?')} it (restarted from the filter)"
                    ax2.annotate(text, (x, y), textcoords="offset points",
                                 xytext=(4, 4), fontsize=7, color=_color(r.method))
            any_stage = True
    if any_de:
        ax.set_xlabel("differential-evolution generation")
        ax.set_ylabel("best cost Φ = Σ residual² (units²)")
        ax.xaxis.get_major_locator().set_params(integer=True)
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3, which="both")
    else:
        _no_data(ax, "no DE cost history in params.json")
    ax.set_title("seed: cost over the DE generations", fontsize=10)
    if any_stage:
        ax2.set_xlabel("arc length solved in the continuation stage (s)")
        from matplotlib.ticker import NullFormatter

        ax2.xaxis.set_minor_formatter(NullFormatter())        # the minor labels 3x10², 4x10², ... ran together
        ax2.set_ylabel("χ² per reading after the stage")
        ax2.axhline(1.0, color="0.3", ls=":", lw=1)
        ax2.legend(fontsize=7)
        ax2.grid(alpha=0.3, which="both")
    else:
        _no_data(ax2, "no continuation stages in params.json")
    ax2.set_title("smoother: χ²/n per continuation stage (labels: IPOPT iterations)", fontsize=10)
    fig.suptitle("Change of the cost function", fontsize=11)
    _save(ctx, fig, "fig_cost", "Cost history",
          "Left: the seed's differential-evolution best cost per generation (the published 'change of the "
          "function value'). Right: the batch smoother's χ² per reading after each continuation stage "
          "(the arc grows stage by stage), one line per attempt (a seed candidate, or 'faces': the arc solved "
          "again with the face dipoles); the answer's is solid, the others dashed. "
          "Filters have no such history.")


def _band(ax, x, y, s, color, label=None, lw=1.0):
    sl = _stride(len(x))
    x, y, s = x[sl], y[sl], s[sl]
    ax.plot(x, y, "-", color=color, lw=lw, label=label)
    if s is not None and np.any(np.isfinite(s)):
        ax.fill_between(x, y - s, y + s, color=color, alpha=0.2, lw=0)


def _gap_nan(t: np.ndarray, *ys, gap_s: float = 10.0):
    """Insert NaN rows across gaps longer than ``gap_s`` so lines do not bridge them."""
    g = np.flatnonzero(np.diff(t) > gap_s) + 1
    return (np.insert(t.astype(float), g, np.nan),) + tuple(
        None if y is None else np.insert(np.asarray(y, dtype=float), g, np.nan, axis=0) for y in ys)


def _plot_truth(ctx: _Context, ax, y: np.ndarray, label: bool, scale: float = 1.0) -> None:
    """The truth as a dashed black line, broken across telemetry gaps (truth.csv has a row per reading)."""
    t, yy = _gap_nan(ctx.truth.t_s, y)
    sl = _stride(len(t))
    ax.plot(ctx.tx(t)[sl], yy[sl] * scale, "--", color=TRUTH_COLOR, lw=0.9, label="truth" if label else None)


def _fig_attitude(ctx: _Context) -> None:
    from . import attitude as att

    fig, axs = _new_figure(4, 1, height=1.9)
    names = ("q1", "q2", "q3", "q0 (scalar)")
    ref = None  # the series whose sign the others follow: the truth, else the first method
    if ctx.truth is not None:
        ref = (ctx.truth.t_s, att.continuous_sign(ctx.truth.q))
    for r in _ok(ctx):
        q = att.continuous_sign(r.track.q)
        if ref is None:
            ref = (r.track.t_s, q)
        else:
            qr = np.stack([np.interp(r.track.t_s, ref[0], ref[1][:, i]) for i in range(4)], axis=1)
            q = q * np.where(np.sum(q * qr, axis=1) < 0, -1.0, 1.0)[:, None]
        t, qq, sg = _gap_nan(r.track.t_s, q, np.deg2rad(r.track.sigma_att_deg) / 2.0)
        for i in range(4):
            _band(axs[i, 0], ctx.tx(t), qq[:, i], sg, _color(r.method), label=r.method if i == 0 else None)
    if ctx.truth is not None:
        for i in range(4):
            _plot_truth(ctx, axs[i, 0], ref[1][:, i], i == 0)
    for i in range(4):
        axs[i, 0].set_ylabel(names[i])
        axs[i, 0].set_ylim(-1.05, 1.05)
        axs[i, 0].grid(alpha=0.3)
    axs[0, 0].legend(loc="upper right", fontsize=8, ncol=5)
    axs[-1, 0].set_xlabel(ctx.tlabel())
    fig.suptitle("Attitude quaternion, body from GCRF, scalar last (band: ±σ_att/2, too thin to see when "
                 "σ_att is ~1 deg)", fontsize=10)
    _save(ctx, fig, "fig_quaternion", "Quaternion",
          "The estimated attitude quaternion of each method (sign made continuous and matched to the truth). "
          "A quaternion component moves by about half the rotation angle, so the ±σ band is ±σ_att/2 (rad).")


def _fig_rates(ctx: _Context) -> None:
    fig, axs = _new_figure(3, 1, height=2.1)
    for r in _ok(ctx):
        w = np.degrees(r.track.omega_body_rad_s)
        sw = np.degrees(r.track.sigma_omega_rad_s) if r.track.sigma_omega_rad_s is not None else None
        t, ww, ss = _gap_nan(r.track.t_s, w, sw)
        for i in range(3):
            _band(axs[i, 0], ctx.tx(t), ww[:, i], None if ss is None else ss[:, i], _color(r.method),
                  label=r.method if i == 0 else None)
    if ctx.truth is not None:
        for i in range(3):
            _plot_truth(ctx, axs[i, 0], np.degrees(ctx.truth.omega_body_rad_s[:, i]), i == 0)
    for i in range(3):
        axs[i, 0].set_ylabel(f"ω{_AXES[i]} (deg/s)")
        axs[i, 0].grid(alpha=0.3)
    axs[0, 0].legend(loc="upper right", fontsize=8, ncol=5)
    axs[-1, 0].set_xlabel(ctx.tlabel())
    fig.suptitle("Angular velocity of the body relative to GCRF, body axes (bands: ±1σ)", fontsize=11)
    _save(ctx, fig, "fig_rates", "Angular velocity",
          "Estimated body rates with their 1-sigma bands; the truth (synthetic cases) dashed black.")


def _fig_param(ctx: _Context, key: str, unit: str, name: str, title: str, scale: float = 1.0,
               truth_attr: str | None = None) -> None:
    fig, axs = _new_figure(3, 1, height=2.0)
    any_data = False
    for r in _ok(ctx):
        ser = _series(r.params or {}, key, ctx.epoch0, r.track.t_s)
        if ser is None:
            continue
        t, val, sig, const = ser
        any_data = True
        for i in range(3):
            lab = (f"{r.method} (constant)" if const else r.method) if i == 0 else None
            _band(axs[i, 0], ctx.tx(t), val[:, i] * scale, sig[:, i] * scale, _color(r.method), label=lab,
                  lw=1.6 if const else 1.0)
    if ctx.truth is not None and truth_attr is not None:
        tv = getattr(ctx.truth, truth_attr)
        for i in range(3):
            _plot_truth(ctx, axs[i, 0], tv[:, i], i == 0, scale)
    for i in range(3):
        axs[i, 0].set_ylabel(f"{name} {_AXES[i]} ({unit})")
        axs[i, 0].grid(alpha=0.3)
    if any_data:
        axs[0, 0].legend(loc="upper right", fontsize=8, ncol=5)
    else:
        _no_data(axs[1, 0], f"no {key} in params.json")
    axs[-1, 0].set_xlabel(ctx.tlabel())
    fig.suptitle(title, fontsize=11)
    return fig


def _fig_bias(ctx: _Context) -> None:
    fig = _fig_param(ctx, "bias_nT", "nT", "ΔB", "Magnetometer zero offset ΔB, body axes (bands: ±1σ)",
                     truth_attr="bias_nT")
    _save(ctx, fig, "fig_bias", "Bias",
          "The zero offset ΔB (nT, inside the bracket of the reading model). A constant estimate is a "
          "horizontal line with its band; the filters estimate a random walk (a time series).")


def _fig_dipole(ctx: _Context) -> None:
    fig = _fig_param(ctx, "dipole_Am2", "mA·m²", "m", "Residual magnetic dipole, body axes (bands: ±1σ)",
                     scale=1e3, truth_attr="dipole_Am2")
    _save(ctx, fig, "fig_dipole", "Dipole",
          "The residual dipole m (mA·m², torque m × B). The synthetic truth varies with the solar-panel "
          "currents; a constant estimate can only follow its mean.")


def _fig_field_error(ctx: _Context) -> None:
    """The field the IGRF misses, as estimated (only the methods that estimate it; no figure without)."""
    if not any("field_error_gcrf_nT" in (r.params or {}) for r in _ok(ctx)):
        return
    fig = _fig_param(ctx, "field_error_gcrf_nT", "nT", "δB", "Field the IGRF misses, as estimated, GCRF axes "
                     "(bands: ±1σ)")
    _save(ctx, fig, "fig_field_error", "Field error",
          "The field the IGRF model misses along the orbit (crust beyond degree 13, magnetospheric and "
          "ionospheric currents), estimated with the attitude as a Gauss-Markov vector in GCRF "
          "(`[smoother] field_error_nT` is its prior RMS). Where its band is as wide as the prior the readings "
          "do not tell it apart from the attitude; the attitude's sigma includes that.")


def _fig_errors(ctx: _Context) -> None:
    rows = [r for r in _ok(ctx) if r.errors is not None]
    if ctx.truth is None or not rows:
        return
    fig, axs = _new_figure(2, 1, height=3.0)
    ax, ax2 = axs[0, 0], axs[1, 0]
    for r in rows:
        e, de = r.errors
        t, ee, dd, sa = _gap_nan(r.track.t_s, e, de, r.track.sigma_att_deg)
        sl = _stride(len(t))
        conv = r.summary.get("convergence_s")
        lab = f"{r.method}: RMS {r.summary['att_err_rms_deg']:.2g}°, " + \
            (f"< {CONVERGED_DEG:g}° after {conv:.0f} s" if conv is not None else "not converged")
        ax.semilogy(ctx.tx(t)[sl], np.maximum(ee[sl], 1e-4), "-", color=_color(r.method), lw=0.9, label=lab)
        ax.semilogy(ctx.tx(t)[sl], sa[sl], "--", color=_color(r.method), lw=1.0, alpha=0.9)
        ax2.semilogy(ctx.tx(t)[sl], np.maximum(dd[sl], 1e-6), "-", color=_color(r.method), lw=0.9, label=r.method)
        if r.track.sigma_omega_rad_s is not None:
            sw = np.degrees(np.linalg.norm(r.track.sigma_omega_rad_s, axis=1))
            _, sww = _gap_nan(r.track.t_s, sw)
            ax2.semilogy(ctx.tx(t)[sl], sww[sl], "--", color=_color(r.method), lw=1.0, alpha=0.9)
    ax.axhline(CONVERGED_DEG, color="0.3", ls=":", lw=1)
    ax.set_ylabel("attitude error (deg)")
    ax.set_title("attitude error angle against the truth (solid) and the estimated 1σ, sqrt(tr P) (dashed); "
                 f"dotted: {CONVERGED_DEG:g}°", fontsize=9)
    ax.legend(fontsize=8, loc="upper right")
    ax.grid(alpha=0.3, which="both")
    ax2.set_ylabel("rate error |Δω| (deg/s)")
    ax2.set_title("rate error against the truth (solid) and the estimated 1σ, |σ_ω| (dashed)", fontsize=9)
    ax2.grid(alpha=0.3, which="both")
    ax2.set_xlabel(ctx.tlabel())
    fig.suptitle("Errors against the synthetic truth", fontsize=11)
    _save(ctx, fig, "fig_errors", "Errors against the truth",
          "Solid: the error of each method against truth.csv; dashed: the same method's own 1-sigma. "
          "An honest estimator's solid line wanders around its dashed one; a filter's convergence is the "
          f"initial fall. Convergence time: the first time after which the error stays below {CONVERGED_DEG:g}°.")


_EVENT_STYLE = {"re-seed": ("tab:red", "--"), "rejected": ("black", "-"), "new segment": ("0.5", ":"),
                "staged": ("tab:orange", ":")}


def _fig_windows(ctx: _Context) -> None:
    """Long arcs: each window's fit, the seams' attitude jumps against their 1-sigma, k per window, events."""
    from .times import parse_utc, seconds_since

    rows = []
    for r in ctx.results:
        st = ((r.params or {}).get("stats") or {})
        if st.get("windows"):
            off = 0.0
            if (r.params or {}).get("epoch0_utc"):
                off = float(seconds_since(np.array([parse_utc(r.params["epoch0_utc"])]), ctx.epoch0)[0])
            rows.append((r, st, off))
    if not rows:
        return
    fig, axs = _new_figure(3, 1, height=2.4)
    ax_c, ax_s, ax_k = axs[0, 0], axs[1, 0], axs[2, 0]
    seen = set()
    for r, st, off in rows:
        col = _color(r.method)
        for w in st["windows"]:
            a, b = ctx.tx(np.array([w["start_s"], w["stop_s"]]) + off)
            ok = w.get("accepted", False)
            ax_c.plot([a, b], [w.get("chi2_robust", np.nan)] * 2, "-", color=col if ok else "black",
                      lw=2.0, alpha=0.8, solid_capstyle="butt")
        seams = st.get("seams") or []
        if seams:
            ts = ctx.tx(np.array([x["t_s"] for x in seams]) + off)
            ax_s.semilogy(ts, [max(x["jump_deg"], 1e-5) for x in seams], "o", color=col, ms=4,
                          label=f"{r.method}: windows' difference mid-overlap")
            ax_s.semilogy(ts, [max(x["sigma_before_deg"], x["sigma_after_deg"]) for x in seams], "_", color=col,
                          ms=10, mew=2, label="its 1σ (the larger side)")
            if any(x.get("difference_sigma_deg") for x in seams):
                ax_s.semilogy(ts, [max(x.get("difference_sigma_deg") or np.nan, 1e-5) for x in seams], "x",
                              color=col, ms=5, label="the difference's 1σ (P_before − P_after)")
        ks = st.get("k_series") or []
        if ks:
            t = ctx.tx(np.array([x["t_s"] for x in ks]) + off)
            k = np.array([x["k"] for x in ks])
            sk = np.array([x["sigma_k"] for x in ks], dtype=float)
            ax_k.errorbar(t, k, yerr=sk, fmt="o", color=col, ms=3, capsize=2, label=f"{r.method}: k per window")
        for ev in st.get("events") or []:
            c, ls = _EVENT_STYLE.get(ev.get("kind"), ("tab:purple", "-."))
            lab = ev.get("kind") if ev.get("kind") not in seen else None
            seen.add(ev.get("kind"))
            for ax in (ax_c, ax_s, ax_k):
                ax.axvline(ctx.tx(np.array([ev["t_s"] + off]))[0], color=c, ls=ls, lw=1.0,
                           label=lab if ax is ax_c else None)
    k_true = _float(ctx.case.truth.get("k")) if isinstance(ctx.case.truth, dict) else None
    if k_true:
        ax_k.axhline(k_true, color="black", ls="--", lw=1, label="true k")
    # a window is accepted up to the case's chi2_accept (and re-seeded above it, or on a 3x jump)
    ax_c.axhline(ctx.case.settings["smoother"].chi2_accept, color="0.3", ls=":", lw=1, label="acceptance limit")
    ax_c.set_ylabel("robust χ²/n")
    ax_c.set_yscale("log")
    from matplotlib.ticker import FormatStrFormatter

    for axis_fmt in (ax_c.yaxis.set_major_formatter, ax_c.yaxis.set_minor_formatter):
        axis_fmt(FormatStrFormatter("%g"))                  # 0.9, 1, 2 rather than 9x10⁻¹, 10⁰, 2x10⁰
    ax_c.set_title("each window's robust chi-square per reading (bar over its span; black: not accepted)",
                   fontsize=9)
    ax_s.set_ylabel("windows' difference (deg)")
    ax_s.set_title("attitude jump where consecutive windows meet, against the 1-sigma there", fontsize=9)
    ax_k.set_ylabel("scale k")
    ax_k.set_title("scale factor k estimated by each window (±1σ)", fontsize=9)
    # head room above the data for the legends (one row each, upper right)
    lo, hi = ax_s.get_ylim()
    ax_s.set_ylim(lo, hi * (hi / lo) ** 0.35)
    lo, hi = ax_k.get_ylim()
    ax_k.set_ylim(lo, hi + 0.35 * (hi - lo))
    for ax in (ax_c, ax_s, ax_k):
        ax.grid(alpha=0.3, which="both")
        handles, labels = ax.get_legend_handles_labels()
        if handles:
            ax.legend(fontsize=8, loc="upper right", ncol=4)
    ax_k.set_xlabel(ctx.tlabel())
    fig.suptitle("Sliding windows: fit, seams, scale and events", fontsize=11)
    n_ev = sum(len(st.get("events") or []) for _, st, _ in rows)
    _save(ctx, fig, "fig_windows", "Windows and seams",
          "Long arcs run as overlapping windows, each carrying the previous one's estimate as an arrival cost. "
          "Top: the fit of every window; middle: at each seam, how far the two windows' attitudes differ in "
          "the middle of their overlap (a dot: the jump a hard switch there would make) against the 1-sigma "
          "there (a bar); the stitched history passes smoothly from one to the other across the overlap, so "
          "it has no jump; dots below their bars mean windows that agree within their uncertainty; a cross: "
          "the 1-sigma of the difference itself, sqrt(tr(P_before − P_after)) (the later window knows what "
          "the earlier knew and more; params.json's seams hold the chi-square of each difference against it, "
          "3 on average when the covariances are right); bottom: k per window. Vertical "
          f"lines mark the {n_ev} recorded events (re-seeds by the DE search, rejected windows, new segments "
          "after long gaps).")


def _eclipse_spans(t_s: np.ndarray, ecl: np.ndarray):
    m = ecl > 0.5
    if not m.any():
        return []
    d = np.diff(np.concatenate([[0], m.astype(int), [0]]))
    starts, stops = np.flatnonzero(d == 1), np.flatnonzero(d == -1) - 1
    return [(t_s[a], t_s[b]) for a, b in zip(starts, stops)]


def _fig_sun(ctx: _Context) -> None:
    rows = [r for r in _ok(ctx) if r.pointing is not None]
    if ctx.case.detector_axis_body is None or not rows:
        return
    fig, axs = _new_figure(1, 1, height=3.8)
    ax = axs[0, 0]
    for r in rows:
        p = r.pointing
        ang, sig, note = p.sun_angle_deg, p.sigma_sun_angle_deg, "σ isotropic from sigma_att_deg"
        pf = r.pointing_file
        if pf is not None and len(pf.sun_angle_deg) == len(p.t_s):
            ang, sig, note = pf.sun_angle_deg, pf.sigma_sun_angle_deg, "σ from pointing.csv"
        t, aa, ss = _gap_nan(p.t_s, ang, sig)
        _band(ax, ctx.tx(t), aa, ss, _color(r.method), label=f"{r.method} ({note})")
    if ctx.truth is not None:
        from .pointing import pointing_from_quaternions

        p0 = rows[0].pointing
        idx, ok = _truth_index(ctx, p0.t_s)
        pt = pointing_from_quaternions(ctx.epoch0, p0.t_s[ok], ctx.truth.q[idx[ok]], p0.detector_axis_body,
                                       np.zeros((int(ok.sum()), 3, 3)), p0.sun_gcrf[ok], p0.eclipse[ok])
        t, aa = _gap_nan(pt.t_s, pt.sun_angle_deg)
        sl = _stride(len(t))
        ax.plot(ctx.tx(t)[sl], aa[sl], "--", color=TRUTH_COLOR, lw=0.8, label="truth")
    p0 = rows[0].pointing
    spans = _eclipse_spans(p0.t_s, p0.eclipse)
    for i, (a, b) in enumerate(spans):
        ax.axvspan(ctx.tx(a), ctx.tx(b), color="0.2", alpha=0.15, lw=0, label="eclipse" if i == 0 else None)
    ax.set_ylabel("detector axis to Sun (deg)")
    ax.set_xlabel(ctx.tlabel())
    ax.set_ylim(0, 180)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper right", ncol=2)
    d = ", ".join(f"{v:g}" for v in ctx.case.detector_axis_body)
    title = f"Angle between the detector axis (body [{d}]) and the Sun (bands: ±1σ)"
    if not spans:
        title += "; sunlit throughout"
    fig.suptitle(title, fontsize=11)
    _save(ctx, fig, "fig_sun_angle", "Detector-Sun angle",
          "The angle between the detector's boresight and the satellite-Sun direction from each method's "
          "attitude; shaded: the Earth hides more than half the Sun's disk.")


def _fig_counts(ctx: _Context) -> None:
    rows = [r for r in _ok(ctx) if r.count_fit is not None]
    if ctx.counts is None:
        return
    fig = None
    from matplotlib.figure import Figure

    fig = Figure(figsize=(11, 7.6), layout="constrained")
    gs = fig.add_gridspec(2, 3, height_ratios=[1.3, 1.0])
    ax = fig.add_subplot(gs[0, :])
    ax_r = fig.add_subplot(gs[1, 0:2])
    ax_c = fig.add_subplot(gs[1, 2])
    tc = (ctx.counts.t_utc - ctx.epoch0).astype(np.int64) / 1e9
    sl = _stride(len(tc))
    ax.plot(ctx.tx(tc)[sl], ctx.counts.counts[sl], ".", ms=2, color="0.55", label="counts", zorder=1)
    for r in rows:
        f = r.count_fit
        tf = (f.t_utc - ctx.epoch0).astype(np.int64) / 1e9
        t, mm = _gap_nan(tf, f.model)
        s2 = _stride(len(t))
        ax.plot(ctx.tx(t)[s2], mm[s2], "-", color=_color(r.method), lw=1.0,
                label=f"{r.method}: model, r = {f.correlation:.3f}, tilt {f.offset_deg:.2f} ± "
                      f"{f.sigma_offset_deg:.2f}°")
        t, pp = _gap_nan(tf, f.background + f.profile)
        ax.plot(ctx.tx(t)[s2], pp[s2], ":", color=_color(r.method), lw=1.0)
    p0 = next((r.pointing for r in _ok(ctx) if r.pointing is not None), None)
    if p0 is not None:
        for i, (a, b) in enumerate(_eclipse_spans(p0.t_s, p0.eclipse)):
            ax.axvspan(ctx.tx(a), ctx.tx(b), color="0.2", alpha=0.12, lw=0, label="eclipse" if i == 0 else None)
    ax.set_yscale("log")
    ax.set_ylabel("counts per bin")
    ax.set_xlabel(ctx.tlabel())
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8, loc="upper right")
    ax.set_title("detector counts and the fitted model b0 + a(t)·max(0, cos α)·(1 − eclipse) (dotted: b0 + a(t), "
                 "the detector pointed at the Sun)", fontsize=9)
    if not rows:
        _no_data(ax_r, "no count fit (no attitude)")
        _no_data(ax_c, "")
    else:
        for r in rows:
            f = r.count_fit
            u = f.used
            x = np.maximum(f.cos_sun[u], 0.0)
            y = f.ratio[u]
            s3 = _stride(len(x), 3000)
            ax_r.plot(x[s3], y[s3], ".", ms=2, color=_color(r.method), alpha=0.35,
                      label=f"{r.method}: Pearson r = {f.correlation:.3f} ({int(u.sum())} bins)")
        ax_r.plot([0, 1], [0, 1], "-", color="0.2", lw=1, label="expected: ratio = cos α")
        ax_r.set_xlabel("max(0, cos α) from the attitude estimate (boresight as given)")
        ax_r.set_ylabel("(counts − b0) / a(t)")
        used_ratios = np.concatenate([r.count_fit.ratio[r.count_fit.used] for r in rows])
        if used_ratios.size:
            lo, hi = np.nanpercentile(used_ratios, [0.5, 99.5])
            ax_r.set_ylim(min(lo, -0.1), max(hi, 1.2))
        ax_r.grid(alpha=0.3)
        ax_r.legend(fontsize=8, loc="upper left", markerscale=5)
        ax_r.set_title("count modulation against the estimated Sun angle (bins with a(t) ≥ 10 % of its peak)",
                       fontsize=9)
        r0 = rows[0]
        f = r0.count_fit
        # the fine scan around the minimum, unless the surface is so flat that the coarse one says more
        fu, fv = f.fine_deg
        zf = f.chi2_fine - np.nanmin(f.chi2_grid)
        use_fine = np.nanmax(zf) > 12.0
        gu, gv, z = (fu, fv, zf) if use_fine else (f.grid_deg, f.grid_deg, f.chi2_grid - np.nanmin(f.chi2_grid))
        lv = [v for v in (2.3, 11.8, 30, 100, 300, 1000, 3000, 10000) if v < np.nanmax(z)]
        if lv:
            cs = ax_c.contour(gu, gv, z.T, levels=lv, colors=_color(r0.method), linewidths=0.8)
            ax_c.clabel(cs, fontsize=6, fmt="%g")
        ax_c.plot([f.tilt_deg[0]], [f.tilt_deg[1]], "x", color="k", ms=8,
                  label=f"best: {f.offset_deg:.2f} ± {f.sigma_offset_deg:.2f}°")
        ax_c.plot([0], [0], "+", color="0.4", ms=10, mew=1.5, label="as given (0, 0)")
        a0 = ", ".join(f"{v:.2g}" for v in f.tilt_axes_body[0])
        a1 = ", ".join(f"{v:.2g}" for v in f.tilt_axes_body[1])
        ax_c.set_xlabel(f"rotation about body [{a0}] (deg)")
        ax_c.set_ylabel(f"rotation about body [{a1}] (deg)")
        lo_x, hi_x = min(gu[0], -0.05), max(gu[-1], 0.05)
        lo_y, hi_y = min(gv[0], -0.05), max(gv[-1], 0.05)
        ax_c.set_xlim(lo_x, hi_x)
        ax_c.set_ylim(lo_y, hi_y)
        ax_c.grid(alpha=0.3)
        ax_c.legend(fontsize=7, loc="upper right")
        ax_c.set_title(f"Δχ² of a boresight tilt ({r0.method})", fontsize=9)
    fig.suptitle("Validation with the detector: the flare's count rate against the detector-Sun angle", fontsize=11)
    _save(ctx, fig, "fig_counts", "Detector counts",
          "The count rate should follow max(0, cos α) times the flare's profile. Top: counts and each "
          "method's fit (log scale). Bottom left: counts divided by the fitted profile against cos α (the "
          "Pearson correlation is the published validation). Bottom right: Δχ² of a small tilt of the boresight "
          "(contours 2.3 and 11.8: the 68 % and 99.7 % regions of two parameters, then 30, 100, ...); a minimum away from (0, 0) is an attitude (or "
          "boresight) offset that the counts prefer. It cannot see rotations about the boresight, nor errors "
          "slower than the profile's spline knots.")


# --------------------------------------------------------------------------- HTML

def fmt_cell(x, prec: int = 3) -> str:
    """An HTML table cell: "–" for None or a non-finite number, yes/no for a bool, a string escaped as it
    is, a number to ``prec`` significant digits (the case report's and the sweep report's tables)."""
    if x is None:
        return "–"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, str):
        return html.escape(x)
    try:
        f = float(x)
    except (TypeError, ValueError):
        return html.escape(str(x))
    return f"{f:.{prec}g}" if np.isfinite(f) else "–"


def _vec(v, s=None, prec: int = 4) -> str:
    if v is None:
        return "–"
    if isinstance(v, dict):
        if v.get("kind") == "series":
            mean = ", ".join(fmt_cell(x, prec) for x in v["mean"])
            lo = ", ".join(fmt_cell(x, 3) for x in v["min"])
            hi = ", ".join(fmt_cell(x, 3) for x in v["max"])
            return f"series of {v['n']}: mean ({mean}); range ({lo}) … ({hi})"
        return "series"
    sv = s if isinstance(s, list) else [None] * 3
    return "(" + ", ".join(f"{fmt_cell(a, prec)} ± {fmt_cell(b, 2)}" for a, b in zip(v, sv)) + ")"


def _html(ctx: _Context, comp: dict) -> str:
    e = html.escape
    case = ctx.case
    head = ["method", "status", "k (units/nT)", "ΔB (nT)", "dipole (A·m²)", "residual RMS (units / nT)"]
    if ctx.truth is not None:
        head += ["att. error RMS / max (deg)", "rate error RMS (deg/s)", f"converged (< {CONVERGED_DEG:g}°) after"]
    if ctx.counts is not None:
        head += ["counts: r, tilt (deg)"]
    head += ["wall time (s)"]
    rows = []
    for r in ctx.results:
        s = r.summary
        status = e(s.get("status") or "")
        if s.get("error") and s["error"] != f"not trusted: {s.get('status')}":
            status += f"<br><span class='err'>{e(s['error'])}</span>"
        elif s.get("error"):
            status = f"<span class='err'>not trusted: {status}</span>"
        cells = [f"<b style='color:{_color(r.method)}'>{e(r.method)}</b><br><small>{e(s.get('source', ''))}</small>",
                 status,
                 f"{fmt_cell(s.get('k'), 5)} ± {fmt_cell(s.get('sigma_k'), 2)}",
                 _vec(s.get("bias_nT"), s.get("sigma_bias_nT"), 5),
                 _vec(s.get("dipole_Am2"), s.get("sigma_dipole_Am2"), 3),
                 f"{fmt_cell(s.get('residual_rms'))} / {fmt_cell(s.get('residual_rms_nT'))}"
                 + (f"<br><small>{fmt_cell(s.get('residual_rms_inliers'))} without the {s['n_residual_outliers']} "
                    f"beyond {OUTLIER_SIGMAS:g}σ</small>" if s.get("n_residual_outliers") else "")]
        if ctx.truth is not None:
            conv = s.get("convergence_s", None)
            conv_txt = "–" if "convergence_s" not in s else ("never" if conv is None else f"{conv:.0f} s")
            cells += [f"{fmt_cell(s.get('att_err_rms_deg'))} / {fmt_cell(s.get('att_err_max_deg'))}",
                      fmt_cell(s.get("rate_err_rms_deg_s")), conv_txt]
        if ctx.counts is not None:
            cf = s.get("count_fit") or {}
            if "error" in cf:
                cells.append(e(cf["error"]))
            elif cf:
                cells.append(f"r = {fmt_cell(cf.get('correlation'))}, {fmt_cell(cf.get('offset_deg'), 2)} ± "
                             f"{fmt_cell(cf.get('sigma_offset_deg'), 2)}")
            else:
                cells.append("–")
        cells.append(fmt_cell(s.get("wall_s")))
        rows.append("<tr>" + "".join(f"<td>{c}</td>" for c in cells) + "</tr>")
    table = ("<table><thead><tr>" + "".join(f"<th>{e(h)}</th>" for h in head) + "</tr></thead><tbody>"
             + "".join(rows) + "</tbody></table>")
    notes = []
    for r in ctx.results:
        for w in r.summary.get("warnings") or []:
            notes.append(f"<li><b>{e(r.method)}</b>: <span class='err'>warning: {e(str(w))}</span></li>")
        for ev in r.summary.get("events") or []:
            notes.append(f"<li><b>{e(r.method)}</b>: {e(str(ev))}</li>")
        for n in (r.summary.get("count_fit") or {}).get("notes") or []:
            notes.append(f"<li><b>{e(r.method)}</b> count fit: {e(str(n))}</li>")
        if r.pointing is not None and r.pointing_file is None:
            notes.append(f"<li><b>{e(r.method)}</b>: no pointing.csv; the Sun-angle sigma is from sigma_att_deg "
                         "taken isotropic</li>")
    k_true = comp.get("k_true")
    truth_line = ""
    if ctx.truth is not None:
        truth_line = ("<p>Synthetic case: truth.csv is used for the errors only (no estimator reads it)"
                      + (f"; true k = {fmt_cell(k_true, 4)}" if k_true else "") + ".</p>")
    figs = []
    for name, title, caption, png in ctx.figures:
        b64 = base64.b64encode(png).decode("ascii")
        figs.append(f"<figure id='{e(name)}'><h3>{e(title)}</h3>"
                    f"<a href='{e(name)}.png'><img alt='{e(title)}' src='data:image/png;base64,{b64}'></a>"
                    f"<figcaption>{e(caption)}</figcaption></figure>")
    toc = " · ".join(f"<a href='#{e(n)}'>{e(t)}</a>" for n, t, *_ in ctx.figures)
    from .times import format_utc

    span = f"{format_utc(ctx.epoch0)} + {ctx.span_s:.0f} s, {len(ctx.t_tel_s)} readings"
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8">
<title>smoother report: {e(case.name)}</title>
<style>
body {{ font-family: system-ui, -apple-system, Segoe UI, sans-serif; margin: 1.5em auto; max-width: 1250px;
       color: #222; line-height: 1.4; padding: 0 1em; }}
table {{ border-collapse: collapse; font-size: 0.85em; margin: 1em 0; }}
th, td {{ border: 1px solid #ccc; padding: 4px 6px; vertical-align: top; text-align: left; }}
th {{ background: #f3f3f3; }}
.err {{ color: #b00; font-size: 0.9em; }}
figure {{ margin: 1.5em 0; }} img {{ max-width: 100%; border: 1px solid #eee; }}
figcaption {{ font-size: 0.9em; color: #444; max-width: 1100px; }}
code {{ background: #f6f6f6; padding: 0 3px; }}
</style></head><body>
<h1>Attitude reconstruction: {e(case.name)}</h1>
<p>Arc: {e(span)}. Case file <code>{e(str(comp['case_file']))}</code>; runs read from
<code>{e(str(ctx.out))}</code>. Methods: {', '.join(e(r.method) for r in ctx.results)}.</p>
{truth_line}
<h2>Comparison</h2>
{table}
<p><small>k: sensor units per nT; ΔB inside the bracket, y = k (A B + ΔB); ± is the method's own 1-sigma.
A bias/dipole estimated as a time series is summarised by its mean and range (see the figures).
Residual RMS over all readings (outliers included). The full numbers are in
<code>comparison.json</code>.</small></p>
{('<h3>Notes</h3><ul>' + ''.join(notes) + '</ul>') if notes else ''}
<h2>Figures</h2>
<p>{toc}</p>
{''.join(figs)}
<p><small>Made by smoother.report from the files of each run; figures also saved as PNG next to this page.</small></p>
</body></html>
"""
