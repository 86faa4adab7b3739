"""Automatic correspondence of tracked features between the cameras of a calibrated rig.

With images (or an ``appearance``): per frame, the symmetric epipolar distance of two tracks
gates the frame (both trusted and within ``INLIER_Z`` times the noise, estimated from the
tracks); a pair needs ``min_frames`` such inlier frames and is ranked by the normalised
cross-correlation of its patches over them, after rectifying the pair of cameras
(`rectified_ncc`). Without: the distance averaged over every frame both saw (at least
``min_frames``), at most ``threshold_px``. Camera by camera, tracks are assigned to the points
found so far by the Hungarian method; points held by fewer than two cameras are left out.
Reasoning and the role of every threshold: docs/cameras.md.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.optimize import linear_sum_assignment

from ..errors import SkelError
from .rig import essential
from .triangulate import check_tracks_for_rig

SPREAD_Z = 3.0  # standard errors above the typical cost that a true pair may reach
NOISE_Z = 3.0  # gate (sigma) of the pairs the noise is estimated from (99.7 % of a pair's)
INLIER_Z = 4.5  # the matching's per-frame gate, sigma: 3 sigma of a track 1.5 x as noisy
APPEARANCE_WEIGHT = 0.5  # of the appearance term (1 - NCC) / 2 in a pair's cost
MAX_COST = 0.8  # largest pair cost: at chance appearance, < ~45 % of its frames off the line
MIN_SIGMA_PX = 0.05  # floor of the noise estimate (sub-pixel limit of any tracker), pixels
NOISE_PASSES = 5  # at most, of the noise estimate
MIN_FRAMES = 8  # inlier frames a pair needs with images (see docs/cameras.md)
MIN_FRAMES_EPIPOLAR = 20  # co-visible frames a pair needs without images


@dataclass(frozen=True)
class Matching:
    """Attributes
    ----------
    index : ndarray (C, G), int
        ``index[c, g]``: the track of camera c that is point g, or -1.
    score_px : ndarray (G,)
        The point's mean symmetric epipolar distance over its pairs of cameras and their
        co-visible frames (with images: their inlier frames), pixels (smaller is better).
    frames : ndarray (G,), int
        The number of (pair, frame) observations behind the score: co-visible ones without
        appearance, inlier ones (within ``gate_px``) with it.
    gate_px : float
        The per-frame epipolar gate of the matching with appearance (``INLIER_Z`` times the
        noise found); NaN without appearance.
    agree : ndarray (C, F, G), bool, or None
        With appearance: where camera c's track of point g is trusted in frame f and within
        the gate of another camera's track of it (a track that drifted after matching is
        left out of those frames; `reorder` takes it). None without appearance.
    """

    index: np.ndarray
    score_px: np.ndarray
    frames: np.ndarray
    gate_px: float = float("nan")
    agree: np.ndarray | None = None


def pair_distances(cam_a, cam_b, x_a, vis_a, x_b, vis_b, *, chunk: int = 64):
    """Per frame, the symmetric epipolar distance of every pair of tracks, in chunks of frames:
    yields ``(frames, d)`` with ``d`` (n, Pa, Pb) pixels, NaN where the two are not both
    visible.

    ``x_a`` (F, Pa, 2), ``x_b`` (F, Pb, 2) are undistorted normalised coordinates; distances
    are scaled to pixels by each camera's mean focal length.
    """
    E = essential(cam_a, cam_b)
    f_a, f_b = np.mean(cam_a.matrix[[0, 1], [0, 1]]), np.mean(cam_b.matrix[[0, 1], [0, 1]])
    ha = np.concatenate([np.nan_to_num(x_a), np.ones(x_a.shape[:-1] + (1,))], axis=-1)
    hb = np.concatenate([np.nan_to_num(x_b), np.ones(x_b.shape[:-1] + (1,))], axis=-1)
    for s in range(0, len(ha), chunk):
        la = ha[s:s + chunk] @ E.T            # epipolar lines in b of a's points
        lb = hb[s:s + chunk] @ E              # epipolar lines in a of b's points
        e = np.abs(np.einsum("fik,fjk->fij", la, hb[s:s + chunk]))
        na = np.linalg.norm(la[..., :2], axis=-1)[:, :, None]
        nb = np.linalg.norm(lb[..., :2], axis=-1)[:, None, :]
        d = 0.5 * e * (f_b / np.maximum(na, 1e-12) + f_a / np.maximum(nb, 1e-12))
        both = vis_a[s:s + chunk, :, None] & vis_b[s:s + chunk, None, :]
        yield range(s, min(s + chunk, len(ha))), np.where(both, d, np.nan)


def pair_cost(cam_a, cam_b, x_a, vis_a, x_b, vis_b, *, inlier_px: float | None = None,
              chunk: int = 64):
    """Summed symmetric epipolar distance (Pa, Pb) and frame counts (Pa, Pb) over the frames
    both tracks are visible in and, with ``inlier_px``, their distance is at most that
    (`pair_distances`)."""
    total = np.zeros((x_a.shape[1], x_b.shape[1]))
    count = np.zeros_like(total)
    limit = np.inf if inlier_px is None else inlier_px
    for _, d in pair_distances(cam_a, cam_b, x_a, vis_a, x_b, vis_b, chunk=chunk):
        inlier = np.isfinite(d) & (np.nan_to_num(d) <= limit)
        total += np.where(inlier, d, 0.0).sum(axis=0)
        count += inlier.sum(axis=0)
    return total, count


def match_tracks(cameras, uv, visible=None, *, threshold_px: float = 3.0,
                 min_frames: int | None = None, images=None, patch_half: int = 7,
                 appearance=None, extra_cost=None) -> Matching:
    """Correspond the tracks of every camera (see the module notes and docs/cameras.md).

    Parameters
    ----------
    cameras : sequence of Camera
    uv : ndarray (C, F, P, 2)
        Pixels; each camera's tracks in its own order (track j of camera a and track j of
        camera b need not be the same point).
    visible : ndarray (C, F, P), bool, optional
        Where each track is trusted.
    threshold_px : float
        Largest epipolar distance, pixels: without images, of a pair's mean over its
        co-visible frames; with images, the first per-frame gate (then ``INLIER_Z`` times the
        noise found, at most this).
    min_frames : int, optional
        Fewest frames that count as evidence for a pair: with images, inlier frames (both
        tracks trusted and within the gate; default `MIN_FRAMES`), without, co-visible
        frames (default `MIN_FRAMES_EPIPOLAR`).
    images : sequence, optional
        ``images[c][f]``: camera c's grey image of frame f. With them, a pair's cost adds
        to its robust epipolar distance the normalised cross-correlation of its patches
        (`rectified_ncc`) over its inlier frames (docs/cameras.md).
    patch_half : int
        Half side of the compared patches, rectified pixels.
    appearance : callable, optional
        Instead of ``images``: ``appearance(a, b) -> ncc`` with ``ncc(f) -> (Pa, Pb)`` the
        similarity (-1..1, NaN unknown) of the tracks of cameras a and b in frame f.
    extra_cost : callable, optional
        Without images: ``extra_cost(a, b) -> (Pa, Pb)`` pixels-equivalent cost added to the
        epipolar one of every co-visible frame (for example `patch_ncc_cost`).

    Returns
    -------
    Matching
    """
    uv, vis = check_tracks_for_rig(cameras, uv, visible)
    if threshold_px <= 0 or (min_frames is not None and min_frames < 1):
        raise SkelError(f"expected threshold_px > 0 and min_frames >= 1, got {threshold_px} "
                        f"and {min_frames}", field="threshold_px")
    if images is not None and len(images) != len(cameras):
        raise SkelError(f"expected images for {len(cameras)} cameras, got {len(images)}",
                        field="images")
    if extra_cost is not None and (images is not None or appearance is not None):
        raise SkelError("extra_cost is the image-less matching's; with images or appearance "
                        "the patches' NCC is already in the cost", field="extra_cost")
    if appearance is None and images is not None:
        def appearance(a, b):
            return rectified_ncc(cameras[a], cameras[b], images[a], images[b], uv[a], vis[a],
                                 uv[b], vis[b], half=patch_half)
    n_cam = len(cameras)
    x = [cam.normalized(uv[c]) for c, cam in enumerate(cameras)]
    present = vis.any(axis=1)                         # (C, P): tracks that exist
    pairs = [(a, b) for a in range(n_cam) for b in range(a + 1, n_cam)]

    def evidence(gate_px, with_appearance):
        """Per pair of cameras (a, b): the summed epipolar distance and the count of the
        inlier frames (both trusted, within ``gate_px``) and, ``with_appearance``, the pair
        cost: the truncated mean ``min(d, gate) / gate`` over the co-visible frames plus
        ``APPEARANCE_WEIGHT (1 - NCC) / 2`` averaged over the inlier frames (chance, NCC 0,
        where none has a patch)."""
        epi, frames, cost = {}, {}, {}
        for a, b in pairs:
            shape = (x[a].shape[1], x[b].shape[1])
            epi[a, b], frames[a, b] = np.zeros(shape), np.zeros(shape)
            trunc, co, app, app_n = (np.zeros(shape) for _ in range(4))
            sim = appearance(a, b) if with_appearance else None
            for span, d in pair_distances(cameras[a], cameras[b], x[a], vis[a], x[b], vis[b]):
                seen = np.isfinite(d)
                d = np.nan_to_num(d)
                inlier = seen & (d <= gate_px)
                epi[a, b] += np.where(inlier, d, 0.0).sum(axis=0)
                frames[a, b] += inlier.sum(axis=0)
                if sim is not None:
                    trunc += np.where(seen, np.minimum(d, gate_px) / gate_px, 0.0).sum(axis=0)
                    co += seen.sum(axis=0)
                    s = np.stack([sim(f) for f in span])
                    ok = inlier & np.isfinite(s)
                    app += np.where(ok, 0.5 * (1.0 - np.nan_to_num(s)), 0.0).sum(axis=0)
                    app_n += ok.sum(axis=0)
            if extra_cost is not None:
                epi[a, b] = epi[a, b] + extra_cost(a, b) * frames[a, b]
            if sim is not None:
                with np.errstate(invalid="ignore", divide="ignore"):
                    looks = np.where(app_n > 0, app / np.maximum(app_n, 1), 0.5)
                    cost[a, b] = np.where(co > 0, trunc / np.maximum(co, 1)
                                          + APPEARANCE_WEIGHT * looks, np.nan)
        return epi, frames, cost

    if appearance is None:
        return _match_epipolar(present, evidence, threshold_px,
                               MIN_FRAMES_EPIPOLAR if min_frames is None else min_frames)
    min_frames = MIN_FRAMES if min_frames is None else min_frames
    # The noise: pairs gated per frame at threshold_px and ranked by their mean epipolar
    # distance; a true pair's per-frame distance is about half-normal (sigma), its mean
    # sigma sqrt(2/pi), so the median mean of the pairs found gives sigma and the gate
    # becomes NOISE_Z sigma; repeated until the gate settles (a wider gate lets in drifted
    # frames and wrong pairs, which inflate the estimate).
    gate = threshold_px
    for _ in range(NOISE_PASSES):
        epi, frames, _ = evidence(gate, False)
        index = _assemble(present, epi, frames, lambda n: np.full(n.shape, gate), min_frames,
                          anchored=True)
        score, _ = _scores(index, epi, frames)
        if not (len(score) and np.isfinite(score).any()):
            return Matching(index, score, np.zeros(len(score), int))
        sigma = max(float(np.nanmedian(score)) / np.sqrt(2 / np.pi), MIN_SIGMA_PX)
        settled = min(NOISE_Z * sigma, threshold_px)
        if abs(settled - gate) <= 0.05 * gate:
            break
        gate = settled
    # Then with the gate at INLIER_Z sigma: a pair needs min_frames inlier frames with one
    # camera already holding the point, and its cost (`evidence`) at most MAX_COST.
    gate = min(INLIER_Z * sigma, threshold_px)
    epi, frames, cost = evidence(gate, True)
    # a point's cost for a track: the mean of its pairs' costs with the cameras that saw both
    seen = {k: np.isfinite(v).astype(float) for k, v in cost.items()}
    cost = {k: np.nan_to_num(v) for k, v in cost.items()}
    index = _assemble(present, cost, seen, lambda n: np.full(n.shape, MAX_COST), min_frames,
                      gate_counts=frames, anchored=True)
    score, count = _scores(index, epi, frames)
    return Matching(index, score, count.astype(int), float(gate),
                    _agreement(cameras, x, vis, index, gate))


def _match_epipolar(present, evidence, threshold_px, min_frames):
    """Without images: the mean epipolar distance over every co-visible frame (no per-frame
    gate: nothing else tells apart two tracks near one epipolar line, so the whole trajectory
    must agree), at most ``threshold_px``, then at most what the noise found allows."""
    epi, frames, _ = evidence(np.inf, False)
    index = _assemble(present, epi, frames, lambda n: np.full(n.shape, threshold_px),
                      min_frames)
    # Second pass with thresholds from the noise the first pass found: a true pair's
    # per-frame distance is about half-normal (sigma_e), so its mean over n frames is
    # sigma_e sqrt(2/pi) give or take sigma_e sqrt(1 - 2/pi) / sqrt(n).
    score, _ = _scores(index, epi, frames)
    if len(score) and np.isfinite(score).any():
        sigma = max(float(np.nanmedian(score)) / np.sqrt(2 / np.pi), 1e-6)

        def limit(n):
            spread = sigma * (np.sqrt(2 / np.pi)
                              + SPREAD_Z * np.sqrt(1 - 2 / np.pi) / np.sqrt(np.maximum(n, 1)))
            return np.minimum(spread, threshold_px)

        index = _assemble(present, epi, frames, limit, min_frames)
    score, count = _scores(index, epi, frames)
    return Matching(index, score, count.astype(int))


def _assemble(present, sums, counts, limit, min_frames, gate_counts=None, anchored=False):
    """Points as columns of ``index`` (C, G): camera by camera, tracks assigned to the points
    so far by the Hungarian method on ``cost - limit(frames)`` (cost = summed ``sums`` over
    summed ``counts`` of the cameras holding the point) where the cost is under its limit and
    the ``gate_counts`` (default ``counts``) reach ``min_frames``: summed over the cameras
    holding the point or, ``anchored``, of one of them alone (two weak pairs do not add up to
    a match). No match is forced: an unmatched track costs nothing. Anchored, a last sweep
    offers the tracks still alone to the points without their camera (a track whose anchor
    camera came after it)."""
    gate_counts = counts if gate_counts is None else gate_counts
    n_cam = len(present)
    start = np.flatnonzero(present[0])
    index = np.full((n_cam, len(start)), -1, dtype=int)
    index[0] = start

    def pair(table, a, c):
        return table[a, c] if a < c else table[c, a].T

    def assign(c, points, tracks):
        """Hungarian assignment of camera c's ``tracks`` to the columns ``points``; returns
        the tracks taken (bool)."""
        total = np.zeros((len(points), len(tracks)))
        count = np.zeros_like(total)
        gated = np.zeros_like(total)
        for a in range(n_cam):
            if a == c:
                continue
            held = index[a, points] >= 0
            rows = index[a, points[held]]
            total[held] += pair(sums, a, c)[rows][:, tracks]
            count[held] += pair(counts, a, c)[rows][:, tracks]
            n = pair(gate_counts, a, c)[rows][:, tracks]
            gated[held] = np.maximum(gated[held], n) if anchored else gated[held] + n
        with np.errstate(invalid="ignore", divide="ignore"):
            gain = total / count - limit(count)
        gain = np.where((gated >= min_frames) & (count > 0) & (gain < 0), gain, 0.0)
        taken = np.zeros(len(tracks), bool)
        if gain.size:
            rows, cols = linear_sum_assignment(gain)
            good = gain[rows, cols] < 0
            index[c, points[rows[good]]] = tracks[cols[good]]
            taken[cols[good]] = True
        return taken

    for c in range(1, n_cam):
        tracks = np.flatnonzero(present[c])
        taken = assign(c, np.arange(index.shape[1]), tracks)   # later cameras hold nothing
        new = np.full((n_cam, int((~taken).sum())), -1, dtype=int)
        new[c] = tracks[~taken]
        index = np.concatenate([index, new], axis=1)
    if anchored:
        for c in range(n_cam):
            alone = ((index >= 0).sum(axis=0) == 1) & (index[c] >= 0)
            open_ = np.flatnonzero((index[c] < 0) & ((index >= 0).sum(axis=0) >= 2))
            if alone.any() and len(open_):
                tracks = index[c, alone]
                taken = assign(c, open_, tracks)
                index[c, np.flatnonzero(alone)[taken]] = -1     # now held by their point
    return index[:, (index >= 0).sum(axis=0) >= 2]


def _agreement(cameras, x, vis, index, gate_px):
    """(C, F, G): camera c's track of point g trusted in frame f and within ``gate_px`` of
    another camera's track of g (see `Matching`)."""
    n_cam, n_frames = len(cameras), vis.shape[1]
    agree = np.zeros((n_cam, n_frames, index.shape[1]), bool)
    for a in range(n_cam):
        for b in range(a + 1, n_cam):
            both = np.flatnonzero((index[a] >= 0) & (index[b] >= 0))
            if not len(both):
                continue
            ia, ib = index[a, both], index[b, both]
            for span, d in pair_distances(cameras[a], cameras[b], x[a][:, ia], vis[a][:, ia],
                                          x[b][:, ib], vis[b][:, ib]):
                diag = np.diagonal(d, axis1=1, axis2=2)
                ok = np.isfinite(diag) & (np.nan_to_num(diag) <= gate_px)
                agree[a][span.start:span.stop, both] |= ok
                agree[b][span.start:span.stop, both] |= ok
    return agree


def _scores(index, sums, counts):
    total = np.zeros(index.shape[1])
    count = np.zeros(index.shape[1])
    for (a, b), s in sums.items():
        both = (index[a] >= 0) & (index[b] >= 0)
        total[both] += s[index[a, both], index[b, both]]
        count[both] += counts[a, b][index[a, both], index[b, both]]
    with np.errstate(invalid="ignore", divide="ignore"):
        return total / count, count


def reorder(uv, visible, index, agree=None):
    """Tracks ``(uv (C, F, G, 2), visible (C, F, G))`` in the matched order: column g of every
    camera is point g (NaN and False where the camera has no track of it, and with ``agree``,
    `Matching.agree`, where the track disagrees with the other cameras)."""
    uv = np.asarray(uv, dtype=float)
    visible = np.asarray(visible, dtype=bool)
    n_cam, n_frames = uv.shape[:2]
    out = np.full((n_cam, n_frames, index.shape[1], 2), np.nan)
    vis = np.zeros((n_cam, n_frames, index.shape[1]), bool)
    for c in range(n_cam):
        has = index[c] >= 0
        out[c][:, has] = uv[c][:, index[c, has]]
        vis[c][:, has] = visible[c][:, index[c, has]]
    if agree is not None:
        vis &= np.asarray(agree, dtype=bool)
    out[~vis] = np.nan
    return out, vis


def rectifying_rotation(cam_a, cam_b) -> np.ndarray:
    """``R_rect_world`` (3, 3) shared by both cameras of a pair: x along the baseline (a to
    b), z the mean of their optical axes made orthogonal to it. Seen through cameras at their
    own centres with this orientation, epipolar lines are the image rows and a surface facing
    the pair maps from one view to the other by a translation."""
    e1 = cam_b.center - cam_a.center
    e1 = e1 / np.linalg.norm(e1)
    e2 = np.cross(cam_a.R[2] + cam_b.R[2], e1)
    e2 = e2 / np.linalg.norm(e2)
    return np.stack([e1, e2, np.cross(e1, e2)])


def rectified_patches(cam, R_rect, image, uv, ok, *, half: int, focal_px: float):
    """Zero-mean unit-norm patches (P, (2 half + 1)^2) of ``image`` around the pixels ``uv``
    (P, 2), sampled (bilinear) on the grid of the rectified camera (``cam``'s centre,
    orientation ``R_rect``, focal length ``focal_px``); rows are NaN where ``ok`` is False,
    the patch leaves the image or is flat."""
    n_pix = (2 * half + 1) ** 2
    out = np.full((len(uv), n_pix), np.nan)
    ok = np.asarray(ok, bool) & np.isfinite(uv).all(axis=-1)
    if not ok.any():
        return out
    ray = np.concatenate([cam.normalized(uv[ok]), np.ones((int(ok.sum()), 1))], axis=1)
    r = ray @ cam.R @ R_rect.T                        # camera -> world -> rectified
    ahead = r[:, 2] > 0
    centre = r[:, :2] / np.where(ahead, r[:, 2], 1.0)[:, None]
    g = np.arange(-half, half + 1) / focal_px
    gy, gx = np.meshgrid(g, g, indexing="ij")
    grid = np.stack([centre[:, None, 0] + gx.ravel(), centre[:, None, 1] + gy.ravel(),
                     np.ones((len(centre), n_pix))], axis=-1)
    in_cam = grid @ R_rect @ cam.R.T                   # rectified -> world -> camera
    front = (in_cam[..., 2] > 0).all(axis=1)
    pix, _ = cv2.projectPoints(np.ascontiguousarray(in_cam.reshape(-1, 3)), np.zeros(3),
                               np.zeros(3), cam.matrix, cam.distortions)
    pix = pix.reshape(len(centre), n_pix, 2).astype(np.float32)
    img = np.asarray(image, dtype=np.float32)
    values = cv2.remap(img, pix[..., 0], pix[..., 1], cv2.INTER_LINEAR,
                       borderMode=cv2.BORDER_REPLICATE)
    h, w = img.shape[:2]
    inside = ((pix[..., 0] >= 0) & (pix[..., 0] <= w - 1) & (pix[..., 1] >= 0)
              & (pix[..., 1] <= h - 1)).all(axis=1)
    v = values - values.mean(axis=1, keepdims=True)
    norm = np.linalg.norm(v, axis=1, keepdims=True)
    good = (ahead & front & inside)[:, None] & (norm > 1e-6)
    out[ok] = np.where(good, v / np.maximum(norm, 1e-12), np.nan)
    return out


def rectified_ncc(cam_a, cam_b, images_a, images_b, uv_a, vis_a, uv_b, vis_b, *,
                  half: int = 7):
    """Appearance of every pair of tracks of two cameras: ``ncc(f) -> (Pa, Pb)``, the
    normalised cross-correlation of their patches in frame f after rectifying the pair
    (`rectifying_rotation`, `rectified_patches`; both at the pair's mean focal length, so the
    patches have the same scale and orientation), NaN where either patch is missing.

    ``images_a[f]`` grey images; ``uv_a`` (F, Pa, 2) pixels, ``vis_a`` (F, Pa).
    """
    R = rectifying_rotation(cam_a, cam_b)
    focal = float(np.mean([cam_a.matrix[0, 0], cam_a.matrix[1, 1], cam_b.matrix[0, 0],
                           cam_b.matrix[1, 1]]))

    def ncc(f):
        pa = rectified_patches(cam_a, R, images_a[f], uv_a[f], vis_a[f], half=half,
                               focal_px=focal)
        pb = rectified_patches(cam_b, R, images_b[f], uv_b[f], vis_b[f], half=half,
                               focal_px=focal)
        return pa @ pb.T                               # NaN rows/columns stay NaN

    return ncc


def patch_ncc_cost(images, uv, *, half: int = 7, frames=None, weight_px: float = 2.0):
    """An appearance cost for `match_tracks`: ``weight_px * (1 - mean NCC)`` of square patches
    (side 2 half + 1) around the tracks, over ``frames`` (default every 10th frame).

    ``images[c][f]`` are grey images; returns ``cost(a, b) -> (Pa, Pb)``. Patches are compared
    unwarped, so it helps only where the cameras see the surface from similar directions.
    """
    uv = np.asarray(uv, dtype=float)
    n_frames = uv.shape[1]
    frames = range(0, n_frames, 10) if frames is None else frames

    def patches(c, f):
        img = np.asarray(images[c][f], dtype=float)
        h, w = img.shape[:2]
        out = np.full((uv.shape[2], (2 * half + 1) ** 2), np.nan)
        for j, (u, v) in enumerate(uv[c, f]):
            if not np.isfinite(u):
                continue
            x, y = int(round(u)), int(round(v))
            if half <= x < w - half and half <= y < h - half:
                p = img[y - half:y + half + 1, x - half:x + half + 1].ravel()
                p = p - p.mean()
                n = np.linalg.norm(p)
                out[j] = p / n if n > 0 else np.nan
        return out

    def cost(a, b):
        total = np.zeros((uv.shape[2], uv.shape[2]))
        count = np.zeros_like(total)
        for f in frames:
            pa, pb = patches(a, f), patches(b, f)
            ncc = np.nan_to_num(pa) @ np.nan_to_num(pb).T
            ok = np.isfinite(pa[:, :1]) & np.isfinite(pb[:, :1]).T
            total += np.where(ok, ncc, 0)
            count += ok
        mean = np.where(count > 0, total / np.maximum(count, 1), 0.0)
        return weight_px * (1.0 - mean)

    return cost


def match_quality(index, order, visible, *, min_frames: int = 10):
    """Precision and recall of a matching against the truth, over pairs of tracks.

    ``order[c, j]`` is the true point of track j of camera c (-1 for a column that is no
    track; each camera may track a different subset of the points). Precision: the fraction of
    the matched pairs (two tracks put in one point, in any two cameras) that are the same
    point. Recall: the fraction of the true pairs (a point tracked by both cameras) seen by
    both in at least ``min_frames`` common frames (the evidence a matcher needs) that were
    matched.
    """
    order = np.asarray(order)
    n_cam = len(order)
    n_points = int(order.max()) + 1 if order.size else 0
    found = correct = truth = hit = 0
    for a in range(n_cam):
        for b in range(a + 1, n_cam):
            both = (index[a] >= 0) & (index[b] >= 0)
            found += int(both.sum())
            pa, pb = order[a][index[a, both]], order[b][index[b, both]]
            correct += int(np.sum((pa == pb) & (pa >= 0)))
            track_of_b = np.full(n_points + 1, -1)              # point -> track of b
            mine = np.flatnonzero(order[b] >= 0)
            track_of_b[order[b][mine]] = mine
            ta = np.flatnonzero(order[a] >= 0)
            partner = track_of_b[order[a][ta]]
            ta, partner = ta[partner >= 0], partner[partner >= 0]
            co = np.sum(visible[a][:, ta] & visible[b][:, partner], axis=0)
            true_a, true_b = ta[co >= min_frames], partner[co >= min_frames]
            truth += len(true_a)
            matched_b = np.full(order.shape[1], -1)
            matched_b[index[a, both]] = index[b, both]
            hit += int(np.sum(matched_b[true_a] == true_b))
    precision = correct / found if found else 1.0
    recall = hit / truth if truth else 1.0
    return precision, recall


__all__ = ["match_tracks", "Matching", "reorder", "pair_cost", "pair_distances", "patch_ncc_cost",
           "rectified_ncc", "rectified_patches", "rectifying_rotation", "match_quality"]
