"""Benchmark of the sweep runner: runs per minute on a local Dask cluster with 1 and with 2 workers.

Prints a table and writes benchmarks/results/sweep.json.  The workload is a
small grid of EKF runs (the DE seed and the filter, 5-min arcs around the flare
case), the same for every worker count, each into a fresh output folder so that
nothing is resumed.  The cluster's start-up is inside the measured time, as it
is for a user.  Other work on the machine shares the cores: the load average
before and after is recorded; compare the ratio, not the seconds.

    python benchmarks/bench_sweep.py                  # 1 and 2 workers
    python benchmarks/bench_sweep.py --workers 1 2 4
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from smoother.sweep import ResultsTable, run_sweep  # noqa: E402

SWEEP = """name = "bench"
base = "{base}"
seed = 11
seeds = 2
methods = ["ekf"]

[fixed]
arc_length_s = 300.0
flare.enabled = false

[grid]
noise_sigma = [0.5, 1.0, 1.5, 2.0]
"""


def measure(workers: int, tmp: Path) -> dict:
    sweep_path = tmp / f"bench-{workers}.toml"
    sweep_path.write_text(SWEEP.format(base=ROOT / "cases" / "avion-2024-02-22-flare" / "spec.toml"))
    load_before = os.getloadavg()[0]
    tick = time.perf_counter()
    out = run_sweep(sweep_path, out_dir=tmp / f"out-{workers}", workers=workers, progress=False, report=False)
    wall = time.perf_counter() - tick
    rows = ResultsTable.read(out / "results.csv")
    run_walls = [float(r["wall_s"]) + float(r["sim_wall_s"]) for r in rows if r["wall_s"]]
    return {"workers": workers, "runs": len(rows), "wall_s": wall, "runs_per_min": 60.0 * len(rows) / wall,
            "median_run_s": statistics.median(run_walls) if run_walls else None,
            "failed": sum(r["outcome"] in ("error", "lost") for r in rows),
            "load_avg_1min_before": load_before, "load_avg_1min_after": os.getloadavg()[0]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "sweep.json"))
    args = ap.parse_args(argv)
    results = []
    with tempfile.TemporaryDirectory() as tmpd:
        for n in args.workers:
            r = measure(n, Path(tmpd))
            results.append(r)
            print(json.dumps(r), flush=True)
    base = results[0]
    print("\n| workers | runs | wall s | runs/min | speed-up | median run s | load before/after |")
    print("|---|---|---|---|---|---|---|")
    for r in results:
        r["speedup"] = r["runs_per_min"] / base["runs_per_min"]
        print(f"| {r['workers']} | {r['runs']} | {r['wall_s']:.1f} | {r['runs_per_min']:.2f} | {r['speedup']:.2f} | "
              f"{r['median_run_s']:.1f} | {r['load_avg_1min_before']:.1f} / {r['load_avg_1min_after']:.1f} |")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"cores": os.cpu_count(), "workload": SWEEP.split("\n", 2)[2],
                                          "results": results}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
