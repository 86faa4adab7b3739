"""What the image-based factorisations share: checked tracks, the measurement matrix, low-rank
tools and the result type.

Tracks are ``uv`` (C, F, P, 2): pixel x, y of P points in F frames of C cameras, with ``visible``
(C, F, P), modelled as scaled orthographic projections of one shape per frame,
``uv[c, f, p] ~ rotations[c, f] @ points[f, p] + translations[c, f]``: ``rotations[c, f]``
(2 x 3) has orthogonal rows of equal norm, ``points[f] = sum_k coeffs[f, k] basis[k]`` lives in
the object's frame. A method returns one of a shape and its mirror image (the depth flip), and
`skel.nrsfm.metrics` aligns allowing the reflection. The measurement matrix ``W`` (2CF x P)
stacks, per frame, the x and y rows of every camera: row ``2 (f C + c) + j`` holds
``uv[c, f, :, j]``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import SkelError
from ..io.tracks import tracks_arrays
from ..types import Shapes


@dataclass(frozen=True)
class Reconstruction:
    """A non-rigid reconstruction from image tracks.

    Attributes
    ----------
    shapes : Shapes
        ``points`` (F, P, 3) in the object frame, ``basis`` (K, P, 3), ``coeffs`` (F, K), in the
        units of the images (pixels at unit camera scale).
    rotations : ndarray of shape (C, F, 2, 3)
        Camera rows: orthogonal, of equal norm (scaled orthographic).
    translations : ndarray of shape (C, F, 2)
        Image translation per camera and frame, pixels.
    residual_px : float
        RMS over the visible entries of |uv - reprojection| (per point, 2D distance), pixels.
    method : str
        The method that made it.
    n_iterations : int
        Iterations of its refinement.
    converged : bool
        The refinement met its tolerance before its iteration cap.
    history : tuple of float
        RMS residual (pixels) after each refinement iteration, for plots.
    """

    shapes: Shapes
    rotations: np.ndarray
    translations: np.ndarray
    residual_px: float
    method: str
    n_iterations: int = 0
    converged: bool = True
    history: tuple = field(default=())

    @property
    def points(self) -> np.ndarray:
        return self.shapes.points

    def reproject(self) -> np.ndarray:
        """The model's image positions (C, F, P, 2), pixels."""
        return project(self.rotations, self.shapes.points, self.translations)


def project(rotations: np.ndarray, points: np.ndarray, translations: np.ndarray) -> np.ndarray:
    """``rotations (C, F, 2, 3) @ points (F, P, 3) + translations (C, F, 2)`` -> (C, F, P, 2)."""
    model = rotations @ np.swapaxes(points, 1, 2)[None]                        # (C, F, 2, P)
    return np.swapaxes(model, 2, 3) + translations[:, :, None, :]


def residual_rms(uv: np.ndarray, visible: np.ndarray, model: np.ndarray) -> float:
    """RMS 2D distance over visible entries, pixels."""
    d = np.where(visible[..., None], uv - model, 0.0)
    return float(np.sqrt(np.sum(d ** 2) / max(int(visible.sum()), 1)))


def check_tracks(uv, visible=None, *, k: int | None = None, name: str = "uv"):
    """Validate tracks; returns ``uv`` (C, F, P, 2) with NaN where unseen and ``visible``.

    ``uv`` may be (F, P, 2) for one camera. Without ``visible``, every entry must be finite (a
    NaN without a mask is refused, so that a bad export is not mistaken for occlusion).
    """
    uv, visible = tracks_arrays(uv, visible, name=name)
    n_cameras, n_frames, n_points = uv.shape[:3]
    if n_frames < 2:
        raise SkelError(f"expected at least 2 frames, got {n_frames}", field=name)
    if n_points < 3:
        raise SkelError(f"expected at least 3 points, got {n_points}", field=name)
    empty = np.flatnonzero(~visible.any(axis=(0, 2)))
    if empty.size:
        raise SkelError(f"frame {int(empty[0])} has no visible point ({empty.size} such frames): "
                        "drop them first", field="visible")
    if k is not None:
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
            raise SkelError(f"expected a positive integer number of basis shapes, got {k!r}",
                            field="basis")
        if 3 * k > n_points:
            raise SkelError(f"K = {k} basis shapes need at least 3K = {3 * k} points, got "
                            f"{n_points}", field="basis")
        if 3 * k > 2 * n_cameras * n_frames:
            raise SkelError(f"K = {k} basis shapes need at least 3K = {3 * k} image rows, got "
                            f"{2 * n_cameras * n_frames} ({n_frames} frames)", field="basis")
    uv = np.where(visible[..., None], uv, np.nan)
    return uv, visible


def to_matrix(uv: np.ndarray) -> np.ndarray:
    """``uv`` (C, F, P, 2) -> W (2CF x P), frame-major (row ``2 (f C + c) + j``)."""
    return np.transpose(uv, (1, 0, 3, 2)).reshape(-1, uv.shape[2])


def from_matrix(W: np.ndarray, n_cameras: int) -> np.ndarray:
    """Inverse of `to_matrix`: W (2CF x P) -> (C, F, P, 2)."""
    n_frames = W.shape[0] // (2 * n_cameras)
    return np.transpose(W.reshape(n_frames, n_cameras, 2, -1), (1, 0, 3, 2))


def low_rank(W: np.ndarray, rank: int):
    """Best rank-``rank`` factors ``A (m x r) @ B (r x n)`` of W, and its singular values.

    Through the eigendecomposition of the smaller Gram matrix (n x n for a tall W): linear in the
    long dimension and, for the tall matrices of tracking (2F x P, F >> P), several times faster
    than an SVD. Singular values below 1e-7 of the largest lose digits this way; the factors span
    the same space as the SVD's. ``A`` has orthogonal columns scaled by sqrt(singular value),
    ``B`` orthogonal rows likewise.
    """
    m, n = W.shape
    rank = int(min(rank, m, n))
    if n <= m:
        values, vectors = np.linalg.eigh(W.T @ W)
        order = np.argsort(values)[::-1]
        values, V = np.maximum(values[order], 0.0), vectors[:, order]
        s = np.sqrt(values)
        keep = s[:rank]
        safe = np.where(keep > 0, keep, 1.0)
        U = (W @ V[:, :rank]) / safe
        root = np.sqrt(keep)
        return U * root, (V[:, :rank] * root).T, s
    A, B, s = low_rank(W.T, rank)
    return B.T, A.T, s


def impute(W: np.ndarray, known: np.ndarray, rank: int, *, n_iter: int = 200,
           tol: float = 1e-9) -> np.ndarray:
    """Fill the unknown entries of W by iterated rank-``rank`` approximation (hard impute).

    Starts from the row means of the known entries; stops when the filled values change by less
    than ``tol`` of the data's scale. Known entries are returned unchanged.
    """
    if known.all():
        return W.copy()
    rows = np.where(known, W, 0.0).sum(axis=1) / np.maximum(known.sum(axis=1), 1)
    X = np.where(known, W, rows[:, None])
    scale = max(float(np.abs(W[known]).max()), 1e-12)
    for _ in range(n_iter):
        A, B, _ = low_rank(X, rank)
        fill = A @ B
        change = np.abs(fill[~known] - X[~known]).max()
        X[~known] = fill[~known]
        if change < tol * scale:
            break
    return X


def centre(uv: np.ndarray, visible: np.ndarray, rank: int):
    """Per camera and frame image translations and the centred tracks, both (C, F, ...).

    With every point seen, the translation is the centroid (exact for orthographic projection of
    shapes expressed about their centroid). With occlusion the centroid of the seen points is
    biased, so the missing entries are first filled by a rank ``rank + 1`` approximation of the
    uncentred W (its translations add one to the rank), and the centroid is taken over all.
    Returns ``translations (C, F, 2)``, ``W (2CF x P)`` centred and filled.
    """
    n_cameras = uv.shape[0]
    W = to_matrix(uv)
    known = to_matrix(np.repeat(visible[..., None], 2, axis=-1))
    if not known.all():
        W = impute(W, known, rank + 1)
    t = W.mean(axis=1)
    translations = np.transpose(t.reshape(-1, n_cameras, 2), (1, 0, 2))
    return translations, W - t[:, None]


def complete_rotation(rows: np.ndarray) -> np.ndarray:
    """Proper rotations (..., 3, 3) whose first two rows are the orthonormalised (nearest, by SVD)
    rows of ``rows`` (..., 2, 3); the third row is their cross product."""
    U, _, Vt = np.linalg.svd(rows, full_matrices=False)
    Q = U @ Vt
    return np.concatenate([Q, np.cross(Q[..., 0, :], Q[..., 1, :])[..., None, :]], axis=-2)


def scaled_orthographic(M: np.ndarray) -> np.ndarray:
    """Nearest scaled orthographic cameras to 2 x 3 matrices ``M`` (..., 2, 3): s U V^T with
    ``M = U S V^T`` and s the mean singular value (Frobenius-nearest for the given row space)."""
    U, S, Vt = np.linalg.svd(M, full_matrices=False)
    return S.mean(axis=-1)[..., None, None] * (U @ Vt)


def basis_from_points(points: np.ndarray, k: int):
    """Coefficients (F, K) and basis (K, P, 3) of the best rank-K linear model of ``points``
    (F, P, 3), ``points[f] ~ coeffs[f] @ basis`` (exact when the points span K dimensions, as the
    factorisations' shapes do): the leading singular vectors of the F x 3P matrix, so the first
    basis shape is the dominant (about the mean) shape and the others follow by importance; each
    basis shape has unit norm, the coefficients carry the size. Signs: the first coefficient is
    positive on average, each other basis shape has its largest entry positive."""
    n_frames, n_points = points.shape[:2]
    U, S, Vt = np.linalg.svd(points.reshape(n_frames, -1), full_matrices=False)
    r = min(k, len(S))
    coeffs = np.zeros((n_frames, k))
    basis = np.zeros((k, n_points, 3))
    coeffs[:, :r] = U[:, :r] * S[:r]
    basis[:r] = Vt[:r].reshape(r, n_points, 3)
    for i in range(r):
        flip = coeffs[:, 0].sum() < 0 if i == 0 else \
            basis[i].ravel()[np.argmax(np.abs(basis[i]))] < 0
        if flip:
            coeffs[:, i] *= -1.0
            basis[i] *= -1.0
    return coeffs, basis


__all__ = ["Reconstruction", "project", "residual_rms", "check_tracks", "to_matrix",
           "from_matrix", "low_rank", "impute", "centre", "complete_rotation",
           "scaled_orthographic",
           "basis_from_points"]
