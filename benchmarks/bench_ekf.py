"""Benchmark the EKF and EKF+RTS on the shipped flare case and on varied simulated arcs, against the truth.

    .venv/bin/python benchmarks/bench_ekf.py                  # flare + the varied arcs (~5 min)
    .venv/bin/python benchmarks/bench_ekf.py --arcs flare     # one arc
    .venv/bin/python benchmarks/bench_ekf.py --smoother       # also the batch smoother on the same arcs (slow)
    .venv/bin/python benchmarks/bench_ekf.py --ablation       # also the flare spec one defect at a time
    .venv/bin/python benchmarks/bench_ekf.py --arcs flare --start-study   # the filter from the seed and the truth

For every arc: the attitude-independent calibration (k against the truth), the DE
seed of `smoother.seed.search` (its error at t0 and its wall time), and four EKF
configurations, each run once with the RTS pass so that the filter figures come
from the stored forward pass and the smoother figures from the smoothed one:

- ``published``: `smoother.ekf.TUNED_SETTINGS`, the published random-walk filter with
  no start bank (from the seed: the seed alone; blind: the identity, zero rate) --
  the state before the EKF part of issue 4;
- ``current``: `EkfSettings()` defaults (start bank: the seed and the blind roll
  hypotheses compete over the burn-in; dipole model ``auto``: walk and panels).

Figures per run (filter "ekf" and smoother "ekf-rts"): convergence times (first time
after which the attitude error stays below 5 deg and below 2 deg), the error at 60 s,
RMS after the 2-deg convergence and after 60 s and 300 s, the largest error after 60 s,
NEES mean and fraction inside the two-sided 95 % band of chi2(3) after 60 s, the
start and model the bank chose, wall time per hour of telemetry.  Prints a table;
writes benchmarks/results/ekf.json.  Targets (the issue, flare case): from the DE seed
below 2 deg within 60 s and <= 1 deg RMS after; EKF+RTS <= 0.5 deg RMS; NEES inside
its 95 % band.  The varied arcs are there so that no default is judged on the flare
case alone; their specs are `VARIED` below (the tool also runs on cases from other
simulators: none of these is special).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from scipy.stats import chi2

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from smoother import attitude as att  # noqa: E402
from smoother import dynamics as dyn  # noqa: E402
from smoother import ekf  # noqa: E402
from smoother.arc import Arc  # noqa: E402
from smoother.calibration import calibrate_scale  # noqa: E402
from smoother.case import load_case  # noqa: E402
from smoother.ekf import TUNED_SETTINGS, run_ekf, seed_prior  # noqa: E402
from smoother.pipeline import arc_from, build_arc  # noqa: E402
from smoother.seed import search  # noqa: E402
from smoother.settings import EkfSettings, SeedSettings, SmootherSettings  # noqa: E402
from smoother.simulator import PROXY_TLE, Spec, simulate  # noqa: E402
from smoother.telemetry import read_truth  # noqa: E402

NEES_BAND = tuple(chi2.ppf([0.025, 0.975], 3))
FLARE_DIR = ROOT / "cases" / "avion-2024-02-22-flare"


def other_orbit_tle(inc_deg: float = 51.6, mean_motion_rev_day: float = 15.5) -> tuple[str, str]:
    """A synthetic TLE at another inclination and height (~420 km), epoch of the proxy TLE."""
    from sgp4.api import WGS72, Satrec
    from sgp4.exporter import export_tle

    src = Satrec.twoline2rv(*PROXY_TLE)
    new = Satrec()
    new.sgp4init(WGS72, "i", src.satnum, src.jdsatepoch + src.jdsatepochF - 2433281.5, src.bstar, src.ndot,
                 src.nddot, 0.0008, np.radians(80.0), np.radians(inc_deg), np.radians(10.0),
                 mean_motion_rev_day * 2 * np.pi / 1440.0, np.radians(200.0))
    new.classification, new.intldesg, new.elnum, new.revnum = "U", src.intldesg, 999, 1000
    return tuple(export_tle(new))


_BASE = Spec().replace(run={"duration_s": 3600.0})
#: The varied arcs (1 h each): seeds, rates 0.3-3 deg/s, inertias, dipoles with and without panel
#: currents (cube faces, and two 45-deg wings the EKF's face model does not have), bias drift on/off
#: (sinusoids, Ornstein-Uhlenbeck), unmodelled field 0-40 nT, another orbit and season, gaps, outliers.
VARIED = {
    "rand-slow-a": lambda: _BASE.replace(
        run={"seed": 11, "duration_s": 3600.0}, initial={"random": True, "max_rate_deg_s": 3.0},
        dipole={"constant_Am2": (0.03, 0.01, -0.02), "variation_fraction": 0.3, "panel_Am2": 0.01},
        bias_drift={"amplitude_nT": 100.0}, field_error={"rms_nT": 20.0}),
    "slow-b": lambda: _BASE.replace(
        run={"seed": 12, "duration_s": 3600.0}, initial={"omega_deg_s": (0.3, -0.2, 0.3)},
        dipole={"panel_Am2": 0.005, "variation_fraction": 0.5}, bias_drift={"enabled": False},
        field_error={"rms_nT": 40.0}),
    "3u-fast-c": lambda: _BASE.replace(
        run={"seed": 13, "duration_s": 3600.0}, spacecraft={"inertia_kg_m2": (0.035, 0.033, 0.008)},
        initial={"q": (0.3, -0.5, 0.1, 0.8), "omega_deg_s": (1.0, 2.0, -1.8)},
        dipole={"constant_Am2": (0.01, 0.005, -0.01), "panel_Am2": 0.0, "variation_fraction": 0.2},
        disturbance={"sigma_Nm": 5e-9}, field_error={"enabled": False}, bias_drift={"amplitude_nT": 60.0}),
    "consistent-d": lambda: _BASE.replace(
        run={"seed": 14, "duration_s": 3600.0}, initial={"random": True, "max_rate_deg_s": 1.2},
        bias_drift={"enabled": False}, dipole={"variation_fraction": 0.0, "panel_Am2": 0.0},
        disturbance={"enabled": False}, field_error={"enabled": False}),
    "wings-e": lambda: _BASE.replace(
        run={"seed": 15, "duration_s": 3600.0}, initial={"random": True, "max_rate_deg_s": 2.0},
        dipole={"panel_normals_body": ((0.7071, 0.0, 0.7071), (-0.7071, 0.0, 0.7071)), "panel_Am2": 0.015,
                "variation_fraction": 0.3},
        bias_drift={"model": "ou", "amplitude_nT": 80.0}, field_error={"rms_nT": 30.0}),
    "iss-orbit-f": lambda: _BASE.replace(
        run={"seed": 16, "duration_s": 3600.0, "start": "2024-06-10T03:00:00Z"},
        orbit={"tle": other_orbit_tle(), "tle_note": "synthetic 51.6-deg, ~420-km orbit"},
        initial={"random": True, "max_rate_deg_s": 1.5}, spacecraft={"inertia_kg_m2": (0.2, 0.15, 0.06)},
        dipole={"constant_Am2": (-0.04, 0.02, 0.03), "variation_fraction": 0.4, "panel_Am2": 0.01},
        disturbance={"sigma_Nm": 4e-8},
        sensor={"gap_count": 3, "gap_length_s": 40.0, "outlier_fraction": 0.002, "outlier_sigma": 200.0}),
}
#: More arcs, not in the default run (``--arcs default-21,...``): the default spec over 1 h with a random
#: attitude and other run seeds, |w| up to 3, 1, 2, 0.6 deg/s (docs/design/ekf.md, convergence from the seed).
MORE = {f"default-{seed}": (lambda seed=seed, rate=rate: _BASE.replace(
    run={"seed": seed, "duration_s": 3600.0}, initial={"random": True, "max_rate_deg_s": rate}))
    for seed, rate in ((21, 3.0), (22, 1.0), (23, 2.0), (24, 0.6))}


class _Truth:
    """The truth of a simulation in the shape of `telemetry.Truth` (t_s, q, omega_body_rad_s, bias, dipole)."""

    def __init__(self, sim):
        self.t_s, self.q, self.omega_body_rad_s = sim.t_s, sim.q, sim.omega_body_rad_s
        self.bias_nT, self.dipole_Am2 = sim.bias_nT, sim.dipole_Am2


def arc_from_simulation(sim) -> Arc:
    """The Arc of a simulation, built as `pipeline.build_arc` builds a case's."""
    return arc_from(sim.tle, sim.epoch0, sim.t_s, sim.axis, sim.value, sim.case["measurement"]["sigma"])


def load_arc(name: str):
    """(arc, truth, inertia, k_true, description) of the flare case or of a varied spec."""
    if name == "flare":
        case = load_case(FLARE_DIR / "case.toml")
        arc = build_arc(case)
        return (arc, read_truth(case.folder / "truth.csv", epoch0=arc.epoch0), dyn.Inertia(case.inertia_kg_m2),
                float(case.truth["k"]), "shipped case cases/avion-2024-02-22-flare")
    spec = {**VARIED, **MORE}[name]()
    sim = simulate(spec)
    w = np.degrees(np.linalg.norm(sim.omega_body_rad_s, axis=1))
    desc = (f"seed {spec.run.seed}, |w| {w.min():.2f}-{w.max():.2f} deg/s, inertia {spec.spacecraft.inertia_kg_m2}, "
            f"panels {spec.dipole.panel_Am2} A m2, bias drift {spec.bias_drift.enabled} ({spec.bias_drift.model}), "
            f"field error {spec.field_error.rms_nT if spec.field_error.enabled else 0} nT")
    return arc_from_simulation(sim), _Truth(sim), dyn.Inertia(np.asarray(spec.spacecraft.inertia_kg_m2, float)), \
        spec.sensor.k, desc


def convergence_time_s(t_s: np.ndarray, err_deg: np.ndarray, threshold_deg: float) -> float | None:
    """First time after which the error stays below the threshold (None if it never does)."""
    above = np.flatnonzero(~(err_deg < threshold_deg))      # NaN counts as above
    if not len(above):
        return 0.0
    if above[-1] == len(t_s) - 1:
        return None
    return float(t_s[above[-1] + 1] - t_s[0])


def _rms(x: np.ndarray) -> float | None:
    return float(np.sqrt(np.mean(x ** 2))) if len(x) else None


def figures(q: np.ndarray, cov: np.ndarray, truth, t_s: np.ndarray) -> dict:
    """Error figures of attitudes q (N, 4) with covariances cov (N, 3, 3) against the truth."""
    finite = np.all(np.isfinite(q), axis=1)
    e = np.full((len(q), 3), np.nan)
    e[finite] = att.error_rotvec(q[finite], truth.q[finite])
    ang = np.degrees(np.linalg.norm(e, axis=1))
    ang[~finite] = 180.0
    nees = np.full(len(q), np.inf)
    ok = finite & np.all(np.isfinite(cov), axis=(1, 2))
    nees[ok] = np.einsum("ni,ni->n", e[ok], np.linalg.solve(cov[ok], e[ok][..., None])[..., 0])
    rel = t_s - t_s[0]
    t5, t2 = convergence_time_s(t_s, ang, 5.0), convergence_time_s(t_s, ang, 2.0)
    after2 = rel >= (t2 if t2 is not None else np.inf)
    a60, a300 = rel >= 60.0, rel >= 300.0
    return {
        "converge_5deg_s": t5, "converge_2deg_s": t2,
        "err_at_60s_deg": float(ang[np.searchsorted(rel, 60.0)]),
        "rms_after_2deg_deg": _rms(ang[after2]), "rms_after_60s_deg": _rms(ang[a60]),
        "rms_after_300s_deg": _rms(ang[a300]), "max_after_60s_deg": float(ang[a60].max()),
        "fraction_above_2deg_after_60s": float(np.mean(ang[a60] >= 2.0)),
        "nees_mean_after_60s": float(np.mean(nees[a60])) if np.all(np.isfinite(nees[a60])) else None,
        "nees_in_95_band_after_60s": float(np.mean((nees[a60] >= NEES_BAND[0]) & (nees[a60] <= NEES_BAND[1]))),
        "sigma_att_median_deg": float(np.degrees(np.nanmedian(np.sqrt(np.trace(cov, axis1=1, axis2=2))))),
    }


def run_config(arc, truth, inertia, settings, cal, seed) -> dict:
    """One EKF+RTS run: filter figures from its forward pass, smoother figures from the smoothed result."""
    est = run_ekf(arc, inertia, settings, cal, seed=seed, rts=True)
    h = est.history
    hours = max(arc.duration_s, 1.0) / 3600.0
    s = est.stats
    common = {"picked_start": s["start"], "model": s["model"], "status": est.status,
              "nis_mean": s["nis_mean"], "start_log_likelihood": s["start_log_likelihood"],
              "model_log_likelihood": s["model_log_likelihood"]}
    ekf = {**figures(att.continuous_sign(h.x_filt[:, :4]), h.P_filt[:, :3, :3], truth, arc.t_s),
           "wall_s_per_hour": s["wall_filter_s"] / hours, "wall_start_s": s["wall_start_s"], **common}
    rts = {**figures(est.q, est.cov_att_rad2, truth, arc.t_s), "wall_s_per_hour": s["wall_s"] / hours, **common}
    return {"ekf": ekf, "ekf-rts": rts}


def run_smoother(arc, truth, inertia) -> dict:
    from smoother.smoother import smooth

    t0 = time.perf_counter()
    est = smooth(arc, inertia, SmootherSettings(), SeedSettings())
    wall = time.perf_counter() - t0
    return {**figures(est.q, est.cov_att_rad2, truth, arc.t_s), "status": est.status,
            "wall_s_per_hour": wall * 3600.0 / max(arc.duration_s, 1.0)}


CONFIGS = {"published": TUNED_SETTINGS, "current": EkfSettings()}


def bench_arc(name: str, with_smoother: bool = False) -> dict:
    arc, truth, inertia, k_true, desc = load_arc(name)
    t0 = time.perf_counter()
    cal = calibrate_scale(arc)
    calib = {"k": cal.k, "sigma_k": cal.sigma_k, "k_true": k_true, "k_rel_err": cal.k / k_true - 1.0,
             "k_err_in_sigma": (cal.k - k_true) / cal.sigma_k, "outliers_dropped": cal.n_outliers,
             "wall_s": time.perf_counter() - t0}
    t0 = time.perf_counter()
    sd = search(arc, inertia, SeedSettings())
    seed_info = {"wall_s": time.perf_counter() - t0, "rms": sd.rms,
                 "att_err_t0_deg": float(np.degrees(att.error_angle_rad(sd.x0[:4], truth.q[0])))}
    # how much the seed's own fit knows (`ekf.seed_prior`): its largest attitude sigma and its NEES at t0
    sp = seed_prior(sd, arc, inertia, cal.k, arc.sigma or 1.0)
    e0 = att.error_rotvec(sd.x0[:4], truth.q[0])
    seed_info.update({"fit_sigma_att_max_deg": float(np.degrees(np.sqrt(np.linalg.eigvalsh(sp.P0[:3, :3])[-1]))),
                      "fit_nees_att_t0": float(e0 @ np.linalg.solve(sp.P0[:3, :3], e0)),
                      "fit_residual_correlation_readings": sp.correlation_readings})
    runs = []
    for config, settings in CONFIGS.items():
        for start, seed in (("de-seed", sd), ("blind", None)):
            r = run_config(arc, truth, inertia, settings, cal, seed)
            for method in ("ekf", "ekf-rts"):
                runs.append({"config": config, "start": start, "method": method, **r[method]})
    out = {"arc": name, "description": desc, "readings": arc.n, "duration_s": arc.duration_s,
           "calibration": calib, "seed": seed_info, "runs": runs}
    if with_smoother:
        out["smoother"] = run_smoother(arc, truth, inertia)
    return out


def ablation() -> list[dict]:
    """The flare spec with one defect at a time, the published filter from a 3-deg start: what limits it."""
    from smoother.simulator import load_spec

    flare = load_spec(FLARE_DIR / "spec.toml").replace(flare={"enabled": False})
    off = dict(bias_drift={"enabled": False}, dipole={"enabled": True, "variation_fraction": 0.0, "panel_Am2": 0.0},
               disturbance={"enabled": False}, field_error={"enabled": False})
    variants = {
        "constant dipole only": flare.replace(**off),
        "+ field error 30 nT": flare.replace(**{**off, "field_error": {"enabled": True}}),
        "+ bias drift": flare.replace(**{**off, "bias_drift": {"enabled": True}}),
        "+ slow dipole variation": flare.replace(**{**off, "dipole": {"enabled": True, "variation_fraction": 0.5,
                                                                      "panel_Am2": 0.0}}),
        "+ panel dipoles": flare.replace(**{**off, "dipole": {"enabled": True, "variation_fraction": 0.0,
                                                              "panel_Am2": 0.01}}),
        "+ disturbance torque": flare.replace(**{**off, "disturbance": {"enabled": True}}),
        "all (the flare case)": flare,
    }
    from types import SimpleNamespace

    out = []
    for label, spec in variants.items():
        sim = simulate(spec)
        arc, truth = arc_from_simulation(sim), _Truth(sim)
        v = np.array([1.0, -2.0, 0.5])
        q0 = att.multiply(att.from_rotvec(np.radians(3.0) * v / np.linalg.norm(v)), sim.q[0])
        start = SimpleNamespace(x0=np.concatenate([q0, sim.omega_body_rad_s[0] + np.radians(0.02)]),
                                m_body_Am2=np.zeros(3), c=spec.sensor.k * (sim.bias_nT[0] + 100.0), t0_s=0.0)
        row = {"variant": label}
        for config, settings in (("published", TUNED_SETTINGS),
                                 ("panels", EkfSettings(start_bank="off", dipole_model="panels"))):
            est = run_ekf(arc, dyn.Inertia(np.asarray(spec.spacecraft.inertia_kg_m2, float)), settings,
                          spec.sensor.k, seed=start)
            f = figures(est.q, est.cov_att_rad2, truth, arc.t_s)
            row[config] = {k: f[k] for k in ("converge_2deg_s", "rms_after_300s_deg", "nees_in_95_band_after_60s")}
        out.append(row)
        p, q = row["published"], row["panels"]
        print(f"{label:26s} published: t<2 {_fmt(p['converge_2deg_s'], '{:.0f}'):>5s} s, RMS>300 s "
              f"{p['rms_after_300s_deg']:.2f}, in95 {p['nees_in_95_band_after_60s']:.2f} | panels: t<2 "
              f"{_fmt(q['converge_2deg_s'], '{:.0f}'):>5s} s, RMS>300 s {q['rms_after_300s_deg']:.2f}, "
              f"in95 {q['nees_in_95_band_after_60s']:.2f}", flush=True)
    return out


def start_study(name: str = "flare", lags_s=(60.0, 120.0)) -> dict:
    """Is an arc's filter limited by its start?  The same filter from the DE seed and from the truth.

    Starts: the DE seed (`ekf.seed_hypothesis`), the truth at the first reading with the seed's
    covariance `ekf.SEED_SIGMA`, and the truth with a ten times smaller sigma; each model of
    `ekf.AUTO_MODELS` run over the whole arc.  Per run: the 2-deg convergence time, the largest
    error after 60 s, when, and there the error about the body-frame field direction (the
    roll the single-axis readings see only through the dynamics) against its 1-sigma.  Then
    a fixed-lag check of the panels filter from the seed: at every reading after 60 s, the RTS
    estimate from the readings up to t + lag.
    """
    arc, truth, inertia, _, _ = load_arc(name)
    cal = calibrate_scale(arc)
    sd = search(arc, inertia, SeedSettings())
    grid = ekf.step_grid(arc, EkfSettings().max_step_s)
    seed_h = ekf.seed_hypothesis(sd, arc, inertia, cal.k)
    x_true = np.concatenate([truth.q[0], truth.omega_body_rad_s[0], truth.dipole_Am2[0], truth.bias_nT[0]])
    starts = {"DE seed": (seed_h.x0, seed_h.P0), "truth": (x_true, seed_h.P0),
              "truth, sigma / 10": (x_true, seed_h.P0 / 100.0)}
    rel = arc.t_s - arc.t_s[0]
    b_body = np.asarray(att.rotate(truth.q, arc.b_gcrf_nT))
    u = b_body / np.linalg.norm(b_body, axis=1, keepdims=True)
    out = {"runs": [], "fixed_lag": []}
    panels_from_seed = None
    for label, (x0, P0) in starts.items():
        for kind in ekf.AUTO_MODELS:
            model = ekf.filter_model(EkfSettings(), kind)
            xe, Pe = model.extend(x0, P0)
            hist = ekf.filter_forward(arc, inertia, model, cal.k, xe, Pe, arc.sigma or 1.0, grid)
            if label == "DE seed" and kind == "panels":
                panels_from_seed = hist
            e = att.error_rotvec(att.continuous_sign(hist.x_filt[:, :4]), truth.q)
            ang = np.degrees(np.linalg.norm(e, axis=1))
            i = int(np.argmax(np.where(rel >= 60.0, ang, -1.0)))
            row = {"start": label, "model": kind, "converge_2deg_s": convergence_time_s(arc.t_s, ang, 2.0),
                   "max_after_60s_deg": float(ang[i]), "at_s": float(rel[i]),
                   "along_field_deg": float(np.degrees(e[i] @ u[i])),
                   "along_field_sigma_deg": float(np.degrees(np.sqrt(u[i] @ hist.P_filt[i, :3, :3] @ u[i])))}
            out["runs"].append(row)
            print(f"{name} {label:18s} {kind:7s} t<2 {_fmt(row['converge_2deg_s'], '{:.0f}'):>5s} s, max after 60 s "
                  f"{row['max_after_60s_deg']:.2f} deg at {row['at_s']:.0f} s, about the field "
                  f"{row['along_field_deg']:+.2f} deg (sigma {row['along_field_sigma_deg']:.2f})", flush=True)
    h = panels_from_seed
    fields = ekf.FilterHistory.__dataclass_fields__
    for lag in lags_s:
        rows = np.flatnonzero((rel >= 60.0) & (rel <= rel[-1] - lag))
        err = np.empty(len(rows))
        for j, i in enumerate(rows):
            hi = min(int(np.searchsorted(rel, rel[i] + lag, side="right")), arc.n)
            xs, _ = ekf.rts_smooth(ekf.FilterHistory(**{f: getattr(h, f)[i:hi] for f in fields}))
            err[j] = np.degrees(att.error_angle_rad(xs[0, :4], truth.q[i]))
        row = {"lag_s": lag, "max_deg": float(err.max()), "at_s": float(rel[rows[np.argmax(err)]]),
               "rms_deg": float(np.sqrt(np.mean(err ** 2))),
               "converge_2deg_s": convergence_time_s(arc.t_s[rows], err, 2.0),
               "readings_above_2deg": int(np.sum(err >= 2.0)), "readings": int(len(rows))}
        out["fixed_lag"].append(row)
        print(f"{name} fixed lag {lag:.0f} s (panels, from the seed; 60 s to the end minus the lag): max "
              f"{row['max_deg']:.2f} deg at {row['at_s']:.0f} s, RMS {row['rms_deg']:.2f}, "
              f"{row['readings_above_2deg']} of {row['readings']} readings >= 2 deg", flush=True)
    return out


def _fmt(x, f="{:.2f}"):
    return "-" if x is None else f.format(x)


def print_table(results: list[dict]) -> None:
    print(f"{'arc':13s} {'config':9s} {'start':7s} {'method':7s} {'picked':>13s} {'t<5':>5s} {'t<2':>5s} "
          f"{'e60':>5s} {'RMS>60':>6s} {'max>60':>6s} {'RMS>t2':>6s} {'NEES':>6s} {'in95':>5s} {'s/h':>5s}")
    for res in results:
        for r in res["runs"]:
            print(f"{res['arc']:13s} {r['config']:9s} {r['start'][:7]:7s} {r['method']:7s} "
                  f"{r['picked_start'][:6] + '/' + r['model'][:6]:>13s} {_fmt(r['converge_5deg_s'], '{:.0f}'):>5s} "
                  f"{_fmt(r['converge_2deg_s'], '{:.0f}'):>5s} {r['err_at_60s_deg']:5.1f} "
                  f"{_fmt(r['rms_after_60s_deg']):>6s} {r['max_after_60s_deg']:6.1f} "
                  f"{_fmt(r['rms_after_2deg_deg']):>6s} {_fmt(r['nees_mean_after_60s'], '{:.1f}'):>6s} "
                  f"{r['nees_in_95_band_after_60s']:5.2f} {r['wall_s_per_hour']:5.1f}")
        if "smoother" in res:
            s = res["smoother"]
            print(f"{res['arc']:13s} {'smoother':9s} {'de-seed':7s} {'batch':7s} {s['status'][:13]:>13s} "
                  f"{_fmt(s['converge_5deg_s'], '{:.0f}'):>5s} {_fmt(s['converge_2deg_s'], '{:.0f}'):>5s} "
                  f"{s['err_at_60s_deg']:5.1f} {_fmt(s['rms_after_60s_deg']):>6s} {s['max_after_60s_deg']:6.1f} "
                  f"{_fmt(s['rms_after_2deg_deg']):>6s} {_fmt(s['nees_mean_after_60s'], '{:.1f}'):>6s} "
                  f"{s['nees_in_95_band_after_60s']:5.2f} {s['wall_s_per_hour']:5.1f}")
        c, sd = res["calibration"], res["seed"]
        print(f"{'':13s} calibration k {c['k']:.6f} ({c['k_err_in_sigma']:+.1f} sigma); DE seed {sd['wall_s']:.0f} s, "
              f"{sd['att_err_t0_deg']:.1f} deg off at t0 (its fit: sigma up to {sd['fit_sigma_att_max_deg']:.1f} deg, "
              f"NEES {sd['fit_nees_att_t0']:.1f})  [{res['description']}]")


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--arcs", default="flare," + ",".join(VARIED), help="comma-separated arc names")
    ap.add_argument("--smoother", action="store_true", help="also run the batch smoother on every arc (slow)")
    ap.add_argument("--ablation", action="store_true", help="also the one-defect-at-a-time study of the flare spec")
    ap.add_argument("--start-study", action="store_true",
                    help="also each arc's filter from the DE seed and from the truth (is the start the limit?)")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "ekf.json"))
    args = ap.parse_args(argv)
    abl = ablation() if args.ablation else None
    study = {n: start_study(n) for n in args.arcs.split(",")} if args.start_study else None
    results = []
    for name in args.arcs.split(","):
        results.append(bench_arc(name, args.smoother))
        print(f"{name}: done", file=sys.stderr, flush=True)
    print_table(results)
    doc = {"targets": {"flare_de_seed_converge_2deg_s": 60.0, "flare_ekf_rms_after_deg": 1.0,
                       "flare_ekf_rts_rms_deg": 0.5, "nees_in_95_band": 0.95},
           "nees_band": list(NEES_BAND), "configs": {k: {f: getattr(v, f) for f in v.__dataclass_fields__}
                                                      for k, v in CONFIGS.items()},
           "arcs": results}
    if abl is not None:
        doc["ablation"] = abl
    if study is not None:
        doc["start_study"] = study
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(doc, indent=1, default=float) + "\n")
    return doc


if __name__ == "__main__":
    from smoother.pipeline import blas_limited

    with blas_limited():              # as `smoother.pipeline.estimate` runs the methods
        main()
