"""Blender: writing keys in bulk, and the cost of the add-on's knee video over a bare render.

Keys: 3 objects x 10,000 frames of location + quaternion (7 F-curves each), written by the
add-on's bulk writer (`keyframe_points.add` + `foreach_set`) and by `keyframe_insert` once per
frame and property, the way a script usually does it. Target: >= 50x.

Render: the knee flexion sample (120 frames, each view 640x480, Workbench, anterior and lateral
views side by side) made by `skel render` (build the chains as keyed empties, save the .blend,
render through the sequencer) against a bare bpy script with the same meshes keyed directly by
their composed world matrices, the same two cameras, each rendered to its own MP4 by Workbench.
Target: the add-on <= 1.2x the bare time. The chains file is made first and is not timed.

    OPENBLAS_NUM_THREADS=1 python bench/run_all.py blender
"""

from __future__ import annotations

import os
import sys
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from common import quiet, report

ROOT = Path(__file__).resolve().parents[1]
N_OBJECTS, N_FRAMES = 3, 10_000
RENDER_FRAMES = int(os.environ.get("SKEL_BENCH_RENDER_FRAMES", 120))
SIZE = (640, 480)


def _poses(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    location = np.cumsum(rng.normal(scale=0.01, size=(n, 3)), axis=0)
    quat = rng.normal(size=(n, 4))
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    return location, quat


def keys_bulk(bpy, addon, objects, data) -> None:
    import importlib

    scene_mod = importlib.import_module(f"{addon.__name__}.skel_addon.scene")
    linear = scene_mod._enum_value(bpy.types.Keyframe, "interpolation", "LINEAR")
    keyer = scene_mod._Keyer("bulk")
    frames = 1 + np.arange(N_FRAMES, dtype=np.float64)
    for obj, (location, quat) in zip(objects, data):
        new_fcurve = keyer.new_fcurve_fn(obj)
        for axis in range(3):
            scene_mod._key_fcurve(new_fcurve, "location", axis, frames, location[:, axis],
                                  linear, obj.name)
        for axis in range(4):
            scene_mod._key_fcurve(new_fcurve, "rotation_quaternion", axis, frames,
                                  quat[:, axis], linear, obj.name)


def keys_insert(bpy, objects, data) -> None:
    for obj, (location, quat) in zip(objects, data):
        for f in range(N_FRAMES):
            obj.location = location[f]
            obj.rotation_quaternion = quat[f]
            obj.keyframe_insert("location", frame=f + 1)
            obj.keyframe_insert("rotation_quaternion", frame=f + 1)


def bench_keys(bpy, addon) -> list[dict]:
    data = [_poses(N_FRAMES, seed) for seed in range(N_OBJECTS)]
    rows, times = [], {}
    for how in ("foreach_set", "keyframe_insert"):
        bpy.ops.wm.read_homefile(use_empty=True, app_template="")
        objects = []
        for i in range(N_OBJECTS):
            obj = bpy.data.objects.new(f"o{i}", None)
            obj.rotation_mode = 'QUATERNION'
            bpy.context.scene.collection.objects.link(obj)
            objects.append(obj)
        start = time.perf_counter()
        if how == "foreach_set":
            keys_bulk(bpy, addon, objects, data)
        else:
            keys_insert(bpy, objects, data)
        times[how] = time.perf_counter() - start
        # Same keys either way: check one value halfway.
        bpy.context.scene.frame_set(N_FRAMES // 2 + 1)
        got = np.array(objects[1].location)
        assert np.allclose(got, data[1][0][N_FRAMES // 2], atol=1e-5), (how, got)
        rows.append({"task": f"keys {N_OBJECTS} obj x {N_FRAMES} frames x 7 curves",
                     "method": how, "seconds": times[how],
                     "keys_per_s": N_OBJECTS * N_FRAMES * 7 / times[how]})
    speedup = times["keyframe_insert"] / times["foreach_set"]
    for row in rows:
        row["speedup"] = speedup if row["method"] == "foreach_set" else 1.0
        row["target"] = ">= 50x"
    return rows


def bare_render(bpy, study, out: Path, cameras: list[tuple]) -> None:
    """The same meshes keyed by their composed world matrices, and per view a camera keyed to
    follow the tibia (``T_world_tibia(t) @ T_tibia_camera``) rendered to its own MP4."""
    bpy.ops.wm.read_homefile(use_empty=True, app_template="")
    scene = bpy.context.scene
    scene.frame_start, scene.frame_end = 1, RENDER_FRAMES
    world = {}
    for segment, meshes in study.meshes.items():
        T = study.chains["rigid"][segment].compose().matrix[:RENDER_FRAMES].copy()
        T[:, :3, 3] /= 1000.0
        world[segment] = T
        for mesh in meshes:
            data = bpy.data.meshes.new(mesh.name)
            data.from_pydata((mesh.vertices / 1000.0).tolist(), [], mesh.faces.tolist())
            data.polygons.foreach_set("use_smooth", np.ones(len(mesh.faces), dtype=bool))
            obj = bpy.data.objects.new(mesh.name, data)
            scene.collection.objects.link(obj)
            obj.color = (0.1, 0.35, 0.9, 1.0)
            obj.rotation_mode = 'QUATERNION'
            for f in range(RENDER_FRAMES):
                obj.matrix_world = [list(r) for r in T[f]]
                obj.keyframe_insert("location", frame=f + 1)
                obj.keyframe_insert("rotation_quaternion", frame=f + 1)
    render = scene.render
    render.engine = 'BLENDER_WORKBENCH'
    scene.display.shading.color_type = 'OBJECT'
    scene.display.render_aa = 'FXAA'
    render.resolution_x, render.resolution_y = SIZE
    # The add-on's look and encoder settings, so that only the scene differs.
    scene.display.shading.light = 'STUDIO'
    scene.display.shading.show_shadows = False
    scene.world = bpy.data.worlds.new("bare")
    scene.world.color = (0.9, 0.9, 0.92)
    settings = render.image_settings
    if hasattr(settings, "media_type"):
        settings.media_type = 'VIDEO'
    settings.file_format = 'FFMPEG'
    render.ffmpeg.format, render.ffmpeg.codec = 'MPEG4', 'H264'
    render.ffmpeg.constant_rate_factor = 'HIGH'
    render.ffmpeg.gopsize = round(render.fps / render.fps_base)
    render.use_file_extension = False
    for name, T_tibia_camera, ortho_scale in cameras:
        data = bpy.data.cameras.new(name)
        data.type = 'ORTHO'
        data.ortho_scale = ortho_scale
        cam = bpy.data.objects.new(name, data)
        scene.collection.objects.link(cam)
        cam.rotation_mode = 'QUATERNION'
        for f in range(RENDER_FRAMES):
            cam.matrix_world = [list(r) for r in world["shank"][f] @ T_tibia_camera]
            cam.keyframe_insert("location", frame=f + 1)
            cam.keyframe_insert("rotation_quaternion", frame=f + 1)
        scene.camera = cam
        render.filepath = str(out.with_name(f"bare_{name}.mp4"))
        bpy.ops.render.render(animation=True)


def bare_cameras(bpy, render_mod, study, ortho_scale: float) -> list[tuple]:
    """Per view, the camera in the tibia's MR frame that looks at both bones from that side
    (placed with the add-on's own framing arithmetic), at ``ortho_scale``: the add-on's scale
    per view, so both draw the bones at the same size in pixels."""
    from mathutils import Matrix

    T_w_tib = study.chains["rigid"]["shank"].compose().matrix
    T_w_fem = study.chains["rigid"]["thigh"].compose().matrix
    points = []
    for f in range(0, RENDER_FRAMES, 10):
        T = np.linalg.inv(T_w_tib[f]) @ T_w_fem[f]
        for mesh in study.meshes["thigh"]:
            points.append(mesh.vertices[::20] @ T[:3, :3].T + T[:3, 3])
        for mesh in study.meshes["shank"]:
            points.append(mesh.vertices[::20])
    points = np.vstack(points) / 1000.0
    cameras = []
    for view in ("anterior", "lateral"):
        location, rotation, _, _ = render_mod.camera_pose(
            points, direction=render_mod.KNEE_VIEWS[view], aspect=SIZE[0] / SIZE[1],
            margin=1.05)
        T = np.array(Matrix.LocRotScale(location, rotation, None))
        cameras.append((view, T, ortho_scale))
    return cameras


def bench_render(bpy, batch, tmp: Path) -> list[dict]:
    from skel.pipeline.chains import read_study

    chains = batch.sample_chains(tmp)
    out = tmp / "knee.mp4"
    args = SimpleNamespace(scene=str(chains), out=out, engine="workbench",
                           views="anterior,lateral", frames=f"1-{RENDER_FRAMES}",
                           size=f"{SIZE[0]}x{SIZE[1]}", method=None, truth=None, cache=tmp,
                           no_blend=False, overwrite=True)
    # Warm-up (untimed): the first render of a process compiles Workbench's shaders.
    with quiet():
        batch.run(SimpleNamespace(**{**vars(args), "frames": "1-2", "out": tmp / "warm.mp4"}),
                  bpy)
    # The add-on's picture holds the two views side by side at one orthographic scale.
    per_view_scale = bpy.context.scene.camera.data.ortho_scale / 2
    study = read_study(chains)
    import importlib

    cameras = bare_cameras(bpy, importlib.import_module(
        f"{batch.__name__.rsplit('.', 1)[0]}.render"), study, per_view_scale)
    # Alternated, best of three each: the machine is shared, and neither goes first always.
    addon_times, bare_times = [], []
    for _ in range(3):
        start = time.perf_counter()
        with quiet():
            bare_render(bpy, study, out, cameras)
        bare_times.append(time.perf_counter() - start)
        start = time.perf_counter()
        with quiet():
            batch.run(args, bpy)
        addon_times.append(time.perf_counter() - start)
    addon_s, bare_s = min(addon_times), min(bare_times)
    frames = RENDER_FRAMES * 2   # two views
    return [
        {"task": f"knee video {RENDER_FRAMES} frames, 2 views {SIZE[0]}x{SIZE[1]}",
         "method": "skel render (add-on)", "seconds": addon_s,
         "view_frames_per_s": frames / addon_s, "ratio": addon_s / bare_s,
         "target": "<= 1.2x", "all_s": " ".join(f"{t:.1f}" for t in addon_times)},
        {"task": f"knee video {RENDER_FRAMES} frames, 2 views {SIZE[0]}x{SIZE[1]}",
         "method": "bare bpy", "seconds": bare_s, "view_frames_per_s": frames / bare_s,
         "ratio": 1.0, "target": "", "all_s": " ".join(f"{t:.1f}" for t in bare_times)},
    ]




def main() -> None:
    sys.path.insert(0, str(ROOT))
    from skel.cli import _addon_package

    with tempfile.TemporaryDirectory() as tmp:
        os.environ.setdefault("BLENDER_USER_RESOURCES", str(Path(tmp) / "user"))
        import bpy

        batch = _addon_package()
        addon = sys.modules[batch.__name__.split(".")[0]]
        if RENDER_FRAMES == 120:   # a shorter render (development) skips the keys
            keys = bench_keys(bpy, addon)
            report("blender_keys", "Blender: keyframe writing (foreach_set vs keyframe_insert)",
                   keys)
        renders = bench_render(bpy, batch, Path(tmp))
        report("blender_render", "Blender: knee video, add-on vs bare bpy (Workbench)", renders)


if __name__ == "__main__":
    main()
