"""Validation of the data containers of skel.types."""

import numpy as np
import pytest

from skel.errors import SkelError
from skel.geometry import make_transform
from skel.types import Markers, Mesh, Poses, Shapes, Tracks, Volume


def test_markers_hold_copies_that_cannot_be_changed():
    xyz = np.zeros((3, 2, 3))
    markers = Markers(["a", "b"], [0.0, 0.01, 0.02], xyz)
    xyz[:] = 5
    assert markers.xyz.max() == 0
    with pytest.raises(ValueError):
        markers.xyz[0, 0, 0] = 1


def test_markers_make_a_partly_nan_point_wholly_unseen():
    xyz = np.zeros((2, 1, 3))
    xyz[1, 0, 2] = np.nan
    markers = Markers(["a"], [0.0, 0.5], xyz)
    assert np.isnan(markers.xyz[1, 0]).all()
    assert markers.visible.tolist() == [[True], [False]]
    assert markers.rate == pytest.approx(2.0)


@pytest.mark.parametrize("kwargs, field, expected", [
    (dict(names=["a"], time=[0, 1], xyz=np.zeros((2, 2, 3))), "Markers.xyz", r"\(2, 1, 3\)"),
    (dict(names=["a", "a"], time=[0], xyz=np.zeros((1, 2, 3))), "Markers.names", "duplicates"),
    (dict(names=[""], time=[0], xyz=np.zeros((1, 1, 3))), "Markers.names", "non-empty"),
    (dict(names=["a"], time=[1, 0], xyz=np.zeros((2, 1, 3))), "Markers.time", "increasing"),
    (dict(names=["a"], time=[0], xyz=np.full((1, 1, 3), np.inf)), "Markers.xyz", "infinity"),
])
def test_markers_name_the_bad_field_and_what_was_expected(kwargs, field, expected):
    with pytest.raises(SkelError, match=expected) as info:
        Markers(**kwargs)
    assert info.value.field == field and field in str(info.value)


def test_markers_select_reorders_and_names_missing_markers():
    markers = Markers(["a", "b", "c"], [0.0], np.arange(9.0).reshape(1, 3, 3))
    assert markers.select(["c", "a"]).xyz[0, 0].tolist() == [6, 7, 8]
    with pytest.raises(SkelError, match="no marker named 'z'"):
        markers.select(["z"])


def test_volume_checks_shape_finite_and_affine():
    Volume(np.zeros((2, 3, 4), np.int16), np.diag([0.5, 0.5, 1.5, 1]))
    with pytest.raises(SkelError, match=r"Volume.data: expected shape \(\*, \*, \*\)"):
        Volume(np.zeros((2, 3)), np.eye(4))
    with pytest.raises(SkelError, match="Volume.data: expected finite"):
        Volume(np.full((2, 2, 2), np.nan), np.eye(4))
    with pytest.raises(SkelError, match="Volume.affine: expected an invertible"):
        Volume(np.zeros((2, 2, 2)), np.diag([1, 1, 0, 1]))


def test_volume_world_and_spacing_follow_the_affine():
    affine = make_transform(np.diag([0.3, 0.4, 1.5]), [10, 20, 30])
    volume = Volume(np.zeros((4, 4, 4)), affine)
    np.testing.assert_allclose(volume.spacing, [0.3, 0.4, 1.5])
    np.testing.assert_allclose(volume.world([1, 2, 3]), [10.3, 20.8, 34.5])


def test_mesh_checks_face_indices():
    vertices = np.eye(3)
    assert Mesh(vertices, [[0, 1, 2]]).bounds.tolist() == [[0, 0, 0], [1, 1, 1]]
    with pytest.raises(SkelError, match=r"Mesh.faces: expected indices in \[0, 3\)"):
        Mesh(vertices, [[0, 1, 3]])
    with pytest.raises(SkelError, match="Mesh.faces: expected integer"):
        Mesh(vertices, [[0.0, 1.0, 2.0]])
    with pytest.raises(SkelError, match=r"Mesh.normals: expected shape \(3, 3\)"):
        Mesh(vertices, [[0, 1, 2]], normals=np.zeros((2, 3)))


def test_poses_accept_rigid_and_unknown_frames_and_reject_scaling():
    T = np.stack([np.eye(4), np.full((4, 4), np.nan)])
    assert Poses([0, 1], T, parent="world", child="femur").name == "T_world_femur"
    scaled = np.eye(4)[None] * [[[2]]]
    scaled[0, 3, 3] = 1
    with pytest.raises(SkelError, match="Poses.matrix: expected rigid transforms.*frame 0"):
        Poses([0], scaled)
    partly = np.eye(4)[None].copy()
    partly[0, 0, 3] = np.nan
    with pytest.raises(SkelError, match="partly NaN"):
        Poses([0], partly)


def test_tracks_require_finite_visible_points_and_blank_the_rest():
    uv = np.zeros((1, 2, 3, 2))
    visible = np.ones((1, 2, 3), bool)
    visible[0, 1, 2] = False
    tracks = Tracks(uv, visible)
    assert np.isnan(tracks.uv[0, 1, 2]).all() and tracks.n_points == 3
    uv[0, 0, 0, 0] = np.nan
    with pytest.raises(SkelError, match="Tracks.uv: expected finite"):
        Tracks(uv, np.ones((1, 2, 3), bool))
    with pytest.raises(SkelError, match="Tracks.visible: expected a boolean"):
        Tracks(np.zeros((1, 2, 3, 2)), np.ones((1, 2, 3)))


def test_shapes_check_basis_and_coefficient_sizes():
    basis = np.ones((2, 5, 3))
    coeffs = np.ones((4, 2))
    shapes = Shapes(np.einsum("fk,kpi->fpi", coeffs, basis), basis, coeffs,
                    poses=Poses(np.arange(4.0), np.tile(np.eye(4), (4, 1, 1))))
    assert shapes.k == 2
    with pytest.raises(SkelError, match=r"Shapes.coeffs: expected shape \(4, 2\)"):
        Shapes(shapes.points, basis, np.ones((4, 3)))
    with pytest.raises(SkelError, match="Shapes.poses: expected 4 frames"):
        Shapes(shapes.points, basis, coeffs, poses=Poses([0.0], np.eye(4)[None]))


def test_volume_index_inverts_world():
    affine = np.array([[0.0, 0.0, 1.5, -13.0], [-0.3125, 0.0, 0.0, 68.4],
                       [0.0, -0.3125, 0.0, 79.8], [0.0, 0.0, 0.0, 1.0]])
    volume = Volume(np.zeros((4, 5, 6)), affine)
    ijk = np.array([[0.0, 0.0, 0.0], [1.25, 3.5, 5.0]])
    np.testing.assert_allclose(volume.index(volume.world(ijk)), ijk, atol=1e-12)
