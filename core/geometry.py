"""Rigid transforms, the least-squares rigid fit of Spoor & Veldpaus (1980), rotations, and the
low-rank fill of a matrix with missing entries that the trackers and factorisations share.

Transforms are 4x4 column-vector matrices stacked over frames, ``(N, 4, 4)``, named after the
two frames they relate: ``p_world = T_world_bone @ p_bone``. Rotation conversions go through
`scipy.spatial.transform.Rotation`; quaternion order is said at every boundary.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from .errors import SkelError

# Below this ratio of the second to the first singular value of the weighted cross-covariance the
# points are collinear to within numerical noise, and the rotation about their line is undefined.
COLLINEAR_RATIO = 1e-9


def make_transform(rotation, translation) -> np.ndarray:
    """Stack rotations ``(..., 3, 3)`` and translations ``(..., 3)`` into ``(..., 4, 4)``."""
    rotation = np.asarray(rotation, dtype=float)
    translation = np.asarray(translation, dtype=float)
    if rotation.shape[-2:] != (3, 3) or translation.shape[-1:] != (3,):
        raise SkelError(f"expected rotation (..., 3, 3) and translation (..., 3), got "
                        f"{rotation.shape} and {translation.shape}", field="make_transform")
    shape = np.broadcast_shapes(rotation.shape[:-2], translation.shape[:-1])
    out = np.zeros(shape + (4, 4))
    out[..., :3, :3] = rotation
    out[..., :3, 3] = translation
    out[..., 3, 3] = 1.0
    return out


def invert_transform(T) -> np.ndarray:
    """Inverse of rigid transforms ``(..., 4, 4)``: ``T_b_a`` from ``T_a_b``."""
    T = np.asarray(T, dtype=float)
    R_t = np.swapaxes(T[..., :3, :3], -1, -2)
    return make_transform(R_t, -np.einsum("...ij,...j->...i", R_t, T[..., :3, 3]))


def transform_points(T, points) -> np.ndarray:
    """Apply ``T (..., 4, 4)`` to ``points (..., M, 3)``; leading dimensions broadcast."""
    T = np.asarray(T, dtype=float)
    points = np.asarray(points, dtype=float)
    return np.einsum("...ij,...mj->...mi", T[..., :3, :3], points) + T[..., None, :3, 3]


def rotation_from_quaternion(quat, *, scalar_first: bool) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` from quaternions ``(..., 4)`` of the stated order."""
    quat = np.asarray(quat, dtype=float)
    return Rotation.from_quat(quat.reshape(-1, 4), scalar_first=scalar_first).as_matrix().reshape(
        quat.shape[:-1] + (3, 3))


def quaternion_from_rotation(rotation, *, scalar_first: bool) -> np.ndarray:
    """Unit quaternions ``(..., 4)`` of the stated order, continuous in sign along axis 0.

    Consecutive quaternions are flipped to the same hemisphere, so that keyframe interpolation
    of a sequence takes the short way round.
    """
    rotation = np.asarray(rotation, dtype=float)
    quat = Rotation.from_matrix(rotation.reshape(-1, 3, 3)).as_quat(scalar_first=scalar_first)
    if len(quat) > 1:
        flips = np.cumprod(np.where(np.sum(quat[1:] * quat[:-1], axis=1) < 0, -1.0, 1.0))
        quat[1:] *= flips[:, None]
    return quat.reshape(rotation.shape[:-2] + (4,))


def rotation_angle_deg(R_a, R_b) -> np.ndarray:
    """Angle (degrees) of the rotation taking ``R_a`` to ``R_b``, per frame: |log(R_a^T R_b)|.

    NaN in frames where either is unknown (NaN).
    """
    R_a = np.asarray(R_a, dtype=float)
    R_b = np.asarray(R_b, dtype=float)
    rel = np.swapaxes(R_a, -1, -2) @ R_b
    shape = rel.shape[:-2]
    rel = rel.reshape(-1, 3, 3)
    angle = np.full(len(rel), np.nan)   # NaN where either rotation is unknown
    known = np.isfinite(rel).all(axis=(1, 2))
    if known.any():
        angle[known] = np.degrees(Rotation.from_matrix(rel[known]).magnitude())
    return angle.reshape(shape)


def nearest_rotation(A) -> np.ndarray:
    """The proper rotations nearest matrices ``A (..., 3, 3)`` in the Frobenius norm (the
    rotation of the polar decomposition, by SVD with the reflection fixed)."""
    U, _, Vt = np.linalg.svd(np.asarray(A, dtype=float))
    sign = np.sign(np.linalg.det(U @ Vt))
    sign = np.where(sign == 0, 1.0, sign)
    return (U * np.stack([np.ones_like(sign), np.ones_like(sign), sign], -1)[..., None, :]) @ Vt


def skew(v) -> np.ndarray:
    """Skew matrices [v]x ``(..., 3, 3)`` of vectors ``(..., 3)``: ``skew(a) @ b = a x b``."""
    v = np.asarray(v, dtype=float)
    z = np.zeros(v.shape[:-1])
    return np.stack([np.stack([z, -v[..., 2], v[..., 1]], -1),
                     np.stack([v[..., 2], z, -v[..., 0]], -1),
                     np.stack([-v[..., 1], v[..., 0], z], -1)], -2)


def left_jacobian(omega) -> np.ndarray:
    """SO(3) left Jacobians ``(..., 3, 3)`` of rotation vectors ``omega (..., 3)`` (radians):
    ``exp([w + d]x) ~ exp([J_l(w) d]x) exp([w]x)`` for small d,
    ``J_l = I + (1 - cos t) / t^2 [w]x + (t - sin t) / t^3 [w]x^2`` with t = |w|, by its series
    below t = 1e-4 (where the closed form loses digits)."""
    omega = np.asarray(omega, dtype=float)
    theta2 = np.einsum("...i,...i->...", omega, omega)
    theta = np.sqrt(theta2)
    small = theta < 1e-4
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 0.5 - theta2 / 24.0, (1.0 - np.cos(safe)) / safe**2)
    b = np.where(small, 1.0 / 6.0 - theta2 / 120.0, (safe - np.sin(safe)) / safe**3)
    W = skew(omega)
    return np.eye(3) + a[..., None, None] * W + b[..., None, None] * (W @ W)


def _smooth_rows(G, rhs, chains, S):
    """Rows of Q minimising ``sum_m (q_m G_m q_m^T - 2 q_m rhs_m) + sum over each chain of
    d_t S d_t^T`` with d_t the second difference of its rows in time: per chain one
    symmetric banded system (`scipy.linalg.solveh_banded`) of block-pentadiagonal matrix
    ``blockdiag(G_t) + (D^T D) kron S``, its g rows (sharing G) as right-hand sides."""
    from scipy.linalg import solveh_banded

    n, L, g = chains.shape
    r = S.shape[0]
    Q = np.empty_like(rhs)
    if L < 3:   # no second difference: every row alone
        return np.einsum("mij,mj->mi", np.linalg.inv(G), rhs)
    D = np.diff(np.eye(L), 2, axis=0)
    DtD = D.T @ D
    u = 3 * r - 1                                   # instants t and t + 2 are coupled
    a_idx, b_idx = np.meshgrid(np.arange(r), np.arange(r), indexing="ij")
    for rows in chains:
        blocks = [G[rows[:, 0]] + DtD.diagonal()[:, None, None] * S,
                  np.diagonal(DtD, 1)[:, None, None] * S,
                  np.diagonal(DtD, 2)[:, None, None] * S]
        ab = np.zeros((u + 1, L * r))
        for k, block in enumerate(blocks):
            # entry (t r + a, (t + k) r + b) of the upper triangle at ab[u + i - j, j]
            keep = (k > 0) | (b_idx >= a_idx)
            a, b = a_idx[keep], b_idx[keep]
            t = np.arange(L - k)[:, None]
            ab[u - k * r + a - b, (t + k) * r + b] = block[:, a, b]
        q = solveh_banded(ab, rhs[rows.reshape(-1)].reshape(L, g, r).transpose(0, 2, 1)
                          .reshape(L * r, g), check_finite=False)
        Q[rows.reshape(-1)] = q.reshape(L, r, g).transpose(0, 2, 1).reshape(L * g, r)
    return Q


def low_rank_fill(W: np.ndarray, mask: np.ndarray, rank: int, *, iterations: int = 300,
                  tol: float = 1e-6, ridge: float = 1e-9, chains=None, smooth: float = 0.0):
    """Rank-``rank`` factors of a matrix with missing entries, by alternating least squares.

    Starts from the SVD of the matrix with each column's missing entries set to its known mean,
    then solves in turn for the rows of Q and the columns of B on the known entries only
    (a ``ridge`` relative to the normal matrices keeps rows and columns with few entries
    determined).

    Parameters
    ----------
    W : ndarray of shape (M, N)
        The matrix; entries where ``mask`` is False are ignored.
    mask : ndarray of bool, shape (M, N)
    rank : int
    chains : ndarray of int, shape (n, L, g), optional
        The rows in time order: ``chains[i, t]`` are the g rows of instant t of sequence i (the
        x and y rows of a camera's frame), which must share their mask. With ``smooth``, every
        row is in exactly one chain.
    smooth : float
        Weight of the second difference in time of each chain's rows of Q, measured as the
        RMS acceleration it gives the columns (``sum_t ||(q_t - 2 q_t-1 + q_t-2) B||^2 / N``,
        in the units of W squared per instant squared, against the squared error of one known
        entry). It decides the directions of Q that the entries known at an instant leave open
        (an instant where fewer than ``rank`` columns are known) by the neighbouring instants,
        as smooth motion would, instead of leaving them to the ridge; 0 fits every row alone.

    Returns
    -------
    Q : ndarray of shape (M, rank)
    B : ndarray of shape (rank, N)
        ``Q @ B`` fits the known entries and fills the others.
    """
    if rank > min(W.shape):
        raise SkelError(f"expected a rank of at most {min(W.shape)} (the reliable features and "
                        f"frames available), got {rank}", field="rank")
    counts = mask.sum(axis=0)
    if (counts == 0).any():
        raise SkelError("a reliable feature is seen in no frame", field="tracks")
    if smooth > 0:
        chains = np.asarray(chains)
        if chains.ndim != 3 or np.sort(chains.ravel()).tolist() != list(range(len(W))):
            raise SkelError(f"expected chains (n, L, g) holding every row of the {len(W)} once, "
                            f"got shape {chains.shape}", field="chains")
    known = np.where(mask, W, 0.0)
    filled = np.where(mask, W, (known.sum(axis=0) / counts)[None])
    U, s, Vt = np.linalg.svd(filled, full_matrices=False)
    Q, B = U[:, :rank] * s[:rank], Vt[:rank]
    M = mask.astype(float)
    eye = np.eye(rank)
    scale = float(np.mean(W[mask] ** 2)) or 1.0
    previous = np.inf
    n = W.shape[1]
    # rows with the same mask share the normal matrix of their row of Q (the x and y rows of a
    # frame always; the frames where the same features are known): one inverse per pattern
    patterns, which = np.unique(mask, axis=0, return_inverse=True)
    Mu = patterns.astype(float)
    for _ in range(iterations):
        # the normal matrices sum_m M_mn q_m q_m^T (and over n for Q) as one matrix product
        # of the mask with the outer products (einsum over three operands is far slower)
        G = (M.T @ (Q[:, :, None] * Q[:, None, :]).reshape(len(Q), -1)).reshape(n, rank, rank)
        G += (ridge * np.trace(G, axis1=1, axis2=2) / rank + 1e-12)[:, None, None] * eye
        B = np.linalg.solve(G, (Q.T @ known).T[..., None])[..., 0].T
        Bt = B.T
        G = (Mu @ (Bt[:, :, None] * Bt[:, None, :]).reshape(n, -1)).reshape(-1, rank, rank)
        G += (ridge * np.trace(G, axis1=1, axis2=2) / rank + 1e-12)[:, None, None] * eye
        if smooth > 0:
            Q = _smooth_rows(G[which], known @ Bt, chains, smooth * (B @ Bt) / n)
        else:
            Q = np.einsum("mij,mj->mi", np.linalg.inv(G)[which], known @ Bt)
        cost = float(np.sum(M * (Q @ B - W) ** 2)) / max(M.sum(), 1) / scale
        if previous - cost < tol * cost:
            break
        previous = cost
    return Q, B


def _horn_quaternions(H, e0):
    """Optimal rotations as unit quaternions (w, x, y, z), and the largest eigenvalue, per frame.

    Horn's (1987) closed form: the rotation maximising sum w (R a) . b is the eigenvector of the
    largest eigenvalue of a 4x4 key matrix built from H = sum w a b^T. The eigenvalue is found by
    Newton's method on the characteristic polynomial, started at its upper bound
    e0 = (sum w |a|^2 + sum w |b|^2) / 2, and the eigenvector as a column of the adjugate of
    (K - lambda I): Theobald's QCP (Acta Cryst A 2005; Liu et al., J Comput Chem 2010). All of it
    is element-wise arithmetic over frames, about ten times faster than a batched SVD, and it can
    only return rotations (no reflection case exists). Frames where that adjugate column is too
    small to trust get NaN here; the caller solves them by SVD.
    """
    Sxx, Sxy, Sxz = H[:, 0, 0], H[:, 0, 1], H[:, 0, 2]
    Syx, Syy, Syz = H[:, 1, 0], H[:, 1, 1], H[:, 1, 2]
    Szx, Szy, Szz = H[:, 2, 0], H[:, 2, 1], H[:, 2, 2]
    k00, k01, k02, k03 = Sxx + Syy + Szz, Syz - Szy, Szx - Sxz, Sxy - Syx
    k11, k12, k13 = Sxx - Syy - Szz, Sxy + Syx, Szx + Sxz
    k22, k23, k33 = -Sxx + Syy - Szz, Syz + Szy, -Sxx - Syy + Szz
    # Characteristic polynomial lambda^4 + c2 lambda^2 + c1 lambda + c0 (K is traceless).
    c2 = -2.0 * np.einsum("nij,nij->n", H, H)
    c1 = -8.0 * (Sxx * (Syy * Szz - Syz * Szy) - Sxy * (Syx * Szz - Syz * Szx)
                 + Sxz * (Syx * Szy - Syy * Szx))
    c0 = (k00 * k11 - k01 * k01) * (k22 * k33 - k23 * k23) \
        - (k00 * k12 - k02 * k01) * (k12 * k33 - k13 * k23) \
        + (k00 * k13 - k03 * k01) * (k12 * k23 - k13 * k22) \
        + (k01 * k12 - k02 * k11) * (k02 * k33 - k03 * k23) \
        - (k01 * k13 - k03 * k11) * (k02 * k23 - k03 * k22) \
        + (k02 * k13 - k03 * k12) * (k02 * k13 - k03 * k12)
    lam = e0.copy()
    for _ in range(50):
        l2 = lam * lam
        step = ((l2 + c2) * l2 + c1 * lam + c0) / np.where(
            (dp := (4 * l2 + 2 * c2) * lam + c1) != 0, dp, 1.0)
        lam -= step
        if np.all(np.abs(step) <= 1e-13 * np.abs(lam)):
            break
    # Row 0's own diagonal entry never enters its cofactors, so k00 - lambda is not needed.
    a11, a22, a33 = k11 - lam, k22 - lam, k33 - lam
    # Cofactors of row 0 of the symmetric A = K - lambda I, from 2x2 minors of its rows 2, 3.
    m01, m02, m03 = k02 * k13 - k03 * k12, k02 * k23 - k03 * a22, k02 * a33 - k03 * k23
    m12, m13, m23 = k12 * k23 - k13 * a22, k12 * a33 - k13 * k23, a22 * a33 - k23 * k23
    q = np.stack([a11 * m23 - k12 * m13 + k13 * m12,
                  -(k01 * m23 - k12 * m03 + k13 * m02),
                  k01 * m13 - a11 * m03 + k13 * m01,
                  -(k01 * m12 - a11 * m02 + k12 * m01)], axis=1)
    norm = np.linalg.norm(q, axis=1)
    # The column vanishes when the eigenvector is orthogonal to e_0 (a rotation of ~180 deg):
    # then it carries no digits worth keeping.
    trusted = norm > 1e-4 * np.abs(lam) ** 3
    q = q / np.where(trusted, norm, np.nan)[:, None]
    return q, lam


def _rotation_svd(H):
    """Kabsch by SVD with the reflection fix: the fallback for frames QCP cannot trust."""
    return nearest_rotation(np.swapaxes(H, 1, 2))


def _matrix_from_wxyz(q):
    """Rotation matrices of unit quaternions (w, x, y, z), NaN rows giving NaN: what
    ``Rotation.from_quat(q, scalar_first=True).as_matrix()`` gives (a test holds them equal),
    written out because it is the inner step of `fit_rigid` and about 2.5 times faster."""
    w, x, y, z = q.T
    return np.stack([
        np.stack([w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z], -1),
    ], axis=1)


def fit_rigid(source, target, *, weights=None, min_points: int = 3):
    """Least-squares rigid transform from ``source`` to ``target`` points, per frame.

    Spoor & Veldpaus (1980) / Soderkvist & Wedin (1993): the rotation minimising the weighted
    sum of squared distances, never a reflection. It is computed by Horn's quaternion method
    (see `_horn_quaternions`), with an SVD for the rare frames where that is ill-conditioned.

    Parameters
    ----------
    source : ndarray of shape (M, 3) or (N, M, 3)
        Points in the frame being placed (e.g. a marker cluster in its reference posture).
    target : ndarray of shape (M, 3) or (N, M, 3)
        The same points observed in each frame.
    weights : ndarray of shape (M,) or (N, M), optional
        Non-negative weights; a NaN in source or target gives that point weight 0 in that frame.
    min_points : int
        Frames with fewer usable points (or collinear ones) get a NaN transform.

    Returns
    -------
    T_target_source : ndarray of shape (N, 4, 4)
        ``target ~= T @ source``; NaN as a whole where the fit is undefined.
    rms : ndarray of shape (N,)
        Root mean square (weighted) distance of the fitted points, mm; NaN where undefined.
    """
    source = np.asarray(source, dtype=float)
    target = np.asarray(target, dtype=float)
    if source.shape[-1:] != (3,) or target.shape[-1:] != (3,) or source.ndim not in (2, 3) \
            or target.ndim not in (2, 3):
        raise SkelError(f"expected points of shape (M, 3) or (N, M, 3), got source "
                        f"{source.shape} and target {target.shape}", field="fit_rigid")
    if source.shape[-2] != target.shape[-2]:
        raise SkelError(f"expected the same number of points, got {source.shape[-2]} in source "
                        f"and {target.shape[-2]} in target", field="fit_rigid")
    if min_points < 3:
        raise SkelError(f"expected min_points >= 3, got {min_points}", field="min_points")
    n_frames = max(source.shape[0] if source.ndim == 3 else 1,
                   target.shape[0] if target.ndim == 3 else 1)
    shape = (n_frames,) + source.shape[-2:]
    w = np.ones(shape[:2]) if weights is None else np.broadcast_to(
        np.asarray(weights, dtype=float), shape[:2])
    if np.any(w < 0) or not np.all(np.isfinite(w)):
        raise SkelError("expected finite, non-negative weights", field="weights")
    if n_frames <= _CHUNK:
        return _fit_rigid_frames(source, target, w, min_points)
    # In blocks of frames, so that the intermediate arrays stay in cache (about 1.4x faster
    # at 100,000 frames than one pass).
    parts = [_fit_rigid_frames(source if source.ndim == 2 else source[i:i + _CHUNK],
                               target if target.ndim == 2 else target[i:i + _CHUNK],
                               w[i:i + _CHUNK], min_points)
             for i in range(0, n_frames, _CHUNK)]
    return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])


_CHUNK = 8192


def _fit_rigid_frames(source, target, w, min_points):
    """`fit_rigid` on checked inputs: ``w`` (N, M); source and target (M, 3) or (N, M, 3)."""
    shape = w.shape + (3,)
    # (isnan of the coordinates' sum: one pass instead of three, and the same mask)
    usable = ~(np.isnan(source[..., 0] + source[..., 1] + source[..., 2])
               | np.isnan(target[..., 0] + target[..., 1] + target[..., 2])) & (w > 0)
    w = np.where(usable, w, 0.0)
    # Unusable points weigh 0; only their NaNs must go (0 * NaN is NaN).
    tgt = np.where(np.isnan(target), 0.0, target)
    w_sum = w.sum(axis=1)
    safe = np.where(w_sum > 0, w_sum, 1.0)
    if source.ndim == 2 and np.isfinite(source).all():
        # One layout for every frame (the usual case): its centres are a matrix product.
        c_src = (w @ source) / safe[:, None]
        d_src = source - c_src[:, None]
    else:
        src = np.where(np.isnan(source), 0.0, np.broadcast_to(source, shape))
        c_src = (w[:, None, :] @ src)[:, 0] / safe[:, None]
        d_src = src - c_src[:, None]
    c_tgt = (w[:, None, :] @ tgt)[:, 0] / safe[:, None]
    d_tgt = tgt - c_tgt[:, None]
    wd_src = w[..., None] * d_src
    wd_tgt = w[..., None] * d_tgt
    H = np.swapaxes(wd_src, 1, 2) @ d_tgt
    e0 = 0.5 * (np.einsum("nmi,nmi->n", wd_src, d_src) + np.einsum("nmi,nmi->n", wd_tgt, d_tgt))
    q, lam = _horn_quaternions(H, e0)
    R = _matrix_from_wxyz(q)
    untrusted = np.isnan(q[:, 0])
    if untrusted.any():
        R[untrusted] = _rotation_svd(H[untrusted])
    t = c_tgt - np.einsum("nij,nj->ni", R, c_src)
    T = make_transform(R, t)

    # The least sum of squares is 2 (e0 - lambda) (QCP); where it is a tiny difference of large
    # numbers (a fit better than 1e-6 of the points' spread), compute it from the residuals.
    ssd = 2.0 * (e0 - lam)
    exact = untrusted | ~(ssd > 1e-6 * 2.0 * e0)
    if exact.any():
        residual = d_src[exact] @ np.swapaxes(R[exact], 1, 2) - d_tgt[exact]
        ssd[exact] = np.einsum("nmi,nmi->n", w[exact][..., None] * residual, residual)
    rms = np.sqrt(np.maximum(ssd, 0.0) / safe)

    # Collinear points leave the rotation about their line undefined: H then has rank 1, so all
    # its 2x2 minors (the entries of its cofactor matrix) vanish. Their sum of squares equals
    # s1^2 s2^2 + s1^2 s3^2 + s2^2 s3^2 exactly, without the cancellation of a determinant.
    c0, c1, c2 = H[:, :, 0], H[:, :, 1], H[:, :, 2]
    minors = sum(np.einsum("ni,ni->n", c, c) for c in
                 (np.cross(c1, c2), np.cross(c2, c0), np.cross(c0, c1)))
    scale = np.einsum("nij,nij->n", H, H)
    degenerate = (usable.sum(axis=1) < min_points) | (scale == 0) \
        | (minors <= COLLINEAR_RATIO**2 * scale**2)
    T[degenerate] = np.nan
    rms[degenerate] = np.nan
    return T, rms


__all__ = ["make_transform", "invert_transform", "transform_points", "fit_rigid",
           "rotation_from_quaternion", "quaternion_from_rotation", "rotation_angle_deg",
           "nearest_rotation", "skew", "left_jacobian", "low_rank_fill"]
