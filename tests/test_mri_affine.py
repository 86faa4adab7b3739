"""Affine pre-alignment by intensity least squares (skel.mri.affine)."""

import numpy as np
from scipy import ndimage
from scipy.spatial.transform import Rotation

from skel.mri.affine import register_affine
from skel.mri.elastic import resample
from skel.types import Volume


def phantom(rng):
    """Smooth random blobs (structure at 5-10 mm, half the body's contrast) in an ellipsoid, on
    1.5 x 1.5 x 2 mm voxels."""
    shape = (64, 64, 40)
    spacing = np.array([1.5, 1.5, 2.0])
    affine = np.diag(np.r_[spacing, 1.0])
    affine[:3, 3] = -0.5 * spacing * (np.array(shape) - 1)
    texture = ndimage.gaussian_filter(rng.normal(size=shape), 3.0)
    grid = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), -1)
    world = grid @ affine[:3, :3].T + affine[:3, 3]
    body = np.sum((world / [38.0, 34.0, 30.0]) ** 2, axis=-1) <= 1.0
    data = np.where(body, 1.0 + 0.5 * texture / texture.std(), 0.0).astype(np.float32)
    return Volume(data, affine), body


def test_recovers_a_known_affine_within_a_fraction_of_a_voxel():
    """Rotation 8 deg, scale 1.06, shift 10 mm: the residual displacement at the body's points
    is below half the finest level (3 mm / 2)."""
    rng = np.random.default_rng(0)
    fixed, body = phantom(rng)
    A = Rotation.from_rotvec(np.radians(8.0) * np.array([0.3, -0.5, 0.8]) /
                             np.linalg.norm([0.3, -0.5, 0.8])).as_matrix() * 1.06
    T_fixed_moving = np.eye(4)
    T_fixed_moving[:3, :3], T_fixed_moving[:3, 3] = A, [10.0, -6.0, 4.0]
    # the moving scan: the fixed one seen through the inverse map, on the same grid
    moving = resample(fixed, fixed, T_fixed_moving=np.linalg.inv(T_fixed_moving))
    estimate = register_affine(moving, fixed)
    points = np.argwhere(body) @ fixed.affine[:3, :3].T + fixed.affine[:3, 3]
    inverse_true = np.linalg.inv(T_fixed_moving)
    inverse_est = np.linalg.inv(estimate)
    true_moving = points @ inverse_true[:3, :3].T + inverse_true[:3, 3]
    est_moving = points @ inverse_est[:3, :3].T + inverse_est[:3, 3]
    error = np.linalg.norm(true_moving - est_moving, axis=1)
    assert np.sqrt(np.mean(error ** 2)) < 1.5


def test_the_mirror_image_of_the_other_side_fits_better():
    """A left knee given as template for a right one: its mirror has the lower cost."""
    from skel.mri.affine import mirrored

    fixed, _ = phantom(np.random.default_rng(1))
    other_side = mirrored(fixed)
    _, cost_as_given = register_affine(other_side, fixed, return_cost=True)
    _, cost_mirrored = register_affine(mirrored(other_side), fixed, return_cost=True)
    assert cost_mirrored < 0.5 * cost_as_given
