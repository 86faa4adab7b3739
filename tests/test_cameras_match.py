"""Correspondence between cameras recovers a shuffled order; the unmatched are left out."""

from __future__ import annotations

import numpy as np
import pytest

from skel.cameras.match import match_quality, match_tracks, reorder
from skel.cameras.triangulate import triangulate
from skel.synth.cameras import rig, shoe_tracks


@pytest.fixture(scope="module")
def cameras():
    return rig(4, seed=0)


def test_noise_free_shuffled_tracks_are_matched_exactly(cameras):
    rt = shoe_tracks(cameras, frames=120, points=40, seed=1)
    m = match_tracks(cameras, rt.uv, rt.visible)
    precision, recall = match_quality(m.index, rt.order, rt.visible, min_frames=20)
    assert precision == 1.0 and recall > 0.9
    # re-ordered and triangulated, every matched point is its true point
    uv, vis = reorder(rt.uv, rt.visible, m.index)
    result = triangulate(cameras, uv, vis)
    first = np.argmax(m.index >= 0, axis=0)
    truth = rt.order[first, m.index[first, np.arange(m.index.shape[1])]]
    ok = np.isfinite(result.xyz[..., 0])
    assert np.abs(result.xyz[ok] - rt.xyz[:, truth][ok]).max() < 1e-6
    assert np.all(m.score_px < 1e-6)


def test_noisy_tracks_are_matched_with_high_precision(cameras):
    rt = shoe_tracks(cameras, frames=150, points=50, seed=2, noise_px=0.5, missing=0.05)
    m = match_tracks(cameras, rt.uv, rt.visible)
    precision, recall = match_quality(m.index, rt.order, rt.visible, min_frames=20)
    assert precision > 0.95 and recall > 0.85
    # the score of a true match is the half-normal mean of the noise, ~0.8 sigma
    assert 0.2 < np.median(m.score_px) < 0.8


def test_a_track_with_no_partner_is_left_out(cameras):
    rt = shoe_tracks(cameras[:2], frames=100, points=30, seed=3, self_occlusion=False)
    uv = rt.uv.copy()
    # camera 1 sees a point nobody else sees: a random walk in its image
    uv[1, :, 0] = 300 + np.cumsum(np.random.default_rng(0).normal(0, 3, (100, 2)), axis=0)
    vis = rt.visible.copy()
    vis[1, :, 0] = True
    m = match_tracks(cameras[:2], uv, vis)
    assert 0 not in m.index[1]
    assert m.index.shape[1] == 29


def test_patch_ncc_prefers_the_same_texture():
    from skel.cameras.match import patch_ncc_cost

    rng = np.random.default_rng(5)
    texture = (rng.random((120, 160)) * 255).astype(np.uint8)
    shifted = np.roll(texture, (3, 7), axis=(0, 1))       # camera 1 sees it moved by (7, 3) px
    points = rng.uniform(20, 100, (1, 6, 2))
    uv = np.stack([points, points + [7.0, 3.0]])           # (C=2, F=1, P=6, 2)
    cost = patch_ncc_cost([[texture], [shifted]], uv, half=5, frames=[0], weight_px=2.0)(0, 1)
    assert cost.shape == (6, 6)
    assert np.allclose(np.diag(cost), 0.0, atol=1e-9)      # identical patches: NCC = 1
    off = cost[~np.eye(6, dtype=bool)]
    assert off.min() > 1.0                                  # unrelated noise: NCC near 0


def test_match_quality_with_a_different_subset_per_camera():
    """Cameras tracking different points (padding -1): a perfect matching scores 1 / 1, a
    matching with one wrong pair loses precision, one missing pair loses recall."""
    from skel.cameras.match import match_quality

    order = np.array([[0, 1, 2, 3, -1], [4, 3, 1, 2, 0]])        # camera 1 also sees point 4
    visible = np.ones((2, 30, 5), bool)
    visible[0, :, 4] = False
    perfect = np.array([[0, 1, 2, 3], [4, 2, 3, 1]])            # point g: track of each camera
    assert match_quality(perfect, order, visible) == (1.0, 1.0)
    swapped = np.array([[0, 1, 2, 3], [4, 3, 2, 1]])            # points 1 and 2 swapped
    assert match_quality(swapped, order, visible) == (0.5, 0.5)
    missing = np.array([[0, 1, 2], [4, 2, 3]])
    assert match_quality(missing, order, visible) == (1.0, 0.75)
