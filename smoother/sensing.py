"""The sensing axes beyond the interface's one-k model: per-axis gains and non-orthogonal axes, from the fit.

The interface's readings are ``y = k ((A B)[axis] + ΔB[axis])``: one scale for the three axes, each along its
body axis.  An uncalibrated three-axis magnetometer departs from that: a gain of its own per axis and axes a
little off orthogonal and off the body axes.  Here axis a reads ``k ((T A B)[a] + ΔB[a])``, the sensing matrix
T = I + δ with T_xx = 1 (k is the x axis's scale) and its eight other entries δ free under a Gaussian prior
(`_prior_information`).  With δ = 0 the model is the interface's.  A common rotation of the three axes would
be the attitude's if the body frame were not also the inertia's: the dynamics tell it, weakly on a short or
slow arc, where its prior (`ROTATION_PRIOR_RAD`) holds the body frame at the sensing axes'.

T is not an unknown of the NLP: it is fitted to the answer by Gauss-Newton steps of δ with every unknown of
the NLP profiled out (`score`: the residuals' Jacobian D with respect to δ, projected off the NLP's own
directions in the constraints' null space), each followed by a re-solve of the NLP from the answer with the
readings' axis selectors replaced by T's rows (`with_sensing`, `Arc.sensing_rows`: the model then is T's
exactly, with the offsets the solution holds those of T⁻¹).  At δ = 0 the step's chi-square, the score, is
chi-square with eight degrees of freedom when the one-k model holds; `smoother.adapt_sensing` calibrates only
where it is far beyond that (`SCORE_MIN`) and keeps the calibration only where it removes most of the fit's
excess chi-square (`EXCESS_REMOVED`).  The attitude's covariance gains δ's share (`consider_columns`), so the sigma
holds the calibration's own uncertainty.  docs/design/smoother.md has the measurements.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from . import attitude as att
from .covariance import covariance_root, linearisation
from .nlp import Solution, _p_slice, _run_solver, hat_weights

#: (row, column) of T of each entry of δ: all but T_xx, which k holds.
_ENTRIES = ((0, 1), (0, 2), (1, 0), (1, 1), (1, 2), (2, 0), (2, 1), (2, 2))
#: The names of δ, T's free entries (T - I but T_xx).
PARAMETERS = tuple(f"T_{'xyz'[i]}{'xyz'[j]}" + ("-1" if i == j else "") for i, j in _ENTRIES)
#: The prior sigma of δ's symmetric part (gains and the axes' non-orthogonality): 5 % of gain, ~3 deg between
#: axes, well beyond a magnetometer's own.
PRIOR_SIGMA = 0.05
#: The prior sigma of δ's antisymmetric part, a common rotation of the three axes off the body axes in which
#: the inertia is given (their mounting), rad: 1 deg.  Only the dynamics tell it from the attitude, weakly on
#: a short or slow arc; there the prior holds the body frame at the sensing axes', as the interface has it.
ROTATION_PRIOR_RAD = np.radians(1.0)


def _prior_information() -> np.ndarray:
    """The prior's information matrix (n_δ, n_δ) on δ: the symmetric part's entries with `PRIOR_SIGMA`, the
    antisymmetric part's three with `ROTATION_PRIOR_RAD`."""
    n = len(_ENTRIES)
    col = {e: i for i, e in enumerate(_ENTRIES)}

    def part(i, j, sign):               # (δ_ij + sign δ_ji) / 2 as a row over δ's entries
        row = np.zeros(n)
        for (a, b), f in (((i, j), 0.5), ((j, i), 0.5 * sign)):
            if (a, b) in col:
                row[col[(a, b)]] += f
        return row

    sym = [part(i, j, 1.0) for i in range(3) for j in range(i, 3) if (i, j) != (0, 0)]
    rot = [part(i, j, -1.0) for i, j in ((1, 2), (2, 0), (0, 1))]
    S, R = np.array(sym), np.array(rot)
    return S.T @ S / PRIOR_SIGMA ** 2 + R.T @ R / ROTATION_PRIOR_RAD ** 2


#: The score (chi-square of 8 dof under the one-k model) above which the answer is calibrated.  Its 99.99 %
#: point is 31.8; model errors the score sees too (unmodelled field and torques leave residuals that follow the
#: field a little) are measured in docs/design/smoother.md.
SCORE_MIN = 100.0
#: Re-solves at most; the steps shrink by ~10x each on the arcs measured.
MAX_STEPS = 4
#: A step of δ below this many of its own sigmas in every entry ends the iteration.
STEP_SIGMAS = 0.1
#: A calibration is kept only when it removes at least this share of the one-k fit's robust chi2/n excess over
#: 1.  Where the misfit is the sensing axes' it removes nearly all of it (a 1 % gain error: 1.14 -> 1.014; 1 deg
#: of tilt: 2.49 -> 1.012); a wrong answer's residuals can follow the body field too and score high, but the
#: calibration then explains little of them (holdout-combined draw 12, a 3U 5 deg off: score 86-90, robust
#: chi2/n 1.29 -> 1.284, and 5.0 -> 7.7 deg off had it been kept).
EXCESS_REMOVED = 0.25
#: |δ| beyond this is no sensing error a magnetometer has (20 % of gain, ~11 deg of tilt): not adopted.
DELTA_MAX = 0.2


def matrix(delta: np.ndarray) -> np.ndarray:
    """The sensing matrix T (3, 3) of δ (n_δ,)."""
    T = np.eye(3)
    for (i, j), d in zip(_ENTRIES, delta):
        T[i, j] += d
    return T


def _kernel_slope(r: np.ndarray, delta: float | None) -> np.ndarray:
    """e'(r) of the readings' residual root (`nlp._pseudo_huber_root`; 1 without the robust kernel)."""
    if delta is None:
        return np.ones_like(r)
    a = np.sqrt(1.0 + (r / delta) ** 2)
    return np.sqrt((1.0 + a) / 2.0) / a


def _design(sol: Solution, arc, robust: bool) -> np.ndarray:
    """D (n_rows, n_δ), the Jacobian of the NLP's residual vector E with respect to δ at ``sol`` (``robust``: the
    readings' rows through the pseudo-Huber root).

    A reading of axis a is ``k T[a] · A B + T[a] · c`` (`Arc.sensing_rows`, c the solution's offsets at its
    time), so ∂ŷ/∂T[a, j] = k (A B)_j + c_j; the offsets' part lies in the span of the offsets' own unknowns
    and the projection in `score` removes it, but D is the whole derivative (the finite-difference test).
    """
    lin = linearisation(sol)
    n_rows = lin["J"].shape[0]
    prob, lay = sol.problem, sol.layout
    flat = np.flatnonzero((lay.reading >= 0).ravel())        # rows of E: the slots in (M, S) C order
    ridx = lay.reading.ravel()[flat]
    # the NLP's own field and offsets at the slots: the model field there plus the field error, and the offsets,
    # both held over each shooting interval at its middle (`nlp._parameters`)
    S = lay.reading.shape[1]
    mid = 0.5 * (lay.node_t_s[:-1] + lay.node_t_s[1:])
    interval = flat // S
    b = sol.p_val[_p_slice(prob, "bs")].reshape(-1, 3)[flat]
    if sol.model.n_field:
        b = b + (hat_weights(mid, sol.model.field_knots_s) @ np.asarray(sol.f_knots, dtype=float))[interval]
    q = sol.x_slots.reshape(-1, 7)[flat, :4]
    b_body = np.asarray(att.rotate(q, b))
    offsets = (hat_weights(mid, sol.model.bias_knots_s) @ np.asarray(sol.c_knots, dtype=float))[interval]
    sigma = float(sol.p_val[_p_slice(prob, "sigma")][0])
    huber = float(sol.p_val[_p_slice(prob, "huber")][0]) if robust else None
    r = sol.e_raw.reshape(-1)[flat] / sigma
    scale = -(arc.weights()[ridx] / sigma) * _kernel_slope(r, huber)      # dE/dŷ: e = w (y - ŷ), E = root(e/σ)
    D = np.zeros((n_rows, len(PARAMETERS)))
    axis = arc.axis[ridx]
    for col, (i, j) in enumerate(_ENTRIES):
        on = axis == i
        D[flat[on], col] = scale[on] * (sol.k * b_body[on, j] + offsets[on, j])
    return D


def score(sol: Solution, arc, robust: bool = True, delta: np.ndarray | None = None) -> dict:
    """One Gauss-Newton step of δ at ``sol`` with the NLP's unknowns profiled out, and its statistics.

    With E the residual vector, J Z its Jacobian in the constraints' null space and root rootᵀ = (J Z)ᵀ(J Z)⁻¹
    mapped back (`covariance_root`), the projection Q = I - J root rootᵀ Jᵀ takes D off the NLP's directions:
    the step is -(DᵀQD)⁻¹ DᵀE (DᵀQE = DᵀE at the optimum), its covariance (DᵀQD)⁻¹, and the score
    ``EᵀD (DᵀQD)⁻¹ DᵀE`` the chi-square the step would remove, with δ's prior (`_prior_information`, about
    zero, at ``delta``: ``sol`` solved with T = I + ``delta``, default zero) added to DᵀQD and DᵀE.
    """
    lin = linearisation(sol)
    D = _design(sol, arc, robust)
    A = covariance_root(sol).T @ (lin["J"].T @ D)                # (r, n_δ)
    delta = np.zeros(len(PARAMETERS)) if delta is None else np.asarray(delta, dtype=float)
    prior = _prior_information()
    H = D.T @ D - A.T @ A + prior
    g = D.T @ lin["E"] + prior @ delta
    cov = np.linalg.inv(H)
    step = -cov @ g
    return {"step": step, "cov": cov, "score": float(-g @ step)}


def with_sensing(sol: Solution, arc, T: np.ndarray, T_old: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``sol`` (solved with the sensing matrix ``T_old``) set for T: its parameter vector with every reading's row
    of T (`Arc.sensing_rows`), and its decision vector with the offsets c turned to T⁻¹ T_old c (the same
    axes' offsets)."""
    prob, lay = sol.problem, sol.layout
    p = np.array(sol.p_val, dtype=float)
    flat = np.flatnonzero(lay.reading.ravel() >= 0)
    oh = np.zeros((lay.reading.size, 3))                        # the slots in (M, S) C order
    oh[flat] = np.asarray(T, dtype=float)[arc.axis[lay.reading.ravel()[flat]]]
    p[_p_slice(prob, "oh")] = oh.ravel()
    w = np.array(sol.w_opt, dtype=float)
    ic = prob.index["C"]
    w[ic] = (np.linalg.solve(np.asarray(T, dtype=float), T_old) @ w[ic].reshape(-1, 3).T).T.ravel()
    return p, w


def consider_columns(sol: Solution, arc, cov: np.ndarray, robust: bool = True) -> np.ndarray:
    """Columns (n_w, n_δ) to append to ``sol``'s covariance root so that it holds the uncertainty ``cov`` of δ
    too: the unknowns move by dw/dδ = -root rootᵀ Jᵀ D per unit of δ, scaled by a root of ``cov``."""
    lin = linearisation(sol)
    D = _design(sol, arc, robust)
    root = covariance_root(sol)
    A = root.T @ (lin["J"].T @ D)
    lam, V = np.linalg.eigh(np.asarray(cov, dtype=float))
    L = V * np.sqrt(np.maximum(lam, 0.0))
    return -root @ (A @ L)


def calibrated_arc(arc, record: dict):
    """``arc`` read with the sensing matrix of an adopted calibration ``record`` (`calibrate`): T and the
    covariance of its free entries, so that every later estimate holds T's uncertainty (`consider_root`)."""
    return dataclasses.replace(arc, sensing=np.asarray(record["matrix"], dtype=float),
                               sensing_cov=np.asarray(record["cov"], dtype=float))


def consider_root(sol: Solution, arc, robust: bool = True) -> np.ndarray | None:
    """The columns T's uncertainty adds to the covariance root of ``sol`` (`consider_columns`), solved with
    ``arc``'s sensing matrix held fixed; None where ``arc`` carries none (`calibrated_arc`).  A window after the
    one T was calibrated on gets the share its own readings take from T; what T's error did to the window before
    it reaches it through the arrival cost too, which these columns leave out."""
    if arc.sensing_cov is None:
        return None
    return consider_columns(sol, arc, arc.sensing_cov, robust)


def calibrate(sol: Solution, arc, sigma: float, chi2_accept: float,
              robust: bool = True) -> tuple[Solution | None, dict]:
    """The answer re-solved with the sensing matrix the readings ask for, or None where they do not.

    Returns (the calibrated solution or None, the record: the score at the answer, and where calibrated δ, T,
    δ's covariance, the steps and the re-solves' statuses).
    """
    first = score(sol, arc, robust)
    record = {"score": first["score"], "score_min": SCORE_MIN}
    if first["score"] < SCORE_MIN:
        return None, record
    delta = np.zeros(len(PARAMETERS))
    cur, info, steps, T_cur = sol, first, [], np.eye(3)
    for _ in range(MAX_STEPS):
        delta = delta + info["step"]
        if np.max(np.abs(delta)) > DELTA_MAX:
            record.update(why=f"the step reached |δ| = {np.max(np.abs(delta)):.3g}, beyond {DELTA_MAX:g}")
            return None, record
        p, w = with_sensing(cur, arc, matrix(delta), T_cur)
        w0 = np.array(cur.problem.expand_fn(w, p)).ravel()
        alt = _run_solver(cur.problem, w0, p, cur.layout, cur.model, cur.k_ref, sigma)
        chi2 = alt.chi2_robust(sigma)
        steps.append({"max_step": float(np.max(np.abs(info["step"]))), "status": alt.status,
                      "iterations": alt.iterations, "chi2_robust": chi2, "solve_s": alt.solve_s})
        if not (alt.success and np.all(np.isfinite(alt.w_opt))):
            record.update(steps=steps, why=f"a re-solve ended {alt.status}")
            return None, record
        cur, T_cur = alt, matrix(delta)
        info = score(cur, arc, robust, delta)
        if np.all(np.abs(info["step"]) < STEP_SIGMAS * np.sqrt(np.diag(info["cov"]))):
            break
    record.update(delta=delta.tolist(), matrix=matrix(delta).tolist(), cov=info["cov"].tolist(),
                  sigma=np.sqrt(np.maximum(np.diag(info["cov"]), 0.0)).tolist(), steps=steps,
                  score_after=info["score"], chi2_robust=steps[-1]["chi2_robust"],
                  solve_s=float(sum(s["solve_s"] for s in steps)))
    if record["chi2_robust"] > chi2_accept:
        record["why"] = f"the calibrated fit's robust chi2/n {record['chi2_robust']:.3g} > {chi2_accept:g}"
        return None, record
    before = sol.chi2_robust(sigma)
    record["chi2_robust_before"] = before
    if before - record["chi2_robust"] < max(EXCESS_REMOVED * (before - 1.0), 0.0) or record["chi2_robust"] >= before:
        record["why"] = (f"the calibrated fit's robust chi2/n {record['chi2_robust']:.4g} removes less than "
                         f"{EXCESS_REMOVED:g} of the one-k fit's excess over 1 ({before:.4g}): its misfit is "
                         f"not the sensing axes'")
        return None, record
    record["adopted"] = True
    return cur, record


def describe(T: np.ndarray) -> dict:
    """The sensing axes of T: each axis's gain (|row of T|, in units of k), its unit vector in body axes and
    its tilt off its body axis, deg, and the angles between the axes less 90 deg (their non-orthogonality)."""
    T = np.asarray(T, dtype=float)
    gains = np.linalg.norm(T, axis=1)
    u = T / gains[:, None]
    pairs = {"xy": (0, 1), "xz": (0, 2), "yz": (1, 2)}
    return {"gains": gains.tolist(), "axes_body": u.tolist(),
            "tilt_deg": np.degrees(np.arccos(np.clip(np.diag(u), -1.0, 1.0))).tolist(),
            "non_orthogonality_deg": {k: float(np.degrees(np.arccos(np.clip(u[i] @ u[j], -1, 1))) - 90.0)
                                      for k, (i, j) in pairs.items()}}
