"""Attitude-independent calibration of the magnetometer scale ``k`` and offsets ``k·ΔB``.

The scalar-checking idea of TWOSTEP (Alonso & Shuster 2002, J. Astronaut.
Sci. 50(4)), with one scale instead of a full matrix: whatever the
attitude, the body field has the model's magnitude, so with readings
``y = k (B_body + ΔB) + noise`` (interface.md)

    | y(t) − c | = k |B_model(t)|,        c = k ΔB  (sensor units).

The magnetometer samples one axis a time (round robin), so no instant has
the whole vector: each axis' readings are interpolated (cubic spline through
that axis' cleaned readings) to the times of the readings of the other two
axes.  Every reading time inside the coverage of all three axes then gives
one vector ``y(t)``, and ``(k, c)`` follow from

1. the linear TWOSTEP step: ``|y|² = 2 yᵀc + k² |B|² − |c|²`` is linear in
   ``(c, k², |c|²)`` (the last taken as a free unknown);
2. a Gauss-Newton refinement of ``Σ (|y − c| − k |B|)²`` from there (a
   residual in sensor units, white to first order with the noise), with a
   soft-L1 loss against the few readings an outlier spoils.

The residual is dominated by the unmodelled field (tens of nT along the
orbit, correlated over minutes), not by the noise, so the 1-sigma of ``k``
is the Gauss-Newton covariance scaled by the residual variance *and* by the
residuals' integrated autocorrelation time (the number of readings per
independent sample).  Accuracy on the shipped cases: docs/design/ekf.md.

What it neglects: scale differences between axes and non-orthogonality (the
model has one ``k``), a bias that drifts along the arc (it fits the mean
offset), and field variation faster than the spline can follow between
same-axis readings (3 s apart; at 5 deg/s the interpolation error is
~0.1 count).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.optimize import least_squares

from .arc import Arc, noise_sigma_from_data
from .errors import SmootherError

__all__ = ["ScaleCalibration", "BodyField", "autocorrelation_time", "body_field", "calibrate_scale", "clean_axis"]


@dataclass(frozen=True)
class ScaleCalibration:
    """Result of `calibrate_scale`.

    ``k`` and ``sigma_k`` sensor units per nT; ``bias_nT`` (3,) body axes and
    ``sigma_bias_nT`` (3,); ``offsets`` (3,) ``k·ΔB`` in sensor units;
    ``residual_rms`` of ``|y − c| − k|B|`` (sensor units); ``n_used`` vector
    samples; ``n_outliers`` readings dropped before interpolating;
    ``correlation_readings`` the residuals' integrated autocorrelation time.
    Unpacks as ``k, sigma_k, bias_nT = calibrate_scale(arc)``.
    """

    k: float
    sigma_k: float
    bias_nT: np.ndarray
    sigma_bias_nT: np.ndarray
    offsets: np.ndarray
    residual_rms: float
    n_used: int
    n_outliers: int
    correlation_readings: float
    stats: dict = field(default_factory=dict)

    def _triple(self):
        return (self.k, self.sigma_k, self.bias_nT)

    def __iter__(self):
        return iter(self._triple())

    def __getitem__(self, i):
        return self._triple()[i]

    def __len__(self) -> int:
        return 3


def _lagrange_weights(t_at: np.ndarray, t_nodes: np.ndarray) -> np.ndarray:
    """Weights (M, K) of the polynomial through K nodes (M, K) evaluated at t_at (M,)."""
    K = t_nodes.shape[1]
    w = np.ones_like(t_nodes)
    for a in range(K):
        for m in range(K):
            if m != a:
                w[:, a] *= (t_at - t_nodes[:, m]) / (t_nodes[:, a] - t_nodes[:, m])
    return w


#: Robust spread (1.4826 x median) of `clean_axis`'s prediction errors, in units of their noise sigma, above which
#: the signal's own curvature is taken to dominate them: 1.02-1.19 on the shipped cases' axes, 2.6-2.9 at a
#: 0.2-Hz cadence or an 8-deg/s tumble (11-12 % of the readings dropped as outliers against the noise), 8-17 at
#: 12.4 deg/s (33-58 %).
CURVATURE_SPREAD = 1.5


def clean_axis(t_s: np.ndarray, y: np.ndarray, sigma: float, threshold: float = 6.0,
               passes: int = 4) -> np.ndarray:
    """Keep-mask (M,) of one axis' readings: drop isolated outliers by leave-one-out prediction.

    Each reading is predicted by the cubic through its two kept neighbours on
    either side (the quadratic through the three nearest at the ends), at
    the actual times; a reading off by more than ``threshold`` times the
    prediction's noise sigma (``σ sqrt(1 + Σ w²)``, w the interpolation
    weights: 1.39 σ for uniform spacing) and the worst of its ±2
    neighbourhood is dropped, and the test repeated on the rest.  Where the predictions' robust spread is
    beyond `CURVATURE_SPREAD` sigmas the cubic does not follow the signal (a fast tumble, a sparse cadence),
    and the threshold is in units of that spread instead.
    """
    keep = np.ones(len(y), dtype=bool)
    for _ in range(passes):
        idx = np.flatnonzero(keep)
        n = len(idx)
        if n < 7:
            break
        tv, v = t_s[idx], y[idx]
        j = np.arange(n)
        nb = np.stack([j - 2, j - 1, j + 1, j + 2], axis=1)
        nb[0], nb[1] = [1, 2, 3, 3], [0, 2, 3, 3]
        nb[-1], nb[-2] = [n - 2, n - 3, n - 4, n - 4], [n - 1, n - 3, n - 4, n - 4]
        w = np.empty((n, 4))
        w[2:-2] = _lagrange_weights(tv[2:-2], tv[nb[2:-2]])
        for r in (0, 1, n - 2, n - 1):   # ends: the quadratic through three neighbours
            w[r, :3] = _lagrange_weights(tv[r:r + 1], tv[nb[r:r + 1, :3]])[0]
            w[r, 3] = 0.0
        pred = np.sum(w * v[nb], axis=1)
        ratio = np.abs(v - pred) / (sigma * np.sqrt(1.0 + np.sum(w * w, axis=1)))
        spread = 1.4826 * np.median(ratio)
        if spread > CURVATURE_SPREAD:
            # the cubic does not follow the signal itself (a fast tumble, a sparse cadence): judge each
            # reading against the predictions' own robust spread, not against the noise alone
            ratio = ratio / spread
        local_max = ratio >= np.max(np.lib.stride_tricks.sliding_window_view(
            np.pad(ratio, 2, constant_values=0.0), 5), axis=1)
        drop = (ratio > threshold) & local_max
        if not drop.any():
            break
        keep[idx[drop]] = False
    return keep


#: Readings of each axis an arc must hold: the calibration's splines need them (`pipeline.build_arc`
#: refuses a shorter arc before any method runs).
MIN_AXIS_READINGS = 8


def _vectors(arc: Arc, sigma: float, max_gap_factor: float = 2.5):
    """Field vectors (M, 3) in sensor units at reading times where all three axes are covered."""
    splines, n_out, spacing = [], 0, []
    for a in range(3):
        sel = arc.axis == a
        t, y = arc.t_s[sel], np.asarray(arc.y[sel], dtype=float)
        if len(t) < MIN_AXIS_READINGS:
            raise SmootherError(f"scale calibration: expected at least {MIN_AXIS_READINGS} readings of axis "
                                f"{'xyz'[a]}, got {len(t)}")
        keep = clean_axis(t, y, sigma)
        n_out += int((~keep).sum())
        t, y = t[keep], y[keep]
        splines.append((t, CubicSpline(t, y)))
        spacing.append(np.median(np.diff(t)))
    tq = arc.t_s
    ok = np.ones(len(tq), dtype=bool)
    vec = np.empty((len(tq), 3))
    for a, (t, sp) in enumerate(splines):
        j = np.clip(np.searchsorted(t, tq), 1, len(t) - 1)
        gap = t[j] - t[j - 1]
        ok &= (tq >= t[0]) & (tq <= t[-1]) & (gap <= max_gap_factor * spacing[a])
        vec[:, a] = sp(tq)
    return tq[ok], vec[ok], arc.b_gcrf_nT[ok], n_out


def autocorrelation_time(r: np.ndarray) -> float:
    """Integrated autocorrelation time (samples) of a residual series: 1 + 2 Σ ρ_k up to the first ρ_k <= 0."""
    r = r - r.mean()
    n = len(r)
    f = np.fft.rfft(r, 2 * n)
    acf = np.fft.irfft(f * np.conj(f))[:n]
    acf /= acf[0] if acf[0] > 0 else 1.0
    neg = np.flatnonzero(acf <= 0.0)
    stop = neg[0] if len(neg) else n
    return float(max(1.0, 1.0 + 2.0 * np.sum(acf[1:stop])))


def calibrate_scale(arc: Arc, sigma: float | None = None) -> ScaleCalibration:
    """Estimate ``k`` (sensor units / nT) and the bias ΔB (nT, body) without knowing the attitude.

    ``sigma`` the reading noise (sensor units), default the arc's or one
    estimated from the data.  Needs the field magnitude to vary along the
    arc for ``k`` and ``|c|`` to separate: over 15 min (a sixth of an orbit)
    they are correlated and ``sigma_k`` says so.
    """
    sigma = float(sigma if sigma is not None else (arc.sigma or noise_sigma_from_data(arc)))
    t, yv, b_gcrf, n_out = _vectors(arc, sigma)
    if len(t) < 10:
        raise SmootherError(f"scale calibration: expected at least 10 instants covered by all three axes, "
                            f"got {len(t)}")
    bmag = np.linalg.norm(b_gcrf, axis=1)
    # 1. linear TWOSTEP: |y|^2 = 2 y.c + k^2 |B|^2 - |c|^2, unknowns (c, k^2, |c|^2), centred for conditioning
    A = np.column_stack([2.0 * yv, bmag ** 2, -np.ones(len(t))])
    rhs = np.sum(yv * yv, axis=1)
    scale = np.max(np.abs(A), axis=0)
    sol = np.linalg.lstsq(A / scale, rhs, rcond=None)[0] / scale
    c0 = sol[:3]
    k0 = float(np.sqrt(sol[3])) if sol[3] > 0 else float(np.median(np.linalg.norm(yv - yv.mean(0), axis=1) /
                                                                     np.maximum(bmag, 1.0)))
    # 2. Gauss-Newton on |y - c| - k|B| (sensor units), soft-L1 beyond 3 sigma-ish of the residual
    def res(p):
        return np.linalg.norm(yv - p[1:], axis=1) - p[0] * bmag

    f_scale = 3.0 * max(sigma, 1e-9) * 2.0
    fit = least_squares(res, np.concatenate([[k0], c0]), loss="soft_l1", f_scale=f_scale, x_scale="jac")
    p = fit.x
    r = res(p)
    J = fit.jac
    tau = autocorrelation_time(r)
    s2 = float(np.mean(r * r))
    try:
        cov = np.linalg.inv(J.T @ J) * s2 * tau
    except np.linalg.LinAlgError:
        cov = np.full((4, 4), np.inf)
    k = float(p[0])
    c = p[1:]
    bias = c / k
    # ΔB = c / k: first-order propagation of (k, c)
    G = np.column_stack([-c / k ** 2, np.eye(3) / k])
    cov_b = G @ cov @ G.T
    return ScaleCalibration(
        k=k, sigma_k=float(np.sqrt(cov[0, 0])), bias_nT=bias, sigma_bias_nT=np.sqrt(np.diag(cov_b)),
        offsets=c, residual_rms=float(np.sqrt(s2)), n_used=int(len(t)), n_outliers=n_out,
        correlation_readings=tau,
        stats={"k_linear": k0, "offsets_linear": c0.tolist(), "nfev": int(fit.nfev), "sigma_used": sigma},
    )


@dataclass(frozen=True)
class BodyField:
    """The measured field as vectors, body axes, at the reading times covered by all three axes.

    ``t_s`` (M,) s; ``b_body_nT`` (M, 3) ``(y(t) − c) / k`` from the per-axis splines of
    `calibrate_scale` (outliers dropped); ``b_gcrf_nT`` (M, 3) the model field there.
    """

    t_s: np.ndarray
    b_body_nT: np.ndarray
    b_gcrf_nT: np.ndarray


def body_field(arc: Arc, calibration: ScaleCalibration, sigma: float | None = None) -> BodyField:
    """The body-frame field vectors of an arc, calibrated with ``calibration``'s k and offsets.

    Attitude-independent: the direction ``b̂_body(t)`` fixes two of the attitude's three
    degrees of freedom at each instant, and its motion gives the body rate (up to the
    slow turning of the field in GCRF); the blind start of `smoother.ekf` builds on it.
    """
    sigma = float(sigma if sigma is not None else (arc.sigma or noise_sigma_from_data(arc)))
    t, yv, b_gcrf, _ = _vectors(arc, sigma)
    return BodyField(t_s=t, b_body_nT=(yv - calibration.offsets) / calibration.k, b_gcrf_nT=b_gcrf)
