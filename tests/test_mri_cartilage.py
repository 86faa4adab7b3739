"""Cartilage outer surface by the Gaussian prior on edges along normals (skel.mri.cartilage)."""

import numpy as np
import pytest

from skel.errors import SkelError
from skel.mri.cartilage import find_outer_surface, shell_mask, thickness_summary
from skel.types import Volume

SPACING = np.array([0.4, 0.4, 0.6])


def slab(rng, sigma=2.0):
    """Bone (marrow 60) below z = 0, cartilage (100) of thickness 1.5 + x / 20 mm above it, then
    fluid (30), with a second, fainter edge (fluid 30 -> 45) 1.5 mm further out as a distractor;
    partial volume along z; Gaussian noise ``sigma``. Returns the volume and the true thickness
    function."""
    shape = (60, 20, 40)
    affine = np.diag(np.r_[SPACING, 1.0])
    affine[:3, 3] = [0.0, 0.0, -6.0]
    i, j, k = np.meshgrid(*[np.arange(n) for n in shape], indexing="ij")
    x, z = i * SPACING[0], k * SPACING[2] - 6.0

    def thickness(x):
        return 1.5 + x / 20.0

    def tissue(z):
        return np.where(z < 0, 60.0, np.where(z < thickness(x), 100.0,
                                              np.where(z < thickness(x) + 1.5, 30.0, 45.0)))

    # partial volume: each voxel averages its extent along z
    sub = (np.arange(16) + 0.5) / 16 - 0.5
    data = np.mean([tissue(z + d * SPACING[2]) for d in sub], axis=0)
    data = data + rng.normal(scale=sigma, size=shape)
    return Volume(data, affine), thickness


def test_recovers_a_varying_thickness_from_a_wrong_prior():
    """A prior 30% too thick and a distractor edge: the thickness is found within a tenth of the
    ray axis' voxel (the partial-volume edge, located by cubic interpolation of the derivative;
    linear interpolation would lock it to voxel centres, up to half a voxel off)."""
    volume, truth = slab(np.random.default_rng(0))
    x = np.linspace(2.0, 20.0, 40)
    inner = np.stack([x, np.full_like(x, 4.0), np.zeros_like(x)], axis=1)
    normals = np.tile([0.0, 0.0, 1.0], (len(x), 1))
    fit = find_outer_surface(volume, inner, normals, 1.3 * truth(x), polarity="falling")
    assert fit.found.all()
    assert np.abs(fit.thickness_mm - truth(x)).max() < 0.1 * SPACING[2]
    assert np.allclose(fit.outer_mm[:, 2], fit.thickness_mm)
    summary = thickness_summary(fit.thickness_mm)
    assert summary["mean_mm"] == pytest.approx(truth(x).mean(), abs=0.1)


def test_no_edge_keeps_the_prior_and_says_so():
    volume = Volume(np.full((20, 20, 20), 10.0), np.eye(4))
    inner = np.array([[10.0, 10.0, 5.0]])
    fit = find_outer_surface(volume, inner, [[0.0, 0.0, 1.0]], 2.0)
    assert not fit.found[0] and fit.thickness_mm[0] == 2.0


def test_shell_mask_holds_the_voxels_between_the_surfaces():
    grid = Volume(np.zeros((40, 10, 30)), np.diag([0.5, 0.5, 0.5, 1.0]))
    x = np.arange(2.0, 18.0, 0.25)
    y = np.arange(1.0, 4.0, 0.25)
    X, Y = np.meshgrid(x, y, indexing="ij")
    inner = np.stack([X.ravel(), Y.ravel(), np.full(X.size, 5.0)], axis=1)
    normals = np.tile([0.0, 0.0, 1.0], (len(inner), 1))
    mask = shell_mask(grid, inner, normals, np.full(len(inner), 2.0))
    k = np.flatnonzero(mask[20, 5])
    assert (k * 0.5 > 5.0).all() and (k * 0.5 <= 7.0).all() and len(k) == 4
    # ``outside`` only removes voxels (candidates outside it are not even queried)
    outside = np.random.default_rng(0).random(grid.shape) < 0.5
    restricted = shell_mask(grid, inner, normals, np.full(len(inner), 2.0), outside=outside)
    assert np.array_equal(restricted, mask & outside) and restricted.any()


def test_bad_input_is_refused():
    volume = Volume(np.zeros((5, 5, 5)), np.eye(4))
    with pytest.raises(SkelError, match="unit normals"):
        find_outer_surface(volume, [[1.0, 1.0, 1.0]], [[0.0, 0.0, 2.0]], 1.0)
    with pytest.raises(SkelError, match="prior"):
        find_outer_surface(volume, [[1.0, 1.0, 1.0]], [[0.0, 0.0, 1.0]], -1.0)
    with pytest.raises(SkelError, match="polarity"):
        find_outer_surface(volume, [[1.0, 1.0, 1.0]], [[0.0, 0.0, 1.0]], 1.0, polarity="up")
