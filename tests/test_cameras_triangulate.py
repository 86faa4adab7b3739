"""Triangulation: exact on noise-free data with distortion, NaN below two cameras, the
reprojection error follows the noise, and a subset of cameras per point works."""

from __future__ import annotations

import numpy as np
import pytest

from skel.cameras.triangulate import triangulate
from skel.errors import SkelError
from skel.synth.cameras import rig, shoe_tracks


@pytest.fixture(scope="module")
def scene():
    cameras = rig(4, seed=1)
    return cameras, shoe_tracks(cameras, frames=40, points=30, seed=2, shuffle=False)


def test_noise_free_points_are_recovered_to_1e_6_mm(scene):
    cameras, rt = scene
    result = triangulate(cameras, rt.uv, rt.visible)
    ok = result.n_cameras >= 2
    assert ok.mean() > 0.5
    assert np.abs(result.xyz[ok] - rt.xyz[ok]).max() < 1e-6
    assert np.nanmax(result.reprojection_px) < 1e-6


def test_fewer_than_two_cameras_give_nan(scene):
    cameras, rt = scene
    result = triangulate(cameras, rt.uv, rt.visible)
    one = rt.visible.sum(axis=0) < 2
    assert one.any()
    assert np.isnan(result.xyz[one]).all() and np.isnan(result.reprojection_px[one]).all()
    np.testing.assert_array_equal(result.n_cameras, rt.visible.sum(axis=0))


def test_any_two_cameras_suffice():
    cameras = rig(3, seed=5)
    X = np.random.default_rng(0).uniform(-100, 100, (1, 6, 3)) + [0, 0, 150]
    uv = np.stack([c.project(X) for c in cameras])
    vis = np.ones(uv.shape[:3], bool)
    vis[0, 0, :2] = False          # points 0-1 from cameras 1-2, points 2-3 from 0-2
    vis[1, 0, 2:4] = False
    result = triangulate(cameras, uv, vis)
    np.testing.assert_allclose(result.xyz, X, atol=1e-6)
    np.testing.assert_array_equal(result.n_cameras[0], [2, 2, 2, 2, 3, 3])


def test_reprojection_error_follows_pixel_noise(scene):
    cameras, rt = scene
    sigma = 0.5
    noisy = rt.uv + np.random.default_rng(3).normal(0, sigma, rt.uv.shape)
    result = triangulate(cameras, noisy, rt.visible)
    n = result.n_cameras[result.n_cameras >= 2]
    e = result.reprojection_px[result.n_cameras >= 2]
    # per camera, the residual keeps 2 - 3/n of its 2 degrees of freedom: E[e^2] = s^2 (2 - 3/n)
    expected = np.sqrt(np.mean(sigma ** 2 * (2 - 3 / n)))
    assert abs(np.sqrt(np.mean(e ** 2)) / expected - 1) < 0.1


def test_camera_count_must_match_the_rig(scene):
    cameras, rt = scene
    with pytest.raises(SkelError, match="3 cameras but the rig has 4"):
        triangulate(cameras, rt.uv[:3], rt.visible[:3])


def test_no_points_give_empty_results():
    """Matching may find no feature in common: zero points triangulate to zero points."""
    cameras = rig(2, seed=5)
    assert cameras[0].project(np.zeros((3, 0, 3))).shape == (3, 0, 2)
    result = triangulate(cameras, np.zeros((2, 3, 0, 2)), np.zeros((2, 3, 0), bool))
    assert result.xyz.shape == (3, 0, 3) and result.n_cameras.shape == (3, 0)
