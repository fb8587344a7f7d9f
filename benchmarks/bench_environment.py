"""Time and peak memory of the environment for one day at 1 Hz (86,400 points).

Run: .venv/bin/python benchmarks/bench_environment.py
Prints the figures and writes benchmarks/results/environment.json. Not a test:
nothing here asserts a time.
"""

from __future__ import annotations

import json
import os
import platform
import time
import tracemalloc
from pathlib import Path

import numpy as np

from smoother import environment, field, frames, orbit, sun
from smoother.times import add_seconds, parse_utc

N_POINTS = 86_400
REPEATS = 3
L1 = "1 57192U 23091AC  24061.87562790  .00006122  00000-0  41742-3 0  9998"
L2 = "2 57192  97.6293 115.0895 0019494 125.2711 235.0344 15.06449074 37334"
EPOCH0 = parse_utc("2024-02-22T22:25:00Z")
RESULTS = Path(__file__).parent / "results" / "environment.json"


def measure(fn) -> dict:
    """Best wall time over REPEATS, and peak traced memory of one call (numpy allocations included)."""
    fn()  # warm caches (coefficient file, imports)
    times = []
    for _ in range(REPEATS):
        tic = time.perf_counter()
        fn()
        times.append(time.perf_counter() - tic)
    tracemalloc.start()
    fn()
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return {"best_s": round(min(times), 4), "median_s": round(float(np.median(times)), 4), "peak_MiB": round(peak / 2**20, 1)}


def main() -> dict:
    tle = orbit.parse_tle(L1, L2)
    t_s = np.arange(float(N_POINTS))
    t_utc = add_seconds(EPOCH0, t_s)
    r_gcrf_km, _ = orbit.propagate_gcrf(tle, t_utc)
    cases = {
        "environment_at": lambda: environment.environment_at(tle, EPOCH0, t_s),
        "igrf_gcrf_nT": lambda: field.igrf_gcrf_nT(t_utc, r_gcrf_km),
        "gcrf_to_teme": lambda: frames.gcrf_to_teme(t_utc),
        "gcrf_to_itrf": lambda: frames.gcrf_to_itrf(t_utc),
        "propagate_gcrf": lambda: orbit.propagate_gcrf(tle, t_utc),
        "sun_position_gcrf_km": lambda: sun.sun_position_gcrf_km(t_utc),
    }
    results = {
        "n_points": N_POINTS,
        "repeats": REPEATS,
        "machine": {"python": platform.python_version(), "cpus": os.cpu_count(), "platform": platform.platform()},
        "cases": {},
    }
    for name, fn in cases.items():
        results["cases"][name] = measure(fn)
        c = results["cases"][name]
        print(f"{name:22s} best {c['best_s']:7.3f} s  median {c['median_s']:7.3f} s  peak {c['peak_MiB']:7.1f} MiB")
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(results, indent=2) + "\n")
    print(f"wrote {RESULTS}")
    return results


if __name__ == "__main__":
    main()
