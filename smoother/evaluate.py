"""Errors of an estimate against a synthetic case's truth (evaluation only; no estimator reads truth).

Attitude errors are the angle of ``q_est ⊗ q_true⁻¹`` (`attitude.error_angle_rad`);
NEES is θᵀ P⁻¹ θ with θ the small-angle error vector and P the estimate's 3x3
attitude covariance; a consistent estimator has mean NEES 3 and 95 % of its
samples below the chi-square(3) 95th percentile 7.81.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from . import attitude as att
from .results import Estimate
from .times import seconds_since

CHI2_3_95 = 7.814727903251178   # scipy.stats.chi2.ppf(0.95, 3)


@dataclass(frozen=True)
class Errors:
    """Error figures of one estimate against truth (degrees, deg/s, nT, A m², relative k)."""

    att_rms_deg: float
    att_p95_deg: float
    att_max_deg: float
    rate_rms_deg_s: float
    k_rel_err: float
    bias_rms_err_nT: float
    dipole_rms_err_Am2: float
    nees_mean: float
    nees_frac_95: float
    sigma_att_median_deg: float
    converged_1deg: bool

    def as_dict(self) -> dict:
        return asdict(self)


def truth_on(est: Estimate, truth) -> np.ndarray:
    """Indices into the truth rows of each estimate time (matched to the microsecond)."""
    t_truth = seconds_since(truth.t_utc, est.epoch0) if hasattr(truth, "t_utc") else truth.t_s
    idx = np.searchsorted(t_truth, est.t_s - 1e-6)
    idx = np.clip(idx, 0, len(t_truth) - 1)
    if np.any(np.abs(t_truth[idx] - est.t_s) > 1e-3):
        raise ValueError("the estimate's times are not rows of the truth file")
    return idx


def attitude_errors_deg(est: Estimate, truth) -> np.ndarray:
    """Attitude error angle (deg) at each estimate time."""
    idx = truth_on(est, truth)
    return np.degrees(att.error_angle_rad(est.q, truth.q[idx]))


def errors(est: Estimate, truth, k_true: float | None = None, after_s: float = 0.0) -> Errors:
    """Error figures of ``est`` against ``truth`` (telemetry.Truth), from ``after_s`` after the start."""
    idx = truth_on(est, truth)
    sel = est.t_s >= est.t_s[0] + after_s
    e = np.degrees(att.error_angle_rad(est.q, truth.q[idx]))[sel]
    de = np.degrees(est.omega_body_rad_s - truth.omega_body_rad_s[idx])[sel]
    theta = att.error_rotvec(est.q, truth.q[idx])[sel]
    P = est.cov_att_rad2[sel]
    try:
        nees = np.einsum("ni,ni->n", theta, np.linalg.solve(P, theta[..., None])[..., 0])
    except np.linalg.LinAlgError:
        nees = np.full(len(theta), np.nan)
    b_true = truth.bias_nT[idx][sel]
    m_true = truth.dipole_Am2[idx][sel]
    b_est = est.bias_nT.at(est.t_s[sel])
    m_est = est.dipole_Am2.at(est.t_s[sel])
    return Errors(
        att_rms_deg=float(np.sqrt(np.mean(e ** 2))), att_p95_deg=float(np.percentile(e, 95)),
        att_max_deg=float(np.max(e)), rate_rms_deg_s=float(np.sqrt(np.mean(np.sum(de ** 2, axis=1)))),
        k_rel_err=float(est.k / k_true - 1.0) if k_true else float("nan"),
        bias_rms_err_nT=float(np.sqrt(np.mean(np.sum((b_est - b_true) ** 2, axis=1)))),
        dipole_rms_err_Am2=float(np.sqrt(np.mean(np.sum((m_est - m_true) ** 2, axis=1)))),
        nees_mean=float(np.mean(nees)), nees_frac_95=float(np.mean(nees <= CHI2_3_95)),
        sigma_att_median_deg=float(np.degrees(np.median(est.sigma_att_rad[sel]))),
        converged_1deg=bool(np.max(e) < 1.0),
    )
