"""Building Blender scene content from core's data (no file reading, no operators here).

A marker trial becomes one collection named after the file:

    <trial>             root empty (ARROWS); move it to place the whole trial
      <marker> ...      one SPHERE empty per marker, parented to the root, location keyed

Sample n of the trial is frame ``frame_start + n`` (the file's own start time is kept on the root
as ``skel_time_start_s``, not as a frame offset). Location is keyed only on frames where the
marker was seen, with LINEAR interpolation between them. A marker that is missing for some
frames also gets CONSTANT keys on ``hide_viewport`` and ``hide_render`` at each change of
visibility, so inside a gap it is hidden rather than shown at an interpolated place it never
was; a marker never seen at all stays hidden with no location keys.

In Blender 4.4+ the trial has one layered Action with a slot per marker; Blender 4.2-4.3 (no
slots) gets one legacy Action per marker.
"""

from __future__ import annotations

from dataclasses import dataclass

import bpy
import numpy as np

from .units import fps_from_rate, lab_to_blender

ROOT_DISPLAY_SIZE_M = 0.1


@dataclass(frozen=True)
class TrialSummary:
    collection_name: str
    n_markers: int
    n_frames: int
    n_missing: int       # (marker, frame) samples with no key: gaps
    n_never_seen: int    # markers with no sample at all
    frame_start: int
    frame_end: int


def _enum_value(struct, prop: str, identifier: str) -> int:
    """The integer foreach_set expects for an enum item (not hard-coded: it is Blender's)."""
    return struct.bl_rna.properties[prop].enum_items[identifier].value


def channelbag_for_slot(action: bpy.types.Action, slot: bpy.types.ActionSlot):
    """The channelbag holding ``slot``'s F-curves in a slotted Action (4.4+), made if missing:
    in the first strip of the first layer, as Blender's own keying does.

    5.0 has this as ``bpy_extras.anim_utils.action_ensure_channelbag_for_slot``, used when
    present; 4.4-4.5 have only a private copy of it, so the same steps are done here."""
    try:
        from bpy_extras.anim_utils import action_ensure_channelbag_for_slot
    except ImportError:   # Blender 4.4-4.5
        pass
    else:
        return action_ensure_channelbag_for_slot(action, slot)
    layer = action.layers[0] if action.layers else action.layers.new("Layer")
    strip = layer.strips[0] if layer.strips else layer.strips.new(type='KEYFRAME')
    return strip.channelbag(slot, ensure=True)


def channelbag_fcurve_fn(channelbag):
    """A function ``(data_path, index, group) -> FCurve`` adding F-curves to a channelbag, in
    the channel group named ``group`` (made if missing). 5.0's ``fcurves.new`` takes the group's
    name; 4.4-4.5's does not, so there the curve is put in the group afterwards."""
    fcurves = channelbag.fcurves
    if "group_name" in bpy.types.ActionChannelbagFCurves.bl_rna.functions["new"].parameters:
        return lambda path, index, group: fcurves.new(path, index=index, group_name=group)

    def new(path, index, group):   # Blender 4.4-4.5
        fcurve = fcurves.new(path, index=index)
        fcurve.group = next((g for g in channelbag.groups if g.name == group), None) \
            or channelbag.groups.new(group)
        return fcurve

    return new


class _Keyer:
    """Makes F-curves for objects (or other IDs, e.g. a mesh's shape-key block), hiding the
    4.4+ slotted / 4.2-4.3 legacy Action split.

    ``fake_user`` keeps the Actions in the file even while no ID uses them (the Actions of the
    correction methods that are not shown).
    """

    def __init__(self, name: str, *, fake_user: bool = False):
        self.name = name
        self.fake_user = fake_user
        self.layered = hasattr(bpy.types, "ActionSlot")
        self.actions: list[bpy.types.Action] = []
        if self.layered:
            self._new_action(name)

    def _new_action(self, name: str) -> bpy.types.Action:
        action = bpy.data.actions.new(name)
        action.use_fake_user = self.fake_user
        self.actions.append(action)
        return action

    def new_fcurve_fn(self, id_block):
        """A function ``(data_path, index, group) -> FCurve`` animating ``id_block``."""
        id_block.animation_data_create()
        if self.layered:
            # Blender 5.0 removed Action.fcurves: curves live in a channelbag per slot.
            action = self.actions[0]
            slot = action.slots.new(id_type=id_block.id_type, name=id_block.name)
            id_block.animation_data.action = action
            id_block.animation_data.action_slot = slot
            return channelbag_fcurve_fn(channelbag_for_slot(action, slot))
        action = self._new_action(f"{self.name}|{id_block.name}")
        id_block.animation_data.action = action
        return lambda path, index, group: action.fcurves.new(path, index=index,
                                                              action_group=group)


def _key_fcurve(new_fcurve, data_path: str, index: int, frames: np.ndarray,
                values: np.ndarray, interpolation: int, group: str):
    """One F-curve with all its keys set in bulk (one foreach_set, not one call per key)."""
    fcurve = new_fcurve(data_path, index, group)
    points = fcurve.keyframe_points
    points.add(len(frames))
    co = np.empty((len(frames), 2), dtype=np.float32)   # keyframe coordinates are float32
    co[:, 0] = frames
    co[:, 1] = values
    points.foreach_set("co", co.ravel())
    points.foreach_set("interpolation", np.full(len(frames), interpolation, dtype=np.int32))
    fcurve.update()
    return fcurve


def build_marker_trial(scene: bpy.types.Scene, markers, *, name: str, up_axis: str = "Z",
                       marker_size: float = 0.01, source: str = "") -> TrialSummary:
    """Add ``markers`` (a skel.types.Markers, mm) to ``scene`` as an animated collection.

    Either the whole trial is added and the scene's frame rate and range are set from it, or
    (on any exception) nothing is left behind and the exception propagates.
    """
    xyz = lab_to_blender(markers.xyz, up_axis=up_axis)     # (N, M, 3) metres, NaN = gap
    n_frames, n_markers = xyz.shape[:2]
    seen = ~np.isnan(xyz[..., 0])                           # (N, M)
    frame_start = scene.frame_start
    frames = frame_start + np.arange(n_frames, dtype=np.float64)
    linear = _enum_value(bpy.types.Keyframe, "interpolation", "LINEAR")
    constant = _enum_value(bpy.types.Keyframe, "interpolation", "CONSTANT")

    collection = bpy.data.collections.new(name)
    keyer = _Keyer(name)
    objects = []
    try:
        root = bpy.data.objects.new(name, None)
        objects.append(root)
        collection.objects.link(root)
        root.empty_display_type = 'ARROWS'
        root.empty_display_size = ROOT_DISPLAY_SIZE_M
        root["skel_kind"] = "marker_trial"
        root["skel_source"] = source
        root["skel_up_axis"] = up_axis
        root["skel_rate_hz"] = float(markers.rate) if n_frames > 1 else 0.0
        root["skel_time_start_s"] = float(markers.time[0]) if n_frames else 0.0

        for j, label in enumerate(markers.names):
            obj = bpy.data.objects.new(label, None)
            objects.append(obj)
            collection.objects.link(obj)
            obj.parent = root
            obj.empty_display_type = 'SPHERE'
            obj.empty_display_size = marker_size
            # Object names may get a ".001" suffix on clashes; the label is kept exactly here.
            obj["skel_marker"] = label
            mask = seen[:, j]
            if not mask.any():
                obj.hide_viewport = obj.hide_render = True
                continue
            new_fcurve = keyer.new_fcurve_fn(obj)
            for axis in range(3):
                _key_fcurve(new_fcurve, "location", axis, frames[mask], xyz[mask, j, axis],
                            linear, label)
            if not mask.all():
                # Keys only where visibility changes, CONSTANT so the state holds in between.
                change = np.flatnonzero(np.r_[True, mask[1:] != mask[:-1]])
                hidden = (~mask[change]).astype(np.float64)
                for path in ("hide_viewport", "hide_render"):
                    _key_fcurve(new_fcurve, path, 0, frames[change], hidden, constant, label)

        scene.collection.children.link(collection)
    except BaseException:
        # BaseException: even a KeyboardInterrupt must not leave half a trial in the file.
        for obj in objects:
            bpy.data.objects.remove(obj, do_unlink=True)
        for action in keyer.actions:
            bpy.data.actions.remove(action)
        bpy.data.collections.remove(collection)
        raise

    if n_frames > 1:
        scene.render.fps, scene.render.fps_base = fps_from_rate(markers.rate)
    scene.frame_end = frame_start + max(n_frames - 1, 0)
    scene.frame_set(frame_start)
    return TrialSummary(collection_name=collection.name, n_markers=n_markers,
                        n_frames=n_frames, n_missing=int((~seen).sum()),
                        n_never_seen=int((~seen.any(axis=0)).sum()),
                        frame_start=frame_start, frame_end=scene.frame_end)
