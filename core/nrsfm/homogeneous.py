"""Homogeneous factorisation of calibrated 3D marker data (paper section 2.6, eq. 15-21).

The model
---------
``W`` (3N x P) stacks the 3D positions (mm) of P markers in N frames, three rows (x, y, z) per
frame. Each frame is a rigid transform of a combination of K homogeneous basis shapes::

    W_t = sum_k l_k(t) T(t) S_k,  T(t) = [R(t) | t(t)] (3 x 4),  S_k = [B_k; h_k] (4 x P)  (16-18)

so ``W = Q B`` with the frame block of Q ``q(t) = [l_1 T, ..., l_K T]`` (3 x 4K).

**The rank is 3K+1, not 4K.** A homogeneous point set has its 4th row equal to 1 in every frame:
``sum_k l_k(t) h_k = 1`` for all t. If the coefficient vectors l(t) span R^K (anything else means
fewer basis shapes would do), this forces every column of H = [h_1; ...; h_K] to be the same
vector c, i.e. ``h_k = c_k 1``; after the change of basis ``l -> (c . l, ...)`` of the
coefficients (part of the factorisation's freedom) ``h_1 = 1`` and ``h_k = 0`` for k >= 2 and
``l_1 = 1``::

    W_t = R(t) (B_1 + sum_{k>=2} l_k(t) B_k) + t(t) 1^T.

S_1 is a (homogeneous) shape, the mean shape; S_2..S_K are (homogeneous) directions, the
deformation modes. The row space of W is spanned by the 3K+1 rows of [B_1; 1^T; B_2; ...; B_K]:
the paper's bound 4K counts a translation column ``l_k t`` for each k whose rows h_k are zero,
so those K-1 columns of Q cannot be seen in W, and a rank-4K truncation would only add K-1 noise
directions (for K = 1 the two agree). This module therefore truncates at r = 3K+1.

The algebraic initialisation (steps 1-3 of the paper)
-----------------------------------------------------
1. Rank-r truncated SVD ``W ~ Q_ S_`` (Q_ = U sqrt(N), S_ = D V^T / sqrt(N)). Missing entries
   are first filled with a rigid (Procrustes) prediction, then by iterative rank-r imputation.
2. The corrective transform G (r x r), ``Q = Q_ G``, ``B = G^-1 S_``. The SVD basis of the
   r-dimensional space is arbitrary, so the per-frame blocks q_(t) are *not* yet of the form
   ``[R, t, l_2 R, ...]``, and the re-ordering of eq. 20 is only meaningful after G. G is built
   column group by column group, each from a linear problem:

   a. The rotation columns G_1 (r x 3), ``R(t) = q_(t) G_1``, from the homogeneous
      (orthonormality) constraint ``q_(t) M q_(t)^T = I_3`` with ``M = G_1 G_1^T``: 6 linear
      equations per frame in the r(r+1)/2 entries of the symmetric M, solved by least squares;
      G_1 is the rank-3 factor of M (its three positive eigenpairs). This fixes R(t) up to one
      global orthogonal matrix (the object-frame gauge); the reflection is removed by det +1.
   b. All K rotation-block column groups N_j (r x 3), ``q_(t) N_j = lambda_j(t) R(t)``: with R(t)
      from (a), ``R(t)^T q_(t) N`` must be a multiple of I_3 (8 linear, homogeneous equations per
      frame); the solution space is K-dimensional (the true blocks, in any basis) and is the
      K smallest right singular vectors of the stacked system.
   c. The translation column g: ``B = G^-1 S_`` must have its homogeneous row equal to 1^T.
      That row is ``w^T S_ / (w^T g)`` with w the left null vector of [N_1 ... N_K], so
      ``g = alpha w`` with ``alpha = mean(w^T S_)``; components of g inside the span of the
      blocks only move the object origin (gauge).

   ``G = [N_1, g, N_2, ..., N_K]``.
3. Per frame, the rank-1 factorisation of eq. 20-21: the K rotation blocks of ``q(t) = q_(t) G``
   re-ordered into a K x 9 matrix ``lambda(t) vec(R(t))^T`` (in the 3K+1 layout the translation
   appears once, so the re-ordered block is K x 9 rather than K x 12), whose leading singular
   pair gives lambda(t) and R(t) (det +1, then projected onto SO(3)); t(t) is the translation
   column. Finally the coefficients are re-mixed (a K x K change of basis) so that one of them,
   ``l_1 = a . lambda``, is the constant 1.

When P < 3K+1 (e.g. K >= 3 on an 8-marker cluster) the rank bound says nothing and the
algebraic route is impossible; the model is still well posed, and is initialised instead by a
generalised Procrustes fit (rigid poses and mean shape) followed by PCA of the residual
deformation in the object frame. ``init="auto"`` computes both when it can and starts the
refinement from the one with the smaller residual.

Refinement (step 4)
-------------------
`scipy.optimize.least_squares` (trust region, LSMR on the sparse Jacobian) over, per frame, a
rotation vector (a left update ``R = exp([w]x) R_0`` of the initial rotation, so no rotation
vector goes near pi), the translation and l_2..l_K, and over the K basis shapes. Every T(t) is a
rotation matrix by construction, so it is rigid and proper (det +1) to rounding. The Jacobian is
analytic; each residual row has 4K+3 non-zeros, so the cost per iteration is linear in frames.
Missing markers contribute no residual (weight 0). The rows of the rotation-free-modes condition
(below) are appended.

The gauge (what the returned factors mean)
------------------------------------------
The model is unchanged by (i) a rigid change of object frame, (ii) adding multiples of the
modes to the mean shape, (iii) mixing the modes, (iv) adding a translation to a mode (absorbed
by t(t)). The result is put in this canonical form:

* ``coeffs[:, 0] = 1``; ``basis[0]`` is the mean shape (the average over frames of the object-
  frame shapes: the other coefficients have zero mean over frames).
* ``basis[1:]`` are the deformation modes: centred (zero centroid, so the cluster centroid moves
  rigidly with T(t) and t(t) is defined), mutually orthogonal (Frobenius) and ordered by
  amplitude; their coefficients are uncorrelated with unit variance over frames, so a mode is
  the one-standard-deviation deformation in mm. The sign makes a mode's largest entry positive.
  A mode the data does not need (zero amplitude, e.g. rigid data with K >= 2) is returned as
  zero with zero coefficients.
* the object frame: ``T_world_object[reference_frame] = reference_pose`` (default frame 0 and
  the identity, i.e. the object frame is the world frame at frame 0). For ``skel correct
  --method factor`` pass ``reference_pose = T_world_cluster`` of the reference posture: the
  object frame is then the bone frame (the cluster frame at the reference frame), or re-base a
  result afterwards with `rebase`.

Rotation-free modes (what T(t) means for K >= 2)
-----------------------------------------------
(i)-(iv) are exact symmetries. A mode equal to an infinitesimal rotation of the mean shape,
``w x B_1``, is not one, but it trades against R(t) to first order: the cost is nearly flat
along it, so without a further condition the split of the motion between T(t) and the modes is
weakly determined. On the synthetic gait clusters (`skel.synth.markers.gait`, 8 markers, 300
frames) the unconstrained refinement wanders along that valley for up to 100 evaluations and
ends with thigh and shank rotations 4-6.5 deg off (K = 2..5) where the rigid fit is 1.2 and 0.7
deg off, at the same residual. So by default (``rotation_free_modes=True``) the modes must carry
no rotation of the average shape::

    C_k = sum_p avg_c(p) x B_k(p) = 0,   avg = B_1 + sum_k mean_t(l_k) B_k, centred.

C_k is ``J w`` for a rotation-like mode ``w x avg_c`` (J the inertia tensor) and is unchanged by
(i)-(iv). In the refinement it enters as residual rows, per frame the net rotation of that
frame's deformation about the mean shape, ``sum_p B_1c(p) x sum_k l_k(t) B_k(p)`` (divided by the
shape's size, weight `MODE_ROTATION_WEIGHT`), which is unchanged by scaling or mixing the modes,
plus rows holding the coefficients' means at 0 (`MEAN_COEFFICIENT_WEIGHT`) so that the mean
shape is the average shape. Both initialisations are first moved onto the condition
(`_remove_mode_rotation`: each mode's rotation is transferred to the poses). This is a
Tisserand-like definition: T(t) is the rigid motion of the average shape and the deformation
has no net rotation about it, as a Spoor & Veldpaus fit of the mean shape would say to first
order. It restricts the model by 3(K-1) parameters (counted in ``dof``). On the gait clusters
the residual hardly changes (thigh K = 3: 0.768 vs 0.766 mm), the rotation errors stay at the
rigid fit's (1.20 and 0.71 deg for every K) and the refinement converges in 3 evaluations.
``rotation_free_modes=False`` gives the paper's unconstrained model. With ``refine=False`` the
condition is not applied.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.optimize import least_squares, minimize
from scipy.spatial.transform import Rotation

from ..errors import SkelError
from ..geometry import fit_rigid, invert_transform, make_transform, transform_points
from ..types import Poses, Shapes
from .common import skew

#: A frame needs this many seen, non-collinear markers for its pose to be defined.
MIN_MARKERS_PER_FRAME = 3
#: Weight of the rotation-free-modes rows (one 3-row block per frame, in mm: the deformation's
#: net rotation about the mean shape, divided by its size). 10 makes the condition hard in
#: practice (the rotation a mode carries ends below ~1e-5 rad per unit coefficient) and keeps the
#: Jacobian's columns comparable; 1 leaves ~1e-3 rad, 100 slows LSMR down.
MODE_ROTATION_WEIGHT = 10.0
#: Weight of the rows keeping each coefficient's mean over frames at 0 (per sqrt(frame)). They
#: only fix a gauge, but the rotation rows refer to the mean shape, so a weak hold lets the
#: optimiser slide the mean shape away from the average shape to dodge the condition.
MEAN_COEFFICIENT_WEIGHT = 100.0
#: Most LSMR iterations per trust-region step (an inexact Newton step; the trust region still
#: decides each step). Unbounded (scipy's default, the number of parameters), a step on 100
#: frames of 50 triangulated points with K = 4 ran ~1,000 iterations and the refinement took
#: 53 s; capped at 200 it took 12 s and ended at the same 100-evaluation cap within 5% of the
#: same residual.
LSMR_MAXITER = 200
INITS = ("auto", "factor", "procrustes")


@dataclass(frozen=True)
class HomogeneousResult:
    """The factorisation ``xyz[t] ~ T_world_object[t] (sum_k coeffs[t, k] basis[k])``.

    Attributes
    ----------
    T_world_object : ndarray (N, 4, 4)
        T(t), proper rigid transforms (mm); NaN as a whole in frames left out (``too_few="nan"``).
    coeffs : ndarray (N, K)
        l(t); ``coeffs[:, 0] = 1`` (the mean shape), the others zero mean, unit variance.
    basis : ndarray (K, P, 3)
        The Euclidean part of the homogeneous basis shapes in the object frame: ``basis[0]`` the
        mean shape (S_1 = [basis[0]^T; 1]), ``basis[1:]`` the modes (S_k = [basis[k]^T; 0]), mm.
    points : ndarray (N, P, 3)
        The reconstruction in the world frame (mm), every marker, seen or not.
    rms_mm : float
        Root mean square distance (mm) between the reconstruction and the seen markers, per
        marker per frame (the paper's Tables 3-4 measure).
    success : bool
        The refinement met a convergence criterion (or ``refine=False``).
    rms_init_mm : float
        The same measure at the initialisation.
    init : str
        Which initialisation the refinement started from: "factor" or "procrustes".
    dof : int
        Residual degrees of freedom: seen coordinates minus free parameters (gauge removed). With
        isotropic noise of sigma per coordinate, ``rms_mm ~ sigma sqrt(3 dof / n_seen_coords)``.
    n_fev : int
        Function evaluations of the refinement.
    message : str
        The optimiser's message.
    """

    T_world_object: np.ndarray
    coeffs: np.ndarray
    basis: np.ndarray
    points: np.ndarray
    rms_mm: float
    success: bool
    rms_init_mm: float
    init: str
    dof: int
    n_fev: int
    message: str

    @property
    def k(self) -> int:
        return self.basis.shape[0]


# ----------------------------------------------------------------------------------------------
# small helpers


def _project_so3(A: np.ndarray) -> np.ndarray:
    """Nearest rotations (det +1) to matrices (n, 3, 3), in the Frobenius norm."""
    U, _, Vt = np.linalg.svd(A)
    d = np.sign(np.linalg.det(U @ Vt))
    d[d == 0] = 1.0
    U = U.copy()
    U[:, :, 2] *= d[:, None]
    return U @ Vt


def _left_jacobian(omega: np.ndarray) -> np.ndarray:
    """SO(3) left Jacobian: exp([w + d]x) ~ exp([J_l(w) d]x) exp([w]x) for small d."""
    theta2 = np.einsum("ni,ni->n", omega, omega)
    theta = np.sqrt(theta2)
    small = theta < 1e-4
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 0.5 - theta2 / 24.0, (1.0 - np.cos(safe)) / safe**2)
    b = np.where(small, 1.0 / 6.0 - theta2 / 120.0, (safe - np.sin(safe)) / safe**3)
    W = skew(omega)
    return np.eye(3) + a[:, None, None] * W + b[:, None, None] * (W @ W)


def _shapes(coeffs_rest: np.ndarray, basis: np.ndarray) -> np.ndarray:
    """Object-frame shapes (N, P, 3) from l_2..l_K (N, K-1) and the basis (K, P, 3)."""
    return basis[0][None] + np.einsum("nk,kpj->npj", coeffs_rest, basis[1:])


def _world(R, t, coeffs_rest, basis) -> np.ndarray:
    return np.einsum("nij,npj->npi", R, _shapes(coeffs_rest, basis)) + t[:, None, :]


def _rms(points: np.ndarray, X: np.ndarray, vis: np.ndarray) -> float:
    d = points[vis] - X[vis]
    return float(np.sqrt(np.einsum("ni,ni->", d, d) / max(len(d), 1)))


def _n_parameters(n_frames: int, n_markers: int, k: int) -> int:
    """Free parameters of the model with the exact gauge freedoms removed."""
    gauge = 6 + (k - 1) + (k - 1) ** 2 + 3 * (k - 1)
    return n_frames * (6 + k - 1) + 3 * n_markers * k - gauge


# ----------------------------------------------------------------------------------------------
# gauge


def _canonical(R, t, l, B):
    """The canonical gauge of the module docstring, except the object frame (`_rebase_parts`)."""
    R, t, l, B = R.copy(), t.copy(), l.copy(), B.copy()
    K, P = B.shape[0], B.shape[1]
    n = len(R)
    if K == 1:
        return R, t, l, B
    d = B[1:].mean(axis=1)                                   # mode translations -> t(t)
    B[1:] -= d[:, None, :]
    t += np.einsum("nij,nj->ni", R, l @ d)
    lbar = l.mean(axis=0)                                    # mean coefficient -> mean shape
    B[0] += np.einsum("k,kpj->pj", lbar, B[1:])
    l -= lbar
    Lq, Lr = np.linalg.qr(l)                                 # PCA of the deformation l B
    core = Lr @ B[1:].reshape(K - 1, 3 * P)
    u, s, vt = np.linalg.svd(core, full_matrices=False)
    coef = (Lq @ u) * np.sqrt(n)
    modes = (s[:, None] * vt) / np.sqrt(n)
    scale = max(np.linalg.norm(B[0] - B[0].mean(axis=0)), 1e-300)
    for j in range(K - 1):
        if s[j] / np.sqrt(n) <= 1e-12 * scale:
            coef[:, j] = 0.0
            modes[j] = 0.0
            continue
        if modes[j, np.argmax(np.abs(modes[j]))] < 0:
            modes[j] *= -1.0
            coef[:, j] *= -1.0
    B[1:] = modes.reshape(K - 1, P, 3)
    return R, t, coef, B


def _rebase_parts(R, t, B, T_old_new):
    """New object frame given in the old one: ``T_world_new = T_world_old @ T_old_new``."""
    A_R, A_t = T_old_new[:3, :3], T_old_new[:3, 3]
    R_new = R @ A_R
    t_new = t + R @ A_t
    B_new = B.copy()
    B_new[0] = (B[0] - A_t) @ A_R          # p_new = A_R^T (p_old - A_t), row vectors
    B_new[1:] = B[1:] @ A_R
    return R_new, t_new, B_new


def rebase(result: HomogeneousResult, T_old_new) -> HomogeneousResult:
    """The same factorisation in another object frame.

    ``T_old_new`` (4, 4) is the new object frame expressed in the old one; then
    ``T_world_new(t) = T_world_old(t) @ T_old_new`` and the basis is re-expressed so that the
    reconstruction is unchanged. To make frame r's pose equal to a given ``T_world_bone`` (the
    cluster frame at the reference posture), use
    ``T_old_new = inv(result.T_world_object[r]) @ T_world_bone``.
    """
    T_old_new = np.asarray(T_old_new, dtype=float)
    if T_old_new.shape != (4, 4) or not np.all(np.isfinite(T_old_new)):
        raise SkelError(f"expected a finite (4, 4) transform, got shape {T_old_new.shape}",
                        field="T_old_new")
    Poses(np.zeros(1), T_old_new[None])  # validates rigidity, raises SkelError otherwise
    T = result.T_world_object
    ok = ~np.isnan(T[:, 0, 0])
    R, t, B = _rebase_parts(T[ok, :3, :3], T[ok, :3, 3], result.basis, T_old_new)
    T_new = np.full_like(T, np.nan)
    T_new[ok] = make_transform(R, t)
    return HomogeneousResult(T_new, result.coeffs, B, result.points, result.rms_mm,
                             result.success, result.rms_init_mm, result.init, result.dof,
                             result.n_fev, result.message)


# ----------------------------------------------------------------------------------------------
# initialisations


def _procrustes(X, vis, n_iter: int = 50):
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


def _pca_init(X, vis, T, mean_shape, k: int, n_iter: int = 30):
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


def _remove_mode_rotation(R, t, l, B):
    """Move the rotation each mode carries (about the mean shape) into the poses, to first order.

    ``B_k -> B_k - w_k x B_1c`` with ``w_k = J^-1 C_k`` (J the inertia tensor of the centred
    mean shape, C_k as in `_mode_rotation`), and ``R(t) -> R(t) exp([sum_k l_k(t) w_k]x)`` about
    the mean shape's centroid. A start that satisfies the rotation-free condition.
    """
    k = B.shape[0]
    if k == 1:
        return R, t, l, B
    B = B.copy()
    centroid = B[0].mean(axis=0)
    mean_c = B[0] - centroid
    J = np.sum(mean_c**2) * np.eye(3) - mean_c.T @ mean_c
    C = np.cross(mean_c[None], B[1:]).sum(axis=1)                 # (k-1, 3)
    w = np.linalg.solve(J, C.T).T
    B[1:] -= np.cross(w[:, None, :], mean_c[None])
    R_new = R @ Rotation.from_rotvec(l @ w).as_matrix()
    t_new = t + np.einsum("nij,j->ni", R - R_new, centroid)
    return R_new, t_new, l, B


def _impute(X, vis, fill, r: int, n_iter: int = 100, tol: float = 1e-10) -> np.ndarray:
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


def _factor_init(W, k: int):
    """Steps 1-3 of the module docstring on a complete W (3N, P): (R, t, l_rest, basis).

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
    R0 = _project_so3(R0)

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
    R = _project_so3(Rt)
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


# ----------------------------------------------------------------------------------------------
# refinement


def _mode_rotation(l, B) -> np.ndarray:
    """``C_k = sum_p avg_c(p) x B_k(p)`` (K-1, 3), mm^2, for the modes k >= 2.

    ``avg`` is the average object-frame shape over frames, ``B_1 + sum_k mean(l_k) B_k``, and
    ``avg_c`` it centred. A mode equal to the infinitesimal rotation ``w x avg_c`` has
    ``C = J w`` with J the inertia tensor of the average shape, so ``C_k = 0`` says that mode k
    carries no rotation of the average shape. C is unchanged by the exact gauge freedoms.
    """
    avg = B[0] + np.einsum("k,kpj->pj", l.mean(axis=0), B[1:])
    avg_c = avg - avg.mean(axis=0)
    return np.cross(avg_c[None], B[1:]).sum(axis=1)


class _Problem:
    """Residuals and the sparse analytic Jacobian of the refinement."""

    def __init__(self, X, vis, R0, k, weight: float = 0.0, size: float = 1.0):
        self.n, self.p = vis.shape
        self.k = k
        self.R0 = R0
        # Rows of the rotation-free-modes condition (weight 0: none), divided by the size of
        # the mean shape so that they are in mm; and rows keeping the coefficients' means at 0,
        # so that the mean shape is the average shape the condition refers to.
        self.w = weight / size if k > 1 else 0.0
        self.w_mean = MEAN_COEFFICIENT_WEIGHT
        self.ti, self.pi = np.nonzero(vis)
        self.obs = X[self.ti, self.pi]
        self.nf = 6 + k - 1                         # per frame: omega(3), t(3), l_2..l_K
        self.off = self.n * self.nf
        n_obs = len(self.ti)
        nnz = 4 * k + 3
        cols = np.empty((n_obs, 3, nnz), dtype=np.int64)
        base = (self.ti * self.nf)[:, None]
        for i in range(3):
            cols[:, i, 0:3] = base + np.arange(3)
            cols[:, i, 3] = base[:, 0] + 3 + i
            cols[:, i, 4:3 + k] = base + 6 + np.arange(k - 1)
            for kk in range(k):
                cols[:, i, 3 + k + 3 * kk:6 + k + 3 * kk] = (
                    self.off + (kk * self.p + self.pi[:, None]) * 3 + np.arange(3))
        self.indices = cols.reshape(-1)
        self.indptr = np.arange(0, 3 * n_obs * nnz + 1, nnz)
        self.shape = (3 * n_obs, self.off + 3 * self.p * k)

    def pack(self, t, l, B):
        frame = np.concatenate([np.zeros((self.n, 3)), t, l], axis=1)
        return np.concatenate([frame.reshape(-1), B.reshape(-1)])

    def unpack(self, x):
        frame = x[:self.off].reshape(self.n, self.nf)
        B = x[self.off:].reshape(self.k, self.p, 3)
        return frame[:, :3], frame[:, 3:6], frame[:, 6:], B

    def rotations(self, omega):
        return Rotation.from_rotvec(omega).as_matrix() @ self.R0

    def residuals(self, x):
        omega, t, l, B = self.unpack(x)
        R = self.rotations(omega)
        Y = B[0][self.pi] + np.einsum("ok,kop->op", l[self.ti], B[1:, self.pi])
        pred = np.einsum("oij,oj->oi", R[self.ti], Y) + t[self.ti]
        r = (pred - self.obs).reshape(-1)
        if not self.w:
            return r
        D = np.einsum("nk,kpj->npj", l, B[1:])                  # deformation of each frame
        mean_c = B[0] - B[0].mean(axis=0)
        rot = np.cross(mean_c[None], D).sum(axis=1)              # (n, 3) mm^2
        return np.concatenate([r, (self.w * rot).reshape(-1),
                               self.w_mean * l.sum(axis=0) / np.sqrt(self.n)])

    def _condition_jacobian(self, l, B):
        """Rows of the condition: per frame ``w sum_p mean_c(p) x D_t(p)``, then the means."""
        k, p, n, nf = self.k, self.p, self.n, self.nf
        mean_c = B[0] - B[0].mean(axis=0)
        D = np.einsum("nk,kpj->npj", l, B[1:])
        D_c = D - D.mean(axis=1, keepdims=True)
        C = np.cross(mean_c[None], B[1:]).sum(axis=1)            # (k-1, 3): d rot / d l_k
        hat_mean = np.swapaxes(skew(mean_c), 0, 1)               # (3, p, 3)
        data = np.empty((n, 3, k - 1 + 3 * p * k))
        data[:, :, :k - 1] = C.T[None]
        data[:, :, k - 1:k - 1 + 3 * p] = np.swapaxes(-skew(D_c), 1, 2).reshape(n, 3, 3 * p)
        for j in range(k - 1):
            start = k - 1 + 3 * p * (j + 1)
            data[:, :, start:start + 3 * p] = (l[:, j, None, None, None]
                                               * hat_mean[None]).reshape(n, 3, 3 * p)
        cols = np.concatenate([
            np.broadcast_to((np.arange(n) * nf)[:, None] + 6 + np.arange(k - 1), (n, k - 1)),
            np.broadcast_to(self.off + np.arange(3 * p * k), (n, 3 * p * k))], axis=1)
        cols = np.broadcast_to(cols[:, None, :], data.shape).reshape(-1)
        width = data.shape[2]
        rot = sp.csr_matrix((self.w * data.reshape(-1), cols,
                             np.arange(0, 3 * n * width + 1, width)),
                            shape=(3 * n, self.shape[1]))
        mean_rows = sp.csr_matrix(
            (np.full(n * (k - 1), self.w_mean / np.sqrt(n)),
             (np.repeat(np.arange(k - 1), n), np.tile(np.arange(n) * nf, k - 1)
              + np.repeat(6 + np.arange(k - 1), n))), shape=(k - 1, self.shape[1]))
        return sp.vstack([rot, mean_rows], format="csr")

    def jacobian(self, x):
        omega, t, l, B = self.unpack(x)
        k = self.k
        R = self.rotations(omega)
        Jl = _left_jacobian(omega)
        Ro = R[self.ti]
        Y = B[0][self.pi] + np.einsum("ok,kop->op", l[self.ti], B[1:, self.pi])
        RY = np.einsum("oij,oj->oi", Ro, Y)
        n_obs = len(self.ti)
        data = np.empty((n_obs, 3, 4 * k + 3))
        data[:, :, 0:3] = -skew(RY) @ Jl[self.ti]
        data[:, :, 3] = 1.0
        if k > 1:
            data[:, :, 4:3 + k] = np.einsum("oij,koj->oik", Ro, B[1:, self.pi])
        coef = np.concatenate([np.ones((n_obs, 1)), l[self.ti]], axis=1)
        for kk in range(k):
            data[:, :, 3 + k + 3 * kk:6 + k + 3 * kk] = coef[:, kk, None, None] * Ro
        J = sp.csr_matrix((data.reshape(-1), self.indices, self.indptr), shape=self.shape)
        if not self.w:
            return J
        return sp.vstack([J, self._condition_jacobian(l, B)], format="csr")


# ----------------------------------------------------------------------------------------------
# public API


def _validate(xyz, k, mask):
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
        raise SkelError(f"expected an integer number of basis shapes >= 1, got {k!r}", field="k")
    k = int(k)
    try:
        X = np.array(xyz, dtype=np.float64, copy=True)
    except (TypeError, ValueError) as exc:
        raise SkelError(f"expected an array of marker positions ({exc})", field="xyz") from None
    if X.ndim != 3 or X.shape[-1] != 3 or X.shape[0] == 0 or X.shape[1] == 0:
        raise SkelError(f"expected marker positions of shape (N, P, 3), got {X.shape}",
                        field="xyz")
    if np.isinf(X).any():
        raise SkelError("expected finite positions, found infinity", field="xyz")
    nan = np.isnan(X).any(axis=-1)
    if mask is None:
        if nan.any():
            raise SkelError(f"{int(nan.sum())} marker positions are NaN but no mask was given: "
                            "pass mask=~np.isnan(xyz).any(-1) (True = seen) to treat them as "
                            "missing", field="xyz")
        vis = np.ones(X.shape[:2], dtype=bool)
    else:
        vis = np.array(mask, copy=True)
        if vis.dtype != bool:
            raise SkelError(f"expected a boolean mask (True = seen), got dtype {vis.dtype}",
                            field="mask")
        if vis.shape != X.shape[:2]:
            raise SkelError(f"expected a mask of shape {X.shape[:2]}, got {vis.shape}",
                            field="mask")
        if (nan & vis).any():
            raise SkelError(f"{int((nan & vis).sum())} positions are NaN where the mask says "
                            "seen", field="mask")
    X[~vis] = 0.0
    return X, vis, k


def homogeneous_factorization(xyz, *, k: int, mask=None, refine: bool = True,
                              max_iter: int = 100, init: str = "auto",
                              reference_frame: int = 0, reference_pose=None,
                              too_few: str = "raise",
                              rotation_free_modes: bool = True) -> HomogeneousResult:
    """Homogeneous factorisation of 3D marker trajectories with K basis shapes (eq. 15-21).

    Parameters
    ----------
    xyz : ndarray (N, P, 3)
        Marker positions in mm (calibrated 3D data, e.g. one segment's cluster).
    k : int
        Number of basis shapes K (1 = rigid). The algebraic initialisation needs P >= 3K+1.
    mask : ndarray of bool (N, P), optional
        True where the marker was seen; unseen entries (any value, NaN allowed) are filled for
        the initialisation and have weight 0 in the refinement. NaN without a mask is an error.
    refine : bool
        Run the non-linear refinement (else return the gauge-fixed initialisation).
    max_iter : int
        Maximum function evaluations of the refinement.
    init : {"auto", "factor", "procrustes"}
        The algebraic factorisation (steps 1-3), Procrustes + PCA, or whichever fits better.
    reference_frame, reference_pose
        Object-frame gauge: ``T_world_object[reference_frame] = reference_pose`` ((4, 4) rigid,
        default identity).
    too_few : {"raise", "nan"}
        Frames with fewer than 3 seen (non-collinear) markers: raise SkelError, or leave them
        out of the fit and return NaN poses, coefficients and points for them.
    rotation_free_modes : bool
        Ask the modes to carry no rotation of the average shape (module docstring), which
        defines T(t) for K >= 2; False for the unconstrained model.

    Returns
    -------
    HomogeneousResult
    """
    X, vis, k = _validate(xyz, k, mask)
    n_all, p = vis.shape
    if init not in INITS:
        raise SkelError(f"unknown init {init!r}, expected one of {', '.join(INITS)}",
                        field="init")
    if too_few not in ("raise", "nan"):
        raise SkelError(f"expected 'raise' or 'nan', got {too_few!r}", field="too_few")
    if isinstance(max_iter, bool) or not isinstance(max_iter, (int, np.integer)) or max_iter < 1:
        raise SkelError(f"expected a positive integer, got {max_iter!r}", field="max_iter")
    if not isinstance(reference_frame, (int, np.integer)) or not -n_all <= reference_frame < n_all:
        raise SkelError(f"expected a frame index in [0, {n_all}), got {reference_frame!r}",
                        field="reference_frame")
    reference_frame = int(reference_frame) % n_all
    if reference_pose is None:
        reference_pose = np.eye(4)
    reference_pose = np.asarray(reference_pose, dtype=float)
    if reference_pose.shape != (4, 4) or not np.all(np.isfinite(reference_pose)):
        raise SkelError(f"expected a finite (4, 4) transform, got shape {reference_pose.shape}",
                        field="reference_pose")
    Poses(np.zeros(1), reference_pose[None])  # rigid, or SkelError
    if p < MIN_MARKERS_PER_FRAME:
        raise SkelError(f"expected at least {MIN_MARKERS_PER_FRAME} markers, got {p}",
                        field="xyz")

    # Frames whose pose is undefined: too few seen markers, or collinear ones.
    keep = vis.sum(axis=1) >= MIN_MARKERS_PER_FRAME
    if keep.any():
        T_rigid, mean_shape = _procrustes(X[keep], vis[keep])
        bad = np.isnan(T_rigid[:, 0, 0])
        keep[np.flatnonzero(keep)[bad]] = False
    if not keep.all():
        frames = np.flatnonzero(~keep)
        shown = ", ".join(map(str, frames[:10])) + (" ..." if len(frames) > 10 else "")
        if too_few == "raise" or not keep.any():
            raise SkelError(f"{len(frames)} frames have fewer than {MIN_MARKERS_PER_FRAME} seen "
                            f"non-collinear markers, so their pose is undefined (frames "
                            f"{shown}); drop them or pass too_few='nan'", field="xyz")
        if not keep[reference_frame]:
            raise SkelError(f"the reference frame {reference_frame} has too few seen markers",
                            field="reference_frame")
        T_rigid, mean_shape = _procrustes(X[keep], vis[keep])
    Xk, vk = X[keep], vis[keep]
    n = len(Xk)

    seen_frames = vk.sum(axis=0)
    if (seen_frames < k).any():
        markers = np.flatnonzero(seen_frames < k)
        raise SkelError(f"markers {markers.tolist()} are seen in fewer than K={k} frames, so "
                        "their basis shapes are undefined", field="mask")
    n_coords = 3 * int(vk.sum())
    n_free = _n_parameters(n, p, k) - (3 * (k - 1) if rotation_free_modes else 0)
    dof = n_coords - n_free
    if dof <= 0:
        raise SkelError(f"too little data for K={k}: {n_coords} seen coordinates for "
                        f"{n_free} free parameters ({n} frames, {p} markers); "
                        "use more frames or fewer basis shapes", field="xyz")
    centred = mean_shape - mean_shape.mean(axis=0)
    sv = np.linalg.svd(centred, compute_uv=False)
    if sv[1] <= 1e-9 * sv[0]:
        raise SkelError("the markers are collinear: the rotation about their line is undefined",
                        field="xyz")

    r = 3 * k + 1
    factor_possible = p >= r and 3 * n >= r and 6 * n >= r * (r + 1) // 2
    if init == "factor" and not factor_possible:
        raise SkelError(f"the algebraic factorisation needs P >= 3K+1 = {r} markers and at least "
                        f"{int(np.ceil(r * (r + 1) / 12))} frames, got P={p}, N={n}; use "
                        "init='procrustes' or fewer basis shapes", field="init")

    candidates = []
    procrustes = _pca_init(Xk, vk, T_rigid, mean_shape, k)
    if init in ("auto", "procrustes"):
        candidates.append(("procrustes", procrustes))
    if init in ("auto", "factor") and factor_possible:
        W = _impute(Xk, vk, _world(*procrustes), r)
        try:
            candidates.append(("factor", _factor_init(W, k)))
        except (SkelError, np.linalg.LinAlgError):
            if init == "factor":
                raise
    if rotation_free_modes and refine:
        candidates = [(name, _remove_mode_rotation(*_canonical(*parts)))
                      for name, parts in candidates]
    scored = []
    for name, (R, t, l, B) in candidates:
        if np.all(np.isfinite(B)) and np.all(np.isfinite(t)) and np.all(np.isfinite(l)):
            scored.append((_rms(_world(R, t, l, B), Xk, vk), name, (R, t, l, B)))
    if not scored:
        raise SkelError("no initialisation gave finite factors", field="init")
    scored.sort(key=lambda s: (s[0], s[1] != "factor"))
    rms_init, init_used, (R, t, l, B) = scored[0]

    n_fev, message, success = 0, "not refined", True
    if refine:
        avg = B[0] + np.einsum("k,kpj->pj", l.mean(axis=0), B[1:])
        size = max(float(np.linalg.norm(avg - avg.mean(axis=0))), 1e-300)
        weight = MODE_ROTATION_WEIGHT if rotation_free_modes else 0.0
        problem = _Problem(Xk, vk, R, k, weight=weight, size=size)
        x0 = problem.pack(t, l, B)
        sol = least_squares(problem.residuals, x0, jac=problem.jacobian, method="trf",
                            tr_solver="lsmr", x_scale="jac", max_nfev=int(max_iter),
                            ftol=1e-8, xtol=1e-10, gtol=1e-10,
                            tr_options={"atol": 1e-12, "btol": 1e-12,
                                        "maxiter": LSMR_MAXITER})
        omega, t, l, B = problem.unpack(sol.x)
        R = problem.rotations(omega)
        R = _project_so3(R)
        n_fev, message, success = int(sol.nfev), str(sol.message), bool(sol.status > 0)

    R, t, l, B = _canonical(R, t, l, B)
    ref = int(np.cumsum(keep)[reference_frame]) - 1          # its index among the kept frames
    T_old_new = invert_transform(make_transform(R[ref], t[ref])) @ reference_pose
    R, t, B = _rebase_parts(R, t, B, T_old_new)
    pts = _world(R, t, l, B)
    rms = _rms(pts, Xk, vk)

    T_all = np.full((n_all, 4, 4), np.nan)
    T_all[keep] = make_transform(R, t)
    coeffs = np.full((n_all, k), np.nan)
    coeffs[keep] = np.concatenate([np.ones((n, 1)), l], axis=1)
    points = np.full((n_all, p, 3), np.nan)
    points[keep] = pts
    return HomogeneousResult(T_all, coeffs, B, points, rms, success, float(rms_init), init_used,
                             int(dof), n_fev, message)


def to_shapes(result: HomogeneousResult, time, *, child: str = "object") -> Shapes:
    """The result as `skel.types.Shapes`: object-frame shapes, basis, coefficients and poses.

    ``Shapes.points[t] = sum_k coeffs[t, k] basis[k]`` (object frame) and ``Shapes.poses`` holds
    ``T_world_<child>``. Frames left out of the fit (NaN) are not allowed by Shapes: drop them
    first.
    """
    if np.isnan(result.coeffs).any():
        raise SkelError("the result has frames left out of the fit (NaN); select the fitted "
                        "frames before converting to Shapes", field="result")
    points = np.einsum("nk,kpj->npj", result.coeffs, result.basis)
    poses = Poses(np.asarray(time, dtype=float), result.T_world_object, parent="world",
                  child=child)
    return Shapes(points=points, basis=result.basis, coeffs=result.coeffs, poses=poses)


__all__ = ["HomogeneousResult", "homogeneous_factorization", "to_shapes", "rebase",
           "MIN_MARKERS_PER_FRAME"]
