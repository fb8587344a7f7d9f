"""Benchmark of the field-error model: random 1-h arcs with 0, 30 and 60 nT of field the IGRF misses.

Each draw is the model-consistent arc of `bench_smoother.py` (constant dipole
and bias, Gaussian noise) from a random attitude (uniform on SO(3)) and rate
(random axis, 0.2-2 deg/s), with the simulator's field error (degrees 5-13
plus an external part) at each level; each arc is reconstructed end to end
from no guess (`smoother run`'s path) with ``[smoother] field_error_nT`` at
each setting.  Printed: attitude RMS and max against truth, NEES (3 dof),
median sigma, wall time and the model kept, per arc and setting; written to
``benchmarks/results/field-error.json``.  This is the measurement behind the
default (docs/design/smoother.md).  ~25 s per run on 2 cores.

    python benchmarks/bench_field_error.py [--draws 5] [--levels 0,30,60] [--settings 0,30]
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
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_smoother import CONSISTENT  # noqa: E402
from smoother.case import load_case  # noqa: E402
from smoother.evaluate import errors  # noqa: E402
from smoother.pipeline import build_arc, estimate  # noqa: E402
from smoother.simulator import simulate_spec  # noqa: E402
from smoother.telemetry import read_truth  # noqa: E402

FIRST_SEED = 21


def draw_initial(seed: int) -> tuple[str, float]:
    """The [initial] table of a draw: attitude uniform on SO(3), rate 0.2-2 deg/s about a random axis."""
    rng = np.random.default_rng(seed)
    q = Rotation.random(random_state=seed).as_quat()
    w = rng.uniform(-1, 1, 3)
    w = w / np.linalg.norm(w) * rng.uniform(0.2, 2.0)
    table = (f"q = [{q[0]:.6f}, {q[1]:.6f}, {q[2]:.6f}, {q[3]:.6f}]\n"
             f"omega_deg_s = [{w[0]:.4f}, {w[1]:.4f}, {w[2]:.4f}]")
    return table, float(np.linalg.norm(w))


def make_arc(folder: Path, seed: int, level_nT: float) -> tuple[Path, float]:
    initial, rate = draw_initial(seed)
    tag = f"d{seed}-fe{level_nT:g}"
    spec = CONSISTENT.format(tag=tag, seed=seed, duration=3600.0, initial=initial,
                             field_error=str(level_nT > 0).lower())
    spec = spec.replace("rms_nT = 30.0", f"rms_nT = {max(level_nT, 1.0)}")
    d = folder / tag
    d.mkdir(parents=True, exist_ok=True)
    (d / "spec.toml").write_text(spec)
    simulate_spec(d / "spec.toml", d / "case")
    return d / "case" / "case.toml", rate


def run(case_path: Path, setting_nT: float) -> dict:
    """The arc end to end with ``[smoother] field_error_nT = setting_nT``."""
    d = case_path.parent.parent / f"est{setting_nT:g}"
    d.mkdir(exist_ok=True)
    for name in ("telemetry.csv", "truth.csv"):
        if not (d / name).exists():
            (d / name).symlink_to(case_path.parent / name)
    text = case_path.read_text().replace("[truth]", f"[smoother]\nfield_error_nT = {setting_nT}\n\n[truth]", 1)
    (d / "case.toml").write_text(text)
    case = load_case(d / "case.toml")
    arc = build_arc(case)
    t0 = time.perf_counter()
    est = estimate(case, arc, "smoother")
    wall = time.perf_counter() - t0
    e = errors(est, read_truth(d / "truth.csv"), case.truth.get("k")).as_dict()
    return {"field_error_setting_nT": setting_nT, "wall_s": wall, "att_rms_deg": e["att_rms_deg"],
            "att_max_deg": e["att_max_deg"], "nees_mean": e["nees_mean"],
            "sigma_att_median_deg": e["sigma_att_median_deg"], "status": est.status,
            "model_kept": (est.stats.get("model_choice") or {}).get("chosen")}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--draws", type=int, default=5, help="random arcs per level")
    ap.add_argument("--levels", default="0,30,60", help="true field error RMS, nT (comma-separated)")
    ap.add_argument("--settings", default="0,30", help="field_error_nT settings to run each arc with")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "field-error.json"))
    args = ap.parse_args(argv)
    levels = [float(x) for x in args.levels.split(",")]
    settings = [float(x) for x in args.settings.split(",")]
    rows = []
    with tempfile.TemporaryDirectory() as tmpd:
        for seed in range(FIRST_SEED, FIRST_SEED + args.draws):
            for level in levels:
                path, rate = make_arc(Path(tmpd), seed, level)
                for setting in settings:
                    row = {"draw": seed, "rate_deg_s": rate, "true_field_error_nT": level, **run(path, setting)}
                    rows.append(row)
                    print(json.dumps(row), file=sys.stderr, flush=True)
    print("\n| draw | rate deg/s | true nT | setting nT | RMS deg | max deg | NEES | median sigma deg | "
          "wall s | model |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for r in rows:
        print(f"| {r['draw']} | {r['rate_deg_s']:.2f} | {r['true_field_error_nT']:g} | "
              f"{r['field_error_setting_nT']:g} | {r['att_rms_deg']:.3f} | {r['att_max_deg']:.3f} | "
              f"{r['nees_mean']:.2f} | {r['sigma_att_median_deg']:.3f} | {r['wall_s']:.1f} | {r['model_kept']} |")
    summary = {}
    for level in levels:
        for setting in settings:
            sel = [r for r in rows if r["true_field_error_nT"] == level and r["field_error_setting_nT"] == setting]
            summary[f"true {level:g} nT, setting {setting:g} nT"] = {
                "att_rms_deg_median": float(np.median([r["att_rms_deg"] for r in sel])),
                "nees_median": float(np.median([r["nees_mean"] for r in sel])), "n": len(sel)}
    print("\n| true nT | setting nT | median RMS deg | median NEES |")
    print("| --- | --- | --- | --- |")
    for k, v in summary.items():
        level, setting = k.split(",")
        print(f"| {level.split()[1]} | {setting.split()[1]} | {v['att_rms_deg_median']:.3f} | {v['nees_median']:.2f} |")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"rows": rows, "summary": summary}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
