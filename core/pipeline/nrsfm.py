"""Markerless stage: image tracks in, non-rigid 3D shapes out, as `skel nrsfm` runs it.

It reads TRACKS.npz (`skel.io.tracks`) and writes SHAPES.npz (`skel.io.shapes`), with the
cameras, the residuals and, with ``--basis auto``, the curve that chose K.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np

from ..errors import SkelError
from ..io import shapes as shapes_io
from ..io import tracks as tracks_io
from ..nrsfm.common import Reconstruction, check_tracks
from ..nrsfm.select import KCurve, choose_k
from ..types import Tracks

METHODS = ("bmm", "bregler")


def read_tracks(path) -> Tracks:
    """Read TRACKS.npz (`skel.io.tracks.read_tracks`) and check it as the factorisations need
    (at least 2 frames and 3 points, no frame without a visible point)."""
    path = Path(path)
    return _checked(tracks_io.read_tracks(path), path)


def _checked(tracks, path) -> Tracks:
    """The factorisations' own checks (frames, points, empty frames) on a Tracks container."""
    if not isinstance(tracks, Tracks):
        raise SkelError(f"expected Tracks, the file holds {type(tracks).__name__}", source=path)
    try:
        check_tracks(tracks.uv, tracks.visible)
    except SkelError as exc:
        raise SkelError(exc.reason, source=path, field=exc.field) from None
    return tracks


def fitter(method: str, *, screening: bool = False) -> Callable[..., Reconstruction]:
    """``fit(uv, visible, k) -> Reconstruction`` for a method name; ``screening`` gives the fit
    that compares K for either method: Bregler's least-squares alternation from the rigid start,
    without its joint polish. It fits the image model alone; BMM's shape step adds a prior that
    biases its image predictions, so that every extra K looks a little better (docs/nrsfm.md)."""
    if method not in METHODS:
        raise SkelError(f"expected one of {list(METHODS)}, got {method!r}", field="--method")
    from ..nrsfm.bregler import bregler

    if screening:
        return lambda uv, visible, k: bregler(uv, visible, k=k, init="rigid", polish=False)
    if method == "bregler":
        return lambda uv, visible, k: bregler(uv, visible, k=k)
    from ..nrsfm.bmm import bmm
    return lambda uv, visible, k: bmm(uv, visible, k=k)


def parse_basis(value) -> int | None:
    """``"auto"`` -> None, ``"3"`` -> 3."""
    if isinstance(value, str) and value.strip().lower() == "auto":
        return None
    try:
        k = int(value)
    except (TypeError, ValueError):
        raise SkelError(f"expected a number of basis shapes or 'auto', got {value!r}",
                        field="--basis") from None
    if k < 1:
        raise SkelError(f"expected K >= 1, got {k}", field="--basis")
    return k


def candidate_ks(method: str, tracks: Tracks, upper: int) -> range:
    """The K that ``--basis auto`` compares: 1 to ``upper``, at most P / 3, and for BMM at most
    the K its rotation step can determine (`skel.nrsfm.bmm.max_basis`)."""
    top = min(upper, tracks.n_points // 3)
    if method == "bmm":
        from ..nrsfm.bmm import max_basis
        top = min(top, max_basis(tracks.n_cameras * tracks.n_frames, tracks.n_points))
    return range(1, max(1, top) + 1)


def reconstruct(tracks: Tracks, *, basis: int | None, method: str = "bmm", ks=None,
                progress: Callable[[int, int], None] | None = None):
    """Fit the method with K = ``basis`` basis shapes, or with K chosen by held-out prediction
    among ``ks`` when ``basis`` is None (see `parse_basis`).

    Returns ``(Reconstruction, KCurve or None)``.
    """
    fit = fitter(method)
    k = basis
    curve = None
    if k is None:
        curve = choose_k(fitter(method, screening=True), tracks.uv, tracks.visible, ks=ks,
                         progress=progress)
        k = curve.best
    try:
        return fit(tracks.uv, tracks.visible, k), curve
    except np.linalg.LinAlgError as exc:
        # a degenerate linear system inside the fit: the tracks cannot decide the model
        raise SkelError(f"the {method} factorisation with K = {k} failed on these tracks "
                        f"({exc}); too few points seen per frame, or K too large for them",
                        field="tracks") from None


def write_shapes(path, result: Reconstruction, curve: KCurve | None = None, *,
                 overwrite: bool = False) -> None:
    """Write SHAPES.npz (`skel.io.shapes.write_shapes`) with the reconstruction's cameras,
    residuals and the K curve."""
    extra = {"rotations": result.rotations, "translations": result.translations,
             "residual_px": np.array(result.residual_px),
             "history_px": np.asarray(result.history, dtype=float)}
    if curve is not None:
        extra.update({"k_candidates": curve.ks, "k_heldout_px": curve.heldout_px,
                      "k_train_px": curve.train_px})
    shapes_io.write_shapes(path, result.shapes, method=result.method, extra=extra,
                           overwrite=overwrite)


__all__ = ["read_tracks", "candidate_ks", "reconstruct", "write_shapes", "parse_basis", "METHODS",
           "fitter"]
