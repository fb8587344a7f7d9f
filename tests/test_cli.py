"""The command line: one-line errors with exit codes, never a traceback; check and settings work."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from smoother import cli

# The TLE of tests/test_case.py (made with sgp4.exporter; epoch 2024-02-22T12:00Z).
TLE1 = "1 99999U 23001A   24053.50000000  .00000000  00000-0  28000-3 0  9993"
TLE2 = "2 99999  97.5000  45.0000 0012000  90.0000 120.0000 15.20000000 12340"

CASE = f'''name = "cli-case"
telemetry = "telemetry.csv"

[orbit]
tle = ["{TLE1}", "{TLE2}"]

[spacecraft]
inertia_kg_m2 = [0.119, 0.084, 0.050]
'''


def telemetry(n: int = 120, gap_after: int = 60, gap_s: int = 30) -> str:
    rows = []
    for i in range(n):
        t = i + (gap_s if i >= gap_after else 0)
        rows.append(f"2024-02-22T22:{25 + t // 60:02d}:{t % 60:02d}.000Z,{'xyz'[i % 3]},{i}\n")
    return "time_utc,axis,value\n" + "".join(rows)


def make_case(tmp_path: Path, text: str = CASE) -> Path:
    (tmp_path / "telemetry.csv").write_text(telemetry())
    p = tmp_path / "case.toml"
    p.write_text(text)
    return p


def test_settings_prints_every_table_and_key(capsys):
    from smoother.settings import TABLES, describe

    assert cli.main(["settings"]) == 0
    out = capsys.readouterr().out
    for name, cls in TABLES.items():
        assert f"[{name}]" in out
        for key, default, doc in describe(cls):
            assert f"{key} = " in out and doc in out
    assert 'dipole = "auto"' in out and "shooting_interval_s = 20.0" in out


def test_the_settings_reference_is_valid_toml():
    import tomllib

    from smoother.case import settings_from_table
    from smoother.settings import TABLES

    data = tomllib.loads(cli.settings_reference())
    for name, cls in TABLES.items():
        assert settings_from_table(cls, data[name], "ref.toml") == cls()


def test_check_prints_a_summary(tmp_path, capsys):
    p = make_case(tmp_path)
    assert cli.main(["check", str(p)]) == 0
    out = capsys.readouterr().out
    assert "cli-case" in out
    assert "2024-02-22T22:25:00.000Z .. 2024-02-22T22:27:29.000Z" in out
    assert "x 40, y 40, z 40" in out
    assert "1 longer than 1.5 x the median, longest 31.0 s" in out
    assert "TLE epoch  2024-02-22T12:00:00.000Z" in out and "0.43 days from the arc" in out
    b = out.split("|B| model")[1].split()
    assert 15_000 < float(b[0]) <= float(b[2]) < 65_000  # nT, a low Earth orbit
    assert "counts" not in out
    p = make_case(tmp_path, CASE + '\n[detector]\ncounts = "counts.csv"\n')
    (tmp_path / "counts.csv").write_text("time_utc,counts\n2024-02-22T22:25:00.000Z,5\n2024-02-22T22:25:10.000Z,7\n")
    assert cli.main(["check", str(p)]) == 0
    assert "(2 bins, 2024-02-22T22:25:00.000Z .. 2024-02-22T22:25:10.000Z)" in capsys.readouterr().out


def bad_case_error(tmp_path, capsys, text: str, argv_head=("check",)) -> tuple[int, str]:
    p = make_case(tmp_path, text)
    code = cli.main([*argv_head, str(p)])
    err = capsys.readouterr().err
    assert err.startswith("smoother: error: ") and err.count("\n") == 1, err
    assert "Traceback" not in err
    return code, err


def test_bad_case_gives_one_line_and_exit_code_2(tmp_path, capsys):
    text = CASE + "\n[smoother]\nshooting_intervl_s = 20\n"
    code, err = bad_case_error(tmp_path, capsys, text)
    assert code == 2
    assert f"{tmp_path / 'case.toml'}:11: unknown key 'shooting_intervl_s' in [smoother]" in err
    assert "did you mean 'shooting_interval_s'?" in err


def test_toml_syntax_error_through_the_cli(tmp_path, capsys):
    code, err = bad_case_error(tmp_path, capsys, CASE.replace('name = "cli-case"', 'name = "cli-case'))
    assert code == 2 and "case.toml:1: TOML syntax error" in err


def test_run_on_a_bad_case_fails_before_estimating(tmp_path, capsys):
    # `run` loads the case itself in smoother.pipeline; here only its argument handling is checked
    code = cli.main(["run", str(tmp_path / "missing.toml"), "--method", "nonsense"])
    assert code == 2
    assert "invalid choice" in capsys.readouterr().err


@pytest.mark.parametrize("argv", [["run", "--method", "smoother"], ["run", "--method", "ekf"], ["check"]],
                         ids=["smoother", "ekf", "check"])
def test_an_arc_too_short_is_one_line_before_estimating(tmp_path, capsys, argv):
    p = make_case(tmp_path, CASE + '\n[arc]\nstop = "2024-02-22T22:25:14Z"\n')      # 15 readings, 5 of x
    code = cli.main([argv[0], str(p), *argv[1:]] + (["--out", str(tmp_path / "out")] if argv[0] == "run" else []))
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "Traceback" not in err
    assert f"{p}:" in err and "holds 5 readings of x, 5 of y and 5 of z: at least 8 of each axis" in err
    assert not (tmp_path / "out").exists()                            # nothing written


@pytest.mark.parametrize("command", ["run", "report", "check"])
def test_a_bad_counts_file_fails_before_estimating(tmp_path, capsys, command):
    p = make_case(tmp_path, CASE + '\n[detector]\ncounts = "counts.csv"\n')
    (tmp_path / "counts.csv").write_text("time_utc,counts\n2024-02-22T22:25:00.000Z,5\n2024-02-22T22:25:10.000Z,abc\n")
    code = cli.main([command, str(p)] + (["--out", str(tmp_path / "out")] if command != "check" else []))
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "Traceback" not in err
    assert f"{tmp_path / 'counts.csv'}:3: column 'counts': expected a number, got 'abc'" in err
    assert not (tmp_path / "out").exists()


def test_missing_case_file(tmp_path, capsys):
    assert cli.main(["check", str(tmp_path / "nope.toml")]) == 2
    err = capsys.readouterr().err
    assert err == f"smoother: error: {tmp_path / 'nope.toml'}: case file not found\n"


def test_keyboard_interrupt_is_one_line(monkeypatch, capsys, tmp_path):
    def interrupted(args):
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "cmd_check", interrupted)
    assert cli.main(["check", str(tmp_path / "x.toml")]) == 130
    assert capsys.readouterr().err == "smoother: interrupted\n"


def test_a_bug_is_one_line_naming_where_and_the_traceback_is_there_with_debug(monkeypatch, capsys, tmp_path):
    def broken(args):
        return [][1]

    monkeypatch.setattr(cli, "cmd_check", broken)
    assert cli.main(["check", str(tmp_path / "x.toml")]) == 4
    err = capsys.readouterr().err
    assert err.startswith("smoother: internal error: IndexError: list index out of range (test_cli.py:")
    assert err.count("\n") == 1 and "Traceback" not in err and "--debug" in err
    with pytest.raises(IndexError):
        cli.main(["--debug", "check", str(tmp_path / "x.toml")])


def test_usage_errors_and_version(capsys):
    assert cli.main([]) == 2
    assert cli.main(["--version"]) == 0
    assert "smoother 0.1.0" in capsys.readouterr().out


def test_python_m_smoother_prints_no_traceback(tmp_path):
    p = make_case(tmp_path, CASE.replace("[0.119, 0.084, 0.050]", "[0.1, 0.1, 0.3]"))
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    r = subprocess.run([sys.executable, "-m", "smoother", "check", str(p)], capture_output=True, text=True,
                       env=env, timeout=60)
    assert r.returncode == 2
    assert r.stdout == ""
    assert "Traceback" not in r.stderr
    assert r.stderr.count("\n") == 1
    assert r.stderr.startswith(f"smoother: error: {p}:8: 'inertia_kg_m2' in [spacecraft]")
    assert "triangle inequality" in r.stderr


@pytest.mark.parametrize("command", [["simulate", "spec.toml", "--out", "x"], ["run", "case.toml"],
                                     ["report", "case"], ["sweep", "sweep.toml"]])
def test_other_commands_parse(command):
    args = cli.build_parser().parse_args(command)
    assert callable(args.func)


def test_the_progress_line_of_a_stage_shows_the_robust_chi_square_and_the_model():
    """A stage's line names its model and the robust chi2/n the acceptance uses (outliers inflate the plain one)."""
    import io

    from smoother.pipeline import _progress_printer

    out = io.StringIO()
    show = _progress_printer(out)
    show({"length_s": 960.0, "status": "Solve_Succeeded", "iterations": 38, "chi2": 162.0, "chi2_robust": 3.72,
          "model": "rigid"})
    show({"length_s": 1920.0, "status": "Solve_Succeeded", "iterations": 51, "chi2": 102.0, "chi2_robust": 1.003})
    show("de", 9, 5.0)
    show("de", 20, 41312.5)
    show("polish", 120, 103.6)
    show({"other": 1})
    lines = out.getvalue().splitlines()
    assert lines[2:] == ["  seed: DE generation 20, best cost 4.131e+04", "  seed: polished on the first 120 s, "
                         "best cost 103.6"]
    assert lines[0] == ("  smoother: 960 s solved, rigid model, Solve_Succeeded, 38 iterations, chi2/n 162 "
                        "(robust 3.72, the acceptance test's)")
    assert lines[1].startswith("  smoother: 1920 s solved, Solve_Succeeded,") and "robust 1" in lines[1]


def test_methods_run_with_the_blas_libraries_on_one_thread(monkeypatch):
    # OpenBLAS's rounding follows its thread count; `estimate` pins it so that the answer does not follow the
    # machine's cores (a slow 6U of the varied missions ended in another wrong basin with one thread than two)
    import types

    from threadpoolctl import threadpool_info

    from smoother import pipeline

    def blas_threads():
        return [m["num_threads"] for m in threadpool_info() if m["user_api"] == "blas"]

    seen = {}

    def fake_estimate(*args, **kwargs):
        seen["during"] = blas_threads()
        return types.SimpleNamespace(t_s=[], stats={})

    monkeypatch.setattr(pipeline, "_estimate", fake_estimate)
    import scipy.linalg  # noqa: F401  (scipy's own BLAS, loaded by the call when this test runs alone)
    before = blas_threads()
    pipeline.estimate(None, types.SimpleNamespace(sigma_warning=None, weight=None), "smoother")
    assert seen["during"], "numpy's BLAS was not found by threadpoolctl"
    assert all(n == pipeline.BLAS_THREADS for n in seen["during"])
    assert blas_threads() == before                  # restored afterwards


def test_check_and_run_say_when_the_readings_show_timing_jitter(tmp_path, capsys):
    """A 15-min arc stamped with 100 ms of timing jitter (its readings scatter 1.6 counts, the case says 1): the
    smoother rejected the right answer after 13 min of re-seeding (robust chi2/n 3.02); weighted by each
    reading's own noise (`arc.with_jitter`), the case's sigma kept, it is accepted, within 0.4 deg of the
    truth, in seconds, and says why."""
    import json

    import numpy as np

    from smoother.evaluate import attitude_errors_deg
    from smoother.outputs import read_attitude_csv
    from smoother.simulator import simulate, write_case
    from smoother.telemetry import read_truth
    from test_ekf import CLEAN

    write_case(simulate(CLEAN.replace(run={"duration_s": 900.0}, sensor={"jitter_s": 0.1})), tmp_path / "case")
    case = tmp_path / "case" / "case.toml"
    assert cli.main(["check", str(case)]) == 0
    out, err = capsys.readouterr()
    assert "sigma      1 sensor units (given); the readings' scatter 1.6" in out
    assert abs(float(out.split("rotation   ~")[1].split()[0]) / 1.54 - 1.0) < 0.12      # |ω| 1.54 deg/s
    assert err.count("\n") == 1 and "ms of timing jitter" in err and "the case's sigma 1 kept" in err
    assert cli.main(["run", str(case), "--out", str(tmp_path / "out")]) == 0
    assert "ms of timing jitter" in capsys.readouterr().err
    params = json.loads((tmp_path / "out" / "params.json").read_text())
    assert any("jitter" in w for w in params["stats"]["warnings"]) and params["sigma_meas"] == 1.0
    assert params["stats"]["sigma_meas_source"] == "case"
    assert abs(params["stats"]["timing_jitter_s"] / 0.1 - 1.0) < 0.2
    est = read_attitude_csv(tmp_path / "out" / "attitude.csv")
    truth = read_truth(tmp_path / "case" / "truth.csv", epoch0=est.epoch0)
    assert np.sqrt(np.mean(attitude_errors_deg(est, truth) ** 2)) < 0.4
