"""The refinement of the homogeneous factorisation (paper step 4): trust-region least squares
over per-frame rotations, translations and coefficients and the K basis shapes, with the analytic
sparse Jacobian, and the rotation-free-modes condition that defines T(t) for K >= 2.
Derivations: docs/nrsfm.md.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from ..geometry import left_jacobian, nearest_rotation, skew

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


def remove_mode_rotation(R, t, l, B):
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
        Jl = left_jacobian(omega)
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


def refine(X, vis, R, t, l, B, *, rotation_free_modes: bool, max_iter: int):
    """Refine a start (R, t, l_2..l_K, B) on the seen markers: ``(R, t, l, B, n_fev, message,
    success)``, every R a rotation."""
    k = B.shape[0]
    avg = B[0] + np.einsum("k,kpj->pj", l.mean(axis=0), B[1:])
    size = max(float(np.linalg.norm(avg - avg.mean(axis=0))), 1e-300)
    weight = MODE_ROTATION_WEIGHT if rotation_free_modes else 0.0
    problem = _Problem(X, vis, R, k, weight=weight, size=size)
    x0 = problem.pack(t, l, B)
    sol = least_squares(problem.residuals, x0, jac=problem.jacobian, method="trf",
                        tr_solver="lsmr", x_scale="jac", max_nfev=int(max_iter),
                        ftol=1e-8, xtol=1e-10, gtol=1e-10,
                        tr_options={"atol": 1e-12, "btol": 1e-12, "maxiter": LSMR_MAXITER})
    omega, t, l, B = problem.unpack(sol.x)
    R = nearest_rotation(problem.rotations(omega))
    return R, t, l, B, int(sol.nfev), str(sol.message), bool(sol.status > 0)
