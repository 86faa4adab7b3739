"""Triangulation of tracked points from calibrated cameras.

Per point and frame, from every camera that saw it (two or more): undistortion, linear
triangulation (DLT, one batched solve), Gauss-Newton refinement of the reprojection error, and the
RMS reprojection error in the distorted image. Points seen by fewer than two cameras are NaN.
Vectorised over points and frames. The steps: docs/cameras.md.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import SkelError


@dataclass(frozen=True)
class Triangulation:
    """Attributes
    ----------
    xyz : ndarray of shape (F, P, 3)
        Points in the rig's world (lab) frame, mm; NaN where fewer than two cameras saw them.
    reprojection_px : ndarray of shape (F, P)
        RMS over the point's cameras of the reprojection distance, pixels; NaN likewise.
    n_cameras : ndarray of shape (F, P), int
        The number of cameras that saw the point.
    """

    xyz: np.ndarray
    reprojection_px: np.ndarray
    n_cameras: np.ndarray


def check_tracks_for_rig(cameras, uv, visible=None, *, source=None):
    """``uv`` (C, F, P, 2) float and ``visible`` (C, F, P) bool checked against the rig."""
    uv = np.asarray(uv, dtype=float)
    if uv.ndim != 4 or uv.shape[-1] != 2:
        raise SkelError(f"expected shape (C, F, P, 2), got {uv.shape}", source=source, field="uv")
    if uv.shape[0] != len(cameras):
        raise SkelError(f"the tracks have {uv.shape[0]} cameras but the rig has "
                        f"{len(cameras)}", source=source, field="uv")
    if visible is None:
        visible = np.isfinite(uv).all(axis=-1)
    visible = np.asarray(visible, dtype=bool) & np.isfinite(uv).all(axis=-1)
    if visible.shape != uv.shape[:3]:
        raise SkelError(f"expected shape {uv.shape[:3]}, got {visible.shape}", source=source,
                        field="visible")
    return uv, visible


def _camera_arrays(cameras):
    R = np.stack([c.R for c in cameras])
    t = np.stack([c.translation for c in cameras])
    f = np.stack([c.matrix[[0, 1], [0, 1]] for c in cameras])
    return R, t, f


def triangulate(cameras, uv, visible=None, *, iterations: int = 2) -> Triangulation:
    """Triangulate tracks ``uv`` (C, F, P, 2) pixels of a calibrated rig.

    Parameters
    ----------
    cameras : sequence of Camera
        One per camera of ``uv``, extrinsics in the lab frame (mm).
    uv : ndarray of shape (C, F, P, 2)
        Pixels, NaN (or ``visible`` False) where not seen.
    visible : ndarray of shape (C, F, P), bool, optional
    iterations : int
        Gauss-Newton steps of the refinement (it stops early when every step is < 1e-7 mm; the DLT
        start is close, so a few quadratic steps suffice).

    Returns
    -------
    Triangulation
    """
    uv, vis = check_tracks_for_rig(cameras, uv, visible)
    n_cam, n_frames, n_points = vis.shape
    R, t, f = _camera_arrays(cameras)
    x = np.stack([cam.normalized(uv[c]) for c, cam in enumerate(cameras)])  # (C, F, P, 2)
    x = np.where(vis[..., None], x, 0.0).reshape(n_cam, -1, 2)
    w = vis.reshape(n_cam, -1).astype(float)
    n_seen = vis.sum(axis=0).reshape(-1)
    ok = n_seen >= 2

    # DLT rows a X + b = 0 with X the 3 coordinates: (x R_3 - R_1) X + (x t_3 - t_1)
    a = np.empty((x.shape[1], 2 * n_cam, 3))
    b = np.empty((x.shape[1], 2 * n_cam))
    for c in range(n_cam):
        for k in range(2):
            scale = w[c] * f[c, k]          # pixel-like weight, so that cameras count alike
            a[:, 2 * c + k] = (x[c, :, k, None] * R[c, 2] - R[c, k]) * scale[:, None]
            b[:, 2 * c + k] = (x[c, :, k] * t[c, 2] - t[c, k]) * scale
    A, rhs = _normal_equations(a, b)
    rhs = -rhs
    X = np.full((x.shape[1], 3), np.nan)
    X[ok] = _solve(A[ok], rhs[ok])

    xo, wo, Xo = x[:, ok], w[:, ok], X[ok]
    J = np.empty((len(Xo), 2 * n_cam, 3))
    r = np.empty((len(Xo), 2 * n_cam))
    for _ in range(iterations):
        for c in range(n_cam):
            pc = Xo @ R[c].T + t[c]
            z = pc[:, 2]
            z = np.where(np.abs(z) < 1e-9, 1e-9, z)
            for k in range(2):
                u = pc[:, k] / z
                r[:, 2 * c + k] = (u - xo[c, :, k]) * f[c, k] * wo[c]      # px (0 if unseen)
                J[:, 2 * c + k] = (R[c, k] - u[:, None] * R[c, 2]) \
                    * (f[c, k] * wo[c] / z)[:, None]
        H, g = _normal_equations(J, r)
        H += 1e-9 * np.trace(H, axis1=1, axis2=2)[:, None, None] / 3 * np.eye(3)
        step = _solve(H, -g)
        Xo = Xo + step
        if np.all(np.abs(step) < 1e-7):
            break
    X[ok] = Xo

    xyz = X.reshape(n_frames, n_points, 3)
    err2 = np.zeros(n_frames * n_points)
    for c, cam in enumerate(cameras):
        proj = np.full((x.shape[1], 2), np.nan)
        proj[ok] = cam.project(X[ok])
        d2 = np.sum((proj - uv[c].reshape(-1, 2)) ** 2, axis=1)
        err2 += np.where(w[c] > 0, np.nan_to_num(d2), 0.0)
    err = np.where(ok, np.sqrt(err2 / np.maximum(n_seen, 1)), np.nan)
    return Triangulation(xyz, err.reshape(n_frames, n_points),
                         n_seen.reshape(n_frames, n_points).astype(int))


def _normal_equations(J, r):
    """``(J^T J, J^T r)`` per point for J (N, M, 3), r (N, M), by the six distinct sums (a
    batched matmul of such small matrices is several times slower)."""
    H = np.empty((len(J), 3, 3))
    for i in range(3):
        for j in range(i, 3):
            H[:, i, j] = H[:, j, i] = np.einsum("nm,nm->n", J[:, :, i], J[:, :, j])
    g = np.stack([np.einsum("nm,nm->n", J[:, :, i], r) for i in range(3)], axis=1)
    return H, g


def _solve(A, b):
    """Batched 3 x 3 solves by Cramer's rule (much faster than np.linalg.solve on (N, 3, 3));
    a singular system (all rays parallel) gives NaN."""
    c0, c1, c2 = A[:, :, 0], A[:, :, 1], A[:, :, 2]
    det = np.einsum("ni,ni->n", c0, np.cross(c1, c2))
    with np.errstate(divide="ignore", invalid="ignore"):
        out = np.stack([np.einsum("ni,ni->n", b, np.cross(c1, c2)),
                        np.einsum("ni,ni->n", c0, np.cross(b, c2)),
                        np.einsum("ni,ni->n", c0, np.cross(c1, b))], axis=1) / det[:, None]
    return np.where(np.isfinite(out).all(axis=1, keepdims=True), out, np.nan)


__all__ = ["triangulate", "Triangulation", "check_tracks_for_rig"]
