"""The bad-input corpus's marker files through the extension's import operator: each is refused
with one report line naming the file, nothing is added to the .blend, and Blender keeps going."""

from __future__ import annotations

import pytest

from bad_inputs import CASES


def _counts(bpy):
    return {kind: len(getattr(bpy.data, kind))
            for kind in ("objects", "collections", "actions", "meshes")}


MARKER_CASES = sorted(name for name, make in CASES.items()
                      if make.__name__.startswith(("c3d_", "trc_", "markers_missing",
                                                   "markers_unknown", "markers_duplicate")))


def test_every_marker_case_of_the_corpus_is_here():
    assert len(MARKER_CASES) >= 12


@pytest.mark.parametrize("name", MARKER_CASES)
def test_bad_marker_file_is_one_report_line_and_adds_nothing(bpy, tmp_path, name):
    case = CASES[name](tmp_path)
    assert case.marker_file is not None, name
    before = _counts(bpy)
    with pytest.raises(RuntimeError) as info:       # bpy.ops raises on a CANCELLED + ERROR
        bpy.ops.skel.import_markers(filepath=str(case.marker_file))
    message = str(info.value).strip()
    assert message.startswith("Error:") and "\n" not in message, message
    assert case.marker_file.name in message and "Traceback" not in message
    assert case.expect.lower() in message.lower(), message
    assert _counts(bpy) == before


def test_blender_still_imports_after_the_bad_files(bpy, tmp_path):
    for name in MARKER_CASES:
        folder = tmp_path / name
        folder.mkdir()
        case = CASES[name](folder)
        with pytest.raises(RuntimeError):
            bpy.ops.skel.import_markers(filepath=str(case.marker_file))
    from skel.io import write_markers
    from bad_inputs import _trial

    good = tmp_path / "good.trc"
    write_markers(good, _trial())
    assert bpy.ops.skel.import_markers(filepath=str(good)) == {'FINISHED'}
    assert len([o for o in bpy.data.objects if "skel_marker" in o]) == 4


# the other file operators: meshes, chains and shapes
OPERATOR_CASES = [(name, op) for op, prefix in (("import_meshes", "mesh_"),
                                                 ("import_chains", "npz_"),
                                                 ("import_shapes", "npz_"))
                  for name in sorted(CASES) if name.startswith(prefix)]


@pytest.mark.parametrize("name, operator", OPERATOR_CASES)
def test_bad_file_through_each_import_operator_adds_nothing(bpy, tmp_path, name, operator):
    case = CASES[name](tmp_path)
    path = next(arg for arg in case.argv if arg.startswith(str(tmp_path)))
    before = _counts(bpy)
    with pytest.raises(RuntimeError) as info:
        getattr(bpy.ops.skel, operator)(filepath=path)
    message = str(info.value).strip()
    assert message.startswith("Error:") and "\n" not in message, message
    assert path.rsplit("/", 1)[-1] in message and "Traceback" not in message
    assert _counts(bpy) == before
