"""Reconstruction surfaces: one triangulation (skel.nrsfm.surface) kept through the frames, its
vertices at each frame's points, the estimate with the truth's faces."""

from __future__ import annotations

import importlib
from types import SimpleNamespace

import numpy as np
import pytest


@pytest.fixture(scope="module")
def shoe_files(tmp_path_factory):
    from shapes_pair import write_estimate_and_truth
    from skel.synth.nrsfm import scene

    # the truth turned and scaled, with noisy coefficients
    return write_estimate_and_truth(tmp_path_factory.mktemp("surface"), "shoe",
                                    scene("shoe", frames=10).shapes, noise=0.05, scale=0.02,
                                    proper=True)


def _evaluated(bpy, obj) -> np.ndarray:
    """World positions (P, 3) in m of the evaluated vertices of ``obj`` now."""
    depsgraph = bpy.context.evaluated_depsgraph_get()
    mesh = obj.evaluated_get(depsgraph).data
    co = np.empty(len(mesh.vertices) * 3, dtype=np.float32)
    mesh.vertices.foreach_get("co", co)
    M = np.array(obj.matrix_world)
    return co.reshape(-1, 3).astype(np.float64) @ M[:3, :3].T + M[:3, 3]


def test_surfaces_follow_the_points_frame_by_frame_with_the_truths_faces(bpy, addon,
                                                                         shoe_files):
    from skel.nrsfm.surface import surface_faces
    from skel.pipeline.shapes import align_to

    est_path, truth_path, estimate, truth = shoe_files
    shapes = importlib.import_module(f"{addon.__name__}.skel_addon.shapes")
    units = importlib.import_module(f"{addon.__name__}.skel_addon.units")
    assert bpy.ops.skel.import_shapes(filepath=str(est_path),
                                      truth=str(truth_path)) == {'FINISHED'}
    scene = bpy.context.scene
    est = bpy.data.objects["shoe_SHAPES estimate surface"]
    tru = bpy.data.objects["shoe_SHAPES truth surface"]
    assert bpy.data.objects["shoe_SHAPES estimate"]["skel_surface"] == est.name
    assert bpy.data.objects["shoe_SHAPES truth"]["skel_surface"] == tru.name
    expected = surface_faces(truth.points)
    assert len(expected) == 196                  # the shoe's 100 points, closed
    for obj in (est, tru):
        assert obj["skel_kind"] == "shapes_surface"
        assert len(obj.data.polygons) == len(expected)
        np.testing.assert_array_equal(shapes.mesh_faces(obj.data), expected)
        assert all(p.use_smooth for p in obj.data.polygons)
        assert obj.users_collection[0].name == "shoe_SHAPES"
    aligned = align_to(estimate, truth).points
    for f in (0, 4, 9):
        scene.frame_set(scene.frame_start + f)
        np.testing.assert_allclose(_evaluated(bpy, tru), truth.points[f] / units.MM_PER_M,
                                   atol=1e-6)
        np.testing.assert_allclose(_evaluated(bpy, est), aligned[f] / units.MM_PER_M,
                                   atol=1e-6)
    # colours: the truth's surface a transparent veil, the estimate's opaque, in every engine
    assert tru.color[3] < 1.0 and est.color[3] == 1.0
    assert tru.active_material.diffuse_color[3] < 1.0
    assert est.color[:3] == pytest.approx(est.active_material.diffuse_color[:3])
    # the points keep their colour in EEVEE and Cycles too: a material set on the point cloud
    for name, rgba in (("shoe_SHAPES estimate", shapes.ESTIMATE_RGBA),
                       ("shoe_SHAPES truth", shapes.TRUTH_RGBA)):
        group = bpy.data.objects[name].modifiers["Skel points"].node_group
        node = next(n for n in group.nodes if n.bl_idname == 'GeometryNodeSetMaterial')
        bsdf = node.inputs["Material"].default_value.node_tree.nodes["Principled BSDF"]
        assert bsdf.inputs["Base Color"].default_value[:3] == pytest.approx(rgba[:3])


def test_an_estimate_alone_is_triangulated_from_its_own_points(bpy, shoe_files):
    from skel.nrsfm.surface import surface_faces

    est_path, _, estimate, _ = shoe_files
    assert bpy.ops.skel.import_shapes(filepath=str(est_path)) == {'FINISHED'}
    surface = bpy.data.objects["shoe_SHAPES estimate surface"]
    assert len(surface.data.polygons) == len(surface_faces(estimate.points))
    scene = bpy.context.scene
    scene.frame_set(scene.frame_start + 7)
    np.testing.assert_allclose(_evaluated(bpy, surface), estimate.points[7] / 1000, atol=1e-6)


def test_a_failure_after_the_truth_leaves_no_surface_or_material(bpy, addon, shoe_files,
                                                                 monkeypatch):
    est_path, truth_path, _, _ = shoe_files
    shapes = importlib.import_module(f"{addon.__name__}.skel_addon.shapes")
    real, calls = shapes._add_surface, []

    def failing(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:   # the truth is built, the estimate's surface fails
            raise RuntimeError("simulated failure")
        return real(*args, **kwargs)

    monkeypatch.setattr(shapes, "_add_surface", failing)
    kinds = ("objects", "collections", "actions", "meshes", "node_groups", "materials")
    before = {k: len(getattr(bpy.data, k)) for k in kinds}
    with pytest.raises(RuntimeError, match="simulated failure"):
        bpy.ops.skel.import_shapes(filepath=str(est_path), truth=str(truth_path))
    assert {k: len(getattr(bpy.data, k)) for k in kinds} == before


def test_a_shapes_video_shows_the_shaded_surfaces(bpy, addon, shoe_files, tmp_path):
    """`skel render SHAPES.npz --truth ...`: one Workbench frame, the surfaces lit."""
    est_path, truth_path, _, _ = shoe_files
    batch = importlib.import_module(f"{addon.__name__}.skel_addon.batch")
    args = SimpleNamespace(scene=est_path, out=tmp_path / "shoe.mp4", engine="workbench",
                           views="anterior,lateral", frames="1-1", size="160x120",
                           method=None, truth=truth_path, cache=None, no_blend=True,
                           overwrite=False)
    scene, kind = batch.build_scene(bpy, args)
    assert kind == "shapes"
    assert scene.display.shading.light == 'STUDIO'
    surfaces = [o for o in scene.objects if o.get("skel_kind") == "shapes_surface"]
    assert sorted(o.name for o in surfaces) == ["shoe_SHAPES estimate surface",
                                                "shoe_SHAPES truth surface"]
    settings = scene.render.image_settings
    if hasattr(settings, "media_type"):
        settings.media_type = 'IMAGE'
    settings.file_format = 'PNG'
    still = tmp_path / "shoe.png"
    scene.render.filepath = str(still)
    scene.frame_set(scene.frame_start)
    bpy.ops.render.render(write_still=True, scene=scene.name)
    image = bpy.data.images.load(str(still))
    pixels = np.array(image.pixels[:]).reshape(image.size[1], image.size[0], 4)[..., :3]
    # the pale blue of the estimate's surface, shaded: a spread of blues, not one flat colour
    r, g, b = pixels[..., 0], pixels[..., 1], pixels[..., 2]
    blue = (b > r + 0.1) & (b > g + 0.05)
    assert blue.mean() > 0.05
    assert np.std(b[blue]) > 0.02
