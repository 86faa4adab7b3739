"""TRACKS.npz: image tracks (`skel.types.Tracks`) of one or several cameras, with what the
writing command adds; MATCHED.npz is the same layout re-ordered (layout in ``docs/formats.md``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import SkelError
from ..types import Tracks
from .npz import known_extras, load_arrays, read_npz, write_arrays

#: Arrays a writer may add to ``uv`` and ``visible``, and who writes them.
EXTRAS = {
    "kind": "skel track: (P,) 'reliable' or 'edge'",
    "rank": "skel track: rank of the trajectory space",
    "time": "skel track: (F,) seconds",
    "index": "skel match: (C, G) the input track of each camera, -1 for none",
    "score_px": "skel match: (G,) the correspondence score, pixels",
    "frames": "skel match: (G,) the frames that scored it",
}


def tracks_arrays(uv, visible=None, *, name: str = "uv"):
    """The file's ``uv`` (C, F, P, 2) or (F, P, 2) and optional ``visible`` (C, F, P) or (F, P)
    -> ``(uv (C, F, P, 2), visible (C, F, P) bool)``; without ``visible`` every entry must be
    finite (a NaN without a mask is refused, so a bad export is not mistaken for occlusion)."""
    uv = np.asarray(uv, dtype=float)
    if uv.ndim == 3:
        uv = uv[None]
    if uv.ndim != 4 or uv.shape[-1] != 2:
        raise SkelError(f"expected image positions of shape (C, F, P, 2) or (F, P, 2), got "
                        f"{uv.shape}", field=name)
    if visible is None:
        if not np.isfinite(uv).all():
            raise SkelError("found NaN or infinite positions but no 'visible' mask: give the "
                            "mask, or remove the points", field=name)
        return uv, np.ones(uv.shape[:3], dtype=bool)
    visible = np.asarray(visible)
    if visible.ndim == 2:
        visible = visible[None]
    if visible.shape != uv.shape[:3]:
        raise SkelError(f"expected a mask of shape {uv.shape[:3]}, got {visible.shape}",
                        field="visible")
    if visible.dtype != bool:
        if not np.isin(visible, (0, 1)).all():
            raise SkelError("expected a boolean mask (or 0/1)", field="visible")
        visible = visible.astype(bool)
    if not np.isfinite(uv[visible]).all():
        raise SkelError("found NaN or infinite positions at entries marked visible", field=name)
    return uv, visible


def read_tracks(path) -> Tracks:
    """TRACKS.npz (plain arrays, or a `skel.io.write_npz` Tracks container) -> Tracks, with
    NaN where unseen and ``time`` when the file has it; never unpickles."""
    path = Path(path)
    data = load_arrays(path)
    if "skel_kind" in data:
        tracks = read_npz(path)
        if not isinstance(tracks, Tracks):
            raise SkelError(f"expected Tracks, the file holds {type(tracks).__name__}",
                            source=path)
        return tracks
    if "uv" not in data:
        raise SkelError(f"expected an array 'uv' (C, F, P, 2) pixels, found {sorted(data)}",
                        source=path, field="uv")
    uv = np.asarray(data["uv"])
    if not np.issubdtype(uv.dtype, np.number):
        raise SkelError(f"expected numbers, got dtype {uv.dtype}", source=path, field="uv")
    try:
        uv, visible = tracks_arrays(uv, data.get("visible"))
        return Tracks(uv, visible, None, data.get("time"))
    except SkelError as exc:
        raise SkelError(exc.reason, source=path, field=exc.field) from None


def write_tracks(path, uv, visible, *, extra: dict | None = None,
                 overwrite: bool = False) -> None:
    """Write TRACKS.npz: ``uv`` (C, F, P, 2) pixels (any values where unseen: `skel track`
    writes its low-rank model's there), ``visible`` (C, F, P) and the arrays of ``extra``
    (keys from `EXTRAS`), through a temporary file."""
    extra = known_extras(path, extra, EXTRAS, "TRACKS.npz")
    write_arrays(path, {"uv": uv, "visible": visible, **extra}, overwrite=overwrite)


__all__ = ["read_tracks", "write_tracks", "tracks_arrays", "EXTRAS"]
