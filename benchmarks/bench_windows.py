"""Benchmark of the sliding-window smoother on the shipped 24-hour case: time, accuracy, seams, memory.

Prints a table and writes benchmarks/results/windows.json.  Each arc length
(the first 1 h, 6 h and the whole 24 h of ``cases/avion-24h``, by default)
runs in its own process, so that its peak memory (max RSS) is its own; all
lengths are measured in one run of this script, side by side (compare ratios,
not seconds: the machine is shared).

    python benchmarks/bench_windows.py                  # 1 h, 6 h, 24 h
    python benchmarks/bench_windows.py --hours 1 3      # other lengths

Figures per length: wall time, real-time factor (telemetry seconds per wall
second), windows and re-seeds, attitude error against truth (RMS, p95, max,
and RMS per hour of the day), the largest seam jump (deg and in units of the
local 1-sigma), the seams' windows' difference against their covariances (a
chi-square of 3 dof each when they are right, `windows._difference_chi2`), peak memory.  Targets (issue 5): 24 h in under 2 min on 2
cores (> 700x real time), RMS <= 0.3 deg over the day, memory flat in arc
length, time linear in arc length.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

CASE = ROOT / "cases" / "avion-24h" / "case.toml"


def one(case_path: Path, hours: float, work: Path, resume: bool = False) -> dict:
    """Run the smoother on the first ``hours`` of the case (in this process) and measure it."""
    from smoother.case import load_case
    from smoother.evaluate import attitude_errors_deg, errors
    from smoother.pipeline import _progress_printer, build_arc, estimate
    from smoother.telemetry import read_truth
    from smoother.times import add_seconds, format_utc

    case = load_case(case_path)
    arc = build_arc(case)
    stop = arc.t_s[0] + hours * 3600.0
    arc = arc.slice(arc.t_s[0], stop)
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    tick = time.perf_counter()
    est = estimate(case, arc, "smoother", progress=_progress_printer(), checkpoint_dir=work / "checkpoints",
                   resume=resume)
    wall = time.perf_counter() - tick
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    truth = read_truth(case.path.parent / "truth.csv", epoch0=arc.epoch0)
    row = {"hours": hours, "readings": int(arc.n), "duration_s": float(arc.duration_s), "wall_s": wall,
           "real_time_factor": float(arc.duration_s / wall), "wall_s_per_hour": wall / (arc.duration_s / 3600.0),
           "peak_rss_MiB": rss, "rss_before_run_MiB": rss0, "status": est.status, "success": bool(est.success),
           "start_utc": str(format_utc(add_seconds(arc.epoch0, np.array([arc.t_s[0]]))[0]))}
    st = est.stats
    for key in ("n_windows", "n_windows_accepted", "largest_seam_jump_deg", "resumed_windows"):
        row[key] = st.get(key)
    seams = st.get("seams") or []
    row["largest_seam_jump_over_sigma"] = max((s["jump_over_sigma"] for s in seams), default=None)
    row["seam_difference_chi2"] = st.get("seam_difference_chi2")
    row["events"] = st.get("events", [])
    # a windowed run's events are records; an arc of one window goes the single-arc way, whose are sentences
    row["reseeds"] = sum((e.get("kind") == "re-seed") if isinstance(e, dict) else ("re-seeding" in e)
                         for e in row["events"])
    try:
        e = errors(est, truth, case.truth.get("k"))
        row.update({k: v for k, v in e.as_dict().items() if isinstance(v, (int, float, bool)) or v is None})
        deg = attitude_errors_deg(est, truth)
        hour = ((est.t_s - est.t_s[0]) // 3600).astype(int)
        row["att_rms_deg_by_hour"] = [float(np.sqrt(np.mean(deg[hour == h] ** 2))) if np.any(hour == h) else None
                                      for h in range(int(hour.max()) + 1)]
        row["sigma_att_median_deg"] = float(np.degrees(np.median(est.sigma_att_rad)))
    except Exception as exc:  # an estimate without a trajectory (every window rejected)
        row["evaluation_error"] = f"{type(exc).__name__}: {exc}"
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hours", type=float, nargs="+", default=[1.0, 6.0, 24.0], help="arc lengths to run, h")
    ap.add_argument("--case", default=str(CASE), help="the case (default: the shipped 24-h case)")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "windows.json"))
    ap.add_argument("--keep", default=None, metavar="DIR",
                    help="keep each length's checkpoints under DIR/<hours>h and resume from them when run again "
                         "(resumed windows are counted in the row; their time is not)")
    ap.add_argument("--one", type=float, default=None, help=argparse.SUPPRESS)     # child: one length
    ap.add_argument("--work", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.one is not None:
        print("RESULT " + json.dumps(one(Path(args.case), args.one, Path(args.work), resume=bool(args.keep)),
                                     default=float), flush=True)
        return 0
    rows = []
    for h in args.hours:
        with tempfile.TemporaryDirectory(prefix="bench-windows-") as tmp:
            work = str(Path(args.keep) / f"{h:g}h") if args.keep else tmp
            print(f"--- {h:g} h", file=sys.stderr, flush=True)
            proc = subprocess.run([sys.executable, __file__, "--one", str(h), "--case", args.case, "--work", work]
                                  + (["--keep", args.keep] if args.keep else []), stdout=subprocess.PIPE, text=True)
            lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
            if proc.returncode != 0 or not lines:
                rows.append({"hours": h, "status": f"benchmark child failed (exit {proc.returncode})"})
                continue
            rows.append(json.loads(lines[-1][len("RESULT "):]))
            r = rows[-1]
            print(f"    {h:g} h: {r['wall_s']:.0f} s wall, {r['real_time_factor']:.0f}x real time, "
                  f"RMS {r.get('att_rms_deg', float('nan')):.3f} deg, {r['status']}", file=sys.stderr, flush=True)
    ok = [r for r in rows if "wall_s" in r]
    summary = {}
    if len(ok) >= 2:
        base = ok[0]
        summary["wall_per_hour_ratio_to_shortest"] = {f"{r['hours']:g}h": r["wall_s_per_hour"] /
                                                      base["wall_s_per_hour"] for r in ok}
        summary["peak_rss_ratio_to_shortest"] = {f"{r['hours']:g}h": r["peak_rss_MiB"] / base["peak_rss_MiB"]
                                                 for r in ok}
        slope, icpt = np.polyfit([r["duration_s"] for r in ok], [r["wall_s"] for r in ok], 1)
        summary["linear_fit_wall_s"] = {"per_telemetry_hour": float(slope * 3600.0), "intercept_s": float(icpt)}
    print("\n| arc | readings | windows (accepted) | wall s | x real time | s per hour | att RMS deg | p95 | max "
          "| largest seam deg (sigma) | seams' chi2 mean (max; > 7.8) | peak MiB | status |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    nan = float("nan")
    for r in rows:
        if "wall_s" not in r:
            print(f"| {r['hours']:g} h | | | | | | | | | | | | {r['status']} |")
            continue
        seam = r.get("largest_seam_jump_deg")
        seam_s = (f"{seam:.4f} ({r['largest_seam_jump_over_sigma']:.2f})" if seam is not None and
                  r.get("largest_seam_jump_over_sigma") is not None else "-")
        c = r.get("seam_difference_chi2") or {}
        chi_s = f"{c['mean']:.2f} ({c['max']:.2f}; {c['above_95']} of {c['n']})" if c.get("mean") is not None else "-"
        print(f"| {r['hours']:g} h | {r['readings']} | {r.get('n_windows')} ({r.get('n_windows_accepted')}) | "
              f"{r['wall_s']:.0f} | {r['real_time_factor']:.0f} | {r['wall_s_per_hour']:.1f} | "
              f"{r.get('att_rms_deg', nan):.3f} | {r.get('att_p95_deg', nan):.3f} | {r.get('att_max_deg', nan):.3f} | "
              f"{seam_s} | {chi_s} | {r['peak_rss_MiB']:.0f} | {r['status']} |")
    if summary:
        print("\n" + json.dumps(summary, indent=1))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"case": str(Path(args.case).relative_to(ROOT)) if
                                          Path(args.case).is_relative_to(ROOT) else args.case,
                                          "rows": rows, "summary": summary}, indent=1, default=float))
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
