"""Benchmark the EKF and EKF+RTS on the shipped flare case against its truth.

    .venv/bin/python benchmarks/bench_ekf.py [CASE_DIR]

For each start (the DE seed of `smoother.seed.search`; a blind start; and, to
separate the filter from the seed, an "oracle" start 3 deg and 0.02 deg/s off
the truth) and each method (ekf, ekf-rts): the convergence times (first time
after which the attitude error stays below 5 deg and below 2 deg), the RMS
error after the 2-deg convergence, the fraction of NEES samples inside the
two-sided 95 % band of chi2(3) after convergence, and the wall time per hour
of telemetry.  Also the attitude-independent calibration's k against the
truth k of case.toml.  Prints a table; writes benchmarks/results/ekf.json.
Targets (the issue): from the DE seed below 2 deg within 60 s and <= 1 deg
RMS after; EKF+RTS <= 0.5 deg RMS; NEES inside its 95 % band.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
from scipy.stats import chi2

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from smoother import attitude as att  # noqa: E402
from smoother import dynamics as dyn  # noqa: E402
from smoother.calibration import calibrate_scale  # noqa: E402
from smoother.case import load_case  # noqa: E402
from smoother.ekf import TUNED_SETTINGS, run_ekf  # noqa: E402
from smoother.pipeline import build_arc  # noqa: E402
from smoother.seed import search  # noqa: E402
from smoother.settings import SeedSettings  # noqa: E402
from smoother.telemetry import read_truth  # noqa: E402

NEES_BAND = tuple(chi2.ppf([0.025, 0.975], 3))


def convergence_time_s(t_s: np.ndarray, err_deg: np.ndarray, threshold_deg: float) -> float | None:
    """First time after which the error stays below the threshold (None if it never does)."""
    above = np.flatnonzero(err_deg >= threshold_deg)
    if not len(above):
        return float(t_s[0] - t_s[0])
    if above[-1] == len(t_s) - 1:
        return None
    return float(t_s[above[-1] + 1] - t_s[0])


def figures(est, truth, arc) -> dict:
    e = att.error_rotvec(est.q, truth.q)
    ang = np.degrees(np.linalg.norm(e, axis=1))
    nees = np.einsum("ni,nij,nj->n", e, np.linalg.inv(est.cov_att_rad2), e)
    t5 = convergence_time_s(arc.t_s, ang, 5.0)
    t2 = convergence_time_s(arc.t_s, ang, 2.0)
    after = arc.t_s - arc.t_s[0] >= (t2 if t2 is not None else np.inf)
    out = {
        "method": est.method, "status": est.status,
        "converge_5deg_s": t5, "converge_2deg_s": t2,
        "rms_after_deg": float(np.sqrt(np.mean(ang[after] ** 2))) if after.any() else None,
        "rms_after_300s_deg": float(np.sqrt(np.mean(ang[arc.t_s - arc.t_s[0] >= 300] ** 2))),
        "max_after_deg": float(ang[after].max()) if after.any() else None,
        "nees_mean_after": float(np.mean(nees[after])) if after.any() else None,
        "nees_in_95_band": float(np.mean((nees[after] >= NEES_BAND[0]) & (nees[after] <= NEES_BAND[1])))
        if after.any() else None,
        "sigma_att_median_deg": float(np.degrees(np.median(est.sigma_att_rad))),
        "nis_mean": est.stats["nis_mean"], "nis_window_fraction_in_band": est.stats["nis_window_fraction_in_band"],
        "wall_s": est.stats["wall_s"],
        "wall_s_per_hour": est.stats["wall_s"] * 3600.0 / max(arc.duration_s, 1.0),
    }
    return out


def main(case_dir: str | Path = ROOT / "cases" / "avion-2024-02-22-flare") -> dict:
    case = load_case(Path(case_dir) / "case.toml")
    arc = build_arc(case)
    truth = read_truth(case.folder / "truth.csv", epoch0=arc.epoch0)
    inertia = dyn.Inertia(case.inertia_kg_m2)
    # the tuned densities (docs/design/ekf.md) unless the case sets its own [ekf] table
    settings = TUNED_SETTINGS if "ekf" not in case.raw else case.settings["ekf"]
    k_true = float(case.truth.get("k", float("nan")))

    t0 = time.perf_counter()
    cal = calibrate_scale(arc)
    cal_wall = time.perf_counter() - t0
    calib = {"k": cal.k, "sigma_k": cal.sigma_k, "k_true": k_true, "k_rel_err": cal.k / k_true - 1.0,
             "k_err_in_sigma": (cal.k - k_true) / cal.sigma_k, "bias_nT": cal.bias_nT.tolist(),
             "sigma_bias_nT": cal.sigma_bias_nT.tolist(), "bias_true_mean_nT": truth.bias_nT.mean(0).tolist(),
             "outliers_dropped": cal.n_outliers, "wall_s": cal_wall}

    t0 = time.perf_counter()
    sd = search(arc, inertia, SeedSettings())
    seed_info = {"wall_s": time.perf_counter() - t0, "rms": sd.rms,
                 "att_err_deg": float(np.degrees(att.error_angle_rad(sd.x0[:4], truth.q[0])))}
    v = np.array([1.0, -2.0, 0.5])
    q_or = att.multiply(att.from_rotvec(np.radians(3.0) * v / np.linalg.norm(v)), truth.q[0])
    oracle = SimpleNamespace(x0=np.concatenate([q_or, truth.omega_body_rad_s[0] + np.radians(0.02)]),
                             m_body_Am2=np.zeros(3), c=cal.offsets, t0_s=float(arc.t_s[0]))
    runs = []
    for start, seed in (("de-seed", sd), ("blind", None), ("oracle-3deg", oracle)):
        for rts in (False, True):
            est = run_ekf(arc, inertia, settings, cal, seed=seed, rts=rts)
            runs.append({"start": start, **figures(est, truth, arc)})
    result = {"case": case.name, "readings": arc.n, "duration_s": arc.duration_s,
              "settings": {"sigma_torque_Nm": settings.sigma_torque_Nm,
                           "sigma_dipole_Am2": settings.sigma_dipole_Am2,
                           "sigma_bias_nT": settings.sigma_bias_nT, "max_step_s": settings.max_step_s},
              "calibration": calib, "seed": seed_info, "runs": runs,
              "targets": {"de_seed_converge_2deg_s": 60.0, "ekf_rms_deg": 1.0, "ekf_rts_rms_deg": 0.5,
                          "nees_in_95_band": 0.95}}

    def fmt(x, f="{:.2f}"):
        return "-" if x is None else f.format(x)

    print(f"{case.name}: {arc.n} readings, {arc.duration_s:.0f} s; noise densities {result['settings']}")
    print(f"calibration: k = {cal.k:.6f} +- {cal.sigma_k:.6f} (truth {k_true}), rel. error {calib['k_rel_err']:+.2e} "
          f"= {calib['k_err_in_sigma']:+.1f} sigma; {cal.n_outliers} readings dropped")
    print(f"DE seed: {seed_info['wall_s']:.1f} s, residual RMS {sd.rms:.2f}, attitude error at t0 "
          f"{seed_info['att_err_deg']:.1f} deg")
    print(f"{'start':12s} {'method':8s} {'t<5deg':>7s} {'t<2deg':>7s} {'RMS':>6s} {'max':>6s} {'NEES':>6s} "
          f"{'in95':>5s} {'NIS':>5s} {'s/h':>5s}  status")
    for r in runs:
        print(f"{r['start']:12s} {r['method']:8s} {fmt(r['converge_5deg_s'], '{:.0f}'):>7s} "
              f"{fmt(r['converge_2deg_s'], '{:.0f}'):>7s} {fmt(r['rms_after_deg']):>6s} {fmt(r['max_after_deg']):>6s} "
              f"{fmt(r['nees_mean_after'], '{:.1f}'):>6s} {fmt(r['nees_in_95_band']):>5s} {r['nis_mean']:5.2f} "
              f"{r['wall_s_per_hour']:5.2f}  {r['status']}")
    out = ROOT / "benchmarks" / "results"
    out.mkdir(parents=True, exist_ok=True)
    (out / "ekf.json").write_text(json.dumps(result, indent=2) + "\n")
    return result


if __name__ == "__main__":
    main(*sys.argv[1:])
