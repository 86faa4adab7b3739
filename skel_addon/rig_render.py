"""Render a calibrated rig scene (`skel.synth.rig_video.RigScene`) with Blender: a checkerboard
pass for calibration and an object pass (the shoe, torso or face) for tracking, one folder of
grey PNGs per camera.

The scene is built from the arrays it is given (no algorithm here): the board a textured plane,
the object a textured mesh whose basis shapes are shape keys, both keyframed (location +
quaternion, shape-key values, written in bulk by `skel_addon.scene`), and one Blender camera
per rig camera (`skel_addon.units.blender_camera`). Workbench renders the texture colour (view
transform Standard, so texture values come out unchanged) with anti-aliasing (`ANTIALIASING`);
``light`` "FLAT" shows the albedo alone, "STUDIO" (the default) shades it by Workbench's studio
light, which turns with each camera.

``engine="cycles"`` (or "eevee") renders it like footage instead: the texture as the base
colour of a rough Principled BSDF, lit by a sun from above and to the left of the first
camera (soft shadows) and by the world's grey as ambient light, few samples with a seed that
changes every frame (sampling noise as camera noise), optional denoising, view transform
Standard. Cycles runs on the CPU;
EEVEE under the bpy wheel needs an OpenGL context (EGL); headless, in software, it renders but
is slower than Cycles at 8 samples (bpy 5.0.1 on 2 CPU cores, a sphere at 640 x 480: ~6 s a
frame against ~1 s; the torso in Cycles ~2 s). Denoising (OpenImageDenoise) adds ~5 s a frame.

Folders: ``OUT/board/cam_1/0001.png ...`` (one image per board pose) and
``OUT/shoe/cam_1/0001.png ...`` (one per frame; ``OUT/torso/...`` for a torso). Saving the
.blend is the caller's (the demo saves ``out/rig/rig.blend``).
"""

from __future__ import annotations

from pathlib import Path

import bpy
import numpy as np

from .render import engine_id
from .scene import _enum_value, _Keyer, _key_fcurve
from .units import MM_PER_M, blender_camera

PASSES = ("board", "shoe")
LIT_ENGINES = ("cycles", "eevee")
WORLD_GREY = 0.25
# Multisampling on the board, whose corners are its measurement; FXAA on the shoe, whose
# features lie inside its surface (texture filtering smooths them) and whose frames are many:
# on a CPU-only machine 8 samples cost about 3x FXAA.
ANTIALIASING = {"board": '8', "shoe": 'FXAA'}


def _image(name: str, grey: np.ndarray) -> bpy.types.Image:
    """A Blender image of a grey array (uint8, or floats in 0-1), row 0 the bottom row (module
    notes)."""
    grey = np.asarray(grey)
    grey = grey / np.float32(255.0) if grey.dtype == np.uint8 else grey.astype(np.float32)
    h, w = grey.shape
    image = bpy.data.images.new(name, width=w, height=h, alpha=False)
    rgba = np.ones((h, w, 4), np.float32)
    rgba[..., :3] = grey[..., None]
    image.pixels.foreach_set(rgba.ravel())
    image.pack()
    return image


def _material(name: str, image: bpy.types.Image, *, lit: bool = False) -> bpy.types.Material:
    """The image as base colour; ``lit``: a rough, slightly glossy surface (skin, cloth)."""
    material = bpy.data.materials.new(name)
    if bpy.app.version < (5, 0, 0):   # always on (and deprecated) in 5.x
        material.use_nodes = True
    nodes = material.node_tree.nodes
    tex = nodes.new('ShaderNodeTexImage')
    tex.image = image
    tex.interpolation = 'Cubic'
    bsdf = next(n for n in nodes if n.type == 'BSDF_PRINCIPLED')
    material.node_tree.links.new(tex.outputs["Color"], bsdf.inputs["Base Color"])
    nodes.active = tex                # Workbench's texture colour reads the active image node
    if lit:
        bsdf.inputs["Roughness"].default_value = 0.6
        specular = "Specular IOR Level" if "Specular IOR Level" in bsdf.inputs else "Specular"
        bsdf.inputs[specular].default_value = 0.3
    return material


def _light(scene, rig_scene) -> None:
    """A sun on the first camera's side of the object, above it and to its left (as the
    camera sees it), and the world's grey as an even ambient light."""
    from mathutils import Vector

    camera = rig_scene.cameras[0]
    target = rig_scene.T_lab_object[0, :3, 3]
    back = camera.center - target
    back /= np.linalg.norm(back)
    left = np.cross(back, [0.0, 0.0, 1.0])        # the camera looks along -back
    left = left / np.linalg.norm(left) if np.linalg.norm(left) > 1e-6 else np.array(
        [1.0, 0.0, 0.0])
    towards = back + 0.7 * np.array([0.0, 0.0, 1.0]) + 0.6 * left   # from the object
    sun = bpy.data.objects.new("sun", bpy.data.lights.new("sun", 'SUN'))
    sun.data.energy = 3.5
    sun.data.angle = np.deg2rad(8.0)                           # soft shadow edges
    # a sun shines down its -Z: its +Z points from the object to the light
    sun.rotation_mode = 'QUATERNION'
    sun.rotation_quaternion = Vector(towards.tolist()).to_track_quat('Z', 'Y')
    scene.collection.objects.link(sun)
    world = scene.world
    if bpy.app.version < (5, 0, 0):
        world.use_nodes = True
    background = next(n for n in world.node_tree.nodes if n.type == 'BACKGROUND')
    background.inputs["Color"].default_value = (WORLD_GREY, WORLD_GREY, WORLD_GREY, 1.0)
    background.inputs["Strength"].default_value = 1.0


def _lit_engine(scene, engine: str, *, samples: int, denoise: bool) -> None:
    scene.render.engine = engine_id(engine)
    if engine == "cycles":
        cycles = scene.cycles
        cycles.device = 'CPU'
        cycles.samples = samples
        cycles.use_adaptive_sampling = False          # the same noise level in every frame
        cycles.use_denoising = denoise
        cycles.seed = 0
        cycles.use_animated_seed = True               # fresh noise each frame, like a camera
        cycles.max_bounces = 4
    elif hasattr(scene, "eevee"):
        scene.eevee.taa_render_samples = samples


def _mesh(name: str, vertices_m: np.ndarray, faces: np.ndarray, uv: np.ndarray):
    mesh = bpy.data.meshes.new(name)
    mesh.vertices.add(len(vertices_m))
    mesh.vertices.foreach_set("co", vertices_m.astype(np.float32).ravel())
    n = len(faces)
    mesh.loops.add(3 * n)
    mesh.polygons.add(n)
    mesh.loops.foreach_set("vertex_index", faces.astype(np.int32).ravel())
    mesh.polygons.foreach_set("loop_start", np.arange(0, 3 * n, 3, dtype=np.int32))
    mesh.polygons.foreach_set("loop_total", np.full(n, 3, np.int32))
    mesh.polygons.foreach_set("use_smooth", np.ones(n, bool))
    layer = mesh.uv_layers.new(name="UVMap")
    layer.data.foreach_set("uv", uv[faces.ravel()].astype(np.float32).ravel())
    mesh.update()
    mesh.validate()
    return mesh


def _key_pose(keyer, obj, frames, T, linear) -> None:
    """Keyframe ``obj`` at ``frames`` to the poses ``T`` (N, 4, 4), mm."""
    from mathutils import Matrix

    obj.rotation_mode = 'QUATERNION'
    quats = np.array([tuple(Matrix(t[:3, :3].tolist()).to_quaternion()) for t in T])
    # one hemisphere, so that the curves between keys do not take the long way round
    for i in range(1, len(quats)):
        if quats[i] @ quats[i - 1] < 0:
            quats[i] = -quats[i]
    new_fcurve = keyer.new_fcurve_fn(obj)
    for i in range(3):
        _key_fcurve(new_fcurve, "location", i, frames, T[:, i, 3] / MM_PER_M, linear, "pose")
    for i in range(4):
        _key_fcurve(new_fcurve, "rotation_quaternion", i, frames, quats[:, i], linear, "pose")


def _camera(scene, view: dict) -> bpy.types.Object:
    from mathutils import Matrix

    data = bpy.data.cameras.new(view["name"])
    data.sensor_fit = 'HORIZONTAL'
    data.sensor_width = view["sensor_width_mm"]
    data.lens = view["lens_mm"]
    data.shift_x, data.shift_y = view["shift_x"], view["shift_y"]
    data.clip_start, data.clip_end = 0.01, 100.0
    cam = bpy.data.objects.new(view["name"], data)
    cam.matrix_world = Matrix(np.asarray(view["matrix_world"]).tolist())
    scene.collection.objects.link(cam)
    return cam


def build(rig_scene, *, light: str = "STUDIO", name: str = "Skel rig",
          engine: str = "workbench", samples: int = 8, denoise: bool = False
          ) -> bpy.types.Scene:
    """A new Blender scene holding the board, the object (the shoe, torso or face) and the
    cameras of ``rig_scene`` (a `skel.synth.rig_video.RigScene`); frame 1 + i shows board pose
    i and object frame i. ``engine``: "workbench" (``light`` its studio or flat light) or a lit
    engine of `LIT_ENGINES` with ``samples`` per pixel and ``denoise`` (module notes)."""
    if engine != "workbench" and engine not in LIT_ENGINES:
        raise ValueError(f"engine must be 'workbench' or one of {LIT_ENGINES}, got {engine!r}")
    lit = engine != "workbench"
    scene = bpy.data.scenes.new(name)
    linear = _enum_value(bpy.types.Keyframe, "interpolation", "LINEAR")
    keyer = _Keyer(f"{name} | motion")
    width, height = rig_scene.cameras[0].size

    # the board: a plane over the texture's extent, in the board frame (mm -> m)
    n_board = len(rig_scene.T_lab_board)
    if rig_scene.board is not None:
        x0, y0, x1, y1 = (v / MM_PER_M for v in rig_scene.board_extent_mm)
        corners = np.array([[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0]])
        faces = np.array([[0, 1, 2], [0, 2, 3]])
        uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)
        board = bpy.data.objects.new("board", _mesh("board", corners, faces, uv))
        board.data.materials.append(_material("board", _image("board",
                                                              rig_scene.board_texture),
                                              lit=lit))
        scene.collection.objects.link(board)
        scene["skel_board_name"] = board.name
        _key_pose(keyer, board, 1.0 + np.arange(n_board), rig_scene.T_lab_board, linear)

    # the object: basis shape 0 the mesh, the others shape keys keyed to the coefficients
    label = getattr(rig_scene, "name", "shoe")
    fields = np.asarray(rig_scene.fields) / MM_PER_M
    mesh = _mesh(label, fields[0], np.asarray(rig_scene.faces), np.asarray(rig_scene.uv_map))
    obj = bpy.data.objects.new(label, mesh)
    scene.collection.objects.link(obj)
    scene["skel_object"], scene["skel_object_name"] = label, obj.name
    mesh.materials.append(_material(label, _image(label, rig_scene.atlas), lit=lit))
    obj.shape_key_add(name="Basis", from_mix=False)
    frames = 1.0 + np.arange(len(rig_scene.coeffs))
    for k in range(1, len(fields)):
        key = obj.shape_key_add(name=f"B{k + 1}", from_mix=False)
        key.slider_min, key.slider_max = -10.0, 10.0
        key.data.foreach_set("co", (fields[0] + fields[k]).astype(np.float32).ravel())
    new_fcurve = keyer.new_fcurve_fn(mesh.shape_keys)
    for k in range(1, len(fields)):
        _key_fcurve(new_fcurve, f'key_blocks["B{k + 1}"].value', 0, frames,
                    rig_scene.coeffs[:, k], linear, "coefficients")
    _key_pose(keyer, obj, frames, rig_scene.T_lab_object, linear)

    views = [blender_camera(c) for c in rig_scene.cameras]
    # Blender renames an object whose name is taken (a second scene's "cam_1.001"): the
    # scene keeps its objects' names, and the rig's names for the folders
    scene["skel_cameras"] = [_camera(scene, view).name for view in views]
    scene["skel_camera_labels"] = [v["name"] for v in views]

    scene.render.engine = 'BLENDER_WORKBENCH'
    shading = scene.display.shading
    shading.light = light
    shading.color_type = 'TEXTURE'
    shading.show_shadows = False
    shading.show_specular_highlight = False
    scene.view_settings.view_transform = 'Standard'
    scene.view_settings.look = 'None'
    scene.world = bpy.data.worlds.new(f"{name} world")
    scene.world.color = (WORLD_GREY, WORLD_GREY, WORLD_GREY)
    if lit:
        _light(scene, rig_scene)
        _lit_engine(scene, engine, samples=samples, denoise=denoise)
    scene.render.resolution_x, scene.render.resolution_y = width, height
    scene.render.resolution_percentage = 100
    scene.render.fps = int(round(rig_scene.fps))
    settings = scene.render.image_settings
    if hasattr(settings, "media_type"):
        settings.media_type = 'IMAGE'
    settings.file_format = 'PNG'
    settings.color_mode = 'BW'
    settings.color_depth = '8'
    scene.render.use_file_extension = True
    scene.frame_start, scene.frame_end = 1, max(n_board, len(frames))
    return scene


def render(scene: bpy.types.Scene, out, *, passes=PASSES, n_board: int, n_frames: int,
           antialiasing=None, progress=None) -> dict:
    """Render the passes of `build`'s ``scene`` into ``out`` (module notes); returns
    ``{pass: [folder of camera 1, ...]}``. ``passes``: "board" and the object's name (the
    scene's ``skel_object``: "shoe", "torso" or "face"). ``antialiasing``: Workbench's setting
    per pass (default `ANTIALIASING`; the object's that of "shoe"). ``progress(done, total)``
    after each camera."""
    antialiasing = dict(ANTIALIASING, **(antialiasing or {}))
    out = Path(out)
    cameras = [scene.objects[n] for n in scene["skel_cameras"]]
    labels = list(scene.get("skel_camera_labels", scene["skel_cameras"]))
    label = scene.get("skel_object", "shoe")
    board = scene.objects.get(scene.get("skel_board_name", "board"))
    unknown = set(passes) - {"board", label}
    if unknown or ("board" in passes and board is None):
        raise ValueError(f"passes must be among 'board' (if the scene has one) and "
                         f"{label!r}, got {tuple(passes)}")
    obj = scene.objects[scene.get("skel_object_name", label)]
    antialiasing.setdefault(label, antialiasing["shoe"])
    count = {"board": n_board, label: n_frames}
    folders: dict[str, list[Path]] = {}
    total = len(passes) * len(cameras)
    done = 0
    full = (scene.frame_start, scene.frame_end, scene.camera)
    try:
        for name in passes:
            if board is not None:
                board.hide_render = name != "board"
            obj.hide_render = name != label
            scene.frame_start, scene.frame_end = 1, count[name]
            scene.display.render_aa = antialiasing[name]
            folders[name] = []
            for cam, cam_label in zip(cameras, labels):
                folder = out / name / cam_label
                folder.mkdir(parents=True, exist_ok=True)
                scene.camera = cam
                scene.render.filepath = str(folder) + "/"
                bpy.ops.render.render(animation=True, scene=scene.name)
                folders[name].append(folder)
                done += 1
                if progress:
                    progress(done, total)
    finally:
        scene.frame_start, scene.frame_end, scene.camera = full
        obj.hide_render = False
        if board is not None:
            board.hide_render = False
    return folders
