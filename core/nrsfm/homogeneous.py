"""Homogeneous factorisation of calibrated 3D marker data (paper section 2.6, eq. 15-21).

``W`` (3N x P) stacks the 3D positions (mm) of P markers in N frames; each frame is a rigid
transform of a combination of K homogeneous basis shapes, ``W_t = sum_k l_k(t) T(t) S_k``, so W
has rank 3K+1 (not the paper's bound 4K). Two starts (`homogeneous_init`: the algebraic
factorisation of steps 1-3, or generalised Procrustes + PCA) feed a trust-region refinement
(`homogeneous_refine`) in which every T(t) is a rotation by construction. The result is put in a
canonical gauge: ``coeffs[:, 0] = 1`` with ``basis[0]`` the mean shape, the modes centred,
orthogonal and ordered by amplitude, the object frame given by ``reference_pose`` at
``reference_frame``; with ``rotation_free_modes`` the modes carry no rotation of the average
shape, which defines T(t) for K >= 2. Derivations, the gauge and measured behaviour:
docs/nrsfm.md.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import SkelError
from ..geometry import invert_transform, make_transform
from ..types import Poses, Shapes
from . import homogeneous_init as starts
from .homogeneous_refine import refine as refine_start
from .homogeneous_refine import remove_mode_rotation

#: A frame needs this many seen, non-collinear markers for its pose to be defined.
MIN_MARKERS_PER_FRAME = 3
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
    """The canonical gauge (docs/nrsfm.md), except the object frame (`_rebase_parts`)."""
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
# checks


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



def _check_options(n_all, p, *, init, too_few, max_iter, reference_frame, reference_pose):
    """The options of `homogeneous_factorization`: (reference_frame in [0, N), reference_pose)."""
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
    return reference_frame, reference_pose


def _fitted_frames(X, vis, *, too_few, reference_frame):
    """Frames whose pose is defined (enough seen, non-collinear markers): (keep (N,) bool, and
    the rigid poses and mean shape of generalised Procrustes on them)."""
    keep = vis.sum(axis=1) >= MIN_MARKERS_PER_FRAME
    if keep.any():
        T_rigid, mean_shape = starts.procrustes(X[keep], vis[keep])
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
        T_rigid, mean_shape = starts.procrustes(X[keep], vis[keep])
    return keep, T_rigid, mean_shape


def _residual_dof(vk, mean_shape, k, *, rotation_free_modes) -> int:
    """Seen coordinates minus free parameters; SkelError when the model is undetermined."""
    n, p = vk.shape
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
    return dof


# ----------------------------------------------------------------------------------------------
# the fit


def _best_start(Xk, vk, T_rigid, mean_shape, k, *, init, condition):
    """The start with the smaller residual: (rms, name, (R, t, l_2..l_K, B))."""
    n, p = vk.shape
    r = 3 * k + 1
    factor_possible = p >= r and 3 * n >= r and 6 * n >= r * (r + 1) // 2
    if init == "factor" and not factor_possible:
        raise SkelError(f"the algebraic factorisation needs P >= 3K+1 = {r} markers and at least "
                        f"{int(np.ceil(r * (r + 1) / 12))} frames, got P={p}, N={n}; use "
                        "init='procrustes' or fewer basis shapes", field="init")

    candidates = []
    procrustes = starts.pca_init(Xk, vk, T_rigid, mean_shape, k)
    if init in ("auto", "procrustes"):
        candidates.append(("procrustes", procrustes))
    if init in ("auto", "factor") and factor_possible:
        W = starts.impute(Xk, vk, starts.world(*procrustes), r)
        try:
            candidates.append(("factor", starts.factor_init(W, k)))
        except (SkelError, np.linalg.LinAlgError):
            if init == "factor":
                raise
    if condition:
        candidates = [(name, remove_mode_rotation(*_canonical(*parts)))
                      for name, parts in candidates]
    scored = []
    for name, (R, t, l, B) in candidates:
        if np.all(np.isfinite(B)) and np.all(np.isfinite(t)) and np.all(np.isfinite(l)):
            scored.append((_rms(starts.world(R, t, l, B), Xk, vk), name, (R, t, l, B)))
    if not scored:
        raise SkelError("no initialisation gave finite factors", field="init")
    scored.sort(key=lambda s: (s[0], s[1] != "factor"))
    return scored[0]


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
        Ask the modes to carry no rotation of the average shape (docs/nrsfm.md), which
        defines T(t) for K >= 2; False for the unconstrained model.

    Returns
    -------
    HomogeneousResult
    """
    X, vis, k = _validate(xyz, k, mask)
    n_all, p = vis.shape
    reference_frame, reference_pose = _check_options(
        n_all, p, init=init, too_few=too_few, max_iter=max_iter,
        reference_frame=reference_frame, reference_pose=reference_pose)
    keep, T_rigid, mean_shape = _fitted_frames(X, vis, too_few=too_few,
                                               reference_frame=reference_frame)
    Xk, vk = X[keep], vis[keep]
    n = len(Xk)
    dof = _residual_dof(vk, mean_shape, k, rotation_free_modes=rotation_free_modes)
    rms_init, init_used, (R, t, l, B) = _best_start(
        Xk, vk, T_rigid, mean_shape, k, init=init, condition=rotation_free_modes and refine)

    n_fev, message, success = 0, "not refined", True
    if refine:
        R, t, l, B, n_fev, message, success = refine_start(
            Xk, vk, R, t, l, B, rotation_free_modes=rotation_free_modes, max_iter=max_iter)

    R, t, l, B = _canonical(R, t, l, B)
    ref = int(np.cumsum(keep)[reference_frame]) - 1          # its index among the kept frames
    T_old_new = invert_transform(make_transform(R[ref], t[ref])) @ reference_pose
    R, t, B = _rebase_parts(R, t, B, T_old_new)
    pts = starts.world(R, t, l, B)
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
