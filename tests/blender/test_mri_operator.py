"""skel.run_mri: the MRI pipeline from the panel, on the small protocol phantom."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="module")
def scans(tmp_path_factory):
    """A subject and a template of another shape at half the paper's resolution, as NIfTI."""
    from skel.io import write_volume
    from skel.synth.mri import knee_phantom

    folder = tmp_path_factory.mktemp("mri")
    subject = knee_phantom(seed=0, variant="subject", scale=0.5)
    template = knee_phantom(seed=1, variant="template", scale=0.5)
    paths = {"subject": folder / "subject.nii.gz", "template": folder / "template.nii.gz",
             "labels": folder / "template_labels.nii.gz"}
    write_volume(paths["subject"], subject.volume)
    write_volume(paths["template"], template.volume)
    write_volume(paths["labels"], template.labels)
    return paths


def _settings(bpy, scans, out):
    settings = bpy.context.scene.skel
    settings.mri_subject = str(scans["subject"])
    settings.mri_template_scan = str(scans["template"])
    settings.mri_template_labels = str(scans["labels"])
    settings.mri_out = str(out)
    return settings


def test_run_mri_writes_the_outputs_and_imports_every_structure(bpy, scans, tmp_path):
    out = tmp_path / "knee"
    settings = _settings(bpy, scans, out)
    assert bpy.ops.skel.run_mri() == {'FINISHED'}
    assert (out / "labels.nii.gz").is_file() and (out / "thickness.csv").is_file()
    collection = bpy.data.collections["MRI subject.nii"]
    names = {obj.name for obj in collection.objects}
    assert {"femur", "tibia", "patella", "femoral_cartilage", "tibial_cartilage"} <= names
    femur = bpy.data.objects["femur"]
    # metres in Blender: a femur spans some 5-10 cm, not 50-100 (mm) units
    assert 0.03 < max(femur.dimensions) < 0.2
    assert "thickness" in settings.status


def test_run_mri_on_bad_input_reports_and_leaves_nothing(bpy, scans, tmp_path):
    from skel.io import write_volume
    from skel.types import Volume
    import numpy as np

    constant = tmp_path / "constant.nii.gz"
    write_volume(constant, Volume(np.full((20, 20, 20), 3.0, np.float32), np.eye(4)))
    out = tmp_path / "knee"
    settings = _settings(bpy, scans, out)
    settings.mri_subject = str(constant)
    collections = len(bpy.data.collections)
    with pytest.raises(RuntimeError, match="constant"):
        bpy.ops.skel.run_mri()
    assert not out.exists() and len(bpy.data.collections) == collections
    settings.mri_subject = ""
    with pytest.raises(RuntimeError, match="Choose a scan"):
        bpy.ops.skel.run_mri()


def test_esc_stops_the_pipeline_at_its_next_step_and_writes_nothing(bpy, addon, scans,
                                                                   tmp_path):
    """The modal operator's worker with the cancel flag set (what Esc does): it stops at the
    first progress step, says so, and leaves no output folder."""
    import importlib

    operators = importlib.import_module(f"{addon.__name__}.skel_addon.operators")
    out = tmp_path / "knee"
    paths = {"mri_subject": scans["subject"], "mri_template_scan": scans["template"],
             "mri_template_labels": scans["labels"], "mri_out": out, "mri_mirror": False}
    state = {"cancel": True}
    operators.SKEL_OT_run_mri._work(paths, state)
    assert state.get("cancelled") and "result" not in state and "error" not in state
    assert state["done"] == 0 and not out.exists()
