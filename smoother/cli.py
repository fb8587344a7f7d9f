"""The ``smoother`` command line: check, simulate, run, report, sweep, settings.

Every user mistake (`smoother.errors.SmootherError`) is printed as one line
``smoother: error: <message>`` on stderr and ends the command with the
error's exit code (2 for bad input, 3 for a failed solver); Ctrl-C ends it
with 130; anything else is a bug, printed as one line ``smoother: internal error: ...``
naming where it happened, exit code 4.  ``--debug`` shows the traceback instead.  Heavy modules (CasADi,
SGP4, IGRF) are imported inside the commands, so ``smoother --help`` and
``smoother settings`` start fast.
"""

from __future__ import annotations

import argparse
import importlib
import re
import sys
import traceback
from pathlib import Path

from . import __version__
from .errors import SmootherError

METHODS = ("smoother", "ekf", "ekf-rts", "de-batch")


class _CommandUnavailable(SmootherError):
    exit_code = 1


def _lazy(module: str, name: str):
    """``module.name``, imported now; a missing smoother module becomes a one-line error."""
    try:
        mod = importlib.import_module(module)
    except ModuleNotFoundError as exc:
        if exc.name and (exc.name == module or exc.name.startswith("smoother.")):
            raise _CommandUnavailable(f"this installation lacks {exc.name} (needed by this command)") from None
        raise _CommandUnavailable(f"a required package is not installed: {exc.name} ({exc})") from None
    return getattr(mod, name)


# --------------------------------------------------------------------------- check

def _days(ns: int) -> float:
    return ns * 1e-9 / 86400.0


def cmd_check(args) -> int:
    """Load a case and what `run` reads of it, checked as `run` checks it (the arc's readings per axis, the
    detector counts file), check the TLE against the arc, print a summary."""
    import numpy as np

    from .calibration import MIN_AXIS_READINGS
    from .case import load_case
    from .times import format_utc

    case = load_case(args.case)
    tel = case.load_telemetry(min_per_axis=MIN_AXIS_READINGS)
    counts = case.load_counts()
    check_tle_age = _lazy("smoother.orbit", "check_tle_age")
    environment_at = _lazy("smoother.environment", "environment_at")
    t0, t1 = tel.start_utc, tel.stop_utc
    warning = check_tle_age(case.tle, t0, t1, case.path)
    env = environment_at(case.tle, tel.epoch0, tel.t_s)
    b_nT = np.linalg.norm(np.asarray(env.b_gcrf_nT, dtype=float), axis=-1)
    nx, ny, nz = tel.counts_per_axis()
    n_gaps, longest = tel.gaps(1.5)
    median = float(np.median(np.diff(tel.t_s))) if len(tel) > 1 else 0.0
    epoch = np.datetime64(case.tle.epoch_utc, "ns")
    to_start = _days(int((t0 - epoch).astype(np.int64)))
    to_stop = _days(int((t1 - epoch).astype(np.int64)))
    nearest = 0.0 if to_start <= 0 <= to_stop else min(abs(to_start), abs(to_stop))
    duration = float(tel.t_s[-1] - tel.t_s[0])
    out = [
        f"case       {case.name}  ({case.path})",
        f"telemetry  {case.telemetry_path}  ({len(tel)} readings in the arc)",
        f"span       {format_utc(t0)} .. {format_utc(t1)}  ({duration:.0f} s = {duration / 3600:.2f} h)",
        f"readings   x {nx}, y {ny}, z {nz}; median spacing {median:.3g} s",
        f"gaps       {n_gaps} longer than 1.5 x the median" + (f", longest {longest:.1f} s" if n_gaps else ""),
        f"TLE epoch  {format_utc(epoch)}  ({nearest:.2f} days from the arc; "
        f"{to_start:+.2f} .. {to_stop:+.2f} days)",
        f"|B| model  {b_nT.min():.0f} .. {b_nT.max():.0f} nT along the arc",
    ]
    if case.arc_start is not None or case.arc_stop is not None:
        lo = "-" if case.arc_start is None else format_utc(case.arc_start)
        hi = "-" if case.arc_stop is None else format_utc(case.arc_stop)
        out.insert(3, f"arc        {lo} .. {hi}  (from the case file)")
    arc_mod = _lazy("smoother", "arc")
    readings = arc_mod.Arc(epoch0=tel.epoch0, t_s=tel.t_s, axis=tel.axis, y=tel.value, b_gcrf_nT=env.b_gcrf_nT,
                           r_gcrf_km=env.r_gcrf_km, env_at=None, sigma=case.sigma)
    scatter, checked = arc_mod.noise_sigma_from_data(readings), arc_mod.checked_sigma(readings)
    spin = arc_mod.spectral_rate_deg_s(readings)
    if spin is not None:
        reach = _lazy("smoother.seed", "rate_reach_deg_s")(case.settings["seed"])
        out.append(f"rotation   ~{spin:.3g} deg/s (the strongest frequency of the readings' first hour; the seed "
                   f"searches up to {reach:g} deg/s a component)")
    if case.sigma is not None:
        out.append(f"sigma      {case.sigma:g} sensor units (given); the readings' scatter {scatter:.3g}")
    else:
        out.append(f"sigma      {scatter:.3g} sensor units (estimated from the readings' scatter)")
    if counts is not None:
        out.append(f"counts     {case.counts_path}  ({len(counts.t_utc)} bins, "
                   f"{format_utc(counts.t_utc[0])} .. {format_utc(counts.t_utc[-1])})")
    print("\n".join(out))
    if warning:
        print(f"smoother: warning: {warning}", file=sys.stderr)
    if checked.sigma_warning:
        print(f"smoother: warning: {case.path}: {checked.sigma_warning}", file=sys.stderr)
    return 0


# --------------------------------------------------------------------------- the other commands

def cmd_simulate(args) -> int:
    """Write a synthetic case from a simulation spec."""
    simulate_spec = _lazy("smoother.simulator", "simulate_spec")
    result = simulate_spec(args.spec, args.out, seed=args.seed)
    print(f"wrote {result if result is not None else args.out}")
    return 0


def _case_file(case: str) -> Path:
    p = Path(case)
    return p / "case.toml" if p.is_dir() else p


def cmd_run(args) -> int:
    """Estimate the attitude of a case with one method; write attitude.csv, params.json, attitude.aem."""
    run_case = _lazy("smoother.pipeline", "run_case")
    case_path = _case_file(args.case)
    out = Path(args.out) if args.out else case_path.parent / "out" / args.method
    run_case(case_path, args.method, out, args.resume)
    print(f"wrote {out}")
    return 0


def cmd_report(args) -> int:
    """Make the report of a case's runs, or the page of a sweep (a sweep file or a sweep's output folder)."""
    if _lazy("smoother.sweep_report", "is_sweep_path")(args.case):
        result = _lazy("smoother.sweep_report", "make_sweep_report")(args.case, args.out)
    else:
        result = _lazy("smoother.report", "make_report")(_case_file(args.case), args.out, rerun=args.rerun)
    if result is not None:
        print(f"wrote {result}")
    return 0


def cmd_sweep(args) -> int:
    """Run a sweep (grid or Monte Carlo) described by a sweep file."""
    run_sweep = _lazy("smoother.sweep", "run_sweep")
    result = run_sweep(args.sweep, out_dir=args.out, scheduler=args.scheduler, workers=args.workers,
                       draws=args.draws)
    if result is not None:
        print(f"wrote {result}")
    return 0


def _toml_literal(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return f'"{value}"'
    if isinstance(value, (tuple, list)):
        return "[" + ", ".join(_toml_literal(v) for v in value) + "]"
    if isinstance(value, float):
        return repr(value)
    return str(value)


def settings_reference() -> str:
    """Every settings table with its keys, defaults (as TOML) and docs: the user's reference."""
    import dataclasses

    from .settings import TABLES

    out = ["# Estimator settings: tables of case.toml, every key optional (defaults shown).", ""]
    for name, cls in TABLES.items():
        doc = (cls.__doc__ or "").strip().splitlines()[0] if cls.__doc__ else ""
        doc = re.sub(r"^Table ``\[[^\]]*\]``:\s*", "", doc)
        out.append(f"[{name}]" + (f"  # {doc}" if doc else ""))
        for f in dataclasses.fields(cls):
            meta = f.metadata
            line = f"{f.name} = {_toml_literal(f.default)}"
            notes = [meta.get("doc", "")]
            if meta.get("choices"):
                notes.append("one of " + ", ".join(str(c) for c in meta["choices"]))
            if meta.get("minimum") is not None:
                notes.append(f"{'>' if meta.get('exclusive_minimum') else '>='} {meta['minimum']:g}")
            out.append(f"{line:<34} # " + "; ".join(n for n in notes if n))
        out.append("")
    return "\n".join(out).rstrip() + "\n"


def cmd_settings(args) -> int:
    """Print the settings reference."""
    sys.stdout.write(settings_reference())
    return 0


# --------------------------------------------------------------------------- parser and main

def build_parser() -> argparse.ArgumentParser:
    """The argparse parser of the ``smoother`` command."""
    p = argparse.ArgumentParser(
        prog="smoother",
        description="Attitude reconstruction of a small satellite from single-axis magnetometer telemetry.")
    p.add_argument("--version", action="version", version=f"smoother {__version__}")
    p.add_argument("--debug", action="store_true", help="show tracebacks instead of one-line errors")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)

    s = sub.add_parser("check", help="check a case: files, TLE age, data span, gaps, field strength")
    s.add_argument("case", metavar="CASE.toml", help="the case file (or its folder)")
    s.set_defaults(func=cmd_check)

    s = sub.add_parser("simulate", help="write a synthetic case from a simulation spec")
    s.add_argument("spec", metavar="SPEC", help="the simulation spec (TOML)")
    s.add_argument("--out", metavar="CASEDIR", required=True, help="folder of the case to write")
    s.add_argument("--seed", type=int, default=None, help="random seed (overrides the spec's)")
    s.set_defaults(func=cmd_simulate)

    s = sub.add_parser("run", help="estimate the attitude of a case")
    s.add_argument("case", metavar="CASE.toml", help="the case file (or its folder)")
    s.add_argument("--method", choices=METHODS, default="smoother", help="estimator (default: smoother)")
    s.add_argument("--out", metavar="DIR", default=None, help="output folder (default: <case dir>/out/<method>)")
    s.add_argument("--resume", action="store_true", help="continue an interrupted run from its checkpoints")
    s.set_defaults(func=cmd_run)

    s = sub.add_parser("report", help="make the report of a case's runs, or of a sweep")
    s.add_argument("case", metavar="CASE", help="the case file (or its folder), a sweep file or a sweep's output "
                   "folder")
    s.add_argument("--out", metavar="DIR", default=None, help="output folder of the report")
    s.add_argument("--rerun", action="store_true", help="run every method again instead of reading the results "
                   "already in the output folder (a case's report only)")
    s.set_defaults(func=cmd_report)

    s = sub.add_parser("sweep", help="run a grid or Monte Carlo sweep")
    s.add_argument("sweep", metavar="SWEEP.toml", help="the sweep file (format: docs/sweeps.md)")
    s.add_argument("--out", metavar="DIR", default=None,
                   help="output folder (default: out/<name> next to the sweep file); a rerun skips the runs done")
    s.add_argument("--scheduler", metavar="ADDRESS", default=None,
                   help="address of a running Dask scheduler, e.g. tcp://10.0.0.5:8786 (default: a local cluster)")
    s.add_argument("--workers", type=int, default=None, metavar="N",
                   help="worker processes of the local cluster (default: one per core; 0: no Dask, this process)")
    s.add_argument("--draws", type=int, default=None, metavar="N",
                   help="run only the first N Monte Carlo draws (a later run with more resumes from them)")
    s.set_defaults(func=cmd_sweep)

    s = sub.add_parser("settings", help="print every settings table with its defaults and docs")
    s.set_defaults(func=cmd_settings)
    return p


def main(argv: list[str] | None = None) -> int:
    """Run the command line; returns the exit code (0 on success)."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help, --version, a usage error (argparse printed it)
        return int(exc.code or 0) if not isinstance(exc.code, str) else 2
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("smoother: interrupted", file=sys.stderr)
        return 130
    except SmootherError as exc:
        if args.debug:
            raise
        print(f"smoother: error: {_one_line(str(exc))}", file=sys.stderr)
        return exc.exit_code
    except OSError as exc:  # e.g. an output folder that cannot be written
        if args.debug:
            raise
        where = f": {exc.filename}" if exc.filename else ""
        print(f"smoother: error: {exc.strerror or exc}{where}", file=sys.stderr)
        return 1
    except Exception as exc:  # a bug, not the user's mistake: one line, the traceback with --debug
        if args.debug:
            raise
        frame = traceback.extract_tb(exc.__traceback__)[-1]
        print(f"smoother: internal error: {type(exc).__name__}: {_one_line(str(exc))} "
              f"({Path(frame.filename).name}:{frame.lineno}; run again with --debug for the traceback, and "
              f"please report it)", file=sys.stderr)
        return 4


def _one_line(message: str) -> str:
    return " | ".join(s.strip() for s in message.splitlines() if s.strip())


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
