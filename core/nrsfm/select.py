"""Choosing the number of basis shapes K from the data, by prediction of held-out image entries.

For each K a fraction of the visible entries is hidden, the model fitted to the rest and the
hidden positions predicted (RMS 2D error, pixels); the training residual always falls with K, so
it cannot choose. The rule goes up from the smallest K and takes K + 1 only while it predicts the
hidden entries better than K by more than one standard error of the paired per-fold difference
(the folds are the same for every K, so the difference is measured fold by fold, not between two
means); the first K whose successor does not is chosen, and the sweep stops there. The curve is
returned for plots and checks. Reasoning and measurements: docs/nrsfm.md.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..errors import SkelError
from .common import Reconstruction, check_tracks

#: Share of the visible entries hidden in each fold.
HOLDOUT = 0.1
#: Folds per K (disjoint hidden sets).
FOLDS = 3


@dataclass(frozen=True)
class KCurve:
    """Held-out prediction error against K.

    Attributes
    ----------
    ks : ndarray of int
        The K tried.
    heldout_px : ndarray of shape (len(ks), folds)
        RMS error of the hidden entries per K and fold, pixels (NaN where the fit failed).
    train_px : ndarray of shape (len(ks), folds)
        RMS residual of the fitted entries, pixels.
    best : int
        The chosen K (see the module notes).
    """

    ks: np.ndarray
    heldout_px: np.ndarray
    train_px: np.ndarray
    best: int

    def as_dict(self) -> dict:
        return {"ks": self.ks, "heldout_px": self.heldout_px, "train_px": self.train_px,
                "best": self.best}


def _folds(visible: np.ndarray, folds: int, share: float, seed: int) -> list[np.ndarray]:
    """Disjoint hidden sets, each ``share`` of the visible entries; no frame of a camera loses
    more than half of its seen points to one fold."""
    rng = np.random.default_rng(seed)
    cam, frame, point = np.nonzero(visible)
    order = rng.permutation(len(cam))
    size = int(round(share * len(cam)))
    if size < 1:
        raise SkelError("too few visible entries to hold any out for choosing K", field="uv")
    masks = []
    for i in range(folds):
        pick = order[i * size:(i + 1) * size]
        hidden = np.zeros_like(visible)
        hidden[cam[pick], frame[pick], point[pick]] = True
        # keep at least half of each frame's points
        seen = visible.sum(axis=2)
        over = hidden.sum(axis=2) > seen // 2
        hidden[over] = False
        masks.append(hidden)
    return masks


def improves(worse: np.ndarray, better: np.ndarray) -> bool:
    """Whether held-out errors ``better`` (per fold) are lower than ``worse`` by more than one
    standard error of their paired difference (folds where either fit failed are left out; with
    one usable fold, by any amount; with none, not)."""
    d = (worse - better)[np.isfinite(worse) & np.isfinite(better)]
    if d.size == 0:
        return False
    se = d.std(ddof=1) / np.sqrt(d.size) if d.size > 1 else 0.0
    return bool(d.mean() > se)


def choose_k(fit: Callable[..., Reconstruction], uv, visible=None, *, ks=None,
             folds: int = FOLDS, share: float = HOLDOUT, seed: int = 0,
             stop_early: bool = True,
             progress: Callable[[int, int], None] | None = None) -> KCurve:
    """The number of basis shapes by held-out prediction (see the module notes).

    Parameters
    ----------
    fit : callable
        ``fit(uv, visible, k) -> Reconstruction``, e.g. ``lambda u, v, k: bmm(u, v, k=k)``.
    uv, visible
        Tracks as for every factorisation (`skel.nrsfm.common.check_tracks`).
    ks : iterable of int, optional
        Candidates, tried in increasing order; default 1 to min(8, P // 3).
    folds, share, seed
        Number of disjoint hidden sets, the share of entries each hides, and its seed.
    stop_early : bool
        Stop fitting once the choice is made (the K after the chosen one is the last fitted;
        the rows of the K not fitted are NaN). False fits every candidate, for plots; the
        choice is the same.
    progress : callable, optional
        Called with (done, total) after each fit (and with (total, total) on an early stop).

    Returns
    -------
    KCurve
    """
    uv, visible = check_tracks(uv, visible)
    n_points = uv.shape[2]
    ks = np.arange(1, min(8, n_points // 3) + 1) if ks is None else np.sort(np.asarray(list(ks),
                                                                                     int))
    if ks.size == 0 or np.any(ks < 1) or np.any(3 * ks > n_points):
        raise SkelError(f"expected candidates K with 1 <= K <= P / 3 = {n_points // 3}, got "
                        f"{ks.tolist()}", field="basis")
    masks = _folds(visible, folds, share, seed)
    heldout = np.full((len(ks), folds), np.nan)
    train = np.full((len(ks), folds), np.nan)
    total, done = len(ks) * folds, 0
    best = None
    for i, k in enumerate(ks):
        for j, hidden in enumerate(masks):
            keep = visible & ~hidden
            try:
                result = fit(np.where(keep[..., None], uv, np.nan), keep, int(k))
            except SkelError:
                result = None
            if result is not None:
                model = result.reproject()
                d = np.linalg.norm(model - np.nan_to_num(uv), axis=-1)
                heldout[i, j] = np.sqrt(np.mean(d[hidden] ** 2))
                train[i, j] = np.sqrt(np.mean(d[keep] ** 2))
            done += 1
            if progress is not None:
                progress(done, total)
        # a K none of whose fits succeeded is passed over
        if (best is None and i > 0 and np.isfinite(heldout[i - 1]).any()
                and not improves(heldout[i - 1], heldout[i])):
            best = int(ks[i - 1])
            if stop_early:
                break
    if not np.isfinite(heldout).any():
        raise SkelError("no candidate K could be fitted", field="basis")
    if best is None:                     # every step improved: the largest K that could be fitted
        best = int(ks[np.flatnonzero(np.isfinite(heldout).any(axis=1))[-1]])
    if done < total and progress is not None:
        progress(total, total)
    return KCurve(ks=ks, heldout_px=heldout, train_px=train, best=best)


__all__ = ["KCurve", "choose_k", "improves", "HOLDOUT", "FOLDS"]
