"""SHAPES.npz: a non-rigid reconstruction (`skel.types.Shapes`) with the method that made it,
and what that method adds (layout in ``docs/formats.md``). A ground truth is a SHAPES.npz with
``method = "truth"``."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import SkelError
from ..types import Shapes
from .npz import known_extras, load_arrays, read_npz, write_arrays

#: Arrays a writer may add to the model (points, basis, coeffs, method, k) and who writes them.
EXTRAS = {
    "rotations": "skel nrsfm: camera rows (C, F, 2, 3)",
    "translations": "skel nrsfm: image translations (C, F, 2), pixels",
    "residual_px": "skel nrsfm: RMS reprojection residual, pixels",
    "history_px": "skel nrsfm: residual after each refinement iteration, pixels",
    "k_candidates": "skel nrsfm --basis auto: the K compared",
    "k_heldout_px": "skel nrsfm --basis auto: held-out residual of each K, pixels",
    "k_train_px": "skel nrsfm --basis auto: training residual of each K, pixels",
    "T_world_object": "skel triangulate --shapes: (F, 4, 4) lab <- object, mm",
    "xyz": "skel triangulate --shapes: (F, P, 3) the model's lab positions, mm",
}


def write_shapes(path, shapes: Shapes, *, method: str, extra: dict | None = None,
                 overwrite: bool = False) -> None:
    """Write SHAPES.npz: ``points`` (F, P, 3), ``basis`` (K, P, 3), ``coeffs`` (F, K),
    ``method``, ``k``, and the arrays of ``extra`` (keys from `EXTRAS`), through a temporary
    file."""
    extra = known_extras(path, extra, EXTRAS, "SHAPES.npz")
    arrays = {"points": shapes.points, "basis": shapes.basis, "coeffs": shapes.coeffs,
              "method": np.array(method), "k": np.array(shapes.k)}
    arrays.update(extra)
    write_arrays(path, arrays, overwrite=overwrite)


def read_shapes(path) -> tuple[Shapes, str]:
    """SHAPES.npz (whichever command wrote it, or a `skel.io.write_npz` Shapes) -> (Shapes with
    ``points (F, P, 3)``, ``basis (K, P, 3)``, ``coeffs (F, K)``, the method name). Never
    unpickles."""
    path = Path(path)
    data = load_arrays(path)
    if "skel_kind" in data:
        shapes = read_npz(path)
        if not isinstance(shapes, Shapes):
            raise SkelError(f"expected Shapes, the file holds {type(shapes).__name__}",
                            source=path)
        return shapes, ""
    missing = [k for k in ("points", "basis", "coeffs") if k not in data]
    if missing:
        raise SkelError(f"expected arrays points, basis and coeffs; {missing} missing "
                        f"(found {sorted(data)})", source=path)
    arrays = {k: np.asarray(data[k]) for k in ("points", "basis", "coeffs")}
    method = str(data["method"]) if "method" in data else ""
    try:
        return Shapes(arrays["points"], arrays["basis"], arrays["coeffs"]), method
    except SkelError as exc:
        raise SkelError(exc.reason, source=path, field=exc.field) from None


__all__ = ["write_shapes", "read_shapes", "EXTRAS"]
