"""Lucas-Kanade tracking of well-textured features with affine patches (paper section 3.2).

Each frame, OpenCV's pyramidal Lucas-Kanade moves every feature from the previous frame, with a
forward-backward check; the position is refined, with the patch's affine warp, a gain and an
offset, against the feature's reference patch by Gauss-Newton (`align`). The reference is taken
anew every ``refresh`` frames after a drift correction against the first patch; a feature whose
patch stops matching is lost, followed by LK alone, and seen again when it matches again.
Positions are pixels, x = column and y = row, pixel centres at integers (OpenCV's convention).
The checks and their parameters: docs/track.md.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..errors import SkelError


@dataclass(frozen=True)
class LkResult:
    """Tracks of one video.

    Attributes
    ----------
    uv : ndarray of shape (F, P, 2)
        Pixel positions; NaN once lost.
    visible : ndarray of bool, shape (F, P)
        Tracked in that frame.
    affine : ndarray of shape (F, P, 2, 2)
        The patch's linear warp from the first frame (NaN once lost).
    """

    uv: np.ndarray
    visible: np.ndarray
    affine: np.ndarray


def check_frames(frames) -> np.ndarray:
    """Frames as an (F, H, W) uint8 array; raises naming the expected shape."""
    frames = np.asarray(frames)
    if frames.ndim != 3 or frames.shape[0] < 1 or frames.dtype != np.uint8:
        raise SkelError(f"expected grey frames (F, H, W) of uint8, got shape {frames.shape} "
                        f"{frames.dtype}", field="frames")
    return frames


def inside(uv, width: int, height: int, margin: float = 0) -> np.ndarray:
    """Positions (..., 2) at least ``margin`` pixels inside a width x height image (False for
    NaN)."""
    return (uv[..., 0] >= margin) & (uv[..., 0] <= width - 1 - margin) \
        & (uv[..., 1] >= margin) & (uv[..., 1] <= height - 1 - margin)


def check_points(points, width: int, height: int, *, field: str = "points") -> np.ndarray:
    """Points (P, 2) inside the image [0, width - 1] x [0, height - 1]."""
    points = np.asarray(points, dtype=float)
    if points.ndim != 2 or points.shape[1] != 2:
        raise SkelError(f"expected (P, 2) pixel positions, got shape {points.shape}", field=field)
    outside = ~inside(points, width, height)
    if outside.any():
        i = int(np.argmax(outside))
        raise SkelError(f"{int(outside.sum())} feature(s) outside the {width} x {height} image, "
                        f"the first is #{i} at ({points[i, 0]:g}, {points[i, 1]:g})", field=field)
    return points


def patch_grid(half: int) -> np.ndarray:
    """Offsets (n, 2) of a (2 half + 1)^2 patch, x fastest."""
    oy, ox = np.mgrid[-half:half + 1, -half:half + 1]
    return np.stack([ox.ravel(), oy.ravel()], axis=1).astype(np.float32)


def sample(image: np.ndarray, x: np.ndarray, A: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """Bilinear samples (P, n) of ``image`` at ``x[p] + A[p] @ grid`` (cv2.remap; outside the
    image the border is replicated); (P, n, k) for an image of k channels."""
    if len(x) == 0:
        return np.zeros((0, len(grid)) + image.shape[2:], np.float32)
    # x + A @ offset, component by component (a broadcast matmul of 2 x 2 matrices is slow)
    cx = x[:, :1] + (A[:, 0, :1] * grid[:, 0] + A[:, 0, 1:] * grid[:, 1])
    cy = x[:, 1:] + (A[:, 1, :1] * grid[:, 0] + A[:, 1, 1:] * grid[:, 1])
    return cv2.remap(image, cx.astype(np.float32), cy.astype(np.float32), cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE).astype(np.float32)


def ncc(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Normalised correlation of the rows of ``a`` and ``b`` (P, n)."""
    a = a - a.mean(axis=1, keepdims=True)
    b = b - b.mean(axis=1, keepdims=True)
    den = np.sqrt((a * a).sum(axis=1) * (b * b).sum(axis=1))
    return np.where(den > 0, (a * b).sum(axis=1) / np.maximum(den, 1e-12), 0.0)


def _sample_gradient(image, x, A, grid):
    """The patch (P, n) of ``image`` at ``x[p] + A[p] @ grid`` and the image's x and y
    derivatives there: central differences of samples one pixel either side (the same as
    sampling a derivative image, as bilinear interpolation commutes with them), one remap."""
    P, n = len(x), len(grid)
    cx = x[:, :1] + (A[:, 0, :1] * grid[:, 0] + A[:, 0, 1:] * grid[:, 1])
    cy = x[:, 1:] + (A[:, 1, :1] * grid[:, 0] + A[:, 1, 1:] * grid[:, 1])
    mx = np.concatenate([cx, cx + 1, cx - 1, cx, cx], axis=1).astype(np.float32)
    my = np.concatenate([cy, cy, cy, cy + 1, cy - 1], axis=1).astype(np.float32)
    s = cv2.remap(image, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    s = s.reshape(P, 5, n)
    return s[:, 0], 0.5 * (s[:, 1] - s[:, 2]), 0.5 * (s[:, 3] - s[:, 4])


def align(image, template, grid, x, A, *, iterations: int = 8, tol: float = 1e-2):
    """Gauss-Newton fit of affine warps and a gain/offset per feature.

    Minimises ``sum_n (alpha I(x + A d_n) + beta - T(d_n))^2`` over x (2), A (2 x 2), alpha and
    beta for every feature at once (forwards additive, Lucas & Kanade 1981 / Baker & Matthews
    2004); a feature stops once its step in x is below ``tol``.

    Parameters
    ----------
    image : ndarray of float32, shape (H, W)
    template : ndarray of shape (P, n)
        Each feature's reference patch on ``grid``.
    grid : ndarray of shape (n, 2)
        Patch offsets, pixels.
    x : ndarray of shape (P, 2)
        Starting positions.
    A : ndarray of shape (P, 2, 2)
        Starting warps.
    iterations : int
        Most steps of a feature.
    tol : float
        Step in x, pixels, below which a feature has converged (cv2.remap interpolates at
        1/32 pixel: smaller steps are noise).

    Returns
    -------
    x, A, correlation
        The fitted positions and warps, and the normalised correlation of each warped patch
        with its template.
    """
    x = np.array(x, dtype=float)
    A = np.array(A, dtype=float)
    tc = template - template.mean(axis=1, keepdims=True)
    active = np.arange(len(x))
    for _ in range(iterations):
        if not len(active):
            break
        patch, Gx, Gy = _sample_gradient(image, x[active], A[active], grid)
        # gain and offset by least squares, then one joint step of all eight parameters
        Ic = patch - patch.mean(axis=1, keepdims=True)
        alpha = (Ic * tc[active]).sum(1) / np.maximum((Ic * Ic).sum(1), 1e-9)
        a = alpha[:, None]
        r = a * Ic - tc[active]   # alpha patch + beta - template, beta = mean(T) - alpha mean(I)
        aGx, aGy = a * Gx, a * Gy
        J = np.concatenate([np.stack([aGx, aGy, aGx * grid[:, 0], aGx * grid[:, 1],
                                      aGy * grid[:, 0], aGy * grid[:, 1], patch], axis=-1),
                            np.ones(patch.shape + (1,))], axis=-1)
        Jt = np.swapaxes(J, 1, 2)
        H = Jt @ J
        g = (Jt @ r[..., None])[..., 0]
        H += 1e-6 * np.trace(H, axis1=1, axis2=2)[:, None, None] * np.eye(8)
        step = -np.linalg.solve(H, g[..., None])[..., 0]
        x[active] += step[:, :2]
        A[active] += step[:, 2:6].reshape(-1, 2, 2)
        active = active[np.abs(step[:, :2]).max(axis=1) >= tol]
    return x, A, ncc(sample(image, x, A, grid), template)


def redetect(image, first_image, x0, x_pred, A_pred, grid, *, radius_px: float,
             min_ncc: float, margin: float = 0.05):
    """Features found again near predicted positions: normalised cross-correlation
    (cv2.matchTemplate) of each feature's first patch, warped as predicted, over a square of
    ``radius_px`` about the prediction; the best peak, if no other peak farther than 4 px comes
    within ``margin`` of it (a repeated texture), is refined by `align` against the first patch
    and taken when it correlates at least ``min_ncc`` and moves less than 2 px.

    Parameters
    ----------
    image, first_image : ndarray of float32, shape (H, W)
        This frame and the first frame.
    x0, x_pred : ndarray of shape (P, 2)
        First and predicted positions.
    A_pred : ndarray of shape (P, 2, 2)
        Predicted warps of the patches from the first frame.
    grid : ndarray of shape (n, 2)
        `patch_grid` offsets of a square patch.

    Returns
    -------
    x : ndarray of shape (P, 2)
    A : ndarray of shape (P, 2, 2)
        The fitted positions and warps (from the first frame).
    found : ndarray of bool, shape (P,)
    """
    side = int(round(np.sqrt(len(grid))))
    half = side // 2
    h, w = image.shape
    P = len(x0)
    peaks = np.full((P, 2), np.nan)
    for p in range(P):
        det = np.linalg.det(A_pred[p])
        if not np.isfinite(det) or abs(det) < 1e-6:
            continue
        # the first patch as this frame shows it: I_f(x_f + e) = I_0(x_0 + A^-1 e)
        T = sample(first_image, x0[p][None], np.linalg.inv(A_pred[p])[None], grid)
        cx, cy = np.round(x_pred[p]).astype(int)
        r = int(np.ceil(radius_px))
        x_lo, y_lo = max(0, cx - r - half), max(0, cy - r - half)
        x_hi, y_hi = min(w, cx + r + half + 1), min(h, cy + r + half + 1)
        if x_hi - x_lo < side + 1 or y_hi - y_lo < side + 1:
            continue
        R = cv2.matchTemplate(image[y_lo:y_hi, x_lo:x_hi], T.reshape(side, side),
                              cv2.TM_CCOEFF_NORMED)
        _, best, _, (i, j) = cv2.minMaxLoc(R)
        R[max(0, j - 4):j + 5, max(0, i - 4):i + 5] = -1.0
        if best >= min_ncc and R.max() < best - margin:
            peaks[p] = (x_lo + i + half, y_lo + j + half)
    found = np.isfinite(peaks[:, 0])
    x = np.full((P, 2), np.nan)
    A = np.full((P, 2, 2), np.nan)
    if found.any():
        f = np.flatnonzero(found)
        first = sample(first_image, x0[f], np.broadcast_to(np.eye(2), (len(f), 2, 2)), grid)
        xf, Af, corr = align(image, first, grid, peaks[f], A_pred[f])
        ok = (corr >= min_ncc) & (np.linalg.norm(xf - peaks[f], axis=1) < 2.0)
        found[f[~ok]] = False
        x[f[ok]], A[f[ok]] = xf[ok], Af[ok]
    return x, A, found


def _prepare(frame: np.ndarray, sigma: float) -> np.ndarray:
    img = frame.astype(np.float32)
    return cv2.GaussianBlur(img, (0, 0), sigma) if sigma > 0 else img


def pyramidal_lk(frames, points, *, window: int = 15, levels: int = 3):
    """Plain pyramidal Lucas-Kanade from frame to frame (translation only, no checks): the
    baseline.

    Returns
    -------
    uv : ndarray of shape (F, P, 2)
    status : ndarray of bool, shape (F, P)
        OpenCV's own status (its minimum-eigenvalue test), kept for information.
    """
    frames = check_frames(frames)
    points = check_points(points, frames.shape[2], frames.shape[1])
    params = dict(winSize=(window, window), maxLevel=levels - 1, minEigThreshold=1e-7,
                  criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01))
    uv = np.empty((len(frames), len(points), 2))
    status = np.ones((len(frames), len(points)), bool)
    uv[0] = points
    p = points.astype(np.float32).reshape(-1, 1, 2)
    for f in range(1, len(frames)):
        p, st, _ = cv2.calcOpticalFlowPyrLK(frames[f - 1], frames[f], p, None, **params)
        uv[f] = p.reshape(-1, 2)
        status[f] = status[f - 1] & (st.ravel() == 1)
    return uv, status


def track_affine(frames, points, *, window: int = 15, levels: int = 3, refresh: int = 10,
                 fb_px: float = 1.0, min_ncc: float = 0.8, drift_px: float = 2.0,
                 sigma: float = 0.0, reacquire: bool = True, strict: bool = True,
                 prediction=None, search_px: float = 30.0, progress=None) -> LkResult:
    """Track features through a video with affine Lucas-Kanade (docs/track.md).

    Parameters
    ----------
    frames : ndarray of uint8, shape (F, H, W)
        Grey frames.
    points : ndarray of shape (P, 2)
        Feature positions in the first frame, pixels.
    window : int
        Patch side, pixels (odd).
    levels : int
        Pyramid levels of the translation step.
    refresh : int
        Frames between updates of the reference patch (the paper: 10).
    fb_px : float
        Largest forward-backward error of a tracked feature, pixels.
    min_ncc : float
        Least normalised correlation of a tracked patch with its reference.
    drift_px : float
        Largest correction accepted from the first patch.
    sigma : float
        Gaussian smoothing of the images for the affine fit, pixels.
    strict : bool
        Take a new reference patch only where the first patch confirms the position (the
        drift correction succeeded); elsewhere keep the old reference. Without it the
        reference is refreshed every ``refresh`` frames whatever the correction did.
    reacquire : bool
        Keep following a feature that failed the checks (by pyramidal LK alone, not marked
        seen, its reference patch kept) and count it seen again when it passes them again;
        without it a lost feature stays lost.
    prediction : tuple of ndarray, optional
        ``(uv (F, P, 2), affine (F, P, 2, 2), usable (F, P))``: where each feature should be
        and how its patch should be warped from the first frame (a model's, e.g. the rank
        model of `skel.track.rank`). A feature that is not tracked in a frame where its
        prediction is usable is looked for there (`redetect`, within ``search_px``); found,
        it is seen, and tracked on from there with a new reference patch.
    search_px : float
        Half side of the square searched about a prediction, pixels.
    progress : callable, optional
        ``progress(done, total)`` after each frame.

    Returns
    -------
    LkResult
    """
    frames = check_frames(frames)
    n_frames, height, width = frames.shape
    points = check_points(points, width, height)
    if window < 3 or window % 2 == 0:
        raise SkelError(f"expected an odd window of at least 3 pixels, got {window}",
                        field="window")
    if refresh < 1:
        raise SkelError(f"expected at least 1 frame, got {refresh}", field="refresh")
    P = len(points)
    if prediction is not None:
        shapes = [np.shape(v) for v in prediction]
        if len(prediction) != 3 or shapes != [(n_frames, P, 2), (n_frames, P, 2, 2),
                                              (n_frames, P)]:
            raise SkelError(f"expected (uv, affine, usable) of shapes ({n_frames}, {P}, 2), "
                            f"({n_frames}, {P}, 2, 2) and ({n_frames}, {P}), got {shapes}",
                            field="prediction")
    grid = patch_grid(window // 2)
    eye = np.broadcast_to(np.eye(2), (P, 2, 2)).copy()
    uv = np.full((n_frames, P, 2), np.nan)
    affine = np.full((n_frames, P, 2, 2), np.nan)
    visible = np.zeros((n_frames, P), bool)
    uv[0], affine[0], visible[0] = points, eye, True
    img = _prepare(frames[0], sigma)
    first_img = img
    first = sample(img, points, eye, grid)
    template = first.copy()
    A_ref = eye.copy()          # warp of the reference patch from the first frame
    A_rel = eye.copy()          # warp of the current patch from the reference patch
    x = points.copy()
    alive = np.ones(P, bool)
    params = dict(winSize=(window, window), maxLevel=levels - 1,
                  criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01))
    for f in range(1, n_frames):
        idx = np.flatnonzero(alive)
        if len(idx):
            p0 = x[idx].astype(np.float32).reshape(-1, 1, 2)
            p1, st1, _ = cv2.calcOpticalFlowPyrLK(frames[f - 1], frames[f], p0, None, **params)
            pb, st2, _ = cv2.calcOpticalFlowPyrLK(frames[f], frames[f - 1], p1, None, **params)
            fb = np.linalg.norm(pb - p0, axis=-1).ravel()
            img = _prepare(frames[f], sigma)
            xn, An, corr = align(img, template[idx], grid, p1.reshape(-1, 2).astype(float),
                                 A_rel[idx])
            followed = (st1.ravel() == 1) & inside(xn, width, height)
            ok = followed & (st2.ravel() == 1) & (fb <= fb_px) & (corr >= min_ncc) \
                & (np.linalg.norm(xn - p1.reshape(-1, 2), axis=1) < fb_px + 1.0)
            # a feature that fails the checks is not seen in this frame; pyramidal LK keeps
            # following it, and it is seen again once its patch passes them again
            hold = followed & ~ok if reacquire else np.zeros_like(ok)
            x[idx[hold]] = p1.reshape(-1, 2)[hold]
            alive[idx[~ok & ~hold]] = False
            idx = idx[ok]
            x[idx], A_rel[idx] = xn[ok], An[ok]
            if f % refresh == 0 and len(idx):
                A_tot = A_rel[idx] @ A_ref[idx]
                xc, Ac, c0 = align(img, first[idx], grid, x[idx], A_tot)
                keep = (c0 >= min_ncc) & (np.linalg.norm(xc - x[idx], axis=1) < drift_px)
                if not strict:
                    keep_ref = np.ones_like(keep)
                else:
                    keep_ref = keep  # a patch the first one does not confirm is not a reference
                x[idx[keep]] = xc[keep]
                A_tot[keep] = Ac[keep]
                new = idx[keep_ref]
                A_ref[new] = A_tot[keep_ref]
                A_rel[new] = eye[new]
                template[new] = sample(img, x[new], eye[new], grid)
            uv[f, idx] = x[idx]
            affine[f, idx] = A_rel[idx] @ A_ref[idx]
            visible[f, idx] = True
        if prediction is not None:
            lost = np.flatnonzero(~visible[f] & prediction[2][f])
            if len(lost):
                img = _prepare(frames[f], sigma)
                xr, Ar, found = redetect(img, first_img, points[lost], prediction[0][f, lost],
                                         prediction[1][f, lost], grid, radius_px=search_px,
                                         min_ncc=min_ncc)
                back = lost[found]
                x[back], A_ref[back], A_rel[back] = xr[found], Ar[found], eye[back]
                template[back] = sample(img, x[back], eye[back], grid)
                alive[back] = True
                uv[f, back], affine[f, back], visible[f, back] = x[back], Ar[found], True
        if progress is not None:
            progress(f + 1, n_frames)
    return LkResult(uv=uv, visible=visible, affine=affine)


__all__ = ["LkResult", "track_affine", "pyramidal_lk", "align", "redetect", "sample", "ncc",
           "patch_grid", "check_frames", "check_points"]
