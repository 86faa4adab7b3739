"""skel.import_markers: a marker file becomes keyed empties at the file's positions, in metres."""

from __future__ import annotations

import importlib

import numpy as np
import pytest

ADDON = "bl_ext.user_default.skel"
TOL_M = 1e-6  # keys are float32: ~1e-7 m at a metre from the origin


def read_c3d_m(path):
    """The file's points in metres, (N, M, 3) with NaN gaps, labels and rate, read by ezc3d."""
    import ezc3d

    c3d = ezc3d.c3d(str(path))
    point = c3d["parameters"]["POINT"]
    units = point["UNITS"]["value"][0].strip()
    scale = {"mm": 1e-3, "m": 1.0}[units]
    xyz = np.transpose(c3d["data"]["points"][:3], (2, 1, 0)) * scale
    return xyz, list(point["LABELS"]["value"]), float(point["RATE"]["value"][0])


def write_c3d_mm(path, labels, xyz_mm, rate):
    """A C3D written with ezc3d (NaN = not seen), independent of skel.io's writer."""
    import ezc3d

    c3d = ezc3d.c3d()
    c3d["parameters"]["POINT"]["RATE"]["value"] = [rate]
    c3d["parameters"]["POINT"]["LABELS"]["value"] = list(labels)
    c3d.add_parameter("POINT", "UNITS", ["mm"])
    points = np.ones((4, len(labels), len(xyz_mm)))
    points[:3] = np.transpose(xyz_mm, (2, 1, 0))
    c3d["data"]["points"] = points
    c3d.write(str(path))
    return path


def marker_objects(bpy):
    return {obj["skel_marker"]: obj for obj in bpy.data.objects if "skel_marker" in obj}


def key_frames(fcurves, obj, data_path, index=0):
    """Frames of the keys on one F-curve of ``obj``, which is in the channel group named after
    the marker (``fcurves``: the conftest fixture, which finds the curves in a slotted Action of
    4.4+ or a legacy one of 4.2-4.3)."""
    fcurve = fcurves(obj).find(data_path, index=index)
    assert fcurve is not None, f"{obj.name} has no {data_path}[{index}] F-curve"
    # Grouped under the marker's label (4.4-4.5 have no fcurves.new(group_name=): checked here).
    assert fcurve.group is not None and fcurve.group.name == obj["skel_marker"], fcurve.group
    return np.array([k.co[0] for k in fcurve.keyframe_points])


def datablock_counts(bpy):
    return {kind: len(getattr(bpy.data, kind))
            for kind in ("objects", "collections", "actions", "meshes")}


@pytest.fixture
def box_c3d(data_dir):
    return data_dir / "c3d" / "pyomeca_markers_analogs.c3d"


def test_world_positions_equal_the_file_in_metres(bpy, box_c3d):
    xyz, labels, _ = read_c3d_m(box_c3d)
    assert bpy.ops.skel.import_markers(filepath=str(box_c3d)) == {'FINISHED'}
    scene = bpy.context.scene
    objects = marker_objects(bpy)
    assert sorted(objects) == sorted(labels)
    n = len(xyz)
    for sample in (0, n // 2, n - 1):
        scene.frame_set(scene.frame_start + sample)
        checked = 0
        for j, label in enumerate(labels):
            if np.isnan(xyz[sample, j]).any():
                assert objects[label].hide_render, f"{label} shown in a gap at sample {sample}"
                continue
            got = np.array(objects[label].matrix_world.translation)
            np.testing.assert_allclose(got, xyz[sample, j], atol=TOL_M, err_msg=label)
            checked += 1
        assert checked > len(labels) // 2


def test_scene_rate_and_range_follow_the_trial(bpy, box_c3d):
    xyz, _, rate = read_c3d_m(box_c3d)
    bpy.ops.skel.import_markers(filepath=str(box_c3d))
    scene = bpy.context.scene
    assert scene.render.fps / scene.render.fps_base == pytest.approx(rate)
    assert scene.frame_end - scene.frame_start + 1 == len(xyz)


def test_a_non_integer_rate_sets_fps_base(bpy, tmp_path):
    xyz = np.zeros((5, 1, 3)) + [[[1.0, 2.0, 3.0]]]
    bpy.ops.skel.import_markers(filepath=str(write_c3d_mm(tmp_path / "ntsc.c3d", ["M"], xyz,
                                                          59.94)))
    render = bpy.context.scene.render
    assert render.fps == 60
    assert render.fps / render.fps_base == pytest.approx(59.94, rel=1e-6)


def test_trial_is_one_collection_with_markers_under_a_root(bpy, box_c3d):
    before = set(bpy.data.collections.keys())
    bpy.ops.skel.import_markers(filepath=str(box_c3d))
    (name,) = set(bpy.data.collections.keys()) - before
    assert name == box_c3d.stem
    collection = bpy.data.collections[name]
    assert collection.name in bpy.context.scene.collection.children
    roots = [o for o in collection.objects if o.parent is None]
    assert len(roots) == 1 and roots[0].name == box_c3d.stem
    assert all(o.parent == roots[0] for o in collection.objects if "skel_marker" in o)
    assert bpy.context.scene.skel.marker_path == str(box_c3d)


def test_a_gap_gets_no_key_and_hides_the_marker(bpy, tmp_path, fcurves):
    rng = np.random.default_rng(1)
    xyz = rng.uniform(-800, 800, size=(12, 2, 3))
    xyz[4:7, 1] = np.nan  # marker B unseen in samples 4, 5, 6
    path = write_c3d_mm(tmp_path / "gap.c3d", ["A", "B"], xyz, 50.0)
    bpy.ops.skel.import_markers(filepath=str(path))
    scene = bpy.context.scene
    start = scene.frame_start
    objects = marker_objects(bpy)
    for axis in range(3):
        np.testing.assert_array_equal(key_frames(fcurves, objects["A"], "location", axis),
                                      start + np.arange(12))
        np.testing.assert_array_equal(key_frames(fcurves, objects["B"], "location", axis),
                                      start + np.array([0, 1, 2, 3, 7, 8, 9, 10, 11]))
    for sample in range(12):
        scene.frame_set(start + sample)
        assert objects["B"].hide_render == (4 <= sample <= 6), sample
        assert not objects["A"].hide_render
    scene.frame_set(start + 7)
    np.testing.assert_allclose(objects["B"].matrix_world.translation, xyz[7, 1] / 1000,
                               atol=TOL_M)


def test_a_trc_gap_gets_no_key(bpy, tmp_path, fcurves):
    # OpenSim TRC, written by hand: an empty cell is a marker not seen.
    lines = ["PathFileType\t4\t(X/Y/Z)\tgap.trc",
             "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\t"
             "OrigDataStartFrame\tOrigNumFrames",
             "100\t100\t5\t2\tmm\t100\t1\t5",
             "Frame#\tTime\tA\t\t\tB\t\t",
             "\t\tX1\tY1\tZ1\tX2\tY2\tZ2", ""]
    for n in range(5):
        b = "\t\t" if n == 2 else f"{n}.5\t{-n}.25\t{2 * n}"
        lines.append(f"{n + 1}\t{n / 100:.2f}\t{10 * n}\t{20 + n}\t{30 - n}\t{b}")
    path = tmp_path / "gap.trc"
    path.write_text("\n".join(lines) + "\n")
    assert bpy.ops.skel.import_markers(filepath=str(path)) == {'FINISHED'}
    start = bpy.context.scene.frame_start
    np.testing.assert_array_equal(key_frames(fcurves, marker_objects(bpy)["B"], "location"),
                                  start + np.array([0, 1, 3, 4]))


def test_y_up_file_is_turned_z_up(bpy, tmp_path):
    xyz = np.array([[[100.0, 2000.0, -300.0]], [[110.0, 2010.0, -310.0]]])
    path = write_c3d_mm(tmp_path / "yup.c3d", ["M"], xyz, 100.0)
    bpy.context.scene.skel.up_axis = 'Y'
    bpy.ops.skel.import_markers(filepath=str(path))
    bpy.context.scene.frame_set(bpy.context.scene.frame_start)
    # Lab Y (up) -> Blender Z, lab Z -> Blender -Y: a rotation, not a mirror.
    np.testing.assert_allclose(marker_objects(bpy)["M"].matrix_world.translation,
                               [0.1, 0.3, 2.0], atol=TOL_M)


def test_corrupt_file_is_cancelled_with_a_report_and_adds_nothing(bpy, tmp_path):
    path = tmp_path / "corrupt.c3d"
    path.write_bytes(np.random.default_rng(0).bytes(20_000))
    before = datablock_counts(bpy)
    with pytest.raises(RuntimeError) as info:
        bpy.ops.skel.import_markers(filepath=str(path))
    message = str(info.value).strip()
    assert message.startswith("Error:") and "corrupt.c3d" in message
    assert "\n" not in message and "Traceback" not in message
    assert datablock_counts(bpy) == before


def test_missing_file_is_cancelled_with_a_report(bpy, tmp_path):
    with pytest.raises(RuntimeError, match="nothere.c3d"):
        bpy.ops.skel.import_markers(filepath=str(tmp_path / "nothere.c3d"))


def test_failure_while_building_leaves_no_half_trial(bpy, box_c3d, monkeypatch):
    scene_module = importlib.import_module(f"{ADDON}.skel_addon.scene")
    real, calls = scene_module._key_fcurve, []

    def failing(*args, **kwargs):
        calls.append(1)
        if len(calls) == 20:  # some markers in: objects, slots and keys exist already
            raise RuntimeError("simulated failure")
        return real(*args, **kwargs)

    monkeypatch.setattr(scene_module, "_key_fcurve", failing)
    before = datablock_counts(bpy)
    frame_range = (bpy.context.scene.frame_start, bpy.context.scene.frame_end)
    with pytest.raises(RuntimeError, match="simulated failure"):
        bpy.ops.skel.import_markers(filepath=str(box_c3d))
    assert datablock_counts(bpy) == before
    assert (bpy.context.scene.frame_start, bpy.context.scene.frame_end) == frame_range
