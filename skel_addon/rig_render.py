"""Render a calibrated rig scene (`skel.synth.rig_video.RigScene`) with Blender: a checkerboard
pass for calibration and a shoe pass for tracking, one folder of grey PNGs per camera.

The scene is built from the arrays it is given (no algorithm here): the board a textured plane,
the shoe a textured mesh whose basis shapes are shape keys, both keyframed (location +
quaternion, shape-key values, written in bulk by `skel_addon.scene`), and one Blender camera
per rig camera (`skel_addon.units.blender_camera`). Workbench renders the texture colour (view
transform Standard, so texture values come out unchanged) with anti-aliasing (`ANTIALIASING`);
``light`` "FLAT" shows the albedo alone, "STUDIO" (the default) shades it by Workbench's studio
light, which turns with each camera.

Folders: ``OUT/board/cam_1/0001.png ...`` (one image per board pose) and
``OUT/shoe/cam_1/0001.png ...`` (one per frame). Saving the .blend is the caller's (the demo
saves ``out/rig/rig.blend``).
"""

from __future__ import annotations

from pathlib import Path

import bpy
import numpy as np

from .scene import _enum_value, _Keyer, _key_fcurve
from .units import MM_PER_M, blender_camera

PASSES = ("board", "shoe")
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


def _material(name: str, image: bpy.types.Image) -> bpy.types.Material:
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
    return material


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


def build(rig_scene, *, light: str = "STUDIO", name: str = "Skel rig") -> bpy.types.Scene:
    """A new Blender scene holding the board, the shoe and the cameras of ``rig_scene``
    (a `skel.synth.rig_video.RigScene`); frame 1 + i shows board pose i and shoe frame i."""
    scene = bpy.data.scenes.new(name)
    linear = _enum_value(bpy.types.Keyframe, "interpolation", "LINEAR")
    keyer = _Keyer(f"{name} | motion")
    width, height = rig_scene.cameras[0].size

    # the board: a plane over the texture's extent, in the board frame (mm -> m)
    x0, y0, x1, y1 = (v / MM_PER_M for v in rig_scene.board_extent_mm)
    corners = np.array([[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0]])
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)
    board = bpy.data.objects.new("board", _mesh("board", corners, faces, uv))
    board.data.materials.append(_material("board", _image("board", rig_scene.board_texture)))
    scene.collection.objects.link(board)
    n_board = len(rig_scene.T_lab_board)
    _key_pose(keyer, board, 1.0 + np.arange(n_board), rig_scene.T_lab_board, linear)

    # the shoe: basis shape 0 the mesh, the others shape keys keyed to the coefficients
    fields = np.asarray(rig_scene.fields) / MM_PER_M
    mesh = _mesh("shoe", fields[0], np.asarray(rig_scene.faces), np.asarray(rig_scene.uv_map))
    shoe = bpy.data.objects.new("shoe", mesh)
    scene.collection.objects.link(shoe)
    mesh.materials.append(_material("shoe", _image("shoe", rig_scene.atlas)))
    shoe.shape_key_add(name="Basis", from_mix=False)
    frames = 1.0 + np.arange(len(rig_scene.coeffs))
    for k in range(1, len(fields)):
        key = shoe.shape_key_add(name=f"B{k + 1}", from_mix=False)
        key.slider_min, key.slider_max = -10.0, 10.0
        key.data.foreach_set("co", (fields[0] + fields[k]).astype(np.float32).ravel())
    new_fcurve = keyer.new_fcurve_fn(mesh.shape_keys)
    for k in range(1, len(fields)):
        _key_fcurve(new_fcurve, f'key_blocks["B{k + 1}"].value', 0, frames,
                    rig_scene.coeffs[:, k], linear, "coefficients")
    _key_pose(keyer, shoe, frames, rig_scene.T_lab_object, linear)

    views = [blender_camera(c) for c in rig_scene.cameras]
    scene["skel_cameras"] = [v["name"] for v in views]
    for view in views:
        _camera(scene, view)

    scene.render.engine = 'BLENDER_WORKBENCH'
    shading = scene.display.shading
    shading.light = light
    shading.color_type = 'TEXTURE'
    shading.show_shadows = False
    shading.show_specular_highlight = False
    scene.view_settings.view_transform = 'Standard'
    scene.view_settings.look = 'None'
    scene.world = bpy.data.worlds.new(f"{name} world")
    scene.world.color = (0.25, 0.25, 0.25)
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
    ``{pass: [folder of camera 1, ...]}``. ``antialiasing``: Workbench's setting per pass
    (default `ANTIALIASING`). ``progress(done, total)`` after each camera."""
    antialiasing = dict(ANTIALIASING, **(antialiasing or {}))
    out = Path(out)
    cameras = [scene.objects[n] for n in scene["skel_cameras"]]
    board, shoe = scene.objects["board"], scene.objects["shoe"]
    count = {"board": n_board, "shoe": n_frames}
    folders: dict[str, list[Path]] = {}
    total = len(passes) * len(cameras)
    done = 0
    full = (scene.frame_start, scene.frame_end, scene.camera)
    try:
        for name in passes:
            board.hide_render = name != "board"
            shoe.hide_render = name != "shoe"
            scene.frame_start, scene.frame_end = 1, count[name]
            scene.display.render_aa = antialiasing[name]
            folders[name] = []
            for cam in cameras:
                folder = out / name / cam.name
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
        board.hide_render = shoe.hide_render = False
    return folders
