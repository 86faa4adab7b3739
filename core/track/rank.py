"""Rank-constrained multi-frame flow (Irani 1999; Torresani, Yang, Alexander & Bregler 2001;
paper section 3.2).

The tracks of a non-rigid object seen by scaled orthographic cameras span a space of low rank r:
``W[:, p] = Q b_p`` with Q (2CF x r) shared by all features. Q comes from the reliable tracks
(`low_rank_fill`, the rank given or chosen by held-out prediction, `choose_rank`); every other
feature's coefficients b_p are fitted by Gauss-Newton on the brightness constancy of its patch
over all frames, coarse to fine, with an affine warp that the low-rank model itself gives; then
Q and the b_p alternate. The output keeps the reliable features' own tracks where they have
them, the model ``Q_cf b_p`` elsewhere. Positions are pixels, pixel centres at integers;
pyramid level l has coordinates x / 2^l. The steps and the cost: docs/track.md.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..errors import SkelError
from ..geometry import low_rank_fill
from .lk import inside

# Weight of the smoothness in time of the motion factor Q (`skel.geometry.low_rank_fill`'s
# ``smooth``): an RMS acceleration of the tracks of 1 px / frame^2 costs as much as a 1 px error
# of one reliable entry. Smooth motion accelerates far less, so where a frame's reliable
# entries determine Q this changes little; where they do not (fewer than r reliable features
# seen) it fills Q from the neighbouring frames. docs/track.md.
MOTION_SMOOTH = 1.0
# A patch that the model shows at less than this of its first area is not counted seen by its
# correlation alone: the surface has turned more than about 75 degrees from its first view
# (within about 15 degrees of edge-on), or has turned
# away (a negative area: the warp is a reflection), and a squashed patch correlates with
# whatever texture it is dragged over. On bench/bench_track.py's scenes it halves the entries
# reported seen that were hidden (the shoe: 12.9 to 5.6 %) for 1.5 % of the seen ones.
MIN_AREA = 0.25


def _chains(C: int, F: int) -> np.ndarray:
    """The rows of the (2 C F)-row track matrix in time order: (camera, frame, x / y)."""
    return np.arange(2 * C * F).reshape(C, F, 2)


@dataclass(frozen=True)
class RankResult:
    """Rank-constrained tracks.

    Attributes
    ----------
    uv : ndarray of shape (C, F, P, 2)
        Positions in every frame: tracked where seen, ``Q_cf b_p`` elsewhere.
    observed : ndarray of bool, shape (C, F, P)
        The feature was seen there (tracked, or its patch matched).
    Q : ndarray of shape (C, F, 2, r)
        The motion factor.
    B : ndarray of shape (P, r)
        The coefficients of every feature.
    history : tuple of (str, float)
        After each step, its name and the median correlation of the free features' patches.
    """

    uv: np.ndarray
    observed: np.ndarray
    Q: np.ndarray
    B: np.ndarray
    history: tuple = ()


def choose_rank(tracks: np.ndarray, known: np.ndarray, *, ranks=None, runs: float = 0.1,
                seed: int = 0, patience: int | None = 3, rise: float = 1.5,
                motion_smooth: float = 0.0):
    """The rank that best predicts hidden stretches of the reliable tracks.

    In each track a contiguous run of ``runs`` of the frames where it is known (never the first
    frame) is hidden; each candidate rank is fitted to the rest (`low_rank_fill`) and scored by
    the RMS error (px) of its prediction of the hidden entries. The fill of a lost feature is an
    extrapolation of this kind, and a rank above what the tracks support overfits it.

    Parameters
    ----------
    tracks : ndarray of shape (C, F, N, 2)
        The reliable tracks (any value where not ``known``).
    known : ndarray of bool, shape (C, F, N)
    ranks : iterable of int, optional
        Candidates; by default 2 to min(N - 1, 16).
    runs : float
        Fraction of each track's known frames hidden.
    seed : int
    patience : int or None
        The candidates are tried in increasing order, and the sweep stops once this many in a
        row predict worse than ``rise`` times the best error so far (a rank above what the
        tracks support only overfits more); None tries every candidate.
    rise : float
    motion_smooth : float
        `MOTION_SMOOTH`'s weight for these fits; 0 (the default) fits every frame's row of Q
        alone. The prior makes the held-out fits of high ranks well posed (the face of
        `bench/bench_track.py`: 64-1000 px at every rank alone, 0.5 px at rank 12 with 1.0), and so
        it picks ranks (11-12) at which `rank_flow` itself is less accurate than at the low ranks
        chosen without it (docs/track.md).

    Returns
    -------
    best : int
    errors : dict
        Rank -> held-out RMS error, px, of the candidates tried.
    """
    C, F, N = known.shape
    rng = np.random.default_rng(seed)
    hidden = np.zeros_like(known)
    for c in range(C):
        for n in range(N):
            frames = np.flatnonzero(known[c, 1:, n]) + 1
            length = int(round(runs * len(frames)))
            if length < 1 or len(frames) - length < 2:
                continue
            start = int(rng.integers(0, len(frames) - length + 1))
            hidden[c, frames[start:start + length], n] = True
    W = np.swapaxes(np.where(known[..., None], tracks, 0.0), 2, 3).reshape(2 * C * F, N)
    train = np.repeat((known & ~hidden)[:, :, None], 2, axis=2).reshape(2 * C * F, N)
    test = np.repeat(hidden[:, :, None], 2, axis=2).reshape(2 * C * F, N)
    ranks = range(2, min(N - 1, 16) + 1) if ranks is None else ranks
    errors = {}
    worse = 0
    for r in sorted(int(r) for r in ranks):
        if r > min(W.shape):
            continue
        Q, B = low_rank_fill(W, train, r, chains=_chains(C, F), smooth=motion_smooth)
        errors[r] = float(np.sqrt(2 * np.mean(((Q @ B - W)[test]) ** 2))) if test.any() \
            else float("nan")
        best = min(np.nan_to_num(e, nan=np.inf) for e in errors.values())
        worse = worse + 1 if errors[r] > rise * best else 0
        if patience is not None and worse >= patience:
            break
    if not errors:
        raise SkelError(f"no candidate rank fits {N} reliable features", field="rank")
    best = min(errors, key=lambda r: (np.nan_to_num(errors[r], nan=np.inf), r))
    return best, errors


def local_fit(x_ref: np.ndarray, b_ref: np.ndarray, x: np.ndarray, *, neighbours: int = 6,
              exclude_self: bool = False):
    """Weighted linear fits ``b(x') ~ b + G (x' - x)`` of the coefficients about each point.

    Parameters
    ----------
    x_ref : ndarray of shape (N, 2)
        Positions (first frame of camera 0) of the features whose coefficients are known.
    b_ref : ndarray of shape (N, r)
    x : ndarray of shape (P, 2)
        Where to fit.
    neighbours : int
        The Gaussian weights have the distance to this nearest known feature as sigma.
    exclude_self : bool
        ``x`` is ``x_ref``: leave each point out of its own fit (a prediction from the others).

    Returns
    -------
    b : ndarray of shape (P, r)
    G : ndarray of shape (P, r, 2)
    """
    d = x_ref[None] - x[:, None]                                            # (P, N, 2)
    dist = np.linalg.norm(d, axis=-1)
    k = min(neighbours, len(x_ref) - 1)
    sigma = np.maximum(np.partition(dist, k, axis=1)[:, k], 1.0)
    w = np.exp(-0.5 * (dist / sigma[:, None]) ** 2)
    if exclude_self:
        np.fill_diagonal(w, 0.0)
    # the weighted normal equations of [1, dx, dy] as sums of weighted products (P, 3, 3) and
    # matrix products with the coefficients (a three-operand einsum is far slower)
    wx, wy = w * d[..., 0], w * d[..., 1]
    s0, sx, sy = w.sum(1), wx.sum(1), wy.sum(1)
    sxx, sxy, syy = (wx * d[..., 0]).sum(1), (wx * d[..., 1]).sum(1), (wy * d[..., 1]).sum(1)
    N = np.stack([np.stack([s0, sx, sy], -1), np.stack([sx, sxx, sxy], -1),
                  np.stack([sy, sxy, syy], -1)], -2)
    N += np.diag([0.0, 1e-3, 1e-3]) * (N[:, :1, :1] * sigma[:, None, None] ** 2)
    rhs = np.stack([w @ b_ref, wx @ b_ref, wy @ b_ref], axis=1)                # (P, 3, r)
    c = np.linalg.solve(N, rhs)                                              # (P, 3, r)
    return c[:, 0], np.swapaxes(c[:, 1:], 1, 2)


def _pyramid(frames: np.ndarray, levels: int) -> list:
    """Images (C, F, h, w) of every level, finest first (cv2.pyrDown into preallocated
    arrays: no copies)."""
    pyr = [frames]
    for _ in range(1, levels):
        prev = pyr[-1]
        C, F, h, w = prev.shape
        level = np.empty((C, F, (h + 1) // 2, (w + 1) // 2), prev.dtype)
        for c in range(C):
            for f in range(F):
                cv2.pyrDown(prev[c, f], dst=level[c, f])
        pyr.append(level)
    return pyr


def _samples(images, x, A, half):
    """Samples (C, F, P, n) of images (C, F, h, w) at x (C, F, P, 2) + A (C, F, P, 2, 2) @ d
    for the offsets d of a (2 half + 1)^2 patch (x fastest, as `skel.track.lk.patch_grid`)."""
    C, F, P = x.shape[:3]
    # x + A @ d, the grid being separable: a term per row of the patch plus one per column
    # (a broadcast matmul of 2 x 2 matrices is slow; `_terms` passes a few frames at a time,
    # so that these arrays stay in the cache)
    o = np.arange(-half, half + 1, dtype=float)
    side = len(o)
    cx = np.empty((C, F, P, side, side), np.float32)
    cy = np.empty_like(cx)
    for out, i in ((cx, 0), (cy, 1)):
        rows = (x[..., i, None] + A[..., i, 1, None] * o).astype(np.float32)     # (C, F, P, side)
        np.add(rows[..., :, None], (A[..., i, 0, None] * o).astype(np.float32)[..., None, :],
               out=out)
    cx, cy = cx.reshape(C, F, P, -1), cy.reshape(C, F, P, -1)
    out = np.empty((C, F, P, side * side), np.float32)
    for c in range(C):
        for f in range(F):
            out[c, f] = cv2.remap(images[c, f], cx[c, f], cy[c, f], cv2.INTER_LINEAR,
                                  borderMode=cv2.BORDER_REPLICATE)
    return out


def _det2(M):
    """Determinants of a stack of 2 x 2 matrices (..., 2, 2), written out."""
    return M[..., 0, 0] * M[..., 1, 1] - M[..., 0, 1] * M[..., 1, 0]


def _inv2(M, det):
    """The entries (i00, i01, i10, i11) of the inverses of 2 x 2 matrices of determinant det."""
    return M[..., 1, 1] / det, -M[..., 0, 1] / det, -M[..., 1, 0] / det, M[..., 0, 0] / det


def _terms(images, x, A, template, half, *, chunk: int = 16, corr_only: bool = False):
    """Per (c, f, p): the 2 x 2 Gauss-Newton matrix H and gradient e of the brightness cost in
    the displacement (level pixels), with gain and offset eliminated, and the correlation of
    the warped patch with the template (``corr_only``: the correlation alone, a 1-tuple).
    ``chunk`` frames at a time, so that the intermediate arrays stay in the cache."""
    parts = [_chunk_terms(images[:, f:f + chunk], x[:, f:f + chunk], A[:, f:f + chunk],
                          template, half, corr_only) for f in range(0, x.shape[1], chunk)]
    return tuple(np.concatenate(part, axis=1) for part in zip(*parts))


def _chunk_terms(images, x, A, template, half, corr_only=False):
    """`_terms` of some frames."""
    side = 2 * half + 3
    S = _samples(images, x, A, half + 1).reshape(x.shape[:3] + (side, side))
    inner = (..., slice(1, -1), slice(1, -1))
    # the patch and its central differences, each less its mean (the offset), as (side - 2)^2
    # views of S; every sum below is one einsum over a patch (float32, of centred values)
    Ic, gdx, gdy = S[inner], 0.5 * (S[..., 1:-1, 2:] - S[..., 1:-1, :-2]), \
        0.5 * (S[..., 2:, 1:-1] - S[..., :-2, 1:-1])
    n = (side - 2) ** 2
    C, P = template.shape[:2]
    T = template.reshape(C, 1, P, side - 2, side - 2)
    Tc = T - T.mean(axis=(-2, -1), keepdims=True)

    def dot(u, v):
        return np.einsum("...ij,...ij->...", u, v).astype(float)

    if corr_only:   # the same sums as below
        Ic = Ic - (np.einsum("...ij->...", Ic) / n)[..., None, None]
        return (dot(Ic, Tc) / np.sqrt(np.maximum(dot(Ic, Ic), 1e-6)
                                      * np.maximum(dot(Tc, Tc), 1e-6)),)
    Ic, gdx, gdy = (v - (np.einsum("...ij->...", v) / n)[..., None, None] for v in (Ic, gdx, gdy))
    icic = np.maximum(dot(Ic, Ic), 1e-6)
    ictc = dot(Ic, Tc)
    alpha = ictc / icic
    # the gradients g with the gain and offset directions [I - mean, 1] projected out,
    # g' = g_c - (g.Ic / Ic.Ic) Ic: M = g'.g', and against the residual r = alpha Ic - Tc
    # (orthogonal to Ic) g'.r = alpha g.Ic - g.Tc
    gix, giy = dot(gdx, Ic), dot(gdy, Ic)
    mxx = dot(gdx, gdx) - gix * gix / icic
    mxy = dot(gdx, gdy) - gix * giy / icic
    myy = dot(gdy, gdy) - giy * giy / icic
    mx, my = alpha * gix - dot(gdx, Tc), alpha * giy - dot(gdy, Tc)
    # image gradient from the patch's: grad_d I(x + A d) = A^T grad_x I, so the displacement
    # Jacobian is alpha A^-T (projected patch gradients): H = alpha^2 A^-T M A^-1 and
    # e = alpha A^-T m, written out for 2 x 2 matrices (a broadcast matmul of them is slow)
    i00, i01, i10, i11 = _inv2(A, _det2(A))
    u0, u1 = mxx * i00 + mxy * i10, mxy * i00 + myy * i10          # M A^-1, first column
    v0, v1 = mxx * i01 + mxy * i11, mxy * i01 + myy * i11          # second column
    a2 = alpha * alpha
    H = np.empty(alpha.shape + (2, 2))
    H[..., 0, 0] = a2 * (i00 * u0 + i10 * u1)
    H[..., 0, 1] = H[..., 1, 0] = a2 * (i00 * v0 + i10 * v1)
    H[..., 1, 1] = a2 * (i01 * v0 + i11 * v1)
    e = np.empty(alpha.shape + (2,))
    e[..., 0] = alpha * (i00 * mx + i10 * my)
    e[..., 1] = alpha * (i01 * mx + i11 * my)
    corr = ictc / np.sqrt(icic * np.maximum(dot(Tc, Tc), 1e-6))
    return H, e, corr


def _warps(Q, G, *, areas: bool = False):
    """A_cfp = J_cf J_c0^-1 with J_cf = Q_cf G_p; identity where J_c0 or A is degenerate.
    With ``areas``, also det A (the patch's area against its first), 0 where degenerate: a
    patch the model cannot place, squashed to a line or blown up tenfold, shows no area."""
    J = np.einsum("cfir,prj->cfpij", Q, G)                                     # (C, F, P, 2, 2)
    J0 = J[:, :1]
    det0 = _det2(J0)
    good = np.abs(det0) > 1e-3
    # A = J J0^-1, written out for 2 x 2 matrices (a broadcast matmul of them is slow)
    inverse = _inv2(J0, np.where(good, det0, 1.0))
    i00, i01, i10, i11 = (np.where(good, v, eye) for v, eye in zip(inverse, (1.0, 0.0, 0.0, 1.0)))
    A = np.empty_like(J)
    for i in range(2):
        A[..., i, 0] = J[..., i, 0] * i00 + J[..., i, 1] * i10
        A[..., i, 1] = J[..., i, 0] * i01 + J[..., i, 1] * i11
    # a patch squashed to a line or blown up tenfold is a failed fit of G: no warp
    det = _det2(A)
    good = good & (np.abs(det) > 0.01) & (np.abs(det) < 100)
    A = np.where(good[..., None, None], A, np.eye(2))
    return (A, np.where(good, det, 0.0)) if areas else A


def _b_step(Q, B, H, e, wgt, s, rho, tracks, known, prior, smooth):
    """Gauss-Newton step on every feature's coefficients: brightness at level l (pixels / s),
    the reliable positions where ``known`` (weight ``rho``), and in every frame the distance of
    the trajectory from ``prior`` (the neighbours' fit; weight ``smooth * rho``)."""
    C, F, P = wgt.shape
    r = Q.shape[-1]
    Qs = (Q / s).reshape(C * F, 2, r)
    QQ = (Qs[:, :, None, :, None] * Qs[:, None, :, None, :]).reshape(C * F * 4, r * r)
    wH = (wgt[..., None, None] * H).reshape(C * F, P, 4)
    Hb = np.swapaxes(wH, 0, 1).reshape(P, -1) @ QQ
    we = (wgt[..., None] * e).reshape(C * F, P, 2)
    gb = np.swapaxes(we, 0, 1).reshape(P, -1) @ Qs.reshape(-1, r)
    kn = known.reshape(C * F, P).astype(float)
    QtQ = (np.swapaxes(Qs, 1, 2) @ Qs).reshape(C * F, r * r)
    Hb += rho * kn.T @ QtQ
    resid = np.swapaxes(Qs @ B.T, 1, 2) - tracks.reshape(C * F, P, 2) / s       # (CF, P, 2)
    resid *= kn[..., None]
    gb += rho * np.swapaxes(resid, 0, 1).reshape(P, -1) @ Qs.reshape(-1, r)
    QtQ_all = QtQ.sum(axis=0).reshape(r, r)
    Hb += smooth * rho * QtQ_all.ravel()[None]
    gb += smooth * rho * (B - prior) @ QtQ_all
    Hb = Hb.reshape(P, r, r)
    Hb += (1e-4 * np.trace(Hb, axis1=1, axis2=2) / r + 1e-9)[:, None, None] * np.eye(r)
    return B - np.linalg.solve(Hb, gb[..., None])[..., 0]


def _q_step(Q, B, H, e, wgt, s, rho, tracks, known):
    """Gauss-Newton step on every frame's Q_cf (2 x r): brightness and reliable positions."""
    C, F, P = wgt.shape
    r = Q.shape[-1]
    Bs = B / s
    bb = (Bs[:, :, None] * Bs[:, None, :]).reshape(P, r * r)
    wH = (wgt[..., None, None] * H).reshape(C, F, P, 4)
    N = (np.swapaxes(wH, -1, -2) @ bb).reshape(C, F, 2, 2, r, r)
    N += rho * np.eye(2)[:, :, None, None] * (known.astype(float) @ bb).reshape(C, F, 1, 1, r, r)
    N = np.swapaxes(N, 3, 4).reshape(C, F, 2 * r, 2 * r)
    g = np.swapaxes(wgt[..., None] * e, -1, -2) @ Bs                            # (C, F, 2, r)
    resid = (np.swapaxes(Q @ B.T, -1, -2) - tracks) * known[..., None] / s     # (C, F, P, 2)
    g += rho * np.swapaxes(resid, -1, -2) @ Bs
    N += (1e-4 * np.trace(N, axis1=-2, axis2=-1) / (2 * r) + 1e-12)[..., None, None] \
        * np.eye(2 * r)
    step = np.linalg.solve(N, g.reshape(C, F, 2 * r, 1))[..., 0].reshape(C, F, 2, r)
    return Q - step


def rank_flow(frames, x0, tracks, known, free, *, rank: int, window: int = 11,
              levels: int = 3, iterations: int = 3, alternations: int = 2,
              min_ncc: float = 0.7, smooth: float = 0.05, outlier_px: float = 1.0,
              motion_smooth: float = MOTION_SMOOTH, min_area: float = MIN_AREA,
              progress=None) -> RankResult:
    """Rank-constrained tracks of all features (docs/track.md).

    Parameters
    ----------
    frames : ndarray of uint8, shape (C, F, H, W)
        Grey frames of C cameras, the same F instants.
    x0 : ndarray of shape (C, P, 2)
        Every feature's position in the first frame of each camera, pixels.
    tracks : ndarray of shape (C, F, P, 2)
        Positions of the reliable features where ``known`` (others ignored).
    known : ndarray of bool, shape (C, F, P)
        Which entries of ``tracks`` hold (only the reliable features' count).
    free : ndarray of bool, shape (P,)
        The features with no track of their own (edge features); the others are reliable.
    rank : int
        The rank r of the trajectory space (3K + 1 for K basis shapes; the paper: 9).
    window : int
        Patch side, pixels (odd), at every pyramid level.
    levels : int
        Pyramid levels, coarse to fine.
    iterations : int
        Gauss-Newton steps on b per pyramid level (Q fixed, from the reliable tracks). On the
        500-frame shoe of `bench/bench_track.py`, 3 are as accurate as 6 (within 0.01 px) and 2
        are not (0.09 px worse on the reliable features).
    alternations : int
        Then, at the finest level, rounds of a step on Q and a step on b.
    min_ncc : float
        Least patch correlation for a frame to count at the finest level (coarser levels
        accept 0.25 less per level).
    smooth : float
        Weight, per frame and relative to one well-matched patch, of the trajectory's distance
        from the one its neighbours predict (`local_fit`): it decides the directions of b that
        the frames where a feature shows leave open (a mode of deformation that is idle
        while the feature is seen).
    outlier_px : float
        A reliable track's entry farther than this (or than 4 robust standard deviations of
        all entries, if more) from the rank-r fit of the reliable tracks is taken for drift and
        dropped (refitting until none is, at most four fits; a refit whose median distance is
        larger than the fit before it has failed, and the fit before it is kept).
    motion_smooth : float
        Weight of the smoothness in time of Q in its fit to the reliable tracks (`MOTION_SMOOTH`;
        0: every frame alone).
    min_area : float
        Least area, against its first, of the patch the model predicts (`model_warps`) for an
        entry without a track of its own to count as seen (`MIN_AREA`).
    progress : callable, optional
        ``progress(done, total)`` after each round.

    Returns
    -------
    RankResult
    """
    frames = np.asarray(frames)
    C, F = frames.shape[:2]
    x0 = np.asarray(x0, float)
    P = x0.shape[1]
    free = np.asarray(free, bool)
    rel = ~free
    if isinstance(rank, bool) or not isinstance(rank, (int, np.integer)) or rank < 1:
        raise SkelError(f"expected a positive integer, got {rank!r}", field="rank")
    if rel.sum() < rank:
        raise SkelError(f"expected at least r = {rank} reliable features to estimate Q, got "
                        f"{int(rel.sum())}", field="rank")
    if 2 * C * F < rank:
        raise SkelError(f"expected at least r / 2 = {rank / 2:g} frames, got {C * F}",
                        field="rank")
    half = window // 2
    known = np.asarray(known, bool) & rel[None, None]
    tracks = np.where(known[..., None], tracks, 0.0)

    # Q from the reliable tracks; entries far from the rank-r model are drift: dropped
    Wr = np.swapaxes(tracks[:, :, rel], 2, 3).reshape(2 * C * F, -1)
    previous = None
    for _ in range(4):
        mask = np.repeat(known[:, :, None, rel], 2, axis=2).reshape(2 * C * F, -1)
        Qm, Br = low_rank_fill(Wr, mask, rank, chains=_chains(C, F), smooth=motion_smooth)
        resid = np.linalg.norm(np.swapaxes((Qm @ Br).reshape(C, F, 2, -1), 2, 3)
                               - tracks[:, :, rel], axis=-1)
        median = float(np.median(resid[known[:, :, rel]]))
        if previous is not None and median > previous[0]:
            # dropping the drift made the refit worse (a failed fit of the rest: alternating
            # least squares on too few entries of some frame): keep the fit before
            Qm, Br = previous[1:]
            break
        previous = (median, Qm, Br)
        limit = max(outlier_px, 4.0 * 1.4826 * median)
        drift = known[:, :, rel] & (resid > limit)
        drift[:, 0] = False  # the given first positions are not tracked, hence never drift
        if not drift.any():
            break
        sub = known[:, :, rel]
        sub[drift] = False
        known[:, :, rel] = sub
    Q = Qm.reshape(C, F, 2, rank)
    # every feature's first position is given: it pins the feature along its edge (the
    # trajectory of a neighbour on the same 1D texture is as bright, and of rank r too)
    pinned = known.copy()
    pinned[:, 0] = True
    pinned_tracks = tracks.copy()
    pinned_tracks[:, 0] = x0
    B = np.zeros((P, rank))
    B[rel] = Br.T
    # b of the free features from their reliable neighbours, the first frame exact
    ref = x0[0]
    B[free], _ = local_fit(ref[rel], B[rel], ref[free])
    Q00 = Q[0, 0]
    B[free] += (np.linalg.pinv(Q00) @ (ref[free] - B[free] @ Q00.T).T).T

    # the directions of b that a feature's own frames leave open follow its neighbours: a few
    # rounds of the position and prior terms alone (no brightness yet)
    zeros_w = np.zeros((C, F, P))
    zeros_H, zeros_e = np.zeros((C, F, P, 2, 2)), np.zeros((C, F, P, 2))
    for _ in range(5):
        prior, _ = local_fit(ref, B, ref, exclude_self=True)
        B = _b_step(Q, B, zeros_H, zeros_e, zeros_w, 1.0, 1.0, pinned_tracks, pinned, prior,
                    smooth)

    pyr = _pyramid(frames, levels)
    eye = np.broadcast_to(np.eye(2), (C, 1, P, 2, 2))
    templates = [_samples(pyr[level][:, :1], x0[:, None] / 2.0 ** level, eye,
                          half)[:, 0] for level in range(levels)]

    def terms(level, threshold, corr_only=False):
        s = 2.0 ** level
        images = pyr[level]
        _, G = local_fit(ref, B, ref)
        x = np.swapaxes(Q @ B.T, -1, -2) / s
        if corr_only:   # the final positions' correlations only
            return _terms(images, x, _warps(Q, G), templates[level], half, corr_only=True)[0]
        H, e, corr = _terms(images, x, _warps(Q, G), templates[level], half)
        h, w = images.shape[2:]
        return H, e, corr, inside(x, w, h, half) & (corr >= threshold)

    history = []
    total, done = levels * iterations + 2 * alternations, 0

    def b_round(level):
        threshold = min_ncc - 0.25 * level
        H, e, corr, ok = terms(level, threshold)
        # a reliable position counts like one well-matched patch
        rho = float(np.median(np.trace(H, axis1=-2, axis2=-1)[ok]) / 2) if ok.any() else 1.0
        prior, _ = local_fit(ref, B, ref, exclude_self=True)
        history.append((f"b, level {level}", float(np.median(corr[:, :, free]))))
        return _b_step(Q, B, H, e, ok.astype(float), 2.0 ** level, rho, pinned_tracks, pinned,
                       prior, smooth), rho

    # b coarse to fine with Q from the reliable tracks, then Q and b in turn at the finest level
    for level in range(levels - 1, -1, -1):
        for _ in range(iterations):
            B, rho = b_round(level)
            done += 1
            if progress is not None:
                progress(done, total)
    for _ in range(alternations):
        H, e, corr, ok = terms(0, min_ncc)
        Q = _q_step(Q, B, H, e, ok.astype(float), 1.0, rho, pinned_tracks, pinned)
        history.append(("Q", float(np.median(corr[:, :, free]))))
        B, rho = b_round(0)
        done += 2
        if progress is not None:
            progress(done, total)

    corr = terms(0, min_ncc, corr_only=True)
    history.append(("final", float(np.median(corr[:, :, free]))))
    uv = np.swapaxes(Q @ B.T, -1, -2)
    h, w = frames.shape[2:]
    _, G = local_fit(ref, B, ref)
    _, area = _warps(Q, G, areas=True)
    observed = (known | ((corr >= min_ncc) & (area > min_area))) & inside(uv, w, h)
    uv[known] = tracks[known]  # the reliable features' own tracks where they have them
    return RankResult(uv=uv, observed=observed, Q=Q, B=B, history=tuple(history))


def model_warps(result: RankResult, ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each feature's affine patch warp from its first-frame patch that the rank model gives,
    (C, F, P, 2, 2): ``J_cf J_c0^-1`` with ``J_cf = Q_cf G_p`` and G_p the gradient of the
    coefficients about the feature (`local_fit` at ``ref``, the features' first positions in
    camera 0), the identity where that is degenerate; and its determinant (C, F, P), the
    patch's area against its first: near 0 the surface is seen edge-on, below 0 it has turned
    away, and 0 where the warp is degenerate (the model cannot place the patch)."""
    _, G = local_fit(ref, result.B, ref)
    return _warps(result.Q, G, areas=True)


__all__ = ["RankResult", "rank_flow", "low_rank_fill", "local_fit", "choose_rank",
           "model_warps"]
