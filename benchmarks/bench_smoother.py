"""Benchmark of the batch smoother: accuracy against truth and the Cramér-Rao bound, speed, global convergence.

Prints a table and writes benchmarks/results/smoother.json.  All figures of one
run are measured side by side on this machine (compare ratios, not seconds).

    python benchmarks/bench_smoother.py                 # model-consistent 1 h + shipped short/flare cases
    python benchmarks/bench_smoother.py --global 50     # plus N random true states (slow: ~1 min each)
    python benchmarks/bench_smoother.py --de-batch      # plus the published DE batch method on the same arcs

The Cramér-Rao bound is the attitude covariance from the information matrix
at the solution (the smoother's own sigma_att, which for a Gauss-Newton
least-squares fit with the right noise level is the CRLB at the estimate).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from smoother.case import load_case  # noqa: E402
from smoother.evaluate import errors  # noqa: E402
from smoother.pipeline import build_arc, estimate  # noqa: E402
from smoother.simulator import simulate_spec  # noqa: E402
from smoother.telemetry import read_truth  # noqa: E402

CONSISTENT = """
name = "bench-consistent-{tag}"
seed = {seed}
start = "2024-02-22T22:25:00Z"
duration_s = {duration}
[spacecraft]
inertia_kg_m2 = [0.119, 0.084, 0.050]
[initial]
{initial}
[sensor]
k = 0.0431
bias_nT = [-12463.0, -9492.0, -10948.0]
noise_sigma = 1.0
round_to_counts = false
outlier_fraction = 0.0
jitter_s = 0.0
[bias_drift]
enabled = false
[dipole]
enabled = true
constant_Am2 = [0.02, -0.01, 0.015]
variation_fraction = 0.0
panel_Am2 = 0.0
[disturbance]
enabled = false
[field_error]
enabled = {field_error}
rms_nT = 30.0
"""


def run_one(case_path: Path, method: str = "smoother") -> dict:
    case = load_case(case_path)
    arc = build_arc(case)
    t0 = time.perf_counter()
    est = estimate(case, arc, method)
    wall = time.perf_counter() - t0
    row = {"case": case.name, "method": method, "duration_s": arc.duration_s, "wall_s": wall,
           "status": est.status, "success": est.success,
           "seed_s": est.stats.get("seed", {}).get("wall_s"), "build_s": est.stats.get("build_s"),
           "solve_s": est.stats.get("solve_s"), "iterations": est.stats.get("iterations")}
    truth_path = case.folder / "truth.csv"
    if truth_path.exists():
        e = errors(est, read_truth(truth_path), case.truth.get("k"))
        row.update(e.as_dict())
        crlb = float(np.degrees(np.sqrt(np.mean(est.sigma_att_rad ** 2))))
        row["crlb_rms_deg"] = crlb
        row["error_over_crlb"] = row["att_rms_deg"] / crlb if crlb > 0 else None
        b_true = np.array(case.truth.get("bias_nT", [np.nan] * 3))
        row["bias_err_nT"] = (est.bias_nT.value[0] - b_true).tolist()
    return row


def synthetic(tmp: Path, tag: str, duration: float, seed: int, field_error: bool, initial: str) -> Path:
    d = tmp / tag
    d.mkdir(parents=True, exist_ok=True)
    (d / "spec.toml").write_text(CONSISTENT.format(tag=tag, seed=seed, duration=duration, initial=initial,
                                                   field_error=str(field_error).lower()))
    simulate_spec(d / "spec.toml", d / "case")
    return d / "case" / "case.toml"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--global", dest="n_global", type=int, default=0, help="random true states to try")
    ap.add_argument("--de-batch", action="store_true", help="also run the published DE batch method")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "smoother.json"))
    args = ap.parse_args(argv)
    rows = []
    fixed = 'q = [0.453, -0.648, 0.117, -0.602]\nomega_deg_s = [0.46, 0.13, 0.42]'
    with tempfile.TemporaryDirectory() as tmpd:
        tmp = Path(tmpd)
        arcs = [("consistent-10min", 600.0, False), ("consistent-1h", 3600.0, False),
                ("field-error-30nT-1h", 3600.0, True)]
        paths = [(tag, synthetic(tmp, tag, dur, 11, fe, fixed)) for tag, dur, fe in arcs]
        paths += [(name, ROOT / "cases" / name / "case.toml") for name in ("avion-2023-09-30",
                                                                             "avion-2024-02-22-flare")]
        for tag, path in paths:
            for method in ["smoother"] + (["de-batch"] if args.de_batch else []):
                row = run_one(path, method)
                row["tag"] = tag
                rows.append(row)
                print(json.dumps({k: row.get(k) for k in ("tag", "method", "att_rms_deg", "att_max_deg",
                                                          "crlb_rms_deg", "error_over_crlb", "k_rel_err",
                                                          "wall_s", "seed_s", "build_s", "solve_s",
                                                          "status")}), flush=True)
        conv = []
        rng = np.random.default_rng(2026)
        for i in range(args.n_global):
            q = Rotation.random(random_state=int(rng.integers(2**31))).as_quat()
            w = rng.normal(size=3)
            w = w / np.linalg.norm(w) * rng.uniform(0.1, 3.0)
            init = f"q = {list(map(float, q))}\nomega_deg_s = {list(map(float, w))}"
            path = synthetic(tmp, f"global-{i}", 3600.0, 100 + i, False, init)
            row = run_one(path)
            row["tag"] = f"global-{i}"
            row["omega_deg_s"] = float(np.linalg.norm(w))
            conv.append(row)
            print(json.dumps({k: row.get(k) for k in ("tag", "omega_deg_s", "att_max_deg", "status",
                                                      "wall_s")}), flush=True)
    summary = {}
    if conv:
        ok = [r.get("att_max_deg", 1e9) < 1.0 for r in conv]
        summary["global_converged_fraction"] = float(np.mean(ok))
        summary["global_n"] = len(conv)
    print("\n| arc | method | att RMS deg | max deg | CRLB deg | err/CRLB | wall s | status |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['tag']} | {r['method']} | {r.get('att_rms_deg', float('nan')):.4f} | "
              f"{r.get('att_max_deg', float('nan')):.4f} | {r.get('crlb_rms_deg', float('nan')):.4f} | "
              f"{r.get('error_over_crlb') or float('nan'):.2f} | {r['wall_s']:.1f} | {r['status']} |")
    if summary:
        print(f"\nglobal convergence: {summary['global_converged_fraction']:.2f} of {summary['global_n']}")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"rows": rows, "global": conv, "summary": summary}, indent=1,
                                         default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
