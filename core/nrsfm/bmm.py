"""Prior-free block-matrix method (BMM) of Dai, Li & He for NRSfM factorisation.

Reference
---------
Y. Dai, H. Li, M. He, "A simple prior-free method for non-rigid structure-from-motion
factorization", CVPR 2012, pp. 2018-2025 (extended: IJCV 107(2), 2014).

The model (conventions of `skel.nrsfm.common`)
----------------------------------------------
Each frame's shape is a combination of K basis shapes, ``S_f = sum_k l_fk B_k`` (3 x P), seen by
scaled orthographic cameras, ``uv[c, f] ~ R_cf S_f + t_cf``. The centred measurement matrix W
(2CF x P, frame-major) then has rank 3K: ``W = Pi B`` with the camera-frame blocks of ``Pi``
(2CF x 3K) equal to ``[l_f1 R_cf, ..., l_fK R_cf]`` and ``B`` (3K x P) the stacked basis. All C
cameras of a frame share that frame's shape; every camera of every frame is its own 2 x 3 block.

The algorithm
-------------
1. Translations and the centred, filled W (`common.centre`); the rank-3K factorisation
   ``W ~ Pi_hat B_hat`` (`common.low_rank`), whitened (columns of ``Pi_hat`` made orthonormal,
   which only changes the coordinates of the corrective matrix). ``Pi = Pi_hat G`` for an
   unknown invertible G (3K x 3K); only one column triple ``G_k`` (3K x 3) is needed.
2. Rotations. Every 2-row block ``m_1, m_2`` of ``Pi_hat`` must give orthogonal rows of equal
   norm, ``m_i G_k = l R_cf``: two linear equations in ``Q = G_k G_k^T``::

       m_1 Q m_1^T - m_2 Q m_2^T = 0,    m_1 Q m_2^T = 0.

   Their solutions form a (2K^2 - K)-dimensional space (Xiao et al.'s ambiguity) in which the
   wanted Q is PSD of rank 3. Dai et al. pick it by trace minimisation (an SDP solved with
   SeDuMi/SDPT3) and polish ``G_k`` by a non-linear fit. Without an SDP solver this module takes
   a practical route to the same point: starts are the eigenvectors of the stacked constraints'
   normal matrix with the smallest eigenvalues (the least-squares Q of the linear system; with
   real data the smallest one is close to the rank-3 PSD solution), each cut to its rank-3 PSD
   part, the same moved by alternating projections onto a rank-3 PSD member of the null space
   (which is exact for noise-free data, where the smallest eigenvector is an arbitrary member),
   and the rigid (Tomasi-Kanade) upgrade of the three leading columns. All are raced for a few
   Levenberg-Marquardt steps on the scale-invariant residuals
   ``(|r_1|^2 - |r_2|^2) / (|r_1|^2 + |r_2|^2)`` and ``2 r_1.r_2 / (|r_1|^2 + |r_2|^2)`` of
   ``r_i = m_i G_k``; the lowest cost is polished to convergence. Then ``R_cf`` is the nearest
   scaled orthographic 2 x 3 to ``Pi_hat_cf G_k`` (`common.scaled_orthographic`), divided per
   frame by that frame's mean camera scale (a per-frame scale is not observable apart from the
   coefficients, which take it). On the four standard sequences this reproduces the rotation
   errors Dai et al. report (Akhter's measure, the spectral norm of the 2 x 3 difference after one
   alignment: drink 0.0071 and stretch 0.0676 as theirs, pickup 0.118 against their 0.121, yoga
   0.098 against 0.088); random starts only add local minima.
3. Shape, the block-matrix step: the free shapes S (3F x P) minimising the nuclear norm of the
   reshuffled ``S#`` (F x 3P, row f = [x_f, y_f, z_f] of frame f) subject to fitting the visible
   entries, ``W = R S`` in the least-squares sense (missing entries weight 0). Solved by ADMM:
   the data set is affine and separates per frame and point (a 3 x 3 eigendecomposition computed
   once fixes the directions the cameras see; the others, the depth for one camera, all three
   for an unseen point, are free); the proximal step is singular value thresholding through the
   3P x 3P Gram matrix, so an iteration costs O(F P^2); the penalty adapts by residual
   balancing. The result is projected on rank K (Dai's last step). Options:
   ``shape="rank"`` continues by alternating projections between the data set and the rank-K
   matrices (the fixed-rank variant); ``reweight=n`` adds n rounds of the log-det heuristic
   (weighted nuclear norm, weights ``eps / (s_i + eps)`` from the previous singular values; with
   exact rotations it recovers the depth much better, on the complete sequences it gives drink
   0.0228, pickup 0.1703, yoga 0.1368, stretch 0.0979, but it is worse with missing entries).
   Dai et al. use fixed-point continuation on the penalised form; with the same rotations both
   give the same shapes (checked: yoga 0.1377 FPC against 0.1384 here).
4. Missing entries: steps 2-3 are repeated (at most ``fill_iter`` rounds), the unseen entries
   of W replaced by the current reprojection and the translations re-estimated from the filled
   tracks, until the fill changes by less than ``fill_tol`` of the tracks' RMS. The single
   rank-(3K+1) imputation of `common.centre` is not enough when 3K+1 approaches the number of
   seen points per frame (drink, K = 12, 20% missing: 0.066 after one round, 0.027 after four).
5. Refinement (``refine``), alternating least squares on the visible entries over the per
   camera-frame scaled orthographic cameras (rotation, scale and translation: two Gauss-Newton
   steps on the rotation manifold each) and a rank-K model (coefficients F x K and basis
   K x P x 3, both exact linear least squares), until the RMS decreases by less than
   ``refine_tol`` relatively or ``refine_iter`` iterations.

   ``refine="cameras"`` (default) keeps the refined cameras and recomputes the shapes by step 3:
   the orthonormality constraints of step 2 hold to first order along the 3(K - 1) directions
   ``R_f -> R_f exp([sum_k l_fk m_k]x)`` (a rotation linear in the coefficients, which trades
   against deformation), so noise moves the rotations by O(sqrt(noise)): on rank-K synthetic
   data with 0.1% noise the rotations of step 2 are 1.2% off and the shapes 1.5%; the rank-K
   model sees those directions to first order and the refined cameras bring the error to the
   noise level (0.06%), and with 20% missing entries from 14% to 0.06%. On the motion-capture
   sequences, which are not of rank K, the refined cameras move little and the result stays
   within 1.5% of step 3's. ``refine="full"`` returns the rank-K model itself (the maximum
   likelihood estimate when the shapes are exactly of rank K, exact to 1e-10 without noise); on
   the motion-capture sequences it lowers the 2D residual by bending the depth: with the default
   stopping rule drink improves (0.0262 to 0.0216) while pickup, yoga and stretch get worse by
   0.6%, 2% and 7% (run to 100 iterations: drink 0.018, stretch 21% worse).
   ``refine="none"`` is Dai et al.'s method as published.

Ambiguities and the returned gauge
----------------------------------
* A global rotation or reflection of the object frame (`metrics.shape_error` aligns it).
* Per frame, ``(R_cf, S_f) -> (-R_cf, -S_f)`` gives the same images and keeps rank K (negate
  ``l_f``); ``-R_cf`` is the top of the proper rotation ``diag(-1, -1, 1) [R; r_3]``. The sign is
  chosen so that every frame's shape has a positive component along the dominant right singular
  vector of ``S#`` (the "mean shape", the same direction for either choice of signs), which makes
  the shapes, hence the cameras, consistent without assuming that the frames are in temporal
  order. An object whose dominant shape changes sign is left ambiguous in those frames.
* The per-frame scale: ``mean_c |R_cf row| = 1``; the coefficients carry the rest.

Points are centred per frame (the translations take the centroids); ``basis[0]`` is the mean
shape over frames (``coeffs[:, 0]`` has mean 1, the other coefficients mean 0); ``basis[1:]``
are orthonormal (Frobenius) modes; ``points[f] = sum_k coeffs[f, k] basis[k]`` exactly.
"""

from __future__ import annotations

import warnings

import numpy as np
from scipy.spatial.transform import Rotation

from ..errors import SkelError
from ..types import Shapes
from .common import (Reconstruction, centre, check_tracks, complete_rotation, from_matrix,
                     low_rank, project, residual_rms, scaled_orthographic, skew, to_matrix)

SHAPE_SOLVERS = ("nuclear", "rank")
REFINE_MODES = ("none", "cameras", "full")
#: Levenberg-Marquardt steps of the final polish of the corrective triple (a cap).
ROTATION_MAX_STEPS = 500
#: Levenberg-Marquardt steps each start of the corrective triple gets before the best is polished.
RACE_STEPS = 15
#: Alternating projections taking a start onto a rank-3 PSD member of the null space.
PROJECTION_STEPS = 50
#: Relative floor of the log-det reweighting: w_i = eps / (s_i + eps), eps = this times s_1.
REWEIGHT_EPS = 1e-2


# ----------------------------------------------------------------------------------------------
# Step 2: rotations from the corrective triple


def max_basis(n_blocks: int, n_points: int) -> int:
    """The largest K whose rotation step is determined by the data.

    The corrective triple is started from the least-squares solution of the orthonormality
    constraints, two linear equations per camera-frame block (``n_blocks`` = C F of them) in
    the 3K(3K + 1) / 2 entries of the symmetric ``Q = G_k G_k^T``. With fewer equations than
    unknowns the constraints' normal matrix has exact null directions that carry no information
    about the cameras, and the eigenvector starts are arbitrary members of them: on the standard
    sequences (41 points) yoga (307 frames) collapses from 0.139 at K = 11 to 0.46 at K = 12
    and pickup (357 frames) from 0.169 at K = 12 to 0.49 at K = 13, both with a 2D residual
    that *rises* with K. The bound also keeps 3K <= P.
    """
    k = max(0, n_points // 3)
    while k > 0 and 3 * k * (3 * k + 1) // 2 > 2 * n_blocks:
        k -= 1
    return k


def _sym_index(n: int):
    """Row, column indices of the upper triangle of an n x n symmetric matrix (the vech order)."""
    return np.triu_indices(n)


def _isometric_weight(n: int) -> np.ndarray:
    """Weights making vech an isometry (off-diagonal entries times sqrt 2)."""
    i, j = _sym_index(n)
    return np.where(i == j, 1.0, np.sqrt(2.0))


def _constraint_matrix(M1: np.ndarray, M2: np.ndarray) -> np.ndarray:
    """The linear orthonormality constraints on vech(Q): rows ``m_1 Q m_1^T - m_2 Q m_2^T`` (one
    per block), then rows ``m_1 Q m_2^T``."""
    n = M1.shape[1]
    i, j = _sym_index(n)
    off = np.where(i == j, 1.0, 2.0)

    def quad(a, b):  # a Q b^T as a row on vech(Q), Q symmetric
        return 0.5 * (a[:, i] * b[:, j] + a[:, j] * b[:, i]) * off

    return np.concatenate([quad(M1, M1) - quad(M2, M2), quad(M1, M2)], axis=0)


def _vech_to_sym(v: np.ndarray, n: int) -> np.ndarray:
    i, j = _sym_index(n)
    Q = np.zeros((n, n))
    Q[i, j] = v
    Q[j, i] = v
    return Q


def _rank3_factor(Q: np.ndarray) -> np.ndarray:
    """G (n x 3) with G G^T the nearest rank-3 PSD matrix to symmetric Q."""
    values, vectors = np.linalg.eigh(0.5 * (Q + Q.T))
    top = np.argsort(values)[::-1][:3]
    return vectors[:, top] * np.sqrt(np.maximum(values[top], 0.0))


def _orthonormality_residuals(g, M1, M2):
    """Scale-invariant residuals of every block: ``(a - b) / (a + b)`` and ``2 c / (a + b)``
    with ``a = |m_1 G|^2``, ``b = |m_2 G|^2``, ``c = (m_1 G).(m_2 G)``."""
    G = g.reshape(-1, 3)
    r1, r2 = M1 @ G, M2 @ G
    a, b, c = np.sum(r1 * r1, 1), np.sum(r2 * r2, 1), np.sum(r1 * r2, 1)
    d = np.maximum(a + b, 1e-300)
    return np.concatenate([(a - b) / d, 2.0 * c / d])


def _orthonormality_jacobian(g, M1, M2):
    G = g.reshape(-1, 3)
    r1, r2 = M1 @ G, M2 @ G
    a, b, c = np.sum(r1 * r1, 1), np.sum(r2 * r2, 1), np.sum(r1 * r2, 1)
    d = np.maximum(a + b, 1e-300)
    n = len(a)
    da = 2.0 * (M1[:, :, None] * r1[:, None, :]).reshape(n, -1)
    db = 2.0 * (M2[:, :, None] * r2[:, None, :]).reshape(n, -1)
    dc = (M1[:, :, None] * r2[:, None, :] + M2[:, :, None] * r1[:, None, :]).reshape(n, -1)
    dd = da + db
    j1 = (da - db) / d[:, None] - ((a - b) / d ** 2)[:, None] * dd
    j2 = 2.0 * dc / d[:, None] - (2.0 * c / d ** 2)[:, None] * dd
    return np.concatenate([j1, j2], axis=0)


def _levenberg_marquardt(g, M1, M2, *, max_iter: int, tol: float = 1e-12):
    """Minimise the scale-invariant orthonormality residuals over G (flattened ``g``).

    Levenberg-Marquardt (Marquardt's diagonal scaling) on the normal equations: the Jacobian is
    tall (2 per block x 9K), so a step is one 9K x 9K solve. The cost is invariant to rotations
    and scalings of G (a 4-dimensional gauge), which the damping handles. Returns g and the mean
    squared residual."""
    f = _orthonormality_residuals(g, M1, M2)
    cost = float(f @ f)
    J = _orthonormality_jacobian(g, M1, M2)
    JtJ, Jtf = J.T @ J, J.T @ f
    lam = 1e-3 * max(float(np.max(np.diag(JtJ))), 1e-300)
    eye = np.eye(len(g))
    for _ in range(max_iter):
        diag = np.diag(JtJ)
        try:
            step = -np.linalg.solve(JtJ + lam * (np.diag(diag) + 1e-9 * diag.max() * eye), Jtf)
        except np.linalg.LinAlgError:
            lam *= 10.0
            continue
        g_new = g + step
        f_new = _orthonormality_residuals(g_new, M1, M2)
        cost_new = float(f_new @ f_new)
        if cost_new < cost:
            done = (cost - cost_new <= tol * cost
                    or np.linalg.norm(step) <= 1e-10 * np.linalg.norm(g))
            g, f, cost = g_new, f_new, cost_new
            J = _orthonormality_jacobian(g, M1, M2)
            JtJ, Jtf = J.T @ J, J.T @ f
            lam = max(lam / 3.0, 1e-15)
            if done:
                break
        else:
            lam *= 4.0
            if lam > 1e15:
                break
    return g, cost / max(len(f), 1)


def _rigid_triple(M1, M2) -> np.ndarray:
    """Tomasi-Kanade metric upgrade of the three leading columns: a 3K x 3 start [E; 0]."""
    A = _constraint_matrix(M1[:, :3], M2[:, :3])
    _, _, Vt = np.linalg.svd(A, full_matrices=False)
    Q = _vech_to_sym(Vt[-1], 3)
    if np.trace(Q) < 0:
        Q = -Q
    G = np.zeros((M1.shape[1], 3))
    G[:3] = _rank3_factor(Q)
    if not np.any(G):
        G[:3] = np.eye(3)
    return G


def _alternating_projection(G, null, weight, n_iter):
    """Alternate between the (approximate) null space of the constraints (orthonormal columns
    ``null`` in isometric vech coordinates) and the rank-3 PSD matrices, from ``G G^T``."""
    n = G.shape[0]
    i, j = _sym_index(n)
    for _ in range(n_iter):
        q = (G @ G.T)[i, j] * weight
        q = null @ (null.T @ q)
        G = _rank3_factor(_vech_to_sym(q / weight, n))
    return G


def _corrective_triple(Pi: np.ndarray, *, n_starts: int, previous=None):
    """G_k (3K x 3) from the orthonormality of every 2-row block of ``Pi`` (module notes, 2).

    ``Pi`` has orthonormal columns (the whitened factor), which balances the linear
    constraints. ``previous`` (a triple in these coordinates) is one more start. Returns G and
    its cost (mean squared scale-invariant residual)."""
    M1, M2 = Pi[0::2], Pi[1::2]
    n = Pi.shape[1]
    starts = [_rigid_triple(M1, M2)] + ([] if previous is None else [previous])
    if n > 3:
        weight = _isometric_weight(n)
        A = _constraint_matrix(M1, M2) / weight
        _, vectors = np.linalg.eigh(A.T @ A)
        eig_starts = []
        for e in range(min(n_starts, vectors.shape[1])):
            Q = _vech_to_sym(vectors[:, e] / weight, n)
            eig_starts.append(_rank3_factor(-Q if np.trace(Q) < 0 else Q))
        k = n // 3
        null = vectors[:, :max(1, min(2 * k * k - k, vectors.shape[1]))]
        starts += eig_starts + [_alternating_projection(G, null, weight, PROJECTION_STEPS)
                                for G in eig_starts]
    best, best_cost = None, np.inf
    for G0 in starts:
        if not np.all(np.isfinite(G0)) or not np.any(G0):
            continue
        G0 = G0 / np.sqrt(np.mean(np.sum((Pi @ G0) ** 2, axis=1)))  # unit mean camera rows
        g, cost = _levenberg_marquardt(G0.ravel(), M1, M2, max_iter=RACE_STEPS)
        if best is None or cost < best_cost:
            best, best_cost = g, cost
    best, best_cost = _levenberg_marquardt(best, M1, M2, max_iter=ROTATION_MAX_STEPS)
    return best.reshape(n, 3), best_cost


def _rotations_from_triple(Pi: np.ndarray, G: np.ndarray, n_cameras: int) -> np.ndarray:
    """``scaled_orthographic(Pi_cf G)`` (C, F, 2, 3), each frame's mean camera scale set to 1."""
    blocks = (Pi @ G).reshape(-1, n_cameras, 2, 3)              # (F, C, 2, 3)
    R = scaled_orthographic(blocks)
    scale = np.linalg.norm(R[:, :, 0], axis=-1).mean(axis=1)    # (F,)
    R = R / np.maximum(scale, 1e-300)[:, None, None, None]
    return np.transpose(R, (1, 0, 2, 3))


# ----------------------------------------------------------------------------------------------
# Step 3: shapes by nuclear-norm minimisation (ADMM)


def _to_sharp(S: np.ndarray) -> np.ndarray:
    """Shapes (F, P, 3) -> S# (F x 3P), row f = [x_f, y_f, z_f]."""
    return np.transpose(S, (0, 2, 1)).reshape(S.shape[0], -1)


def _from_sharp(X: np.ndarray) -> np.ndarray:
    """S# (F x 3P) -> shapes (F, P, 3)."""
    return np.transpose(X.reshape(X.shape[0], 3, -1), (0, 2, 1))


def _svt(Y: np.ndarray, tau, rank: int | None = None):
    """Singular value thresholding of Y (F x n) by ``tau`` (a scalar, or one threshold per
    singular value in decreasing order of the values), or (``rank``) the projection on rank
    ``rank``, through the n x n Gram matrix: ``Y V diag(max(s - tau, 0) / s) V^T`` with
    ``Y^T Y = V diag(s^2) V^T``, O(F n^2) instead of an SVD of Y."""
    values, V = np.linalg.eigh(Y.T @ Y)
    values, V = values[::-1], V[:, ::-1]
    s = np.sqrt(np.maximum(values, 0.0))
    if rank is None:
        shrunk = np.maximum(s - tau, 0.0)
    else:
        shrunk = np.where(np.arange(len(s)) < rank, s, 0.0)
    keep = shrunk > 0
    if not keep.any():
        return np.zeros_like(Y)
    Vk = V[:, keep]
    return Y @ ((Vk * (shrunk[keep] / s[keep])) @ Vk.T)


def _data_projector(R, Wc, visible):
    """The affine set of shapes fitting the visible entries in the least-squares sense.

    Per frame and point, ``H = sum_c v R_cf^T R_cf`` (3 x 3); its directions with a non-zero
    eigenvalue are fixed by the data, the others are free. Returns ``s_ls`` (F x 3P, S# layout),
    the minimum-norm least-squares fit, and ``N`` (F, 3, 3, P), the projector on the free
    directions, so that the projection of V (S# layout) on the set is ``s_ls + N V`` per point.
    """
    v = visible.astype(float)                                        # (C, F, P)
    RtR = np.swapaxes(R, -1, -2) @ R                                 # (C, F, 3, 3)
    H = np.einsum("cfp,cfab->fpab", v, RtR)
    b = np.einsum("cfpi,cfia->fpa", Wc * v[..., None], R)
    values, vectors = np.linalg.eigh(H)
    top = np.max(values, axis=-1, keepdims=True)
    fixed = values > 1e-9 * np.maximum(top, 1e-300)
    inv = np.where(fixed, 1.0 / np.where(fixed, values, 1.0), 0.0)
    pinv = (vectors * inv[..., None, :]) @ np.swapaxes(vectors, -1, -2)
    s_ls = (pinv @ b[..., None])[..., 0]                             # (F, P, 3)
    free = vectors * np.where(fixed, 0.0, 1.0)[..., None, :]
    N = free @ np.swapaxes(vectors, -1, -2)                          # (F, P, 3, 3)
    return _to_sharp(s_ls), np.ascontiguousarray(np.transpose(N, (0, 2, 3, 1)))


def _shape_admm(R, Wc, visible, k, *, solver, max_iter, tol, reweight=0):
    """The shapes of step 3 (module notes): min ||S#||_* s.t. S fits the visible entries.

    Scaled-form ADMM on ``X = Z``, X in the data set, Z thresholded; the penalty rho adapts by
    residual balancing (Boyd et al. 2011, sec. 3.4.1). ``reweight`` further rounds minimise
    ``sum_i w_i s_i`` with ``w_i = eps / (s_i' + eps)`` from the previous round's singular values
    (``eps = REWEIGHT_EPS s_1'``; Fazel et al.'s log-det heuristic: the weights grow as the values
    fall, so the weighted thresholding is the exact proximal step). ``solver="rank"`` continues
    by alternating projections between the data set and the rank-k matrices.

    Returns the low-rank iterate Z as shapes (F, P, 3), the iterations, and whether the relative
    primal and dual residuals met ``tol`` (for "rank": the relative change).
    """
    s_ls, N = _data_projector(R, Wc, visible)
    n_frames = s_ls.shape[0]

    def project_data(V):
        return s_ls + np.sum(N * V.reshape(n_frames, 1, 3, -1), axis=2).reshape(n_frames, -1)

    X = project_data(np.zeros_like(s_ls))
    Z, U = X.copy(), np.zeros_like(X)
    top = np.sqrt(max(np.linalg.eigvalsh(X.T @ X)[-1], 0.0))
    rho = 10.0 / max(top, 1e-300)          # the threshold 1/rho starts at a tenth of sigma_1
    weights = 1.0
    total = 0
    converged = False
    for round_ in range(reweight + 1):
        converged = False
        for _ in range(max_iter):
            total += 1
            X = project_data(Z - U)
            Z_old = Z
            Z = _svt(X + U, weights / rho)
            r = X - Z
            U += r
            primal = np.linalg.norm(r)
            dual = rho * np.linalg.norm(Z - Z_old)
            if (primal < tol * max(np.linalg.norm(X), np.linalg.norm(Z), 1e-300)
                    and dual < tol * max(rho * np.linalg.norm(U), 1e-300)):
                converged = True
                break
            if primal > 10 * dual:
                rho *= 2.0
                U /= 2.0
            elif dual > 10 * primal:
                rho /= 2.0
                U *= 2.0
        if round_ < reweight:
            s = np.sqrt(np.maximum(np.linalg.eigvalsh(Z.T @ Z)[::-1], 0.0))
            eps = REWEIGHT_EPS * max(s[0], 1e-300)
            weights = eps / (s + eps)
    if solver == "rank":
        converged = False
        for _ in range(max_iter):
            total += 1
            Z_old = Z
            Z = _svt(project_data(Z), 0.0, k)
            if np.linalg.norm(Z - Z_old) < tol * max(np.linalg.norm(Z), 1e-300):
                converged = True
                break
    return _from_sharp(Z), total, converged


# ----------------------------------------------------------------------------------------------
# Step 5: refinement (alternating least squares)


def _combine(coeffs, basis):
    """points (F, P, 3) = sum_k coeffs[f, k] basis[k]."""
    return (coeffs @ basis.reshape(len(basis), -1)).reshape(len(coeffs), *basis.shape[1:])


def _rotvec_matrix(w):
    """Rotation matrices (..., 3, 3) of rotation vectors (..., 3)."""
    return Rotation.from_rotvec(w.reshape(-1, 3)).as_matrix().reshape(w.shape + (3,))


def _update_cameras(R, S, Wc, visible, n_steps=2):
    """Best scaled orthographic camera and translation per camera and frame for shapes S
    (F, P, 3) on the visible entries: the translation is eliminated (weighted centroids), then
    Gauss-Newton on (scale, rotation increment ``R <- s [R; r3] exp([w]x)``) of the quadratic
    cost ``tr(R A R^T) - 2 tr(R B^T)``, from the current cameras."""
    v = visible.astype(float)[..., None]                             # (C, F, P, 1)
    n = np.maximum(v.sum(axis=2), 1.0)                               # (C, F, 1)
    Sv = v * S[None]                                                 # (C, F, P, 3)
    s_mean = Sv.sum(axis=2) / n
    w_mean = (v * Wc).sum(axis=2) / n
    A = (np.swapaxes(Sv, -1, -2) @ S[None]
         - n[..., None] * s_mean[..., :, None] * s_mean[..., None, :])
    B = (np.swapaxes(v * Wc, -1, -2) @ S[None]
         - n[..., None] * w_mean[..., :, None] * s_mean[..., None, :])
    sigma = np.linalg.norm(R, axis=-1).mean(axis=-1)                 # (C, F)
    Rot = complete_rotation(R)
    E = skew(np.eye(3))                                             # [e_i]x, (3, 3, 3)
    for _ in range(n_steps):
        Q = Rot[..., :2, :]
        Rc = sigma[..., None, None] * Q
        D = np.concatenate([Q[:, :, None], sigma[..., None, None, None]
                            * (Q[:, :, None] @ E)], axis=2)          # (C, F, 4, 2, 3)
        DA = (D @ A[:, :, None]).reshape(*D.shape[:3], 6)
        Dm = D.reshape(*D.shape[:3], 6)
        H = 2 * DA @ np.swapaxes(Dm, -1, -2)
        g = 2 * (DA @ Rc.reshape(*Rc.shape[:2], 6, 1)
                 - Dm @ B.reshape(*B.shape[:2], 6, 1))[..., 0]
        trace = np.trace(H, axis1=-2, axis2=-1)[..., None, None]
        # a camera that sees no point in a frame (trace 0, and g = 0) keeps its camera there
        H += np.where(trace > 0, 1e-12 * trace, 1.0) * np.eye(4)
        step = -np.linalg.solve(H, g[..., None])[..., 0]
        sigma = sigma + step[..., 0]
        Rot = Rot @ _rotvec_matrix(step[..., 1:])
    R = sigma[..., None, None] * Rot[..., :2, :]
    return R, w_mean - (R @ s_mean[..., None])[..., 0]


def _update_coeffs(R, t, basis, Wc, visible):
    """Least-squares coefficients per frame (K unknowns) for fixed cameras and basis:
    ``H_f = sum_c sum_ab (R^T R)_ab G_cf,ab`` with the visible second moments
    ``G_cf,ab = sum_p v B_kpa B_jpb`` (one matrix product), likewise the right-hand side."""
    n_cameras, n_frames, n_points = visible.shape
    K = basis.shape[0]
    RtR = (np.swapaxes(R, -1, -2) @ R).reshape(-1, 9)                # (CF, 9)
    BB = np.einsum("kpa,jpb->pabkj", basis, basis).reshape(n_points, -1)
    if visible.all():
        H = RtR @ BB.sum(axis=0).reshape(9, K * K)
    else:
        v = visible.reshape(-1, n_points).astype(float)              # (CF, P)
        H = np.einsum("na,nak->nk", RtR, (v @ BB).reshape(-1, 9, K * K))
    H = H.reshape(n_cameras, n_frames, K, K).sum(axis=0)
    r = (Wc - t[:, :, None, :]) * visible[..., None]
    Rtr = (r @ R).reshape(n_cameras, n_frames, -1)                   # (C, F, P*3)
    g = (Rtr @ basis.reshape(K, -1).T).sum(axis=0)                   # (F, K)
    H += (1e-12 * np.trace(H, axis1=1, axis2=2) + 1e-300)[:, None, None] * np.eye(K)
    return np.linalg.solve(H, g[..., None])[..., 0]


def _update_basis(R, t, coeffs, Wc, visible):
    """Least-squares basis (per point, 3K unknowns) for fixed cameras and coefficients:
    ``H_p = sum_cf v (l l^T) kron (R^T R)``, one matrix for all points when all are seen."""
    n_cameras, n_frames, n_points = visible.shape
    K = coeffs.shape[1]
    RtR = np.swapaxes(R, -1, -2) @ R                                 # (C, F, 3, 3)
    LL = (coeffs[:, :, None] * coeffs[:, None, :]).reshape(n_frames, -1)  # (F, K*K)
    if visible.all():
        M = (LL.T @ RtR.sum(axis=0).reshape(n_frames, 9)).reshape(K, K, 3, 3)
        H = np.transpose(M, (0, 2, 1, 3)).reshape(1, 3 * K, 3 * K)
    else:
        Z = (LL[None, :, :, None] * RtR.reshape(n_cameras, n_frames, 1, 9)).reshape(
            n_cameras * n_frames, -1)                                # (CF, K*K*9)
        H = (visible.reshape(-1, n_points).T.astype(float) @ Z).reshape(n_points, K, K, 3, 3)
        H = np.transpose(H, (0, 1, 3, 2, 4)).reshape(n_points, 3 * K, 3 * K)
    r = (Wc - t[:, :, None, :]) * visible[..., None]
    Rtw = (r @ R).sum(axis=0)                                        # (F, P, 3)
    g = (coeffs.T @ Rtw.reshape(n_frames, -1)).reshape(K, n_points, 3)
    g = np.transpose(g, (1, 0, 2)).reshape(n_points, 3 * K)
    H += (1e-12 * np.trace(H, axis1=1, axis2=2) + 1e-300)[:, None, None] * np.eye(3 * K)
    if visible.all():
        b = np.linalg.solve(H[0], g.T).T
    else:
        b = np.linalg.solve(H, g[..., None])[..., 0]
    return np.transpose(b.reshape(n_points, K, 3), (1, 0, 2))


def _normalise_scale(R, coeffs):
    """Per frame, mean camera scale 1 (the coefficients take the factor)."""
    scale = np.maximum(np.linalg.norm(R[:, :, 0], axis=-1).mean(axis=0), 1e-300)   # (F,)
    return R / scale[None, :, None, None], coeffs * scale[:, None]


def _refine(R, t, coeffs, basis, uv, visible, *, max_iter, tol):
    """Alternating least squares (module notes, 5). ``uv`` is zero where unseen. Returns
    cameras, translations, coefficients, basis, iterations, converged, RMS history."""
    history = []
    converged = False
    it = 0
    previous = residual_rms(uv, visible, project(R, _combine(coeffs, basis), t))
    for it in range(1, max_iter + 1):
        R, t = _update_cameras(R, _combine(coeffs, basis), uv, visible)
        R, coeffs = _normalise_scale(R, coeffs)
        coeffs = _update_coeffs(R, t, basis, uv, visible)
        basis = _update_basis(R, t, coeffs, uv, visible)
        rms = residual_rms(uv, visible, project(R, _combine(coeffs, basis), t))
        history.append(rms)
        if previous - rms <= tol * max(previous, 1e-300):
            converged = True
            break
        previous = rms
    return R, t, coeffs, basis, it, converged, history


# ----------------------------------------------------------------------------------------------
# The gauge of the result


def _fix_signs(R, points):
    """Per frame sign ``(R, S) -> (-R, -S)`` so that every shape has a positive component along
    the dominant right singular vector of S# (module notes)."""
    X = _to_sharp(points)
    _, V = np.linalg.eigh(X.T @ X)
    sign = np.sign(X @ V[:, -1])
    sign[sign == 0] = 1.0
    return R * sign[None, :, None, None], points * sign[:, None, None]


def _canonical_model(points, k):
    """Rank-k model of points (F, P, 3) -> (coeffs, basis): the best rank-k approximation, with
    basis[0] the mean shape (mean of coeffs[:, 0] is 1, other coefficients of zero mean) and
    basis[1:] orthonormal."""
    n_frames, n_points = points.shape[:2]
    A, B, _ = low_rank(points.reshape(n_frames, -1), k)              # points ~ A B
    m = A.mean(axis=0)
    norm = float(np.linalg.norm(m))
    if norm > 0:
        # orthogonal H with first column m / |m|: A H has column 0 of mean |m|, the others 0
        H, _ = np.linalg.qr(np.column_stack([m / norm, np.eye(k)[:, :k - 1]]))
        if H[:, 0] @ m < 0:
            H[:, 0] = -H[:, 0]
        A, B = A @ H, H.T @ B
        A[:, 0] /= norm
        B[0] *= norm
        if k > 1:
            U, s, Vt = np.linalg.svd(B[1:], full_matrices=False)
            A[:, 1:] = (A[:, 1:] @ U) * s
            B[1:] = Vt
    return A, B.reshape(k, n_points, 3)


def _check_options(shape, refine, reweight, max_iter, tol, fill_iter, fill_tol, refine_iter,
                   refine_tol, n_starts) -> str:
    if shape not in SHAPE_SOLVERS:
        raise SkelError(f"expected one of {SHAPE_SOLVERS}, got {shape!r}", field="shape")
    if refine is True or refine is False:
        refine = "full" if refine else "none"
    if refine not in REFINE_MODES:
        raise SkelError(f"expected one of {REFINE_MODES} (or a bool), got {refine!r}",
                        field="refine")
    for name, value, low in (("max_iter", max_iter, 1), ("refine_iter", refine_iter, 1),
                             ("fill_iter", fill_iter, 1), ("n_starts", n_starts, 1),
                             ("reweight", reweight, 0)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
            raise SkelError(f"expected an integer >= {low}, got {value!r}", field=name)
    for name, value in (("tol", tol), ("refine_tol", refine_tol), ("fill_tol", fill_tol)):
        if (isinstance(value, bool) or not isinstance(value, (int, float, np.floating))
                or not (np.isfinite(value) and value > 0)):
            raise SkelError(f"expected a positive tolerance, got {value!r}", field=name)
    return refine


# ----------------------------------------------------------------------------------------------


def bmm(uv, visible=None, *, k: int, shape: str = "nuclear", refine="cameras",
        reweight: int = 0, max_iter: int = 500, tol: float = 1e-3, fill_iter: int = 5,
        fill_tol: float = 1e-3, refine_iter: int = 100, refine_tol: float = 1e-3,
        n_starts: int = 3) -> Reconstruction:
    """Non-rigid structure from motion by the prior-free block-matrix method of Dai, Li & He
    (CVPR 2012); see the module notes for the algorithm and its options.

    Parameters
    ----------
    uv : ndarray of shape (C, F, P, 2) or (F, P, 2)
        Image positions of P points in F frames of C cameras (anything, e.g. NaN, where not
        visible).
    visible : ndarray of bool, shape (C, F, P) or (F, P), optional
        Which entries were seen; default all (then ``uv`` must be finite).
    k : int
        Number of basis shapes K (3K <= P and 3K <= 2CF); above `max_basis` the rotation step
        is not determined and a warning says so.
    shape : {"nuclear", "rank"}
        Shape step: the minimum nuclear norm of S# (Dai et al.), or that followed by the
        fixed-rank-K variant.
    refine : {"cameras", "none", "full"} or bool
        Final alternating least squares over cameras and a rank-K model: keep its cameras and
        recompute the shapes by the shape step ("cameras"), skip it ("none": Dai et al. as
        published), or return its rank-K model ("full"). True means "full", False "none".
    reweight : int
        Rounds of log-det reweighting of the nuclear norm after the convex solve (0: Dai's
        problem).
    max_iter, tol : int, float
        Iteration cap (per round) and relative primal/dual tolerance of the shape ADMM.
    fill_iter, fill_tol : int, float
        With missing entries: cap on the rounds of re-filling W with the reconstruction, and
        the stopping rule (RMS change of the filled entries relative to the tracks' RMS).
    refine_iter, refine_tol : int, float
        Iteration cap of the refinement and its stopping rule (relative RMS decrease).
    n_starts : int
        Eigenvector starts of the corrective-triple search (each also taken onto the null space;
        the rigid upgrade is always a start).

    Returns
    -------
    Reconstruction
        ``method="bmm"``; ``uv ~ rotations @ points + translations``. ``n_iterations``,
        ``converged`` and ``history`` describe the refinement (its RMS after every iteration);
        with ``refine="none"`` the shape ADMM (all rounds) and the RMS after each fill round.

    Raises
    ------
    SkelError
        Bad tracks or mask (`common.check_tracks`: ``field`` is "uv" or "visible", e.g. a frame
        with no visible point), K not a positive integer or too large for the points or image
        rows (``field="basis"``), or a bad option (``field`` is its name).
    """
    refine = _check_options(shape, refine, reweight, max_iter, tol, fill_iter, fill_tol,
                            refine_iter, refine_tol, n_starts)
    uv, visible = check_tracks(uv, visible, k=k)
    n_cameras = visible.shape[0]
    n_blocks = visible.shape[0] * visible.shape[1]
    determined = max_basis(n_blocks, visible.shape[2])
    if k > determined:
        warnings.warn(f"K = {k}: the rotation step has {2 * n_blocks} equations for "
                      f"{3 * k * (3 * k + 1) // 2} unknowns and is not determined by the data; "
                      f"expect wrong depth (K <= {determined} is determined)", stacklevel=2)
    complete = bool(visible.all())

    # 1. translations and the centred, filled W
    translations, W = centre(uv, visible, 3 * k)
    filled = from_matrix(W, n_cameras) + translations[:, :, None, :]
    scale = np.sqrt(np.mean((uv - translations[:, :, None, :])[visible] ** 2))
    history = []
    G, Pi_previous = None, None
    n_admm, admm_converged = 0, True
    for _ in range(1 if complete else fill_iter):
        # 2. rotations from the corrective triple of the whitened rank-3K factor
        Pi, _, _ = low_rank(W, 3 * k)
        Pi = Pi / np.maximum(np.linalg.norm(Pi, axis=0), 1e-300)
        previous = None if G is None else Pi.T @ (Pi_previous @ G)
        G, _ = _corrective_triple(Pi, n_starts=n_starts, previous=previous)
        Pi_previous = Pi
        R = _rotations_from_triple(Pi, G, n_cameras)                # (C, F, 2, 3)
        # 3. shapes from the visible entries of the centred tracks
        Wc = np.where(visible[..., None], uv - translations[:, :, None, :], 0.0)
        fitted_translations = translations
        points, it, admm_converged = _shape_admm(R, Wc, visible, k, solver=shape,
                                                 max_iter=max_iter, tol=tol, reweight=reweight)
        n_admm += it
        model = project(R, points, translations)
        history.append(residual_rms(uv, visible, model))
        if complete:
            break
        # 4. missing entries: fill W with the reconstruction and go again
        change = np.sqrt(np.mean((model - filled)[~visible] ** 2))
        filled = np.where(visible[..., None], uv, model)
        translations = filled.mean(axis=2)
        W = to_matrix(filled - translations[:, :, None, :])
        if change <= fill_tol * max(scale, 1e-300):
            break
    translations = fitted_translations                              # those of the last fit
    R, points = _fix_signs(R, points)
    coeffs, basis = _canonical_model(points, k)

    # 5. refinement
    n_iterations, converged = n_admm, admm_converged
    if refine != "none":
        seen = np.where(visible[..., None], uv, 0.0)
        R, translations, coeffs, basis, n_iterations, converged, history = _refine(
            R, translations, coeffs, basis, seen, visible, max_iter=refine_iter,
            tol=refine_tol)
        if refine == "cameras":
            Wc = np.where(visible[..., None], uv - translations[:, :, None, :], 0.0)
            points, _, _ = _shape_admm(R, Wc, visible, k, solver=shape, max_iter=max_iter,
                                       tol=tol, reweight=reweight)
            R, points = _fix_signs(R, points)
            coeffs, basis = _canonical_model(points, k)

    # the gauge: centred shapes (the translations take the centroids), canonical basis, signs
    centroids = coeffs @ basis.mean(axis=1)                          # (F, 3)
    translations = translations + (R @ centroids[None, :, :, None])[..., 0]
    basis = basis - basis.mean(axis=1, keepdims=True)
    R, points = _fix_signs(R, _combine(coeffs, basis))
    coeffs, basis = _canonical_model(points, k)
    points = _combine(coeffs, basis)
    residual = residual_rms(uv, visible, project(R, points, translations))
    return Reconstruction(shapes=Shapes(points=points, basis=basis, coeffs=coeffs),
                          rotations=R, translations=translations, residual_px=residual,
                          method="bmm", n_iterations=int(n_iterations),
                          converged=bool(converged), history=tuple(float(h) for h in history))


__all__ = ["bmm", "max_basis", "SHAPE_SOLVERS", "REFINE_MODES"]
