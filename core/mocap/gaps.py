"""Gaps in marker trajectories filled from the cluster's rigid body or by spline, and a zero-lag
low-pass Butterworth filter.

**Rigid-body fill** (the standard fill for marker clusters, as motion-capture software does it): a
marker lost in frames ``s..e-1`` is carried by the other markers of its cluster. The last frame
before the gap (``a = s - 1``) and the first after it (``b = e``) see the marker. In each gap
frame ``n``, the rigid transform that carries the other markers from ``a`` to ``n``
(`skel.geometry.fit_rigid`, at least 3 of them seen in both) carries the lost marker too. The
same is done from ``b``. The two predictions are blended linearly in time, so the fill meets the
trajectory at both ends. At the start or end of a trial only one side exists, and it is used
alone.

**Spline fill** is for the frames that no three other markers reach. It is a cubic spline
(scipy's ``CubicSpline``) through the marker's own samples within ``max(gap, 10)`` frames on each
side. It needs samples on both sides, so it never extrapolates. It is for short gaps only:
* On the generator's gait (bench/bench_gaps.py), gaps of 0.1-0.4 s filled by spline err by
  30 mm RMS, against 1.5 mm for the rigid-body fill.
* A smoothing spline chosen by cross-validation (scipy's ``make_smoothing_spline``, after
  Woltring's GCVSPL) did no better there: 30.8 mm.

Only gaps of at most ``max_gap_frames`` are filled. Every sample keeps a flag: `OBSERVED`, `RIGID`,
`SPLINE` or `MISSING`.

**Filter.** `lowpass` is a Butterworth low-pass run forward and backward (zero lag,
``scipy.signal.sosfiltfilt``). A second-order filter run twice is fourth order. Each pass's cut-off
is raised so that the two passes together are -3 dB at the cut-off asked for: on the pre-warped
frequency ``tan(pi f / fs)``, by ``1 / (sqrt(2) - 1)^(1/4)`` (Winter 2009, Biomechanics and Motor
Control of Human Movement, section 3.4.4.3, rounds it to 1 / 0.802). NaN samples split
a trajectory into runs, and each run is filtered on its own. Runs too short for the filter's
padding are left as they are and reported.
"""

from __future__ import annotations

import numpy as np

from ..errors import SkelError
from ..geometry import fit_rigid

OBSERVED, RIGID, SPLINE, MISSING = 0, 1, 2, -1
FLAG_NAMES = {OBSERVED: "observed", RIGID: "rigid", SPLINE: "spline", MISSING: "missing"}
# Samples of the marker's own trajectory on each side of a gap that the spline goes through.
SPLINE_SUPPORT = 10


def _check(xyz):
    xyz = np.asarray(xyz, dtype=float)
    if xyz.ndim != 3 or xyz.shape[-1] != 3:
        raise SkelError(f"expected markers of shape (N, M, 3), got {xyz.shape}", field="xyz")
    return xyz


def runs(missing: np.ndarray) -> list[tuple[int, int]]:
    """``[(start, stop), ...]`` of the runs of True in a 1-D mask (stop exclusive)."""
    padded = np.r_[False, np.asarray(missing, bool), False]
    change = np.flatnonzero(np.diff(padded.astype(np.int8)))
    return list(zip(change[::2].tolist(), change[1::2].tolist()))


def _rigid(xyz, i, start, stop):
    """Rigid-body predictions of marker i over frames start..stop-1 (NaN where none)."""
    n = len(xyz)
    others = np.delete(np.arange(xyz.shape[1]), i)
    target = xyz[start:stop][:, others]
    preds, weights = [], []
    for anchor in (start - 1, stop):
        if not 0 <= anchor < n:
            continue
        T, _ = fit_rigid(xyz[anchor, others], target)
        pred = np.einsum("nij,j->ni", T[:, :3, :3], xyz[anchor, i]) + T[:, :3, 3]
        preds.append(pred)
        weights.append(np.abs(np.arange(start, stop) - anchor).astype(float))
    if not preds:
        return np.full((stop - start, 3), np.nan)
    if len(preds) == 1:
        return preds[0]
    # Linear blend: the prediction from the nearer anchor weighs more.
    w_a = weights[1] / (weights[0] + weights[1])
    a, b = preds
    both = np.isfinite(a).all(axis=1) & np.isfinite(b).all(axis=1)
    out = np.where(np.isfinite(a).all(axis=1, keepdims=True), a, b)
    out[both] = w_a[both, None] * a[both] + (1 - w_a[both, None]) * b[both]
    return out


def _spline(track, start, stop):
    """Cubic-spline values of one marker over start..stop-1 from its own samples on both sides,
    or None when a side has fewer than two."""
    from scipy.interpolate import CubicSpline

    reach = max(stop - start, SPLINE_SUPPORT)
    lo, hi = max(0, start - reach), min(len(track), stop + reach)
    frames = np.arange(lo, hi)
    seen = np.isfinite(track[lo:hi]).all(axis=1)
    before, after = seen[:start - lo].sum(), seen[stop - lo:].sum()
    if before < 2 or after < 2:
        return None
    spline = CubicSpline(frames[seen], track[lo:hi][seen], axis=0)
    return spline(np.arange(start, stop))


def fill_gaps(xyz, *, max_gap_frames: int, rigid: bool = True, spline: bool = True):
    """Fill gaps of at most ``max_gap_frames`` in one cluster's markers.

    Parameters
    ----------
    xyz : ndarray of shape (N, M, 3)
        The cluster's markers (mm), NaN where unseen.
    max_gap_frames : int
        The longest gap filled; longer ones stay NaN.
    rigid, spline : bool
        Which fills to use: the cluster's rigid body first, then the spline where no three other
        markers are seen.

    Returns
    -------
    filled : ndarray of shape (N, M, 3)
    flags : ndarray of shape (N, M), int8
        `OBSERVED`, `RIGID`, `SPLINE` or `MISSING` per sample.
    """
    xyz = _check(xyz)
    if int(max_gap_frames) != max_gap_frames or max_gap_frames < 1:
        raise SkelError(f"expected a whole number of frames >= 1, got {max_gap_frames}",
                        field="max_gap_frames")
    seen = np.isfinite(xyz).all(axis=2)
    flags = np.where(seen, OBSERVED, MISSING).astype(np.int8)
    filled = xyz.copy()
    for i in range(xyz.shape[1]):
        for start, stop in runs(~seen[:, i]):
            if stop - start > max_gap_frames or seen[:, i].sum() == 0:
                continue
            done = np.zeros(stop - start, bool)
            if rigid and xyz.shape[1] >= 4:
                pred = _rigid(xyz, i, start, stop)
                done = np.isfinite(pred).all(axis=1)
                filled[start:stop][done, i] = pred[done]
                flags[start:stop][done, i] = RIGID
            if spline and not done.all():
                values = _spline(xyz[:, i], start, stop)
                if values is not None:
                    rest = ~done
                    filled[start:stop][rest, i] = values[rest]
                    flags[start:stop][rest, i] = SPLINE
    return filled, flags


def lowpass(xyz, *, rate_hz: float, cutoff_hz: float, order: int = 2):
    """Zero-lag low-pass Butterworth filter of marker trajectories (see the module notes).

    Parameters
    ----------
    xyz : ndarray of shape (N, M, 3)
        Markers (mm), NaN where unseen; NaN samples split a trajectory into runs.
    rate_hz : float
        Sampling rate.
    cutoff_hz : float
        The -3 dB frequency of the two passes together; below half the rate.
    order : int
        Order of each pass (2: fourth order in all).

    Returns
    -------
    filtered : ndarray of shape (N, M, 3)
    unfiltered : int
        Samples left as they were because their run was too short for the filter.
    """
    from scipy.signal import butter, sosfiltfilt

    xyz = _check(xyz)
    rate_hz, cutoff_hz = float(rate_hz), float(cutoff_hz)
    if not (np.isfinite(rate_hz) and rate_hz > 0):
        raise SkelError(f"expected a positive sampling rate, got {rate_hz}", field="rate_hz")
    if not (0 < cutoff_hz < rate_hz / 2):
        raise SkelError(f"expected a cut-off between 0 and {rate_hz / 2:g} Hz (half the "
                        f"{rate_hz:g} Hz rate), got {cutoff_hz:g}", field="cutoff_hz")
    if int(order) != order or order < 1:
        raise SkelError(f"expected a whole order >= 1, got {order}", field="order")
    # The per-pass cut-off, corrected on the pre-warped frequency (butter pre-warps it back).
    # The correction is for second-order passes; other orders n use (sqrt(2) - 1)^(1/(2 n)).
    correction = (np.sqrt(2.0) - 1.0) ** (1.0 / (2 * int(order)))
    per_pass = rate_hz / np.pi * np.arctan(np.tan(np.pi * cutoff_hz / rate_hz) / correction)
    sos = butter(int(order), per_pass, btype="low", fs=rate_hz, output="sos")
    # sosfiltfilt's default padding: 3 (2 len(sos) + 1 - min zeros) samples; runs shorter than
    # that cannot be padded.
    pad = 3 * (2 * len(sos) + 1 - min((sos[:, 2] == 0).sum(), (sos[:, 5] == 0).sum()))
    out = xyz.copy()
    unfiltered = 0
    seen = np.isfinite(xyz).all(axis=2)
    for i in range(xyz.shape[1]):
        for start, stop in runs(seen[:, i]):
            if stop - start <= pad:
                unfiltered += stop - start
                continue
            out[start:stop, i] = sosfiltfilt(sos, xyz[start:stop, i], axis=0)
    return out, unfiltered


__all__ = ["FLAG_NAMES", "MISSING", "OBSERVED", "RIGID", "SPLINE", "fill_gaps", "lowpass", "runs"]
