"""skel.synth.rig_video: the rig scene's mesh, its truth and its cameras agree."""

from __future__ import annotations

import numpy as np
import pytest

from skel.errors import SkelError
from skel.synth.rig_video import object_scene, rig_scene, studio_rig
from skel.synth.video import video


@pytest.fixture(scope="module")
def rig():
    return rig_scene(studio_rig(2, seed=1, spread_deg=40.0), frames=6, motion_frames=30,
                     reliable=6, edge=6, board_images=3, seed=1)


def test_features_lie_on_the_rendered_mesh(rig):
    """The mesh Blender renders (``coeffs @ fields`` placed by ``T_lab_object``) passes through
    every true feature: within half a mesh cell (cells are at most ~2 px, ~2 mm here)."""
    for f in (0, len(rig.coeffs) - 1):
        verts = (rig.coeffs[f] @ rig.fields.reshape(len(rig.fields), -1)).reshape(-1, 3)
        T = rig.T_lab_object[f]
        lab = verts @ T[:3, :3].T + T[:3, 3]
        used = np.unique(rig.faces)
        d = np.min(np.linalg.norm(lab[used][None] - rig.xyz[f][:, None], axis=-1), axis=1)
        assert d.max() < 2.0


def test_tracked_features_are_in_the_image_and_seen_first(rig):
    for c, cam in enumerate(rig.cameras):
        index, uv0, kind = rig.features(c)
        assert len(index) > 0 and set(kind) <= {"reliable", "edge"}
        w, h = cam.size
        assert np.all((uv0 >= 0) & (uv0 <= [w - 1, h - 1]))
        assert rig.visible[c, 0, index].all()
        np.testing.assert_allclose(rig.uv[c], cam.project(rig.xyz), atol=1e-9)
    assert (rig.tracked.sum(axis=0) >= 1).all()
    assert 0.0 <= rig.atlas.min() and rig.atlas.max() <= 1.0
    assert np.allclose(rig.T_lab_board[0], np.eye(4))             # pose 0: the lab frame


def test_slower_motion_is_the_start_of_the_same_motion():
    cameras = studio_rig(2, seed=1, spread_deg=40.0)
    fast = rig_scene(cameras, frames=5, reliable=4, edge=4, board_images=1)
    slow = rig_scene(cameras, frames=5, motion_frames=20, reliable=4, edge=4, board_images=1)
    step = lambda r: np.median(np.linalg.norm(np.diff(r.uv, axis=1), axis=-1))  # noqa: E731
    assert step(slow) < 0.5 * step(fast)
    with pytest.raises(SkelError, match="motion_frames >= frames"):
        rig_scene(frames=5, motion_frames=4)


@pytest.fixture(scope="module", params=["torso", "face"])
def single(request):
    return object_scene(request.param, frames=6, motion_frames=40, reliable=6, edge=6, seed=2)


def test_object_scene_is_video_s_scene_through_a_pinhole(single):
    """The torso and face: the features lie on the mesh Blender renders (``coeffs @ fields``
    placed by ``T_lab_object``; within a mesh cell, ~2 px), ``uv`` is the camera's projection
    of them, and it lands near `video`'s scaled orthographic truth (the same scene, features
    and texture): the object's radius is ~216 px and its depth +-5 % of the distance, so the
    two differ by up to ~11 px at its rim."""
    assert single.board is None and len(single.T_lab_board) == 0
    assert len(single.cameras) == 1 and single.uv.shape[:2] == (1, 6)
    cam = single.cameras[0]
    scale = cam.matrix[0, 0] / np.linalg.norm(cam.center - single.T_lab_object[0, :3, 3])
    used = np.unique(single.faces)
    for f in (0, len(single.coeffs) - 1):
        flat = single.fields.reshape(len(single.fields), -1)
        verts = (single.coeffs[f] @ flat).reshape(-1, 3)
        T = single.T_lab_object[f]
        lab = verts[used] @ T[:3, :3].T + T[:3, 3]
        d = np.min(np.linalg.norm(lab[None] - single.xyz[f][:, None], axis=-1), axis=1)
        assert d.max() * scale < 2.0
    np.testing.assert_allclose(single.uv[0], cam.project(single.xyz), atol=1e-9)
    assert single.visible[0, 0].all() and single.tracked[0].mean() > 0.8
    w, h = cam.size
    assert np.all((single.uv[0, 0] >= 0) & (single.uv[0, 0] <= [w - 1, h - 1]))
    ortho = video(single.name, frames=40, reliable=6, edge=6, seed=2, noise=0.0)
    np.testing.assert_array_equal(ortho.kind, single.kind)
    gap = np.linalg.norm(ortho.uv[:, :6] - single.uv, axis=-1)
    assert np.median(gap) < 5.0 and gap.max() < 12.0
    assert 0.0 <= single.atlas.min() and single.atlas.max() <= 1.0


def test_object_scene_refuses_a_motion_shorter_than_its_frames():
    with pytest.raises(SkelError, match="motion_frames >= frames"):
        object_scene("face", frames=5, motion_frames=4)


def test_the_shoe_scene_keeps_its_board_and_name(rig):
    assert rig.name == "shoe" and rig.board is not None
