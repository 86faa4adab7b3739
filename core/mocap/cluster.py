"""Cluster frames of a marker cluster: centre of mass and principal axes (paper eq. 2).

``G(i, n) = C(n) + E(n) L(i, n)``: C(n) the centre of mass of the (by default unit) point masses,
E(n) a rotation whose columns are the principal axes of inertia in world coordinates, so
``T_world_cluster(n) = [[E(n), C(n)], [0, 1]]``. Axes are sorted by ascending moment and
right-handed; the signs of the first two come from ``reference_axes`` or the cluster's own shape
in the first valid frame, then by continuity. A frame with fewer than 3 seen markers or
near-equal moments (``equal_tol``) is invalid: its axes are NaN, never guessed. Conventions in
full: docs/mocap.md.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import SkelError
from ..geometry import make_transform

# Below this fraction of sum m |r|^3 the third moment along an axis is taken as zero (a cluster
# symmetric about that axis), and the sign of the axis falls back to its largest world component.
_SKEW_TOL = 1e-9


@dataclass(frozen=True)
class ClusterFrames:
    """Per-frame cluster coordinate systems (C(n), E(n)) of eq. 2.

    Attributes
    ----------
    centre : ndarray of shape (N, 3)
        C(n), the mass-weighted centre of the seen markers, mm. NaN where no marker is seen.
    axes : ndarray of shape (N, 3, 3)
        E(n): column k is the k-th principal axis in world coordinates, sorted by ascending
        moment, right-handed, signs continuous over time. NaN where not ``valid``.
    moments : ndarray of shape (N, 3)
        Principal moments of inertia, ascending, mm^2 x mass unit. Given wherever at least one
        marker is seen (also in frames flagged for near-equal moments); NaN where none is.
    valid : ndarray of shape (N,), bool
        False where fewer than 3 markers are seen or two moments are nearly equal.
    """

    centre: np.ndarray
    axes: np.ndarray
    moments: np.ndarray
    valid: np.ndarray

    def __len__(self) -> int:
        return len(self.valid)

    def T_world_cluster(self) -> np.ndarray:
        """Cluster frame as transforms, shape (N, 4, 4): ``p_world = T @ p_cluster``.

        NaN as a whole in frames that are not ``valid``.
        """
        T = make_transform(self.axes, self.centre)
        T[~self.valid] = np.nan
        return T

    def local(self, xyz) -> np.ndarray:
        """Local marker positions L(i, n) = E(n)^T (G(i, n) - C(n)) of eq. 2.

        Parameters
        ----------
        xyz : ndarray of shape (N, M, 3)
            G(i, n), world marker positions in mm (NaN = unseen), usually the ones the frames
            were computed from.

        Returns
        -------
        ndarray of shape (N, M, 3)
            L(i, n) in mm; NaN for unseen markers and in frames that are not ``valid``.
        """
        xyz = np.asarray(xyz, dtype=float)
        if xyz.ndim != 3 or xyz.shape[0] != len(self.valid) or xyz.shape[2] != 3:
            raise SkelError(f"expected shape ({len(self.valid)}, M, 3), got {xyz.shape}",
                            field="xyz")
        L = np.einsum("nji,nmj->nmi", self.axes, xyz - self.centre[:, None, :])
        L[~self.valid] = np.nan
        return L


def _check_xyz(xyz) -> np.ndarray:
    xyz = np.asarray(xyz, dtype=float)
    if xyz.ndim != 3 or xyz.shape[2] != 3:
        raise SkelError(f"expected marker positions of shape (N, M, 3), got {xyz.shape}",
                        field="xyz")
    if np.any(np.isinf(xyz)):
        raise SkelError("expected finite positions or NaN (unseen), found infinite values",
                        field="xyz")
    return xyz


def _check_masses(masses, shape: tuple[int, int]) -> np.ndarray:
    if masses is None:
        return np.ones(shape)
    m = np.asarray(masses, dtype=float)
    if m.shape not in ((shape[1],), shape):
        raise SkelError(f"expected masses of shape ({shape[1]},) or {shape}, got {m.shape}",
                        field="masses")
    if not np.all(np.isfinite(m)) or np.any(m < 0):
        raise SkelError("expected finite, non-negative masses", field="masses")
    return np.broadcast_to(m, shape).copy()


def _fallback_sign(axis: np.ndarray) -> float:
    """Sign making the largest world component of ``axis`` (3,) positive."""
    return 1.0 if axis[np.argmax(np.abs(axis))] >= 0 else -1.0


def _inertia(xyz: np.ndarray, w: np.ndarray):
    """Inertia about the centre of mass, batched: the shared core of eq. 2.

    ``xyz (N, M, 3)`` with NaN = unseen, ``w (N, M)`` non-negative. Returns ``seen (N, M)``,
    the masses with unseen ones zeroed ``w (N, M)``, ``r = G - C (N, M, 3)`` (0 where unseen),
    ``centre (N, 3)`` (0 where nothing is seen), ascending ``moments (N, 3)`` and the eigenvector
    columns ``vectors (N, 3, 3)`` of ``I = sum m (|r|^2 Id - r r^T)``, unsigned.
    """
    seen = np.isfinite(xyz).all(axis=-1) & (w > 0)
    w = np.where(seen, w, 0.0)
    g = np.where(seen[..., None], xyz, 0.0)
    w_sum = w.sum(axis=1)
    safe = np.where(w_sum > 0, w_sum, 1.0)
    centre = np.einsum("nm,nmi->ni", w, g) / safe[:, None]
    r = np.where(seen[..., None], g - centre[:, None, :], 0.0)
    second = np.einsum("nm,nmi,nmj->nij", w, r, r)
    inertia = np.trace(second, axis1=1, axis2=2)[:, None, None] * np.eye(3) - second
    moments, vectors = np.linalg.eigh(inertia)  # ascending; columns are eigenvectors
    return seen, w, r, centre, moments, vectors


def _distinct(moments: np.ndarray, equal_tol: float) -> np.ndarray:
    """(N,) True where consecutive sorted moments differ by >= equal_tol x the largest."""
    top = moments[:, 2]
    gaps = np.diff(moments, axis=1)
    scale = np.where(top > 0, top, 1.0)[:, None]
    ok = (top > 0) & np.all(gaps >= equal_tol * scale, axis=1) & np.all(gaps > 0, axis=1)
    return ok


def cluster_frames(xyz, *, masses=None, reference_axes=None,
                   equal_tol: float = 0.05) -> ClusterFrames:
    """Centre of mass and principal axes of a marker cluster in every frame (eq. 2).

    The inertia tensor of the point masses about their centre C(n) is
    ``I(n) = sum_i m_i (|r_i|^2 Id - r_i r_i^T)`` with ``r_i = G(i, n) - C(n)``; its eigenvectors
    (``numpy.linalg.eigh``, batched over frames) are the principal axes E(n) and its eigenvalues
    the principal moments. See the module docstring for order, handedness and sign conventions.

    Parameters
    ----------
    xyz : ndarray of shape (N, M, 3)
        G(i, n), marker positions in mm; NaN = not seen in that frame (weight 0).
    masses : ndarray of shape (M,) or (N, M), optional
        Non-negative point masses (default ones, the paper's unit weights). A marker of mass 0
        counts as unseen.
    reference_axes : ndarray of shape (3, 3), optional
        Axes (columns, same order) whose signs the first valid frame agrees with, e.g. the
        ``axes[0]`` of `principal_frame` of the reference posture; later frames follow by
        continuity. Without it the first valid frame's signs come from the cluster's own shape.
    equal_tol : float
        Relative gap (gap between consecutive sorted moments / largest moment) below which two
        moments count as equal and the frame is flagged not valid.

    Returns
    -------
    ClusterFrames
        ``centre (N, 3)``, ``axes (N, 3, 3)``, ``moments (N, 3)``, ``valid (N,)``.
    """
    xyz = _check_xyz(xyz)
    n_frames, n_markers = xyz.shape[:2]
    w = _check_masses(masses, (n_frames, n_markers))
    if not (np.isfinite(equal_tol) and equal_tol >= 0):
        raise SkelError(f"expected a non-negative tolerance, got {equal_tol}", field="equal_tol")
    if reference_axes is not None:
        reference_axes = np.asarray(reference_axes, dtype=float)
        if reference_axes.shape != (3, 3) or not np.all(np.isfinite(reference_axes)):
            raise SkelError(f"expected finite axes of shape (3, 3), got {reference_axes.shape}",
                            field="reference_axes")

    seen, w, r, centre, moments, vectors = _inertia(xyz, w)
    any_seen = w.sum(axis=1) > 0
    valid = _distinct(moments, equal_tol) & (seen.sum(axis=1) >= 3)

    axes = np.full((n_frames, 3, 3), np.nan)
    idx = np.flatnonzero(valid)
    if idx.size:
        V = vectors[idx].copy()  # (K, 3, 3)
        # anchor sign of the first valid frame
        first = V[0]
        if reference_axes is not None:
            anchor = np.where(np.einsum("ij,ij->j", first, reference_axes)[:2] < 0, -1.0, 1.0)
        else:
            proj = r[idx[0]] @ first[:, :2]  # (M, 2)
            skew = w[idx[0]] @ proj**3
            scale = w[idx[0]] @ np.linalg.norm(r[idx[0]], axis=1) ** 3
            anchor = np.array([
                (1.0 if skew[k] > 0 else -1.0) if abs(skew[k]) > _SKEW_TOL * scale
                else _fallback_sign(first[:, k]) for k in range(2)])
        # relative signs between consecutive valid frames, chained by a cumulative product
        dots = np.einsum("kij,kij->kj", V[1:, :, :2], V[:-1, :, :2])
        steps = np.where(dots < 0, -1.0, 1.0)
        signs = np.cumprod(np.vstack([anchor[None, :], steps]), axis=0)  # (K, 2)
        V[:, :, :2] *= signs[:, None, :]
        V[:, :, 2] = np.cross(V[:, :, 0], V[:, :, 1])
        axes[idx] = V

    centre[~any_seen] = np.nan
    moments = moments.copy()
    moments[~any_seen] = np.nan
    return ClusterFrames(centre=centre, axes=axes, moments=moments, valid=valid)


def principal_frame(points, masses=None, *, reference_axes=None,
                    equal_tol: float = 0.05) -> ClusterFrames:
    """The cluster frame of one posture (e.g. the reference posture), as a one-frame result.

    Parameters
    ----------
    points : ndarray of shape (M, 3)
        Marker positions in mm (NaN = unseen).
    masses : ndarray of shape (M,), optional
        Point masses, default ones.
    reference_axes : ndarray of shape (3, 3), optional
        Axes whose signs the result agrees with; otherwise signs from the cluster's shape.
    equal_tol : float
        As in `cluster_frames`.

    Returns
    -------
    ClusterFrames
        With N = 1: ``centre[0]``, ``axes[0]``, ``T_world_cluster()[0]``.

    Raises
    ------
    SkelError
        If the frame is undefined (fewer than 3 markers, or near-equal moments): a reference
        posture must define its frame.
    """
    points = np.asarray(points, dtype=float)
    if points.ndim != 2 or points.shape[1] != 3:
        raise SkelError(f"expected points of shape (M, 3), got {points.shape}", field="points")
    if masses is not None:
        masses = np.asarray(masses, dtype=float)
        if masses.shape != (points.shape[0],):
            raise SkelError(f"expected masses of shape ({points.shape[0]},), got "
                            f"{masses.shape}", field="masses")
    frames = cluster_frames(points[None], masses=masses, reference_axes=reference_axes,
                            equal_tol=equal_tol)
    if not frames.valid[0]:
        seen = int(np.isfinite(points).all(axis=1).sum())
        raise SkelError(f"the cluster frame is undefined: {seen} markers seen (3 needed) and "
                        f"principal moments {np.round(frames.moments[0], 3).tolist()} mm^2 "
                        f"must differ by at least {equal_tol:.2g} of the largest (collinear "
                        "markers, or a symmetric cluster?)", field="reference")
    return frames


__all__ = ["ClusterFrames", "cluster_frames", "principal_frame"]
