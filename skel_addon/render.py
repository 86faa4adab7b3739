"""Headless rendering of Skel scenes: marker spheres, a framing camera, a Workbench MP4.

Empties never appear in a final render, so `add_marker_spheres` gives each marker empty a small
instanced sphere (instances follow the empty's keyed visibility, so gaps stay hidden). Used by
sample_scenes/demo.py today; the Render section's operator will call the same functions.
"""

from __future__ import annotations

import re

import bpy
import numpy as np
from mathutils import Vector

# Workbench object colours (RGBA) for marker groups, in order of first appearance.
PALETTE = (
    (0.90, 0.30, 0.10, 1.0),
    (0.10, 0.45, 0.90, 1.0),
    (0.20, 0.70, 0.25, 1.0),
    (0.85, 0.70, 0.10, 1.0),
    (0.60, 0.25, 0.80, 1.0),
    (0.10, 0.75, 0.75, 1.0),
)


def marker_group(label: str) -> str:
    """The cluster a label belongs to: "subject:LASI" -> "subject", "thigh_3" -> "thigh"."""
    if ":" in label:
        return label.split(":", 1)[0]
    return re.sub(r"[\s_\-]*\d+$", "", label) or label


def trial_markers(collection: bpy.types.Collection) -> list[bpy.types.Object]:
    return [obj for obj in collection.objects if "skel_marker" in obj]


def add_marker_spheres(collection: bpy.types.Collection, *, radius: float) -> None:
    """Make the marker empties of ``collection`` render as spheres, one colour per group."""
    mesh = bpy.data.meshes.new(f"{collection.name} marker")
    _uv_sphere(mesh, radius=radius)
    shapes: dict[str, bpy.types.Collection] = {}
    for obj in trial_markers(collection):
        group = marker_group(obj["skel_marker"])
        if group not in shapes:
            # Not linked to the scene: it exists only to be instanced by the marker empties.
            shape = bpy.data.collections.new(f"{collection.name} {group} sphere")
            sphere = bpy.data.objects.new(shape.name, mesh)
            sphere.color = PALETTE[len(shapes) % len(PALETTE)]
            shape.objects.link(sphere)
            shapes[group] = shape
        obj.instance_type = 'COLLECTION'
        obj.instance_collection = shapes[group]
        # Workbench colours an instance by its instancer's object colour, not the sphere's.
        obj.color = shapes[group].objects[0].color


def _uv_sphere(mesh: bpy.types.Mesh, *, radius: float, rings: int = 10, segments: int = 16):
    lat = np.linspace(0, np.pi, rings + 1)[1:-1]
    lon = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    ring = np.stack([np.outer(np.sin(lat), np.cos(lon)), np.outer(np.sin(lat), np.sin(lon)),
                     np.repeat(np.cos(lat)[:, None], segments, 1)], -1).reshape(-1, 3)
    verts = np.vstack([[0, 0, 1], ring, [0, 0, -1]]) * radius
    faces = []
    nxt = lambda k: (k + 1) % segments  # noqa: E731
    for k in range(segments):
        faces.append((0, 1 + k, 1 + nxt(k)))
    for r in range(rings - 2):
        a, b = 1 + r * segments, 1 + (r + 1) * segments
        for k in range(segments):
            faces.append((a + k, b + k, b + nxt(k), a + nxt(k)))
    last, bottom = 1 + (rings - 2) * segments, len(verts) - 1
    for k in range(segments):
        faces.append((last + nxt(k), last + k, bottom))
    mesh.from_pydata(verts.tolist(), [], faces)
    for poly in mesh.polygons:
        poly.use_smooth = True
    mesh.update()


def marker_points(scene: bpy.types.Scene, collection: bpy.types.Collection,
                  frames) -> np.ndarray:
    """World positions (K, 3) in m of the markers visible in each of ``frames``."""
    points = []
    for frame in frames:
        scene.frame_set(frame)
        points += [tuple(obj.matrix_world.translation) for obj in trial_markers(collection)
                   if not obj.hide_render]
    if not points:
        raise ValueError(f"no marker of {collection.name!r} is visible in frames "
                         f"{frames[0]}-{frames[-1]}")
    return np.array(points)


def camera_pose(points: np.ndarray, *, direction, aspect: float, lens_mm: float = 50.0,
                sensor_mm: float = 36.0, margin: float = 1.1):
    """Where a perspective camera looking along ``-direction`` just holds all ``points``.

    The points (K, 3) are centred in the picture and the distance is the smallest at which
    every one falls inside it (times ``margin``), whatever the aspect ratio. Returns
    ``(location Vector, rotation Quaternion, distance, depth span)`` in the points' frame.
    """
    view = Vector(direction).normalized()
    rotation = (-view).to_track_quat('-Z', 'Y')
    R_world_cam = np.array(rotation.to_matrix())
    # Sensor fit AUTO: sensor_width spans the longer side of the picture.
    tan_w = 0.5 * sensor_mm * min(1.0, aspect) / lens_mm   # tan(horizontal fov / 2)
    tan_h = 0.5 * sensor_mm * min(1.0, 1 / aspect) / lens_mm
    local = np.asarray(points, dtype=float) @ R_world_cam          # rows: points in camera axes
    centre = 0.5 * (local.min(0) + local.max(0))
    rel = local - centre
    # The camera looks down its -Z; a point at camera z is (distance - z) in front of it.
    distance = margin * max(0.1 * float(np.ptp(rel, axis=0).max()) + 1e-6,
                            float(np.max(np.maximum(rel[:, 2] + np.abs(rel[:, 0]) / tan_w,
                                                    rel[:, 2] + np.abs(rel[:, 1]) / tan_h))))
    location = Vector(R_world_cam @ centre) + view * distance
    return location, rotation, distance, float(np.ptp(rel[:, 2])) + distance


def add_camera(scene: bpy.types.Scene, points: np.ndarray, *, name: str = "Skel camera",
               direction=(0.35, -1.0, 0.3), lens_mm: float = 50.0, margin: float = 1.1,
               parent: bpy.types.Object | None = None,
               collection: bpy.types.Collection | None = None) -> bpy.types.Object:
    """A camera framing ``points`` (K, 3), given in ``parent``'s frame (the world if None);
    a child of ``parent`` it follows it (a video in a fixed bone frame)."""
    data = bpy.data.cameras.new(name)
    data.lens = lens_mm
    cam = bpy.data.objects.new(name, data)
    (collection or scene.collection).objects.link(cam)
    aspect = scene.render.resolution_x / scene.render.resolution_y
    location, rotation, distance, span = camera_pose(points, direction=direction, aspect=aspect,
                                                     lens_mm=lens_mm,
                                                     sensor_mm=data.sensor_width, margin=margin)
    cam.parent = parent
    cam.location = location
    cam.rotation_euler = rotation.to_euler()
    data.clip_start, data.clip_end = distance * 0.01, span * 10
    return cam


def frame_camera(scene: bpy.types.Scene, points: np.ndarray, *,
                 direction=(0.35, -1.0, 0.3), lens_mm: float = 50.0,
                 margin: float = 1.1) -> bpy.types.Object:
    """A camera looking along ``-direction`` that just holds all ``points`` (world, m); it
    becomes the scene's camera."""
    cam = add_camera(scene, points, direction=direction, lens_mm=lens_mm, margin=margin)
    scene.camera = cam
    return cam


def setup_workbench_video(scene: bpy.types.Scene, filepath: str, *, resolution=(640, 360),
                          antialiasing: str = 'FXAA') -> None:
    """Workbench with object colours, writing an H.264 MP4 to ``filepath``.

    FXAA rather than multisampling: on a CPU-only machine it halves the time per frame, and
    markers are small round shapes on a plain background, where it looks the same.
    """
    scene.render.engine = 'BLENDER_WORKBENCH'
    scene.display.render_aa = antialiasing
    shading = scene.display.shading
    shading.light = 'STUDIO'
    shading.color_type = 'OBJECT'
    shading.show_shadows = False
    scene.render.resolution_x, scene.render.resolution_y = resolution
    scene.render.resolution_percentage = 100
    if scene.world is None:
        scene.world = bpy.data.worlds.new("Skel world")
    scene.world.color = (0.9, 0.9, 0.92)
    settings = scene.render.image_settings
    if hasattr(settings, "media_type"):  # Blender 5.0: choose video before the format
        settings.media_type = 'VIDEO'
    settings.file_format = 'FFMPEG'
    ffmpeg = scene.render.ffmpeg
    ffmpeg.format = 'MPEG4'
    ffmpeg.codec = 'H264'
    ffmpeg.constant_rate_factor = 'HIGH'
    ffmpeg.gopsize = max(1, round(scene.render.fps / scene.render.fps_base))
    scene.render.filepath = filepath
    scene.render.use_file_extension = False


def render_video(scene: bpy.types.Scene, *, frame_start: int, frame_end: int) -> None:
    """Render frames ``frame_start..frame_end``; the scene keeps its own range afterwards."""
    full = (scene.frame_start, scene.frame_end)
    scene.frame_start, scene.frame_end = frame_start, frame_end
    try:
        bpy.ops.render.render(animation=True, scene=scene.name)
    finally:
        scene.frame_start, scene.frame_end = full


# -- engines, videos of chains and reconstructions ---------------------------------------------

ENGINES = ("workbench", "eevee", "cycles")


def engine_id(engine: str) -> str:
    """Blender's identifier: EEVEE is BLENDER_EEVEE in 5.x and BLENDER_EEVEE_NEXT in 4.2-4.5."""
    if engine == "workbench":
        return 'BLENDER_WORKBENCH'
    if engine == "cycles":
        return 'CYCLES'
    if engine == "eevee":
        items = bpy.types.RenderSettings.bl_rna.properties["engine"].enum_items.keys()
        return 'BLENDER_EEVEE_NEXT' if 'BLENDER_EEVEE_NEXT' in items else 'BLENDER_EEVEE'
    raise ValueError(f"engine must be one of {ENGINES}, got {engine!r}")


def set_engine(scene: bpy.types.Scene, engine: str) -> None:
    """Workbench with object colours (what the videos use), or EEVEE / Cycles with the object
    colour fed to a shared material, so that every engine shows the same colours."""
    scene.render.engine = engine_id(engine)
    if engine == "cycles":
        scene.cycles.samples = 16
        scene.cycles.device = 'CPU'
    elif engine == "eevee" and hasattr(scene, "eevee"):
        scene.eevee.taa_render_samples = 8
    if engine != "workbench":
        material = _object_colour_material()
        for obj in scene.objects:
            if obj.type == 'MESH' and not obj.material_slots:
                obj.data.materials.append(material)


def _object_colour_material() -> bpy.types.Material:
    material = bpy.data.materials.get("Skel object colour")
    if material is not None:
        return material
    material = bpy.data.materials.new("Skel object colour")
    material.use_nodes = True
    nodes = material.node_tree.nodes
    bsdf = next(n for n in nodes if n.type == 'BSDF_PRINCIPLED')
    info = nodes.new('ShaderNodeObjectInfo')
    material.node_tree.links.new(info.outputs["Color"], bsdf.inputs["Base Color"])
    return material


def setup_video_output(scene: bpy.types.Scene, filepath: str) -> None:
    """H.264 MP4 to ``filepath`` (Blender 5.x: media type VIDEO before the FFMPEG format)."""
    settings = scene.render.image_settings
    if hasattr(settings, "media_type"):
        settings.media_type = 'VIDEO'
    settings.file_format = 'FFMPEG'
    ffmpeg = scene.render.ffmpeg
    ffmpeg.format = 'MPEG4'
    ffmpeg.codec = 'H264'
    ffmpeg.constant_rate_factor = 'HIGH'
    ffmpeg.gopsize = max(1, round(scene.render.fps / scene.render.fps_base))
    scene.render.filepath = filepath
    scene.render.use_file_extension = False


def _world_points(objects, frames, scene, frame_of=None) -> np.ndarray:
    """Vertices (subsampled) of mesh ``objects`` over ``frames``, in world m, or in the frame
    of the object ``frame_of``."""
    points = []
    for frame in frames:
        scene.frame_set(frame)
        to_local = np.array(frame_of.matrix_world.inverted()) if frame_of else np.eye(4)
        for obj in objects:
            co = np.empty(len(obj.data.vertices) * 3, dtype=np.float32)
            obj.data.vertices.foreach_get("co", co)
            co = co.reshape(-1, 3)[::max(1, len(obj.data.vertices) // 500)]
            M = to_local @ np.array(obj.matrix_world)
            points.append(co @ M[:3, :3].T + M[:3, 3])
    return np.vstack(points)


# Views of a knee in its MR global (RAS) frame: anterior = seen from the front (+A), lateral =
# seen from the right (+R, the lateral side of a right knee), both a little from above.
KNEE_VIEWS = {"anterior": (0.0, 1.0, 0.15), "lateral": (1.0, 0.0, 0.15),
              "medial": (-1.0, 0.0, 0.15), "posterior": (0.0, -1.0, 0.15)}


def chain_meshes(root: bpy.types.Object, segment: str | None = None) -> list[bpy.types.Object]:
    """The estimate meshes of a chain study (not the truth copies)."""
    return [o for o in root.children_recursive if o.type == 'MESH' and "skel_truth" not in o
            and (segment is None or o.get("skel_segment") == segment)]


def side_by_side(scene: bpy.types.Scene, cameras, filepath: str, *,
                 name: str | None = None) -> bpy.types.Scene:
    """A video scene whose sequencer shows ``scene`` through each camera, side by side.

    Each view is a scene strip with its own camera (the scene is rendered once per view by its
    own engine); the video scene only composites and writes the MP4.
    """
    width, height = scene.render.resolution_x, scene.render.resolution_y
    video = bpy.data.scenes.new(name or f"{scene.name} video")
    video.render.resolution_x, video.render.resolution_y = width * len(cameras), height
    video.render.resolution_percentage = 100
    video.render.fps, video.render.fps_base = scene.render.fps, scene.render.fps_base
    video.frame_start, video.frame_end = scene.frame_start, scene.frame_end
    editor = video.sequence_editor_create()
    strips = editor.strips if hasattr(editor, "strips") else editor.sequences
    for i, cam in enumerate(cameras):
        strip = strips.new_scene(name=cam.name, scene=scene, channel=i + 1,
                                 frame_start=scene.frame_start)
        strip.scene_camera = cam
        strip.transform.offset_x = (i - (len(cameras) - 1) / 2) * width
        strip.blend_type = 'ALPHA_OVER'
    video.render.use_sequencer = True
    video["skel_video_of"] = scene.name
    setup_video_output(video, filepath)
    return video


def setup_knee_video(scene: bpy.types.Scene, root: bpy.types.Object, filepath: str, *,
                     views=("anterior", "lateral"), resolution=(640, 480),
                     engine: str = "workbench") -> bpy.types.Scene:
    """Knee flexion in the fixed segment's frame (the tibia), one camera per view, side by side.

    The cameras are children of the fixed segment's MR global empty, so the tibia stands still
    in the picture and the femur moves over it (Figure 3). Returns the scene to render.
    """
    fixed = root.get("skel_fixed") or root["skel_segments"][-1]
    anchor = next(o for o in root.children_recursive
                  if o.get("skel_segment") == fixed and o.get("skel_link") == 0)
    setup_workbench_video(scene, filepath, resolution=resolution)
    set_engine(scene, engine)
    frames = list(range(scene.frame_start, scene.frame_end + 1,
                        max(1, (scene.frame_end - scene.frame_start) // 12)))
    points = _world_points(chain_meshes(root), frames, scene, frame_of=anchor)
    cameras = []
    for view in views:
        if view not in KNEE_VIEWS:
            raise ValueError(f"unknown view {view!r}; expected some of {', '.join(KNEE_VIEWS)}")
        cameras.append(add_camera(scene, points, name=f"Skel {view}", parent=anchor,
                                  direction=KNEE_VIEWS[view], margin=1.05))
    scene.camera = cameras[0]
    scene.frame_set(scene.frame_start)
    if len(cameras) == 1:
        setup_video_output(scene, filepath)
        return scene
    return side_by_side(scene, cameras, filepath)


def setup_shapes_video(scene: bpy.types.Scene, objects, filepath: str, *,
                       resolution=(640, 480), engine: str = "workbench") -> bpy.types.Scene:
    """One camera on reconstructed shapes (and their truth), looking along their thinnest
    axis (a face or a torso from the front, a shoe from the side)."""
    setup_workbench_video(scene, filepath, resolution=resolution)
    set_engine(scene, engine)
    scene.display.shading.light = 'FLAT'   # points: flat discs read better than shaded ones
    frames = list(range(scene.frame_start, scene.frame_end + 1,
                        max(1, (scene.frame_end - scene.frame_start) // 12)))
    points = []
    for frame in frames:
        scene.frame_set(frame)
        for obj in objects:
            keys = obj.data.shape_keys.key_blocks
            co = np.zeros((len(obj.data.vertices), 3))
            for kb in keys[1:]:
                kco = np.empty(len(co) * 3, dtype=np.float32)
                kb.data.foreach_get("co", kco)
                co += kb.value * kco.reshape(-1, 3)
            points.append(co @ np.array(obj.matrix_world)[:3, :3].T
                          + np.array(obj.matrix_world)[:3, 3])
    points = np.vstack(points)
    centred = points - points.mean(0)
    thinnest = np.linalg.svd(centred, full_matrices=False)[2][-1]
    direction = thinnest + np.array([0.0, 0.0, 0.25])
    cam = add_camera(scene, points, name="Skel camera", direction=direction, margin=1.1)
    scene.camera = cam
    scene.frame_set(scene.frame_start)
    setup_video_output(scene, filepath)
    return scene


def render_side_by_side(video: bpy.types.Scene, filepath: str, frames_dir: str) -> None:
    """Render ``video`` (made by `side_by_side`) to ``filepath`` in two passes, which is faster
    than letting the sequencer render each scene strip: each camera's frames straight to BMP
    files in ``frames_dir``, then the sequencer of a temporary scene puts them side by side
    and encodes the MP4. ``video`` itself is left as it was (a saved .blend renders the same
    picture from its scene strips)."""
    import os

    source = bpy.data.scenes[video["skel_video_of"]]
    strips_in = video.sequence_editor.strips if hasattr(video.sequence_editor, "strips") \
        else video.sequence_editor.sequences
    views = sorted(strips_in, key=lambda s: s.channel)
    first, last = video.frame_start, video.frame_end
    settings = source.render.image_settings
    saved = (source.camera, source.render.filepath, source.frame_start, source.frame_end,
             getattr(settings, "media_type", None), settings.file_format)
    composite = bpy.data.scenes.new(f"{video.name} (passes)")
    try:
        if hasattr(settings, "media_type"):
            settings.media_type = 'IMAGE'
        settings.file_format = 'BMP'       # no compression: the cheapest to write and read
        source.frame_start, source.frame_end = first, last
        source.render.use_file_extension = True
        folders = []
        for i, strip in enumerate(views):
            folder = os.path.join(frames_dir, f"view{i}")
            os.makedirs(folder, exist_ok=True)
            source.camera = strip.scene_camera
            source.render.filepath = os.path.join(folder, "f#####")
            bpy.ops.render.render(animation=True, scene=source.name)
            folders.append(folder)
        composite.render.resolution_x = video.render.resolution_x
        composite.render.resolution_y = video.render.resolution_y
        composite.render.resolution_percentage = 100
        composite.render.fps, composite.render.fps_base = video.render.fps, video.render.fps_base
        composite.frame_start, composite.frame_end = first, last
        editor = composite.sequence_editor_create()
        strips = editor.strips if hasattr(editor, "strips") else editor.sequences
        for i, (folder, view) in enumerate(zip(folders, views)):
            names = [f"f{frame:05d}.bmp" for frame in range(first, last + 1)]
            strip = strips.new_image(name=f"view{i}", filepath=os.path.join(folder, names[0]),
                                     channel=i + 1, frame_start=first, fit_method='ORIGINAL')
            for name in names[1:]:
                strip.elements.append(name)
            strip.transform.offset_x = view.transform.offset_x
            strip.blend_type = 'ALPHA_OVER'
        composite.render.use_sequencer = True
        setup_video_output(composite, filepath)
        bpy.ops.render.render(animation=True, scene=composite.name)
    finally:
        (source.camera, source.render.filepath, source.frame_start, source.frame_end) = saved[:4]
        if saved[4] is not None:
            settings.media_type = saved[4]
        settings.file_format = saved[5]
        bpy.data.scenes.remove(composite)
