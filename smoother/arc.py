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
    - ``weight`` (N,) each reading's weight, sigma over its own noise (`with_jitter`: timing jitter makes a
      reading whose value changes fast noisier), or None: all 1
    - ``jitter_s`` the timing jitter the readings show (`jitter_estimate`), when it is weighted for, else None
    - ``sigma_white`` the readings' noise apart from the jitter, estimated with it (`with_jitter`), else None
    - ``sensing`` (3, 3) the sensing matrix T the smoother fits its readings with (`sensing_rows`), where it
      calibrated one (`smoother.adapt_sensing`), else None: the interface's one k along the body axes
    - ``sensing_cov`` (8, 8) the covariance of T's free entries (`sensing.PARAMETERS`) where T was calibrated:
      its share of every estimate's uncertainty (`sensing.consider_root`), else None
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
    weight: np.ndarray | None = field(default=None, repr=False, compare=False)
    jitter_s: float | None = field(default=None, compare=False)
    sigma_white: float | None = field(default=None, compare=False)
    sensing: np.ndarray | None = field(default=None, repr=False, compare=False)
    sensing_cov: np.ndarray | None = field(default=None, repr=False, compare=False)

    @property
    def n(self) -> int:
        return len(self.t_s)

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1] - self.t_s[0]) if self.n else 0.0

    def onehot(self) -> np.ndarray:
        """(N, 3) selector of the sampled axis."""
        return np.eye(3)[self.axis]

    def sensing_rows(self) -> np.ndarray:
        """(N, 3) the row of the sensing matrix T of each reading's axis: its reading is k (T[axis] · (A B + ΔB'))
        (`sensing`); `onehot` where T is the interface's identity (``sensing`` None)."""
        return self.onehot() if self.sensing is None else np.asarray(self.sensing, dtype=float)[self.axis]

    def slice(self, start_s: float, stop_s: float) -> "Arc":
        """The readings with ``start_s <= t_s <= stop_s`` (same epoch0)."""
        return self.mask((self.t_s >= start_s) & (self.t_s <= stop_s))

    def mask(self, keep: np.ndarray) -> "Arc":
        """The readings where ``keep`` is true (held-out validation, outlier removal)."""
        return replace(self, t_s=self.t_s[keep], axis=self.axis[keep], y=self.y[keep],
                       b_gcrf_nT=self.b_gcrf_nT[keep], r_gcrf_km=self.r_gcrf_km[keep],
                       weight=None if self.weight is None else self.weight[keep])

    def weights(self) -> np.ndarray:
        """(N,) each reading's weight: sigma over its own noise (1 without a jitter model)."""
        return np.ones(self.n) if self.weight is None else self.weight

    def weights_at(self, t_s: np.ndarray) -> np.ndarray:
        """The weights of the readings at the times ``t_s`` (an estimate's: times of this arc's readings)."""
        return self.weights()[np.clip(np.searchsorted(self.t_s, t_s), 0, max(self.n - 1, 0))]


#: Orders of the differences `noise_sigma_from_data` takes, the smallest estimate kept.
NOISE_DIFFERENCE_ORDERS = (4, 6, 8)
#: A difference spans no step between same-axis readings longer than this many times their median spacing
#: (a gap: the polynomial the difference cancels no longer holds the signal across it).
NOISE_GAP_FACTOR = 1.5


def _gap_free_runs(t: np.ndarray, steps: int) -> np.ndarray:
    """For each run of ``steps`` consecutive steps between one axis' readings ``t``: whether none of them is a
    gap (a step longer than `NOISE_GAP_FACTOR` times the axis' median spacing)."""
    dt = np.diff(t)
    short = dt <= NOISE_GAP_FACTOR * np.median(dt) + 1e-9
    return np.all(np.lib.stride_tricks.sliding_window_view(short, steps), axis=1)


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
        for order in NOISE_DIFFERENCE_ORDERS:
            if len(y) < order + 6:
                continue
            d = _divided_differences(t, y, order)[_gap_free_runs(t, order)]
            if len(d) >= 5:
                sig[order].append(1.4826 * np.median(np.abs(d)))
    return {order: float(np.sqrt(np.mean(np.square(s)))) for order, s in sig.items() if s}


def noise_sigma_from_data(arc: Arc, estimates: dict[int, float] | None = None) -> float:
    """Estimate the reading noise (sensor units) from the data's own high-frequency part.

    The smallest of `noise_estimates`: each order's estimate is the noise plus
    the signal's leak, which the fourth order keeps small below ~3 deg/s at
    3-s spacing; a faster tumble or a sparser cadence leaks into it (8 deg/s:
    2.5 counts for a noise of 1.04, the sixth order 1.09; 12.4 deg/s: 12.5,
    the eighth 1.20; the shipped cases 1.06-1.13 / 1.00-1.09 / 1.01-1.07
    against 1.04).  ``estimates``: `noise_estimates` of the arc when the caller has them.
    """
    if arc.sigma_white is not None:              # estimated beside the timing jitter (`with_jitter`)
        return float(arc.sigma_white)
    estimates = noise_estimates(arc) if estimates is None else estimates
    if not estimates:
        return float(np.std(np.diff(arc.y)) / np.sqrt(2.0))
    # quantisation alone (integer counts) gives 1/sqrt(12); never claim better than that floor / 2
    return float(max(min(estimates.values()), 0.05))


#: Same-axis readings on each side of a reading that `reading_rates` fits its local cubic to.
RATE_HALF_WINDOW = 4
#: The order of the differences `jitter_estimate` reads the readings' scatter from (the middle of
#: `NOISE_DIFFERENCE_ORDERS`), and the bins of the readings' rates it reads it in.
JITTER_ORDER = 6
JITTER_BINS = 10
#: Timing jitter is weighted for when the variance it adds at the readings' RMS rate is at least this share
#: of the white noise's and the likelihood ratio against no jitter at least `JITTER_LR`.  Measured without
#: jitter on 104 draws of five sweeps (varied-missions, holdout, holdout-slow, varied-6u12u,
#: global-convergence) and the shipped cases: share at most 0.144, ratio at most 34 (the same draw: a 1U at
#: 0.5 counts, rounded, whose quantisation shows a little); with it: 0.05 s at 1.5 deg/s share ~1 and ratio
#: 131, the held-out draws at 0.16-0.18 s shares 1.2-51 and ratios 260-7200 (docs/design/smoother.md).
JITTER_SHARE = 0.25
JITTER_LR = 50.0


def _axis_rates(t: np.ndarray, y: np.ndarray) -> np.ndarray:
    """One axis' readings' local rates (`reading_rates`), NaN within the half-window of an end or a gap."""
    h = RATE_HALF_WINDOW
    out = np.full(len(t), np.nan)
    if len(t) < 2 * h + 1:
        return out
    ok = _gap_free_runs(t, 2 * h)
    T = np.lib.stride_tricks.sliding_window_view(t, 2 * h + 1)
    Y = np.lib.stride_tricks.sliding_window_view(np.asarray(y, float), 2 * h + 1)
    scale = np.maximum(T[:, -1] - T[:, 0], 1e-9)[:, None]
    u = (T - T[:, h:h + 1]) / scale                             # the centre at 0, the window within [-1, 1]
    V = np.stack([np.ones_like(u), u, u * u, u ** 3], axis=2)
    coef = np.linalg.solve(np.einsum("wki,wkj->wij", V, V), np.einsum("wki,wk->wi", V, Y)[..., None])[..., 0]
    out[h:len(t) - h][ok] = (coef[:, 1] / scale[:, 0])[ok]
    return out


def reading_rates(arc: Arc) -> np.ndarray:
    """(N,) how fast each reading's value changes, sensor units/s, from the readings alone.

    The slope at each reading of the cubic least-squares fit to it and its
    `RATE_HALF_WINDOW` same-axis neighbours on each side; NaN where those
    span a gap (a step longer than `NOISE_GAP_FACTOR` times the axis' median
    spacing) or the arc's end.  At the reference cadence (3 s between an
    axis' readings) the window spans 24 s: 36 deg of rotation at 1.5 deg/s.
    """
    out = np.full(arc.n, np.nan)
    for a in range(3):
        idx = np.flatnonzero(arc.axis == a)
        out[idx] = _axis_rates(arc.t_s[idx], arc.y[idx])
    return out


def jitter_estimate(arc: Arc, scatter: float | None = None) -> tuple[float, float, float, float] | None:
    """The readings' white noise and timing jitter: (sigma_white, jitter_s, rms_rate, likelihood ratio), or None.

    A reading stamped δ off its true instant is off by δ times its value's
    rate, so jitter of RMS τ adds τ² ẏ² to the variance of a reading
    changing at ẏ.  The readings' `JITTER_ORDER` divided differences (which
    keep white noise at its variance and cancel the smooth signal,
    `_divided_differences`), the outliers left out (`calibration.clean_axis`),
    are binned by the rate at their centre (`reading_rates`, `JITTER_BINS`
    bins of equal count), each bin's variance
    read robustly (median absolute deviation: outliers do not count), and
    v = σ² + τ² ẏ² fitted to the bins (non-negative least squares); then
    σ and τ by the Gaussian likelihood of the differences within 5 sigma of
    that fit, and its ratio against τ = 0 (twice the log-likelihood gained;
    the differences overlap, so it counts each reading several times: a
    pessimistic test).  None with fewer than 20 differences a bin.
    ``scatter``: the readings' `noise_sigma_from_data` when the caller has it (the outliers' test is in it).
    """
    from scipy.optimize import minimize, nnls

    from .calibration import clean_axis

    scatter = noise_sigma_from_data(arc) if scatter is None else scatter
    D, R = [], []
    for a in range(3):
        idx = np.flatnonzero(arc.axis == a)
        # without the outliers: one lifts both the differences and its neighbours' rates, which reads as jitter
        # (0.11-0.16 s on slow rotators simulated without any)
        idx = idx[clean_axis(arc.t_s[idx], np.asarray(arc.y[idx], float), scatter)]
        if len(idx) < JITTER_ORDER + 6:
            continue
        t, y = arc.t_s[idx], np.asarray(arc.y[idx], float)
        d = _divided_differences(t, y, JITTER_ORDER)
        ok = _gap_free_runs(t, JITTER_ORDER)
        r = _axis_rates(t, y)[JITTER_ORDER // 2:len(idx) - JITTER_ORDER // 2]
        ok &= np.isfinite(r)
        D.append(d[ok])
        R.append(r[ok])
    D, R = (np.concatenate(v) if v else np.zeros(0) for v in (D, R))
    if len(D) < 20 * JITTER_BINS:
        return None
    order = np.argsort(np.abs(R), kind="stable")
    bins = np.array_split(order, JITTER_BINS)
    x = np.array([np.mean(R[b] ** 2) for b in bins])
    v = np.array([(1.4826 * np.median(np.abs(D[b]))) ** 2 for b in bins])
    (s2, t2), _ = nnls(np.column_stack([np.ones(JITTER_BINS), x]), v)
    # then the Gaussian likelihood of the differences within 5 sigma of that model (a bin's median absolute
    # deviation reads a mix of variances low, most where the bin's rates span the most: the lowest bin)
    keep = D ** 2 <= 25.0 * (s2 + t2 * R ** 2 + 1e-300)
    d2, r2 = D[keep] ** 2, R[keep] ** 2

    def nll(p):
        var = np.exp(2.0 * p[0]) + np.exp(2.0 * p[1]) * r2
        return 0.5 * float(np.sum(np.log(var) + d2 / var))

    start = [0.5 * np.log(max(s2, 1e-12)), 0.5 * np.log(max(t2, 1e-12))]
    fit = minimize(nll, start, method="Nelder-Mead", options={"xatol": 1e-4, "fatol": 1e-6})
    p = fit.x
    # the likelihood ratio against no jitter (the white variance alone: its maximum at the mean square)
    lr = 2.0 * (0.5 * len(d2) * (np.log(np.mean(d2)) + 1.0) - fit.fun)
    return float(np.exp(p[0])), float(np.exp(p[1])), float(np.sqrt(np.mean(R ** 2))), float(max(lr, 0.0))


def with_jitter(arc: Arc, orders: dict[int, float] | None = None) -> Arc | None:
    """The arc weighted for the timing jitter its readings show, or None when they show too little.

    Each reading is weighted by σ / sqrt(σ² + τ² ẏ²) (`reading_rates` gives
    ẏ; an axis' RMS rate where it is NaN), τ and the white noise from
    `jitter_estimate`, taken when the variance the jitter adds at the RMS
    rate is at least `JITTER_SHARE` of the white noise's, and not where the
    orders of the differences disagree (`NOISE_ORDERS_AGREE`: a fast
    tumble's leak, which grows with the rate too).  σ is the case's when the
    white noise does not contradict it (`SIGMA_CONTRADICTED`), else the white
    noise itself, as `checked_sigma` replaces a contradicted sigma; without a
    case's sigma the white noise is the arc's estimate (``sigma_white``,
    `noise_sigma_from_data`).  Without the weights the readings are weighted
    alike by their scatter, a median-based figure that a mix of still and
    fast-changing readings puts below their RMS: a right fit then fails the
    acceptance test (a held-out draw at 2.8 deg/s with 0.16 s of jitter,
    0.34 deg RMS, rejected at robust chi2/n 2.46; weighted, accepted at 1.21,
    0.11 deg RMS, docs/design/smoother.md).  ``orders``: the arc's `noise_estimates` when the caller has them.
    """
    orders = noise_estimates(arc) if orders is None else orders
    if orders and max(orders.values()) > NOISE_ORDERS_AGREE * min(orders.values()):
        return None                   # the differences hold the signal's leak (a fast tumble), not only noise
    est = jitter_estimate(arc, noise_sigma_from_data(arc, orders))
    if est is None:
        return None
    white, tau, rms_rate, lr = est
    if (tau * rms_rate) ** 2 < JITTER_SHARE * white ** 2 or lr < JITTER_LR:
        return None
    changes: dict = {"jitter_s": tau}
    if arc.sigma is None:
        base = changes["sigma_white"] = white
        told = "the case gives no sigma: the white noise's is used"
    elif white > SIGMA_CONTRADICTED * arc.sigma:
        base = changes["sigma"] = white
        changes["sigma_stated"] = arc.sigma
        told = f"the white noise is {white / arc.sigma:.2f}x the case's sigma ({arc.sigma:.3g}) and replaces it"
    else:
        base = arc.sigma
        told = f"the case's sigma {arc.sigma:.3g} kept"
    rates = reading_rates(arc)
    for a in range(3):
        sel = (arc.axis == a) & ~np.isfinite(rates)
        known = rates[(arc.axis == a) & np.isfinite(rates)]
        rates[sel] = np.sqrt(np.mean(known ** 2)) if len(known) else rms_rate
    changes["weight"] = base / np.sqrt(base ** 2 + (tau * rates) ** 2)
    changes["sigma_warning"] = (
        f"the readings show {1e3 * tau:.0f} ms of timing jitter: their scatter grows with how fast each changes "
        f"({white:.3g} sensor units where still, {np.sqrt(white ** 2 + (tau * rms_rate) ** 2):.3g} at the RMS rate "
        f"{rms_rate:.3g} units/s); each reading is weighted by its own noise ({told})")
    return replace(arc, **changes)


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
    """The arc with the case's sigma, or with the readings' own where they contradict it, weighted for the
    timing jitter its readings show (`with_jitter`) when they show it.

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
    est = noise_estimates(arc)
    jittered = with_jitter(arc, est)
    if jittered is not None:
        return jittered
    if arc.sigma is None:
        return arc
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
