"""Bregler 2000 factorisation with one camera or a fixed rig (skel.nrsfm.bregler; eq. 9-14)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from skel.errors import SkelError
from skel.nrsfm.bregler import bregler
from skel.nrsfm.metrics import shape_error


def make(k=2, frames=120, points=30, cameras=1, seed=0, noise=0.0, scale=100.0):
    """A random rank-k linear shape model turning through 120 deg, seen by 1-2 cameras."""
    rng = np.random.default_rng(seed)
    B = rng.normal(size=(k, points, 3)) * np.r_[1.0, [0.3] * (k - 1)][:, None, None]
    phase = np.linspace(0, 6, frames)[:, None] * (1 + np.arange(k - 1)) + rng.uniform(0, 6, k - 1)
    l = np.c_[np.ones(frames), np.sin(phase)]
    X = np.einsum("fk,kpj->fpj", l, B)
    angles = np.c_[np.linspace(0, 120, frames), 30 * np.sin(np.linspace(0, 4, frames)),
                   np.linspace(-20, 20, frames)]
    R = Rotation.from_euler("yxz", angles, degrees=True).as_matrix()
    rig = [np.eye(3), Rotation.from_euler("y", 80, degrees=True).as_matrix()][:cameras]
    uv = np.stack([scale * np.einsum("ij,fjk,fpk->fpi", C[:2], R, X) + 300.0 for C in rig])
    return uv + rng.normal(scale=noise, size=uv.shape), X


def error(result, truth, scale=100.0):
    """Akhter's error with the estimate brought to the truth's units (first camera's scale)."""
    own = np.linalg.norm(result.rotations[0], axis=-1).mean()
    return shape_error(result.points * own / scale, truth)


@pytest.mark.parametrize("k, cameras", [(1, 1), (2, 1), (3, 1), (2, 2)])
def test_noise_free_shapes_are_recovered_exactly(k, cameras):
    uv, X = make(k=k, cameras=cameras)
    result = bregler(uv, k=k)
    assert error(result, X) < 1e-8
    assert result.residual_px < 1e-8
    np.testing.assert_allclose(result.reproject(), uv, atol=1e-7)


def test_rotations_are_scaled_orthographic_and_the_rig_is_fixed():
    uv, _ = make(k=2, cameras=2, noise=0.05)
    result = bregler(uv, k=2)
    rows = result.rotations
    gram = rows @ np.swapaxes(rows, -1, -2)
    norm = gram[..., 0, 0]
    np.testing.assert_allclose(gram[..., 1, 1], norm, rtol=1e-10)
    np.testing.assert_allclose(gram[..., 0, 1], 0.0, atol=1e-10 * norm.max())
    # the rig: complete each camera's rows to a rotation; C_1 R_f (C_0 R_f)^T is constant
    def complete(r):
        r = r / np.linalg.norm(r, axis=-1, keepdims=True)
        return np.concatenate([r, np.cross(r[..., 0, :], r[..., 1, :])[..., None, :]], -2)
    relative = complete(rows[1]) @ np.swapaxes(complete(rows[0]), -1, -2)
    np.testing.assert_allclose(relative, np.broadcast_to(relative[0], relative.shape),
                               atol=1e-9)


def test_noise_gives_an_error_of_the_noise_order():
    # 0.1 px on shapes of ~100 px: the 3D error (in units of the shapes' spread) is of the
    # order of the noise over the spread, ~1e-3; far below the error of a rigid (K=1) model
    uv, X = make(k=2, noise=0.1)
    assert error(bregler(uv, k=2), X) < 0.01
    assert error(bregler(uv, k=1), X) > 0.05


def test_missing_entries_weigh_nothing():
    uv, X = make(k=2, seed=3)
    visible = np.random.default_rng(4).random(uv.shape[:3]) > 0.2
    uv_missing = np.where(visible[..., None], uv, np.nan)
    result = bregler(uv_missing, visible, k=2)
    assert error(result, X) < 1e-6
    assert np.isfinite(result.points).all()


def test_two_cameras_beat_one_under_noise():
    uv, X = make(k=3, cameras=2, noise=0.3, seed=5)
    one = error(bregler(uv[:1], k=3), X)
    two = error(bregler(uv, k=3), X)
    assert two < one


def test_the_shapes_follow_the_linear_model():
    uv, _ = make(k=3, noise=0.05)
    result = bregler(uv, k=3)
    shapes = result.shapes
    np.testing.assert_allclose(np.einsum("fk,kpj->fpj", shapes.coeffs, shapes.basis),
                               shapes.points, atol=1e-9)
    assert result.history[-1] <= result.history[0]


@pytest.mark.parametrize("change, field, message", [
    ({"k": 11}, "basis", "at least 3K = 33 points"),
    ({"k": 0}, "basis", "positive integer"),
    ({"init": "magic"}, "init", "'best', 'bregler' or 'rigid'"),
])
def test_bad_arguments_are_a_clear_error(change, field, message):
    uv, _ = make(k=1)
    with pytest.raises(SkelError, match=message) as info:
        bregler(uv, **{"k": 1, **change})
    assert info.value.field == field


def test_degenerate_tracks_are_a_clear_error():
    uv, _ = make(k=1)
    with pytest.raises(SkelError, match="no 'visible' mask"):
        bregler(np.where(np.arange(30) == 3, np.nan, uv[0, ..., 0])[..., None].repeat(2, -1),
                k=1)
    visible = np.ones(uv.shape[:3], dtype=bool)
    visible[0, 7] = False
    with pytest.raises(SkelError, match="frame 7 has no visible point") as info:
        bregler(uv, visible, k=1)
    assert info.value.field == "visible"
    with pytest.raises(SkelError, match="at least 2 frames"):
        bregler(uv[:, :1], k=1)


def _scene_error(result, truth):
    true_scale = np.linalg.norm(truth.rotations[0], axis=-1).mean()
    own = np.linalg.norm(result.rotations[0], axis=-1).mean()
    return shape_error(result.points * own / true_scale, truth.points)


def test_the_table_2_trend_on_the_synthetic_torso():
    # The paper's Table 2: the error falls as K approaches the true K (4 for the torso), far
    # below a rigid fit; a second camera of the rig helps where one camera's K is too small.
    from skel.synth.nrsfm import scene

    one = scene("torso", cameras=1, noise_px=0.5, frames=100, seed=0)
    two = scene("torso", cameras=2, noise_px=0.5, frames=100, seed=0)
    e1 = [_scene_error(bregler(one.uv, one.visible, k=k), one) for k in (1, 2, 4)]
    e2 = _scene_error(bregler(two.uv, two.visible, k=2), two)
    assert e1[2] < e1[1] < e1[0]
    assert e1[2] < 0.1 * e1[0]
    assert e2 < 0.5 * e1[1]


def test_pixel_units_only_scale_the_shapes():
    # Every tolerance and ridge is relative: tracks in other units give the same cameras and
    # shapes scaled by the same factor (to rounding).
    uv, _ = make(k=2, noise=0.1)
    a, b = bregler(uv, k=2), bregler(10.0 * uv, k=2)
    np.testing.assert_allclose(b.points, 10.0 * a.points, atol=1e-8 * np.abs(b.points).max())
    np.testing.assert_allclose(b.rotations, a.rotations, atol=1e-8)
    assert b.residual_px == pytest.approx(10.0 * a.residual_px, rel=1e-8)
