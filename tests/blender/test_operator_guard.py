"""What no bad file reaches: an operator whose code fails in a way nobody foresaw (a bug, an
exception type no handler names) still ends in one report line and leaves the scene as it was."""

from __future__ import annotations

import importlib

import numpy as np
import pytest

KINDS = ("objects", "meshes", "collections", "actions", "materials", "node_groups", "scenes")


def counts(bpy):
    return {kind: sorted(b.session_uid for b in getattr(bpy.data, kind)) for kind in KINDS}


def one_line(error) -> str:
    text = str(error.value).strip()
    assert "Traceback" not in text and "\n" not in text, text
    return text


def test_a_bug_half_way_through_import_meshes_leaves_nothing(bpy, addon, tmp_path, monkeypatch):
    from skel.io.mesh import write_mesh
    from skel.types import Mesh

    tet = Mesh(np.array([[0, 0, 0], [10.0, 0, 0], [0, 10.0, 0], [0, 0, 10.0]]),
               np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]), name="tet")
    for name in ("a.ply", "b.ply"):
        write_mesh(tmp_path / name, tet)
    mesh_io = importlib.import_module(f"{addon.__name__}.core.io.mesh")
    real = mesh_io.read_mesh
    calls = []

    def second_fails(path):
        calls.append(path)
        if len(calls) == 2:
            raise ZeroDivisionError("a bug")        # neither a SkelError nor an OSError
        return real(path)

    monkeypatch.setattr(mesh_io, "read_mesh", second_fails)
    before = counts(bpy)
    with pytest.raises(RuntimeError) as error:
        bpy.ops.skel.import_meshes(directory=str(tmp_path),
                                   files=[{"name": "a.ply"}, {"name": "b.ply"}])
    text = one_line(error)
    assert "b.ply" in text and "PLY, STL or OBJ" in text and "ZeroDivisionError" in text, text
    assert len(calls) == 2 and counts(bpy) == before       # the first mesh was removed too


def test_a_missing_module_names_it_and_the_zip_to_install(bpy, addon, tmp_path, monkeypatch):
    chains = importlib.import_module(f"{addon.__name__}.core.pipeline.chains")
    operators = importlib.import_module(f"{addon.__name__}.skel_addon.operators")

    def no_scipy(path):
        raise ModuleNotFoundError("No module named 'scipy'", name="scipy")

    monkeypatch.setattr(chains, "read_study", no_scipy)
    before = counts(bpy)
    with pytest.raises(RuntimeError) as error:
        bpy.ops.skel.import_chains(filepath=str(tmp_path / "x_CHAINS.npz"))
    text = one_line(error)
    assert "could not import scipy" in text and operators._platform() in text, text
    assert counts(bpy) == before
    assert bpy.context.scene.skel.status in text


def test_a_missing_file_is_named_in_one_line(bpy, tmp_path):
    with pytest.raises(RuntimeError) as error:
        bpy.ops.skel.import_shapes(filepath=str(tmp_path / "none_SHAPES.npz"))
    assert "none_SHAPES.npz" in one_line(error)


def test_set_method_on_a_chain_whose_action_is_gone_reports_it(bpy, tmp_path):
    """The switch runs in the operator, not only in the property's update (whose exceptions
    Blender prints and swallows): a renamed Action is one report line, not a success."""
    from skel.pipeline.chains import write_study
    from skel.synth.samples import knee_flexion_study

    path = tmp_path / "tiny_CHAINS.npz"
    write_study(path, knee_flexion_study(duration_s=0.5, rate_hz=20.0, mri_scale=0.3,
                                         methods=("rigid", "pct")))
    assert bpy.ops.skel.import_chains(filepath=str(path)) == {'FINISHED'}
    root = next(o for o in bpy.context.scene.objects if o.get("skel_kind") == "chain_study")
    if hasattr(bpy.types, "ActionSlot"):
        bpy.data.actions[root["skel_actions"]["pct"]].name = "renamed by the user"
    else:
        for obj in root.children_recursive:
            if "pct" in obj.get("skel_actions", {}):
                bpy.data.actions[obj["skel_actions"]["pct"]].name = "renamed by the user"
    with pytest.raises(RuntimeError) as error:
        bpy.ops.skel.set_method(method='pct')
    text = one_line(error)
    assert "chains in this scene" in text and "KeyError" in text, text
