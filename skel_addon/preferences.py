"""Skel's add-on preferences (Edit > Preferences > Add-ons > Skel): the defaults the panel falls
back on when a scene names no file of its own."""

from __future__ import annotations

from pathlib import Path

import bpy
from bpy.props import StringProperty

# The extension's package (bl_ext.<repository>.skel): Blender files preferences under it.
ADDON = __package__.rpartition(".")[0] or __package__


class SkelPreferences(bpy.types.AddonPreferences):
    bl_idname = ADDON

    template_scan: StringProperty(
        name="Template Scan",
        description="Default labelled template scan of Segment Knee MRI (DICOM folder, NIfTI or "
                    "NPZ), used when the scene's MRI section names none",
        subtype='FILE_PATH',
    )
    template_labels: StringProperty(
        name="Template Labels",
        description="Default labels of the template scan, OAI codes 1-6 (NIfTI or NPZ)",
        subtype='FILE_PATH',
    )
    output_folder: StringProperty(
        name="Output Folder",
        description="Where Skel writes MRI outputs and videos when the scene names no place "
                    "(empty: the extension's own user folder)",
        subtype='DIR_PATH',
    )
    sample_folder: StringProperty(
        name="Sample Data",
        description="Where Write Sample Data puts the bundled samples (a knee MRI with its "
                    "template, a knee flexion marker trial and its chains) and Shapes Sample "
                    "its SHAPES.npz files (empty: the extension's own user folder)",
        subtype='DIR_PATH',
    )

    def draw(self, context):
        layout = self.layout
        layout.label(text="Segment Knee MRI")
        layout.prop(self, "template_scan")
        layout.prop(self, "template_labels")
        layout.prop(self, "output_folder")
        layout.separator()
        layout.label(text="Bundled sample data")
        layout.prop(self, "sample_folder")
        layout.operator("skel.write_sample_data", icon='FILE_NEW')


def preferences(context) -> SkelPreferences | None:
    """The extension's preferences, or None where it runs unregistered (a script's import)."""
    addon = context.preferences.addons.get(ADDON)
    return addon.preferences if addon is not None else None


def _user_folder(name: str) -> Path:
    # Never the add-on's own folder: an update replaces it (Blender's extension rules).
    try:
        folder = bpy.utils.extension_path_user(ADDON, path=name, create=True)
    except ValueError:          # not installed as an extension (a script's import)
        folder = ""
    if not folder:              # Blender could not make it (it printed why)
        raise OSError(13, "Blender could not make the extension's user folder; choose a "
                          "folder in Edit > Preferences > Add-ons > Skel", name)
    return Path(folder)


def output_folder(context) -> Path:
    """The preferences' output folder, or the extension's user folder ``output``."""
    prefs = preferences(context)
    raw = prefs.output_folder.strip() if prefs is not None else ""
    return Path(bpy.path.abspath(raw)) if raw else _user_folder("output")


def sample_folder(context) -> Path:
    """The preferences' sample folder, or the extension's user folder ``samples``."""
    prefs = preferences(context)
    raw = prefs.sample_folder.strip() if prefs is not None else ""
    return Path(bpy.path.abspath(raw)) if raw else _user_folder("samples")


CLASSES = (SkelPreferences,)
