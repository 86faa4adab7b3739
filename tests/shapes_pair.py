"""An "estimate" of a shapes sequence for the Blender shape tests: the truth turned (and
mirrored unless ``proper``) and scaled, with noisy coefficients, written beside the truth."""

from __future__ import annotations

import numpy as np


def write_estimate_and_truth(folder, name: str, truth, *, noise: float, scale: float,
                             proper: bool):
    """``folder/<name>_SHAPES.npz`` and ``folder/<name>_TRUTH.npz``; returns both paths, the
    estimate and the truth."""
    from skel.io.shapes import write_shapes
    from skel.types import Shapes

    rng = np.random.default_rng(0)
    Q = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    if proper:
        Q *= np.sign(np.linalg.det(Q))
    coeffs = truth.coeffs + rng.normal(scale=noise, size=truth.coeffs.shape)
    basis = truth.basis @ Q.T * scale
    estimate = Shapes(np.einsum("fk,kpc->fpc", coeffs, basis), basis, coeffs)
    write_shapes(folder / f"{name}_SHAPES.npz", estimate, method="test")
    write_shapes(folder / f"{name}_TRUTH.npz", truth, method="truth")
    return folder / f"{name}_SHAPES.npz", folder / f"{name}_TRUTH.npz", estimate, truth
