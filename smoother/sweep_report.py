"""The summary, figures and page of a sweep, from its files only (``results.csv`` and ``sweep.json``).

`make_sweep_report` (called at the end of ``smoother sweep``, and by
``smoother report`` given a sweep file or a sweep's output folder) writes
into the folder:

- ``summary.csv``: one row per (grid point, method): runs, accepted and
  converged fractions, and the 5/50/95th percentiles of the errors over the
  accepted runs (a method's rejected estimate is not an answer a user gets);
- ``fig_param_<name>.png`` for each swept parameter: the attitude error RMS
  against it (median and 5-95 % band over the runs at each value, the other
  parameters pooled; Monte Carlo values in bins) and the converged fraction;
- ``fig_convergence.png``: converged (max error < 1 deg) and accepted
  fractions per grid point and method;
- ``fig_consistency.png``: each run's attitude error RMS against its
  predicted 1-sigma (RMS of ``sigma_att``), and the ratio's distribution;
- ``fig_max_error_cdf.png``: the distribution of the largest attitude error;
- ``sweep.html``: the whole, self-contained (figures embedded).

Each method has the colour of `smoother.report.METHOD_COLORS` everywhere.
Nothing here runs an estimator or reads anything but the files.
"""

from __future__ import annotations

import base64
import csv
import html
import io
import json
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import CaseError
from .fileio import atomic_write
from .report import METHOD_COLORS, fmt_cell

__all__ = ["make_sweep_report", "is_sweep_path", "read_results", "summarise", "SweepResults",
           "CONVERGED_DEG", "SUMMARY_METRICS"]

#: The convergence criterion of the table's ``converged_1deg`` column (evaluate.Errors), deg.
CONVERGED_DEG = 1.0
#: What the figures' converged fraction counts (the column is the largest error's, not the RMS's).
CONVERGED_LABEL = f"converged (largest error < {CONVERGED_DEG:g} deg)"
#: Error columns summarised per point and method: (column, label, unit, take the absolute value).
SUMMARY_METRICS = (
    ("att_rms_deg", "attitude error RMS", "deg", False),
    ("att_p95_deg", "attitude error p95", "deg", False),
    ("att_max_deg", "attitude error max", "deg", False),
    ("rate_rms_deg_s", "rate error RMS", "deg/s", False),
    ("k_rel_err", "|k error| (relative)", "1", True),
    ("bias_rms_err_nT", "bias error RMS", "nT", False),
    ("dipole_rms_err_Am2", "dipole error RMS", "A m^2", False),
    ("nees_mean", "mean NEES", "1", False),
    ("sigma_att_rms_deg", "predicted 1-sigma", "deg", False),
    ("wall_s", "wall time", "s", False),
)
PERCENTILES = (5, 50, 95)
_NUMERIC = {m for m, *_ in SUMMARY_METRICS} | {
    "point", "draw", "replicate", "sim_seed", "readings", "duration_s", "nees_frac_95", "sigma_att_median_deg",
    "residual_rms", "iterations", "sim_wall_s", "seed_s", "solve_s", "attempts", "rescued_stages", "reseeds"}
_BINS = 6   # bins of a Monte Carlo parameter in its figure


def _color(method: str) -> str:
    return METHOD_COLORS.get(method, "#777777")


# --------------------------------------------------------------------------- reading

@dataclass
class SweepResults:
    """A sweep's manifest (``sweep.json``) and its rows, cells parsed (floats, bools, strings)."""

    folder: Path
    manifest: dict
    rows: list = field(default_factory=list)

    @property
    def methods(self) -> list[str]:
        return list(self.manifest.get("methods") or dict.fromkeys(r["method"] for r in self.rows))

    @property
    def parameters(self) -> list[dict]:
        return list(self.manifest.get("parameters") or [])

    def column(self, rows, name: str) -> np.ndarray:
        return np.array([r.get(name, math.nan) for r in rows], dtype=float)


def _parse(cell: str, name: str):
    if name == "converged_1deg":
        return {"true": True, "false": False}.get(cell)
    if name in _NUMERIC:
        try:
            return float(cell) if cell != "" else math.nan
        except ValueError:
            return math.nan
    try:
        return float(cell)
    except ValueError:
        return cell


def is_sweep_path(path) -> bool:
    """Whether ``path`` is a sweep file (TOML with ``base`` and no ``telemetry``) or a sweep's output folder."""
    p = Path(path)
    if p.is_dir():
        return (p / "sweep.json").is_file() and (p / "results.csv").is_file()
    if p.is_file() and p.suffix == ".toml":
        import tomllib

        try:
            raw = tomllib.loads(p.read_text(encoding="utf-8"))
        except (tomllib.TOMLDecodeError, UnicodeDecodeError, OSError):
            return False
        return "base" in raw and "telemetry" not in raw
    return False


def read_results(folder) -> SweepResults:
    """Read ``sweep.json`` and ``results.csv`` of a sweep's output folder."""
    from .sweep import ResultsTable

    folder = Path(folder)
    for name in ("sweep.json", "results.csv"):
        if not (folder / name).is_file():
            raise CaseError(folder, f"not a sweep's output folder: no {name} (run smoother sweep first)")
    manifest = json.loads((folder / "sweep.json").read_text(encoding="utf-8"))
    rows = [{k: _parse(v or "", k) for k, v in r.items()} for r in ResultsTable.read(folder / "results.csv")]
    return SweepResults(folder=folder, manifest=manifest, rows=rows)


# --------------------------------------------------------------------------- the summary

def _percentiles(x: np.ndarray) -> list[float]:
    x = x[np.isfinite(x)]
    return [float(np.percentile(x, p)) if x.size else math.nan for p in PERCENTILES]


def summarise(res: SweepResults) -> list[dict]:
    """One dict per (grid point, method) in table order: counts, fractions, error percentiles."""
    grid = [p["name"] for p in res.parameters if p["section"] == "grid"]
    groups: dict[tuple, list] = {}
    for r in res.rows:
        groups.setdefault((int(r["point"]), r["method"]), []).append(r)
    methods = res.methods
    out = []
    for (point, method) in sorted(groups, key=lambda k: (k[0], methods.index(k[1]) if k[1] in methods else 99)):
        rows = groups[(point, method)]
        ok = [r for r in rows if r.get("outcome") == "ok"]
        s = {"point": point, **{g: rows[0].get(g) for g in grid}, "method": method, "runs": len(rows),
             "ok": len(ok), "rejected": sum(r.get("outcome") == "rejected" for r in rows),
             "errors": sum(r.get("outcome") in ("error", "lost") for r in rows),
             "accepted_fraction": len(ok) / len(rows),
             "converged_fraction": sum(bool(r.get("converged_1deg")) for r in rows) / len(rows),
             "converged_accepted_fraction": sum(bool(r.get("converged_1deg")) for r in ok) / len(rows)}
        for name, _, _, absolute in SUMMARY_METRICS:
            x = res.column(ok, name)
            for p, v in zip(PERCENTILES, _percentiles(np.abs(x) if absolute else x)):
                s[f"{'abs_' if absolute else ''}{name}_p{p}"] = v
        out.append(s)
    return out


def _write_summary(path: Path, summary: list[dict]) -> None:
    from .sweep import _cell

    if not summary:
        atomic_write(path, "point,method,runs\n")
        return
    cols = list(summary[0])
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    for s in summary:
        w.writerow([_cell(s.get(c)) for c in cols])
    atomic_write(path, buf.getvalue())


# --------------------------------------------------------------------------- figures

@dataclass
class _Page:
    res: SweepResults
    out: Path
    figures: list = field(default_factory=list)   # (name, title, caption, png)

    def save(self, fig, name: str, title: str, caption: str) -> None:
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=110)
        png = buf.getvalue()
        atomic_write(self.out / f"{name}.png", png)
        self.figures.append((name, title, caption, png))


def _figure(nrows=1, ncols=1, width=10.0, height=3.4, **kw):
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height * nrows), layout="constrained")
    return fig, fig.subplots(nrows, ncols, squeeze=False, **kw)


def _plain_log_ticks(axis, lo: float, hi: float) -> None:
    """Label a log axis spanning lo..hi with plain numbers and no minor labels.

    Over less than a decade matplotlib labels every minor tick in powers of ten, overprinted ("3x10^-2 4x10^-2
    6x10^-2"); here the ticks are at 1, 2, 3, 5 x 10^n over up to a decade, 1, 2, 5 x 10^n up to 2.5 decades, and
    at the powers of ten beyond, labelled like 0.05 or 20; a span where those give fewer than three ticks gets
    the finer 1, 1.2, 1.5, 2, 2.5, 3, 4, ..., 9 x 10^n.
    """
    from matplotlib.ticker import FixedLocator, FuncFormatter, NullFormatter

    if not (np.isfinite(lo) and np.isfinite(hi) and 0 < lo < hi):
        return
    decades = math.log10(hi / lo)
    subs = (1.0, 2.0, 3.0, 5.0) if decades <= 1.0 else (1.0, 2.0, 5.0) if decades <= 2.5 else (1.0,)

    def within(subs):
        return [m * 10.0 ** e for e in range(math.floor(math.log10(lo)), math.ceil(math.log10(hi)) + 1)
                for m in subs if lo <= m * 10.0 ** e <= hi]

    ticks = within(subs)
    if len(ticks) < 3:          # a span of less than ~2x (0.52-1.05 deg: "1" alone): every 0.1 of a decade's unit
        ticks = within((1.0, 1.2, 1.5, 2.0, 2.5, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0))
    axis.set_major_locator(FixedLocator(ticks))
    axis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
    axis.set_minor_formatter(NullFormatter())


def _label(p: dict) -> str:
    unit = p.get("unit") or ""
    return f"{p['name']} ({unit})" if unit and unit != "1" else p["name"]


def _groups_of(res: SweepResults, p: dict, rows: list):
    """(x positions, tick labels or None, per-group rows, log scale?) of one parameter's figure."""
    name = p["name"]
    vals = [r.get(name) for r in rows]
    numeric = all(isinstance(v, float) and math.isfinite(v) for v in vals)
    if p["section"] == "grid":
        order = [_parse(str(v) if not isinstance(v, (list, bool)) else _vector_cell(v), name) for v in p["values"]]
        if numeric:
            xs = np.array(order, dtype=float)
            groups = [[r for r in rows if r.get(name) == x] for x in xs]
            positive = bool(np.all(xs > 0))
            return xs, None, groups, positive and xs.max() / xs.min() >= 10
        labels = [str(v) for v in order]
        groups = [[r for r in rows if str(r.get(name)) == lab] for lab in labels]
        return np.arange(len(labels), dtype=float), labels, groups, False
    if not numeric:  # a Monte Carlo choice of strings, or a direction: categories
        labels = sorted({str(v) for v in vals})
        if len(labels) > 12:
            return None
        groups = [[r for r in rows if str(r.get(name)) == lab] for lab in labels]
        return np.arange(len(labels), dtype=float), labels, groups, False
    x = np.array(vals, dtype=float)
    edges = np.unique(np.quantile(x, np.linspace(0.0, 1.0, min(_BINS, len(np.unique(x))) + 1)))
    if len(edges) < 2:
        return np.array([x[0]]), None, [rows], False
    idx = np.clip(np.searchsorted(edges, x, side="right") - 1, 0, len(edges) - 2)
    groups = [[r for r, i in zip(rows, idx) if i == b] for b in range(len(edges) - 1)]
    xs = np.array([np.median([r[name] for r in g]) if g else math.nan for g in groups])
    return xs, None, groups, False


def _short_label(label: str, width: int = 22) -> str:
    """A tick label that fits: a TLE pair by its inclination and mean motion, anything else cut at ``width``."""
    tok = label.split()
    if len(tok) > 10 and tok[0] == "1":
        # line 2: "2 <satnum> <inclination> <RAAN> <eccentricity> <perigee> <mean anomaly> <mean motion>..."
        for j in range(2, len(tok) - 7):
            if tok[j] == "2" and tok[j + 1] == tok[1][:5]:
                try:
                    return f"i {float(tok[j + 2]):.1f} deg, {float(tok[j + 7][:11]):.2f}/day"
                except ValueError:
                    break
    return label if len(label) <= width else label[:width - 1] + "…"


def _vector_cell(v) -> str:
    return " ".join(repr(float(x)) for x in v) if isinstance(v, list) else ("true" if v else "false")


def _fig_parameter(page: _Page, p: dict) -> None:
    """Attitude error RMS and converged fraction against one swept parameter, per method."""
    res = page.res
    methods = res.methods
    layout = _groups_of(res, p, res.rows)
    if layout is None:
        return
    xs, labels, _, log_x = layout
    fig, axs = _figure(2, 1, height=3.2, sharex=True)
    ax_e, ax_c = axs[0, 0], axs[1, 0]
    for j, m in enumerate(methods):
        rows = [r for r in res.rows if r["method"] == m]
        _, _, groups, _ = _groups_of(res, p, rows)
        x = _dodge(xs, j - (len(methods) - 1) / 2, categorical=labels is not None, log=log_x)
        lo, med, hi, conv, acc = [], [], [], [], []
        for g in groups:
            ok = res.column([r for r in g if r.get("outcome") == "ok"], "att_rms_deg")
            q = _percentiles(ok)
            lo.append(q[0]), med.append(q[1]), hi.append(q[2])
            conv.append(np.mean([bool(r.get("converged_1deg")) for r in g]) if g else math.nan)
            acc.append(np.mean([r.get("outcome") == "ok" for r in g]) if g else math.nan)
        c = _color(m)
        ax_e.fill_between(x, lo, hi, color=c, alpha=0.15, linewidth=0)
        ax_e.plot(x, med, "o-", color=c, label=f"{m}: median, 5-95 % band")
        ax_c.plot(x, conv, "o-", color=c, label=f"{m}: {CONVERGED_LABEL}")
        ax_c.plot(x, acc, "s--", color=c, alpha=0.6, markerfacecolor="none", label=f"{m}: accepted by the method")
    ax_e.set_yscale("log")
    ax_e.set_ylabel("attitude error RMS (deg)\naccepted runs")
    ax_e.axhline(CONVERGED_DEG, color="0.5", lw=0.8, ls=":")
    _plain_log_ticks(ax_e.yaxis, *ax_e.get_ylim())
    ax_e.grid(True, which="both", alpha=0.3)
    ax_e.legend(fontsize=8, loc="best")
    ax_c.set_ylim(-0.05, 1.05)
    ax_c.set_ylabel("fraction of runs")
    ax_c.grid(True, alpha=0.3)
    ax_c.legend(fontsize=7, loc="best", ncol=2)
    ax_c.set_xlabel(_label(p) + (" (Monte Carlo, binned: median of each bin)" if p["section"] == "monte_carlo"
                                 and labels is None else ""))
    if labels is not None:
        short = [_short_label(lab) for lab in labels]
        ax_c.set_xticks(xs, short, fontsize=8 if max(len(t) for t in short) > 12 else None)
    elif log_x:
        ax_c.set_xscale("log")
        ax_c.set_xticks(xs, [f"{v:g}" for v in xs])
    elif p["section"] == "grid":
        ax_c.set_xticks(xs, [f"{v:g}" for v in xs])
    fig.suptitle(f"Attitude error and convergence against {p['name']}", fontsize=11)
    others = [q["name"] for q in res.parameters if q["name"] != p["name"]]
    page.save(fig, f"fig_param_{_safe(p['name'])}", f"Error against {p['name']}",
              f"Top: the attitude error RMS of the runs each method accepted, median and 5-95 % band over the "
              f"runs at each value of {p['name']}" + (f" (pooled over {', '.join(others)} and the replicates)"
                                                       if others else " (over the replicates)")
              + f". Bottom: the fraction of all runs within {CONVERGED_DEG:g} deg of the truth over the whole "
              "arc (solid) and the fraction the method itself accepted (dashed).")


def _dodge(xs: np.ndarray, k: float, categorical: bool, log: bool) -> np.ndarray:
    """The x positions of the k-th method (k centred on 0), offset so that markers do not overlap."""
    if categorical:
        return xs + 0.06 * k
    finite = xs[np.isfinite(xs)]
    if finite.size < 2:
        return xs
    if log:
        return xs * 10.0 ** (0.012 * k * np.log10(finite.max() / finite.min()))
    return xs + 0.012 * k * (finite.max() - finite.min())


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in name)


def _point_label(s: dict, grid: list[dict]) -> str:
    parts = []
    for p in grid:
        v = s.get(p["name"])
        parts.append(f"{v:g}" if isinstance(v, float) else str(v))
    return "\n".join(parts) if parts else "all runs"


def _fig_convergence(page: _Page, summary: list[dict]) -> None:
    """Converged and accepted fractions per grid point and method (grouped bars)."""
    res = page.res
    grid = [p for p in res.parameters if p["section"] == "grid"]
    methods = res.methods
    points = sorted({s["point"] for s in summary})
    if not points:
        return
    width = min(18.0, max(7.0, 0.45 * len(points) * len(methods) + 2.0))
    fig, axs = _figure(1, 1, width=width, height=4.2)
    ax = axs[0, 0]
    bw = 0.8 / len(methods)
    for j, m in enumerate(methods):
        by_point = {s["point"]: s for s in summary if s["method"] == m}
        x = np.arange(len(points)) + (j - (len(methods) - 1) / 2) * bw
        conv = [by_point.get(pt, {}).get("converged_fraction", math.nan) for pt in points]
        acc = [by_point.get(pt, {}).get("accepted_fraction", math.nan) for pt in points]
        ax.bar(x, conv, bw * 0.95, color=_color(m), label=f"{m}: {CONVERGED_LABEL}")
        ax.bar(x, acc, bw * 0.95, fill=False, edgecolor=_color(m), linestyle="--", linewidth=1.0,
               label=f"{m}: accepted")
    first = {s["point"]: s for s in summary}
    ax.set_xticks(np.arange(len(points)), [_point_label(first[pt], grid) for pt in points], fontsize=7)
    ax.set_xlabel(" / ".join(_label(p) for p in grid) if grid else "")
    ax.set_ylabel("fraction of runs")
    ax.set_ylim(0, 1.05)
    ax.grid(True, axis="y", alpha=0.3)
    ax.legend(fontsize=7, ncol=len(methods), loc="upper center", bbox_to_anchor=(0.5, -0.28 if grid else -0.08))
    n = summary[0]["runs"] if summary else 0
    fig.suptitle("Convergence per point", fontsize=11)
    page.save(fig, "fig_convergence", "Convergence per point",
              f"For each grid point (tick labels: {', '.join(p['name'] for p in grid) or 'no grid'}, top to "
              f"bottom) and method, the fraction of its {n} runs whose attitude stays within {CONVERGED_DEG:g} deg "
              "of the truth over the whole arc (filled) and the fraction the method accepted (dashed outline). "
              "A filled bar taller than its outline means runs the method rejected that were in fact right; an "
              "outline taller than the bar, accepted runs that were wrong (or only a little off).")


def _fig_consistency(page: _Page) -> None:
    """Error RMS against the predicted 1-sigma, per run, and the distribution of their ratio."""
    res = page.res
    fig, axs = _figure(1, 2, width=11.0, height=4.4)
    ax, axh = axs[0, 0], axs[0, 1]
    all_vals = []
    ratios = {}
    for m in res.methods:
        rows = [r for r in res.rows if r["method"] == m and r.get("outcome") in ("ok", "rejected")]
        e = res.column(rows, "att_rms_deg")
        s = res.column(rows, "sigma_att_rms_deg")
        ok = np.array([r.get("outcome") == "ok" for r in rows], dtype=bool)
        good = np.isfinite(e) & np.isfinite(s) & (e > 0) & (s > 0)
        c = _color(m)
        ax.scatter(s[good & ok], e[good & ok], s=16, color=c, alpha=0.7, label=f"{m} (accepted)")
        if np.any(good & ~ok):
            ax.scatter(s[good & ~ok], e[good & ~ok], s=16, facecolors="none", edgecolors=c, alpha=0.7,
                       label=f"{m} (rejected)")
        all_vals += list(e[good]) + list(s[good])
        ratios[m] = e[good & ok] / s[good & ok]
    if not all_vals:
        return
    lo, hi = min(all_vals) / 2, max(all_vals) * 2
    line = np.array([lo, hi])
    ax.plot(line, line, color="k", lw=1, label="error = 1-sigma")
    ax.plot(line, 3 * line, color="k", lw=0.8, ls="--", label="error = 3 x 1-sigma")
    ax.set(xscale="log", yscale="log", xlim=(lo, hi), ylim=(lo, hi), xlabel="predicted 1-sigma: RMS of sigma_att (deg)",
           ylabel="attitude error RMS (deg)")
    _plain_log_ticks(ax.xaxis, lo, hi)
    _plain_log_ticks(ax.yaxis, lo, hi)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    finite = np.concatenate([r for r in ratios.values() if r.size]) if any(r.size for r in ratios.values()) else []
    if len(finite):
        edges = np.logspace(np.log10(max(min(finite), 1e-3)) - 0.1, np.log10(max(finite)) + 0.1, 30)
        for m, r in ratios.items():
            if r.size:
                axh.hist(r, bins=edges, histtype="step", color=_color(m), lw=1.5,
                         label=f"{m}: median {np.median(r):.2g}")
        axh.axvline(1.0, color="k", lw=1)
        axh.set(xscale="log", xlabel="attitude error RMS / predicted 1-sigma (accepted runs)", ylabel="runs")
        _plain_log_ticks(axh.xaxis, edges[0], edges[-1])
        axh.legend(fontsize=8)
        axh.grid(True, which="both", alpha=0.3)
    fig.suptitle("Consistency: the error against the method's own 1-sigma", fontsize=11)
    page.save(fig, "fig_consistency", "Consistency",
              "Left: every run's attitude error RMS against its predicted 1-sigma (the RMS over the arc of "
              "sigma_att, the square root of the trace of the attitude covariance, which a consistent estimator's "
              "error RMS equals). Points above the solid line are overconfident. Right: the ratio over the "
              "accepted runs; a consistent method's ratios gather around 1.")


def _fig_max_cdf(page: _Page) -> None:
    """Distribution of the largest attitude error of each run, per method."""
    res = page.res
    fig, axs = _figure(1, 1, width=8.0, height=4.0)
    ax = axs[0, 0]
    drawn = False
    for m in res.methods:
        rows = [r for r in res.rows if r["method"] == m]
        x = np.sort(res.column(rows, "att_max_deg"))
        n = len(rows)
        x = x[np.isfinite(x)]
        if not x.size:
            continue
        drawn = True
        ax.step(x, np.arange(1, x.size + 1) / n, where="post", color=_color(m),
                label=f"{m} ({x.size} of {n} runs evaluated)")
    if not drawn:
        return
    ax.axvline(CONVERGED_DEG, color="0.4", ls=":", lw=1, label=f"{CONVERGED_DEG:g} deg")
    ax.set(xscale="log", ylim=(0, 1.02), xlabel="largest attitude error over the arc (deg)",
           ylabel="fraction of runs at or below")
    _plain_log_ticks(ax.xaxis, *ax.get_xlim())
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    fig.suptitle("Largest attitude error: cumulative distribution over the runs", fontsize=11)
    page.save(fig, "fig_max_error_cdf", "Largest attitude error",
              "The fraction of runs whose largest attitude error over the arc is at or below x, all runs (the "
              "curve ends below 1 when runs failed without an estimate). A gap between a cluster near the "
              "noise floor and one at tens of degrees separates the right basin from wrong ones.")


# --------------------------------------------------------------------------- the page

def _html(page: _Page, summary: list[dict]) -> str:
    e = html.escape
    res, man = page.res, page.res.manifest
    grid = [p["name"] for p in res.parameters if p["section"] == "grid"]
    methods = res.methods
    head = []
    for m in methods:
        rows = [r for r in res.rows if r["method"] == m]
        ok = [r for r in rows if r.get("outcome") == "ok"]
        q = _percentiles(res.column(ok, "att_rms_deg"))
        w = _percentiles(res.column(rows, "wall_s"))
        n = max(len(rows), 1)
        head.append(f"<tr><td><b style='color:{_color(m)}'>{e(m)}</b></td><td>{len(rows)}</td>"
                    f"<td>{len(ok) / n:.0%}</td>"
                    f"<td>{sum(bool(r.get('converged_1deg')) for r in rows) / n:.0%}</td>"
                    f"<td>{sum(r.get('outcome') in ('error', 'lost') for r in rows)}</td>"
                    f"<td>{fmt_cell(q[1])} ({fmt_cell(q[0])} – {fmt_cell(q[2])})</td><td>{fmt_cell(w[1])}</td></tr>")
    overall = ("<table><thead><tr><th>method</th><th>runs</th><th>accepted</th><th>converged (&lt; 1°)</th>"
               "<th>failed</th><th>att. error RMS, accepted: median (5–95 %) deg</th><th>median wall s</th></tr>"
               "</thead><tbody>" + "".join(head) + "</tbody></table>")
    cols = (["point"] + grid + ["method", "runs", "accepted_fraction", "converged_fraction", "att_rms_deg_p5",
                                "att_rms_deg_p50", "att_rms_deg_p95", "att_max_deg_p50", "rate_rms_deg_s_p50",
                                "abs_k_rel_err_p50", "bias_rms_err_nT_p50", "dipole_rms_err_Am2_p50",
                                "nees_mean_p50", "sigma_att_rms_deg_p50", "wall_s_p50"])
    body = []
    for s in summary:
        cells = []
        for c in cols:
            v = s.get(c)
            if c == "method":
                cells.append(f"<b style='color:{_color(v)}'>{e(v)}</b>")
            elif c.endswith("_fraction"):
                cells.append(f"{v:.0%}")
            else:
                cells.append(fmt_cell(v))
        body.append("<tr>" + "".join(f"<td>{c}</td>" for c in cells) + "</tr>")
    table = ("<table><thead><tr>" + "".join(f"<th>{e(c)}</th>" for c in cols) + "</tr></thead><tbody>"
             + "".join(body) + "</tbody></table>")
    failures = [r for r in res.rows if r.get("error")]
    fail_html = ""
    if failures:
        items = "".join(f"<li>point {int(r['point'])}, draw {int(r['draw'])}, replicate {int(r['replicate'])}, "
                        f"<b>{e(r['method'])}</b> ({e(str(r.get('outcome')))}): {e(str(r['error']))}</li>"
                        for r in failures[:50])
        more = f"<p>… and {len(failures) - 50} more (see results.csv)</p>" if len(failures) > 50 else ""
        fail_html = f"<h2>Failed runs</h2><ul>{items}</ul>{more}"
    params = "".join(f"<li><code>{e(p['name'])}</code> ({e(p['section'])}): "
                     + (', '.join(fmt_cell(v) if not isinstance(v, list) else e(str(v)) for v in p['values'])
                        if p['section'] == 'grid' else e(p.get('distribution', '')))
                     + (f" {e(p['unit'])}" if p.get('unit') and p['unit'] != '1' else "") + "</li>"
                     for p in res.parameters)
    fixed = "".join(f"<li><code>{e(k)}</code> = {e(json.dumps(v))}</li>" for k, v in (man.get("fixed") or {}).items())
    figs = "".join(f"<figure id='{e(n)}'><h3>{e(t)}</h3><a href='{e(n)}.png'><img alt='{e(t)}' "
                   f"src='data:image/png;base64,{base64.b64encode(png).decode('ascii')}'></a>"
                   f"<figcaption>{e(c)}</figcaption></figure>" for n, t, c, png in page.figures)
    toc = " · ".join(f"<a href='#{e(n)}'>{e(t)}</a>" for n, t, *_ in page.figures)
    draws = f", {man.get('draws')} Monte Carlo draws a point" if man.get("draws") else ""
    if man.get("draws") and man.get("draws_in_file") and man["draws_in_file"] != man["draws"]:
        draws += f" (the first {man['draws']} of the file's n = {man['draws_in_file']}, run with --draws)"
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8">
<title>smoother sweep: {e(man.get('name', ''))}</title>
<style>
body {{ font-family: system-ui, -apple-system, Segoe UI, sans-serif; margin: 1.5em auto; max-width: 1250px;
       color: #222; line-height: 1.4; padding: 0 1em; }}
table {{ border-collapse: collapse; font-size: 0.8em; margin: 1em 0; }}
th, td {{ border: 1px solid #ccc; padding: 3px 5px; vertical-align: top; text-align: right; }}
th {{ background: #f3f3f3; }}
figure {{ margin: 1.5em 0; }} img {{ max-width: 100%; border: 1px solid #eee; }}
figcaption {{ font-size: 0.9em; color: #444; max-width: 1100px; }}
code {{ background: #f6f6f6; padding: 0 3px; }}
</style></head><body>
<h1>Sweep: {e(man.get('name', ''))}</h1>
<p>{e(man.get('description', ''))}</p>
<p>Base spec <code>{e(str(man.get('base')))}</code>; sweep seed {man.get('seed')}; {man.get('points')} grid points{draws},
{man.get('seeds')} replicate(s) each; methods {', '.join(e(m) for m in methods)}; {len(res.rows)} of
{man.get('runs')} runs in <code>results.csv</code>. Errors are counted from {fmt_cell(man.get('evaluate_after_s'))} s
after each arc's start. Every grid value and method of one replicate sees the same true arc
(common random numbers).</p>
<h2>Swept</h2><ul>{params or '<li>nothing: replicates of the base only</li>'}</ul>
{('<h3>Fixed for every run</h3><ul>' + fixed + '</ul>') if fixed else ''}
<h2>Overall</h2>
{overall}
<h2>Per point and method</h2>
<p><small>Percentiles (p5, p50, p95) over the runs the method accepted; fractions over all runs;
abs_k_rel_err is |k / k_true − 1|; the full set of columns is in <code>summary.csv</code>.</small></p>
{table}
{fail_html}
<h2>Figures</h2>
<p>{toc}</p>
{figs}
<p><small>Made by smoother.sweep_report from results.csv and sweep.json; figures also saved as PNG next to
this page.</small></p>
</body></html>
"""


def make_sweep_report(source, out_dir=None) -> Path:
    """Write ``summary.csv``, the figures and ``sweep.html`` of a sweep; return the page's path.

    ``source`` a sweep's output folder, or its sweep file (the results are then
    read from ``out_dir`` when it holds them, else from the sweep's default
    output folder); ``out_dir`` where to write (default: the results' folder).
    """
    source = Path(source)
    if source.is_dir():
        folder = source
    else:
        from .sweep import load_sweep

        sweep = load_sweep(source)
        folder = Path(out_dir) if out_dir is not None and (Path(out_dir) / "results.csv").is_file() \
            else sweep.default_out()
    res = read_results(folder)
    out = Path(out_dir) if out_dir is not None else folder
    out.mkdir(parents=True, exist_ok=True)
    summary = summarise(res)
    _write_summary(out / "summary.csv", summary)
    page = _Page(res=res, out=out)
    figures = [lambda p=p: _fig_parameter(page, p) for p in res.parameters]
    figures += [lambda: _fig_convergence(page, summary), lambda: _fig_consistency(page), lambda: _fig_max_cdf(page)]
    for draw in figures if res.rows else ():
        try:
            draw()
        except (ValueError, TypeError, KeyError, IndexError) as exc:  # one figure must not lose the page
            print(f"smoother: sweep report: a figure failed: {exc}", file=sys.stderr)
    atomic_write(out / "sweep.html", _html(page, summary))
    return out / "sweep.html"

