"""The synthetic non-rigid scenes of skel.synth.nrsfm: shoe, torso and face seen by one or two
scaled orthographic cameras."""

import dataclasses

import numpy as np
import pytest

from skel.errors import SkelError
from skel.nrsfm.common import check_tracks, project, to_matrix
from skel.synth.nrsfm import (GRAZING_DEG, K_TRUE, SCENES, NrsfmScene, face, scene, shoe,
                              torso)
from skel.types import Shapes

FAST = dict(frames=60)


def full_rotations(rows):
    """Scaled orthographic rows (..., 2, 3) -> the rotations (..., 3, 3) they come from."""
    r = rows / np.linalg.norm(rows, axis=-1, keepdims=True)
    return np.concatenate([r, np.cross(r[..., 0, :], r[..., 1, :])[..., None, :]], axis=-2)


@pytest.mark.parametrize("cameras", [1, 2])
@pytest.mark.parametrize("name", SCENES)
def test_shapes_and_dtypes(name, cameras):
    s = scene(name, cameras=cameras, **FAST)
    assert isinstance(s, NrsfmScene) and s.name == name
    C, F, P, K = cameras, 60, s.tracks.n_points, K_TRUE[name]
    assert 60 <= P <= 120 and s.k == K and s.image_size == (640, 480)
    assert s.uv.shape == (C, F, P, 2) and s.uv.dtype == np.float64
    assert s.visible.shape == (C, F, P) and s.visible.dtype == bool and s.visible.all()
    assert s.points.shape == (F, P, 3) and s.basis.shape == (K, P, 3)
    assert s.coeffs.shape == (F, K)
    assert s.rotations.shape == (C, F, 2, 3) and s.translations.shape == (C, F, 2)
    assert s.normals.shape == (F, P, 3)
    np.testing.assert_allclose(np.linalg.norm(s.normals, axis=-1), 1.0, atol=1e-12)
    assert (s.tracks.n_cameras, s.tracks.n_frames, s.tracks.n_points) == (C, F, P)
    assert isinstance(s.shapes, Shapes) and s.shapes.k == K
    assert s.params["name"] == name and len(s.params["modes"]) == K - 1
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.k = 1
    # the tracks pass the factorisations' own checks
    uv, visible = check_tracks(s.uv, s.visible, k=s.k)
    assert uv.shape == s.uv.shape


def test_default_sizes():
    assert [scene(n, frames=2).tracks.n_points for n in SCENES] == [100, 100, 80]
    assert shoe(frames=2, points=64).tracks.n_points == 64
    assert face().tracks.n_frames == 300


@pytest.mark.parametrize("name", SCENES)
def test_the_linear_model_is_exact(name):
    s = scene(name, **FAST)
    np.testing.assert_allclose(s.points, np.einsum("fk,kpj->fpj", s.coeffs, s.basis),
                               rtol=0, atol=1e-10)
    np.testing.assert_array_equal(s.coeffs[:, 0], 1.0)
    # rest shape and modes centred, so every frame's shape is centred
    np.testing.assert_allclose(s.basis.mean(axis=1), 0.0, atol=1e-10)
    np.testing.assert_allclose(s.points.mean(axis=1), 0.0, atol=1e-10)
    # the deformations are sizeable: each mode moves some point by 2-25 % of the object size
    size = np.ptp(s.basis[0], axis=0).max()
    for j in range(1, s.k):
        moved = np.linalg.norm(s.coeffs[:, j, None, None] * s.basis[j], axis=-1).max()
        assert 0.02 * size < moved < 0.25 * size, (j, moved, size)


@pytest.mark.parametrize("name", SCENES)
def test_coefficients_and_motion_are_smooth_and_rotations_large(name):
    s = scene(name, frames=300)
    step = np.abs(np.diff(s.coeffs, axis=0)).max(axis=0)
    span = np.ptp(s.coeffs, axis=0)
    assert np.all(span[1:] > 0.5) and np.all(step[1:] < 0.1 * span[1:])
    assert np.abs(np.diff(s.rotations, axis=1)).max() < 0.05 * np.abs(s.rotations).max()
    yaw = s.params["euler_ZXY_deg"][:, 0]
    assert np.ptp(yaw) > 120.0  # +-70 deg about the vertical by default


@pytest.mark.parametrize("name", SCENES)
def test_projection_identity_on_visible_entries(name):
    s = scene(name, cameras=2, self_occlusion=True, missing=0.1, **FAST)
    model = project(s.rotations, s.points, s.translations)
    np.testing.assert_allclose(s.uv[s.visible], model[s.visible], rtol=0, atol=1e-9)
    assert np.isnan(s.uv[~s.visible]).all()
    np.testing.assert_allclose(s.reproject(), model, rtol=0, atol=1e-9)


@pytest.mark.parametrize("name", SCENES)
def test_rotation_rows_are_orthogonal_with_equal_norm(name):
    s = scene(name, cameras=2, **FAST)
    r0, r1 = s.rotations[..., 0, :], s.rotations[..., 1, :]
    n0, n1 = np.linalg.norm(r0, axis=-1), np.linalg.norm(r1, axis=-1)
    np.testing.assert_allclose(np.sum(r0 * r1, axis=-1), 0.0, atol=1e-12 * n0.max() ** 2)
    np.testing.assert_allclose(n0, n1, rtol=1e-12)
    # the scale follows the depth a little (weak perspective), about 1 px per mm here
    assert 0.5 < n0.min() and n0.max() / n0.min() < 1.1


def test_the_second_camera_is_a_fixed_rig():
    s = torso(cameras=2, rig_deg=85.0, **FAST)
    Q = full_rotations(s.rotations)
    relative = Q[1] @ np.transpose(Q[0], (0, 2, 1))
    np.testing.assert_allclose(relative, relative[:1].repeat(len(relative), 0), atol=1e-12)
    R_cam = s.params["R_camera_world"]
    np.testing.assert_allclose(relative[0], R_cam[1] @ R_cam[0].T, atol=1e-12)
    angle = np.degrees(np.arccos((np.trace(relative[0]) - 1) / 2))
    assert 80.0 < angle < 95.0
    # the rig turns about the vertical: both optical axes are near horizontal
    assert abs(R_cam[0, 2, 2]) < 1e-12 and abs(R_cam[1, 2, 2]) < np.sin(np.radians(11))
    np.testing.assert_allclose(Q[0], np.einsum("ij,fjk->fik", R_cam[0],
                                               s.params["R_world_object"]), atol=1e-12)


@pytest.mark.parametrize("name", SCENES)
def test_rank_of_the_centred_measurement_matrix_is_3k(name):
    s = scene(name, **FAST)
    W = to_matrix(s.uv)
    assert W.shape == (2 * 60, s.tracks.n_points)
    sv = np.linalg.svd(W - W.mean(axis=1, keepdims=True), compute_uv=False)
    K = s.k
    assert sv[3 * K - 1] > 1e-6 * sv[0], sv[:3 * K + 1] / sv[0]
    assert sv[3 * K] < 1e-11 * sv[0], sv[:3 * K + 1] / sv[0]


@pytest.mark.parametrize("k", [1, 2])
def test_fewer_basis_shapes_keep_the_largest_modes(k):
    full, part = face(**FAST), face(k=k, **FAST)
    assert part.k == k and part.basis.shape[0] == k
    np.testing.assert_array_equal(part.basis, full.basis[:k])
    np.testing.assert_array_equal(part.coeffs, full.coeffs[:, :k])
    W = to_matrix(part.uv)
    sv = np.linalg.svd(W - W.mean(axis=1, keepdims=True), compute_uv=False)
    assert sv[3 * k - 1] > 1e-6 * sv[0] and sv[3 * k] < 1e-11 * sv[0]
    if k == 1:  # rigid
        np.testing.assert_allclose(part.points, part.points[:1].repeat(60, 0), atol=1e-12)


def test_random_missing_entries_about_as_asked():
    s = torso(missing=0.2, cameras=2, frames=100)
    assert s.visible.mean() == pytest.approx(0.8, abs=0.015)
    assert s.params["visible_fraction"] == pytest.approx(s.visible.mean())


def test_block_occlusion_is_a_run_of_frames_for_a_group_of_points():
    s = shoe(block_frames=0.2, block_points=0.25, cameras=2, frames=100)
    assert len(s.params["blocks"]) == 2
    for block in s.params["blocks"]:
        c, (start, stop), group = block["camera"], block["frames"], block["points"]
        assert stop - start == 20 and len(group) == 25
        hidden = ~s.visible[c]
        assert hidden.sum() == 20 * 25
        assert hidden[start:stop][:, group].all()
        # a spatially compact group: closer to each other than points are on average
        rest = s.basis[0]
        d_group = np.linalg.norm(rest[group, None] - rest[None, group], axis=-1).mean()
        d_all = np.linalg.norm(rest[:, None] - rest[None], axis=-1).mean()
        assert d_group < 0.6 * d_all
    assert s.visible.mean() == pytest.approx(1 - 0.2 * 0.25)


@pytest.mark.parametrize("name", SCENES)
def test_self_occlusion_hides_the_points_facing_away(name):
    s = scene(name, cameras=2, self_occlusion=True, **FAST)
    # the optical axis in the object frame, from the camera rows alone
    view = full_rotations(s.rotations)[..., 2, :]
    facing = -np.einsum("cfk,fpk->cfp", view, s.normals)
    np.testing.assert_array_equal(s.visible, facing > np.cos(np.radians(GRAZING_DEG)))
    assert 0.2 < s.visible.mean() < 0.85


def test_the_front_faces_camera_zero_and_up_is_up():
    s = face(rotation_deg=0.0, tilt_deg=0.0, self_occlusion=True, frames=5)
    assert s.visible.mean() > 0.95
    uv, z = s.uv[0, 0], s.points[0, :, 2]
    assert uv[z > 40, 1].mean() < uv[z < -40, 1].mean()  # the forehead above the chin
    s = shoe(rotation_deg=0.0, tilt_deg=0.0, frames=5)
    uv, x = s.uv[0, 0], s.points[0, :, 0]
    assert uv[x > 80, 0].mean() > uv[x < -80, 0].mean()  # side view, toe to the right


def test_pixel_noise():
    clean, noisy = face(**FAST), face(noise_px=0.7, **FAST)
    np.testing.assert_array_equal(clean.points, noisy.points)
    np.testing.assert_array_equal(clean.rotations, noisy.rotations)
    assert np.std(noisy.uv - clean.uv) == pytest.approx(0.7, rel=0.05)


@pytest.mark.parametrize("name", SCENES)
def test_deterministic_from_the_seed(name):
    options = dict(cameras=2, noise_px=0.5, missing=0.1, self_occlusion=True,
                   block_frames=0.1, block_points=0.1, **FAST)
    a, b, c = (scene(name, seed=seed, **options) for seed in (3, 3, 4))
    for attr in ("uv", "visible", "points", "basis", "coeffs", "rotations", "translations",
                 "normals"):
        np.testing.assert_array_equal(getattr(a, attr), getattr(b, attr))
    assert not np.allclose(a.points, c.points)
    assert not np.array_equal(a.visible, c.visible)
    # occlusion and noise draw from their own streams: the geometry does not depend on them
    plain = scene(name, seed=3, cameras=2, **FAST)
    np.testing.assert_array_equal(plain.points, a.points)
    np.testing.assert_array_equal(plain.rotations, a.rotations)


@pytest.mark.parametrize("options", [dict(), dict(cameras=2, rotation_deg=90.0, tilt_deg=30.0),
                                     dict(fill=1.0, cameras=2, seed=7)])
@pytest.mark.parametrize("name", SCENES)
def test_points_lie_within_the_image(name, options):
    s = scene(name, **{**FAST, **options})
    uv = s.reproject()
    assert uv.min() >= 0 and (uv[..., 0].max() <= 640) and (uv[..., 1].max() <= 480)
    # and fill a good part of it
    extent = np.ptp(uv, axis=2).max(axis=-1)  # (C, F): the larger side of the bounding box
    assert np.median(extent) > 0.4 * 480


def test_scene_dispatches_to_the_makers():
    for make, name in ((shoe, "shoe"), (torso, "torso"), (face, "face")):
        np.testing.assert_array_equal(scene(name, seed=2, frames=10).uv,
                                      make(seed=2, frames=10).uv)
    assert shoe(bend_deg=20.0, frames=10).params["bend_deg"] == 20.0


@pytest.mark.parametrize("call, field", [
    (lambda: scene("hand"), "name"),
    (lambda: scene("shoe", k=0), "k"),
    (lambda: scene("shoe", k=4), "k"),
    (lambda: face(k=-1), "k"),
    (lambda: torso(k=2.5), "k"),
    (lambda: shoe(points=0), "points"),
    (lambda: shoe(points=-5), "points"),
    (lambda: shoe(frames=0), "frames"),
    (lambda: torso(frames=-3), "frames"),
    (lambda: face(cameras=3), "cameras"),
    (lambda: face(missing=1.0), "missing"),
    (lambda: face(missing=-0.1), "missing"),
    (lambda: shoe(block_frames=1.5), "block_frames"),
    (lambda: shoe(block_points=-0.2), "block_points"),
    (lambda: torso(noise_px=-1.0), "noise_px"),
    (lambda: torso(fill=0.0), "fill"),
    (lambda: shoe(bend_deg=0.0), "bend_deg"),
    (lambda: face(image_size=(0, 480)), "image_size"),
    (lambda: face(colour="red"), "colour"),
])
def test_bad_arguments_name_the_argument(call, field):
    with pytest.raises(SkelError) as info:
        call()
    assert info.value.field == field
    assert field in str(info.value)
