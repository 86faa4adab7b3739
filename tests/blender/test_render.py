"""Headless videos: a short chain render writes an MP4 whose frames move and show the bone."""

from __future__ import annotations

import importlib
from types import SimpleNamespace

import numpy as np
import pytest


def read_frames(path):
    import cv2

    cap = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        frames.append(frame[..., ::-1])   # RGB
    cap.release()
    return np.array(frames)


def blue_fraction(frame):
    r, g, b = (frame[..., i].astype(int) for i in range(3))
    return float(np.mean((b > 120) & (b > r + 40) & (b > g + 20)))


@pytest.fixture(scope="module")
def tiny_chains(tmp_path_factory):
    from skel.pipeline.chains import write_study
    from skel.synth.samples import knee_flexion_study

    path = tmp_path_factory.mktemp("render") / "tiny_CHAINS.npz"
    write_study(path, knee_flexion_study(duration_s=1.0, rate_hz=20.0, mri_scale=0.3,
                                         methods=("rigid",)))
    return path


def args(scene, out, **extra):
    base = dict(scene=str(scene), out=out, engine="workbench", views="anterior,lateral",
                frames="1-10", size="160x120", method=None, truth=None, cache=None,
                no_blend=False, overwrite=False)
    return SimpleNamespace(**{**base, **extra})


def test_ten_frame_render_writes_an_mp4_that_moves_and_shows_the_bone(bpy, addon, tiny_chains,
                                                                     tmp_path):
    batch = importlib.import_module(f"{addon.__name__}.skel_addon.batch")
    out = tmp_path / "knee.mp4"
    assert batch.run(args(tiny_chains, out), bpy) == 0
    frames = read_frames(out)
    assert frames.shape[0] == 10 and frames.shape[1:3] == (120, 320)   # two views side by side
    assert np.abs(frames[0].astype(int) - frames[-1].astype(int)).mean() > 0.5
    for half in (frames[5, :, :160], frames[5, :, 160:]):   # each view shows the blue bones
        assert blue_fraction(half) > 0.02
    # the .blend beside it reloads with its video scene and chains
    bpy.ops.wm.open_mainfile(filepath=str(out.with_suffix(".blend")))
    assert list(bpy.context.scene["skel_views"]) == ["anterior", "lateral"]
    assert bpy.context.scene.camera.parent.name == "shank: MR global -> MR anatomic"
    assert bpy.data.objects["shank tibia"].parent.name == "shank: MR global -> MR anatomic"


def test_render_refuses_to_overwrite(bpy, addon, tiny_chains, tmp_path):

    batch = importlib.import_module(f"{addon.__name__}.skel_addon.batch")
    out = tmp_path / "knee.mp4"
    out.write_bytes(b"old")
    with pytest.raises(Exception, match="exists already"):
        batch.run(args(tiny_chains, out, frames="1-2"), bpy)
    assert out.read_bytes() == b"old"


def test_engine_names_follow_the_blender_version(bpy, addon):
    render = importlib.import_module(f"{addon.__name__}.skel_addon.render")
    items = bpy.types.RenderSettings.bl_rna.properties["engine"].enum_items.keys()
    assert render.engine_id("eevee") in items
    assert render.engine_id("workbench") == 'BLENDER_WORKBENCH'


def test_cycles_renders_the_same_scene_lit(bpy, addon, tiny_chains, tmp_path):
    batch = importlib.import_module(f"{addon.__name__}.skel_addon.batch")
    out = tmp_path / "cycles.mp4"
    assert batch.run(args(tiny_chains, out, engine="cycles", frames="1-2", size="96x72",
                          no_blend=True), bpy) == 0
    frames = read_frames(out)
    assert frames.shape[:3] == (2, 72, 192)
    assert blue_fraction(frames[0]) > 0.02


def test_render_operator_writes_the_video_of_the_scene(bpy, tiny_chains, tmp_path):
    with pytest.raises(RuntimeError, match="nothing to render"):
        bpy.ops.skel.render_video(filepath=str(tmp_path / "none.mp4"))
    assert bpy.ops.skel.import_chains(filepath=str(tiny_chains)) == {'FINISHED'}
    scene = bpy.context.scene
    scene.frame_end = scene.frame_start + 2
    out = tmp_path / "op.mp4"
    assert bpy.ops.skel.render_video(filepath=str(out)) == {'FINISHED'}
    frames = read_frames(out)
    assert len(frames) == 3 and blue_fraction(frames[1]) > 0.02


def test_skel_render_from_the_command_line(bpy, addon, tiny_chains, tmp_path, capsys):
    """`skel render` (skel.cli, which never imports bpy itself) drives the add-on's batch
    renderer and writes the video and its .blend."""
    from skel.cli import main

    out = tmp_path / "cli.mp4"
    assert main(["render", str(tiny_chains), "--out", str(out), "--frames", "1-3",
                 "--size", "160x120"]) == 0
    assert read_frames(out).shape[0] == 3 and out.with_suffix(".blend").is_file()
