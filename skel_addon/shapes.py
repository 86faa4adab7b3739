"""A non-rigid reconstruction in Blender's own terms: basis shapes as shape keys, keyed weights.

Eq. 9 says ``S(t) = sum_k l_tk B_k``. A mesh whose "Basis" key has every vertex at the origin
and one relative shape key ``B<k>`` per basis shape (its vertices at ``B_k``) shows exactly
``sum_k value_k B_k``, so keying each ``value_k`` to ``l_tk`` makes Blender evaluate the model
itself. The points have no faces: a geometry-nodes modifier turns the vertices into a point
cloud (spheres) that every render engine draws. Ground truth is red, the estimate blue.

Shape-key values are limited to [-10, 10] by Blender; a basis whose weights leave that range is
scaled (``B_k * s``, ``l_tk / s``, the same model) and ``s`` is kept on the object as
``skel_coeff_scale``.
"""

from __future__ import annotations

from dataclasses import dataclass

import bpy
import numpy as np

from .scene import _enum_value, _Keyer, _key_fcurve
from .units import MM_PER_M

ESTIMATE_RGBA = (0.10, 0.35, 0.90, 1.0)
TRUTH_RGBA = (0.90, 0.10, 0.10, 1.0)
SLIDER_LIMIT = 10.0


@dataclass(frozen=True)
class ShapesSummary:
    object_name: str
    n_frames: int
    n_points: int
    k: int


def coefficient_scale(coeffs: np.ndarray) -> np.ndarray:
    """Per basis, the factor that keeps its weights inside Blender's slider range (1 if they
    already are)."""
    peak = np.max(np.abs(coeffs), axis=0)
    return np.where(peak > SLIDER_LIMIT, peak / (0.5 * SLIDER_LIMIT), 1.0)


def _point_cloud_modifier(obj: bpy.types.Object, radius_m: float) -> None:
    """Geometry nodes: mesh vertices -> points of ``radius_m`` (after the shape keys)."""
    group = bpy.data.node_groups.new(f"{obj.name} points", 'GeometryNodeTree')
    group.interface.new_socket("Geometry", in_out='INPUT', socket_type='NodeSocketGeometry')
    group.interface.new_socket("Geometry", in_out='OUTPUT', socket_type='NodeSocketGeometry')
    nodes = group.nodes
    inp = nodes.new('NodeGroupInput')
    out = nodes.new('NodeGroupOutput')
    to_points = nodes.new('GeometryNodeMeshToPoints')
    to_points.inputs["Radius"].default_value = radius_m
    group.links.new(inp.outputs[0], to_points.inputs["Mesh"])
    group.links.new(to_points.outputs["Points"], out.inputs[0])
    modifier = obj.modifiers.new("Skel points", 'NODES')
    modifier.node_group = group


def build_shapes(scene: bpy.types.Scene, shapes, *, name: str, truth: bool = False,
                 collection: bpy.types.Collection | None = None,
                 point_radius_m: float | None = None) -> ShapesSummary:
    """Add ``shapes`` (skel.types.Shapes, mm) as one object with a shape key per basis shape.

    Frame ``scene.frame_start + f`` shows frame f. Everything is added, or nothing (any
    exception removes what was made and propagates).
    """
    basis = np.asarray(shapes.basis, dtype=np.float64) / MM_PER_M      # (K, P, 3) metres
    coeffs = np.asarray(shapes.coeffs, dtype=np.float64)               # (F, K)
    scale = coefficient_scale(coeffs)
    basis = basis * scale[:, None, None]
    coeffs = coeffs / scale
    k, n_points = basis.shape[:2]
    n_frames = len(coeffs)
    frames = scene.frame_start + np.arange(n_frames, dtype=np.float64)
    linear = _enum_value(bpy.types.Keyframe, "interpolation", "LINEAR")
    if point_radius_m is None:
        span = float(np.ptp(np.einsum("fk,kpc->fpc", coeffs[:1], basis), axis=(0, 1)).max())
        point_radius_m = max(span, 1e-6) / 80.0

    made: dict[str, list] = {"objects": [], "meshes": [], "node_groups": [], "collections": []}
    keyer = _Keyer(f"{name} | coefficients")
    try:
        if collection is None:
            collection = bpy.data.collections.new(name)
            made["collections"].append(collection)
        mesh = bpy.data.meshes.new(name)
        made["meshes"].append(mesh)
        mesh.vertices.add(n_points)   # all at the origin: the "Basis" key
        obj = bpy.data.objects.new(name, mesh)
        made["objects"].append(obj)
        collection.objects.link(obj)
        obj.color = TRUTH_RGBA if truth else ESTIMATE_RGBA
        obj["skel_kind"] = "shapes_truth" if truth else "shapes_estimate"
        obj["skel_coeff_scale"] = scale.tolist()
        obj.shape_key_add(name="Basis", from_mix=False)
        for j in range(k):
            key = obj.shape_key_add(name=f"B{j + 1}", from_mix=False)
            key.slider_min, key.slider_max = -SLIDER_LIMIT, SLIDER_LIMIT
            key.data.foreach_set("co", basis[j].astype(np.float32).ravel())
        shape_keys = mesh.shape_keys
        new_fcurve = keyer.new_fcurve_fn(shape_keys)
        for j in range(k):
            _key_fcurve(new_fcurve, f'key_blocks["B{j + 1}"].value', 0, frames, coeffs[:, j],
                        linear, "coefficients")
        _point_cloud_modifier(obj, point_radius_m)
        made["node_groups"].append(obj.modifiers[-1].node_group)
        if made["collections"]:
            scene.collection.children.link(collection)
    except BaseException:
        for obj in made["objects"]:
            bpy.data.objects.remove(obj, do_unlink=True)
        for mesh in made["meshes"]:
            bpy.data.meshes.remove(mesh)
        for group in made["node_groups"]:
            bpy.data.node_groups.remove(group)
        for action in keyer.actions:
            bpy.data.actions.remove(action)
        for coll in made["collections"]:
            bpy.data.collections.remove(coll)
        raise
    scene.frame_end = max(scene.frame_end, scene.frame_start + n_frames - 1) \
        if scene.get("skel_shapes") else scene.frame_start + n_frames - 1
    scene["skel_shapes"] = True
    return ShapesSummary(obj.name, n_frames, n_points, k)


def remove_shapes_object(obj: bpy.types.Object) -> None:
    """Remove an object made by `build_shapes` with everything it made (mesh, keys' Actions,
    point-cloud node group)."""
    mesh = obj.data
    groups = [m.node_group for m in obj.modifiers if m.type == 'NODES' and m.node_group]
    keys = mesh.shape_keys if mesh is not None else None
    action = keys.animation_data.action if keys is not None and keys.animation_data else None
    bpy.data.objects.remove(obj, do_unlink=True)
    if mesh is not None and mesh.users == 0:
        bpy.data.meshes.remove(mesh)
    for group in groups:
        if group.users == 0:
            bpy.data.node_groups.remove(group)
    if action is not None and action.users == 0:
        bpy.data.actions.remove(action)


def shape_key_values(obj: bpy.types.Object) -> np.ndarray:
    """The weights shown now, in core's units (the stored scale undone), (K,)."""
    keys = obj.data.shape_keys.key_blocks[1:]
    return np.array([kb.value for kb in keys]) * np.asarray(obj["skel_coeff_scale"])
