"""Benchmark of the process torque's density from the readings' evidence (`smoother.adapt_torque_level`).

Flare-like 1-h arcs: the shipped flare case's spec (spacecraft, orbit, drifting
bias, varying and panel dipole, 30 nT of field error, gaps, outliers) with its
disturbance torque's RMS set to each level (correlation 300 s) and the
simulator's seed to each draw; each arc reconstructed end to end from no guess
(`smoother run`'s path) with ``[smoother] adapt_torque`` on and off.  Printed:
attitude RMS and max against truth, NEES (3 dof), median sigma, the density
the answer was solved at and the wall time; written to
``benchmarks/results/torque.json``.  The measurement behind the setting
(docs/design/smoother.md).  ~15-40 s per run on 2 cores.

    python benchmarks/bench_torque.py [--seeds 7,8] [--levels 1e-8,1e-7]
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from smoother.case import load_case  # noqa: E402
from smoother.evaluate import errors  # noqa: E402
from smoother.pipeline import build_arc, estimate  # noqa: E402
from smoother.simulator import simulate_spec  # noqa: E402
from smoother.telemetry import read_truth  # noqa: E402

FLARE_SPEC = ROOT / "cases" / "avion-2024-02-22-flare" / "spec.toml"


def make_arc(folder: Path, seed: int, torque_Nm: float) -> Path:
    """The flare spec with the simulator's seed and the disturbance torque's RMS replaced; its case.toml."""
    spec = FLARE_SPEC.read_text()
    spec, n_seed = re.subn(r"(?m)^seed = \d+$", f"seed = {seed}", spec, count=1)
    spec, n_tq = re.subn(r"(?m)^sigma_Nm = \S+$", f"sigma_Nm = {torque_Nm!r}", spec, count=1)
    if (n_seed, n_tq) != (1, 1):
        raise SystemExit(f"{FLARE_SPEC}: its seed or [disturbance] sigma_Nm line is not where this benchmark looks")
    d = folder / f"s{seed}-t{torque_Nm:g}"
    d.mkdir(parents=True, exist_ok=True)
    (d / "spec.toml").write_text(spec)
    simulate_spec(d / "spec.toml", d / "case")
    return d / "case" / "case.toml"


def run(case_path: Path, adapt: bool) -> dict:
    """The arc end to end with ``[smoother] adapt_torque = adapt``."""
    path = case_path
    if not adapt:
        path = case_path.with_name("case-off.toml")
        path.write_text(case_path.read_text().replace("[truth]", "[smoother]\nadapt_torque = false\n\n[truth]", 1))
    case = load_case(path)
    arc = build_arc(case)
    t0 = time.perf_counter()
    est = estimate(case, arc, "smoother")
    wall = time.perf_counter() - t0
    e = errors(est, read_truth(case_path.with_name("truth.csv")), case.truth.get("k")).as_dict()
    record = est.stats.get("torque_level") or {}
    return {"adapt_torque": adapt, "wall_s": wall, "att_rms_deg": e["att_rms_deg"], "att_max_deg": e["att_max_deg"],
            "nees_mean": e["nees_mean"], "sigma_att_median_deg": e["sigma_att_median_deg"], "status": est.status,
            "density_Nm": record.get("raised_to_Nm", record.get("density_Nm")),
            "tries": [(t["density_Nm"], t["log_evidence_gain"]) for t in record.get("tried", [])]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="7,8", help="simulator seeds (comma-separated)")
    ap.add_argument("--levels", default="1e-8,1e-7", help="true disturbance torque RMS, N m (comma-separated)")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "torque.json"))
    args = ap.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory() as tmpd:
        for seed in (int(s) for s in args.seeds.split(",")):
            for level in (float(x) for x in args.levels.split(",")):
                path = make_arc(Path(tmpd), seed, level)
                for adapt in (False, True):
                    rows.append({"seed": seed, "true_torque_Nm": level, **run(path, adapt)})
                    print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    print("\n| seed | true torque N m | adapt | RMS deg | max deg | NEES | median sigma deg | density N m/√Hz | "
          "wall s |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for r in rows:
        density = "-" if r["density_Nm"] is None else f"{r['density_Nm']:.3g}"
        print(f"| {r['seed']} | {r['true_torque_Nm']:g} | {'on' if r['adapt_torque'] else 'off'} | "
              f"{r['att_rms_deg']:.3f} | {r['att_max_deg']:.3f} | {r['nees_mean']:.2f} | "
              f"{r['sigma_att_median_deg']:.3f} | {density} | {r['wall_s']:.1f} |")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
