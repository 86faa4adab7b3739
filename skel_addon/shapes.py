"""A non-rigid reconstruction in Blender's own terms: basis shapes as shape keys, keyed weights.

Eq. 9 says ``S(t) = sum_k l_tk B_k``. A mesh whose "Basis" key has every vertex at the origin
and one relative shape key ``B<k>`` per basis shape (its vertices at ``B_k``) shows exactly
``sum_k value_k B_k``, so keying each ``value_k`` to ``l_tk`` makes Blender evaluate the model
itself. The points have no faces: a geometry-nodes modifier turns the vertices into a point
cloud (spheres) that every render engine draws. Ground truth is red, the estimate blue.

Each reconstruction also gets a surface, ``"<name> surface"``: a mesh of the same vertices with
the triangles of `skel.nrsfm.surface.surface_faces`, made once and kept through the frames, its
own shape keys (the same basis) keyed with the same weights, so that Blender evaluates its
vertices as the points'. An estimate built beside a truth of as many points in the same
collection takes the truth's faces: both surfaces have the same triangles, and any difference
between them is the points'. The surfaces are lighter than the points (which stay drawn, half
standing out of the surface) and smooth-shaded; the truth's is a faint transparent veil over
the opaque estimate (the two are often within a millimetre: opaque, they would flicker). A
SHAPES file holds no NaN (`skel.types.Shapes` refuses them), so no vertex is ever unseen.

Shape-key values are limited to [-10, 10] by Blender; a basis whose weights leave that range is
scaled (``B_k * s``, ``l_tk / s``, the same model) and ``s`` is kept on the object as
``skel_coeff_scale``.
"""

from __future__ import annotations

from dataclasses import dataclass

import bpy
import numpy as np

from ..core.nrsfm.surface import surface_faces
from .scene import _enum_value, _Keyer, _key_fcurve
from .units import MM_PER_M

ESTIMATE_RGBA = (0.10, 0.35, 0.90, 1.0)
TRUTH_RGBA = (0.90, 0.10, 0.10, 1.0)
# The surfaces: lighter than their points, so that the points read on them. A good estimate
# lies within a millimetre or two of its truth, so two opaque surfaces would fight for the same
# pixels: the truth's is a faint veil (alpha 0.12), the estimate's opaque under it.
ESTIMATE_SURFACE_RGBA = (0.30, 0.50, 0.95, 1.0)
TRUTH_SURFACE_RGBA = (0.95, 0.20, 0.15, 0.12)
SLIDER_LIMIT = 10.0


@dataclass(frozen=True)
class ShapesSummary:
    object_name: str
    n_frames: int
    n_points: int
    k: int
    surface_name: str = ""   # "" when the points span no triangle
    n_faces: int = 0


def coefficient_scale(coeffs: np.ndarray) -> np.ndarray:
    """Per basis, the factor that keeps its weights inside Blender's slider range (1 if they
    already are)."""
    peak = np.max(np.abs(coeffs), axis=0)
    return np.where(peak > SLIDER_LIMIT, peak / (0.5 * SLIDER_LIMIT), 1.0)


def _point_cloud_modifier(obj: bpy.types.Object, radius_m: float,
                          material: bpy.types.Material | None = None) -> None:
    """Geometry nodes: mesh vertices -> points of ``radius_m`` (after the shape keys), of
    ``material`` (the points do not take the mesh's: EEVEE and Cycles drew them white)."""
    group = bpy.data.node_groups.new(f"{obj.name} points", 'GeometryNodeTree')
    group.interface.new_socket("Geometry", in_out='INPUT', socket_type='NodeSocketGeometry')
    group.interface.new_socket("Geometry", in_out='OUTPUT', socket_type='NodeSocketGeometry')
    nodes = group.nodes
    inp = nodes.new('NodeGroupInput')
    out = nodes.new('NodeGroupOutput')
    to_points = nodes.new('GeometryNodeMeshToPoints')
    to_points.inputs["Radius"].default_value = radius_m
    group.links.new(inp.outputs[0], to_points.inputs["Mesh"])
    points = to_points.outputs["Points"]
    if material is not None:
        set_material = nodes.new('GeometryNodeSetMaterial')
        set_material.inputs["Material"].default_value = material
        group.links.new(points, set_material.inputs["Geometry"])
        points = set_material.outputs["Geometry"]
    group.links.new(points, out.inputs[0])
    modifier = obj.modifiers.new("Skel points", 'NODES')
    modifier.node_group = group


def _colour_material(name: str, rgba) -> bpy.types.Material:
    """A material of colour ``rgba`` in every engine: Workbench's material colour (viewport
    display), and a Principled BSDF (EEVEE, Cycles), blended where ``rgba`` is transparent."""
    material = bpy.data.materials.new(name)
    material["skel_kind"] = "shapes_material"
    material.diffuse_color = rgba
    if bpy.app.version < (5, 0, 0):   # always on (and deprecated) in 5.x
        material.use_nodes = True
    bsdf = next(n for n in material.node_tree.nodes if n.type == 'BSDF_PRINCIPLED')
    bsdf.inputs["Base Color"].default_value = (*rgba[:3], 1.0)
    bsdf.inputs["Roughness"].default_value = 0.6
    bsdf.inputs["Alpha"].default_value = rgba[3]
    if rgba[3] < 1.0:
        if hasattr(material, "surface_render_method"):    # EEVEE Next, 4.2+
            material.surface_render_method = 'BLENDED'
        else:
            material.blend_method = 'BLEND'
    return material


def _faces_beside(collection: bpy.types.Collection, n_points: int) -> np.ndarray | None:
    """The triangles of a truth surface of ``n_points`` vertices in ``collection``, if any."""
    for obj in collection.objects:
        if obj.get("skel_kind") == "shapes_surface" and obj.get("skel_truth") \
                and len(obj.data.vertices) == n_points:
            return mesh_faces(obj.data)
    return None


def mesh_faces(mesh: bpy.types.Mesh) -> np.ndarray:
    """The triangles (T, 3) of a surface made by `build_shapes`."""
    corners = np.empty(len(mesh.loops), dtype=np.int32)
    mesh.loops.foreach_get("vertex_index", corners)
    return corners.reshape(-1, 3).astype(np.int64)


def build_shapes(scene: bpy.types.Scene, shapes, *, name: str, truth: bool = False,
                 collection: bpy.types.Collection | None = None,
                 point_radius_m: float | None = None,
                 faces: np.ndarray | None = None) -> ShapesSummary:
    """Add ``shapes`` (skel.types.Shapes, mm) as one object with a shape key per basis shape,
    and its surface (see the module notes).

    Frame ``scene.frame_start + f`` shows frame f. ``faces`` (T, 3), indices into the points,
    are the surface's triangles; by default a truth surface's beside it in ``collection`` (same
    number of points), else ``surface_faces(shapes.points)``. Everything is added, or nothing
    (any exception removes what was made and propagates).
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

    made: dict[str, list] = {"objects": [], "meshes": [], "node_groups": [], "collections": [],
                             "materials": []}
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
        _key_weights(keyer.new_fcurve_fn(mesh.shape_keys), frames, coeffs, linear)
        points_material = _colour_material(f"{name} points", obj.color)
        made["materials"].append(points_material)
        mesh.materials.append(points_material)
        _point_cloud_modifier(obj, point_radius_m, points_material)
        made["node_groups"].append(obj.modifiers[-1].node_group)
        if faces is None:
            faces = _faces_beside(collection, n_points)
        if faces is None:
            try:
                faces = surface_faces(shapes.points)
            except ImportError:          # scipy, a bundled wheel, is missing: points alone
                faces = np.zeros((0, 3), dtype=np.int64)
        faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
        surface = None
        if len(faces):
            surface = _add_surface(obj, collection, basis, faces, truth, made)
            _key_weights(keyer.new_fcurve_fn(surface.data.shape_keys), frames, coeffs, linear)
        if made["collections"]:
            scene.collection.children.link(collection)
    except BaseException:
        for obj in made["objects"]:
            bpy.data.objects.remove(obj, do_unlink=True)
        for mesh in made["meshes"]:
            bpy.data.meshes.remove(mesh)
        for group in made["node_groups"]:
            bpy.data.node_groups.remove(group)
        for material in made["materials"]:
            bpy.data.materials.remove(material)
        for action in keyer.actions:
            bpy.data.actions.remove(action)
        for coll in made["collections"]:
            bpy.data.collections.remove(coll)
        raise
    scene.frame_end = max(scene.frame_end, scene.frame_start + n_frames - 1) \
        if scene.get("skel_shapes") else scene.frame_start + n_frames - 1
    scene["skel_shapes"] = True
    return ShapesSummary(obj.name, n_frames, n_points, k,
                         surface.name if surface is not None else "", len(faces))


def _key_weights(new_fcurve, frames: np.ndarray, coeffs: np.ndarray, interpolation: int):
    """Key each basis shape's value ``B<j>`` to its weights ``coeffs[:, j]``."""
    for j in range(coeffs.shape[1]):
        _key_fcurve(new_fcurve, f'key_blocks["B{j + 1}"].value', 0, frames, coeffs[:, j],
                    interpolation, "coefficients")


def _add_surface(points: bpy.types.Object, collection: bpy.types.Collection,
                 basis: np.ndarray, faces: np.ndarray, truth: bool,
                 made: dict) -> bpy.types.Object:
    """The surface of the object ``points``: its vertices with ``faces``, shape keys of
    ``basis`` (K, P, 3) m (to be keyed by the caller), smooth-shaded, its own material."""
    n_points = basis.shape[1]
    if faces.min() < 0 or faces.max() >= n_points:
        raise ValueError(f"faces index {n_points} points, got {faces.min()}..{faces.max()}")
    name = f"{points.name} surface"
    mesh = bpy.data.meshes.new(name)
    made["meshes"].append(mesh)
    mesh.from_pydata(np.zeros((n_points, 3)).tolist(), [], faces.tolist())
    mesh.polygons.foreach_set("use_smooth", np.ones(len(faces), dtype=bool))
    rgba = TRUTH_SURFACE_RGBA if truth else ESTIMATE_SURFACE_RGBA
    material = _colour_material(name, rgba)
    made["materials"].append(material)
    mesh.materials.append(material)
    obj = bpy.data.objects.new(name, mesh)
    made["objects"].append(obj)
    collection.objects.link(obj)
    obj.color = rgba   # Workbench's object colour (the videos)
    obj["skel_kind"] = "shapes_surface"
    obj["skel_truth"] = bool(truth)
    obj["skel_points_object"] = points.name
    points["skel_surface"] = obj.name
    obj.shape_key_add(name="Basis", from_mix=False)
    for j in range(len(basis)):
        key = obj.shape_key_add(name=f"B{j + 1}", from_mix=False)
        key.slider_min, key.slider_max = -SLIDER_LIMIT, SLIDER_LIMIT
        key.data.foreach_set("co", basis[j].astype(np.float32).ravel())
    mesh.update()
    return obj


def remove_shapes_object(obj: bpy.types.Object) -> None:
    """Remove an object made by `build_shapes` (points or surface) with everything it made
    (mesh, keys' Actions, point-cloud node group, materials)."""
    mesh = obj.data
    groups = [m.node_group for m in obj.modifiers if m.type == 'NODES' and m.node_group]
    materials = [m for m in (mesh.materials if mesh is not None else ())
                 if m is not None and m.get("skel_kind") == "shapes_material"]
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
    for material in materials:
        if material.users == 0:
            bpy.data.materials.remove(material)


def shape_key_values(obj: bpy.types.Object) -> np.ndarray:
    """The weights shown now, in core's units (the stored scale undone), (K,)."""
    keys = obj.data.shape_keys.key_blocks[1:]
    return np.array([kb.value for kb in keys]) * np.asarray(obj["skel_coeff_scale"])
