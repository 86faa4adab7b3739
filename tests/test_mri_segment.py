"""Seeded region growing and meshing (skel.mri.segment, skel.mri.surface)."""

import numpy as np
import pytest

from skel.errors import SkelError
from skel.mri.segment import grow_region
from skel.mri.surface import mask_volume_mm3, mesh_from_mask
from skel.types import Volume

#: An anisotropic, rotated grid with a reversed axis (negative determinant), as scanners give.
SPACING = np.array([0.7, 0.5, 1.3])


def grid_affine():
    c, s = np.cos(0.3), np.sin(0.3)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ np.diag([1, -1, 1])
    affine = np.eye(4)
    affine[:3, :3] = R * SPACING
    affine[:3, 3] = [-20.0, 15.0, -30.0]
    return affine


def world_grid(shape, affine):
    index = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), -1)
    return Volume(np.zeros(shape), affine).world(index)


def two_balls(rng, sigma=3.0):
    """A marrow-like ball (100) with a dark rim (20) and, 3 mm away, a second ball of the same
    intensity; background 50; Gaussian noise ``sigma``."""
    shape, affine = (70, 90, 36), grid_affine()
    world = world_grid(shape, affine)
    centre = Volume(np.zeros(shape), affine).world([30, 40, 18])
    other = centre + np.array([0.0, 0.0, 25.0]) @ np.eye(3)
    r1 = np.linalg.norm(world - centre, axis=-1)
    r2 = np.linalg.norm(world - other, axis=-1)
    data = np.full(shape, 50.0)
    data[r1 <= 10.0] = 20.0                           # cortex 10 mm .. 8.5 mm
    data[r1 <= 8.5] = 100.0                           # marrow
    data[r2 <= 7.0] = 100.0                           # another bone, not connected
    data += rng.normal(scale=sigma, size=shape)
    return Volume(data, affine), centre, r1, r2


def test_grows_the_seeded_component_and_its_cortex_only():
    volume, centre, r1, r2 = two_balls(np.random.default_rng(0))
    marrow = grow_region(volume, centre[None])
    voxel = float(volume.spacing.max())
    assert not marrow[r2 <= 7.0].any()                # the other ball is not reached
    assert marrow[r1 <= 8.5 - voxel].all()            # the marrow is filled
    assert not marrow[r1 >= 8.5 + voxel].any()        # stopped at the rim
    bone = grow_region(volume, centre[None], cortex_mm=2.0)
    assert bone[r1 <= 10.0 - voxel].all() and not bone[r1 >= 10.0 + voxel].any()


def test_seeds_outside_and_constant_volumes_are_refused():
    volume, centre, _, _ = two_balls(np.random.default_rng(1))
    with pytest.raises(SkelError, match="outside the volume") as info:
        grow_region(volume, np.array([[500.0, 0.0, 0.0]]))
    assert info.value.field == "seeds"
    flat = Volume(np.full((10, 10, 10), 7.0), np.eye(4))
    with pytest.raises(SkelError, match="constant"):
        grow_region(flat, np.array([[5.0, 5.0, 5.0]]))
    with pytest.raises(SkelError, match="seed points"):
        grow_region(volume, np.array([1.0, 2.0]))


def test_mesh_of_a_ball_is_closed_outward_and_does_not_shrink():
    """Taubin smoothing does not shrink: the mean radius within 0.05 voxel, so the volume within
    3 times that relative to the radius (Laplacian smoothing would lose a quarter voxel)."""
    shape, affine = (60, 80, 34), grid_affine()
    world = world_grid(shape, affine)
    centre = Volume(np.zeros(shape), affine).world([30, 40, 17])
    radius = 14.0
    mask = np.linalg.norm(world - centre, axis=-1) <= radius
    mesh = mesh_from_mask(mask, affine, name="ball")
    offsets = mesh.vertices - centre
    distance = np.linalg.norm(offsets, axis=1)
    voxel = float(np.mean(SPACING))
    assert abs(distance.mean() - radius) < 0.05 * voxel
    assert np.all(np.einsum("ij,ij->i", mesh.normals, offsets / distance[:, None]) > 0.5)
    import trimesh
    surface = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    assert surface.is_watertight and surface.volume > 0
    assert surface.volume == pytest.approx(4 / 3 * np.pi * radius ** 3,
                                           rel=3 * 0.05 * voxel / radius)
    assert mask_volume_mm3(mask, affine) == pytest.approx(4 / 3 * np.pi * radius ** 3, rel=0.02)


def test_a_mask_touching_the_grid_border_still_closes():
    """The crop is padded before marching cubes, so a structure cut by the field of view gives
    a closed surface through the border voxels' outer half."""
    mask = np.zeros((20, 20, 20), bool)
    mask[:10, 5:15, 5:15] = True                        # cut by the i = 0 face
    mesh = mesh_from_mask(mask, np.eye(4), smooth_iterations=0)
    import trimesh
    surface = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    assert surface.is_watertight and surface.volume > 0
    assert mesh.vertices[:, 0].min() == pytest.approx(-0.5)


def test_empty_mask_is_refused():
    with pytest.raises(SkelError, match="empty"):
        mesh_from_mask(np.zeros((5, 5, 5), bool), np.eye(4))


def test_fill_holes_is_scipys():
    from scipy import ndimage

    from skel.mri.segment import fill_holes

    rng = np.random.default_rng(3)
    mask = ndimage.binary_opening(rng.random((30, 40, 20)) < 0.6)
    assert np.array_equal(fill_holes(mask), ndimage.binary_fill_holes(mask))



def test_the_default_mri_steps_do_not_load_simpleitk():
    """Importing SimpleITK before ezc3d breaks ezc3d's C3D writer in that process (both are
    SWIG modules), and the Blender add-on runs `skel mri` in Blender's own process before it
    imports or writes markers: the default (intensity) path's steps must not load SimpleITK."""
    import subprocess
    import sys

    code = ("import sys, numpy as np\n"
            "import skel.pipeline.mri, skel.mri.cartilage, skel.mri.elastic, skel.mri.affine\n"
            "from skel.mri.segment import dilate_mm, erode_mm\n"
            "m = np.zeros((6, 6, 6), bool); m[2:4, 2:4, 2:4] = True\n"
            "dilate_mm(m, 1.0, (1.0, 1.0, 1.0)); erode_mm(m, 1.0, (1.0, 1.0, 1.0))\n"
            "assert 'SimpleITK' not in sys.modules, 'SimpleITK was loaded'\n")
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
