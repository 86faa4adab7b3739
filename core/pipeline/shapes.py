"""Reconstructions for display: an estimate aligned onto its ground truth, which the add-on
draws red under the blue estimate. SHAPES.npz is read and written by `skel.io.shapes`
(`read_shapes`, and `write_shapes_npz` its writer, are re-exported here).
"""

from __future__ import annotations

import numpy as np

from ..errors import SkelError
from ..io.shapes import read_shapes  # noqa: F401 (re-exported)
from ..io.shapes import write_shapes as write_shapes_npz  # noqa: F401 (re-exported)
from ..types import Shapes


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
