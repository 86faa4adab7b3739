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
               parent: bpy.types.Object | None = None, orthographic: bool = False,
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
    if orthographic:
        data.type = 'ORTHO'
        local = (np.asarray(points, dtype=float) - np.array(location)) \
            @ np.array(rotation.to_matrix())
        extent = np.ptp(local, axis=0)
        # ortho_scale spans the longer side of the picture (sensor fit AUTO).
        data.ortho_scale = margin * (max(extent[0], extent[1] * aspect) if aspect >= 1
                                     else max(extent[1], extent[0] / aspect))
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
    setup_video_output(scene, filepath)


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
        _light_for_shading_engines(scene)


def _light_for_shading_engines(scene: bpy.types.Scene) -> None:
    """EEVEE and Cycles light the scene from its world and lamps (Workbench needs neither):
    the world's colour as an even background light, and a sun from above and in front."""
    if scene.world is None:
        scene.world = bpy.data.worlds.new("Skel world")
    world = scene.world
    if bpy.app.version < (5, 0, 0):
        world.use_nodes = True
    background = next((n for n in world.node_tree.nodes if n.type == 'BACKGROUND'), None) \
        if world.node_tree else None
    if background is not None:
        background.inputs["Color"].default_value = (*world.color[:3], 1.0)
        background.inputs["Strength"].default_value = 0.6
    if not any(o.type == 'LIGHT' for o in scene.objects):
        sun = bpy.data.objects.new("Skel sun", bpy.data.lights.new("Skel sun", 'SUN'))
        sun.data.energy = 3.0
        sun.rotation_euler = (0.8, 0.2, 0.4)
        scene.collection.objects.link(sun)


def _object_colour_material() -> bpy.types.Material:
    material = bpy.data.materials.get("Skel object colour")
    if material is not None:
        return material
    material = bpy.data.materials.new("Skel object colour")
    if bpy.app.version < (5, 0, 0):   # always on (and deprecated) in 5.x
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


def _rotation_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    return T


def _translation(v) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = v
    return T


def setup_knee_video(scene: bpy.types.Scene, root: bpy.types.Object, filepath: str, *,
                     views=("anterior", "lateral"), resolution=(640, 480),
                     engine: str = "workbench") -> bpy.types.Scene:
    """Knee flexion in the fixed segment's frame (the tibia), the views side by side (Figure 3).

    One orthographic camera, a child of the fixed segment's MR global empty, so the tibia stands
    still in the picture and the femur moves over it. The first view is the study itself; each
    further view is an instance of the study's collection beside it, turned about the fixed
    bone's long axis so that the camera sees it from that view's side. One render of the whole
    picture costs what one render per view would, with no compositing pass. The copies are
    keyed for every correction method (they follow the method shown). Returns ``scene``.
    """
    fixed = root.get("skel_fixed") or root["skel_segments"][-1]
    anchor = next(o for o in root.children_recursive
                  if o.get("skel_segment") == fixed and o.get("skel_link") == 0)
    for view in views:
        if view not in KNEE_VIEWS:
            raise ValueError(f"unknown view {view!r}; expected some of {', '.join(KNEE_VIEWS)}")
    if not views:
        raise ValueError("expected at least one view")
    width, height = resolution
    setup_workbench_video(scene, filepath, resolution=(width * len(views), height))
    # Material colours, not object colours: the view copies are instances, and Workbench
    # would paint an instance in its instancer's object colour.
    scene.display.shading.color_type = 'MATERIAL'
    set_engine(scene, engine)
    frames = list(range(scene.frame_start, scene.frame_end + 1,
                        max(1, (scene.frame_end - scene.frame_start) // 12)))
    points = _world_points(chain_meshes(root), frames, scene, frame_of=anchor)  # anchor's frame
    centre = 0.5 * (points.min(0) + points.max(0))
    directions = [np.array(KNEE_VIEWS[v]) for v in views]
    heading = [np.arctan2(d[0], d[1]) for d in directions]   # about z, from anterior (+y)
    forward = -directions[0] / np.linalg.norm(directions[0])
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    spread = max(float(np.ptp((points - centre) @ _rotation_z(h - heading[0])[:3, :3].T @ right))
                 for h in heading)
    step = 1.08 * spread
    # M_i, in the anchor's frame: turn view i's side to face the camera, then step it right.
    copies = [_translation(i * step * right) @ _translation(centre)
              @ _rotation_z(heading[i] - heading[0]) @ _translation(-centre)
              for i in range(len(views))]
    all_points = np.vstack([points @ M[:3, :3].T + M[:3, 3] for M in copies])

    collection = root.users_collection[0]
    followers = []
    for view, M in zip(views[1:], copies[1:]):
        inst = bpy.data.objects.new(f"Skel view {view}", None)
        scene.collection.objects.link(inst)
        inst.instance_type = 'COLLECTION'
        inst.instance_collection = collection
        followers.append((inst, M))
    if followers:
        # I_i(t) = A(t) M_i A(t)^-1 moves the whole study so that, seen from the anchor, it is
        # the study turned and stepped by M_i; keyed per method from the evaluated anchor.
        shown = root["skel_method"]
        poses = {inst.name: {} for inst, _ in followers}
        all_frames = np.arange(scene.frame_start, scene.frame_end + 1)
        from .chains import add_follower, set_chain_method

        for method in root["skel_methods"]:
            set_chain_method(root, method)
            stacks = {inst.name: [] for inst, _ in followers}
            for frame in all_frames:
                scene.frame_set(int(frame))
                A = np.array(anchor.matrix_world)
                A_inv = np.linalg.inv(A)
                for inst, M in followers:
                    stacks[inst.name].append(A @ M @ A_inv)
            for name, stack in stacks.items():
                poses[name][method] = (all_frames, np.array(stack))
        set_chain_method(root, shown)
        for inst, _ in followers:
            add_follower(root, inst, poses[inst.name])

    cam = add_camera(scene, all_points, name="Skel camera", parent=anchor,
                     direction=directions[0], orthographic=True, margin=1.05)
    scene.camera = cam
    scene["skel_views"] = list(views)
    scene.frame_set(scene.frame_start)
    setup_video_output(scene, filepath)
    return scene


def setup_shapes_video(scene: bpy.types.Scene, objects, filepath: str, *,
                       resolution=(640, 480), engine: str = "workbench") -> bpy.types.Scene:
    """One camera on reconstructed shapes (and their truth), looking along their thinnest
    axis (a face or a torso from the front, a shoe from the side).

    ``objects`` are the point objects of `skel_addon.shapes.build_shapes`; their surfaces
    (if they have any) are lit by Workbench's studio light, which shades them (points alone
    are lit flat: flat discs read better than shaded ones), without specular highlights, and
    Workbench's picture is shown in the Standard view transform (AgX, the default, greys its
    blue and red; EEVEE and Cycles keep AgX, which their sun needs)."""
    setup_workbench_video(scene, filepath, resolution=resolution)
    set_engine(scene, engine)
    surfaces = [bpy.data.objects[o["skel_surface"]] for o in objects
                if isinstance(o.get("skel_surface"), str)
                and o["skel_surface"] in bpy.data.objects]        # none without scipy
    if surfaces:
        scene.display.shading.light = 'STUDIO'
        scene.display.shading.show_specular_highlight = False
        if engine == "workbench":
            scene.view_settings.view_transform = 'Standard'
    else:
        scene.display.shading.light = 'FLAT'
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
