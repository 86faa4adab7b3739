"""skel.synth.rig_video: the rig scene's mesh, its truth and its cameras agree."""

from __future__ import annotations

import numpy as np
import pytest

from skel.errors import SkelError
from skel.synth.rig_video import rig_scene, studio_rig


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
