"""Reconstructions for display: read SHAPES.npz, align an estimate onto its ground truth, and
the shoe / torso / face sample reconstructions (Figures 5-8).

A ground-truth file has the layout of SHAPES.npz (``points``, ``basis``, ``coeffs``) with
``method = "truth"``; the add-on draws it red under the blue estimate.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import SkelError
from ..io.npz import load_arrays, write_arrays
from ..types import Shapes


def read_shapes(path) -> tuple[Shapes, str]:
    """SHAPES.npz -> (Shapes with ``points (F, P, 3)``, ``basis (K, P, 3)``, ``coeffs (F, K)``,
    the method name). Never unpickles."""
    path = Path(path)
    data = load_arrays(path)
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


def write_shapes_npz(path, shapes: Shapes, *, method: str, overwrite: bool = False) -> None:
    """``points``, ``basis``, ``coeffs`` in the SHAPES.npz layout (``method="truth"`` for a
    ground truth), through a temporary file."""
    write_arrays(path, {"points": shapes.points, "basis": shapes.basis, "coeffs": shapes.coeffs,
                        "method": np.array(method), "k": np.array(shapes.k)},
                 overwrite=overwrite)


def align_to(estimate: Shapes, truth: Shapes) -> Shapes:
    """The estimate in the truth's frame: Akhter's orthogonal alignment (`skel.nrsfm.metrics.
    align`, reflection allowed, as the depth ambiguity needs), then the least-squares scale
    (the truth is centred on its centroid, so is the result). The basis moves with the points,
    so ``points = coeffs @ basis`` still holds with the same coefficients."""
    from ..nrsfm.metrics import align

    if estimate.points.shape != truth.points.shape:
        raise SkelError(f"expected the truth's shape {truth.points.shape}, got "
                        f"{estimate.points.shape}", field="estimate")
    est = estimate.points - estimate.points.mean(axis=1, keepdims=True)
    tru = truth.points - truth.points.mean(axis=1, keepdims=True)
    Q = align(est, tru)
    rotated = est @ Q.T
    scale = float(np.sum(rotated * tru) / max(np.sum(rotated * rotated), 1e-300))
    # The per-frame centring is linear in the coefficients only if every basis is centred too.
    basis = (estimate.basis - estimate.basis.mean(axis=1, keepdims=True)) @ Q.T * scale
    points = np.einsum("fk,kpc->fpc", estimate.coeffs, basis)
    return Shapes(points, basis, estimate.coeffs)


__all__ = ["read_shapes", "write_shapes_npz", "align_to"]
