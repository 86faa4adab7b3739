"""The error everyone reports on the standard NRSfM sequences (Akhter et al., NIPS 2008,
``compareStructs`` in their released code), and the matrix layouts of those files.

The error of an estimate ``S_hat`` against ground truth ``S`` (both F shapes of P points):

1. s = mean over the 3F coordinate rows of the ground truth of each row's standard deviation
   across the points (population normalisation, MATLAB's ``std(S, 1, 2)``); both shapes are
   divided by s;
2. the ground truth is centred per frame (so is the estimate here: a shape's translation is not
   part of it; Akhter's code leaves it, which changes nothing for the centred estimates of the
   factorisations);
3. one 3 x 3 orthogonal matrix aligns the estimate to the truth over the whole sequence, found as
   Akhter's ``findRotation`` does: the least-squares *linear* map from all estimated points to all
   true points, then its nearest orthogonal matrix ``U V^T`` (a reflection is allowed, which
   resolves the depth flip of orthographic cameras); this is not quite the orthogonal Procrustes
   optimum, and it reproduces the published numbers;
4. the error of a frame is the mean over points of the 3D distance; the result is the mean over
   frames.

Check: the reconstructions ``Shat`` shipped in the sequences' files score 0.0250 (drink), 0.2369
(pickup), 0.1625 (yoga) and 0.1088 (stretch), as published (``tests/test_nrsfm_metrics.py``).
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
