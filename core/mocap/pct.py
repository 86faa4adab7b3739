"""The point cluster technique (PCT), plain and with mass redistribution.

Andriacchi, Alexander, Toney, Dyrby & Sum (1998), "A point cluster method for in vivo motion
analysis: applied to a study of knee kinematics", J Biomech Eng 120:743-749; paper section 2.3.

Plain PCT: the bone frame is the cluster frame (centre of mass and principal axes, eq. 2-4) of the
reference posture, carried by the cluster frame of the same masses in each frame, the sign of the
principal axes chosen closest to the rigid fit. Mass redistribution re-weights the seen markers
per frame (bounded, summing to their number) so that the principal moments change as little as
possible from the reference posture evaluated with the same masses, plus a small pull towards
unit masses; all frames are solved at once by a batched projected Levenberg-Marquardt. Frames
whose frame is undefined get NaN. The cost, its gradient, the weights and the measured choices:
docs/mocap.md.
"""

from __future__ import annotations

import numpy as np

from ..errors import SkelError
from ..geometry import fit_rigid, make_transform
from .cluster import _check_xyz, _distinct, _inertia, principal_frame
from .rigid import _check_reference

# The four proper sign flips of three axes (det +1).
_SIGNS = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], dtype=float)


def _project(y: np.ndarray, free: np.ndarray, lo: float, hi: float,
             total: np.ndarray) -> np.ndarray:
    """Euclidean projection of rows of ``y (N, M)`` onto {lo <= x <= hi, sum x = total} over the
    ``free`` entries (others are returned as given).

    ``x = clip(y - tau, lo, hi)`` with the sum a monotone, piecewise linear function of tau:
    bisection finds which entries are clipped, then tau is solved exactly on that piece.
    """
    target = total - np.where(free, 0.0, y).sum(axis=1)
    big = np.where(free, y, np.nan)
    with np.errstate(all="ignore"):
        t_lo = np.nanmin(big, axis=1) - hi
        t_hi = np.nanmax(big, axis=1) - lo
    t_lo = np.where(np.isfinite(t_lo), t_lo, 0.0)
    t_hi = np.where(np.isfinite(t_hi), t_hi, 0.0)
    for _ in range(50):
        tau = 0.5 * (t_lo + t_hi)
        s = np.where(free, np.clip(y - tau[:, None], lo, hi), 0.0).sum(axis=1)
        above = s > target
        t_lo = np.where(above, tau, t_lo)
        t_hi = np.where(above, t_hi, tau)
    tau = 0.5 * (t_lo + t_hi)
    z = y - tau[:, None]
    low, high = free & (z <= lo), free & (z >= hi)
    inner = free & ~low & ~high
    n_inner = inner.sum(axis=1)
    rest = target - lo * low.sum(axis=1) - hi * high.sum(axis=1)
    exact = (np.where(inner, y, 0.0).sum(axis=1) - rest) / np.maximum(n_inner, 1)
    tau = np.where(n_inner > 0, exact, tau)
    return np.where(free, np.clip(y - tau[:, None], lo, hi), y)


def _spd_solve(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Solve ``A X = B`` for symmetric positive definite ``A (n, K, K)``, ``B (n, K, r)``.

    Gaussian elimination without pivoting (stable for SPD), vectorised over the n systems; a
    loop over the K unknowns only. (LAPACK through numpy.linalg.solve spends most of its time in
    thread start-up on such tiny batched systems.)
    """
    A = A.copy()
    B = B.copy()
    K = A.shape[1]
    for k in range(K - 1):
        factor = A[:, k + 1:, k] / A[:, k, k][:, None]
        A[:, k + 1:, k:] -= factor[:, :, None] * A[:, None, k, k:]
        B[:, k + 1:] -= factor[:, :, None] * B[:, None, k]
    X = np.empty_like(B)
    for k in range(K - 1, -1, -1):
        X[:, k] = (B[:, k] - np.einsum("nj,njr->nr", A[:, k, k + 1:], X[:, k + 1:])) \
            / A[:, k, k][:, None]
    return X


class _Problem:
    """Moments, residuals and Jacobians of the redistribution cost, for any subset of frames."""

    def __init__(self, xyz, ref, seen, scale, gamma):
        self.g = np.where(seen[..., None], xyz, 0.0)
        self.gr = np.where(seen[..., None], np.broadcast_to(ref, xyz.shape), 0.0)
        self.seen = seen
        self.scale = scale
        self.gamma = gamma

    @staticmethod
    def _moments(g, m):
        S = m.sum(axis=1)
        C = np.einsum("nm,nmi->ni", m, g) / S[:, None]
        r = g - C[:, None, :]
        second = np.einsum("nm,nmi,nmj->nij", m, r, r)
        inertia = np.trace(second, axis1=1, axis2=2)[:, None, None] * np.eye(3) - second
        lam, V = np.linalg.eigh(inertia)
        proj = np.einsum("nmi,nik->nmk", r, V)
        A = np.sum(r**2, axis=-1)[..., None] - proj**2  # d lambda_k / d m_i, (n, M, 3)
        return lam, A

    def evaluate(self, m, idx):
        """Cost (n,), residuals (n, 3 + M) and Jacobian (n, 3 + M, M) of frames ``idx``."""
        seen = self.seen[idx]
        lam_n, A_n = self._moments(self.g[idx], m)
        lam_r, A_r = self._moments(self.gr[idx], m)
        scale = self.scale[idx]
        n, n_markers = m.shape
        res = np.empty((n, 3 + n_markers))
        res[:, :3] = (lam_n - lam_r) / scale[:, None]
        res[:, 3:] = self.gamma * np.where(seen, m - 1.0, 0.0)
        J = np.zeros((n, 3 + n_markers, n_markers))
        J[:, :3] = np.swapaxes(A_n - A_r, 1, 2) / scale[:, None, None]
        J[:, 3:] = self.gamma * np.eye(n_markers) * seen[:, None, :]
        return 0.5 * np.sum(res**2, axis=1), res, J


def _kkt_step(J, res, mu, free):
    """LM step d (n, M) on the free masses with sum(d) = 0: the minimiser of
    |J d + res|^2 + mu |d|^2 over d with d = 0 off ``free`` and 1^T d = 0.

    With H = J^T J + mu I on the free block (identity elsewhere), the KKT conditions give
    d = a - nu b with H a = -J^T res, H b = 1_free and nu = 1^T a / 1^T b.
    """
    n, n_markers = free.shape
    f = free.astype(float)
    eye = np.eye(n_markers)
    H = (np.einsum("nki,nkj->nij", J, J) + mu[:, None, None] * eye) * f[:, :, None] \
        * f[:, None, :] + eye * (1.0 - f)[:, None, :]
    rhs = np.stack([-np.einsum("nki,nk->ni", J, res) * f, f], axis=2)
    ab = _spd_solve(H, rhs)
    a, b = ab[..., 0], ab[..., 1]
    b_sum = b.sum(axis=1)
    nu = np.where(b_sum > 0, a.sum(axis=1) / np.where(b_sum > 0, b_sum, 1.0), 0.0)
    return (a - nu[:, None] * b) * f


def _solve_masses(problem: _Problem, lo: float, hi: float, max_iter: int, tol: float = 1e-10):
    """Batched projected Levenberg-Marquardt from unit masses; masses (N, M), iterations (N,).

    Only the frames still iterating are evaluated. A frame stops when a step changes no mass by
    more than ``tol`` or lowers the cost by less than ``tol`` x the cost.
    """
    seen = problem.seen
    n_frames, n_markers = seen.shape
    total = seen.sum(axis=1).astype(float)
    m = seen.astype(float)
    all_idx = np.arange(n_frames)
    cost, res, J = problem.evaluate(m, all_idx)
    mu = 1e-3 * np.maximum(np.einsum("nki,nki->n", J, J) / n_markers, 1e-30)
    iterations = np.zeros(n_frames, dtype=int)
    act = all_idx[seen.sum(axis=1) >= 3]
    for _ in range(max_iter):
        if act.size == 0:
            break
        m_a, free = m[act], seen[act]
        d = _kkt_step(J[act], res[act], mu[act], free)
        at_bound = free & (((m_a <= lo + 1e-12) & (d < 0)) | ((m_a >= hi - 1e-12) & (d > 0)))
        if at_bound.any():
            d = _kkt_step(J[act], res[act], mu[act], free & ~at_bound)
        trial = _project(m_a + d, free, lo, hi, total[act])
        t_cost, t_res, t_J = problem.evaluate(trial, act)
        better = t_cost < cost[act]
        step = np.max(np.abs(trial - m_a), axis=1)
        gain = cost[act] - t_cost
        iterations[act] += 1
        keep = act[better]
        m[keep], res[keep], J[keep] = trial[better], t_res[better], t_J[better]
        cost[keep] = t_cost[better]
        mu[act] = np.where(better, np.maximum(mu[act] / 5.0, 1e-15), mu[act] * 4.0)
        done = (step < tol) | (better & (gain <= tol * t_cost)) | (mu[act] > 1e12)
        act = act[~done]
    return m, iterations


def _frames(g, m):
    """Centre (N, 3), ascending moments (N, 3) and right-handed axes (N, 3, 3) with masses m
    (signs arbitrary otherwise)."""
    _, _, _, centre, moments, vectors = _inertia(g, m)
    vectors[..., 2] = np.cross(vectors[..., 0], vectors[..., 1])
    return centre, moments, vectors


def pct_poses(xyz, reference, *, redistribute: bool, bounds=(0.2, 3.0),
              regularisation: float = 1e-2, equal_tol: float = 0.05, max_iter: int = 100):
    """Bone poses by the point cluster technique, optionally with mass redistribution.

    Parameters
    ----------
    xyz : ndarray of shape (N, M, 3)
        G(i, n), observed marker positions in mm; NaN = unseen (mass 0 in that frame).
    reference : ndarray of shape (M, 3)
        The markers in the reference posture, world mm. Its unit-mass cluster frame is the bone
        frame (eq. 3-4). A marker NaN here is left out of every frame.
    redistribute : bool
        False: plain PCT, unit masses. True: masses re-weighted per frame (module docstring).
    bounds : (float, float)
        Lower and upper bound of every seen marker's mass, in units of the unit mass;
        ``0 <= lo <= 1 <= hi`` so that unit masses are feasible. Default (0.2, 3.0): a marker keeps
        at least a fifth of its weight, and none carries more than three markers' worth.
    regularisation : float
        gamma of the cost: pull of the masses towards one, relative to the moment residuals
        (which are fractions of the largest reference moment).
    equal_tol : float
        Relative gap under which moments count as equal (as in `cluster_frames`).
    max_iter : int
        Iterations of the batched solver.

    Returns
    -------
    T_world_bone : ndarray of shape (N, 4, 4)
        Bone poses, mm; NaN as a whole in frames where the cluster frame is undefined.
    masses : ndarray of shape (N, M)
        The masses used: 0 for unseen markers, in ``bounds`` and summing to the number of seen
        markers otherwise; NaN rows where the pose is undefined.
    info : dict
        ``valid (N,)`` bool; ``fallback (N,)`` bool, frames where redistributed masses made the
        moments near-equal and unit masses were used; ``iterations (N,)``;
        ``moment_change_unit (N,)`` and ``moment_change (N,)``, the norm of
        lambda(n; m) - lambda(ref; m) over the largest reference moment, for unit and for the
        used masses (their ratio shows how much deformation the re-weighting hid);
        ``angle_to_rigid_deg (N,)``, the angle between the PCT and the least-squares rigid
        rotation of the same frame.
    """
    xyz = _check_xyz(xyz)
    n_frames, n_markers = xyz.shape[:2]
    reference = _check_reference(reference, n_markers)
    lo, hi = (float(b) for b in bounds)
    if not (0.0 <= lo <= 1.0 <= hi) or not np.isfinite(hi):
        raise SkelError(f"expected bounds 0 <= lo <= 1 <= hi, got {bounds}", field="bounds")
    if not (np.isfinite(regularisation) and regularisation >= 0):
        raise SkelError(f"expected a non-negative number, got {regularisation}",
                        field="regularisation")
    ref_frame = principal_frame(reference, equal_tol=equal_tol)
    C_ref1, E_ref1 = ref_frame.centre[0], ref_frame.axes[0]
    scale = float(ref_frame.moments[0, 2])

    seen = np.isfinite(xyz).all(axis=-1) & np.isfinite(reference).all(axis=-1)[None, :]
    ref_stack = np.broadcast_to(reference, xyz.shape)
    unit = seen.astype(float)
    # unit masses: defined where at least 3 markers and distinct moments in frame and reference
    _, lam_u, _ = _frames(xyz, unit)
    _, lam_ur, _ = _frames(ref_stack, unit)
    ok_unit = (seen.sum(axis=1) >= 3) & _distinct(lam_u, equal_tol) & _distinct(lam_ur, equal_tol)
    change_unit = np.linalg.norm(lam_u - lam_ur, axis=1) / scale

    masses = unit.copy()
    iterations = np.zeros(n_frames, dtype=int)
    if redistribute and ok_unit.any():
        idx = np.flatnonzero(ok_unit)
        problem = _Problem(xyz[idx], reference, seen[idx], np.full(idx.size, scale),
                           float(regularisation))
        masses[idx], iterations[idx] = _solve_masses(problem, lo, hi, int(max_iter))

    C_n, lam_n, V_n = _frames(xyz, masses)
    C_r, lam_r, V_r = _frames(ref_stack, masses)
    ok = ok_unit & _distinct(lam_n, equal_tol) & _distinct(lam_r, equal_tol)
    fallback = ok_unit & ~ok
    if fallback.any():
        masses[fallback] = unit[fallback]
        C_n, lam_n, V_n = _frames(xyz, masses)
        C_r, lam_r, V_r = _frames(ref_stack, masses)
        ok = ok_unit
    change = np.linalg.norm(lam_n - lam_r, axis=1) / scale

    # R(n) = E(n; m) diag(s) E(ref; m)^T, s the sign flip closest to the rigid fit's rotation
    T_fit, _ = fit_rigid(reference, xyz, weights=masses * seen)
    Q = T_fit[:, :3, :3]
    A = np.einsum("nji,njk,nkl->nil", V_n, np.nan_to_num(Q), V_r)  # V_n^T Q V_r
    diag = np.einsum("nii->ni", A)  # trace(Q^T V_n D V_r^T) = sum_k s_k (V_n^T Q V_r)_kk
    best = np.argmax(diag @ _SIGNS.T, axis=1)
    R = np.einsum("nik,nk,njk->nij", V_n, _SIGNS[best], V_r)
    ok &= np.all(np.isfinite(Q), axis=(1, 2))

    rotation = R @ E_ref1
    translation = np.einsum("nij,j->ni", R, C_ref1) + C_n - np.einsum("nij,nj->ni", R, C_r)
    T = make_transform(rotation, translation)
    T[~ok] = np.nan
    masses[~ok] = np.nan

    with np.errstate(invalid="ignore"):
        cos = (np.einsum("nij,nij->n", R, np.nan_to_num(Q)) - 1.0) / 2.0
    angle = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    info = {
        "valid": ok,
        "fallback": fallback,
        "iterations": iterations,
        "moment_change_unit": np.where(ok, change_unit, np.nan),
        "moment_change": np.where(ok, change, np.nan),
        "angle_to_rigid_deg": np.where(ok, angle, np.nan),
    }
    return T, masses, info


__all__ = ["pct_poses"]
