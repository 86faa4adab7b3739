"""Affine Lucas-Kanade (skel.track.lk) on images whose motion is known exactly."""

from __future__ import annotations

import numpy as np
import pytest

from skel.errors import SkelError
from skel.synth.video import plane
from skel.track.lk import (align, check_points, patch_grid, pyramidal_lk, redetect, sample,
                           track_affine)


def _texture(shape, shift=(0.0, 0.0), matrix=None, seed=0):
    """A smooth random texture sampled exactly at pixel centres mapped back by the motion
    ``x' = matrix @ x + shift`` (no resampling: the true motion is exact)."""
    rng = np.random.default_rng(seed)
    k = rng.uniform(2 * np.pi / 20, 2 * np.pi / 5, 24)
    angle = rng.uniform(0, 2 * np.pi, 24)
    phase = rng.uniform(0, 2 * np.pi, 24)
    yy, xx = np.mgrid[0:shape[0], 0:shape[1]].astype(float)
    x = np.stack([xx, yy], -1) - np.asarray(shift)
    if matrix is not None:
        x = x @ np.linalg.inv(matrix).T
    arg = x @ (np.stack([np.cos(angle), np.sin(angle)]) * k) + phase
    return np.clip(np.rint(128 + 40 * np.cos(arg).sum(-1) / np.sqrt(24)), 0, 255) \
        .astype(np.uint8)


def test_pure_translation_is_recovered_to_a_twentieth_of_a_pixel():
    steps = np.array([0.37, -0.61])
    frames = np.stack([_texture((160, 160), shift=f * steps) for f in range(8)])
    points = np.array([[50.0, 60.0], [100.0, 90.0], [80.0, 110.0], [60.0, 40.0]])
    result = track_affine(frames, points)
    truth = points[None] + np.arange(8)[:, None, None] * steps
    assert result.visible.all()
    # 8-bit quantisation of a texture of contrast ~40 grey levels per ~3 px moves a 15 x 15
    # patch's least-squares position by well under 0.05 px
    assert np.abs(result.uv - truth).max() < 0.05


def test_affine_warp_of_a_patch_is_recovered():
    matrix = np.array([[1.06, 0.08], [-0.05, 0.95]])
    centre = np.array([80.0, 80.0])
    shift = centre - matrix @ centre + [1.3, -0.8]
    before = _texture((160, 160)).astype(np.float32)
    after = _texture((160, 160), shift=shift, matrix=matrix).astype(np.float32)
    grid = patch_grid(7)
    points = np.array([[60.0, 70.0], [95.0, 85.0], [75.0, 100.0]])
    eye = np.broadcast_to(np.eye(2), (3, 2, 2)).copy()
    template = sample(before, points, eye, grid)
    truth = points @ matrix.T + shift
    start = truth + [[0.8, -0.6], [-0.7, 0.5], [0.4, 0.9]]
    x, A, corr = align(after, template, grid, start, eye, iterations=20)
    assert np.abs(x - truth).max() < 0.05
    assert np.abs(A - matrix).max() < 0.02
    assert corr.min() > 0.99


def test_forward_backward_check_marks_an_occluded_feature_lost():
    video = plane(frames=30, reliable=6, edge=0, turn_deg=10.0, seed=1)
    clean = track_affine(video.frames, video.uv[0])
    j = int(np.flatnonzero(clean.visible.all(axis=0))[0])   # a feature tracked throughout
    hidden = video.uv[15, j]
    occluded = plane(frames=30, reliable=6, edge=0, turn_deg=10.0, seed=1,
                     occluder=(15, hidden[0], hidden[1], 14))
    result = track_affine(occluded.frames, occluded.uv[0])
    assert result.visible[:15, j].all()
    assert not result.visible[15:, j].any()
    assert np.isnan(result.uv[15:, j]).all()
    # the features tracked throughout in the clean video and beyond the reach of the coarsest
    # pyramid level (a 15 px window at 1/4 scale) from the square stay tracked
    far = (np.linalg.norm(video.uv[15:] - hidden, axis=-1).min(axis=0) > 60) \
        & clean.visible.all(axis=0)
    assert far.sum() >= 2
    assert result.visible[:, far].all()
    error = np.linalg.norm(result.uv[:, far] - video.uv[:, far], axis=-1)
    assert error.max() < 0.3


def _hide(video, j, frames, half=14):
    """The video with feature j covered by a flat square in ``frames`` (it moves with it)."""
    out = video.frames.copy()
    for f in frames:
        x, y = np.round(video.uv[f, j]).astype(int)
        out[f, y - half:y + half + 1, x - half:x + half + 1] = 60
    return out


def test_redetect_finds_features_from_a_prediction_eight_pixels_off():
    video = plane(frames=20, reliable=6, edge=0, turn_deg=20.0, seed=1)
    f = 19
    A = np.broadcast_to(video.affine[f, :, :2], (6, 2, 2))
    rng = np.random.default_rng(0)
    off = rng.normal(size=(6, 2))
    off *= 8.0 / np.linalg.norm(off, axis=1, keepdims=True)
    x, A_fit, found = redetect(video.frames[f].astype(np.float32),
                               video.frames[0].astype(np.float32), video.uv[0],
                               video.uv[f] + off, A, patch_grid(7), radius_px=12, min_ncc=0.8)
    assert found.all()
    # the plane's texture is exact and noise-free: the fit is as good as align's own
    assert np.abs(x - video.uv[f]).max() < 0.05
    assert np.abs(A_fit - A).max() < 0.02
    # a search square that does not reach the feature finds nothing (or nothing near it)
    far = redetect(video.frames[f].astype(np.float32), video.frames[0].astype(np.float32),
                   video.uv[0], video.uv[f] + 5 * off, A, patch_grid(7), radius_px=12,
                   min_ncc=0.8)
    assert not far[2].any()


def test_a_feature_hidden_for_a_while_is_found_again_where_the_prediction_puts_it():
    video = plane(frames=30, reliable=6, edge=0, turn_deg=10.0, seed=1)
    clean = track_affine(video.frames, video.uv[0])
    j = int(np.flatnonzero(clean.visible.all(axis=0))[0])
    frames = _hide(video, j, range(10, 16))
    lost = track_affine(frames, video.uv[0])
    assert not lost.visible[10:16, j].any()
    # a prediction 3 px off the truth, the true warps, usable everywhere
    F, P = video.uv.shape[:2]
    prediction = (video.uv + 3.0, np.broadcast_to(video.affine[:, None, :, :2], (F, P, 2, 2)),
                  np.ones((F, P), bool))
    found = track_affine(frames, video.uv[0], prediction=prediction, search_px=8)
    assert not found.visible[10:16, j].any()     # hidden: the flat square matches nothing
    assert found.visible[16:, j].all()
    error = np.linalg.norm(found.uv[16:, j] - video.uv[16:, j], axis=-1)
    assert error.max() < 0.3
    # the features that were never lost are tracked as without the prediction
    others = clean.visible.all(axis=0) & (np.arange(P) != j) & lost.visible.all(axis=0)
    np.testing.assert_allclose(found.uv[:, others], lost.uv[:, others])


def test_a_prediction_of_the_wrong_shape_is_refused():
    video = plane(frames=5, reliable=3, edge=0, seed=1)
    with pytest.raises(SkelError, match="prediction"):
        track_affine(video.frames, video.uv[0], prediction=(video.uv, video.uv, video.uv))


def test_plain_pyramidal_lk_drifts_along_a_1d_texture():
    video = plane(frames=30, seed=0)
    uv, _ = pyramidal_lk(video.frames, video.uv[0])
    edge = video.kind == "edge"
    error = np.linalg.norm(uv - video.uv, axis=-1)
    assert np.median(error[:, ~edge].max(axis=0)) < 1.5
    assert error[:, edge].max(axis=0).min() > 3.0  # every edge feature: the aperture problem


def test_features_outside_the_image_are_refused():
    with pytest.raises(SkelError, match="outside the 160 x 120 image"):
        check_points([[10, 10], [165, 20]], 160, 120)
    frames = np.zeros((3, 120, 160), np.uint8)
    with pytest.raises(SkelError, match="outside"):
        track_affine(frames, [[-1.0, 5.0]])
    with pytest.raises(SkelError, match="uint8"):
        track_affine(frames.astype(float), [[10.0, 5.0]])
