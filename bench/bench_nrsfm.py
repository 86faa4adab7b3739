"""Non-rigid structure from motion: the standard sequences, robustness, the Table 2 trend on the
synthetic scenes, and speed.

1. The four sequences of ../shared/data/nrsfm (Akhter et al.) with the published K: Akhter's
   error (`skel.nrsfm.metrics.shape_error`) for Bregler 2000 (with refinement) and the
   prior-free block-matrix method of Dai, Li & He 2012 (Skel's), and for BMM with K chosen
   by held-out prediction (`skel.nrsfm.select`). Anchor: Dai et al. 2012.
2. Robustness: Gaussian noise of 0.5% of the image extent per coordinate; 20% of the entries
   missing at random; 20% missing in blocks (contiguous runs of frames for groups of points).
3. The synthetic shoe, torso and face (`skel.synth.nrsfm`), one and two cameras, 0.5 px noise:
   error against K, and against a rigid (K = 1) fit. The estimate is brought to the truth's
   units by the ratio of the first camera's scales (scaled orthographic shapes have no unit).
4. Speed: drink end to end; the rank-3K factorisation by SVD against the Gram-matrix
   eigendecomposition; BMM against frames up to 50,000 frames x 110 points.
"""

from __future__ import annotations

import time

import numpy as np

from common import best_of, report
from skel.nrsfm.bmm import bmm
from skel.nrsfm.bregler import bregler
from skel.nrsfm.common import low_rank, to_matrix
from skel.nrsfm.metrics import shape_error
from skel.nrsfm.select import choose_k
from skel.pipeline.nrsfm import candidate_ks
from skel_study.study.video import DAI_2012 as SEQUENCES
from skel_study.study.video import load_sequence, scaled_shape_error
from skel.synth.nrsfm import scene
from skel.types import Tracks

METHODS = {"bregler": lambda uv, vis, k: bregler(uv, vis, k=k),
           "bmm": lambda uv, vis, k: bmm(uv, vis, k=k)}


def load(name):
    """``(uv (1, F, P, 2), true points (F, P, 3))`` of a sequence of $SKEL_DATA/nrsfm."""
    return load_sequence(name)


def timed(fn):
    start = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - start


def degrade(uv, how: str, seed: int = 0):
    """Noisy or occluded copies of the tracks (C, F, P, 2) -> (uv, visible)."""
    rng = np.random.default_rng(seed)
    visible = np.ones(uv.shape[:3], dtype=bool)
    if how == "noise 0.5%":
        extent = np.ptp(uv.reshape(-1, 2), axis=0).max()
        return uv + rng.normal(scale=0.005 * extent, size=uv.shape), visible
    if how == "20% missing":
        visible = rng.random(visible.shape) >= 0.2
    elif how == "20% in blocks":
        n_frames, n_points = visible.shape[1:]
        while (~visible).mean() < 0.2:
            start = rng.integers(n_frames)
            run = rng.integers(n_frames // 20, n_frames // 5)
            points = rng.choice(n_points, size=max(1, n_points // 8), replace=False)
            visible[:, start:start + run, points[:, None]] = False
        # every frame keeps at least half its points
        for f in np.flatnonzero(visible[0].sum(axis=1) < n_points // 2):
            visible[0, f, rng.choice(n_points, n_points // 2, replace=False)] = True
    return np.where(visible[..., None], uv, np.nan), visible


def sequences():
    rows = []
    for name, (k, dai) in SEQUENCES.items():
        uv, truth = load(name)
        for method, fit in METHODS.items():
            result, seconds = timed(lambda: fit(uv, None, k))
            error = shape_error(result.points, truth)
            rows.append({"sequence": name, "method": method, "K": k, "error": error,
                         "dai_2012": dai, "vs_dai_%": 100 * (error / dai - 1),
                         "residual": result.residual_px, "seconds": seconds})
        ks = candidate_ks("bmm", Tracks(uv, np.ones(uv.shape[:3], bool)), uv.shape[2] // 3)
        curve, seconds = timed(lambda: choose_k(METHODS["bmm"], uv, None, ks=ks))
        result = METHODS["bmm"](uv, None, curve.best)
        error = shape_error(result.points, truth)
        rows.append({"sequence": name, "method": "bmm auto K", "K": curve.best, "error": error,
                     "dai_2012": dai, "vs_dai_%": 100 * (error / dai - 1),
                     "residual": result.residual_px, "seconds": seconds,
                     "curve": np.nanmean(curve.heldout_px, axis=1).round(5).tolist()})
    curves = {r["sequence"]: r.pop("curve") for r in rows if "curve" in r}
    report("nrsfm_sequences", "NRSfM on the standard sequences (Akhter's error; Dai et al. "
           "2012 as published)", rows, k_curves=curves)


def robustness():
    rows = []
    for name, (k, dai) in SEQUENCES.items():
        clean, truth = load(name)
        for how in ("noise 0.5%", "20% missing", "20% in blocks"):
            uv, visible = degrade(clean, how)
            for method, fit in METHODS.items():
                result, seconds = timed(lambda: fit(uv, visible, k))
                rows.append({"sequence": name, "condition": how, "method": method, "K": k,
                             "error": shape_error(result.points, truth), "dai_2012_clean": dai,
                             "seconds": seconds})
    report("nrsfm_robustness", "NRSfM robustness: noise and missing entries", rows)


def synthetic():
    rows = []
    for name in ("shoe", "torso", "face"):
        for cameras in (1, 2):
            truth = scene(name, cameras=cameras, noise_px=0.5, frames=300, seed=0)
            for method, fit in METHODS.items():
                for k in range(1, 6):
                    result, seconds = timed(lambda: fit(truth.uv, truth.visible, k))
                    rows.append({"scene": name, "true_K": truth.k, "cameras": cameras,
                                 "method": method, "K": k,
                                 "error": scaled_shape_error(result, truth.rotations,
                                                             truth.points),
                                 "residual_px": result.residual_px, "seconds": seconds})
    report("nrsfm_synthetic", "Table 2 trend on the synthetic scenes (0.5 px noise): error "
           "against K, one and two cameras", rows)


def speed():
    rows = []
    uv, _ = load("drink")
    _, seconds = timed(lambda: bmm(uv, None, k=12))
    rows.append({"what": "drink end to end, bmm K=12", "frames": uv.shape[1], "points":
                 uv.shape[2], "seconds": seconds, "s_per_1000_frames": float("nan")})
    W = to_matrix(uv)
    svd = best_of(lambda: np.linalg.svd(W, full_matrices=False))
    gram = best_of(lambda: low_rank(W, 36))
    rows.append({"what": "rank-36 factors of drink W: SVD", "frames": uv.shape[1],
                 "points": uv.shape[2], "seconds": svd, "s_per_1000_frames": float("nan")})
    rows.append({"what": "rank-36 factors of drink W: Gram eigh (used)", "frames": uv.shape[1],
                 "points": uv.shape[2], "seconds": gram, "s_per_1000_frames": float("nan")})
    for frames in (1_000, 5_000, 50_000):
        # two cameras: bmm's single-camera rotation search is much slower (see the notes)
        sc = scene("torso", frames=frames, points=110, cameras=2, noise_px=0.5, seed=1)
        _, seconds = timed(lambda: bmm(sc.uv, sc.visible, k=4))
        rows.append({"what": "torso, 2 cameras, bmm K=4", "frames": frames, "points": 110,
                     "seconds": seconds, "s_per_1000_frames": 1000 * seconds / frames})
    report("nrsfm_speed", "NRSfM speed", rows)


def main() -> None:
    sequences()
    robustness()
    synthetic()
    speed()


if __name__ == "__main__":
    main()
