"""How well an estimate's attitude is determined, and a warning when it is not.

A single-axis magnetometer senses the body field; a rotation about the field
direction leaves every instantaneous reading unchanged, and only the dynamics
(the field turning along the orbit, the torques it makes) carry that rotation
across an arc.  On short arcs it is barely observable: a quick study's bound
was 1 deg at 300 s and 0.04 deg at 600 s.  An estimate there can fit the
readings at the noise level and still be degrees off, so the tool says so
instead of returning a confident-looking answer.

`assess` reads the attitude covariance each method already returns (the
smoother's from its information matrix, the filter's from its Riccati
recursion) at every reading: the 1-sigma about its weakest axis, that axis'
angle to the body field, and, for the smoother, how correlated the scale is
with the offsets.  It calls the estimate *weakly determined* when more than
`WEAK_FRACTION` of the readings have a weakest-axis 1-sigma above
`WEAK_SIGMA_DEG`: 1 deg, the short-arc bound above, and half the ~2 deg the
published filter reached (a pointing error a flare validation can still see).
For the batch smoother, which uses all of the arc, that is the arc's
observability; a filter's forward pass can be weak where the arc is not.
A reporting threshold, not an estimation setting: it changes no result, so it
is not a case key (a new key would also change every sweep run's input hash).
"""

from __future__ import annotations

import numpy as np

from . import attitude as att
from .arc import Arc
from .results import Estimate

#: Weakest-axis attitude 1-sigma (deg) above which a reading counts as weakly determined.
WEAK_SIGMA_DEG = 1.0
#: Fraction of an arc's readings whose weakest-axis sigma may exceed the limit before the arc is called weak.
WEAK_FRACTION = 0.10
#: |correlation| of k with an offset above which k and ΔB are reported as not separately determined.
K_OFFSET_CORRELATION_LIMIT = 0.99
#: Arc length (s) from which a weak attitude is not the arc's shortness: twice the 600 s that pinned the
#: reference spacecraft to 0.04 deg.  Past it the rotation about the field direction rides on the modelled
#: torques alone, and the linearised sigma can be far too small (varied-missions sweep, a near-spherical
#: 1U whose dipole swings it like a compass needle: 2.5 deg claimed, 113 deg off, white residuals).
LONG_ARC_S = 1200.0


def weak_axis(cov_att_rad2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per reading, the attitude 1-sigma about the weakest axis (deg) and that axis (body), of finite
    attitude-error covariances (N, 3, 3) rad²."""
    cov = 0.5 * (cov_att_rad2 + np.swapaxes(cov_att_rad2, 1, 2))
    lam, vec = np.linalg.eigh(cov)
    return np.degrees(np.sqrt(np.maximum(lam[:, -1], 0.0))), vec[:, :, -1]


def assess(est: Estimate, arc: Arc, weak_sigma_deg: float = WEAK_SIGMA_DEG) -> dict:
    """Observability figures of an estimate and, when it is weak, a one-line ``warning``.

    Returned keys: ``weak_axis_sigma_deg`` (median, p90, max over the readings
    of the 1-sigma about the weakest axis), ``weak_axis_to_field_deg`` (median
    angle between that axis and the body field, 0-90), ``fraction_above_limit``,
    ``limit_deg``, ``verdict`` ("well determined" or "weakly determined") and
    ``warning`` (None or the sentence for params.json and the terminal).
    """
    cov = np.asarray(est.cov_att_rad2, dtype=float)
    ok = np.all(np.isfinite(cov), axis=(1, 2)) & np.all(np.isfinite(est.q), axis=1)
    out: dict = {"limit_deg": float(weak_sigma_deg), "warning": None}
    if not np.any(ok):
        out["verdict"] = "unknown (no finite attitude covariance)"
        return out
    sig, weak = weak_axis(cov[ok])                                   # body axes (θ: q_est = q(θ) ⊗ q_true)
    b_gcrf, _ = arc.env_at(est.t_s[ok])
    b_body = att.rotate(est.q[ok], b_gcrf)
    b_hat = b_body / np.linalg.norm(b_body, axis=1, keepdims=True)
    to_field = np.degrees(np.arccos(np.clip(np.abs(np.sum(weak * b_hat, axis=1)), 0.0, 1.0)))
    frac = float(np.mean(sig > weak_sigma_deg))
    out.update({
        "weak_axis_sigma_deg": {"median": float(np.median(sig)), "p90": float(np.percentile(sig, 90)),
                                "max": float(sig.max())},
        "weak_axis_to_field_deg": float(np.median(to_field)),
        "fraction_above_limit": frac,
    })
    corr = est.stats.get("k_offset_correlation_max")
    weak_arc = frac > WEAK_FRACTION
    out["verdict"] = "weakly determined" if weak_arc else "well determined"
    parts = []
    if weak_arc:
        parts.append(f"the attitude is weakly determined: {100 * frac:.0f} % of the readings have a "
                     f"1-sigma above {weak_sigma_deg:g} deg about their weakest axis (median "
                     f"{out['weak_axis_sigma_deg']['median']:.2g} deg, {out['weak_axis_to_field_deg']:.0f} deg "
                     f"from the field direction)")
    if corr is not None and corr > K_OFFSET_CORRELATION_LIMIT:
        parts.append(f"k and the offsets are {corr:.3f} correlated (k and the bias are not separately determined)")
    if parts:
        if weak_arc and arc.duration_s >= LONG_ARC_S:
            tail = (f"; over {arc.duration_s / 60:.0f} min the rotation about the field is carried only by the "
                    f"modelled torques: the sigma is a linearised bound, and attitudes far from this one may fit "
                    f"the readings as well")
        else:
            tail = "; a longer arc would pin them"
        out["warning"] = "; ".join(parts) + tail
    return out


def qualified_status(status: str, success: bool, obs: dict) -> str:
    """The status of a trusted result that `assess` found weakly determined, qualified as such.

    Not a confident answer, so it says so where a reader looks first (params.json's status, the report's
    table, the sweep tables; the AEM does not carry the status), as an ambiguous one does; the warning
    says why.  On the varied-missions sweep's 1U draw 1 (2026-12-22) the answer was 73 deg RMS off with
    a 6.4-deg median sigma, its status a plain Solve_Succeeded.  Failed results, ambiguous ones and
    well-determined ones keep their status.
    """
    if not success or obs.get("verdict") != "weakly determined" or "ambiguous" in status:
        return status
    return f"{status} (weakly determined: median 1-sigma {obs['weak_axis_sigma_deg']['median']:.2g} deg about " \
           f"the weakest axis)"
