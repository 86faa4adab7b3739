"""skel.import_shapes: basis shapes as shape keys, coefficients keyed (eq. 9)."""

from __future__ import annotations

import numpy as np
import pytest


@pytest.fixture(scope="module")
def shapes_files(tmp_path_factory):
    from shapes_pair import write_estimate_and_truth
    from skel.synth.nrsfm import face

    # the truth turned, mirrored and scaled, with noisy coefficients
    return write_estimate_and_truth(tmp_path_factory.mktemp("shapes"), "face",
                                    face(frames=12, seed=1).shapes, noise=0.02, scale=0.01,
                                    proper=False)


def test_shape_key_values_equal_the_coefficients(bpy, addon, shapes_files):
    import importlib

    est_path, truth_path, estimate, truth = shapes_files
    shapes = importlib.import_module(f"{addon.__name__}.skel_addon.shapes")
    assert bpy.ops.skel.import_shapes(filepath=str(est_path),
                                      truth=str(truth_path)) == {'FINISHED'}
    scene = bpy.context.scene
    est = bpy.data.objects["face_SHAPES estimate"]
    tru = bpy.data.objects["face_SHAPES truth"]
    assert [k.name for k in est.data.shape_keys.key_blocks] == ["Basis", "B1", "B2", "B3",
                                                                  "B4"]
    for f in (0, 5, 11):
        scene.frame_set(scene.frame_start + f)
        np.testing.assert_allclose(shapes.shape_key_values(est), estimate.coeffs[f], atol=1e-6)
        np.testing.assert_allclose(shapes.shape_key_values(tru), truth.coeffs[f], atol=1e-6)
        # Blender's own evaluation of the keys is eq. 9 (in metres)
        co = np.zeros((len(tru.data.vertices), 3))
        for kb in tru.data.shape_keys.key_blocks[1:]:
            co += kb.value * np.array([p.co for p in kb.data])
        np.testing.assert_allclose(co, truth.points[f] / 1000, atol=1e-6)
    assert tru.color[:3] == pytest.approx((0.9, 0.1, 0.1))
    assert est.color[:3] == pytest.approx((0.1, 0.35, 0.9))


def test_estimate_is_aligned_onto_the_truth(bpy, shapes_files):
    est_path, truth_path, _, truth = shapes_files
    bpy.ops.skel.import_shapes(filepath=str(est_path), truth=str(truth_path))
    scene = bpy.context.scene
    scene.frame_set(scene.frame_start + 4)
    est = bpy.data.objects["face_SHAPES estimate"]
    co = np.zeros((len(est.data.vertices), 3))
    for kb in est.data.shape_keys.key_blocks[1:]:
        co += kb.value * np.array([p.co for p in kb.data])
    assert np.abs(co * 1000 - truth.points[4]).mean() < 0.05 * np.ptp(truth.points[4])


def test_a_file_without_basis_is_cancelled_and_adds_nothing(bpy, tmp_path):
    path = tmp_path / "bad.npz"
    np.savez(path, points=np.zeros((2, 3, 3)))
    before = len(bpy.data.objects), len(bpy.data.collections)
    with pytest.raises(RuntimeError, match="basis"):
        bpy.ops.skel.import_shapes(filepath=str(path))
    assert (len(bpy.data.objects), len(bpy.data.collections)) == before


def test_failure_after_the_truth_leaves_nothing(bpy, addon, shapes_files, monkeypatch):
    import importlib

    est_path, truth_path, _, _ = shapes_files
    shapes = importlib.import_module(f"{addon.__name__}.skel_addon.shapes")
    real, calls = shapes._point_cloud_modifier, []

    def failing(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:   # the truth is built, the estimate fails
            raise RuntimeError("simulated failure")
        return real(*args, **kwargs)

    monkeypatch.setattr(shapes, "_point_cloud_modifier", failing)
    kinds = ("objects", "collections", "actions", "meshes", "node_groups")
    before = {k: len(getattr(bpy.data, k)) for k in kinds}
    with pytest.raises(RuntimeError, match="simulated failure"):
        bpy.ops.skel.import_shapes(filepath=str(est_path), truth=str(truth_path))
    assert {k: len(getattr(bpy.data, k)) for k in kinds} == before
