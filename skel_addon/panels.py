"""The Skel sidebar tab of the 3D view (N panel)."""

from __future__ import annotations

import bpy

from .operators import (SKEL_OT_build_chains, SKEL_OT_import_chains, SKEL_OT_import_markers,
                        SKEL_OT_import_meshes, SKEL_OT_import_shapes,
                        SKEL_OT_knee_flexion_sample, SKEL_OT_render_video, SKEL_OT_run_mri,
                        SKEL_OT_shapes_sample, SKEL_OT_write_sample_data)

# The Chains section's fields, in the order a user fills them in (then Build Chains).
CHAIN_FIELDS = ("chain_trial", "chain_mri", "chain_thigh", "chain_shank", "chain_reference",
                "chain_side", "chain_methods", "chain_landmarks", "chain_marker_map",
                "chain_out", "chain_overwrite")


def _section(layout, idname: str, label: str, *, closed: bool = True):
    """A collapsible sub-panel; returns its body, or None while it is closed."""
    header, body = layout.panel(idname, default_closed=closed)
    header.label(text=label)
    return body


class SKEL_PT_main(bpy.types.Panel):
    bl_label = "Skel"
    bl_idname = "SKEL_PT_main"
    bl_space_type = 'VIEW_3D'
    bl_region_type = 'UI'
    bl_category = "Skel"

    def draw(self, context):
        layout = self.layout
        settings = context.scene.skel

        if body := _section(layout, "skel_mri", "MRI"):
            body.operator(SKEL_OT_write_sample_data.bl_idname, icon='FILE_NEW')
            body.operator(SKEL_OT_import_meshes.bl_idname, icon='IMPORT')
            for prop in ("mri_subject", "mri_template_scan", "mri_template_labels", "mri_out",
                         "mri_mirror"):
                body.prop(settings, prop)
            body.operator(SKEL_OT_run_mri.bl_idname, icon='PLAY')

        if body := _section(layout, "skel_markers", "Markers", closed=False):
            body.prop(settings, "up_axis")
            body.prop(settings, "marker_size")
            body.operator(SKEL_OT_import_markers.bl_idname, icon='IMPORT')
            if settings.marker_path:
                body.prop(settings, "marker_path", text="")
                row = body.row()
                # EXEC_DEFAULT: re-import the file above without opening the file browser.
                row.operator_context = 'EXEC_DEFAULT'
                op = row.operator(SKEL_OT_import_markers.bl_idname, text="Import Again",
                                  icon='FILE_REFRESH')
                op.filepath = settings.marker_path

        # After MRI and the trial: the chains of both (Build Chains), or of a CHAINS.npz.
        if body := _section(layout, "skel_chains", "Chains", closed=False):
            for prop in CHAIN_FIELDS:
                body.prop(settings, prop)
            body.operator(SKEL_OT_build_chains.bl_idname, icon='CON_CHILDOF')
            body.separator()
            body.operator(SKEL_OT_import_chains.bl_idname, icon='IMPORT')
            body.operator(SKEL_OT_knee_flexion_sample.bl_idname, icon='EXPERIMENTAL')
            body.prop(settings, "method")

        if body := _section(layout, "skel_markerless", "Markerless"):
            body.prop(settings, "truth_path")
            body.operator(SKEL_OT_import_shapes.bl_idname, icon='IMPORT')
            row = body.row()
            row.operator_menu_enum(SKEL_OT_shapes_sample.bl_idname, "sample",
                                   icon='EXPERIMENTAL')

        if body := _section(layout, "skel_render", "Render"):
            body.prop(settings, "video_path", text="")
            body.prop(settings, "video_overwrite")
            body.prop(settings, "engine")
            body.prop(settings, "views")
            body.operator(SKEL_OT_render_video.bl_idname, icon='RENDER_ANIMATION')
            if settings.status:
                body.label(text=settings.status)


CLASSES = (SKEL_PT_main,)
