"""Named results of an estimator run; computation and presentation meet here only.

Frames and conventions: see `smoother.attitude` (quaternion scalar last,
body from GCRF; rates in body axes).  Arrays carry their units in their names.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

#: a residual beyond this many reading sigmas counts as an outlier in `Estimate.residual_inliers`
OUTLIER_SIGMAS = 5.0


@dataclass(frozen=True)
class ParameterSeries:
    """A 3-vector parameter (bias nT or dipole A m^2), constant or piecewise linear in time.

    ``t_s`` (M,) knot times since the arc start (M = 1 and ``constant`` for a
    constant); ``value`` (M, 3) and ``sigma`` (M, 3) the estimate and its 1-sigma.
    """

    t_s: np.ndarray
    value: np.ndarray
    sigma: np.ndarray
    constant: bool = True

    def at(self, t_s: np.ndarray) -> np.ndarray:
        """Value at times ``t_s`` (N,) -> (N, 3), linear between knots, held outside."""
        t_s = np.atleast_1d(np.asarray(t_s, dtype=float))
        if self.constant or len(self.t_s) == 1:
            return np.broadcast_to(self.value[0], (len(t_s), 3)).copy()
        return np.stack([np.interp(t_s, self.t_s, self.value[:, i]) for i in range(3)], axis=-1)

    def sigma_at(self, t_s: np.ndarray) -> np.ndarray:
        """1-sigma at times ``t_s`` (N,) -> (N, 3), interpolated like `at`."""
        t_s = np.atleast_1d(np.asarray(t_s, dtype=float))
        if self.constant or len(self.t_s) == 1:
            return np.broadcast_to(self.sigma[0], (len(t_s), 3)).copy()
        return np.stack([np.interp(t_s, self.t_s, self.sigma[:, i]) for i in range(3)], axis=-1)


@dataclass
class Estimate:
    """What one method estimated over one arc.

    Shapes: N telemetry times inside the arc.

    - ``t_s`` (N,) seconds since ``epoch0`` (UTC ``datetime64[ns]``)
    - ``q`` (N, 4) body-from-GCRF quaternion, scalar last
    - ``omega_body_rad_s`` (N, 3)
    - ``cov_att_rad2`` (N, 3, 3) covariance of the small-angle attitude error
      θ with ``q_est = q(θ) ⊗ q_true``; ``sigma_att_rad`` (N,) = sqrt(trace)
    - ``sigma_omega_rad_s`` (N, 3)
    - ``k`` and ``sigma_k`` (sensor units per nT)
    - ``bias_nT``, ``dipole_Am2``: `ParameterSeries`; ``field_error_gcrf_nT`` the estimated field the
      IGRF misses (GCRF axes) when the method estimates it, else None
    - ``residual`` (N,) measured minus modelled reading, sensor units
    - ``sigma_meas`` the 1-sigma reading noise used (given or estimated)
    - ``status`` a solver status word; ``success`` whether the result is trusted
    - ``stats`` timings (s), iterations, chi-square, cost history, warnings, events
    """

    method: str
    epoch0: np.datetime64
    t_s: np.ndarray
    q: np.ndarray
    omega_body_rad_s: np.ndarray
    cov_att_rad2: np.ndarray
    sigma_omega_rad_s: np.ndarray
    k: float
    sigma_k: float
    bias_nT: ParameterSeries
    dipole_Am2: ParameterSeries
    residual: np.ndarray
    sigma_meas: float
    status: str
    success: bool
    stats: dict = field(default_factory=dict)
    field_error_gcrf_nT: ParameterSeries | None = None
    reading_weight: np.ndarray | None = None        # (N,) sigma over each reading's own noise (`Arc.weights`)

    @property
    def sigma_att_rad(self) -> np.ndarray:
        """RMS attitude error angle (rad): sqrt of the trace of the 3x3 covariance."""
        return np.sqrt(np.trace(self.cov_att_rad2, axis1=-2, axis2=-1))

    @property
    def residual_rms(self) -> float:
        """RMS of the reading residuals, sensor units."""
        return float(np.sqrt(np.mean(self.residual ** 2)))

    def residual_inliers(self, clip: float = OUTLIER_SIGMAS) -> tuple[float, int] | None:
        """RMS of the residuals within ``clip`` reading sigmas (sensor units; each reading's own sigma where
        they are weighted, ``reading_weight``), and how many lie beyond.

        The plain RMS is the outliers' on telemetry with a few wild readings (the shipped 24-h case:
        4.57 counts at a 1.04-count sigma, from 0.2 % of the readings at ~200 sigma).  None when
        there are no residuals or no positive, finite reading sigma to clip at.
        """
        if not len(np.atleast_1d(self.residual)) or not (np.isfinite(self.sigma_meas) and self.sigma_meas > 0):
            return None
        r = np.abs(np.asarray(self.residual, dtype=float))
        w = 1.0 if self.reading_weight is None else self.reading_weight    # a jittered reading's own sigma
        keep = r * w <= clip * self.sigma_meas
        return (float(np.sqrt(np.mean(r[keep] ** 2))) if np.any(keep) else float("nan")), int(np.sum(~keep))
