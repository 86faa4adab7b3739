"""Automatic correspondence of tracked features between the cameras of a calibrated rig.

The cost of a pair of tracks is their symmetric epipolar distance averaged over the frames both
saw (at least ``min_frames``), optionally plus an appearance term (`patch_ncc_cost`). Camera by
camera, tracks are assigned to the points found so far by the Hungarian method and kept when the
cost is at most ``threshold_px``; points held by fewer than two cameras are left out. Reasoning:
docs/cameras.md.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from ..errors import SkelError
from .rig import essential
from .triangulate import check_tracks_for_rig

SPREAD_Z = 3.0  # standard errors above the typical cost that a true pair may reach


@dataclass(frozen=True)
class Matching:
    """Attributes
    ----------
    index : ndarray (C, G), int
        ``index[c, g]``: the track of camera c that is point g, or -1.
    score_px : ndarray (G,)
        The point's mean symmetric epipolar distance over its pairs of cameras and their
        co-visible frames, pixels (smaller is better).
    frames : ndarray (G,), int
        The number of co-visible (pair, frame) observations behind the score.
    """

    index: np.ndarray
    score_px: np.ndarray
    frames: np.ndarray


def pair_cost(cam_a, cam_b, x_a, vis_a, x_b, vis_b, *, chunk: int = 64):
    """Summed symmetric epipolar distance (Pa, Pb) and co-visible frame counts (Pa, Pb).

    ``x_a`` (F, Pa, 2), ``x_b`` (F, Pb, 2) are undistorted normalised coordinates; distances
    are scaled to pixels by each camera's mean focal length.
    """
    E = essential(cam_a, cam_b)
    f_a, f_b = np.mean(cam_a.matrix[[0, 1], [0, 1]]), np.mean(cam_b.matrix[[0, 1], [0, 1]])
    ha = np.concatenate([np.nan_to_num(x_a), np.ones(x_a.shape[:-1] + (1,))], axis=-1)
    hb = np.concatenate([np.nan_to_num(x_b), np.ones(x_b.shape[:-1] + (1,))], axis=-1)
    total = np.zeros((x_a.shape[1], x_b.shape[1]))
    count = np.zeros_like(total)
    for s in range(0, len(ha), chunk):
        la = ha[s:s + chunk] @ E.T            # epipolar lines in b of a's points
        lb = hb[s:s + chunk] @ E              # epipolar lines in a of b's points
        e = np.abs(np.einsum("fik,fjk->fij", la, hb[s:s + chunk]))
        na = np.linalg.norm(la[..., :2], axis=-1)[:, :, None]
        nb = np.linalg.norm(lb[..., :2], axis=-1)[:, None, :]
        d = 0.5 * e * (f_b / np.maximum(na, 1e-12) + f_a / np.maximum(nb, 1e-12))
        both = vis_a[s:s + chunk, :, None] & vis_b[s:s + chunk, None, :]
        total += np.where(both, d, 0.0).sum(axis=0)
        count += both.sum(axis=0)
    return total, count


def match_tracks(cameras, uv, visible=None, *, threshold_px: float = 3.0,
                 min_frames: int = 20, extra_cost=None) -> Matching:
    """Correspond the tracks of every camera (see the module notes).

    Parameters
    ----------
    cameras : sequence of Camera
    uv : ndarray (C, F, P, 2)
        Pixels; each camera's tracks in its own order (track j of camera a and track j of
        camera b need not be the same point).
    visible : ndarray (C, F, P), bool, optional
    threshold_px : float
        Largest mean symmetric epipolar distance of an accepted match.
    min_frames : int
        Fewest co-visible frames that count as evidence for a pair.
    extra_cost : callable, optional
        ``extra_cost(a, b) -> (Pa, Pb)`` pixels-equivalent cost added to the epipolar one (for
        example `patch_ncc_cost`).

    Returns
    -------
    Matching
    """
    uv, vis = check_tracks_for_rig(cameras, uv, visible)
    if threshold_px <= 0 or min_frames < 1:
        raise SkelError(f"expected threshold_px > 0 and min_frames >= 1, got {threshold_px} "
                        f"and {min_frames}", field="threshold_px")
    n_cam = len(cameras)
    x = [cam.normalized(uv[c]) for c, cam in enumerate(cameras)]
    present = vis.any(axis=1)                         # (C, P): tracks that exist
    sums, counts = {}, {}
    for a in range(n_cam):
        for b in range(a + 1, n_cam):
            sums[a, b], counts[a, b] = pair_cost(cameras[a], cameras[b], x[a], vis[a], x[b],
                                                 vis[b])
            if extra_cost is not None:
                sums[a, b] = sums[a, b] + extra_cost(a, b) * counts[a, b]

    index = _assemble(present, sums, counts, lambda n: np.full(n.shape, threshold_px),
                      min_frames)
    # Second pass with thresholds from the noise the first pass found: a true pair's
    # per-frame distance is about half-normal (sigma_e), so its mean over n frames is
    # sigma_e sqrt(2/pi) give or take sigma_e sqrt(1 - 2/pi) / sqrt(n).
    score, _ = _scores(index, sums, counts)
    if len(score) and np.isfinite(score).any():
        sigma = max(float(np.nanmedian(score)) / np.sqrt(2 / np.pi), 1e-6)

        def limit(n):
            spread = sigma * (np.sqrt(2 / np.pi)
                              + SPREAD_Z * np.sqrt(1 - 2 / np.pi) / np.sqrt(np.maximum(n, 1)))
            return np.minimum(spread, threshold_px)

        index = _assemble(present, sums, counts, limit, min_frames)
    score, count = _scores(index, sums, counts)
    return Matching(index, score, count.astype(int))


def _assemble(present, sums, counts, limit, min_frames):
    """Points as columns of ``index`` (C, G): camera by camera, tracks assigned to the points
    so far by the Hungarian method on ``cost - limit(frames)`` where the cost is under its
    limit (so no match is forced: an unmatched track costs nothing)."""
    n_cam = len(present)
    start = np.flatnonzero(present[0])
    index = np.full((n_cam, len(start)), -1, dtype=int)
    index[0] = start
    for c in range(1, n_cam):
        tracks = np.flatnonzero(present[c])
        total = np.zeros((index.shape[1], len(tracks)))
        count = np.zeros_like(total)
        for a in range(c):
            held = index[a] >= 0
            total[held] += sums[a, c][index[a, held]][:, tracks]
            count[held] += counts[a, c][index[a, held]][:, tracks]
        with np.errstate(invalid="ignore", divide="ignore"):
            gain = total / count - limit(count)
        gain = np.where((count >= min_frames) & (gain < 0), gain, 0.0)
        taken = np.zeros(len(tracks), bool)
        if gain.size:
            rows, cols = linear_sum_assignment(gain)
            good = gain[rows, cols] < 0
            index[c, rows[good]] = tracks[cols[good]]
            taken[cols[good]] = True
        new = np.full((n_cam, int((~taken).sum())), -1, dtype=int)
        new[c] = tracks[~taken]
        index = np.concatenate([index, new], axis=1)
    return index[:, (index >= 0).sum(axis=0) >= 2]


def _scores(index, sums, counts):
    total = np.zeros(index.shape[1])
    count = np.zeros(index.shape[1])
    for (a, b), s in sums.items():
        both = (index[a] >= 0) & (index[b] >= 0)
        total[both] += s[index[a, both], index[b, both]]
        count[both] += counts[a, b][index[a, both], index[b, both]]
    with np.errstate(invalid="ignore", divide="ignore"):
        return total / count, count


def reorder(uv, visible, index):
    """Tracks ``(uv (C, F, G, 2), visible (C, F, G))`` in the matched order: column g of every
    camera is point g (NaN and False where the camera has no track of it)."""
    uv = np.asarray(uv, dtype=float)
    visible = np.asarray(visible, dtype=bool)
    n_cam, n_frames = uv.shape[:2]
    out = np.full((n_cam, n_frames, index.shape[1], 2), np.nan)
    vis = np.zeros((n_cam, n_frames, index.shape[1]), bool)
    for c in range(n_cam):
        has = index[c] >= 0
        out[c][:, has] = uv[c][:, index[c, has]]
        vis[c][:, has] = visible[c][:, index[c, has]]
    out[~vis] = np.nan
    return out, vis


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


__all__ = ["match_tracks", "Matching", "reorder", "pair_cost", "patch_ncc_cost", "match_quality"]
