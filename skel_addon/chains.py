"""The Table 1 chain in Blender: one keyed empty per link, the meshes children of the last.

A `skel.types.ChainStudy` becomes one collection:

    <study>                                   root empty: the lab (MoCap global), up axis to Z
      <seg>: MoCap bone(t) -> MoCap global(t)       local = T_global_bone(t)       (keyed)
        <seg>: MoCap deformed(t) -> MoCap bone(t)   local = T_bone_deformed(t)     (keyed)
          <seg>: MoCap anatomic -> MoCap deformed(t)
            <seg>: MR anatomic -> MoCap anatomic    (constant: one key)
              <seg>: MR global -> MR anatomic       (constant: one key)
                <seg> <mesh> ...                    bone and cartilage meshes, MR global (m)
      <seg>: truth                                  true T_mocapglobal_mrglobal(t), red wire
        <seg> <mesh> (truth) ...                    the same mesh data

The object of link "A -> B" is frame A placed in frame B (`skel.mocap.chain`), so its world
matrix is the pose of frame A in the lab, and muting (or clearing) one link's keys shows what
that stage of the chain does. Each correction method has its own Action holding the keys of
every link (a slot per empty in Blender 4.4+; an Action per empty and method in 4.2-4.3), kept
with a fake user; `set_chain_method` swaps Actions, nothing is rebuilt.
"""

from __future__ import annotations

from dataclasses import dataclass

import bpy
import numpy as np

from .scene import (_enum_value, _Keyer, _key_fcurve, channelbag_fcurve_fn,
                    channelbag_for_slot)
from .units import MM_PER_M, blender_from_lab, fps_from_rate, poses_to_blender

ESTIMATE_RGBA = (0.10, 0.35, 0.90, 1.0)     # the paper's figures: estimate blue,
CARTILAGE_RGBA = (0.45, 0.70, 1.00, 1.0)    # (cartilage a lighter blue)
TRUTH_RGBA = (0.90, 0.10, 0.10, 1.0)        # ground truth red
LINK_DISPLAY_SIZE_M = 0.05


@dataclass(frozen=True)
class ChainSummary:
    collection_name: str
    segments: tuple
    methods: tuple
    method: str
    n_frames: int
    frame_start: int
    frame_end: int


def link_object_name(segment: str, link: str) -> str:
    return f"{segment}: {link}"


def _key_poses(new_fcurve, frames: np.ndarray, matrix_mm: np.ndarray, *, constant: bool,
               group: str, interpolation: dict) -> None:
    """location and rotation_quaternion keys (bulk foreach_set) of one object."""
    location, quat = poses_to_blender(matrix_mm)
    known = np.isfinite(location[:, 0])
    if constant:
        # One key holds a constant link (its first known frame), CONSTANT to say so.
        first = np.flatnonzero(known)[:1]
        frames, location, quat = frames[first], location[first], quat[first]
        mode = interpolation["CONSTANT"]
    else:
        # Unknown frames get no key: the pose is interpolated across the gap.
        frames, location, quat = frames[known], location[known], quat[known]
        mode = interpolation["LINEAR"]
    if len(frames) == 0:
        return
    for axis in range(3):
        _key_fcurve(new_fcurve, "location", axis, frames, location[:, axis], mode, group)
    for axis in range(4):
        _key_fcurve(new_fcurve, "rotation_quaternion", axis, frames, quat[:, axis], mode,
                    group)


def colour_material(name: str, rgba) -> bpy.types.Material:
    """A material of one colour for every engine: Workbench (its viewport colour, which
    instances keep, unlike object colours) and EEVEE / Cycles (the base colour)."""
    material = bpy.data.materials.get(name)
    if material is None:
        material = bpy.data.materials.new(name)
        material.diffuse_color = rgba
        if bpy.app.version < (5, 0, 0):   # always on (and deprecated) in 5.x
            material.use_nodes = True
        bsdf = next((n for n in material.node_tree.nodes if n.type == 'BSDF_PRINCIPLED'), None)
        if bsdf is not None:
            bsdf.inputs["Base Color"].default_value = rgba
    return material


_MATERIALS = {ESTIMATE_RGBA: "Skel estimate", CARTILAGE_RGBA: "Skel estimate cartilage",
              TRUTH_RGBA: "Skel truth"}


def _keyed_empty(name: str, collection, parent, display: str, segment: str):
    """An empty of a segment's chain, posed by quaternion keys."""
    obj = bpy.data.objects.new(name, None)
    collection.objects.link(obj)
    obj.parent = parent
    obj.empty_display_type = display
    obj.empty_display_size = LINK_DISPLAY_SIZE_M
    obj.rotation_mode = 'QUATERNION'
    obj["skel_segment"] = segment
    return obj


def _mesh_object(name: str, mesh, collection, parent, color) -> bpy.types.Object:
    data = bpy.data.meshes.new(name)
    vertices = np.asarray(mesh.vertices, dtype=np.float64) / MM_PER_M
    faces = np.asarray(mesh.faces, dtype=np.int32)
    data.vertices.add(len(vertices))
    data.vertices.foreach_set("co", vertices.astype(np.float32).ravel())
    data.loops.add(faces.size)
    data.loops.foreach_set("vertex_index", faces.ravel())
    data.polygons.add(len(faces))
    data.polygons.foreach_set("loop_start", np.arange(0, faces.size, 3, dtype=np.int32))
    data.polygons.foreach_set("use_smooth", np.ones(len(faces), dtype=bool))
    data.update()
    data.validate()
    data.materials.append(colour_material(_MATERIALS.get(tuple(color), "Skel mesh"), color))
    obj = bpy.data.objects.new(name, data)
    collection.objects.link(obj)
    obj.parent = parent
    obj.color = color
    return obj


def build_chain_study(scene: bpy.types.Scene, study, *, name: str | None = None,
                      method: str | None = None, up_axis: str = "Z",
                      with_truth: bool = True, progress=None) -> ChainSummary:
    """Add ``study`` (a skel.types.ChainStudy) to ``scene`` as keyed, parented empties.

    Sample n is frame ``scene.frame_start + n``. Either everything is added and the scene's
    frame rate and range follow the study, or (on any exception) nothing is left behind.
    ``progress(done, total)`` is called after each segment of each method.
    """
    name = name or study.name
    methods = tuple(study.methods)
    method = method or methods[0]
    if method not in methods:
        raise ValueError(f"method {method!r} is not in the study (it has {', '.join(methods)})")
    time = np.asarray(study.time, dtype=float)
    n = len(time)
    frame_start = scene.frame_start
    frames = frame_start + np.arange(n, dtype=np.float64)
    interpolation = {k: _enum_value(bpy.types.Keyframe, "interpolation", k)
                     for k in ("LINEAR", "CONSTANT")}

    collection = bpy.data.collections.new(name)
    keyers = {m: _Keyer(f"{name} | {m}", fake_user=True) for m in methods}
    truth_keyer = _Keyer(f"{name} | truth")
    objects, meshes = [], []
    try:
        root = bpy.data.objects.new(name, None)
        objects.append(root)
        collection.objects.link(root)
        root.empty_display_type = 'ARROWS'
        root.empty_display_size = 0.1
        root.matrix_world = _matrix(blender_from_lab(up_axis))
        root["skel_kind"] = "chain_study"
        root["skel_methods"] = list(methods)
        root["skel_segments"] = list(study.segments)
        root["skel_fixed"] = study.fixed
        root["skel_actions"] = {m: keyers[m].actions[0].name if keyers[m].layered else ""
                                for m in methods}

        total, done = len(methods) * len(study.segments), 0
        for segment in study.segments:
            chain0 = study.chains[methods[0]][segment]
            parent = root
            link_objects = []
            # From the lab inwards: the last link of Table 1 hangs from the root.
            for k in reversed(range(len(chain0.links))):
                link_name, _ = chain0.links[k]
                obj = _keyed_empty(link_object_name(segment, link_name), collection, parent,
                                   'ARROWS', segment)
                objects.append(obj)
                obj["skel_link"] = k
                obj["skel_link_name"] = link_name
                obj["skel_actions"] = {}
                link_objects.append((k, obj))
                parent = obj
            for m in methods:
                chain = study.chains[m][segment]
                for k, obj in link_objects:
                    new_fcurve = keyers[m].new_fcurve_fn(obj)
                    if not keyers[m].layered:
                        obj["skel_actions"][m] = obj.animation_data.action.name
                    else:
                        obj["skel_slot"] = obj.animation_data.action_slot.identifier
                    _key_poses(new_fcurve, frames, chain.links[k][1].matrix,
                               constant=chain.constant[k], group=obj.name,
                               interpolation=interpolation)
                done += 1
                if progress is not None:
                    progress(done, total)
            last = parent   # MR global: the meshes' own frame
            for mesh in study.meshes.get(segment, ()):
                color = CARTILAGE_RGBA if "cartilage" in mesh.name else ESTIMATE_RGBA
                obj = _mesh_object(f"{segment} {mesh.name}", mesh, collection, last, color)
                obj["skel_segment"] = segment
                objects.append(obj)
                meshes.append(obj.data)
            if with_truth and segment in study.truth:
                truth = _keyed_empty(f"{segment}: truth", collection, root, 'PLAIN_AXES',
                                     segment)
                objects.append(truth)
                truth["skel_truth"] = True
                _key_poses(truth_keyer.new_fcurve_fn(truth), frames, study.truth[segment],
                           constant=False, group=truth.name, interpolation=interpolation)
                for obj in [o for o in objects if o.parent == last and o.type == 'MESH']:
                    ghost = bpy.data.objects.new(f"{obj.name} (truth)", obj.data)
                    objects.append(ghost)
                    collection.objects.link(ghost)
                    ghost.parent = truth
                    ghost.color = TRUTH_RGBA
                    # Red whatever the shading: the mesh data (shared) carries the blue one.
                    ghost.material_slots[0].link = 'OBJECT'
                    ghost.material_slots[0].material = colour_material("Skel truth", TRUTH_RGBA)
                    ghost.display_type = 'WIRE'
                    ghost.hide_render = True   # shown in the viewport; a render shows the estimate
                    ghost["skel_truth"] = True
        scene.collection.children.link(collection)
        set_chain_method(root, method)
    except BaseException:
        for obj in objects:
            bpy.data.objects.remove(obj, do_unlink=True)
        for data in meshes:
            bpy.data.meshes.remove(data)
        for keyer in (*keyers.values(), truth_keyer):
            for action in keyer.actions:
                bpy.data.actions.remove(action)
        bpy.data.collections.remove(collection)
        raise

    if n > 1:
        rate_hz = 1.0 / float(np.median(np.diff(time)))
        scene.render.fps, scene.render.fps_base = fps_from_rate(rate_hz)
    scene.frame_end = frame_start + max(n - 1, 0)
    scene.frame_set(frame_start)
    return ChainSummary(collection.name, tuple(study.segments), methods, method, n,
                        frame_start, scene.frame_end)


def _matrix(T):
    from mathutils import Matrix

    return Matrix([list(map(float, row)) for row in T])


def chain_roots(scene: bpy.types.Scene) -> list[bpy.types.Object]:
    return [o for o in scene.objects if o.get("skel_kind") == "chain_study"]


def link_objects(root: bpy.types.Object) -> list[bpy.types.Object]:
    """The keyed objects whose Action follows the method: the links, and the followers (e.g.
    the render's view copies, `add_follower`)."""
    followers = [bpy.data.objects[n] for n in root.get("skel_followers", ())
                 if n in bpy.data.objects]
    return [o for o in root.children_recursive if "skel_link" in o] + followers


def add_follower(root: bpy.types.Object, obj: bpy.types.Object, poses: dict) -> None:
    """Key ``obj`` in every method's Action with ``poses[method] = (frames, (N, 4, 4) world
    matrices in m)``, so that switching the method moves it too."""
    interpolation = {k: _enum_value(bpy.types.Keyframe, "interpolation", k)
                     for k in ("LINEAR", "CONSTANT")}
    obj.rotation_mode = 'QUATERNION'
    obj.animation_data_create()
    layered = hasattr(bpy.types, "ActionSlot")
    obj["skel_actions"] = {}
    for method, (frames, matrix_m) in poses.items():
        matrix_mm = np.array(matrix_m, dtype=float)
        matrix_mm[:, :3, 3] *= MM_PER_M
        if layered:
            action = bpy.data.actions[root["skel_actions"][method]]
            slot = action.slots.new(id_type='OBJECT', name=obj.name)
            obj["skel_slot"] = slot.identifier
            new_fcurve = channelbag_fcurve_fn(channelbag_for_slot(action, slot))
        else:
            action = bpy.data.actions.new(f"{root.name} | {method}|{obj.name}")
            action.use_fake_user = True
            obj["skel_actions"][method] = action.name

            def new_fcurve(path, index, group, action=action):
                return action.fcurves.new(path, index=index, action_group=group)
        _key_poses(new_fcurve, np.asarray(frames, dtype=np.float64), matrix_mm, constant=False,
                   group=obj.name, interpolation=interpolation)
    root["skel_followers"] = list(root.get("skel_followers", ())) + [obj.name]
    set_chain_method(root, root["skel_method"])


def set_chain_method(root: bpy.types.Object, method: str) -> None:
    """Show the bone poses of ``method``: swap every link's Action (and slot); no rebuild."""
    methods = list(root["skel_methods"])
    if method not in methods:
        raise ValueError(f"{root.name} has no chain for method {method!r} (it has "
                         f"{', '.join(methods)})")
    layered = hasattr(bpy.types, "ActionSlot")
    for obj in link_objects(root):
        if layered:
            action = bpy.data.actions[root["skel_actions"][method]]
            obj.animation_data.action = action
            wanted = obj["skel_slot"]
            obj.animation_data.action_slot = next(s for s in action.slots
                                                  if s.identifier == wanted)
        else:
            obj.animation_data.action = bpy.data.actions[obj["skel_actions"][method]]
    root["skel_method"] = method
