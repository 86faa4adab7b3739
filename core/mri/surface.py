"""Surfaces of segmented structures: marching cubes in world mm, smoothed without shrinking.

Each mask is cropped to its bounding box (plus a margin, so the surface closes) before marching
cubes (scikit-image, Lewiner), which is what makes meshing one bone much cheaper than one call on
the whole volume. Vertices go to world mm through the volume's affine; when the affine reverses
orientation (a negative determinant, e.g. a radiological LPS-like voxel order) the faces are
reversed so that they stay counter-clockwise seen from outside. The staircase of the voxel grid
is removed by Taubin's lambda-mu smoothing (trimesh), a low-pass filter that, unlike Laplacian
smoothing, does not shrink the surface: lambda = 0.5, mu = -0.53 (pass-band k_pb = 1/lambda +
1/mu = 0.11, Taubin 1995).
"""

from __future__ import annotations

import numpy as np
import trimesh
from scipy import ndimage
from skimage.measure import marching_cubes

from ..errors import SkelError
from ..types import Mesh

#: Taubin smoothing: iterations and the lambda, mu pair.
SMOOTH_ITERATIONS = 10
TAUBIN_LAMBDA, TAUBIN_MU = 0.5, -0.53


def crop_box(mask: np.ndarray, margin: int = 2) -> tuple[slice, ...]:
    """The bounding box of a mask's True voxels, grown by ``margin`` voxels (clipped)."""
    hits = np.argwhere(mask)
    if hits.size == 0:
        raise SkelError("the mask is empty; expected at least one voxel of the structure",
                        field="mask")
    lo = np.maximum(hits.min(axis=0) - margin, 0)
    hi = np.minimum(hits.max(axis=0) + margin + 1, mask.shape)
    return tuple(slice(a, b) for a, b in zip(lo, hi))


def mesh_from_mask(mask, affine, *, name: str = "", smooth_iterations: int = SMOOTH_ITERATIONS,
                   presmooth_vox: float = 0.0) -> Mesh:
    """A closed, outward-oriented surface mesh of a boolean mask, in world mm.

    Parameters
    ----------
    mask : ndarray of bool, shape (I, J, K)
        The structure.
    affine : ndarray (4, 4)
        Voxel -> world mm of the mask's grid.
    name : str
        The mesh's name.
    smooth_iterations : int
        Taubin iterations (0: the raw marching-cubes surface).
    presmooth_vox : float
        Optional Gaussian blur of the mask (sigma, voxels) before the 0.5 level is taken.

    Returns
    -------
    Mesh with vertex normals (unit, outward).
    """
    mask = np.asarray(mask, bool)
    if mask.ndim != 3:
        raise SkelError(f"expected a 3D mask, got shape {mask.shape}", field="mask")
    affine = np.asarray(affine, float)
    box = crop_box(mask)
    # one voxel of zeros around the crop, so a structure touching the border closes
    occupancy = np.pad(mask[box], 1).astype(np.float32)
    if presmooth_vox > 0:
        occupancy = ndimage.gaussian_filter(occupancy, presmooth_vox)
    verts, faces, _, _ = marching_cubes(occupancy, level=0.5, allow_degenerate=False)
    offset = np.array([s.start for s in box], float) - 1.0
    verts_mm = (verts + offset) @ affine[:3, :3].T + affine[:3, 3]
    if np.linalg.det(affine[:3, :3]) < 0:
        faces = faces[:, ::-1]
    surface = trimesh.Trimesh(verts_mm, faces, process=False)   # marching cubes merged them
    if smooth_iterations > 0:
        # trimesh's nu is Taubin's -mu (it subtracts nu times the Laplacian)
        trimesh.smoothing.filter_taubin(surface, lamb=TAUBIN_LAMBDA, nu=-TAUBIN_MU,
                                        iterations=smooth_iterations)
    if surface.volume < 0:            # marching cubes' orientation convention, made explicit
        surface.invert()
    return Mesh(vertices=np.asarray(surface.vertices), faces=np.asarray(surface.faces),
                normals=np.asarray(surface.vertex_normals), name=name)


def mask_volume_mm3(mask, affine) -> float:
    """Volume of a mask, mm^3 (voxel count times the voxel volume)."""
    return float(np.count_nonzero(mask) * abs(np.linalg.det(np.asarray(affine)[:3, :3])))


__all__ = ["mesh_from_mask", "crop_box", "mask_volume_mm3", "SMOOTH_ITERATIONS"]
