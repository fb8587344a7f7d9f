"""Sweeps: the sweep file's checks, deterministic expansion and keys, the estimator-side errors, the
streamed table with resume, a real Dask LocalCluster run, and the report page."""

from __future__ import annotations

import math
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from smoother import cli, sweep
from smoother.errors import SettingsError
from smoother.sweep import (
    PARAMETERS,
    VOLATILE_COLUMNS,
    ResultsTable,
    bias_drift_amplitude_nT,
    load_sweep,
    perturbed_inertia,
    shift_along_track,
    tasks,
    tle_along_track_error_km,
)

ROOT = Path(__file__).resolve().parents[1]
FLARE_SPEC = ROOT / "cases" / "avion-2024-02-22-flare" / "spec.toml"

# Two-minute arcs and a blind EKF (no DE seed search): a run costs a fraction of a second once the
# EKF's CasADi functions are built, so the mechanics are tested, not the estimator.
FAST = """name = "fast"
base = "spec.toml"
seed = 3
methods = ["ekf"]

[fixed]
arc_length_s = 120.0
flare.enabled = false
ekf.init = "blind"

[grid]
noise_sigma = [1.0, 2.0]
"""


def write_sweep(tmp_path: Path, text: str = FAST, name: str = "sweep.toml") -> Path:
    shutil.copy(FLARE_SPEC, tmp_path / "spec.toml")
    p = tmp_path / name
    p.write_text(text)
    return p


def comparable(path: Path) -> list[dict]:
    """The rows of a results table without the columns that differ between two runs of the same inputs."""
    return [{k: v for k, v in r.items() if k not in VOLATILE_COLUMNS} for r in ResultsTable.read(path)]


# --------------------------------------------------------------------------- the sweep file

@pytest.mark.parametrize("change, line, expected", [
    (("seed = 3", "sed = 3"), 3, "unknown key 'sed' at the top level; did you mean 'seed'?"),
    (("noise_sigma =", "noise ="), 12, "unknown parameter 'noise' in [grid]; did you mean 'noise_sigma'?"),
    (("noise_sigma =", "sensor.noise_sigmaa ="), 12,
     "unknown parameter 'sensor.noise_sigmaa' in [grid]; did you mean 'sensor.noise_sigma'?"),
    (('methods = ["ekf"]', 'methods = ["ekf_rts"]'), 4, "unknown method 'ekf_rts'"),
    (("arc_length_s = 120.0", 'arc_length_s = "120 s"'), 7,
     "'arc_length_s' in [fixed] takes a plain number: the unit is in the key name (s)"),
    (("noise_sigma = [1.0, 2.0]", "noise_sigma = 1.0"), 12, "'noise_sigma' in [grid]: expected a non-empty list"),
    (("noise_sigma = [1.0, 2.0]", "noise_sigma = [1.0, -2.0]"), 12, "expected a value >= 0, got -2.0"),
    (("noise_sigma = [1.0, 2.0]", "run.seed = [1, 2]"), 12, "unknown parameter 'run.seed' in [grid]; the sweep sets"),
    (("noise_sigma = [1.0, 2.0]", "arc_length_s = [60.0]"), 12, "'arc_length_s' is in both [fixed] and [grid]"),
    (("noise_sigma = [1.0, 2.0]", "sensor.noise_sigma = [1.0]\n[monte_carlo]\nn = 2\nnoise_sigma = "
      "{uniform = [0, 1]}"), 15, "'noise_sigma' and 'sensor.noise_sigma' both set sensor.noise_sigma"),
    (("noise_sigma = [1.0, 2.0]", "sampling = [\"all-axis\"]"), 12, "did you mean 'all-axes'?"),
    (("[grid]\nnoise_sigma = [1.0, 2.0]", "[monte_carlo]\nnoise_sigma = {uniform = [0.5, 2.0]}"), 11,
     "missing required key 'n' in [monte_carlo]"),
    (("[grid]\nnoise_sigma = [1.0, 2.0]", "[monte_carlo]\nn = 4\nnoise_sigma = {uniforme = [0.5, 2.0]}"), 13,
     "unknown distribution 'uniforme', expected one of uniform, loguniform, normal, integers, choice; did you "
     "mean 'uniform'?"),
    (("[grid]\nnoise_sigma = [1.0, 2.0]", "[monte_carlo]\nn = 4\nattitude = \"uniform-sphere\""), 13,
     "'attitude' in [monte_carlo]: expected a distribution"),
    (("[grid]\nnoise_sigma = [1.0, 2.0]", "[grid]\nattitude = [\"uniform-so3\"]"), 12,
     "\"uniform-so3\" is a distribution: put it in [monte_carlo]"),
    (('base = "spec.toml"', 'base = "nope.toml"'), 2, "'base': spec file 'nope.toml' not found"),
])
def test_a_mistake_in_a_sweep_file_is_one_line_naming_file_line_and_problem(tmp_path, capsys, change, line,
                                                                           expected):
    p = write_sweep(tmp_path, FAST.replace(*change))
    assert cli.main(["sweep", str(p), "--workers", "0"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert err.startswith(f"smoother: error: {p}:{line}: "), err
    assert expected in err


def test_a_monte_carlo_draw_outside_the_parameter_range_is_a_load_error(tmp_path):
    p = write_sweep(tmp_path, FAST.replace("[grid]\nnoise_sigma = [1.0, 2.0]",
                                           "[monte_carlo]\nn = 40\nnoise_sigma = {normal = [0.1, 1.0]}"))
    with pytest.raises(SettingsError, match=r"expected a value >= 0.*\(draw \d+ of normal \[0.1, 1.0\]\)"):
        tasks(load_sweep(p))


# --------------------------------------------------------------------------- expansion and keys

GRID = FAST.replace('methods = ["ekf"]', 'methods = ["ekf", "ekf-rts"]\nseeds = 2').replace(
    "[grid]\nnoise_sigma = [1.0, 2.0]",
    "[grid]\nnoise_sigma = [1.0, 2.0]\nsampling = [\"round-robin\", \"all-axes\"]\n"
    "[monte_carlo]\nn = 3\nrate_deg_s = {uniform = [0.0, 3.0]}\nrate_axis = \"uniform-sphere\"\n"
    "attitude = \"uniform-so3\"")


def test_the_runs_come_in_the_sweep_order_with_common_random_numbers(tmp_path):
    s = load_sweep(write_sweep(tmp_path, GRID))
    ts = tasks(s)
    assert s.n_runs == len(ts) == 2 * 2 * 3 * 2 * 2
    assert [t.index for t in ts] == list(range(len(ts)))
    # first grid key slowest, then the second, then draw, replicate, method
    assert [t.values[0][1] for t in ts[:24]] == [1.0] * 24 and ts[24].values[0][1] == 2.0
    assert [t.method for t in ts[:4]] == ["ekf", "ekf-rts", "ekf", "ekf-rts"]
    # one true arc per (draw, replicate), shared by every grid value and method; distinct otherwise
    by_arc = {}
    for t in ts:
        by_arc.setdefault((t.draw, t.replicate), set()).add(t.sim_seed)
    assert all(len(v) == 1 for v in by_arc.values())
    assert len({next(iter(v)) for v in by_arc.values()}) == 6
    assert len({t.key for t in ts}) == len(ts)
    drawn = ts[0].spec.initial
    assert not drawn.random and math.isclose(np.linalg.norm(drawn.q), 1.0)
    rate = dict(ts[0].values)["rate_deg_s"]
    assert 0.0 <= rate <= 3.0 and math.isclose(np.linalg.norm(drawn.omega_deg_s), rate)


def test_keys_and_draws_depend_on_the_inputs_only(tmp_path):
    a = tasks(load_sweep(write_sweep(tmp_path, GRID)))
    other = tmp_path / "elsewhere"
    other.mkdir()
    b = tasks(load_sweep(write_sweep(other, GRID, name="renamed.toml")))
    assert [t.key for t in a] == [t.key for t in b]
    # another Monte Carlo parameter leaves the draws of the others alone
    c = tasks(load_sweep(write_sweep(tmp_path, GRID.replace('attitude = "uniform-so3"',
                                                             'attitude = "uniform-so3"\n'
                                                             'noise_sigma = {uniform = [0.5, 1.5]}')
                                     .replace("noise_sigma = [1.0, 2.0]\n", ""))))
    rates_a = [dict(t.values)["rate_deg_s"] for t in a if t.point == 0]
    rates_c = [dict(t.values)["rate_deg_s"] for t in c if t.point == 0]
    assert rates_a == rates_c
    # another sweep seed: other arcs
    d = tasks(load_sweep(write_sweep(tmp_path, GRID.replace("seed = 3", "seed = 4"))))
    assert a[0].sim_seed != d[0].sim_seed and a[0].key != d[0].key


def test_named_parameters_set_what_they_document(tmp_path):
    text = FAST.replace("[grid]\nnoise_sigma = [1.0, 2.0]", """[grid]
noise_sigma = [2.5]
dipole_magnitude_Am2 = [0.05]
dipole_variation_fraction = [0.1]
bias_drift_rate_nT_per_s = [0.2]
field_error_nT = [0.0]
sampling = ["all-axes"]
rate_deg_s = [2.0]
shooting_interval_s = [10.0]
window_length_s = [1800.0]
de_budget = [4800]
inertia_error_percent = [5.0]
tle_age_days = [3.0]
""")
    (t,) = tasks(load_sweep(write_sweep(tmp_path, text)))
    spec = t.spec
    assert spec.sensor.noise_sigma == 2.5 and spec.sensor.sampling == "all-axes" and spec.run.duration_s == 120.0
    assert math.isclose(np.linalg.norm(spec.dipole.constant_Am2), 0.05)
    base_m0 = np.array([0.015, -0.01, 0.02])
    assert np.allclose(np.asarray(spec.dipole.constant_Am2) / 0.05, base_m0 / np.linalg.norm(base_m0))
    assert spec.dipole.variation_fraction == 0.1
    assert math.isclose(spec.bias_drift.amplitude_nT, bias_drift_amplitude_nT(0.2, 600.0, 3600.0))
    assert not spec.field_error.enabled
    base_w = np.array([0.12, -0.08, 1.5])
    assert np.allclose(spec.initial.omega_deg_s, 2.0 * base_w / np.linalg.norm(base_w))
    assert t.settings == {"ekf": {"init": "blind"}, "smoother": {"shooting_interval_s": 10.0},
                          "windows": {"length_s": 1800.0}, "seed": {"generations": 20}}
    moments = np.diag(np.asarray(t.inertia_est_kg_m2))
    assert np.allclose(np.abs(moments / [0.119, 0.084, 0.050] - 1.0), 0.05)
    assert math.isclose(abs(t.along_track_km), 1.0 + 2.0 * 3.0)


# --------------------------------------------------------------------------- estimator-side errors

def test_the_inertia_error_is_the_percentage_on_every_moment_with_mixed_signs():
    j = np.array([0.119, 0.084, 0.050])   # near the triangle limit: 0.119 vs 0.134
    patterns = set()
    for seed in range(24):
        est = perturbed_inertia(j, 10.0, np.random.default_rng(seed))
        rel = np.diag(est) / j - 1.0
        assert np.allclose(np.abs(rel), 0.10) and len(set(np.sign(rel))) == 2
        lo, mid, hi = np.sort(np.diag(est))
        assert hi <= lo + mid  # a rigid body
        patterns.add(tuple(np.sign(rel)))
    # +10 % on the largest and -10 % on the middle moment is no rigid body (0.1309 > 0.0756 + 0.055)
    assert patterns == {(1.0, 1.0, -1.0), (-1.0, 1.0, 1.0), (-1.0, 1.0, -1.0), (-1.0, -1.0, 1.0)}


def test_an_old_tle_puts_the_satellite_off_along_its_track():
    from smoother.orbit import parse_tle, propagate_teme

    l1, l2 = _flare_tle()
    km = tle_along_track_error_km(4.0, -1.0)
    assert km == -9.0
    s1, s2 = shift_along_track(l1, l2, km)
    a, b = parse_tle(l1, l2), parse_tle(s1, s2)
    assert a.epoch_utc == b.epoch_utc and s1 == l1[:68] + s1[68]  # line 1 unchanged but for its checksum
    t = np.array([a.epoch_utc + np.timedelta64(3600, "s")], dtype="datetime64[ns]")
    (r0, v0), (r1, _) = propagate_teme(a, t), propagate_teme(b, t)
    d = (r1 - r0)[0]
    ten_metres = 0.01
    assert abs(np.linalg.norm(d) - 9.0) < 0.03 * 9.0 + ten_metres
    assert np.dot(d, v0[0]) / (np.linalg.norm(d) * np.linalg.norm(v0[0])) < -0.99  # behind: along -v


def _flare_tle() -> tuple[str, str]:
    import tomllib

    case = tomllib.loads((FLARE_SPEC.parent / "case.toml").read_text())
    return tuple(case["orbit"]["tle"])


def test_the_bias_drift_amplitude_gives_the_asked_rms_rate():
    rng = np.random.default_rng(5)
    amp = bias_drift_amplitude_nT(0.3, 600.0, 3600.0)
    periods = np.exp(rng.uniform(np.log(600.0), np.log(3600.0), 200_000))
    rms_rate = amp * 2 * np.pi * np.sqrt(np.mean(periods ** -2.0))
    assert abs(rms_rate / 0.3 - 1.0) < 0.01
    assert math.isclose(bias_drift_amplitude_nT(1.0, 600.0, 600.0), 600.0 / (2 * np.pi))


# --------------------------------------------------------------------------- running, resuming, failing

def test_an_interrupted_sweep_run_again_gives_the_uninterrupted_table(tmp_path, monkeypatch):
    text = FAST.replace("[grid]\nnoise_sigma = [1.0, 2.0]",
                        "[grid]\nnoise_sigma = [1.0, 2.0, 4.0]\nsensor.gap_spans_s = [[], [[0.0, 200.0]]]")
    p = write_sweep(tmp_path, text)
    full = sweep.run_sweep(p, out_dir=tmp_path / "full", workers=0, progress=False, report=False)
    rows = ResultsTable.read(full / "results.csv")
    assert len(rows) == 6
    assert [r["noise_sigma"] for r in rows] == ["1.0", "1.0", "2.0", "2.0", "4.0", "4.0"]
    failed = [r for r in rows if r["outcome"] == "error"]   # a gap over the whole arc: no readings
    assert len(failed) == 3 and all("no readings" in r["error"] for r in failed)
    assert all(r["outcome"] in ("ok", "rejected") and r["att_rms_deg"] for r in rows if r not in failed)

    # the state a kill leaves: some rows in completion order, the last one cut short
    part = tmp_path / "part"
    part.mkdir()
    lines = (full / "results.csv").read_text().splitlines(keepends=True)
    (part / "results.csv").write_text(lines[0] + lines[4] + lines[2] + lines[3][: len(lines[3]) // 2])
    calls = []
    real = sweep.run_task
    monkeypatch.setattr(sweep, "run_task", lambda task: calls.append(task.key) or real(task))
    again = sweep.run_sweep(p, out_dir=part, workers=0, progress=False, report=False)
    assert len(calls) == 4  # the two complete rows were not run again
    assert comparable(again / "results.csv") == comparable(full / "results.csv")


def test_rows_of_runs_no_longer_in_the_sweep_move_to_stale_csv(tmp_path):
    p = write_sweep(tmp_path)
    out = sweep.run_sweep(p, out_dir=tmp_path / "o", workers=0, progress=False, report=False)
    p.write_text(FAST.replace("noise_sigma = [1.0, 2.0]", "noise_sigma = [1.0]"))
    sweep.run_sweep(p, out_dir=out, workers=0, progress=False, report=False)
    assert [r["noise_sigma"] for r in ResultsTable.read(out / "results.csv")] == ["1.0"]
    assert [r["noise_sigma"] for r in ResultsTable.read(out / "stale.csv")] == ["2.0"]


def test_a_sweep_on_a_dask_cluster_streams_its_rows_and_writes_the_page(tmp_path):
    from distributed import LocalCluster

    p = write_sweep(tmp_path)
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=":0") as cluster:
        out = sweep.run_sweep(p, out_dir=tmp_path / "out", scheduler=cluster.scheduler_address, progress=False)
    rows = ResultsTable.read(out / "results.csv")
    assert [r["noise_sigma"] for r in rows] == ["1.0", "2.0"]
    assert all(r["outcome"] in ("ok", "rejected") and r["status"] and float(r["wall_s"]) > 0 for r in rows)
    assert all(0.0 <= float(r["weak_fraction"]) <= 1.0 for r in rows)      # the verdict of every method
    assert rows[0]["sim_seed"] == rows[1]["sim_seed"]
    for name in ("summary.csv", "sweep.html", "sweep.json", "sweep.toml", "fig_param_noise_sigma.png",
                 "fig_convergence.png", "fig_consistency.png", "fig_max_error_cdf.png"):
        assert (out / name).is_file(), name
    summary = ResultsTable.read(out / "summary.csv")
    assert [(s["point"], s["method"], s["runs"]) for s in summary] == [("0", "ekf", "1"), ("1", "ekf", "1")]


def test_smoother_report_makes_the_sweep_page_from_a_folder_or_the_sweep_file(tmp_path, capsys):
    p = write_sweep(tmp_path)
    out = sweep.run_sweep(p, out_dir=tmp_path / "o", workers=0, progress=False, report=False)
    assert not (out / "sweep.html").exists()
    assert cli.main(["report", str(out)]) == 0
    assert (out / "sweep.html").is_file() and "wrote" in capsys.readouterr().out
    page = tmp_path / "page"
    assert cli.main(["report", str(p), "--out", str(page)]) == 2   # the default folder holds no results
    assert "not a sweep's output folder" in capsys.readouterr().err
    assert cli.main(["report", str(p), "--out", str(out)]) == 0
    html = (out / "sweep.html").read_text()
    assert "Per point and method" in html and "data:image/png;base64," in html


@pytest.mark.slow
def test_a_killed_sweep_process_run_again_gives_the_uninterrupted_table(tmp_path):
    text = FAST.replace("noise_sigma = [1.0, 2.0]", "noise_sigma = [1.0, 2.0, 3.0, 4.0, 5.0]")
    p = write_sweep(tmp_path, text)
    cmd = [sys.executable, "-m", "smoother", "sweep", str(p), "--workers", "0", "--out"]
    subprocess.run(cmd + [str(tmp_path / "full")], check=True, capture_output=True, timeout=600)
    proc = subprocess.Popen(cmd + [str(tmp_path / "killed")], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    table = tmp_path / "killed" / "results.csv"
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and len(ResultsTable.read(table)) < 2:
        time.sleep(0.2)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert 2 <= len(ResultsTable.read(table)) < 5
    subprocess.run(cmd + [str(tmp_path / "killed")], check=True, capture_output=True, timeout=600)
    assert comparable(table) == comparable(tmp_path / "full" / "results.csv")


@pytest.mark.slow
def test_sigterm_stops_a_dask_sweep_like_ctrl_c_and_keeps_its_rows(tmp_path):
    p = write_sweep(tmp_path, FAST.replace("noise_sigma = [1.0, 2.0]", "noise_sigma = [1.0, 2.0, 3.0, 4.0, 5.0]"))
    table = tmp_path / "o" / "results.csv"
    proc = subprocess.Popen([sys.executable, "-m", "smoother", "sweep", str(p), "--workers", "1", "--out",
                             str(tmp_path / "o")], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and not ResultsTable.read(table):
        time.sleep(0.2)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130 and err.rstrip().endswith("smoother: interrupted")
    assert 1 <= len(ResultsTable.read(table)) < 5


# --------------------------------------------------------------------------- shipped sweeps and docs

def test_the_shipped_sweeps_load_with_the_sizes_the_docs_give():
    flare = load_sweep(ROOT / "cases" / "sweeps" / "flare-sensitivity.toml")
    assert set(flare.swept) == {"noise_sigma", "arc_length_s", "dipole_variation_fraction"}
    assert set(flare.methods) == {"smoother", "ekf", "ekf-rts"}
    assert dict(flare.grid)["arc_length_s"] == (600.0, 1800.0)
    mc = load_sweep(ROOT / "cases" / "sweeps" / "global-convergence.toml")
    assert mc.draws == 50 and mc.methods == ("smoother",) and dict(mc.fixed)["arc_length_s"] == 3600.0
    assert {d.kind for _, d in mc.distributions} == {"uniform-so3", "uniform-sphere", "uniform"}
    assert dict(mc.distributions)["rate_deg_s"].args == (0.0, 3.0)
    for path in sorted((ROOT / "cases" / "sweeps").glob("*.toml")):      # every shipped sweep loads and expands
        assert len(tasks(load_sweep(path))) > 0, path.name


def test_every_named_parameter_is_documented():
    doc = (ROOT / "docs" / "sweeps.md").read_text()
    for name in PARAMETERS:
        assert f"`{name}`" in doc, name
    assert "dask-jobqueue" in doc


def test_long_category_labels_are_shortened_for_the_figures():
    """A TLE pair (the varied-missions sweep's orbit choice) is labelled by its inclination and mean motion;
    any other long category is cut, a short one kept."""
    from smoother.sweep_report import _short_label

    tle = ("1 57192U          24061.87562790  .00006122  00000-0  41742-3 0    06 "
           "2 57192  51.6400  40.0000 0012000  80.0000 235.0344 15.48881812    04")
    assert _short_label(tle) == "i 51.6 deg, 15.49/day"
    assert _short_label("round-robin") == "round-robin"
    cut = _short_label("0.0024 0.0022 0.0020 0.0001 0.0002")
    assert len(cut) == 22 and cut.endswith("…")


def test_a_log_axis_of_less_than_a_decade_is_labelled_with_plain_numbers_only():
    """matplotlib labels every minor tick of a log axis spanning less than a decade (3x10^-2, 4x10^-2, ...,
    overprinted): the sweep figures' log axes carry plain labels at 1, 2, 3, 5 x 10^n and no minor labels, and a
    span of less than 2x (the sensing sweep's 0.52-1.05 deg, where those left "1" alone) finer ones."""
    from matplotlib.figure import Figure

    from smoother.sweep_report import _plain_log_ticks

    for lo, hi, expected in ((0.12, 0.9, ["0.2", "0.3", "0.5"]), (0.03, 0.9, ["0.05", "0.1", "0.2", "0.5"]),
                             (0.04, 9.0, ["0.05", "0.1", "0.2", "0.5", "1", "2", "5"]),
                             (0.01, 200.0, ["0.01", "0.1", "1", "10", "100"]),
                             (0.52, 1.05, ["0.6", "0.7", "0.8", "0.9", "1"])):
        fig = Figure()
        ax = fig.subplots()
        ax.set(xscale="log", xlim=(lo, hi))
        _plain_log_ticks(ax.xaxis, lo, hi)
        major = [t.get_text() for t in ax.get_xticklabels() if t.get_text()]
        minor = [t.get_text() for t in ax.get_xticklabels(minor=True) if t.get_text()]
        assert major == expected and minor == []


def test_the_solver_columns_say_how_a_smoother_run_got_its_answer():
    """Seed and solve time, seed candidates started, stages rescued from the filter, re-seeded windows, searches
    widened."""
    rescued = {"length_s": 1920.0, "filter_rescue": {"kept": True}}
    tried = {"length_s": 960.0, "filter_rescue": {"kept": False}}
    batch = {"seed": {"wall_s": 2.5, "widenings": 1}, "solve_s": 7.0, "panels": "on",
             "model_choice": {"chosen": "flexible"},
             "attempts": [{"stages": [{"length_s": 240.0}, tried]}, {"stages": [{"length_s": 240.0}, rescued]}]}
    assert sweep._solver_columns(batch) == {"seed_s": 2.5, "solve_s": 7.0, "attempts": 2, "rescued_stages": 1,
                                            "reseeds": None, "model": "panels", "seed_widenings": 1,
                                            "torque_density_Nm": None, "seed_restarts": None,
                                            "sensing_score": None, "sensing_calibrated": None}
    assert sweep._solver_columns(dict(batch, model_choice={"chosen": "rigid"}))["model"] == "rigid"
    calibrated = sweep._solver_columns(dict(batch, sensing={"score": 1063.0, "adopted": True}))
    assert (calibrated["sensing_score"], calibrated["sensing_calibrated"]) == (1063.0, True)
    quiet = sweep._solver_columns(dict(batch, sensing={"score": 4.2, "score_min": 100.0}))
    assert (quiet["sensing_score"], quiet["sensing_calibrated"]) == (4.2, False)
    weighed = {"density_Nm": 2e-7, "tried": [{}]}
    assert sweep._solver_columns(dict(batch, torque_level=weighed))["torque_density_Nm"] == 2e-7
    raised = dict(weighed, raised_to_Nm=6.3e-7)
    assert sweep._solver_columns(dict(batch, torque_level=raised))["torque_density_Nm"] == 6.3e-7
    assert sweep._solver_columns(dict(batch, panels="off", model_choice=None))["model"] == "walk"
    windows = {"seed": {"wall_s": 3.0, "widenings": 0, "restarts": 1}, "windows": [{}, {}],
               "events": [{"kind": "re-seed"}, {"kind": "staged"}, {"kind": "re-seed"}]}
    assert sweep._solver_columns(windows) == {"seed_s": 3.0, "solve_s": None, "attempts": None,
                                              "rescued_stages": 0, "reseeds": 2, "model": None,
                                              "seed_widenings": 0, "torque_density_Nm": None,
                                              "seed_restarts": 1, "sensing_score": None, "sensing_calibrated": None}
    assert sweep._solver_columns({"iterations": 0}) == {}           # a filter: nothing to say
    assert sweep.table_columns(sweep.load_sweep(ROOT / "cases" / "sweeps" / "global-convergence.toml"))[-13:] == \
        ["seed_s", "solve_s", "attempts", "rescued_stages", "reseeds", "model", "chi2_robust", "weak_fraction",
         "seed_widenings", "torque_density_Nm", "seed_restarts", "sensing_score", "sensing_calibrated"]
