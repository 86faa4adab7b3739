"""Non-rigid shape from one or several uncalibrated cameras by factorisation with K basis shapes
(Bregler, Hertzmann & Biermann, CVPR 2000; paper section 2.4-2.5, eq. 9-14).

Each frame's shape ``X_f = sum_k l_fk B_k`` is seen by C scaled orthographic cameras of a fixed
rig, ``uv[c, f, p] = s_c [C_c R_f X_fp]_(rows 1, 2) + t_cf``, all cameras sharing l_f. Two starts
(the paper's algebra: rank-3K factors, per-frame rank-1 blocks, a metric upgrade; and the rigid
Tomasi-Kanade solution with PCA modes) are refined by alternating least squares over all the
unknowns, missing entries weighing 0; the lower residual wins. The basis is returned in the
canonical form of `common.basis_from_points`. The model, the steps and the gauge: docs/nrsfm.md.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from ..errors import SkelError
from ..geometry import left_jacobian, nearest_rotation, skew
from ..types import Shapes
from .common import (Reconstruction, basis_from_points, centre, check_tracks, complete_rotation,
                     low_rank, project, residual_rms)

#: Gauss-Newton steps on the rotations per alternation.
ROTATION_STEPS = 2
#: Largest Jacobian (non-zero entries) of the joint refinement: beyond it (e.g. 1,100 frames x
#: 41 points at K = 12) LSMR on the trust-region steps takes seconds per step.
MAX_JACOBIAN_NONZEROS = 3_000_000
#: Relative ridge on the per-point and per-frame normal equations (points or frames seen too
#: rarely to fix all their unknowns get the minimum-norm answer instead of a singular solve).
RIDGE = 1e-9


# ---------------------------------------------------------------------------------------------
# small linear algebra

def _solve(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Batched symmetric solve with a small relative ridge."""
    n = A.shape[-1]
    scale = np.trace(A, axis1=-2, axis2=-1)[..., None, None] / n
    A = A + (RIDGE * np.where(scale > 0, scale, 1.0)) * np.eye(n)
    return np.linalg.solve(A, b[..., None])[..., 0]


def _metric_upgrade(blocks: np.ndarray) -> np.ndarray:
    """A (3 x 3) such that every ``blocks[i] @ A`` (2 x 3) has orthogonal rows of equal norm,
    normalised to unit mean row norm: least squares on Q = A A^T (Tomasi & Kanade 1992)."""
    a, b = blocks[:, 0], blocks[:, 1]
    iu = np.triu_indices(3)

    def sym(x, y):  # coefficients of x^T Q y in the 6 unknowns of the symmetric Q
        outer = x[:, :, None] * y[:, None, :]
        outer = outer + np.swapaxes(outer, 1, 2) - outer * np.eye(3)
        return outer[:, iu[0], iu[1]]

    rows = np.concatenate([sym(a, a) - sym(b, b), sym(a, b)])
    norm = (sym(a, a) + sym(b, b)).mean(axis=0) / 2.0   # mean row norm^2 = 1
    system = np.vstack([rows, norm * len(blocks)])
    rhs = np.concatenate([np.zeros(len(rows)), [len(blocks)]])
    q = np.linalg.lstsq(system, rhs, rcond=None)[0]
    Q = np.zeros((3, 3))
    Q[iu] = q
    Q = Q + Q.T - np.diag(np.diag(Q))
    values, vectors = np.linalg.eigh(Q)
    values = np.maximum(values, 1e-6 * max(values.max(), 1e-12))
    return vectors * np.sqrt(values)


# ---------------------------------------------------------------------------------------------
# the model and its alternating steps

class _Model:
    """Unknowns: R (F, 3, 3), C (C, 3, 3), s (C,), t (C, F, 2), l (F, K), B (K, P, 3)."""

    def __init__(self, uv, visible, R, C, s, t, l, B):
        self.uv, self.vis = np.where(visible[..., None], uv, 0.0), visible
        self.w = visible.astype(float)
        self.R, self.C, self.s, self.t, self.l, self.B = R, C, s, t, l, B

    def rows(self) -> np.ndarray:
        """Projection rows (C, F, 2, 3)."""
        return self.s[:, None, None, None] * (self.C[:, None, :2] @ self.R[None])

    def points(self) -> np.ndarray:
        return np.einsum("fk,kpj->fpj", self.l, self.B)

    def rms(self) -> float:
        return residual_rms(self.uv, self.vis, project(self.rows(), self.points(), self.t))

    def step_translations(self):
        model = self.rows() @ np.swapaxes(self.points(), 1, 2)                # (C, F, 2, P)
        d = (self.uv - np.swapaxes(model, 2, 3)) * self.w[..., None]
        self.t = d.sum(axis=2) / np.maximum(self.w.sum(axis=2), 1.0)[..., None]

    def _targets(self):
        return (self.uv - self.t[:, :, None, :]) * self.w[..., None]     # (C, F, P, 2)

    def step_coefficients(self):
        P = self.rows()
        n_cam, n_frames = P.shape[:2]
        k, n_points = self.B.shape[:2]
        # A[c, f, i, k, p] = (P_cf B_k)_ip, by one matrix product
        A = (P.reshape(-1, 3) @ np.transpose(self.B, (2, 0, 1)).reshape(3, -1)).reshape(
            n_cam, n_frames, 2, k, n_points)
        A = np.transpose(A, (1, 3, 0, 2, 4)).reshape(n_frames, k, -1)         # (F, K, C 2 P)
        w = np.repeat(self.w[:, :, None, :], 2, axis=2)                       # (C, F, 2, P)
        w = np.transpose(w, (1, 0, 2, 3)).reshape(n_frames, 1, -1)
        Aw = A * w
        y = np.transpose(self._targets(), (1, 0, 3, 2)).reshape(n_frames, -1, 1)
        self.l = _solve(Aw @ np.swapaxes(A, 1, 2), (Aw @ y)[..., 0])

    def step_basis(self):
        P = self.rows()
        n_cam, n_frames = P.shape[:2]
        k = self.l.shape[1]
        PP = np.swapaxes(P, 2, 3) @ P                                        # (C, F, 3, 3)
        LL = self.l[:, :, None] * self.l[:, None, :]                         # (F, K, K)
        kron = (LL[None, :, :, None, :, None] * PP[:, :, None, :, None, :]).reshape(
            n_cam * n_frames, 9 * k * k)
        N = (self.w.reshape(n_cam * n_frames, -1).T @ kron).reshape(-1, 3 * k, 3 * k)
        Pu = (np.swapaxes(P, 2, 3) @ np.swapaxes(self._targets(), 2, 3)).sum(axis=0)  # (F,3,P)
        rhs = (self.l.T @ Pu.reshape(n_frames, -1)).reshape(k, 3, -1)        # (K, 3, P)
        rhs = np.transpose(rhs, (2, 0, 1)).reshape(-1, 3 * k)
        self.B = np.transpose(_solve(N, rhs).reshape(-1, k, 3), (1, 0, 2))

    @staticmethod
    def _normal(Y, w, n, scale):
        """Gauss-Newton normal matrices for a left rotation update of points Y (..., P, 3) seen
        along n (3,) with weights w (..., P): sum_p w J^T J with J = -s [C]_(1,2) [Y]x, i.e.
        s^2 sum_p w (|Y|^2 I - Y Y^T - z z^T), z = n x Y."""
        Z = np.cross(n, Y)
        Yw, Zw = Y * w[..., None], Z * w[..., None]
        sq = np.einsum("...pi,...pi->...", Yw, Y)
        return scale ** 2 * (sq[..., None, None] * np.eye(3) - np.swapaxes(Yw, -1, -2) @ Y
                             - np.swapaxes(Zw, -1, -2) @ Z)

    def step_rotations(self):
        X = self.points()
        for _ in range(ROTATION_STEPS):
            Y = X @ np.swapaxes(self.R, 1, 2)                                 # R_f X_fp
            N = np.zeros((len(Y), 3, 3))
            g = np.zeros((len(Y), 3))
            for c in range(len(self.C)):
                r = self.s[c] * Y @ self.C[c, :2].T + self.t[c][:, None] - self.uv[c]
                v = (r * self.w[c][..., None]) @ self.C[c, :2]                # E^T r, (F, P, 3)
                g += self.s[c] * np.cross(Y, v).sum(axis=1)                   # J^T r = s Y x v
                N += self._normal(Y, self.w[c], self.C[c, 2], self.s[c])
            self.R = Rotation.from_rotvec(-_solve(N, g)).as_matrix() @ self.R

    def step_rig(self):
        if len(self.C) < 2:
            return
        Y = self.points() @ np.swapaxes(self.R, 1, 2)
        e3 = np.array([0.0, 0.0, 1.0])
        for c in range(1, len(self.C)):
            for _ in range(ROTATION_STEPS):
                Z = Y @ self.C[c].T                                           # (F, P, 3)
                r = self.s[c] * Z[..., :2] + self.t[c][:, None] - self.uv[c]
                rw = r * self.w[c][..., None]
                v = np.concatenate([rw, np.zeros(rw.shape[:-1] + (1,))], axis=-1)
                # rotation part: as in step_rotations with the points Z seen along e3
                N = np.zeros((4, 4))
                N[:3, :3] = self._normal(Z.reshape(-1, 3), self.w[c].ravel(), e3, self.s[c])
                g = np.zeros(4)
                g[:3] = self.s[c] * np.cross(Z, v).sum(axis=(0, 1))
                # scale part: d r / d s = Z_(1,2); d r / d delta = -s [Z]x rows 1, 2
                Jr = -self.s[c] * skew(Z)[..., :2, :]                         # (F, P, 2, 3)
                Zs = Z[..., :2] * self.w[c][..., None]
                N[3, 3] = np.sum(Zs * Z[..., :2])
                N[:3, 3] = N[3, :3] = np.einsum("fpia,fpi->a", Jr, Zs)
                g[3] = np.sum(Zs * r)
                delta = -_solve(N, g)
                self.C[c] = Rotation.from_rotvec(delta[:3]).as_matrix() @ self.C[c]
                self.s[c] += delta[3]

    def iterate(self):
        self.step_rotations()
        self.step_rig()
        self.step_translations()
        self.step_coefficients()
        self.step_basis()
        self.step_translations()


# ---------------------------------------------------------------------------------------------
# initialisations

def _rig_from_blocks(Rt: np.ndarray):
    """Object rotations R_f, rig rotations C_c and scales s_c from upgraded 2 x 3 blocks
    Rt (C, F, 2, 3) ~ s_c [C_c R_f]_(rows 1, 2)."""
    norms = np.linalg.norm(Rt, axis=-1).mean(axis=(1, 2))                    # (C,)
    full = complete_rotation(Rt)
    R = full[0]
    C = np.repeat(np.eye(3)[None], len(Rt), axis=0)
    for c in range(1, len(Rt)):
        # the constant rotation nearest to full_c(f) R_f^T over all frames (proper polar factor)
        C[c] = nearest_rotation(np.einsum("fij,fkj->ik", full[c], R))
    return R, C, norms / norms[0]


def _start_bregler(Pi: np.ndarray, n_cam: int, k: int):
    """Steps 2-3 of the module notes: l_f and R_f from the rank-1 blocks, then the upgrade."""
    n_frames = Pi.shape[0] // (2 * n_cam)
    blocks = Pi.reshape(n_frames, n_cam, 2, k, 3)                            # [l_k R] blocks
    first = np.transpose(blocks[:, 0], (0, 2, 1, 3)).reshape(n_frames, k, 6)
    U, S, Vt = np.linalg.svd(first, full_matrices=False)
    l = U[:, :, 0] * S[:, :1]
    R_tilde = Vt[:, 0].reshape(n_frames, 2, 3)
    # the same R~ for the other cameras: their blocks projected on this frame's l
    l_unit = U[:, :, 0]
    R_all = np.einsum("fk,fcikj->cfij", l_unit, blocks) / S[None, :, :1, None]
    R_all[0] = R_tilde
    A = _metric_upgrade(R_all.reshape(-1, 2, 3))
    return np.einsum("cfij,jk->cfik", R_all, A), l


def _start_rigid(W: np.ndarray, n_cam: int):
    """Tomasi-Kanade: rank 3 and the metric upgrade."""
    Pi, _, _ = low_rank(W, 3)
    n_frames = W.shape[0] // (2 * n_cam)
    blocks = Pi.reshape(n_frames * n_cam, 2, 3)
    A = _metric_upgrade(blocks)
    return np.transpose((blocks @ A).reshape(n_frames, n_cam, 2, 3), (1, 0, 2, 3))


def _modes_from_residual(model: _Model, k: int):
    """Coefficients of K - 1 deformation modes from the principal components (over frames) of a
    rigid model's residual, carried into the object frame by R_f^T."""
    n_frames = model.l.shape[0]
    rows = model.rows()
    resid = (model.uv - project(rows, model.points(), model.t)) * model.w[..., None]
    # back-project each camera's residual to 3D (minimum norm through the rows) and average
    back = np.einsum("cfij,cfpi->fpj", rows, resid) / len(rows)
    back = np.einsum("fji,fpj->fpi", model.R, back)
    U, S, _ = np.linalg.svd(back.reshape(n_frames, -1), full_matrices=False)
    extra = U[:, :k - 1] * S[:k - 1] / max(S[0], 1e-12)
    return np.concatenate([model.l, extra * np.abs(model.l).mean()], axis=1)


def _refine_joint(model: _Model, max_nfev: int, tol: float):
    """Levenberg-Marquardt style polish of every unknown at once (`scipy.optimize.least_squares`,
    trust region with LSMR on the analytic sparse Jacobian): the alternation's steps are each
    optimal, but zig-zag along the coupled directions of rotation, coefficients and basis."""
    from scipy.sparse import csr_matrix

    n_cam, n_frames, n_points = model.vis.shape
    k = model.l.shape[1]
    cam, frame, point = np.nonzero(model.vis)
    n_vis = len(cam)
    R0, C0 = model.R.copy(), model.C.copy()
    sizes = [n_frames * 3, n_frames * k, n_cam * n_frames * 2, k * n_points * 3,
             (n_cam - 1) * 3, n_cam - 1]
    offsets = np.concatenate([[0], np.cumsum(sizes)])
    u = model.uv[cam, frame, point]                                          # (V, 2)

    def unpack(x):
        parts = [x[offsets[i]:offsets[i + 1]] for i in range(6)]
        omega = parts[0].reshape(n_frames, 3)
        l = parts[1].reshape(n_frames, k)
        t = parts[2].reshape(n_cam, n_frames, 2)
        B = parts[3].reshape(k, n_points, 3)
        rig = parts[4].reshape(n_cam - 1, 3)
        scale = np.concatenate([[1.0], parts[5]])
        R = Rotation.from_rotvec(omega).as_matrix() @ R0
        C = C0.copy()
        if n_cam > 1:
            C[1:] = Rotation.from_rotvec(rig).as_matrix() @ C0[1:]
        return omega, l, t, B, rig, scale, R, C

    def pieces(x):
        omega, l, t, B, rig, scale, R, C = unpack(x)
        X = np.einsum("fk,kpj->fpj", l, B)
        Y = np.einsum("fij,fpj->fpi", R, X)[frame, point]                   # (V, 3)
        Z = np.einsum("vij,vj->vi", C[cam], Y)
        return omega, l, t, B, rig, scale, R, C, Y, Z

    def fun(x):
        _, _, t, _, _, scale, _, _, _, Z = pieces(x)
        return (scale[cam, None] * Z[:, :2] + t[cam, frame] - u).ravel()

    rows2 = np.arange(2 * n_vis).reshape(n_vis, 2, 1)                        # row of each entry

    def jac(x):
        omega, l, t, B, rig, scale, R, C, Y, Z = pieces(x)
        s = scale[cam][:, None, None]
        CE = C[cam][:, :2]                                                    # (V, 2, 3)
        blocks, cols = [], []
        # rotations of the object
        J = -s * CE @ skew(Y) @ left_jacobian(omega)[frame]
        blocks.append(J)
        cols.append(offsets[0] + 3 * frame[:, None] + np.arange(3))
        # coefficients: s [C R B_kp]_(1,2)
        CR = CE @ R[frame]                                                    # (V, 2, 3)
        J = s * np.einsum("vij,kvj->vik", CR, B[:, point])
        blocks.append(J)
        cols.append(offsets[1] + k * frame[:, None] + np.arange(k))
        # translations
        blocks.append(np.broadcast_to(np.eye(2), (n_vis, 2, 2)))
        cols.append(offsets[2] + 2 * (cam * n_frames + frame)[:, None] + np.arange(2))
        # basis shapes: s l_fk [C R]_(1,2)
        J = (s[..., None] * l[frame][:, None, :, None] * CR[:, :, None, :]).reshape(n_vis, 2,
                                                                                  3 * k)
        blocks.append(J)
        cols.append(offsets[3] + (np.arange(k)[None, :, None] * n_points
                                  + point[:, None, None]) * 3 + np.arange(3))
        cols[-1] = cols[-1].reshape(n_vis, 3 * k)
        parts = list(zip(blocks, cols))
        if n_cam > 1:
            sel = cam > 0
            c_rig = cam[sel] - 1
            Jr = np.zeros((n_vis, 2, 4))
            Jr[sel, :, :3] = -s[sel] * skew(Z[sel])[:, :2] @ left_jacobian(rig)[c_rig]
            Jr[sel, :, 3] = Z[sel, :2]
            colr = np.zeros((n_vis, 4), dtype=int)
            colr[sel, :3] = offsets[4] + 3 * c_rig[:, None] + np.arange(3)
            colr[sel, 3] = offsets[5] + c_rig
            parts.append((Jr, colr))
        data = np.concatenate([np.broadcast_to(b, (n_vis, 2, b.shape[2])).reshape(n_vis, -1)
                               for b, _ in parts], axis=1)
        col = np.concatenate([np.broadcast_to(c[:, None, :], (n_vis, 2, c.shape[1])).reshape(
            n_vis, -1) for _, c in parts], axis=1)
        row = np.concatenate([np.broadcast_to(rows2, (n_vis, 2, b.shape[2])).reshape(n_vis, -1)
                              for b, _ in parts], axis=1)
        return csr_matrix((data.ravel(), (row.ravel(), col.ravel())),
                          shape=(2 * n_vis, offsets[-1]))

    x0 = np.concatenate([np.zeros(n_frames * 3), model.l.ravel(), model.t.ravel(),
                         model.B.ravel(), np.zeros((n_cam - 1) * 3), model.s[1:]])
    sol = least_squares(fun, x0, jac=jac, method="trf", tr_solver="lsmr", x_scale="jac",
                        ftol=tol, xtol=1e-12, gtol=1e-12, max_nfev=max_nfev)
    _, l, t, B, _, scale, R, C = unpack(sol.x)
    model.R, model.C, model.s, model.t, model.l, model.B = R, C, scale, t, l, B
    return sol


def _refine(model: _Model, max_iter: int, tol: float):
    history = [model.rms()]
    converged = False
    for _ in range(max_iter):
        model.iterate()
        history.append(model.rms())
        if history[-2] - history[-1] <= tol * max(history[-2], 1e-300):
            converged = True
            break
    return model, history, converged


# ---------------------------------------------------------------------------------------------

def bregler(uv, visible=None, *, k: int, max_iter: int = 50, tol: float = 1e-8,
            init: str = "best", polish: bool = True, max_nfev: int = 50) -> Reconstruction:
    """Non-rigid shapes from one camera or a fixed rig of uncalibrated cameras (eq. 9-14).

    Parameters
    ----------
    uv : ndarray of shape (C, F, P, 2) or (F, P, 2)
        Image positions, pixels.
    visible : ndarray of bool, shape (C, F, P), optional
        Which entries are seen (default: all, then every entry must be finite).
    k : int
        Number of basis shapes K (3K <= P).
    max_iter : int
        Cap on the alternations of the refinement.
    tol : float
        Stop when an alternation improves the RMS residual by less than this fraction.
    init : {"best", "bregler", "rigid"}
        Start from the paper's algebra, from the rigid solution with residual modes, or run both
        and keep the lower residual (default).
    polish : bool
        After the alternation, refine every unknown jointly (`least_squares` on the sparse
        Jacobian) when its Jacobian has at most `MAX_JACOBIAN_NONZEROS` entries; larger problems
        keep the alternation's result (its cost and memory are linear in frames).
    max_nfev : int
        Cap on the evaluations of that joint refinement.

    Returns
    -------
    Reconstruction
        ``method="bregler"``; ``history`` is the RMS residual per alternation of the start kept.
    """
    uv, visible = check_tracks(uv, visible, k=k)
    if init not in ("best", "bregler", "rigid"):
        raise SkelError(f"expected 'best', 'bregler' or 'rigid', got {init!r}", field="init")
    n_cam, n_frames, n_points = uv.shape[:3]
    t, W = centre(uv, visible, 3 * k)
    candidates = []
    if init in ("best", "rigid"):
        R, C, s = _rig_from_blocks(_start_rigid(W, n_cam))
        model = _Model(uv, visible, R, C, s, t.copy(), np.ones((n_frames, 1)),
                       np.zeros((1, n_points, 3)))
        model.step_basis()
        for _ in range(3):
            model.iterate()
        if k > 1:
            model.l = _modes_from_residual(model, k)
            model.step_basis()
        candidates.append(_refine(model, max_iter, tol))
    if init in ("best", "bregler"):
        Pi, _, _ = low_rank(W, 3 * k)
        Rt, l = _start_bregler(Pi, n_cam, k)
        R, C, s = _rig_from_blocks(Rt)
        model = _Model(uv, visible, R, C, s, t.copy(), l, np.zeros((k, n_points, 3)))
        model.step_basis()
        candidates.append(_refine(model, max_iter, tol))
    model, history, converged = min(candidates, key=lambda c: c[1][-1])
    n_nonzero = 2 * int(visible.sum()) * (4 * k + 9)
    if polish and n_nonzero <= MAX_JACOBIAN_NONZEROS:
        sol = _refine_joint(model, max_nfev=max_nfev, tol=tol)
        history.append(model.rms())
        converged = bool(sol.success)

    coeffs, basis = basis_from_points(model.points(), k)
    points = np.einsum("fk,kpj->fpj", coeffs, basis)
    rows = model.rows()
    return Reconstruction(
        shapes=Shapes(points=points, basis=basis, coeffs=coeffs), rotations=rows,
        translations=model.t, residual_px=residual_rms(uv, visible, project(rows, points,
                                                                              model.t)),
        method="bregler", n_iterations=len(history) - 1, converged=converged,
        history=tuple(history))


__all__ = ["bregler"]
