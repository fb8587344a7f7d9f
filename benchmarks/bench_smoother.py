"""Benchmark of the batch smoother: accuracy against truth and the Cramér-Rao bound, speed, global convergence.

Prints a table and writes benchmarks/results/smoother.json.  All figures of one
run are measured side by side on this machine (compare ratios, not seconds).

    python benchmarks/bench_smoother.py                 # model-consistent 1 h + shipped short/flare cases
    python benchmarks/bench_smoother.py --global 50     # plus N random true states (slow: ~1 min each)
    python benchmarks/bench_smoother.py --de-batch      # plus the published DE batch method on the same arcs
                                                        # and on a dipole-free 10-min arc (its own model)
    python benchmarks/bench_smoother.py --variants      # plus the exact Hessian and scipy least_squares
                                                        # single shooting from the same seed

The global-convergence figure over 50 random states is also the shipped sweep
``cases/sweeps/global-convergence.toml`` (results under reports/sweeps/).

The Cramér-Rao bound is the attitude covariance from the information matrix
at the solution (the smoother's own sigma_att, which for a Gauss-Newton
least-squares fit with the right noise level is the CRLB at the estimate).
"""

from __future__ import annotations

import argparse
import dataclasses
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


def least_squares_single_shooting(case, arc):
    """scipy least_squares over the seed's 9 unknowns (attitude, rate, dipole; k and offsets projected out)
    on the whole arc by single shooting, from the same DE seed as the smoother; an Estimate without
    covariance (sigma_att from the Gauss-Newton covariance of the 9 unknowns is not mapped: zeros).  The
    attitude and rate at the readings are the propagation's (the rate linear between its steps)."""
    from scipy.optimize import least_squares

    from smoother import dynamics as dyn
    from smoother import seed as sd
    from smoother.results import Estimate, ParameterSeries

    inertia = dyn.Inertia(case.inertia_kg_m2)
    settings = case.settings["seed"]
    t0 = time.perf_counter()
    found = sd.search(arc, inertia, settings)
    seed_s = time.perf_counter() - t0
    prop = sd.step_grid(arc, settings.step_s)
    z0 = found.candidates[0]
    fit = least_squares(lambda z: sd._residuals(z[None], arc, prop, inertia)[0], z0, method="lm", x_scale="jac")
    x0, m = sd.decode(fit.x)
    states = sd.propagate(x0[None], prop, m[None], inertia)
    q = sd.quaternions_at_readings(states, prop)[:, 0]      # (N, P, 4): the one trajectory's
    f = prop.frac[:, None]
    omega = (1.0 - f) * states[prop.left, 0, 4:] + f * states[prop.left + 1, 0, 4:]
    k, c, rss = sd.fit_scale_offsets(sd.body_field_at_readings(states, prop, arc), arc)
    n = arc.n
    b = sd.body_field_at_readings(states, prop, arc)[0]
    resid = arc.y - k[0] * b - arc.onehot() @ c[0]
    nan3 = np.full((1, 3), np.nan)
    est = Estimate(method="least-squares", epoch0=arc.epoch0, t_s=arc.t_s.copy(), q=q,
                   omega_body_rad_s=omega, cov_att_rad2=np.repeat(np.eye(3)[None] * 1e-12, n, 0),
                   sigma_omega_rad_s=np.zeros((n, 3)), k=float(k[0]), sigma_k=float("nan"),
                   bias_nT=ParameterSeries(t_s=arc.t_s[:1], value=(c[0] / k[0])[None], sigma=nan3),
                   dipole_Am2=ParameterSeries(t_s=arc.t_s[:1], value=np.asarray(m)[None], sigma=nan3),
                   residual=resid, sigma_meas=arc.sigma or 1.0,
                   status=f"least_squares status {fit.status}", success=bool(fit.success),
                   stats={"seed": {"wall_s": seed_s}, "solve_s": time.perf_counter() - t0 - seed_s,
                          "iterations": int(fit.nfev)})     # lm: residual evaluations, its finite differences counted
    return est


def run_one(case_path: Path, method: str = "smoother", hessian: str | None = None) -> dict:
    case = load_case(case_path)
    if hessian is not None:
        case.settings["smoother"] = dataclasses.replace(case.settings["smoother"], hessian=hessian)
    arc = build_arc(case)
    t0 = time.perf_counter()
    est = least_squares_single_shooting(case, arc) if method == "least-squares" else estimate(case, arc, method)
    wall = time.perf_counter() - t0
    row = {"case": case.name, "method": method + (f" ({hessian} Hessian)" if hessian else ""),
           "duration_s": arc.duration_s, "wall_s": wall,
           "status": est.status, "success": est.success,
           "seed_s": est.stats.get("seed", {}).get("wall_s"), "build_s": est.stats.get("build_s"),
           "solve_s": est.stats.get("solve_s"), "iterations": est.stats.get("iterations")}
    truth_path = case.folder / "truth.csv"
    if truth_path.exists():
        e = errors(est, read_truth(truth_path), case.truth.get("k"))
        row.update(e.as_dict())
        crlb = float(np.degrees(np.sqrt(np.mean(est.sigma_att_rad ** 2)))) if method != "least-squares" else 0.0
        row["crlb_rms_deg"] = crlb or None
        row["error_over_crlb"] = row["att_rms_deg"] / crlb if crlb > 0 else None
        b_true = np.array(case.truth.get("bias_nT", [np.nan] * 3))
        row["bias_err_nT"] = (est.bias_nT.value[0] - b_true).tolist()
    return row


def synthetic(tmp: Path, tag: str, duration: float, seed: int, field_error: bool, initial: str,
              dipole: bool = True) -> Path:
    d = tmp / tag
    d.mkdir(parents=True, exist_ok=True)
    spec = CONSISTENT.format(tag=tag, seed=seed, duration=duration, initial=initial,
                             field_error=str(field_error).lower())
    if not dipole:      # the published method's own model: no residual dipole, gravity gradient only
        spec = spec.replace("[dipole]\nenabled = true", "[dipole]\nenabled = false")
        assert "[dipole]\nenabled = false" in spec
    (d / "spec.toml").write_text(spec)
    simulate_spec(d / "spec.toml", d / "case")
    path = d / "case" / "case.toml"
    if not field_error:
        # a model-consistent arc is run with the model it came from (the IGRF exact), so that the
        # covariance is the Cramér-Rao bound of that model
        text = path.read_text()
        path.write_text(text.replace("[truth]", "[smoother]\nfield_error_nT = 0.0\n\n[truth]", 1))
    return path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--global", dest="n_global", type=int, default=0, help="random true states to try")
    ap.add_argument("--de-batch", action="store_true", help="also run the published DE batch method")
    ap.add_argument("--variants", action="store_true",
                    help="also the exact Hessian and scipy least_squares single shooting from the same seed")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "smoother.json"))
    args = ap.parse_args(argv)
    rows = []
    fixed = 'q = [0.453, -0.648, 0.117, -0.602]\nomega_deg_s = [0.46, 0.13, 0.42]'
    with tempfile.TemporaryDirectory() as tmpd:
        tmp = Path(tmpd)
        arcs = [("consistent-10min", 600.0, False), ("consistent-1h", 3600.0, False),
                ("consistent-3h", 10800.0, False), ("field-error-30nT-1h", 3600.0, True)]
        paths = [(tag, synthetic(tmp, tag, dur, 11, fe, fixed)) for tag, dur, fe in arcs]
        if args.de_batch:   # arcs the published model describes exactly (no dipole): its search budget's test,
            # and the 1-h speed comparison on an arc where the published method is not handicapped
            for tag, dur in (("consistent-nodipole-10min", 600.0), ("consistent-nodipole-1h", 3600.0)):
                paths.append((tag, synthetic(tmp, tag, dur, 11, False, fixed, dipole=False)))
        paths += [(name, ROOT / "cases" / name / "case.toml") for name in ("avion-2023-09-30",
                                                                             "avion-2024-02-22-flare")]
        for tag, path in paths:
            runs = [("smoother", None)]
            if args.variants and tag.startswith("consistent"):
                runs += [("smoother", "exact"), ("least-squares", None)]
            if args.de_batch and tag.startswith("consistent"):
                runs += [("de-batch", None)]
            for method, hessian in runs:
                row = run_one(path, method, hessian)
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
    print("\n| arc | method | att RMS deg | max deg | CRLB deg | err/CRLB | wall s | seed s | build s | solve s "
          "| iterations | status |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['tag']} | {r['method']} | {r.get('att_rms_deg', float('nan')):.4f} | "
              f"{r.get('att_max_deg', float('nan')):.4f} | {r.get('crlb_rms_deg') or float('nan'):.4f} | "
              f"{r.get('error_over_crlb') or float('nan'):.2f} | {r['wall_s']:.1f} | "
              f"{r.get('seed_s') or float('nan'):.1f} | {r.get('build_s') or float('nan'):.1f} | "
              f"{r.get('solve_s') or float('nan'):.1f} | {r.get('iterations')} | {r['status']} |")
    if summary:
        print(f"\nglobal convergence: {summary['global_converged_fraction']:.2f} of {summary['global_n']}")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"rows": rows, "global": conv, "summary": summary}, indent=1,
                                         default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
