"""skel.import_chains / skel.set_method: the Table 1 chain as keyed, parented empties."""

from __future__ import annotations

import numpy as np
import pytest

TOL_M = 2e-6   # keys are float32: ~1e-7 m per link, five links and a mesh at ~0.5 m


@pytest.fixture(scope="module")
def chains_npz(tmp_path_factory):
    from skel.pipeline.chains import write_study
    from skel.synth.samples import knee_flexion_study

    study = knee_flexion_study(duration_s=1.0, rate_hz=20.0, mri_scale=0.3)
    path = tmp_path_factory.mktemp("chains") / "knee_CHAINS.npz"
    write_study(path, study)
    return path, study


def metres(T):
    T = np.array(T, dtype=float)
    T[:3, 3] /= 1000.0
    return T


def test_links_are_named_and_parented_from_the_lab_to_the_meshes(bpy, chains_npz):
    path, study = chains_npz
    assert bpy.ops.skel.import_chains(filepath=str(path)) == {'FINISHED'}
    root = bpy.data.objects["knee_flexion"]
    assert root.parent is None and root["skel_kind"] == "chain_study"
    for segment in ("thigh", "shank"):
        names = [name for name, _ in study.chains["rigid"][segment].links]
        parent = root
        for name in reversed(names):
            obj = bpy.data.objects[f"{segment}: {name}"]
            assert obj.parent == parent, obj.name
            assert obj.rotation_mode == 'QUATERNION'
            parent = obj
        meshes = [o for o in parent.children if o.type == 'MESH']
        assert {m.name for m in meshes} == {f"{segment} {m.name}" for m in study.meshes[segment]}
    assert bpy.data.objects["thigh femur"].color[:3] == pytest.approx((0.10, 0.35, 0.90))


@pytest.mark.parametrize("method", ["rigid", "pct", "interval", "factor"])
def test_bone_world_matrix_equals_the_composed_chain_in_metres(bpy, chains_npz, method):
    path, study = chains_npz
    bpy.ops.skel.import_chains(filepath=str(path))
    assert bpy.ops.skel.set_method(method=method) == {'FINISHED'}
    scene = bpy.context.scene
    n = len(study.time)
    for segment, bone in (("thigh", "thigh femur"), ("shank", "shank tibia")):
        composed = study.chains[method][segment].compose().matrix
        for sample in (0, n // 2, n - 1):
            scene.frame_set(scene.frame_start + sample)
            got = np.array(bpy.data.objects[bone].matrix_world)
            np.testing.assert_allclose(got, metres(composed[sample]), atol=TOL_M,
                                       err_msg=f"{method} {segment} sample {sample}")


def test_switching_method_swaps_actions_without_new_objects(bpy, chains_npz):
    path, study = chains_npz
    bpy.ops.skel.import_chains(filepath=str(path))
    counts = (len(bpy.data.objects), len(bpy.data.actions))
    link = bpy.data.objects["thigh: MoCap bone(t) -> MoCap global(t)"]
    seen = set()
    for method in ("pct", "factor", "rigid"):
        bpy.ops.skel.set_method(method=method)
        seen.add(link.animation_data.action.name)
    assert len(seen) == 3
    assert (len(bpy.data.objects), len(bpy.data.actions)) == counts
    with pytest.raises(RuntimeError, match="(?i)no chain"):
        # an empty scene has no chain to switch
        bpy.ops.wm.read_homefile(app_template="")
        bpy.ops.skel.set_method(method="pct")


def test_muting_a_link_shows_its_effect(bpy, chains_npz, fcurves):
    path, study = chains_npz
    bpy.ops.skel.import_chains(filepath=str(path))
    scene = bpy.context.scene
    scene.frame_set(scene.frame_start + len(study.time) // 2)
    bone = bpy.data.objects["thigh femur"]
    before = np.array(bone.matrix_world)
    link = bpy.data.objects["thigh: MoCap deformed(t) -> MoCap bone(t)"]
    for fcurve in fcurves(link):
        fcurve.mute = True
    link.location, link.rotation_quaternion = (0, 0, 0), (1, 0, 0, 0)
    scene.frame_set(scene.frame_current)
    assert np.abs(np.array(bone.matrix_world) - before).max() > 1e-4


def test_saved_blend_reloads_with_every_method(bpy, chains_npz, tmp_path):
    path, study = chains_npz
    bpy.ops.skel.import_chains(filepath=str(path))
    blend = tmp_path / "chains.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    bpy.ops.wm.open_mainfile(filepath=str(blend))
    assert bpy.ops.skel.set_method(method="interval") == {'FINISHED'}
    scene = bpy.context.scene
    scene.frame_set(scene.frame_start + 3)
    np.testing.assert_allclose(np.array(bpy.data.objects["shank tibia"].matrix_world),
                               metres(study.chains["interval"]["shank"].compose().matrix[3]),
                               atol=TOL_M)


def test_a_broken_chains_file_is_cancelled_and_adds_nothing(bpy, tmp_path):
    path = tmp_path / "bad_CHAINS.npz"
    np.savez(path, skel_chains=np.array(1), time=np.arange(3.0))
    before = len(bpy.data.objects), len(bpy.data.collections), len(bpy.data.actions)
    with pytest.raises(RuntimeError, match="bad_CHAINS.npz"):
        bpy.ops.skel.import_chains(filepath=str(path))
    assert (len(bpy.data.objects), len(bpy.data.collections), len(bpy.data.actions)) == before


def test_failure_while_building_leaves_no_half_chain(bpy, chains_npz, monkeypatch, addon):
    import importlib

    path, _ = chains_npz
    module = importlib.import_module(f"{addon.__name__}.skel_addon.chains")
    real, calls = module._key_fcurve, []

    def failing(*args, **kwargs):
        calls.append(1)
        if len(calls) == 30:
            raise RuntimeError("simulated failure")
        return real(*args, **kwargs)

    monkeypatch.setattr(module, "_key_fcurve", failing)
    before = {k: len(getattr(bpy.data, k)) for k in ("objects", "collections", "actions",
                                                       "meshes")}
    with pytest.raises(RuntimeError, match="simulated failure"):
        bpy.ops.skel.import_chains(filepath=str(path))
    assert {k: len(getattr(bpy.data, k)) for k in before} == before


def test_meshes_import_in_metres(bpy, tmp_path):
    from skel.io.mesh import write_mesh
    from skel.types import Mesh

    mesh = Mesh(np.array([[0, 0, 0], [100.0, 0, 0], [0, 200.0, 0], [0, 0, 300.0]]),
                np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]), name="tet")
    write_mesh(tmp_path / "tet.ply", mesh)
    assert bpy.ops.skel.import_meshes(filepath=str(tmp_path / "tet.ply")) == {'FINISHED'}
    obj = bpy.data.objects["tet"]
    co = np.array([v.co for v in obj.data.vertices])
    assert np.abs(co).max() == pytest.approx(0.3)
    with pytest.raises(RuntimeError, match="nothere.stl"):
        bpy.ops.skel.import_meshes(filepath=str(tmp_path / "nothere.stl"))


def test_the_sample_operators_are_on_in_the_installed_extension(bpy, extension_zip):
    # The zip ships skel.synth (the generators), so a user's Blender can make the samples;
    # test_isolated_operators.py runs them there.
    import zipfile

    assert "core/synth/markers.py" in zipfile.ZipFile(extension_zip).namelist()
    for op in (bpy.ops.skel.knee_flexion_sample, bpy.ops.skel.shapes_sample,
               bpy.ops.skel.write_sample_data):
        assert op.poll(), op.idname()
