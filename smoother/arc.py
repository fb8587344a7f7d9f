"""One arc of telemetry with the environment the estimators need at its times.

An `Arc` is what every estimator consumes: the readings of one span and the
model field and position at each reading time (GCRF), plus a callable that
gives the environment at any other time of the span (integrator sub-steps
across gaps).  Conventions: see `smoother.attitude`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np


@dataclass(frozen=True)
class Arc:
    """Readings and environment of one span.

    Shapes: N readings.
    - ``t_s`` (N,) seconds since ``epoch0`` (UTC datetime64), sorted, non-decreasing
    - ``axis`` (N,) int 0/1/2: the body axis sampled
    - ``y`` (N,) raw reading, sensor units
    - ``b_gcrf_nT`` (N, 3) model (IGRF) field at the readings
    - ``r_gcrf_km`` (N, 3) position at the readings
    - ``env_at(t_s) -> (b_gcrf_nT (M,3), r_gcrf_km (M,3))`` the same at any times of the span
    - ``sigma`` 1-sigma reading noise (sensor units) if the case gives it, else None
    """

    epoch0: np.datetime64
    t_s: np.ndarray
    axis: np.ndarray
    y: np.ndarray
    b_gcrf_nT: np.ndarray
    r_gcrf_km: np.ndarray
    env_at: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]] = field(repr=False, compare=False)
    sigma: float | None = None

    @property
    def n(self) -> int:
        return len(self.t_s)

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1] - self.t_s[0]) if self.n else 0.0

    def onehot(self) -> np.ndarray:
        """(N, 3) selector of the sampled axis."""
        return np.eye(3)[self.axis]

    def slice(self, start_s: float, stop_s: float) -> "Arc":
        """The readings with ``start_s <= t_s <= stop_s`` (same epoch0)."""
        keep = (self.t_s >= start_s) & (self.t_s <= stop_s)
        return replace(self, t_s=self.t_s[keep], axis=self.axis[keep], y=self.y[keep],
                       b_gcrf_nT=self.b_gcrf_nT[keep], r_gcrf_km=self.r_gcrf_km[keep])

    def mask(self, keep: np.ndarray) -> "Arc":
        """The readings where ``keep`` is true (held-out validation, outlier removal)."""
        return replace(self, t_s=self.t_s[keep], axis=self.axis[keep], y=self.y[keep],
                       b_gcrf_nT=self.b_gcrf_nT[keep], r_gcrf_km=self.r_gcrf_km[keep])


#: Orders of the differences `noise_sigma_from_data` takes, the smallest estimate kept.
NOISE_DIFFERENCE_ORDERS = (4, 6, 8)


def noise_sigma_from_data(arc: Arc) -> float:
    """Estimate the reading noise (sensor units) from the data's own high-frequency part.

    Per axis, the n-th difference of consecutive same-axis readings removes a
    smooth signal (its residual grows as (ω Δt)^n) and multiplies white noise
    variance by C(2n, n).  A median-absolute-deviation estimate keeps outliers and
    gaps from inflating it.  The fourth difference serves rates below ~3 deg/s at
    3-s spacing; a faster tumble or a sparser cadence leaks the signal into it
    (8 deg/s: 2.5 counts for a noise of 1.04, the sixth difference 1.09; 12.4
    deg/s: 12.5, the eighth 1.20), so orders 4, 6 and 8 are taken and the smallest
    estimate kept: each is the noise plus the signal's leak (the shipped cases'
    1.06-1.13 / 1.00-1.09 / 1.01-1.07 against 1.04).
    """
    sig = {order: [] for order in NOISE_DIFFERENCE_ORDERS}       # order -> per-axis estimates
    for a in range(3):
        sel = arc.axis == a
        t, y = arc.t_s[sel], arc.y[sel]
        if len(y) < min(NOISE_DIFFERENCE_ORDERS) + 6:
            continue
        # differences spanning gaps are dropped (non-uniform spacing breaks the cancellation)
        dt = np.diff(t)
        med = np.median(dt)
        regular = np.abs(dt - med) < 0.5 * med + 1e-9
        for order in NOISE_DIFFERENCE_ORDERS:
            if len(y) < order + 6:
                continue
            d = np.diff(y, order)[np.all(np.lib.stride_tricks.sliding_window_view(regular, order), axis=1)]
            if len(d) >= 5:
                sig[order].append(1.4826 * np.median(np.abs(d)) / np.sqrt(math.comb(2 * order, order)))
    estimates = [float(np.sqrt(np.mean(np.square(s)))) for s in sig.values() if s]
    if not estimates:
        return float(np.std(np.diff(arc.y)) / np.sqrt(2.0))
    # quantisation alone (integer counts) gives 1/sqrt(12); never claim better than that floor / 2
    return float(max(min(estimates), 0.05))
