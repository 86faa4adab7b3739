"""Features to track in a first frame: the structure tensor's eigenvalues, the split into
reliable (2D texture, tracked by Lucas-Kanade) and edge (1D texture) features, and automatic
picking (paper section 3.2). Positions are pixels, x = column and y = row.
"""

from __future__ import annotations

import cv2
import numpy as np


def structure_eigenvalues(frame: np.ndarray, window: int):
    """Smallest and largest eigenvalue of the structure tensor over a window, per pixel."""
    img = frame.astype(np.float32)
    gx = cv2.Sobel(img, cv2.CV_32F, 1, 0, ksize=3, scale=1 / 8)
    gy = cv2.Sobel(img, cv2.CV_32F, 0, 1, ksize=3, scale=1 / 8)
    box = (window, window)
    a, b, c = (cv2.boxFilter(v, -1, box) for v in (gx * gx, gx * gy, gy * gy))
    root = np.sqrt(((a - c) / 2) ** 2 + b ** 2)
    return (a + c) / 2 - root, (a + c) / 2 + root


def classify(frame: np.ndarray, xy: np.ndarray, *, window: int = 15,
             ratio: float = 0.1) -> np.ndarray:
    """"reliable" where the patch's structure tensor has both eigenvalues large (2D texture:
    the smaller at least ``ratio`` times the larger), "edge" elsewhere."""
    lo, hi = structure_eigenvalues(frame, window)
    i = np.clip(np.rint(xy[:, 1]).astype(int), 0, frame.shape[0] - 1)
    j = np.clip(np.rint(xy[:, 0]).astype(int), 0, frame.shape[1] - 1)
    return np.where(lo[i, j] >= ratio * np.maximum(hi[i, j], 1e-9), "reliable", "edge")


def auto_features(frame: np.ndarray, *, reliable: int = 30, edge: int = 80,
                  window: int = 15) -> tuple[np.ndarray, np.ndarray]:
    """Features in the first frame: the ``reliable`` best corners (cv2.goodFeaturesToTrack,
    Shi-Tomasi), then ``edge`` points of strong 1D texture (large largest eigenvalue, small
    ratio), at least a window apart from each other and from the corners."""
    half = window // 2
    corners = cv2.goodFeaturesToTrack(frame, reliable, 0.01, window, blockSize=7)
    corners = np.zeros((0, 2)) if corners is None else corners.reshape(-1, 2).astype(float)
    lo, hi = structure_eigenvalues(frame, window)
    score = np.where(lo < 0.1 * hi, hi, 0.0)
    score[:half + 1], score[-half - 1:], score[:, :half + 1], score[:, -half - 1:] = 0, 0, 0, 0
    threshold = 0.05 * score.max() if score.max() > 0 else np.inf
    ys, xs = np.nonzero((score >= threshold) & (score == cv2.dilate(score, np.ones((3, 3)))))
    order = np.argsort(-score[ys, xs], kind="stable")
    chosen = list(corners)
    edges = []
    for k in order:
        p = np.array([xs[k], ys[k]], float)
        if chosen and np.min(np.linalg.norm(np.array(chosen) - p, axis=1)) < window:
            continue
        chosen.append(p)
        edges.append(p)
        if len(edges) == edge:
            break
    xy = np.concatenate([corners, np.array(edges).reshape(-1, 2)])
    kind = np.array(["reliable"] * len(corners) + ["edge"] * len(edges))
    return xy, kind


__all__ = ["structure_eigenvalues", "classify", "auto_features"]
