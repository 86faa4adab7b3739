"""The two starts of the homogeneous factorisation: the algebraic one (rank 3K+1 factors, the
corrective transform, per-frame rank-1 blocks: paper steps 1-3, eq. 19-21) and generalised
Procrustes followed by PCA of the deformation. Derivations: docs/nrsfm.md.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import minimize

from ..errors import SkelError
from ..geometry import fit_rigid, invert_transform, nearest_rotation, transform_points


def shapes(coeffs_rest: np.ndarray, basis: np.ndarray) -> np.ndarray:
    """Object-frame shapes (N, P, 3) from l_2..l_K (N, K-1) and the basis (K, P, 3)."""
    return basis[0][None] + np.einsum("nk,kpj->npj", coeffs_rest, basis[1:])


def world(R, t, coeffs_rest, basis) -> np.ndarray:
    return np.einsum("nij,npj->npi", R, shapes(coeffs_rest, basis)) + t[:, None, :]



def procrustes(X, vis, n_iter: int = 50):
    """Generalised Procrustes: rigid poses T (N, 4, 4) of a mean shape (P, 3), NaN-aware."""
    Xn = np.where(vis[..., None], X, np.nan)
    ref = Xn[int(np.argmax(vis.sum(axis=1)))].copy()
    scale = np.nanmax(np.abs(Xn - np.nanmean(Xn, axis=1, keepdims=True)))
    T = None
    for _ in range(n_iter):
        T, _ = fit_rigid(ref, Xn)
        ok = ~np.isnan(T[:, 0, 0])
        Y = transform_points(invert_transform(T[ok]), Xn[ok])
        seen = ~np.isnan(Y[..., 0])
        count = seen.sum(axis=0)
        new = np.where(count[:, None] > 0, np.nansum(Y, axis=0) / np.maximum(count, 1)[:, None],
                       np.nan)
        change = np.nanmax(np.abs(new - ref)) if np.any(~np.isnan(new - ref)) else np.inf
        ref = new
        if change <= 1e-12 * scale and not np.isnan(ref).any():
            break
    T, _ = fit_rigid(ref, Xn)
    return T, ref


def pca_init(X, vis, T, mean_shape, k: int, n_iter: int = 30):
    """Rigid poses + PCA of the object-frame deformation: (R, t, l_rest, basis)."""
    n, p, _ = X.shape
    R, t = T[:, :3, :3].copy(), T[:, :3, 3].copy()
    B = np.zeros((k, p, 3))
    B[0] = mean_shape
    l = np.zeros((n, k - 1))
    if k == 1:
        return R, t, l, B
    Y = np.einsum("nji,npj->npi", R, X - t[:, None, :])        # R^T (x - t)
    D = (Y - mean_shape).reshape(n, 3 * p)
    miss = np.repeat(~vis, 3, axis=1)
    D = np.where(miss, 0.0, D)
    for _ in range(n_iter if miss.any() else 1):
        mu = D.mean(axis=0)
        u, s, vt = np.linalg.svd(D - mu, full_matrices=False)
        low = mu + (u[:, :k - 1] * s[:k - 1]) @ vt[:k - 1]
        if not miss.any():
            break
        D = np.where(miss, low, D)
    B[0] = mean_shape + mu.reshape(p, 3)
    B[1:] = vt[:k - 1].reshape(k - 1, p, 3)
    l = u[:, :k - 1] * s[:k - 1]
    return R, t, l, B




def impute(X, vis, fill, r: int, n_iter: int = 100, tol: float = 1e-10) -> np.ndarray:
    """W (3N, P) with the unseen entries filled by a rank-r weighted factorisation.

    Alternating least squares on ``W ~ Q B`` over the seen entries only (each frame's 3 x r block
    of Q from its seen markers, each marker's column of B from the frames that saw it), started
    from the SVD of W filled with ``fill`` (the Procrustes + PCA prediction). A frame seen with
    fewer than r markers does not determine its block; it keeps ``fill``.
    """
    n, p = vis.shape
    Xt = np.where(vis[:, None, :], X.transpose(0, 2, 1), fill.transpose(0, 2, 1))   # (n, 3, p)
    W = Xt.reshape(3 * n, p)
    if vis.all():
        return W
    v = vis.astype(float)
    _, s, Vt = np.linalg.svd(W, full_matrices=False)
    B = s[:r, None] * Vt[:r]
    eye = np.eye(r)
    scale = np.linalg.norm(W)
    prev = np.inf
    low = Xt
    for _ in range(n_iter):
        G = np.einsum("tp,ap,bp->tab", v, B, B)
        G += 1e-12 * np.trace(G, axis1=1, axis2=2)[:, None, None] * eye
        Q = np.swapaxes(np.linalg.solve(G, np.einsum("tp,tip,ap->tai", v, Xt, B)), 1, 2)
        H = np.einsum("tp,tia,tib->pab", v, Q, Q)
        H += 1e-12 * np.trace(H, axis1=1, axis2=2)[:, None, None] * eye
        B = np.linalg.solve(H, np.einsum("tp,tia,tip->pa", v, Q, Xt)[..., None])[..., 0].T
        low = np.einsum("tia,ap->tip", Q, B)
        res = np.sqrt(np.einsum("tp,tip->", v, (low - Xt) ** 2))
        if prev - res <= tol * scale:
            break
        prev = res
    determined = vis.sum(axis=1) >= r
    out = np.where(vis[:, None, :] | ~determined[:, None, None], Xt, low)
    return out.reshape(3 * n, p)


def _rank3_metric(A, b, r: int, k: int) -> np.ndarray:
    """M = G_1 G_1^T from ``q_(t) M q_(t)^T = I_3`` (the system A m = b), rank 3 enforced.

    The linear system does not determine M: for every pair of rotation blocks i < j and every
    antisymmetric 3x3 A_ij, ``G_i A_ij G_j^T + G_j A_ij^T G_i^T`` adds
    ``l_i l_j R (A + A^T) R^T = 0`` to every frame, a null space of dimension 3K(K-1)/2. Along
    it the true M is the only matrix of rank 3; any other has negative eigenvalues (inertia of
    [[I, A], [A^T, 0]]). So the least-squares solution M_0 is moved along the null space to
    maximise the sum of the r-3 smallest eigenvalues, a concave function of M (Ky Fan) whose
    maximum 0 is the rank-3 PSD solution.
    """
    n_null = 3 * k * (k - 1) // 2
    iu, ju = np.triu_indices(r)
    # Scale the off-diagonal unknowns by 1/sqrt(2) so that the parameter space is the
    # Frobenius space of symmetric matrices.
    scale = np.where(iu == ju, 1.0, 1.0 / np.sqrt(2.0))
    U, s, Vt = np.linalg.svd(A * scale, full_matrices=False)
    keep = len(s) - n_null
    m0 = Vt[:keep].T @ ((U[:, :keep].T @ b) / s[:keep])

    def sym(vec):
        M = np.zeros((r, r))
        M[iu, ju] = vec * scale
        M[ju, iu] = vec * scale
        return M

    M0 = sym(m0)
    if n_null == 0:
        return M0
    Z = np.stack([sym(v) for v in Vt[keep:]])                   # (n_null, r, r)

    def negative_small_sum(c):
        ev, V = np.linalg.eigh(M0 + np.tensordot(c, Z, 1))
        Vs = V[:, :r - 3]
        return -ev[:r - 3].sum(), -np.einsum("mab,ai,bi->m", Z, Vs, Vs)

    sol = minimize(negative_small_sum, np.zeros(n_null), jac=True, method="BFGS",
                   options={"gtol": 1e-13, "maxiter": 500})
    return M0 + np.tensordot(sol.x, Z, 1)


def factor_init(W, k: int):
    """Steps 1-3 (docs/nrsfm.md) on a complete W (3N, P): (R, t, l_rest, basis).

    Raises SkelError when a step has no solution (the caller may fall back on Procrustes).
    """
    n = W.shape[0] // 3
    r = 3 * k + 1
    U, s, Vt = np.linalg.svd(W, full_matrices=False)
    Qb = U[:, :r] * np.sqrt(n)
    Sb = (s[:r, None] * Vt[:r]) / np.sqrt(n)
    q = Qb.reshape(n, 3, r)

    # (a) rotation columns: q M q^T = I_3, M symmetric r x r.
    iu, ju = np.triu_indices(r)
    rows, rhs = [], []
    for i, j in ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)):
        coef = q[:, i, iu] * q[:, j, ju] + np.where(iu != ju, q[:, i, ju] * q[:, j, iu], 0.0)
        rows.append(coef)
        rhs.append(np.full(n, 1.0 if i == j else 0.0))
    M = _rank3_metric(np.concatenate(rows), np.concatenate(rhs), r, k)
    ev, evec = np.linalg.eigh(M)
    if ev[-3] <= 1e-9 * ev[-1] or ev[-1] <= 0:
        raise SkelError("the orthonormality constraint has no rank-3 positive solution",
                        field="init")
    G1 = evec[:, -3:] * np.sqrt(ev[-3:])
    R0 = q @ G1
    if np.median(np.linalg.det(R0)) < 0:
        G1[:, 0] *= -1.0
        R0 = q @ G1
    R0 = nearest_rotation(R0)

    # (b) all K rotation blocks: R^T q N = lambda I_3.
    C = np.swapaxes(R0, 1, 2) @ q                                # (n, 3, r)
    E = np.zeros((8, 3, 3))
    for e, (i, j) in enumerate(((0, 1), (0, 2), (1, 0), (1, 2), (2, 0), (2, 1))):
        E[e, i, j] = 1.0
    E[6, 0, 0], E[6, 1, 1] = 1.0, -1.0
    E[7, 1, 1], E[7, 2, 2] = 1.0, -1.0
    D = np.einsum("nia,eij->neaj", C, E).reshape(8 * n, 3 * r)
    _, _, vt = np.linalg.svd(D, full_matrices=False)
    blocks = vt[-k:][::-1].reshape(k, r, 3)

    # (c) translation column: homogeneous row of G^-1 S_ equal to 1.
    ncat = np.concatenate(list(blocks), axis=1)                  # (r, 3k)
    uu, _, _ = np.linalg.svd(ncat, full_matrices=True)
    w = uu[:, -1]
    hom = w @ Sb
    alpha = hom.mean()
    if abs(alpha) <= 1e-12 * np.abs(hom).max(initial=0.0) or alpha == 0:
        raise SkelError("no homogeneous row in the rank-(3K+1) row space", field="init")
    G = np.concatenate([blocks[0], (alpha * w)[:, None]] + list(blocks[1:]), axis=1)
    cond = np.linalg.cond(G)
    if not np.isfinite(cond) or cond > 1e12:
        raise SkelError("the corrective transform is singular", field="init")
    Q = q @ G                                                    # (n, 3, r)
    B = np.linalg.solve(G, Sb)                                   # (r, p)

    # (3) rank-1 of the re-ordered rotation blocks (eq. 20-21).
    cols = [np.arange(3)] + [np.arange(4 + 3 * j, 7 + 3 * j) for j in range(k - 1)]
    Z = np.stack([Q[:, :, c].reshape(n, 9) for c in cols], axis=1)   # (n, k, 9)
    uz, sz, vz = np.linalg.svd(Z, full_matrices=False)
    Rt = vz[:, 0].reshape(n, 3, 3) * np.sqrt(3.0)
    lam = uz[:, :, 0] * sz[:, :1] / np.sqrt(3.0)
    sign = np.sign(np.linalg.det(Rt))
    sign[sign == 0] = 1.0
    Rt *= sign[:, None, None]
    lam *= sign[:, None]
    R = nearest_rotation(Rt)
    t = Q[:, :, 3]
    Bj = np.stack([B[c] for c in cols])                          # (k, 3, p)

    # Coefficients re-mixed so that l_1 = a . lambda = 1.
    a, *_ = np.linalg.lstsq(lam, np.ones(n), rcond=None)
    if not np.all(np.isfinite(a)) or np.linalg.norm(a) == 0:
        raise SkelError("no constant combination of the coefficients", field="init")
    _, _, va = np.linalg.svd(a[None, :])
    Cm = np.concatenate([a[None, :], va[1:]], axis=0)            # (k, k), invertible
    l = lam @ Cm.T
    Cinv = np.linalg.inv(Cm)
    basis = np.einsum("jk,jip->kpi", Cinv, Bj)                   # (k, p, 3)
    return R, t, l[:, 1:], basis


