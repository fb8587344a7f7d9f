"""Where a detector looks: its boresight in GCRF, its angle to the Sun, and a check against its counts.

Conventions: `smoother.attitude` (quaternion scalar last, body from GCRF,
``v_body = A(q) v_gcrf``).  The attitude error of an `Estimate` is the small
rotation vector θ in *body* axes with ``q_est = q(θ) ⊗ q_true``, so
``A_est = exp(−[θ×]) A_true`` and a body vector ``d`` seen in GCRF is off by
``A_trueᵀ (θ × d)`` to first order.  Hence, with P = cov(θ) (3x3, rad²):

- the direction error of the boresight ``d`` (unit, body) has variance
  ``E|θ × d|² = tr P − dᵀ P d``;
- the angle α between ``d`` and the Sun direction ``s`` (body components
  ``s_b = A_est s_gcrf``) changes by ``δα = −θ·n`` with
  ``n = (d × s_b) / |d × s_b|``, so ``σ_α² = nᵀ P n``.  At α = 0 or 180 deg
  ``n`` is undefined (the angle is not a smooth function of θ there) and the
  total perpendicular error ``sqrt(tr P − dᵀ P d)`` is reported instead.

The Sun direction is the one seen from the satellite (geocentric Sun minus
the SGP4 position; the parallax is ~3e-3 deg), the eclipse fraction the
conical-shadow one of `smoother.sun.eclipse_fraction`.

`fit_counts` compares the attitude with a detector's count rate during a
flare, the check the seed method's authors made (interface: ``[detector]
counts`` of a case, a CSV ``time_utc,counts``).  What it can and cannot say
is written in its docstring.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import CaseError
from .fileio import atomic_write, check_increasing, parse_float_columns, parse_times_column, read_csv_rows
from .times import add_seconds, format_utc

__all__ = ["Pointing", "pointing", "pointing_from_quaternions", "pointing_sigmas_deg", "pointing_from_attitude",
           "write_pointing_csv", "read_pointing_csv",
           "POINTING_HEADER", "CountFit", "fit_counts", "read_counts", "Counts", "COUNTS_HEADER"]

POINTING_HEADER = ["time_utc", "det_x", "det_y", "det_z", "sigma_det_deg", "sun_angle_deg",
                   "sigma_sun_angle_deg", "eclipse"]
COUNTS_HEADER = ["time_utc", "counts"]


# --------------------------------------------------------------------------- geometry

@dataclass(frozen=True, eq=False)
class Pointing:
    """A detector's boresight along an estimate, one row per estimate time.

    Shapes (N,) unless said: ``t_s`` s since ``epoch0`` (UTC ``datetime64[ns]``);
    ``q`` (N, 4) the estimate's body-from-GCRF quaternion (kept so that a
    tilted boresight can be re-evaluated, `fit_counts`); ``detector_axis_body``
    (3,) unit; ``det_gcrf`` (N, 3) unit boresight in GCRF; ``sigma_det_deg``
    1-sigma direction error of the boresight; ``sun_gcrf`` (N, 3) unit
    satellite-to-Sun direction; ``sun_angle_deg`` boresight-Sun angle in
    [0, 180]; ``sigma_sun_angle_deg`` its 1-sigma; ``eclipse`` fraction of the
    Sun's disk hidden by the Earth (0 sunlit .. 1 umbra).
    """

    epoch0: np.datetime64
    t_s: np.ndarray
    q: np.ndarray
    detector_axis_body: np.ndarray
    det_gcrf: np.ndarray
    sigma_det_deg: np.ndarray
    sun_gcrf: np.ndarray
    sun_angle_deg: np.ndarray
    sigma_sun_angle_deg: np.ndarray
    eclipse: np.ndarray

    @property
    def t_utc(self) -> np.ndarray:
        """UTC instants of the rows, ``datetime64[ns]`` (N,)."""
        return add_seconds(self.epoch0, self.t_s)


def _unit(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle between rows of a and b (N, 3), deg; atan2 form, accurate at 0 and 180."""
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.einsum("...i,...i->...", a, b)))


def pointing_sigmas_deg(cov_att_rad2: np.ndarray, d_body: np.ndarray, s_body: np.ndarray):
    """1-sigma (deg) of the boresight direction and of the boresight-Sun angle from the attitude covariance.

    ``cov_att_rad2`` (N, 3, 3) body axes; ``d_body`` (3,) or (N, 3) unit
    boresight; ``s_body`` (N, 3) unit Sun direction in body axes.  Returns
    (sigma_det_deg (N,), sigma_sun_angle_deg (N,)); see the module docstring.
    """
    P = np.asarray(cov_att_rad2, dtype=float)
    d = np.broadcast_to(_unit(d_body), s_body.shape)
    tr = np.trace(P, axis1=-2, axis2=-1)
    dpd = np.einsum("ni,nij,nj->n", d, P, d)
    var_det = np.maximum(tr - dpd, 0.0)
    n = np.cross(d, s_body)
    nn = np.linalg.norm(n, axis=-1)
    ok = nn > 1e-9
    n = np.where(ok[:, None], n / np.where(ok, nn, 1.0)[:, None], 0.0)
    var_sun = np.where(ok, np.einsum("ni,nij,nj->n", n, P, n), var_det)
    return np.degrees(np.sqrt(var_det)), np.degrees(np.sqrt(np.maximum(var_sun, 0.0)))


def sun_and_eclipse(tle, epoch0: np.datetime64, t_s: np.ndarray, grid_step_s: float = 10.0):
    """Unit satellite-to-Sun direction (N, 3) GCRF and eclipse fraction (N,) at ``epoch0 + t_s``.

    The orbit comes from `smoother.environment.environment_at` on a grid of
    ``grid_step_s`` and is splined (mm-level, see that module); the Sun and the
    shadow are then evaluated at every time (no interpolation of the shadow
    edge).
    """
    from .environment import environment_at
    from .sun import eclipse_fraction, sun_position_gcrf_km

    t_s = np.asarray(t_s, dtype=float)
    if len(t_s) == 0:
        return np.zeros((0, 3)), np.zeros(0)
    lo, hi = float(t_s.min()), float(t_s.max())
    grid = np.linspace(lo, hi, max(4, int(np.ceil((hi - lo) / grid_step_s)) + 1)) if hi > lo else \
        np.array([lo, lo + 1.0, lo + 2.0, lo + 3.0])
    env = environment_at(tle, epoch0, grid).interpolate(np.clip(t_s, grid[0], grid[-1]))
    sun_km = sun_position_gcrf_km(add_seconds(epoch0, t_s))
    return _unit(sun_km - env.r_gcrf_km), eclipse_fraction(env.r_gcrf_km, sun_km)


def pointing_from_quaternions(epoch0, t_s, q, d_body, cov_att_rad2, sun_gcrf, eclipse) -> Pointing:
    """A `Pointing` from arrays: ``t_s`` (N,) s since ``epoch0``; ``q`` (N, 4) body from GCRF;
    ``d_body`` (3,) boresight; ``cov_att_rad2`` (N, 3, 3) body axes; ``sun_gcrf`` (N, 3) unit; ``eclipse`` (N,).
    """
    from . import attitude as att

    q = _unit(np.asarray(q, dtype=float))
    if len(q) > 1:
        q = att.continuous_sign(q)  # so that `fit_counts` may interpolate it linearly
    d_body = _unit(np.asarray(d_body, dtype=float).reshape(3))
    n = len(t_s)
    det = _unit(np.asarray(att.rotate_inverse(q, np.broadcast_to(d_body, (n, 3)))))
    s_body = _unit(np.asarray(att.rotate(q, sun_gcrf)))
    sig_det, sig_sun = pointing_sigmas_deg(cov_att_rad2, d_body, s_body)
    return Pointing(epoch0=np.datetime64(epoch0, "ns"), t_s=np.asarray(t_s, dtype=float), q=q,
                    detector_axis_body=d_body, det_gcrf=det, sigma_det_deg=sig_det, sun_gcrf=sun_gcrf,
                    sun_angle_deg=_angle_deg(det, sun_gcrf), sigma_sun_angle_deg=sig_sun,
                    eclipse=np.asarray(eclipse, dtype=float))


def pointing(case, est) -> Pointing:
    """The boresight of ``case.detector_axis_body`` along an `Estimate`: direction, Sun angle, sigmas, eclipse.

    Raises `CaseError` when the case names no detector axis.
    """
    if case.detector_axis_body is None:
        raise CaseError(case.path, "no detector axis: set detector_axis_body in [spacecraft]")
    t_s = np.asarray(est.t_s, dtype=float)
    sun, ecl = sun_and_eclipse(case.tle, est.epoch0, t_s)
    return pointing_from_quaternions(est.epoch0, t_s, est.q, case.detector_axis_body, est.cov_att_rad2, sun, ecl)


def pointing_from_attitude(case, track) -> Pointing:
    """`pointing` from an ``attitude.csv`` read back (`smoother.outputs.AttitudeTrack`).

    The file keeps only ``sigma_att_deg`` (sqrt of the trace), not the full
    covariance, so the error is taken isotropic, P = σ²/3 E: the sigmas are
    then sqrt(2/3) σ for the direction and sqrt(1/3) σ for the Sun angle.
    Use `pointing` with the `Estimate` when it is at hand.
    """
    if case.detector_axis_body is None:
        raise CaseError(case.path, "no detector axis: set detector_axis_body in [spacecraft]")
    t_s = np.asarray(track.t_s, dtype=float)
    var = np.deg2rad(np.asarray(track.sigma_att_deg, dtype=float)) ** 2 / 3.0
    cov = var[:, None, None] * np.eye(3)
    sun, ecl = sun_and_eclipse(case.tle, track.epoch0, t_s)
    return pointing_from_quaternions(track.epoch0, t_s, track.q, case.detector_axis_body, cov, sun, ecl)


def write_pointing_csv(path: str | Path, p: Pointing) -> Path:
    """Write ``pointing.csv`` (`POINTING_HEADER`, one row per estimate time, angles in deg) atomically."""
    times = format_utc(p.t_utc).tolist()
    data = np.column_stack([p.det_gcrf, p.sigma_det_deg, p.sun_angle_deg, p.sigma_sun_angle_deg, p.eclipse])
    fmt = "%s," + ",".join(["%.9f"] * 3 + ["%.6g", "%.6f", "%.6g", "%.6g"]) + "\n"
    body = "".join(fmt % (t, *row) for t, row in zip(times, data.tolist()))
    return atomic_write(path, ",".join(POINTING_HEADER) + "\n" + body)


@dataclass(frozen=True, eq=False)
class PointingTrack:
    """A ``pointing.csv`` read back: the columns of `POINTING_HEADER` as arrays (N,) / (N, 3)."""

    path: Path
    t_utc: np.ndarray
    det_gcrf: np.ndarray
    sigma_det_deg: np.ndarray
    sun_angle_deg: np.ndarray
    sigma_sun_angle_deg: np.ndarray
    eclipse: np.ndarray


def read_pointing_csv(path: str | Path) -> PointingTrack:
    """Read a ``pointing.csv``; `CaseError` with the file line of a problem."""
    csv = read_csv_rows(path, POINTING_HEADER, what="pointing file")
    t = parse_times_column(csv, 0)
    x = parse_float_columns(csv, list(range(1, len(POINTING_HEADER))))
    check_increasing(csv, t)
    return PointingTrack(Path(path), t, x[:, 0:3], x[:, 3], x[:, 4], x[:, 5], x[:, 6])


# --------------------------------------------------------------------------- counts

@dataclass(frozen=True, eq=False)
class Counts:
    """A detector's counts read from ``time_utc,counts``: ``t_utc`` (M,) ``datetime64[ns]``, ``counts`` (M,) float."""

    path: Path | None
    t_utc: np.ndarray
    counts: np.ndarray


def read_counts(path: str | Path) -> Counts:
    """Read a count file ``time_utc,counts`` (one time bin a row; further columns ignored).

    Checked like telemetry (`smoother.telemetry`): header, times (ISO UTC,
    strictly increasing), counts finite and not negative; `CaseError` with
    the file line of the first problem.
    """
    path = Path(path)
    csv = read_csv_rows(path, COUNTS_HEADER, what="counts file")
    t = parse_times_column(csv, 0)
    c = parse_float_columns(csv, [1])[:, 0]
    if (c < 0).any():
        i = int(np.argmax(c < 0))
        raise CaseError(path, f"column 'counts': expected a count >= 0, got '{csv.rows[i][1].strip()}'",
                        int(csv.line[i]))
    check_increasing(csv, t)
    return Counts(path, t, c)


@dataclass(frozen=True, eq=False)
class CountFit:
    """What the counts say about the attitude (`fit_counts`).

    Arrays over the M' count bins used: ``t_utc``, ``counts``, ``model`` (the
    best-fit expected counts, with the best tilt), ``model_nominal`` (with the
    boresight as given), ``background`` (counts per bin), ``profile`` (the
    fitted flare profile a(t) = f(t) S(t), counts per bin for the boresight on
    the Sun, nominal fit; NaN in the shadow, where it is not seen),
    ``cos_sun`` (cos of the boresight-Sun angle, nominal), ``ratio`` =
    (counts − background) / profile (what ``cos_sun`` should explain).

    Scalars: ``correlation`` Pearson r of ``ratio`` with max(0, cos) (1 − eclipse)
    on the bins where the profile is strong (``used``, bool (M',)) with the
    nominal boresight; ``correlation_best`` the same with the best tilt;
    ``offset_deg`` the tilt angle of the boresight that best explains the
    counts and ``sigma_offset_deg`` its 1-sigma (chi-square curvature, scaled
    by the reduced chi-square when that exceeds 1); ``tilt_deg`` (2,) the tilt
    components along ``tilt_axes_body`` (2, 3) and ``tilt_cov_deg2`` (2, 2);
    ``chi2_nominal``, ``chi2_best``, ``dof``; ``grid_deg`` (G,) and
    ``chi2_grid`` (G, G) the scanned surface (rows: first tilt axis);
    ``fine_deg`` (two (21,) arrays) and ``chi2_fine`` (21, 21) the fine scan
    around the minimum (step / 5);
    ``n_knots``; ``template`` the flare template's ``t_peak_s`` (s since the
    pointing's epoch0), ``rise_s``, ``decay_s``; ``notes`` warnings (grid
    edge, poor fit, weak modulation, ...).
    """

    t_utc: np.ndarray
    counts: np.ndarray
    model: np.ndarray
    model_nominal: np.ndarray
    background: np.ndarray
    profile: np.ndarray
    cos_sun: np.ndarray
    ratio: np.ndarray
    used: np.ndarray
    correlation: float
    correlation_best: float
    offset_deg: float
    sigma_offset_deg: float
    tilt_deg: np.ndarray
    tilt_cov_deg2: np.ndarray
    tilt_axes_body: np.ndarray
    chi2_nominal: float
    chi2_best: float
    dof: int
    grid_deg: np.ndarray
    chi2_grid: np.ndarray
    fine_deg: tuple
    chi2_fine: np.ndarray
    n_knots: int
    template: dict = field(default_factory=dict)
    notes: list = field(default_factory=list)

    def summary(self) -> dict:
        """The scalars, JSON-friendly."""
        return {"correlation": self.correlation, "correlation_best": self.correlation_best,
                "offset_deg": self.offset_deg, "sigma_offset_deg": self.sigma_offset_deg,
                "tilt_deg": self.tilt_deg.tolist(), "tilt_axes_body": self.tilt_axes_body.tolist(),
                "chi2_nominal": self.chi2_nominal, "chi2_best": self.chi2_best, "dof": self.dof,
                "n_bins": int(len(self.counts)), "n_knots": self.n_knots, "template": dict(self.template),
                "notes": list(self.notes)}


def _bspline_basis(t: np.ndarray, t0: float, t1: float, n_knots: int, degree: int = 3) -> np.ndarray:
    """Cubic B-spline basis on [t0, t1] with ``n_knots`` equally spaced knots (ends included), (M, n_knots + 2)."""
    from scipy.interpolate import BSpline

    inner = np.linspace(t0, t1, n_knots)
    knots = np.concatenate([[t0] * degree, inner, [t1] * degree])
    nb = len(knots) - degree - 1
    return BSpline.design_matrix(np.clip(t, t0, t1), knots, degree).toarray().reshape(len(t), nb)


def _solve_weighted(counts: np.ndarray, X: np.ndarray, w: np.ndarray):
    """Weighted linear least squares by the normal equations (p is ~10): (coef, model, chi2)."""
    Xw = X * w[:, None]
    coef = np.linalg.solve(Xw.T @ X + 1e-12 * np.eye(X.shape[1]), Xw.T @ counts)
    model = X @ coef
    return coef, model, float(np.sum((counts - model) ** 2 * w))


def _fit_linear(counts: np.ndarray, X: np.ndarray, iterations: int = 4):
    """Poisson-weighted least squares, iterated (weights 1/model); returns (coef, model, chi2)."""
    w = 1.0 / np.maximum(counts, 1.0)
    for _ in range(iterations):
        coef, model, _ = _solve_weighted(counts, X, w)
        w = 1.0 / np.maximum(model, 1.0)
    return _solve_weighted(counts, X, w)


def flare_template(t_s: np.ndarray, t_peak_s: float, rise_s: float, decay_s: float) -> np.ndarray:
    """A flare's shape, 1 at the peak: a Gaussian rise (1-sigma ``rise_s``) and an exponential decay."""
    d = np.asarray(t_s, dtype=float) - t_peak_s
    return np.where(d < 0.0, np.exp(-0.5 * (np.minimum(d, 0.0) / rise_s) ** 2), np.exp(-np.maximum(d, 0.0) / decay_s))


def _fit_template(t_s: np.ndarray, counts: np.ndarray, g: np.ndarray):
    """Fit ``b0 + A f(t; t_peak, rise, decay) g(t)`` (Poisson weights); returns (t_peak, rise, decay)."""
    from scipy.ndimage import uniform_filter1d
    from scipy.optimize import least_squares

    sm = uniform_filter1d(counts.astype(float), 61, mode="nearest")
    i_pk = int(np.argmax(sm))
    b0 = float(np.percentile(counts, 5))
    span = float(t_s[-1] - t_s[0])
    gm = max(float(np.mean(g[g > 0])) if np.any(g > 0) else 1.0, 1e-3)
    amp = max(float(sm[i_pk] - b0), 1.0) / gm
    x0 = np.array([t_s[i_pk], np.log(max(0.05 * span, 30.0)), np.log(max(0.25 * span, 60.0)), np.log(amp),
                   b0])
    w = 1.0 / np.sqrt(np.maximum(sm, 1.0))

    def res(x):
        return (x[4] + np.exp(x[3]) * flare_template(t_s, x[0], np.exp(x[1]), np.exp(x[2])) * g - counts) * w

    lo = [t_s[0] - 0.5 * span, np.log(5.0), np.log(10.0), -10.0, -np.inf]
    hi = [t_s[-1] + 0.5 * span, np.log(10 * span), np.log(100 * span), 30.0, np.inf]
    x = least_squares(res, np.clip(x0, lo, hi), bounds=(lo, hi), x_scale="jac").x
    return float(x[0]), float(np.exp(x[1])), float(np.exp(x[2]))


def _perp_axes(d: np.ndarray) -> np.ndarray:
    """Two unit body axes perpendicular to ``d`` and to each other, (2, 3), right-handed with ``d``.

    The first is the body axis least aligned with ``d``, made perpendicular to
    it (for d = z: x then y).
    """
    a = np.eye(3)[int(np.argmin(np.abs(d)))]
    u = _unit(a - (a @ d) * d)
    return np.stack([u, np.cross(d, u)])


def fit_counts(p: Pointing, counts_t_utc: np.ndarray, counts: np.ndarray, n_knots: int | None = None,
               max_tilt_deg: float = 10.0, step_deg: float = 0.5, max_interp_s: float = 3.0,
               bin_centre_s: float | None = None, min_profile_fraction: float = 0.1) -> CountFit:
    """Fit a detector's flare counts with the boresight-Sun angle; scan a tilt of the boresight.

    Model, per count bin:
    ``c(t) = b0 + a(t) · max(0, cos α(t)) · (1 − eclipse(t))``, ``a(t) = f(t) · S(t)``
    with ``b0`` a constant background (counts per bin), α the Sun-boresight
    angle, ``f`` a flare template (Gaussian rise, exponential decay:
    `flare_template`, its peak time and time scales fitted once, with the
    nominal boresight) and ``S`` a cubic B-spline with ``n_knots`` knots
    (default one per ~600 s, at least 4) that corrects the template slowly.
    Given ``f`` the model is linear in (b0, spline coefficients) and is solved
    by Poisson-weighted least squares (weights 1/model, iterated).  The
    template carries the fast parts of the profile (a rise of minutes) that a
    coarse spline cannot follow, so the spline can stay coarser than the
    angle's modulation (the spin and nutation periods) and not absorb it.

    Pointing quantities are interpolated linearly to the bin centres
    (``time_utc + bin_centre_s``, default half the median bin spacing, as the
    simulator writes them); bins farther than ``max_interp_s`` from an
    estimate time (telemetry gaps) are dropped.

    The tilt scan rotates the body boresight by (u, v) deg about two body axes
    perpendicular to it (``tilt_axes_body``; a grid of ``step_deg`` up to
    ``max_tilt_deg``), refits b0 and the spline at each (template and weights
    held at the nominal fit, so the surface is smooth), and takes the minimum
    of chi-square, refined by a quadratic fitted to the surface around the
    grid minimum; the 1-sigma comes from its curvature (Δχ² = 1, scaled by the
    reduced chi-square when > 1).  A fine scan (step / 5, 21 x 21) around the
    coarse minimum gives the centre and the curvature.

    What this can say: whether the count modulation follows the estimated
    angle (correlation), and a body-fixed misalignment of the boresight (or an
    attitude error that is constant in body axes) well below the grid step
    when the flare is bright.  What it cannot say: anything about a rotation
    about the boresight itself (the angle does not depend on it); any part of
    the angle that varies as slowly as the spline's knot spacing, which the
    profile absorbs (so a slowly drifting attitude error is invisible);
    attitude errors that vary with time in body axes, which only add scatter
    and bias the tilt towards what they average to; and nothing when the flare
    is weak, the Sun angle barely changes, or the spacecraft is in eclipse.
    The response is assumed a pure cosine of the angle and the flare's
    spectrum constant; a wrong template shape leaks into the tilt (a reduced
    chi-square far above 1 says the model does not fit, ``notes``).  The
    sigma is statistical only.
    """
    from . import attitude as att

    t_c = np.asarray(counts_t_utc, dtype="datetime64[ns]")
    c = np.asarray(counts, dtype=float)
    if len(t_c) != len(c):
        raise ValueError("counts_t_utc and counts must have the same length")
    t_cs = (t_c - p.epoch0).astype(np.int64) / 1e9
    if bin_centre_s is None:
        bin_centre_s = 0.5 * float(np.median(np.diff(t_cs))) if len(t_cs) > 1 else 0.0
    t_mid = t_cs + bin_centre_s
    # keep the bins with an estimate time within max_interp_s on both sides
    j = np.clip(np.searchsorted(p.t_s, t_mid), 1, max(len(p.t_s) - 1, 1))
    keep = (t_mid >= p.t_s[0]) & (t_mid <= p.t_s[-1]) & (t_mid - p.t_s[j - 1] <= max_interp_s) & \
        (p.t_s[j] - t_mid <= max_interp_s)
    notes: list = []
    if keep.sum() < 20:
        raise ValueError(f"only {int(keep.sum())} count bins overlap the attitude estimate; need at least 20")
    t_mid, t_keep, c = t_mid[keep], t_c[keep], c[keep]

    def interp(y):
        return np.stack([np.interp(t_mid, p.t_s, y[:, i]) for i in range(y.shape[1])], axis=-1)

    q_i = _unit(interp(p.q))  # sign-continuous series: linear then renormalised is fine over seconds
    sun_i = _unit(interp(p.sun_gcrf))
    lit = 1.0 - np.clip(np.interp(t_mid, p.t_s, p.eclipse), 0.0, 1.0)
    s_body = _unit(np.asarray(att.rotate(q_i, sun_i)))  # Sun in body axes at each bin, (M, 3)
    d0 = p.detector_axis_body
    axes = _perp_axes(d0)

    def g_of(d_body):
        return np.maximum(s_body @ d_body, 0.0) * lit

    def tilted(u_deg, v_deg):
        rv = np.deg2rad(u_deg) * axes[0] + np.deg2rad(v_deg) * axes[1]
        return _unit(np.asarray(att.rotate_inverse(att.from_rotvec(rv), d0)))  # d rotated by rv, body axes

    g0 = g_of(d0)
    if np.count_nonzero(g0 > 0.05) < 20:
        raise ValueError("the detector hardly faces the sunlit Sun in the counts' span "
                         f"({np.count_nonzero(g0 > 0.05)} bins with cos α > 0.05): nothing to fit")
    t0, t1 = float(t_mid[0]), float(t_mid[-1])
    if n_knots is None:
        n_knots = max(4, int(round((t1 - t0) / 600.0)) + 1)
    B = _bspline_basis(t_mid, t0, t1, n_knots)
    t_peak, rise, decay = _fit_template(t_mid, c, g0)
    fB = B * flare_template(t_mid, t_peak, rise, decay)[:, None]

    def design(g):
        return np.column_stack([np.ones_like(g), fB * g[:, None]])

    coef0, model0, chi2_0 = _fit_linear(c, design(g0))
    w0 = 1.0 / np.maximum(model0, 1.0)
    grid = np.arange(-max_tilt_deg, max_tilt_deg + 0.5 * step_deg, step_deg)
    chi2 = np.full((len(grid), len(grid)), np.nan)
    for a, u in enumerate(grid):
        for b, v in enumerate(grid):
            if np.hypot(u, v) <= max_tilt_deg + 1e-9:
                chi2[a, b] = _solve_weighted(c, design(g_of(tilted(u, v))), w0)[2]
    ia, ib = np.unravel_index(np.nanargmin(chi2), chi2.shape)
    dof = int(len(c) - (1 + B.shape[1]) - 2 - 3)
    # a fine scan (step/5) over +-2 coarse steps around the coarse minimum
    fine = grid[ia] + np.arange(-10, 11) * (step_deg / 5.0), grid[ib] + np.arange(-10, 11) * (step_deg / 5.0)
    chi2_f = np.array([[_solve_weighted(c, design(g_of(tilted(u, v))), w0)[2] for v in fine[1]] for u in fine[0]])
    fa, fb = np.unravel_index(np.argmin(chi2_f), chi2_f.shape)
    # quadratic surface on the 5x5 fine neighbourhood of the minimum: its centre and curvature
    r = np.array([(fine[0][a], fine[1][b], chi2_f[a, b])
                  for a in range(max(fa - 2, 0), min(fa + 3, len(fine[0])))
                  for b in range(max(fb - 2, 0), min(fb + 3, len(fine[1])))])
    u, v, z = r[:, 0], r[:, 1], r[:, 2]
    cq, *_ = np.linalg.lstsq(np.column_stack([np.ones_like(u), u, v, u * u, u * v, v * v]), z, rcond=None)
    H = np.array([[2 * cq[3], cq[4]], [cq[4], 2 * cq[5]]])  # Hessian of chi2, per deg²
    tilt = np.array([fine[0][fa], fine[1][fb]], dtype=float)
    cov = np.full((2, 2), np.nan)
    if np.all(np.linalg.eigvalsh(H) > 0):
        t_q = np.linalg.solve(H, -cq[1:3])
        if np.all(np.abs(t_q - tilt) <= 2 * step_deg / 5.0):
            tilt = t_q
        cov = 2.0 * np.linalg.inv(H)
    else:
        notes.append("the chi-square surface is not convex near its minimum: the counts do not constrain the tilt")
    g_b = g_of(tilted(*tilt))
    coef, model, chi2_b = _fit_linear(c, design(g_b))
    red = chi2_b / max(dof, 1)
    if red > 1.0:
        cov = cov * red
    if red > 2.0:
        notes.append(f"reduced chi-square {red:.3g}: the count model does not fit well (profile shape, "
                     "response or attitude errors that vary in time); the tilt may be biased")
    off = float(np.hypot(*tilt))
    if np.all(np.isfinite(cov)):
        # sigma of |tilt| along the tilt direction; at zero tilt, the RMS of the two components
        sig_off = float(np.sqrt(tilt @ cov @ tilt) / off) if off > 1e-9 else float(np.sqrt(np.trace(cov) / 2.0))
    else:
        sig_off = float("nan")
    if np.hypot(grid[ia], grid[ib]) >= max_tilt_deg - step_deg:
        notes.append(f"the best tilt is at the edge of the {max_tilt_deg:g} deg grid: widen the scan")
    if np.isfinite(sig_off) and sig_off > max_tilt_deg / 2:
        notes.append("the chi-square surface is flat: the counts barely constrain the boresight")

    background = np.full(len(c), coef0[0])
    # the profile is seen only where the Sun is: undefined (NaN) in the shadow
    profile = np.where(lit > 0.5, np.maximum(fB @ coef0[1:], 0.0), np.nan)
    strong = np.nan_to_num(profile) >= min_profile_fraction * max(float(np.nanmax(profile)), 1e-12)
    pos = np.nan_to_num(profile) > 0
    ratio = np.where(pos, (c - background) / np.where(pos, profile, 1.0), np.nan)
    used = strong & (lit > 0.5) & np.isfinite(ratio)
    prof_b = np.maximum(fB @ coef[1:], 0.0)
    ratio_b = np.where(prof_b > 0, (c - coef[0]) / np.where(prof_b > 0, prof_b, 1.0), np.nan)

    def pearson(x, y):
        m = used & np.isfinite(x)
        if m.sum() < 3 or np.std(x[m]) == 0 or np.std(y[m]) == 0:
            return float("nan")
        return float(np.corrcoef(x[m], y[m])[0, 1])

    cos0 = s_body @ d0
    if used.sum() and np.std(cos0[used]) < 0.02:
        notes.append(f"the Sun angle barely changes (std of cos = {np.std(cos0[used]):.3g}): "
                     "the profile and the angle are hardly separable")
    return CountFit(t_utc=t_keep, counts=c, model=model, model_nominal=model0, background=background,
                    profile=profile, cos_sun=cos0, ratio=ratio, used=used, correlation=pearson(ratio, g0),
                    correlation_best=pearson(ratio_b, g_b), offset_deg=off, sigma_offset_deg=sig_off,
                    tilt_deg=tilt, tilt_cov_deg2=cov, tilt_axes_body=axes, chi2_nominal=chi2_0,
                    chi2_best=chi2_b, dof=dof, grid_deg=grid, chi2_grid=chi2,
                    fine_deg=(fine[0], fine[1]), chi2_fine=chi2_f, n_knots=int(n_knots),
                    template={"t_peak_s": t_peak, "rise_s": rise, "decay_s": decay}, notes=notes)
