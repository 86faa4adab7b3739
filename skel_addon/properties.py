"""Skel's settings, all on one PointerProperty: ``bpy.types.Scene.skel``."""

from __future__ import annotations

import bpy
from bpy.props import BoolProperty, EnumProperty, FloatProperty, IntProperty, StringProperty

METHOD_ITEMS = (
    ('rigid', "Rigid", "Spoor & Veldpaus least squares rigid fit of the cluster"),
    ('pct', "PCT", "Point cluster technique (Andriacchi 1998)"),
    ('interval', "Interval", "Interval deformation (Alexander 2001, eq. 2-8)"),
    ('factor', "Factorisation", "Homogeneous factorisation with basis shapes (eq. 15-21)"),
    ('global', "Global", "Thigh and shank fitted together with a knee model (Build Chains)"),
    ('model', "Artefact Model", "Thigh and shank corrected by an artefact model driven by knee "
                                "flexion, learned from bone pins (Build Chains)"),
)


def _method_changed(self, context):
    # Switching shows another method's Actions; nothing is rebuilt (chains.set_chain_method).
    from .chains import chain_roots, set_chain_method

    for root in chain_roots(context.scene):
        if self.method in list(root["skel_methods"]) and root.get("skel_method") != self.method:
            set_chain_method(root, self.method)


class SkelSettings(bpy.types.PropertyGroup):
    """Per-scene settings of the Skel panels and operators."""

    marker_path: StringProperty(
        name="Marker File",
        description="C3D or TRC file of marker trajectories (the last one imported)",
        subtype='FILE_PATH',
    )
    # Marker files do not say which axis is up, so the user says it; the default suits C3D
    # labs. The rotation itself lives in units.py.
    up_axis: EnumProperty(
        name="Up Axis",
        description="Axis of the lab frame that points up",
        items=(
            ('Z', "Z Up", "Lab Z axis points up (usual for C3D)"),
            ('Y', "Y Up", "Lab Y axis points up (OpenSim TRC); rotated to Blender's Z up"),
        ),
        default='Z',
    )
    marker_size: FloatProperty(
        name="Marker Size",
        description="Display radius of each marker empty",
        default=0.01,
        min=0.0001,
        soft_max=0.1,
        subtype='DISTANCE',
        unit='LENGTH',
    )
    chains_path: StringProperty(
        name="Chains File",
        description="CHAINS.npz: Table 1 chains per correction method and the meshes (last "
                    "imported)",
        subtype='FILE_PATH',
    )
    method: EnumProperty(
        name="Correction",
        description="Skin-motion correction whose bone poses the chains show (switching swaps "
                    "the keyed Actions, nothing is rebuilt)",
        items=METHOD_ITEMS,
        default='rigid',
        update=_method_changed,
    )
    shapes_path: StringProperty(
        name="Shapes File",
        description="SHAPES.npz reconstruction (the last one imported)",
        subtype='FILE_PATH',
    )
    truth_path: StringProperty(
        name="Ground Truth",
        description="Optional SHAPES.npz with the true shapes: drawn red, the estimate is "
                    "aligned onto it",
        subtype='FILE_PATH',
    )
    video_path: StringProperty(
        name="Video",
        description="MP4 file the Render section writes",
        default="//skel.mp4",
        subtype='FILE_PATH',
    )
    video_overwrite: BoolProperty(
        name="Overwrite",
        description="Render Video may replace an existing file of that name",
        default=False,
    )
    views: StringProperty(
        name="Views",
        description="Cameras of a chain video, side by side: anterior, lateral, medial, "
                    "posterior (comma separated)",
        default="anterior,lateral",
    )
    engine: EnumProperty(
        name="Engine",
        description="Render engine of the video",
        items=(('workbench', "Workbench", "Fast, object colours (the paper's figures)"),
               ('eevee', "EEVEE", "Real-time engine"),
               ('cycles', "Cycles", "Path tracing on the CPU (slow)")),
        default='workbench',
    )
    status: StringProperty(name="Status", description="What Skel did last")
    mri_subject: StringProperty(
        name="Scan",
        description="The subject's knee MRI: a DICOM folder, a NIfTI file or a Skel Volume NPZ",
        subtype='FILE_PATH',
    )
    mri_template_scan: StringProperty(
        name="Template Scan",
        description="The labelled template's scan (DICOM folder, NIfTI or NPZ)",
        subtype='FILE_PATH',
    )
    mri_template_labels: StringProperty(
        name="Template Labels",
        description="The template's labels on its grid, OAI codes 1-6 (NIfTI or NPZ)",
        subtype='FILE_PATH',
    )
    mri_out: StringProperty(
        name="Output Folder",
        description="Folder for labels.nii.gz, meshes, thickness.csv, thickness_maps.npz, "
                    "markers.csv and registration.json; it must not exist yet",
        subtype='DIR_PATH',
    )
    mri_mirror: BoolProperty(
        name="Mirror Template",
        description="The template is the other knee (left for right): mirror it first",
        default=False,
    )
    # Build Chains: what `skel chain` takes (skel.pipeline.chains.build_from_files).
    chain_trial: StringProperty(
        name="Trial",
        description="The skin-marker trial (C3D or TRC) whose chains are built",
        subtype='FILE_PATH',
    )
    chain_mri: StringProperty(
        name="MRI Folder",
        description="What Segment Knee MRI (or skel mri) wrote for the same subject: "
                    "markers.csv, femur.ply, tibia.ply, ...",
        subtype='DIR_PATH',
    )
    chain_thigh: StringProperty(
        name="Thigh Markers",
        description="The trial's thigh (femur) markers, comma separated, at least 3",
    )
    chain_shank: StringProperty(
        name="Shank Markers",
        description="The trial's shank (tibia) markers, comma separated, at least 3",
    )
    chain_reference: IntProperty(
        name="Reference Frame",
        description="Frame of the trial (0 = its first) in the scan's posture, the extended "
                    "knee",
        default=0,
        min=0,
    )
    chain_methods: StringProperty(
        name="Methods",
        description="Correction methods to build, comma separated: rigid, pct, interval, "
                    "factor, global, model",
        default="rigid,pct,interval,factor,global",
    )
    chain_side: EnumProperty(
        name="Side",
        description="Which knee the trial and the scan are of",
        items=(('right', "Right", "The right knee"), ('left', "Left", "The left knee")),
        default='right',
    )
    chain_landmarks: StringProperty(
        name="Landmarks",
        description="Optional LANDMARKS.csv (name,x,y,z in the scanner frame, mm): anatomical "
                    "frames from these points instead of the meshes",
        subtype='FILE_PATH',
    )
    chain_marker_map: StringProperty(
        name="Marker Map",
        description="Optional: which MRI marker is which skin marker, e.g. "
                    "MRI1=RTHI1,MRI2=RTHI2,... (empty: found by matching the clusters)",
    )
    chain_out: StringProperty(
        name="Chains Output",
        description="The CHAINS.npz Build Chains writes (empty: <trial>_CHAINS.npz in the "
                    "output folder of the preferences)",
        subtype='FILE_PATH',
    )
    chain_overwrite: BoolProperty(
        name="Overwrite",
        description="Build Chains may replace an existing file of that name",
        default=False,
    )


CLASSES = (SkelSettings,)
