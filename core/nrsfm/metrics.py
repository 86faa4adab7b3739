"""The error everyone reports on the standard NRSfM sequences (Akhter et al., NIPS 2008,
``compareStructs`` in their released code), and the matrix layouts of those files.

Both shapes are divided by the ground truth's mean per-row standard deviation, centred per frame,
aligned by one 3 x 3 orthogonal matrix over the whole sequence (Akhter's ``findRotation``: the
nearest orthogonal matrix to the least-squares linear map, a reflection allowed, which resolves
the depth flip), and the error is the mean over frames of the mean 3D point distance. The steps
and the check against the published numbers: docs/nrsfm.md.
"""

from __future__ import annotations

import numpy as np

from ..errors import SkelError


def stacked_to_points(S: np.ndarray) -> np.ndarray:
    """A 3F x P matrix (rows x, y, z of each frame) -> points (F, P, 3)."""
    S = np.asarray(S, dtype=float)
    if S.ndim != 2 or S.shape[0] % 3:
        raise SkelError(f"expected a 3F x P matrix, got shape {S.shape}", field="S")
    return np.transpose(S.reshape(-1, 3, S.shape[1]), (0, 2, 1))


def points_to_stacked(points: np.ndarray) -> np.ndarray:
    """Points (F, P, 3) -> the 3F x P matrix of the NRSfM files."""
    points = np.asarray(points, dtype=float)
    return np.transpose(points, (0, 2, 1)).reshape(-1, points.shape[1])


def _points(value, name: str) -> np.ndarray:
    value = np.asarray(value, dtype=float)
    if value.ndim == 2:
        value = stacked_to_points(value)
    if value.ndim != 3 or value.shape[-1] != 3:
        raise SkelError(f"expected points (F, P, 3) or a 3F x P matrix, got {value.shape}",
                        field=name)
    if not np.isfinite(value).all():
        raise SkelError("expected finite coordinates", field=name)
    return value


def align(estimate: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Akhter's alignment Q (3 x 3 orthogonal, reflection allowed) of (F, P, 3) shapes,
    ``estimate_f Q^T ~ truth_f``: the nearest orthogonal matrix to the least-squares linear map."""
    A = truth.reshape(-1, 3).T
    B = estimate.reshape(-1, 3).T
    Y = A @ np.linalg.pinv(B)
    U, _, Vt = np.linalg.svd(Y)
    return U @ Vt


def shape_error(estimate, truth, *, per_frame: bool = False):
    """Akhter's normalised 3D error of ``estimate`` against ``truth`` (see the module notes).

    Parameters
    ----------
    estimate, truth : ndarray of shape (F, P, 3), or 3F x P matrices
        Same frames and points; the estimate in any rotation, reflection and translation.
    per_frame : bool
        Also return the error of every frame.

    Returns
    -------
    float, or (float, ndarray of shape (F,))
    """
    estimate = _points(estimate, "estimate")
    truth = _points(truth, "truth")
    if estimate.shape != truth.shape:
        raise SkelError(f"expected the truth's shape {truth.shape}, got {estimate.shape}",
                        field="estimate")
    s = np.mean(np.std(truth, axis=1))
    if not s > 0:
        raise SkelError("the ground truth has no extent (all points equal)", field="truth")
    truth = (truth - truth.mean(axis=1, keepdims=True)) / s
    estimate = (estimate - estimate.mean(axis=1, keepdims=True)) / s
    aligned = estimate @ align(estimate, truth).T
    frames = np.linalg.norm(aligned - truth, axis=-1).mean(axis=1)
    error = float(frames.mean())
    return (error, frames) if per_frame else error


__all__ = ["shape_error", "align", "stacked_to_points", "points_to_stacked"]
