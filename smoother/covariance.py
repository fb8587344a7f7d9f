"""The uncertainty of an NLP solution (`nlp.Solution`): its information matrix, covariance and `Estimate`.

The covariance is that of the Gauss-Newton linearisation at the answer, taken in the null space of the
constraints (the continuity of the nodes and the first quaternion's norm: `_reduced`), so the dense KKT
system is never formed: Z (n_w, r) a basis of that null space, N = (J Z)ᵀ (J Z) the information of the r
free unknowns (`_information`), and the covariance's square root Z R with R Rᵀ = N⁻¹ (`covariance_root`).
From it come every slot's attitude-error and rate covariance (`slot_covariances`), the widening for
residuals correlated in time (a Newey-West sandwich: `correlated_residuals_root`), the arrival cost that
carries a window's filtered estimate into the next (`arrival_prior`), and the `Estimate` a method hands
on (`to_estimate`).  Units and frames as in `nlp` (the unknowns scaled by its ``*_SCALE*`` constants); the
attitude error θ is the small rotation of `attitude`'s conventions, in body axes.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from . import attitude as att
from . import dynamics as dyn
from .arc import Arc
from .nlp import (
    C_SCALE, FE_SCALE_NT, M_SCALE_AM2, W_SCALE_RAD_S, Prior, Solution, _Problem, hat_weights, z0_size,
    carries_slope,
)
from .results import OUTLIER_SIGMAS, Estimate, ParameterSeries
from .sun import sun_and_light


def _theta_map(q: np.ndarray) -> np.ndarray:
    """Linear map (..., 3, 4) from a quaternion perturbation dq to the attitude error θ = 2 vec(dq ⊗ q*)."""
    qn = q / np.linalg.norm(q, axis=-1, keepdims=True)
    cols = [2.0 * np.asarray(att.multiply(np.broadcast_to(np.eye(4)[i], qn.shape), att.conjugate(qn)))[..., :3]
            for i in range(4)]
    return np.stack(cols, axis=-1) / np.linalg.norm(q, axis=-1)[..., None, None]


def _reduced(prob: _Problem, w: np.ndarray, G: sp.spmatrix) -> tuple[np.ndarray, "spla.SuperLU", np.ndarray]:
    """A basis Z (n_w, r) of the constraints' null space {dw : G dw = 0}, its dependent columns' LU, and them.

    The constraints are the continuity of every node after the first and the
    first quaternion's norm, so the dependent unknowns are the nodes 1..M and
    the first quaternion's largest component: G's block on them is block
    bidiagonal with -I on its diagonal and nonsingular.  The free unknowns
    (the first state's other components, k, offsets, dipole, torques, faces, field-error knots)
    number r = n_w - n_g, a few hundred at most, against n_w + n_g for the
    KKT system.  Z's dependent rows are the sensitivities of the nodes to the
    free unknowns, found node after node (`_node_sensitivities`); a node does
    not depend on the torques and knots after it, and those entries of Z are
    exactly zero (an LU solve left rounding noise of 1e-17 in them, which hid
    that structure from `_information`).
    """
    ix = prob.index["X"]
    q0 = ix.start + int(np.argmax(np.abs(w[ix.start:ix.start + 4])))
    dep = np.r_[q0, np.arange(ix.start + 7, ix.stop)]
    free = np.setdiff1d(np.arange(prob.n_w), dep)
    G = sp.csc_matrix(G)
    lu = spla.splu(G[:, dep].tocsc())
    Z = np.zeros((prob.n_w, len(free)))
    Z[free, np.arange(len(free))] = 1.0
    if not _node_sensitivities(Z, G, ix, q0, free):
        Z[dep] = -lu.solve(G[:, free].toarray())
    return Z, lu, dep


def _node_sensitivities(Z: np.ndarray, G: sp.csc_matrix, ix: slice, q0: int, free: np.ndarray) -> bool:
    """Fill Z's dependent rows by the continuity constraints' recursion; False (Z untouched) when G is not
    shaped as `_build` makes it: rows 7m .. 7m+6 the continuity of node m+1, Φₘ on node m and exactly -I
    on node m+1 (``W⁻¹ x_end - X[:, m+1]``), the last row the first quaternion's norm.

    With G Z = 0: the norm row gives the first quaternion's dependent component, then node by node
    Z[x_{m+1}] = Φₘ Z[x_m] + Bₘ (Bₘ: the continuity rows' columns of the other unknowns, all free).
    What an LU solve of the bidiagonal system computes, in the order that keeps the zeros exact.
    """
    M = (ix.stop - ix.start) // 7 - 1
    r = Z.shape[1]
    if G.shape[0] != 7 * M + 1 or M < 1:
        return False
    col = np.full(G.shape[1], -1)
    col[free] = np.arange(r)
    is_x = np.zeros(G.shape[1], dtype=bool)
    is_x[ix] = True
    Gx = sp.coo_matrix(G[:7 * M, ix])                     # the continuity rows on the nodes
    blk_r, blk_c = Gx.row // 7, Gx.col // 7
    own, nxt = blk_c == blk_r, blk_c == blk_r + 1
    if not np.all(own | nxt) or nxt.sum() != 7 * M or not np.all(
            (Gx.data[nxt] == -1.0) & (Gx.row[nxt] % 7 == Gx.col[nxt] % 7)):
        return False
    norm = G[7 * M].tocoo()
    if np.any(~is_x[norm.col]) or np.any(norm.col >= ix.start + 4) or q0 not in norm.col:
        return False
    piv = norm.data[norm.col == q0][0]
    others = norm.col != q0
    Z[q0] = 0.0
    Z[q0, col[norm.col[others]]] = -norm.data[others] / piv
    Phi = np.zeros((M, 7, 7))
    Phi[blk_r[own], Gx.row[own] % 7, Gx.col[own] % 7] = Gx.data[own]
    B = np.zeros((7 * M, r))
    rest = np.flatnonzero(~is_x)
    B[:, col[rest]] = G[:7 * M, rest].toarray()
    ZX = Z[ix].reshape(M + 1, 7, r)                       # a view: the nodes' rows of Z
    for m in range(M):
        ZX[m + 1] = Phi[m] @ ZX[m] + B[7 * m:7 * m + 7]
    return True


#: Rows of J per product in `_information`: long enough for BLAS, short enough that a block's columns follow
#: the arc (a 5400-s window, 1 BLAS thread: the full product 0.72 s, blocks of 512 rows 0.27 s, of 2048 0.39 s).
INFORMATION_BLOCK_ROWS = 512


def _information(J: sp.csr_matrix, Z: np.ndarray) -> np.ndarray:
    """N = (J Z)ᵀ (J Z), block of rows by block, each on the columns its rows touch.

    A reading depends on its interval's node and parameters, and a node on the
    torques and dipole knots before it only, so a block of early readings has
    most of J Z's columns exactly zero; the same sum as the full product, less
    its products of zeros (the same N to rounding).  A block's columns are a
    few contiguous runs (the first state, the knots near it, the torques and
    knots so far), added into N run by run.
    """
    r = Z.shape[1]
    N = np.zeros((r, r))
    nz = Z != 0.0
    for a in range(0, J.shape[0], INFORMATION_BLOCK_ROWS):
        Jb = J[a:a + INFORMATION_BLOCK_ROWS]
        touched = np.unique(Jb.indices)
        cols = np.flatnonzero(np.any(nz[touched], axis=0))
        if len(cols) == 0:
            continue
        Jt = sp.csr_matrix((Jb.data, np.searchsorted(touched, Jb.indices), Jb.indptr),
                           shape=(Jb.shape[0], len(touched)))
        Bb = np.asarray(Jt @ Z[np.ix_(touched, cols)])
        P = Bb.T @ Bb
        cut = np.flatnonzero(np.diff(cols) != 1) + 1
        runs = [(i, j, cols[i]) for i, j in zip(np.r_[0, cut], np.r_[cut, len(cols)])]
        for i1, j1, c1 in runs:
            for i2, j2, c2 in runs:
                N[c1:c1 + j1 - i1, c2:c2 + j2 - i2] += P[i1:j1, i2:j2]
    return N


def _inverse_root(N: np.ndarray) -> tuple[np.ndarray, bool]:
    """R (r, r) with R Rᵀ = N⁻¹, for an information matrix N = AᵀA (r, r), and whether R is upper triangular.

    N is factored on the scale of its diagonal, A's column norms (Jacobi
    scaling: its condition number drops from ~4e5 to ~2e4 on a 30-min arc,
    and the covariance agrees with a dense KKT solve to 1e-7 of the sigmas
    instead of 4e-5).  An eigenvalue below 1e-14 of the largest (a direction
    the data do not determine) is raised to that floor: its variance is
    huge, not dropped.  A well-conditioned information (the usual case) takes
    its Cholesky factor L instead, R = L⁻ᵀ (upper triangular): the same root to rounding, ~5x
    less work than the eigen-decomposition (docs/design/smoother.md).  The scaled
    matrix, its factor, the factor's inverse and R share one array (Fortran
    order, what LAPACK works in): one r x r array beside N instead of four.
    """
    d = np.sqrt(np.maximum(np.diag(N), 0.0))
    d[d == 0.0] = 1.0
    Ns = np.empty_like(N, order="F")
    np.divide(N, d[:, None], out=Ns)
    Ns /= d[None, :]
    try:
        L = scipy.linalg.cholesky(Ns, lower=True, overwrite_a=True)
        diag = np.diag(L)
        if diag.min() > 1e-6 * diag.max():            # condition number of N below 1e12
            Linv, info = scipy.linalg.lapack.dtrtri(L, lower=1, overwrite_c=1)
            if info == 0:
                R = Linv.T
                R /= d[:, None]
                return R, True
    except np.linalg.LinAlgError:
        pass
    lam, V = np.linalg.eigh(N / d[:, None] / d[None, :])
    lam = np.maximum(lam, 1e-14 * max(lam.max(), 1e-300))
    return (V / np.sqrt(lam)) / d[:, None], False


def covariance_root(sol: Solution) -> np.ndarray:
    """S (n_w, r) with S Sᵀ the covariance of the scaled unknowns (Gauss-Newton information, constraints).

    The constrained least-squares covariance (Bard 1974), the top-left block
    of inv([[JᵀJ, Gᵀ], [G, 0]]), equals Z (Zᵀ JᵀJ Z)⁻¹ Zᵀ for any basis Z of
    the constraints' null space; with Z from `_reduced` that is a dense
    r x r problem instead of a sparse KKT solve with n_w right-hand sides
    (a 1-h panels arc, n_w 2192: 8.6 s -> 1.6 s with the Jacobians; the same
    sigmas to 2e-7, docs/design/smoother.md).
    J is the Jacobian of the stacked residuals E (the readings' σ inside).
    """
    if sol.root is None:
        lin = linearisation(sol)
        sol.root = _null_space_product(lin["Z"], lin["dep"], *_inverse_root(lin["N"]))
    return sol.root


def _null_space_product(Z: np.ndarray, dep: np.ndarray, R: np.ndarray, upper: bool) -> np.ndarray:
    """Z R for a `_reduced` basis Z (n_w, r) and R (r, r): Z's free rows are the identity's, in order, so
    only its dependent rows are multiplied, by a triangular product when R is ``upper`` triangular (the
    Cholesky path of `_inverse_root`): ~a quarter of the flops of Z @ R, the same numbers to rounding."""
    free = np.setdiff1d(np.arange(Z.shape[0]), dep)
    out = np.empty((Z.shape[0], R.shape[1]))
    out[free] = R
    if upper:
        out[dep] = scipy.linalg.blas.dtrmm(1.0, R, Z[dep], side=1, lower=0)
    else:
        out[dep] = Z[dep] @ R
    return out


def linearisation(sol: Solution) -> dict:
    """The solution's linearisation, computed once: J (of E), Jx (of the slot states), the constraints g,
    Z, lu, dep (`_reduced` of G) and N = (JZ)ᵀ JZ, the information in the null space.

    The covariance and the arrival cost both need them; the arrival cost's
    weights (the late readings' zero) change neither G nor the other rows of J,
    and its information is N less the late rows' share.
    """
    if not sol.linear:
        prob = sol.problem
        J, G, Jx = prob.linear_jacobians(sol.w_opt, sol.p_val)
        Z, lu, dep = _reduced(prob, sol.w_opt, G)
        _, E = prob.residual_fn(sol.w_opt, sol.p_val)
        sol.linear.update(J=J, Jx=Jx, Z=Z, lu=lu, dep=dep, E=np.asarray(E).ravel(), N=_information(J, Z),
                          g=np.asarray(prob.g_fn(sol.w_opt, sol.p_val)).ravel())
    return sol.linear


def covariance(sol: Solution) -> np.ndarray:
    """Covariance (n_w, n_w) of the scaled unknowns (`covariance_root`)."""
    S = covariance_root(sol)
    return S @ S.T


def slot_covariances(sol: Solution, root: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Attitude-error covariance (R, 3, 3) rad² and rate sigma (R, 3) rad/s at the reading slots.

    R readings in layout order (the order of ``sol.layout.reading[reading >= 0]``);
    ``root`` the covariance's root S (`covariance_root`), so a slot's
    covariance is (Jₛ S)(Jₛ S)ᵀ with Jₛ its rows of the slot states' sparse
    Jacobian (a slot depends on its interval's first node and the parameters only).
    """
    if sol.slot_cov is not None and root is sol.root:
        return sol.slot_cov
    Jx = linearisation(sol)["Jx"]                       # (7 M S, n_w); xs is vec'd column-major: (7, M S)
    M, S = sol.layout.M, sol.layout.S
    has = (sol.layout.reading >= 0)
    xs = sol.x_slots.reshape(M * S, 7)
    T_all = _theta_map(xs[:, :4]).reshape(M, S, 3, 4)             # every slot's attitude-error map at once
    out_att = np.empty((int(has.sum()), 3, 3))
    out_w = np.empty((int(has.sum()), 3))
    o = 0
    # interval by interval: its slots depend on the same few unknowns (its first node, its copies of the
    # parameters' knots, the faces), c of them: their covariance block (c, c) from those rows of the root,
    # then each slot's (6, c) map through it (c² r + 36 c per slot flops, against 7 c r per slot for (Jₛ S))
    for m in range(M):
        slots = np.flatnonzero(has[m])
        n = len(slots)
        if n == 0:
            continue
        block = Jx[m * S * 7:(m + 1) * S * 7]                     # the interval's rows, contiguous
        cols = np.unique(block.indices)
        Js = block[:, cols].toarray().reshape(S, 7, -1)[slots]      # (n, 7, c)
        Rc = root[cols]
        C = Rc @ Rc.T
        A = np.concatenate([np.einsum("rij,rjc->ric", T_all[m, slots], Js[:, :4]),
                            Js[:, 4:]], axis=1)                     # (n, 6, c): attitude error, then rate
        cov = np.einsum("ric,cd,rjd->rij", A, C, A, optimize=True)
        out_att[o:o + n] = cov[:, :3, :3]
        out_w[o:o + n] = np.sqrt(np.maximum(np.einsum("rii->ri", cov[:, 3:, 3:]), 0.0))
        o += n
    if root is sol.root:
        sol.slot_cov = (out_att, out_w)
    return out_att, out_w


#: Columns of B on the sandwich's time grids at a time (`sandwich_middle`): ~3 G x 256 x 24 bytes of grids and
#: transforms, 66 MB for an hour of 1-Hz round-robin readings instead of 290 MB for all 1114 at once.
SANDWICH_COLUMNS = 256


def grid_step(t_s: np.ndarray, axis: np.ndarray) -> float:
    """The step of `sandwich_middle`'s time grid: a third of the median spacing of one axis's readings, the
    closest of the three axes (1 s for 1-Hz round-robin readings, 1/3 s for all three axes each second,
    jittered or not; a grid of the closest spacing of any two readings held 3.6 million steps for an hour of
    jittered all-axes readings)."""
    spacings = [np.median(np.diff(t_s[axis == a])) for a in range(3) if np.sum(axis == a) > 1]
    step = min(spacings) / 3.0 if spacings else 1.0
    return float(step) if step > 0 else 1.0


def _axis_series(g: np.ndarray, axis: np.ndarray, values: np.ndarray, n: int, shared: bool) -> np.ndarray:
    """Readings' values on a regular time grid of ``n`` cells, reading i in cell ``g[i]`` of its sensor
    ``axis``'s channel: (3, n, ...) sums (``shared``: some readings of one axis share a cell)."""
    out = np.zeros((3, n) + values.shape[1:])
    if shared:
        np.add.at(out, (axis, g), values)
    else:
        out[axis, g] = values
    return out


def sandwich_middle(t_s: np.ndarray, axis: np.ndarray, e: np.ndarray, B: np.ndarray,
                    bandwidth_s: float, inlier: np.ndarray | None = None) -> np.ndarray:
    """I + Bᵀ (Ω̂ − I) B of readings at ``t_s`` on sensor ``axis`` with normalised residuals ``e`` and rows B.

    Ω̂[i, j] = w(ℓ) γ_ab(ℓ), ℓ = t_j − t_i on the readings' time grid (`grid_step`), a, b their axes,
    γ_ab(ℓ) the mean of e_i e_j over the pairs at that lag and those axes (pairs of ``inlier`` readings only,
    when given: the γ's are pooled over the whole arc, and one outlier's e² would otherwise stand in every
    reading's variance), w the Bartlett weight
    1 − |ℓ|/(L+1) up to L = ``bandwidth_s`` (zero beyond).  By FFT correlations on the grid: the γ's, then
    (Ω̂ B)_a = Σ_b γ_ab ⋆ B_b with one transform of each axis's rows of B and one back per axis (a block of
    `SANDWICH_COLUMNS` columns at a time), and the product with axis a's rows of B, ~N r² flops in all
    (1-h arc, r = 1114: 0.7 s on one thread).
    """
    from scipy import fft

    dt = grid_step(t_s, axis)
    g = np.round((t_s - t_s[0]) / dt).astype(int)   # the readings' grid cells, closer ones than dt sharing one
    n, r = int(g.max()) + 1, B.shape[1]
    shared = len(np.unique(axis * n + g)) < len(g)            # some readings of one axis share a cell
    use = np.ones(len(g), dtype=bool) if inlier is None else np.asarray(inlier, dtype=bool)
    count = np.zeros((3, n))                    # the γ's pairs: outliers count for neither them nor the sums
    np.add.at(count, (axis[use], g[use]), 1.0)
    E = _axis_series(g, axis, np.where(use, e, 0.0), n, shared)
    L = int(min(round(bandwidth_s / dt), n - 1))
    nfft = fft.next_fast_len(n + 2 * L, real=True)
    weight = 1.0 - np.abs(np.arange(-L, L + 1)) / (L + 1.0)
    FE, FC = fft.rfft(E, nfft, axis=1), fft.rfft(count, nfft, axis=1)
    gamma = np.zeros((3, 3, 2 * L + 1))
    lags = np.r_[nfft - L:nfft, 0:L + 1]        # ℓ = -L..L in the padded transforms' circular order
    for a in range(3):
        for b in range(3):
            # γ_ab(ℓ) = Σ_t E_a(t) E_b(t+ℓ) / (pairs at that lag)
            num = fft.irfft(np.conj(FE[a]) * FE[b], nfft)[lags]
            pairs = np.round(fft.irfft(np.conj(FC[a]) * FC[b], nfft)[lags])
            gamma[a, b] = np.where(pairs > 0, num / np.maximum(pairs, 1.0), 0.0) * weight
        gamma[a, a, L] -= 1.0                                           # Ω̂ - I
    # (Ω̂ B)_a(t) = Σ_b Σ_ℓ γ_ab(ℓ) B_b(t+ℓ): a correlation, the kernel's transform conjugated
    kernel = np.zeros((3, 3, nfft))
    kernel[..., lags] = gamma
    FK = np.conj(fft.rfft(kernel, nfft, axis=2))                         # (3, 3, nfft/2+1)
    lefts = []                                  # per axis: its grid cells and B's rows summed in each
    for a in range(3):
        sel = axis == a
        cells, inv = np.unique(g[sel], return_inverse=True)
        left = np.zeros((len(cells), r))
        if len(cells) == int(sel.sum()):
            left[inv] = B[sel]
        else:
            np.add.at(left, inv, B[sel])
        lefts.append((cells, left))
    M = np.eye(r)
    for c0 in range(0, r, SANDWICH_COLUMNS):   # B's columns a block at a time: the grids hold ~3 G of them
        cols = slice(c0, min(c0 + SANDWICH_COLUMNS, r))
        Bg = _axis_series(g, axis, B[:, cols], n, shared)
        FB = fft.rfft(Bg, nfft, axis=1)                                  # (3, nfft/2+1, block)
        for a, (cells, left) in enumerate(lefts):
            if len(cells) and np.any(gamma[a]):
                OB = fft.irfft(np.einsum("bf,bfr->fr", FK[a], FB), nfft, axis=0)[cells]
                M[:, cols] += left.T @ OB
    return 0.5 * (M + M.T)


def correlated_residuals_root(sol: Solution, arc: Arc, bandwidth_s: float,
                              sigma: float) -> tuple[np.ndarray, float]:
    """The covariance root widened for serially correlated residuals (Newey & West 1987), and its widest factor.

    The model's covariance (`covariance_root`) takes the readings' errors for white noise.  What the model
    misses (a dipole that varies between its knots, a bias that drifts where the model holds it constant)
    leaves residuals correlated over seconds to minutes, and the same readings then tell less than it says.
    The sandwich covariance S (Bᵀ Ω̂ B + Bₚᵀ Bₚ) Sᵀ, with B = J S the readings' rows (Bᵀ B + Bₚᵀ Bₚ = I,
    the priors' rows Bₚ unchanged), is S (I + Bᵀ (Ω̂ − I) B) Sᵀ, Ω̂ the residuals' auto- and cross-axis
    covariances up to ``bandwidth_s`` (`sandwich_middle`).  Its eigenvalues below one are raised to one:
    the sandwich only widens (residuals a little below the noise, or a sampling wobble of Ω̂, never make
    the answer surer than the model).  White residuals leave the covariance as it is (model-consistent
    1-h arcs: largest factor 1.0001 at 100 s); docs/design/smoother.md has the measurements.  Readings
    beyond `OUTLIER_SIGMAS` of the reading ``sigma`` are left out of Ω̂'s covariances (their rows stay:
    the robust loss has already made them small): one reading 690 sigma off widened every direction of a
    600-s arc 20x (robust root e² = 4161 against ~1).
    Returns (S', the largest variance factor).
    """
    root = covariance_root(sol)
    lin = linearisation(sol)
    rows = np.flatnonzero(sol.layout.reading.ravel() >= 0)
    idx = sol.layout.reading.ravel()[rows]
    B = np.asarray(lin["J"][rows] @ root)
    inlier = np.abs(sol.e_raw.ravel()[rows] / sigma) <= OUTLIER_SIGMAS
    M = sandwich_middle(arc.t_s[idx], arc.axis[idx], np.asarray(lin["E"])[rows], B, bandwidth_s, inlier)
    mu, V = np.linalg.eigh(M)
    mu = np.maximum(mu, 1.0)
    return root @ (V * np.sqrt(mu)), float(mu.max())


def _z0_map(sol: Solution, t_s: float) -> np.ndarray:
    """Linear map A (`z0_size`, n_w): z(t) = A w of the state at node time ``t_s``, k, c(t), m(t), the faces
    and the field error f(t)."""
    prob, lay, model = sol.problem, sol.layout, sol.model
    j = int(np.argmin(np.abs(lay.node_t_s - t_s)))
    if abs(lay.node_t_s[j] - t_s) > 1e-6:
        raise ValueError(f"t = {t_s} s is not a node of the solution")
    A = np.zeros((z0_size(model), prob.n_w))
    ix = prob.index
    scale = np.array([1, 1, 1, 1, W_SCALE_RAD_S, W_SCALE_RAD_S, W_SCALE_RAD_S])
    for i in range(7):
        A[i, ix["X"].start + 7 * j + i] = scale[i]
    ks = sol.w_opt[ix["k"]][0]
    A[7, ix["k"].start] = sol.k / ks
    wc = hat_weights(np.array([t_s]), model.bias_knots_s)[0]
    for a in range(3):
        A[8 + a, ix["C"].start + a + 3 * np.arange(len(wc))] = C_SCALE * wc
    if model.dipole != "none":
        wm = hat_weights(np.array([t_s]), model.dipole_knots_s)[0]
        for a in range(3):
            A[11 + a, ix["Md"].start + a + 3 * np.arange(len(wm))] = M_SCALE_AM2 * wm
    faces = np.arange(3 * model.n_faces)
    A[14 + faces, ix["D"].start + faces] = M_SCALE_AM2
    if model.n_field:
        wf = hat_weights(np.array([t_s]), model.field_knots_s)[0]
        for a in range(3):
            A[14 + 3 * model.n_faces + a, ix["F"].start + a + 3 * np.arange(len(wf))] = FE_SCALE_NT * wf
    if carries_slope(model):
        _slope_rows(A, z0_size(model) - 3 - (3 if model.bias_integrated else 0), ix["Md"].start,
                    model.dipole_knots_s, t_s, M_SCALE_AM2)
    if model.bias_integrated:
        _slope_rows(A, z0_size(model) - 3, ix["C"].start, model.bias_knots_s, t_s, C_SCALE)
    return A


def _slope_rows(A: np.ndarray, row: int, start: int, knots_s, t_s: float, scale: float) -> None:
    """Rows ``row..row+2`` of A: a knotted 3-vector's slope over the knot interval that starts at (or holds)
    ``t_s``, (v_{j+1} - v_j) / h_j, its knots at ``start + 3 j + axis`` of w.  The next window's first interval
    starts at t_s when the windows' step is a multiple of the knot spacing (4800 and 60 s by default), else
    the two rates are of intervals offset by less than a spacing."""
    tk = np.asarray(knots_s, float)
    j = int(np.clip(np.searchsorted(tk, t_s + 1e-6, side="right") - 1, 0, len(tk) - 2))
    h = float(tk[j + 1] - tk[j])
    for a in range(3):
        A[row + a, start + 3 * (j + 1) + a] = scale / h
        A[row + a, start + 3 * j + a] = -scale / h


def arrival_prior(sol: Solution, t_s: float) -> tuple[Prior, np.ndarray]:
    """The arrival cost at node time ``t_s`` for the next window: the *filtered* estimate there.

    The next window re-uses the readings from ``t_s`` on, so the prior must
    hold only the information of the readings before ``t_s`` (and of this
    window's own arrival cost); a smoothed prior would count the overlap twice.
    Linearised at the solution: the readings from ``t_s`` on get weight zero,
    one Gauss-Newton step of the constrained problem gives the filtered mean,
    and the top-left block of the KKT inverse its covariance (Bard 1974),
    both computed in the constraints' null space (`_reduced`).
    Returns the `Prior` and the covariance (`z0_size`, same) of z in physical units; kept on the
    solution by ``t_s`` (`windows.solve_window` computes the next window's beside its own covariances).
    """
    key = float(t_s)
    if key not in sol.arrivals:
        sol.arrivals[key] = _arrival_prior(sol, key)
    return sol.arrivals[key]


def _arrival_prior(sol: Solution, t_s: float) -> tuple[Prior, np.ndarray]:
    prob = sol.problem
    late = (sol.layout.slot_t_s >= t_s - 1e-9).ravel()        # the (S, M) F-order vec = (M, S) C-order
    # with a reading's weight zero its residual and its row of J are exactly zero (e = w (y - ŷ), and the
    # robust root's derivative at 0 is finite): the same as re-evaluating with the weights changed
    # (test_null_space_covariance_and_arrival_step_equal_the_dense_kkt_solution re-evaluates), without a
    # second evaluation of J, G and g
    lin = linearisation(sol)
    rows = np.flatnonzero(late)
    keep = np.ones(lin["J"].shape[0])
    keep[rows] = 0.0
    J, E = lin["J"], lin["E"]
    g, Z, lu, dep = lin["g"], lin["Z"], lin["lu"], lin["dep"]
    # the information without the late readings: the whole window's less theirs (the overlap's rows only)
    JZ_late = np.asarray(J[rows] @ Z)
    N_early = JZ_late.T @ JZ_late                             # the late rows' information, then in place
    np.subtract(lin["N"], N_early, out=N_early)              # the rest's
    R, _ = _inverse_root(N_early)
    del N_early
    # the Gauss-Newton step of the constrained problem in the constraints' null space: a particular
    # solution of G dw = -g on the dependent unknowns, then the least-squares step along Z
    dw = np.zeros(prob.n_w)
    dw[dep] = lu.solve(-g)
    step = dw - Z @ (R @ (R.T @ (Z.T @ (J.T @ (keep * (E + J @ dw))))))
    A = _z0_map(sol, t_s)
    AS = (A @ Z) @ R
    cov = AS @ AS.T
    mean = A @ (sol.w_opt + step)
    mean[:4] /= np.linalg.norm(mean[:4])
    return Prior(mean=mean, sqrt_info=sqrt_information(cov)), cov


def sqrt_information(cov: np.ndarray, rcond: float = 1e-9) -> np.ndarray:
    """R with RᵀR the pseudo-inverse of ``cov``, computed on the correlation scale.

    Directions with (relative) variance below ``rcond`` carry no usable
    information and are dropped (the quaternion's norm direction): their
    rows of R are zero, so R stays square.
    """
    d = np.sqrt(np.maximum(np.diag(cov), 1e-300))
    corr = cov / np.outer(d, d)
    lam, V = np.linalg.eigh(corr)
    keep = lam > rcond * lam.max()
    R = np.zeros_like(cov)
    R[:keep.sum()] = (V[:, keep] / np.sqrt(lam[keep])).T / d[None, :]
    return R


def _param_series(knots_s, values, cov_block, constant) -> ParameterSeries:
    sig = np.sqrt(np.maximum(np.diag(cov_block), 0.0)).reshape(-1, 3)
    return ParameterSeries(t_s=np.asarray(knots_s, float), value=np.asarray(values, float), sigma=sig,
                           constant=constant)


def _dipole_with_faces(sol: Solution, root: np.ndarray, arc: Arc, t_s: np.ndarray,
                       q: np.ndarray) -> tuple[ParameterSeries, dict]:
    """The whole dipole at the readings (walk plus sunlit faces) with 1-sigma, and the faces' record.

    The sigma is that of the linear map from the dipole knots and face dipoles
    (the attitude's share, through the faces' cosines, is left out); ``root`` the
    covariance's square root (`covariance_root`).
    """
    ix, model = sol.problem.index, sol.model
    normals = np.asarray(model.normals, dtype=float)
    _, r = arc.env_at(t_s)
    sun, lit = sun_and_light(arc.epoch0, t_s, r)
    cosines = np.stack(dyn.panel_cosines(q, sun, lit, normals), axis=-1)       # (R, F)
    value = np.einsum("rf,fa->ra", cosines, sol.d_faces)
    W = None
    if model.dipole != "none":
        W = hat_weights(t_s, model.dipole_knots_s)                              # (R, nm)
        value = value + W @ sol.m_knots
    sig = np.empty_like(value)
    for a in range(3):
        cols = [ix["D"].start + 3 * np.arange(len(normals)) + a]
        A = [cosines]
        if W is not None:
            cols.append(ix["Md"].start + 3 * np.arange(W.shape[1]) + a)
            A.append(W)
        cols, A = np.concatenate(cols), np.hstack(A) * M_SCALE_AM2
        Rc = root[cols]
        C = Rc @ Rc.T                 # their covariance (c, c) first: R c² flops, against R c r for A Rc
        sig[:, a] = np.sqrt(np.maximum(np.sum((A @ C) * A, axis=1), 0.0))
    idd = ix["D"]
    faces = {"normals_body": normals.tolist(), "value": sol.d_faces.tolist(),
             "sigma": (np.sqrt(np.sum(root[idd] ** 2, axis=1)) * M_SCALE_AM2).reshape(-1, 3).tolist()}
    return ParameterSeries(t_s=np.asarray(t_s, float), value=value, sigma=sig, constant=False), faces


def to_estimate(sol: Solution, arc: Arc, sigma: float, method: str, stats: dict,
                correlation_s: float = 0.0, extra_root: np.ndarray | None = None) -> Estimate:
    """Turn a solution into an `Estimate` at every reading of the arc, with covariances.

    Every covariance is taken from the square root's rows (cov[I, J] = root[I] root[J]ᵀ): the
    dense n_w x n_w matrix is never formed (200 MB and ~0.7 s on a 1-h window).  ``correlation_s`` > 0:
    the root widened for the residuals' correlations up to that lag (`correlated_residuals_root`;
    ``stats["covariance_widening"]`` its largest variance factor).  ``extra_root`` (n_w, c): columns added
    to the root, the share of what the solution holds fixed (`sensing.consider_columns`).
    """
    root = covariance_root(sol)
    stats = dict(stats)
    if correlation_s > 0:
        root, widest = correlated_residuals_root(sol, arc, correlation_s, sigma)
        stats["covariance_widening"] = {"bandwidth_s": correlation_s, "largest_variance_factor": widest}
    if extra_root is not None:
        root = np.hstack([root, extra_root])

    def var(rows):                              # the variances of the unknowns ``rows``
        return np.sum(root[rows] ** 2, axis=-1)

    cov_att, sig_w = slot_covariances(sol, root)
    has = sol.layout.reading >= 0
    ridx = sol.layout.reading[has]
    order = np.argsort(ridx)
    ridx = ridx[order]
    xs = sol.x_slots[has][order]
    q = xs[:, :4] / np.linalg.norm(xs[:, :4], axis=1, keepdims=True)
    e = sol.e_raw[has][order] / arc.weights()[ridx]        # the readings' own residuals, not the weighted ones
    ix = sol.problem.index
    kref = float(sol.k / sol.w_opt[ix["k"]][0])
    ik = ix["k"].start
    ic = np.arange(ix["C"].start, ix["C"].stop)
    sigma_k = float(np.sqrt(var(ik)) * kref)
    # ΔB = c / k at each knot: delta method on the (k, c) block (scaled: k = kref ks, c = C_SCALE C),
    # g = (C_SCALE / k) e_c - (c kref / k²) e_k, so σ² = |g_c root[c] + g_k root[k]|²
    nc = len(sol.model.bias_knots_s)
    bias = sol.c_knots / sol.k
    g_c = C_SCALE / sol.k
    g_k = -sol.c_knots.reshape(-1) * kref / sol.k ** 2                      # (3 nc,) in the order of ic
    sig_b = np.sqrt(np.sum((g_c * root[ic] + g_k[:, None] * root[ik][None, :]) ** 2, axis=1)).reshape(nc, 3)
    if arc.sensing is not None:
        # the offsets the solution holds are T⁻¹ of the axes' own (`Arc.sensing_rows`): ΔB = T c / k
        T = np.asarray(arc.sensing, dtype=float)
        bias = bias @ T.T
        rows = np.einsum("ab,jbr->jar", T, g_c * root[ic].reshape(nc, 3, -1)) \
            + (g_k.reshape(nc, 3) @ T.T)[:, :, None] * root[ik][None, None, :]
        sig_b = np.sqrt(np.sum(rows ** 2, axis=2))
    bias_series = ParameterSeries(t_s=sol.model.bias_knots_s, value=bias, sigma=sig_b, constant=nc == 1)
    # how well k is told apart from the offsets (0.995 on a 300-s arc in a quick study): max |corr(k, c_j)|
    sd_k, sd_c = np.sqrt(max(var(ik), 1e-300)), np.sqrt(np.maximum(var(ic), 1e-300))
    stats["k_offset_correlation_max"] = float(np.max(np.abs(root[ic] @ root[ik]) / (sd_k * sd_c)))
    iF = ix["F"]
    field_series = (_param_series(sol.model.field_knots_s, sol.f_knots, root[iF] @ root[iF].T * FE_SCALE_NT ** 2,
                                  False) if sol.model.n_field else None)
    if sol.model.n_faces:
        dip, faces = _dipole_with_faces(sol, root, arc, arc.t_s[ridx], q)
        stats["panel_dipoles_Am2"] = faces
    elif sol.model.dipole != "none":
        im = ix["Md"]
        dip = _param_series(sol.model.dipole_knots_s, sol.m_knots,
                            root[im] @ root[im].T * M_SCALE_AM2 ** 2, sol.model.dipole == "constant")
    else:
        dip = ParameterSeries(t_s=np.array([arc.t_s[0]]), value=np.zeros((1, 3)), sigma=np.zeros((1, 3)))
    return Estimate(method=method, epoch0=arc.epoch0, t_s=arc.t_s[ridx], q=att.continuous_sign(q),
                    omega_body_rad_s=xs[:, 4:], cov_att_rad2=cov_att[order], sigma_omega_rad_s=sig_w[order],
                    k=sol.k, sigma_k=sigma_k, bias_nT=bias_series, dipole_Am2=dip, residual=e, sigma_meas=sigma,
                    status=sol.status, success=sol.success, stats=stats, field_error_gcrf_nT=field_series)
