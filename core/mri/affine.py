"""Affine pre-alignment of two scans by intensity least squares, coarse to fine.

Position, size and a few degrees of rotation, which the elastic registration cannot take out:
the moving image sampled at ``y = A (x - c_f) + c_m + u`` (``A`` a rotation, then a general
3 x 3 matrix; ``c_f``, ``c_m`` the foreground centroids) is fitted to the fixed one on blocks of
the level's voxel size with a soft-L1 loss (`scipy.optimize.least_squares`). The result is
``T_fixed_moving`` (moving world -> fixed world, mm), as `skel.mri.elastic.resample` expects.
The model and its levels: docs/mri.md.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation
from skimage.exposure import match_histograms
from skimage.filters import threshold_otsu
from skimage.transform import downscale_local_mean

from ..geometry import nearest_rotation
from ..types import Volume

#: (stage, level spacing in mm) coarse to fine.
LEVELS = (("rigid", 6.0), ("rigid", 3.0), ("affine", 3.0))


def _foreground(volume: Volume) -> np.ndarray:
    data = np.asarray(volume.data, np.float32)
    return data > threshold_otsu(data[::2, ::2, ::2])


def _centroid_mm(volume: Volume, mask: np.ndarray) -> np.ndarray:
    return volume.world(ndimage.center_of_mass(mask))


def _standardise(data: np.ndarray, mask: np.ndarray) -> np.ndarray:
    centre = float(np.median(data[mask]))
    scale = 1.4826 * float(np.median(np.abs(data[mask] - centre))) or 1.0
    return (data - centre) / scale


def _coarse(volume: Volume, mask: np.ndarray, level_mm: float):
    """The image and its foreground averaged over blocks of about ``level_mm`` (the block mean
    is the anti-aliasing filter), with the affine of the block grid."""
    step = np.maximum(1, np.round(level_mm / volume.spacing).astype(int))
    data = downscale_local_mean(np.asarray(volume.data, np.float32), tuple(step))
    inside = downscale_local_mean(mask.astype(np.float32), tuple(step)) >= 0.5
    affine = np.array(volume.affine, float)
    affine[:3, 3] = affine[:3, :3] @ ((step - 1) / 2.0) + affine[:3, 3]   # block centres
    affine[:3, :3] = affine[:3, :3] * step
    return Volume(data, affine), inside


def _matrix(params: np.ndarray, stage: str) -> np.ndarray:
    if stage == "rigid":
        return Rotation.from_rotvec(params[:3]).as_matrix()
    return np.eye(3) + params[:9].reshape(3, 3)


def register_affine(moving: Volume, fixed: Volume, *, levels=LEVELS,
                    return_cost: bool = False):
    """``T_fixed_moving`` (4 x 4) aligning ``moving`` to ``fixed`` (docs/mri.md); with
    ``return_cost`` also the final robust cost per sample point (to compare candidates)."""
    mask_m, mask_f = _foreground(moving), _foreground(fixed)
    c_m, c_f = _centroid_mm(moving, mask_m), _centroid_mm(fixed, mask_f)
    A, u = np.eye(3), np.zeros(3)
    for stage, level in levels:
        fixed_c, inside_f = _coarse(fixed, mask_f, level)
        moving_c, inside_m = _coarse(moving, mask_m, level)
        F = _standardise(np.asarray(fixed_c.data), inside_f)
        M = match_histograms(np.asarray(moving_c.data), F)
        grown = ndimage.distance_transform_edt(~inside_f, sampling=fixed_c.spacing)
        index = np.argwhere(grown <= 10.0)
        f = F[tuple(index.T)]
        d = fixed_c.world(index) - c_f

        to_index = np.linalg.inv(np.asarray(moving_c.affine, float))    # world -> voxel

        def residual(p, stage=stage, d=d, f=f, M=M, to_index=to_index):
            # the voxel index of y = A d + c_m + u in one product (y itself is not needed)
            A_index = to_index[:3, :3] @ _matrix(p, stage)
            offset = to_index[:3, :3] @ (c_m + p[-3:]) + to_index[:3, 3]
            return ndimage.map_coordinates(M, (d @ A_index.T + offset).T, order=1,
                                           mode="nearest") - f

        if stage == "rigid":
            p0 = np.r_[Rotation.from_matrix(nearest_rotation(A)).as_rotvec(), u]
            scale = np.r_[np.full(3, 0.05), np.full(3, level)]
        else:
            p0 = np.r_[(A - np.eye(3)).ravel(), u]
            scale = np.r_[np.full(9, 0.05), np.full(3, level)]
        fit = least_squares(residual, p0, loss="soft_l1", f_scale=1.0, x_scale=scale,
                            diff_step=1e-3, max_nfev=60)
        A, u = _matrix(fit.x, stage), fit.x[-3:]
        cost = float(fit.cost) / len(f)
    # y = A (x - c_f) + c_m + u maps fixed -> moving; its inverse is T_fixed_moving
    T_moving_fixed = np.eye(4)
    T_moving_fixed[:3, :3] = A
    T_moving_fixed[:3, 3] = c_m + u - A @ c_f
    T_fixed_moving = np.linalg.inv(T_moving_fixed)
    return (T_fixed_moving, cost) if return_cost else T_fixed_moving


def mirrored(volume: Volume) -> Volume:
    """The same image reflected left-right in world space (x -> -x): a left knee as a right."""
    return Volume(volume.data, np.diag([-1.0, 1.0, 1.0, 1.0]) @ np.asarray(volume.affine))


__all__ = ["register_affine", "mirrored", "LEVELS"]
