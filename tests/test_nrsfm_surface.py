"""skel.nrsfm.surface: one triangulation through a reconstruction's points for all its frames."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from skel.errors import SkelError
from skel.nrsfm.surface import surface_faces
from skel.synth.nrsfm import scene

SPACING_MM = 10.0


def _grid(nx: int, ny: int) -> np.ndarray:
    """Points (nx * ny, 3) on the plane z = 0, index = j * nx + i."""
    i, j = np.meshgrid(np.arange(nx), np.arange(ny))
    return np.stack([i.ravel(), j.ravel(), np.zeros(i.size)], axis=1) * SPACING_MM


def _moved(points: np.ndarray, frames: int, seed: int) -> np.ndarray:
    """``points`` (P, 3) turned and shifted by a different rigid motion in each frame."""
    rng = np.random.default_rng(seed)
    R = Rotation.random(frames, random_state=seed).as_matrix()
    t = rng.normal(scale=200.0, size=(frames, 1, 3))
    return np.einsum("fij,pj->fpi", R, points) + t


def _cells(faces: np.ndarray, nx: int) -> np.ndarray:
    """The grid cell (i, j) of each face; fails if a face is not inside one cell."""
    i, j = faces % nx, faces // nx
    assert np.all(np.ptp(i, axis=1) == 1) and np.all(np.ptp(j, axis=1) == 1), faces
    return np.stack([i.min(axis=1), j.min(axis=1)], axis=1)


def _areas(points: np.ndarray, faces: np.ndarray) -> np.ndarray:
    a, b, c = (points[faces[:, k]] for k in range(3))
    return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)


def _covers(points2d: np.ndarray, faces: np.ndarray, q: np.ndarray) -> bool:
    """Whether point ``q`` (2,) is inside or on any of the triangles."""
    for a, b, c in points2d[faces]:
        d = [np.cross(v - u, q - u) for u, v in ((a, b), (b, c), (c, a))]
        if min(d) >= -1e-9 or max(d) <= 1e-9:
            return True
    return False


def test_a_rigidly_moving_grid_gives_two_triangles_per_cell_whatever_the_motion():
    nx, ny = 7, 4
    grid = _grid(nx, ny)
    faces = surface_faces(_moved(grid, 12, seed=0))
    assert faces.shape == (2 * (nx - 1) * (ny - 1), 3) and faces.dtype == np.int64
    cells, counts = np.unique(_cells(faces, nx), axis=0, return_counts=True)
    assert len(cells) == (nx - 1) * (ny - 1) and np.all(counts == 2)
    np.testing.assert_allclose(_areas(grid, faces), 0.5 * SPACING_MM ** 2)
    # the two triangles of a cell share its diagonal and together use its four corners
    for cell in cells:
        inside = faces[np.all(_cells(faces, nx) == cell, axis=1)]
        assert len(np.unique(inside)) == 4
    for seed in (1, 2):
        np.testing.assert_array_equal(surface_faces(_moved(grid, 12, seed=seed)), faces)
    np.testing.assert_array_equal(surface_faces(grid), faces)   # one shape (P, 3)


def test_faces_are_consistently_oriented():
    faces = surface_faces(_moved(_grid(7, 4), 5, seed=3))
    directed = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    assert len(np.unique(directed, axis=0)) == len(directed)   # no edge twice the same way
    # each row starts at its smallest index, the rows sorted
    assert np.all(faces[:, 0] == faces.min(axis=1))
    np.testing.assert_array_equal(faces, faces[np.lexsort(faces.T[::-1])])


@pytest.mark.parametrize("as_nan", [False, True])
def test_no_face_across_a_hole(as_nan):
    nx, ny = 10, 8
    grid = _grid(nx, ny)
    i, j = grid[:, 0] / SPACING_MM, grid[:, 1] / SPACING_MM
    hole = (i >= 3) & (i <= 5) & (j >= 2) & (j <= 4)        # 3 x 3 points: a 4 x 4 gap
    frames = _moved(grid, 6, seed=4)
    kept = np.flatnonzero(~hole)
    if as_nan:
        frames[:, hole] = np.nan                             # never seen
        faces = surface_faces(frames)
    else:                                                    # not there at all
        faces = kept[surface_faces(frames[:, kept])]
    assert not np.isin(faces, np.flatnonzero(hole)).any()
    for q in grid[hole, :2]:
        assert not _covers(grid[:, :2], faces, q), q
    # every cell clear of the hole keeps its triangles (next to it, triangles may reach
    # into the gap by a cell, short of the missing points)
    i_f, j_f = faces % nx, faces // nx
    in_cell = (np.ptp(i_f, axis=1) <= 1) & (np.ptp(j_f, axis=1) <= 1)
    assert np.all(np.ptp(i_f, axis=1) <= 2) and np.all(np.ptp(j_f, axis=1) <= 2)
    cells, counts = np.unique(_cells(faces[in_cell], nx), axis=0, return_counts=True)
    cells = {tuple(c): n for c, n in zip(cells, counts)}
    clear = {(a, b) for a in range(nx - 1) for b in range(ny - 1)
             if not hole[[b * nx + a, b * nx + a + 1, (b + 1) * nx + a, (b + 1) * nx + a + 1]]
             .any()}
    assert all(cells.get(cell) == 2 for cell in clear)
    assert len(np.unique(faces)) == len(kept)


def test_unseen_points_are_left_out_and_partly_seen_ones_kept():
    nx, ny = 6, 5
    grid = _grid(nx, ny)
    frames = _moved(grid, 8, seed=5)
    never, sometimes = 0, 14                # a corner never seen, an inner point seen twice
    frames[:, never] = np.nan
    frames[2:, sometimes] = np.nan
    faces = surface_faces(frames)
    assert never not in faces
    assert sometimes in faces
    # the corner's cell keeps the one triangle of its three other corners
    assert len(faces) == 2 * (nx - 1) * (ny - 1) - 1
    _cells(faces, nx)
    assert sorted(faces[np.all(_cells(faces, nx) == 0, axis=1)][0]) == [1, nx, nx + 1]


def test_too_few_or_collinear_points_give_no_faces():
    assert surface_faces(np.zeros((2, 3))).shape == (0, 3)
    line = np.outer(np.arange(6.0), [1.0, 2.0, 3.0])
    assert surface_faces(line).shape == (0, 3)
    assert surface_faces(np.full((3, 4, 3), np.nan)).shape == (0, 3)


@pytest.mark.parametrize("bad", [np.zeros((4, 5, 2)), np.zeros(9), np.zeros((2, 0, 3)),
                                 np.zeros((1, 2, 3, 3)), "points"])
def test_bad_shapes_are_refused_naming_the_field(bad):
    with pytest.raises(SkelError, match="points") as info:
        surface_faces(bad)
    assert info.value.field == "points"


def test_infinite_values_and_a_bad_gap_factor_are_refused():
    grid = _grid(4, 4)
    grid[3, 0] = np.inf
    with pytest.raises(SkelError, match="infinite") as info:
        surface_faces(grid)
    assert info.value.field == "points"
    with pytest.raises(SkelError) as info:
        surface_faces(_grid(4, 4), gap_factor=1.0)
    assert info.value.field == "gap_factor"


@pytest.mark.parametrize("name", ["shoe", "torso", "face"])
def test_the_synthetic_surfaces_face_out_and_use_every_point(name):
    truth = scene(name, frames=20)
    faces = surface_faces(truth.points)
    assert len(np.unique(faces)) == truth.points.shape[1]
    a, b, c = (truth.points[0][faces[:, k]] for k in range(3))
    outward = np.einsum("ij,ij->i", np.cross(b - a, c - a), truth.normals[0][faces].sum(1)) > 0
    assert outward.mean() > 0.95
    if name == "shoe":   # closed: every edge between two faces, once each way
        directed = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
        assert {tuple(e) for e in directed} == {tuple(e) for e in directed[:, ::-1]}
