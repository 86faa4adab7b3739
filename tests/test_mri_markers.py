"""Gadolinium marker detection of skel.mri.markers."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from skel.errors import SkelError
from skel.mri.markers import MarkerDetection, detect_markers, find_markers
from skel.synth.mri import knee_phantom
from skel.types import Volume


def oblique_affine(spacing, angles_deg=(10.0, -20.0, 30.0), origin=(-20.0, 15.0, 5.0)):
    affine = np.eye(4)
    affine[:3, :3] = Rotation.from_euler("xyz", angles_deg, degrees=True).as_matrix() \
        @ np.diag(spacing)
    affine[:3, 3] = origin
    return affine


def spheres(shape, affine, centres_mm, radii_mm, values, *, sigma=0.0, seed=0, supersample=4):
    """Spheres on a zero background with box-filter partial volume (supersampled), plus
    Gaussian noise of ``sigma``."""
    sub = (np.arange(supersample) + 0.5) / supersample - 0.5
    idx = np.indices(shape).reshape(3, -1).T.astype(float)
    image = np.zeros(len(idx))
    for offset in np.stack(np.meshgrid(sub, sub, sub, indexing="ij"), -1).reshape(-1, 3):
        world = (idx + offset) @ affine[:3, :3].T + affine[:3, 3]
        for c, r, v in zip(centres_mm, radii_mm, values):
            image += v * (np.linalg.norm(world - c, axis=1) < r)
    image = image.reshape(shape) / supersample**3
    return image + np.random.default_rng(seed).normal(scale=sigma, size=shape)


def match(found, truth):
    """Distance from each true centre to the found one nearest it, asserting one-to-one."""
    d = np.linalg.norm(found[:, None] - truth[None], axis=2)
    assert sorted(d.argmin(axis=0)) == list(range(len(truth)))
    return d.min(axis=0)


@pytest.fixture(scope="module")
def small():
    """Three 8 mm markers at sub-voxel centres in 0.5 x 0.8 x 2.0 mm oblique voxels, noise 2 %
    of their contrast; one is dimmer."""
    shape = (90, 60, 24)
    affine = oblique_affine((0.5, 0.8, 2.0))
    rng = np.random.default_rng(4)
    ijk = np.array([[25.3, 18.7, 8.4], [62.8, 20.2, 15.6], [45.1, 42.6, 11.3]]) \
        + rng.uniform(-0.5, 0.5, (3, 3))
    centres = ijk @ affine[:3, :3].T + affine[:3, 3]
    image = spheres(shape, affine, centres, [4.0] * 3, [1.0, 1.0, 0.6], sigma=0.02)
    return Volume(image.astype(np.float32), affine), centres


def test_centres_are_sub_voxel_in_anisotropic_oblique_voxels(small):
    volume, truth = small
    found = detect_markers(volume)
    assert isinstance(found, MarkerDetection) and found.centres_mm.shape == (3, 3)
    # noise: sigma 0.02 over ~500 weighted voxels at ~3 mm gives ~0.005 mm; the 4^3 supersampled
    # occupancy is exact to 1/4 voxel at the surface, and its error averages over the sphere:
    # 0.1 mm is a fifth of the smallest voxel
    assert match(found.centres_mm, truth).max() < 0.1
    np.testing.assert_allclose(found.radius_mm, 4.0, atol=0.3)
    np.testing.assert_allclose(np.sort(found.contrast), [0.6, 1.0, 1.0], rtol=0.1)
    assert np.all(np.diff(found.centres_mm[:, 2]) <= 0)        # superior first


def test_sub_millimetre_voxels_find_candidates_on_blocks_and_centres_on_the_full_grid():
    """On 0.3 x 0.35 x 0.7 mm voxels (an OAI-like grid) the candidates come from blocks of
    about 1 mm; the centres, from the full grid, keep the sub-voxel accuracy of the test
    above (a fifth of the smallest voxel)."""
    shape = (110, 90, 44)
    affine = oblique_affine((0.3, 0.35, 0.7), angles_deg=(5.0, 10.0, -15.0))
    rng = np.random.default_rng(7)
    ijk = np.array([[30.4, 30.2, 15.6], [75.7, 55.1, 27.3]]) + rng.uniform(-0.5, 0.5, (2, 3))
    centres = ijk @ affine[:3, :3].T + affine[:3, 3]
    image = spheres(shape, affine, centres, [3.5, 3.5], [1.0, 1.0], sigma=0.02, supersample=2)
    found = find_markers(Volume(image.astype(np.float32), affine), n=2)
    assert match(found, centres).max() < 0.2 * 0.3


def test_n_keeps_the_markers_of_highest_contrast(small):
    volume, truth = small
    two = find_markers(volume, n=2)
    assert two.shape == (2, 3)
    bright = truth[:2]
    assert match(two, bright).max() < 0.1
    with pytest.raises(SkelError, match=r"expected 5 markers .* found 3 \(diameters"):
        find_markers(volume, n=5)


def test_phantom_marker_centres_within_0_3_mm():
    ph = knee_phantom(scale=0.5, seed=3)
    found = find_markers(ph.volume, n=8)
    assert found.shape == (8, 3)
    assert match(found, ph.markers_mm).max() < 0.3          # the target


def test_sizes_outside_the_range_and_sheets_are_not_markers():
    shape, affine = (60, 60, 30), oblique_affine((1.0, 1.0, 1.5), (0, 0, 0), (0, 0, 0))
    image = spheres(shape, affine, [[30.0, 30.0, 22.0]], [12.0], [1.0], supersample=2)
    image[5:55, 5:55, 4:6] = 1.0                                  # a bright sheet, 3 mm thick
    image += np.random.default_rng(1).normal(scale=0.02, size=shape)
    with pytest.raises(SkelError, match="no bright spherical markers"):
        find_markers(Volume(image, affine))                       # 24 mm sphere > 15 mm
    found = detect_markers(Volume(image, affine), diameter_mm=(20.0, 30.0))
    assert len(found.centres_mm) == 1
    np.testing.assert_allclose(found.centres_mm[0], [30.0, 30.0, 22.0], atol=0.2)


def test_noise_alone_has_no_markers():
    noise = np.abs(np.random.default_rng(2).normal(size=(40, 40, 20)))
    with pytest.raises(SkelError, match="no bright spherical markers"):
        find_markers(Volume(noise, np.diag([0.7, 0.7, 1.5, 1.0])))


def test_bad_arguments_are_named():
    volume = Volume(np.zeros((10, 10, 10)), np.eye(4))
    with pytest.raises(SkelError, match="volume"):
        find_markers(np.zeros((10, 10, 10)))
    with pytest.raises(SkelError, match="diameter_mm"):
        find_markers(volume, diameter_mm=(10.0, 5.0))
    with pytest.raises(SkelError, match="diameter_mm"):
        find_markers(volume, diameter_mm=8.0)
    with pytest.raises(SkelError, match="n"):
        find_markers(volume, n=0)
    with pytest.raises(SkelError, match="at least 3 voxels"):
        find_markers(Volume(np.zeros((2, 10, 10)), np.eye(4)))


def test_markers_cut_by_coarse_slices_are_found():
    # half the protocol's resolution: 2.6 mm slices across 8 mm markers; one of these sixteen
    # covers only two slices above its half level (binary moments 0.37: it was lost)
    phantom = knee_phantom(seed=0, scale=0.5, markers=16, marker_layout="random")
    found = find_markers(phantom.volume)
    assert len(found) == 16
    error = np.linalg.norm(found[:, None] - phantom.markers_mm[None], axis=2).min(axis=1)
    assert error.max() < 0.3
