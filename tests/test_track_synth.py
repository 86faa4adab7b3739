"""The synthetic videos of skel.synth.video: rasterisation, truth and textures."""

from __future__ import annotations

import numpy as np

from skel.pipeline.track import classify
from skel.synth.video import rasterize, video


def test_rasterize_keeps_the_nearest_triangle_and_exact_barycentric_weights():
    xy = np.array([[2.0, 2.0], [30.0, 4.0], [6.0, 28.0], [0.0, 0.0], [40.0, 0.0], [0.0, 40.0]])
    # the second triangle lies behind the first
    depth = np.array([1.0, 1.0, 1.0, 5.0, 5.0, 5.0])
    tris = np.array([[3, 4, 5], [0, 1, 2]])
    tri, w = rasterize(xy, depth, tris, 48, 48)
    yy, xx = np.mgrid[0:48, 0:48]
    inside_front = tri == 1
    assert inside_front.sum() > 200 and (tri[0, 0] == 0) and (tri[47, 47] == -1)
    # every covered pixel centre is the weighted sum of its triangle's corners
    covered = tri >= 0
    corners = xy[tris[tri[covered]]]
    back = np.einsum("nj,njd->nd", w[covered], corners)
    np.testing.assert_allclose(back, np.stack([xx[covered], yy[covered]], 1), atol=1e-9)
    np.testing.assert_allclose(w[covered].sum(axis=1), 1.0, atol=1e-12)


def test_video_truth_and_textures_sit_at_the_features():
    a = video("torso", frames=3, reliable=8, edge=8, seed=2)
    b = video("torso", frames=3, reliable=8, edge=8, seed=2)
    assert a.frames.shape == (1, 3, 480, 640) and a.frames.dtype == np.uint8
    np.testing.assert_array_equal(a.frames, b.frames)                 # deterministic
    np.testing.assert_allclose(a.uv, a.scene.reproject()[:, :, a.index])
    assert a.visible[:, 0].all()                                      # picked facing camera 0
    assert ((a.uv >= 0) & (a.uv <= [639, 479])).all()
    assert list(a.kind) == ["reliable"] * 8 + ["edge"] * 8
    # the patterns are where the truth says: 2D texture at reliable features, 1D at edges
    kind = classify(a.frames[0, 0], a.uv[0, 0], window=11)
    assert (kind == a.kind)[a.reliable].mean() >= 0.85
    assert (kind == a.kind)[~a.reliable].mean() >= 0.6
