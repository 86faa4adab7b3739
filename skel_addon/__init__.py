"""The Blender side of Skel: properties, panels, operators, scene building.

No algorithm lives here: operators call `skel.pipeline` and hand its containers to `scene.py`.
"""

from __future__ import annotations

import sys

import bpy

from . import operators, panels, preferences, properties

# Registration order: a PropertyGroup before the PointerProperty that uses it, operators before
# the panels that draw them. unregister() walks the same list backwards.
_CLASSES = (*preferences.CLASSES, *properties.CLASSES, *operators.CLASSES, *panels.CLASSES)
_ADDON = __package__.rpartition(".")[0] or __package__
_registered = False


def register():
    global _registered
    if _registered:
        # Blender may call register() again (a script re-enabling the add-on); registering
        # the classes twice would fail half-way, so a second call changes nothing.
        print(f"{_ADDON}: already registered; register() ignored", file=sys.stderr)
        return
    done = []
    try:
        for cls in _CLASSES:
            bpy.utils.register_class(cls)
            done.append(cls)
        bpy.types.Scene.skel = bpy.props.PointerProperty(type=properties.SkelSettings)
        bpy.types.TOPBAR_MT_file_import.append(operators.menu_import)
    except BaseException:
        if hasattr(bpy.types.Scene, "skel"):
            del bpy.types.Scene.skel
        for cls in reversed(done):
            bpy.utils.unregister_class(cls)
        raise
    _registered = True


def unregister():
    global _registered
    if not _registered:
        return
    bpy.types.TOPBAR_MT_file_import.remove(operators.menu_import)
    del bpy.types.Scene.skel
    for cls in reversed(_CLASSES):
        bpy.utils.unregister_class(cls)
    _registered = False
