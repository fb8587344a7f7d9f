"""One arc of telemetry with the environment the estimators need at its times.

An `Arc` is what every estimator consumes: the readings of one span and the
model field and position at each reading time (GCRF), plus a callable that
gives the environment at any other time of the span (integrator sub-steps
across gaps).  Conventions: see `smoother.attitude`.
"""

from __future__ import annotations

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
    - ``sigma_warning`` what the readings say against the case's sigma, when they contradict it (`checked_sigma`)
    - ``sigma_stated`` the case's sigma when ``sigma`` is the readings' own instead (`checked_sigma`), else None
    """

    epoch0: np.datetime64
    t_s: np.ndarray
    axis: np.ndarray
    y: np.ndarray
    b_gcrf_nT: np.ndarray
    r_gcrf_km: np.ndarray
    env_at: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]] = field(repr=False, compare=False)
    sigma: float | None = None
    sigma_warning: str | None = field(default=None, compare=False)
    sigma_stated: float | None = field(default=None, compare=False)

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
#: A difference spans no step between same-axis readings longer than this many times their median spacing
#: (a gap: the polynomial the difference cancels no longer holds the signal across it).
NOISE_GAP_FACTOR = 1.5


def _divided_differences(t: np.ndarray, y: np.ndarray, order: int) -> np.ndarray:
    """Every run of ``order + 1`` consecutive readings' divided difference, scaled to unit noise gain.

    The divided difference is the combination of the readings that cancels
    every polynomial of degree below ``order`` at their own times, whatever
    their spacing: weights 1 / prod_k (t_j - t_k); divided by the weights'
    norm, white noise of variance s² gives variance s².  At even spacing it
    is the ``order``-th difference over sqrt(C(2 order, order)), the same
    number; at uneven spacing (readings of a randomly chosen axis) plain
    differences do not cancel the signal and leaked it as noise (a 1.04-count
    noise read 5.0 counts).
    """
    T = np.lib.stride_tricks.sliding_window_view(t, order + 1)
    Y = np.lib.stride_tricks.sliding_window_view(y, order + 1)
    D = T[:, :, None] - T[:, None, :]
    D[:, np.arange(order + 1), np.arange(order + 1)] = 1.0
    w = 1.0 / np.prod(D, axis=2)
    w /= np.linalg.norm(w, axis=1, keepdims=True)
    return np.sum(w * Y, axis=1)


def noise_estimates(arc: Arc) -> dict[int, float]:
    """The reading noise (sensor units) estimated from each order of `NOISE_DIFFERENCE_ORDERS`.

    Per axis, the readings' divided differences (`_divided_differences`)
    cancel the smooth signal up to a leak that grows as (ω Δt)^order and keep
    white noise at its variance; differences across a gap (a step longer than
    `NOISE_GAP_FACTOR` times the axis' median spacing) are left out, and a
    median-absolute-deviation estimate keeps outliers from inflating it.  The
    axes' estimates are pooled (root mean square).  An order with fewer than
    5 differences on every axis is absent.
    """
    sig = {order: [] for order in NOISE_DIFFERENCE_ORDERS}       # order -> per-axis estimates
    for a in range(3):
        sel = arc.axis == a
        t, y = arc.t_s[sel], arc.y[sel]
        if len(y) < min(NOISE_DIFFERENCE_ORDERS) + 6:
            continue
        dt = np.diff(t)
        short = dt <= NOISE_GAP_FACTOR * np.median(dt) + 1e-9
        for order in NOISE_DIFFERENCE_ORDERS:
            if len(y) < order + 6:
                continue
            d = _divided_differences(t, y, order)[
                np.all(np.lib.stride_tricks.sliding_window_view(short, order), axis=1)]
            if len(d) >= 5:
                sig[order].append(1.4826 * np.median(np.abs(d)))
    return {order: float(np.sqrt(np.mean(np.square(s)))) for order, s in sig.items() if s}


def noise_sigma_from_data(arc: Arc) -> float:
    """Estimate the reading noise (sensor units) from the data's own high-frequency part.

    The smallest of `noise_estimates`: each order's estimate is the noise plus
    the signal's leak, which the fourth order keeps small below ~3 deg/s at
    3-s spacing; a faster tumble or a sparser cadence leaks into it (8 deg/s:
    2.5 counts for a noise of 1.04, the sixth order 1.09; 12.4 deg/s: 12.5,
    the eighth 1.20; the shipped cases 1.06-1.13 / 1.00-1.09 / 1.01-1.07
    against 1.04).
    """
    estimates = noise_estimates(arc)
    if not estimates:
        return float(np.std(np.diff(arc.y)) / np.sqrt(2.0))
    # quantisation alone (integer counts) gives 1/sqrt(12); never claim better than that floor / 2
    return float(max(min(estimates.values()), 0.05))


#: A case's sigma is contradicted by its readings when their scatter, estimated from every order of
#: differences alike (`noise_estimates`), is more than this many times it.  The estimates' own spread about
#: a true sigma: 0.96-1.08x on the shipped cases and the probes of docs/design/ekf.md (1.15x at 12.4 deg/s).
SIGMA_CONTRADICTED = 1.3
#: The orders' estimates agree within this ratio (largest to smallest) when the differences hold noise
#: only; a signal's leak makes the low orders' larger (8 deg/s: 2.5 against 1.09, 19.7 deg/s: 90 against 11).
NOISE_ORDERS_AGREE = 1.25
#: A case's sigma more than this many times every order's estimate of the readings' scatter is warned about
#: (kept: it may allow for errors at the readings' own time scale that the model leaves out).
SIGMA_OVERSTATED = 2.0


def checked_sigma(arc: Arc) -> Arc:
    """The arc with the case's sigma, or with the readings' own where they contradict it.

    A case's sigma below its readings' scatter makes every fit of them look
    wrong: the smoother's acceptance test rejected the right answer after
    re-seeding for 6 min, on an arc whose readings were stamped with 50 ms of
    timing jitter (their scatter 1.51 counts for a stated 1.04).  Where the
    scatter is beyond `SIGMA_CONTRADICTED` times the case's sigma and every
    order's estimate says the same (`NOISE_ORDERS_AGREE`: noise, not a fast
    signal's leak), the readings' estimate is used, ``sigma_stated`` keeps
    the case's and ``sigma_warning`` says so.  A case's sigma above the
    scatter is kept (it may allow for errors the model leaves out), but
    beyond `SIGMA_OVERSTATED` times every order's estimate (a leak only
    raises them) it is warned about: the acceptance test then passes fits
    the readings refute and the uncertainties are pessimistic.
    """
    if arc.sigma is None:
        return arc
    est = noise_estimates(arc)
    if len(est) < len(NOISE_DIFFERENCE_ORDERS):
        return arc
    low, high = min(est.values()), max(est.values())
    if high * SIGMA_OVERSTATED < arc.sigma:
        return replace(arc, sigma_warning=(
            f"the case's sigma is {arc.sigma / high:.2g}x the readings' scatter ({arc.sigma:.3g} against at most "
            f"{high:.3g} sensor units, by their 4th to 8th differences): kept, so the fit's chi-square test is "
            f"lenient by that factor squared and the uncertainties pessimistic"))
    if low <= SIGMA_CONTRADICTED * arc.sigma or high > NOISE_ORDERS_AGREE * low:
        return arc
    return replace(arc, sigma=low, sigma_stated=arc.sigma, sigma_warning=(
        f"the readings scatter {low / arc.sigma:.2f}x the case's sigma ({low:.3g} against {arc.sigma:.3g} sensor "
        f"units, by their 4th to 8th differences alike): the arc is weighted by {low:.3g} instead (timing "
        f"jitter, or a noisier sensor than stated?)"))


#: Frequencies of the periodogram `spectral_rate_deg_s` scans, from ~0 to each axis' Nyquist frequency (at 3-s
#: spacing steps of 0.03 deg/s), and the span of readings it reads, from the arc's start, s.
SPECTRAL_FREQUENCIES = 2000
SPECTRAL_SPAN_S = 3600.0


def spectral_rate_deg_s(arc: Arc) -> float | None:
    """The rotation rate the readings show, deg/s: the strongest frequency of any axis' readings.

    A body field turning at ω reads, on an axis across the spin, a sinusoid
    of frequency |ω| / 2π; each axis' Lomb-Scargle periodogram (any spacing,
    up to the axis' Nyquist frequency, half its median sampling rate) peaks
    there, and the largest of the three peaks is kept (an axis near the spin
    axis reads the slow part).  The first `SPECTRAL_SPAN_S` of the arc only
    (a day's periodogram took 33 s).  A diagnostic (`smoother check`, and the
    message of a failed run), not an input of the estimators: the flare
    case 1.38 (1.43-1.56 true), tumbles of 8.0, 12.4, 19.7 and 28.7 deg/s
    8.16, 12.6, 21.5 and 29.7.  None with fewer than 20 readings on every axis.
    """
    from scipy.signal import lombscargle

    peaks = []
    for a in range(3):
        sel = (arc.axis == a) & (arc.t_s <= arc.t_s[0] + SPECTRAL_SPAN_S)
        t, y = arc.t_s[sel], np.asarray(arc.y[sel], float)
        if len(t) < 20:
            continue
        nyquist = 0.5 / float(np.median(np.diff(t)))
        f = np.linspace(nyquist / SPECTRAL_FREQUENCIES, nyquist, SPECTRAL_FREQUENCIES)
        power = lombscargle(t - t[0], y - y.mean(), 2.0 * np.pi * f)
        peaks.append(360.0 * float(f[np.argmax(power)]))
    return max(peaks) if peaks else None
