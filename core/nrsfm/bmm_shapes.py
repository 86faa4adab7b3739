"""The shape step of BMM (Dai, Li & He 2012): the shapes of least nuclear norm of S# fitting the
visible entries, by ADMM with singular value thresholding through the Gram matrix, optional
log-det reweighting and a fixed-rank continuation. Notes: docs/nrsfm.md.
"""

from __future__ import annotations

import numpy as np

#: Relative floor of the log-det reweighting: w_i = eps / (s_i + eps), eps = this times s_1.
REWEIGHT_EPS = 1e-2


def to_sharp(S: np.ndarray) -> np.ndarray:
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
    return to_sharp(s_ls), np.ascontiguousarray(np.transpose(N, (0, 2, 3, 1)))


def shape_admm(R, Wc, visible, k, *, solver, max_iter, tol, reweight=0):
    """The shapes of step 3 (docs/nrsfm.md): min ||S#||_* s.t. S fits the visible entries.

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
